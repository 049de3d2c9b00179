"""Python-level benchmarks of the control core against the obvious alternatives, measured in
the same run: ``solve_dare`` vs ``scipy.linalg.solve_discrete_are`` (4x4 robot system), one
robot episode through ``LqMpc.rollout`` vs a numpy loop with the same precomputed gains, and
``rollout_batch`` of 1,000 episodes on 2 threads vs 1. Then the battery benchmarks of
``benches/compare_battery.py`` when present.

Run: ``python benches/compare.py`` (or ``make bench``). Prints medians and ratios; the goals
(``docs/performance.md``) are >= 30x (DARE), >= 200x (rollout) and >= 1.7x (2 threads vs 1).
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

# One BLAS thread: the problems are tiny, and OpenBLAS's spinning worker threads only slow
# scipy down on a shared 2-core machine (16 ms instead of ~0.4 ms per 4x4 DARE seen here).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import scipy.linalg

import instructmpc as im
from instructmpc.control import perfect_predictions
from instructmpc.envs.robot import RobotTracking


def median_time(fn: Callable[[], object], *, min_total: float = 0.4, repeats: int = 7) -> float:
    """Median over ``repeats`` rounds of the mean time of one call (seconds); each round runs
    enough calls to last ~min_total / repeats seconds so timer resolution does not matter."""
    fn()
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-7)
    calls = max(1, int(min_total / repeats / once))
    rounds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        rounds.append((time.perf_counter() - t0) / calls)
    return float(np.median(rounds))


def numpy_rollout(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    P: np.ndarray,
    K: np.ndarray,
    G: np.ndarray,
    x0: np.ndarray,
    w: np.ndarray,
    w_hat: np.ndarray,
) -> float:
    """The reference closed loop in numpy: u_t = -K x_t - sum_j G_j w_hat[t, j] with the
    horizon shrinking at the end, gains precomputed (G stacked as m x k n)."""
    T, k, n = w_hat.shape
    x = x0.copy()
    total = 0.0
    for t in range(T):
        h = min(k, T - t)
        u = -K @ x - G[:, : h * n] @ w_hat[t, :h].reshape(-1)
        total += x @ Q @ x + u @ R @ u
        x = A @ x + B @ u + w[t]
    return float(total + x @ P @ x)


def fmt(seconds: float) -> str:
    return f"{seconds * 1e6:10.1f} us" if seconds < 1e-3 else f"{seconds * 1e3:10.3f} ms"


def control_core() -> list[tuple[str, float, float, float, float]]:
    """Rows (name, ours, reference, ratio, goal)."""
    env = RobotTracking()
    A, B, Q, R = env.A, env.B, env.Q, env.R
    rows = []

    t_ours = median_time(lambda: im.solve_dare(A, B, Q, R))
    t_ref = median_time(lambda: scipy.linalg.solve_discrete_are(A, B, Q, R))
    rows.append(("solve_dare 4x4 vs scipy solve_discrete_are", t_ours, t_ref, t_ref / t_ours, 30.0))

    k = 10
    mpc = im.LqMpc(A, B, Q, R, horizon=k)
    rng = np.random.default_rng(0)
    ep = env.episode(rng)
    w = ep.w
    w_hat = perfect_predictions(w, k) + rng.normal(0, 0.5, (env.T, k, 4))
    x0 = env.x0()
    G = np.concatenate(list(mpc.gains), axis=1)  # (m, k n)
    ref_cost = numpy_rollout(A, B, Q, R, mpc.P, mpc.K, G, x0, w, w_hat)
    ours_cost = mpc.rollout(x0, w, w_hat).total_cost
    if not np.isclose(ref_cost, ours_cost, rtol=1e-9):
        raise SystemExit(f"rollout disagrees with the numpy loop: {ours_cost} vs {ref_cost}")
    t_ours = median_time(lambda: mpc.rollout(x0, w, w_hat))
    t_ref = median_time(lambda: numpy_rollout(A, B, Q, R, mpc.P, mpc.K, G, x0, w, w_hat), min_total=1.0)
    rows.append((f"rollout T={env.T} k={k} vs numpy loop", t_ours, t_ref, t_ref / t_ours, 200.0))

    E = 1000
    W = np.stack([env.episode(rng).w for _ in range(E)])
    W_hat = np.stack([perfect_predictions(W[e], k) for e in range(E)]) + rng.normal(0, 0.5, (E, env.T, k, 4))
    X0 = np.zeros((E, 4))
    t2 = median_time(lambda: mpc.rollout_batch(X0, W, W_hat, threads=2), min_total=1.5)
    t1 = median_time(lambda: mpc.rollout_batch(X0, W, W_hat, threads=1), min_total=1.5)
    rows.append((f"rollout_batch {E} episodes, 2 threads vs 1", t2, t1, t1 / t2, 1.7))
    return rows


def main() -> None:
    print("Control core (instructmpc vs reference, medians):")
    for name, ours, ref, ratio, goal in control_core():
        flag = "ok" if ratio >= goal else "BELOW GOAL"
        print(f"  {name:<46} ours {fmt(ours)}  ref {fmt(ref)}  {ratio:8.1f}x  (goal >= {goal:g}x, {flag})")
    battery = Path(__file__).with_name("compare_battery.py")
    if battery.exists():
        spec = importlib.util.spec_from_file_location("compare_battery", battery)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["compare_battery"] = module
        spec.loader.exec_module(module)
        print()
        module.main()


if __name__ == "__main__":
    main()
