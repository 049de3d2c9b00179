"""Type stubs of the Rust extension ``instructmpc._core``."""

from typing import Optional

import numpy as np
from numpy.typing import ArrayLike, NDArray

__version__: str

def solve_dare(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> NDArray[np.float64]:
    """Stabilizing solution P (n, n) of ``P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q``."""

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

class LqMpc:
    """Closed-form unconstrained LQ MPC with terminal cost P (the DARE solution)."""

    def __init__(self, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, horizon: int) -> None: ...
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
    def act(self, x: ArrayLike, w_hat: Optional[ArrayLike] = None) -> NDArray[np.float64]:
        """Input (m,) at state x (n,) with predictions w_hat (h, n), 0 <= h <= k."""
    def rollout(self, x0: ArrayLike, w: ArrayLike, w_hat: ArrayLike) -> RolloutResult:
        """Closed loop from x0 (n,) under w (T, n) with predictions w_hat (T, k, n)."""
    def rollout_batch(self, x0: ArrayLike, w: ArrayLike, w_hat: ArrayLike, threads: Optional[int] = None) -> NDArray[np.float64]:
        """Total costs (E,) of E episodes: x0 (E, n), w (E, T, n), w_hat (E, T, k, n)."""
    def optimal_cost(self, x0: ArrayLike, w: ArrayLike) -> float:
        """Offline optimum J*: every future disturbance known."""
    def regret_terms(self, w: ArrayLike, w_hat: ArrayLike) -> NDArray[np.float64]:
        """(T,) cost-gap terms psi_t' H psi_t; they sum to rollout cost minus J*."""
