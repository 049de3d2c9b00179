"""What turns a step's context into a forecast: the L2D modules, or an affine head.

- :class:`ModuleForecaster`: one :class:`~instructmpc.LanguageToDistribution` or the modules of a
  :class:`~instructmpc.JointL2D`: ``p(s | c_t)`` per module (cached by context), the joint
  probabilities and trajectories, ``ŵ = p @ W``.
- :class:`HeadForecaster`: an :class:`~instructmpc.AffineHead`: ``ŵ = Θ_τ φ(c_t)``; the head
  records the step for its own delayed update (which its learner applies).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, TypeAlias

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidArgumentError, LoopInputError
from ..l2d.core import LanguageToDistribution, sanitize_context
from ..l2d.joint import JointL2D
from .affine_head import AffineHead
from .forecast import Forecast
from .steps import StepRecord

__all__ = ["Forecaster", "HeadForecaster", "L2DLike", "ModuleForecaster", "make_forecaster"]

#: What :class:`~instructmpc.InstructMPC` takes as its ``l2d``.
L2DLike: TypeAlias = LanguageToDistribution | JointL2D | AffineHead


class Forecaster(Protocol):
    """Context → forecast for one step.

    Attributes:
        k: the trajectories' horizon (steps).
        n: the disturbance's dimension.
        modules: the L2D modules scored (``{"": l2d}`` for a single L2D, ``{}`` for a head).
        joint: the JointL2D the modules form, else ``None``.
    """

    k: int
    n: int
    modules: dict[str, LanguageToDistribution]
    joint: JointL2D | None

    def step(self, context: str, t: int, h: int, trajectories: object) -> StepRecord:
        """Forecast step ``t`` from ``context`` (raw: the forecaster sanitizes it) over ``h <= k``
        steps; ``trajectories`` are this step's scenario trajectories if given (else ``None``)."""
        ...


def make_forecaster(l2d: L2DLike) -> ModuleForecaster | HeadForecaster:
    """The forecaster of ``l2d``; :class:`InvalidArgumentError` (``l2d``) for anything else."""
    if isinstance(l2d, AffineHead):
        return HeadForecaster(l2d)
    if isinstance(l2d, (JointL2D, LanguageToDistribution)):
        return ModuleForecaster(l2d)
    raise InvalidArgumentError(
        "l2d", f"expected a LanguageToDistribution, a JointL2D or an AffineHead, got {type(l2d).__name__}"
    )


class ModuleForecaster:
    """The forecast of one L2D (module ``""``) or of a JointL2D's modules.

    Attributes:
        modules: ``{module: LanguageToDistribution}`` (``{"": l2d}`` for a single L2D).
        joint: the JointL2D, or ``None``.
    """

    def __init__(self, l2d: LanguageToDistribution | JointL2D) -> None:
        if isinstance(l2d, JointL2D):
            self.modules: dict[str, LanguageToDistribution] = dict(l2d.modules)
            self.joint: JointL2D | None = l2d
        else:
            self.modules = {"": l2d}
            self.joint = None
        first = next(iter(self.modules.values()))
        self.k = int(first.trajectories.shape[1])
        self.n = int(first.trajectories.shape[2])

    def step(self, context: str, t: int, h: int, trajectories: object) -> StepRecord:
        """Score ``context`` in every module and combine (see :meth:`Forecaster.step`).

        ``trajectories``: ``(S, k, n)`` for a single L2D; for a JointL2D a mapping
        ``{module: (S_i, k, n)}`` with optional ``"baseline": (k, n)``.
        """
        ctx = sanitize_context(context, min(m.max_context_chars for m in self.modules.values()))
        probs = {name: m.probabilities([ctx])[0] for name, m in self.modules.items()}
        trajs, baseline = self._step_trajectories(trajectories)
        if self.joint is not None:
            p = self.joint.joint([probs[nm][None] for nm in self.modules])[0]
            W = (
                self.joint.combine()
                if trajectories is None
                else self.joint.combine([trajs[nm] for nm in self.modules], baseline)
            )
            names = self.joint.names
        else:
            p, W, names = probs[""], trajs[""], self.modules[""].names
        Wh = W[:, :h]
        forecast = Forecast(names, p, Wh, np.einsum("s,skn->kn", p, Wh), t, ctx)
        return StepRecord(t, ctx, forecast, probs, trajs, W, baseline)

    def _step_trajectories(self, given: object) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.float64] | None]:
        base = None if self.joint is None else self.joint.baseline
        if given is None:
            return {name: m.trajectories for name, m in self.modules.items()}, base
        if self.joint is None:
            return {"": self._traj(given, "trajectories", len(self.modules[""].names))}, None
        if not isinstance(given, Mapping) or set(given) - set(self.modules) - {"baseline"}:
            raise LoopInputError(
                "trajectories", f"expected a mapping over the modules {sorted(self.modules)} (+ 'baseline')"
            )
        out = {
            name: self._traj(given[name], f"trajectories[{name!r}]", len(m.names)) if name in given else m.trajectories
            for name, m in self.modules.items()
        }
        if "baseline" in given:
            b = np.asarray(given["baseline"], dtype=np.float64)
            if b.shape != (self.k, self.n) or not np.all(np.isfinite(b)):
                raise LoopInputError(
                    "trajectories['baseline']", f"expected a finite ({self.k}, {self.n}) array, got {b.shape}"
                )
            base = b
        return out, base

    def _traj(self, v: object, name: str, S: int) -> NDArray[np.float64]:
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (S, self.k, self.n):
            raise LoopInputError(name, f"expected shape ({S}, {self.k}, {self.n}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise LoopInputError(name, "contains NaN or infinity")
        return a


class HeadForecaster:
    """The forecast of an :class:`AffineHead`: its mean is ``Θ_τ φ(c_t)``; its probabilities and
    trajectories are the frozen L2D's (what the head started from)."""

    def __init__(self, head: AffineHead) -> None:
        self.head = head
        self.k = head.k
        self.n = head.n
        self.modules: dict[str, LanguageToDistribution] = {}  # the head scores no L2D module itself
        self.joint: JointL2D | None = None

    def step(self, context: str, t: int, h: int, trajectories: object) -> StepRecord:
        """Predict with the head (see :meth:`Forecaster.step`); ``trajectories`` must be ``None``."""
        head = self.head
        if trajectories is not None:
            raise LoopInputError("trajectories", "an AffineHead predicts from its own parameters; pass none")
        ctx = sanitize_context(context)
        phi, mean = head.act(ctx, h)
        S = head.features.scenarios
        forecast = Forecast(head.names, phi[:S].copy(), head.trajectories[:, :h], mean, t, ctx)
        return StepRecord(t, ctx, forecast, {}, {}, head.trajectories, None)
