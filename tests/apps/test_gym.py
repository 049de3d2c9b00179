"""The Gymnasium environments (``instructmpc.gym``, ``docs/gym.md``): registration, spaces,
``check_env``, bad input, and seeded episodes that reproduce the runners' costs to 1e-9."""

from __future__ import annotations

import dataclasses
import itertools
import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers.deps import require

gym = require("gymnasium", "the gym extra")

import instructmpc as im  # noqa: E402
from instructmpc.errors import InstructMPCError, InvalidArgumentError, NonFiniteError, ShapeError  # noqa: E402
from instructmpc.experiments.robot import RobotExperiment, RobotExperimentConfig  # noqa: E402
from instructmpc.gym import ACTION_BOUND, BuildingEnergyEnv, RobotWindEnv, clean_context, context_space  # noqa: E402

DOCS = Path(__file__).resolve().parents[2] / "docs" / "gym.md"
#: the one warning check_env gives on the robot (documented in docs/gym.md): its action box is in
#: physical units (m per time unit²), not normalised to [-1, 1]
ROBOT_ACTION_WARNING = "we recommend using a symmetric and normalized space"


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(1.0, abs(b))


def _runner(tmp_path: Path, **overrides: Any) -> RobotExperiment:
    cfg = RobotExperimentConfig(history_episodes=100, **overrides)  # the fewest the factored set takes
    return RobotExperiment(cfg, tmp_path / "robot", progress=False)


def _robot_episode(env: Any, policy: Any, seed: int, e: int) -> tuple[float, np.ndarray]:
    """Sum of rewards and the inputs of the runner's episode ``(seed, e)`` with ``policy(obs) -> u``."""
    obs, _ = env.reset(seed=seed, options={"episode": e})
    total, inputs, done = 0.0, [], False
    while not done:
        u = policy(obs)
        obs, r, done, trunc, info = env.step(u)
        assert not trunc and not info["clipped"]
        total += r
        inputs.append(u)
    return total, np.array(inputs)


# --------------------------------------------------------------------------------------------
# Registration
# --------------------------------------------------------------------------------------------
def test_ids_are_registered_on_import_and_the_module_form_imports_the_module() -> None:
    """In a fresh process: before ``import instructmpc.gym`` the ids are unknown; the
    ``"instructmpc.gym:<id>"`` form imports the package itself, with or without the namespace."""
    code = (
        "import gymnasium\n"
        "try:\n"
        "    gymnasium.make('instructmpc/RobotWind-v0')\n"
        "except gymnasium.error.Error as e:\n"
        "    print('before', type(e).__name__)\n"
        "for i in ('instructmpc.gym:RobotWind-v0', 'instructmpc.gym:instructmpc/RobotWind-v0',\n"
        "          'instructmpc/BuildingEnergy-v0', 'BuildingEnergy-v0'):\n"
        "    print(i, type(gymnasium.make(i).unwrapped).__name__)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split("\n") == [
        "before NamespaceNotFound",
        "instructmpc.gym:RobotWind-v0 RobotWindEnv",
        "instructmpc.gym:instructmpc/RobotWind-v0 RobotWindEnv",
        "instructmpc/BuildingEnergy-v0 BuildingEnergyEnv",
        "BuildingEnergy-v0 BuildingEnergyEnv",
        "",
    ]


