//! [`BatteryMpc`]: the solvers it keeps, the single and the scenario solve, and the safe
//! fallback when Clarabel does not return a solution.

use super::params::BatteryParams;
use super::plan::{complete_plan, BatteryPlan, PlanInfo, PlanStatus, ScenarioPlan};
use super::qp::Qp;
use crate::error::{check_result, Result};
use clarabel::solver::SolverStatus;

/// Solvers kept for scenario counts other than 1 (the count changes only when weights hit 0).
const SCENARIO_SOLVER_CACHE: usize = 4;

/// The battery MPC: Clarabel solvers built once, updated in place per solve.
pub struct BatteryMpc {
    params: BatteryParams,
    /// The one-scenario QP: [`solve`](Self::solve), and scenario solves with one positive weight.
    single: Qp,
    /// QPs for other scenario counts, most recently used last.
    multi: Vec<Qp>,
    /// The last plan's (expected) charging profile, for the shifted fallback.
    pub(super) previous_u: Option<Vec<f64>>,
}

impl BatteryMpc {
    pub fn new(params: BatteryParams) -> Result<Self> {
        params.validate()?;
        let single = Qp::new(&params, 1)?;
        Ok(BatteryMpc {
            params,
            single,
            multi: Vec::new(),
            previous_u: None,
        })
    }

    pub fn params(&self) -> &BatteryParams {
        &self.params
    }

    pub fn horizon(&self) -> usize {
        self.params.horizon
    }

    /// Forgets the previous plan (start of a new episode): a failure then falls back to u = 0.
    pub fn reset(&mut self) {
        self.previous_u = None;
    }

    /// The charging profile a failed solve would shift: the previous plan's `u` (for scenario
    /// plans the expected `Σ p_s u^s`), if any.
    pub fn previous_u(&self) -> Option<&[f64]> {
        self.previous_u.as_deref()
    }

    fn plan_status(status: SolverStatus) -> Option<PlanStatus> {
        match status {
            SolverStatus::Solved => Some(PlanStatus::Solved),
            SolverStatus::AlmostSolved => Some(PlanStatus::AlmostSolved),
            _ => None,
        }
    }

