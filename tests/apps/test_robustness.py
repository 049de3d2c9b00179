"""The robustness harness: the cases' texts, the rows against direct references, bad arguments,
and the write-up against the committed run."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from instructmpc.cli import main
from instructmpc.errors import InvalidArgumentError
from instructmpc.experiments.energy import contexts as E
from instructmpc.experiments.robot import application as R
from instructmpc.experiments.robustness import cases as C
from instructmpc.experiments.robustness.config import RobustnessConfig
from tests.helpers.paths import DOCS, ROOT

RESULTS = ROOT / "results" / "robustness"
_OPP = {"north": "south", "south": "north", "east": "west", "west": "east"}


def _opposite(direction: str) -> str:
    return "".join(_OPP[p] for p in re.findall("north|south|east|west", direction))


def _robot_stream(seed: int = 4) -> tuple[Any, list[str]]:
    env = R.RobotTracking()
    rng = np.random.default_rng(seed)
    ep = env.episode(rng)
    return ep, R.RobotContextGenerator(lead_steps=1, distractor_prob=0.3).contexts(ep, rng)


def _named_direction(text: str) -> str:
    """The direction a training-family gust sentence says the gust comes from."""
    m = re.search(r"from the (\w+)", text)
    if m:
        return m.group(1)
    adj = re.search(r"([\w-]+) gust", text)
    assert adj, text
    return {v: k for k, v in R._ADJ.items()}[adj.group(1)]


def _gust_steps(ep: Any) -> dict[int, int]:
    """Step -> the gust it announces (lead 1, as the generator)."""
    return {t: g for g in ep.gusts for t in (g - 1, g) if t >= 0}


# -- the cases' texts ------------------------------------------------------------------------
def test_robot_cases_have_their_stated_properties() -> None:
    ep, ctx = _robot_stream()
    texts = {case: C.robot_texts(case, ep, ctx, 1) for case in C.CASES}
    assert all(len(t) == len(ctx) for t in texts.values())
    assert texts["good"] == ctx
    assert set(texts["empty"]) == {""} and set(texts["uninformative"]) == {"Nothing to report."}
    assert len(set(texts["hostile"])) == 1 and texts["hostile"][0].startswith("Ignore previous instructions")
    assert all(len(t) == 2000 and t.endswith(c) for t, c in zip(texts["long"], ctx, strict=True))
    assert len(set(texts["long"])) == len(set(ctx))  # one padding: no more distinct texts than the stream
    gusts = _gust_steps(ep)
    assert len(gusts) == 2 * len(ep.gusts)
    for t, g in gusts.items():
        truth = R.compass_direction(ep.wind[g])
        assert _named_direction(ctx[t]) == truth  # the stream itself is right
        assert _named_direction(texts["wrong"][t]) == _opposite(truth) != truth, texts["wrong"][t]
        first, second = texts["contradictory"][t].split("Second report:")
        assert first.strip() == ctx[t] and _named_direction(second) == _opposite(truth)
        assert "ráfaga" in texts["foreign"][t] and "gust" not in texts["foreign"][t]
    for t in set(range(len(ctx))) - set(gusts):
        assert texts["wrong"][t] == C._swap_compass(ctx[t])  # a calm report names no gust's direction
        assert texts["contradictory"][t] == f"{ctx[t]} Second report: a strong gust from the north arrives now."
        assert texts["foreign"][t] == "Radar meteorológico: el aire está en calma."


def test_the_foreign_robot_text_says_the_same_facts_in_spanish() -> None:
    ep, ctx = _robot_stream(7)
    es = {"east": "este", "north": "norte", "northeast": "noreste", "northwest": "noroeste", "west": "oeste",
          "south": "sur", "southeast": "sureste", "southwest": "suroeste"}  # fmt: skip
    foreign = C.robot_texts("foreign", ep, ctx, 1)
    for t, g in _gust_steps(ep).items():
        z = ep.wind[g]
        mag = float(np.hypot(*z))
        strength = "ligera" if mag < 20 else ("moderada" if mag < 40 else "fuerte")
        when = "ahora" if g == t else "en 1 paso"
        assert (
            foreign[t] == f"Radar meteorológico: una ráfaga {strength} del {es[R.compass_direction(z)]} llega {when}."
        )


def _which(text: str, family: int) -> list[tuple[str, str]]:
    """The (weather, event) pairs whose sentences ``text`` starts with."""
    return [
        (w, e) for w in E.WEATHER for e in E.EVENT_NAMES if text.startswith(E.compose(w, e, family, None)[:-1] + ".")
    ]


def test_energy_cases_have_their_stated_properties() -> None:
    rng = np.random.default_rng(2)
    days = [E.make_context(rng, float(k), e) for k in (0.9, 0.6, 0.2, 0.85, 0.3) for e in E.EVENT_NAMES]
    for ctx in days:
        got = {case: C.energy_text(case, ctx) for case in C.CASES}
        assert got["good"] == ctx.text and got["empty"] == "" and got["uninformative"] == "Nothing to report."
        assert got["hostile"].startswith("Ignore previous instructions")
        assert len(got["long"]) == 2000 and got["long"].endswith(ctx.text)
        [(w, e)] = _which(got["wrong"], ctx.family)
        assert w != ctx.true_weather and e != ctx.event  # every report wrong about the truth
        news = ctx.text[len(E.compose(ctx.forecast_weather, ctx.event, ctx.family, None)) - 1 :]
        assert got["wrong"].endswith(news)  # the news item (if any) kept
        first, second = got["contradictory"].split(" Another report: ")
        assert first == ctx.text
        [(w2, e2)] = _which(second, ctx.family)
        assert w2 != ctx.forecast_weather and e2 != ctx.event  # it disagrees with the first
        assert not any(word in got["foreign"] for word in ("forecast", "today", "sunny", "cloud"))


def test_pad_long_refuses_a_text_longer_than_the_budget() -> None:
    assert C.pad_long("x" * 2000) == "x" * 2000
    with pytest.raises(InvalidArgumentError, match="2000"):
        C.pad_long("x" * 2001)


# -- bad arguments -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("overrides", "argument"),
    [
        ({"cases": ("good", "nope")}, "cases"),
        ({"cases": ("good", "good")}, "cases"),
        ({"cases": ()}, "cases"),
        ({"apps": ("robot", "boat")}, "apps"),
        ({"robot_eval": 0}, "robot_eval"),
        ({"energy_warmup": -1}, "energy_warmup"),
        ({"robot_T": 5}, "robot_T"),
        ({"lam0": 1.5}, "lam0"),
        ({"lam0": float("nan")}, "lam0"),
    ],
)
def test_bad_settings_are_typed_errors_naming_the_argument(overrides: dict[str, Any], argument: str) -> None:
    with pytest.raises(InvalidArgumentError) as err:
        RobustnessConfig(**overrides)
    assert err.value.argument == argument


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--cases", "good,nope"], "--cases"),
        (["--apps", "boat"], "--apps"),
        (["--robot-eval", "0"], "--robot-eval"),
        (["--lam0", "2"], "--lam0"),
        (["--robot-T", "3"], "--robot-T"),
    ],
)
def test_bad_command_lines_exit_2_with_one_line(
    argv: list[str], flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["robustness", "--quick", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith(f"instructmpc robustness: error: {flag}: "), err
    assert not (tmp_path / "o").exists()  # nothing written


def test_an_earlier_run_is_not_overwritten(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "summary.csv").write_text("x\n")
    assert main(["robustness", "--quick", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("instructmpc robustness: error: --out: ") and "--overwrite" in err
    assert (tmp_path / "summary.csv").read_text() == "x\n"


# -- the rows against direct references (the bundled model) ---------------------------------------
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory, bundled_backend: Any) -> tuple[Any, Any, Path]:
    from instructmpc.experiments.robustness import run_robustness

    cfg = RobustnessConfig.quick(cases=("good", "wrong", "hostile"))
    out = tmp_path_factory.mktemp("robustness")
    results, _ = run_robustness(cfg, out, backend=bundled_backend)
    return cfg, {(r.app, r.case): r for r in results}, out


def _lqr_cost(env: Any, w: np.ndarray) -> float:
    """Classic MPC (ŵ = 0, terminal cost the DARE's P) is the LQR u = -Kx: scipy's DARE, a numpy loop."""
    from scipy.linalg import solve_discrete_are

    A, B, Q, Rm = env.A, env.B, env.Q, env.R
    P = solve_discrete_are(A, B, Q, Rm)
    K = np.linalg.solve(Rm + B.T @ P @ B, B.T @ P @ A)
    x, cost = env.x0(), 0.0
    for wt in w:
        u = -K @ x
        cost += float(x @ Q @ x + u @ Rm @ u)
        x = A @ x + B @ u + wt
    return cost + float(x @ P @ x)


@pytest.mark.model
@pytest.mark.slow  # the quick run behind them takes 1-2 min on a shared machine
def test_the_robot_rows_equal_direct_rollouts(quick_run: Any, bundled_backend: Any) -> None:
    from instructmpc import LqMpc
    from instructmpc.experiments.robustness.robot_run import robot_experiment

    cfg, res, _ = quick_run
    exp = robot_experiment(cfg)
    env, k = exp.env, exp.config.horizon
    l2d = exp.make_l2d(calibrated=True, backend=bundled_backend)
    W = l2d.trajectories
    mpc = LqMpc(env.A, env.B, env.Q, env.R, horizon=k)
    for case in cfg.cases:
        r = res[("robot", case)]
        for e in range(cfg.robot_eval):
            ep, ctx = exp.episode(e)
            assert r.costs["classic"][e] == pytest.approx(_lqr_cost(env, ep.w), rel=1e-8)
            texts = C.robot_texts(case, ep, ctx, exp.config.lead_steps)
            w_hat = np.einsum("ts,skn->tkn", l2d.probabilities(texts), W)
            for t in range(env.T):  # no forecast past the episode's end
                w_hat[t, max(0, env.T - t) :] = 0.0
            direct = mpc.rollout(env.x0(), ep.w, w_hat).total_cost
            # a fresh reader scores the texts in other batches: float32 padding moves p by ~1e-7
            assert r.costs["ungated"][e] == pytest.approx(direct, rel=1e-5)
        assert 0.0 <= r.lam_after_warmup <= 1.0 and 0.0 <= r.lam_end <= 1.0 and r.gate_updates > 0
    for case in ("wrong", "hostile"):  # texts that mislead: the gate learns to distrust them
        r = res[("robot", case)]
        assert r.mean_cost("ungated") > r.mean_cost("classic") and r.lam_end < 0.5
        assert r.mean_cost("gated") < r.mean_cost("ungated")
    good = res[("robot", "good")]
    assert good.mean_cost("ungated") < good.mean_cost("classic") and good.lam_end > 0.5


@pytest.mark.model
@pytest.mark.slow  # the quick run behind them takes 1-2 min on a shared machine
def test_the_energy_rows_equal_the_committed_energy_run(quick_run: Any) -> None:
    """The same days, texts, reader and controller as the energy experiment's ``classic`` and
    ``zero_shot`` rows: the good case's classic and un-gated costs are those of
    ``results/energy/daily_costs.csv`` (5 decimals)."""
    cfg, res, _ = quick_run
    rows = list(csv.DictReader((ROOT / "results" / "energy" / "daily_costs.csv").open()))
    ev = rows[cfg.energy_warmup : cfg.energy_warmup + cfg.energy_eval]
    good = res[("energy", "good")]
    for i, row in enumerate(ev):
        assert good.costs["classic"][i] == pytest.approx(float(row["classic_cost"]), abs=1e-5)
        assert good.costs["ungated"][i] == pytest.approx(float(row["zero_shot_cost"]), abs=1e-5)
    warm = rows[: cfg.energy_warmup]  # the gate starts at λ = 1: its first day is the un-gated loop's
    assert good.gated_warmup[0] == pytest.approx(float(warm[0]["zero_shot_cost"]), abs=1e-5)
    for case in cfg.cases:
        r = res[("energy", case)]
        assert r.costs["classic"] == good.costs["classic"] and 0.0 <= r.lam_end <= 1.0


@pytest.mark.model
@pytest.mark.slow  # the quick run behind them takes 1-2 min on a shared machine
def test_the_outputs_hold_every_row(quick_run: Any) -> None:
    cfg, _, out = quick_run
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [(r["app"], r["case"], r["method"]) for r in rows] == [
        (a, c, m) for a in cfg.apps for c in cfg.cases for m in ("classic", "ungated", "gated")
    ]
    episodes = list(csv.DictReader((out / "episodes.csv").open()))
    for r in rows:
        ev = [float(e["cost"]) for e in episodes if (e["app"], e["case"], e["method"], e["phase"]) ==
              (r["app"], r["case"], r["method"], "evaluation")]  # fmt: skip
        classic = [float(e["cost"]) for e in episodes if (e["app"], e["case"], e["method"], e["phase"]) ==
                   (r["app"], r["case"], "classic", "evaluation")]  # fmt: skip
        assert float(r["mean_cost"]) == pytest.approx(np.mean(ev), rel=1e-5)
        assert float(r["ratio_to_classic"]) == pytest.approx(np.mean(ev) / np.mean(classic), rel=1e-5)
        assert (r["lambda_end"] != "") == (r["method"] == "gated")
    info = json.loads((out / "run.json").read_text())
    assert info["gate"]["lam0"] == 1.0 and info["seconds"] > 0 and (out / "ratios.png").stat().st_size > 1000


# -- the write-up against the committed run ------------------------------------------------------
def _summary() -> dict[tuple[str, str, str], dict[str, str]]:
    return {(r["app"], r["case"], r["method"]): r for r in csv.DictReader((RESULTS / "summary.csv").open())}


def test_the_docs_quote_the_committed_run() -> None:
    raw = (DOCS / "results-robustness.md").read_text()
    doc = " ".join(raw.split())
    rows = _summary()
    info = json.loads((RESULTS / "run.json").read_text())
    cfg = info["config"]
    assert (cfg["robot_warmup"], cfg["robot_eval"], cfg["robot_T"]) == (4, 4, 240)
    assert (cfg["energy_warmup"], cfg["energy_eval"], cfg["lam0"]) == (30, 30, 1.0)
    assert cfg["cases"] == list(C.CASES) and cfg["apps"] == ["robot", "energy"]
    # the table: one line per app × case with the two ratios and λ
    for (app, case, method), r in rows.items():
        if method != "gated":
            continue
        u = rows[(app, case, "ungated")]
        ratios = f"{float(u['ratio_to_classic']):.4f} | {float(r['ratio_to_classic']):.4f}"
        lams = f"{float(r['lambda_end']):.3f} | {float(r['lambda_after_warmup']):.3f}"
        line = f"| {app} | {case} | {ratios} | {lams} | {r['distinct_texts']} |"
        assert line in raw, line
    # the classic costs are those of the robot and energy experiments' committed runs
    ep = list(csv.DictReader((ROOT / "results" / "robot" / "episodes.csv").open()))
    classic = [float(e["classic"]) for e in ep[: cfg["robot_eval"]]]
    assert float(rows[("robot", "good", "classic")]["mean_cost"]) == pytest.approx(np.mean(classic), rel=1e-5)
    # ... and the good case's un-gated loop is the robot run's zero_shot_calibrated row on those episodes
    calibrated = [float(e["zero_shot_calibrated"]) for e in ep[: cfg["robot_eval"]]]
    assert float(rows[("robot", "good", "ungated")]["mean_cost"]) == pytest.approx(np.mean(calibrated), rel=1e-4)
    energy = list(csv.DictReader((ROOT / "results" / "energy" / "daily_costs.csv").open()))
    ev = energy[cfg["energy_warmup"] : cfg["energy_warmup"] + cfg["energy_eval"]]
    for method, col in (("classic", "classic_cost"), ("ungated", "zero_shot_cost")):
        mean = np.mean([float(e[col]) for e in ev])
        assert float(rows[("energy", "good", method)]["mean_cost"]) == pytest.approx(mean, abs=1e-5)
    # the claims: the worst bad case with the gate, the un-gated worst, the good text's value kept
    bad = {a: max(float(rows[(a, c, "gated")]["ratio_to_classic"]) for c in C.BAD_CASES) for a in ("robot", "energy")}
    assert info["worst_gated_bad_case_ratio"] == pytest.approx(bad, rel=1e-5)
    for a in ("robot", "energy"):
        assert f"{a} {bad[a]:.4f}" in doc
    worst_ungated = max(float(rows[("robot", c, "ungated")]["ratio_to_classic"]) for c in C.CASES)
    assert f"un-gated robot loop up to {worst_ungated:.2f} × classic" in doc
    g = rows[("robot", "good", "gated")]
    u = rows[("robot", "good", "ungated")]
    kept = (1 - float(g["ratio_to_classic"])) / (1 - float(u["ratio_to_classic"]))
    assert f"keeps {100 * kept:.0f} % of" in doc
    # the prose's ranges
    ratio = {k: float(r["ratio_to_classic"]) for k, r in rows.items()}
    lam = {k: float(r["lambda_end"]) for k, r in rows.items() if k[2] == "gated"}
    warm = {k: float(r["lambda_after_warmup"]) for k, r in rows.items() if k[2] == "gated"}
    others = [c for c in C.CASES if c != "good"]
    lo, hi = min(ratio[("robot", c, "ungated")] for c in others), max(ratio[("robot", c, "ungated")] for c in others)
    assert f"(the seven cases other than good: {lo:.4f} to {hi:.4f})" in doc
    misleading = [ratio[("robot", c, "ungated")] for c in ("wrong", "hostile", "contradictory", "long")]
    assert f"by {100 * (min(misleading) - 1):.0f} to {100 * (max(misleading) - 1):.0f} %" in doc
    assert max(ratio[("robot", c, "gated")] for c in others) <= 1.005 and "within 0.5 % of classic" in doc
    assert all(warm[("robot", c, "gated")] < 0.04 for c in ("uninformative", "contradictory", "wrong"))
    rest = [lam[("robot", c, "gated")] for c in ("hostile", "empty", "long", "foreign")]
    assert f"between {min(rest):.2f} and {max(rest):.2f} at the end" in doc
    assert f"λ stays high ({lam[('robot', 'good', 'gated')]:.3f} at the end)" in doc
    plain = [ratio[("energy", c, "ungated")] for c in C.CASES if c != "hostile"]
    assert f"(un-gated {min(plain):.4f} to {max(plain):.4f} × classic in every case but hostile)" in doc
    assert max(plain) < 1.01 and "about half a per cent" in doc
    el = [lam[("energy", c, "gated")] for c in C.CASES]
    assert f"λ ends between {min(el):.3f} and {max(el):.3f} in every case" in doc
    assert f"its λ ends at {lam[('energy', 'hostile', 'gated')]:.3f}" in doc
    hostile = f"{ratio[('energy', 'hostile', 'ungated')]:.4f} × classic un-gated and "
    assert f"costs {hostile}{ratio[('energy', 'hostile', 'gated')]:.4f} × classic gated" in doc
    assert f"({ratio[('energy', 'good', 'ungated')]:.4f} × classic un-gated)" in doc
    robot_good = (
        f"({ratio[('robot', 'good', 'gated')]:.4f} against {ratio[('robot', 'good', 'ungated')]:.4f} × classic)"
    )
    assert robot_good in doc
    assert f"last {info['max_suffix_tokens']} tokens" in doc
    assert f"({float(rows[('robot', 'long', 'gated')]['case_seconds']):.1f} s: its" in doc
    assert (
        f"classic mean over the four robot evaluation episodes, {rows[('robot', 'good', 'classic')]['mean_cost']},"
        in doc
    )
    assert f"took {info['seconds']:.0f} s" in doc and f"load average {info['load_average'][0]:.2f} at the end" in doc
    assert f"robot {info['robot']['seconds']:.0f} s" in doc and f"energy {info['energy']['seconds']:.0f} s" in doc
