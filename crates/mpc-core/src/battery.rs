//! Constrained battery MPC, solved with Clarabel (formulation, units and defaults:
//! `docs/energy.md`).
//!
//! Over a horizon of `h` steps, with the measured state of charge `x_0`, net-disturbance
//! predictions `ŵ_τ` (SoC units, PV minus load) and prices `c_τ` (per kWh), the controller solves
//!
//! ```text
//! minimise    Σ_τ  c_τ (P_max Δt u_τ + E_cap g_τ) + λ e_τ + ρ u_τ²
//! subject to  x_{τ+1} = x_τ + κ η u_τ + ŵ_τ + g_τ − e_τ,      κ = P_max Δt / E_cap
//!             0 ≤ u_τ ≤ 1,  0 ≤ g_τ ≤ max(0, −ŵ_τ),  e_τ ≥ 0,  0 ≤ x_{τ+1} ≤ 1
//! ```
//!
//! (u: grid-charging rate, g: load deficit served straight from the grid, e: spill, all
//! τ = 0..h−1). The problem is always feasible for `x_0 ∈ [0, 1]` (take u = 0,
//! g = max(0, −x_τ − ŵ_τ), e = max(0, x_τ + ŵ_τ − 1)), bounded, and `u` is unique (ρ > 0).
//!
//! **Scenarios** ([`BatteryMpc::solve_scenarios`]): with S disturbance scenarios `ŵ^s` and
//! weights `p_s` (normalised to sum 1), minimise the expected objective `Σ_s p_s J(u^s, g^s, e^s)`
//! subject to every scenario's dynamics and bounds and one shared first charging decision
//! `u^s_0 = u_0` (two-stage, non-anticipative at τ = 0); `g`, `e` and `u^s_τ` for τ ≥ 1 are
//! per-scenario recourse. Because every scenario stays feasible for any `u_0 ∈ [0, 1]` (the
//! argument above), a scenario of weight 0 changes nothing and is left out of the QP. With one
//! scenario the QP is exactly the one of [`BatteryMpc::solve`], in the same layout.
//!
//! The QP is built once (per number of scenarios) in Clarabel's conic form (`A z + s = b`,
//! `s ≥ 0`), with presolve off; each solve only overwrites `q`, `b` and (for scenarios, whose
//! weights scale the `u²` terms) the values of `P` in place. The spill is substituted out:
//! `e_τ = x_τ + κη u_τ + ŵ_τ + g_τ − x_{τ+1} ≥ 0` is one inequality row, and `λ e_τ` goes into the
//! linear cost (its constant `λ (x_0 + Σ ŵ)` dropped), so there are no equality rows and a
//! fourth fewer variables — 1.6× faster than keeping `e` and the dynamics as equalities
//! (measured, S = 12, h = 24). Variables: `z = [u_0 | g^0_0 x^0_1 u^0_1 g^0_1 x^0_2 … | g^1_0 …]`
//! — the shared `u_0`, then each scenario's steps interleaved, so each scenario's block of the
//! KKT matrix is banded; rows per step `−u, u, −g, g, spill, −x, x` (no `u` rows at τ = 0).
//! If Clarabel does not return a solution (`Solved` or `AlmostSolved`), the returned plan is the
//! documented safe fallback: the previous plan's (expected) `u` shifted by one step (last entry
//! 0), or `u = 0` without a previous plan, completed to a feasible plan by the model rollout of
//! [`complete_plan`]. A plan never contains NaN.

use crate::error::{check_finite, check_result, MpcError, Result};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// Rows of the shared `u_0`: −u_0 ≤ 0, u_0 ≤ 1.
const U0_ROWS: usize = 2;
/// Rows of a scenario's step 0 (u_0 is shared): −g, g, spill ≥ 0, −x, x.
const STEP0_ROWS: usize = 5;
/// Rows of a scenario's step τ ≥ 1: −u, u, −g, g, spill ≥ 0, −x, x.
const STEP_ROWS: usize = 7;
/// Variables of a scenario's step 0 (g, x_1) and of a step τ ≥ 1 (u, g, x_{τ+1}).
const STEP0_VARS: usize = 2;
const STEP_VARS: usize = 3;
/// Solvers kept for scenario counts other than 1 (the count changes only when weights hit 0).
const SCENARIO_SOLVER_CACHE: usize = 4;

/// Parameters of the battery MPC (all validated by [`BatteryParams::validate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatteryParams {
    /// Prediction horizon h (steps), ≥ 1.
    pub horizon: usize,
    /// Usable energy capacity E_cap (kWh), > 0.
    pub capacity_kwh: f64,
    /// Maximum grid-charging power P_max (kW), > 0.
    pub max_power_kw: f64,
    /// Step length Δt (hours), > 0.
    pub dt_h: f64,
    /// Constant charging efficiency η the controller assumes, in (0, 1].
    pub efficiency: f64,
    /// Spill penalty λ (currency per unit of SoC spilled), ≥ 0.
    pub spill_penalty: f64,
    /// Regularization ρ on u² (currency), > 0.
    pub regularization: f64,
    /// Clarabel's iteration limit, in [1, [`BatteryParams::MAX_ITER_LIMIT`]].
    pub max_iter: u32,
}

