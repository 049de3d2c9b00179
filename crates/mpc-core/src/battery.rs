//! Constrained battery MPC (DESIGN §5), solved with Clarabel.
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
//! The QP is built once in Clarabel's conic form (`A z + s = b`, `s ∈ {0}^h × R_+^{7h}`,
//! variables interleaved per step `z = [u_0 g_0 e_0 x_1 u_1 ...]`, so the KKT matrix is banded)
//! with presolve off; each [`BatteryMpc::solve`] only overwrites `q` (prices) and `b`
//! (`x_0`, `ŵ`, the grid-serve bounds) in place. If Clarabel does not return a solution
//! (`Solved` or `AlmostSolved`), the returned plan is the documented safe fallback: the previous
//! plan's `u` shifted by one step (last entry 0), or `u = 0` without a previous plan, completed to a
//! feasible plan by the model rollout above. A plan never contains NaN.

use crate::error::{check_finite, MpcError, Result};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// Rows per step in the inequality block: -u, u, -g, g, -e, -x, x.
const INEQ_PER_STEP: usize = 7;
/// Variables per step: u, g, e, x_{τ+1}.
const VARS_PER_STEP: usize = 4;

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
    /// Clarabel's iteration limit (≥ 1).
    pub max_iter: u32,
}

impl BatteryParams {
    pub fn new(
        horizon: i64,
        capacity_kwh: f64,
        max_power_kw: f64,
        dt_h: f64,
        efficiency: f64,
        spill_penalty: f64,
        regularization: f64,
    ) -> Result<Self> {
        if horizon < 1 {
            return Err(MpcError::InvalidHorizon {
                arg: "horizon".into(),
                value: horizon,
            });
        }
        let p = BatteryParams {
            horizon: horizon as usize,
            capacity_kwh,
            max_power_kw,
            dt_h,
            efficiency,
            spill_penalty,
            regularization,
            max_iter: 200,
        };
        p.validate()?;
        Ok(p)
    }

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
        if self.max_iter < 1 {
            return Err(MpcError::param("max_iter", "must be >= 1"));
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

/// The battery MPC: one Clarabel solver built at construction, updated in place per solve.
pub struct BatteryMpc {
    params: BatteryParams,
    solver: DefaultSolver<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    previous: Option<BatteryPlan>,
    /// Set after a failed solve: the next solve rebuilds the solver from scratch.
    dirty: bool,
}

fn settings(max_iter: u32) -> DefaultSettings<f64> {
    // Presolve off so the constraint rows never change and `update_q` / `update_b` apply.
    // Tolerances 1e-10 (Clarabel's default 1e-8 leaves ~2e-6 relative objective error on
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

/// The constraint matrix A (8h × 4h) in CSC form; see the module docs for the layout.
fn constraint_matrix(h: usize, kappa_eta: f64) -> CscMatrix<f64> {
    let mut colptr = Vec::with_capacity(VARS_PER_STEP * h + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    let ineq = |tau: usize, k: usize| h + INEQ_PER_STEP * tau + k;
    for tau in 0..h {
        // u_τ
        rowval.extend([tau, ineq(tau, 0), ineq(tau, 1)]);
        nzval.extend([-kappa_eta, -1.0, 1.0]);
        colptr.push(rowval.len());
        // g_τ
        rowval.extend([tau, ineq(tau, 2), ineq(tau, 3)]);
        nzval.extend([-1.0, -1.0, 1.0]);
        colptr.push(rowval.len());
        // e_τ
        rowval.extend([tau, ineq(tau, 4)]);
        nzval.extend([1.0, -1.0]);
        colptr.push(rowval.len());
        // x_{τ+1}: +1 in its own dynamics row, -1 in the next one
        rowval.push(tau);
        nzval.push(1.0);
        if tau + 1 < h {
            rowval.push(tau + 1);
            nzval.push(-1.0);
        }
        rowval.extend([ineq(tau, 5), ineq(tau, 6)]);
        nzval.extend([-1.0, 1.0]);
        colptr.push(rowval.len());
    }
    CscMatrix::new(h * (1 + INEQ_PER_STEP), VARS_PER_STEP * h, colptr, rowval, nzval)
}

/// The (upper-triangular, diagonal) quadratic term: 2ρ on every u.
fn cost_matrix(h: usize, rho: f64) -> CscMatrix<f64> {
    // Column u_τ holds one diagonal entry; the g, e and x columns are empty.
    let mut colptr = vec![0];
    for tau in 0..h {
        colptr.extend([tau + 1; VARS_PER_STEP]);
    }
    let rowval = (0..h).map(|tau| VARS_PER_STEP * tau).collect();
    CscMatrix::new(VARS_PER_STEP * h, VARS_PER_STEP * h, colptr, rowval, vec![2.0 * rho; h])
}

impl BatteryMpc {
    pub fn new(params: BatteryParams) -> Result<Self> {
        params.validate()?;
        let h = params.horizon;
        let mut q = vec![0.0; VARS_PER_STEP * h];
        let mut b = vec![0.0; (1 + INEQ_PER_STEP) * h];
        // Placeholder data of typical scale (price 1, ŵ = 0, x_0 = 0.5); replaced on each solve.
        fill_q(&params, &vec![1.0; h], &mut q);
        fill_b(0.5, &vec![0.0; h], &mut b);
        let solver = build_solver(&params, &q, &b)?;
        Ok(BatteryMpc {
            params,
            solver,
            q,
            b,
            previous: None,
            dirty: false,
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
        self.previous = None;
    }

    /// The previous plan, if any.
    pub fn previous(&self) -> Option<&BatteryPlan> {
        self.previous.as_ref()
    }

    /// Checks the arguments of [`solve`](Self::solve).
    pub fn check_inputs(&self, soc: f64, w_hat: &[f64], prices: &[f64]) -> Result<()> {
        let h = self.params.horizon;
        if !(soc.is_finite() && (0.0..=1.0).contains(&soc)) {
            return Err(MpcError::param("soc", format!("must lie in [0, 1], got {soc}")));
        }
        if w_hat.len() != h {
            return Err(MpcError::shape(
                "w_hat",
                format!("has length {}, expected the horizon {h}", w_hat.len()),
            ));
        }
        if prices.len() != h {
            return Err(MpcError::shape(
                "prices",
                format!("has length {}, expected the horizon {h}", prices.len()),
            ));
        }
        check_finite("w_hat", w_hat)?;
        check_finite("prices", prices)?;
        Ok(())
    }

    /// Solves the QP at SoC `soc` with predictions `w_hat` (h,) and prices `prices` (h,).
    /// Input errors are returned; a solver failure is not an error but a fallback plan
    /// (see [`PlanStatus`]).
    pub fn solve(&mut self, soc: f64, w_hat: &[f64], prices: &[f64]) -> Result<BatteryPlan> {
        self.check_inputs(soc, w_hat, prices)?;
        fill_q(&self.params, prices, &mut self.q);
        fill_b(soc, w_hat, &mut self.b);
        let updated = if self.dirty {
            false
        } else {
            self.solver.update_q(&self.q).is_ok() && self.solver.update_b(&self.b).is_ok()
        };
        if !updated {
            self.solver = build_solver(&self.params, &self.q, &self.b)?;
            self.dirty = false;
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        let status = sol.status;
        let ok =
            matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) && sol.x.iter().all(|v| v.is_finite());
        let plan = if ok {
            self.extract(
                soc,
                w_hat,
                prices,
                if status == SolverStatus::Solved {
                    PlanStatus::Solved
                } else {
                    PlanStatus::AlmostSolved
                },
            )
        } else {
            self.dirty = true;
            self.fallback(soc, w_hat, prices)
        };
        let mut plan = plan;
        plan.solver_status = format!("{status:?}");
        plan.iterations = self.solver.solution.iterations;
        self.previous = Some(plan.clone());
        Ok(plan)
    }

    /// Reads Clarabel's solution, clipping round-off (|violation| ~ 1e-9) back into the bounds.
    fn extract(&self, soc: f64, w_hat: &[f64], prices: &[f64], status: PlanStatus) -> BatteryPlan {
        let h = self.params.horizon;
        let z = &self.solver.solution.x;
        let mut u = Vec::with_capacity(h);
        let mut g = Vec::with_capacity(h);
        let mut e = Vec::with_capacity(h);
        let mut x = Vec::with_capacity(h + 1);
        x.push(soc);
        for tau in 0..h {
            let base = VARS_PER_STEP * tau;
            u.push(z[base].clamp(0.0, 1.0));
            g.push(z[base + 1].clamp(0.0, (-w_hat[tau]).max(0.0)));
            e.push(z[base + 2].max(0.0));
            x.push(z[base + 3].clamp(0.0, 1.0));
        }
        let cost = plan_cost(&self.params, &u, &g, &e, prices);
        BatteryPlan {
            u,
            soc: x,
            grid_serve: g,
            spill: e,
            cost,
            status,
            solver_status: String::new(),
            iterations: 0,
        }
    }

    /// The safe fallback: previous u shifted (else 0), completed by the model rollout.
    fn fallback(&self, soc: f64, w_hat: &[f64], prices: &[f64]) -> BatteryPlan {
        let h = self.params.horizon;
        let (u, status) = match &self.previous {
            Some(prev) if prev.u.len() == h => {
                let mut u: Vec<f64> = prev.u[1..].to_vec();
                u.push(0.0);
                (u, PlanStatus::FallbackShifted)
            }
            _ => (vec![0.0; h], PlanStatus::FallbackZero),
        };
        let u: Vec<f64> = u
            .into_iter()
            .map(|v| if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 })
            .collect();
        complete_plan(&self.params, soc, &u, w_hat, prices, status)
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

fn fill_q(params: &BatteryParams, prices: &[f64], q: &mut [f64]) {
    let pdt = params.max_power_kw * params.dt_h;
    for (tau, &c) in prices.iter().enumerate() {
        let base = VARS_PER_STEP * tau;
        q[base] = c * pdt;
        q[base + 1] = c * params.capacity_kwh;
        q[base + 2] = params.spill_penalty;
        q[base + 3] = 0.0;
    }
}

fn fill_b(soc: f64, w_hat: &[f64], b: &mut [f64]) {
    let h = w_hat.len();
    for (tau, &w) in w_hat.iter().enumerate() {
        b[tau] = w + if tau == 0 { soc } else { 0.0 };
        let r = h + INEQ_PER_STEP * tau;
        b[r..r + INEQ_PER_STEP].copy_from_slice(&[0.0, 1.0, 0.0, (-w).max(0.0), 0.0, 0.0, 1.0]);
    }
}

fn build_solver(params: &BatteryParams, q: &[f64], b: &[f64]) -> Result<DefaultSolver<f64>> {
    let h = params.horizon;
    let a = constraint_matrix(h, params.kappa() * params.efficiency);
    let p = cost_matrix(h, params.regularization);
    let cones = [
        SupportedConeT::ZeroConeT(h),
        SupportedConeT::NonnegativeConeT(INEQ_PER_STEP * h),
    ];
    DefaultSolver::new(&p, q, &a, b, &cones, settings(params.max_iter)).map_err(|e| MpcError::Solver {
        status: format!("setup failed: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(h: usize) -> BatteryParams {
        BatteryParams::new(h as i64, 13.5, 5.0, 1.0, 0.95, 0.01, 1e-3).unwrap()
    }

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
    }

    #[test]
    fn matrices_are_well_formed() {
        for h in [1, 2, 5, 24] {
            let a = constraint_matrix(h, 0.3);
            a.check_format().unwrap();
            assert_eq!(a.nnz(), h * 11 + h - 1);
            let p = cost_matrix(h, 1e-3);
            p.check_format().unwrap();
            assert_eq!(p.nnz(), h);
        }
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
                for t in 0..h {
                    let next = p.soc[t] + ke * p.u[t] + w[t] + p.grid_serve[t] - p.spill[t];
                    assert!(
                        (next - p.soc[t + 1]).abs() < 1e-6,
                        "dynamics residual {}",
                        next - p.soc[t + 1]
                    );
                    assert!(p.grid_serve[t] <= (-w[t]).max(0.0) + 1e-12);
                }
                let zero = complete_plan(&prm, soc, &vec![0.0; h], &w, &c, PlanStatus::FallbackZero);
                assert!(p.cost <= zero.cost + 1e-6, "{} > {}", p.cost, zero.cost);
            }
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
        bad.previous = Some(first.clone());
        let p = bad.solve(0.1, &w, &c).unwrap();
        assert_eq!(p.status, PlanStatus::FallbackShifted);
        assert_eq!(&p.u[..23], &first.u[1..]);
        assert!(p.soc.iter().chain(&p.grid_serve).chain(&p.spill).all(|v| v.is_finite()));
        assert!(p.soc.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        assert!(matches!(
            BatteryParams::new(0, 1.0, 1.0, 1.0, 0.9, 0.0, 1e-3),
            Err(MpcError::InvalidHorizon { .. })
        ));
        assert!(matches!(
            BatteryParams::new(3, 0.0, 1.0, 1.0, 0.9, 0.0, 1e-3),
            Err(MpcError::InvalidParameter { .. })
        ));
        assert!(matches!(
            BatteryParams::new(3, 1.0, 1.0, 1.0, 1.1, 0.0, 1e-3),
            Err(MpcError::InvalidParameter { .. })
        ));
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
    }
}
