"""The robot experiment: every method on the same seeded episodes, the L2D methods on
:class:`~instructmpc.InstructMPC`.

Methods (``summary.csv``):

- ``classic``: MPC with ŵ = 0 (LQR);
- ``zero_shot``: the paper's template, un-tuned bundled model, no calibration;
- ``zero_shot_calibrated``: the same with contextual calibration (no labels, no training);
- ``zero_shot_gated``: the trust gate (``im.TrustGate``) on the calibrated zero-shot reader,
  learning λ through the warm-up and the evaluation episodes (:mod:`.gated`);
- ``instructmpc``: Algorithm 1 (``im.InstructMPC``, inline DPO rounds every ``threshold`` new
  pairs): warm-up episodes of fresh seeds, then the evaluation episodes, still learning;
- ``instructmpc_gated``: the gate on ``instructmpc``'s L2D, a shadow loop on the same model as
  the rounds tune it (:mod:`.gated`);
- ``instructmpc_ogd`` (``full=True`` only): the provable learner (``im.AffineHead``): frozen
  features of the bundled model (its scenario probabilities and principal components of its last
  hidden state), an affine head started at the paper's L2D and trained online with the tailored
  loss and Theorem 1's delayed projected step, through the same warm-up and evaluation episodes
  (:mod:`.ogd`; its regret against the best fixed head in hindsight and Theorem 1's bound:
  ``ogd_regret.csv``);
- ``instructmpc_ogd_adaptive`` (``full=True`` only): the same head with the adaptive step
  (AdaGrad-norm, ``g0 = G``) and the adaptive rule's regret bound (``ogd_regret.csv``,
  ``step = adaptive``);
- ``oracle``: MPC with the true disturbances as predictions (horizon k).

References (``perfect_reader.csv``): the perfect reader (the true scenario of each context with
probability 1) for the paper's direction-only scenario set and for the factored one: what a
reader could reach with each set.

The run directory ``<out>/run`` holds the loop's files (``docs/loop.md``) and the experiment's
``state.json`` (finished episodes and their costs) and ``episodes/*.npz``. ``resume=True``
continues a killed run: finished episodes are kept, an interrupted episode is replayed (the loop
de-duplicates its pairs), finished rounds come back from their adapters.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..._core import LqMpc
from ..._durable import atomic_savez, atomic_write_text
from ...control import perfect_predictions, zero_predictions
from ...l2d.errors import InvalidArgumentError
from ..compat import ROBOT_ADDED_FIELDS, with_added_fields
from ..progress import progress
from . import application as R
from . import scenarios as F
from .config import CALIBRATION_CONTEXTS, RobotExperimentConfig

__all__ = ["HEADS", "METHODS", "CrashForTest", "EpisodeResult", "RobotExperiment"]

METHODS: tuple[str, ...] = (
    "classic",
    "zero_shot",
    "zero_shot_calibrated",
    "zero_shot_gated",
    "instructmpc",
    "instructmpc_gated",
    "instructmpc_ogd",
    "instructmpc_ogd_adaptive",
    "oracle",
)
#: The methods only ``full=True`` runs (``instructmpc robot --full``).
HEADS: tuple[str, ...] = ("instructmpc_ogd", "instructmpc_ogd_adaptive")
_STATE = "state.json"


def quadratic_cost(states: NDArray[np.float64], inputs: NDArray[np.float64], Q: Any, Rm: Any, P: Any) -> float:
    """``Σ_t x'Qx + u'Ru`` over ``t < T`` plus ``x_T' P x_T``."""
    x = states[:-1]
    stage = np.einsum("ti,ij,tj->", x, Q, x) + np.einsum("ti,ij,tj->", inputs, Rm, inputs)
    return float(stage + states[-1] @ P @ states[-1])