/// The optional parameters of [`BatteryParams::with_options`]; `None` takes the default.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BatteryOptions {
    pub dt_h: Option<f64>,
    pub efficiency: Option<f64>,
    pub spill_penalty: Option<f64>,
    pub regularization: Option<f64>,
    /// Signed so that a negative request is reported as such, not wrapped.
    pub max_iter: Option<i64>,
}

impl BatteryParams {
    /// Default step length Δt (h).
    pub const DEFAULT_DT_H: f64 = 1.0;
    /// Default controller efficiency η.
    pub const DEFAULT_EFFICIENCY: f64 = 0.95;
    /// Default spill penalty λ (currency per SoC unit).
    pub const DEFAULT_SPILL_PENALTY: f64 = 0.01;
    /// Default regularization ρ (currency).
    pub const DEFAULT_REGULARIZATION: f64 = 1e-3;
    /// Default Clarabel iteration limit.
    pub const DEFAULT_MAX_ITER: u32 = 200;
    /// Largest accepted iteration limit (a guard against a typo turning a failure into a hang).
    pub const MAX_ITER_LIMIT: u32 = 100_000;

    /// Parameters with every optional one at its default.
    pub fn new(horizon: i64, capacity_kwh: f64, max_power_kw: f64) -> Result<Self> {
        Self::with_options(horizon, capacity_kwh, max_power_kw, BatteryOptions::default())
    }

    /// Parameters from the required three and the optional ones (`None` = default), validated.
    pub fn with_options(horizon: i64, capacity_kwh: f64, max_power_kw: f64, opts: BatteryOptions) -> Result<Self> {
        if horizon < 1 {
            return Err(MpcError::InvalidHorizon {
                arg: "horizon".into(),
                value: horizon,
            });
        }
        let max_iter = opts.max_iter.unwrap_or(Self::DEFAULT_MAX_ITER as i64);
        if !(1..=Self::MAX_ITER_LIMIT as i64).contains(&max_iter) {
            return Err(MpcError::param(
                "max_iter",
                format!("must lie in [1, {}], got {max_iter}", Self::MAX_ITER_LIMIT),
            ));
        }
        let p = BatteryParams {
            horizon: usize::try_from(horizon).map_err(|_| MpcError::param("horizon", "does not fit in usize"))?,
            capacity_kwh,
            max_power_kw,
            dt_h: opts.dt_h.unwrap_or(Self::DEFAULT_DT_H),
            efficiency: opts.efficiency.unwrap_or(Self::DEFAULT_EFFICIENCY),
            spill_penalty: opts.spill_penalty.unwrap_or(Self::DEFAULT_SPILL_PENALTY),
            regularization: opts.regularization.unwrap_or(Self::DEFAULT_REGULARIZATION),
            max_iter: max_iter as u32,
        };
        p.validate()?;
        Ok(p)
    }

    /// Checks every range (the fields are public, so a hand-built value is checked too).
    pub fn validate(&self) -> Result<()> {
        fn positive(arg: &str, v: f64) -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(MpcError::param(arg, format!("must be finite and > 0, got {v}")))
            }
        }
        if self.horizon < 1 {
            return Err(MpcError::InvalidHorizon {
                arg: "horizon".into(),
                value: self.horizon as i64,
            });
        }
        positive("capacity_kwh", self.capacity_kwh)?;
        positive("max_power_kw", self.max_power_kw)?;
        positive("dt_h", self.dt_h)?;
        positive("regularization", self.regularization)?;
        if !(self.efficiency.is_finite() && self.efficiency > 0.0 && self.efficiency <= 1.0) {
            return Err(MpcError::param(
                "efficiency",
                format!("must lie in (0, 1], got {}", self.efficiency),
            ));
        }
        if !(self.spill_penalty.is_finite() && self.spill_penalty >= 0.0) {
            return Err(MpcError::param(
                "spill_penalty",
                format!("must be finite and >= 0, got {}", self.spill_penalty),
            ));
        }
        if !(1..=Self::MAX_ITER_LIMIT).contains(&self.max_iter) {
            return Err(MpcError::param(
                "max_iter",
                format!("must lie in [1, {}], got {}", Self::MAX_ITER_LIMIT, self.max_iter),
            ));
        }
        Ok(())
    }

    /// κ = P_max Δt / E_cap: SoC added by one step of full-rate charging before losses.
    pub fn kappa(&self) -> f64 {
        self.max_power_kw * self.dt_h / self.capacity_kwh
    }
}

/// How a plan was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanStatus {
    /// Clarabel converged to its full tolerances.
    Solved,
    /// Clarabel converged to its reduced tolerances.
    AlmostSolved,
    /// Clarabel failed; the previous plan's u shifted by one step (see the module docs).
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
    /// The objective of the module docs at this plan.
    pub cost: f64,
    pub status: PlanStatus,
    /// Clarabel's own status (e.g. "Solved", "MaxIterations").
    pub solver_status: String,
    /// Interior-point iterations of this solve.
    pub iterations: u32,
}

