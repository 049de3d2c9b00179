//! Bindings of the battery MPC: `BatteryMpc`, `BatteryPlan`, `BatteryScenarioPlan`. Defaults and
//! range checks live in `BatteryParams`; this module only converts and forwards.

use crate::battery::{BatteryMpc, BatteryOptions, BatteryParams, BatteryPlan, PlanInfo, ScenarioPlan};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;

use super::convert::{detached, float_arg, int_arg, mat2, vec1, Input};

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyBatteryMpc>()?;
    m.add_class::<PyBatteryPlan>()?;
    m.add_class::<PyScenarioPlan>()?;
    Ok(())
}

/// The status getters shared by both plan classes, read from the class's `info` field. pyo3
/// takes one `#[pymethods]` block per class, so this writes that block: the shared getters
/// followed by the class's own `$methods`.
macro_rules! plan_pymethods {
    ($class:ident { $($methods:tt)* }) => {
        #[pymethods]
        impl $class {
            /// 'solved', 'almost_solved', 'fallback_shifted' or 'fallback_zero'.
            #[getter]
            fn status(&self) -> &'static str {
                self.info.status.as_str()
            }
            /// Clarabel's own status, e.g. 'Solved' or 'MaxIterations'.
            #[getter]
            fn solver_status(&self) -> &str {
                &self.info.solver_status
            }
            /// Interior-point iterations of this solve.
            #[getter]
            fn iterations(&self) -> u32 {
                self.info.iterations
            }
            /// True when the solver failed and the safe fallback plan was returned.
            #[getter]
            fn is_fallback(&self) -> bool {
                self.info.is_fallback()
            }
            $($methods)*
        }
    };
}

/// One plan of :class:`BatteryMpc` over its horizon h (see docs/energy.md).
#[pyclass(name = "BatteryPlan", module = "instructmpc._core", frozen)]
pub struct PyBatteryPlan {
    /// (h,) grid-charging rates in [0, 1] (1 = max_power_kw).
    #[pyo3(get)]
    u: Py<PyArray1<f64>>,
    /// (h+1,) planned state of charge x_0..x_h in [0, 1] (x_0 the measured one).
    #[pyo3(get)]
    soc: Py<PyArray1<f64>>,
    /// (h,) load deficit served straight from the grid (SoC units), 0 <= g <= max(0, -w_hat).
    #[pyo3(get)]
    grid_serve: Py<PyArray1<f64>>,
    /// (h,) spilled surplus (SoC units), >= 0.
    #[pyo3(get)]
    spill: Py<PyArray1<f64>>,
    /// The QP objective Σ price (P_max dt u + E_cap g) + λ e + ρ u² at this plan (currency).
    #[pyo3(get)]
    cost: f64,
    info: PlanInfo,
}

plan_pymethods!(PyBatteryPlan {
    fn __repr__(&self) -> String {
        format!(
            "BatteryPlan(cost={}, status={:?}, solver_status={:?})",
            self.cost,
            self.info.status.as_str(),
            self.info.solver_status
        )
    }
});

fn to_py_plan(py: Python<'_>, p: BatteryPlan) -> PyBatteryPlan {
    PyBatteryPlan {
        u: vec1(py, p.u).unbind(),
        soc: vec1(py, p.soc).unbind(),
        grid_serve: vec1(py, p.grid_serve).unbind(),
        spill: vec1(py, p.spill).unbind(),
        cost: p.cost,
        info: p.info,
    }
}

/// The plan of :meth:`BatteryMpc.solve_scenarios`: one shared first charging rate ``u0`` and a
/// recourse plan per scenario (rows follow the order of ``w_scen``).
#[pyclass(name = "BatteryScenarioPlan", module = "instructmpc._core", frozen)]
pub struct PyScenarioPlan {
    scenarios: usize,
    /// The shared first grid-charging rate u_0 in [0, 1]: the decision to apply now.
    #[pyo3(get)]
    u0: f64,
    /// The expected objective Σ_s p_s J_s (currency), p the normalised weights.
    #[pyo3(get)]
    cost: f64,
    /// (S,) the normalised weights p (sum 1).
    #[pyo3(get)]
    weights: Py<PyArray1<f64>>,
    /// (S, h) per-scenario charging rates in [0, 1]; column 0 is u0 in every row.
    #[pyo3(get)]
    u: Py<PyArray2<f64>>,
    /// (S, h+1) per-scenario planned SoC in [0, 1]; column 0 is the measured SoC.
    #[pyo3(get)]
    soc: Py<PyArray2<f64>>,
    /// (S, h) per-scenario grid-serve (SoC units), 0 <= g <= max(0, -w_scen).
    #[pyo3(get)]
    grid_serve: Py<PyArray2<f64>>,
    /// (S, h) per-scenario spill (SoC units), >= 0.
    #[pyo3(get)]
    spill: Py<PyArray2<f64>>,
    /// (S,) per-scenario objective J_s (currency); ``cost == weights @ scenario_costs``.
    #[pyo3(get)]
    scenario_costs: Py<PyArray1<f64>>,
    info: PlanInfo,
}

