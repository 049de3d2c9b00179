"""The do-mpc bridge (``instructmpc.integrations.do_mpc``) with the real do-mpc and CasADi, and the
tank example end to end with the bundled language model.

Template filling is checked entry by entry against values computed by hand; the multi-stage
wiring is checked against the plain MPC it must reduce to; the example's quick run checks that
the L2D's forecast beats no forecast in closed loop.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import instructmpc as im
from instructmpc.errors import InvalidArgumentError, NonFiniteError, ShapeError
from instructmpc.integrations import do_mpc as bridge
from instructmpc.loop.forecast import Forecast
from tests.helpers.deps import require


@pytest.fixture(scope="module")
def dm() -> Any:
    require("do_mpc")
    return bridge.import_do_mpc()


def _model(dm: Any) -> Any:
    """x' = u + inflow + v[0] - v[1] + setpoint: tvps of sizes 1, 2 and 1."""
    model = dm.model.Model("continuous")
    x = model.set_variable("_x", "x")
    u = model.set_variable("_u", "u")
    inflow = model.set_variable("_tvp", "inflow")
    v = model.set_variable("_tvp", "v", shape=(2, 1))
    sp = model.set_variable("_tvp", "setpoint")
    model.set_rhs("x", u + inflow + v[0] - v[1] + 0 * sp - 0.5 * x)
    model.setup()
    return model


def _mpc(dm: Any, model: Any, n_horizon: int = 4, n_robust: int = 0) -> Any:
    mpc = dm.controller.MPC(model)
    mpc.settings.n_horizon = n_horizon
    mpc.settings.n_robust = n_robust
    mpc.settings.t_step = 1.0
    mpc.settings.supress_ipopt_output()
    x = model.x["x"]
    mpc.set_objective(lterm=x**2, mterm=x**2)
    mpc.set_rterm(u=0.01)
    mpc.bounds["lower", "_u", "u"] = -2.0
    mpc.bounds["upper", "_u", "u"] = 2.0
    return mpc


def _setup(mpc: Any) -> None:
    with warnings.catch_warnings():  # do-mpc 5.1 calls numpy on CasADi values in setup (CasADi 3.8 warns)
        warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function", category=FutureWarning)
        mpc.setup()
    mpc.x0 = np.zeros((1, 1))
    mpc.set_initial_guess()


MEAN = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])  # (h = 3, n = 3)
COLUMNS = {"inflow": 2, "v": [0, 1]}


def _forecast(mean: np.ndarray = MEAN) -> Forecast:
    """A two-scenario forecast whose mean is ``mean`` (scenarios ``mean ± 1``, p = 1/2 each)."""
    W = np.stack([mean - 1.0, mean + 1.0])
    return Forecast(("low", "high"), np.array([0.5, 0.5]), W, W.mean(axis=0), 0, "")


def test_template_gets_the_mean_column_by_column_and_holds_the_last_row(dm: Any) -> None:
    mpc = _mpc(dm, _model(dm))  # n_horizon 4: 5 entries, the forecast has 3 rows
    tpl = mpc.get_tvp_template()
    tpl["_tvp", :, "setpoint"] = 7.0
    assert bridge.fill_tvp_template(tpl, _forecast(), COLUMNS) is tpl
    # by hand: entry k takes row min(k, 2); inflow <- column 2, v <- columns (0, 1)
    for k, row in enumerate([0, 1, 2, 2, 2]):
        assert float(tpl["_tvp", k, "inflow"]) == MEAN[row, 2]
        assert np.asarray(tpl["_tvp", k, "v"]).ravel().tolist() == MEAN[row, :2].tolist()
        assert float(tpl["_tvp", k, "setpoint"]) == 7.0  # not mapped: kept
    bridge.fill_tvp_template(tpl, MEAN, COLUMNS, beyond="zero")  # a plain (h, n) array works too
    assert [float(tpl["_tvp", k, "inflow"]) for k in range(5)] == [3.0, 6.0, 9.0, 0.0, 0.0]
    long = np.arange(24.0).reshape(8, 3)  # more rows than entries: the first 5 are used
    bridge.fill_tvp_template(tpl, long, {"inflow": 1}, beyond="error")
    assert [float(tpl["_tvp", k, "inflow"]) for k in range(5)] == [1.0, 4.0, 7.0, 10.0, 13.0]
    bridge.fill_tvp_template(tpl, None, COLUMNS)  # no forecast: zeros
    assert [float(tpl["_tvp", k, "inflow"]) for k in range(5)] == [0.0] * 5
    bridge.fill_tvp_template(tpl, np.zeros((0, 3)), COLUMNS)  # empty forecast: zeros too
    assert float(tpl["_tvp", 0, "v"][1]) == 0.0


