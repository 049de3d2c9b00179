"""The robot experiment's gated rows and its adaptive head (real model, the quick run), and the
``full`` switch: checked against closed-form rollouts, the gate's definition and the regret bound."""

from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import pytest

from instructmpc import LqMpc
from instructmpc.errors import InvalidArgumentError


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):  # type: ignore[no-untyped-def]
    """The quick experiment with every method (``full=True``), run once."""
    from instructmpc.experiments.robot import RobotExperiment, RobotExperimentConfig

    cfg = RobotExperimentConfig.quick(full=True)
    exp = RobotExperiment(cfg, tmp_path_factory.mktemp("robot-gated"), progress=False, log=lambda m: None)
    summary = exp.run()
    return exp, summary


def _probs(exp, method: str, e: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    with np.load(exp.episode_path(method, e)) as z:
        return np.array(z["probs"])


@pytest.mark.model
@pytest.mark.slow
def test_gated_rows_read_the_same_probabilities_as_the_rows_they_gate(quick_run) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.experiments.robot import METHODS

    exp, summary = quick_run
    assert [r["method"] for r in summary["summary"]] == list(METHODS)
    for e in range(exp.config.episodes):
        # the gate changes the forecast's scale, never the probabilities it was read from
        np.testing.assert_allclose(_probs(exp, "zero_shot_gated", e), _probs(exp, "zero_shot_calibrated", e), atol=1e-9)
        np.testing.assert_allclose(_probs(exp, "instructmpc_gated", e), _probs(exp, "instructmpc", e), atol=1e-9)
    for m in ("zero_shot_gated", "instructmpc_gated"):
        lam = exp.state[m]["lambda_after_episode"]
        assert len(lam) == exp.config.max_warmup_episodes + exp.config.episodes
        assert all(0.0 <= v <= 1.0 for v in lam)


@pytest.mark.model
@pytest.mark.slow
def test_a_gated_shadow_scales_the_forecast_and_its_cost_is_the_rollout_of_it(quick_run) -> None:  # type: ignore[no-untyped-def]
    """One more episode with a fresh gate: the shadow's forecast is λ_t · the loop's (one λ in
    [0, 1], λ_0 = the start value) and its cost is the Rust rollout with those predictions."""
    import instructmpc as im
    from instructmpc.experiments.robot.gated import GatedShadow

    exp, _ = quick_run
    ep, ctx = exp.episode(5, warmup=True)
    l2d = exp.l2d("calibrated")
    loop = im.InstructMPC(exp.mpc, l2d, None, learning=False, episode_length=len(ctx))
    shadow = GatedShadow(exp, "test_gated", l2d)
    res = exp.run_episode(loop, ep, ctx, shadow=shadow.loop)
    assert res.shadow is not None and res.w_hat is not None and res.shadow.w_hat is not None
    scale = []
    for t in range(len(ctx)):
        m, g = res.w_hat[t].ravel(), res.shadow.w_hat[t].ravel()
        c = float(m @ g / (m @ m)) if m @ m > 0 else 0.0
        np.testing.assert_allclose(g, c * m, atol=1e-12)
        scale.append(c)
    assert scale[0] == pytest.approx(exp.config.gate_lam0)
    assert min(scale) >= -1e-12 and max(scale) <= 1 + 1e-12
    assert max(scale) - min(scale) > 1e-6  # it learned during the episode
    env = exp.env
    r = LqMpc(env.A, env.B, env.Q, env.R, horizon=exp.config.horizon).rollout(env.x0(), ep.w, res.shadow.w_hat)
    assert res.shadow.cost == pytest.approx(r.total_cost, rel=1e-9)


@pytest.mark.model
@pytest.mark.slow
def test_adaptive_head_regret_stays_under_its_bound_and_its_gradients_are_the_applied_ones(quick_run) -> None:  # type: ignore[no-untyped-def]
    exp, _ = quick_run
    with open(exp.out / "ogd_regret.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    steps = {r["step"] for r in rows}
    assert steps == {"paper", "adaptive"}
    grid = {s: [int(r["T"]) for r in rows if r["step"] == s] for s in steps}
    assert grid["paper"] == grid["adaptive"]
    for r in rows:
        assert float(r["regret"]) <= float(r["bound"])
    checks = exp.state["ogd_adaptive"]["regret"]
    # the gradients recomputed at the predictions played add up to the head's own accumulator
    assert checks["adaptive_accumulator_rel_err"] < 1e-9
    assert checks["identity_max_rel_err"] < 1e-9
    assert checks["g0"] == pytest.approx(checks["grad_bound_history"])


@pytest.mark.model
def test_heads_are_reported_unavailable_on_a_model_without_hidden_states(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.experiments.robot import RobotExperiment, RobotExperimentConfig
    from instructmpc.experiments.robot.ogd import heads_unavailable
    from instructmpc.l2d.reference import PerfectReader

    exp = RobotExperiment(RobotExperimentConfig.quick(), tmp_path, progress=False, log=lambda m: None)
    exp._l2d["raw"] = exp.make_l2d(calibrated=False, backend=PerfectReader({}))
    why = heads_unavailable(exp)
    assert why is not None and "PerfectReader" in why and "hidden states" in why


def test_demo_config_leaves_out_the_heads_and_bad_gate_settings_are_typed_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.experiments.robot import HEADS, METHODS, RobotExperiment, RobotExperimentConfig

    cfg = RobotExperimentConfig()
    assert not cfg.full and not RobotExperimentConfig.quick().full
    exp = RobotExperiment(cfg, tmp_path, progress=False)
    assert exp.methods == tuple(m for m in METHODS if m not in HEADS)
    assert set(HEADS) == {"instructmpc_ogd", "instructmpc_ogd_adaptive"}
    for field, value in (("gate_lam0", 1.5), ("gate_lam0", -0.1), ("gate_step", "fast")):
        with pytest.raises(InvalidArgumentError) as info:
            replace(cfg, **{field: value})
        assert info.value.argument == field
