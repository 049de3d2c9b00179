"""The L2D as a forecast source for `do-mpc <https://www.do-mpc.com>`_.

do-mpc reads a disturbance forecast through its time-varying parameters: at every
``mpc.make_step`` it calls the ``tvp_fun`` given to ``mpc.set_tvp_fun`` and reads the template of
``mpc.get_tvp_template()``, ``n_horizon + 1`` entries; entry ``k`` is the value during the
prediction interval ``[t + k Δt, t + (k + 1) Δt)`` and the last one (``k = n_horizon``) only
enters the terminal cost. An :class:`~instructmpc.Forecast` holds ``mean (h, n)``, row ``j`` being
the disturbance of step ``t + j``. This module puts one into the other:

- :func:`fill_tvp_template`: forecast rows → template entries, forecast columns → tvp names
  (``columns={"inflow": 0}``); entries past the forecast's ``h`` rows are filled by ``beyond``.
- :func:`make_tvp_fun`: the ``tvp_fun`` for ``mpc.set_tvp_fun`` from a callable giving the
  current forecast.
- :class:`ForecastMPC`: a do-mpc MPC as an instructmpc controller (``.horizon``,
  ``.act(x, forecast)``), for :class:`~instructmpc.InstructMPC` or a loop of your own.
- :func:`select_branches` and :class:`ScenarioBranches`: robust multi-stage MPC over the
  forecast's most probable scenarios (each branch follows one scenario's whole trajectory).

do-mpc (and CasADi) are imported on first use, so ``import instructmpc`` stays fast; without
them the first use raises :class:`MissingExtraError` naming the ``do-mpc`` extra.
"""

from __future__ import annotations

import importlib
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidArgumentError, MissingExtraError, NonFiniteError, ShapeError, check_int
from ..loop.forecast import Forecast

__all__ = [
    "ForecastMPC",
    "ScenarioBranches",
    "fill_tvp_template",
    "import_do_mpc",
    "make_tvp_fun",
    "select_branches",
]

Beyond = Literal["hold", "zero", "error"]
BranchRule = Literal["top", "proportional"]
#: What a forecast callable may return: a forecast, a ``(h, n)`` array (its mean), or ``None``
#: (no forecast yet: the mapped entries are set to zero, a zero forecast).
ForecastLike = Forecast | ArrayLike | None


def import_do_mpc() -> Any:
    """The ``do_mpc`` module, imported on first use.

    do-mpc warns at import about its optional features (ONNX, OPC UA) that this bridge does not
    use; those two warnings are silenced, any other passes.

    Raises:
        MissingExtraError: do-mpc or CasADi is not installed.
    """
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings(
                "ignore", message=r"The (ONNX|opcua) feature is not available", category=UserWarning
            )
            return importlib.import_module("do_mpc")
    except ImportError as exc:
        missing = (exc.name or "do_mpc").split(".")[0] if isinstance(exc, ModuleNotFoundError) else "do_mpc"
        raise MissingExtraError(missing, "do-mpc") from exc


def _casadi() -> Any:
    import_do_mpc()  # the same error message when CasADi is missing (do-mpc imports it)
    return importlib.import_module("casadi")


# -- the tvp template --------------------------------------------------------------------------
def _entry_names(template: Any, argument: str) -> tuple[int, list[str]]:
    """``(number of horizon entries, tvp names)`` of an MPC tvp template (checked)."""
    try:
        keys = template.keys()
        entries = template["_tvp"]
        labels = template.labels()
    except Exception as exc:  # CasADi raises bare Exception for unknown keys
        raise InvalidArgumentError(
            argument, f"expected a do-mpc MPC tvp template (mpc.get_tvp_template()): {exc}"
        ) from None
    if list(keys) != ["_tvp"] or not isinstance(entries, list) or not entries:
        raise InvalidArgumentError(argument, "expected a do-mpc MPC tvp template (mpc.get_tvp_template())")
    names = list(dict.fromkeys(lab.split(",")[2] for lab in labels if lab.startswith("[_tvp,0,")))
    return len(entries), names