/// The plan of [`BatteryMpc::solve_scenarios`]: one shared `u0`, one recourse plan per scenario.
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
    /// Per-scenario objective J_s (S,) of the module docs.
    pub scenario_costs: Vec<f64>,
    /// The expected objective Σ_s p_s J_s.
    pub cost: f64,
    pub status: PlanStatus,
    /// Clarabel's own status (e.g. "Solved", "MaxIterations").
    pub solver_status: String,
    /// Interior-point iterations of this solve.
    pub iterations: u32,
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

/// Index maps of the S-scenario QP (see the module docs for the layout).
#[derive(Debug, Clone, Copy)]
struct Layout {
    s: usize,
    h: usize,
}

impl Layout {
    fn vars_per_scenario(&self) -> usize {
        STEP0_VARS + STEP_VARS * (self.h - 1)
    }
    fn rows_per_scenario(&self) -> usize {
        STEP0_ROWS + STEP_ROWS * (self.h - 1)
    }
    fn n_vars(&self) -> usize {
        1 + self.s * self.vars_per_scenario()
    }
    fn n_rows(&self) -> usize {
        U0_ROWS + self.s * self.rows_per_scenario()
    }
    /// (u, g, x_{τ+1}) variable indices of scenario `s`, step `tau`; u of step 0 is the shared 0.
    fn vars(&self, s: usize, tau: usize) -> (usize, usize, usize) {
        let base = 1 + s * self.vars_per_scenario();
        if tau == 0 {
            (0, base, base + 1)
        } else {
            let b = base + STEP0_VARS + STEP_VARS * (tau - 1);
            (b, b + 1, b + 2)
        }
    }
    /// First row of scenario `s`'s step `tau` (rows −u, u only for τ ≥ 1).
    fn row(&self, s: usize, tau: usize) -> usize {
        let base = U0_ROWS + s * self.rows_per_scenario();
        if tau == 0 {
            base
        } else {
            base + STEP0_ROWS + STEP_ROWS * (tau - 1)
        }
    }
}

/// One Clarabel solver for a fixed scenario count, with its data vectors.
struct Qp {
    layout: Layout,
    solver: DefaultSolver<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    /// Values of P's diagonal, in CSC order (u_0, then u^s_τ for s, τ ≥ 1).
    p_vals: Vec<f64>,
    /// Set after a failed solve: the next solve rebuilds the solver from scratch.
    dirty: bool,
}

fn settings(max_iter: u32) -> DefaultSettings<f64> {
    // Presolve off so the constraint rows never change and `update_q` / `update_b` / `update_P`
    // apply. Tolerances 1e-10 (Clarabel's default 1e-8 leaves ~2e-6 relative objective error on
    // optima near 0; 1e-10 costs one more iteration and gives ~2e-8). Iterative refinement is
    // off: on this small, well-scaled KKT system it does not change the iterates' accuracy at
    // these tolerances (measured) and it costs a third of the solve time.
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .input_sparse_dropzeros(false)
        .max_iter(max_iter)
        .tol_gap_abs(1e-10)
        .tol_gap_rel(1e-10)
        .tol_feas(1e-10)
        .iterative_refinement_enable(false)
        .build()
        .expect("static Clarabel settings are valid")
}

/// The constraint matrix A in CSC form (every row in the nonnegative cone: `b − A z ≥ 0`);
/// see the module docs for the layout.
fn constraint_matrix(l: Layout, kappa_eta: f64) -> CscMatrix<f64> {
    let cap = l.s * (STEP_ROWS + 4) * l.h + U0_ROWS;
    let (mut rows, mut cols, mut vals) = (
        Vec::with_capacity(cap),
        Vec::with_capacity(cap),
        Vec::with_capacity(cap),
    );
    let mut put = |r: usize, c: usize, v: f64| {
        rows.push(r);
        cols.push(c);
        vals.push(v);
    };
    put(0, 0, -1.0);
    put(1, 0, 1.0);
    for s in 0..l.s {
        for tau in 0..l.h {
            let (u, g, x) = l.vars(s, tau);
            let mut r = l.row(s, tau);
            if tau > 0 {
                put(r, u, -1.0);
                put(r + 1, u, 1.0);
                r += 2;
            }
            put(r, g, -1.0);
            put(r + 1, g, 1.0);
            // spill e_τ = x_τ + κη u_τ + ŵ_τ + g_τ − x_{τ+1} ≥ 0  (x_0 moves to the right-hand side)
            put(r + 2, u, -kappa_eta);
            put(r + 2, g, -1.0);
            put(r + 2, x, 1.0);
            if tau > 0 {
                put(r + 2, l.vars(s, tau - 1).2, -1.0);
            }
            put(r + 3, x, -1.0);
            put(r + 4, x, 1.0);
        }
    }
    CscMatrix::new_from_triplets(l.n_rows(), l.n_vars(), rows, cols, vals)
}

/// The (upper-triangular, diagonal) quadratic term: one entry per u column, values `p_vals`.
fn cost_matrix(l: Layout, p_vals: &[f64]) -> CscMatrix<f64> {
    let mut rows = vec![0];
    for s in 0..l.s {
        rows.extend((1..l.h).map(|tau| l.vars(s, tau).0));
    }
    let cols = rows.clone();
    CscMatrix::new_from_triplets(l.n_vars(), l.n_vars(), rows, cols, p_vals.to_vec())
}