# --------------------------------------------------------------------------------------------
# The context space
# --------------------------------------------------------------------------------------------
def _robot_texts() -> set[str]:
    """Every sentence the robot's generator can write (each template, direction, strength, lead,
    calm report and distractor, in both orders), the few-shot examples and calibration texts."""
    from instructmpc.envs.robot import COMPASS
    from instructmpc.experiments.robot import texts as T
    from instructmpc.experiments.robot.config import CALIBRATION_CONTEXTS
    from instructmpc.experiments.robot.scenarios import STRENGTHS

    fams = T.TRAIN_FAMILIES + T.HELD_OUT_FAMILIES
    base = {T._gust_sentence(f, d, s, lead) for f, d, s, lead in itertools.product(fams, COMPASS, STRENGTHS, range(4))}
    base |= {c for f in fams for c in T._CALM_SENTENCES[f]}
    dis = {d.format(pct=p) for d in T._DISTRACTORS for p in range(20, 100, 10)}
    out = base | {f"{d} {b}" for d in dis for b in base} | {f"{b} {d}" for d in dis for b in base}
    return out | {c for c, _ in T.few_shot_examples()} | set(CALIBRATION_CONTEXTS)


def _energy_texts() -> set[str]:
    from instructmpc.experiments.energy import contexts as C

    out = {t for t, *_ in C.all_texts(range(C.N_FAMILIES))}
    return out | {t for t, _ in C.FEW_SHOT_WEATHER + C.FEW_SHOT_EVENT}


def test_every_generator_text_is_in_the_context_space_unchanged() -> None:
    space = context_space()
    texts = _robot_texts() | _energy_texts()
    assert len(texts) > 10_000
    for t in texts:
        assert clean_context(t) == t and space.contains(t), t
    # and what the generator actually writes in episodes (train and held-out families)
    for fams in (("radar", "operator", "adjective"), ("push", "station")):
        env = RobotWindEnv(RobotExperimentConfig(distractor_prob=0.9), families=fams)
        for e in range(5):
            env.reset(seed=1, options={"episode": e})
            assert set(env.contexts) <= texts


def test_what_a_person_writes_fits_the_context_space() -> None:
    space = context_space()
    person = "Böe aus Nordwest, 強風, ветер — in 2 Schritten! 🌬️ ½ «ok» ¿sí? naïve café"
    assert clean_context(person) == person and space.contains(person)
    assert clean_context("a\tb\n\nc\x00d\u200be\u00a0f  ") == "a b c d e f"  # the L2D's own sanitising
    assert clean_context("x\U000e0080y") == "x\ufffdy"  # an unassigned code point
    assert clean_context("w" * 5000) == "w" * 2000  # the L2D reads no more
    # every code point, in chunks: the cleaned text is always in the space
    cps = [chr(i) for i in range(sys.maxunicode + 1)]
    for i in range(0, len(cps), 1500):
        assert space.contains(clean_context("".join(cps[i : i + 1500])))
    with pytest.raises(InvalidArgumentError, match="must be a str"):
        clean_context(b"bytes")


# --------------------------------------------------------------------------------------------
# Robot: the runner's episodes, classic and oracle
# --------------------------------------------------------------------------------------------
def _policies(mpc: Any, env: Any) -> dict[str, Any]:
    """The runner's model-free rows as policies on the observations: classic (ŵ = 0) and the
    oracle (ŵ = the true disturbances of the next k steps, which only the privileged
    ``env.episode`` knows)."""

    def oracle(obs: dict[str, Any]) -> np.ndarray:
        t = obs["step"]
        return mpc.act(obs["state"], env.unwrapped.episode.w[t : t + mpc.horizon])

    return {"classic": lambda obs: mpc.act(obs["state"]), "oracle": oracle}


def test_robot_episodes_are_the_runners_and_reproduce_classic_and_oracle_costs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    umax = {"classic": 0.0, "oracle": 0.0}
    for seed in (0, 3, 11, 42, 7):
        ex = _runner(tmp_path / str(seed), seed=seed)
        env = gym.make("instructmpc/RobotWind-v0", config=ex.config)
        policies = _policies(ex.mpc, env)
        for e in range(20):
            ep, ctx = ex.episode(e)
            for method, policy in policies.items():
                ret, u = _robot_episode(env, policy, seed, e)
                assert env.unwrapped.contexts == ctx and np.array_equal(env.unwrapped.episode.w, ep.w)
                cost = ex.model_free(method, ep).cost
                assert _rel(-ret, cost) < 1e-9, (seed, e, method, -ret, cost)
                umax[method] = max(umax[method], float(np.abs(u).max()))
    # the runner's inputs never reach the action box (measured: classic ≈ 42, oracle ≈ 13)
    assert 0 < umax["oracle"] < umax["classic"] < ACTION_BOUND / 4, umax
    # warm-up episodes are the runner's too
    ep, ctx = ex.episode(2, warmup=True)
    env.reset(seed=ex.config.seed, options={"episode": 2, "warmup": True})
    assert env.unwrapped.contexts == ctx and np.array_equal(env.unwrapped.episode.w, ep.w)