@pytest.mark.parametrize(
    ("forecast", "columns", "kwargs", "error", "words"),
    [
        (MEAN, {"nope": 0}, {}, InvalidArgumentError, "not a tvp"),
        (MEAN, {"default": 0}, {}, InvalidArgumentError, "not a tvp"),
        (MEAN, {"v": 0}, {}, ShapeError, "2 element"),
        (MEAN, {"inflow": [0, 1]}, {}, ShapeError, "1 element"),
        (MEAN, {"inflow": 3}, {}, ShapeError, "column 3"),
        (MEAN, {"inflow": -1}, {}, InvalidArgumentError, "columns"),
        (MEAN, {"inflow": "a"}, {}, InvalidArgumentError, "columns"),
        (MEAN, {}, {}, InvalidArgumentError, "non-empty"),
        (MEAN[0], COLUMNS, {}, ShapeError, "(h, n)"),
        (np.full((3, 3), np.nan), COLUMNS, {}, NonFiniteError, "NaN"),
        ("text", COLUMNS, {}, InvalidArgumentError, "forecast"),
        (MEAN, COLUMNS, {"beyond": "error"}, ShapeError, "3 rows"),
        (MEAN, COLUMNS, {"beyond": "last"}, InvalidArgumentError, "beyond"),
    ],
)
def test_bad_input_is_a_typed_error_naming_the_argument(
    dm: Any, forecast: Any, columns: Any, kwargs: Any, error: type[Exception], words: str
) -> None:
    tpl = _mpc(dm, _model(dm)).get_tvp_template()
    with pytest.raises(error, match=None) as info:
        bridge.fill_tvp_template(tpl, forecast, columns, **kwargs)
    assert words in str(info.value)
    assert isinstance(info.value, im.InstructMPCError) and isinstance(info.value, ValueError)


def test_a_template_that_is_not_an_mpc_tvp_template_is_refused(dm: Any) -> None:
    model = _model(dm)
    sim = dm.simulator.Simulator(model)
    sim.set_param(t_step=1.0)
    with pytest.raises(InvalidArgumentError, match="template"):
        bridge.fill_tvp_template(sim.get_tvp_template(), MEAN, {"inflow": 0})  # no horizon: not an MPC's
    with pytest.raises(InvalidArgumentError, match="template"):
        bridge.fill_tvp_template({"inflow": 1.0}, MEAN, {"inflow": 0})


def test_tvp_fun_reads_the_current_forecast_at_every_step(dm: Any) -> None:
    mpc = _mpc(dm, _model(dm))
    current: dict[float, Any] = {}
    seen: list[float] = []

    def setpoint(t_now: float, tpl: Any) -> None:
        seen.append(t_now)
        tpl["_tvp", :, "setpoint"] = 2.0 * t_now

    fun = bridge.make_tvp_fun(mpc, current.get, COLUMNS, extra=setpoint)
    mpc.set_tvp_fun(fun)  # do-mpc calls fun(0) here: no forecast yet, zeros
    _setup(mpc)
    current[0.0] = _forecast()
    mpc.make_step(np.zeros((1, 1)))
    assert float(mpc.opt_p_num["_tvp", 1, "inflow"]) == MEAN[1, 2]  # what the solver was given
    assert float(mpc.opt_p_num["_tvp", 4, "setpoint"]) == 0.0
    current[1.0] = _forecast(MEAN + 10.0)
    mpc.make_step(np.zeros((1, 1)))
    assert float(mpc.opt_p_num["_tvp", 4, "inflow"]) == MEAN[2, 2] + 10.0  # held
    assert float(mpc.opt_p_num["_tvp", 0, "setpoint"]) == 2.0
    assert seen[-2:] == [0.0, 1.0]
    with pytest.raises(InvalidArgumentError, match="extra"):
        bridge.make_tvp_fun(mpc, lambda t: None, COLUMNS, extra=3)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("p", "n", "kwargs", "want"),
    [
        ([0.5, 0.3, 0.2], 2, {}, (0, 1)),
        ([0.2, 0.3, 0.5], 3, {}, (2, 1, 0)),
        ([0.5, 0.3, 0.2], 2, {"min_probability": 0.35}, (0, 0)),  # the threshold leaves one: repeated
        ([0.5, 0.3, 0.2], 5, {}, (0, 1, 2, 0, 0)),  # more slots than scenarios: the nominal fills them
        ([0.4, 0.4, 0.2], 2, {}, (0, 1)),  # ties: the lower index first
        ([2.0, 1.0, 1.0], 1, {}, (0,)),  # not normalised: normalised here
        # proportional: shares 4 p = (2, 1.2, 0.8) -> floors (2, 1, 0), the largest remainder (0.8) gets the last slot
        ([0.5, 0.3, 0.2], 4, {"rule": "proportional"}, (0, 0, 1, 2)),
        ([0.5, 0.3, 0.2], 2, {"rule": "proportional"}, (0, 1)),  # (1, 0.6, 0.4): remainders 0.6 > 0.4
        # below the threshold: no slot; (0.5, 0.3) renormalised to (0.625, 0.375) of 4 -> (2.5, 1.5) -> (3, 1)
        ([0.5, 0.3, 0.2], 4, {"rule": "proportional", "min_probability": 0.25}, (0, 0, 0, 1)),
    ],
)
def test_select_branches_by_hand(p: list[float], n: int, kwargs: Any, want: tuple[int, ...]) -> None:
    assert bridge.select_branches(np.array(p), n, **kwargs) == want


