"""Several L2D modules whose product is the joint scenario (e.g. weather × event).

Each module ``i`` scores its own scenario set ``S_i`` from the same context; the joint scenario
``(s_1, ..., s_m)`` has probability ``Π_i p_i(s_i | c)`` (the modules are taken as independent
given the context) and, in the additive model used here, the trajectory

    w^(s_1..s_m) = baseline + Σ_i (W_i[s_i] - baseline),

i.e. every module's scenario is the baseline plus its own effect (for the energy application:
the weather module's trajectories are ``PV_s - mean load``, the event module's ``mean PV - load_s``
and the baseline ``mean PV - mean load``, so the joint is ``PV_s - load_e``). When the effects do
not add up (the robot: a gust's direction, timing and strength together make one kick), the joint
trajectories are given explicitly, one per combination, estimated from history. The closed loop
treats a :class:`JointL2D` as one L2D; preference pairs are formed per module.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import product
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidArgumentError
from .core import LanguageToDistribution

__all__ = ["JointL2D"]


class JointL2D:
    """A product of L2D modules that share one language model (one backend, one adapter).

    Args:
        modules: ``{module name: LanguageToDistribution}``, in the order of the joint names.
        baseline: ``(k, n)`` the context-free trajectory the modules' effects are added to
            (default zeros: the joint trajectory is the plain sum of the modules').
        trajectories: ``(S_1, ..., S_m, k, n)`` explicit joint trajectories (instead of the
            additive model; ``baseline`` is then unused).
        separator: joins module scenario names into joint names (``"sunny" + " " + "normal"``).
    """

    def __init__(
        self,
        modules: Mapping[str, LanguageToDistribution],
        *,
        baseline: ArrayLike | None = None,
        trajectories: ArrayLike | None = None,
        separator: str = " ",
    ) -> None:
        if not isinstance(modules, Mapping) or len(modules) < 1:
            raise InvalidArgumentError("modules", "expected a non-empty mapping name -> LanguageToDistribution")
        for name, m in modules.items():
            if not isinstance(name, str) or not name or not name.replace("_", "").replace("-", "").isalnum():
                raise InvalidArgumentError(
                    "modules", f"module names must be alphanumeric ('_' and '-' allowed), got {name!r}"
                )
            if not isinstance(m, LanguageToDistribution):
                raise InvalidArgumentError(
                    "modules", f"module {name!r} is a {type(m).__name__}, not a LanguageToDistribution"
                )
        self.modules: dict[str, LanguageToDistribution] = dict(modules)
        mods = list(self.modules.values())
        shapes = {m.trajectories.shape[1:] for m in mods}
        if len(shapes) != 1:
            raise InvalidArgumentError(
                "modules", f"all modules need trajectories of one shape (k, n), got {sorted(shapes)}"
            )
        if any(m.backend is not mods[0].backend for m in mods):
            raise InvalidArgumentError("modules", "the modules must share one backend (one model and one adapter)")
        k, n = mods[0].trajectories.shape[1:]
        base = np.zeros((k, n)) if baseline is None else np.array(baseline, dtype=np.float64)
        if base.shape != (k, n) or not np.all(np.isfinite(base)):
            raise InvalidArgumentError("baseline", f"expected a finite array of shape ({k}, {n}), got {base.shape}")
        self.baseline = base
        self.explicit: NDArray[np.float64] | None = None
        if trajectories is not None:
            W = np.array(trajectories, dtype=np.float64)
            want = (*(len(m.names) for m in mods), k, n)
            if W.shape != want or not np.all(np.isfinite(W)):
                raise InvalidArgumentError("trajectories", f"expected a finite array of shape {want}, got {W.shape}")
            self.explicit = W.reshape(-1, k, n)
        self.separator = separator
        self.names: tuple[str, ...] = tuple(separator.join(c) for c in product(*(m.names for m in mods)))
        if len(set(self.names)) != len(self.names):
            raise InvalidArgumentError(
                "separator", f"joining module names with {separator!r} makes duplicate joint names"
            )
        self.backend: Any = mods[0].backend

    # -- shapes ---------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        """``(S_1, ..., S_m)``: scenarios per module."""
        return tuple(len(m.names) for m in self.modules.values())

    @property
    def k(self) -> int:
        return int(self.baseline.shape[0])

    @property
    def n(self) -> int:
        return int(self.baseline.shape[1])

    def combine(
        self, module_trajectories: Sequence[ArrayLike] | None = None, baseline: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Joint trajectories ``(Π S_i, k', n)`` from per-module ``(S_i, k', n)`` trajectories
        (default: the modules' own) and a ``(k', n)`` baseline (default: :attr:`baseline`); the
        explicit joint trajectories if they were given."""
        if self.explicit is not None:
            if module_trajectories is not None or baseline is not None:
                raise InvalidArgumentError(
                    "trajectories",
                    "per-step module trajectories need the additive model (no explicit joint trajectories)",
                )
            return self.explicit.copy()
        trajs = [
            np.asarray(t, dtype=np.float64)
            for t in (module_trajectories or [m.trajectories for m in self.modules.values()])
        ]
        base = self.baseline if baseline is None else np.asarray(baseline, dtype=np.float64)
        out = np.broadcast_to(base, trajs[0].shape[1:]).copy()[None]
        for W in trajs:
            out = (out[:, None] + (W - base)[None]).reshape(-1, *W.shape[1:])
        return out

    @property
    def trajectories(self) -> NDArray[np.float64]:
        """``(S, k, n)`` joint trajectories in :attr:`names` order."""
        return self.combine()

    # -- scoring --------------------------------------------------------------------------
    def module_probabilities(self, contexts: Sequence[str]) -> dict[str, NDArray[np.float64]]:
        """``{module: (B, S_i)}``; module-major, so each module's prompt prefix is encoded once."""
        return {name: m.probabilities(contexts) for name, m in self.modules.items()}

    def joint(self, per_module: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
        """``(B, S)`` product of per-module ``(B, S_i)`` probabilities, in :attr:`names` order."""
        out = per_module[0]
        for p in per_module[1:]:
            out = (out[:, :, None] * p[:, None, :]).reshape(len(out), -1)
        return out

    def probabilities(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """``(B, S)`` joint ``p(s | c)``."""
        return self.joint(list(self.module_probabilities(contexts).values()))

    def prefetch(self, contexts: Sequence[str]) -> None:
        """Score and cache the distinct contexts in every module."""
        for m in self.modules.values():
            m.prefetch(contexts)

    def clear_cache(self) -> None:
        for m in self.modules.values():
            m.clear_cache()

    def predict(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """``(B, k, n)`` ``ŵ = p @ W`` with the joint probabilities and trajectories."""
        return np.einsum("bs,skn->bkn", self.probabilities(contexts), self.trajectories)
