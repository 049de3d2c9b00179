"""The reading benchmark (``docs/results-reading.md``): the held-out families (size, labels, no
text of the training generators, the push convention), the metrics against brute-force loops,
the joint distributions, a quick run on the bundled model, the CLI's input errors, and the
docs' numbers against the committed run."""

from __future__ import annotations

import csv
import itertools
import json
import math
import re
import sys

import numpy as np
import pytest

from instructmpc.cli import main
from instructmpc.envs.robot import CALM, COMPASS, RobotTracking, compass_direction
from instructmpc.errors import InvalidArgumentError
from instructmpc.experiments.energy import contexts as E
from instructmpc.experiments.reading import (
    BASE_READERS,
    ReadingConfig,
    app_benchmark,
    energy_contexts,
    robot_contexts,
    run,
)
from instructmpc.experiments.reading.families import ENERGY_FAMILIES, ROBOT_CALM_FAMILIES, ROBOT_GUST_FAMILIES
from instructmpc.experiments.robot import texts as T
from instructmpc.experiments.robot.scenarios import SCENARIO_NAMES, STRENGTHS, TIMINGS
from instructmpc.l2d.evaluation import accuracy, brier_score, expected_calibration_error, log_loss, reading_scores
from tests.helpers.paths import DOCS, ROOT

_DESCR = {n: f"about {n}" for n in SCENARIO_NAMES}


# -- the families -------------------------------------------------------------------------------
def test_families_are_large_labelled_and_distinct() -> None:
    robot, energy = robot_contexts(), energy_contexts()
    assert len(robot) >= 200 and len(energy) >= 200
    assert len({c.text for c in robot}) == len(robot) and len({c.text for c in energy}) == len(energy)
    for c in robot:
        assert c.family in ROBOT_GUST_FAMILIES + ROBOT_CALM_FAMILIES
        if c.family in ROBOT_CALM_FAMILIES:
            assert (c.direction, c.timing, c.strength) == (CALM, None, None)
        else:
            assert c.direction in COMPASS and c.timing in TIMINGS and c.strength in STRENGTHS
    gusts = {(c.direction, c.timing, c.strength) for c in robot if not c.calm}
    assert gusts == set(itertools.product(COMPASS, TIMINGS, STRENGTHS))  # every combination
    assert {c.family for c in robot} == set(ROBOT_GUST_FAMILIES + ROBOT_CALM_FAMILIES)
    assert all(c.weather in E.WEATHER and c.event in E.EVENT_NAMES and c.family in ENERGY_FAMILIES for c in energy)
    assert {(c.weather, c.event) for c in energy} == set(itertools.product(E.WEATHER, E.EVENT_NAMES))
    # negations, too-far, elsewhere and past reports name a direction and must read calm
    for fam in ("negation", "too_far", "elsewhere", "past"):
        texts = [c.text for c in robot if c.family == fam]
        assert len(texts) >= 8 and all(re.search(r"north|south|east|west|\b[NSEW]{1,2}\b", t) for t in texts)


def _unit(direction: str) -> np.ndarray:
    """The unit vector whose compass octant is ``direction`` (found by search, not by formula)."""
    for deg in range(0, 360, 45):
        z = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        if compass_direction(z) == direction:
            return z
    raise AssertionError(direction)


def test_the_push_family_names_where_the_wind_blows_to() -> None:
    """A gust *from* the west (wind vector Z pointing west in compass_direction's convention)
    pushes the arm toward the east: the named direction is the octant of -Z."""
    push = [c for c in robot_contexts() if c.family == "push"]
    assert len(push) >= 16
    for c in push:
        toward = re.search(r"toward the (\w+)", c.text)
        assert toward is not None, c.text
        assert compass_direction(-_unit(toward.group(1))) == c.direction, c.text


def _sentences(text: str) -> set[str]:
    return {s.strip(" .").lower() for s in re.split(r"(?<=[.!?])\s+|\.\s*$", text) if s.strip(" .")}


