"""The tank example: a do-mpc MPC whose inflow forecast comes from the operator's messages.

Run ``python -m instructmpc.integrations.examples.tank --out results/do-mpc`` (``--quick`` for a
short check). One do-mpc MPC (:mod:`.tank_plant`), several sources of its ``inflow`` forecast, the
same episodes (:mod:`.tank_events`) for each:

- ``zero``: no forecast (the tvp is 0: what the MPC does without the text);
- ``l2d``: the direct L2D's forecast mean ``Σ_s p(s | message) w^s`` (bundled SmolLM2-135M, the
  few-shot examples and contextual calibration of :mod:`.tank_events`), through
  :class:`~instructmpc.integrations.do_mpc.ForecastMPC`;
- ``l2d_robust``: the same L2D, multi-stage MPC (``n_robust = 1``) whose branches follow its two
  most probable scenarios (:class:`~instructmpc.integrations.do_mpc.ScenarioBranches`, rule
  ``"top"``; do-mpc weighs them equally);
- ``l2d_stochastic``: multi-stage with four branches shared out in proportion to the
  probabilities (rule ``"proportional"``, scenarios below ``p = 0.1`` left out);
- ``l2d_channel``: the channel L2D (``scoring="channel"``, one sentence per scenario, the variant
  chosen on the scenario history's messages: :mod:`.tank_readers`), certainty equivalence;
- ``l2d_gated``: the forecast of the reader chosen on the history (``config.gate_reader``) scaled
  by an :class:`~instructmpc.TrustGate` (loss ``"mse"``, adaptive step), driven through
  ``im.InstructMPC(ForecastMPC(...), l2d, None, learning=False, gate=...)``; the gate's state is
  carried across the episodes in their order (it starts at ``λ = gate_lam0`` in episode 0);
- ``l2d_direct_gated``: the same gate on the direct reader (what it does on a softer reader);
- ``perfect_reader``: all probability on the message's true scenario (the best any reader can do
  with these scenarios);
- ``oracle``: the true future inflow (what no forecast can beat).

Outputs in ``--out`` (:mod:`.tank_outputs`): ``summary.csv`` (per method: total cost, cost
relative to ``zero``, levels, and the measured per-step costs of the bridge, the solver and the
L2D), ``episodes.csv``, ``reader.csv`` / ``reader_channel.csv`` (the readers' accuracy),
``gate.csv`` (λ per gated method and episode), ``run.json`` and ``tank.png``.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...errors import InvalidArgumentError, check_int, check_real
from ...l2d.core import LanguageToDistribution
from ...l2d.scenarios import ScenarioLibrary
from ...loop.forecast import Forecast
from ...loop.gate import TrustGate
from ...loop.instructmpc import InstructMPC
from ..do_mpc import ForecastMPC, ScenarioBranches, import_do_mpc
from . import tank_events as ev
from . import tank_readers as rd
from .tank_outputs import summary_rows, write_outputs
from .tank_plant import H_REF, Q_EQ, TankSimulator, closed_loop_cost, tank_model, tank_mpc

__all__ = ["METHODS", "TankConfig", "TankResult", "main", "make_reader", "run", "summary_rows", "write_outputs"]

METHODS: tuple[str, ...] = (
    "zero",
    "l2d",
    "l2d_robust",
    "l2d_stochastic",
    "l2d_channel",
    "l2d_gated",
    "l2d_direct_gated",
    "perfect_reader",
    "oracle",
)
#: The reader each method reads the messages with ("" for none); ``l2d_gated``'s is the config's.
_READER = {
    "l2d": "direct",
    "l2d_robust": "direct",
    "l2d_stochastic": "direct",
    "l2d_channel": "channel",
    "l2d_direct_gated": "direct",
}
#: The methods whose forecast goes through a TrustGate.
GATED: tuple[str, ...] = ("l2d_gated", "l2d_direct_gated")
make_reader = rd.make_reader


@dataclass(frozen=True)
class TankConfig:
    """Settings of the tank example (defaults: the committed run of ``results/do-mpc``).

    Attributes:
        episodes: evaluation episodes (episode ``e`` is drawn with ``default_rng([seed, e])``).
        T: steps (minutes) per episode.
        seed: master seed of the evaluation episodes (the scenario history uses its own).
        n_horizon: the MPC's horizon (steps); the scenarios have ``k = n_horizon`` steps and the
            bridge holds the last one for the terminal entry.
        scenarios: ``"kinds"`` (quiet / surge / draw) or ``"phases"`` (with soon / now).
        methods: which of :data:`METHODS` to run.
        robust_branches, robust_min_probability: branches (rule ``"top"``) and threshold of
            ``l2d_robust`` (see :func:`~instructmpc.integrations.do_mpc.select_branches`).
        stochastic_branches, stochastic_min_probability: the same for ``l2d_stochastic`` (rule
            ``"proportional"``).
        channel_wording, channel_examples, channel_calibrated: the channel reader
            (:func:`~.tank_readers.make_channel_reader`); the defaults are the variant chosen on
            the history (``results/do-mpc/channel_selection.csv``, :data:`~.tank_readers.CHANNEL`).
        gate_reader: ``"direct"`` or ``"channel"``: the reader ``l2d_gated`` gates (default: the
            one with the smaller forecast error on the history).
        gate_lam0: the gate's λ at the first step of episode 0.
        timing_messages: messages of episode 0 read one per call on a cold cache to measure each
            reader's online time per message; all messages are then read in batches (the same
            probabilities, faster).
    """

    episodes: int = 4
    T: int = 90
    seed: int = 0
    n_horizon: int = 10
    scenarios: str = "kinds"
    methods: tuple[str, ...] = METHODS
    robust_branches: int = 2
    robust_min_probability: float = 0.0
    stochastic_branches: int = 4
    stochastic_min_probability: float = 0.1
    channel_wording: str = rd.CHANNEL.wording
    channel_examples: bool = rd.CHANNEL.examples
    channel_calibrated: bool = rd.CHANNEL.calibrated
    gate_reader: str = rd.CHANNEL.best_reader
    gate_lam0: float = 1.0
    timing_messages: int = 20

    def __post_init__(self) -> None:
        for name in ("episodes", "T", "n_horizon", "robust_branches", "stochastic_branches", "timing_messages"):
            check_int(name, getattr(self, name))
        for name in ("robust_min_probability", "stochastic_min_probability", "gate_lam0"):
            check_real(name, getattr(self, name), minimum=0.0, maximum=1.0)
        check_int("seed", self.seed, minimum=0)
        ev.label("quiet", self.scenarios)
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise InvalidArgumentError("methods", f"expected a non-empty subset of {METHODS}, got {self.methods}")
        if self.gate_reader not in ("direct", "channel"):
            raise InvalidArgumentError("gate_reader", f"must be 'direct' or 'channel', got {self.gate_reader!r}")
        if "channel" in self.readers() and self.channel_wording not in rd.WORDINGS[self.scenarios]:
            raise InvalidArgumentError(
                "channel_wording",
                f"expected one of {sorted(rd.WORDINGS[self.scenarios])}, got {self.channel_wording!r}",
            )

    def readers(self) -> tuple[str, ...]:
        """The readers the methods need, in the order ``("direct", "channel")``."""
        used = {_READER.get(m, self.gate_reader if m == "l2d_gated" else "") for m in self.methods}
        return tuple(r for r in ("direct", "channel") if r in used)


#: A short configuration for tests and ``--quick``: one episode of 30 minutes (two or three events).
QUICK = TankConfig(episodes=1, T=30, methods=("zero", "l2d", "oracle"))


@dataclass
class TankResult:
    """What :func:`run` measured.

    Attributes:
        config: the settings.
        costs: ``{method: (episodes,)}`` closed-loop cost per episode (m², see
            :func:`~instructmpc.integrations.examples.tank_plant.closed_loop_cost`).
        levels, flows: ``{method: (episodes, T)}`` level after each step (m), pump flow (m³/min).
        timings: ``{method: {"bridge": s, "solve": s}}`` mean seconds per step.
        l2d_seconds: ``{reader: s}`` mean seconds of the reader per message (one message per
            call on a cold cache, as online; ``timing_messages`` of them).
        probabilities: ``{reader: (episodes, T, S)}`` each reader's probabilities.
        lambdas: ``{gated method: (episodes, T)}`` the gate's λ at each step (what the step was
            gated with).
        gate_updates: ``{gated method: [updates]}`` the gate's gradient steps applied by the end
            of each episode.
        gate: ``{gated method: {...}}`` the gate's settings and end state (for ``run.json``).
        readers: each reader's prompt settings (for ``run.json``).
        load_average: the machine's 1-minute load average at the start and the end of the run
            (the timings depend on it: the cores may be shared).
        seconds: the run's wall time.
        episodes: the episodes.
        library: the scenarios.
        model: the language model's identifier.
    """

    config: TankConfig
    costs: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    levels: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    flows: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    timings: dict[str, dict[str, float]] = field(default_factory=dict)
    l2d_seconds: dict[str, float] = field(default_factory=dict)
    probabilities: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    lambdas: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    gate_updates: dict[str, list[int]] = field(default_factory=dict)
    gate: dict[str, dict[str, Any]] = field(default_factory=dict)
    readers: dict[str, dict[str, Any]] = field(default_factory=dict)
    episodes: list[ev.TankEpisode] = field(default_factory=list)
    library: ScenarioLibrary | None = None
    model: str = ""
    load_average: list[float] = field(default_factory=list)
    seconds: float = float("nan")

    def reader_of(self, method: str) -> str:
        """The reader ``method`` reads the messages with (``""``: none)."""
        return self.config.gate_reader if method == "l2d_gated" else _READER.get(method, "")

    def accuracy(self, reader: str = "direct") -> float:
        """Fraction of messages whose most probable scenario (for ``reader``) is the true one."""
        assert self.library is not None
        truth = [self.library.index(ev.label(ph, self.config.scenarios)) for e in self.episodes for ph in e.phases]
        P = self.probabilities[reader].reshape(-1, len(self.library))
        return float(np.mean(P.argmax(axis=1) == np.array(truth)))


def _setup(mpc: Any) -> None:
    """``mpc.setup()`` and the initial state: the tank at its setpoint, the pump at its steady flow."""
    with warnings.catch_warnings():
        # do-mpc 5.1's setup calls numpy on CasADi values, which CasADi 3.8 warns about once
        warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function", category=FutureWarning)
        mpc.setup()
    mpc.x0 = np.array([[H_REF]])
    mpc.u0 = np.array([[Q_EQ]])  # the pump was running at its steady flow: no move penalised at t = 0
    mpc.set_initial_guess()


def _controller(method: str, cfg: TankConfig) -> ForecastMPC:
    """A fresh do-mpc MPC (no warm start carried between episodes) wrapped for the bridge."""
    if method in ("l2d_robust", "l2d_stochastic"):
        robust = method == "l2d_robust"
        branches = ScenarioBranches(
            "inflow",
            cfg.robust_branches if robust else cfg.stochastic_branches,
            [0],
            rule="top" if robust else "proportional",
            min_probability=cfg.robust_min_probability if robust else cfg.stochastic_min_probability,
        )
        mpc = tank_mpc(tank_model(branches), n_horizon=cfg.n_horizon, n_robust=1)
        ctrl = ForecastMPC(mpc, {}, branches=branches)
    else:
        mpc = tank_mpc(tank_model(), n_horizon=cfg.n_horizon)
        ctrl = ForecastMPC(mpc, {"inflow": 0})
    _setup(mpc)
    return ctrl


class _EpisodeMPC:
    """The gated loop's controller: a fresh :class:`ForecastMPC` per episode (as the other rows
    get), behind the one controller the :class:`~instructmpc.InstructMPC` loop holds."""

    def __init__(self, cfg: TankConfig) -> None:
        self.cfg = cfg
        self.horizon = cfg.n_horizon
        self.current = _controller("l2d", cfg)

    def new_episode(self) -> None:
        self.current = _controller("l2d", self.cfg)

    def act(self, x: NDArray[np.float64], forecast: Forecast) -> NDArray[np.float64]:
        return self.current.act(x, forecast)


def _forecasts(
    method: str, ep: ev.TankEpisode, p: NDArray[np.float64], lib: ScenarioLibrary, cfg: TankConfig
) -> list[Forecast | NDArray[np.float64] | None]:
    """Each step's forecast for ``method``."""
    T = ep.T
    if method == "zero":
        return [None] * T
    if method == "oracle":  # the true inflow; nothing flows after the episode's end
        padded = np.concatenate([ep.inflow, np.zeros(cfg.n_horizon + 1)])
        return [padded[t : t + cfg.n_horizon + 1, None] for t in range(T)]
    if method == "perfect_reader":
        p = np.eye(len(lib))[[lib.index(ev.label(ph, cfg.scenarios)) for ph in ep.phases]]
    W = lib.trajectories
    return [Forecast(lib.names, p[t], W, np.einsum("s,skn->kn", p[t], W), t, ep.texts[t]) for t in range(T)]