def test_robot_reset_without_seed_continues_with_the_next_episode(tmp_path) -> None:  # type: ignore[no-untyped-def]
    ex = _runner(tmp_path, seed=5)
    env = RobotWindEnv(ex.config)
    env.reset()  # first reset: config.seed, episode 0
    assert env.contexts == ex.episode(0)[1]
    env.reset(seed=5, options={"episode": 3})
    _, info = env.reset()
    assert info == {"seed": 5, "episode": 4, "warmup": False} and env.contexts == ex.episode(4)[1]


def test_robot_rewards_are_the_stage_costs_and_the_terminal_cost_ends_the_episode(tmp_path) -> None:  # type: ignore[no-untyped-def]
    ex = _runner(tmp_path, T=30, horizon=5)
    env = RobotWindEnv(ex.config)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    xs, us, rewards = [obs["state"]], [], []
    for t in range(30):
        u = rng.uniform(-3, 3, 2)
        obs, r, term, _, info = env.step(u)
        assert term == (t == 29) and obs["step"] == t + 1 and ("terminal_cost" in info) == term
        assert np.array_equal(info["w"], env.episode.w[t])
        xs.append(obs["state"])
        us.append(u)
        rewards.append(r)
    from instructmpc.experiments.robot.runner import quadratic_cost

    P = ex.mpc.P
    assert _rel(-sum(rewards), quadratic_cost(np.array(xs), np.array(us), env.plant.Q, env.plant.R, P)) < 1e-12
    assert rewards[-1] == pytest.approx(-env.plant.stage_cost(xs[-2], us[-1]) - xs[-1] @ P @ xs[-1], rel=1e-12)
    with pytest.raises(InvalidArgumentError, match="call reset"):
        env.step(np.zeros(2))  # after the last step


# --------------------------------------------------------------------------------------------
# Energy: the runner's days, classic and oracle
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def energy_env():  # type: ignore[no-untyped-def]
    require("pvlib", "the energy extra")
    require("pvanalytics", "the energy extra")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # pvlib's own, on pandas
        env = BuildingEnergyEnv(days=3, carry_soc=False)
        env.reset(seed=0)
    return env


def _fixed_W(ex: Any, day: int, method: str) -> np.ndarray:
    """The runner's fixed forecasts: classic ŵ = 0, oracle the true w (today and tomorrow)."""
    return np.zeros((1, 48)) if method == "classic" else ex.scenarios.true_w(day)[None]


def _energy_days(env: Any, make_act: Any, options: dict[str, Any]) -> tuple[list[float], list[int], list[float]]:
    """Per-day reward sums, the days, and the SoC at each day's start, of one episode;
    ``make_act(day) -> act(obs) -> [u, g]`` is called at each day's first hour."""
    obs, _ = env.reset(seed=0, options=options)
    sums, days, starts, done = [], [], [], False
    while not done:
        if obs["hour"] == 0:
            day = env.unwrapped.episode_days[len(days)]
            act, total = make_act(day), 0.0
            days.append(day)
            starts.append(float(obs["soc"][0]))
        obs, r, done, _, info = env.step(act(obs))
        assert not info["clipped"]  # the runner's inputs are inside the box
        total += r
        if info["day_end"]:
            sums.append(total)
    return sums, days, starts


