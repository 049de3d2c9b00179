"""``InstructMPC``: the paper's Algorithm 1 as one object you put on your own plant.

At each step ``act(x, context)`` turns the context into ``p(s | c_t)`` (the L2D, cached by
context), builds the forecast (probabilities, scenario trajectories, ``ŵ = p @ W``) and asks the
controller for ``u``. ``observe(w_t)`` reveals the disturbance that really happened; once
``w_{s..s+k-1}`` is known (at ``t = s + k - 1``, or with a shorter window at the episode's end),
the distance rule ranks the scenarios for step ``s`` and, if its context is new, the preference
pairs go durably to the store. Every ``threshold`` new pairs a DPO round fine-tunes the language
model (inline, or in a background worker while control goes on with the previous adapter).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..finetune.dpo import DpoSettings
from ..finetune.pairs import PreferencePair, preference_pairs
from ..l2d.core import LanguageToDistribution, sanitize_context
from ..l2d.errors import InvalidArgumentError
from ..l2d.joint import JointL2D
from .affine_head import AffineHead
from .errors import LoopInputError, LoopStateError, TrainingFailedWarning
from .forecast import Forecast
from .rundir import RunDir, _MemoryStore
from .training import BackgroundTrainer, RoundResult, run_round

__all__ = ["InstructMPC", "ScenarioController"]

PairRule = Literal["hardest", "best_vs_rest", "all"]


@runtime_checkable
class ScenarioController(Protocol):
    """A controller the loop can drive: ``.horizon`` (int) and ``.act(x, forecast) -> u``.

    :class:`~instructmpc.LqMpc` is accepted as it is (it gets ``forecast.mean``).
    """

    horizon: int

    def act(self, x: Any, forecast: Forecast) -> Any: ...


@dataclass
class _Step:
    """What the loop remembers of an acted step until its window is revealed."""

    t: int
    context: str
    probabilities: dict[str, NDArray[np.float64]]  # per module (S_i,)
    trajectories: dict[str, NDArray[np.float64]]  # per module (S_i, k, n)
    joint: NDArray[np.float64]  # (S, k, n)
    baseline: NDArray[np.float64] | None


class InstructMPC:
    """The closed loop: L2D → forecast → controller, preference pairs, DPO rounds, a run directory.

    Args:
        controller: an :class:`~instructmpc.LqMpc` (uses the forecast's mean, as in the paper) or
            any object with ``.horizon`` and ``.act(x, forecast)`` (:class:`ScenarioController`).
        l2d: a :class:`~instructmpc.LanguageToDistribution` or a :class:`~instructmpc.JointL2D`
            (several modules whose product is the joint scenario). Its trajectories' horizon must
            be at least the controller's. Or an :class:`~instructmpc.AffineHead` (the provable
            learner of Theorem 1: frozen language-model features, ``ŵ = Θ φ(c)``, online steps
            with the tailored loss): it learns by its own step (no pairs, no DPO rounds) and its
            state is saved in ``run_dir`` at every episode end.
        run_dir: directory for the store, the seen contexts, the state and the adapters;
            reopening an existing one resumes it (rounds, pairs, newest adapter). ``None`` keeps
            everything in memory (nothing survives the process).
        threshold: new preference pairs per DPO round (the paper: 240 robot, 500 energy).
        rounds: maximum number of rounds; ``None`` runs a round every ``threshold`` new pairs for
            as long as the loop lives.
        dpo: LoRA / DPO settings of one round (default ``DpoSettings()``).
        learning: ``False`` makes a zero-shot controller: no pairs, no rounds.
        training: ``"inline"`` (the round runs inside :meth:`observe`; deterministic) or
            ``"background"`` (a worker trains a copy of the model; :meth:`act` keeps answering
            with the previous adapter and switches when the round is done).
        pair_rule: ``"hardest"`` (the closest scenario against the ``pairs_per_step`` the model
            finds most probable among the worse: the pairs that teach most), ``"best_vs_rest"``
            or ``"all"`` (every ordered pair of the paper's distance rule).
        pairs_per_step: cap on pairs per revealed step (``None``: no cap).
        balance: class-balance each round's pairs over the chosen scenario.
        replay: a round trains on the ``replay`` most recent pairs (``None``: the whole store).
        episode_length: steps per episode, if known: forecasts are then truncated to the steps
            left (the controller ignores disturbances past the episode's end).
        train_backend: for an L2D that scores with a served model (``model="http://..."``): a
            local backend of the same model (e.g. ``HFCausalLMBackend(path)``) that the DPO
            rounds train; each new adapter is then put on the server, or, where the server
            cannot take it, scoring moves to the local tuned model (with a warning). Without it a
            served L2D runs zero-shot (a warning says so).
    """

    def __init__(
        self,
        controller: Any,
        l2d: LanguageToDistribution | JointL2D,
        run_dir: str | os.PathLike[str] | None,
        *,
        threshold: int = 240,
        rounds: int | None = None,
        dpo: DpoSettings | None = None,
        learning: bool = True,
        training: Literal["inline", "background"] = "inline",
        pair_rule: PairRule = "hardest",
        pairs_per_step: int | None = 2,
        balance: bool = False,
        replay: int | None = None,
        episode_length: int | None = None,
        train_backend: Any = None,
    ) -> None:
        from .._core import LqMpc

        self._head: AffineHead | None = l2d if isinstance(l2d, AffineHead) else None
        if isinstance(controller, LqMpc):
            self._lq = True
        elif isinstance(getattr(controller, "horizon", None), int) and callable(getattr(controller, "act", None)):
            self._lq = False
        else:
            raise InvalidArgumentError(
                "controller", "expected an LqMpc or an object with .horizon (int) and .act(x, forecast)"
            )
        if self._head is not None:
            self._modules: dict[str, LanguageToDistribution] = {}
            self._joint: JointL2D | None = None
        elif isinstance(l2d, JointL2D):
            self._modules = dict(l2d.modules)
            self._joint = l2d
        elif isinstance(l2d, LanguageToDistribution):
            self._modules = {"": l2d}
            self._joint = None
        else:
            raise InvalidArgumentError(
                "l2d", f"expected a LanguageToDistribution, a JointL2D or an AffineHead, got {type(l2d).__name__}"
            )
        self.controller = controller
        self.l2d = l2d
        self.horizon = int(controller.horizon)
        first = next(iter(self._modules.values()), None)
        self.k: int = self._head.k if self._head is not None else int(first.trajectories.shape[1])  # type: ignore[union-attr]
        self.n: int = self._head.n if self._head is not None else int(first.trajectories.shape[2])  # type: ignore[union-attr]
        if self.k < self.horizon:
            raise InvalidArgumentError(
                "l2d", f"scenario trajectories have k = {self.k} steps, the controller's horizon is {self.horizon}"
            )
        if not isinstance(threshold, int) or isinstance(threshold, bool) or threshold < 1:
            raise InvalidArgumentError("threshold", f"must be a positive int, got {threshold!r}")
        for name, v in (
            ("rounds", rounds),
            ("pairs_per_step", pairs_per_step),
            ("replay", replay),
            ("episode_length", episode_length),
        ):
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < (0 if name == "rounds" else 1)):
                raise InvalidArgumentError(name, f"must be None or an int >= {0 if name == 'rounds' else 1}, got {v!r}")
        if training not in ("inline", "background"):
            raise InvalidArgumentError("training", f"must be 'inline' or 'background', got {training!r}")
        if pair_rule not in ("hardest", "best_vs_rest", "all"):
            raise InvalidArgumentError("pair_rule", f"must be 'hardest', 'best_vs_rest' or 'all', got {pair_rule!r}")
        if training == "background" and run_dir is None:
            raise InvalidArgumentError(
                "training", "background rounds need a run_dir (the adapter is handed over on disk)"
            )
        dpo = DpoSettings() if dpo is None else dpo
        if not isinstance(dpo, DpoSettings):
            raise InvalidArgumentError("dpo", f"expected a DpoSettings, got {type(dpo).__name__}")
        self.threshold, self.max_rounds, self.dpo = threshold, rounds, dpo
        self.learning, self.training = bool(learning), training
        self.pair_rule, self.pairs_per_step, self.balance, self.replay = (
            pair_rule,
            pairs_per_step,
            bool(balance),
            replay,
        )
        self.episode_length = episode_length
        self._served = first is not None and _is_served(first.backend)
        self.train_backend = train_backend
        if train_backend is not None and not hasattr(train_backend, "model"):
            raise InvalidArgumentError("train_backend", "must be a local backend with a model (e.g. HFCausalLMBackend)")
        if self._served and self.learning and train_backend is None:
            warnings.warn(
                "the L2D scores with a served model and no train_backend was given: no DPO rounds "
                "(pass train_backend=HFCausalLMBackend(<the same model>) to fine-tune)",
                TrainingFailedWarning,
                stacklevel=2,
            )
        settings = {
            "threshold": threshold, "rounds": rounds, "training": training, "pair_rule": pair_rule,
            "pairs_per_step": pairs_per_step, "balance": self.balance, "replay": replay,
            "dpo": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(dpo).items()},
        }  # fmt: skip
        self._run: RunDir | None = None
        self._mem_stores: dict[str, Any] = {}
        self._mem_seen: set[str] = set()
        self._mem_rounds: list[dict[str, Any]] = []
        self._episodes = 0
        if self._head is not None:
            # the head learns by its own online step: no pairs, no DPO rounds; its state (Θ, step
            # counter, pending gradients) is saved in run_dir at every episode end
            self._head_dir: Path | None = None if run_dir is None else Path(run_dir)
            if self._head_dir is not None:
                self._head_dir.mkdir(parents=True, exist_ok=True)
                if self._head.load(self._head_dir):
                    self._episodes = self._head.episodes
        elif run_dir is not None:
            joint = None if self._joint is None or self._joint.explicit is None else self._joint.explicit
            self._run = RunDir(run_dir, self._modules, settings, joint)
            self._episodes = self._run.episodes
            self._restore_adapter()
        else:
            self._mem_stores = {name: _MemoryStore() for name in self._modules}
        self._trainer = BackgroundTrainer()
        self._failed_at: int | None = None  # pairs count when the last round failed
        self._t = 0
        self._pending: dict[int, _Step] = {}
        self._w: dict[int, NDArray[np.float64]] = {}
        self._acted: _Step | None = None
        self._components: dict[int, dict[str, NDArray[np.float64]]] = {}
        self.last_forecast: Forecast | None = None
        self.stats = {"steps": 0, "pairs_added": 0, "adapter_swaps": 0}

    # -- state ------------------------------------------------------------------------------
    @property
    def run_dir(self) -> Path | None:
        """The run directory, or ``None`` for an in-memory loop."""
        return None if self._run is None else self._run.path

    @property
    def _stores(self) -> dict[str, Any]:
        return self._run.stores if self._run is not None else self._mem_stores

    @property
    def _seen(self) -> set[str]:
        return self._run.seen if self._run is not None else self._mem_seen

    @property
    def pairs(self) -> int:
        """Preference pairs in the store (all modules)."""
        return sum(len(s) for s in self._stores.values())

    @property
    def rounds(self) -> list[dict[str, Any]]:
        """Metadata of the finished DPO rounds (round index, pairs, per-module metrics)."""
        return self._run.rounds() if self._run is not None else list(self._mem_rounds)

    @property
    def rounds_done(self) -> int:
        """Number of finished DPO rounds."""
        return len(self.rounds)

    @property
    def training_in_progress(self) -> bool:
        """Whether a background round is running."""
        return self._trainer.busy

    @property
    def episodes(self) -> int:
        """Episodes ended so far (the episode index pairs are labelled with)."""
        return self._episodes

    @property
    def t(self) -> int:
        """The next step's index within the current episode."""
        return self._t

    def stored_pairs(self) -> dict[str, list[PreferencePair]]:
        """``{module: pairs}`` (module ``""`` for a single L2D), oldest first."""
        return {name: s.pairs() for name, s in self._stores.items()}

    def prefetch(self, contexts: Sequence[str]) -> None:
        """Score and cache contexts ahead of step-by-step use (e.g. a scripted feed)."""
        self.l2d.prefetch(list(contexts))

    # -- the loop ---------------------------------------------------------------------------
    def act(self, x: ArrayLike, context: str, *, trajectories: Any = None) -> NDArray[np.float64]:
        """One control step: context → ``p(s|c)`` → forecast → ``u``.

        Args:
            x: ``(n_x,)`` current plant state, finite.
            context: this step's context text.
            trajectories: this step's scenario trajectories if they change with time (season,
                hour of day): ``(S, k, n)`` for a single L2D; for a :class:`JointL2D` a mapping
                ``{module: (S_i, k, n)}`` with optional ``"baseline": (k, n)``. Default: the
                L2D's own.

        Returns:
            the controller's ``u`` (for :class:`~instructmpc.LqMpc`: ``(m,)``).

        Raises:
            LoopInputError: ``x`` not finite / not 1-D, ``context`` not a ``str``, bad ``trajectories``.
        """
        self._poll_background()
        xa = self._vector(x, "x", None)
        if not isinstance(context, str):
            raise LoopInputError("context", f"must be a str, got {type(context).__name__}")
        if self._acted is not None:
            raise LoopStateError("x", "act() called twice without observe(w) in between")
        if self._head is not None:
            return self._act_head(xa, context, trajectories)
        ctx = sanitize_context(context, first_module_max_chars(self._modules))
        probs = {name: m.probabilities([ctx])[0] for name, m in self._modules.items()}
        trajs, baseline = self._step_trajectories(trajectories)
        if self._joint is not None:
            p = self._joint.joint([probs[nm][None] for nm in self._modules])[0]
            W = (
                self._joint.combine()
                if trajectories is None
                else self._joint.combine([trajs[nm] for nm in self._modules], baseline)
            )
            names = self._joint.names
        else:
            p, W, names = probs[""], trajs[""], self._modules[""].names
        h = self.horizon if self.episode_length is None else max(0, min(self.horizon, self.episode_length - self._t))
        Wh = W[:, :h]
        forecast = Forecast(names, p, Wh, np.einsum("s,skn->kn", p, Wh), self._t, ctx)
        self.last_forecast = forecast
        u = self.controller.act(xa, forecast.mean) if self._lq else self.controller.act(xa, forecast)
        self._acted = _Step(self._t, ctx, probs, trajs, W, baseline)
        return np.asarray(u, dtype=np.float64)

    def observe(self, w: ArrayLike, *, components: Mapping[str, ArrayLike] | None = None) -> int:
        """Reveal ``w_t``, the disturbance that happened after the last :meth:`act`.

        Windows that are now complete (``w_{s..s+k-1}``, ``s = t - k + 1``) give preference pairs
        for step ``s`` if its context is new; a DPO round runs (or starts, in the background) when
        the store has ``threshold`` new pairs.

        Args:
            w: ``(n,)`` the realised disturbance, in the scenarios' units.
            components: for a :class:`JointL2D`, optionally ``{module: (n,)}`` the part of ``w``
                each module predicts (e.g. PV and load separately); each module's pairs then rank
                its own trajectories against its own component. Without it a module's pairs rank
                the joint trajectories with the other modules held at their best scenario.

        Returns:
            the number of pairs added to the store by this call.

        Raises:
            LoopStateError: no :meth:`act` before this call.
            LoopInputError: ``w`` not ``(n,)`` or not finite; bad ``components``.
        """
        if self._acted is None:
            raise LoopStateError("w", "observe(w) called without a preceding act(x, context)")
        wa = self._vector(w, "w", self.n)
        comps: dict[str, NDArray[np.float64]] = {}
        if components is not None:
            if self._joint is None or not isinstance(components, Mapping) or set(components) - set(self._modules):
                raise LoopInputError(
                    "components", f"expected a mapping over the modules {sorted(self._modules)} (JointL2D only)"
                )
            comps = {name: self._vector(v, f"components[{name!r}]", self.n) for name, v in components.items()}
        step = self._acted
        self._acted = None
        t = step.t
        self._t += 1
        self.stats["steps"] += 1
        if self._head is not None:
            self._head.observe(wa, learning=self.learning)
            return 0
        if not self.learning:
            return 0
        self._pending[t] = step
        self._w[t] = wa
        if comps:
            self._components[t] = comps
        s = t - self.k + 1
        return self._reveal([s] if s >= 0 else [])

    def end_episode(self) -> int:
        """End the episode: the steps whose windows were still open are revealed with the shorter
        windows that remain; the next :meth:`act` starts step 0 of a new episode. Returns the
        pairs added."""
        if self._acted is not None:
            raise LoopStateError("w", "end_episode() called after act() without observe(w)")
        added = self._reveal(sorted(self._pending)) if self.learning and self._head is None else 0
        if self._head is not None:
            self._head.end_episode()
            if self._head_dir is not None:
                self._head.save(self._head_dir)
        self._pending.clear()
        self._w.clear()
        self._components.clear()
        self._t = 0
        self._episodes += 1
        if self._run is not None:
            self._run.set_episodes(self._episodes)
        return added

    def close(self, wait: bool = True) -> None:
        """Wait for a background round to finish (``wait``) and load its adapter; no new round
        starts, so when this returns no worker is running (with ``wait``)."""
        if wait:
            self._trainer.join()
            self._poll_background(start_next=False)

    def __enter__(self) -> InstructMPC:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _act_head(self, x: NDArray[np.float64], context: str, trajectories: Any) -> NDArray[np.float64]:
        """:meth:`act` with an :class:`AffineHead`: the forecast's mean is ``Θ_t φ(c_t)``; its
        probabilities and trajectories are the frozen L2D's (what the head started from)."""
        head = self._head
        assert head is not None
        if trajectories is not None:
            raise LoopInputError("trajectories", "an AffineHead predicts from its own parameters; pass none")
        ctx = sanitize_context(context)
        h = self.horizon if self.episode_length is None else max(0, min(self.horizon, self.episode_length - self._t))
        phi, mean = head.act(ctx, h)
        S = head.features.scenarios
        forecast = Forecast(head.names, phi[:S].copy(), head.trajectories[:, :h], mean, self._t, ctx)
        self.last_forecast = forecast
        u = self.controller.act(x, forecast.mean) if self._lq else self.controller.act(x, forecast)
        self._acted = _Step(self._t, ctx, {}, {}, head.trajectories, None)
        return np.asarray(u, dtype=np.float64)

    # -- pairs ------------------------------------------------------------------------------
    def _reveal(self, steps: Sequence[int]) -> int:
        T_end = max(self._w) + 1 if self._w else 0
        new: dict[str, list[PreferencePair]] = {name: [] for name in self._modules}
        new_seen: list[str] = []
        for s in steps:
            step = self._pending.pop(s, None)
            if step is None:
                continue
            h = min(self.k, T_end - s)
            if h < 1:
                continue
            window = np.stack([self._w[j] for j in range(s, s + h)])
            comps = [self._components.get(j, {}) for j in range(s, s + h)]
            self._w.pop(s, None)  # later windows start after s
            self._components.pop(s, None)
            if step.context in self._seen or step.context in new_seen:
                continue
            new_seen.append(step.context)
            for name, pairs in self._pairs_for(step, window, comps, s).items():
                new[name] += pairs
        added = 0
        for name, pairs in new.items():
            if pairs:
                added += self._stores[name].append(pairs)
        if new_seen:
            if self._run is not None:
                self._run.add_seen(new_seen)
            else:
                self._mem_seen.update(new_seen)
        self.stats["pairs_added"] += added
        if added:
            self._maybe_train()
        return added

    def _pairs_for(
        self, step: _Step, window: NDArray[np.float64], comps: list[dict[str, NDArray[np.float64]]], s: int
    ) -> dict[str, list[PreferencePair]]:
        kw: dict[str, Any] = {
            "strategy": self.pair_rule, "max_pairs": self.pairs_per_step, "episode": self._episodes, "t": s,
        }  # fmt: skip
        if self._joint is None:
            m = self._modules[""]
            return {
                "": preference_pairs(
                    step.context, window, m.names, step.trajectories[""], probabilities=step.probabilities[""], **kw
                )
            }
        out: dict[str, list[PreferencePair]] = {}
        h = len(window)
        shape = self._joint.shape
        d = np.sqrt(np.einsum("skn->s", (step.joint[:, :h] - window[None]) ** 2))
        best = np.unravel_index(int(np.argmin(d)), shape)
        for i, (name, m) in enumerate(self._modules.items()):
            if all(name in c for c in comps):
                win = np.stack([c[name] for c in comps])
                traj = step.trajectories[name]
            else:  # the module's alternatives, the other modules held at their best scenario
                win = window
                idx = [slice(None) if jj == i else int(b) for jj, b in enumerate(best)]
                traj = step.joint.reshape(*shape, *step.joint.shape[1:])[tuple(idx)]
            out[name] = preference_pairs(step.context, win, m.names, traj, probabilities=step.probabilities[name], **kw)
        return out

    # -- rounds -----------------------------------------------------------------------------
    def _training_modules(self) -> dict[str, Any]:
        """The modules DPO trains: the live ones, or views on ``train_backend`` (served L2D)."""
        if not self._served:
            return self._modules
        return {name: m.with_backend(self.train_backend) for name, m in self._modules.items()}

    def _install_adapter(self, path: Path) -> None:
        """Put a finished round's adapter where scoring happens (the live model, or the server)."""
        from ..l2d.adapters import install_adapter

        l2ds: list[Any] = [*self._modules.values(), *([] if self._joint is None else [self._joint])]
        if install_adapter(l2ds, path, train_backend=self.train_backend if self._served else None) == "local":
            self._served = False

    def _due(self) -> bool:
        if not self.learning or self._trainer.busy or (self._served and self.train_backend is None):
            return False
        done = self.rounds_done
        if self.max_rounds is not None and done >= self.max_rounds:
            return False
        if self._failed_at is not None and self.pairs < self._failed_at + self.threshold:
            return False
        return self.pairs >= self.threshold * (done + 1)

    def _maybe_train(self) -> None:
        if not self._due():
            return
        r = self.rounds_done + 1
        kw: dict[str, Any] = {
            "round_index": r, "replay": self.replay, "balance": self.balance, "pairs_total": self.pairs,
            "adapter_dir": None if self._run is None else self._run.adapter_dir(r),
        }  # fmt: skip
        if self.training == "background":
            self._trainer.start(self._training_modules(), self._stores, self.dpo, **kw)
            return
        try:
            res = run_round(self._training_modules(), self._stores, self.dpo, **kw)
        except (KeyboardInterrupt, SystemExit, MemoryError):
            raise
        except InvalidArgumentError:
            raise
        except Exception as exc:  # a failed round must not stop control; the pairs stay stored
            self._round_failed(exc)
            return
        self._round_done(res, swap=self._served)

    def _round_failed(self, exc: BaseException) -> None:
        self._failed_at = self.pairs
        warnings.warn(
            f"DPO round {self.rounds_done + 1} failed ({type(exc).__name__}: {exc}); control goes on with the "
            f"previous adapter, the {self.pairs} pairs are kept, the next attempt after {self.threshold} more pairs",
            TrainingFailedWarning,
            stacklevel=3,
        )

    def _round_done(self, res: RoundResult, *, swap: bool) -> None:
        if self._run is None:
            self._mem_rounds.append(
                {"round": res.round_index, "pairs_in_store": self.pairs, "seconds": res.seconds, "metrics": res.metrics}
            )
        if swap and res.adapter is not None:
            self._install_adapter(res.adapter)
            self.stats["adapter_swaps"] += 1
        for m in self._modules.values():
            m.clear_cache()
        self._failed_at = None

    def _poll_background(self, start_next: bool = True) -> None:
        res, err = self._trainer.poll()
        if err is not None:
            self._round_failed(err)
        elif res is not None:
            self._round_done(res, swap=True)
            if start_next:  # pairs that arrived during the round may already make the next one due
                self._maybe_train()

    def _restore_adapter(self) -> None:
        """On reopening a run directory: load the newest complete adapter."""
        assert self._run is not None
        rounds = self._run.rounds()
        if not rounds:
            return
        if self._served and self.train_backend is None:
            warnings.warn(
                f"{self._run.path} holds {len(rounds)} DPO round(s) but the served L2D has no train_backend: "
                "scoring with the server's model as it is",
                TrainingFailedWarning,
                stacklevel=3,
            )
            return
        self._install_adapter(self._run.adapter_dir(len(rounds)))
        for m in self._modules.values():
            m.clear_cache()

    # -- validation -------------------------------------------------------------------------
    def _vector(self, v: Any, name: str, n: int | None) -> NDArray[np.float64]:
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise LoopInputError(name, f"must be a numeric array: {exc}") from None
        if a.ndim != 1 or (n is not None and a.shape[0] != n):
            raise LoopInputError(name, f"expected shape ({n if n is not None else 'n'},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise LoopInputError(name, "contains NaN or infinity")
        return a

    def _step_trajectories(self, given: Any) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.float64] | None]:
        base = None if self._joint is None else self._joint.baseline
        if given is None:
            return {name: m.trajectories for name, m in self._modules.items()}, base
        if self._joint is None:
            return {"": self._traj(given, "trajectories", len(self._modules[""].names))}, None
        if not isinstance(given, Mapping) or set(given) - set(self._modules) - {"baseline"}:
            raise LoopInputError(
                "trajectories", f"expected a mapping over the modules {sorted(self._modules)} (+ 'baseline')"
            )
        out = {
            name: self._traj(given[name], f"trajectories[{name!r}]", len(m.names)) if name in given else m.trajectories
            for name, m in self._modules.items()
        }
        if "baseline" in given:
            b = np.asarray(given["baseline"], dtype=np.float64)
            if b.shape != (self.k, self.n) or not np.all(np.isfinite(b)):
                raise LoopInputError(
                    "trajectories['baseline']", f"expected a finite ({self.k}, {self.n}) array, got {b.shape}"
                )
            base = b
        return out, base

    def _traj(self, v: Any, name: str, S: int) -> NDArray[np.float64]:
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (S, self.k, self.n):
            raise LoopInputError(name, f"expected shape ({S}, {self.k}, {self.n}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise LoopInputError(name, "contains NaN or infinity")
        return a


def _is_served(backend: Any) -> bool:
    """Whether ``backend`` scores on an inference server (no model in this process)."""
    from ..l2d.served import ServedBackend

    return isinstance(backend, ServedBackend)


def first_module_max_chars(modules: Mapping[str, LanguageToDistribution]) -> int:
    """The context length limit the modules share (their smallest ``max_context_chars``)."""
    return min(m.max_context_chars for m in modules.values())