def _make_readers(cfg: TankConfig, lib: ScenarioLibrary, model: Any) -> dict[str, LanguageToDistribution]:
    """The readers ``cfg``'s methods need, on one model (``model``: as :func:`run`'s)."""
    if isinstance(model, LanguageToDistribution):
        direct = model
        if direct.names != lib.names:
            raise InvalidArgumentError("model", f"the L2D's scenarios {direct.names} are not {lib.names}")
    else:
        direct = rd.make_reader(lib, cfg.scenarios, model)
    out = {"direct": direct}
    if "channel" in cfg.readers():
        out["channel"] = rd.make_channel_reader(
            lib,
            cfg.scenarios,
            direct.backend,
            wording=cfg.channel_wording,
            examples=cfg.channel_examples,
            calibrated=cfg.channel_calibrated,
        )
    return {r: out[r] for r in cfg.readers()}


def _read(res: TankResult, readers: dict[str, LanguageToDistribution], say: Any) -> None:
    """Every reader's probabilities of every message, and its online time per message."""
    cfg = res.config
    texts = [t for ep in res.episodes for t in ep.texts]
    for name, reader in readers.items():
        cold = reader.with_backend(reader.backend)  # empty caches: the timed messages are read afresh
        cold.probabilities([ev.CALIBRATION[0]])  # untimed: the one-off content-free scores of calibration
        spent = []
        for text in texts[: cfg.timing_messages]:  # one message per call, as the loop does online
            start = time.perf_counter()
            cold.probabilities([text])
            spent.append(time.perf_counter() - start)
        res.l2d_seconds[name] = float(np.mean(spent))
        P = reader.probabilities(texts)  # batched; the reader's cache keeps them for the gated loop
        res.probabilities[name] = P.reshape(cfg.episodes, cfg.T, -1)
        res.readers[name] = {
            "scoring": reader.scoring,
            "task": reader.task,
            "examples": [list(e) for e in reader.examples],
            "calibration": list(reader.calibration),
            "descriptions": dict(reader.descriptions),
        }
        say(
            f"{name} reader: {res.accuracy(name):.0%} of the messages read right, "
            f"{1000 * res.l2d_seconds[name]:.0f} ms per message"
        )