def test_energy_days_reproduce_the_runners_classic_and_oracle_costs(energy_env) -> None:  # type: ignore[no-untyped-def]
    from instructmpc.experiments.energy.simulate import fixed_forecast_policy

    env = energy_env
    ex = env.experiment
    assert ex.days == list(range(30, 1095))  # every day an experiment day: episodes are consecutive days
    for method in ("classic", "oracle"):
        ctrl = ex.controller("ce")

        def make_act(day: int, method: str = method, ctrl: Any = ctrl) -> Any:
            ctrl.reset()  # what simulate_day does at a day's start
            pol = fixed_forecast_policy(ctrl, _fixed_W(ex, day, method), [1.0])
            return lambda obs: pol(obs["soc"], obs["hour"])

        for e in (0, 17):
            sums, days, starts = _energy_days(env, make_act, {"episode": e})
            assert days == ex.days[3 * e : 3 * e + 3] and starts == [0.5] * 3
            for day, s in zip(days, sums, strict=True):
                res = ex.run_fixed(day, ex.controller("ce"), _fixed_W(ex, day, method), [1.0])
                assert _rel(-s, res.cost) < 1e-9, (method, day, -s, res.cost)


def test_energy_carried_soc_equals_the_runners_days_chained(energy_env) -> None:  # type: ignore[no-untyped-def]
    """With ``carry_soc=True`` each day starts where the last ended, and the episode's return is
    minus the runner's ``simulate_day`` costs with each day's ``soc0`` set to the previous end
    (their settlements telescope to the episode's one)."""
    from instructmpc.experiments.energy.simulate import fixed_forecast_policy, simulate_day

    ex = energy_env.experiment
    env = BuildingEnergyEnv(ex.config, days=4, carry_soc=True)

    def scenario_policy(ctrl: Any, day: int) -> Any:  # the scenario controller on uniform weights
        W, _ = ex.scenarios.joint_day(day)
        return fixed_forecast_policy(ctrl, W, np.full(len(W), 1.0 / len(W)))

    ctrl = ex.controller("scenario")

    def make_act(day: int) -> Any:
        ctrl.reset()
        pol = scenario_policy(ctrl, day)
        return lambda obs: pol(obs["soc"], obs["hour"])

    sums, days, starts = _energy_days(env, make_act, {"start": "2012-07-04"})
    assert ex.data.dates[days[0]] == "2012-07-04" and days == list(range(days[0], days[0] + 4))
    x, total = ex.config.soc0, 0.0
    for day, start in zip(days, starts, strict=True):
        assert start == x  # carried over, bit for bit
        c2 = ex.controller("scenario")
        cfg = dataclasses.replace(ex.config, soc0=x)
        res = simulate_day(
            cfg, ex.plant, ex.data.pv[day], ex.data.load[day], ex.prices, scenario_policy(c2, day), controller=c2
        )
        x, total = res.soc_end, total + res.cost
    assert _rel(-sum(sums), total) < 1e-9 and len({round(s, 6) for s in starts}) > 1


# --------------------------------------------------------------------------------------------
# check_env and bad input
# --------------------------------------------------------------------------------------------
def _gym_warnings(fn: Any) -> list[str]:
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", module="pvlib")  # pvlib's pandas deprecations (the data build)
        fn()
    return [str(w.message) for w in rec]


def test_check_env_passes_with_only_the_documented_warning() -> None:
    from gymnasium.utils.env_checker import check_env

    def robot() -> None:
        env = gym.make("instructmpc/RobotWind-v0")
        check_env(env.unwrapped)
        env.reset(seed=1)  # and the passive checker of gymnasium.make on a first reset and step
        env.step(env.action_space.sample())

    msgs = _gym_warnings(robot)
    assert len(msgs) >= 1 and all(ROBOT_ACTION_WARNING in m for m in msgs), msgs
    require("pvlib", "the energy extra")

    for action in ("u_g", "u"):

        def energy(action: str = action) -> None:
            env = gym.make("instructmpc/BuildingEnergy-v0", action=action)
            assert env.action_space.shape == ((2,) if action == "u_g" else (1,))
            check_env(env.unwrapped)
            env.reset(seed=1)
            env.step(env.action_space.sample())

        assert _gym_warnings(energy) == [], action


