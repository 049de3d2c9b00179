"""Theorem 1 on episodes played one after another ("chained") by one online learner.

The data are S = Σ_e T_e steps, w (S, n) and φ (S, p), in play order, with the episode
lengths (T_0, T_1, ...). The controller and its cost-gap identity live *per episode*: the
exact future term of a step uses its own episode only, and the window is cut at the
episode's end. For a global step t in episode e = [a, b) with ``h_t = min(k, b − t)``,

    v_t   = Σ_{a ≤ τ < b, τ ≥ t} (F')^{τ−t} P w_τ
    ψ_t(θ) = v_t − Σ_{j<h_t} M_j ŵ_{t+j|t}(θ),       Σ_{t∈e} ψ_t'Hψ_t = J_e(θ) − J_e*,

so the regret of the first ``upto`` steps against a fixed θ is the quadratic
``Σ_{t<upto} ψ_t'Hψ_t = θ'Gθ − 2b'θ + c`` (the sum of the per-episode quadratics, cut at
``upto``; a cut episode keeps its whole future in v_t). The online learner of
:meth:`TheorySystem.online` with ``episode_lengths`` carries θ across episodes with η_t in
global time, so Theorem 1 bounds the chained regret over any prefix of T = upto steps with
``G = max_t G_t`` and ``Σ_{t<upto} LD_t`` (the per-episode constants, concatenated).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidParameterError, ShapeError
from .bounds import Theorem1Bound, theorem1_bound
from .hindsight import HindsightSolution, hindsight_theta
from .model import ParameterBall
from .system import RegretQuadratic, TheorySystem, _check_loss, check_episode_lengths, episode_horizons

__all__ = [
    "ChainedRegret",
    "episode_slices",
    "gradient_bounds_chained",
    "loss_discrepancies_chained",
    "regret_and_bound_chained",
    "regret_quadratic_chained",
    "regret_terms_chained",
]


def episode_slices(episode_lengths: Sequence[int] | ArrayLike, steps: int) -> list[slice]:
    """The global step ranges ``[a_e, b_e)`` of chained episodes (lengths checked to be
    integers >= 1 summing to ``steps``)."""
    lengths = check_episode_lengths(episode_lengths, steps)
    ends = np.cumsum(lengths)
    return [slice(int(b - n), int(b)) for n, b in zip(lengths, ends, strict=True)]


def _inputs(
    system: TheorySystem, w: ArrayLike, phi: ArrayLike, episode_lengths: Sequence[int] | ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[slice]]:
    w_arr = system._w(w)
    ph = system._phi(phi, w_arr.shape[0])
    return w_arr, ph, episode_slices(episode_lengths, w_arr.shape[0])


def _upto(upto: int | None, steps: int) -> int:
    if upto is None:
        return steps
    if isinstance(upto, bool) or not isinstance(upto, (int, np.integer)) or not 0 <= upto <= steps:
        raise InvalidParameterError("upto", f"must be an integer in 0..{steps} (the steps), got {upto!r}")
    return int(upto)


def regret_quadratic_chained(
    system: TheorySystem,
    w: ArrayLike,
    phi: ArrayLike,
    episode_lengths: Sequence[int] | ArrayLike,
    upto: int | None = None,
) -> RegretQuadratic:
    """``Σ_{t<upto} ψ_t(θ)'Hψ_t(θ) = θ'Gθ − 2b'θ + c`` exactly, ψ_t the per-episode cost-gap
    term (module docstring), for θ flattened in (p, k, n) order.

    Args:
        system: the plant, horizon k and p features.
        w: (S, n) disturbances of the chained episodes; phi: (S, p) features.
        episode_lengths: ints >= 1 summing to S.
        upto: count only global steps t < upto (0..S; default S). A cut episode's v_t still
            uses that episode's whole w.

    Returns:
        :class:`RegretQuadratic` with G (d, d), d = p k n. G is built as
        ``Σ_h C_h ⊗ X_h`` with ``C_h = Σ_{t: h_t = h} φ_t φ_t'`` (one product per horizon
        length, no per-step Kronecker product).

    Raises:
        ShapeError: w / phi shapes, lengths not summing to S. InvalidParameterError: bad
            lengths or upto.
    """
    w_arr, ph, slices = _inputs(system, w, phi, episode_lengths)
    steps = w_arr.shape[0]
    cut = _upto(upto, steps)
    k, n = system.k, system.n
    p = system.model.p
    kn = k * n
    hs = episode_horizons(np.array([s.stop - s.start for s in slices]), k)[:cut]
    v = np.concatenate([system.disturbance_sums(w_arr[s])[:-1] for s in slices])[:cut]  # (upto, n)
    ph = ph[:cut]
    # C_h for h = 1..k (symmetrised so that the gram is exactly symmetric)
    C = np.zeros((k, p, p))
    for h in np.unique(hs):
        rows = ph[hs == h]
        c = rows.T @ rows
        C[h - 1] = 0.5 * (c + c.T)
    Xs = 0.5 * (system.X + system.X.T)
    Xh = np.zeros((k, kn, kn))
    for h in range(1, k + 1):
        Xh[h - 1, : h * n, : h * n] = Xs[: h * n, : h * n]
    # Σ_h kron(C_h, X_h) as one (p², k) x (k, (kn)²) product, then block order (p, kn, p, kn)
    gram = (C.reshape(k, p * p).T @ Xh.reshape(k, kn * kn)).reshape(p, p, kn, kn)
    gram = gram.transpose(0, 2, 1, 3).reshape(p * kn, p * kn)
    mask = (np.arange(k)[None, :] < hs[:, None]).astype(np.float64)
    U = system._mt_h(v) * mask[:, :, None]  # (upto, k, n): M_j'H v_t for j < h_t
    lin = np.einsum("tp,tjn->pjn", ph, U).ravel()
    const = float(np.einsum("ta,ab,tb->", v, system.H, v))
    return RegretQuadratic(gram=gram, lin=lin, const=const)


def _per_episode(
    fn_name: str,
    system: TheorySystem,
    loss: str,
    w: ArrayLike,
    phi: ArrayLike,
    episode_lengths: Sequence[int] | ArrayLike,
    ball: ParameterBall,
) -> NDArray[np.float64]:
    _check_loss(loss)
    w_arr, ph, slices = _inputs(system, w, phi, episode_lengths)
    fn = getattr(system, fn_name)
    return np.concatenate([np.asarray(fn(loss, w_arr[s], ph[s], ball), dtype=np.float64) for s in slices])


def gradient_bounds_chained(
    system: TheorySystem,
    loss: str,
    w: ArrayLike,
    phi: ArrayLike,
    episode_lengths: Sequence[int] | ArrayLike,
    ball: ParameterBall,
) -> NDArray[np.float64]:
    """Per-step ``G_t ≥ sup_{θ∈Θ} ‖∇L_t(θ)‖`` (S,) of chained episodes:
    :meth:`TheorySystem.gradient_bounds` on each episode, concatenated (w (S, n), phi (S, p))."""
    return _per_episode("gradient_bounds", system, loss, w, phi, episode_lengths, ball)


def loss_discrepancies_chained(
    system: TheorySystem,
    loss: str,
    w: ArrayLike,
    phi: ArrayLike,
    episode_lengths: Sequence[int] | ArrayLike,
    ball: ParameterBall,
) -> NDArray[np.float64]:
    """Per-step ``LD_t`` (S,) of chained episodes: :meth:`TheorySystem.loss_discrepancies`
    on each episode, concatenated (exact for the tailored loss; 0 on each episode's last k
    steps, where the window reaches the episode end)."""
    return _per_episode("loss_discrepancies", system, loss, w, phi, episode_lengths, ball)


def regret_terms_chained(
    system: TheorySystem, w: ArrayLike, w_hat: ArrayLike, episode_lengths: Sequence[int] | ArrayLike
) -> NDArray[np.float64]:
    """Realised cost-gap terms ``ψ_t(θ_t)'Hψ_t(θ_t)`` (S,) from the predictions actually used,
    w_hat (S, k, n) (e.g. ``OnlineResult.w_hat[0]`` of a chained run; entries beyond an
    episode end are ignored). Per episode (``LqMpc.regret_terms``) they sum to that episode's
    closed-loop cost minus its offline optimum J*."""
    w_arr = system._w(w)
    steps = w_arr.shape[0]
    wh = np.asarray(w_hat, dtype=np.float64)
    if wh.shape != (steps, system.k, system.n):
        raise ShapeError("w_hat", f"expected shape ({steps}, {system.k}, {system.n}), got {wh.shape}")
    slices = episode_slices(episode_lengths, steps)
    return np.concatenate([np.asarray(system.mpc.regret_terms(w_arr[s], wh[s])) for s in slices])


@dataclass(frozen=True)
class ChainedRegret:
    """Regret of a chained online run over its first T steps against the best fixed θ in
    hindsight on the same steps, and Theorem 1's bound.

    Attributes:
        T: number of global steps counted.
        online: ``Σ_{t<T} ψ_t(θ_t)'Hψ_t(θ_t)`` of the run.
        regret: ``online − hindsight.value``.
        bound: Theorem 1 with T, k, D, G and ``Σ_{t<T} LD_t``.
        hindsight: the exact θ* on the same quadratic.
    """

    T: int
    online: float
    regret: float
    bound: Theorem1Bound
    hindsight: HindsightSolution


def regret_and_bound_chained(
    system: TheorySystem,
    loss: str,
    w: ArrayLike,
    phi: ArrayLike,
    episode_lengths: Sequence[int] | ArrayLike,
    w_hat: ArrayLike,
    ball: ParameterBall,
    grad_bound: float,
    upto: int | None = None,
) -> ChainedRegret:
    """Measured regret and Theorem 1's bound of a chained run over its first ``upto`` steps.

    Args:
        system, loss, w (S, n), phi (S, p), episode_lengths: as for the run.
        w_hat: (S, k, n) the run's predictions (``OnlineResult.w_hat[0]``).
        ball: Θ (D = its diameter). grad_bound: the G the run used (it must bound every G_t).
        upto: prefix length T (1..S; default S).

    Returns:
        :class:`ChainedRegret`.

    Raises:
        InvalidParameterError: grad_bound below ``max_{t<T} G_t`` (the bound would not
            apply), bad upto or lengths. ShapeError: shapes.
    """
    w_arr, ph, _ = _inputs(system, w, phi, episode_lengths)
    steps = w_arr.shape[0]
    cut = _upto(upto, steps)
    if cut < 1:
        raise InvalidParameterError("upto", "must be >= 1 for a bound")
    G_t = gradient_bounds_chained(system, loss, w_arr, ph, episode_lengths, ball)[:cut]
    G = float(grad_bound)
    if not float(G_t.max()) <= G:  # also rejects NaN
        raise InvalidParameterError(
            "grad_bound", f"{G} is below max_t G_t = {float(G_t.max())}: Theorem 1 does not apply"
        )
    ld = loss_discrepancies_chained(system, loss, w_arr, ph, episode_lengths, ball)[:cut]
    online = float(regret_terms_chained(system, w_arr, w_hat, episode_lengths)[:cut].sum())
    hs = hindsight_theta(regret_quadratic_chained(system, w_arr, ph, episode_lengths, upto=cut), ball)
    bound = theorem1_bound(cut, system.k, ball.diameter, G, ld)
    return ChainedRegret(T=cut, online=online, regret=online - hs.value, bound=bound, hindsight=hs)
