//! Bindings of the theory mode: `TheoryCore`, the theory-mode kernels (tailored-loss gradient,
//! delayed online update, exact loss discrepancy) over an `LqMpc`. `TheoryCore.from_mpc(mpc)`
//! shares that controller's Rust value (one DARE solve); `TheoryCore(A, B, Q, R, horizon)`
//! builds its own controller and exposes it as `.mpc`.
#![allow(non_snake_case)]

use crate::theory::{LossKind, OnlineRun};
use std::sync::Arc;

use crate::{LqMpc, MpcError};
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::convert::{detached, float_arg, int_arg, mat2, matrix, threads_arg, vec1, Input};
use super::lq::PyLqMpc;

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<TheoryCore>()?;
    Ok(())
}

fn arrd<'py>(py: Python<'py>, v: Vec<f64>, shape: &[usize]) -> Bound<'py, PyArrayDyn<f64>> {
    ArrayD::from_shape_vec(IxDyn(shape), v)
        .expect("buffer length matches shape")
        .into_pyarray(py)
}

fn loss_kind(name: &Bound<'_, PyAny>) -> PyResult<LossKind> {
    let name: String = name
        .extract()
        .map_err(|_| PyErr::from(MpcError::param("loss", "must be a str: 'tailored', 'mse' or 'mae'")))?;
    LossKind::parse(&name).map_err(PyErr::from)
}

/// `episode_lengths`: an iterable of integers >= 1 (Python ints or numpy integers).
fn lengths_arg(obj: &Bound<'_, PyAny>) -> PyResult<Vec<usize>> {
    let bad = |msg: String| PyErr::from(MpcError::param("episode_lengths", msg));
    if obj.is_instance_of::<pyo3::types::PyString>() {
        return Err(bad("must be a sequence of integers, got a str".into()));
    }
    let iter = obj
        .try_iter()
        .map_err(|_| bad("must be a sequence of integers".into()))?;
    let mut out = Vec::new();
    for (e, item) in iter.enumerate() {
        let v = int_arg(&item?, "episode_lengths")?;
        if v < 1 {
            return Err(bad(format!("every episode must have >= 1 step, episode {e} has {v}")));
        }
        out.push(usize::try_from(v).map_err(|_| bad(format!("episode {e}: {v} does not fit in usize")))?);
    }
    Ok(out)
}

