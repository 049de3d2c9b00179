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
    """Stabilizing solution P (n, n) of the discrete algebraic Riccati equation
    ``P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q``.

    Args:
        A: (n, n) state matrix.
        B: (n, m) input matrix.
        Q: (n, n) state weight, symmetric positive semidefinite.
        R: (m, m) input weight, symmetric positive definite.

    Returns:
        P, (n, n) float64, symmetric.

    Raises:
        ShapeError: a matrix of the wrong shape.
        NonFiniteError: NaN or inf in an input.
        NotPositiveDefiniteError: R not positive definite, or Q not positive semidefinite.
        NotStabilizableError: no stabilizing solution (attributes ``residual``, ``spectral_radius``).
    """

@final
class RolloutResult:
    """One closed-loop episode of :meth:`LqMpc.rollout`."""

    @property
    def states(self) -> NDArray[np.float64]:
        """(T+1, n) states x_0..x_T."""
    @property
    def inputs(self) -> NDArray[np.float64]:
        """(T, m) inputs u_0..u_{T-1}."""
    @property
    def stage_costs(self) -> NDArray[np.float64]:
        """(T,) stage costs x_t'Qx_t + u_t'Ru_t."""
    @property
    def total_cost(self) -> float:
        """Sum of the stage costs plus the terminal cost x_T'Px_T."""

@final
class LqMpc:
    """Closed-form unconstrained LQ MPC with terminal cost P (the DARE solution) for
    ``x+ = A x + B u + w`` with stage cost ``x'Qx + u'Ru``.

    ``LqMpc(A, B, Q, R, horizon)`` solves the DARE once and precomputes K, F, S, H and the
    feed-forward gains G_j; with predictions ŵ_{t..t+h-1|t} the input is
    ``u = -K x - sum_{j<h} G_j ŵ_j``.

    Args:
        A, B, Q, R: (n, n), (n, m), (n, n) PSD, (m, m) PD system and weights.
        horizon: prediction horizon k >= 1 (int).

    Raises:
        ShapeError, NonFiniteError, NotPositiveDefiniteError, NotStabilizableError: as solve_dare.
        InvalidHorizonError: horizon < 1. InvalidParameterError: horizon not an int.
    """

    def __new__(cls, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, horizon: int) -> LqMpc: ...
    @property
    def horizon(self) -> int:
        """Prediction horizon k (steps)."""
    @property
    def state_dim(self) -> int:
        """State dimension n."""
    @property
    def input_dim(self) -> int:
        """Input dimension m."""
    @property
    def A(self) -> NDArray[np.float64]:
        """(n, n) state matrix A (a copy)."""
    @property
    def B(self) -> NDArray[np.float64]:
        """(n, m) input matrix B (a copy)."""
    @property
    def Q(self) -> NDArray[np.float64]:
        """(n, n) state weight Q, symmetrised (a copy)."""
    @property
    def R(self) -> NDArray[np.float64]:
        """(m, m) input weight R, symmetrised (a copy)."""
    @property
    def P(self) -> NDArray[np.float64]:
        """(n, n) stabilizing DARE solution P, the terminal cost."""
    @property
    def K(self) -> NDArray[np.float64]:
        """(m, n) feedback gain K = S^{-1} B'PA."""
    @property
    def F(self) -> NDArray[np.float64]:
        """(n, n) closed-loop matrix F = A - BK."""
    @property
    def S(self) -> NDArray[np.float64]:
        """(m, m) S = R + B'PB."""
    @property
    def H(self) -> NDArray[np.float64]:
        """(n, n) H = B S^{-1} B', the weight of the cost-gap terms."""
    @property
    def gains(self) -> NDArray[np.float64]:
        """(k, m, n) feed-forward gains G_j = S^{-1} B' (F')^j P."""
    def act(self, x: ArrayLike, w_hat: ArrayLike | None = None) -> NDArray[np.float64]:
        """The MPC input at state ``x`` with predictions ``w_hat``.

        Args:
            x: (n,) current state.
            w_hat: (h, n) predictions ŵ_{t..t+h-1|t} with 0 <= h <= k, or None (h = 0).

        Returns:
            u, (m,) float64: ``-K x - sum_{j<h} G_j w_hat[j]``.

        Raises:
            ShapeError: x not (n,), w_hat not (h, n) or h > k.
            NonFiniteError: NaN or inf in x or w_hat. NumericalOverflowError: u overflowed.
        """
    def rollout(self, x0: ArrayLike, w: ArrayLike, w_hat: ArrayLike) -> RolloutResult:
        """One closed-loop episode ``x_{t+1} = A x_t + B u_t + w_t`` under this MPC.

        Args:
            x0: (n,) initial state.
            w: (T, n) true disturbances w_0..w_{T-1}.
            w_hat: (T, k, n) predictions, ``w_hat[t, j] = ŵ_{t+j|t}``; entries with t + j > T - 1
                are ignored (the horizon is cut at the episode's end).

        Returns:
            RolloutResult with states (T+1, n), inputs (T, m), stage_costs (T,) and total_cost
            (stage costs plus the terminal x_T'Px_T).

        Raises:
            ShapeError: shapes that do not match (n, k, T). NonFiniteError: NaN or inf in an
            input. NumericalOverflowError: the trajectory overflowed.
        """
    def rollout_batch(
        self, x0: ArrayLike, w: ArrayLike, w_hat: ArrayLike, threads: int | None = None
    ) -> NDArray[np.float64]:
        """Total costs of E independent episodes, run in parallel with the GIL released.

        Args:
            x0: (E, n) initial states.
            w: (E, T, n) true disturbances.
            w_hat: (E, T, k, n) predictions (as in ``rollout``).
            threads: worker threads, 1..=1024, or None for the global pool.

        Returns:
            (E,) float64 total costs, equal to ``rollout(...).total_cost`` of each episode.

        Raises:
            ShapeError, NonFiniteError, NumericalOverflowError: as ``rollout``.
            InvalidParameterError: threads out of range or not an int.
        """
    def optimal_cost(self, x0: ArrayLike, w: ArrayLike) -> float:
        """Offline optimum J*: the cost of the same law with every future disturbance known.

        Args:
            x0: (n,) initial state.
            w: (T, n) disturbances.

        Returns:
            J* (float), a lower bound on the total cost of any causal controller.

        Raises:
            ShapeError, NonFiniteError, NumericalOverflowError: as ``rollout``.
        """
    def regret_terms(self, w: ArrayLike, w_hat: ArrayLike) -> NDArray[np.float64]:
        """Cost-gap terms ψ_t'Hψ_t of the identity ``J(π) - J* = sum_t ψ_t'Hψ_t``.

        Args:
            w: (T, n) true disturbances.
            w_hat: (T, k, n) predictions (as in ``rollout``).

        Returns:
            (T,) float64 terms; their sum is ``rollout(x0, w, w_hat).total_cost - optimal_cost(x0, w)``
            for any x0.

        Raises:
            ShapeError, NonFiniteError, NumericalOverflowError: as ``rollout``.
        """

