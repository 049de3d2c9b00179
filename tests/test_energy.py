"""The energy application: Rint plant bookkeeping and physics, tariff, data, contexts, the
closed loop (no language model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from instructmpc.envs.energy import EVENTS, RintBattery, RintParams, Tariff, event_profile, sample_load
from instructmpc.errors import InvalidParameterError


def _random_steps(rng: np.random.Generator, n: int):
    for _ in range(n):
        yield (float(rng.choice([0.0, 1.0, rng.uniform()])), float(rng.choice([0.0, 1.0, rng.uniform()])),
               float(rng.uniform(0, 0.4)), float(rng.uniform(0, 14)), float(rng.uniform(0, 12)), float(rng.uniform(0.2, 1.2)))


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
        assert math.isclose(f.cost, price * (f.grid_charge + f.grid_serve + f.grid_deficit), rel_tol=1e-12, abs_tol=1e-15)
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


@pytest.fixture(scope="module")
def runner():
    pytest.importorskip("pvlib")
    pytest.importorskip("pvanalytics")
    from instructmpc.experiments.energy import EnergyConfig, _Runner

    return _Runner(EnergyConfig(days=30, seed=0))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore:.*dayofyear")
def test_data_is_the_real_golden_record(runner) -> None:
    d = runner.data
    assert d.pv.shape == (1096, 24) and d.dates[0] == "2011-01-01" and d.dates[-1] == "2013-12-31"
    assert len(set(d.test_days.tolist())) == 30 and not set(d.test_days.tolist()) & set(d.history.tolist())
    assert np.all(d.pv >= 0) and np.all(d.pv[:, :4] == 0)  # no PV at night
    summer, winter = d.pv[170:200].sum(1).mean(), d.pv[0:30].sum(1).mean()
    assert 20 < winter < summer < 80  # kWh/day of 10 kWp in Golden
    assert 0.3 < np.mean([w == "sunny" for w in d.weather]) < 0.7


def test_contexts_and_scenarios(runner) -> None:
    from instructmpc.experiments.contexts_energy import HELD_OUT_FAMILIES, SCENARIO_NAMES

    d = runner.data
    fams = {c.family for c in d.contexts.values()}
    assert fams & HELD_OUT_FAMILIES and fams - HELD_OUT_FAMILIES
    for day, c in d.contexts.items():
        assert c.event == d.events[day] and c.true_weather == d.weather[day] and c.text.endswith(".")
    traj, prior = runner.lib.for_day(int(d.test_days[0]))
    assert traj.shape == (len(SCENARIO_NAMES), 48) and prior.shape == (48,)
    i_sun, i_over = SCENARIO_NAMES.index("sunny normal"), SCENARIO_NAMES.index("rainy normal")
    assert traj[i_sun, 10:14].sum() > traj[i_over, 10:14].sum()  # more midday PV when sunny
    i_tr = SCENARIO_NAMES.index("sunny training")
    assert np.all(traj[i_tr, 15:17] < traj[i_sun, 15:17] - 0.15)  # +4 kWh = 0.2 SoC at 20 kWh


def test_closed_loop_ordering_and_no_fallbacks(runner) -> None:
    """Over 30 days: oracle < classic (w_hat = 0), energy balance holds, no solver fallback."""
    days = [int(d) for d in runner.data.test_days]
    cost = {}
    for m in ("classic", "oracle"):
        res = [runner.run(d, runner.predictions(m, d)) for d in days]
        assert sum(r.fallbacks for r in res) == 0
        assert max(r.max_balance_residual for r in res) < 1e-9
        cost[m] = sum(r.cost for r in res)
    assert cost["oracle"] < 0.9 * cost["classic"], cost


def test_cli_quick_run_without_lm(tmp_path) -> None:
    pytest.importorskip("pvlib")
    import csv

    from instructmpc.cli import main

    assert main(["energy", "--days", "3", "--no-lm", "--quiet", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert [r["method"] for r in rows] == ["classic", "prior", "oracle"]
    assert set(rows[0]) == {"method", "days", "total_cost", "reduction_pct"} and rows[0]["reduction_pct"] == "0.0"
    assert (tmp_path / "daily_costs.csv").exists() and (tmp_path / "daily_costs.png").exists()
