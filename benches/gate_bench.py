"""Cost per step of the trust gate (``python benches/gate_bench.py``), a benchmark, not a test.

On the robot plant (n = 4, horizon k = 10) with S random scenario trajectories, it times

- the gate alone: its ``forecast`` hook (scale the mean and the trajectories) and its ``observe``
  hook (extend the open windows, the delayed gradient from the Rust core, the step), per step, for
  both step rules;
- the gate inside ``im.InstructMPC``: ``act`` + ``observe`` with and without a gate, on a reader
  that answers from a table (no language model), the difference being the gate's share;
- one ``gate.npz`` write to disk (done at episode ends and at ``close()``, never per step).

Prints one JSON object (microseconds per step: the fastest block of 200 steps, since on a shared
machine the slower blocks time the other processes; the gate alone also gives the median); the
target is <= 50 µs per step for the gate alone.
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import instructmpc as im
from instructmpc.envs.robot import RobotTracking
from instructmpc.loop import Forecast, TrustGate
from instructmpc.loop.rundir import MemoryRunDir, RunDir
from instructmpc.loop.steps import StepRecord


class TableReader:
    """A scoring backend without a model: the context ``"c<i>"`` gets row ``i % rows`` of a fixed
    table of log-probabilities."""

    version = 0

    def __init__(self, logp: np.ndarray) -> None:
        self.logp = logp

    def score(self, prefix: str, suffixes: list[str], candidates: list[str]) -> np.ndarray:
        return np.stack([self.logp[int(re.search(r"c(\d+)", s).group(1)) % len(self.logp)] for s in suffixes])  # type: ignore[union-attr]


def gate_alone(mpc: im.LqMpc, W: np.ndarray, w: np.ndarray, p: np.ndarray, step: str, G: float) -> dict[str, float]:
    """µs per step of the gate's hooks, called as the loop calls them."""
    k, n = W.shape[1], W.shape[2]
    gate = TrustGate(0.8, step=step, grad_bound=G if step == "paper" else None)  # type: ignore[arg-type]
    gate.attach(mpc, object(), k, n)
    gate.resume(MemoryRunDir())
    names = tuple(f"s{i}" for i in range(len(W)))
    records = []
    for t in range(len(w)):
        f = Forecast(names, p[t], W, np.einsum("s,skn->kn", p[t], W), t, f"c{t}")
        records.append(StepRecord(t, f"c{t}", f, {"": p[t]}, {"": W}, W, None))
    # per block of steps the mean, and of the blocks the fastest: on a shared machine the slower
    # blocks measure the other processes
    T, block = len(w), 200
    fc, obs = [], []
    for b0 in range(0, T - block + 1, block):
        t_fc = t_obs = 0.0
        for t in range(b0, b0 + block):
            t0 = time.perf_counter()
            gate.forecast(records[t], records[t].forecast)
            t1 = time.perf_counter()
            gate.observe(w[t], [], 0)
            t2 = time.perf_counter()
            t_fc += t1 - t0
            t_obs += t2 - t1
        fc.append(1e6 * t_fc / block)
        obs.append(1e6 * t_obs / block)
    tot = np.add(fc, obs)
    return {"forecast_us": min(fc), "observe_us": min(obs), "total_us": float(tot.min()),
            "total_us_median": float(np.median(tot)), "updates": float(gate.stats["updates"]),
            "final_lambda": float(gate.lam[0])}  # fmt: skip


def in_the_loop(env: RobotTracking, mpc: im.LqMpc, W: np.ndarray, w: np.ndarray, logp: np.ndarray) -> dict[str, float]:
    """µs per step of ``act`` + ``observe`` without and with a gate (contexts scored beforehand:
    the cache is warm), the two loops run block by block in turn so that both see the same load."""
    lib = im.ScenarioLibrary.from_dict({f"s{i}": W[i] for i in range(len(W))})
    contexts = [f"c{t}" for t in range(len(w))]
    loops = []
    for gate in (None, TrustGate(0.8)):
        l2d = im.LanguageToDistribution(lib, "Wind forecast for the robot", TableReader(logp))
        loop = im.InstructMPC(mpc, l2d, None, learning=False, gate=gate)
        loop.prefetch(contexts)
        loops.append([loop, np.zeros(mpc.state_dim), float("inf")])
    block = 200
    for b0 in range(0, len(w) - block + 1, block):
        for entry in loops:
            loop, x, best = entry
            t0 = time.perf_counter()
            for t in range(b0, b0 + block):
                u = loop.act(x, contexts[t])
                x = env.A @ x + env.B @ u + w[t]
                loop.observe(w[t])
            entry[1], entry[2] = x, min(best, 1e6 * (time.perf_counter() - t0) / block)
    plain, gated = loops[0][2], loops[1][2]
    return {"without_gate": plain, "with_gate": gated, "difference": gated - plain}


def save_once(mpc: im.LqMpc, W: np.ndarray) -> float:
    """µs of one atomic ``gate.npz`` write with k − 1 pending steps."""
    gate = TrustGate(0.8)
    gate.attach(mpc, object(), W.shape[1], W.shape[2])
    with tempfile.TemporaryDirectory() as d:
        gate.resume(RunDir(Path(d)))
        names = tuple(f"s{i}" for i in range(len(W)))
        for t in range(W.shape[1] - 1):
            f = Forecast(names, np.full(len(W), 1 / len(W)), W, W.mean(0), t, "c")
            gate.forecast(StepRecord(t, "c", f, {}, {}, W, None), f)
            gate.observe(np.zeros(W.shape[2]), [], 0)
        reps = 20
        t0 = time.perf_counter()
        for _ in range(reps):
            gate.close(True)
        return 1e6 * (time.perf_counter() - t0) / reps


def main() -> None:
    """Parses the command line, runs the measurements and prints them as one JSON object."""
    ap = argparse.ArgumentParser(description="Cost per step of the trust gate on the robot plant (k = 10).")
    ap.add_argument("--steps", type=int, default=4000, help="steps timed")
    ap.add_argument("--scenarios", type=int, default=16, help="scenario trajectories S")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.steps < 20 or args.scenarios < 1:
        ap.error("--steps must be >= 20 and --scenarios >= 1")
    env = RobotTracking()
    k = 10
    mpc = im.LqMpc(env.A, env.B, env.Q, env.R, horizon=k)
    rng = np.random.default_rng(args.seed)
    W = rng.normal(scale=0.05, size=(args.scenarios, k, 4))
    w = rng.normal(scale=0.05, size=(args.steps, 4))
    logp = np.log(rng.dirichlet(np.ones(args.scenarios), size=64))
    p = np.exp(logp[np.arange(args.steps) % 64])
    gate_alone(mpc, W, w[:400], p[:400], "adaptive", 1.0)  # warm-up (imports, first calls)
    out: dict[str, Any] = {"plant": "robot", "n": 4, "k": k, "scenarios": args.scenarios, "steps": args.steps}
    for step in ("adaptive", "paper"):
        out[f"gate_{step}"] = gate_alone(mpc, W, w, p, step, 1.0)
    out["loop_step_us"] = in_the_loop(env, mpc, W, w, logp)
    out["gate_npz_write_us"] = save_once(mpc, W)
    out["target_us_per_step"] = 50.0
    out["meets_target"] = bool(out["gate_adaptive"]["total_us"] <= 50.0 and out["gate_paper"]["total_us"] <= 50.0)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