@final
class BatteryPlan:
    """One plan of :class:`BatteryMpc` over its horizon h (see docs/energy.md)."""

    @property
    def u(self) -> NDArray[np.float64]:
        """(h,) grid-charging rates in [0, 1] (1 = max_power_kw)."""
    @property
    def soc(self) -> NDArray[np.float64]:
        """(h+1,) planned state of charge x_0..x_h in [0, 1] (x_0 the measured one)."""
    @property
    def grid_serve(self) -> NDArray[np.float64]:
        """(h,) load deficit served straight from the grid (SoC units), 0 <= g <= max(0, -w_hat)."""
    @property
    def spill(self) -> NDArray[np.float64]:
        """(h,) spilled surplus (SoC units), >= 0."""
    @property
    def cost(self) -> float:
        """The QP objective Σ price (P_max dt u + E_cap g) + λ e + ρ u² at this plan (currency)."""
    @property
    def status(self) -> str:
        """'solved', 'almost_solved', 'fallback_shifted' or 'fallback_zero'."""
    @property
    def solver_status(self) -> str:
        """Clarabel's own status, e.g. 'Solved' or 'MaxIterations'."""
    @property
    def iterations(self) -> int:
        """Interior-point iterations of this solve."""
    @property
    def is_fallback(self) -> bool:
        """True when the solver failed and the safe fallback plan was returned."""