def _as_rows(forecast: ForecastLike, argument: str) -> NDArray[np.float64] | None:
    """The ``(h, n)`` rows of a forecast (its mean), or ``None`` for no forecast."""
    if forecast is None:
        return None
    rows = forecast.mean if isinstance(forecast, Forecast) else forecast
    try:
        arr = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(argument, f"expected an im.Forecast or an (h, n) array: {exc}") from None
    if arr.ndim != 2:
        raise ShapeError(argument, f"the forecast must have shape (h, n), got {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise NonFiniteError(argument, "the forecast holds NaN or infinity", int(bad[0]))
    return arr


def _extend(rows: NDArray[np.float64], entries: int, beyond: Beyond, argument: str) -> NDArray[np.float64]:
    """``(entries, n)``: the first ``entries`` rows, and past the forecast's ``h`` rows the last
    row held (``"hold"``), zeros (``"zero"``), or an error (``"error"``)."""
    h, n = rows.shape
    if h >= entries:
        return rows[:entries]
    if beyond == "error":
        raise ShapeError(argument, f"the forecast has {h} rows, the template needs {entries} (beyond='error')")
    tail = np.zeros((entries - h, n)) if beyond == "zero" or h == 0 else np.repeat(rows[-1:], entries - h, axis=0)
    return np.concatenate([rows, tail])


def _column(value: object) -> int:
    """A forecast column index (an int >= 0, not a bool)."""
    check_int("columns", value, minimum=0)
    return int(value)  # type: ignore[call-overload]


class _TvpLayout:
    """Where each mapped forecast column goes in a template's flat vector (CasADi's ``.f``)."""

    def __init__(self, template: Any, columns: Mapping[str, int | Sequence[int]], beyond: Beyond) -> None:
        self.entries, names = _entry_names(template, "template")
        if beyond not in ("hold", "zero", "error"):
            raise InvalidArgumentError("beyond", f"must be 'hold', 'zero' or 'error', got {beyond!r}")
        self.beyond: Beyond = beyond
        if not isinstance(columns, Mapping) or not columns:
            raise InvalidArgumentError("columns", "expected a non-empty mapping tvp name -> forecast column(s)")
        flat: list[NDArray[np.int64]] = []  # (entries, size) indices into the template's vector
        cols: list[int] = []
        for name, col in columns.items():
            if name not in names:
                raise InvalidArgumentError("columns", f"{name!r} is not a tvp of the model; its tvps are {names}")
            idx = np.array([template.f["_tvp", k, name] for k in range(self.entries)], dtype=np.int64)
            wanted = [col] if isinstance(col, (int, np.integer)) else col
            if isinstance(wanted, (str, bytes)) or not isinstance(wanted, Sequence):
                raise InvalidArgumentError("columns", f"{name!r}: expected a column index or a sequence of them")
            picked = [_column(c) for c in wanted]
            if len(picked) != idx.shape[1]:
                raise ShapeError(
                    "columns", f"{name!r} has {idx.shape[1]} element(s), {len(picked)} column(s) were given"
                )
            flat.append(idx)
            cols += picked
        self.flat = np.concatenate(flat, axis=1)  # (entries, total)
        self.columns = np.array(cols, dtype=np.int64)  # (total,)
        self.needed = int(self.columns.max()) + 1

    def values(self, rows: NDArray[np.float64] | None, argument: str) -> NDArray[np.float64]:
        """``(entries, total)`` values of the mapped entries (zeros for no forecast)."""
        if rows is None:
            return np.zeros(self.flat.shape)
        if rows.shape[1] < self.needed:
            raise ShapeError(
                argument, f"the forecast has {rows.shape[1]} column(s); columns maps column {self.needed - 1}"
            )
        return _extend(rows[:, self.columns], self.entries, self.beyond, argument)

    def write(self, template: Any, values: NDArray[np.float64]) -> Any:
        """Write ``(entries, total)`` values into the template (one vector assignment: setting
        entries one by one costs ~0.1 ms each in CasADi's structure indexing)."""
        vec = np.array(template.master.full(), dtype=np.float64).ravel()
        vec[self.flat] = values
        template.master = _casadi().DM(vec)
        return template


def fill_tvp_template(
    template: Any,
    forecast: ForecastLike,
    columns: Mapping[str, int | Sequence[int]],
    *,
    beyond: Beyond = "hold",
) -> Any:
    """Write a forecast's mean into a do-mpc MPC tvp template.

    Args:
        template: ``mpc.get_tvp_template()`` (``n_horizon + 1`` entries); modified in place.
        forecast: an :class:`~instructmpc.Forecast` (its ``mean (h, n)`` is used: certainty
            equivalence), an ``(h, n)`` array (e.g. the true disturbance, for an oracle), or
            ``None`` (no forecast: the mapped entries are set to zero).
        columns: ``{tvp name: forecast column}``; a tvp with several elements takes a sequence of
            columns, one per element in CasADi's (column-major) order. tvps not named keep their
            values (fill them yourself, e.g. a setpoint).
        beyond: entries past the forecast's ``h`` rows (``h < n_horizon + 1``): ``"hold"`` (default)
            repeats the last row, ``"zero"`` sets zeros (the disturbance ends with the forecast),
            ``"error"`` raises. An empty forecast (``h = 0``) gives zeros unless ``"error"``.
            Rows past ``n_horizon + 1`` are not used.

    Returns:
        the template (the same object).

    Raises:
        InvalidArgumentError: not a tvp template, an unknown tvp name, a negative column, a bad
            ``beyond``.
        NonFiniteError: a forecast holding NaN or infinity.
        ShapeError: a forecast that is not ``(h, n)``, a column past ``n``, a tvp given the wrong
            number of columns, ``h < n_horizon + 1`` with ``beyond="error"``.
    """
    layout = _TvpLayout(template, columns, beyond)
    return layout.write(template, layout.values(_as_rows(forecast, "forecast"), "forecast"))


def _seconds(t_now: Any) -> float:
    """do-mpc's clock as a float (it passes a 1-element array)."""
    return float(np.asarray(t_now, dtype=np.float64).ravel()[0])


def make_tvp_fun(
    mpc: Any,
    forecast: Callable[[float], ForecastLike],
    columns: Mapping[str, int | Sequence[int]],
    *,
    beyond: Beyond = "hold",
    extra: Callable[[float, Any], None] | None = None,
) -> Callable[[float], Any]:
    """The ``tvp_fun`` for ``mpc.set_tvp_fun`` that reads the current forecast at each step.

    Args:
        mpc: a ``do_mpc.controller.MPC`` whose ``settings.n_horizon`` is set.
        forecast: ``forecast(t_now)`` gives the forecast made at time ``t_now`` (a float: the
            MPC's clock in its time unit, ``k · t_step`` at the ``k``-th ``make_step``; do-mpc passes
            a 1-element array, converted here): an :class:`~instructmpc.Forecast`, an ``(h, n)`` array, or ``None``
            (zero forecast; do-mpc itself calls ``tvp_fun(0)`` in ``set_tvp_fun`` and ``setup``,
            before any forecast exists).
        columns, beyond: as in :func:`fill_tvp_template` (checked here, once).
        extra: ``extra(t_now, template)`` (``t_now`` a float) sets the tvps the forecast does not (setpoints, prices),
            called before the forecast is written.

    Returns:
        ``tvp_fun(t_now) -> template``. One template is reused: do-mpc copies its values at each
        ``make_step``.
    """
    template = mpc.get_tvp_template()
    layout = _TvpLayout(template, columns, beyond)
    if extra is not None and not callable(extra):
        raise InvalidArgumentError("extra", f"expected a callable (t_now, template) or None, got {extra!r}")

    def tvp_fun(t_now: Any) -> Any:
        t = _seconds(t_now)
        if extra is not None:
            extra(t, template)
        return layout.write(template, layout.values(_as_rows(forecast(t), "forecast"), "forecast"))

    return tvp_fun


class ForecastMPC:
    """A do-mpc MPC as an instructmpc controller: ``act(x, forecast)`` sets the forecast and calls
    ``mpc.make_step(x)``.

    It sets ``mpc``'s ``tvp_fun`` (and, with ``branches``, its ``p_fun``); do this before
    ``mpc.setup()`` (with ``branches`` it must be: the tree's size is part of the NLP). It
    satisfies :class:`~instructmpc.loop.instructmpc.ScenarioController`, so
    ``im.InstructMPC(ForecastMPC(mpc, {"inflow": 0}), l2d, ...)`` runs the paper's loop with a
    do-mpc controller.

    Args:
        mpc: a configured ``do_mpc.controller.MPC`` (model, ``n_horizon``, ``t_step``, objective,
            bounds).
        columns: ``{tvp name: forecast column(s)}`` that get the forecast's mean (may be empty
            with ``branches``).
        beyond, extra: as in :func:`make_tvp_fun`.
        branches: a :class:`ScenarioBranches` declared in ``mpc``'s model: multi-stage MPC over
            the forecast's most probable scenarios.
        parameters: the model's other ``_p`` values (with ``branches``, see :meth:`ScenarioBranches.attach`).

    Attributes:
        horizon: ``n_horizon``, the steps whose dynamics use the forecast (the terminal entry is
            filled by ``beyond``); an L2D for it needs trajectories of ``k >= horizon``.
        forecast: the forecast of the last :meth:`act` (``None`` before).
        timings: seconds per :meth:`act`, split into ``"bridge"`` (filling the template) and
            ``"solve"`` (``make_step`` without the bridge), one value per call.
    """

    def __init__(
        self,
        mpc: Any,
        columns: Mapping[str, int | Sequence[int]],
        *,
        beyond: Beyond = "hold",
        extra: Callable[[float, Any], None] | None = None,
        branches: ScenarioBranches | None = None,
        parameters: Mapping[str, ArrayLike] | None = None,
    ) -> None:
        self.mpc = mpc
        self.horizon = int(mpc.settings.n_horizon)
        self.forecast: ForecastLike = None
        self.branches = branches
        self.timings: dict[str, list[float]] = {"bridge": [], "solve": []}
        template = mpc.get_tvp_template()
        self._template = template
        self._entries = _entry_names(template, "mpc")[0]
        self._layout = _TvpLayout(template, columns, beyond) if columns else None
        if self._layout is None and branches is None:
            raise InvalidArgumentError("columns", "map at least one tvp to a forecast column, or give branches")
        if extra is not None and not callable(extra):
            raise InvalidArgumentError("extra", f"expected a callable (t_now, template) or None, got {extra!r}")
        self._extra = extra
        if branches is not None:
            if not isinstance(branches, ScenarioBranches):
                raise InvalidArgumentError("branches", f"expected a ScenarioBranches, got {type(branches).__name__}")
            self._branch_layout = _TvpLayout(
                template,
                {
                    n: list(range(i * len(branches.columns), (i + 1) * len(branches.columns)))
                    for i, n in enumerate(branches.tvp_names)
                },
                "hold",
            )
            branches.attach(mpc, parameters)
        elif parameters is not None:
            raise InvalidArgumentError("parameters", "is only used with branches")
        self._bridge_seconds = 0.0
        mpc.set_tvp_fun(self._tvp_fun)

    def _tvp_fun(self, t_now: Any) -> Any:
        start = time.perf_counter()
        if self._extra is not None:
            self._extra(_seconds(t_now), self._template)
        if self._layout is not None:
            rows = _as_rows(self.forecast, "forecast")
            self._layout.write(self._template, self._layout.values(rows, "forecast"))
        if self.branches is not None:
            idx, vals = self.branches.values(self.forecast, self._entries)
            self.branches.last_branches = idx
            self._branch_layout.write(self._template, vals.reshape(self._entries, -1))
        self._bridge_seconds += time.perf_counter() - start
        return self._template

    def act(self, x: ArrayLike, forecast: ForecastLike) -> NDArray[np.float64]:
        """``u`` for state ``x`` under ``forecast``.

        Args:
            x: ``(n_x,)`` the current state.
            forecast: an :class:`~instructmpc.Forecast`, an ``(h, n)`` array (with ``columns`` only),
                or ``None`` (zero forecast).

        Returns:
            ``(n_u,)`` the first control of the MPC's plan.

        Raises:
            ShapeError: ``x`` of the wrong size, a forecast of the wrong shape (see
                :func:`fill_tvp_template`).
            NonFiniteError: NaN or infinity in ``x`` or the forecast.
            InvalidArgumentError: with ``branches``, a forecast that is not an ``im.Forecast``.
        """
        if self.branches is not None and forecast is not None and not isinstance(forecast, Forecast):
            raise InvalidArgumentError("forecast", "multi-stage branches need an im.Forecast (its scenarios)")
        if self._layout is not None:  # a bad forecast fails here, before do-mpc's step starts
            self._layout.values(_as_rows(forecast, "forecast"), "forecast")
        xa = np.asarray(x, dtype=np.float64).reshape(-1, 1)
        if xa.shape[0] != int(self.mpc.model.n_x):
            raise ShapeError("x", f"expected {int(self.mpc.model.n_x)} state value(s), got {xa.shape[0]}")
        bad = np.flatnonzero(~np.isfinite(xa))
        if bad.size:
            raise NonFiniteError("x", "the state holds NaN or infinity", int(bad[0]))
        self.forecast = forecast
        self._bridge_seconds = 0.0
        start = time.perf_counter()
        u = self.mpc.make_step(xa)
        total = time.perf_counter() - start
        self.timings["bridge"].append(self._bridge_seconds)
        self.timings["solve"].append(total - self._bridge_seconds)
        return np.asarray(u, dtype=np.float64).ravel()


# the multi-stage part lives in its own module (it imports this one's helpers)
from .do_mpc_branches import ScenarioBranches, select_branches  # noqa: E402
