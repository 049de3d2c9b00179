//! Closed-form unconstrained LQ MPC with terminal cost P (the DARE solution).
//!
//! With predictions `w_hat_{t..t+h-1|t}` the finite-horizon problem with terminal cost `P` is
//! solved exactly by `u_t = -K x_t - sum_{j<h} G_j w_hat_{t+j|t}`, with `S = R + B'PB`,
//! `K = S^{-1} B'PA`, `F = A - BK` and `G_j = S^{-1} B' (F')^j P`. Everything is precomputed
//! once; `act` and the rollouts only do small mat-vec products on row-major buffers.

use nalgebra::DMatrix;

use crate::error::{check_finite, check_len, check_result, MpcError, Result};
use crate::linalg::{dot, symmetrize, to_row_major};
use crate::riccati::solve_dare;

/// A linear-quadratic MPC controller for `x+ = A x + B u + w`, cost `x'Qx + u'Ru`.
#[derive(Debug, Clone)]
pub struct LqMpc {
    pub(crate) n: usize,
    pub(crate) m: usize,
    pub(crate) horizon: usize,
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub q: DMatrix<f64>,
    pub r: DMatrix<f64>,
    pub p: DMatrix<f64>,
    pub s: DMatrix<f64>,
    pub k: DMatrix<f64>,
    pub f: DMatrix<f64>,
    pub h: DMatrix<f64>,
    // Row-major copies for the hot loops.
    pub(crate) a_rm: Vec<f64>,
    pub(crate) b_rm: Vec<f64>,
    pub(crate) q_rm: Vec<f64>,
    pub(crate) r_rm: Vec<f64>,
    pub(crate) p_rm: Vec<f64>,
    pub(crate) h_rm: Vec<f64>,
    pub(crate) k_rm: Vec<f64>,
    /// `F'` (n x n), for the backward recursion of the offline optimum.
    pub(crate) ft_rm: Vec<f64>,
    /// `S^{-1} B'` (m x n).
    pub(crate) sinv_bt_rm: Vec<f64>,
    /// `[G_0 G_1 ... G_{k-1}]` (m x k n, row-major): the feed-forward term is one dot product
    /// per input with the contiguous prediction row `w_hat[t]` (k n).
    pub(crate) gcat_rm: Vec<f64>,
    /// `(F')^j P`, j < horizon, each n x n, stacked.
    pub(crate) ftp_rm: Vec<f64>,
}

