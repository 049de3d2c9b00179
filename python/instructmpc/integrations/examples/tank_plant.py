"""The tank example's plant: a gravity-drained tank, as a do-mpc model, MPC and simulator.

One state, the level ``h`` (m); one input, the pump's inflow ``q`` (m³/min, ``0 ≤ q ≤``
:data:`Q_MAX`); the disturbance ``d`` (m³/min, positive into the tank) is a tvp. The outlet drains
by Torricelli's law, so the plant is nonlinear::

    AREA · dh/dt = q + d - OUTLET · sqrt(h)

At the setpoint :data:`H_REF` = 1 m the outlet passes 1 m³/min, so the pump can hold back at most
1 m³/min of a surge (by stopping) and make up at most ``Q_MAX - 1`` = 1 m³/min of a draw: the
events of :mod:`.tank_events` (+1.3..1.9 and -1.1..-1.5 m³/min) exceed both, and only a controller
that knows they are coming can lower (or raise) the level beforehand. The MPC's cost, also the
closed-loop cost of the example, is ``Σ_k (h_k - H_REF)² + RTERM Σ_k (q_k - q_{k-1})²``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..do_mpc import ScenarioBranches, import_do_mpc

__all__ = [
    "AREA",
    "DT",
    "H_MIN",
    "H_REF",
    "OUTLET",
    "Q_MAX",
    "RTERM",
    "TankSimulator",
    "closed_loop_cost",
    "tank_model",
    "tank_mpc",
]

AREA = 2.0  # m², tank cross-section
OUTLET = 1.0  # m^2.5/min, outlet coefficient: outflow = OUTLET sqrt(h) m³/min
H_REF = 1.0  # m, level setpoint
H_MIN = 0.05  # m, lower level bound of the MPC (keeps sqrt(h) smooth)
Q_MAX = 2.0  # m³/min, pump capacity
Q_EQ = OUTLET * np.sqrt(H_REF)  # m³/min, the pump's flow at the setpoint with no disturbance
RTERM = 0.1  # (m / (m³/min))², weight of the pump's moves
DT = 1.0  # min, control step


def tank_model(branches: ScenarioBranches | None = None) -> Any:
    """The tank as a continuous do-mpc model (set up).

    Args:
        branches: ``None``: the disturbance is the tvp ``inflow`` (scalar, m³/min). A
            :class:`~instructmpc.integrations.do_mpc.ScenarioBranches` over one column: the
            disturbance is its branch expression (multi-stage MPC).
    """
    do_mpc = import_do_mpc()
    import casadi

    model = do_mpc.model.Model("continuous")
    h = model.set_variable("_x", "h")
    q = model.set_variable("_u", "q")
    d = model.set_variable("_tvp", "inflow") if branches is None else branches.declare(model)
    # fmax: CasADi evaluates the rhs at collocation points that may dip below 0 while iterating
    model.set_rhs("h", (q + d - OUTLET * casadi.sqrt(casadi.fmax(h, 1e-4))) / AREA)
    model.setup()
    return model


def tank_mpc(model: Any, *, n_horizon: int = 10, n_robust: int = 0) -> Any:
    """A do-mpc MPC of the tank (configured, not set up: the forecast's ``tvp_fun`` comes first).

    Orthogonal collocation (do-mpc's default, Radau degree 2, one element per step), IPOPT
    silenced.
    """
    do_mpc = import_do_mpc()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = n_horizon
    mpc.settings.n_robust = n_robust
    mpc.settings.t_step = DT
    mpc.settings.store_full_solution = True
    mpc.settings.supress_ipopt_output()
    h = model.x["h"]
    mpc.set_objective(lterm=(h - H_REF) ** 2, mterm=(h - H_REF) ** 2)
    mpc.set_rterm(q=RTERM)
    mpc.bounds["lower", "_u", "q"] = 0.0
    mpc.bounds["upper", "_u", "q"] = Q_MAX
    mpc.bounds["lower", "_x", "h"] = H_MIN
    return mpc


class TankSimulator:
    """The true tank (do-mpc's simulator, CVODES) driven by the true inflow.

    Args:
        h0: initial level (m).
    """

    def __init__(self, h0: float = H_REF) -> None:
        do_mpc = import_do_mpc()
        self.sim = do_mpc.simulator.Simulator(tank_model())
        self.sim.set_param(t_step=DT)
        self._tvp = self.sim.get_tvp_template()
        self._inflow = 0.0
        self.sim.set_tvp_fun(self._tvp_fun)
        self.sim.setup()
        self.sim.x0 = np.array([[h0]])

    def _tvp_fun(self, t_now: float) -> Any:
        self._tvp["inflow"] = self._inflow
        return self._tvp

    def step(self, q: float, inflow: float) -> float:
        """Level (m) after one step of pump flow ``q`` and disturbance ``inflow`` (m³/min)."""
        self._inflow = float(inflow)
        return float(self.sim.make_step(np.array([[q]]))[0, 0])


def closed_loop_cost(levels: NDArray[np.float64], flows: NDArray[np.float64], q0: float = Q_EQ) -> float:
    """The MPC's cost on the realised trajectory: ``Σ_t (h_{t+1} - H_REF)² + RTERM Σ_t (q_t -
    q_{t-1})²`` with ``levels (T,)`` the levels after each step and ``flows (T,)`` the pump
    flows (``q_{-1} = q0``)."""
    moves = np.diff(np.concatenate([[q0], flows]))
    return float(np.sum((levels - H_REF) ** 2) + RTERM * np.sum(moves**2))
