"""The whole harness: load the reader's model once, run each application's cases, write the outputs."""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ...errors import SuffixTruncatedWarning
from .config import RobustnessConfig
from .result import CaseResult

__all__ = ["run_robustness"]


def run_robustness(
    cfg: RobustnessConfig,
    out: str | os.PathLike[str] | None,
    *,
    backend: Any = None,
    log: Callable[[str], None] = lambda _: None,
) -> tuple[list[CaseResult], dict[str, Any]]:
    """Runs every application and case of ``cfg``; writes ``summary.csv``, ``episodes.csv``,
    ``run.json`` and ``ratios.png`` into ``out`` (``None``: nothing is written).

    Args:
        cfg: what to run.
        out: the output directory (created if missing; the files are replaced).
        backend: a scoring backend to use (default: the model ``cfg.model`` names, loaded once
            and shared by both applications).
        log: receives one line per finished case.

    Returns:
        The results (applications in ``cfg.apps`` order, cases in ``cfg.cases`` order) and the
        content of ``run.json``.
    """
    from ...l2d.backend import resolve_backend
    from .energy_run import run_energy
    from .report import write_outputs
    from .robot_run import run_robot

    t0 = time.perf_counter()
    load0 = time.perf_counter()
    if backend is None:
        backend = resolve_backend(cfg.model)
    info: dict[str, Any] = {
        "config": cfg.to_json(),
        "model_load_seconds": time.perf_counter() - load0,
        "gate": {"lam0": cfg.lam0, "step": "adaptive", "g0": "the first window's gradient bound (default)"},
    }
    info["max_suffix_tokens"] = getattr(backend, "max_suffix_tokens", None)
    results: list[CaseResult] = []
    runners = {"robot": run_robot, "energy": run_energy}
    with warnings.catch_warnings():
        # the long case exceeds the reader's suffix budget on purpose: it keeps the text's end
        # (where the report is), which the write-up states; one warning per text would drown the log
        warnings.simplefilter("ignore", SuffixTruncatedWarning)
        for app in cfg.apps:
            res, facts = runners[app](cfg, backend, log)
            results += res
            info[app] = facts
    info["seconds"] = time.perf_counter() - t0
    info["load_average"] = list(os.getloadavg())
    if out is not None:
        write_outputs(Path(out), results, info)
    return results, info
