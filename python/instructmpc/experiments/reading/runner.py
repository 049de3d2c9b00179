"""The reading benchmark's run: load each model once, read every application's held-out
contexts with each reader, then (bundled model) with the adapter of each committed DPO round.

Readers (:data:`BASE_READERS`): ``direct`` (the paper's template), ``direct+cal`` (contextual
calibration with the experiments' content-free contexts), ``channel`` and ``channel+cal``
(``scoring="channel"``). A calibrated reader is a view of its raw one
(:meth:`~instructmpc.l2d.LanguageToDistribution.with_calibration`): it shares the raw scores,
so no context is scored twice. ``round-N``: the direct reader with round ``N``'s LoRA adapter of
the committed run installed (what the loop read with after that round: calibration only applies
to the base model).
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...errors import InvalidArgumentError, ModelLoadError, check_int
from ..robot.config import CALIBRATION_CONTEXTS
from .benchmarks import APPS, AppBenchmark, ReadingModule, app_benchmark

__all__ = ["BASE_READERS", "BUNDLED", "ReadingConfig", "Readings", "model_label", "read_benchmarks", "run"]

#: The model name of the bundled SmolLM2-135M-Instruct in :attr:`ReadingConfig.models`.
BUNDLED = "bundled"
BASE_READERS: tuple[str, ...] = ("direct", "direct+cal", "channel", "channel+cal")

#: probabilities[(model label, app, reader)][module] -> (N, S)
Readings = dict[tuple[str, str, str], dict[str, NDArray[np.float64]]]


@dataclass(frozen=True)
class ReadingConfig:
    """Settings of the benchmark (defaults: the committed run but the second model, which
    ``make reading`` installs and passes).

    Attributes:
        models: ``"bundled"`` or paths of a ``.gguf`` file or a Hugging Face checkpoint directory.
        apps: applications to read (``"robot"``, ``"energy"``).
        channel_models: the models read by the channel readers (``None``: every model); the
            channel reader costs ``S`` times the direct one.
        rounds: also read after each committed DPO round (bundled model only: the adapters were
            trained on it).
        robot_adapters, energy_adapters: directories of the committed runs' ``round-NNNN`` adapters.
        limit: per application, ``limit`` calm and ``limit`` other contexts, evenly spaced
            (quick runs; :meth:`AppBenchmark.subset`); ``None``: all.
        batch_size: contexts per forward pass.
        threads: torch threads.
    """

    models: tuple[str, ...] = (BUNDLED,)
    apps: tuple[str, ...] = APPS
    channel_models: tuple[str, ...] | None = None
    rounds: bool = True
    robot_adapters: str = "results/robot/run/adapters"
    energy_adapters: str = "results/energy/loop/adapters"
    limit: int | None = None
    batch_size: int = 16
    threads: int = 1
    extra: dict[str, Any] = field(default_factory=dict)  # notes stored in run.json

    def __post_init__(self) -> None:
        if not self.models or len(set(self.models)) != len(self.models):
            raise InvalidArgumentError("models", f"needs distinct models, got {list(self.models)}")
        for m in self.models:
            if m != BUNDLED and not Path(m).expanduser().exists():
                raise ModelLoadError(m, "no such file or directory")
        if not self.apps or any(a not in APPS for a in self.apps) or len(set(self.apps)) != len(self.apps):
            raise InvalidArgumentError("apps", f"must be distinct names of {list(APPS)}, got {list(self.apps)}")
        if self.channel_models is not None and any(m not in self.models for m in self.channel_models):
            raise InvalidArgumentError("channel_models", f"must be among the models {list(self.models)}")
        if self.limit is not None:
            check_int("limit", self.limit, minimum=1)
        check_int("batch_size", self.batch_size, minimum=1)
        check_int("threads", self.threads, minimum=1)
        if self.rounds and BUNDLED in self.models:
            for app in self.apps:
                if not _round_dirs(self.adapters(app)):
                    raise InvalidArgumentError(f"{app}_adapters", f"no round-NNNN adapter under {self.adapters(app)}")

    def adapters(self, app: str) -> Path:
        return Path(self.robot_adapters if app == "robot" else self.energy_adapters)


def _round_dirs(root: Path) -> list[Path]:
    from ...l2d.adapters import ADAPTER_META

    return sorted(p for p in root.glob("round-*") if (p / ADAPTER_META).is_file()) if root.is_dir() else []


def model_label(model: str) -> str:
    """The model's name in the outputs: ``SmolLM2-135M-Instruct`` or the file's stem."""
    return "SmolLM2-135M-Instruct" if model == BUNDLED else Path(model).expanduser().stem


def bos_prefix(backend: Any) -> str:
    """The BOS token text if the model's tokenizer puts one before a text (Gemma: ``<bos>``),
    else ``""``: the backend tokenizes prompts without special tokens, so the task line must
    carry it; a model that expects it reads poorly without."""
    tok = backend.tokenizer
    ids = list(tok("a").input_ids)
    bos_id = getattr(tok, "bos_token_id", None)
    return str(tok.bos_token) if bos_id is not None and ids[:1] == [bos_id] else ""


def _module_l2d(module: ReadingModule, backend: Any, scoring: str, bos: str, batch_size: int) -> Any:
    from ...l2d import LanguageToDistribution

    traj = {n: np.zeros((1, 1)) for n in module.names}  # the trajectories do not enter the prompt
    kw: dict[str, Any] = {"batch_size": batch_size, "scoring": scoring}
    if scoring == "channel":
        kw["descriptions"] = dict(module.descriptions)
    return LanguageToDistribution(traj, bos + module.task, backend, **kw)


class _Clock:
    """Wall time of each part, in order."""

    def __init__(self, log: Callable[[str], None]) -> None:
        self.parts: list[dict[str, Any]] = []
        self.prompt_prefix: dict[str, str] = {}  # model label -> the text put before each task line
        self.log = log

    def timed(self, what: dict[str, Any], fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)``, its wall time recorded with the labels ``what``."""
        t0 = time.perf_counter()
        out = fn(*args)
        self.parts.append({**what, "seconds": round(time.perf_counter() - t0, 2)})
        self.log(" ".join(f"{k}={v}" for k, v in self.parts[-1].items()))
        return out


