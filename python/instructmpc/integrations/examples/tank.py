"""The tank example: a do-mpc MPC whose inflow forecast comes from the operator's messages.

Run ``python -m instructmpc.integrations.examples.tank --out results/do-mpc`` (``--quick`` for a
short check). One do-mpc MPC (:mod:`.tank_plant`), five sources of its ``inflow`` forecast, the
same episodes (:mod:`.tank_events`) for each:

- ``zero``: no forecast (the tvp is 0: what the MPC does without the text);
- ``l2d``: the L2D's forecast mean ``Σ_s p(s | message) w^s`` (bundled SmolLM2-135M, the few-shot
  examples and contextual calibration of :mod:`.tank_events`), through
  :class:`~instructmpc.integrations.do_mpc.ForecastMPC`;
- ``l2d_robust``: the same L2D, multi-stage MPC (``n_robust = 1``) whose branches follow its two
  most probable scenarios (:class:`~instructmpc.integrations.do_mpc.ScenarioBranches`, rule
  ``"top"``; do-mpc weighs them equally);
- ``l2d_stochastic``: multi-stage with four branches shared out in proportion to the
  probabilities (rule ``"proportional"``, scenarios below ``p = 0.1`` left out);
- ``perfect_reader``: all probability on the message's true scenario (the best any reader can do
  with these scenarios);
- ``oracle``: the true future inflow (what no forecast can beat).

Outputs in ``--out``: ``summary.csv`` (per method: total cost, cost relative to ``zero``, levels,
and the measured per-step costs of the bridge, the solver and the L2D), ``episodes.csv``,
``reader.csv`` (the L2D's accuracy), ``run.json`` and ``tank.png``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..._durable import atomic_write, atomic_write_text
from ...errors import InvalidArgumentError, check_int, check_real
from ...l2d.core import LanguageToDistribution
from ...l2d.scenarios import ScenarioLibrary
from ...loop.forecast import Forecast
from ..do_mpc import ForecastMPC, ScenarioBranches, import_do_mpc
from . import tank_events as ev
from .tank_plant import H_REF, Q_EQ, TankSimulator, closed_loop_cost, tank_model, tank_mpc

__all__ = ["METHODS", "TankConfig", "TankResult", "main", "make_reader", "run"]

METHODS: tuple[str, ...] = ("zero", "l2d", "l2d_robust", "l2d_stochastic", "perfect_reader", "oracle")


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

    def __post_init__(self) -> None:
        for name in ("episodes", "T", "n_horizon", "robust_branches", "stochastic_branches"):
            check_int(name, getattr(self, name))
        for name in ("robust_min_probability", "stochastic_min_probability"):
            check_real(name, getattr(self, name), minimum=0.0, maximum=1.0)
        check_int("seed", self.seed, minimum=0)
        ev.label("quiet", self.scenarios)
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise InvalidArgumentError("methods", f"expected a non-empty subset of {METHODS}, got {self.methods}")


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
        l2d_seconds: mean seconds of the L2D per message (one message per call, as online).
        probabilities: ``(episodes, T, S)`` the L2D's probabilities.
        episodes: the episodes.
        library: the scenarios.
        model: the language model's identifier.
    """

    config: TankConfig
    costs: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    levels: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    flows: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    timings: dict[str, dict[str, float]] = field(default_factory=dict)
    l2d_seconds: float = float("nan")
    probabilities: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0, 0)))
    episodes: list[ev.TankEpisode] = field(default_factory=list)
    library: ScenarioLibrary | None = None
    model: str = ""

    def accuracy(self) -> float:
        """Fraction of messages whose most probable scenario is the true one."""
        assert self.library is not None
        truth = [self.library.index(ev.label(ph, self.config.scenarios)) for e in self.episodes for ph in e.phases]
        return float(np.mean(self.probabilities.reshape(-1, len(self.library)).argmax(axis=1) == np.array(truth)))