@pytest.mark.parametrize(
    ("p", "n", "kwargs", "argument"),
    [
        ([0.5, -0.1], 2, {}, "probabilities"),
        ([[0.5, 0.5]], 2, {}, "probabilities"),
        ([0.0, 0.0], 2, {}, "probabilities"),
        ([0.5, np.nan], 2, {}, "probabilities"),
        ([0.5, 0.5], 0, {}, "n_branches"),
        ([0.5, 0.5], 2, {"rule": "best"}, "rule"),
        ([0.5, 0.5], 2, {"min_probability": 1.5}, "min_probability"),
    ],
)
def test_select_branches_rejects_bad_input(p: Any, n: int, kwargs: Any, argument: str) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        bridge.select_branches(np.array(p), n, **kwargs)
    assert info.value.argument == argument


def _branch_model(dm: Any, branches: bridge.ScenarioBranches) -> Any:
    model = dm.model.Model("continuous")
    x = model.set_variable("_x", "x")
    u = model.set_variable("_u", "u")
    d = branches.declare(model)
    model.set_rhs("x", u + d[0] - 0.5 * x)
    model.setup()
    return model


def _scenarios() -> Forecast:
    """Three scenarios over h = 4 steps (n = 1): calm, a push of +1.5 from step 1, a pull of -1.5."""
    W = np.zeros((3, 4, 1))
    W[1, 1:, 0] = 1.5
    W[2, 1:, 0] = -1.5
    p = np.array([0.2, 0.5, 0.3])
    return Forecast(("calm", "push", "pull"), p, W, np.einsum("s,skn->kn", p, W), 0, "")


def test_multi_stage_branches_follow_the_most_probable_scenarios(dm: Any) -> None:
    fc = _scenarios()
    branches = bridge.ScenarioBranches("w", 2, [0])
    mpc = _mpc(dm, _branch_model(dm, branches), n_horizon=4, n_robust=1)
    ctrl = bridge.ForecastMPC(mpc, {}, branches=branches)
    _setup(mpc)
    u = ctrl.act(np.zeros(1), fc)
    assert branches.last_branches == (1, 2)  # push (0.5), then pull (0.3)
    for k in range(5):  # entry 4 (terminal) holds the last row
        assert float(mpc.opt_p_num["_tvp", k, "w_0"]) == fc.trajectories[1, min(k, 3), 0]
        assert float(mpc.opt_p_num["_tvp", k, "w_1"]) == fc.trajectories[2, min(k, 3), 0]
    assert [float(mpc.opt_p_num["_p", i, "w_is_0"]) for i in range(2)] == [1.0, 0.0]  # one-hot per branch
    assert [float(mpc.opt_p_num["_p", i, "w_is_1"]) for i in range(2)] == [0.0, 1.0]
    # hedging between a push and a pull of equal size: the first move is close to zero
    assert abs(float(u[0])) < 0.2
    assert len(ctrl.timings["bridge"]) == 1 and ctrl.timings["bridge"][0] > 0


def test_multi_stage_with_one_scenario_in_every_branch_is_the_plain_mpc_with_that_trajectory(dm: Any) -> None:
    fc = _scenarios()
    branches = bridge.ScenarioBranches("w", 2, [0], min_probability=0.45)  # only push passes: both branches
    robust = bridge.ForecastMPC(_mpc(dm, _branch_model(dm, branches), n_robust=1), {}, branches=branches)
    _setup(robust.mpc)
    plain = bridge.ForecastMPC(_mpc(dm, _model(dm)), {"inflow": 0})
    _setup(plain.mpc)
    x = np.array([0.3])
    u_robust = robust.act(x, fc)
    u_plain = plain.act(x, fc.trajectories[1])  # the push trajectory as an (h, n) array
    assert branches.last_branches == (1, 1)
    assert u_plain[0] > 0.1 or u_plain[0] < -0.1  # the push matters: the test compares something
    np.testing.assert_allclose(u_robust, u_plain, atol=1e-5)