@pytest.mark.parametrize("kind", ["robot", "energy"])
def test_bad_input_raises_typed_errors_and_out_of_box_actions_are_clipped(kind: str, energy_env) -> None:  # type: ignore[no-untyped-def]
    env = RobotWindEnv() if kind == "robot" else BuildingEnergyEnv(energy_env.config, days=1)
    with pytest.raises(InvalidArgumentError, match="call reset"):
        env.step(np.zeros(2))
    with pytest.raises(gym.error.ResetNeeded):  # gymnasium.make's OrderEnforcing says it first
        gym.make(f"instructmpc/{'RobotWind' if kind == 'robot' else 'BuildingEnergy'}-v0").step(np.zeros(2))
    env.reset(seed=0)
    n = env.plant.T if kind == "robot" else 1
    for bad, err in (
        (np.zeros(3), ShapeError),
        (0.5, ShapeError),
        (np.zeros((2, 1)), ShapeError),
        ([np.nan, 0.0], NonFiniteError),
        ([0.0, np.inf], NonFiniteError),
        ("0.5, 0.5", InvalidArgumentError),
        (["1", "2"], InvalidArgumentError),
        ([None, 1.0], InvalidArgumentError),
        ({"u": 1.0}, InvalidArgumentError),
        ([1j, 0], InvalidArgumentError),
        ([[1.0], [2.0, 3.0]], InvalidArgumentError),
    ):
        with pytest.raises(err) as info:
            env.step(bad)
        assert isinstance(info.value, InstructMPCError) and isinstance(info.value, ValueError)
    for opts in ({"contexts": [1] * n}, {"contexts": "one string"}, {"contexts": ["a"] * (n + 1)}, {"nope": 1},
                 {"episode": -1}, {"episode": 1.5}):  # fmt: skip
        with pytest.raises(InvalidArgumentError):
            env.reset(options=opts)
    # a finite action outside the box is clipped, and says so
    big = np.array([1e6, -1e6])
    env.reset(seed=0)
    obs_big, r_big, *_, info_big = env.step(big)
    env.reset(seed=0)
    edge = np.clip(big, env.action_space.low, env.action_space.high)
    obs_edge, r_edge, *_, info_edge = env.step(edge)
    assert info_big["clipped"] and not info_edge["clipped"] and r_big == r_edge
    assert all(np.array_equal(obs_big[k], obs_edge[k]) for k in obs_big)
    # contexts given by a person are cleaned into the space
    obs, _ = env.reset(seed=0, options={"contexts": ["Böe\taus  Nordwest\n"] * n})
    assert obs["context"] == "Böe aus Nordwest" and env.observation_space.contains(obs)


