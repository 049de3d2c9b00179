"""One plant + horizon in theory mode: losses, gradients, the regret quadratic, G and LD.

Notation (the paper's, with ``M_j = (F')^j P``, ``h_t = min(k, T - t)``):

    v_t   = Σ_{τ≥t} (F')^{τ-t} P w_τ                       (exact future term, (T+1, n))
    ψ_t(θ) = v_t − Σ_{j<h_t} M_j ŵ_{t+j|t}(θ)               (cost-gap term, Theorem 1)
    ψ̂_t(θ) = Σ_{j<h_t} M_j (w_{t+j} − ŵ_{t+j|t}(θ))         (truncated to the window, Cor. 1)
    L_t^tailored = ψ̂_t' H ψ̂_t,  L_t^mse = Σ_j ‖w_{t+j} − ŵ_{t+j|t}‖²,  L_t^mae = Σ_j ‖·‖₁

With ``ŵ = (φ_t' ⊗ I) θ`` we have ``ψ_t(θ) = v_t − A_t θ``, ``A_t = φ_t' ⊗ [M_0 … M_{h_t-1}]``,
so by the cost-gap identity ``J(θ) − J* = Σ_t ψ_t'Hψ_t = θ'Gθ − 2 b'θ + c`` — a convex
quadratic in θ (see :class:`RegretQuadratic`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._core import LqMpc, TheoryCore
from ..errors import InvalidParameterError, ShapeError
from .model import AffineL2D, ParameterBall

__all__ = [
    "LOSSES",
    "OnlineResult",
    "RegretQuadratic",
    "TheorySystem",
    "check_episode_lengths",
    "episode_horizons",
]

#: The three prediction losses of the experiments.
LOSSES: tuple[str, ...] = ("tailored", "mse", "mae")


def _check_loss(loss: str) -> str:
    if loss not in LOSSES:
        raise InvalidParameterError("loss", f"must be one of {LOSSES}, got {loss!r}")
    return loss


def check_episode_lengths(episode_lengths: Sequence[int] | ArrayLike, steps: int) -> NDArray[np.int64]:
    """Validates the lengths of chained episodes: a non-empty 1-D sequence of integers >= 1
    summing to ``steps``. Returns them as an int64 array (E,).

    Raises:
        InvalidParameterError: empty, not integers, or a length < 1.
        ShapeError: the lengths do not sum to ``steps`` (the rows of w / phi).
    """
    arr = np.asarray(episode_lengths)
    if arr.ndim != 1 or arr.size == 0:
        raise InvalidParameterError("episode_lengths", f"must be a non-empty 1-D sequence, got shape {arr.shape}")
    if arr.dtype.kind not in "iu":  # bools are kind "b": rejected too
        raise InvalidParameterError("episode_lengths", f"must hold integers, got dtype {arr.dtype}")
    lengths = arr.astype(np.int64)
    if np.any(lengths < 1):
        e = int(np.flatnonzero(lengths < 1)[0])
        raise InvalidParameterError(
            "episode_lengths", f"every episode must have >= 1 step, episode {e} has {int(lengths[e])}"
        )
    total = int(lengths.sum())
    if total != steps:
        raise ShapeError("episode_lengths", f"sum to {total} steps but w has {steps} rows")
    return lengths


def episode_horizons(episode_lengths: NDArray[np.int64], k: int) -> NDArray[np.int64]:
    """``h_s = min(k, end_e(s) − s)`` for every global step s of chained episodes, (S,)."""
    return np.concatenate([np.minimum(k, int(n) - np.arange(int(n))) for n in episode_lengths])


@dataclass(frozen=True)
class RegretQuadratic:
    """``J(θ) − J* = θ'Gθ − 2 b'θ + c`` for θ flattened in (p, k, n) order.

    Attributes:
        gram: G (d, d), symmetric PSD, ``d = p k n``.
        lin: b (d,).
        const: c = Σ_t v_t'Hv_t (the regret of predicting zero).
    """

    gram: NDArray[np.float64]
    lin: NDArray[np.float64]
    const: float

    def value(self, theta: ArrayLike) -> float:
        th = np.asarray(theta, dtype=np.float64).ravel()
        return float(th @ self.gram @ th - 2.0 * self.lin @ th + self.const)


@dataclass(frozen=True)
class OnlineResult:
    """Delayed online gradient descent on E episodes.

    Attributes:
        w_hat: (E, T, k, n) predictions made with θ_t.
        losses: (E, T) L_t(θ_t).
        grad_norms: (E, T) ‖∇L_t(θ_t)‖ (never above G, which the run asserts).
        theta_final: (E, p, k, n).
    """

    w_hat: NDArray[np.float64]
    losses: NDArray[np.float64]
    grad_norms: NDArray[np.float64]
    theta_final: NDArray[np.float64]


class TheorySystem:
    """The LQ plant (A, B, Q, R), horizon k and context dimension p (``features``) of the
    theory mode. Attributes: ``mpc`` (:class:`LqMpc`), ``core`` (:class:`TheoryCore`), ``k``,
    ``n``, ``model`` (:class:`AffineL2D`), ``P``, ``F``, ``H`` (n, n), ``M`` (k, n, n) with
    ``M[j] = (F')^j P``, ``X`` (kn, kn) ``= [M_0 … M_{k-1}]' H [M_0 … M_{k-1}]``."""

    def __init__(self, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, horizon: int, features: int) -> None:
        if not isinstance(features, (int, np.integer)) or isinstance(features, bool) or features < 1:
            raise InvalidParameterError("features", f"must be an integer >= 1, got {features!r}")
        self.mpc = LqMpc(A, B, Q, R, horizon=horizon)
        self.core = TheoryCore.from_mpc(self.mpc)  # shares the controller: one DARE solve
        self.k = int(horizon)
        self.n = self.mpc.state_dim
        self.model = AffineL2D(self.n, self.k, int(features))
        self.P = self.mpc.P
        self.F = self.mpc.F
        self.H = self.mpc.H
        # M_j = (F')^j P, (k, n, n)
        M = np.empty((self.k, self.n, self.n))
        cur = self.P.copy()
        for j in range(self.k):
            M[j] = cur
            cur = self.F.T @ cur
        self.M = M
        # X_h = [M_0..M_{h-1}]' H [M_0..M_{h-1}] is the top-left block of X_k.
        Mcat = np.concatenate(list(M), axis=1)  # (n, k n)
        self.X = Mcat.T @ self.H @ Mcat  # (k n, k n)
        # sigma[h-1] = ‖X_h‖₂ and the spread of I − X_h, for the G and LD bounds.
        ev = [np.linalg.eigvalsh(self.X[: h * self.n, : h * self.n]) for h in range(1, self.k + 1)]
        self.sigma = np.array([max(float(e.max()), 0.0) for e in ev])
        self.i_minus_x = np.array([max(abs(1.0 - float(e.min())), abs(1.0 - float(e.max()))) for e in ev])

    # ------------------------------------------------------------------ inputs
    def _w(self, w: ArrayLike) -> NDArray[np.float64]:
        arr = np.asarray(w, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != self.n:
            raise ShapeError("w", f"expected shape (T, {self.n}), got {arr.shape}")
        return arr

    def _phi(self, phi: ArrayLike, steps: int) -> NDArray[np.float64]:
        ph = self.model.check_phi(phi)
        if ph.shape != (steps, self.model.p):
            raise ShapeError("phi", f"expected shape ({steps}, {self.model.p}), got {ph.shape}")
        return ph

    def horizons(self, steps: int) -> NDArray[np.int64]:
        """h_t = min(k, T − t), (T,)."""
        return np.minimum(self.k, steps - np.arange(steps))

    def disturbance_sums(self, w: ArrayLike) -> NDArray[np.float64]:
        """v_t, (T+1, n) (Rust)."""
        return np.asarray(self.core.disturbance_sums(self._w(w)))

    def _mask(self, steps: int) -> NDArray[np.float64]:
        """(T, k) with 1 where j < h_t."""
        return (np.arange(self.k)[None, :] < self.horizons(steps)[:, None]).astype(np.float64)

    def _mt_h(self, vecs: NDArray[np.float64]) -> NDArray[np.float64]:
        """``[M_j' H vecs_t]_j`` for every t: vecs (T, n) -> (T, k, n)."""
        hv = np.asarray(vecs, dtype=np.float64) @ self.H.T  # (T, n): H v_t
        return np.einsum("jba,tb->tja", self.M, hv, optimize=True)

    # ------------------------------------------------------------------ losses
    def loss_grad(
        self, loss: str, w_window: ArrayLike, phi: ArrayLike, theta: ArrayLike
    ) -> tuple[float, NDArray[np.float64]]:
        """L(θ) and ∇_θ L (p, k, n) of one window (Rust, closed form): w_window (h, n)."""
        _check_loss(loss)
        val, grad = self.core.loss_grad(loss, w_window, phi, theta)
        return float(val), np.asarray(grad)

    def loss_reference(self, loss: str, w_window: ArrayLike, phi: ArrayLike, theta: ArrayLike) -> float:
        """The same loss in plain numpy (for tests and finite differences)."""
        _check_loss(loss)
        ww = np.asarray(w_window, dtype=np.float64)
        h = ww.shape[0]
        th = self.model.check_theta(theta)
        w_hat = np.einsum("p,pjn->jn", np.asarray(phi, dtype=np.float64), th)[:h]
        e = ww - w_hat
        if loss == "tailored":
            psi = np.einsum("jab,jb->a", self.M[:h], e)
            return float(psi @ self.H @ psi)
        if loss == "mse":
            return float(np.sum(e * e))
        return float(np.sum(np.abs(e)))

    # ------------------------------------------------------------------ regret quadratic
    def regret_quadratic(self, w: ArrayLike, phi: ArrayLike) -> RegretQuadratic:
        """``J(θ) − J* = θ'Gθ − 2b'θ + c`` exactly, for a fixed θ over one episode."""
        w = self._w(w)
        steps = w.shape[0]
        ph = self._phi(phi, steps)
        _, k, n = self.model.shape
        v = self.disturbance_sums(w)[:steps]
        h = self.horizons(steps)
        full = h == k
        gram = np.kron(ph[full].T @ ph[full], self.X)
        for t in np.nonzero(~full)[0]:
            Xh = np.zeros_like(self.X)
            m = h[t] * n
            Xh[:m, :m] = self.X[:m, :m]
            gram += np.kron(np.outer(ph[t], ph[t]), Xh)
        U = self._mt_h(v) * self._mask(steps)[:, :, None]  # (T, k, n)
        lin = np.einsum("tp,tjn->pjn", ph, U).ravel()
        const = float(np.einsum("ta,ab,tb->", v, self.H, v))
        return RegretQuadratic(gram=0.5 * (gram + gram.T), lin=lin, const=const)

    # ------------------------------------------------------------------ constants of Theorem 1
    def gradient_bounds(self, loss: str, w: ArrayLike, phi: ArrayLike, ball: ParameterBall) -> NDArray[np.float64]:
        """Per-step ``G_t ≥ sup_{θ∈Θ} ‖∇L_t(θ)‖`` (T,), by the triangle inequality on the
        closed-form gradients; ``G = max_t G_t`` satisfies Assumption 3.

        tailored: ∇ = −2 A_t'H(v̂_t − A_tθ): G_t = 2‖φ_t‖(‖[M_j'H v̂_t]_{j<h}‖ + r‖φ_t‖‖X_h‖)
        mse:      ∇ = −2 φ_t ⊗ (w − ŵ):     G_t = 2‖φ_t‖(‖w_{t:t+h}‖ + r‖φ_t‖)
        mae:      ∇ = −φ_t ⊗ sign(w − ŵ):   G_t = ‖φ_t‖ √(h n)
        """
        _check_loss(loss)
        w = self._w(w)
        steps = w.shape[0]
        ph = self._phi(phi, steps)
        r = float(ball.radius)
        h = self.horizons(steps)
        pn = np.linalg.norm(ph, axis=1)
        if loss == "mae":
            return pn * np.sqrt(h * self.n)
        if loss == "mse":
            sq = np.concatenate([np.sum(w * w, axis=1), [0.0]])
            csum = np.concatenate([[0.0], np.cumsum(sq)])
            win = np.sqrt(np.maximum(csum[np.arange(steps) + h] - csum[np.arange(steps)], 0.0))
            return 2.0 * pn * (win + r * pn)
        v = self.disturbance_sums(w)
        vhat = v[:steps].copy()
        idx = np.arange(steps) + h
        tail = v[idx]  # v_{t+h}; zero when t + h = T
        Fk = np.linalg.matrix_power(self.F.T, self.k)
        vhat[h == self.k] -= tail[h == self.k] @ Fk.T
        U = self._mt_h(vhat) * self._mask(steps)[:, :, None]
        return 2.0 * pn * (np.linalg.norm(U.reshape(steps, -1), axis=1) + r * pn * self.sigma[h - 1])

    def loss_discrepancies(self, loss: str, w: ArrayLike, phi: ArrayLike, ball: ParameterBall) -> NDArray[np.float64]:
        """Per-step ``LD_t ≥ LD(L_t, ψ_t'Hψ_t) = sup_{θ∈Θ} ‖∇L_t − ∇ψ_t'Hψ_t‖`` (T,).

        Exact for the tailored loss (the gap ``−2A_t'H(ψ̂_t − ψ_t)`` does not depend on θ;
        Rust). For MSE / MAE the gap is affine in θ and this is the triangle-inequality bound
        ``‖c_t‖ + r‖N_t‖``, so the Theorem 1 bound built from it stays a valid upper bound.
        """
        _check_loss(loss)
        w = self._w(w)
        steps = w.shape[0]
        ph = self._phi(phi, steps)
        pn = np.linalg.norm(ph, axis=1)
        if loss == "tailored":
            return np.asarray(self.core.tailored_loss_discrepancy(w, pn))
        r = float(ball.radius)
        h = self.horizons(steps)
        v = self.disturbance_sums(w)[:steps]
        mask = self._mask(steps)[:, :, None]
        U = self._mt_h(v) * mask  # M_j'H v_t, (T, k, n)
        if loss == "mse":
            # gap = −2φ⊗(w_win − U) + 2(φφ')⊗(I − X_h)θ
            idx = np.minimum(np.arange(steps)[:, None] + np.arange(self.k)[None, :], steps - 1)
            win = w[idx] * mask
            return (
                2.0 * pn * np.linalg.norm((win - U).reshape(steps, -1), axis=1)
                + 2.0 * r * pn**2 * self.i_minus_x[h - 1]
            )
        # mae: gap = −φ⊗sign + 2φ⊗U − 2(φφ')⊗X_h θ
        return (
            pn * np.sqrt(h * self.n)
            + 2.0 * pn * np.linalg.norm(U.reshape(steps, -1), axis=1)
            + 2.0 * r * pn**2 * self.sigma[h - 1]
        )

    # ------------------------------------------------------------------ the online algorithm
    def online(
        self,
        loss: str,
        w: ArrayLike,
        phi: ArrayLike,
        ball: ParameterBall,
        grad_bound: float,
        theta0: ArrayLike | None = None,
        threads: int | None = None,
        episode_lengths: Sequence[int] | None = None,
    ) -> OnlineResult:
        """Delayed projected OGD (Rust): w (E, T, n) or (T, n), phi (E, T, p) or (T, p).

        ``θ_{t+1} = Π_Θ(θ_t − η_t ∇L_{t−k+1}(θ_{t−k+1}))``, ``η_t = D/(G√(2(2k−1)(t+1)))``,
        θ_0 = 0 (the centre of Θ) unless given. Without ``episode_lengths`` the E episodes are
        independent runs, each from θ_0 (in parallel on ``threads``).

        With ``episode_lengths`` (ints >= 1 summing to S), w (S, n) and phi (S, p) are
        episodes played one after another by ONE learner: each window is cut at its
        episode's end, θ carries over, and η_t runs in global time (no restart). The result
        keeps the single-episode shape rules with E = 1: w_hat (1, S, k, n), losses and
        grad_norms (1, S), theta_final (1, p, k, n); ``threads`` is unused (the chain is
        sequential).
        """
        _check_loss(loss)
        w_arr = np.asarray(w, dtype=np.float64)
        ph = np.asarray(phi, dtype=np.float64)
        th0 = np.zeros(self.model.shape) if theta0 is None else self.model.check_theta(theta0, "theta0")
        if episode_lengths is not None:
            w_arr = self._w(w_arr)
            ph = self._phi(ph, w_arr.shape[0])
            lengths = check_episode_lengths(episode_lengths, w_arr.shape[0])
            out = self.core.online_chained(
                loss, w_arr, ph, [int(x) for x in lengths], th0, float(ball.radius), float(grad_bound)
            )
            return OnlineResult(
                w_hat=np.asarray(out["w_hat"])[None],
                losses=np.asarray(out["losses"])[None],
                grad_norms=np.asarray(out["grad_norms"])[None],
                theta_final=np.asarray(out["theta_final"])[None],
            )
        single = w_arr.ndim == 2
        if single:
            w_arr, ph = w_arr[None], ph[None]
        out = self.core.online_batch(loss, w_arr, ph, th0, float(ball.radius), float(grad_bound), threads)
        res = OnlineResult(
            w_hat=np.asarray(out["w_hat"]),
            losses=np.asarray(out["losses"]),
            grad_norms=np.asarray(out["grad_norms"]),
            theta_final=np.asarray(out["theta_final"]),
        )
        return res

    def online_reference(
        self, loss: str, w: ArrayLike, phi: ArrayLike, ball: ParameterBall, grad_bound: float
    ) -> NDArray[np.float64]:
        """The same algorithm in plain numpy for one episode (slow; tests): returns w_hat
        (T, k, n). Gradients by the closed forms, evaluated at θ_{t−k+1} kept in a history."""
        _check_loss(loss)
        w = self._w(w)
        steps = w.shape[0]
        ph = self._phi(phi, steps)
        k, D = self.k, ball.diameter
        thetas = [np.zeros(self.model.shape)]
        w_hat = np.zeros((steps, k, self.n))
        for t in range(steps):
            theta = thetas[t]
            hh = min(k, steps - t)
            w_hat[t, :hh] = np.einsum("p,pjn->jn", ph[t], theta)[:hh]
            s = t - k + 1
            grad = np.zeros(self.model.shape)
            if s >= 0:
                th_s = thetas[s]
                e = w[s : s + k] - np.einsum("p,pjn->jn", ph[s], th_s)
                if loss == "tailored":
                    psi = np.einsum("jab,jb->a", self.M, e)
                    gw = -2.0 * np.einsum("jba,b->ja", self.M, self.H @ psi)
                elif loss == "mse":
                    gw = -2.0 * e
                else:
                    gw = -np.sign(e)
                grad = np.einsum("p,jn->pjn", ph[s], gw)
            eta = D / (grad_bound * np.sqrt(2.0 * (2 * k - 1) * (t + 1)))
            thetas.append(ball.project(theta - eta * grad))
        return w_hat

    def online_reference_chained(
        self,
        loss: str,
        w: ArrayLike,
        phi: ArrayLike,
        episode_lengths: Sequence[int],
        ball: ParameterBall,
        grad_bound: float,
        theta0: ArrayLike | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The chained algorithm of :meth:`online` (``episode_lengths`` given) in plain numpy
        (slow; tests): keeps θ_0..θ_S, gradients by the closed forms on windows cut at each
        episode's end, η in global time. Returns (w_hat (S, k, n), theta_final (p, k, n))."""
        _check_loss(loss)
        w = self._w(w)
        steps = w.shape[0]
        ph = self._phi(phi, steps)
        hs = episode_horizons(check_episode_lengths(episode_lengths, steps), self.k)
        k, D = self.k, ball.diameter
        th0 = np.zeros(self.model.shape) if theta0 is None else self.model.check_theta(theta0, "theta0")
        thetas = [th0.copy()]
        w_hat = np.zeros((steps, k, self.n))
        for t in range(steps):
            theta = thetas[t]
            w_hat[t, : hs[t]] = np.einsum("p,pjn->jn", ph[t], theta)[: hs[t]]
            s = t - k + 1
            grad = np.zeros(self.model.shape)
            if s >= 0:
                h = int(hs[s])
                e = w[s : s + h] - np.einsum("p,pjn->jn", ph[s], thetas[s])[:h]
                if loss == "tailored":
                    psi = np.einsum("jab,jb->a", self.M[:h], e)
                    gw = -2.0 * np.einsum("jba,b->ja", self.M[:h], self.H @ psi)
                elif loss == "mse":
                    gw = -2.0 * e
                else:
                    gw = -np.sign(e)
                grad[:, :h] = np.einsum("p,jn->pjn", ph[s], gw)
            eta = D / (grad_bound * np.sqrt(2.0 * (2 * k - 1) * (t + 1)))
            thetas.append(ball.project(theta - eta * grad))
        return w_hat, thetas[steps]