def test_branches_refuse_a_model_without_them_and_unknown_parameters(dm: Any) -> None:
    branches = bridge.ScenarioBranches("w", 2, [0])
    with pytest.raises(InvalidArgumentError, match="declare"):
        branches.attach(_mpc(dm, _model(dm)))
    mpc = _mpc(dm, _branch_model(dm, branches), n_robust=1)
    with pytest.raises(InvalidArgumentError) as info:
        branches.attach(mpc, {"gain": 1.0})
    assert info.value.argument == "parameters"
    for bad in ({"name": "1w"}, {"n_branches": 0}, {"columns": []}, {"rule": "all"}, {"beyond": "x"}):
        kw: dict[str, Any] = {"name": "w", "n_branches": 2, "columns": [0], **bad}
        with pytest.raises(InvalidArgumentError):
            bridge.ScenarioBranches(**kw)
    with pytest.raises(InvalidArgumentError, match=r"im\.Forecast"):
        bridge.ForecastMPC(mpc, {}, branches=branches).act(np.zeros(1), MEAN)


def test_act_checks_the_state_and_the_forecast_before_the_solve(dm: Any) -> None:
    ctrl = bridge.ForecastMPC(_mpc(dm, _model(dm)), COLUMNS)
    _setup(ctrl.mpc)
    with pytest.raises(ShapeError) as info:
        ctrl.act(np.zeros(2), MEAN)
    assert info.value.argument == "x"
    with pytest.raises(NonFiniteError) as nan:
        ctrl.act(np.array([np.inf]), MEAN)
    assert nan.value.argument == "x"
    with pytest.raises(ShapeError, match="column 2"):
        ctrl.act(np.zeros(1), MEAN[:, :2])
    assert ctrl.timings["solve"] == [] and ctrl.forecast is None  # nothing was solved
    u = ctrl.act(np.zeros(1), MEAN)
    assert u.shape == (1,) and ctrl.forecast is MEAN


def test_missing_do_mpc_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "do_mpc", None)  # what an environment without do-mpc looks like
    with pytest.raises(bridge.MissingExtraError, match=r"instructmpc\[do-mpc\]") as info:
        bridge.import_do_mpc()
    assert isinstance(info.value, ImportError) and isinstance(info.value, im.InstructMPCError)