def _read(l2ds: dict[str, Any], bench: AppBenchmark) -> dict[str, NDArray[np.float64]]:
    return {m: np.asarray(l2d.probabilities(bench.texts)) for m, l2d in l2ds.items()}


def _load(model: str, config: ReadingConfig, clock: _Clock) -> Any:
    from ...l2d.hf import HFCausalLMBackend

    path = None if model == BUNDLED else model
    what = {"model": model_label(model), "part": "load"}
    load = functools.partial(HFCausalLMBackend, batch_size=config.batch_size, num_threads=config.threads)
    return clock.timed(what, load, path)


def read_benchmarks(
    config: ReadingConfig,
    benches: dict[str, AppBenchmark],
    clock: _Clock,
    backends: dict[str, Any] | None = None,
) -> Readings:
    """Every reader's probabilities on every benchmark, for each model of ``config``.

    ``backends`` maps a model name to an already loaded backend (tests pass the session's
    bundled model; it is never given an adapter: pass ``rounds=False`` with it).
    """
    out: Readings = {}
    for model in config.models:
        label = model_label(model)
        backend = (backends or {}).get(model) or _load(model, config, clock)
        bos = clock.prompt_prefix[label] = bos_prefix(backend)
        channel = config.channel_models is None or model in config.channel_models
        direct: dict[str, dict[str, Any]] = {}
        for app, bench in benches.items():
            for scoring in ("direct", "channel") if channel else ("direct",):
                raw = {m.name: _module_l2d(m, backend, scoring, bos, config.batch_size) for m in bench.modules}
                direct.setdefault(app, raw)
                what = {"model": label, "app": app, "reader": scoring, "contexts": len(bench.texts)}
                out[(label, app, scoring)] = clock.timed(what, _read, raw, bench)
                cal = {m: l2d.with_calibration(CALIBRATION_CONTEXTS) for m, l2d in raw.items()}
                what = {"model": label, "app": app, "reader": f"{scoring}+cal"}
                out[(label, app, f"{scoring}+cal")] = clock.timed(what, _read, cal, bench)
        if config.rounds and model == BUNDLED:
            _read_rounds(config, benches, direct, clock, label, out)
    return out


def _read_rounds(
    config: ReadingConfig,
    benches: dict[str, AppBenchmark],
    direct: dict[str, dict[str, Any]],
    clock: _Clock,
    label: str,
    out: Readings,
) -> None:
    """The direct readers of each application after each of its committed rounds (the base
    readers are all read before: an adapter changes the shared model)."""
    from ...l2d.adapters import install_adapter

    for app, bench in benches.items():
        for adapter in _round_dirs(config.adapters(app)):
            reader = f"round-{int(adapter.name.split('-')[1])}"
            install_adapter(list(direct[app].values()), adapter)
            out[(label, app, reader)] = clock.timed(
                {"model": label, "app": app, "reader": reader}, _read, direct[app], bench
            )


def run(
    config: ReadingConfig,
    out: str | os.PathLike[str],
    log: Callable[[str], None] | None = None,
    backends: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the benchmark and write ``out``: ``reading.csv``, ``families.csv``, ``reading.png``,
    ``probabilities.npz`` and ``run.json`` (configuration, wall time of every part, load average).

    Returns ``run.json``'s content.
    """
    from ...envs.robot import RobotTracking
    from ..robot.scenarios import build_factored_scenarios
    from .report import family_rows, plot, probability_arrays, reading_rows, write_csv

    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    # the direction module's descriptions are its library's (the committed robot run's history)
    lib = build_factored_scenarios(RobotTracking(T=240), k=10, episodes=200, seed=12345).direction_library
    benches = {app: app_benchmark(app, lib.descriptions).subset(config.limit) for app in config.apps}
    clock = _Clock(say)
    readings = read_benchmarks(config, benches, clock, backends)
    rows = reading_rows(readings, benches)
    write_csv(root / "reading.csv", rows)
    write_csv(root / "families.csv", family_rows(readings, benches))
    arrays: dict[str, Any] = probability_arrays(readings, benches)
    np.savez_compressed(root / "probabilities.npz", **arrays)
    plot(rows, root / "reading.png")
    info: dict[str, Any] = {
        "config": asdict(config),
        "models": {model_label(m): m for m in config.models},
        "contexts": {app: len(b.texts) for app, b in benches.items()},
        "parts": clock.parts,
        "prompt_prefix": clock.prompt_prefix,
        "seconds": round(time.perf_counter() - t0, 1),
        "load_average": [round(load0[0], 2), round(os.getloadavg()[0], 2)],
        "torch_threads": config.threads,
    }
    (root / "run.json").write_text(json.dumps(info, indent=1) + "\n")
    say(f"reading benchmark written to {root} in {info['seconds']:.0f} s")
    return info
