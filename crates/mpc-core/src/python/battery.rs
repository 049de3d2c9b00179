//! Bindings of the battery MPC: `BatteryMpc`, `BatteryPlan`.

use crate::battery::{BatteryMpc, BatteryParams, BatteryPlan};
use crate::MpcError;
use numpy::PyArray1;
use pyo3::prelude::*;

use super::convert::{detached, float_arg, int_arg, to_pyerr, vec1, Input};

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyBatteryMpc>()?;
    m.add_class::<PyBatteryPlan>()?;
    Ok(())
}

/// One plan of the battery MPC over its horizon.
#[pyclass(name = "BatteryPlan", module = "instructmpc._core", frozen)]
pub struct PyBatteryPlan {
    #[pyo3(get)]
    u: Py<PyArray1<f64>>,
    #[pyo3(get)]
    soc: Py<PyArray1<f64>>,
    #[pyo3(get)]
    grid_serve: Py<PyArray1<f64>>,
    #[pyo3(get)]
    spill: Py<PyArray1<f64>>,
    #[pyo3(get)]
    cost: f64,
    #[pyo3(get)]
    status: &'static str,
    #[pyo3(get)]
    solver_status: String,
    #[pyo3(get)]
    iterations: u32,
}

#[pymethods]
impl PyBatteryPlan {
    /// True when the plan is the safe fallback (the solver failed).
    #[getter]
    fn is_fallback(&self) -> bool {
        self.status.starts_with("fallback")
    }
    fn __repr__(&self) -> String {
        format!(
            "BatteryPlan(cost={}, status={:?}, solver_status={:?})",
            self.cost, self.status, self.solver_status
        )
    }
}

fn to_py_plan(py: Python<'_>, p: BatteryPlan) -> PyBatteryPlan {
    PyBatteryPlan {
        u: vec1(py, p.u).unbind(),
        soc: vec1(py, p.soc).unbind(),
        grid_serve: vec1(py, p.grid_serve).unbind(),
        spill: vec1(py, p.spill).unbind(),
        cost: p.cost,
        status: p.status.as_str(),
        solver_status: p.solver_status,
        iterations: p.iterations,
    }
}

/// Constrained battery MPC (DESIGN §5) solved with Clarabel; see `docs/energy.md`.
#[pyclass(name = "BatteryMpc", module = "instructmpc._core")]
pub struct PyBatteryMpc {
    inner: BatteryMpc,
}

#[pymethods]
impl PyBatteryMpc {
    #[new]
    #[pyo3(signature = (*, horizon, capacity_kwh, max_power_kw, dt_h=None, efficiency=None, spill_penalty=None, regularization=None, max_iter=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        horizon: &Bound<'_, PyAny>,
        capacity_kwh: &Bound<'_, PyAny>,
        max_power_kw: &Bound<'_, PyAny>,
        dt_h: Option<&Bound<'_, PyAny>>,
        efficiency: Option<&Bound<'_, PyAny>>,
        spill_penalty: Option<&Bound<'_, PyAny>>,
        regularization: Option<&Bound<'_, PyAny>>,
        max_iter: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let opt = |o: Option<&Bound<'_, PyAny>>, arg: &str, default: f64| o.map_or(Ok(default), |o| float_arg(o, arg));
        let h = int_arg(horizon, "horizon")?;
        let cap = float_arg(capacity_kwh, "capacity_kwh")?;
        let pm = float_arg(max_power_kw, "max_power_kw")?;
        let dt = opt(dt_h, "dt_h", 1.0)?;
        let eta = opt(efficiency, "efficiency", 0.95)?;
        let lam = opt(spill_penalty, "spill_penalty", 0.01)?;
        let rho = opt(regularization, "regularization", 1e-3)?;
        let iters = match max_iter {
            None => 200,
            Some(o) => {
                let v = int_arg(o, "max_iter")?;
                if !(1..=100_000).contains(&v) {
                    return Err(to_pyerr(
                        py,
                        MpcError::param("max_iter", format!("must lie in [1, 100000], got {v}")),
                    ));
                }
                v as u32
            }
        };
        let inner = detached(py, move || {
            let mut p = BatteryParams::new(h, cap, pm, dt, eta, lam, rho)?;
            p.max_iter = iters;
            BatteryMpc::new(p)
        })?;
        Ok(PyBatteryMpc { inner })
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    #[getter]
    fn capacity_kwh(&self) -> f64 {
        self.inner.params().capacity_kwh
    }
    #[getter]
    fn max_power_kw(&self) -> f64 {
        self.inner.params().max_power_kw
    }
    #[getter]
    fn dt_h(&self) -> f64 {
        self.inner.params().dt_h
    }
    #[getter]
    fn efficiency(&self) -> f64 {
        self.inner.params().efficiency
    }
    #[getter]
    fn spill_penalty(&self) -> f64 {
        self.inner.params().spill_penalty
    }
    #[getter]
    fn regularization(&self) -> f64 {
        self.inner.params().regularization
    }
    /// κ = P_max Δt / E_cap.
    #[getter]
    fn kappa(&self) -> f64 {
        self.inner.params().kappa()
    }

    /// Forgets the previous plan (a failed solve then falls back to u = 0, not the shifted plan).
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Plan at SoC `soc` in [0, 1] with predictions `w_hat` (h,) (SoC units) and `prices` (h,).
    fn solve(
        &mut self,
        py: Python<'_>,
        soc: &Bound<'_, PyAny>,
        w_hat: &Bound<'_, PyAny>,
        prices: &Bound<'_, PyAny>,
    ) -> PyResult<PyBatteryPlan> {
        let h = self.inner.horizon();
        let soc = float_arg(soc, "soc")?;
        let w = Input::new(w_hat, "w_hat", 1)?;
        w.expect(py, "w_hat", &[(Some(h), "the horizon h")])?;
        let c = Input::new(prices, "prices", 1)?;
        c.expect(py, "prices", &[(Some(h), "the horizon h")])?;
        let (wd, cd) = (w.data().into_owned(), c.data().into_owned());
        let inner = &mut self.inner;
        let plan = detached(py, move || inner.solve(soc, &wd, &cd))?;
        Ok(to_py_plan(py, plan))
    }

    fn __repr__(&self) -> String {
        let p = self.inner.params();
        format!(
            "BatteryMpc(horizon={}, capacity_kwh={}, max_power_kw={}, dt_h={}, efficiency={}, spill_penalty={}, regularization={})",
            p.horizon, p.capacity_kwh, p.max_power_kw, p.dt_h, p.efficiency, p.spill_penalty, p.regularization
        )
    }
}
