"""The step sizes of the delayed projected step, shared by :class:`~instructmpc.AffineHead` and
:class:`~instructmpc.TrustGate`.

Both learners predict at global step τ with ``x_τ`` and, once ``w_τ`` is revealed, apply the
gradient ``g_s`` of step ``s = τ − k + 1`` (a delay of ``k − 1`` steps, Theorem 1):
``x_{τ+1} = Π(x_τ − η_τ g_s)``, Π the projection on a set of diameter ``D``. Two rules for η_τ:

- ``"paper"``: ``η_τ = D / (G √(2(2k−1)(τ+1)))`` (Theorem 1), with ``G`` a bound on ``‖g‖``
  known before the run;
- ``"adaptive"``: AdaGrad-norm on the gradients applied so far, this one included,
  ``η_τ = D / √((2k−1)(g0² + Σ_{r≤s} ‖g_r‖²))``. ``g0`` is the initial accumulator, in the
  gradient's units: without it (``g0 = 0``) the first step has length ``D/√(2k−1)`` whatever the
  gradient's scale. ``g0`` may be left to the learner, which sets it from its first data (the
  trust gate: the first window's gradient bound); if nothing has set it, the norm of the first
  non-zero gradient is taken (while every gradient is zero, nothing moves and η is 0).

The regret bounds of both rules are in :mod:`instructmpc.theory` (``theorem1_bound``,
``adaptive_regret_bound``); ``docs/gate.md`` derives the adaptive one.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidArgumentError, check_real

__all__ = ["STEP_RULES", "DelayedStep", "StepRule", "check_g0", "check_step_rule"]

StepRule = Literal["paper", "adaptive"]
#: The step rules :class:`DelayedStep` knows.
STEP_RULES: tuple[str, ...] = ("paper", "adaptive")


def check_step_rule(value: object) -> StepRule:
    """``value`` if it is a known step rule; :class:`InvalidArgumentError` (``step``) otherwise."""
    if value == "paper":
        return "paper"
    if value == "adaptive":
        return "adaptive"
    raise InvalidArgumentError("step", f"must be one of {STEP_RULES}, got {value!r}")


def check_g0(value: object) -> float | None:
    """``None`` or a finite ``g0 >= 0``; :class:`InvalidArgumentError` (``g0``) otherwise."""
    return None if value is None else check_real("g0", value, minimum=0.0)


class DelayedStep:
    """η_τ of one learner, with the adaptive rule's accumulator (saved with the learner's state).

    Args:
        rule: ``"paper"`` or ``"adaptive"``.
        diameter: D, the diameter of the set the learner projects on (> 0).
        k: the horizon; the delay is ``k − 1`` (>= 1).
        grad_bound: G of the paper rule (> 0); required by ``"paper"``, unused by ``"adaptive"``.
        g0: the adaptive rule's initial accumulator (>= 0); ``None``: set later by the learner
            (attribute ``g0``), else the norm of the first non-zero gradient.

    Attributes:
        acc: ``Σ ‖g_r‖²`` over the gradients applied so far (adaptive rule).
        g0: the initial accumulator in use (``None`` until the data set it).
    """

    def __init__(self, rule: StepRule, diameter: float, k: int, grad_bound: float | None, g0: float | None) -> None:
        self.rule = check_step_rule(rule)
        self.diameter = float(diameter)
        self.k = int(k)
        if self.rule == "paper" and grad_bound is None:
            raise InvalidArgumentError("grad_bound", "the 'paper' step needs a gradient bound G > 0")
        self.grad_bound = grad_bound
        self.g0 = g0
        self.acc = 0.0

    def paper_rate(self, tau: int) -> float:
        """``D / (G √(2(2k−1)(τ+1)))`` (the ``"paper"`` rule at global step τ)."""
        G = self.grad_bound
        assert G is not None  # checked in __init__ for the paper rule
        return self.diameter / (G * np.sqrt(2.0 * (2 * self.k - 1) * (tau + 1.0)))

    def rate(self, tau: int, grad_norm: float) -> float:
        """η for the gradient applied at global step τ, whose norm is ``grad_norm`` (the adaptive
        rule adds it to its accumulator first, so ``‖η g‖ <= D/√(2k−1)``)."""
        if self.rule == "paper":
            return float(self.paper_rate(tau))
        self.acc += grad_norm * grad_norm
        if self.g0 is None:
            if grad_norm == 0.0:
                return 0.0  # nothing to move by yet; the scale is still unknown
            self.g0 = grad_norm
        total = self.g0 * self.g0 + self.acc
        return self.diameter / math.sqrt((2 * self.k - 1) * total) if total > 0.0 else 0.0

    def state(self, prefix: str) -> dict[str, NDArray[Any]]:
        """The accumulator and the ``g0`` in use (NaN: not set yet), keyed ``<prefix>_step_*``."""
        return {
            f"{prefix}_step_acc": np.array(self.acc),
            f"{prefix}_step_g0": np.array(np.nan if self.g0 is None else self.g0),
        }

    def restore(self, state: Any, prefix: str) -> None:
        """Take back :meth:`state` (missing keys: a fresh accumulator, as saved by a paper-rule learner)."""
        keys = getattr(state, "files", None) or list(state)
        if f"{prefix}_step_acc" not in keys:
            self.acc = 0.0
            return
        self.acc = float(state[f"{prefix}_step_acc"])
        g0 = float(state[f"{prefix}_step_g0"])
        self.g0 = None if math.isnan(g0) else g0