@final
class BatteryMpc:
    """Constrained battery MPC solved with Clarabel (formulation, units, defaults: docs/energy.md).

    ``BatteryMpc(*, horizon, capacity_kwh, max_power_kw, dt_h=None, efficiency=None,
    spill_penalty=None, regularization=None, max_iter=None)``; None takes the default
    (dt_h 1.0 h, efficiency 0.95, spill_penalty 0.01, regularization 1e-3, max_iter 200).
    The QP is built once and updated in place per solve.

    Args:
        horizon: h >= 1 steps. capacity_kwh: E_cap > 0 (kWh). max_power_kw: P_max > 0 (kW),
            the grid-charging power at u = 1. dt_h: Δt > 0 (h). efficiency: η in (0, 1].
        spill_penalty: λ >= 0 (currency per SoC unit). regularization: ρ > 0 (currency, on u²).
        max_iter: Clarabel's iteration limit, 1..=100000.

    Raises:
        InvalidHorizonError: horizon < 1. InvalidParameterError: any other value out of range,
        or an argument of the wrong type (bools are rejected).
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
    ) -> BatteryMpc: ...
    @property
    def horizon(self) -> int:
        """Prediction horizon h (steps)."""
    @property
    def capacity_kwh(self) -> float:
        """Usable capacity E_cap (kWh)."""
    @property
    def max_power_kw(self) -> float:
        """Grid-charging power P_max at u = 1 (kW)."""
    @property
    def dt_h(self) -> float:
        """Step length Δt (h)."""
    @property
    def efficiency(self) -> float:
        """Constant charging efficiency η the controller assumes."""
    @property
    def spill_penalty(self) -> float:
        """Spill penalty λ (currency per SoC unit)."""
    @property
    def regularization(self) -> float:
        """Regularization ρ on u² (currency)."""
    @property
    def max_iter(self) -> int:
        """Clarabel's iteration limit."""
    @property
    def kappa(self) -> float:
        """κ = P_max Δt / E_cap: SoC added by one step at u = 1 before losses."""
    def reset(self) -> None:
        """Forgets the previous plan (start of an episode): a failed solve then falls back to
        u = 0 instead of the shifted previous plan.
        """
    def solve(self, soc: float, w_hat: ArrayLike, prices: ArrayLike) -> BatteryPlan:
        """Plans over the horizon from the measured SoC with one prediction.

        Args:
            soc: measured state of charge x_0 in [0, 1].
            w_hat: (h,) predicted net disturbance ŵ (PV minus load, SoC units).
            prices: (h,) energy prices (currency per kWh).

        Returns:
            BatteryPlan (u, soc, grid_serve, spill, cost, status, ...); never NaN: a solver
            failure gives the safe fallback plan (``is_fallback``), not an exception.

        Raises:
            InvalidParameterError: soc outside [0, 1] or NaN. ShapeError: w_hat or prices not
            (h,). NonFiniteError: NaN or inf in w_hat or prices. NumericalOverflowError: the
            objective overflowed (finite inputs of absurd magnitude, e.g. prices ~1e300).
        """
    def solve_scenarios(
        self, soc: float, w_scen: ArrayLike, weights: ArrayLike, prices: ArrayLike
    ) -> BatteryScenarioPlan:
        """Two-stage scenario plan: minimises the expected objective Σ_s p_s J_s over S scenarios
        with one shared first charging decision u_0 (grid-serve, spill and later charging are
        per-scenario recourse). With S = 1 it equals ``solve``.

        Args:
            soc: measured state of charge x_0 in [0, 1].
            w_scen: (S, h) scenario net disturbances (PV minus load, SoC units), S >= 1.
            weights: (S,) scenario weights >= 0 with a positive sum; normalised to sum 1.
                Scenarios of weight 0 do not enter the QP (their rows follow the expected plan).
            prices: (h,) energy prices (currency per kWh).

        Returns:
            BatteryScenarioPlan (u0, cost = expected objective, per-scenario u/soc/grid_serve/
            spill/scenario_costs, weights, status, ...); a solver failure gives the safe fallback
            (``is_fallback``), never NaN.

        Raises:
            InvalidParameterError: soc outside [0, 1]; a negative weight; weights summing to 0.
            ShapeError: w_scen not (S, h) or S = 0; weights not (S,); prices not (h,).
            NonFiniteError: NaN or inf in w_scen, weights or prices. NumericalOverflowError: the
            objective overflowed (as for ``solve``).
        """

