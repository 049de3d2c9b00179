"""Battery MPC benchmark: one 24-step solve of instructmpc's BatteryMpc (Rust + Clarabel, QP
built once, data updated in place) vs Clarabel's own Python API (setup + solve per step) and
vs cvxpy re-solving a Parameter-ised problem (Clarabel backend); plus the 500-day closed loop
without the language model. Run: ``python benches/compare_battery.py``. ``main()`` prints the
lines; ``benches/compare.py`` calls it.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

H = 24
TARIFF = np.array([0.247] * 8 + [0.65] * 2 + [1.105] * 2 + [0.65] * 2 + [1.105] * 5 + [0.65] * 5)
CAP, PMAX, DT, ETA, LAM, RHO = 20.0, 5.0, 1.0, 0.95, 0.01, 1e-3  # the experiment's controller


def _instances(n: int, seed: int = 0) -> list[tuple[float, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        soc = float(rng.uniform(0, 1))
        w = rng.normal(-0.05, 0.12, H)
        prices = np.roll(TARIFF, -int(rng.integers(24)))  # the Guangdong tariff from a random hour
        out.append((soc, w, prices))
    return out


def _best_of(fn: Callable[[tuple[float, np.ndarray, np.ndarray]], object], data: list, repeats: int = 5) -> float:
    """Median-of-repeats mean time per call (seconds) over ``data``."""
    fn(data[0])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for d in data:
            fn(d)
        times.append((time.perf_counter() - t0) / len(data))
    return float(np.median(times))


def clarabel_python_solver() -> Callable:
    """Clarabel's Python API: build P, q, A, b (scipy CSC) and the solver, then solve."""
    import clarabel
    import scipy.sparse as sp

    ke = PMAX * DT / CAP * ETA
    nv = 4 * H
    rows, cols, vals = [], [], []
    for t in range(H):
        u, g, e, x = 4 * t, 4 * t + 1, 4 * t + 2, 4 * t + 3
        rows += [t, t, t, t]
        cols += [u, g, e, x]
        vals += [-ke, -1.0, 1.0, 1.0]
        if t + 1 < H:
            rows.append(t + 1)
            cols.append(x)
            vals.append(-1.0)
        base = H + 7 * t
        for k, (c, v) in enumerate([(u, -1.0), (u, 1.0), (g, -1.0), (g, 1.0), (e, -1.0), (x, -1.0), (x, 1.0)]):
            rows.append(base + k)
            cols.append(c)
            vals.append(v)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False

    def solve(d: tuple[float, np.ndarray, np.ndarray]) -> float:
        soc, w, prices = d
        A = sp.csc_matrix((vals, (rows, cols)), shape=(8 * H, nv))
        P = sp.csc_matrix((np.full(H, 2 * RHO), (np.arange(0, nv, 4), np.arange(0, nv, 4))), shape=(nv, nv))
        q = np.zeros(nv)
        q[0::4] = prices * PMAX * DT
        q[1::4] = prices * CAP
        q[2::4] = LAM
        b = np.zeros(8 * H)
        b[:H] = w
        b[0] += soc
        ineq = np.tile([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], H)
        ineq[3::7] = np.maximum(0.0, -w)
        b[H:] = ineq
        s = clarabel.DefaultSolver(P, q, A, b, [clarabel.ZeroConeT(H), clarabel.NonnegativeConeT(7 * H)], settings)
        sol = s.solve()
        return float(sol.obj_val)

    return solve


def cvxpy_parametric_solver() -> Callable:
    """cvxpy: the problem built once with Parameters, re-solved per instance (Clarabel)."""
    import cvxpy as cp

    ke = PMAX * DT / CAP * ETA
    u, g, e, x = cp.Variable(H), cp.Variable(H), cp.Variable(H), cp.Variable(H + 1)
    soc, w, price, gmax = cp.Parameter(), cp.Parameter(H), cp.Parameter(H), cp.Parameter(H, nonneg=True)
    cons = [x[0] == soc, x[1:] == x[:-1] + ke * u + w + g - e, u >= 0, u <= 1, g >= 0, g <= gmax, e >= 0, x[1:] >= 0, x[1:] <= 1]
    obj = cp.Minimize(price @ (PMAX * DT * u) + price @ (CAP * g) + LAM * cp.sum(e) + RHO * cp.sum_squares(u))
    prob = cp.Problem(obj, cons)

    def solve(d: tuple[float, np.ndarray, np.ndarray]) -> float:
        soc.value, w.value, price.value = d[0], d[1], d[2]
        gmax.value = np.maximum(0.0, -d[1])
        return float(prob.solve(solver=cp.CLARABEL))

    return solve


def closed_loop_seconds(days: int = 500) -> tuple[float, int]:
    """Wall time per method (mean of classic ŵ = 0 and oracle) of the closed loop over ``days``
    days: 24 MPC solves and 24 Rint plant steps per day; data building excluded; no LM."""
    from instructmpc.experiments.energy import closed_loop_benchmark

    return closed_loop_benchmark(days)


def main() -> None:
    import instructmpc as im

    data = _instances(200)
    mpc = im.BatteryMpc(horizon=H, capacity_kwh=CAP, max_power_kw=PMAX, dt_h=DT, efficiency=ETA, spill_penalty=LAM, regularization=RHO)
    cl, cv = clarabel_python_solver(), cvxpy_parametric_solver()
    agree = max(max(abs(mpc.solve(*d).cost - cl(d)), abs(mpc.solve(*d).cost - cv(d))) / max(1.0, abs(cl(d))) for d in data[:10])
    t_ours = _best_of(lambda d: mpc.solve(*d), data)
    t_cl = _best_of(cl, data)
    t_cvx = _best_of(cv, data[:50], repeats=3)
    print(f"battery  same optimum in all three: max |diff| / max(1, |J|) = {agree:.1e} (10 instances)")
    print(f"battery  BatteryMpc.solve h={H}           {t_ours * 1e3:8.3f} ms")
    print(f"battery  clarabel python setup+solve     {t_cl * 1e3:8.3f} ms   ratio {t_cl / t_ours:6.1f}x (goal >= 3x)")
    print(f"battery  cvxpy Parameters re-solve       {t_cvx * 1e3:8.3f} ms   ratio {t_cvx / t_ours:6.1f}x (goal >= 10x)")
    try:
        secs, days = closed_loop_seconds(500)
        print(f"battery  {days}-day closed loop, no LM        {secs:8.2f} s   per method, {days * 24} solves (goal <= 10 s)")
    except ImportError as exc:  # the experiment module is not there yet
        print(f"battery  500-day closed loop: skipped ({exc})")


if __name__ == "__main__":
    main()
