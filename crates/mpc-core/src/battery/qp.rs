//! One Clarabel solver for a fixed scenario count: built once, updated in place per solve,
//! rebuilt after a failure; and reading a scenario's plan back from its solution.

use super::layout::Layout;
use super::matrices::{constraint_matrix, cost_matrix, fill_b, fill_cost};
use super::params::BatteryParams;
use super::plan::{plan_cost, BatteryPlan, PlanInfo, PlanStatus};
use crate::error::{MpcError, Result};
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// One Clarabel solver for a fixed scenario count, with its data vectors.
pub(super) struct Qp {
    pub(super) layout: Layout,
    solver: DefaultSolver<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    /// Values of P's diagonal, in CSC order (u_0, then u^s_τ for s, τ ≥ 1).
    p_vals: Vec<f64>,
    /// Set after a failed solve: the next solve rebuilds the solver from scratch.
    pub(super) dirty: bool,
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

impl Qp {
    /// Builds the solver for `s` scenarios with placeholder data of typical scale (uniform
    /// weights, price 1, ŵ = 0, x_0 = 0.5); every solve overwrites it.
    pub(super) fn new(params: &BatteryParams, s: usize) -> Result<Self> {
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
    pub(super) fn solve(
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

    pub(super) fn iterations(&self) -> u32 {
        self.solver.solution.iterations
    }

    /// The shared first charging rate of the solution, clipped into [0, 1].
    pub(super) fn u0(&self) -> f64 {
        self.solver.solution.x[0].clamp(0.0, 1.0)
    }

    /// Scenario `s`'s plan read from the solution (`w` its disturbances, `prices` for the cost):
    /// round-off (|violation| ~ 1e-9) clipped back into the bounds, the spill recomputed from the
    /// dynamics at those values.
    pub(super) fn plan(
        &self,
        params: &BatteryParams,
        s: usize,
        soc: f64,
        w: &[f64],
        prices: &[f64],
        status: PlanStatus,
    ) -> BatteryPlan {
        let (l, z) = (self.layout, &self.solver.solution.x);
        let ke = params.kappa() * params.efficiency;
        let (mut us, mut gs, mut es) = (
            Vec::with_capacity(l.h),
            Vec::with_capacity(l.h),
            Vec::with_capacity(l.h),
        );
        let mut xs = Vec::with_capacity(l.h + 1);
        xs.push(soc);
        let mut prev = soc;
        for (tau, &wt) in w.iter().enumerate() {
            let (u, g, x) = l.vars(s, tau);
            let (ut, gt, xt) = (
                z[u].clamp(0.0, 1.0),
                z[g].clamp(0.0, (-wt).max(0.0)),
                z[x].clamp(0.0, 1.0),
            );
            us.push(ut);
            gs.push(gt);
            es.push((prev + ke * ut + wt + gt - xt).max(0.0));
            xs.push(xt);
            prev = xt;
        }
        let cost = plan_cost(params, &us, &gs, &es, prices);
        BatteryPlan {
            u: us,
            soc: xs,
            grid_serve: gs,
            spill: es,
            cost,
            info: PlanInfo::new(status),
        }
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