def _run_gated(res: TankResult, method: str, reader: LanguageToDistribution) -> dict[str, list[Any]]:
    """A gated method: one InstructMPC loop with a TrustGate over the episodes in order."""
    cfg = res.config
    gate = TrustGate(lam0=cfg.gate_lam0, step="adaptive", loss="mse")
    ctrl = _EpisodeMPC(cfg)
    loop = InstructMPC(ctrl, reader, None, learning=False, gate=gate)
    out: dict[str, list[Any]] = {"levels": [], "flows": [], "costs": [], "bridge": [], "solve": [], "lambdas": []}
    for e, ep in enumerate(res.episodes):
        if e:
            ctrl.new_episode()
        plant = TankSimulator(H_REF)
        h, hs, qs, lams = H_REF, [], [], []
        for t, text in enumerate(ep.texts):
            lams.append(float(gate.lam[0]))  # the λ this step is gated with
            q = float(loop.act(np.array([h]), text)[0])
            h = plant.step(q, ep.inflow[t])
            loop.observe(np.array([ep.inflow[t]]))
            hs.append(h)
            qs.append(q)
        loop.end_episode()
        out["levels"].append(hs)
        out["flows"].append(qs)
        out["lambdas"].append(lams)
        out["costs"].append(closed_loop_cost(np.array(hs), np.array(qs)))
        out["bridge"] += ctrl.current.timings["bridge"]
        out["solve"] += ctrl.current.timings["solve"]
        res.gate_updates.setdefault(method, []).append(int(gate.stats["updates"]))
    res.lambdas[method] = np.array(out["lambdas"])
    res.gate[method] = {
        "reader": res.reader_of(method),
        "lam0": cfg.gate_lam0,
        "loss": gate.loss,
        "step": gate.step,
        "k": gate.k,
        "g0_used": gate.g0_used,
        "lambda_end": float(gate.lam[0]),
        "updates": int(gate.stats["updates"]),
        "projections": int(gate.stats["projections"]),
        "warm_up": "none: the gate starts at lam0 in episode 0; its state is carried across the episodes in order",
    }
    return out


