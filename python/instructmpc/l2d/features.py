"""Frozen language-model features for an affine head: ``φ(c) = [p(s|c); z(c)]``.

``p(s|c)`` is exactly what the L2D returns (so a head whose probability rows hold the scenario
trajectories reproduces the L2D), and ``z(c)`` is the model's final hidden state at the end of
each module's prompt, concatenated over modules, centred and projected on its top principal
directions over a set of basis contexts:

    z(c) = V_q' (h(c) − μ) / σ,        σ = sqrt(λ_1 + ... + λ_q),

with μ, V_q and λ the mean, the top-``q`` eigenvectors and eigenvalues of the (population, 1/N)
covariance of ``h`` over the distinct basis contexts; σ makes the mean of ``‖z‖²`` over the
basis 1, so ``z`` has the scale of the probability part whatever the model's width.

The model is frozen: the hidden states and probabilities are cached by the L2D modules.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .backend import backend_identifier
from .core import LanguageToDistribution
from .errors import InvalidArgumentError

__all__ = ["LanguageFeatures"]

# A principal direction whose singular value is below this fraction of the largest one is noise
# (the basis spans fewer directions than asked for): refused rather than returned as arbitrary.
_RANK_TOL = 1e-9


def _modules_of(l2d: Any) -> list[LanguageToDistribution]:
    """The L2D modules behind ``l2d``: itself, or the values of its ``.modules`` mapping."""
    if isinstance(l2d, LanguageToDistribution):
        return [l2d]
    mods = getattr(l2d, "modules", None)
    if not isinstance(mods, Mapping) or not mods:
        raise InvalidArgumentError(
            "l2d", f"expected a LanguageToDistribution or an object with .modules, got {type(l2d).__name__}"
        )
    out = list(mods.values())
    for name, m in zip(mods, out, strict=True):
        if not isinstance(m, LanguageToDistribution):
            raise InvalidArgumentError("l2d", f"module {name!r} is a {type(m).__name__}, not a LanguageToDistribution")
    for attr in ("probabilities", "trajectories", "names"):
        if not hasattr(l2d, attr):
            raise InvalidArgumentError("l2d", f"{type(l2d).__name__} has no .{attr}")
    return out


def _frozen(a: ArrayLike) -> NDArray[np.float64]:
    out = np.array(a, dtype=np.float64)
    out.setflags(write=False)
    return out


class LanguageFeatures:
    """``φ(c) = [p(s|c) (S,); z(c) (q,)]`` from a frozen L2D (see the module docstring).

    Args:
        l2d: a :class:`LanguageToDistribution`, or an object with ``.modules`` (a mapping of
            them, each with its own prompt), ``.probabilities(contexts) -> (B, S)``,
            ``.trajectories (S, k, n)`` and ``.names`` (e.g. a joint L2D).
        basis_contexts: contexts whose hidden states define μ, V_q and σ; duplicates (after
            sanitizing, per module) count once.
        components: ``q``, the number of principal components, ``1 <= q <= min(N − 1, d_h)``
            with ``N`` distinct basis contexts and ``d_h`` the concatenated hidden width.

    Raises:
        InvalidArgumentError: empty basis, ``components`` out of range or beyond the rank of
            the basis hidden states, an ``l2d`` without modules, or a backend without hidden
            states (``argument="model"``).
    """

    def __init__(self, l2d: Any, basis_contexts: Sequence[str], components: int = 32) -> None:
        self._setup(l2d, components)
        if isinstance(basis_contexts, str):
            raise InvalidArgumentError("basis_contexts", "expected a list of strings, got a single str")
        try:
            items = list(basis_contexts)
        except TypeError:
            raise InvalidArgumentError(
                "basis_contexts", f"expected a list of strings, got {type(basis_contexts).__name__}"
            ) from None
        if not items:
            raise InvalidArgumentError("basis_contexts", "is empty: the principal directions need contexts")
        distinct: dict[tuple[str, ...], str] = {}
        for c in items:
            distinct.setdefault(tuple(m.suffix(c) for m in self._modules), c)
        q = self._components
        if q > len(distinct) - 1:
            raise InvalidArgumentError(
                "components",
                f"{q} principal components need at least {q + 1} distinct basis contexts, got {len(distinct)}",
            )
        H = self.h(list(distinct.values()))
        if q > H.shape[1]:
            raise InvalidArgumentError("components", f"must be <= the hidden width {H.shape[1]}, got {q}")
        mu = H.mean(axis=0)
        _, sv, vt = np.linalg.svd(H - mu, full_matrices=False)
        rank = int(np.sum(sv > _RANK_TOL * sv[0])) if sv[0] > 0 else 0
        if q > rank:
            raise InvalidArgumentError(
                "components", f"the basis hidden states span only {rank} directions, {q} components asked for"
            )
        V = vt[:q].T
        # sign convention: each direction's largest-|entry| is positive (reproducible basis)
        V = V * np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(q)])
        scale = float(np.sqrt(np.sum(sv[:q] ** 2) / len(distinct)))
        self._set_basis(mu, V, scale)
        self.basis_size = len(distinct)

    @classmethod
    def from_basis(cls, l2d: Any, mean: ArrayLike, basis: ArrayLike, scale: float) -> LanguageFeatures:
        """Features with a given ``mean (d_h,)``, orthonormal ``basis (d_h, q)`` and ``scale > 0``
        (e.g. saved with a run: a forward pass is not bit-reproducible across torch thread
        counts, so a resumed run reuses its basis instead of recomputing it)."""
        mu = np.asarray(mean, dtype=np.float64)
        V = np.asarray(basis, dtype=np.float64)
        if V.ndim != 2 or V.shape[1] < 1 or not np.all(np.isfinite(V)):
            raise InvalidArgumentError("basis", f"expected a finite (d_h, q) array with q >= 1, got shape {V.shape}")
        if not np.allclose(V.T @ V, np.eye(V.shape[1]), atol=1e-10):
            raise InvalidArgumentError("basis", "the columns are not orthonormal")
        if mu.shape != (V.shape[0],) or not np.all(np.isfinite(mu)):
            raise InvalidArgumentError("mean", f"expected a finite array of shape ({V.shape[0]},), got {mu.shape}")
        if not (np.isfinite(scale) and scale > 0):
            raise InvalidArgumentError("scale", f"must be a finite number > 0, got {scale!r}")
        self = cls.__new__(cls)
        self._setup(l2d, V.shape[1])
        self._set_basis(mu, V, float(scale))
        self.basis_size = 0  # not computed here
        return self

    def _setup(self, l2d: Any, components: int) -> None:
        if isinstance(components, bool) or not isinstance(components, int | np.integer) or components < 1:
            raise InvalidArgumentError("components", f"must be an int >= 1, got {components!r}")
        self.l2d = l2d
        self._modules = _modules_of(l2d)
        self._components = int(components)
        self._names: tuple[str, ...] = tuple(l2d.names)
        self._trajectories = _frozen(l2d.trajectories)
        if self._trajectories.ndim != 3 or self._trajectories.shape[0] != len(self._names):
            raise InvalidArgumentError(
                "l2d", f"trajectories must be (S={len(self._names)}, k, n), got {self._trajectories.shape}"
            )
        # the features are of a frozen model: a weight change (new version) would silently
        # mismatch μ and V_q, so it is refused in features()
        self._versions = self._backend_versions()

    def _set_basis(self, mu: NDArray[np.float64], V: NDArray[np.float64], scale: float) -> None:
        self._mean = _frozen(mu)
        self._basis = _frozen(V)
        self._scale = float(scale)

    def _backend_versions(self) -> tuple[int, ...]:
        return tuple(int(m.backend.version) for m in self._modules)

    # -- shapes ---------------------------------------------------------------------------
    @property
    def scenarios(self) -> int:
        """``S``: the probability part's length."""
        return len(self._names)

    @property
    def components(self) -> int:
        """``q``: the hidden-state part's length."""
        return self._components

    @property
    def dim(self) -> int:
        """``S + q``: the length of ``φ(c)``."""
        return self.scenarios + self._components

    @property
    def names(self) -> tuple[str, ...]:
        """Scenario names, in the order of the probability part."""
        return self._names

    @property
    def trajectories(self) -> NDArray[np.float64]:
        """``(S, k, n)`` scenario trajectories (read-only), in :attr:`names` order."""
        return self._trajectories

    @property
    def mean(self) -> NDArray[np.float64]:
        """``μ (d_h,)``: the mean hidden state over the basis contexts (read-only)."""
        return self._mean

    @property
    def basis(self) -> NDArray[np.float64]:
        """``V_q (d_h, q)``: orthonormal principal directions (read-only)."""
        return self._basis

    @property
    def scale(self) -> float:
        """``σ = sqrt(λ_1 + ... + λ_q)`` of the basis hidden states (model units)."""
        return self._scale

    # -- features -------------------------------------------------------------------------
    def h(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """``(B, d_h)``: each module's final hidden state for the contexts, concatenated in
        module order (each module has its own prompt)."""
        return np.concatenate([m.hidden_states(contexts) for m in self._modules], axis=1)

    def _check_frozen(self) -> None:
        now = self._backend_versions()
        if now != self._versions:
            raise InvalidArgumentError(
                "l2d",
                f"the model changed since the features were built (backend version {self._versions} -> {now}); "
                "language features need a frozen model: build new LanguageFeatures",
            )

    def z(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """``(B, q)``: ``V_q'(h(c) − μ) / σ``."""
        self._check_frozen()
        H = self.h(contexts)
        if H.shape[1] != self._mean.shape[0]:
            raise InvalidArgumentError(
                "l2d", f"the hidden width is {H.shape[1]}, the basis was built for {self._mean.shape[0]}"
            )
        return np.asarray(((H - self._mean) @ self._basis) / self._scale, dtype=np.float64)

    def features(self, contexts: Sequence[str]) -> NDArray[np.float64]:
        """``(B, S + q)``: ``φ(c) = [p(s|c); z(c)]``, ``p`` exactly ``l2d.probabilities``."""
        self._check_frozen()
        p = np.asarray(self.l2d.probabilities(contexts), dtype=np.float64)
        z = self.z(contexts)
        if p.shape != (len(z), self.scenarios):
            raise InvalidArgumentError("l2d", f"probabilities must be (B={len(z)}, S={self.scenarios}), got {p.shape}")
        return np.concatenate([p, z], axis=1)

    def prefetch(self, contexts: Sequence[str]) -> None:
        """Compute and cache the probabilities and hidden states of the distinct contexts."""
        uniq = list(dict.fromkeys(contexts))
        if hasattr(self.l2d, "prefetch"):
            self.l2d.prefetch(uniq)
        else:
            self.l2d.probabilities(uniq)
        self.h(uniq)

    def fingerprint(self) -> str:
        """sha256 (hex) over the names, trajectories, μ, V_q, σ, the model identifier and the
        prompts: what a run directory compares on resume (bit-exact; see :meth:`from_basis`)."""
        head = {
            "names": list(self._names),
            "models": [backend_identifier(m.backend) for m in self._modules],
            "prefixes": [m.prefix for m in self._modules],
            "components": self._components,
            "shapes": [list(self._trajectories.shape), list(self._basis.shape)],
        }
        digest = hashlib.sha256(json.dumps(head, sort_keys=True).encode())
        for a in (self._trajectories, self._mean, self._basis, np.array([self._scale])):
            # + 0.0 turns -0.0 into 0.0: equal numbers hash equal
            digest.update(np.ascontiguousarray(a + 0.0, dtype="<f8").tobytes())
        return digest.hexdigest()
