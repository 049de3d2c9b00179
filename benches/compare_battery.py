"""Battery MPC benchmark: one 24-step solve of instructmpc's BatteryMpc (Rust + Clarabel, QP
built once, data updated in place) vs Clarabel's own Python API (setup + solve per step) and
vs cvxpy re-solving a Parameter-ised problem (Clarabel backend); the two-stage scenario solve
(``solve_scenarios``, S = 12, h = 24) vs cvxpy re-solving the same problem with Parameters; plus
the 500-day closed loop without the language model. Everything is measured in the same run.

Run: ``python benches/compare_battery.py`` (``--scenarios`` for the scenario part only).
``main()`` prints the lines; ``benches/compare.py`` calls it. Goals: ``docs/performance.md``.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable

# One BLAS thread, as in benches/compare.py (set before numpy loads): the problems are tiny.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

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


def _best_of(
    fn: Callable[[tuple[float, np.ndarray, np.ndarray]], object],
    data: list,
    repeats: int = 5,
    clock: Callable[[], float] = time.perf_counter,
) -> float:
    """Median-of-repeats mean time per call (seconds of ``clock``) over ``data``."""
    fn(data[0])
    times = []
    for _ in range(repeats):
        t0 = clock()
        for d in data:
            fn(d)
        times.append((clock() - t0) / len(data))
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
    cons = [
        x[0] == soc,
        x[1:] == x[:-1] + ke * u + w + g - e,
        u >= 0,
        u <= 1,
        g >= 0,
        g <= gmax,
        e >= 0,
        x[1:] >= 0,
        x[1:] <= 1,
    ]
    obj = cp.Minimize(price @ (PMAX * DT * u) + price @ (CAP * g) + LAM * cp.sum(e) + RHO * cp.sum_squares(u))
    prob = cp.Problem(obj, cons)

    def solve(d: tuple[float, np.ndarray, np.ndarray]) -> float:
        soc.value, w.value, price.value = d[0], d[1], d[2]
        gmax.value = np.maximum(0.0, -d[1])
        return float(prob.solve(solver=cp.CLARABEL))

    return solve


S_SCEN = 12


def _scenario_instances(n: int, seed: int = 1) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` random (soc, w_scen (S, H), weights (S,), prices (H,)): scenarios spread around a
    random daily mean (sunny and cloudy ones), Dirichlet weights, the tariff from a random hour."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        soc = float(rng.uniform(0, 1))
        w = rng.normal(rng.uniform(-0.15, 0.1, (S_SCEN, 1)), 0.12, (S_SCEN, H))
        p = rng.dirichlet(np.ones(S_SCEN))
        prices = np.roll(TARIFF, -int(rng.integers(24)))
        out.append((soc, w, p, prices))
    return out


def cvxpy_scenario_solver() -> Callable:
    """cvxpy: the two-stage problem (per-scenario u, g, e, x; u[:, 0] shared) built once with
    Parameters (DPP: the weights enter as products p_s c_τ and sqrt(p_s), so every term is
    parameter-affine), re-solved per instance with Clarabel. Returns (expected cost, u0)."""
    import cvxpy as cp

    ke = PMAX * DT / CAP * ETA
    S = S_SCEN
    U, G, E, X = cp.Variable((S, H)), cp.Variable((S, H)), cp.Variable((S, H)), cp.Variable((S, H + 1))
    soc, W, gmax = cp.Parameter(), cp.Parameter((S, H)), cp.Parameter((S, H), nonneg=True)
    cu, cg, ce, sq = cp.Parameter((S, H)), cp.Parameter((S, H)), cp.Parameter((S, H)), cp.Parameter((S, H), nonneg=True)
    cons = [
        X[:, 0] == soc,
        X[:, 1:] == X[:, :-1] + ke * U + W + G - E,
        U >= 0,
        U <= 1,
        G >= 0,
        gmax >= G,
        E >= 0,
        X[:, 1:] >= 0,
        X[:, 1:] <= 1,
        U[1:, 0] == U[0, 0],
    ]
    obj = (
        cp.sum(cp.multiply(cu, U))
        + cp.sum(cp.multiply(cg, G))
        + cp.sum(cp.multiply(ce, E))
        + RHO * cp.sum_squares(cp.multiply(sq, U))
    )
    prob = cp.Problem(cp.Minimize(obj), cons)
    assert prob.is_dpp()

    def solve(d: tuple[float, np.ndarray, np.ndarray, np.ndarray]) -> tuple[float, float]:
        s, w, p, c = d
        p = p / p.sum()
        soc.value, W.value, gmax.value = s, w, np.maximum(0.0, -w)
        cu.value = np.outer(p, c * PMAX * DT)
        cg.value = np.outer(p, c * CAP)
        ce.value = np.outer(p, np.full(H, LAM))
        sq.value = np.outer(np.sqrt(p), np.ones(H))
        value = float(prob.solve(solver=cp.CLARABEL))
        solve.clarabel_seconds.append(float(prob.solver_stats.solve_time or 0.0))  # type: ignore[attr-defined]
        return value, float(U.value[0, 0])

    solve.clarabel_seconds = []  # type: ignore[attr-defined]
    return solve


def scenario_rows() -> list[str]:
    """Lines of the scenario benchmark (S = 12, h = 24): agreement, then ours vs cvxpy."""
    import instructmpc as im

    data = _scenario_instances(100)
    mpc = im.BatteryMpc(
        horizon=H, capacity_kwh=CAP, max_power_kw=PMAX, dt_h=DT, efficiency=ETA, spill_penalty=LAM, regularization=RHO
    )
    cv = cvxpy_scenario_solver()
    agree_cost, agree_u0 = 0.0, 0.0
    for d in data[:10]:
        plan = mpc.solve_scenarios(*d)
        ref, u0 = cv(d)
        agree_cost = max(agree_cost, abs(plan.cost - ref) / max(1.0, abs(ref)))
        agree_u0 = max(agree_u0, abs(plan.u0 - u0))
    iters = float(np.mean([mpc.solve_scenarios(*d).iterations for d in data]))
    ours = lambda d: mpc.solve_scenarios(*d)  # noqa: E731
    # Interleaved, wall clock and process CPU time (the latter is less sensitive to other load).
    t_ours, t_cvx = _best_of(ours, data), _best_of(cv, data[:30], repeats=3)
    c_ours, c_cvx = (
        _best_of(ours, data, clock=time.process_time),
        _best_of(cv, data[:30], repeats=3, clock=time.process_time),
    )
    inner = float(np.median(cv.clarabel_seconds))  # type: ignore[attr-defined]
    return [
        f"scenario same optimum as cvxpy: max |dJ| / max(1, |J|) = {agree_cost:.1e}, "
        f"max |du0| = {agree_u0:.1e} (10 instances)",
        f"scenario BatteryMpc.solve_scenarios S={S_SCEN} h={H}  wall {t_ours * 1e3:7.3f} ms  "
        f"cpu {c_ours * 1e3:7.3f} ms  ({iters:.1f} IPM iterations)",
        f"scenario cvxpy Parameters re-solve          wall {t_cvx * 1e3:7.3f} ms  cpu {c_cvx * 1e3:7.3f} ms  "
        f"ratio {t_cvx / t_ours:.1f}x wall, {c_cvx / c_ours:.1f}x cpu (goal >= 5x)",
        f"scenario   of which Clarabel's solve of cvxpy's (e, equality) form {inner * 1e3:7.3f} ms (median, wall)",
        f"scenario 500 days x 24 solves at that rate  {t_ours * 12000:8.2f} s   (control only, per method)",
    ]


def closed_loop_seconds(days: int = 500) -> tuple[float, int]:
    """Wall time per method (mean of classic ŵ = 0 and oracle) of the energy experiment's closed
    loop over ``days`` days: 24 MPC solves and 24 Rint plant steps per day; data building
    excluded; no LM. Returns ``(seconds, days)``."""
    from instructmpc.experiments.energy.config import EnergyConfig
    from instructmpc.experiments.energy.data import build_data
    from instructmpc.experiments.energy.runner import Experiment

    config = EnergyConfig(days=days)
    exp = Experiment(config, build_data(config))
    _, secs = exp.no_lm(show=False)
    return (secs["classic"] + secs["oracle"]) / 2, len(exp.days)


def main() -> None:
    import instructmpc as im

    if "--scenarios" in sys.argv[1:]:
        for line in scenario_rows():
            print("battery  " + line)
        return

    data = _instances(200)
    mpc = im.BatteryMpc(
        horizon=H, capacity_kwh=CAP, max_power_kw=PMAX, dt_h=DT, efficiency=ETA, spill_penalty=LAM, regularization=RHO
    )
    cl, cv = clarabel_python_solver(), cvxpy_parametric_solver()
    agree = max(
        max(abs(mpc.solve(*d).cost - cl(d)), abs(mpc.solve(*d).cost - cv(d))) / max(1.0, abs(cl(d))) for d in data[:10]
    )
    t_ours = _best_of(lambda d: mpc.solve(*d), data)
    t_cl = _best_of(cl, data)
    t_cvx = _best_of(cv, data[:50], repeats=3)
    print(f"battery  same optimum in all three: max |diff| / max(1, |J|) = {agree:.1e} (10 instances)")
    print(f"battery  BatteryMpc.solve h={H}           {t_ours * 1e3:8.3f} ms")
    print(f"battery  clarabel python setup+solve     {t_cl * 1e3:8.3f} ms   ratio {t_cl / t_ours:6.1f}x (goal >= 3x)")
    print(
        f"battery  cvxpy Parameters re-solve       {t_cvx * 1e3:8.3f} ms   ratio {t_cvx / t_ours:6.1f}x (goal >= 10x)"
    )
    for line in scenario_rows():
        print("battery  " + line)
    secs, days = closed_loop_seconds(500)
    per = f"per method, {days * 24} solves (goal <= 10 s)"
    print(f"battery  {days}-day closed loop, no LM        {secs:8.2f} s   {per}")


if __name__ == "__main__":
    main()
