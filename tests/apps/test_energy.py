"""The energy application: Rint plant bookkeeping and physics, tariff, data, contexts, the
closed loop (no language model)."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest

from instructmpc.envs.energy import EVENTS, RintBattery, RintParams, Tariff, event_profile, sample_load
from instructmpc.errors import InvalidParameterError
from tests.helpers.deps import require


def _random_steps(rng: np.random.Generator, n: int):
    for _ in range(n):
        yield (
            float(rng.choice([0.0, 1.0, rng.uniform()])),
            float(rng.choice([0.0, 1.0, rng.uniform()])),
            float(rng.uniform(0, 0.4)),
            float(rng.uniform(0, 14)),
            float(rng.uniform(0, 12)),
            float(rng.uniform(0.2, 1.2)),
        )


def test_energy_bookkeeping_balances() -> None:
    """flows in - flows out = stored energy change + losses, every step, incl. full/empty/limits."""
    plant = RintBattery()
    rng = np.random.default_rng(0)
    hit = {"spill": 0, "deficit": 0, "full": 0, "empty": 0}
    for soc, u, g, pv, load, price in _random_steps(rng, 3000):
        x, f = plant.step(soc, u, g, pv, load, price)
        assert 0.0 <= x <= 1.0
        assert abs(f.balance_residual()) < 1e-9, f
        assert math.isclose(f.stored, (x - soc) * plant.params.capacity_kwh, abs_tol=1e-12)
        assert min(f.grid_charge, f.grid_serve, f.grid_deficit, f.spill, f.loss) >= 0
        assert f.grid_charge <= u * plant.params.max_grid_charge_kw + 1e-12
        assert f.grid_serve <= max(0.0, load - pv) + 1e-12
        assert math.isclose(
            f.cost, price * (f.grid_charge + f.grid_serve + f.grid_deficit), rel_tol=1e-12, abs_tol=1e-15
        )
        hit["spill"] += f.spill > 1e-6
        hit["deficit"] += f.grid_deficit > 1e-6
        hit["full"] += x == 1.0
        hit["empty"] += x == 0.0
    assert all(v > 20 for v in hit.values()), hit


def test_loss_is_r_i_squared() -> None:
    """Independent check of one sub-step: constant power P, quadratic for I by hand."""
    prm = RintParams(substeps=1)
    plant = RintBattery(prm)
    x0, pv = 0.4, 6.0
    x, f = plant.step(x0, 0.0, 0.0, pv, 0.0, 1.0)
    v, r = prm.ocv(x0), prm.resistance(x0)
    i = (-v + math.sqrt(v * v + 4 * r * pv * 1000)) / (2 * r)
    assert math.isclose(f.loss, r * i * i / 1000, rel_tol=1e-9)
    assert math.isclose(x - x0, v * i / 1000 / prm.capacity_kwh, rel_tol=1e-9)


def test_efficiency_depends_on_soc_and_rate() -> None:
    prm = RintParams()
    assert prm.efficiency(0.5, 2.0) > prm.efficiency(0.5, 5.0) > prm.efficiency(0.5, 10.0)
    assert prm.efficiency(0.05, 5.0) < prm.efficiency(0.5, 5.0) < prm.efficiency(0.95, 5.0)
    assert prm.efficiency(0.5, -8.0) < prm.efficiency(0.5, -2.0) < 1.0
    assert 0.9 < prm.efficiency(0.5, 5.0) < 0.99  # the controller's constant eta = 0.95 is nominal


def test_empty_battery_buys_the_deficit_from_the_grid() -> None:
    plant = RintBattery()
    x, f = plant.step(0.0, 0.0, 0.0, 0.0, 3.0, 1.1)
    assert x == 0.0 and math.isclose(f.grid_deficit, 3.0) and math.isclose(f.cost, 3.3)
    x, f = plant.step(1.0, 1.0, 0.0, 5.0, 0.0, 0.3)  # full: grid charging curtailed, PV spilled
    assert x == 1.0 and f.grid_charge == 0.0 and math.isclose(f.spill, 5.0)


def test_plant_rejects_bad_soc_and_params() -> None:
    with pytest.raises(InvalidParameterError, match="soc"):
        RintBattery().step(1.5, 0, 0, 0, 0, 1)
    with pytest.raises(InvalidParameterError, match="capacity_kwh"):
        RintParams(capacity_kwh=0.0)
    with pytest.raises(ValueError, match="flat"):
        Tariff(flat=float("nan"))


def test_guangdong_tariff() -> None:
    t = Tariff(flat=1.0)
    p = t.hourly()
    assert p.shape == (24,)
    assert np.all(p[0:8] == 0.38) and np.all(p[[10, 11, 14, 15, 16, 17, 18]] == 1.7)
    assert np.all(p[[8, 9, 12, 13, 19, 20, 21, 22, 23]] == 1.0)


def test_load_model() -> None:
    rng = np.random.default_rng(1)
    base = np.stack([sample_load(rng, "normal") for _ in range(4000)])
    assert base.min() >= 0.5 and base.max() <= 2.5 and abs(base.mean() - 1.5) < 0.01
    for e in EVENTS:
        assert np.all(sample_load(rng, e) - event_profile(e) >= 0.5 - 1e-12)
    assert event_profile("training")[15:17].tolist() == [4.0, 4.0] and event_profile("training").sum() == 8.0


# --------------------------------------------------------------------------------------------
# Data, chronological scenarios, controllers (no language model)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exp():
    require("pvlib")
    require("pvanalytics")
    from instructmpc.experiments.energy import EnergyConfig, Experiment, build_data

    cfg = EnergyConfig(days=30, seed=0)
    return Experiment(cfg, build_data(cfg))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_data_is_the_real_golden_record(exp) -> None:
    d = exp.data
    assert d.pv.shape == (1096, 24) and d.dates[0] == "2011-01-01" and d.dates[-1] == "2013-12-31"
    days = d.test_days.tolist()
    assert len(set(days)) == 30 and days == sorted(days) and days[0] >= exp.config.burn_in_days and days[-1] <= 1094
    assert np.all(d.pv >= 0) and np.all(d.pv[:, :4] == 0)  # no PV at night
    summer, winter = d.pv[170:200].sum(1).mean(), d.pv[0:30].sum(1).mean()
    assert 20 < winter < summer < 80  # kWh/day of 10 kWp in Golden
    assert 0.3 < np.mean([w == "sunny" for w in d.weather]) < 0.7


def test_contexts_use_training_families_only(exp) -> None:
    from instructmpc.experiments.energy.contexts import HELD_OUT_FAMILIES, TRAIN_FAMILIES, all_texts

    d = exp.data
    assert {c.family for c in d.contexts.values()} <= set(TRAIN_FAMILIES)
    for day, c in d.contexts.items():
        assert c.event == d.events[day] and c.true_weather == d.weather[day] and c.text.endswith(".")
    held = {t[0] for t in all_texts(sorted(HELD_OUT_FAMILIES))}
    assert len(held) == 2 * 3 * 4 * 7 and not held & {c.text for c in d.contexts.values()}


def test_scenario_shapes_and_physics(exp) -> None:
    from instructmpc.experiments.energy.contexts import SCENARIO_NAMES

    day = int(exp.data.test_days[5])
    traj, prior = exp.scenarios.joint_day(day)
    assert traj.shape == (len(SCENARIO_NAMES), 48) and prior.shape == (48,)
    i_sun, i_rain = SCENARIO_NAMES.index("sunny normal"), SCENARIO_NAMES.index("rainy normal")
    assert traj[i_sun, 10:14].sum() > traj[i_rain, 10:14].sum()  # more midday PV when sunny
    i_tr = SCENARIO_NAMES.index("sunny training")
    assert np.all(traj[i_tr, 15:17] < traj[i_sun, 15:17] - 0.15)  # +4 kWh = 0.2 SoC at 20 kWh
    # the loop's modules recombine into the joint trajectories: baseline + sum(module - baseline)
    m = exp.scenarios.module_day(day)
    joint = (m["weather"][:, None] + m["event"][None] - m["baseline"]).reshape(12, 48)
    np.testing.assert_allclose(joint, traj, atol=1e-12)
    st = exp.scenarios.step_trajectories(day, 7)
    assert st["weather"].shape == (3, 24, 1) and st["event"].shape == (4, 24, 1) and st["baseline"].shape == (24, 1)
    np.testing.assert_array_equal(st["weather"][:, :, 0], m["weather"][:, 7:31])


def test_scenarios_of_day_d_use_no_data_of_days_from_d_on(exp) -> None:
    """Perturb every day >= d (PV, load, weather class, event); day d's scenarios must not move,
    and an earlier day's perturbation must move them (so the check can fail)."""
    from instructmpc.experiments.energy import ChronoScenarios

    rng = np.random.default_rng(3)
    for d in [int(x) for x in exp.data.test_days[[0, 7, 29]]]:
        ref = ChronoScenarios(exp.data, exp.config)
        base = {k: v.copy() for k, v in ref.module_day(d).items()}
        per = exp.data.copy()
        per.pv[d:] = rng.uniform(0, 9, per.pv[d:].shape)
        per.load[d:] = rng.uniform(0, 9, per.load[d:].shape)
        per.weather[d:] = [str(rng.choice(["sunny", "cloudy", "rainy"])) for _ in range(len(per.weather) - d)]
        per.events[d:] = [
            str(rng.choice(["normal", "deadline", "training", "event"])) for _ in range(len(per.events) - d)
        ]
        after = ChronoScenarios(per, exp.config).module_day(d)
        for k in base:
            np.testing.assert_array_equal(after[k], base[k])
        assert ChronoScenarios(per, exp.config).day(d).newest_day == d - 1
        past = exp.data.copy()
        past.pv[d - 1] += 5.0
        past.load[d - 1] += 1.0
        moved = ChronoScenarios(past, exp.config).module_day(d)
        assert not np.allclose(moved["baseline"], base["baseline"])