def run(config: TankConfig = TankConfig(), *, model: Any = None, log: Any = print) -> TankResult:
    """Run every method of ``config`` on the same episodes.

    Args:
        config: the settings.
        model: the L2D's model (``None``: the bundled SmolLM2-135M-Instruct), or the direct
            :class:`~instructmpc.l2d.LanguageToDistribution` to reuse (its scenarios must be
            ``config``'s); the channel reader is built on its model.
        log: progress printer (``None`` for silence).
    """
    import_do_mpc()  # the clear error first, before the language model is loaded
    say = log or (lambda *a: None)
    cfg = config
    started = time.perf_counter()
    lib = ev.scenario_library(cfg.n_horizon, cfg.scenarios)
    res = TankResult(cfg, library=lib, load_average=[_load()])
    res.episodes = [ev.episode(np.random.default_rng([cfg.seed, e]), cfg.T) for e in range(cfg.episodes)]
    readers: dict[str, LanguageToDistribution] = {}
    if cfg.readers():
        readers = _make_readers(cfg, lib, model)
        first = next(iter(readers.values()))
        res.model = str(getattr(first.backend, "identifier", type(first.backend).__name__))
        _read(res, readers, say)
    for method in cfg.methods:
        if method in GATED:
            got = _run_gated(res, method, readers[res.reader_of(method)])
            costs, levels, flows, bridge, solve = (got[k] for k in ("costs", "levels", "flows", "bridge", "solve"))
        else:
            costs, levels, flows, bridge, solve = [], [], [], [], []
            reader = res.reader_of(method)
            for e, ep in enumerate(res.episodes):
                ctrl = _controller(method, cfg)
                plant = TankSimulator(H_REF)
                h, hs, qs = H_REF, [], []
                p = res.probabilities[reader][e] if reader else np.zeros((cfg.T, len(lib)))
                for t, fc in enumerate(_forecasts(method, ep, p, lib, cfg)):
                    q = float(ctrl.act(np.array([h]), fc)[0])
                    h = plant.step(q, ep.inflow[t])
                    hs.append(h)
                    qs.append(q)
                levels.append(hs)
                flows.append(qs)
                costs.append(closed_loop_cost(np.array(hs), np.array(qs)))
                bridge += ctrl.timings["bridge"]
                solve += ctrl.timings["solve"]
        res.costs[method] = np.array(costs)
        res.levels[method] = np.array(levels)
        res.flows[method] = np.array(flows)
        res.timings[method] = {"bridge": float(np.mean(bridge)), "solve": float(np.mean(solve))}
        say(f"{method}: cost {np.sum(costs):.3f} (bridge {1e3 * np.mean(bridge):.3f} ms/step)")
    for method, gate in res.gate.items():
        say(f"{method}: the gate's λ ended at {gate['lambda_end']:.3f} after {gate['updates']} updates")
    res.load_average.append(_load())
    res.seconds = round(time.perf_counter() - started, 1)
    return res