@final
class BatteryScenarioPlan:
    """The plan of :meth:`BatteryMpc.solve_scenarios`: one shared first charging rate ``u0`` and a
    recourse plan per scenario (rows follow the order of ``w_scen``).
    """

    @property
    def u0(self) -> float:
        """The shared first grid-charging rate u_0 in [0, 1]: the decision to apply now."""
    @property
    def cost(self) -> float:
        """The expected objective Σ_s p_s J_s (currency), p the normalised weights."""
    @property
    def weights(self) -> NDArray[np.float64]:
        """(S,) the normalised weights p (sum 1)."""
    @property
    def u(self) -> NDArray[np.float64]:
        """(S, h) per-scenario charging rates in [0, 1]; column 0 is u0 in every row."""
    @property
    def soc(self) -> NDArray[np.float64]:
        """(S, h+1) per-scenario planned SoC in [0, 1]; column 0 is the measured SoC."""
    @property
    def grid_serve(self) -> NDArray[np.float64]:
        """(S, h) per-scenario grid-serve (SoC units), 0 <= g <= max(0, -w_scen)."""
    @property
    def spill(self) -> NDArray[np.float64]:
        """(S, h) per-scenario spill (SoC units), >= 0."""
    @property
    def scenario_costs(self) -> NDArray[np.float64]:
        """(S,) per-scenario objective J_s (currency); ``cost == weights @ scenario_costs``."""
    @property
    def status(self) -> str:
        """'solved', 'almost_solved', 'fallback_shifted' or 'fallback_zero'."""
    @property
    def solver_status(self) -> str:
        """Clarabel's own status, e.g. 'Solved' or 'MaxIterations'."""
    @property
    def iterations(self) -> int:
        """Interior-point iterations of this solve."""
    @property
    def is_fallback(self) -> bool:
        """True when the solver failed and the safe fallback plan was returned."""

