"""Resuming a run directory without leaking: the episode that was not finished is taken back to
its start.

When a run stops in the middle of episode ``E`` (``loop.json`` says ``E`` episodes ended), the
store holds the pairs that episode formed so far, and a round may have been trained on them.
Replaying episode ``E`` with that round's adapter would score each context with a model that
already learnt from that very context's outcome. So on reopening, :func:`discard_unfinished`
takes the run back to where episode ``E`` started:

- its pairs (``episode >= E``) leave the stores;
- the rounds that counted any of them leave ``adapters/`` (a round records ``pairs_in_store``,
  the pairs in the store when it started, and every later round builds on it);
- the contexts it added to ``seen.jsonl`` are forgotten, so the replay forms the same pairs.

Nothing is deleted: the pairs, the seen contexts and the adapter directories are *moved* to
``run_dir/discarded/<time>-episode-NNNN/`` with a ``manifest.json``. The stores are rewritten
atomically (temporary file, fsync, rename, fsync of the folder) after the copies are on disk, so
a crash during the discard leaves the old files or the new ones and at worst a second copy in
another ``discarded/`` folder; the discard is redone on the next reopening.

Which rounds used the episode's pairs: pairs are appended in episode order, and all of episode
``E - 1``'s pairs are stored before ``E`` begins; so a round started before ``E`` saw at most
``P``, the number of pairs of the earlier episodes, and a round started during ``E`` (inline, or
in the background) that saw more than ``P`` pairs saw some of ``E``'s. No episode field is needed
in the round records (old records work as they are).

Which seen contexts ``E`` added: at every episode end :class:`~instructmpc.loop.rundir.RunDir`
records in ``loop.json`` the number of seen contexts and of pairs in each store
(``episode_start``); ``seen.jsonl`` is append-only, so its first ``seen`` entries are exactly the
contexts seen when ``E`` began. A run directory written before that record (or one whose record
does not match its stores) falls back to forgetting the contexts of the discarded pairs that no
kept pair has; a context ``E`` saw without forming a pair then stays seen, which changes nothing
in the replay (the same context, window and model give no pair again).

The gate's ``gate.npz`` and the head's ``head.npz`` are written at every episode end (and the
gate's at creation), so after a kill they already hold episode ``E``'s start state. (A *clean*
``close()`` in the middle of an episode saves the gate's state there: that episode is then ended
for the gate, ``docs/gate.md``.)

With inline training, replaying episode ``E`` from the state restored here reproduces what an
uninterrupted run would have done: the same pairs, the same rounds at the same steps.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .._durable import atomic_write, atomic_write_text, fsync_dir
from ..errors import InvalidArgumentError, UnfinishedEpisodeWarning, check_int
from ..finetune.pairs import PreferencePair
from ..finetune.store import PreferenceStore
from .affine_head import STATE_FILE as HEAD_FILE
from .gate import GATE_FILE
from .rundir import RunDir, _SeenFile

if TYPE_CHECKING:
    from ..l2d.core import LanguageToDistribution

__all__ = ["DISCARDED", "Discard", "base_weights", "discard_unfinished", "rollback"]

#: The folder of a run directory that holds what resumes set aside.
DISCARDED = "discarded"
_SEEN = "seen.jsonl"
_MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Discard:
    """What :func:`discard_unfinished` set aside.

    Attributes:
        episodes: the episodes kept; the next episode (the one replayed) has this index.
        pairs: ``{store file: pairs moved}`` (only stores that lost pairs).
        seen: seen contexts moved.
        rounds: the rounds whose adapter directories were moved, ascending.
        path: ``run_dir/discarded/<time>-episode-NNNN``, or ``None`` if nothing was moved.
        exact_seen: ``True`` if the seen contexts were cut where ``loop.json`` recorded the
            episode's start; ``False`` for the fallback by the discarded pairs' contexts.
    """

    episodes: int
    pairs: dict[str, int] = field(default_factory=dict)
    seen: int = 0
    rounds: tuple[int, ...] = ()
    path: Path | None = None
    exact_seen: bool = True

    @property
    def empty(self) -> bool:
        """Whether nothing was moved."""
        return self.path is None

    def describe(self) -> str:
        """One sentence: what was moved where."""
        if self.path is None:
            return "nothing to discard"
        rounds = f"round(s) {', '.join(map(str, self.rounds))}" if self.rounds else "no round"
        return (
            f"the run was taken back to the start of episode {self.episodes}: its {sum(self.pairs.values())} "
            f"pair(s), {self.seen} seen context(s) and {rounds} trained on them were moved to {self.path}"
        )


def discard_unfinished(run: RunDir, stores: Sequence[str], *, episodes: int | None = None) -> Discard:
    """Take ``run`` back to the start of episode ``episodes`` (module docstring).

    Call it after ``run.open_loop`` and before the stores and the seen contexts are opened.

    Args:
        run: the opened run directory.
        stores: the store files of the loop's modules (``pairs.jsonl``, or ``pairs-<module>.jsonl``).
        episodes: the episodes to keep (default: ``run.episodes``, the episodes ended, which
            takes back only the unfinished one). Fewer also takes back finished episodes and sets
            ``loop.json``'s counter (e.g. an application that ended an episode in the loop but
            did not record it); refused if ``gate.npz`` or ``head.npz`` hold a later state.

    Returns:
        the :class:`Discard`.

    Raises:
        InvalidArgumentError (``episodes``): more than the episodes ended, or fewer with a gate's
            or a head's state in ``run``.
        InvalidArgumentError (``path``): a store line that is not a pair (as when it is opened).
    """
    root = run.path
    ended = run.episodes
    checked = check_int("episodes", episodes, minimum=0, allow_none=True)
    keep_episodes = ended if checked is None else checked
    if keep_episodes > ended:
        raise InvalidArgumentError("episodes", f"{root} has {ended} episode(s) ended; cannot keep {keep_episodes}")
    if keep_episodes < ended:
        for f in (GATE_FILE, HEAD_FILE):
            if (root / f).exists():
                raise InvalidArgumentError(
                    "episodes",
                    f"{root / f} holds the state after episode {ended - 1}; episodes {keep_episodes}.. cannot be "
                    "taken back",
                )
    pairs = {f: _split_store(root / f, keep_episodes) for f in stores}
    before = sum(s.prefix for s in pairs.values())  # pairs a round started before the episode can have seen
    rounds = _rounds_after(run, before)
    seen_lines, seen_gone, exact = _split_seen(run, keep_episodes, pairs)
    moved_pairs = {f: len(s.gone) for f, s in pairs.items() if s.gone}
    if not (moved_pairs or rounds or seen_gone):
        _set_episodes(run, keep_episodes)
        return Discard(keep_episodes, exact_seen=exact)
    dest = _destination(root / DISCARDED, keep_episodes)
    out = Discard(keep_episodes, moved_pairs, len(seen_gone), tuple(r for r, _ in rounds), dest, exact)
    # 1. the copies (and what they are) on disk first: nothing is lost if a crash follows
    manifest = {
        "format": "instructmpc.discarded/1",
        "reason": f"the run stopped in episode {keep_episodes}; episode {keep_episodes} restarts from its start",
        "episodes_ended": ended,
        "episodes_kept": keep_episodes,
        "pairs": moved_pairs,
        "seen": len(seen_gone),
        "rounds": list(out.rounds),
        "seen_cut": "episode_start" if exact else "contexts of the discarded pairs",
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write_text(dest / _MANIFEST, json.dumps(manifest, indent=1))
    for f, s in pairs.items():
        if s.gone:
            _write_lines(dest / f, s.gone)
    if seen_gone:
        _write_lines(dest / _SEEN, seen_gone)
    if rounds:
        (dest / "adapters").mkdir()
        for _, d in reversed(rounds):  # the newest first: a crash in between leaves rounds 1..k
            os.replace(d, dest / "adapters" / d.name)
        fsync_dir(dest / "adapters")
        fsync_dir(run.adapters)
    fsync_dir(dest)
    fsync_dir(dest.parent)
    # 2. the kept state: seen contexts before the stores (the fallback cut reads the stores)
    if seen_gone:
        _write_lines(root / _SEEN, seen_lines)
    for f, s in pairs.items():
        if s.gone:
            _write_lines(root / f, s.kept)
    _set_episodes(run, keep_episodes)
    return out


def rollback(run_dir: str | os.PathLike[str], episodes: int) -> Discard:
    """For an application that records its own episodes and replays the ones it did not record:
    take the loop in ``run_dir`` back to the start of episode ``episodes`` when it has ended more
    (a kill between the loop's ``end_episode()`` and the application's record of that episode).
    Call it before the loop is built; the loop's own resume then finds nothing unfinished.

    Args:
        run_dir: the loop's run directory (nothing to do if it has no ``loop.json`` yet).
        episodes: the episodes the application recorded (>= 0).

    Returns:
        the :class:`Discard` (empty if the loop has not ended more than ``episodes``).

    Raises:
        InvalidArgumentError: as :func:`discard_unfinished` (a gate's or a head's state there).
    """
    n = check_int("episodes", episodes, minimum=0)
    assert n is not None  # not allow_none
    path = Path(run_dir)
    if not (path / "loop.json").is_file():
        return Discard(n)
    run = RunDir(path)
    run.meta = json.loads((path / "loop.json").read_text(encoding="utf-8"))  # no fingerprint: nothing is scored
    if run.episodes <= n:
        return Discard(run.episodes)
    return discard_unfinished(run, sorted(p.name for p in path.glob("pairs*.jsonl")), episodes=n)


def base_weights(l2ds: Iterable[LanguageToDistribution], *, served: bool, where: Path | None) -> None:
    """Make the L2D modules (sharing one backend) score with the base model again, after every
    round was discarded: a local model of this process drops its LoRA adapter (a new process has
    none); a served model's adapter is in the server, which this process cannot reset, so an
    :class:`~instructmpc.errors.UnfinishedEpisodeWarning` says so."""
    modules = list(l2ds)
    if not modules:
        return
    if served:
        warnings.warn(
            f"{where}: every DPO round was discarded, but the server may still score with the last one's "
            "adapter; restart it with the base model",
            UnfinishedEpisodeWarning,
            stacklevel=5,
        )
        return
    backend: Any = modules[0].backend
    model = getattr(backend, "model", None)
    if model is not None and hasattr(model, "peft_config") and callable(getattr(model, "unload", None)):
        backend.model = model.unload()  # a peft model: the base weights without the adapter
        backend.invalidate()
    for m in modules:
        m.clear_cache()


@dataclass
class _Split:
    """One store's lines, kept (``episode < E``) and gone, and the kept pairs' facts."""

    kept: list[bytes] = field(default_factory=list)
    gone: list[bytes] = field(default_factory=list)
    count: int = 0  # distinct kept pairs (what the store's length will be)
    prefix: int = 0  # distinct kept pairs before the first gone one
    kept_contexts: set[str] = field(default_factory=set)
    gone_contexts: set[str] = field(default_factory=set)


def _split_store(path: Path, episodes: int) -> _Split:
    """Sort one store's lines into kept and gone (a torn last line is repaired first, with the
    store's own warning)."""
    out = _Split()
    if not path.exists():
        return out
    PreferenceStore(path)  # repairs a torn or unterminated last line; raises on a bad line
    keys: set[str] = set()
    for line in path.read_bytes().splitlines(keepends=True):
        if not line.strip():
            continue
        pair = PreferencePair.from_json(json.loads(line))
        fresh = pair.key not in keys
        keys.add(pair.key)
        if pair.episode >= episodes:
            out.gone.append(line)
            out.gone_contexts.add(pair.context)
            continue
        out.kept.append(line)
        out.kept_contexts.add(pair.context)
        if fresh:
            out.count += 1
            if not out.gone:
                out.prefix += 1
    return out


