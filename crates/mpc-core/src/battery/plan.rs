//! What a solve returns: the plan of one prediction ([`BatteryPlan`]), the two-stage plan over
//! scenarios ([`ScenarioPlan`]), the solve status both carry ([`PlanInfo`]), and the model
//! rollout that completes a plan from its charging profile alone (the fallback, zero-weight
//! scenarios).

use super::params::BatteryParams;

/// How a plan was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanStatus {
    /// Clarabel converged to its full tolerances.
    Solved,
    /// Clarabel converged to its reduced tolerances.
    AlmostSolved,
    /// Clarabel failed; the previous plan's u shifted by one step (see the docs of `battery`).
    FallbackShifted,
    /// Clarabel failed and there was no previous plan; u = 0.
    FallbackZero,
}

impl PlanStatus {
    pub fn as_str(&self) -> &'static str {
        match self {
            PlanStatus::Solved => "solved",
            PlanStatus::AlmostSolved => "almost_solved",
            PlanStatus::FallbackShifted => "fallback_shifted",
            PlanStatus::FallbackZero => "fallback_zero",
        }
    }
    pub fn is_fallback(&self) -> bool {
        matches!(self, PlanStatus::FallbackShifted | PlanStatus::FallbackZero)
    }
}

/// How a plan was obtained, the same for [`BatteryPlan`] and [`ScenarioPlan`].
#[derive(Debug, Clone, PartialEq)]
pub struct PlanInfo {
    pub status: PlanStatus,
    /// Clarabel's own status (e.g. "Solved", "MaxIterations"); empty until the solve sets it.
    pub solver_status: String,
    /// Interior-point iterations of this solve.
    pub iterations: u32,
}

impl PlanInfo {
    /// The status alone; the solve that produced the plan fills in Clarabel's details.
    pub fn new(status: PlanStatus) -> Self {
        PlanInfo {
            status,
            solver_status: String::new(),
            iterations: 0,
        }
    }
    pub fn is_fallback(&self) -> bool {
        self.status.is_fallback()
    }
}

/// One plan over the horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct BatteryPlan {
    /// Grid-charging rates u_0..u_{h-1} in [0, 1].
    pub u: Vec<f64>,
    /// Planned SoC x_0..x_h in [0, 1].
    pub soc: Vec<f64>,
    /// Grid-serve g_0..g_{h-1} (SoC units) in [0, max(0, -ŵ)].
    pub grid_serve: Vec<f64>,
    /// Spill e_0..e_{h-1} (SoC units), ≥ 0.
    pub spill: Vec<f64>,
    /// The objective of the docs of `battery` at this plan.
    pub cost: f64,
    pub info: PlanInfo,
}

/// The plan of [`BatteryMpc::solve_scenarios`](super::BatteryMpc::solve_scenarios): one shared `u0`, one recourse plan per scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioPlan {
    /// Number of scenarios S (including those of weight 0).
    pub scenarios: usize,
    /// Horizon h.
    pub horizon: usize,
    /// The shared first charging rate u_0 in [0, 1] (the one to apply).
    pub u0: f64,
    /// Normalised weights p (S,), Σ p = 1.
    pub weights: Vec<f64>,
    /// Per-scenario charging rates (S, h) row-major; column 0 is `u0` in every row.
    pub u: Vec<f64>,
    /// Per-scenario planned SoC (S, h+1) row-major; column 0 is the measured SoC.
    pub soc: Vec<f64>,
    /// Per-scenario grid-serve (S, h) row-major (SoC units).
    pub grid_serve: Vec<f64>,
    /// Per-scenario spill (S, h) row-major (SoC units).
    pub spill: Vec<f64>,
    /// Per-scenario objective J_s (S,) of the docs of `battery`.
    pub scenario_costs: Vec<f64>,
    /// The expected objective Σ_s p_s J_s.
    pub cost: f64,
    pub info: PlanInfo,
}

impl ScenarioPlan {
    /// The expected charging profile Σ_s p_s u^s (h,); entry 0 is `u0`.
    pub fn expected_u(&self) -> Vec<f64> {
        let h = self.horizon;
        let mut out = vec![0.0; h];
        for (s, &p) in self.weights.iter().enumerate() {
            for (o, &v) in out.iter_mut().zip(&self.u[s * h..(s + 1) * h]) {
                *o += p * v;
            }
        }
        out[0] = self.u0;
        out
    }
}

/// A feasible plan for given u: each step, serve the part of a deficit that would take the SoC
/// below 0 from the grid and spill what would take it above 1.
pub fn complete_plan(
    params: &BatteryParams,
    soc: f64,
    u: &[f64],
    w_hat: &[f64],
    prices: &[f64],
    status: PlanStatus,
) -> BatteryPlan {
    let ke = params.kappa() * params.efficiency;
    let h = u.len();
    let mut x = Vec::with_capacity(h + 1);
    let mut g = Vec::with_capacity(h);
    let mut e = Vec::with_capacity(h);
    let mut s = soc;
    x.push(s);
    for tau in 0..h {
        let y = s + ke * u[tau] + w_hat[tau];
        let (gt, et) = if y < 0.0 {
            (-y, 0.0)
        } else if y > 1.0 {
            (0.0, y - 1.0)
        } else {
            (0.0, 0.0)
        };
        s = (y + gt - et).clamp(0.0, 1.0);
        g.push(gt);
        e.push(et);
        x.push(s);
    }
    let cost = plan_cost(params, u, &g, &e, prices);
    BatteryPlan {
        u: u.to_vec(),
        soc: x,
        grid_serve: g,
        spill: e,
        cost,
        info: PlanInfo::new(status),
    }
}

/// The objective Σ c_τ (P_max Δt u_τ + E_cap g_τ) + λ e_τ + ρ u_τ².
pub fn plan_cost(params: &BatteryParams, u: &[f64], g: &[f64], e: &[f64], prices: &[f64]) -> f64 {
    let mut c = 0.0;
    for tau in 0..u.len() {
        c += prices[tau] * (params.max_power_kw * params.dt_h * u[tau] + params.capacity_kwh * g[tau])
            + params.spill_penalty * e[tau]
            + params.regularization * u[tau] * u[tau];
    }
    c
}
