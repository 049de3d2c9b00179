"""``instructmpc robustness``: the harness's command line."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

__all__ = ["register"]

_OUTPUTS = ("summary.csv", "episodes.csv", "run.json", "ratios.png")


def _names(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(s.strip() for s in text.split(",") if s.strip())


def _run(args: argparse.Namespace) -> int:
    from ...errors import OutputDirError, require_extra
    from .config import RobustnessConfig

    over: dict[str, Any] = {}
    for name in ("robot_warmup", "robot_eval", "robot_T", "energy_warmup", "energy_eval", "lam0", "seed", "model"):
        if getattr(args, name) is not None:
            over[name] = getattr(args, name)
    for name in ("apps", "cases"):
        if getattr(args, name) is not None:
            over[name] = _names(getattr(args, name))
    cfg = replace(RobustnessConfig.quick() if args.quick else RobustnessConfig(), **over)  # validates
    out = Path(args.out if args.out else ("results/robustness-quick" if args.quick else "results/robustness"))
    present = [n for n in _OUTPUTS if (out / n).exists()]
    if present and not args.overwrite:
        raise OutputDirError("out", f"{out} already holds a run ({', '.join(present)}); pass --overwrite")
    require_extra("torch", "llm")  # the reader scores with transformers
    from .runner import run_robustness

    t0 = time.perf_counter()
    log = (lambda _: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    results, _ = run_robustness(cfg, out, log=log)
    print(f"robustness: {len(results)} cases in {time.perf_counter() - t0:.0f} s; outputs in {out}/")
    print(f"{'app':<8}{'case':<15}{'ungated/classic':>17}{'gated/classic':>15}{'lambda_end':>12}")
    for r in results:
        c = r.mean_cost("classic")
        ratios = f"{r.mean_cost('ungated') / c:>17.4f}{r.mean_cost('gated') / c:>15.4f}"
        print(f"{r.app:<8}{r.case:<15}{ratios}{r.lam_end:>12.3f}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Adds the ``robustness`` subcommand."""
    p = subparsers.add_parser(
        "robustness", help="bad text (uninformative, wrong, hostile, ...): classic vs the un-gated and gated loop"
    )
    p.add_argument("--out", default=None, help="output directory (default results/robustness; -quick with --quick)")
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier run in --out")
    p.add_argument(
        "--quick", action="store_true", help="test size: robot 1 + 1 episodes of 60 steps, energy 2 + 2 days"
    )
    p.add_argument("--apps", default=None, help="comma-separated, out of robot,energy (default both)")
    p.add_argument("--cases", default=None, help="comma-separated cases (default all eight)")
    p.add_argument("--robot-warmup", type=int, default=None, help="robot warm-up episodes (default 4)")
    p.add_argument("--robot-eval", type=int, default=None, help="robot evaluation episodes (default 4)")
    p.add_argument("--robot-T", dest="robot_T", type=int, default=None, help="steps per robot episode (default 240)")
    p.add_argument("--energy-warmup", type=int, default=None, help="energy warm-up days (default 30)")
    p.add_argument("--energy-eval", type=int, default=None, help="energy evaluation days (default 30)")
    p.add_argument("--lam0", type=float, default=None, help="the gate's start value λ_0 (default 1)")
    p.add_argument("--seed", type=int, default=None, help="the robot experiment's seed (default 0)")
    p.add_argument("--model", default=None, help="local checkpoint (default: the bundled SmolLM2-135M)")
    p.add_argument("--quiet", action="store_true", dest="quiet", help="no per-case lines on stderr")
    p.add_argument("--no-progress", action="store_true", dest="quiet", help=argparse.SUPPRESS)  # every command's alias
    p.set_defaults(func=_run)