def test_energy_battery_only_action_is_u_with_no_grid_serve(energy_env) -> None:  # type: ignore[no-untyped-def]
    """``action="u"``: ``[u]`` is the default layout's ``[u, 0]`` step for step, nothing is
    grid-served, and the deficit the battery cannot give is bought by the plant's recourse."""
    cfg = energy_env.config
    env_u, env_ug = BuildingEnergyEnv(cfg, days=2, action="u"), BuildingEnergyEnv(cfg, days=2)
    assert env_u.action_space.shape == (1,) and env_ug.action_space.shape == (2,)
    obs_u, _ = env_u.reset(seed=0, options={"episode": 5})
    obs_ug, _ = env_ug.reset(seed=0, options={"episode": 5})
    rng = np.random.default_rng(3)
    done = False
    while not done:
        u = float(rng.uniform(0.0, 1.0)) if rng.random() < 0.3 else 0.0
        obs_u, r_u, done, _, info_u = env_u.step(np.array([u]))
        obs_ug, r_ug, _, _, info_ug = env_ug.step(np.array([u, 0.0]))
        assert r_u == r_ug and info_u["flows"] == info_ug["flows"] and info_u["clipped"] is False
        assert all(np.array_equal(obs_u[k], obs_ug[k]) for k in obs_u)
        assert info_u["flows"]["grid_serve"] == 0.0
    # u = 0: the battery serves the deficits until it is empty, then the grid buys the rest
    obs, _ = env_u.reset(seed=0, options={"episode": 5})
    socs, deficits, served = [env_u.config.soc0], [], []
    for _ in range(48):
        price = float(obs["prices"][0])  # this hour's price
        obs, r, *_, info = env_u.step(np.zeros(1))
        fl = info["flows"]
        assert fl["grid_charge"] == 0.0 and fl["grid_serve"] == 0.0
        # the hour's purchases are the recourse alone (the settlement comes on top at the end)
        assert -r - info.get("settlement", 0.0) == pytest.approx(price * fl["grid_deficit"], abs=1e-12)
        socs.append(float(obs["soc"][0]))
        deficits.append(fl["grid_deficit"])
        served.append(max(0.0, fl["load"] - fl["pv"]))
    empty = [i for i in range(48) if socs[i + 1] == 0.0]
    assert empty, "the battery never ran empty: the recourse was not exercised"
    for i in range(48):
        if socs[i + 1] > 0.0 and served[i] < cfg.battery.max_discharge_kw * 0.9:
            assert deficits[i] == 0.0, i  # the battery could give it: nothing bought
    assert all(deficits[i] > 0.0 for i in empty if served[i] > 0.0)
    env_u.reset()
    with pytest.raises(ShapeError):
        env_u.step(np.zeros(2))
    with pytest.raises(InvalidArgumentError) as info_bad:
        BuildingEnergyEnv(cfg, days=1, action="g")  # type: ignore[arg-type]
    assert info_bad.value.argument == "action"


def test_energy_start_option(energy_env) -> None:  # type: ignore[no-untyped-def]
    env = BuildingEnergyEnv(energy_env.config, days=5)
    _, info = env.reset(seed=0, options={"start": "2011-01-01"})  # before the first experiment day
    assert info["dates"][0] == "2011-01-31" and info["episode"] is None and info["first"] == 0
    _, info = env.reset()  # the episode after
    assert info["episode"] == 1 and info["dates"][0] == "2011-02-05"
    for bad in ("2013-12-28", "July 4", 20120704):
        with pytest.raises(InvalidArgumentError, match="start"):
            env.reset(options={"start": bad})
    with pytest.raises(InvalidArgumentError, match="episode"):
        env.reset(options={"episode": env.episodes})
    with pytest.raises(InvalidArgumentError, match="options"):
        env.reset(options={"episode": 0, "start": "2012-01-01"})


# --------------------------------------------------------------------------------------------
# Zero-shot on the bundled model: the same costs as the runners
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def backend(request):  # type: ignore[no-untyped-def]
    """The bundled model, for scoring only: the suite's shared ``bundled_backend`` where
    ``tests/conftest.py`` has it, else loaded here once for this module."""
    try:
        return request.getfixturevalue("bundled_backend")
    except pytest.FixtureLookupError:
        pass
    require("torch", "the llm extra")
    require("transformers")
    from instructmpc.l2d.hf import HFCausalLMBackend

    return HFCausalLMBackend(None, batch_size=16)