def _load() -> float:
    """The 1-minute load average (NaN where the platform has none)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover - platforms without getloadavg
        return float("nan")


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m instructmpc.integrations.examples.tank --out DIR [--quick]``."""
    ap = argparse.ArgumentParser(
        prog="python -m instructmpc.integrations.examples.tank", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--out", default="results/do-mpc", help="output directory (files there are replaced)")
    ap.add_argument("--quick", action="store_true", help="one episode of 30 minutes, zero / l2d / oracle")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--T", type=int, default=None, help="minutes per episode")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--scenarios", choices=sorted(ev.SCENARIO_SETS), default=None)
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=None)
    ap.add_argument(
        "--channel-wording",
        choices=sorted({w for ws in rd.WORDINGS.values() for w in ws}),
        default=None,
        help="the channel reader's scenario sentences (tank_readers.WORDINGS; 'phases' has only 'library')",
    )
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    base = QUICK if args.quick else TankConfig()
    over = {
        k: v
        for k, v in (
            ("episodes", args.episodes),
            ("T", args.T),
            ("seed", args.seed),
            ("scenarios", args.scenarios),
            ("channel_wording", args.channel_wording),
        )
        if v is not None
    }
    if args.methods:
        over["methods"] = tuple(args.methods)
    cfg = TankConfig(**{**asdict(base), **over})
    start = time.perf_counter()
    res = run(cfg)
    out = write_outputs(res, args.out, plot=not args.no_plot)
    print(f"wrote {out}/summary.csv in {time.perf_counter() - start:.0f} s")
    for row in summary_rows(res):
        print(",".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