def make_reader(library: ScenarioLibrary, scenarios: str, model: Any = None) -> LanguageToDistribution:
    """The L2D of the example: the task line, one few-shot example per phase, and contextual
    calibration on content-free messages (removes the model's bias toward some names)."""
    return LanguageToDistribution(
        library, ev.TASKS[scenarios], model, examples=ev.EXAMPLES[scenarios], calibration=ev.CALIBRATION
    )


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
    with warnings.catch_warnings():
        # do-mpc 5.1's setup calls numpy on CasADi values, which CasADi 3.8 warns about once
        warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function", category=FutureWarning)
        mpc.setup()
    mpc.x0 = np.array([[H_REF]])
    mpc.u0 = np.array([[Q_EQ]])  # the pump was running at its steady flow: no move penalised at t = 0
    mpc.set_initial_guess()
    return ctrl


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


def run(config: TankConfig = TankConfig(), *, model: Any = None, log: Any = print) -> TankResult:
    """Run every method of ``config`` on the same episodes.

    Args:
        config: the settings.
        model: the L2D's model (``None``: the bundled SmolLM2-135M-Instruct), or an
            :class:`~instructmpc.l2d.LanguageToDistribution` to reuse (its scenarios must be
            ``config``'s).
        log: progress printer (``None`` for silence).
    """
    import_do_mpc()  # the clear error first, before the language model is loaded
    say = log or (lambda *a: None)
    cfg = config
    lib = ev.scenario_library(cfg.n_horizon, cfg.scenarios)
    res = TankResult(cfg, library=lib)
    res.episodes = [ev.episode(np.random.default_rng([cfg.seed, e]), cfg.T) for e in range(cfg.episodes)]
    S = len(lib)
    res.probabilities = np.zeros((cfg.episodes, cfg.T, S))
    if any(m.startswith("l2d") for m in cfg.methods):
        if isinstance(model, LanguageToDistribution):
            reader = model
            if reader.names != lib.names:
                raise InvalidArgumentError("model", f"the L2D's scenarios {reader.names} are not {lib.names}")
        else:
            reader = make_reader(lib, cfg.scenarios, model)
        res.model = str(getattr(reader.backend, "identifier", type(reader.backend).__name__))
        spent = []
        for e, ep in enumerate(res.episodes):
            for t, text in enumerate(ep.texts):  # one message per call, as the loop does online
                start = time.perf_counter()
                res.probabilities[e, t] = reader.probabilities([text])[0]
                spent.append(time.perf_counter() - start)
        res.l2d_seconds = float(np.mean(spent))
        say(f"L2D: {res.accuracy():.0%} of the messages read right, {1000 * res.l2d_seconds:.0f} ms per message")
    for method in cfg.methods:
        costs, levels, flows, bridge, solve = [], [], [], [], []
        for e, ep in enumerate(res.episodes):
            ctrl = _controller(method, cfg)
            plant = TankSimulator(H_REF)
            h, hs, qs = H_REF, [], []
            for t, fc in enumerate(_forecasts(method, ep, res.probabilities[e], lib, cfg)):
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
    return res


# -- outputs ---------------------------------------------------------------------------------------
def _csv(rows: Sequence[Sequence[Any]]) -> str:
    fmt = [[f"{v:.6g}" if isinstance(v, float) else str(v) for v in r] for r in rows]
    return "\n".join(",".join(r) for r in fmt) + "\n"


def summary_rows(res: TankResult) -> list[list[Any]]:
    """The rows of ``summary.csv`` (header first)."""
    zero = float(res.costs["zero"].sum()) if "zero" in res.costs else float("nan")
    rows: list[list[Any]] = [
        [
            "method",
            "episodes",
            "steps",
            "cost",
            "cost_vs_zero",
            "max_level_m",
            "min_level_m",
            "bridge_ms_per_step",
            "solve_ms_per_step",
            "l2d_ms_per_step",
        ]
    ]
    for m in res.config.methods:
        c = float(res.costs[m].sum())
        rows.append(
            [
                m,
                res.config.episodes,
                res.config.episodes * res.config.T,
                c,
                c / zero,
                float(res.levels[m].max()),
                float(res.levels[m].min()),
                1e3 * res.timings[m]["bridge"],
                1e3 * res.timings[m]["solve"],
                1e3 * res.l2d_seconds if m.startswith("l2d") else 0.0,
            ]
        )
    return rows


