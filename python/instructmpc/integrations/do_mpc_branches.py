"""do-mpc's robust multi-stage MPC fed from an L2D forecast: which scenarios become branches
(do-mpc weighs its branches equally, so the probabilities choose the branches rather than weigh
them), and the uncertain parameter's values along each branch. Part of
:mod:`instructmpc.integrations.do_mpc`, which re-exports these names."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidArgumentError, ShapeError, check_int, check_real
from ..loop.forecast import Forecast
from .do_mpc import Beyond, BranchRule, ForecastLike, _column, _extend

__all__ = ["ScenarioBranches", "select_branches"]


def select_branches(
    probabilities: ArrayLike,
    n_branches: int,
    *,
    rule: BranchRule = "top",
    min_probability: float = 0.0,
) -> tuple[int, ...]:
    """Which scenario each branch of a multi-stage MPC follows, the most probable first.

    do-mpc weighs the branches of its scenario tree equally (``1 / n_branches``), and the tree's
    size is fixed at ``mpc.setup()``, so the probabilities are used to choose the branches:

    - ``"top"``: the ``n_branches`` most probable scenarios with ``p >= min_probability`` (the
      most probable always). The MPC is robust against the plausible scenarios and ignores how
      much more probable one is than another; a threshold drops the implausible ones, and the
      slots left over repeat the most probable scenario (so it gets more weight; the tree's size
      cannot shrink).
    - ``"proportional"``: the slots are shared out in proportion to the probabilities (largest
      remainders; scenarios below ``min_probability`` get none), so a scenario's weight in the
      cost is ``slots / n_branches ≈ p``: an expected-cost (stochastic) MPC, quantised to
      ``1 / n_branches``. It needs more branches to cover unlikely scenarios at all, and every
      branch costs a copy of the horizon's variables in the NLP.

    Args:
        probabilities: ``(S,)`` scenario probabilities (non-negative; normalised here).
        n_branches: ``N >= 1``, the branches of the tree (do-mpc's ``n_combinations``).
        rule: ``"top"`` or ``"proportional"``.
        min_probability: in ``[0, 1]``.

    Returns:
        ``N`` scenario indices; the first (do-mpc's nominal, used when ``n_robust = 0``) is the
        most probable scenario. Ties go to the lower index.

    Raises:
        InvalidArgumentError: probabilities not a non-negative finite ``(S,)`` vector with a
            positive sum, a bad ``n_branches``, ``rule`` or ``min_probability``.
    """
    p = np.asarray(probabilities, dtype=np.float64)
    if p.ndim != 1 or p.size == 0 or not np.all(np.isfinite(p)) or np.any(p < 0) or p.sum() <= 0:
        raise InvalidArgumentError("probabilities", f"expected a non-negative (S,) vector with a positive sum, got {p}")
    check_int("n_branches", n_branches)
    threshold = check_real("min_probability", min_probability, minimum=0.0, maximum=1.0)
    if rule not in ("top", "proportional"):
        raise InvalidArgumentError("rule", f"must be 'top' or 'proportional', got {rule!r}")
    p = p / p.sum()
    order = np.argsort(-p, kind="stable")  # most probable first, ties to the lower index
    kept = [int(i) for i in order if p[i] >= threshold] or [int(order[0])]
    if rule == "top":
        chosen = kept[:n_branches]
        return tuple(chosen + [chosen[0]] * (n_branches - len(chosen)))
    q = np.zeros_like(p)
    q[kept] = p[kept] / p[kept].sum()
    share = q * n_branches
    slots = np.floor(share).astype(np.int64)
    remainder = share - slots
    for i in np.argsort(-remainder, kind="stable")[: n_branches - int(slots.sum())]:
        slots[i] += 1
    return tuple(int(i) for i in order for _ in range(int(slots[i])))


class ScenarioBranches:
    """A disturbance that follows, in each branch of a multi-stage MPC, one scenario's trajectory.

    do-mpc's uncertain parameters (``_p``) are constant along a branch, while a scenario is a
    trajectory over the horizon. So the model gets, for ``N`` branches, ``N`` tvps
    ``{name}_0 … {name}_{N-1}`` (one scenario trajectory each, refreshed at every step from the
    forecast by :func:`select_branches`) and ``N`` uncertain selectors ``{name}_is_0 …`` (one-hot:
    branch ``i`` has ``{name}_is_i = 1``), and the disturbance is ``Σ_i is_i · {name}_i``. With
    ``n_robust = 1`` (do-mpc's default for multi-stage) branch ``i`` follows the ``i``-th selected
    scenario over the whole horizon. With ``n_robust = 2`` a branch may switch scenario after the
    first step (do-mpc re-branches: stage 0 follows ``i``, the rest follows the second choice).

    Use: ``d = branches.declare(model)`` while building the model (before
    ``model.setup()``), use ``d`` in the right-hand side, then :meth:`attach` (or pass the object to
    :class:`ForecastMPC`) before ``mpc.setup()``.

    Args:
        name: base name of the tvps and selectors (a valid CasADi name).
        n_branches: ``N``.
        columns: the forecast columns of the disturbance's elements (``size`` of them).
        rule, min_probability: see :func:`select_branches`.
        beyond: entries past a scenario's ``h`` rows, as in :func:`fill_tvp_template`.
    """

    def __init__(
        self,
        name: str,
        n_branches: int,
        columns: Sequence[int],
        *,
        rule: BranchRule = "top",
        min_probability: float = 0.0,
        beyond: Beyond = "hold",
    ) -> None:
        if not isinstance(name, str) or not name.isidentifier():
            raise InvalidArgumentError("name", f"must be an identifier, got {name!r}")
        self.name = name
        self.n_branches = int(check_int("n_branches", n_branches))  # type: ignore[arg-type]
        if isinstance(columns, (str, bytes)) or not isinstance(columns, Sequence) or not columns:
            raise InvalidArgumentError("columns", f"expected a non-empty sequence of column indices, got {columns!r}")
        self.columns = tuple(_column(c) for c in columns)
        select_branches([1.0], 1, rule=rule, min_probability=min_probability)  # checks rule and threshold
        self.rule: BranchRule = rule
        self.min_probability = float(min_probability)
        if beyond not in ("hold", "zero", "error"):
            raise InvalidArgumentError("beyond", f"must be 'hold', 'zero' or 'error', got {beyond!r}")
        self.beyond: Beyond = beyond
        self.last_branches: tuple[int, ...] = ()

    @property
    def tvp_names(self) -> tuple[str, ...]:
        """The branch trajectories' tvp names."""
        return tuple(f"{self.name}_{i}" for i in range(self.n_branches))

    @property
    def selector_names(self) -> tuple[str, ...]:
        """The one-hot uncertain parameters' names."""
        return tuple(f"{self.name}_is_{i}" for i in range(self.n_branches))

    def declare(self, model: Any) -> Any:
        """Add the branch tvps and selectors to a do-mpc model (before ``model.setup()``).

        Returns:
            the disturbance, a CasADi ``(len(columns), 1)`` expression, to use in ``set_rhs``.
        """
        size = len(self.columns)
        trajs = [model.set_variable("_tvp", n, shape=(size, 1)) for n in self.tvp_names]
        sel = [model.set_variable("_p", n) for n in self.selector_names]
        return sum((s * w for s, w in zip(sel, trajs, strict=True)), 0 * trajs[0])

    def attach(self, mpc: Any, parameters: Mapping[str, ArrayLike] | None = None) -> None:
        """Give ``mpc`` the scenario tree (``n_combinations = N``, branch ``i``'s selector one-hot)
        with ``mpc.set_p_fun``; call before ``mpc.setup()``.

        Args:
            parameters: values of the model's other ``_p`` entries (the same in every branch).

        Raises:
            InvalidArgumentError: the model lacks the selectors (``declare`` not called), or has
                other ``_p`` entries missing from ``parameters`` (or ``parameters`` names unknown ones).
        """
        known = [k for k in mpc.model.p.keys() if k != "default"]  # noqa: SIM118 (a CasADi struct, not a dict)
        missing = [s for s in self.selector_names if s not in known]
        if missing:
            raise InvalidArgumentError("mpc", f"the model has no {missing}: call declare(model) before model.setup()")
        given = dict(parameters or {})
        others = [k for k in known if k not in self.selector_names]
        if sorted(given) != sorted(others):
            raise InvalidArgumentError(
                "parameters", f"the model's other uncertain parameters are {others}, got values for {sorted(given)}"
            )
        template = mpc.get_p_template(self.n_branches)
        for i in range(self.n_branches):
            for s, sel in enumerate(self.selector_names):
                template["_p", i, sel] = 1.0 if s == i else 0.0
            for k, v in given.items():
                template["_p", i, k] = np.asarray(v, dtype=np.float64)
        mpc.set_p_fun(lambda t_now: template)

    def values(self, forecast: ForecastLike, entries: int) -> tuple[tuple[int, ...], NDArray[np.float64]]:
        """``(branches, (entries, N, size) values)`` for a forecast (zeros and ``()`` for none)."""
        size = len(self.columns)
        if forecast is None:
            return (), np.zeros((entries, self.n_branches, size))
        if not isinstance(forecast, Forecast):
            raise InvalidArgumentError(
                "forecast", f"multi-stage branches need an im.Forecast, got {type(forecast).__name__}"
            )
        W = np.asarray(forecast.trajectories, dtype=np.float64)
        if W.ndim != 3 or W.shape[2] <= max(self.columns):
            raise ShapeError("forecast", f"trajectories of shape {W.shape} lack column {max(self.columns)}")
        idx = select_branches(
            forecast.probabilities, self.n_branches, rule=self.rule, min_probability=self.min_probability
        )
        out = np.stack([_extend(W[i][:, self.columns], entries, self.beyond, "forecast") for i in idx], axis=1)
        return idx, out
