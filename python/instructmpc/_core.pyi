"""Type stubs of the Rust extension ``instructmpc._core``."""

from collections.abc import Sequence
from typing import final

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "BatteryMpc",
    "BatteryPlan",
    "BatteryScenarioPlan",
    "LqMpc",
    "RolloutResult",
    "TheoryCore",
    "__version__",
    "solve_dare",
]

__version__: str

def solve_dare(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> NDArray[np.float64]:
    """Stabilizing solution P (n, n) of ``P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q``."""

@final
class RolloutResult:
    """One closed-loop episode."""

    @property
    def states(self) -> NDArray[np.float64]:
        """(T+1, n) states x_0..x_T."""
    @property
    def inputs(self) -> NDArray[np.float64]:
        """(T, m) inputs u_0..u_{T-1}."""
    @property
    def stage_costs(self) -> NDArray[np.float64]:
        """(T,) x_t'Qx_t + u_t'Ru_t."""
    @property
    def total_cost(self) -> float:
        """Sum of stage costs plus the terminal cost x_T'Px_T."""

@final
class LqMpc:
    """Closed-form unconstrained LQ MPC with terminal cost P (the DARE solution)."""

    def __new__(cls, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, horizon: int) -> LqMpc:
        """Solves the DARE and precomputes K, F, S, H and the gains G_j for horizon k >= 1."""
    @property
    def horizon(self) -> int: ...
    @property
    def state_dim(self) -> int: ...
    @property
    def input_dim(self) -> int: ...
    @property
    def A(self) -> NDArray[np.float64]: ...
    @property
    def B(self) -> NDArray[np.float64]: ...
    @property
    def Q(self) -> NDArray[np.float64]: ...
    @property
    def R(self) -> NDArray[np.float64]: ...
    @property
    def P(self) -> NDArray[np.float64]: ...
    @property
    def K(self) -> NDArray[np.float64]: ...
    @property
    def F(self) -> NDArray[np.float64]: ...
    @property
    def S(self) -> NDArray[np.float64]: ...
    @property
    def H(self) -> NDArray[np.float64]: ...
    @property
    def gains(self) -> NDArray[np.float64]:
        """(k, m, n) feed-forward gains G_j = S^{-1} B' (F')^j P."""
    def act(self, x: ArrayLike, w_hat: ArrayLike | None = None) -> NDArray[np.float64]:
        """Input (m,) at state x (n,) with predictions w_hat (h, n), 0 <= h <= k."""
    def rollout(self, x0: ArrayLike, w: ArrayLike, w_hat: ArrayLike) -> RolloutResult:
        """Closed loop from x0 (n,) under w (T, n) with predictions w_hat (T, k, n)."""
    def rollout_batch(
        self, x0: ArrayLike, w: ArrayLike, w_hat: ArrayLike, threads: int | None = None
    ) -> NDArray[np.float64]:
        """Total costs (E,) of E episodes: x0 (E, n), w (E, T, n), w_hat (E, T, k, n)."""
    def optimal_cost(self, x0: ArrayLike, w: ArrayLike) -> float:
        """Offline optimum J*: every future disturbance known."""
    def regret_terms(self, w: ArrayLike, w_hat: ArrayLike) -> NDArray[np.float64]:
        """(T,) cost-gap terms psi_t' H psi_t; they sum to rollout cost minus J*."""

@final
class BatteryPlan:
    """One plan of :class:`BatteryMpc` over its horizon h (see docs/energy.md)."""

    @property
    def u(self) -> NDArray[np.float64]:
        """(h,) grid-charging rates in [0, 1] (1 = max_power_kw)."""
    @property
    def soc(self) -> NDArray[np.float64]:
        """(h+1,) planned state of charge x_0..x_h in [0, 1]."""
    @property
    def grid_serve(self) -> NDArray[np.float64]:
        """(h,) load deficit served straight from the grid (SoC units), 0 <= g <= max(0, -w_hat)."""
    @property
    def spill(self) -> NDArray[np.float64]:
        """(h,) spilled surplus (SoC units), >= 0."""
    @property
    def cost(self) -> float:
        """The QP objective sum price (P_max dt u + E_cap g) + lambda e + rho u^2 at this plan."""
    @property
    def status(self) -> str:
        """'solved', 'almost_solved', 'fallback_shifted' or 'fallback_zero'."""
    @property
    def solver_status(self) -> str:
        """Clarabel's own status, e.g. 'Solved' or 'MaxIterations'."""
    @property
    def iterations(self) -> int: ...
    @property
    def is_fallback(self) -> bool:
        """True when the solver failed and the safe fallback plan was returned."""

@final
class BatteryMpc:
    """Constrained battery MPC: a QP built once in Clarabel, updated in place per solve (docs/energy.md).

    Units: capacity_kwh (kWh), max_power_kw (kW), dt_h (h), efficiency (-), spill_penalty
    (currency per unit of SoC spilled), regularization (currency, weight of u^2).
    """

    def __new__(
        cls,
        *,
        horizon: int,
        capacity_kwh: float,
        max_power_kw: float,
        dt_h: float | None = None,
        efficiency: float | None = None,
        spill_penalty: float | None = None,
        regularization: float | None = None,
        max_iter: int | None = None,
    ) -> BatteryMpc:
        """Defaults (None): dt_h 1.0, efficiency 0.95, spill_penalty 0.01, regularization 1e-3, max_iter 200."""
    @property
    def horizon(self) -> int: ...
    @property
    def capacity_kwh(self) -> float: ...
    @property
    def max_power_kw(self) -> float: ...
    @property
    def dt_h(self) -> float: ...
    @property
    def efficiency(self) -> float: ...
    @property
    def spill_penalty(self) -> float: ...
    @property
    def regularization(self) -> float: ...
    @property
    def max_iter(self) -> int: ...
    @property
    def kappa(self) -> float:
        """P_max dt / E_cap."""
    def reset(self) -> None:
        """Forget the previous plan (a failed solve then falls back to u = 0)."""
    def solve(self, soc: float, w_hat: ArrayLike, prices: ArrayLike) -> BatteryPlan:
        """Plan at SoC ``soc`` with predictions ``w_hat`` (h,) in SoC units and ``prices`` (h,) per kWh."""
    def solve_scenarios(
        self, soc: float, w_scen: ArrayLike, weights: ArrayLike, prices: ArrayLike
    ) -> BatteryScenarioPlan:
        """Two-stage plan over scenarios ``w_scen`` (S, h) with weights (S,) (normalised) and a
        shared first charging rate; minimises the expected objective. S = 1 equals ``solve``."""

@final
class BatteryScenarioPlan:
    """The plan of :meth:`BatteryMpc.solve_scenarios`: shared ``u0``, per-scenario recourse rows."""

    @property
    def u0(self) -> float:
        """Shared first grid-charging rate in [0, 1]: the decision to apply now."""
    @property
    def cost(self) -> float:
        """Expected objective ``weights @ scenario_costs``."""
    @property
    def weights(self) -> NDArray[np.float64]:
        """(S,) normalised weights (sum 1)."""
    @property
    def u(self) -> NDArray[np.float64]:
        """(S, h) per-scenario charging rates; column 0 is ``u0``."""
    @property
    def soc(self) -> NDArray[np.float64]:
        """(S, h+1) per-scenario planned SoC; column 0 is the measured SoC."""
    @property
    def grid_serve(self) -> NDArray[np.float64]:
        """(S, h) per-scenario grid-serve (SoC units)."""
    @property
    def spill(self) -> NDArray[np.float64]:
        """(S, h) per-scenario spill (SoC units)."""
    @property
    def scenario_costs(self) -> NDArray[np.float64]:
        """(S,) per-scenario objective J_s."""
    @property
    def status(self) -> str:
        """'solved', 'almost_solved', 'fallback_shifted' or 'fallback_zero'."""
    @property
    def solver_status(self) -> str:
        """Clarabel's own status."""
    @property
    def iterations(self) -> int: ...
    @property
    def is_fallback(self) -> bool:
        """True when the solver failed and the safe fallback plan was returned."""

# ---------------------------------------------------------------------------- theory mode
@final
class TheoryCore:
    """The theory-mode kernels (Theorem 1 / Corollary 1) over a closed-form LQ MPC.

    ``TheoryCore.from_mpc(mpc)`` shares an existing :class:`LqMpc` (one DARE solve);
    ``TheoryCore(A, B, Q, R, horizon)`` builds its own. The affine L2D is
    ``ŵ_{t+j|t} = Σ_i φ_{t,i} θ[i, j, :]`` with θ of shape (p, k, n).
    """

    def __new__(cls, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, horizon: int) -> TheoryCore:
        """Builds its own :class:`LqMpc` (DARE solve, gains); see ``from_mpc`` to share one."""
    @staticmethod
    def from_mpc(mpc: LqMpc) -> TheoryCore:
        """A core over ``mpc``'s gains (no second DARE solve); ``core.mpc is mpc``."""
    @property
    def mpc(self) -> LqMpc:
        """The controller whose gains this core uses."""
    @property
    def horizon(self) -> int: ...
    @property
    def state_dim(self) -> int: ...
    def disturbance_sums(self, w: ArrayLike) -> NDArray[np.float64]:
        """(T+1, n) ``v_t = Σ_{τ≥t} (F')^{τ−t} P w_τ`` for w (T, n); ``v_T = 0``."""
    def loss_grad(
        self, loss: str, w_window: ArrayLike, phi: ArrayLike, theta: ArrayLike
    ) -> tuple[float, NDArray[np.float64]]:
        """``(L(θ), ∇_θ L(θ))`` of one window: loss 'tailored' | 'mse' | 'mae', w_window (h, n)
        with 1 <= h <= k, phi (p,), theta (p, k, n); the gradient has shape (p, k, n)."""
    def online_batch(
        self,
        loss: str,
        w: ArrayLike,
        phi: ArrayLike,
        theta0: ArrayLike,
        radius: float,
        grad_bound: float,
        threads: int | None = None,
    ) -> dict[str, NDArray[np.float64]]:
        """Delayed projected OGD ``θ_{t+1} = Π(θ_t − η_t ∇L_{t−k+1}(θ_{t−k+1}))``,
        ``η_t = D/(G√(2(2k−1)(t+1)))``, D = 2 radius, G = grad_bound, on E episodes:
        w (E, T, n), phi (E, T, p), theta0 (p, k, n). Keys: 'w_hat' (E, T, k, n),
        'losses' (E, T), 'grad_norms' (E, T), 'theta_final' (E, p, k, n)."""
    def online_chained(
        self,
        loss: str,
        w: ArrayLike,
        phi: ArrayLike,
        episode_lengths: Sequence[int],
        theta0: ArrayLike,
        radius: float,
        grad_bound: float,
    ) -> dict[str, NDArray[np.float64]]:
        """Delayed projected OGD on episodes played one after another: w (S, n), phi (S, p),
        episode_lengths (ints >= 1 summing to S), theta0 (p, k, n). Windows are cut at each
        episode's end (``h_s = min(k, end_e − s)``), ``η_τ = D/(G√(2(2k−1)(τ+1)))`` in global
        τ. Keys: 'w_hat' (S, k, n), 'losses' (S,), 'grad_norms' (S,), 'theta_final' (p, k, n)."""
    def loss_grad_prediction(
        self, loss: str, w_window: ArrayLike, w_hat: ArrayLike
    ) -> tuple[float, NDArray[np.float64]]:
        """``(L, ∇_ŵ L)`` of one window with respect to the predictions: w_window and w_hat
        (h, n) with 1 <= h <= k; the gradient has shape (h, n)."""
    def tailored_loss_discrepancy(self, w: ArrayLike, phi_norms: ArrayLike) -> NDArray[np.float64]:
        """(T,) exact ``LD_t = ‖∇L_t − ∇ψ_t'Hψ_t‖`` of the tailored loss (θ-independent) for
        w (T, n) and phi_norms (T,) = ‖φ_t‖."""
