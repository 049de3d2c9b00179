"""Throughput of L2D scoring and the time of one DPO round (``python benches/l2d_bench.py``).

Prints JSON: contexts/s cold (batched, and one at a time), cached, for the thread count in use,
and the time of a 240-pair DPO round (prompt-shared engine) plus the per-step time of trl's
``DPOTrainer`` on the same pairs. Numbers go to ``docs/performance.md``.

The DPO part trains on the direction module's pairs of the committed robot run
(``results/robot/run/pairs-direction.jsonl``; ``--pairs`` names another file). A pairs file that
is missing, or whose scenario names are not the robot's direction scenarios, stops the bench
with an error before anything is measured: ``--no-dpo`` times the scoring only.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

DEFAULT_PAIRS = "results/robot/run/pairs-direction.jsonl"
DPO_PAIRS = 240  # pairs of the timed round


def main() -> None:
    """Parses the command line, runs the measurements and prints them as one JSON object."""
    ap = argparse.ArgumentParser(description="L2D scoring throughput and DPO round time (bundled SmolLM2-135M).")
    ap.add_argument("--contexts", type=int, default=96, help="distinct robot contexts to score")
    ap.add_argument(
        "--pairs",
        default=DEFAULT_PAIRS,
        help=f"preference pairs (JSONL, direction scenarios) for the DPO part (default: {DEFAULT_PAIRS})",
    )
    ap.add_argument("--threads", default="auto", help="torch threads: an integer or 'auto'")
    ap.add_argument("--no-dpo", action="store_true", help="scoring only")
    ap.add_argument("--trl-steps", type=int, default=2, help="trl DPOTrainer steps to time (0: skip)")
    args = ap.parse_args()
    if args.contexts < 1:
        ap.error(f"--contexts must be >= 1, got {args.contexts}")

    from instructmpc.experiments.robot import application as R
    from instructmpc.finetune import DpoSettings, PreferencePair, PreferenceStore, dpo_round

    env = R.RobotTracking()
    lib = R.build_scenario_library(env, k=10, episodes=200, seed=12345)
    pairs: list[PreferencePair] = []
    if not args.no_dpo:  # checked before the model loads: a bench that cannot run says so at once
        if not os.path.isfile(args.pairs):
            ap.error(f"--pairs {args.pairs}: no such file (run from the repository root, or pass --no-dpo)")
        pairs = PreferenceStore(args.pairs).pairs()[:DPO_PAIRS]
        unknown = sorted({n for p in pairs for n in (p.chosen, p.rejected)} - set(lib.names))
        if not pairs or unknown:
            ap.error(
                f"--pairs {args.pairs}: "
                + (f"scenario names {unknown} are not the robot's {list(lib.names)}" if unknown else "holds no pairs")
            )

    import torch

    from instructmpc.l2d.core import LanguageToDistribution
    from instructmpc.l2d.hf import HFCausalLMBackend

    out: dict[str, object] = {"loadavg_1min": os.getloadavg()[0]}
    t0 = time.perf_counter()
    backend = HFCausalLMBackend(None, num_threads=args.threads if args.threads == "auto" else int(args.threads))
    out["model_load_s"] = time.perf_counter() - t0
    out["torch_threads"] = torch.get_num_threads()
    l2d = LanguageToDistribution(lib, R.ROBOT_TASK, model=backend, batch_size=16)
    rng = np.random.default_rng(42)
    gen = R.RobotContextGenerator()
    ctx: list[str] = []
    while len(ctx) < args.contexts:
        ep = env.episode(rng)
        ctx = list(dict.fromkeys(ctx + gen.contexts(ep, rng)))
    ctx = ctx[: args.contexts]
    l2d.probabilities(ctx[:4])  # warm-up (prefix KV)
    l2d.clear_cache()
    t0 = time.perf_counter()
    l2d.probabilities(ctx)
    out["cold_batched_ctx_per_s"] = len(ctx) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(5):
        l2d.probabilities(ctx)
    out["cached_ctx_per_s"] = 5 * len(ctx) / (time.perf_counter() - t0)
    l2d.clear_cache()
    t0 = time.perf_counter()
    singles = ctx[:16]
    for c in singles:
        l2d.probabilities([c])
    out["cold_one_at_a_time_ctx_per_s"] = len(singles) / (time.perf_counter() - t0)  # < 16 with --contexts < 16
    out["mean_suffix_tokens"] = float(np.mean([len(backend.encode(l2d.suffix(c))) for c in ctx]))
    out["prefix_tokens"] = len(backend.encode(l2d.prefix))
    if pairs:
        out["dpo_pairs_file"] = args.pairs
        m = dpo_round(l2d, pairs, DpoSettings())
        out["dpo_round_prompt_shared"] = {
            "pairs": m.pairs_used,
            "steps": m.steps,
            "seconds": m.seconds,
            "s_per_step": m.seconds / m.steps,
        }
        if args.trl_steps > 0:
            fresh = LanguageToDistribution(
                lib, R.ROBOT_TASK, model=HFCausalLMBackend(None, num_threads=torch.get_num_threads())
            )
            mt = dpo_round(fresh, pairs, DpoSettings(engine="trl", max_steps=args.trl_steps, batch_size=8))
            out["dpo_trl_8_pairs_per_step"] = {
                "steps": mt.steps,
                "seconds": mt.seconds,
                "s_per_step": mt.seconds / mt.steps,
            }
    out["loadavg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
