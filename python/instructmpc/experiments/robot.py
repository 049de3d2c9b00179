"""``instructmpc robot``: the paper's Application 1 (robot tracking under wind gusts).

Four methods on the same 20 seeded evaluation episodes:

- ``classic``: MPC with ŵ = 0 (LQR);
- ``zero_shot``: L2D with the bundled model, zero-shot prompt, no fine-tuning;
- ``instructmpc``: the paper's Algorithm 1 — L2D in the loop, preference pairs by the distance
  rule once each window is revealed, a DPO round (trl + LoRA) when the store reaches the
  threshold (240 pairs), then the loop goes on with the new adapter. The loop starts with
  warm-up (training) episodes of fresh seeds, then runs the evaluation episodes, still in
  closed loop (pairs keep being collected);
- ``oracle``: MPC with the true disturbances as predictions (horizon k).

Everything the run produces lives in the output directory; the working state (pairs JSONL,
adapters, per-episode trajectories, ``state.json``) is in ``<out>/run``. ``--resume`` continues a
killed run: finished episodes are kept, an interrupted episode is replayed (pairs already stored
are de-duplicated by key), a finished DPO round is re-loaded from its adapter, an interrupted one
is redone from the same pairs.

``--live`` runs the closed loop on one episode whose contexts are lines typed on stdin.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import queue
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._core import LqMpc
from .._durable import atomic_savez, atomic_write, atomic_write_text
from ..control import perfect_predictions, zero_predictions
from ..envs import robot as R
from ..finetune.dpo import DpoSettings
from ..l2d.errors import InvalidArgumentError

__all__ = ["RobotExperimentConfig", "RobotExperiment", "register", "METHODS"]

METHODS: tuple[str, ...] = ("classic", "zero_shot", "instructmpc", "oracle")
_STATE = "state.json"


@dataclass(frozen=True)
class RobotExperimentConfig:
    """Settings of the robot experiment (defaults: the full run of ``docs/results-robot.md``).

    Attributes:
        episodes: evaluation episodes per method (same seeds for every method).
        seed: master seed; episode ``e`` uses ``default_rng([seed, e])``.
        T: steps per episode.
        horizon: MPC / scenario horizon k.
        threshold: preference pairs per DPO round (the paper: 240).
        dpo_rounds: maximum number of DPO rounds in the closed loop.
        max_warmup_episodes: closed-loop training episodes (fresh seeds) run before the
            evaluation episodes; warm-up stops early once ``dpo_rounds`` rounds are done.
        pairs_per_step: pairs per observed step (the closest scenario against the ones the model
            ranked highest among the worse).
        history_episodes: simulated historical episodes the scenario library is estimated from.
        heldout_episodes: episodes of the held-out (and of the training) paraphrase families
            used to measure p(true scenario) and accuracy before and after DPO.
        lead_steps: gusts are announced this many steps ahead.
        distractor_prob: probability of an irrelevant sentence in a context.
        model: ``None`` (bundled SmolLM2-135M-Instruct) or a local checkpoint path.
        batch_size: contexts per forward pass.
        dpo: settings of one DPO round.
    """

    episodes: int = 20
    seed: int = 0
    T: int = 240
    horizon: int = 10
    threshold: int = 240
    dpo_rounds: int = 1
    max_warmup_episodes: int = 8
    pairs_per_step: int = 2
    history_episodes: int = 200
    heldout_episodes: int = 2
    lead_steps: int = 1
    distractor_prob: float = 0.3
    model: str | None = None
    batch_size: int = 16
    dpo: DpoSettings = field(default_factory=DpoSettings)

    def __post_init__(self) -> None:
        for name in ("episodes", "T", "horizon", "threshold", "pairs_per_step", "history_episodes"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise InvalidArgumentError(name, f"must be a positive int, got {v!r}")
        for name in ("dpo_rounds", "max_warmup_episodes", "heldout_episodes", "lead_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise InvalidArgumentError(name, f"must be an int >= 0, got {v!r}")
        if self.horizon > self.T:
            raise InvalidArgumentError("horizon", f"must be <= T = {self.T}, got {self.horizon}")

    @classmethod
    def quick(cls, **overrides: Any) -> RobotExperimentConfig:
        """A tiny configuration for tests and smoke runs (a few episodes, small DPO round)."""
        base = cls(
            episodes=2,
            T=60,
            threshold=16,
            max_warmup_episodes=1,
            history_episodes=40,
            heldout_episodes=1,
            dpo=DpoSettings(max_steps=3, batch_size=4),
        )
        return replace(base, **overrides)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["dpo"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d["dpo"].items()}
        return d


def _cost(states: NDArray[np.float64], inputs: NDArray[np.float64], Q: NDArray[np.float64], Rm: NDArray[np.float64], P: NDArray[np.float64]) -> float:
    """``sum_t x'Qx + u'Ru`` over ``t < T`` plus ``x_T' P x_T``."""
    x = states[:-1]
    return float(np.einsum("ti,ij,tj->", x, Q, x) + np.einsum("ti,ij,tj->", inputs, Rm, inputs) + states[-1] @ P @ states[-1])


