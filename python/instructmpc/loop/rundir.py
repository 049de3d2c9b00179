"""The loop's run directory: what is stored where, durably, and how a run is reopened.

Layout of ``run_dir``::

    loop.json              fingerprint (scenario names + trajectories hash, model, prompt), the
                           loop's settings, episode counter (atomic rewrite)
    pairs.jsonl            preference pairs (one L2D), or pairs-<module>.jsonl (a JointL2D);
                           append-only, fsync per batch
    seen.jsonl             contexts whose pairs were formed (the paper's "new context" rule);
                           append-only, fsync per batch
    adapters/round-NNNN/   the LoRA adapter after DPO round N, with instructmpc_adapter.json
                           (round metrics); written to a temporary sibling and renamed

The rounds done are the complete adapter directories: a crash during a round leaves no
``round-N`` and the round is redone; a crash after the rename keeps it.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._durable import atomic_write_text, fsync_dir
from ..finetune.pairs import PreferencePair
from ..finetune.store import PreferenceStore
from .errors import RunDirMismatchError

__all__ = ["RunDir", "fingerprint"]

_LOOP = "loop.json"
_FORMAT = "instructmpc.loop/1"


def _hash(a: Any) -> str:
    arr = np.ascontiguousarray(np.round(np.asarray(a, dtype=np.float64), 12) + 0.0)  # + 0.0: -0.0 is 0.0
    return hashlib.sha256(arr.tobytes() + str(arr.shape).encode()).hexdigest()[:16]


def fingerprint(modules: dict[str, Any], joint: Any = None) -> dict[str, Any]:
    """What must not change between a run and its resumption: per module the scenario names, a
    hash of the scenario trajectories, the prompt prefix and the model's identity (and a hash of
    explicit joint trajectories, if any)."""
    out: dict[str, Any] = {}
    for name, m in modules.items():
        backend = m.backend
        out[name] = {
            "scenarios": list(m.names),
            "trajectories_sha256": _hash(m.trajectories),
            "prompt_sha256": hashlib.sha256(m.prefix.encode("utf-8")).hexdigest()[:16],
            "model": str(getattr(backend, "identifier", type(backend).__name__)),
        }
    if joint is not None:
        out["<joint>"] = {"scenarios": [], "trajectories_sha256": _hash(joint), "prompt_sha256": "", "model": ""}
    return out


class RunDir:
    """Durable storage of one closed-loop run (see the module docstring for the layout)."""

    def __init__(
        self, path: str | os.PathLike[str], modules: dict[str, Any], settings: dict[str, Any], joint: Any = None
    ) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.fingerprint = fingerprint(modules, joint)
        meta_path = self.path / _LOOP
        if meta_path.exists():
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            if meta.get("fingerprint") != self.fingerprint:
                diff = sorted(
                    f"{mod}.{key}"
                    for mod in set(meta.get("fingerprint", {})) | set(self.fingerprint)
                    for key in ("scenarios", "trajectories_sha256", "prompt_sha256", "model")
                    if meta.get("fingerprint", {}).get(mod, {}).get(key) != self.fingerprint.get(mod, {}).get(key)
                )
                raise RunDirMismatchError(
                    "run_dir",
                    f"{self.path} was written with another scenario set, prompt or model (differs: {', '.join(diff)}); "
                    "use a new run_dir",
                )
            self.meta = meta
            self.meta["settings"] = settings
        else:
            self.meta = {"format": _FORMAT, "fingerprint": self.fingerprint, "settings": settings, "episodes": 0}
            self.save()
        single = list(modules) == [""]
        self.stores = {
            name: PreferenceStore(self.path / ("pairs.jsonl" if single else f"pairs-{name}.jsonl")) for name in modules
        }
        self.seen_path = self.path / "seen.jsonl"
        self.seen: set[str] = self._load_seen()
        self.adapters = self.path / "adapters"

    # -- loop.json ------------------------------------------------------------------------
    def save(self) -> None:
        """Rewrite ``loop.json`` atomically."""
        atomic_write_text(self.path / _LOOP, json.dumps(self.meta, indent=1, default=float))

    @property
    def episodes(self) -> int:
        return int(self.meta.get("episodes", 0))

    def set_episodes(self, n: int) -> None:
        self.meta["episodes"] = int(n)
        self.save()

    # -- seen contexts --------------------------------------------------------------------
    def _load_seen(self) -> set[str]:
        if not self.seen_path.exists():
            self.seen_path.touch()
            fsync_dir(self.path)
            return set()
        data = self.seen_path.read_bytes()
        out: set[str] = set()
        lines = data.split(b"\n")
        torn = False
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                out.add(str(json.loads(line)))
            except (json.JSONDecodeError, UnicodeDecodeError):
                if i == len(lines) - 1:  # a torn last line (kill during the write): it is redone
                    torn = True
                    warnings.warn(f"{self.seen_path}: dropped a torn last line", RuntimeWarning, stacklevel=3)
                    with open(self.seen_path, "r+b") as fh:
                        fh.truncate(len(data) - len(line))
                        fh.flush()
                        os.fsync(fh.fileno())
                else:
                    raise RunDirMismatchError("run_dir", f"{self.seen_path}: line {i + 1} is not valid JSON") from None
        if not torn and data and not data.endswith(b"\n") and lines[-1].strip():
            with open(self.seen_path, "ab") as fh:  # a valid last line without its newline: complete it
                fh.write(b"\n")
                fh.flush()
                os.fsync(fh.fileno())
        return out

    def add_seen(self, contexts: Iterable[str]) -> None:
        """Durably record contexts whose pairs have been formed."""
        new = [c for c in dict.fromkeys(contexts) if c not in self.seen]
        if not new:
            return
        with open(self.seen_path, "a", encoding="utf-8") as fh:
            fh.write("".join(json.dumps(c, ensure_ascii=False) + "\n" for c in new))
            fh.flush()
            os.fsync(fh.fileno())
        self.seen.update(new)

    # -- adapters -------------------------------------------------------------------------
    def adapter_dir(self, round_index: int) -> Path:
        return self.adapters / f"round-{round_index:04d}"

    def rounds(self) -> list[dict[str, Any]]:
        """Metadata of the finished rounds (complete adapter directories), in order."""
        from ..l2d.adapters import ADAPTER_META

        if not self.adapters.is_dir():
            return []
        out = []
        for p in sorted(self.adapters.glob("round-[0-9][0-9][0-9][0-9]")):
            meta = p / ADAPTER_META
            if meta.is_file() and (p / "adapter_model.safetensors").is_file():
                out.append(json.loads(meta.read_text(encoding="utf-8")))
        return out

    @property
    def pairs(self) -> int:
        return sum(len(s) for s in self.stores.values())


class _MemoryStore:
    """The :class:`~instructmpc.finetune.PreferenceStore` interface without a file (run_dir=None)."""

    def __init__(self) -> None:
        self._pairs: list[PreferencePair] = []
        self._keys: set[str] = set()

    def append(self, pairs: Sequence[PreferencePair]) -> int:
        new = [p for p in pairs if p.key not in self._keys]
        self._keys.update(p.key for p in new)
        self._pairs.extend(new)
        return len(new)

    def pairs(self) -> list[PreferencePair]:
        return list(self._pairs)

    def __len__(self) -> int:
        return len(self._pairs)