/// Writes the expected objective for normalised weights `weights`, with the spill substituted
/// (`λ e_τ = λ (x_τ + κη u_τ + ŵ_τ + g_τ − x_{τ+1})`, its constant part dropped): P's values
/// (2ρ on the shared u_0, since Σ p = 1; 2ρ p_s on u^s_τ) and q.
fn fill_cost(params: &BatteryParams, l: Layout, weights: &[f64], prices: &[f64], q: &mut [f64], p_vals: &mut [f64]) {
    let pdt = params.max_power_kw * params.dt_h;
    let (lam, ke) = (params.spill_penalty, params.kappa() * params.efficiency);
    let rho2 = 2.0 * params.regularization;
    q.fill(0.0);
    q[0] = prices[0] * pdt + lam * ke;
    p_vals[0] = rho2;
    let mut k = 1;
    for (s, &p) in weights.iter().enumerate() {
        for (tau, &c) in prices.iter().enumerate() {
            let (u, g, x) = l.vars(s, tau);
            if tau > 0 {
                q[u] = p * (c * pdt + lam * ke);
                p_vals[k] = p * rho2;
                k += 1;
            }
            q[g] = p * (c * params.capacity_kwh + lam);
            // x_{τ+1} enters e_τ with −1 and e_{τ+1} with +1: only the last SoC keeps a term.
            if tau + 1 == l.h {
                q[x] = -p * lam;
            }
        }
    }
}

/// Writes b: the bounds and the spill rows' right-hand sides (ŵ^s_τ, plus x_0 at τ = 0).
fn fill_b(l: Layout, soc: f64, w_scen: &[f64], b: &mut [f64]) {
    b[0] = 0.0;
    b[1] = 1.0;
    for s in 0..l.s {
        for tau in 0..l.h {
            let w = w_scen[s * l.h + tau];
            let mut r = l.row(s, tau);
            if tau > 0 {
                b[r] = 0.0;
                b[r + 1] = 1.0;
                r += 2;
            }
            let spill_rhs = w + if tau == 0 { soc } else { 0.0 };
            b[r..r + STEP0_ROWS].copy_from_slice(&[0.0, (-w).max(0.0), spill_rhs, 0.0, 1.0]);
        }
    }
}

impl Qp {
    /// Builds the solver for `s` scenarios with placeholder data of typical scale (uniform
    /// weights, price 1, ŵ = 0, x_0 = 0.5); every solve overwrites it.
    fn new(params: &BatteryParams, s: usize) -> Result<Self> {
        let layout = Layout { s, h: params.horizon };
        Ok(Qp {
            layout,
            solver: placeholder_solver(params, layout)?,
            q: vec![0.0; layout.n_vars()],
            b: vec![0.0; layout.n_rows()],
            p_vals: vec![0.0; 1 + s * (params.horizon - 1)],
            dirty: false,
        })
    }

    fn build(
        params: &BatteryParams,
        layout: Layout,
        p_vals: &[f64],
        q: &[f64],
        b: &[f64],
    ) -> Result<DefaultSolver<f64>> {
        let a = constraint_matrix(layout, params.kappa() * params.efficiency);
        let p = cost_matrix(layout, p_vals);
        let cones = [SupportedConeT::NonnegativeConeT(layout.n_rows())];
        DefaultSolver::new(&p, q, &a, b, &cones, settings(params.max_iter)).map_err(|e| MpcError::Solver {
            status: format!("setup failed: {e}"),
        })
    }