/// The theory-mode kernels (Theorem 1 / Corollary 1) over a closed-form LQ MPC.
///
/// ``TheoryCore.from_mpc(mpc)`` shares an existing :class:`LqMpc` (no second DARE solve);
/// ``TheoryCore(A, B, Q, R, horizon)`` builds its own (same arguments and errors as ``LqMpc``).
/// The affine L2D is ``ŵ_{t+j|t} = Σ_i φ_{t,i} θ[i, j, :]`` with θ of shape (p, k, n).
#[pyclass(name = "TheoryCore", module = "instructmpc._core", frozen)]
pub struct TheoryCore {
    /// The :class:`LqMpc` whose gains this core uses (the same object every time).
    #[pyo3(get)]
    mpc: Py<PyLqMpc>,
    /// That controller's Rust value, shared with it.
    inner: Arc<LqMpc>,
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
        let inner = Arc::new(detached(py, move || LqMpc::new(a, b, q, r, horizon))?);
        let mpc = Py::new(py, PyLqMpc { inner: inner.clone() })?;
        Ok(TheoryCore { mpc, inner })
    }

    /// A ``TheoryCore`` over an existing controller, sharing its DARE solution and gains.
    ///
    /// Args:
    ///     mpc: an :class:`LqMpc`; ``core.mpc is mpc`` afterwards.
    ///
    /// Raises:
    ///     TypeError: mpc is not an ``LqMpc``.
    #[staticmethod]
    fn from_mpc(mpc: Bound<'_, PyLqMpc>) -> Self {
        let inner = mpc.get().inner.clone();
        TheoryCore {
            mpc: mpc.unbind(),
            inner,
        }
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

    /// Discounted disturbance sums ``v_t = Σ_{τ≥t} (F')^{τ−t} P w_τ`` for t = 0..T.
    ///
    /// Args:
    ///     w: (T, n) disturbances.
    ///
    /// Returns:
    ///     (T+1, n) float64, ``v_T = 0``.
    ///
    /// Raises:
    ///     ShapeError: w not (T, n). NonFiniteError: NaN or inf in w.
    fn disturbance_sums<'py>(&self, py: Python<'py>, w: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = self.inner.n();
        let w = Input::new(w, "w", 2)?;
        w.expect("w", &[(None, "T"), (Some(n), "state dimension n")])?;
        let steps = w.shape[0];
        let wd = w.data();
        let v = detached(py, || self.inner.disturbance_sums(&wd, steps))?;
        Ok(mat2(py, v, steps + 1, n))
    }

    /// Loss and gradient ``(L(θ), ∇_θ L(θ))`` of one revealed window.
    ///
    /// Args:
    ///     loss: "tailored" (ψ̂'Hψ̂, Corollary 1), "mse" or "mae".
    ///     w_window: (h, n) revealed disturbances, 1 <= h <= k.
    ///     phi: (p,) context features.
    ///     theta: (p, k, n) parameters of the affine L2D.
    ///
    /// Returns:
    ///     (loss value, gradient of shape (p, k, n)).
    ///
    /// Raises:
    ///     ShapeError: shapes that do not match. NonFiniteError: NaN or inf in an input.
    ///     InvalidParameterError: unknown loss name.
    fn loss_grad<'py>(
        &self,
        py: Python<'py>,
        loss: &Bound<'py, PyAny>,
        w_window: &Bound<'py, PyAny>,
        phi: &Bound<'py, PyAny>,
        theta: &Bound<'py, PyAny>,
    ) -> PyResult<(f64, Bound<'py, PyArrayDyn<f64>>)> {
        let (n, k) = (self.inner.n(), self.inner.horizon());
        let kind = loss_kind(loss)?;
        let ww = Input::new(w_window, "w_window", 2)?;
        ww.expect("w_window", &[(None, "h <= k"), (Some(n), "state dimension n")])?;
        let h = ww.shape[0];
        let ph = Input::new(phi, "phi", 1)?;
        let p = ph.shape[0];
        let th = Input::new(theta, "theta", 3)?;
        th.expect(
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

    /// Delayed projected online gradient descent on E episodes (Theorem 1's update)
    /// ``θ_{t+1} = Π(θ_t − η_t ∇L_{t−k+1}(θ_{t−k+1}))``, ``η_t = D/(G√(2(2k−1)(t+1)))``.
    ///
    /// Args:
    ///     loss: "tailored", "mse" or "mae".
    ///     w: (E, T, n) disturbances.
    ///     phi: (E, T, p) context features.
    ///     theta0: (p, k, n) start, inside the Frobenius ball of ``radius`` (D = 2 radius).
    ///     radius: ball radius (> 0). grad_bound: G (> 0), the gradient-norm bound.
    ///     threads: worker threads, 1..=1024, or None for the global pool.
    ///
    /// Returns:
    ///     dict with 'w_hat' (E, T, k, n), 'losses' (E, T), 'grad_norms' (E, T),
    ///     'theta_final' (E, p, k, n).
    ///
    /// Raises:
    ///     ShapeError, NonFiniteError: bad arrays. InvalidParameterError: bad loss, radius,
    ///     grad_bound, threads, or theta0 outside the ball.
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
        let kind = loss_kind(loss)?;
        let radius = float_arg(radius, "radius")?;
        let grad_bound = float_arg(grad_bound, "grad_bound")?;
        let threads = threads_arg(threads)?;
        let w = Input::new(w, "w", 3)?;
        w.expect(
            "w",
            &[(None, "episodes E"), (None, "T"), (Some(n), "state dimension n")],
        )?;
        let (episodes, steps) = (w.shape[0], w.shape[1]);
        let ph = Input::new(phi, "phi", 3)?;
        ph.expect(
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

    /// Delayed projected online gradient descent on episodes played one after another
    /// (Theorem 1 on the chain, global time τ = 0..S−1 with S = Σ episode_lengths).
    ///
    /// Episode e covers global steps ``[start_e, end_e)``; the window of step s is cut at its
    /// episode's end, ``h_s = min(k, end_e − s)`` (predictions beyond are zero, the loss and
    /// gradient use the h_s revealed rows). After ``w_τ`` is revealed,
    /// ``θ_{τ+1} = Π(θ_τ − η_τ ∇L_{τ−k+1}(θ_{τ−k+1}))`` with
    /// ``η_τ = D/(G√(2(2k−1)(τ+1)))`` in GLOBAL τ (no restart at an episode start). With one
    /// episode this equals ``online_batch`` on that episode exactly.
    ///
    /// Args:
    ///     loss: "tailored", "mse" or "mae".
    ///     w: (S, n) disturbances of all episodes, concatenated in play order.
    ///     phi: (S, p) context features, same order.
    ///     episode_lengths: sequence of ints >= 1 summing to S.
    ///     theta0: (p, k, n) start, inside the Frobenius ball of ``radius`` (D = 2 radius).
    ///     radius: ball radius (> 0). grad_bound: G (> 0), the gradient-norm bound.
    ///
    /// Returns:
    ///     dict with 'w_hat' (S, k, n), 'losses' (S,), 'grad_norms' (S,),
    ///     'theta_final' (p, k, n); the last k − 1 losses of the chain are never applied.
    ///
    /// Raises:
    ///     ShapeError, NonFiniteError: bad arrays; ShapeError on episode_lengths when they do
    ///     not sum to S. InvalidParameterError: bad loss, radius, grad_bound, theta0 outside the
    ///     ball, an empty list, a non-integer or a length < 1 in episode_lengths.
    #[allow(clippy::too_many_arguments)]
    fn online_chained<'py>(
        &self,
        py: Python<'py>,
        loss: &Bound<'py, PyAny>,
        w: &Bound<'py, PyAny>,
        phi: &Bound<'py, PyAny>,
        episode_lengths: &Bound<'py, PyAny>,
        theta0: &Bound<'py, PyAny>,
        radius: &Bound<'py, PyAny>,
        grad_bound: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (n, k) = (self.inner.n(), self.inner.horizon());
        let kind = loss_kind(loss)?;
        let radius = float_arg(radius, "radius")?;
        let grad_bound = float_arg(grad_bound, "grad_bound")?;
        let lengths = lengths_arg(episode_lengths)?;
        let w = Input::new(w, "w", 2)?;
        w.expect(
            "w",
            &[(None, "S, the total number of steps"), (Some(n), "state dimension n")],
        )?;
        let steps = w.shape[0];
        let ph = Input::new(phi, "phi", 2)?;
        ph.expect("phi", &[(Some(steps), "S, axis 0 of w"), (None, "features p")])?;
        let p = ph.shape[1];
        let th = Input::new(theta0, "theta0", 3)?;
        th.expect(
            "theta0",
            &[
                (Some(p), "features p, axis 1 of phi"),
                (Some(k), "the horizon k"),
                (Some(n), "state dimension n"),
            ],
        )?;
        let (wd, pd, td) = (w.data(), ph.data(), th.data());
        let run = detached(py, || {
            self.inner
                .online_delayed_ogd_chained(kind, &wd, &pd, p, &lengths, &td, radius, grad_bound)
        })?;
        let out = PyDict::new(py);
        out.set_item("w_hat", arrd(py, run.w_hat, &[steps, k, n]))?;
        out.set_item("losses", vec1(py, run.losses))?;
        out.set_item("grad_norms", vec1(py, run.grad_norms))?;
        out.set_item("theta_final", arrd(py, run.theta_final, &[p, k, n]))?;
        Ok(out)
    }

    /// Loss and gradient ``(L, ∇_ŵ L)`` of one window with respect to explicit predictions.
    ///
    /// Args:
    ///     loss: "tailored" (ψ̂'Hψ̂), "mse" or "mae".
    ///     w_window: (h, n) revealed disturbances, 1 <= h <= k.
    ///     w_hat: (h, n) the predictions of those steps.
    ///
    /// Returns:
    ///     (loss value, gradient of shape (h, n)); for ``ŵ = Θ φ`` the θ-gradient is
    ///     ``φ ⊗ ∇_ŵ L``.
    ///
    /// Raises:
    ///     ShapeError: shapes that do not match. NonFiniteError: NaN or inf in an input.
    ///     InvalidParameterError: unknown loss name.
    fn loss_grad_prediction<'py>(
        &self,
        py: Python<'py>,
        loss: &Bound<'py, PyAny>,
        w_window: &Bound<'py, PyAny>,
        w_hat: &Bound<'py, PyAny>,
    ) -> PyResult<(f64, Bound<'py, PyArray2<f64>>)> {
        let n = self.inner.n();
        let kind = loss_kind(loss)?;
        let ww = Input::new(w_window, "w_window", 2)?;
        ww.expect("w_window", &[(None, "h <= k"), (Some(n), "state dimension n")])?;
        let h = ww.shape[0];
        let wh = Input::new(w_hat, "w_hat", 2)?;
        wh.expect(
            "w_hat",
            &[(Some(h), "h, the rows of w_window"), (Some(n), "state dimension n")],
        )?;
        let (wd, whd) = (ww.data(), wh.data());
        let (l, g) = detached(py, || self.inner.loss_grad_prediction(kind, &wd, h, &whd))?;
        Ok((l, mat2(py, g, h, n)))
    }

    /// Exact per-step loss discrepancy of the tailored loss, ``LD_t = ‖∇L_t − ∇ψ_t'Hψ_t‖``
    /// (θ-independent).
    ///
    /// Args:
    ///     w: (T, n) disturbances.
    ///     phi_norms: (T,) feature norms ‖φ_t‖.
    ///
    /// Returns:
    ///     (T,) float64.
    ///
    /// Raises:
    ///     ShapeError: shapes that do not match. NonFiniteError: NaN or inf in an input.
    fn tailored_loss_discrepancy<'py>(
        &self,
        py: Python<'py>,
        w: &Bound<'py, PyAny>,
        phi_norms: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let n = self.inner.n();
        let w = Input::new(w, "w", 2)?;
        w.expect("w", &[(None, "T"), (Some(n), "state dimension n")])?;
        let steps = w.shape[0];
        let pn = Input::new(phi_norms, "phi_norms", 1)?;
        pn.expect("phi_norms", &[(Some(steps), "T, the length of w")])?;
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