def _forecast(W: np.ndarray, p: np.ndarray, t: int):
    from instructmpc.loop import Forecast

    Wt = W[:, t : t + 24, None]
    return Forecast(tuple(f"s{i}" for i in range(len(W))), p, Wt, np.einsum("s,skn->kn", p, Wt), t, "")


def test_scenario_controller_equals_a_direct_solve_scenarios_call(exp) -> None:
    from instructmpc.experiments.energy import make_mpc

    day = int(exp.data.test_days[3])
    W, _ = exp.scenarios.joint_day(day)
    p = np.random.default_rng(1).dirichlet(np.ones(12))
    ctrl = exp.controller("scenario")
    direct = make_mpc(exp.config)
    prices48 = np.r_[exp.config.tariff.hourly(), exp.config.tariff.hourly()]
    for t, x in ((0, 0.5), (9, 0.2), (17, 0.9), (23, 0.0)):
        u = ctrl.act(np.array([x]), _forecast(W, p, t))
        plan = direct.solve_scenarios(x, W[:, t : t + 24], p, prices48[t : t + 24])
        assert u.shape == (2,)
        assert u[0] == pytest.approx(plan.u0, abs=1e-9)
        assert u[1] == pytest.approx(float(np.asarray(plan.weights) @ np.asarray(plan.grid_serve)[:, 0]), abs=1e-9)
    ce = exp.controller("ce")
    u = ce.act(np.array([0.4]), _forecast(W, p, 5))
    plan = direct.solve(0.4, p @ W[:, 5:29], prices48[5:29])
    assert u[0] == pytest.approx(plan.u[0], abs=1e-9) and u[1] == pytest.approx(plan.grid_serve[0], abs=1e-9)


