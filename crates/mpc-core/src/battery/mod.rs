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

mod inputs;
mod layout;
mod matrices;
mod mpc;
mod params;
mod plan;
mod qp;

pub use mpc::BatteryMpc;
pub use params::{BatteryOptions, BatteryParams};
pub use plan::{complete_plan, plan_cost, BatteryPlan, PlanInfo, PlanStatus, ScenarioPlan};

#[cfg(test)]
mod tests;