def test_no_held_out_text_comes_from_the_generators() -> None:
    env = RobotTracking(T=240)
    gen = T.RobotContextGenerator(families=T.TRAIN_FAMILIES + T.HELD_OUT_FAMILIES, lead_steps=3, distractor_prob=0.5)
    produced: set[str] = set()
    for seed in range(4):
        rng = np.random.default_rng(seed)
        for _ in range(3):
            for text in gen.contexts(env.episode(rng), rng):
                produced |= _sentences(text)
    produced |= {s for ex, _ in T.few_shot_examples() for s in _sentences(ex)}
    ours = {s for c in robot_contexts() for s in _sentences(c.text)}
    assert len(produced) > 50 and not ours & produced
    energy_produced = {s for text, *_ in E.all_texts(range(E.N_FAMILIES)) for s in _sentences(text)}
    rng = np.random.default_rng(0)
    energy_produced |= {s for _ in range(200) for s in _sentences(make_context_text(rng))}
    ours_e = {s for c in energy_contexts() for s in _sentences(c.text)}
    assert len(energy_produced) > 40 and not ours_e & energy_produced


def make_context_text(rng: np.random.Generator) -> str:
    event = E.EVENT_NAMES[int(rng.integers(len(E.EVENT_NAMES)))]
    return E.make_context(rng, float(rng.uniform()), event, families=range(E.N_FAMILIES)).text