impl LqMpc {
    /// Solves the DARE and precomputes all gains. `horizon` is k >= 1.
    pub fn new(a: DMatrix<f64>, b: DMatrix<f64>, q: DMatrix<f64>, r: DMatrix<f64>, horizon: i64) -> Result<Self> {
        if horizon < 1 {
            return Err(MpcError::InvalidHorizon {
                arg: "horizon".into(),
                value: horizon,
            });
        }
        if horizon > 1_000_000 {
            return Err(MpcError::param(
                "horizon",
                format!("{horizon} is unreasonably large (max 1000000)"),
            ));
        }
        let horizon = horizon as usize;
        let p = solve_dare(&a, &b, &q, &r)?;
        let (n, m) = (a.nrows(), b.ncols());
        let q = symmetrize(&q);
        let r = symmetrize(&r);
        let s = symmetrize(&(&r + b.transpose() * &p * &b));
        let chol = s.clone().cholesky().ok_or_else(|| MpcError::NotPositiveDefinite {
            arg: "R + B'PB".into(),
            msg: "not positive definite".into(),
        })?;
        let sinv_bt = chol.solve(&b.transpose());
        let k = &sinv_bt * &p * &a;
        let f = &a - &b * &k;
        let h = symmetrize(&(&b * &sinv_bt));
        let ft = f.transpose();
        let kn = horizon * n;
        let mut gcat_rm = vec![0.0; m * kn];
        let mut ftp_rm = Vec::with_capacity(horizon * n * n);
        let mut ftj_p = p.clone();
        for j in 0..horizon {
            let g = &sinv_bt * &ftj_p; // G_j, m x n: block j of every row of gcat
            for i in 0..m {
                for c in 0..n {
                    gcat_rm[i * kn + j * n + c] = g[(i, c)];
                }
            }
            ftp_rm.extend(to_row_major(&ftj_p));
            ftj_p = &ft * &ftj_p;
        }
        Ok(LqMpc {
            gcat_rm,
            n,
            m,
            horizon,
            a_rm: to_row_major(&a),
            b_rm: to_row_major(&b),
            q_rm: to_row_major(&q),
            r_rm: to_row_major(&r),
            p_rm: to_row_major(&p),
            h_rm: to_row_major(&h),
            k_rm: to_row_major(&k),
            ft_rm: to_row_major(&ft),
            sinv_bt_rm: to_row_major(&sinv_bt),
            ftp_rm,
            a,
            b,
            q,
            r,
            p,
            s,
            k,
            f,
            h,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }
    pub fn m(&self) -> usize {
        self.m
    }
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Feed-forward gain `G_j` (m x n), row-major (a copy of block j of the stacked gains).
    pub fn gain(&self, j: usize) -> Vec<f64> {
        let kn = self.horizon * self.n;
        (0..self.m)
            .flat_map(|i| {
                self.gcat_rm[i * kn + j * self.n..i * kn + (j + 1) * self.n]
                    .iter()
                    .copied()
            })
            .collect()
    }

    /// Writes `u = -K x - sum_{j<h} G_j w_hat_j` into `u`; `w_hat` is h x n row-major, h <= horizon.
    /// No checks: the public entry points check shapes and values.
    #[inline]
    pub(crate) fn act_into(&self, x: &[f64], w_hat: &[f64], h: usize, u: &mut [f64]) {
        let (n, kn) = (self.n, self.horizon * self.n);
        let preds = &w_hat[..h * n];
        for (i, ui) in u.iter_mut().enumerate() {
            let krow = &self.k_rm[i * n..(i + 1) * n];
            let grow = &self.gcat_rm[i * kn..i * kn + h * n];
            *ui = -(dot(krow, x) + dot(grow, preds));
        }
    }

    /// The MPC input at state `x` (n,) with predictions `w_hat` (h x n row-major, 0 <= h <= k).
    pub fn act(&self, x: &[f64], w_hat: &[f64], h: usize) -> Result<Vec<f64>> {
        check_len("x", x.len(), &[self.n], "state dimension n")?;
        if h > self.horizon {
            return Err(MpcError::shape(
                "w_hat",
                format!("has {h} rows, more than the horizon {}", self.horizon),
            ));
        }
        check_len("w_hat", w_hat.len(), &[h, self.n], "h x n")?;
        check_finite("x", x)?;
        check_finite("w_hat", w_hat)?;
        let mut u = vec![0.0; self.m];
        self.act_into(x, w_hat, h, &mut u);
        check_result("act", &u)?;
        Ok(u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_horizon() {
        let one = DMatrix::from_element(1, 1, 1.0);
        assert!(matches!(
            LqMpc::new(one.clone(), one.clone(), one.clone(), one, 0),
            Err(MpcError::InvalidHorizon { .. })
        ));
    }

    #[test]
    fn scalar_act_matches_hand_computation() {
        // n = m = 1, k = 2: u = -K x - G0 w0 - G1 w1 with G_j = b f^j p / s.
        let (a, b, q, r) = (1.2, 0.5, 1.0, 0.1);
        let mpc = LqMpc::new(
            DMatrix::from_element(1, 1, a),
            DMatrix::from_element(1, 1, b),
            DMatrix::from_element(1, 1, q),
            DMatrix::from_element(1, 1, r),
            2,
        )
        .unwrap();
        let p = mpc.p[(0, 0)];
        let s = r + b * b * p;
        let k = b * p * a / s;
        let f = a - b * k;
        let u = mpc.act(&[0.3], &[0.1, -0.2], 2).unwrap()[0];
        let expect = -k * 0.3 - b * p / s * 0.1 - b * f * p / s * (-0.2);
        assert!((u - expect).abs() < 1e-14);
    }
}
