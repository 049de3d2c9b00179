//! Bindings of the LQ part: `solve_dare`, `LqMpc`, `RolloutResult`.
#![allow(non_snake_case)]

use std::sync::Arc;

use crate::LqMpc;
use numpy::{PyArray1, PyArray2, PyArray3};
use pyo3::prelude::*;

use super::convert::{arr3, detached, dmatrix, int_arg, mat2, matrix, threads_arg, vec1, Input};

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(solve_dare, m)?)?;
    m.add_class::<PyLqMpc>()?;
    m.add_class::<RolloutResult>()?;
    Ok(())
}

/// Stabilizing solution P (n, n) of the discrete algebraic Riccati equation
/// ``P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q``.
///
/// Args:
///     A: (n, n) state matrix.
///     B: (n, m) input matrix.
///     Q: (n, n) state weight, symmetric positive semidefinite.
///     R: (m, m) input weight, symmetric positive definite.
///
/// Returns:
///     P, (n, n) float64, symmetric.
///
/// Raises:
///     ShapeError: a matrix of the wrong shape.
///     NonFiniteError: NaN or inf in an input.
///     NotPositiveDefiniteError: R not positive definite, or Q not positive semidefinite.
///     NotStabilizableError: no stabilizing solution (attributes ``residual``, ``spectral_radius``).
#[pyfunction]
fn solve_dare<'py>(
    py: Python<'py>,
    A: &Bound<'py, PyAny>,
    B: &Bound<'py, PyAny>,
    Q: &Bound<'py, PyAny>,
    R: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (a, b, q, r) = (matrix(A, "A")?, matrix(B, "B")?, matrix(Q, "Q")?, matrix(R, "R")?);
    let p = detached(py, || crate::solve_dare(&a, &b, &q, &r))?;
    Ok(dmatrix(py, &p))
}

/// One closed-loop episode of :meth:`LqMpc.rollout`.
#[pyclass(name = "RolloutResult", module = "instructmpc._core", frozen)]
pub struct RolloutResult {
    /// (T+1, n) states x_0..x_T.
    #[pyo3(get)]
    states: Py<PyArray2<f64>>,
    /// (T, m) inputs u_0..u_{T-1}.
    #[pyo3(get)]
    inputs: Py<PyArray2<f64>>,
    /// (T,) stage costs x_t'Qx_t + u_t'Ru_t.
    #[pyo3(get)]
    stage_costs: Py<PyArray1<f64>>,
    /// Sum of the stage costs plus the terminal cost x_T'Px_T.
    #[pyo3(get)]
    total_cost: f64,
}

#[pymethods]
impl RolloutResult {
    fn __repr__(&self) -> String {
        format!("RolloutResult(total_cost={})", self.total_cost)
    }
}

/// Closed-form unconstrained LQ MPC with terminal cost P (the DARE solution) for
/// ``x+ = A x + B u + w`` with stage cost ``x'Qx + u'Ru``.
///
/// ``LqMpc(A, B, Q, R, horizon)`` solves the DARE once and precomputes K, F, S, H and the
/// feed-forward gains G_j; with predictions ŵ_{t..t+h-1|t} the input is
/// ``u = -K x - sum_{j<h} G_j ŵ_j``.
///
/// Args:
///     A, B, Q, R: (n, n), (n, m), (n, n) PSD, (m, m) PD system and weights.
///     horizon: prediction horizon k >= 1 (int).
///
/// Raises:
///     ShapeError, NonFiniteError, NotPositiveDefiniteError, NotStabilizableError: as solve_dare.
///     InvalidHorizonError: horizon < 1. InvalidParameterError: horizon not an int.
#[pyclass(name = "LqMpc", module = "instructmpc._core", frozen)]
pub struct PyLqMpc {
    /// Shared with every `TheoryCore` built from this controller (no second DARE solve).
    pub(super) inner: Arc<LqMpc>,
}

impl PyLqMpc {
    fn n(&self) -> usize {
        self.inner.n()
    }
    /// Reads `w` (T, n).
    fn w_input<'py>(&self, w: &Bound<'py, PyAny>) -> PyResult<Input<'py>> {
        let w = Input::new(w, "w", 2)?;
        w.expect("w", &[(None, "T"), (Some(self.n()), "state dimension n")])?;
        Ok(w)
    }
    /// Reads `w_hat` (T, k, n) for a T-step episode.
    fn w_hat_input<'py>(&self, w_hat: &Bound<'py, PyAny>, steps: usize) -> PyResult<Input<'py>> {
        let wh = Input::new(w_hat, "w_hat", 3)?;
        wh.expect(
            "w_hat",
            &[
                (Some(steps), "T, the length of w"),
                (Some(self.inner.horizon()), "the horizon k"),
                (Some(self.n()), "state dimension n"),
            ],
        )?;
        Ok(wh)
    }
}

