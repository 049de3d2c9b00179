//! The QP's data in Clarabel's conic form: the constraint matrix A and the quadratic term P
//! (built once per layout), and the vectors q, b and P's values that every solve rewrites.

use super::layout::{Layout, STEP0_ROWS, STEP_ROWS, U0_ROWS};
use super::params::BatteryParams;
use clarabel::algebra::CscMatrix;

/// The constraint matrix A in CSC form (every row in the nonnegative cone: `b − A z ≥ 0`);
/// see the docs of `battery` for the layout.
pub(super) fn constraint_matrix(l: Layout, kappa_eta: f64) -> CscMatrix<f64> {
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
pub(super) fn cost_matrix(l: Layout, p_vals: &[f64]) -> CscMatrix<f64> {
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
pub(super) fn fill_cost(
    params: &BatteryParams,
    l: Layout,
    weights: &[f64],
    prices: &[f64],
    q: &mut [f64],
    p_vals: &mut [f64],
) {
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
pub(super) fn fill_b(l: Layout, soc: f64, w_scen: &[f64], b: &mut [f64]) {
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