@dataclass
class EpisodeResult:
    """One episode of one method: ``states`` (T+1, 4), ``inputs`` (T, 2), ``cost``, and the L2D
    probabilities ``probs`` (T, S) (empty for model-free methods)."""

    cost: float
    states: NDArray[np.float64]
    inputs: NDArray[np.float64]
    probs: NDArray[np.float64]
    pairs_added: int = 0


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
        self.state: dict[str, Any] = {"config": config.to_json(), "episodes": {}, "heldout": {}, "rounds": []}
        state_path = self.run_dir / _STATE
        if state_path.exists():
            if not resume:
                raise InvalidArgumentError(
                    "out", f"{self.run_dir} holds a previous run; pass --resume to continue it or choose another --out"
                )
            saved = json.loads(state_path.read_text())
            if saved.get("config") != config.to_json():
                raise InvalidArgumentError("config", "--resume with a different configuration than the saved run")
            self.state = saved
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._l2d: Any = None
        self._store: Any = None
        self._seen: set[str] = set()
        self._rounds_done = len(self.state["rounds"])
        self.on_pairs_appended: Callable[[int], None] | None = None  # test hook: called with store size
        self.timings: dict[str, float] = dict(self.state.get("timings", {}))
        self.library = R.build_scenario_library(self.env, k=config.horizon, episodes=config.history_episodes, seed=12345 + config.seed)
        self.library.save(self.run_dir / "scenarios.npz")

    # -- persistence ----------------------------------------------------------------------
    def _save_state(self) -> None:
        self.state["timings"] = self.timings
        atomic_write_text(self.run_dir / _STATE, json.dumps(self.state, indent=1))

    def _episode_path(self, method: str, e: int) -> Path:
        return self.run_dir / "episodes" / f"{method}-{e:03d}.npz"

    def _record(self, method: str, e: int, res: EpisodeResult) -> None:
        atomic_savez(self._episode_path(method, e), states=res.states, inputs=res.inputs, probs=res.probs)
        self.state["episodes"].setdefault(method, {})[str(e)] = res.cost
        self._save_state()

    def _done(self, method: str, e: int) -> bool:
        return str(e) in self.state["episodes"].get(method, {}) and self._episode_path(method, e).exists()

    # -- episodes -------------------------------------------------------------------------
    def episode(self, e: int, warmup: bool = False) -> tuple[R.RobotEpisode, list[str]]:
        """Episode ``e`` (evaluation, or warm-up ``e``) and its scripted contexts."""
        rng = np.random.default_rng([self.config.seed, (100_000 if warmup else 0) + e])
        ep = self.env.episode(rng)
        gen = R.RobotContextGenerator(families=R.TRAIN_FAMILIES, lead_steps=self.config.lead_steps, distractor_prob=self.config.distractor_prob)
        return ep, gen.contexts(ep, rng)

    @property
    def l2d(self) -> Any:
        if self._l2d is None:
            from ..l2d import LanguageToDistribution

            t0 = time.perf_counter()
            self._l2d = LanguageToDistribution(self.library, R.ROBOT_TASK, model=self.config.model, batch_size=self.config.batch_size)
            self.timings["model_load_s"] = time.perf_counter() - t0
        return self._l2d

    @property
    def store(self) -> Any:
        if self._store is None:
            from ..finetune.store import PreferenceStore
            from ..l2d.core import sanitize_context

            self._store = PreferenceStore(self.run_dir / "pairs.jsonl")
            self._seen = {sanitize_context(p.context) for p in self._store}
        return self._store

    def model_free(self, method: str, ep: R.RobotEpisode) -> EpisodeResult:
        """``classic`` (ŵ = 0) or ``oracle`` (ŵ = the true w) on one episode."""
        k = self.config.horizon
        w_hat = zero_predictions(self.env.T, k, 4) if method == "classic" else perfect_predictions(ep.w, k)
        r = self.mpc.rollout(self.env.x0(), ep.w, w_hat)
        return EpisodeResult(float(r.total_cost), np.asarray(r.states), np.asarray(r.inputs), np.zeros((0, len(self.library))))

    def closed_loop(
        self,
        ep: R.RobotEpisode,
        contexts: Sequence[str] | Callable[[int], str],
        *,
        learn: bool,
        episode_id: int = 0,
        on_step: Callable[[int, NDArray[np.float64], float], None] | None = None,
    ) -> EpisodeResult:
        """Algorithm 1 on one episode.

        At each step: the context's probabilities (cached), ``ŵ = p @ W`` truncated to the steps
        left, ``u = mpc.act(x, ŵ)``, ``x ← A x + B u + w_t``. With ``learn``, once
        ``w_{s..s+k-1}`` is revealed (at ``t = s + k - 1``, or at the episode's end with a
        shorter window) the distance rule gives pairs for step ``s`` if its context is new; they
        are appended durably, and a DPO round runs when the store reaches the threshold.
        ``contexts`` is a list (scripted feed) or a function ``t -> context`` (live feed).
        """
        from ..finetune.pairs import preference_pairs
        from ..l2d.core import sanitize_context

        env, k, l2d = self.env, self.config.horizon, self.l2d
        W = l2d.trajectories
        A, B = env.A, env.B
        T = env.T
        scripted = not callable(contexts)
        if scripted:
            l2d.prefetch(list(contexts))  # type: ignore[arg-type]
        x = env.x0()
        states = [x.copy()]
        inputs: list[NDArray[np.float64]] = []
        probs = np.zeros((T, len(self.library)))
        ctx_log: list[str] = []
        added = 0
        for t in range(T):
            c = contexts[t] if scripted else contexts(t)  # type: ignore[index, operator]
            ctx_log.append(c)
            p = l2d.probabilities([c])[0]
            probs[t] = p
            w_hat = np.einsum("s,skn->kn", p, W)[: min(k, T - t)]
            u = np.asarray(self.mpc.act(x, w_hat))
            x = A @ x + B @ u + ep.w[t]
            states.append(x.copy())
            inputs.append(u)
            if on_step is not None:
                on_step(t, p, float(np.linalg.norm(x[:2])))
            if not learn:
                continue
            revealed = [t - k + 1] if t < T - 1 else list(range(max(0, T - k), T))
            batch = []
            for s in revealed:
                if s < 0:
                    continue
                key = sanitize_context(ctx_log[s])
                if key in self._seen:
                    continue
                self._seen.add(key)
                batch += preference_pairs(
                    ctx_log[s], ep.w[s : s + k], self.library.names, W,
                    strategy="hardest", probabilities=probs[s], max_pairs=self.config.pairs_per_step,
                    episode=episode_id, t=s,
                )
            if batch:
                added += self.store.append(batch)
                if self.on_pairs_appended is not None:
                    self.on_pairs_appended(len(self.store))
            if self._maybe_train() and scripted and t + 1 < T:
                l2d.prefetch(list(contexts[t + 1 :]))  # type: ignore[index]
        states_arr = np.array(states)
        inputs_arr = np.array(inputs)
        return EpisodeResult(_cost(states_arr, inputs_arr, env.Q, env.R, self.mpc.P), states_arr, inputs_arr, probs, added)

    # -- DPO ------------------------------------------------------------------------------
    def _adapter_dir(self, r: int) -> Path:
        return self.run_dir / "adapters" / f"round-{r:04d}"

    def _restore_adapter(self) -> None:
        """On resume: load the adapter of the last finished round into the model."""
        if self._rounds_done == 0:
            return
        from ..finetune.dpo import load_adapter

        load_adapter(self.l2d.backend, self._adapter_dir(self._rounds_done))
        self.l2d.clear_cache()

    def _maybe_train(self) -> bool:
        """Run a DPO round if the store reached the next threshold; returns whether it did."""
        cfg = self.config
        if self._rounds_done >= cfg.dpo_rounds or len(self.store) < cfg.threshold * (self._rounds_done + 1):
            return False
        from ..finetune.dpo import dpo_round, save_adapter

        r = self._rounds_done + 1
        pairs = self.store.pairs()[: cfg.threshold * r]
        self.log(f"[robot] DPO round {r} on {len(pairs)} pairs ...")
        metrics = dpo_round(self.l2d, pairs, cfg.dpo, round_index=r, pairs_in_store=len(self.store))
        meta = {"round": r, "dataset_size": len(pairs), "metrics": asdict(metrics)}
        save_adapter(self.l2d.backend, self._adapter_dir(r), meta)
        self._rounds_done = r
        self.state["rounds"].append(meta)
        self.timings[f"dpo_round_{r}_s"] = metrics.seconds
        self._save_state()
        self.log(f"[robot] DPO round {r}: {metrics.steps} steps in {metrics.seconds:.1f} s, loss {metrics.loss_first:.3f} -> {metrics.loss_last:.3f}")
        return True

    # -- held-out evaluation --------------------------------------------------------------
    def heldout(self, tag: str) -> dict[str, Any]:
        """p(true scenario) and accuracy on held-out and training paraphrase families."""
        if tag in self.state["heldout"]:
            return self.state["heldout"][tag]  # type: ignore[no-any-return]
        cfg = self.config
        res: dict[str, Any] = {}
        for name, fams, seed in (("heldout", R.HELD_OUT_FAMILIES, 777), ("train_families", R.TRAIN_FAMILIES, 778)):
            ev = R.evaluation_set(self.env, self.library, fams, cfg.heldout_episodes, seed + cfg.seed, lead_steps=cfg.lead_steps, calm_per_episode=4)
            if not ev.contexts:
                continue
            t0 = time.perf_counter()
            p = self.l2d.probabilities(ev.contexts)
            dt = time.perf_counter() - t0
            idx = np.array([self.library.index(lab) for lab in ev.labels])
            gust = idx != self.library.index(R.CALM)
            res[name] = {
                "contexts": len(idx),
                "p_true": float(p[np.arange(len(idx)), idx].mean()),
                "accuracy": float((p.argmax(1) == idx).mean()),
                "p_true_gust_steps": float(p[np.arange(len(idx)), idx][gust].mean()) if gust.any() else float("nan"),
                "accuracy_gust_steps": float((p.argmax(1) == idx)[gust].mean()) if gust.any() else float("nan"),
                "seconds": dt,
            }
        self.state["heldout"][tag] = res
        self._save_state()
        return res

    # -- the whole experiment -------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Runs (or resumes) all methods, writes the outputs; returns the summary rows."""
        cfg = self.config
        t_start = time.perf_counter()
        n_model_eps = 2 * cfg.episodes + cfg.max_warmup_episodes
        bar = _progress(n_model_eps, self.progress)
        try:
            for method in ("classic", "oracle"):
                for e in range(cfg.episodes):
                    if not self._done(method, e):
                        self._record(method, e, self.model_free(method, self.episode(e)[0]))
            # zero-shot (no learning) on the evaluation episodes
            t0 = time.perf_counter()
            for e in range(cfg.episodes):
                if not self._done("zero_shot", e):
                    ep, ctx = self.episode(e)
                    self._record("zero_shot", e, self.closed_loop(ep, ctx, learn=False))
                bar.update(1)
            self.timings.setdefault("zero_shot_s", time.perf_counter() - t0)
            if self._rounds_done == 0:
                self.heldout("before_dpo")
            # instructmpc: warm-up (training) episodes, then evaluation episodes, closed loop
            _ = self.store
            self._restore_adapter()
            t0 = time.perf_counter()
            warm = self.state.setdefault("warmup_done", 0)
            while warm < cfg.max_warmup_episodes and self._rounds_done < cfg.dpo_rounds:
                ep, ctx = self.episode(warm, warmup=True)
                res = self.closed_loop(ep, ctx, learn=True, episode_id=100_000 + warm)
                warm += 1
                self.state["warmup_done"] = warm
                self.state.setdefault("warmup_costs", []).append(res.cost)
                self._save_state()
                bar.update(1)
            bar.update(cfg.max_warmup_episodes - warm)
            for e in range(cfg.episodes):
                if not self._done("instructmpc", e):
                    ep, ctx = self.episode(e)
                    self._record("instructmpc", e, self.closed_loop(ep, ctx, learn=True, episode_id=e))
                bar.update(1)
                bar.set_postfix(pairs=len(self.store), rounds=self._rounds_done)
            self.timings.setdefault("instructmpc_s", time.perf_counter() - t0)
            if self._rounds_done > 0:
                self.heldout("after_dpo")
        finally:
            bar.close()
        self.timings["total_s_this_invocation"] = time.perf_counter() - t_start
        self._save_state()
        return self.write_outputs()

    # -- outputs --------------------------------------------------------------------------
    def costs(self, method: str) -> NDArray[np.float64]:
        d = self.state["episodes"].get(method, {})
        return np.array([d[str(e)] for e in range(self.config.episodes) if str(e) in d])

    def write_outputs(self) -> dict[str, Any]:
        """summary.csv, episodes.csv, heldout.csv, the plots; returns the summary."""
        cfg = self.config
        rows = []
        for m in METHODS:
            c = self.costs(m)
            rows.append({"method": m, "episodes": len(c), "mean_cost": float(c.mean()) if len(c) else float("nan"), "std_cost": float(c.std(ddof=1)) if len(c) > 1 else 0.0})
        lines = ["method,episodes,mean_cost,std_cost"] + [f"{r['method']},{r['episodes']},{r['mean_cost']:.4f},{r['std_cost']:.4f}" for r in rows]
        atomic_write_text(self.out / "summary.csv", "\n".join(lines) + "\n")
        ep_lines = ["episode,seed," + ",".join(METHODS)]
        for e in range(cfg.episodes):
            vals = [self.state["episodes"].get(m, {}).get(str(e)) for m in METHODS]
            ep_lines.append(f"{e},{cfg.seed}," + ",".join("" if v is None else f"{v:.4f}" for v in vals))
        atomic_write_text(self.out / "episodes.csv", "\n".join(ep_lines) + "\n")
        h_lines = ["stage,family_set,contexts,p_true,accuracy,p_true_gust_steps,accuracy_gust_steps"]
        for stage, res in self.state["heldout"].items():
            for fam, r in res.items():
                h_lines.append(f"{stage},{fam},{r['contexts']},{r['p_true']:.4f},{r['accuracy']:.4f},{r['p_true_gust_steps']:.4f},{r['accuracy_gust_steps']:.4f}")
        atomic_write_text(self.out / "heldout.csv", "\n".join(h_lines) + "\n")
        extra = {
            "rounds": self.state["rounds"],
            "warmup_episodes": self.state.get("warmup_done", 0),
            "warmup_costs": self.state.get("warmup_costs", []),
            "pairs_in_store": len(self.store) if self._store is not None or (self.run_dir / "pairs.jsonl").exists() else 0,
            "timings": self.timings,
            "l2d_stats": dict(self._l2d.stats) if self._l2d is not None else {},
            "config": cfg.to_json(),
        }
        atomic_write_text(self.out / "run_info.json", json.dumps(extra, indent=1, default=float))
        try:
            self.plot()
        except ImportError as exc:  # matplotlib missing: outputs without the figure
            warnings.warn(f"no plot: {exc}", stacklevel=2)
        return {"summary": rows, **extra}

    def plot(self) -> Path:
        """Average trajectory (plane) with a variance band, a zoom on gusts, error vs time."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Polygon

        cfg = self.config
        y = self.env.path()
        colors = {"classic": "tab:red", "zero_shot": "tab:orange", "instructmpc": "tab:blue", "oracle": "tab:green"}
        fig, axes = plt.subplots(1, 3, figsize=(17, 5.6))
        zoom_pts: list[NDArray[np.float64]] = []
        gust0 = [g for g in self.env.gust_steps if g < cfg.T]
        zoom_lo, zoom_hi = (max(0, gust0[0] - 3), min(cfg.T, gust0[min(4, len(gust0) - 1)] + 8)) if gust0 else (0, cfg.T)
        for m in METHODS:
            eps = [e for e in range(cfg.episodes) if self._episode_path(m, e).exists()]
            if not eps:
                continue
            S = np.stack([np.load(self._episode_path(m, e))["states"] for e in eps])  # (E, T+1, 4)
            pos = S[:, :, :2] + y[None]
            mean = pos.mean(0)
            # variance band: ±1 std of the deviation across the target path (its normal)
            tang = np.gradient(y, axis=0)
            normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
            dev = np.einsum("etd,td->et", pos - y[None], normal)
            band = dev.std(0)[:, None] * normal
            err = np.linalg.norm(S[:, :, :2], axis=-1)
            for ax, lo, hi in ((axes[0], 0, cfg.T + 1), (axes[1], zoom_lo, zoom_hi + 1)):
                up, dn = (mean + band)[lo:hi], (mean - band)[lo:hi]
                ax.add_patch(Polygon(np.concatenate([up, dn[::-1]]), closed=True, color=colors[m], alpha=0.12, lw=0))
                ax.plot(mean[lo:hi, 0], mean[lo:hi, 1], color=colors[m], lw=1.6, label=f"{m} (mean of {len(eps)})")
            zoom_pts.append(mean[zoom_lo : zoom_hi + 1])
            tt = np.arange(cfg.T + 1)
            axes[2].plot(tt, err.mean(0), color=colors[m], lw=1.3, label=m)
            axes[2].fill_between(tt, err.mean(0) - err.std(0), err.mean(0) + err.std(0), color=colors[m], alpha=0.15)
        for ax, lo, hi, title in ((axes[0], 0, cfg.T + 1, "average trajectory (band: ±1 std across the path)"), (axes[1], zoom_lo, zoom_hi + 1, f"zoom: steps {zoom_lo}-{zoom_hi} (gusts {', '.join(str(g) for g in gust0[:5])})")):
            ax.plot(y[lo:hi, 0], y[lo:hi, 1], "k--", lw=1, label="target (astroid)")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(title)
            ax.set_xlabel("east")
            ax.set_ylabel("north")
        pts = np.concatenate(zoom_pts + [y[zoom_lo : zoom_hi + 1]]) if zoom_pts else y
        lo_xy, hi_xy = pts.min(0) - 0.25, pts.max(0) + 0.25
        axes[1].set_xlim(lo_xy[0], hi_xy[0])
        axes[1].set_ylim(lo_xy[1], hi_xy[1])
        axes[0].legend(fontsize=8, loc="upper right")
        for g in gust0:
            axes[2].axvline(g, color="grey", lw=0.5, alpha=0.5)
        axes[2].set_title("tracking error ||p_t - y_t|| (mean ± std); grey: gust steps")
        axes[2].set_xlabel("step t")
        axes[2].legend(fontsize=8)
        fig.tight_layout()
        path = atomic_write(self.out / "trajectories.png", lambda fh: fig.savefig(fh, format="png", dpi=110))
        plt.close(fig)
        return path


class _NoBar:
    def update(self, n: int = 1) -> None: ...
    def set_postfix(self, **kw: Any) -> None: ...
    def close(self) -> None: ...


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, desc="robot (L2D episodes)", unit="ep", file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# live mode
# ---------------------------------------------------------------------------------------------
def run_live(exp: RobotExperiment, step_seconds: float, stream: Any = None) -> EpisodeResult:
    """One closed-loop episode whose contexts are lines read from ``stream`` (stdin): each line
    becomes the context from the next step on. Pairs and DPO rounds work as in the experiment."""
    stream = sys.stdin if stream is None else stream
    lines: queue.Queue[str] = queue.Queue()

    def reader() -> None:
        for line in stream:
            lines.put(line.rstrip("\n"))

    threading.Thread(target=reader, daemon=True).start()
    current = ["No wind reports."]

    def feed(t: int) -> str:
        if t > 0 and step_seconds > 0:
            time.sleep(step_seconds)
        while True:
            try:
                current[0] = lines.get_nowait()
                print(f"t={t:3d} new context: {current[0]!r}", flush=True)
            except queue.Empty:
                break
        return current[0]

    names = exp.library.names
    gusts = set(exp.env.gust_steps)

    def on_step(t: int, p: NDArray[np.float64], err: float) -> None:
        mark = " <- gust" if t in gusts else ""
        print(f"t={t:3d} predicted {names[int(p.argmax())]:>9s} (p={p.max():.2f})  error {err:6.3f}{mark}", flush=True)

    print("live: type a context line (e.g. 'Weather radar: a strong gust from the west arrives now.') and press Enter", flush=True)
    exp._restore_adapter()
    ep, _ = exp.episode(0)
    res = exp.closed_loop(ep, feed, learn=True, episode_id=900_000 + int(time.time()) % 100_000, on_step=on_step)
    print(f"live episode cost {res.cost:.2f}; pairs in store {len(exp.store)}; DPO rounds {exp._rounds_done}", flush=True)
    return res


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def _run(args: argparse.Namespace) -> int:
    import torch  # noqa: F401  (fail early with a clear message if the llm extra is missing)

    cfg = RobotExperimentConfig.quick() if args.quick else RobotExperimentConfig()
    over: dict[str, Any] = {}
    for name in ("episodes", "seed", "threshold", "model"):
        v = getattr(args, name)
        if v is not None:
            over[name] = v
    cfg = replace(cfg, **over)
    out = Path(args.out if args.out else ("results/robot-quick" if args.quick else "results/robot"))
    if args.overwrite and not (args.resume or args.live) and (out / "run").exists():
        import shutil

        shutil.rmtree(out / "run")
    exp = RobotExperiment(cfg, out, resume=args.resume or args.live, progress=not args.no_progress)
    if args.live:
        run_live(exp, args.step_seconds)
        return 0
    t0 = time.perf_counter()
    summary = exp.run()
    print(f"Robot tracking, {cfg.episodes} episodes per method (seed {cfg.seed}); wall {time.perf_counter() - t0:.1f} s")
    print(f"{'method':<12}{'episodes':>9}{'mean cost':>12}{'std':>10}")
    for r in summary["summary"]:
        print(f"{r['method']:<12}{r['episodes']:>9}{r['mean_cost']:>12.2f}{r['std_cost']:>10.2f}")
    for stage, res in exp.state["heldout"].items():
        for fam, r in res.items():
            print(f"{stage:<11} {fam:<15} p(true)={r['p_true']:.3f} accuracy={r['accuracy']:.3f} ({r['contexts']} contexts)")
    print(f"outputs in {out}/ (summary.csv, episodes.csv, heldout.csv, trajectories.png, run_info.json)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Adds the ``robot`` subcommand."""
    p = subparsers.add_parser("robot", help="robot-tracking experiment: classic, zero_shot, instructmpc (DPO), oracle")
    p.add_argument("--out", default=None, help="output directory (default results/robot, or results/robot-quick with --quick)")
    p.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    p.add_argument("--overwrite", action="store_true", help="discard a previous run in --out and start afresh")
    p.add_argument("--quick", action="store_true", help="tiny run (2 episodes of 60 steps, 16-pair DPO round) for tests")
    p.add_argument("--live", action="store_true", help="closed loop on one episode with contexts typed on stdin")
    p.add_argument("--step-seconds", type=float, default=0.5, help="live mode: seconds per control step")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--threshold", type=int, default=None, help="pairs per DPO round (default 240)")
    p.add_argument("--model", default=None, help="local Hugging Face checkpoint or .gguf (default: bundled SmolLM2-135M)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)