    /// The fallback charging profile: the previous one shifted (else 0), clipped to [0, 1].
    fn fallback_u(&self) -> (Vec<f64>, PlanStatus) {
        let h = self.params.horizon;
        match &self.previous_u {
            Some(prev) if prev.len() == h => {
                let mut u: Vec<f64> = prev[1..]
                    .iter()
                    .map(|v| if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 })
                    .collect();
                u.push(0.0);
                (u, PlanStatus::FallbackShifted)
            }
            _ => (vec![0.0; h], PlanStatus::FallbackZero),
        }
    }

    /// Solves the QP at SoC `soc` with predictions `w_hat` (h,) and prices `prices` (h,).
    /// Input errors are returned (and `Overflow` if the objective overflows for finite inputs of
    /// absurd magnitude); a solver failure is not an error but a fallback plan (see [`PlanStatus`]).
    pub fn solve(&mut self, soc: f64, w_hat: &[f64], prices: &[f64]) -> Result<BatteryPlan> {
        self.check_inputs(soc, w_hat, prices)?;
        let status = self.single.solve(&self.params, soc, w_hat, &[1.0], prices)?;
        let mut plan = match Self::plan_status(status).filter(|_| !self.single.dirty) {
            Some(ok) => self.single.plan(&self.params, 0, soc, w_hat, prices, ok),
            None => {
                let (u, fb) = self.fallback_u();
                complete_plan(&self.params, soc, &u, w_hat, prices, fb)
            }
        };
        plan.info.solver_status = format!("{status:?}");
        plan.info.iterations = self.single.iterations();
        // Finite inputs of absurd magnitude (prices ~1e300) can overflow the objective.
        check_result("cost", &[plan.cost])?;
        self.previous_u = Some(plan.u.clone());
        Ok(plan)
    }

    /// The QP for `s` positive-weight scenarios, built on first use.
    fn qp_for(&mut self, s: usize) -> Result<&mut Qp> {
        if s == 1 {
            return Ok(&mut self.single);
        }
        if let Some(i) = self.multi.iter().position(|qp| qp.layout.s == s) {
            let qp = self.multi.remove(i);
            self.multi.push(qp);
        } else {
            if self.multi.len() >= SCENARIO_SOLVER_CACHE {
                self.multi.remove(0);
            }
            self.multi.push(Qp::new(&self.params, s)?);
        }
        Ok(self.multi.last_mut().expect("just pushed"))
    }

    /// Two-stage scenario plan (the docs of `battery`): `w_scen` (S, h) row-major SoC-unit scenarios,
    /// `weights` (S,) ≥ 0 with a positive sum (normalised here), `prices` (h,) per kWh. Returns
    /// the shared `u0`, every scenario's recourse plan and the expected objective. Input errors
    /// (and `Overflow`, as for `solve`) are returned; a solver failure gives the fallback plan
    /// (see [`PlanStatus`]).
    pub fn solve_scenarios(
        &mut self,
        soc: f64,
        w_scen: &[f64],
        scenarios: usize,
        weights: &[f64],
        prices: &[f64],
    ) -> Result<ScenarioPlan> {
        let weights = self.check_scenario_inputs(soc, w_scen, scenarios, weights, prices)?;
        let h = self.params.horizon;
        let active: Vec<usize> = (0..scenarios).filter(|&s| weights[s] > 0.0).collect();
        let w_active: Vec<f64> = active
            .iter()
            .flat_map(|&s| w_scen[s * h..(s + 1) * h].iter().copied())
            .collect();
        let p_active: Vec<f64> = active.iter().map(|&s| weights[s]).collect();
        let params = self.params;
        let qp = self.qp_for(active.len())?;
        let status = qp.solve(&params, soc, &w_active, &p_active, prices)?;
        let solved = Self::plan_status(status).filter(|_| !qp.dirty);
        let iterations = qp.iterations();

        // Per-scenario plans: from the QP for active scenarios; completed by the model rollout
        // otherwise (zero weight, or the fallback).
        let mut rows: Vec<Option<BatteryPlan>> = vec![None; scenarios];
        let (u0, status_out) = match solved {
            Some(ok) => {
                let qp = self.qp_for(active.len())?;
                for (k, &s) in active.iter().enumerate() {
                    rows[s] = Some(qp.plan(&params, k, soc, &w_scen[s * h..(s + 1) * h], prices, ok));
                }
                (qp.u0(), ok)
            }
            None => {
                let (u, fb) = self.fallback_u();
                (u[0], fb)
            }
        };
        // The profile a zero-weight (or fallback) scenario follows: the expected one of the
        // active scenarios (u0 first), else the fallback profile.
        let filler: Vec<f64> = if status_out.is_fallback() {
            self.fallback_u().0
        } else {
            let mut f = vec![0.0; h];
            for &s in &active {
                let r = rows[s].as_ref().expect("active rows are filled");
                for (o, &v) in f.iter_mut().zip(&r.u) {
                    *o += weights[s] * v;
                }
            }
            f[0] = u0;
            f
        };
        let mut plan = ScenarioPlan {
            scenarios,
            horizon: h,
            u0,
            weights: weights.clone(),
            u: Vec::with_capacity(scenarios * h),
            soc: Vec::with_capacity(scenarios * (h + 1)),
            grid_serve: Vec::with_capacity(scenarios * h),
            spill: Vec::with_capacity(scenarios * h),
            scenario_costs: Vec::with_capacity(scenarios),
            cost: 0.0,
            info: PlanInfo {
                status: status_out,
                solver_status: format!("{status:?}"),
                iterations,
            },
        };
        for (s, row) in rows.into_iter().enumerate() {
            let r = row.unwrap_or_else(|| {
                complete_plan(&params, soc, &filler, &w_scen[s * h..(s + 1) * h], prices, status_out)
            });
            plan.u.extend(&r.u);
            plan.soc.extend(&r.soc);
            plan.grid_serve.extend(&r.grid_serve);
            plan.spill.extend(&r.spill);
            plan.cost += weights[s] * r.cost;
            plan.scenario_costs.push(r.cost);
        }
        check_result("cost", &plan.scenario_costs)?;
        check_result("cost", &[plan.cost])?;
        self.previous_u = Some(plan.expected_u());
        Ok(plan)
    }
}