def test_one_hot_scenario_controller_equals_certainty_equivalent(exp) -> None:
    """With p = 1 on one scenario the two-stage problem is the single-scenario QP."""
    i = 4
    day = int(exp.data.test_days[i])
    W, _ = exp.scenarios.joint_day(day)
    p = exp.reference_probabilities("reader_true", i)
    a = exp.run_fixed(day, exp.controller("ce"), W, p)
    b = exp.run_fixed(day, exp.controller("scenario"), W, p)
    assert a.cost == pytest.approx(b.cost, rel=1e-6, abs=1e-6)


def test_no_lm_ordering_and_no_fallbacks(exp) -> None:
    """Over 30 days: oracle < classic (w_hat = 0), energy balance holds, no solver fallback."""
    res, _ = exp.no_lm(show=False)
    for m, r in res.items():
        assert sum(x.fallbacks for x in r) == 0, m
        assert max(x.max_balance_residual for x in r) < 1e-9
    cost = {m: sum(x.cost for x in r) for m, r in res.items()}
    assert cost["oracle"] < 0.9 * cost["classic"], cost


# --------------------------------------------------------------------------------------------
# CLI: outputs, overwrite, stale files
# --------------------------------------------------------------------------------------------
def test_cli_no_lm_refuses_overwrite_and_leaves_no_stale_files(tmp_path) -> None:
    require("pvlib")
    import csv

    from instructmpc.cli import main

    out = tmp_path / "run"
    assert main(["energy", "--days", "3", "--no-lm", "--quiet", "--references", "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    assert [r["method"] for r in rows] == ["classic", "prior", "oracle"]
    assert list(rows[0]) == ["method", "days", "total_cost", "reduction_pct"] and rows[0]["reduction_pct"] == "0.0"
    for f in ("daily_costs.csv", "daily_costs.png", "cumulative_savings.png", "run.json", "references.csv"):
        assert (out / f).exists(), f
    refs = {
        r["reference"]: float(r["total_cost"])
        for r in csv.DictReader((out / "references.csv").read_text().splitlines())
    }
    assert refs["reader_true_ce"] == pytest.approx(refs["reader_true_scenario"], rel=1e-6)
    # an earlier LM run's files, then a --no-lm run into the same directory
    (out / "lm_days.jsonl").write_text("{}\n")
    (out / "loop").mkdir()
    (out / "probabilities.npz").write_bytes(b"old")
    assert main(["energy", "--days", "3", "--no-lm", "--quiet", "--out", str(out)]) == 2  # refuses
    assert (out / "lm_days.jsonl").exists()
    assert main(["energy", "--days", "3", "--no-lm", "--quiet", "--overwrite", "--out", str(out)]) == 0
    for f in ("lm_days.jsonl", "loop", "probabilities.npz", "references.csv"):
        assert not (out / f).exists(), f
    assert main(["energy", "--days", "4", "--no-lm", "--quiet", "--resume", "--out", str(out)]) == 2  # other config
    assert not list(out.glob(".*tmp*")) and not list(out.glob("*.tmp*"))  # atomic writes leave no temporaries


# --------------------------------------------------------------------------------------------
# Language-model rows on the closed loop (the real bundled model, tiny runs)
# --------------------------------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.model
def test_learning_loop_pairs_do_not_depend_on_the_controller() -> None:
    """Why one learning loop serves both instructmpc rows: a CE learning loop and a scenario
    learning loop form exactly the same pairs (the pairs depend on context, probabilities and
    the revealed PV/load, not on the battery's actions)."""
    require("pvlib")
    from instructmpc.experiments.energy import EnergyConfig, Experiment, build_data

    cfg = EnergyConfig(days=4, seed=2, dpo_threshold=10_000)
    ex = Experiment(cfg, build_data(cfg))
    joint = ex.make_l2d()
    stored = []
    costs = []
    for kind in ("ce", "scenario"):
        ctrl = ex.controller(kind)
        loop = ex.learning_loop(joint, None, ctrl)
        costs.append([ex.loop_day(loop, d, ctrl, learn=True).cost for d in ex.days])
        stored.append(
            {m: [(p.context, p.chosen, p.rejected, p.t) for p in ps] for m, ps in loop.stored_pairs().items()}
        )
        assert loop.rounds_done == 0 and loop.episodes == len(ex.days)
    assert stored[0] == stored[1] and sum(len(v) for v in stored[0].values()) > 0
    assert costs[0] != costs[1]  # the controllers did act differently
    # each module's pairs rank its own component: weather pairs name weather classes only
    assert {c for c, *_ in [(p[1],) for p in stored[0]["weather"]]} <= {"sunny", "cloudy", "rainy"}


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.model
@pytest.mark.slow
def test_cli_tiny_lm_run_is_killed_and_resumed(tmp_path) -> None:
    """A real child process runs the LM experiment and is SIGKILLed once the closed-loop pass
    has finished some days; --resume keeps those days verbatim and completes the run."""
    require("pvlib")
    import csv
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from instructmpc.cli import main

    out = tmp_path / "run"
    args = ["energy", "--days", "6", "--dpo-threshold", "8", "--dpo-steps", "2", "--quiet", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "instructmpc", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "PYTHONWARNINGS": "ignore"})  # fmt: skip
    journal = out / "lm_days.jsonl"
    t0 = time.time()
    try:
        while time.time() - t0 < 600:
            lines = journal.read_text().splitlines() if journal.exists() else []
            if sum('"closed_loop"' in ln for ln in lines) >= 3 or proc.poll() is not None:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the child finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = [ln for ln in journal.read_bytes().split(b"\n") if ln.strip()]
    kept = []
    for ln in before:
        with contextlib.suppress(json.JSONDecodeError):  # a line torn by the kill is dropped on resume
            kept.append(json.loads(ln))
    assert sum(k["phase"] == "closed_loop" for k in kept) >= 3
    assert main(args) == 2  # an existing run is not overwritten
    assert main([*args, "--resume"]) == 0
    after = [json.loads(ln) for ln in journal.read_text().splitlines() if ln.strip()]
    assert after[: len(kept)] == kept  # finished days kept as they were
    assert sorted((d["phase"], d["index"]) for d in after) == sorted(
        (p, i) for p in ("zero_shot", "closed_loop") for i in range(6)
    )
    rows = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    assert [r["method"] for r in rows] == [
        "classic", "prior", "zero_shot", "zero_shot_gated", "instructmpc", "instructmpc_gated", "zero_shot_scenario",
        "zero_shot_scenario_gated", "instructmpc_scenario", "instructmpc_scenario_gated", "oracle",
    ]  # fmt: skip
    run = json.loads((out / "run.json").read_text())
    assert run["resumed"] and run["lm"]["rounds_done"] >= 1 and sum(run["fallbacks"].values()) == 0
    # rows of one pass share the model: before the first round instructmpc_scenario == zero_shot_scenario
    first = after[[(d["phase"], d["index"]) for d in after].index(("closed_loop", 0))]
    zs0 = after[[(d["phase"], d["index"]) for d in after].index(("zero_shot", 0))]
    assert first["rounds"] == 0
    assert first["results"]["instructmpc_scenario"]["cost"] == pytest.approx(
        zs0["results"]["zero_shot_scenario"]["cost"]
    )
    assert first["results"]["instructmpc"]["cost"] == pytest.approx(zs0["results"]["zero_shot"]["cost"])
    # a gate starts at λ = 1 (the forecast as it is): on the first day of a pass a gated row is its
    # ungated row, and the gates' states were saved per row
    for row in ("zero_shot", "zero_shot_scenario"):
        assert zs0["results"][f"{row}_gated"]["cost"] == pytest.approx(zs0["results"][row]["cost"], rel=1e-6)
    assert sorted(p.name for p in (out / "gates").glob("*.npz")) == [
        "instructmpc_gated.npz", "instructmpc_scenario_gated.npz",
        "zero_shot_gated.npz", "zero_shot_scenario_gated.npz",
    ]  # fmt: skip
    assert set(run["lm"]["gates"]["zero_shot_gated"]) == {"baseline", "weather", "event"}
    assert (out / "loop" / "adapters").is_dir() and (out / "probabilities.npz").exists()
