"""The affine L2D of the theory mode and its parameter set.

``g_θ(c_t) = Φ(c_t) θ`` with ``Φ(c_t) = φ_t' ⊗ I_{kn}``: the context of step t is a feature
vector ``φ_t`` (p,) — a one-hot of the generated scenario, an embedding, phase features — and
``θ`` has shape (p, k, n). The prediction of ``w_{t+j}`` made at time t is

    ŵ_{t+j|t} = g_θ^{(j+1)}(c_t) = Σ_i φ_{t,i} θ[i, j, :],     j = 0..k-1,

i.e. the paper's definition (Theorem 1): the whole window is predicted from the context of
the *current* step. This map is linear in θ (Assumption 2) with ``‖∇_θ g‖ = ‖φ_t‖ ≤ L``.

The parameter set Θ is the Euclidean ball ``‖θ‖ ≤ radius`` (diameter ``D = 2 radius``),
whose projection is a rescaling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidParameterError, NonFiniteError, ShapeError

__all__ = ["AffineL2D", "ParameterBall"]


def _finite(name: str, arr: NDArray[np.float64]) -> None:
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise NonFiniteError(name, f"contains NaN or inf at flat index {bad[0]}", index=int(bad[0]))


@dataclass(frozen=True)
class ParameterBall:
    """Θ = {θ : ‖θ‖₂ ≤ radius}, centred at 0; diameter ``D = 2 radius``."""

    radius: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise InvalidParameterError("radius", f"must be finite and > 0, got {self.radius!r}")

    @property
    def diameter(self) -> float:
        return 2.0 * float(self.radius)

    def project(self, theta: ArrayLike) -> NDArray[np.float64]:
        """Euclidean projection onto the ball (any shape; the norm is over all entries)."""
        th = np.asarray(theta, dtype=np.float64)
        nrm = float(np.linalg.norm(th))
        return th * (self.radius / nrm) if nrm > self.radius else th.copy()

    def contains(self, theta: ArrayLike, rtol: float = 1e-12) -> bool:
        return float(np.linalg.norm(np.asarray(theta, dtype=np.float64))) <= self.radius * (1 + rtol)


@dataclass(frozen=True)
class AffineL2D:
    """``g_θ(c) = Φ(c) θ`` for ``n``-dimensional disturbances, horizon ``k`` and ``p`` features."""

    n: int
    k: int
    p: int

    def __post_init__(self) -> None:
        for name in ("n", "k", "p"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise InvalidParameterError(name, f"must be an integer >= 1, got {v!r}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape of θ: (p, k, n)."""
        return (self.p, self.k, self.n)

    @property
    def dim(self) -> int:
        return self.p * self.k * self.n

    def check_theta(self, theta: ArrayLike, name: str = "theta") -> NDArray[np.float64]:
        th = np.asarray(theta, dtype=np.float64)
        if th.shape != self.shape:
            raise ShapeError(name, f"expected shape {self.shape} (p, k, n), got {th.shape}")
        _finite(name, th)
        return th

    def check_phi(self, phi: ArrayLike, name: str = "phi") -> NDArray[np.float64]:
        ph = np.asarray(phi, dtype=np.float64)
        if ph.ndim < 1 or ph.shape[-1] != self.p:
            raise ShapeError(name, f"last axis must be the {self.p} features, got shape {ph.shape}")
        _finite(name, ph)
        return ph

    def predict(self, phi: ArrayLike, theta: ArrayLike) -> NDArray[np.float64]:
        """Predictions of one episode: phi (T, p), theta (p, k, n) -> w_hat (T, k, n) with
        ``w_hat[t, j] = ŵ_{t+j|t}``; entries with ``t + j > T - 1`` are zero (the controller
        ignores them anyway)."""
        ph = self.check_phi(phi)
        if ph.ndim != 2:
            raise ShapeError("phi", f"must be 2-dimensional (T, p), got shape {ph.shape}")
        th = self.check_theta(theta)
        w_hat = np.einsum("tp,pjn->tjn", ph, th)
        steps = ph.shape[0]
        for j in range(1, min(self.k, steps + 1)):
            w_hat[steps - j :, j] = 0.0
        if self.k > steps:
            w_hat[:, steps:] = 0.0
        return w_hat

    def lipschitz(self, phi: ArrayLike) -> float:
        """``L = max_t ‖φ_t‖``, the bound of Assumption 2 on ``‖∇_θ g_θ(c_t)‖``."""
        ph = self.check_phi(phi)
        return float(np.linalg.norm(ph, axis=-1).max())
