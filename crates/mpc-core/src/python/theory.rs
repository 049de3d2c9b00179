//! Bindings of the theory mode (owned by the theory work): `TheoryCore`, a closed-form LQ MPC
//! plus the tailored-loss gradient, the delayed online update and the exact loss discrepancy.
//! It is built from (A, B, Q, R, horizon) — the same inputs as `LqMpc`, so the same DARE
//! solution P — because `LqMpc`'s Rust value is private to its binding module.
#![allow(non_snake_case)]

use crate::theory::{LossKind, OnlineRun};
use crate::{LqMpc, MpcError};
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::convert::{detached, float_arg, int_arg, mat2, matrix, threads_arg, to_pyerr, vec1, Input};

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<TheoryCore>()?;
    Ok(())
}

fn arrd<'py>(py: Python<'py>, v: Vec<f64>, shape: &[usize]) -> Bound<'py, PyArrayDyn<f64>> {
    ArrayD::from_shape_vec(IxDyn(shape), v)
        .expect("buffer length matches shape")
        .into_pyarray(py)
}

fn loss_kind(py: Python<'_>, name: &Bound<'_, PyAny>) -> PyResult<LossKind> {
    let name: String = name
        .extract()
        .map_err(|_| to_pyerr(py, MpcError::param("loss", "must be a str: 'tailored', 'mse' or 'mae'")))?;
    LossKind::parse(&name).map_err(|e| to_pyerr(py, e))
}

/// Closed-form LQ MPC with the theory-mode kernels (Theorem 1 / Corollary 1).
#[pyclass(name = "TheoryCore", module = "instructmpc._core", frozen)]
pub struct TheoryCore {
    inner: LqMpc,
}

