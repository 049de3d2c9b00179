"""``instructmpc robot``: the command line of the robot experiment."""

from __future__ import annotations

import argparse
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from ...l2d.errors import InvalidArgumentError
from .config import RobotExperimentConfig

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from ...errors import require_extra

    # every mode scores or trains with transformers (a served model too: DPO trains a local
    # copy): without the llm extra, stop with one line naming it before anything is written
    require_extra("torch", "llm")
    from .live import run_live
    from .runner import RobotExperiment

    cfg = RobotExperimentConfig.quick() if args.quick else RobotExperimentConfig()
    over: dict[str, Any] = {}
    for name in ("episodes", "seed", "threshold", "model", "scenario_set", "repeats", "validation"):
        v = getattr(args, name)
        if v is not None:
            over[name] = v
    if args.dpo_rounds is not None:
        over["dpo_rounds"] = None if args.dpo_rounds < 0 else args.dpo_rounds
    if args.no_calibration:
        over["calibration"] = False
    if args.full:
        over["full"] = True
    cfg = replace(cfg, **over)
    default = (
        "results/robot-live"
        if args.live
        else ("results/robot-quick" if args.quick else ("results/robot-full" if args.full else "results/robot"))
    )
    out = Path(args.out if args.out else default)
    if args.overwrite and args.resume:
        raise InvalidArgumentError("overwrite", "--overwrite and --resume exclude each other")
    if args.overwrite and (out / "run").exists():
        shutil.rmtree(out / "run")
    exp = RobotExperiment(cfg, out, resume=args.resume or args.live, progress=not args.quiet)
    if args.live:
        run_live(exp, args.step_seconds)
        return 0
    t0 = time.perf_counter()
    summary = exp.run()
    print(
        f"Robot tracking, {cfg.episodes} episodes per method (seed {cfg.seed}); wall {time.perf_counter() - t0:.1f} s"
    )
    print(f"{'method':<22}{'episodes':>9}{'mean cost':>12}{'std':>10}")
    for r in summary["summary"]:
        print(f"{r['method']:<22}{r['episodes']:>9}{r['mean_cost']:>12.2f}{r['std_cost']:>10.2f}")
    for method, why in exp.state.get("unavailable", {}).items():
        print(f"{method:<22} not available: {why}")
    for sset, costs in exp.state.get("perfect_reader", {}).items():
        print(f"{'perfect_reader_' + sset:<22}{len(costs):>9}{sum(costs) / len(costs):>12.2f}")
    for stage, res in exp.state["heldout"].items():
        for fam, r in res.items():
            print(
                f"{stage:<22} {fam:<15} p(true)={r['p_true']:.3f} accuracy={r['accuracy']:.3f} "
                f"gust steps: p(true)={r['p_true_gust_steps']:.3f} accuracy={r['accuracy_gust_steps']:.3f}"
            )
    print(
        f"outputs in {out}/ (summary.csv, episodes.csv, heldout.csv, perfect_reader.csv, rounds.csv, trajectories.png)"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Adds the ``robot`` subcommand."""
    p = subparsers.add_parser("robot", help="robot-tracking experiment: classic, zero_shot, instructmpc (DPO), oracle")
    p.add_argument(
        "--out",
        default=None,
        help="output directory (default results/robot; results/robot-full with --full; "
        "results/robot-quick with --quick; results/robot-live with --live)",
    )
    p.add_argument(
        "--full",
        action="store_true",
        help="every method: also the affine heads instructmpc_ogd and instructmpc_ogd_adaptive "
        "(make demo runs the others)",
    )
    p.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    p.add_argument("--overwrite", action="store_true", help="discard a previous run in --out and start afresh")
    p.add_argument(
        "--quick", action="store_true", help="tiny run (2 episodes of 60 steps, 16-pair DPO round) for tests"
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="closed loop on one episode with contexts typed on stdin "
        "(its own run directory, default results/robot-live)",
    )
    p.add_argument("--step-seconds", type=float, default=0.5, help="live mode: seconds per control step")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--threshold", type=int, default=None, help="new pairs per DPO round (default 240)")
    p.add_argument("--dpo-rounds", type=int, default=None, help="maximum DPO rounds (default 3; -1: no limit)")
    p.add_argument(
        "--repeats", type=int, default=None,
        help="windows per text per episode that form pairs (default 0: a text forms pairs once; docs/loop.md)",
    )  # fmt: skip
    p.add_argument(
        "--validation", type=float, default=None,
        help="share of store texts each DPO round is validated on (default: none, the committed run's; docs/loop.md)",
    )  # fmt: skip
    p.add_argument(
        "--scenario-set",
        choices=("factored", "direction"),
        default=None,
        help="factored: direction x timing x strength (default); direction: the paper's set",
    )
    p.add_argument("--no-calibration", action="store_true", help="instructmpc without contextual calibration")
    p.add_argument(
        "--model",
        default=None,
        help="local Hugging Face checkpoint, .gguf, or a served model's URL "
        "(http://HOST:PORT/v1); default: the bundled SmolLM2-135M",
    )
    # one spelling for every command (energy has it too); the earlier one stays as a hidden alias
    p.add_argument("--quiet", action="store_true", dest="quiet", help="no progress bars")
    p.add_argument("--no-progress", action="store_true", dest="quiet", help=argparse.SUPPRESS)
    p.set_defaults(func=_run)
