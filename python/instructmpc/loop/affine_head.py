"""The provable learner: a frozen language model's features, an affine head, the tailored loss.

Theorem 1 covers an L2D that is affine in its parameters, trained online with the delayed
projected gradient step. :class:`AffineHead` is that L2D on real text:

    ŵ_{t+j|t} = Σ_i φ_i(c_t) Θ[i, j, :]        (Θ of shape (p, k, n), ŵ = Θ φ(c) reshaped to (k, n))

with ``φ(c) = [p(s|c); z(c)]`` from :class:`~instructmpc.l2d.LanguageFeatures` (the frozen
model's scenario probabilities and principal components of its last hidden state at the prompt's
end). ``Θ_0`` has the scenario trajectories on the probability rows and zeros elsewhere, so at
the start ``Θ_0 φ(c) = Σ_s p(s|c) w^s``: the head begins as the paper's L2D.

Learning (the paper's Algorithm 1 with ``L_s = ψ̂_s'Hψ̂_s``): at global step τ (steps are counted
across episodes, which are chained) the head predicts with ``Θ_τ``; once ``w_τ`` is revealed,

    Θ_{τ+1} = Π(Θ_τ − η_τ ∇L_{τ−k+1}(Θ_{τ−k+1})),     η_τ = D / (G √(2(2k−1)(τ+1))),

where ``L_s`` uses the window ``w_{s..s+h_s−1}`` truncated at its episode's end, Π projects on
the ball ``‖Θ‖ ≤ radius`` (D = 2 radius) and G is the gradient bound the step size is set with.
This is exactly :meth:`~instructmpc.theory.TheorySystem.online` with ``episode_lengths``
(Rust), which the tests check it against; here the steps come one at a time, as the plant runs.
``OgdSettings(step="adaptive")`` replaces η_τ by AdaGrad-norm on the applied gradients
(:mod:`.steps_rule`), ``η_τ = D / √((2k−1)(g0² + Σ_{r≤τ−k+1} ‖∇L_r‖²))``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from .._durable import atomic_savez
from ..l2d.errors import InvalidArgumentError
from .errors import LoopInputError, LoopStateError, RunDirMismatchError
from .steps_rule import DelayedStep, StepRule, check_g0, check_step_rule

__all__ = ["STATE_FILE", "AffineHead", "FeatureMap", "OgdSettings"]

#: The file an AffineHead's state is saved to (in a directory, or a run directory).
STATE_FILE = "head.npz"
_LOSSES = ("tailored", "mse", "mae")


class FeatureMap(Protocol):
    """What the head needs from its features (:class:`~instructmpc.l2d.LanguageFeatures`)."""

    @property
    def dim(self) -> int: ...
    @property
    def scenarios(self) -> int: ...
    @property
    def names(self) -> tuple[str, ...]: ...
    @property
    def trajectories(self) -> NDArray[np.float64]: ...
    def features(self, contexts: Any) -> NDArray[np.float64]: ...
    def prefetch(self, contexts: Any) -> None: ...
    def fingerprint(self) -> str: ...


@dataclass(frozen=True)
class OgdSettings:
    """The online step of the head.

    Attributes:
        radius: radius of the parameter ball Θ = {‖Θ‖₂ ≤ radius} (Frobenius norm over all
            p·k·n entries); D = 2 radius. Must hold ``Θ_0``.
        grad_bound: G in ``η_τ = D / (G √(2(2k−1)(τ+1)))`` (Assumption 3's constant as known before
            the run, e.g. estimated on historical data; Theorem 1 holds for any non-increasing η,
            its bound is evaluated with the G measured on the run).
        loss: ``"tailored"`` (ψ̂'Hψ̂, Corollary 1), ``"mse"`` or ``"mae"``.
        step: ``"paper"`` (``η_τ`` above) or ``"adaptive"`` (AdaGrad-norm on the applied
            gradients: ``η_τ = D / √((2k−1)(g0² + Σ ‖∇L‖²))``; ``grad_bound`` is then only
            the default ``g0``).
        g0: the adaptive step's initial accumulator, in the gradient's units (>= 0; default
            ``grad_bound``, so the first steps are about the paper's).
    """

    radius: float
    grad_bound: float
    loss: str = "tailored"
    step: StepRule = "paper"
    g0: float | None = None

    def __post_init__(self) -> None:
        for name in ("radius", "grad_bound"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
                raise InvalidArgumentError(name, f"must be a finite number > 0, got {v!r}")
        if self.loss not in _LOSSES:
            raise InvalidArgumentError("loss", f"must be one of {_LOSSES}, got {self.loss!r}")
        object.__setattr__(self, "step", check_step_rule(self.step))
        object.__setattr__(self, "g0", check_g0(self.g0))

    def fingerprint(self) -> dict[str, Any]:
        """The settings a saved head must match; the step rule and ``g0`` only when the step is
        not the paper's, so heads saved before the rule existed still open."""
        out: dict[str, Any] = {"radius": self.radius, "grad_bound": self.grad_bound, "loss": self.loss}
        if self.step != "paper":
            out.update(step=self.step, g0=self.g0)
        return out

    @property
    def diameter(self) -> float:
        return 2.0 * float(self.radius)


@dataclass
class _Pending:
    """A predicted step whose gradient is not applied yet."""

    tau: int  # global step
    phi: NDArray[np.float64]  # (p,)
    w_hat: NDArray[np.float64]  # (k, n), Θ_τ φ: all the gradient at Θ_τ needs of Θ_τ
    window: list[NDArray[np.float64]]  # revealed w_τ, w_{τ+1}, ... of its episode (<= k)
    closed: bool = False  # its episode ended: the window is final


class AffineHead:
    """``ŵ = Θ φ(c)``, learned online with the delayed projected step (module docstring).

    Args:
        features: the frozen feature map φ (``.features(contexts) -> (B, p)``; the first
            ``scenarios`` columns are ``p(s|c)``).
        mpc: the :class:`~instructmpc.LqMpc` the predictions feed (its P, F, H define the
            tailored loss; its horizon is k).
        settings: :class:`OgdSettings`.
        theta0: ``(p, k, n)`` initial parameter (default :meth:`initial_theta`: the paper's L2D).

    The head is the ``l2d`` argument of :class:`~instructmpc.InstructMPC`, which calls
    :meth:`act`, :meth:`observe` and :meth:`end_episode`; used alone, call them in that order.
    """

    def __init__(self, features: FeatureMap, mpc: Any, settings: OgdSettings, theta0: Any = None) -> None:
        from .._core import LqMpc, TheoryCore

        if not isinstance(mpc, LqMpc):
            raise InvalidArgumentError("mpc", f"expected an LqMpc, got {type(mpc).__name__}")
        if not isinstance(settings, OgdSettings):
            raise InvalidArgumentError("settings", f"expected an OgdSettings, got {type(settings).__name__}")
        self.features = features
        self.settings = settings
        self.core = TheoryCore.from_mpc(mpc)
        self.k, self.n = int(mpc.horizon), int(mpc.state_dim)
        W = np.asarray(features.trajectories, dtype=np.float64)
        if W.ndim != 3 or W.shape[0] != features.scenarios or W.shape[1] < self.k or W.shape[2] != self.n:
            raise InvalidArgumentError(
                "features",
                f"trajectories must be (S={features.scenarios}, >= k={self.k}, n={self.n}), got {W.shape}",
            )
        self.trajectories = W[:, : self.k]
        self.p = int(features.dim)
        th = self.initial_theta() if theta0 is None else np.array(theta0, dtype=np.float64)
        if th.shape != self.shape or not np.all(np.isfinite(th)):
            raise InvalidArgumentError("theta0", f"expected a finite array of shape {self.shape}, got {th.shape}")
        if float(np.linalg.norm(th)) > settings.radius * (1 + 1e-12):
            raise InvalidArgumentError(
                "settings",
                f"radius {settings.radius} does not hold theta0 (norm {float(np.linalg.norm(th)):.6g})",
            )
        self.theta0 = th.copy()
        self.theta = th.copy()
        self.tau = 0  # global steps predicted and revealed so far
        self.episodes = 0
        self._t = 0  # step within the episode
        self._pending: deque[_Pending] = deque()
        self._acted: _Pending | None = None
        g0 = settings.grad_bound if settings.g0 is None else settings.g0
        self._step = DelayedStep(settings.step, settings.diameter, self.k, settings.grad_bound, g0)
        self.stats: dict[str, float] = {"updates": 0, "projections": 0, "update_seconds": 0.0}

    # -- parameters -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """``(p, k, n)``: features × horizon × disturbance dimension."""
        return (self.p, self.k, self.n)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.features.names)

    def initial_theta(self) -> NDArray[np.float64]:
        """``Θ_0``: the scenario trajectories on the probability rows, zeros on the rest, so
        ``Θ_0 φ(c) = Σ_s p(s|c) w^s`` (the paper's L2D)."""
        th = np.zeros(self.shape)
        th[: self.features.scenarios] = self.trajectories
        return th

    def learning_rate(self, tau: int) -> float:
        """``η_τ = D / (G √(2(2k−1)(τ+1)))`` at global step τ (the ``"paper"`` step; the adaptive
        step's η depends on the gradients seen, not on τ alone)."""
        return self._step.paper_rate(tau)

    def prefetch(self, contexts: Any) -> None:
        """Compute (and cache) the features of contexts ahead of step-by-step use."""
        self.features.prefetch(list(contexts))

    def predict(self, contexts: Any, theta: Any = None) -> NDArray[np.float64]:
        """``(B, k, n)`` predictions ``Θ φ(c)`` for ``B`` contexts (default: the current Θ)."""
        th = self.theta if theta is None else np.asarray(theta, dtype=np.float64)
        phi = np.asarray(self.features.features(contexts), dtype=np.float64)
        return np.einsum("bp,pjn->bjn", phi, th)

    # -- the online loop --------------------------------------------------------------------
    def act(self, context: str, h: int | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predict for this step's context with ``Θ_τ``: returns ``(φ (p,), ŵ (h, n))``, ``h`` the
        steps left in the episode if known (default k)."""
        if self._acted is not None:
            raise LoopStateError("context", "act() called twice without observe(w) in between")
        hh = self.k if h is None else int(h)
        if not 0 <= hh <= self.k:
            raise LoopInputError("h", f"must be in [0, {self.k}], got {h!r}")
        phi = np.asarray(self.features.features([context])[0], dtype=np.float64)
        if phi.shape != (self.p,) or not np.all(np.isfinite(phi)):
            raise LoopInputError("context", f"the features are not a finite ({self.p},) vector: {phi.shape}")
        w_hat = np.einsum("p,pjn->jn", phi, self.theta)
        self._acted = _Pending(self.tau, phi, w_hat, [])
        return phi, w_hat[:hh].copy()

    def observe(self, w: Any, *, learning: bool = True) -> None:
        """Reveal ``w_τ``: extend the open windows and, if ``learning``, apply ``l_{τ−k+1}``."""
        if self._acted is None:
            raise LoopStateError("w", "observe(w) called without a preceding act()")
        wa = np.asarray(w, dtype=np.float64)
        if wa.shape != (self.n,) or not np.all(np.isfinite(wa)):
            raise LoopInputError("w", f"expected a finite ({self.n},) vector, got shape {wa.shape}")
        step, self._acted = self._acted, None
        self._pending.append(step)
        for p in self._pending:
            if not p.closed and len(p.window) < self.k:
                p.window.append(wa)
        s = self.tau - self.k + 1
        if learning and s >= 0:
            while self._pending and self._pending[0].tau < s:  # never applied (learning was off)
                self._pending.popleft()
            if self._pending and self._pending[0].tau == s:
                self._apply(self._pending.popleft(), self.tau)
        elif not learning:
            while self._pending and self._pending[0].tau <= s:
                self._pending.popleft()
        self.tau += 1
        self._t += 1

    def end_episode(self) -> None:
        """Close the open windows (the last ``k − 1`` steps keep their shorter windows; their
        gradients are applied at their scheduled steps in the next episode)."""
        if self._acted is not None:
            raise LoopStateError("w", "end_episode() called after act() without observe(w)")
        for p in self._pending:
            p.closed = True
        self.episodes += 1
        self._t = 0

    def _apply(self, p: _Pending, tau: int) -> None:
        t0 = time.perf_counter()
        window = np.stack(p.window)
        h = len(window)
        # ∇_Θ L = φ ⊗ ∇_ŵ L (ŵ = Θ φ is linear in Θ), rows j >= h zero
        _, g_w = self.core.loss_grad_prediction(self.settings.loss, window, p.w_hat[:h])
        grad = np.einsum("p,jn->pjn", p.phi, np.asarray(g_w))
        # the adaptive rule needs ‖∇_Θ L‖ = ‖φ‖ ‖∇_ŵ L‖; the paper rule does not look at it
        norm = float(np.linalg.norm(p.phi) * np.linalg.norm(g_w)) if self._step.rule == "adaptive" else 0.0
        th = self.theta.copy()
        th[:, :h] -= self._step.rate(tau, norm) * grad
        nrm = float(np.linalg.norm(th))
        if nrm > self.settings.radius:
            th *= self.settings.radius / nrm
            self.stats["projections"] += 1
        self.theta = th
        self.stats["updates"] += 1
        self.stats["update_seconds"] += time.perf_counter() - t0

    # -- persistence ------------------------------------------------------------------------
    def fingerprint(self) -> dict[str, Any]:
        """What a saved state must match to be resumed: features, Θ_0, settings, plant horizon."""
        th = hashlib.sha256(np.ascontiguousarray(np.round(self.theta0, 12) + 0.0).tobytes()).hexdigest()[:16]
        return {
            "features": self.features.fingerprint(),
            "theta0_sha256": th,
            "settings": self.settings.fingerprint(),
            "shape": list(self.shape),
        }

    def state(self) -> dict[str, NDArray[Any]]:
        """The learner's state as arrays (Θ, τ, episodes, the pending gradients' steps, features,
        predictions and windows, and the fingerprint): what :meth:`restore` takes back. Only
        between episodes, when the pending windows are final."""
        if self._t != 0 or self._acted is not None:
            raise LoopStateError("state", "the state is only taken between episodes (after end_episode())")
        pend = list(self._pending)
        windows = np.zeros((len(pend), self.k, self.n))
        for i, p in enumerate(pend):
            windows[i, : len(p.window)] = np.stack(p.window)
        step = self._step.state("head") if self._step.rule != "paper" else {}  # paper files stay as they were
        return {
            **step,
            "head_fingerprint": np.array(json.dumps(self.fingerprint(), sort_keys=True)),
            "head_theta": self.theta.copy(),
            "head_tau": np.array(self.tau),
            "head_episodes": np.array(self.episodes),
            "head_pending_tau": np.array([p.tau for p in pend], dtype=np.int64),
            "head_pending_phi": np.array([p.phi for p in pend]).reshape(len(pend), self.p),
            "head_pending_w_hat": np.array([p.w_hat for p in pend]).reshape(len(pend), self.k, self.n),
            "head_pending_windows": windows,
            "head_pending_lengths": np.array([len(p.window) for p in pend], dtype=np.int64),
        }

    def restore(self, state: Any) -> None:
        """Take back a :meth:`state` (a dict or an opened ``.npz``). Raises
        :class:`RunDirMismatchError` if it was taken from a head with other features, Θ_0 or settings."""
        saved = json.loads(str(state["head_fingerprint"]))
        if saved != json.loads(json.dumps(self.fingerprint(), sort_keys=True)):
            raise RunDirMismatchError("state", f"saved by a head with other features, Θ_0 or settings: {saved}")
        theta = np.array(state["head_theta"], dtype=np.float64)
        if theta.shape != self.shape:
            raise RunDirMismatchError("state", f"saved Θ has shape {theta.shape}, this head {self.shape}")
        self.theta = theta
        self.tau, self.episodes = int(state["head_tau"]), int(state["head_episodes"])
        self._step.restore(state, "head")
        self._pending = deque(
            _Pending(int(t), np.array(ph), np.array(wh), list(np.array(win[:ln])), closed=True)
            for t, ph, wh, win, ln in zip(
                state["head_pending_tau"],
                state["head_pending_phi"],
                state["head_pending_w_hat"],
                state["head_pending_windows"],
                state["head_pending_lengths"],
                strict=True,
            )
        )
        self._t, self._acted = 0, None

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write :meth:`state` atomically to ``<path>/head.npz`` (``path`` a directory)."""
        return atomic_savez(Path(path) / STATE_FILE, **self.state())

    def load(self, path: str | os.PathLike[str]) -> bool:
        """Restore ``<path>/head.npz`` if it exists (``False`` if not); see :meth:`restore`."""
        f = Path(path) / STATE_FILE
        if not f.exists():
            return False
        with np.load(f, allow_pickle=False) as z:
            self.restore(z)
        return True
