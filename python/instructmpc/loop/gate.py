"""The trust gate: a learned scale λ ∈ [0, 1] on the forecast, so that the loop does (almost) no
worse than ignoring the text.

Passed as ``InstructMPC(..., gate=TrustGate(...))``, the gate is the loop's last learner. At each
step the controller gets the L2D's forecast scaled by the current λ (λ = 1: the forecast as it
is; λ = 0: classic MPC, ``ŵ = 0``):

- one λ: ``ŵ = λ ŵ^{L2D}``, and the scenario trajectories ``λ w^s`` (so a scenario controller at
  λ = 0 sees only zero trajectories: classic too);
- ``per_module=True`` on an additive :class:`~instructmpc.JointL2D` (the joint trajectory is
  ``b + Σ_i (W_i[s_i] − b)``): one λ for the baseline ``b`` and one per module's effect,
  ``ŵ = λ_b b + Σ_i λ_i (m_i − b)``, ``m_i = p_i @ W_i`` (the module forecasts add up; a
  product of factors, a JointL2D with explicit trajectories, is refused).

Once the window ``w_{s..s+h−1}`` of step s is revealed (``h`` = the controller's horizon, cut at
the episode's end) the loss ``L_s(λ)`` of the prediction step s used is known, and at global step
``τ = s + k − 1`` (delay ``k − 1``, as in Theorem 1; episodes are chained, τ never restarts)

    λ ← clip(λ − η_τ ∇L_s(λ_s), 0, 1),        ∇L_s = (⟨∇_ŵ L_s, part_i⟩)_i,

with ``part_i`` the forecast's parts (``ŵ^{L2D}`` for one λ), since ``ŵ`` is linear in λ. Losses:

- ``"tailored"`` (an :class:`~instructmpc.LqMpc`): ``L_s = ψ̂_s'Hψ̂_s``, ``ψ̂_s = Σ_{j<h} (F')^j P
  (w_{s+j} − ŵ_{s+j|s})``, the exact gradient from the Rust core
  (``TheoryCore.loss_grad_prediction``). The cost-gap identity makes Theorem 1 a bound on the
  closed-loop cost against the best fixed λ in hindsight (λ = 0 and λ = 1 included);
- ``"mse"`` (any controller; the default for scenario controllers, where the cost-gap identity
  does not hold): the surrogate ``L_s = Σ_{j<h} ‖ŵ_{s+j|s} − w_{s+j}‖²`` of the gated mean. Its
  guarantee is on the surrogate, not on the cost (``docs/gate.md``).

Step sizes (:mod:`.steps_rule`): ``"adaptive"`` (default; AdaGrad-norm on the applied gradients,
no gradient bound needed) or ``"paper"`` (``η_τ = D/(G√(2(2k−1)(τ+1)))``, ``G = grad_bound``);
``D = √m`` is the diameter of ``[0, 1]^m``.

State, in the run directory: ``gate.npz`` (λ, τ, the step's accumulator, the pending gradients
and a fingerprint of the settings), written when the loop is created, at every episode end and at
``close()``; reopening resumes it exactly. A close in mid-episode ends that episode for the gate
(the reopened loop starts a new one): the windows still open keep what was revealed. A run
directory made with a gate reopened without one, or the reverse, raises
:class:`~instructmpc.errors.RunDirMismatchError` (run directories older than the gate have no
``gate.npz``: they were made without one).
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._core import LqMpc, TheoryCore
from ..errors import (
    InvalidArgumentError,
    LoopInputError,
    LoopStateError,
    RunDirMismatchError,
    check_bool,
    check_real,
)
from ..l2d.joint import JointL2D
from .affine_head import STATE_FILE as HEAD_FILE
from .affine_head import AffineHead
from .forecast import Forecast
from .rundir import MemoryRunDir, RunStorage
from .steps import RevealedWindow, StepRecord
from .steps_rule import DelayedStep, StepRule, check_g0, check_step_rule

__all__ = ["GATE_FILE", "RUN_FILES", "GateLoss", "TrustGate"]

#: The file a TrustGate's state is saved to, in the run directory.
GATE_FILE = "gate.npz"
GateLoss = Literal["tailored", "mse"]
_FORMAT = "instructmpc.gate/1"
# the files a loop leaves in its run directory (rundir.py's layout): a directory holding one of
# them and no gate.npz was made without a gate
RUN_FILES = ("loop.json", HEAD_FILE)


@dataclass
class _Pending:
    """A gated step whose gradient is not applied yet."""

    tau: int  # global step
    lam: NDArray[np.float64]  # (m,) the λ it was predicted with
    parts: NDArray[np.float64]  # (m, h, n) the forecast's parts: ŵ = Σ_i λ_i parts_i
    pred: NDArray[np.float64]  # (h, n) the gated prediction the controller got
    end: int | None = None  # the global step its episode ended at (its window stops there); None: open


class TrustGate:
    """A learned trust λ ∈ [0, 1] in the L2D's forecast (module docstring).

    Args:
        lam0: start value of every λ, in [0, 1] (1: trust the forecast; 0: classic MPC).
        step: ``"adaptive"`` (AdaGrad-norm on the applied gradients) or ``"paper"``
            (``η_τ = D/(G√(2(2k−1)(τ+1)))``, needs ``grad_bound``).
        grad_bound: G, a bound on ``‖∇L‖`` (the paper step); also the adaptive step's default
            ``g0``. In the loss's units per unit of λ.
        g0: the adaptive step's initial accumulator (>= 0, the gradient's units); default
            ``grad_bound``, or, without one, the gradient bound of the first window with a
            non-zero gradient, ``max_{λ ∈ [0,1]^m} ‖∇L_s(λ)‖`` (:meth:`window_gradient_bound`),
            so that a small first gradient makes a small first step.
        per_module: one λ per module of an additive :class:`~instructmpc.JointL2D` plus one for
            its baseline (names: ``"baseline"`` and the module names); else one λ
            (``"forecast"``).
        loss: ``"tailored"`` (ψ̂'Hψ̂; an :class:`~instructmpc.LqMpc` only), ``"mse"`` (the gated
            mean's squared error), or ``None``: tailored for an LqMpc, mse otherwise.

    Attributes:
        names: ``(m,)`` what each λ scales (set when the loop attaches the gate).
        k: the controller's horizon; the gradient of step s is applied at ``s + k − 1``.
        tau: global steps gated and revealed so far.
        stats: ``updates`` (gradients applied), ``projections`` (updates clipped to [0, 1]),
            ``update_seconds``.

    Raises:
        InvalidArgumentError: ``lam0`` outside [0, 1], an unknown ``step`` or ``loss``, the paper
            step without ``grad_bound``, a negative ``g0``; when the loop attaches it (argument
            ``gate``): a controller or L2D it cannot gate.
    """

    def __init__(
        self,
        lam0: float = 1.0,
        *,
        step: StepRule = "adaptive",
        grad_bound: float | None = None,
        g0: float | None = None,
        per_module: bool = False,
        loss: GateLoss | None = None,
    ) -> None:
        self.lam0 = check_real("lam0", lam0, minimum=0.0, maximum=1.0)
        self.step = check_step_rule(step)
        self.grad_bound = (
            None if grad_bound is None else check_real("grad_bound", grad_bound, minimum=0.0, strict_minimum=True)
        )
        if self.step == "paper" and self.grad_bound is None:
            raise InvalidArgumentError("grad_bound", "the 'paper' step needs a gradient bound G > 0")
        self.g0 = check_g0(g0)
        self.per_module = check_bool("per_module", per_module)
        if loss not in (None, "tailored", "mse"):
            raise InvalidArgumentError("loss", f"must be 'tailored', 'mse' or None, got {loss!r}")
        self.requested_loss: GateLoss | None = loss
        self.loss: GateLoss = "mse"  # resolved by attach()
        self.names: tuple[str, ...] = ()
        self.k = 0
        self.n = 0
        self.tau = 0
        self._lam = np.zeros(0)
        self._core: TheoryCore | None = None
        self._joint: JointL2D | None = None
        self._step: DelayedStep | None = None
        self._pending: deque[_Pending] = deque()
        # the last k revealed w's, w_τ at rows τ % k and τ % k + k: all that a pending window
        # still needs, and any window of <= k rows is one contiguous slice (two rows written per
        # step, instead of one per open window)
        self._wbuf = np.zeros((0, 0))
        self._acted: _Pending | None = None
        self._run: RunStorage = MemoryRunDir()
        self.stats: dict[str, float] = {"updates": 0, "projections": 0, "update_seconds": 0.0}

    # -- what the gate is ---------------------------------------------------------------------
    @property
    def lam(self) -> NDArray[np.float64]:
        """``(m,)`` the λ the next step is gated with (a copy), in :attr:`names` order."""
        return self._lam.copy()

    @property
    def attached(self) -> bool:
        """Whether a loop has attached the gate (it belongs to that loop)."""
        return self._step is not None

    def attach(self, controller: object, l2d: object, k: int, n: int) -> None:
        """Bind the gate to a loop's controller and L2D (the loop calls this).

        Args:
            controller: the loop's controller (an :class:`~instructmpc.LqMpc` or a scenario
                controller).
            l2d: the loop's L2D (a :class:`~instructmpc.LanguageToDistribution` or a
                :class:`~instructmpc.JointL2D`).
            k: the controller's horizon (steps). n: the disturbance's dimension.

        Raises:
            LoopStateError: the gate is attached to another loop already.
            InvalidArgumentError (``gate``): an :class:`~instructmpc.AffineHead` (it learns its
                forecast itself, and Θ = 0, classic MPC, is in its ball), the tailored loss on a
                controller that is not an LqMpc, ``per_module`` on an L2D whose module forecasts
                do not add up.
        """
        if self._step is not None:
            raise LoopStateError("gate", "this TrustGate is attached to another loop already; give each loop its own")
        if isinstance(l2d, AffineHead):
            raise InvalidArgumentError(
                "gate",
                "an AffineHead learns its forecast itself (Θ = 0, classic MPC, is in its ball); gate an L2D instead",
            )
        lq = isinstance(controller, LqMpc)
        loss: GateLoss = self.requested_loss or ("tailored" if lq else "mse")
        if loss == "tailored" and not lq:
            raise InvalidArgumentError(
                "gate",
                "the tailored loss ψ̂'Hψ̂ needs an LqMpc controller (its P, F, H); gate a scenario "
                "controller with loss='mse' (the default for one)",
            )
        if self.per_module:
            if not isinstance(l2d, JointL2D) or l2d.explicit is not None:
                raise InvalidArgumentError(
                    "gate",
                    "per_module=True needs a JointL2D whose module forecasts add up (the additive model); "
                    "explicit joint trajectories (a product of factors) take one λ",
                )
            self._joint = l2d
            self.names = ("baseline", *l2d.modules)
        else:
            self.names = ("forecast",)
        self.loss, self.k, self.n = loss, int(k), int(n)
        self._wbuf = np.zeros((2 * self.k, self.n))
        self._core = TheoryCore.from_mpc(controller) if isinstance(controller, LqMpc) and loss == "tailored" else None
        m = len(self.names)
        self._lam = np.full(m, self.lam0)
        g0 = self.g0 if self.g0 is not None else self.grad_bound
        self._step = DelayedStep(self.step, math.sqrt(m), self.k, self.grad_bound, g0)

    def _stepper(self) -> DelayedStep:
        if self._step is None:
            raise LoopStateError("gate", "the gate is not attached to a loop (pass it as InstructMPC(..., gate=...))")
        return self._step

    # -- the loss -----------------------------------------------------------------------------
    def loss_gradient(self, window: ArrayLike, parts: ArrayLike, lam: ArrayLike) -> tuple[float, NDArray[np.float64]]:
        """The loss of one revealed window and its gradient in λ.

        Args:
            window: ``(h, n)`` the revealed ``w_{s..s+h−1}``, ``1 <= h <= k``.
            parts: ``(m, h, n)`` the forecast's parts of those steps (``ŵ = Σ_i λ_i parts_i``).
            lam: ``(m,)`` the λ the prediction was made with.

        Returns:
            ``(L, ∇_λ L)``: the loss (the gate's ``loss``) and its ``(m,)`` gradient.

        Raises:
            LoopInputError: shapes that do not match, or not finite. LoopStateError: not attached.
        """
        self._stepper()
        w = np.asarray(window, dtype=np.float64)
        pa = np.asarray(parts, dtype=np.float64)
        la = np.asarray(lam, dtype=np.float64)
        m = len(self.names)
        if w.ndim != 2 or not 1 <= w.shape[0] <= self.k or w.shape[1] != self.n:
            raise LoopInputError("window", f"expected (h, {self.n}) with 1 <= h <= {self.k}, got {w.shape}")
        if pa.shape != (m, *w.shape) or la.shape != (m,):
            raise LoopInputError("parts", f"expected parts {(m, *w.shape)} and lam ({m},), got {pa.shape}, {la.shape}")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(pa)) and np.all(np.isfinite(la))):
            raise LoopInputError("window", "window, parts and lam must be finite")
        return self._loss_grad(w, pa, np.einsum("i,ijn->jn", la, pa))

    def _loss_grad(
        self, window: NDArray[np.float64], parts: NDArray[np.float64], w_hat: NDArray[np.float64]
    ) -> tuple[float, NDArray[np.float64]]:
        """``(L, ∇_λ L)`` at the prediction ``w_hat`` (h, n)."""
        val, g = self._loss_grad_list(window, parts, w_hat)
        return val, np.array(g)

    def _loss_grad_list(
        self, window: NDArray[np.float64], parts: NDArray[np.float64], w_hat: NDArray[np.float64]
    ) -> tuple[float, list[float]]:
        """``(L, ∇_λ L)`` with the gradient as floats: ∇_λ L = ⟨∇_ŵ L, part_i⟩, as ŵ is linear in λ.
        (Plain floats: on the per-step path numpy's call overhead on (m,) arrays is most of the cost.)"""
        if self._core is not None:
            val, g_w = self._core.loss_grad_prediction("tailored", window, w_hat)
            gw = np.asarray(g_w)
        else:
            e = w_hat - window
            val, gw = float(np.vdot(e, e)), 2.0 * e
        return float(val), [float(np.vdot(part, gw)) for part in parts]

    def window_gradient_bound(self, window: ArrayLike, parts: ArrayLike) -> float:
        """``max_{λ ∈ [0,1]^m} ‖∇_λ L(λ)‖`` for one window (``(h, n)``) and its parts
        (``(m, h, n)``): the gradient is affine in λ, so its norm is largest at a vertex of the box.
        The adaptive step's default ``g0`` (the first window with a non-zero one)."""
        w = np.asarray(window, dtype=np.float64)
        pa = np.asarray(parts, dtype=np.float64)
        best = 0.0
        for vertex in itertools.product((0.0, 1.0), repeat=pa.shape[0]):
            _, g = self._loss_grad(w, pa, np.einsum("i,ijn->jn", np.array(vertex), pa))
            best = max(best, float(np.linalg.norm(g)))
        return best

    @property
    def g0_used(self) -> float | None:
        """The adaptive step's initial accumulator in use (``None`` until set; see ``g0``)."""
        return None if self._step is None else self._step.g0

    # -- the Learner protocol -----------------------------------------------------------------
    def resume(self, run: RunStorage) -> int | None:
        """Restore ``gate.npz`` from ``run`` (:class:`RunDirMismatchError` if another gate wrote
        it), or write the fresh state there (the run then records that it has a gate). The gate
        keeps no episode count: returns ``None``."""
        self._stepper()
        self._run = run
        state = run.load_arrays(GATE_FILE)
        if state is None:
            self._save()
        else:
            self.restore(state)
        return None

    def before_act(self) -> None:
        """Nothing to do before the context is scored."""

    def forecast(self, step: StepRecord, forecast: Forecast) -> Forecast:
        """The gated forecast: mean and trajectories scaled by λ (per module: each part by its λ);
        the probabilities are unchanged. The step is recorded for its delayed gradient."""
        self._stepper()
        lam = self._lam
        if self._joint is None:
            parts = np.asarray(forecast.mean, dtype=np.float64)[None]  # a view: the forecast is not changed
            scale = float(lam[0])
            mean = scale * parts[0]
            trajectories = scale * forecast.trajectories
        else:
            parts, trajectories = self._module_parts(step, forecast.horizon, lam)
            mean = np.einsum("i,ijn->jn", lam, parts)
        self._acted = _Pending(self.tau, lam.copy(), parts, mean)
        return Forecast(forecast.names, forecast.probabilities, trajectories, mean, forecast.t, forecast.context)

    def _module_parts(
        self, step: StepRecord, h: int, lam: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(m, h, n)`` parts ``[b, m_1 − b, ...]`` of an additive joint forecast and the gated
        ``(S, h, n)`` joint trajectories ``λ_b b + Σ_i λ_i (W_i[s_i] − b)``."""
        assert self._joint is not None and step.baseline is not None  # per_module: an additive JointL2D
        b = step.baseline[:h]
        mods = self.names[1:]
        parts = np.empty((len(self.names), h, self.n))
        parts[0] = b
        gated = []
        for i, name in enumerate(mods, start=1):
            W = step.trajectories[name][:, :h]
            parts[i] = np.einsum("s,sjn->jn", step.probabilities[name], W) - b
            gated.append(lam[i] * (W - b) + lam[0] * b)
        return parts, self._joint.combine(gated, lam[0] * b)

    def observe(self, w: NDArray[np.float64], revealed: Sequence[RevealedWindow], episode: int) -> int:
        """Reveal ``w`` (``(n,)``) to the open windows and apply the gradient of step
        ``τ − k + 1``. ``revealed`` is not used: the loop's windows have the L2D's horizon, the
        gate's the controller's. No pairs: returns 0."""
        if self._acted is None:
            raise LoopStateError("w", "observe(w) without a gated step (the loop calls forecast() in act())")
        step, self._acted = self._acted, None
        self._pending.append(step)
        row = self.tau % self.k
        self._wbuf[row] = w
        self._wbuf[row + self.k] = w
        s = self.tau - self.k + 1
        if s >= 0 and self._pending and self._pending[0].tau == s:
            self._apply(self._pending.popleft(), self.tau)
        self.tau += 1
        return 0

    def _apply(self, p: _Pending, tau: int) -> None:
        t0 = time.perf_counter()
        stepper = self._stepper()
        window = self._window(p, tau + 1)
        h = min(len(window), p.pred.shape[0])
        if h == 0:  # nothing was predicted (or revealed) for this step: a zero gradient
            g = [0.0] * len(self._lam)
        else:
            _, g = self._loss_grad_list(window[:h], p.parts[:, :h], p.pred[:h])
            if stepper.rule == "adaptive" and stepper.g0 is None:
                # the gradients' scale before any is accumulated: this window's gradient bound
                # (without it the first step would have length D/√(2k−1), however small the gradient)
                bound = self.window_gradient_bound(window[:h], p.parts[:, :h])
                stepper.g0 = bound if bound > 0.0 else None
        eta = stepper.rate(tau, math.sqrt(sum(x * x for x in g)) if stepper.rule == "adaptive" else 0.0)
        moved = [float(lam) - eta * gi for lam, gi in zip(self._lam, g, strict=True)]
        clipped = [min(1.0, max(0.0, x)) for x in moved]
        self.stats["projections"] += clipped != moved
        self._lam = np.array(clipped)
        self.stats["updates"] += 1
        self.stats["update_seconds"] += time.perf_counter() - t0

    def _window(self, p: _Pending, revealed: int) -> NDArray[np.float64]:
        """``(h, n)`` the window of ``p`` when ``w`` is revealed up to global step ``revealed − 1``:
        ``w_{p.tau..}``, at most k rows, cut at its episode's end."""
        stop = min(p.tau + self.k, revealed if p.end is None else min(p.end, revealed))
        start = p.tau % self.k
        return self._wbuf[start : start + stop - p.tau]

    def end_episode(self, revealed: Sequence[RevealedWindow], episode: int) -> int:
        """The open windows are final (their gradients come at their scheduled steps, in the next
        episode); saves ``gate.npz``. Returns 0."""
        for p in self._pending:
            if p.end is None:
                p.end = self.tau
        self._save()
        return 0

    def close(self, wait: bool) -> None:
        """Save ``gate.npz`` (a step acted but not observed is not in it)."""
        self._save()

    # -- persistence --------------------------------------------------------------------------
    def fingerprint(self) -> dict[str, Any]:
        """What a saved state must match: the step rule, ``lam0``, the λs, k, n, the loss, G, g0."""
        return {
            "format": _FORMAT, "step": self.step, "lam0": self.lam0, "lambdas": len(self.names),
            "names": list(self.names), "k": self.k, "n": self.n, "loss": self.loss,
            "grad_bound": self.grad_bound, "g0": self.g0,
        }  # fmt: skip

    def state(self) -> dict[str, NDArray[Any]]:
        """The gate's state as arrays (what :meth:`restore` takes back): λ, τ, the step's
        accumulator, the pending gradients and the fingerprint."""
        stepper = self._stepper()
        pend = list(self._pending)
        m, k, n = len(self.names), self.k, self.n
        parts = np.zeros((len(pend), m, k, n))
        preds = np.zeros((len(pend), k, n))
        windows = np.zeros((len(pend), k, n))
        lengths = np.zeros(len(pend), dtype=np.int64)
        for i, p in enumerate(pend):
            h = p.pred.shape[0]
            parts[i, :, :h] = p.parts
            preds[i, :h] = p.pred
            win = self._window(p, self.tau)
            windows[i, : len(win)] = win
            lengths[i] = len(win)
        return {
            "gate_fingerprint": np.array(json.dumps(self.fingerprint(), sort_keys=True)),
            "gate_lam": self._lam.copy(),
            "gate_tau": np.array(self.tau),
            **stepper.state("gate"),
            "gate_pending_tau": np.array([p.tau for p in pend], dtype=np.int64),
            "gate_pending_lam": np.array([p.lam for p in pend]).reshape(len(pend), m),
            "gate_pending_parts": parts,
            "gate_pending_pred": preds,
            "gate_pending_h": np.array([p.pred.shape[0] for p in pend], dtype=np.int64),
            "gate_pending_windows": windows,
            "gate_pending_lengths": lengths,
            "gate_updates": np.array(int(self.stats["updates"])),
            "gate_projections": np.array(int(self.stats["projections"])),
        }

    def restore(self, state: Any) -> None:
        """Take back a :meth:`state` (a dict or an opened ``.npz``); every pending window is then
        final. Raises :class:`RunDirMismatchError` (``gate``) if a gate with other settings saved it."""
        self._stepper()
        saved = json.loads(str(state["gate_fingerprint"]))
        now = json.loads(json.dumps(self.fingerprint(), sort_keys=True))
        if saved != now:
            diff = ", ".join(
                f"{key}={saved.get(key)!r}" for key in sorted(set(saved) | set(now)) if saved.get(key) != now.get(key)
            )
            raise RunDirMismatchError(
                "gate",
                f"{GATE_FILE} was written by a TrustGate with other settings (saved: {diff}); "
                "pass the same settings or use a new run_dir",
            )
        self._lam = np.array(state["gate_lam"], dtype=np.float64)
        self.tau = int(state["gate_tau"])
        self._stepper().restore(state, "gate")
        self._pending = deque()
        self._wbuf = np.zeros((2 * self.k, self.n))
        for t, la, pa, pr, h, win, ln in zip(
            state["gate_pending_tau"],
            state["gate_pending_lam"],
            state["gate_pending_parts"],
            state["gate_pending_pred"],
            state["gate_pending_h"],
            state["gate_pending_windows"],
            state["gate_pending_lengths"],
            strict=True,
        ):
            tau, length = int(t), int(ln)
            # its window is final: it ends where the revealed part ended
            self._pending.append(_Pending(tau, np.array(la), np.array(pa[:, :h]), np.array(pr[:h]), end=tau + length))
            for r in range(length):
                self._wbuf[(tau + r) % self.k] = self._wbuf[(tau + r) % self.k + self.k] = win[r]
        self.stats["updates"] = int(state["gate_updates"])
        self.stats["projections"] = int(state["gate_projections"])
        self._acted = None

    def _save(self) -> None:
        self._run.save_arrays(GATE_FILE, self.state())
