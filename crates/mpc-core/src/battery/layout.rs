//! Index maps of the S-scenario QP: which variable and which constraint row belong to which
//! scenario and step (the layout is described in the module docs of `battery`).

/// Rows of the shared `u_0`: −u_0 ≤ 0, u_0 ≤ 1.
pub(super) const U0_ROWS: usize = 2;
/// Rows of a scenario's step 0 (u_0 is shared): −g, g, spill ≥ 0, −x, x.
pub(super) const STEP0_ROWS: usize = 5;
/// Rows of a scenario's step τ ≥ 1: −u, u, −g, g, spill ≥ 0, −x, x.
pub(super) const STEP_ROWS: usize = 7;
/// Variables of a scenario's step 0 (g, x_1) and of a step τ ≥ 1 (u, g, x_{τ+1}).
const STEP0_VARS: usize = 2;
const STEP_VARS: usize = 3;

/// Index maps of the S-scenario QP.
#[derive(Debug, Clone, Copy)]
pub(super) struct Layout {
    /// Scenarios in the QP (those of positive weight).
    pub(super) s: usize,
    /// Horizon h.
    pub(super) h: usize,
}

impl Layout {
    pub(super) fn vars_per_scenario(&self) -> usize {
        STEP0_VARS + STEP_VARS * (self.h - 1)
    }
    pub(super) fn rows_per_scenario(&self) -> usize {
        STEP0_ROWS + STEP_ROWS * (self.h - 1)
    }
    pub(super) fn n_vars(&self) -> usize {
        1 + self.s * self.vars_per_scenario()
    }
    pub(super) fn n_rows(&self) -> usize {
        U0_ROWS + self.s * self.rows_per_scenario()
    }
    /// (u, g, x_{τ+1}) variable indices of scenario `s`, step `tau`; u of step 0 is the shared 0.
    pub(super) fn vars(&self, s: usize, tau: usize) -> (usize, usize, usize) {
        let base = 1 + s * self.vars_per_scenario();
        if tau == 0 {
            (0, base, base + 1)
        } else {
            let b = base + STEP0_VARS + STEP_VARS * (tau - 1);
            (b, b + 1, b + 2)
        }
    }
    /// First row of scenario `s`'s step `tau` (rows −u, u only for τ ≥ 1).
    pub(super) fn row(&self, s: usize, tau: usize) -> usize {
        let base = U0_ROWS + s * self.rows_per_scenario();
        if tau == 0 {
            base
        } else {
            base + STEP0_ROWS + STEP_ROWS * (tau - 1)
        }
    }
}
