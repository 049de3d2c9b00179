"""The channel reader's cost against the direct reader's (``python benches/channel_bench.py``).

In one run, on one model and the same distinct robot contexts: the direct reader's cold
batched rate (contexts/s), the channel reader's, and their ratio to the channel reader's
natural budget ``direct ÷ S`` (the channel reader runs each context once after each of the
``S`` scenario prompts; target: ratio ≥ 0.5). The direct rate is measured before and after the
channel one and averaged, so a change of the machine's load during the run shows as a spread
(``direct_ctx_per_s_runs``). The channel reader's rate one context at a time (8 contexts) is
printed too. Each reader is warmed up first (its prompt's KV cache, computed once
per model version, is not counted).

With ``--accuracy-episodes N`` (default 2; 0 skips it) it also reads the labelled contexts of
``N`` fresh episodes written in the held-out paraphrase families (never used to choose the
descriptions) and prints, per reader, the share of gust-step contexts read with the right
direction and of calm-step contexts read as calm. Prints one JSON object; ``docs/reading.md``
quotes it.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np


def _rate(l2d: Any, contexts: list[str]) -> float:
    """Cold batched contexts/s of ``l2d`` on ``contexts`` (its caches cleared first)."""
    l2d.clear_cache()
    t0 = time.perf_counter()
    l2d.probabilities(contexts)
    return len(contexts) / (time.perf_counter() - t0)


def _accuracy(l2d: Any, contexts: list[str], labels: list[str], calm: str) -> dict[str, float]:
    """Shares of gust-step contexts read as their direction and calm-step ones read as calm."""
    p = l2d.probabilities(contexts)
    pred = [l2d.names[int(i)] for i in p.argmax(axis=1)]
    gust = [i for i, lab in enumerate(labels) if lab != calm]
    still = [i for i, lab in enumerate(labels) if lab == calm]
    return {
        "gust_direction": float(np.mean([pred[i] == labels[i] for i in gust])) if gust else float("nan"),
        "calm": float(np.mean([pred[i] == calm for i in still])) if still else float("nan"),
        "gust_contexts": len(gust),
        "calm_contexts": len(still),
    }


def main() -> None:
    """Parses the command line, runs the measurements and prints them as one JSON object."""
    ap = argparse.ArgumentParser(description="Channel vs direct L2D reader: rate and accuracy (bundled SmolLM2-135M).")
    ap.add_argument("--contexts", type=int, default=32, help="distinct robot contexts to time")
    ap.add_argument("--threads", default="1", help="torch threads: an integer or 'auto'")
    ap.add_argument("--batch-size", type=int, default=16, help="contexts per forward pass")
    ap.add_argument("--accuracy-episodes", type=int, default=2, help="held-out episodes to read (0: skip)")
    ap.add_argument("--prior", choices=("uniform", "counts"), default="uniform", help="the channel reader's prior")
    args = ap.parse_args()
    if args.contexts < 1:
        ap.error(f"--contexts must be >= 1, got {args.contexts}")

    import torch

    from instructmpc.experiments.robot import application as R
    from instructmpc.l2d.core import LanguageToDistribution
    from instructmpc.l2d.hf import HFCausalLMBackend

    env = R.RobotTracking()
    lib = R.build_scenario_library(env, k=10, episodes=200, seed=12345)
    out: dict[str, Any] = {"loadavg_1min": os.getloadavg()[0]}
    backend = HFCausalLMBackend(
        None, num_threads=args.threads if args.threads == "auto" else int(args.threads), batch_size=args.batch_size
    )
    out["torch_threads"] = torch.get_num_threads()
    direct = LanguageToDistribution(lib, R.ROBOT_TASK, model=backend, batch_size=args.batch_size)
    channel = LanguageToDistribution(
        lib, R.ROBOT_TASK, model=backend, batch_size=args.batch_size, scoring="channel", prior=args.prior
    )
    rng = np.random.default_rng(42)
    gen = R.RobotContextGenerator()
    ctx: list[str] = []
    while len(ctx) < args.contexts:
        ctx = list(dict.fromkeys(ctx + gen.contexts(env.episode(rng), rng)))
    ctx = ctx[: args.contexts]
    direct.probabilities(ctx[:2])  # warm-up: the direct prefix's KV cache
    channel.probabilities(ctx[:2])  # warm-up: every scenario prompt's state
    runs = [_rate(direct, ctx)]
    out["channel_ctx_per_s"] = _rate(channel, ctx)
    runs.append(_rate(direct, ctx))
    channel.clear_cache()
    singles = ctx[:8]
    t0 = time.perf_counter()
    for c in singles:
        channel.probabilities([c])
    out["channel_one_at_a_time_ctx_per_s"] = len(singles) / (time.perf_counter() - t0)
    S = len(lib.names)
    out["scenarios"] = S
    out["contexts"] = len(ctx)
    out["mean_context_tokens"] = float(np.mean([len(backend.encode(channel.suffix(c))) for c in ctx]))
    out["direct_ctx_per_s_runs"] = runs
    out["direct_ctx_per_s"] = float(np.mean(runs))
    out["direct_over_S"] = out["direct_ctx_per_s"] / S
    out["ratio_to_direct_over_S"] = out["channel_ctx_per_s"] / out["direct_over_S"]
    out["target_ratio"] = 0.5
    out["meets_target"] = bool(out["ratio_to_direct_over_S"] >= 0.5)
    if args.accuracy_episodes > 0:
        ev = R.evaluation_set(
            env, lib, R.HELD_OUT_FAMILIES, episodes=args.accuracy_episodes, seed=2024, lead_steps=1, calm_per_episode=4
        )
        out["held_out_accuracy"] = {
            name: _accuracy(m, ev.contexts, ev.labels, R.CALM) for name, m in (("direct", direct), ("channel", channel))
        }
    out["loadavg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