@dataclass
class EpisodeResult:
    """One episode of one method: ``states`` (T+1, 4), ``inputs`` (T, 2), ``cost``, and the L2D
    joint probabilities ``probs`` (T, S) (empty for model-free methods)."""

    cost: float
    states: NDArray[np.float64]
    inputs: NDArray[np.float64]
    probs: NDArray[np.float64]
    pairs_added: int = 0
    w_hat: NDArray[np.float64] | None = None  # (T, k, n) the forecasts' means used (zero-padded)
    shadow: EpisodeResult | None = None  # the shadow loop's episode (run_episode(shadow=...))


class CrashForTest(RuntimeError):
    """Raised by test hooks to simulate a crash in the middle of a run."""


class RobotExperiment:
    """The robot experiment; see the module docstring. ``out`` is the output directory."""

    def __init__(
        self,
        config: RobotExperimentConfig,
        out: str | os.PathLike[str],
        *,
        resume: bool = False,
        progress: bool = True,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.config = config
        self.out = Path(out)
        self.run_dir = self.out / "run"
        self.progress = progress
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.env = R.RobotTracking(T=config.T)
        self.mpc = LqMpc(self.env.A, self.env.B, self.env.Q, self.env.R, horizon=config.horizon)
        self.state: dict[str, Any] = {"config": config.to_json(), "episodes": {}, "heldout": {}}
        state_path = self.run_dir / _STATE
        if state_path.exists():
            if not resume:
                raise InvalidArgumentError(
                    "out", f"{self.run_dir} holds a previous run; pass --resume to continue it or choose another --out"
                )
            saved = json.loads(state_path.read_text())
            if "config" in saved:  # a run made before a field existed: the value it used
                saved["config"] = with_added_fields(saved["config"], ROBOT_ADDED_FIELDS)
            if saved.get("config") != config.to_json():
                raise InvalidArgumentError("config", "--resume with a different configuration than the saved run")
            self.state = saved
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = dict(self.state.get("timings", {}))
        hist = {"k": config.horizon, "episodes": config.history_episodes, "seed": 12345 + config.seed}
        self.direction_library = R.build_scenario_library(self.env, **hist)  # the paper's set
        self.factored = F.build_factored_scenarios(self.env, **hist)
        self._backend: Any = None
        self._l2d: dict[str, Any] = {}
        self._loop: Any = None
        self.on_pairs_appended: Callable[[int], None] | None = None  # test hook: called with the store size

    # -- language model ---------------------------------------------------------------------
    def make_l2d(self, calibrated: bool, backend: Any = None, scenario_set: str | None = None) -> Any:
        """The L2D of the configured scenario set: one module (direction) or a
        :class:`~instructmpc.JointL2D` of direction × timing × strength sharing one model."""
        from ...l2d import LanguageToDistribution
        from ...loop import JointL2D

        cfg = self.config
        kw: dict[str, Any] = {"batch_size": cfg.batch_size, "calibration": CALIBRATION_CONTEXTS if calibrated else ()}
        if backend is None:
            if self._backend is None:
                t0 = time.perf_counter()
                first = LanguageToDistribution(self.direction_library, R.ROBOT_TASK, cfg.model, **kw)
                self._backend = first.backend
                self.timings["model_load_s"] = time.perf_counter() - t0
            backend = self._backend
        if (scenario_set or cfg.scenario_set) == "direction":
            return LanguageToDistribution(self.direction_library, R.ROBOT_TASK, backend, **kw)
        fs = self.factored
        modules = {
            "direction": LanguageToDistribution(fs.direction_library, R.DIRECTION_TASK, backend, **kw),
            "timing": LanguageToDistribution(fs.timing_trajectories, R.TIMING_TASK, backend, **kw),
            "strength": LanguageToDistribution(fs.strength_trajectories, R.STRENGTH_TASK, backend, **kw),
        }
        return JointL2D(modules, trajectories=fs.joint)

    def l2d(self, name: str) -> Any:
        """``"raw"`` (the paper's template) or ``"calibrated"``: one model, one cache of raw scores
        (the calibrated L2D is a view of the raw one, so no context is scored twice)."""
        from ...loop import JointL2D

        if name not in self._l2d:
            if name == "raw":
                self._l2d[name] = self.make_l2d(calibrated=False)
            else:
                raw = self.l2d("raw")
                if isinstance(raw, JointL2D) and raw.explicit is not None:
                    views = {m: mod.with_calibration(CALIBRATION_CONTEXTS) for m, mod in raw.modules.items()}
                    self._l2d[name] = JointL2D(views, trajectories=raw.explicit.reshape(*raw.shape, raw.k, raw.n))
                else:
                    self._l2d[name] = raw.with_calibration(CALIBRATION_CONTEXTS)
        return self._l2d[name]

    @property
    def loop(self) -> Any:
        """The ``instructmpc`` method's closed loop (its run directory is ``<out>/run``)."""
        if self._loop is None:
            from ...loop import InstructMPC

            cfg = self.config
            self._loop = InstructMPC(
                self.mpc,
                self.l2d("calibrated" if cfg.calibration else "raw"),
                self.run_dir,
                threshold=cfg.threshold,
                rounds=cfg.dpo_rounds,
                dpo=cfg.dpo,
                pair_rule="hardest",
                pairs_per_step=cfg.pairs_per_step,
                balance=cfg.balance,
                repeats=cfg.repeats,
                validation=cfg.validation,
                episode_length=cfg.T,
                train_backend=self._train_backend(),
            )
        return self._loop

    def _train_backend(self) -> Any:
        """With a served model (``--model http://...``), DPO trains a local copy of the bundled
        model (the server must serve the bundled model: ``instructmpc serve-model``)."""
        if not (isinstance(self.config.model, str) and self.config.model.startswith(("http://", "https://"))):
            return None
        from ...l2d.hf import HFCausalLMBackend

        return HFCausalLMBackend(None, batch_size=self.config.batch_size)

    # -- episodes ---------------------------------------------------------------------------
    def episode(
        self, e: int, warmup: bool = False, families: Sequence[str] = R.TRAIN_FAMILIES
    ) -> tuple[R.RobotEpisode, list[str]]:
        """Episode ``e`` (evaluation, or warm-up ``e``) and its scripted contexts."""
        rng = np.random.default_rng([self.config.seed, (100_000 if warmup else 0) + e])
        ep = self.env.episode(rng)
        gen = R.RobotContextGenerator(
            families=tuple(families), lead_steps=self.config.lead_steps, distractor_prob=self.config.distractor_prob
        )
        return ep, gen.contexts(ep, rng)

    def model_free(self, method: str, ep: R.RobotEpisode) -> EpisodeResult:
        """``classic`` (ŵ = 0) or ``oracle`` (ŵ = the true w) on one episode."""
        k = self.config.horizon
        w_hat = zero_predictions(self.env.T, k, 4) if method == "classic" else perfect_predictions(ep.w, k)
        r = self.mpc.rollout(self.env.x0(), ep.w, w_hat)
        return EpisodeResult(float(r.total_cost), np.asarray(r.states), np.asarray(r.inputs), np.zeros((0, 0)))

    def run_episode(
        self,
        loop: Any,
        ep: R.RobotEpisode,
        contexts: Sequence[str] | Callable[[int], str],
        *,
        on_step: Callable[[int, Any, float], None] | None = None,
        shadow: Any = None,
    ) -> EpisodeResult:
        """One episode on a closed loop: ``u = loop.act(x, c_t)``, the plant step, ``loop.observe(w_t)``.

        ``contexts`` is a list (scripted feed, prefetched in batches) or a function ``t -> context``
        (live feed). ``shadow``: a second loop on the same L2D (e.g. gated, not learning) run on
        its own copy of the plant with the same contexts and disturbances, acting right after
        ``loop`` (so it reads the probabilities ``loop`` just scored from the L2D's cache); its
        episode is the result's ``shadow``."""
        env = self.env
        scripted = not callable(contexts)
        if scripted:
            loop.prefetch(list(contexts))  # type: ignore[arg-type]
        x = env.x0()
        states, inputs, probs = [x.copy()], [], []
        w_hat = np.zeros((env.T, self.config.horizon, 4))
        added = 0
        xs = x.copy()
        s_states, s_inputs, s_probs, s_w_hat = [xs.copy()], [], [], np.zeros_like(w_hat)
        for t in range(env.T):
            c = contexts[t] if scripted else contexts(t)  # type: ignore[index, operator]
            rounds = loop.rounds_done
            u = loop.act(x, c)
            probs.append(loop.last_forecast.probabilities)
            mean = loop.last_forecast.mean
            w_hat[t, : len(mean)] = mean
            x = env.step(x, u, ep.w[t])
            states.append(x.copy())
            inputs.append(u)
            if shadow is not None:
                us = shadow.act(xs, c)
                s_probs.append(shadow.last_forecast.probabilities)
                s_w_hat[t, : len(shadow.last_forecast.mean)] = shadow.last_forecast.mean
                xs = env.step(xs, us, ep.w[t])
                s_states.append(xs.copy())
                s_inputs.append(us)
                shadow.observe(ep.w[t])
            n = loop.observe(ep.w[t])
            if on_step is not None:
                on_step(t, loop.last_forecast, float(np.linalg.norm(x[:2])))
            if n:
                added += n
                if self.on_pairs_appended is not None:
                    self.on_pairs_appended(loop.pairs)
            if loop.rounds_done != rounds:
                self._after_round(loop)
                if scripted and t + 1 < env.T:
                    loop.prefetch(list(contexts[t + 1 :]))  # type: ignore[index]
        added += loop.end_episode()
        if loop.rounds_done and self.on_pairs_appended is not None and added:
            self.on_pairs_appended(loop.pairs)
        S, U = np.array(states), np.array(inputs)
        res = EpisodeResult(quadratic_cost(S, U, env.Q, env.R, self.mpc.P), S, U, np.array(probs), added, w_hat)
        if shadow is not None:
            shadow.end_episode()
            SS, SU = np.array(s_states), np.array(s_inputs)
            cost = quadratic_cost(SS, SU, env.Q, env.R, self.mpc.P)
            res.shadow = EpisodeResult(cost, SS, SU, np.array(s_probs), w_hat=s_w_hat)
        return res

    def _after_round(self, loop: Any) -> None:
        r = loop.rounds[-1]
        self.log(f"[robot] DPO round {r['round']} on {r['pairs_in_store']} pairs: {r['seconds']:.1f} s")
        self.timings[f"dpo_round_{r['round']}_s"] = float(r["seconds"])
        self.heldout(f"after_round_{r['round']}", loop.l2d)

    # -- persistence ------------------------------------------------------------------------
    def _save_state(self) -> None:
        self.state["timings"] = self.timings
        atomic_write_text(self.run_dir / _STATE, json.dumps(self.state, indent=1))

    def episode_path(self, method: str, e: int) -> Path:
        return self.run_dir / "episodes" / f"{method}-{e:03d}.npz"

    def _record(self, method: str, e: int, res: EpisodeResult) -> None:
        atomic_savez(self.episode_path(method, e), states=res.states, inputs=res.inputs, probs=res.probs)
        self.state["episodes"].setdefault(method, {})[str(e)] = res.cost
        self._save_state()

    def _done(self, method: str, e: int) -> bool:
        return str(e) in self.state["episodes"].get(method, {}) and self.episode_path(method, e).exists()

    # -- truth, evaluation ------------------------------------------------------------------
    def truth(self, ep: R.RobotEpisode, scenario_set: str | None = None) -> list[tuple[str, ...]]:
        """The scenario each step's context states, per module: ``(direction,)`` for the paper's
        set (a gust announced for the next step is ``calm``: that set has no preview), or
        ``(direction, timing, strength)``."""
        if (scenario_set or self.config.scenario_set) == "direction":
            return [(lab,) for lab in ep.labels]
        return list(F.factored_labels(ep))

    def _eval_set(self, families: Sequence[str], seed: int) -> tuple[list[str], list[tuple[str, ...]]]:
        """Contexts of the gust steps (announcement and hit) and of a few calm steps of fresh
        episodes, with the scenario each states."""
        cfg = self.config
        rng = np.random.default_rng(seed)
        gen = R.RobotContextGenerator(
            families=tuple(families), lead_steps=cfg.lead_steps, distractor_prob=cfg.distractor_prob
        )
        ctx, lab = [], []
        for _ in range(cfg.heldout_episodes):
            ep = self.env.episode(rng)
            c = gen.contexts(ep, rng)
            truth = self.truth(ep)
            near = sorted({t for g in ep.gusts for t in range(max(0, g - cfg.lead_steps), g + 1)})
            calm = [t for t in range(self.env.T) if t not in near]
            for t in near + [int(t) for t in rng.choice(calm, size=min(4, len(calm)), replace=False)]:
                ctx.append(c[t])
                lab.append(truth[t])
        return ctx, lab

    def heldout(self, tag: str, l2d: Any) -> dict[str, Any]:
        """p(true scenario) and accuracy on held-out and training paraphrase families."""
        if tag in self.state["heldout"]:
            return self.state["heldout"][tag]
        res: dict[str, Any] = {}
        for name, fams, seed in (("heldout", R.HELD_OUT_FAMILIES, 777), ("train_families", R.TRAIN_FAMILIES, 778)):
            ctx, labels = self._eval_set(fams, seed + self.config.seed)
            t0 = time.perf_counter()
            p = l2d.probabilities(ctx)
            dt = time.perf_counter() - t0
            idx = np.array([self.joint_index(lab) for lab in labels])
            top = p.argmax(1)
            if self.config.scenario_set == "factored":  # calm is one scenario whatever its timing/strength
                calm_true = np.array([lab[0] == R.CALM for lab in labels])
                calm_top = top // (len(F.TIMINGS) * len(F.STRENGTHS)) == 0
                p_true = np.where(
                    calm_true, p.reshape(len(p), len(R.SCENARIO_NAMES), -1)[:, 0].sum(1), p[np.arange(len(p)), idx]
                )
                hit = np.where(calm_true, calm_top, top == idx)
                dir_hit = top // (len(F.TIMINGS) * len(F.STRENGTHS)) == idx // (len(F.TIMINGS) * len(F.STRENGTHS))
            else:
                calm_true = np.array([lab[0] == R.CALM for lab in labels])
                p_true = p[np.arange(len(p)), idx]
                hit = dir_hit = top == idx
            gust = ~calm_true
            res[name] = {
                "contexts": len(idx),
                "p_true": float(p_true.mean()),
                "accuracy": float(hit.mean()),
                "p_true_gust_steps": float(p_true[gust].mean()) if gust.any() else float("nan"),
                "accuracy_gust_steps": float(hit[gust].mean()) if gust.any() else float("nan"),
                "direction_accuracy_gust_steps": float(dir_hit[gust].mean()) if gust.any() else float("nan"),
                "seconds": dt,
            }
        self.state["heldout"][tag] = res
        self._save_state()
        return res

    def joint_index(self, label: tuple[str, ...]) -> int:
        """Index of a truth label in the configured set's (joint) scenario order."""
        if len(label) == 1:
            return R.SCENARIO_NAMES.index(label[0])
        d, tm, st = label
        return (R.SCENARIO_NAMES.index(d) * len(F.TIMINGS) + F.TIMINGS.index(tm)) * len(
            F.STRENGTHS
        ) + F.STRENGTHS.index(st)

    # -- perfect readers ---------------------------------------------------------------------
    def perfect_reader_costs(self, scenario_set: str) -> list[float]:
        """The evaluation episodes' costs with the perfect reader on ``scenario_set``, through
        the same loop (``learning=False``; :func:`.perfect_reader.perfect_reader_costs`)."""
        from .perfect_reader import perfect_reader_costs

        return perfect_reader_costs(self, scenario_set)

    # -- the whole experiment ---------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Runs (or resumes) all methods, writes the outputs; returns the summary."""
        from ...loop import InstructMPC
        from .report import write_outputs

        cfg = self.config
        t_start = time.perf_counter()
        chains = 4 if cfg.full else 2
        bar = progress(
            (2 + chains) * cfg.episodes + chains * cfg.max_warmup_episodes, "robot (L2D episodes)", self.progress
        )
        try:
            for method in ("classic", "oracle"):
                for e in range(cfg.episodes):
                    if not self._done(method, e):
                        self._record(method, e, self.model_free(method, self.episode(e)[0]))
            if "perfect_reader" not in self.state:
                self.state["perfect_reader"] = {s: self.perfect_reader_costs(s) for s in ("direction", "factored")}
                self._save_state()
            for method, name in (("zero_shot", "raw"), ("zero_shot_calibrated", "calibrated")):
                t0 = time.perf_counter()
                for e in range(cfg.episodes):
                    if not self._done(method, e):
                        loop = InstructMPC(self.mpc, self.l2d(name), None, learning=False, episode_length=cfg.T)
                        ep, ctx = self.episode(e)
                        self._record(method, e, self.run_episode(loop, ep, ctx))
                    bar.update(1)
                self.timings.setdefault(f"{method}_s", time.perf_counter() - t0)
                self.heldout(f"before_dpo_{name}", self.l2d(name))
            # before the DPO loop: the head's features come from the base model, which DPO tunes
            from .gated import LOOP_GATED, GatedShadow, run_zero_shot_gated
            from .ogd import ADAPTIVE, heads_unavailable, run_ogd

            unavailable = heads_unavailable(self) if cfg.full else None
            if cfg.full and unavailable is None:
                run_ogd(self, bar)
                run_ogd(self, bar, ADAPTIVE)
            elif unavailable is not None:
                self.state["unavailable"] = dict.fromkeys(HEADS, unavailable)
                self.log(f"[robot] {', '.join(HEADS)}: not available: {unavailable}")
                bar.update(2 * (cfg.episodes + cfg.max_warmup_episodes))
            run_zero_shot_gated(self, bar)  # after the heads: their chain scored its contexts
            loop = self.loop
            shadow = GatedShadow(self, LOOP_GATED, loop.l2d)
            t0 = time.perf_counter()
            warm = self.state.setdefault("warmup_done", 0)
            while warm < cfg.max_warmup_episodes:
                ep, ctx = self.episode(warm, warmup=True)
                res = self.run_episode(loop, ep, ctx, shadow=shadow.loop)
                assert res.shadow is not None
                shadow.finished("warmup", warm, res.shadow)
                warm += 1
                self.state["warmup_done"] = warm
                self.state.setdefault("warmup_costs", []).append(res.cost)
                self._save_state()
                bar.update(1)
                bar.set_postfix(pairs=loop.pairs, rounds=loop.rounds_done)
            for e in range(cfg.episodes):
                if not (self._done("instructmpc", e) and self._done(LOOP_GATED, e)):
                    ep, ctx = self.episode(e)
                    res = self.run_episode(loop, ep, ctx, shadow=shadow.loop)
                    assert res.shadow is not None
                    shadow.finished("eval", e, res.shadow)
                    self._record("instructmpc", e, res)
                bar.update(1)
                bar.set_postfix(pairs=loop.pairs, rounds=loop.rounds_done)
            self.timings.setdefault("instructmpc_s", time.perf_counter() - t0)
            self.heldout("final", loop.l2d)
        finally:
            bar.close()
        self.timings["total_s_this_invocation"] = time.perf_counter() - t_start
        self._save_state()
        return write_outputs(self)

    @property
    def methods(self) -> tuple[str, ...]:
        """The methods this configuration runs, in :data:`METHODS` order (without those that were
        not available: ``state["unavailable"]``, method → reason)."""
        skip = set(() if self.config.full else HEADS) | set(self.state.get("unavailable", {}))
        return tuple(m for m in METHODS if m not in skip)

    def costs(self, method: str) -> NDArray[np.float64]:
        """The finished evaluation episodes' costs of ``method``, in episode order."""
        d = self.state["episodes"].get(method, {})
        return np.array([d[str(e)] for e in range(self.config.episodes) if str(e) in d])