#[pymethods]
impl PyLqMpc {
    #[new]
    fn new(
        py: Python<'_>,
        A: &Bound<'_, PyAny>,
        B: &Bound<'_, PyAny>,
        Q: &Bound<'_, PyAny>,
        R: &Bound<'_, PyAny>,
        horizon: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let horizon = int_arg(horizon, "horizon")?;
        let (a, b, q, r) = (matrix(A, "A")?, matrix(B, "B")?, matrix(Q, "Q")?, matrix(R, "R")?);
        let inner = detached(py, move || LqMpc::new(a, b, q, r, horizon))?;
        Ok(PyLqMpc { inner: Arc::new(inner) })
    }

    /// Prediction horizon k (steps).
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    /// State dimension n.
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.n()
    }
    /// Input dimension m.
    #[getter]
    fn input_dim(&self) -> usize {
        self.inner.m()
    }
    /// (n, n) state matrix A (a copy).
    #[getter]
    fn A<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.a)
    }
    /// (n, m) input matrix B (a copy).
    #[getter]
    fn B<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.b)
    }
    /// (n, n) state weight Q, symmetrised (a copy).
    #[getter]
    fn Q<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.q)
    }
    /// (m, m) input weight R, symmetrised (a copy).
    #[getter]
    fn R<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.r)
    }
    /// (n, n) stabilizing DARE solution P, the terminal cost.
    #[getter]
    fn P<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.p)
    }
    /// (m, n) feedback gain K = S^{-1} B'PA.
    #[getter]
    fn K<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.k)
    }
    /// (n, n) closed-loop matrix F = A - BK.
    #[getter]
    fn F<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.f)
    }
    /// (m, m) S = R + B'PB.
    #[getter]
    fn S<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.s)
    }
    /// (n, n) H = B S^{-1} B', the weight of the cost-gap terms.
    #[getter]
    fn H<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.h)
    }
    /// (k, m, n) feed-forward gains G_j = S^{-1} B' (F')^j P.
    #[getter]
    fn gains<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        let (k, m, n) = (self.inner.horizon(), self.inner.m(), self.inner.n());
        let data: Vec<f64> = (0..k).flat_map(|j| self.inner.gain(j)).collect();
        arr3(py, data, k, m, n)
    }

    /// The MPC input at state ``x`` with predictions ``w_hat``.
    ///
    /// Args:
    ///     x: (n,) current state.
    ///     w_hat: (h, n) predictions ŵ_{t..t+h-1|t} with 0 <= h <= k, or None (h = 0).
    ///
    /// Returns:
    ///     u, (m,) float64: ``-K x - sum_{j<h} G_j w_hat[j]``.
    ///
    /// Raises:
    ///     ShapeError: x not (n,), w_hat not (h, n) or h > k.
    ///     NonFiniteError: NaN or inf in x or w_hat. NumericalOverflowError: u overflowed.
    #[pyo3(signature = (x, w_hat=None))]
    fn act<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        w_hat: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let n = self.n();
        let x = Input::new(x, "x", 1)?;
        x.expect("x", &[(Some(n), "state dimension n")])?;
        let xd = x.data();
        let u = match w_hat {
            None => detached(py, || self.inner.act(&xd, &[], 0))?,
            Some(w_hat) => {
                let wh = Input::new(w_hat, "w_hat", 2)?;
                wh.expect("w_hat", &[(None, "h <= k"), (Some(n), "state dimension n")])?;
                let h = wh.shape[0];
                let whd = wh.data();
                detached(py, || self.inner.act(&xd, &whd, h))?
            }
        };
        Ok(vec1(py, u))
    }

    /// One closed-loop episode ``x_{t+1} = A x_t + B u_t + w_t`` under this MPC.
    ///
    /// Args:
    ///     x0: (n,) initial state.
    ///     w: (T, n) true disturbances w_0..w_{T-1}.
    ///     w_hat: (T, k, n) predictions, ``w_hat[t, j] = ŵ_{t+j|t}``; entries with t + j > T - 1
    ///         are ignored (the horizon is cut at the episode's end).
    ///
    /// Returns:
    ///     RolloutResult with states (T+1, n), inputs (T, m), stage_costs (T,) and total_cost
    ///     (stage costs plus the terminal x_T'Px_T).
    ///
    /// Raises:
    ///     ShapeError: shapes that do not match (n, k, T). NonFiniteError: NaN or inf in an
    ///     input. NumericalOverflowError: the trajectory overflowed.
    fn rollout<'py>(
        &self,
        py: Python<'py>,
        x0: &Bound<'py, PyAny>,
        w: &Bound<'py, PyAny>,
        w_hat: &Bound<'py, PyAny>,
    ) -> PyResult<RolloutResult> {
        let (n, m) = (self.n(), self.inner.m());
        let x0 = Input::new(x0, "x0", 1)?;
        x0.expect("x0", &[(Some(n), "state dimension n")])?;
        let w = self.w_input(w)?;
        let steps = w.shape[0];
        let wh = self.w_hat_input(w_hat, steps)?;
        let (x0d, wd, whd) = (x0.data(), w.data(), wh.data());
        let r = detached(py, || self.inner.rollout(&x0d, &wd, &whd, steps))?;
        Ok(RolloutResult {
            states: mat2(py, r.states, steps + 1, n).unbind(),
            inputs: mat2(py, r.inputs, steps, m).unbind(),
            stage_costs: vec1(py, r.stage_costs).unbind(),
            total_cost: r.total_cost,
        })
    }

    /// Total costs of E independent episodes, run in parallel with the GIL released.
    ///
    /// Args:
    ///     x0: (E, n) initial states.
    ///     w: (E, T, n) true disturbances.
    ///     w_hat: (E, T, k, n) predictions (as in ``rollout``).
    ///     threads: worker threads, 1..=1024, or None for the global pool.
    ///
    /// Returns:
    ///     (E,) float64 total costs, equal to ``rollout(...).total_cost`` of each episode.
    ///
    /// Raises:
    ///     ShapeError, NonFiniteError, NumericalOverflowError: as ``rollout``.
    ///     InvalidParameterError: threads out of range or not an int.
    #[pyo3(signature = (x0, w, w_hat, threads=None))]
    fn rollout_batch<'py>(
        &self,
        py: Python<'py>,
        x0: &Bound<'py, PyAny>,
        w: &Bound<'py, PyAny>,
        w_hat: &Bound<'py, PyAny>,
        threads: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let threads = threads_arg(threads)?;
        let (n, k) = (self.n(), self.inner.horizon());
        let x0 = Input::new(x0, "x0", 2)?;
        x0.expect("x0", &[(None, "episodes E"), (Some(n), "state dimension n")])?;
        let episodes = x0.shape[0];
        let w = Input::new(w, "w", 3)?;
        w.expect(
            "w",
            &[
                (Some(episodes), "episodes E, the length of x0"),
                (None, "T"),
                (Some(n), "state dimension n"),
            ],
        )?;
        let steps = w.shape[1];
        let wh = Input::new(w_hat, "w_hat", 4)?;
        wh.expect(
            "w_hat",
            &[
                (Some(episodes), "episodes E"),
                (Some(steps), "T, axis 1 of w"),
                (Some(k), "the horizon k"),
                (Some(n), "state dimension n"),
            ],
        )?;
        let (x0d, wd, whd) = (x0.data(), w.data(), wh.data());
        let costs = detached(py, || {
            self.inner.rollout_batch(&x0d, &wd, &whd, episodes, steps, threads)
        })?;
        Ok(vec1(py, costs))
    }

    /// Offline optimum J*: the cost of the same law with every future disturbance known.
    ///
    /// Args:
    ///     x0: (n,) initial state.
    ///     w: (T, n) disturbances.
    ///
    /// Returns:
    ///     J* (float), a lower bound on the total cost of any causal controller.
    ///
    /// Raises:
    ///     ShapeError, NonFiniteError, NumericalOverflowError: as ``rollout``.
    fn optimal_cost<'py>(&self, py: Python<'py>, x0: &Bound<'py, PyAny>, w: &Bound<'py, PyAny>) -> PyResult<f64> {
        let x0 = Input::new(x0, "x0", 1)?;
        x0.expect("x0", &[(Some(self.n()), "state dimension n")])?;
        let w = self.w_input(w)?;
        let steps = w.shape[0];
        let (x0d, wd) = (x0.data(), w.data());
        detached(py, || self.inner.optimal_cost(&x0d, &wd, steps))
    }

    /// Cost-gap terms ψ_t'Hψ_t of the identity ``J(π) - J* = sum_t ψ_t'Hψ_t``.
    ///
    /// Args:
    ///     w: (T, n) true disturbances.
    ///     w_hat: (T, k, n) predictions (as in ``rollout``).
    ///
    /// Returns:
    ///     (T,) float64 terms; their sum is ``rollout(x0, w, w_hat).total_cost - optimal_cost(x0, w)``
    ///     for any x0.
    ///
    /// Raises:
    ///     ShapeError, NonFiniteError, NumericalOverflowError: as ``rollout``.
    fn regret_terms<'py>(
        &self,
        py: Python<'py>,
        w: &Bound<'py, PyAny>,
        w_hat: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let w = self.w_input(w)?;
        let steps = w.shape[0];
        let wh = self.w_hat_input(w_hat, steps)?;
        let (wd, whd) = (w.data(), wh.data());
        let g = detached(py, || self.inner.regret_terms(&wd, &whd, steps))?;
        Ok(vec1(py, g))
    }

    fn __repr__(&self) -> String {
        format!(
            "LqMpc(n={}, m={}, horizon={})",
            self.inner.n(),
            self.inner.m(),
            self.inner.horizon()
        )
    }
}
