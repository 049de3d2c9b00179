"""``InstructMPC``: the paper's Algorithm 1 as one object you put on your own plant.

At each step ``act(x, context)`` turns the context into a forecast (the forecaster:
``p(s | c_t)`` from the L2D, cached by context, the scenario trajectories and ``ŵ = p @ W``; or
an affine head's ``Θ φ(c_t)``), lets the learners adjust it and asks the controller for ``u``.
``observe(w_t)`` reveals the disturbance that really happened; once ``w_{s..s+k-1}`` is known (at
``t = s + k - 1``, or with a shorter window at the episode's end) the step's window goes to the
learners (:mod:`.learner`): the DPO learner turns it into preference pairs and runs a DPO round
every ``threshold`` new pairs; the head learner takes its online step.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._core import LqMpc
from ..errors import InvalidArgumentError, LoopInputError, LoopStateError, RunDirMismatchError, check_int
from ..finetune.dpo import DpoSettings
from ..finetune.pairs import PreferencePair
from ..l2d.backend import ScoringBackend, require_trainable
from .dpo_learner import DpoLearner, DpoLearnerSettings, PairRule, Training
from .forecast import Forecast
from .forecasters import HeadForecaster, L2DLike, make_forecaster
from .gate import GATE_FILE, RUN_FILES, TrustGate
from .head_learner import HeadLearner
from .learner import Learner
from .rundir import MemoryRunDir, RunDir, RunStorage
from .steps import OpenWindows, StepRecord

__all__ = ["InstructMPC", "ScenarioController"]


@runtime_checkable
class ScenarioController(Protocol):
    """A controller the loop can drive: ``.horizon`` (int) and ``.act(x, forecast) -> u``.

    :class:`~instructmpc.LqMpc` is accepted as it is (it gets ``forecast.mean``).
    """

    @property
    def horizon(self) -> int: ...

    def act(self, x: NDArray[np.float64], forecast: Forecast) -> ArrayLike: ...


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
        threshold: new counted preference pairs per DPO round (the paper: 240 robot, 500 energy;
            see ``repeats`` for what is counted).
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
        repeats: a text that repeats forms pairs at up to ``repeats`` windows per episode, and a
            round trains on each text's ``repeats`` most recent windows; ``threshold`` counts the
            pairs of each text's first window per episode (``docs/loop.md``, "Texts that repeat").
            ``0``: a text forms pairs only the first time it is seen (the rule of earlier runs).
        validation, tolerance: the share of distinct store texts held out of every round; a round
            whose preference accuracy on them falls by more than ``tolerance`` is rejected (the
            previous adapter stays; the round counts toward ``rounds``; ``docs/loop.md``,
            "Rounds that are validated"). ``validation=None``: rounds are not validated.
        episode_length: steps per episode, if known: forecasts are then truncated to the steps
            left (the controller ignores disturbances past the episode's end).
        train_backend: for an L2D that scores with a served model (``model="http://..."``): a
            local backend of the same model (e.g. ``HFCausalLMBackend(path)``) that the DPO
            rounds train; each new adapter is then put on the server, or, where the server
            cannot take it, scoring moves to the local tuned model (with a warning). Without it a
            served L2D runs zero-shot (a warning says so).
        gate: a :class:`~instructmpc.TrustGate`: the controller gets the forecast scaled by a
            learned λ ∈ [0, 1] (λ = 0: classic MPC), the loop's last learner; its state is
            ``gate.npz`` in ``run_dir`` (a run directory made with a gate must be reopened with
            one, and the reverse). ``docs/gate.md``.
    """

    def __init__(
        self,
        controller: LqMpc | ScenarioController,
        l2d: L2DLike,
        run_dir: str | os.PathLike[str] | None,
        *,
        threshold: int = 240,
        rounds: int | None = None,
        dpo: DpoSettings | None = None,
        learning: bool = True,
        training: Training = "inline",
        pair_rule: PairRule = "hardest",
        pairs_per_step: int | None = 2,
        balance: bool = False,
        replay: int | None = None,
        repeats: int = 4,
        validation: float | None = 0.2,
        tolerance: float = 0.02,
        episode_length: int | None = None,
        train_backend: ScoringBackend | None = None,
        gate: TrustGate | None = None,
    ) -> None:
        if not isinstance(controller, LqMpc) and not (
            isinstance(getattr(controller, "horizon", None), int) and callable(getattr(controller, "act", None))
        ):
            raise InvalidArgumentError(
                "controller", "expected an LqMpc or an object with .horizon (int) and .act(x, forecast)"
            )
        self._forecaster = make_forecaster(l2d)
        self.controller = controller
        self.l2d = l2d
        self.horizon = int(controller.horizon)
        self.k: int = self._forecaster.k
        self.n: int = self._forecaster.n
        if self.k < self.horizon:
            raise InvalidArgumentError(
                "l2d", f"scenario trajectories have k = {self.k} steps, the controller's horizon is {self.horizon}"
            )
        settings = DpoLearnerSettings(
            threshold=threshold, rounds=rounds, dpo=DpoSettings() if dpo is None else dpo, training=training,
            pair_rule=pair_rule, pairs_per_step=pairs_per_step, balance=balance, replay=replay,
            repeats=repeats, validation=validation, tolerance=tolerance,
        )  # fmt: skip
        self.episode_length = check_int("episode_length", episode_length, allow_none=True)
        if training == "background" and run_dir is None:
            raise InvalidArgumentError(
                "training", "background rounds need a run_dir (the adapter is handed over on disk)"
            )
        trainable = None if train_backend is None else require_trainable(train_backend, "train_backend")
        self.learning = bool(learning)
        self._run: RunStorage = MemoryRunDir() if run_dir is None else RunDir(run_dir)
        # the learner of this kind of l2d (a trust gate on the forecast comes after it)
        self._dpo: DpoLearner | None = None
        if isinstance(self._forecaster, HeadForecaster):
            learner: Learner = HeadLearner(self._forecaster.head, learning=self.learning)
        else:
            self._dpo = DpoLearner(
                self._forecaster.modules,
                self._forecaster.joint,
                settings,
                learning=self.learning,
                train_backend=trainable,
            )
            learner = self._dpo
        gated = attach_gate(gate, self._run, controller, l2d, self.horizon, self.n)  # the gate comes last
        self._learners: tuple[Learner, ...] = (learner,) if gated is None else (learner, gated)
        self._episodes = 0  # the first learner that counts episodes says how many have ended
        counted = False
        for lr in self._learners:
            ended = lr.resume(self._run)
            if ended is not None and not counted:
                self._episodes, counted = ended, True
        self._t = 0
        self._steps = 0
        self._windows = OpenWindows(self.k)
        self._acted: StepRecord | None = None
        self.last_forecast: Forecast | None = None

    # -- state ------------------------------------------------------------------------------
    @property
    def run_dir(self) -> Path | None:
        """The run directory, or ``None`` for an in-memory loop."""
        return self._run.path

    @property
    def learners(self) -> tuple[Learner, ...]:
        """The learners, in the order the loop calls them."""
        return self._learners

    @property
    def pairs(self) -> int:
        """Preference pairs in the store (all modules)."""
        return 0 if self._dpo is None else self._dpo.pairs

    @property
    def counted_pairs(self) -> int:
        """The stored pairs ``threshold`` counts: those of each text's first window per episode
        (``docs/loop.md``, "Texts that repeat")."""
        return 0 if self._dpo is None else self._dpo.counted_pairs

    @property
    def rounds(self) -> list[dict[str, Any]]:
        """Metadata of the finished DPO rounds (round index, pairs, per-module metrics)."""
        return [] if self._dpo is None else self._dpo.rounds

    @property
    def rounds_done(self) -> int:
        """Number of finished DPO rounds."""
        return len(self.rounds)

    @property
    def training_in_progress(self) -> bool:
        """Whether a background round is running."""
        return self._dpo is not None and self._dpo.busy

    @property
    def episodes(self) -> int:
        """Episodes ended so far (the episode index pairs are labelled with)."""
        return self._episodes

    @property
    def t(self) -> int:
        """The next step's index within the current episode."""
        return self._t

    @property
    def stats(self) -> dict[str, int]:
        """``steps`` observed, preference ``pairs_added`` and DPO ``adapter_swaps`` (a snapshot)."""
        learned = {"pairs_added": 0, "adapter_swaps": 0} if self._dpo is None else self._dpo.stats
        return {"steps": self._steps, **learned}

    def stored_pairs(self) -> dict[str, list[PreferencePair]]:
        """``{module: pairs}`` (module ``""`` for a single L2D), oldest first."""
        return {} if self._dpo is None else self._dpo.stored_pairs()

    def prefetch(self, contexts: Sequence[str]) -> None:
        """Score and cache contexts ahead of step-by-step use (e.g. a scripted feed)."""
        self.l2d.prefetch(list(contexts))

    # -- the loop ---------------------------------------------------------------------------
    def act(self, x: ArrayLike, context: str, *, trajectories: object = None) -> NDArray[np.float64]:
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
        for lr in self._learners:
            lr.before_act()
        xa = _vector(x, "x", None)
        if not isinstance(context, str):
            raise LoopInputError("context", f"must be a str, got {type(context).__name__}")
        if self._acted is not None:
            raise LoopStateError("x", "act() called twice without observe(w) in between")
        h = self.horizon if self.episode_length is None else max(0, min(self.horizon, self.episode_length - self._t))
        step = self._forecaster.step(context, self._t, h, trajectories)
        forecast = step.forecast
        for lr in self._learners:
            forecast = lr.forecast(step, forecast)
        self.last_forecast = forecast
        ctrl = self.controller
        u = ctrl.act(xa, forecast.mean) if isinstance(ctrl, LqMpc) else ctrl.act(xa, forecast)
        self._acted = step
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
        wa = _vector(w, "w", self.n)
        comps: dict[str, NDArray[np.float64]] = {}
        if components is not None:
            modules = self._forecaster.modules
            if self._forecaster.joint is None or not isinstance(components, Mapping) or set(components) - set(modules):
                raise LoopInputError(
                    "components", f"expected a mapping over the modules {sorted(modules)} (JointL2D only)"
                )
            comps = {name: _vector(v, f"components[{name!r}]", self.n) for name, v in components.items()}
        step, self._acted = self._acted, None
        self._t += 1
        self._steps += 1
        revealed = self._windows.add(step, wa, comps)
        return sum(lr.observe(wa, revealed, self._episodes) for lr in self._learners)

    def end_episode(self) -> int:
        """End the episode: the steps whose windows were still open are revealed with the shorter
        windows that remain; the next :meth:`act` starts step 0 of a new episode. Returns the
        pairs added."""
        if self._acted is not None:
            raise LoopStateError("w", "end_episode() called after act() without observe(w)")
        revealed = self._windows.close()
        added = sum(lr.end_episode(revealed, self._episodes) for lr in self._learners)
        self._t = 0
        self._episodes += 1
        return added

    def close(self, wait: bool = True) -> None:
        """Wait for a background round to finish (``wait``) and load its adapter; no new round
        starts, so when this returns no worker is running (with ``wait``)."""
        for lr in self._learners:
            lr.close(wait)

    def __enter__(self) -> InstructMPC:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _vector(v: object, name: str, n: int | None) -> NDArray[np.float64]:
    """``v`` as a finite ``(n,)`` float array (any length if ``n`` is ``None``); else
    :class:`LoopInputError` naming ``name``."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LoopInputError(name, f"must be a numeric array: {exc}") from None
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        raise LoopInputError(name, f"expected shape ({n if n is not None else 'n'},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise LoopInputError(name, "contains NaN or infinity")
    return a


def attach_gate(gate: object, run: RunStorage, controller: object, l2d: object, k: int, n: int) -> TrustGate | None:
    """The loop's ``gate=`` argument, checked against the run directory and attached.

    Args:
        gate: ``None`` or a :class:`TrustGate`.
        run: the loop's run storage, not opened by any learner yet.
        controller, l2d, k, n: as :meth:`TrustGate.attach`.

    Returns:
        the gate (the loop's last learner), or ``None``.

    Raises:
        InvalidArgumentError (``gate``): not a TrustGate; see :meth:`TrustGate.attach`.
        RunDirMismatchError (``gate``): the run directory was made with a gate and none is given,
            or without one and one is given.
    """
    if gate is not None and not isinstance(gate, TrustGate):
        raise InvalidArgumentError("gate", f"expected a TrustGate or None, got {type(gate).__name__}")
    path = run.path
    if path is not None:
        has_gate = (path / GATE_FILE).exists()
        if gate is None and has_gate:
            raise RunDirMismatchError(
                "gate", f"{path} was made with a TrustGate ({GATE_FILE}); pass gate=TrustGate(<its settings>)"
            )
        if gate is not None and not has_gate and any((path / f).exists() for f in RUN_FILES):
            raise RunDirMismatchError(
                "gate", f"{path} was made without a gate; reopen it without gate=, or use a new run_dir for a gated run"
            )
    if gate is not None:
        gate.attach(controller, l2d, k, n)
    return gate