#[pymethods]
impl TheoryCore {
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
        Ok(TheoryCore { inner })
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.n()
    }

    /// `v_t = Σ_{τ≥t} (F')^{τ−t} P w_τ`, t = 0..T, shape (T+1, n), `v_T = 0`.
    fn disturbance_sums<'py>(&self, py: Python<'py>, w: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = self.inner.n();
        let w = Input::new(w, "w", 2)?;
        w.expect(py, "w", &[(None, "T"), (Some(n), "state dimension n")])?;
        let steps = w.shape[0];
        let wd = w.data();
        let v = detached(py, || self.inner.disturbance_sums(&wd, steps))?;
        Ok(mat2(py, v, steps + 1, n))
    }

    /// `(L(θ), ∇_θ L(θ))` of one window: `loss` in {"tailored", "mse", "mae"}, `w_window`
    /// (h, n) with 1 ≤ h ≤ k, `phi` (p,), `theta` (p, k, n). The gradient has shape (p, k, n).
    fn loss_grad<'py>(
        &self,
        py: Python<'py>,
        loss: &Bound<'py, PyAny>,
        w_window: &Bound<'py, PyAny>,
        phi: &Bound<'py, PyAny>,
        theta: &Bound<'py, PyAny>,
    ) -> PyResult<(f64, Bound<'py, PyArrayDyn<f64>>)> {
        let (n, k) = (self.inner.n(), self.inner.horizon());
        let kind = loss_kind(py, loss)?;
        let ww = Input::new(w_window, "w_window", 2)?;
        ww.expect(py, "w_window", &[(None, "h <= k"), (Some(n), "state dimension n")])?;
        let h = ww.shape[0];
        let ph = Input::new(phi, "phi", 1)?;
        let p = ph.shape[0];
        let th = Input::new(theta, "theta", 3)?;
        th.expect(
            py,
            "theta",
            &[
                (Some(p), "features p, the length of phi"),
                (Some(k), "the horizon k"),
                (Some(n), "state dimension n"),
            ],
        )?;
        let (wd, pd, td) = (ww.data(), ph.data(), th.data());
        let (l, g) = detached(py, || self.inner.loss_grad_theta(kind, &wd, h, &pd, &td))?;
        Ok((l, arrd(py, g, &[p, k, n])))
    }

    /// Delayed projected online gradient descent on E episodes (Theorem 1's update):
    /// `w` (E, T, n), `phi` (E, T, p), `theta0` (p, k, n) inside the ball of `radius`,
    /// `grad_bound` = G. Returns a dict with `w_hat` (E, T, k, n), `losses` (E, T),
    /// `grad_norms` (E, T), `theta_final` (E, p, k, n).
    #[pyo3(signature = (loss, w, phi, theta0, radius, grad_bound, threads=None))]
    #[allow(clippy::too_many_arguments)]
    fn online_batch<'py>(
        &self,
        py: Python<'py>,
        loss: &Bound<'py, PyAny>,
        w: &Bound<'py, PyAny>,
        phi: &Bound<'py, PyAny>,
        theta0: &Bound<'py, PyAny>,
        radius: &Bound<'py, PyAny>,
        grad_bound: &Bound<'py, PyAny>,
        threads: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (n, k) = (self.inner.n(), self.inner.horizon());
        let kind = loss_kind(py, loss)?;
        let radius = float_arg(radius, "radius")?;
        let grad_bound = float_arg(grad_bound, "grad_bound")?;
        let threads = threads_arg(threads)?;
        let w = Input::new(w, "w", 3)?;
        w.expect(
            py,
            "w",
            &[(None, "episodes E"), (None, "T"), (Some(n), "state dimension n")],
        )?;
        let (episodes, steps) = (w.shape[0], w.shape[1]);
        let ph = Input::new(phi, "phi", 3)?;
        ph.expect(
            py,
            "phi",
            &[
                (Some(episodes), "episodes E, axis 0 of w"),
                (Some(steps), "T, axis 1 of w"),
                (None, "features p"),
            ],
        )?;
        let p = ph.shape[2];
        let th = Input::new(theta0, "theta0", 3)?;
        th.expect(
            py,
            "theta0",
            &[
                (Some(p), "features p, axis 2 of phi"),
                (Some(k), "the horizon k"),
                (Some(n), "state dimension n"),
            ],
        )?;
        let (wd, pd, td) = (w.data(), ph.data(), th.data());
        let runs: Vec<OnlineRun> = detached(py, || {
            self.inner
                .online_delayed_ogd_batch(kind, &wd, &pd, p, episodes, steps, &td, radius, grad_bound, threads)
        })?;
        let mut w_hat = Vec::with_capacity(episodes * steps * k * n);
        let mut losses = Vec::with_capacity(episodes * steps);
        let mut norms = Vec::with_capacity(episodes * steps);
        let mut finals = Vec::with_capacity(episodes * p * k * n);
        for r in runs {
            w_hat.extend(r.w_hat);
            losses.extend(r.losses);
            norms.extend(r.grad_norms);
            finals.extend(r.theta_final);
        }
        let out = PyDict::new(py);
        out.set_item("w_hat", arrd(py, w_hat, &[episodes, steps, k, n]))?;
        out.set_item("losses", mat2(py, losses, episodes, steps))?;
        out.set_item("grad_norms", mat2(py, norms, episodes, steps))?;
        out.set_item("theta_final", arrd(py, finals, &[episodes, p, k, n]))?;
        Ok(out)
    }

    /// Exact per-step loss discrepancy of the tailored loss, `LD_t = ‖∇L_t − ∇ψ_t'Hψ_t‖`
    /// (θ-independent): `w` (T, n), `phi_norms` (T,) = ‖φ_t‖. Returns (T,).
    fn tailored_loss_discrepancy<'py>(
        &self,
        py: Python<'py>,
        w: &Bound<'py, PyAny>,
        phi_norms: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let n = self.inner.n();
        let w = Input::new(w, "w", 2)?;
        w.expect(py, "w", &[(None, "T"), (Some(n), "state dimension n")])?;
        let steps = w.shape[0];
        let pn = Input::new(phi_norms, "phi_norms", 1)?;
        pn.expect(py, "phi_norms", &[(Some(steps), "T, the length of w")])?;
        let (wd, pd) = (w.data(), pn.data());
        let ld = detached(py, || self.inner.tailored_loss_discrepancy(&wd, &pd, steps))?;
        Ok(vec1(py, ld))
    }

    fn __repr__(&self) -> String {
        format!(
            "TheoryCore(n={}, m={}, horizon={})",
            self.inner.n(),
            self.inner.m(),
            self.inner.horizon()
        )
    }
}