@pytest.mark.model
def test_robot_zero_shot_reproduces_the_runner(tmp_path, backend) -> None:  # type: ignore[no-untyped-def]
    """The runner's zero-shot row (its own ``run_episode``) and ``im.InstructMPC`` driven by the
    environment's observations and ``info``, on one L2D (one cache of scores: the same
    probabilities), give the same cost."""
    ex = RobotExperiment(RobotExperimentConfig.quick(seed=4), tmp_path / "robot", progress=False)
    cfg = ex.config
    l2d = ex.make_l2d(calibrated=False, backend=backend)
    env = gym.make("instructmpc/RobotWind-v0", config=cfg)
    for e in (1,):  # one episode of the quick configuration (60 steps, three L2D modules)
        ep, ctx = ex.episode(e)
        runner = ex.run_episode(im.InstructMPC(ex.mpc, l2d, None, learning=False, episode_length=cfg.T), ep, ctx)
        loop = im.InstructMPC(ex.mpc, l2d, None, learning=False, episode_length=cfg.T)
        obs, _ = env.reset(seed=cfg.seed, options={"episode": e})
        ret, us, done = 0.0, [], False
        while not done:
            u = loop.act(obs["state"], obs["context"])
            obs, r, done, _, info = env.step(u)
            assert not info["clipped"]
            loop.observe(info["w"])
            ret, us = ret + r, [*us, u]
        loop.end_episode()
        assert _rel(-ret, runner.cost) < 1e-9, (e, -ret, runner.cost)
        umax = float(np.abs(np.array(us)).max())
        print(f"zero-shot episode {e}: max |u| = {umax:.1f}")
        assert umax < ACTION_BOUND / 4


@pytest.mark.model
def test_energy_zero_shot_reproduces_the_runner(energy_env, backend) -> None:  # type: ignore[no-untyped-def]
    """The runner's ``loop_day`` (both zero-shot rows) against the loop of docs/gym.md."""
    ex = energy_env.experiment
    joint = ex.make_l2d(backend)
    env = BuildingEnergyEnv(ex.config, days=2, carry_soc=False)
    for kind in ("ce", "scenario"):
        ctrl = ex.controller(kind)
        loop = im.InstructMPC(ctrl, joint, None, learning=False)
        obs, info = env.reset(seed=0, options={"episode": 40})
        ref = ex.controller(kind)  # the runner's zero-shot pass: one loop, one controller, loop_day per day
        ref_loop = im.InstructMPC(ref, joint, None, learning=False)
        runner = [ex.loop_day(ref_loop, d, ref, learn=False).cost for d in info["days"]]
        # the loop of docs/gym.md
        ctrl.reset()
        done, day_cost, costs = False, 0.0, []
        while not done:
            u = loop.act(obs["soc"], obs["context"], trajectories=info["trajectories"])
            obs, reward, done, _, info = env.step(u)
            assert not info["clipped"]
            loop.observe(info["w"], components=info["components"])
            day_cost -= reward
            if info["day_end"]:  # one loop episode per day, as the runner
                loop.end_episode()
                ctrl.reset()
                costs.append(day_cost)
                day_cost = 0.0
        assert len(costs) == 2 and all(_rel(a, b) < 1e-9 for a, b in zip(costs, runner, strict=True)), (costs, runner)


@pytest.mark.model
def test_the_docs_loop_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """docs/gym.md's loop in a quick configuration: 40 steps, no DPO round, but the pairs that
    the revealed disturbances of ``info`` build."""
    code = DOCS.read_text().split("```python\n", 1)[1].split("```", 1)[0]
    for old, new in (("T=240", "T=40"), ("range(3)", "range(1)"), ("threshold=240", "threshold=10_000")):
        assert code.count(old) == 1, old
        code = code.replace(old, new)
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         check=False, env={**os.environ, "INSTRUCTMPC_TORCH_THREADS": "1"})  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    episode, ret, pairs, rounds = res.stdout.split()
    assert episode == "0" and float(ret) < 0 and int(pairs) > 0 and rounds == "0", res.stdout
    assert (tmp_path / "runs" / "gym-robot" / "pairs.jsonl").exists()