def test_importing_the_package_and_the_bridge_loads_neither_do_mpc_nor_torch() -> None:
    code = (
        "import sys, instructmpc, instructmpc.integrations.do_mpc, instructmpc.integrations.examples.tank; "
        "print(sorted(m for m in ('do_mpc', 'casadi', 'torch', 'transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_example_command_line_without_the_language_model(dm: Any, tmp_path: Any, capsys: Any) -> None:
    from instructmpc.integrations.examples import tank

    out = tmp_path / "cli"
    assert tank.main(["--quick", "--methods", "zero", "oracle", "--T", "12", "--out", str(out), "--no-plot"]) == 0
    rows = [r.split(",") for r in (out / "summary.csv").read_text().splitlines()]
    assert [r[0] for r in rows[1:]] == ["zero", "oracle"] and rows[1][2] == "12"
    assert float(rows[2][3]) < float(rows[1][3])  # knowing the inflow helps (the first event starts by minute 10)
    assert not (out / "reader.csv").exists()  # no language model was used
    assert "wrote" in capsys.readouterr().out


ROOT = Path(__file__).resolve().parents[2]


def test_the_docs_example_runs(dm: Any) -> None:
    doc = (ROOT / "docs" / "do-mpc.md").read_text()
    code = re.search(r"```python\n(.*?)```", doc, re.S)
    assert code is not None
    space: dict[str, Any] = {}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function", category=FutureWarning)
        exec(compile(code.group(1), "docs/do-mpc.md", "exec"), space)
    assert space["u"].shape == (1,) and space["u"][0] < 1.0  # below the quiet tank's 1 m³/min: room for the surge
    assert float(space["mpc"].opt_p_num["_tvp", 2, "inflow"]) == pytest.approx(0.7 * 1.5)


def _table(doc: str, after: str, head: str = "| method") -> dict[str, list[str]]:
    """The rows of the first Markdown table after the line starting with ``after`` whose header
    starts with ``head``: first cell -> the other cells."""
    lines = doc[doc.index(after) :].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(head))
    rows = {}
    for ln in lines[start + 2 :]:
        if not ln.startswith("|"):
            break
        cells = [c.strip() for c in ln.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def _csv_rows(path: Path) -> dict[str, dict[str, str]]:
    lines = [r.split(",") for r in path.read_text().splitlines()]
    return {r[0]: dict(zip(lines[0], r, strict=True)) for r in lines[1:]}


def _check_quoted(table: dict[str, list[str]], csv: dict[str, dict[str, str]], columns: tuple[str, ...]) -> None:
    """Every cell of the doc's table is the CSV's value at the doc's precision ("–": empty)."""
    assert set(table) == set(csv)
    for method, cells in table.items():
        for col, cell in zip(columns, cells, strict=True):
            if cell == "–":
                assert csv[method][col] == "", (method, col)
                continue
            digits = len(cell.split(".")[1]) if "." in cell else 0
            assert float(cell) == round(float(csv[method][col]), digits), (method, col, cell, csv[method][col])


def _selection_rows(path: Path) -> dict[str, dict[str, str]]:
    """channel_selection.csv keyed as the doc's table: ``direct``, ``zero``, ``perfect_reader``,
    ``channel <wording>[ +ex][ +cal]``."""
    lines = [r.split(",") for r in path.read_text().splitlines()]
    out = {}
    for r in lines[1:]:
        row = dict(zip(lines[0], r, strict=True))
        key = row["reader"]
        if key == "channel":
            key += f" {row['wording']}" + " +ex" * (row["examples"] == "True") + " +cal" * (row["calibrated"] == "True")
        out[key] = row
    return out


def test_the_docs_quote_the_committed_results() -> None:
    doc = " ".join((ROOT / "docs" / "do-mpc.md").read_text().split())  # sentences may wrap anywhere
    raw = (ROOT / "docs" / "do-mpc.md").read_text()
    res = ROOT / "results" / "do-mpc"
    main = _csv_rows(res / "summary.csv")
    cols = ("cost", "cost_vs_zero", "bridge_ms_per_step", "solve_ms_per_step", "l2d_ms_per_step")
    _check_quoted(_table(raw, "**Committed run**"), main, cols)
    cost = {m: float(r["cost"]) for m, r in main.items()}
    assert cost["l2d"] < cost["zero"] and cost["l2d_channel"] < cost["l2d"]  # the committed run meets the target
    assert cost["l2d_channel"] < min(cost["l2d_gated"], cost["l2d_direct_gated"])  # "the gate does not help here"
    _check_quoted(_table(raw, "**A finer scenario set"), _csv_rows(res / "phases" / "summary.csv"), cols[:2])
    assert f"{json.loads((res / 'phases' / 'run.json').read_text())['seconds']:.0f} s: two-token" in doc
    selection = _selection_rows(res / "channel_selection.csv")
    _check_quoted(_table(raw, "### Choosing", "| reader"), selection, ("accuracy", "mean_p_true", "forecast_error"))
    sel = json.loads((res / "channel_selection.json").read_text())
    assert f"the {sel['history']['messages']} messages of the first history episode" in doc
    assert sel["history"]["episodes"] == 1 and f"{sel['seconds']:.0f} s" in doc
    # the reader accuracies and sharpness quoted in the text
    for sub, name, pct in (("", "reader.csv", 92), ("", "reader_channel.csv", 97), ("phases", "reader.csv", 50)):
        assert round(100 * float(_csv_rows(res / sub / name)["all"]["read_right"])) == pct
        assert f"{pct} %" in doc
    for name in ("reader.csv", "reader_channel.csv"):
        p_true = float(_csv_rows(res / name)["all"]["mean_p_true"])
        assert f"mean `p` of the true scenario {p_true:.2f}" in doc
    surge = _csv_rows(res / "reader_channel.csv")["surge"]
    assert f"{100 * float(surge['read_right']):.0f} % of the {surge['messages']} surge messages" in doc
    # per episode: "every episode", and the gate's price in episode 0
    lines = [r.split(",") for r in (res / "episodes.csv").read_text().splitlines()]
    ep = {m: [float(r[lines[0].index(m)]) for r in lines[1:]] for m in lines[0][1:]}
    assert all(c < d < z for c, d, z in zip(ep["l2d_channel"], ep["l2d"], ep["zero"], strict=True))
    for gated, plain in (("l2d_gated", "l2d_channel"), ("l2d_direct_gated", "l2d")):
        assert f"{ep[gated][0]:.2f} against {ep[plain][0]:.2f}" in doc
        assert all(abs(g / p - 1) < 0.01 for g, p in zip(ep[gated][1:], ep[plain][1:], strict=True))  # "within 1 %"
    # the gate: λ in episode 0 and after, and where it ended
    gate = [r.split(",") for r in (res / "gate.csv").read_text().splitlines()]
    g = [dict(zip(gate[0], r, strict=True)) for r in gate[1:]]
    assert all(float(r["lambda_min"]) == 0.0 for r in g if r["episode"] == "0")  # "λ falls to 0"
    assert all(float(r["lambda_min"]) >= 0.80 for r in g if r["episode"] != "0")  # "between 0.80 and 1"
    info = json.loads((res / "run.json").read_text())
    for method, reader in (("l2d_gated", "channel"), ("l2d_direct_gated", "direct")):
        assert f"the gate on the {reader} reader ends at λ = {info['gate'][method]['lambda_end']:.2f}" in doc
    assert f"({info['gate']['l2d_gated']['updates']} updates in all)" in doc
    assert info["model"] == "bundled:SmolLM2-135M-Instruct" and f'"model": "{info["model"]}"' in doc
    assert f"load average {info['load_average'][0]:.2f}" in doc and f"took {info['seconds']:.0f} s" in doc


# -- the readers' selection and the gate, without the language model ----------------------------
class KeywordBackend:
    """A stand-in language model for the direct reader: score 2 for the kind of event the
    message's words name, 0 for the others (so ``p ≈ 0.79`` on it), and one kind wrong on
    purpose (the tanker truck reads as a surge), so that the forecast is imperfect."""

    version = 0
    identifier = "keywords"
    WORDS = (("quiet", "routine", "normal", "usual"), ("storm", "upstream", "dam", "tanker"), ("fire", "irrigation"))

    def score(self, prefix: str, suffixes: Any, candidates: Any) -> np.ndarray:
        out = np.zeros((len(suffixes), len(candidates)))
        for i, text in enumerate(suffixes):
            for j, words in enumerate(self.WORDS):
                out[i, j] = 2.0 * any(w in text.lower() for w in words)
        return out


def replay_gate(means: list[np.ndarray], inflows: list[np.ndarray], k: int, lam0: float) -> tuple[np.ndarray, float]:
    """λ at every step by docs/gate.md's rule, written out: the step s forecast ``λ_s m_s``
    (``m_s (k,)`` the un-gated mean); at global step τ the window of s = τ − k + 1 (cut at its
    episode's end) is revealed, ``g = 2 Σ_j (λ_s m_{s,j} − w_{s+j}) m_{s,j}``, and
    ``λ ← clip(λ − g / √((2k − 1)(g0² + Σ g²)), 0, 1)``, with g0 the first window's gradient bound
    ``max(|g(0)|, |g(1)|)``. The state runs on across the episodes, in order. Returns the λ of
    every step and the last λ (after the last update)."""
    w = np.concatenate(inflows)
    ends = np.cumsum([len(d) for d in inflows])
    end_of = np.repeat(ends, [len(d) for d in inflows])  # the global step each step's episode ends at
    m = np.concatenate(means)  # (total, k)
    lam, acc, g0, out = lam0, 0.0, None, []
    used: list[float] = []
    for tau in range(len(w)):
        out.append(lam)
        used.append(lam)
        s = tau - k + 1
        if s < 0:
            continue
        stop = min(s + k, tau + 1, int(end_of[s]))
        win, ms = w[s:stop], m[s, : stop - s]
        g = 2.0 * float(np.dot(used[s] * ms - win, ms))
        if g0 is None:
            bound = max(abs(2.0 * float(np.dot(-win, ms))), abs(2.0 * float(np.dot(ms - win, ms))))
            g0 = bound if bound > 0 else None
        acc += g * g
        if g0 is None and g != 0.0:
            g0 = abs(g)
        eta = 0.0 if g0 is None else 1.0 / np.sqrt((2 * k - 1) * (g0 * g0 + acc))
        lam = min(1.0, max(0.0, lam - eta * g))
    return np.array(out), lam


def _check_gate(res: Any, method: str = "l2d_gated") -> np.ndarray:
    """A gated row's λ against :func:`replay_gate` on the same probabilities and inflows."""
    lib, cfg = res.library, res.config
    P = res.probabilities[res.reader_of(method)]
    means = [np.einsum("ts,sk->tk", P[e], lib.trajectories[:, :, 0]) for e in range(cfg.episodes)]
    want, last = replay_gate(means, [ep.inflow for ep in res.episodes], cfg.n_horizon, cfg.gate_lam0)
    got = res.lambdas[method].ravel()
    assert np.all((got >= 0.0) & (got <= 1.0))
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert res.gate[method]["lambda_end"] == pytest.approx(last, abs=1e-9)
    assert got[0] == cfg.gate_lam0 and np.ptp(got) > 0.01  # it starts at λ0 and learns
    return got


def test_the_gated_row_follows_the_documented_gate_across_episodes(dm: Any) -> None:
    from instructmpc.integrations.examples import tank, tank_events

    lib = tank_events.scenario_library(10, "kinds")
    l2d = im.LanguageToDistribution(lib, tank_events.TASKS["kinds"], KeywordBackend())
    cfg = tank.TankConfig(
        episodes=2, T=30, methods=("zero", "l2d", "l2d_gated"), gate_reader="direct", timing_messages=2
    )
    res = tank.run(cfg, model=l2d, log=None)
    lam = _check_gate(res)
    assert lam[30] != cfg.gate_lam0  # episode 1 starts where episode 0 left the gate, not at λ0
    assert res.gate["l2d_gated"]["updates"] == 2 * 30 - 9  # every step's window but the last 9, still open at the end
    # with λ = 1 the gated forecast is the un-gated one: the first steps (before any update) act alike
    np.testing.assert_allclose(res.flows["l2d_gated"][0, :9], res.flows["l2d"][0, :9], atol=1e-6)
    assert res.probabilities["direct"].shape == (2, 30, 3) and not res.model.startswith("bundled")


def test_the_channel_settings_are_the_committed_selection() -> None:
    """The example's channel reader and gated reader are the history selection's choice: the
    channel variant with the smallest forecast error in channel_selection.csv (the first on a
    tie), gated if it beats the direct reader there."""
    from instructmpc.integrations.examples import tank, tank_readers

    lines = [r.split(",") for r in (ROOT / "results" / "do-mpc" / "channel_selection.csv").read_text().splitlines()]
    rows = [dict(zip(lines[0], r, strict=True)) for r in lines[1:]]
    channel = [r for r in rows if r["reader"] == "channel"]
    best = min(channel, key=lambda r: float(r["forecast_error"]))
    direct = next(r for r in rows if r["reader"] == "direct")
    c = tank_readers.CHANNEL
    assert (best["wording"], best["examples"], best["calibrated"]) == (c.wording, str(c.examples), str(c.calibrated))
    assert c.best_reader == ("channel" if float(best["forecast_error"]) < float(direct["forecast_error"]) else "direct")
    cfg = tank.TankConfig()
    assert (cfg.channel_wording, cfg.channel_examples, cfg.channel_calibrated, cfg.gate_reader) == (
        c.wording, c.examples, c.calibrated, c.best_reader,
    )  # fmt: skip


def test_the_channel_wording_is_checked_only_where_a_channel_reader_runs() -> None:
    from instructmpc.integrations.examples import tank

    assert tank.TankConfig(scenarios="phases", methods=("zero", "l2d")).readers() == ("direct",)  # the phases run
    with pytest.raises(InvalidArgumentError) as info:  # "sources" is a wording of the three kinds only
        tank.TankConfig(scenarios="phases", methods=("l2d_channel",))
    assert info.value.argument == "channel_wording"
    cfg = tank.TankConfig(scenarios="phases", methods=("l2d_channel", "l2d_gated"), channel_wording="library")
    assert cfg.readers() == ("channel",)


def test_the_selection_reads_the_scenario_history() -> None:
    """``history_episodes`` are the episodes the scenarios were estimated from: their windows give
    the library's trajectories (not the evaluation episodes: those are drawn from other seeds)."""
    from instructmpc.integrations.examples import tank_events, tank_readers
    from instructmpc.l2d.scenarios import ScenarioLibrary

    eps = tank_readers.history_episodes(200)
    wins = np.concatenate([tank_events.windows(e.inflow, 10)[: e.T - 9] for e in eps])
    labels = [tank_events.label(ph, "kinds") for e in eps for ph in e.phases[: e.T - 9]]
    mine = ScenarioLibrary.from_windows(wins, labels, tank_events.KINDS)
    np.testing.assert_allclose(mine.trajectories, tank_events.scenario_library(10).trajectories, atol=1e-12)
    other = ScenarioLibrary.from_windows(wins[: len(wins) // 2], labels[: len(wins) // 2], tank_events.KINDS)
    assert np.abs(other.trajectories - mine.trajectories).max() > 1e-3  # the comparison can fail


# -- the example, with the bundled model ---------------------------------------------------------
@pytest.fixture(scope="module")
def reader(dm: Any) -> Any:
    """The example's L2D (bundled model, loaded once for the module)."""
    from instructmpc.integrations.examples import tank, tank_events

    return tank.make_reader(tank_events.scenario_library(tank.QUICK.n_horizon, "kinds"), "kinds")


QUICK_METHODS = ("zero", "l2d", "l2d_channel", "l2d_gated", "l2d_direct_gated", "oracle")


@pytest.fixture(scope="module")
def quick(reader: Any) -> Any:
    """The quick configuration with the channel reader and the gate (one episode of 30 minutes)."""
    import dataclasses

    from instructmpc.integrations.examples import tank

    return tank.run(dataclasses.replace(tank.QUICK, methods=QUICK_METHODS, timing_messages=3), model=reader, log=None)


@pytest.mark.model
def test_quick_example_the_l2d_forecast_beats_no_forecast(quick: Any) -> None:
    zero, l2d, oracle = (float(quick.costs[m].sum()) for m in ("zero", "l2d", "oracle"))
    assert oracle < l2d < zero, (oracle, l2d, zero)
    assert quick.accuracy() >= 0.7  # the reader gets most of the messages' kind of event right
    assert quick.timings["l2d"]["bridge"] < 0.01  # seconds per step: the bridge is not the cost


@pytest.mark.model
def test_quick_example_the_channel_reader_and_the_gate(quick: Any) -> None:
    from instructmpc.integrations.examples import tank_events, tank_readers

    chosen = tank_readers.CHANNEL
    channel = quick.readers["channel"]
    assert channel["scoring"] == "channel" and channel["descriptions"] == tank_readers.WORDINGS["kinds"][chosen.wording]
    assert channel["calibration"] == (list(tank_events.CALIBRATION) if chosen.calibrated else [])
    assert (channel["examples"] != []) == chosen.examples
    cost = {m: float(quick.costs[m].sum()) for m in QUICK_METHODS}
    assert cost["oracle"] < cost["l2d_channel"] < cost["zero"], cost
    assert quick.accuracy("channel") >= 0.7
    lam = _check_gate(quick)  # the gate's λ is the documented rule's, in [0, 1]
    _check_gate(quick, "l2d_direct_gated")
    # the gated forecast is λ times the gated reader's: never worse than ignoring the text here
    assert cost["l2d_gated"] < cost["zero"], cost
    assert lam.min() < 1.0  # the gate did scale the forecast down at some step
    assert quick.reader_of("l2d_gated") == chosen.best_reader


@pytest.mark.model
def test_quick_example_writes_its_outputs(quick: Any, tmp_path: Any) -> None:
    from instructmpc.integrations.examples import tank

    out = tank.write_outputs(quick, tmp_path / "do-mpc", plot=False)
    rows = (out / "summary.csv").read_text().splitlines()
    head = rows[0].split(",")
    assert head[:4] == ["method", "episodes", "steps", "cost"] and "bridge_ms_per_step" in head
    table = {r.split(",")[0]: dict(zip(head, r.split(","), strict=True)) for r in rows[1:]}
    assert set(table) == set(QUICK_METHODS)
    assert float(table["l2d"]["cost"]) == pytest.approx(float(quick.costs["l2d"].sum()), rel=1e-5)
    assert float(table["zero"]["cost_vs_zero"]) == 1.0
    assert float(table["l2d"]["bridge_ms_per_step"]) > 0 and float(table["l2d"]["l2d_ms_per_step"]) > 0
    gated = quick.reader_of("l2d_gated")
    assert (
        table["l2d_gated"]["l2d_ms_per_step"] == table["l2d" if gated == "direct" else "l2d_channel"]["l2d_ms_per_step"]
    )
    assert float(table["oracle"]["l2d_ms_per_step"]) == 0.0
    for name in ("reader.csv", "reader_channel.csv"):
        assert (out / name).read_text().splitlines()[-1].startswith("all,30,")
    gate = [r.split(",") for r in (out / "gate.csv").read_text().splitlines()]
    assert gate[0][:4] == ["method", "episode", "lambda_first", "lambda_last"] and len(gate) == 3
    assert [r[0] for r in gate[1:]] == ["l2d_gated", "l2d_direct_gated"]
    for r in gate[1:]:  # one episode of 30 steps: the last 9 windows are still open
        assert float(r[2]) == 1.0 and int(r[-1]) == 30 - 9 and 0.0 <= float(r[5]) <= float(r[4]) <= 1.0


@pytest.mark.model
def test_forecast_mpc_runs_in_the_instructmpc_loop(dm: Any, reader: Any, quick: Any) -> None:
    from instructmpc.integrations.examples import tank_events, tank_plant

    lib = quick.library
    mpc = tank_plant.tank_mpc(tank_plant.tank_model())
    ctrl = bridge.ForecastMPC(mpc, {"inflow": 0})
    _setup(mpc)
    mpc.x0 = np.ones((1, 1))
    loop = im.InstructMPC(ctrl, reader, None, learning=False)
    ep = quick.episodes[0]
    plant, h = tank_plant.TankSimulator(), 1.0
    for t in range(4):
        q = loop.act(np.array([h]), ep.texts[t])
        h = plant.step(float(q[0]), ep.inflow[t])
        loop.observe(np.array([ep.inflow[t]]))
        fc = loop.last_forecast
        assert fc is not None and ctrl.forecast is fc
        np.testing.assert_allclose(fc.probabilities, quick.probabilities["direct"][0, t], atol=1e-9)
        assert float(mpc.opt_p_num["_tvp", 2, "inflow"]) == pytest.approx(float(fc.mean[2, 0]))
    assert tank_events.label(ep.phases[0], "kinds") in lib.names