    /// Solves with the given (positive, normalised) weights; returns Clarabel's status.
    fn solve(
        &mut self,
        params: &BatteryParams,
        soc: f64,
        w_scen: &[f64],
        weights: &[f64],
        prices: &[f64],
    ) -> Result<SolverStatus> {
        let l = self.layout;
        fill_cost(params, l, weights, prices, &mut self.q, &mut self.p_vals);
        fill_b(l, soc, w_scen, &mut self.b);
        let updated = !self.dirty
            && self.solver.update_P(&self.p_vals).is_ok()
            && self.solver.update_q(&self.q).is_ok()
            && self.solver.update_b(&self.b).is_ok();
        if !updated {
            self.solver = Self::build(params, l, &self.p_vals, &self.q, &self.b)?;
            self.dirty = false;
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        let ok = matches!(sol.status, SolverStatus::Solved | SolverStatus::AlmostSolved)
            && sol.x.iter().all(|v| v.is_finite());
        if !ok {
            self.dirty = true;
        }
        Ok(sol.status)
    }

    fn iterations(&self) -> u32 {
        self.solver.solution.iterations
    }

    /// Scenario `s`'s (u, g, e, x_1..x_h) read from the solution: round-off (|violation| ~ 1e-9)
    /// clipped back into the bounds, the spill recomputed from the dynamics at those values.
    fn extract(
        &self,
        params: &BatteryParams,
        s: usize,
        soc: f64,
        w: &[f64],
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let (l, z) = (self.layout, &self.solver.solution.x);
        let ke = params.kappa() * params.efficiency;
        let mut out = (
            Vec::with_capacity(l.h),
            Vec::with_capacity(l.h),
            Vec::with_capacity(l.h),
            Vec::with_capacity(l.h),
        );
        let mut prev = soc;
        for (tau, &wt) in w.iter().enumerate() {
            let (u, g, x) = l.vars(s, tau);
            let (ut, gt, xt) = (
                z[u].clamp(0.0, 1.0),
                z[g].clamp(0.0, (-wt).max(0.0)),
                z[x].clamp(0.0, 1.0),
            );
            out.0.push(ut);
            out.1.push(gt);
            out.2.push((prev + ke * ut + wt + gt - xt).max(0.0));
            out.3.push(xt);
            prev = xt;
        }
        out
    }
}

fn placeholder_solver(params: &BatteryParams, l: Layout) -> Result<DefaultSolver<f64>> {
    let mut q = vec![0.0; l.n_vars()];
    let mut b = vec![0.0; l.n_rows()];
    let mut p_vals = vec![0.0; 1 + l.s * (l.h - 1)];
    let weights = vec![1.0 / l.s as f64; l.s];
    fill_cost(params, l, &weights, &vec![1.0; l.h], &mut q, &mut p_vals);
    fill_b(l, 0.5, &vec![0.0; l.s * l.h], &mut b);
    Qp::build(params, l, &p_vals, &q, &b)
}

/// The battery MPC: Clarabel solvers built once, updated in place per solve.
pub struct BatteryMpc {
    params: BatteryParams,
    /// The one-scenario QP: [`solve`](Self::solve), and scenario solves with one positive weight.
    single: Qp,
    /// QPs for other scenario counts, most recently used last.
    multi: Vec<Qp>,
    /// The last plan's (expected) charging profile, for the shifted fallback.
    previous_u: Option<Vec<f64>>,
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

    fn check_soc(soc: f64) -> Result<()> {
        if soc.is_finite() && (0.0..=1.0).contains(&soc) {
            Ok(())
        } else {
            Err(MpcError::param("soc", format!("must lie in [0, 1], got {soc}")))
        }
    }

    fn check_prices(&self, prices: &[f64]) -> Result<()> {
        let h = self.params.horizon;
        if prices.len() != h {
            return Err(MpcError::shape(
                "prices",
                format!("has length {}, expected the horizon {h}", prices.len()),
            ));
        }
        check_finite("prices", prices)
    }

    /// Checks the arguments of [`solve`](Self::solve).
    pub fn check_inputs(&self, soc: f64, w_hat: &[f64], prices: &[f64]) -> Result<()> {
        let h = self.params.horizon;
        Self::check_soc(soc)?;
        if w_hat.len() != h {
            return Err(MpcError::shape(
                "w_hat",
                format!("has length {}, expected the horizon {h}", w_hat.len()),
            ));
        }
        self.check_prices(prices)?;
        check_finite("w_hat", w_hat)?;
        Ok(())
    }

    /// Checks the arguments of [`solve_scenarios`](Self::solve_scenarios) and returns the
    /// normalised weights.
    pub fn check_scenario_inputs(
        &self,
        soc: f64,
        w_scen: &[f64],
        scenarios: usize,
        weights: &[f64],
        prices: &[f64],
    ) -> Result<Vec<f64>> {
        let h = self.params.horizon;
        Self::check_soc(soc)?;
        if scenarios == 0 {
            return Err(MpcError::shape(
                "w_scen",
                "has no scenarios (S = 0); at least one is needed",
            ));
        }
        if w_scen.len() != scenarios * h {
            return Err(MpcError::shape(
                "w_scen",
                format!("has {} values, expected S x h = {scenarios} x {h}", w_scen.len()),
            ));
        }
        if weights.len() != scenarios {
            return Err(MpcError::shape(
                "weights",
                format!(
                    "has length {}, expected the number of scenarios S = {scenarios}",
                    weights.len()
                ),
            ));
        }
        self.check_prices(prices)?;
        check_finite("w_scen", w_scen)?;
        check_finite("weights", weights)?;
        if let Some((i, v)) = weights.iter().enumerate().find(|(_, v)| **v < 0.0) {
            return Err(MpcError::param(
                "weights",
                format!("must be >= 0, got {v} at index {i}"),
            ));
        }
        // Divide by the largest first so that huge finite weights cannot overflow the sum.
        let top = weights.iter().fold(0.0_f64, |a, &b| a.max(b));
        if top <= 0.0 {
            return Err(MpcError::param(
                "weights",
                "sum to 0; at least one weight must be positive",
            ));
        }
        let scaled: Vec<f64> = weights.iter().map(|w| w / top).collect();
        let total: f64 = scaled.iter().sum();
        Ok(scaled.iter().map(|w| w / total).collect())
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
            Some(ok) => {
                let (u, g, e, x1) = self.single.extract(&self.params, 0, soc, w_hat);
                let mut x = Vec::with_capacity(x1.len() + 1);
                x.push(soc);
                x.extend(x1);
                let cost = plan_cost(&self.params, &u, &g, &e, prices);
                BatteryPlan {
                    u,
                    soc: x,
                    grid_serve: g,
                    spill: e,
                    cost,
                    status: ok,
                    solver_status: String::new(),
                    iterations: 0,
                }
            }
            None => {
                let (u, fb) = self.fallback_u();
                complete_plan(&self.params, soc, &u, w_hat, prices, fb)
            }
        };
        plan.solver_status = format!("{status:?}");
        plan.iterations = self.single.iterations();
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