plan_pymethods!(PyScenarioPlan {
    fn __repr__(&self) -> String {
        format!(
            "BatteryScenarioPlan(u0={}, cost={}, scenarios={}, status={:?})",
            self.u0,
            self.cost,
            self.scenarios,
            self.info.status.as_str()
        )
    }
});

fn to_py_scenario_plan(py: Python<'_>, p: ScenarioPlan) -> PyScenarioPlan {
    let (s, h) = (p.scenarios, p.horizon);
    PyScenarioPlan {
        scenarios: s,
        u0: p.u0,
        cost: p.cost,
        weights: vec1(py, p.weights).unbind(),
        u: mat2(py, p.u, s, h).unbind(),
        soc: mat2(py, p.soc, s, h + 1).unbind(),
        grid_serve: mat2(py, p.grid_serve, s, h).unbind(),
        spill: mat2(py, p.spill, s, h).unbind(),
        scenario_costs: vec1(py, p.scenario_costs).unbind(),
        info: p.info,
    }
}

/// Constrained battery MPC solved with Clarabel (formulation, units, defaults: docs/energy.md).
///
/// ``BatteryMpc(*, horizon, capacity_kwh, max_power_kw, dt_h=None, efficiency=None,
/// spill_penalty=None, regularization=None, max_iter=None)``; None takes the default
/// (dt_h 1.0 h, efficiency 0.95, spill_penalty 0.01, regularization 1e-3, max_iter 200).
/// The QP is built once and updated in place per solve.
///
/// Args:
///     horizon: h >= 1 steps. capacity_kwh: E_cap > 0 (kWh). max_power_kw: P_max > 0 (kW),
///         the grid-charging power at u = 1. dt_h: Δt > 0 (h). efficiency: η in (0, 1].
///     spill_penalty: λ >= 0 (currency per SoC unit). regularization: ρ > 0 (currency, on u²).
///     max_iter: Clarabel's iteration limit, 1..=100000.
///
/// Raises:
///     InvalidHorizonError: horizon < 1. InvalidParameterError: any other value out of range,
///     or an argument of the wrong type (bools are rejected).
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
        let float = |o: Option<&Bound<'_, PyAny>>, arg: &str| o.map(|o| float_arg(o, arg)).transpose();
        let h = int_arg(horizon, "horizon")?;
        let cap = float_arg(capacity_kwh, "capacity_kwh")?;
        let pm = float_arg(max_power_kw, "max_power_kw")?;
        let opts = BatteryOptions {
            dt_h: float(dt_h, "dt_h")?,
            efficiency: float(efficiency, "efficiency")?,
            spill_penalty: float(spill_penalty, "spill_penalty")?,
            regularization: float(regularization, "regularization")?,
            max_iter: max_iter.map(|o| int_arg(o, "max_iter")).transpose()?,
        };
        let inner = detached(py, move || {
            BatteryMpc::new(BatteryParams::with_options(h, cap, pm, opts)?)
        })?;
        Ok(PyBatteryMpc { inner })
    }

    /// Prediction horizon h (steps).
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    /// Usable capacity E_cap (kWh).
    #[getter]
    fn capacity_kwh(&self) -> f64 {
        self.inner.params().capacity_kwh
    }
    /// Grid-charging power P_max at u = 1 (kW).
    #[getter]
    fn max_power_kw(&self) -> f64 {
        self.inner.params().max_power_kw
    }
    /// Step length Δt (h).
    #[getter]
    fn dt_h(&self) -> f64 {
        self.inner.params().dt_h
    }
    /// Constant charging efficiency η the controller assumes.
    #[getter]
    fn efficiency(&self) -> f64 {
        self.inner.params().efficiency
    }
    /// Spill penalty λ (currency per SoC unit).
    #[getter]
    fn spill_penalty(&self) -> f64 {
        self.inner.params().spill_penalty
    }
    /// Regularization ρ on u² (currency).
    #[getter]
    fn regularization(&self) -> f64 {
        self.inner.params().regularization
    }
    /// Clarabel's iteration limit.
    #[getter]
    fn max_iter(&self) -> u32 {
        self.inner.params().max_iter
    }
    /// κ = P_max Δt / E_cap: SoC added by one step at u = 1 before losses.
    #[getter]
    fn kappa(&self) -> f64 {
        self.inner.params().kappa()
    }

    /// Forgets the previous plan (start of an episode): a failed solve then falls back to
    /// u = 0 instead of the shifted previous plan.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Plans over the horizon from the measured SoC with one prediction.
    ///
    /// Args:
    ///     soc: measured state of charge x_0 in [0, 1].
    ///     w_hat: (h,) predicted net disturbance ŵ (PV minus load, SoC units).
    ///     prices: (h,) energy prices (currency per kWh).
    ///
    /// Returns:
    ///     BatteryPlan (u, soc, grid_serve, spill, cost, status, ...); never NaN: a solver
    ///     failure gives the safe fallback plan (``is_fallback``), not an exception.
    ///
    /// Raises:
    ///     InvalidParameterError: soc outside [0, 1] or NaN. ShapeError: w_hat or prices not
    ///     (h,). NonFiniteError: NaN or inf in w_hat or prices. NumericalOverflowError: the
    ///     objective overflowed (finite inputs of absurd magnitude, e.g. prices ~1e300).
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
        w.expect("w_hat", &[(Some(h), "the horizon h")])?;
        let c = Input::new(prices, "prices", 1)?;
        c.expect("prices", &[(Some(h), "the horizon h")])?;
        let (wd, cd) = (w.data().into_owned(), c.data().into_owned());
        let inner = &mut self.inner;
        let plan = detached(py, move || inner.solve(soc, &wd, &cd))?;
        Ok(to_py_plan(py, plan))
    }

    /// Two-stage scenario plan: minimises the expected objective Σ_s p_s J_s over S scenarios
    /// with one shared first charging decision u_0 (grid-serve, spill and later charging are
    /// per-scenario recourse). With S = 1 it equals ``solve``.
    ///
    /// Args:
    ///     soc: measured state of charge x_0 in [0, 1].
    ///     w_scen: (S, h) scenario net disturbances (PV minus load, SoC units), S >= 1.
    ///     weights: (S,) scenario weights >= 0 with a positive sum; normalised to sum 1.
    ///         Scenarios of weight 0 do not enter the QP (their rows follow the expected plan).
    ///     prices: (h,) energy prices (currency per kWh).
    ///
    /// Returns:
    ///     BatteryScenarioPlan (u0, cost = expected objective, per-scenario u/soc/grid_serve/
    ///     spill/scenario_costs, weights, status, ...); a solver failure gives the safe fallback
    ///     (``is_fallback``), never NaN.
    ///
    /// Raises:
    ///     InvalidParameterError: soc outside [0, 1]; a negative weight; weights summing to 0.
    ///     ShapeError: w_scen not (S, h) or S = 0; weights not (S,); prices not (h,).
    ///     NonFiniteError: NaN or inf in w_scen, weights or prices. NumericalOverflowError: the
    ///     objective overflowed (as for ``solve``).
    fn solve_scenarios(
        &mut self,
        py: Python<'_>,
        soc: &Bound<'_, PyAny>,
        w_scen: &Bound<'_, PyAny>,
        weights: &Bound<'_, PyAny>,
        prices: &Bound<'_, PyAny>,
    ) -> PyResult<PyScenarioPlan> {
        let h = self.inner.horizon();
        let soc = float_arg(soc, "soc")?;
        let w = Input::new(w_scen, "w_scen", 2)?;
        w.expect("w_scen", &[(None, "scenarios S"), (Some(h), "the horizon h")])?;
        let s = w.shape[0];
        let p = Input::new(weights, "weights", 1)?;
        p.expect("weights", &[(Some(s), "scenarios S, axis 0 of w_scen")])?;
        let c = Input::new(prices, "prices", 1)?;
        c.expect("prices", &[(Some(h), "the horizon h")])?;
        let (wd, pd, cd) = (w.data().into_owned(), p.data().into_owned(), c.data().into_owned());
        let inner = &mut self.inner;
        let plan = detached(py, move || inner.solve_scenarios(soc, &wd, s, &pd, &cd))?;
        Ok(to_py_scenario_plan(py, plan))
    }

    fn __repr__(&self) -> String {
        let p = self.inner.params();
        format!(
            "BatteryMpc(horizon={}, capacity_kwh={}, max_power_kw={}, dt_h={}, efficiency={}, spill_penalty={}, regularization={}, max_iter={})",
            p.horizon, p.capacity_kwh, p.max_power_kw, p.dt_h, p.efficiency, p.spill_penalty, p.regularization, p.max_iter
        )
    }
}