# ---------------------------------------------------------------------------- theory mode
@final
class TheoryCore:
    """The theory-mode kernels (Theorem 1 / Corollary 1) over a closed-form LQ MPC.

    ``TheoryCore.from_mpc(mpc)`` shares an existing :class:`LqMpc` (no second DARE solve);
    ``TheoryCore(A, B, Q, R, horizon)`` builds its own (same arguments and errors as ``LqMpc``).
    The affine L2D is ``ŵ_{t+j|t} = Σ_i φ_{t,i} θ[i, j, :]`` with θ of shape (p, k, n).
    """

    def __new__(cls, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, horizon: int) -> TheoryCore: ...
    @staticmethod
    def from_mpc(mpc: LqMpc) -> TheoryCore:
        """A ``TheoryCore`` over an existing controller, sharing its DARE solution and gains.

        Args:
            mpc: an :class:`LqMpc`; ``core.mpc is mpc`` afterwards.

        Raises:
            TypeError: mpc is not an ``LqMpc``.
        """
    @property
    def mpc(self) -> LqMpc:
        """The :class:`LqMpc` whose gains this core uses (the same object every time)."""
    @property
    def horizon(self) -> int:
        """Prediction horizon k (steps)."""
    @property
    def state_dim(self) -> int:
        """State dimension n."""
    def disturbance_sums(self, w: ArrayLike) -> NDArray[np.float64]:
        """Discounted disturbance sums ``v_t = Σ_{τ≥t} (F')^{τ−t} P w_τ`` for t = 0..T.

        Args:
            w: (T, n) disturbances.

        Returns:
            (T+1, n) float64, ``v_T = 0``.

        Raises:
            ShapeError: w not (T, n). NonFiniteError: NaN or inf in w.
        """
    def loss_grad(
        self, loss: str, w_window: ArrayLike, phi: ArrayLike, theta: ArrayLike
    ) -> tuple[float, NDArray[np.float64]]:
        """Loss and gradient ``(L(θ), ∇_θ L(θ))`` of one revealed window.

        Args:
            loss: "tailored" (ψ̂'Hψ̂, Corollary 1), "mse" or "mae".
            w_window: (h, n) revealed disturbances, 1 <= h <= k.
            phi: (p,) context features.
            theta: (p, k, n) parameters of the affine L2D.

        Returns:
            (loss value, gradient of shape (p, k, n)).

        Raises:
            ShapeError: shapes that do not match. NonFiniteError: NaN or inf in an input.
            InvalidParameterError: unknown loss name.
        """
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
        """Delayed projected online gradient descent on E episodes (Theorem 1's update)
        ``θ_{t+1} = Π(θ_t − η_t ∇L_{t−k+1}(θ_{t−k+1}))``, ``η_t = D/(G√(2(2k−1)(t+1)))``.

        Args:
            loss: "tailored", "mse" or "mae".
            w: (E, T, n) disturbances.
            phi: (E, T, p) context features.
            theta0: (p, k, n) start, inside the Frobenius ball of ``radius`` (D = 2 radius).
            radius: ball radius (> 0). grad_bound: G (> 0), the gradient-norm bound.
            threads: worker threads, 1..=1024, or None for the global pool.

        Returns:
            dict with 'w_hat' (E, T, k, n), 'losses' (E, T), 'grad_norms' (E, T),
            'theta_final' (E, p, k, n).

        Raises:
            ShapeError, NonFiniteError: bad arrays. InvalidParameterError: bad loss, radius,
            grad_bound, threads, or theta0 outside the ball.
        """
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
        """Delayed projected online gradient descent on episodes played one after another
        (Theorem 1 on the chain, global time τ = 0..S−1 with S = Σ episode_lengths).

        Episode e covers global steps ``[start_e, end_e)``; the window of step s is cut at its
        episode's end, ``h_s = min(k, end_e − s)`` (predictions beyond are zero, the loss and
        gradient use the h_s revealed rows). After ``w_τ`` is revealed,
        ``θ_{τ+1} = Π(θ_τ − η_τ ∇L_{τ−k+1}(θ_{τ−k+1}))`` with
        ``η_τ = D/(G√(2(2k−1)(τ+1)))`` in GLOBAL τ (no restart at an episode start). With one
        episode this equals ``online_batch`` on that episode exactly.

        Args:
            loss: "tailored", "mse" or "mae".
            w: (S, n) disturbances of all episodes, concatenated in play order.
            phi: (S, p) context features, same order.
            episode_lengths: sequence of ints >= 1 summing to S.
            theta0: (p, k, n) start, inside the Frobenius ball of ``radius`` (D = 2 radius).
            radius: ball radius (> 0). grad_bound: G (> 0), the gradient-norm bound.

        Returns:
            dict with 'w_hat' (S, k, n), 'losses' (S,), 'grad_norms' (S,),
            'theta_final' (p, k, n); the last k − 1 losses of the chain are never applied.

        Raises:
            ShapeError, NonFiniteError: bad arrays; ShapeError on episode_lengths when they do
            not sum to S. InvalidParameterError: bad loss, radius, grad_bound, theta0 outside the
            ball, an empty list, a non-integer or a length < 1 in episode_lengths.
        """
    def loss_grad_prediction(
        self, loss: str, w_window: ArrayLike, w_hat: ArrayLike
    ) -> tuple[float, NDArray[np.float64]]:
        """Loss and gradient ``(L, ∇_ŵ L)`` of one window with respect to explicit predictions.

        Args:
            loss: "tailored" (ψ̂'Hψ̂), "mse" or "mae".
            w_window: (h, n) revealed disturbances, 1 <= h <= k.
            w_hat: (h, n) the predictions of those steps.

        Returns:
            (loss value, gradient of shape (h, n)); for ``ŵ = Θ φ`` the θ-gradient is
            ``φ ⊗ ∇_ŵ L``.

        Raises:
            ShapeError: shapes that do not match. NonFiniteError: NaN or inf in an input.
            InvalidParameterError: unknown loss name.
        """
    def tailored_loss_discrepancy(self, w: ArrayLike, phi_norms: ArrayLike) -> NDArray[np.float64]:
        """Exact per-step loss discrepancy of the tailored loss, ``LD_t = ‖∇L_t − ∇ψ_t'Hψ_t‖``
        (θ-independent).

        Args:
            w: (T, n) disturbances.
            phi_norms: (T,) feature norms ‖φ_t‖.

        Returns:
            (T,) float64.

        Raises:
            ShapeError: shapes that do not match. NonFiniteError: NaN or inf in an input.
        """