    /// Two-stage scenario plan (module docs): `w_scen` (S, h) row-major SoC-unit scenarios,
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
                    let w = &w_scen[s * h..(s + 1) * h];
                    let (u, g, e, x1) = qp.extract(&params, k, soc, w);
                    let mut x = Vec::with_capacity(h + 1);
                    x.push(soc);
                    x.extend(x1);
                    let cost = plan_cost(&params, &u, &g, &e, prices);
                    rows[s] = Some(BatteryPlan {
                        u,
                        soc: x,
                        grid_serve: g,
                        spill: e,
                        cost,
                        status: ok,
                        solver_status: String::new(),
                        iterations: 0,
                    });
                }
                let u0 = qp.solver.solution.x[0].clamp(0.0, 1.0);
                (u0, ok)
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
            status: status_out,
            solver_status: format!("{status:?}"),
            iterations,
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
        status,
        solver_status: String::new(),
        iterations: 0,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn params(h: usize) -> BatteryParams {
        let opts = BatteryOptions {
            efficiency: Some(0.95),
            spill_penalty: Some(0.01),
            regularization: Some(1e-3),
            ..Default::default()
        };
        BatteryParams::with_options(h as i64, 13.5, 5.0, opts).unwrap()
    }

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
    }

    #[test]
    fn matrices_are_well_formed() {
        for h in [1, 2, 5, 24] {
            for s in [1, 2, 7] {
                let l = Layout { s, h };
                let a = constraint_matrix(l, 0.3);
                a.check_format().unwrap();
                // per scenario: step 0 has 7 entries (g, x: two bounds and the spill row each; the
                // shared u_0's spill entry), a later step 9 plus its link x_τ → spill row τ+1;
                // u_0's two bound entries once
                assert_eq!(a.nnz(), s * (7 + 10 * (h - 1)) + 2, "s={s} h={h}");
                assert_eq!((a.m, a.n), (2 + s * (7 * h - 2), 1 + s * (3 * h - 1)));
                let p = cost_matrix(l, &vec![1.0; 1 + s * (h - 1)]);
                p.check_format().unwrap();
                assert_eq!(p.nnz(), 1 + s * (h - 1));
            }
        }
    }

    #[test]
    fn one_scenario_layout_is_the_interleaved_single_qp() {
        // u_0 g_0 x_1 u_1 g_1 x_2 ...: variable 3τ + k; rows −u, u, −g, g, spill, −x, x at 7τ + k.
        let l = Layout { s: 1, h: 5 };
        for tau in 0..5 {
            assert_eq!(l.vars(0, tau), (3 * tau, 3 * tau + 1, 3 * tau + 2));
            assert_eq!(l.row(0, tau), 7 * tau + if tau == 0 { 2 } else { 0 });
        }
    }

    #[test]
    fn substituted_objective_equals_the_plan_cost() {
        // q'z + z'Pz/2 plus the dropped constant λ Σ_s p_s (x_0 + Σ_τ ŵ^s_τ) is the objective.
        let h = 6;
        let prm = params(h);
        let l = Layout { s: 2, h };
        let mut seed = 3u64;
        let w: Vec<f64> = (0..2 * h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
        let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
        let p = [0.3, 0.7];
        let mut mpc = BatteryMpc::new(prm).unwrap();
        let plan = mpc.solve_scenarios(0.4, &w, 2, &p, &c).unwrap();
        let (mut q, mut pv) = (vec![0.0; l.n_vars()], vec![0.0; 1 + 2 * (h - 1)]);
        fill_cost(&prm, l, &p, &c, &mut q, &mut pv);
        let mut z = vec![0.0; l.n_vars()];
        for s in 0..2 {
            for tau in 0..h {
                let (u, g, x) = l.vars(s, tau);
                z[u] = plan.u[s * h + tau];
                z[g] = plan.grid_serve[s * h + tau];
                z[x] = plan.soc[s * (h + 1) + tau + 1];
            }
        }
        let pmat = cost_matrix(l, &pv);
        let quad: f64 = (0..pmat.n)
            .map(|j| pmat.nzval[pmat.colptr[j]..pmat.colptr[j + 1]].iter().sum::<f64>() * z[j] * z[j])
            .sum();
        let lin: f64 = q.iter().zip(&z).map(|(a, b)| a * b).sum();
        let constant: f64 = (0..2)
            .map(|s| p[s] * prm.spill_penalty * (0.4 + w[s * h..(s + 1) * h].iter().sum::<f64>()))
            .sum();
        assert!(
            (lin + 0.5 * quad + constant - plan.cost).abs() < 1e-9,
            "{} vs {}",
            lin + 0.5 * quad + constant,
            plan.cost
        );
    }

    #[test]
    fn plan_is_feasible_and_beats_the_zero_plan() {
        let mut seed = 7u64;
        for h in [1, 3, 24] {
            let prm = params(h);
            let mut mpc = BatteryMpc::new(prm).unwrap();
            for _ in 0..20 {
                let soc = lcg(&mut seed);
                let w: Vec<f64> = (0..h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
                let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
                let p = mpc.solve(soc, &w, &c).unwrap();
                assert_eq!(p.status, PlanStatus::Solved, "{}", p.solver_status);
                let ke = prm.kappa() * prm.efficiency;
                for (t, &wt) in w.iter().enumerate() {
                    let next = p.soc[t] + ke * p.u[t] + wt + p.grid_serve[t] - p.spill[t];
                    assert!(
                        (next - p.soc[t + 1]).abs() < 1e-6,
                        "dynamics residual {}",
                        next - p.soc[t + 1]
                    );
                    assert!(p.grid_serve[t] <= (-wt).max(0.0) + 1e-12);
                }
                let zero = complete_plan(&prm, soc, &vec![0.0; h], &w, &c, PlanStatus::FallbackZero);
                assert!(p.cost <= zero.cost + 1e-6, "{} > {}", p.cost, zero.cost);
            }
        }
    }

    #[test]
    fn scenario_plan_is_feasible_and_consistent() {
        let mut seed = 11u64;
        let h = 12;
        let prm = params(h);
        let ke = prm.kappa() * prm.efficiency;
        let mut mpc = BatteryMpc::new(prm).unwrap();
        for s in [1, 2, 5] {
            let soc = lcg(&mut seed);
            let w: Vec<f64> = (0..s * h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
            let p: Vec<f64> = (0..s).map(|_| lcg(&mut seed) + 0.1).collect();
            let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
            let plan = mpc.solve_scenarios(soc, &w, s, &p, &c).unwrap();
            assert_eq!(plan.status, PlanStatus::Solved, "{}", plan.solver_status);
            assert!((plan.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
            let mut expected = 0.0;
            for k in 0..s {
                assert_eq!(plan.u[k * h], plan.u0);
                assert_eq!(plan.soc[k * (h + 1)], soc);
                for t in 0..h {
                    let (x0, x1) = (plan.soc[k * (h + 1) + t], plan.soc[k * (h + 1) + t + 1]);
                    let next =
                        x0 + ke * plan.u[k * h + t] + w[k * h + t] + plan.grid_serve[k * h + t] - plan.spill[k * h + t];
                    assert!(
                        (next - x1).abs() < 1e-6,
                        "scenario {k} step {t}: residual {}",
                        next - x1
                    );
                }
                expected += plan.weights[k] * plan.scenario_costs[k];
            }
            assert!((expected - plan.cost).abs() <= 1e-12 * plan.cost.abs().max(1.0));
            // Sharing u0 can only cost: the plan never beats the perfect-information bound
            // Σ p_s J*_s (each scenario solved on its own).
            let mut bound = 0.0;
            for k in 0..s {
                bound += plan.weights[k] * mpc.solve(soc, &w[k * h..(k + 1) * h], &c).unwrap().cost;
            }
            assert!(plan.cost >= bound - 1e-7, "{} < {}", plan.cost, bound);
        }
    }

    #[test]
    fn one_scenario_equals_solve_and_zero_weights_drop_out() {
        let mut seed = 5u64;
        let h = 24;
        let mut mpc = BatteryMpc::new(params(h)).unwrap();
        for _ in 0..5 {
            let soc = lcg(&mut seed);
            let w: Vec<f64> = (0..3 * h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
            let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
            let single = mpc.solve(soc, &w[h..2 * h], &c).unwrap();
            let one = mpc.solve_scenarios(soc, &w[h..2 * h], 1, &[3.0], &c).unwrap();
            assert_eq!(one.u, single.u);
            assert_eq!(one.cost, single.cost);
            let masked = mpc.solve_scenarios(soc, &w, 3, &[0.0, 2.0, 0.0], &c).unwrap();
            assert_eq!(masked.u0, single.u[0]);
            assert_eq!(masked.cost, single.cost);
            assert_eq!(masked.scenario_costs[1], single.cost);
            assert_eq!(&masked.u[h..2 * h], &single.u[..]);
            assert_eq!(masked.weights, vec![0.0, 1.0, 0.0]);
            // zero-weight rows are feasible plans that start with u0
            assert_eq!(masked.u[0], masked.u0);
            assert!(masked.soc.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }

    #[test]
    fn failure_falls_back_without_nan() {
        let mut prm = params(24);
        let mut good = BatteryMpc::new(prm).unwrap();
        let w: Vec<f64> = (0..24).map(|t| if t < 8 { -0.05 } else { -0.1 }).collect();
        let c: Vec<f64> = (0..24).map(|t| if t < 8 { 0.3 } else { 1.2 }).collect();
        let first = good.solve(0.1, &w, &c).unwrap();
        prm.max_iter = 1;
        let mut bad = BatteryMpc::new(prm).unwrap();
        let p = bad.solve(0.1, &w, &c).unwrap();
        assert_eq!(p.status, PlanStatus::FallbackZero);
        assert!(p.u.iter().all(|&v| v == 0.0));
        bad.previous_u = Some(first.u.clone());
        let p = bad.solve(0.1, &w, &c).unwrap();
        assert_eq!(p.status, PlanStatus::FallbackShifted);
        assert_eq!(&p.u[..23], &first.u[1..]);
        assert!(p.soc.iter().chain(&p.grid_serve).chain(&p.spill).all(|v| v.is_finite()));
        assert!(p.soc.iter().all(|v| (0.0..=1.0).contains(v)));
        // scenarios: the same fallback, per scenario
        bad.reset();
        let w2: Vec<f64> = w.iter().chain(w.iter()).map(|v| v * 1.5).collect();
        let sp = bad.solve_scenarios(0.1, &w2, 2, &[1.0, 1.0], &c).unwrap();
        assert_eq!(sp.status, PlanStatus::FallbackZero);
        assert_eq!(sp.u0, 0.0);
        assert!(sp.soc.iter().all(|v| (0.0..=1.0).contains(v) && v.is_finite()));
        bad.previous_u = Some(first.u.clone());
        let sp = bad.solve_scenarios(0.1, &w2, 2, &[1.0, 1.0], &c).unwrap();
        assert_eq!(sp.status, PlanStatus::FallbackShifted);
        assert_eq!(sp.u0, first.u[1]);
    }

    #[test]
    fn defaults_and_ranges_live_in_the_params() {
        let p = BatteryParams::new(4, 10.0, 2.0).unwrap();
        assert_eq!(
            (p.dt_h, p.efficiency, p.spill_penalty, p.regularization, p.max_iter),
            (1.0, 0.95, 0.01, 1e-3, 200)
        );
        let with = |opts: BatteryOptions| BatteryParams::with_options(4, 10.0, 2.0, opts);
        assert!(with(BatteryOptions {
            max_iter: Some(100_000),
            ..Default::default()
        })
        .is_ok());
        for bad in [0, -1, 100_001, i64::MAX] {
            let err = with(BatteryOptions {
                max_iter: Some(bad),
                ..Default::default()
            })
            .unwrap_err();
            assert!(
                matches!(&err, MpcError::InvalidParameter { arg, .. } if arg == "max_iter"),
                "{err}"
            );
        }
        let mut hand = p;
        hand.max_iter = 200_000;
        assert!(hand.validate().is_err());
        assert!(BatteryMpc::new(hand).is_err());
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let with = |h: i64, cap: f64, eta: f64| {
            BatteryParams::with_options(
                h,
                cap,
                1.0,
                BatteryOptions {
                    efficiency: Some(eta),
                    ..Default::default()
                },
            )
        };
        assert!(matches!(with(0, 1.0, 0.9), Err(MpcError::InvalidHorizon { .. })));
        assert!(matches!(with(3, 0.0, 0.9), Err(MpcError::InvalidParameter { .. })));
        assert!(matches!(with(3, 1.0, 1.1), Err(MpcError::InvalidParameter { .. })));
        let mut mpc = BatteryMpc::new(params(3)).unwrap();
        assert!(matches!(
            mpc.solve(1.5, &[0.0; 3], &[1.0; 3]),
            Err(MpcError::InvalidParameter { .. })
        ));
        assert!(matches!(
            mpc.solve(0.5, &[0.0; 2], &[1.0; 3]),
            Err(MpcError::Shape { .. })
        ));
        assert!(matches!(
            mpc.solve(0.5, &[0.0; 3], &[1.0, f64::NAN, 1.0]),
            Err(MpcError::NonFinite { .. })
        ));
        let arg_of = |r: Result<ScenarioPlan>| match r.unwrap_err() {
            MpcError::Shape { arg, .. } | MpcError::NonFinite { arg, .. } | MpcError::InvalidParameter { arg, .. } => {
                arg
            }
            other => panic!("unexpected {other}"),
        };
        let w = [0.0; 6];
        assert_eq!(arg_of(mpc.solve_scenarios(0.5, &[], 0, &[], &[1.0; 3])), "w_scen");
        assert_eq!(
            arg_of(mpc.solve_scenarios(0.5, &w[..5], 2, &[1.0, 1.0], &[1.0; 3])),
            "w_scen"
        );
        assert_eq!(arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0], &[1.0; 3])), "weights");
        assert_eq!(
            arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0, -0.1], &[1.0; 3])),
            "weights"
        );
        assert_eq!(
            arg_of(mpc.solve_scenarios(0.5, &w, 2, &[0.0, 0.0], &[1.0; 3])),
            "weights"
        );
        assert_eq!(
            arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0, f64::NAN], &[1.0; 3])),
            "weights"
        );
        assert_eq!(
            arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0, 1.0], &[1.0; 4])),
            "prices"
        );
        assert_eq!(arg_of(mpc.solve_scenarios(2.0, &w, 2, &[1.0, 1.0], &[1.0; 3])), "soc");
        let mut wn = w;
        wn[4] = f64::INFINITY;
        assert_eq!(
            arg_of(mpc.solve_scenarios(0.5, &wn, 2, &[1.0, 1.0], &[1.0; 3])),
            "w_scen"
        );
        // huge finite weights normalise without overflow
        let p = mpc
            .solve_scenarios(0.5, &w, 2, &[f64::MAX, f64::MAX], &[1.0; 3])
            .unwrap();
        assert_eq!(p.weights, vec![0.5, 0.5]);
    }
}