def write_outputs(res: TankResult, out: str | Path, *, plot: bool = True) -> Path:
    """``summary.csv``, ``episodes.csv``, ``reader.csv``, ``run.json`` (and ``tank.png``) in ``out``."""
    import casadi

    do_mpc = import_do_mpc()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "summary.csv", _csv(summary_rows(res)))
    eps: list[list[Any]] = [["episode", *res.config.methods]]
    eps += [[e, *(float(res.costs[m][e]) for m in res.config.methods)] for e in range(res.config.episodes)]
    atomic_write_text(out / "episodes.csv", _csv(eps))
    if res.model and res.library is not None:
        names = res.library.names
        P = res.probabilities.reshape(-1, len(names))
        truth = [ev.label(ph, res.config.scenarios) for e in res.episodes for ph in e.phases]
        reader: list[list[Any]] = [["true_scenario", "messages", "read_right", "mean_p_true"]]
        for i, n in enumerate(names):
            rows = [j for j, x in enumerate(truth) if x == n]
            if rows:
                reader.append([n, len(rows), float(np.mean(P[rows].argmax(1) == i)), float(P[rows, i].mean())])
        reader.append(
            ["all", len(truth), res.accuracy(), float(np.mean([P[j, names.index(x)] for j, x in enumerate(truth)]))]
        )
        atomic_write_text(out / "reader.csv", _csv(reader))
    info = {
        "config": asdict(res.config),
        "model": res.model,
        "reader": {
            "task": ev.TASKS[res.config.scenarios],
            "examples": ev.EXAMPLES[res.config.scenarios],
            "calibration": ev.CALIBRATION,
        },
        "scenarios": {n: res.library[n][:, 0].round(4).tolist() for n in res.library.names} if res.library else {},
        "versions": {"do_mpc": do_mpc.__version__, "casadi": str(getattr(casadi, "__version__", "?"))},
        "command": "python -m instructmpc.integrations.examples.tank",
    }
    atomic_write_text(out / "run.json", json.dumps(info, indent=2) + "\n")
    if plot:
        _plot(res, out / "tank.png")
    return out


def _plot(res: TankResult, path: Path) -> None:
    """Episode 0: inflow and the L2D's one-step forecast, the level and the pump flow per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = res.episodes[0]
    t = np.arange(1, ep.T + 1)
    fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ax[0].step(t, ep.inflow, where="pre", color="k", label="true inflow")
    if res.library is not None and res.model:
        mean = res.probabilities[0] @ res.library.trajectories[:, :, 0]  # (T, k)
        ax[0].step(t, mean[:, 0], where="pre", color="C1", label="L2D forecast (this minute)")
        ax[0].step(t + 2, mean[:, 2], where="pre", color="C1", ls=":", label="L2D forecast (2 minutes ahead)")
    ax[0].set_ylabel("inflow d (m³/min)")
    ax[0].legend(fontsize=8, loc="upper right")
    for m in res.config.methods:
        ls = "--" if m in ("oracle", "perfect_reader") else "-"
        c = float(res.costs[m][0])
        ax[1].plot(t, res.levels[m][0], ls=ls, label=f"{m} (cost {c:.2f})")
        ax[2].step(t, res.flows[m][0], where="pre", ls=ls, label=m)
    ax[1].axhline(H_REF, color="grey", lw=0.5)
    ax[1].set_ylabel("level h (m)")
    ax[1].legend(fontsize=8, loc="upper right")
    ax[2].set_ylabel("pump q (m³/min)")
    ax[2].set_xlabel("minute")
    fig.suptitle("do-mpc tank MPC: inflow forecast from the operator's messages (episode 0)")
    fig.tight_layout()

    def write(f: Any) -> None:
        fig.savefig(f, format="png", dpi=110)

    atomic_write(path, write)
    plt.close(fig)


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