def _rounds_after(run: RunDir, before: int) -> list[tuple[int, Path]]:
    """The complete rounds from the first one that counted more than ``before`` pairs on
    (each later round was trained from its adapter), as ``(round, directory)``."""
    from ..l2d.adapters import ADAPTER_META

    if not run.adapters.is_dir():
        return []
    done: list[tuple[int, Path, dict[str, Any]]] = []
    for d in sorted(run.adapters.glob("round-[0-9][0-9][0-9][0-9]")):
        meta = d / ADAPTER_META
        if meta.is_file() and (d / "adapter_model.safetensors").is_file():
            done.append((int(d.name[len("round-") :]), d, json.loads(meta.read_text(encoding="utf-8"))))
    for i, (_, _, record) in enumerate(done):
        counted = record.get("pairs_in_store")
        if not isinstance(counted, int) or counted > before:  # no count: it cannot be shown to be clean
            return [(r, d) for r, d, _ in done[i:]]
    return []


def _split_seen(run: RunDir, episodes: int, pairs: dict[str, _Split]) -> tuple[list[bytes], list[bytes], bool]:
    """``seen.jsonl``'s lines kept and gone, and whether the cut is the recorded episode start."""
    path = run.path / _SEEN
    if not path.exists():
        return [], [], True
    _SeenFile(path)  # repairs a torn or unterminated last line (its own warning)
    lines: list[tuple[bytes, str]] = []
    known: set[str] = set()
    for line in path.read_bytes().splitlines(keepends=True):
        if line.strip():
            context = str(json.loads(line))
            if context not in known:  # the file holds each context once; be safe
                known.add(context)
                lines.append((line, context))
    start = run.meta.get("episode_start")
    if (
        isinstance(start, dict)
        and start.get("episode") == episodes
        and isinstance(start.get("seen"), int)
        and 0 <= start["seen"] <= len(lines)
        and all(start.get("pairs", {}).get(f, 0) == s.count for f, s in pairs.items())
    ):
        cut = int(start["seen"])
        return [b for b, _ in lines[:cut]], [b for b, _ in lines[cut:]], True
    kept_contexts = set().union(*(s.kept_contexts for s in pairs.values()))
    drop = set().union(*(s.gone_contexts for s in pairs.values())) - kept_contexts
    return [b for b, c in lines if c not in drop], [b for b, c in lines if c in drop], False


def _set_episodes(run: RunDir, episodes: int) -> None:
    """``loop.json``'s counter at ``episodes`` (if it changes; a later start record goes)."""
    if run.episodes == episodes:
        return
    run.meta["episodes"] = episodes
    start = run.meta.get("episode_start")
    if isinstance(start, dict) and start.get("episode") != episodes:
        del run.meta["episode_start"]
    run.save()


def _destination(parent: Path, episodes: int) -> Path:
    """A new folder ``<parent>/<UTC time>-episode-NNNN`` (a suffix if that name is taken)."""
    stem = f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-episode-{episodes:04d}"
    parent.mkdir(parents=True, exist_ok=True)
    for i in range(1, 10_000):
        d = parent / (stem if i == 1 else f"{stem}-{i}")
        try:
            d.mkdir()
        except FileExistsError:
            continue
        return d
    raise InvalidArgumentError("run_dir", f"{parent}: no free name for {stem}")  # pragma: no cover


def _write_lines(path: Path, lines: Sequence[bytes]) -> None:
    """Replace ``path`` atomically with ``lines`` (each ending in a newline)."""
    data = b"".join(line if line.endswith(b"\n") else line + b"\n" for line in lines)
    atomic_write(path, lambda fh: fh.write(data))