# -- the metrics ----------------------------------------------------------------------------------
def _random_rows(rng: np.random.Generator, n: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    logits = rng.normal(size=(n, s)) * rng.uniform(0.1, 4)
    p = np.exp(logits)
    return p / p.sum(axis=1, keepdims=True), rng.integers(0, s, size=n)


def _ece_loop(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    total = 0.0
    for b in range(bins):
        lo, hi = b / bins, (b + 1) / bins
        members = [i for i in range(len(y)) if lo < max(p[i]) <= hi or (b == 0 and max(p[i]) == 0)]
        if members:
            conf = sum(max(p[i]) for i in members) / len(members)
            acc = sum(1.0 for i in members if list(p[i]).index(max(p[i])) == y[i]) / len(members)
            total += len(members) * abs(acc - conf)
    return total / len(y)


@pytest.mark.parametrize("seed", range(6))
def test_metrics_match_loops(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p, y = _random_rows(rng, int(rng.integers(1, 60)), int(rng.integers(2, 12)))
    n = len(y)
    acc = sum(1 for i in range(n) if list(p[i]).index(max(p[i])) == y[i]) / n
    ll = -sum(math.log(p[i][y[i]]) for i in range(n)) / n
    brier = sum(sum((p[i][s] - (1.0 if s == y[i] else 0.0)) ** 2 for s in range(p.shape[1])) for i in range(n)) / n
    assert accuracy(p, y) == pytest.approx(acc)
    assert log_loss(p, y) == pytest.approx(ll)
    assert brier_score(p, y) == pytest.approx(brier)
    assert expected_calibration_error(p, y) == pytest.approx(_ece_loop(p, y))
    scores = reading_scores(p, y)
    assert scores["contexts"] == n and scores["ece"] == pytest.approx(_ece_loop(p, y))


def test_metrics_hand_computed() -> None:
    p = np.array([[0.7, 0.2, 0.1], [0.2, 0.5, 0.3], [1.0, 0.0, 0.0]])
    y = np.array([0, 2, 1])
    assert accuracy(p, y) == pytest.approx(1 / 3)
    assert log_loss(p, y) == pytest.approx(-(math.log(0.7) + math.log(0.3) + math.log(1e-12)) / 3)
    assert brier_score(p, y) == pytest.approx((0.09 + 0.04 + 0.01 + 0.04 + 0.25 + 0.49 + 1 + 1) / 3)
    # bins: 0.7 -> (0.6, 0.7] right; 0.5 -> (0.4, 0.5] wrong; 1.0 -> (0.9, 1] wrong
    assert expected_calibration_error(p, y) == pytest.approx((0.3 + 0.5 + 1.0) / 3)
    sure = np.eye(4)
    assert expected_calibration_error(sure, np.arange(4)) == 0.0 and brier_score(sure, np.arange(4)) == 0.0


@pytest.mark.parametrize(
    ("p", "y", "argument"),
    [
        (np.zeros((0, 3)), np.zeros(0, dtype=int), "probabilities"),
        (np.ones(3) / 3, np.zeros(1, dtype=int), "probabilities"),
        (np.array([[0.5, 0.6]]), np.array([0]), "probabilities"),
        (np.array([[np.nan, 1.0]]), np.array([0]), "probabilities"),
        (np.array([[0.5, 0.5]]), np.array([0, 1]), "truth"),
        (np.array([[0.5, 0.5]]), np.array([2]), "truth"),
        (np.array([[0.5, 0.5]]), np.array([-1]), "truth"),
        (np.array([[0.5, 0.5]]), np.array([0.0]), "truth"),
    ],
)
def test_metrics_reject_bad_input(p: np.ndarray, y: np.ndarray, argument: str) -> None:
    for fn in (accuracy, log_loss, brier_score, expected_calibration_error):
        with pytest.raises(InvalidArgumentError) as err:
            fn(p, y)
        assert err.value.argument == argument
    with pytest.raises(InvalidArgumentError, match="bins"):
        expected_calibration_error(np.array([[0.5, 0.5]]), np.array([0]), bins=0)


# -- the joint distributions -----------------------------------------------------------------------
def test_joint_distributions_and_truth() -> None:
    rng = np.random.default_rng(3)
    robot = app_benchmark("robot", _DESCR)
    n = len(robot.texts)
    probs = {m.name: _random_rows(rng, n, len(m.names))[0] for m in robot.modules}
    joint = robot.joint(probs)
    assert joint.shape == (n, 1 + 8 * 2 * 3) and np.allclose(joint.sum(axis=1), 1.0)
    names = [CALM] + [f"{d} {t} {s}" for d in SCENARIO_NAMES[1:] for t in TIMINGS for s in STRENGTHS]
    ctx = robot_contexts()
    for i in (0, 17, 150, n - 1):
        c = ctx[i]
        assert names[robot.joint_truth[i]] == (CALM if c.calm else f"{c.direction} {c.timing} {c.strength}")
        for j, name in enumerate(names):
            if name == CALM:
                want = probs["direction"][i, 0]
            else:
                d, t, s = name.split()
                want = (
                    probs["direction"][i, SCENARIO_NAMES.index(d)]
                    * probs["timing"][i, TIMINGS.index(t)]
                    * probs["strength"][i, STRENGTHS.index(s)]
                )
            assert joint[i, j] == pytest.approx(want)
    energy = app_benchmark("energy")
    pe = {m.name: _random_rows(rng, len(energy.texts), len(m.names))[0] for m in energy.modules}
    je = energy.joint(pe)
    day = energy_contexts()[5]
    w, e = E.WEATHER.index(day.weather), E.EVENT_NAMES.index(day.event)
    assert je[5, energy.joint_truth[5]] == pytest.approx(pe["weather"][5, w] * pe["event"][5, e])
    assert energy.calm.sum() == sum(c.event == "normal" for c in energy_contexts())
    with pytest.raises(InvalidArgumentError, match="direction_descriptions"):
        app_benchmark("robot")


# -- a quick run on the bundled model ------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_run(bundled_backend, tmp_path_factory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("reading")
    info = run(
        ReadingConfig(rounds=False, limit=3, batch_size=8),
        out,
        log=lambda _: None,
        backends={"bundled": bundled_backend},
    )
    return out, info


def _rows(path) -> list[dict[str, str]]:  # type: ignore[no-untyped-def]
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.model
def test_quick_run_writes_consistent_outputs(quick_run, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    out, info = quick_run
    rows = _rows(out / "reading.csv")
    assert {(r["app"], r["reader"]) for r in rows} == {(a, rd) for a in ("robot", "energy") for rd in BASE_READERS}
    assert len(rows) == len(BASE_READERS) * (4 + 3)  # robot: 3 modules + joint; energy: 2 + joint
    arrays = np.load(out / "probabilities.npz")
    for r in rows:
        if r["module"] == "joint":
            continue
        p = arrays[f"{r['model']}|{r['app']}|{r['reader']}|{r['module']}"]
        y = arrays[f"{r['app']}|truth|{r['module']}"]
        assert p.shape[0] == 6 and np.allclose(p.sum(axis=1), 1.0)
        has = y >= 0
        assert int(r["contexts"]) == has.sum()
        assert float(r["accuracy"]) == pytest.approx(float(np.mean(p[has].argmax(1) == y[has])), abs=5e-5)
    robot_dir = {r["reader"]: r for r in rows if r["app"] == "robot" and r["module"] == "direction"}
    assert robot_dir["direct"]["calm_contexts"] == "3" and robot_dir["direct"]["gust_contexts"] == "3"
    assert (out / "reading.png").stat().st_size > 10_000 and (out / "families.csv").exists()
    assert {p["reader"] for p in info["parts"] if "reader" in p} == set(BASE_READERS)
    assert json.loads((out / "run.json").read_text())["contexts"] == {"robot": 6, "energy": 6}


@pytest.mark.model
def test_quick_run_direct_reader_matches_a_fresh_l2d(quick_run, bundled_backend) -> None:  # type: ignore[no-untyped-def]
    """The benchmark's direct reader is the loop's: the experiment's task line, the paper's template."""
    from instructmpc.l2d import LanguageToDistribution

    out, _ = quick_run
    arrays = np.load(out / "probabilities.npz")
    texts = list(arrays["robot|texts"])
    l2d = LanguageToDistribution({n: np.zeros((1, 1)) for n in SCENARIO_NAMES}, T.DIRECTION_TASK, bundled_backend)
    fresh = np.vstack([l2d.probabilities([t]) for t in texts])  # one at a time: no batching
    assert np.allclose(fresh, arrays["SmolLM2-135M-Instruct|robot|direct|direction"], atol=1e-4)


# -- the command line -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--limit", "0"], "--limit"),
        (["--model", "/no/such/model.gguf"], "--model"),
        (["--apps", "moon"], "--apps"),
        (["--robot-adapters", "/no/such/dir"], "--robot-adapters"),
        (["--threads", "0"], "--threads"),
    ],
)
def test_cli_bad_arguments_are_one_line(args: list[str], option: str, capsys, tmp_path) -> None:  # type: ignore[no-untyped-def]
    code = main(["reading", "--out", str(tmp_path), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"instructmpc reading: error: {option}: "), err
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize(("module", "extra"), [("matplotlib", "plots"), ("torch", "llm")])
def test_cli_missing_extra_is_one_line(module: str, extra: str, capsys, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now fails as if not installed
    assert main(["reading", "--no-rounds", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"needs the `{extra}` extra" in err, err


def test_cli_help_lists_reading(capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "reading" in capsys.readouterr().out


# -- the write-up quotes the committed run ---------------------------------------------------------
_DOC_MODELS = {"SmolLM2-135M": "SmolLM2-135M-Instruct", "Gemma-3 270M": "gemma-3-270m-q4_k_m"}
#: table marker in docs/results-reading.md -> (app, the (module, column) of each value cell)
_DOC_TABLES: dict[str, tuple[str, list[tuple[str, str]]]] = {
    "**Robot: accuracy**": (
        "robot",
        [
            ("direction", "gust_accuracy"),
            ("direction", "calm_accuracy"),
            ("timing", "accuracy"),
            ("strength", "accuracy"),
            ("joint", "gust_accuracy"),
            ("joint", "accuracy"),
        ],
    ),
    "**Robot: calibration**": (
        "robot",
        [(m, c) for m in ("direction", "joint") for c in ("log_loss", "brier", "ece")],
    ),
    "**Energy**": (
        "energy",
        [
            ("weather", "accuracy"),
            ("event", "accuracy"),
            ("event", "calm_accuracy"),
            ("joint", "accuracy"),
            ("joint", "log_loss"),
            ("joint", "brier"),
            ("joint", "ece"),
        ],
    ),
}
_RESULTS = ROOT / "results" / "reading"
_SUBSET = _RESULTS / "subset"  # both models with every reader on 32 contexts per application
#: the subset run's tables: marker -> the main table whose columns they have
_SUBSET_TABLES = {"**Subset: robot**": "**Robot: accuracy**", "**Subset: energy**": "**Energy**"}


def _doc_table(raw: str, marker: str) -> list[list[str]]:
    """The cells of the first table after ``marker`` (header and separator dropped)."""
    lines = raw[raw.index(marker) :].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    table = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        table.append([c.strip().strip("*") for c in line.strip().strip("|").split("|")])
    return table


def _committed(root=_RESULTS) -> dict[tuple[str, str, str, str], dict[str, str]]:  # type: ignore[no-untyped-def]
    return {(r["app"], r["model"], r["reader"], r["module"]): r for r in _rows(root / "reading.csv")}


def _check_table(table: list[list[str]], rows, app: str, cols: list[tuple[str, str]], marker: str) -> None:  # type: ignore[no-untyped-def]
    assert len(table) == len({(m, r) for a, m, r, _ in rows if a == app})  # every model x reader
    for model, reader_cell, *cells in table:
        reader = reader_cell.replace(" (default)", "")
        for (module, col), cell in zip(cols, cells, strict=True):
            assert cell == _two(rows[(app, _DOC_MODELS[model], reader, module)][col]), (marker, model, reader, col)


def _two(value: str) -> str:
    return f"{float(value):.2f}" if value != "" else "–"


def test_the_docs_quote_the_committed_results() -> None:
    raw = (DOCS / "results-reading.md").read_text()
    doc = " ".join(raw.split())
    rows = _committed()
    for marker, (app, cols) in _DOC_TABLES.items():
        table = _doc_table(raw, marker)
        assert sum("(default)" in row[1] for row in table) == 1  # the table says which reader is the default
        _check_table(table, rows, app, cols, marker)
    subset = _committed(_SUBSET)
    for marker, like in _SUBSET_TABLES.items():
        app, cols = _DOC_TABLES[like]
        _check_table(_doc_table(raw, marker), subset, app, cols, marker)
    s_info = json.loads((_SUBSET / "run.json").read_text())
    assert s_info["config"]["rounds"] is False and s_info["config"]["limit"] == 16
    assert s_info["contexts"] == {"robot": 32, "energy": 32} and f"the subset run took {s_info['seconds']:.0f} s" in doc
    for part in s_info["parts"]:
        if part.get("reader") in ("direct", "channel"):
            label = next(k for k, v in _DOC_MODELS.items() if v == part["model"])
            assert f"| {label} | {part['app']} {part['reader']} (subset) | {part['seconds']:.0f} |" in raw
    # the targets of issue 17, item 5
    smol = "SmolLM2-135M-Instruct"
    best_direction = max(
        (rows[("robot", smol, r, "direction")] for r in BASE_READERS if ("robot", smol, r, "direction") in rows),
        key=lambda r: float(r["gust_accuracy"]),
    )
    rounds = sorted(r for a, m, r, _ in rows if a == "robot" and m == smol and r.startswith("round-"))
    last = rows[("robot", smol, rounds[-1], "joint")]
    for quoted in (
        f"direction at gust steps {_two(best_direction['gust_accuracy'])} ({best_direction['reader']})",
        f"calm accuracy {_two(best_direction['calm_accuracy'])}",
        f"joint accuracy at gust steps after {rounds[-1]}: {_two(last['gust_accuracy'])}",
    ):
        assert quoted in doc, quoted
    channel_calm = float(rows[("robot", smol, "channel", "direction")]["calm_accuracy"])
    assert f"calls {1 - channel_calm:.2f} of the calm contexts a gust" in doc
    assert f"which the channel reader produces for {1 - channel_calm:.2f} of the calm contexts" in doc
    families = {
        (r["reader"], r["family"]): r
        for r in _rows(_RESULTS / "families.csv")
        if r["app"] == "robot" and r["model"] == smol and r["module"] == "direction"
    }
    table = _doc_table(raw, "**Robot: direction accuracy per family**")
    assert [row[0] for row in table] == [*ROBOT_GUST_FAMILIES, *ROBOT_CALM_FAMILIES]
    for family, contexts, *cells in table:
        assert contexts == families[("direct", family)]["contexts"]
        for reader, cell in zip(("direct", "channel", "round-3"), cells, strict=True):
            assert cell == _two(families[(reader, family)]["accuracy"]), (family, reader)
    info = json.loads((_RESULTS / "run.json").read_text())
    assert f"took {info['seconds']:.0f} s" in doc
    assert (
        f"load average {info['load_average'][0]:.2f} at the start and {info['load_average'][1]:.2f} at the end" in doc
    )
    assert info["contexts"] == {"robot": 224, "energy": 224} and info["config"]["limit"] is None
    for part in info["parts"]:
        if part.get("part") == "load" or part.get("reader") in ("direct", "channel"):
            label = next(k for k, v in _DOC_MODELS.items() if v == part["model"])
            what = "load" if part.get("part") == "load" else f"{part['app']} {part['reader']}"
            assert f"| {label} | {what} | {part['seconds']:.0f} |" in raw, (label, what)
