//! Bindings of the LQ part: `solve_dare`, `LqMpc`, `RolloutResult`.
#![allow(non_snake_case)]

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

/// Stabilizing solution P (n, n) of the discrete algebraic Riccati equation.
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

/// One closed-loop episode.
#[pyclass(name = "RolloutResult", module = "instructmpc._core", frozen)]
pub struct RolloutResult {
    #[pyo3(get)]
    states: Py<PyArray2<f64>>,
    #[pyo3(get)]
    inputs: Py<PyArray2<f64>>,
    #[pyo3(get)]
    stage_costs: Py<PyArray1<f64>>,
    #[pyo3(get)]
    total_cost: f64,
}

#[pymethods]
impl RolloutResult {
    fn __repr__(&self) -> String {
        format!("RolloutResult(total_cost={})", self.total_cost)
    }
}

#[pyclass(name = "LqMpc", module = "instructmpc._core", frozen)]
pub struct PyLqMpc {
    inner: LqMpc,
}

impl PyLqMpc {
    fn n(&self) -> usize {
        self.inner.n()
    }
    /// Reads `w` (T, n).
    fn w_input<'py>(&self, py: Python<'py>, w: &Bound<'py, PyAny>) -> PyResult<Input<'py>> {
        let w = Input::new(w, "w", 2)?;
        w.expect(py, "w", &[(None, "T"), (Some(self.n()), "state dimension n")])?;
        Ok(w)
    }
    /// Reads `w_hat` (T, k, n) for a T-step episode.
    fn w_hat_input<'py>(&self, py: Python<'py>, w_hat: &Bound<'py, PyAny>, steps: usize) -> PyResult<Input<'py>> {
        let wh = Input::new(w_hat, "w_hat", 3)?;
        wh.expect(
            py,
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
        Ok(PyLqMpc { inner })
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.n()
    }
    #[getter]
    fn input_dim(&self) -> usize {
        self.inner.m()
    }
    #[getter]
    fn A<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.a)
    }
    #[getter]
    fn B<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.b)
    }
    #[getter]
    fn Q<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.q)
    }
    #[getter]
    fn R<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.r)
    }
    #[getter]
    fn P<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.p)
    }
    #[getter]
    fn K<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.k)
    }
    #[getter]
    fn F<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.f)
    }
    #[getter]
    fn S<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.s)
    }
    #[getter]
    fn H<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        dmatrix(py, &self.inner.h)
    }
    /// Feed-forward gains G_j = S^{-1} B' (F')^j P, shape (k, m, n).
    #[getter]
    fn gains<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        let (k, m, n) = (self.inner.horizon(), self.inner.m(), self.inner.n());
        let data: Vec<f64> = (0..k).flat_map(|j| self.inner.gain(j)).collect();
        arr3(py, data, k, m, n)
    }

    #[pyo3(signature = (x, w_hat=None))]
    fn act<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        w_hat: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let n = self.n();
        let x = Input::new(x, "x", 1)?;
        x.expect(py, "x", &[(Some(n), "state dimension n")])?;
        let xd = x.data();
        let u = match w_hat {
            None => detached(py, || self.inner.act(&xd, &[], 0))?,
            Some(w_hat) => {
                let wh = Input::new(w_hat, "w_hat", 2)?;
                wh.expect(py, "w_hat", &[(None, "h <= k"), (Some(n), "state dimension n")])?;
                let h = wh.shape[0];
                let whd = wh.data();
                detached(py, || self.inner.act(&xd, &whd, h))?
            }
        };
        Ok(vec1(py, u))
    }

    fn rollout<'py>(
        &self,
        py: Python<'py>,
        x0: &Bound<'py, PyAny>,
        w: &Bound<'py, PyAny>,
        w_hat: &Bound<'py, PyAny>,
    ) -> PyResult<RolloutResult> {
        let (n, m) = (self.n(), self.inner.m());
        let x0 = Input::new(x0, "x0", 1)?;
        x0.expect(py, "x0", &[(Some(n), "state dimension n")])?;
        let w = self.w_input(py, w)?;
        let steps = w.shape[0];
        let wh = self.w_hat_input(py, w_hat, steps)?;
        let (x0d, wd, whd) = (x0.data(), w.data(), wh.data());
        let r = detached(py, || self.inner.rollout(&x0d, &wd, &whd, steps))?;
        Ok(RolloutResult {
            states: mat2(py, r.states, steps + 1, n).unbind(),
            inputs: mat2(py, r.inputs, steps, m).unbind(),
            stage_costs: vec1(py, r.stage_costs).unbind(),
            total_cost: r.total_cost,
        })
    }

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
        x0.expect(py, "x0", &[(None, "episodes E"), (Some(n), "state dimension n")])?;
        let episodes = x0.shape[0];
        let w = Input::new(w, "w", 3)?;
        w.expect(
            py,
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
            py,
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

    fn optimal_cost<'py>(&self, py: Python<'py>, x0: &Bound<'py, PyAny>, w: &Bound<'py, PyAny>) -> PyResult<f64> {
        let x0 = Input::new(x0, "x0", 1)?;
        x0.expect(py, "x0", &[(Some(self.n()), "state dimension n")])?;
        let w = self.w_input(py, w)?;
        let steps = w.shape[0];
        let (x0d, wd) = (x0.data(), w.data());
        detached(py, || self.inner.optimal_cost(&x0d, &wd, steps))
    }

    fn regret_terms<'py>(
        &self,
        py: Python<'py>,
        w: &Bound<'py, PyAny>,
        w_hat: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let w = self.w_input(py, w)?;
        let steps = w.shape[0];
        let wh = self.w_hat_input(py, w_hat, steps)?;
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
