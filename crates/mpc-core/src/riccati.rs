//! Discrete algebraic Riccati equation `P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q` by the
//! structured doubling algorithm (SDA, Chu-Fan-Lin 2005): one LU and a few products per step,
//! quadratic convergence, no assumption that A is stable. The answer is verified (residual,
//! symmetry, closed-loop spectral radius) before it is returned.

use nalgebra::DMatrix;

use crate::error::{MpcError, Result};
use crate::linalg::{asymmetry, spectral_radius, symmetrize};

/// Largest relative residual accepted for a returned solution.
pub const RESIDUAL_TOL: f64 = 1e-8;
/// Largest relative asymmetry accepted for Q and R.
pub const SYMMETRY_TOL: f64 = 1e-10;
const MAX_ITER: usize = 200;

/// Checks the shapes and values of an LQ problem: A n x n, B n x m, Q n x n symmetric PSD,
/// R m x m symmetric PD, all finite. Returns `(n, m)`.
pub fn validate_lq(a: &DMatrix<f64>, b: &DMatrix<f64>, q: &DMatrix<f64>, r: &DMatrix<f64>) -> Result<(usize, usize)> {
    let n = a.nrows();
    if n == 0 || a.ncols() != n {
        return Err(MpcError::shape(
            "A",
            format!("must be square and non-empty, got {}x{}", a.nrows(), a.ncols()),
        ));
    }
    if b.nrows() != n || b.ncols() == 0 {
        return Err(MpcError::shape(
            "B",
            format!(
                "must be {n}xm with m >= 1 (A is {n}x{n}), got {}x{}",
                b.nrows(),
                b.ncols()
            ),
        ));
    }
    let m = b.ncols();
    if q.nrows() != n || q.ncols() != n {
        return Err(MpcError::shape(
            "Q",
            format!("must be {n}x{n}, got {}x{}", q.nrows(), q.ncols()),
        ));
    }
    if r.nrows() != m || r.ncols() != m {
        return Err(MpcError::shape(
            "R",
            format!("must be {m}x{m} (B has {m} columns), got {}x{}", r.nrows(), r.ncols()),
        ));
    }
    for (name, mat) in [("A", a), ("B", b), ("Q", q), ("R", r)] {
        if let Some(index) = mat.transpose().iter().position(|v| !v.is_finite()) {
            return Err(MpcError::NonFinite {
                arg: name.to_string(),
                index,
            });
        }
    }
    for (name, mat) in [("Q", q), ("R", r)] {
        let asym = asymmetry(mat);
        if asym > SYMMETRY_TOL {
            return Err(MpcError::NotPositiveDefinite {
                arg: name.to_string(),
                msg: format!("must be symmetric, relative asymmetry {asym:.3e}"),
            });
        }
    }
    let rs = symmetrize(r);
    let qs = symmetrize(q);
    for (name, mat) in [("Q", &qs), ("R", &rs)] {
        if !mat.iter().all(|v| v.is_finite()) {
            return Err(MpcError::Overflow {
                arg: name.into(),
                msg: "entries too large in magnitude (overflow)".into(),
            });
        }
    }
    if rs.clone().cholesky().is_none() {
        return Err(MpcError::NotPositiveDefinite {
            arg: "R".into(),
            msg: "must be positive definite".into(),
        });
    }
    // try_new bounds the iterations: `symmetric_eigenvalues()` may loop forever on bad input.
    let min_eig = nalgebra::linalg::SymmetricEigen::try_new(qs.clone(), 1e-14, 10_000)
        .ok_or_else(|| MpcError::NotPositiveDefinite {
            arg: "Q".into(),
            msg: "eigenvalue iteration failed".into(),
        })?
        .eigenvalues
        .min();
    if min_eig < -1e-10 * qs.amax().max(1.0) {
        return Err(MpcError::NotPositiveDefinite {
            arg: "Q".into(),
            msg: format!("must be positive semidefinite, smallest eigenvalue {min_eig:.3e}"),
        });
    }
    Ok((n, m))
}

/// Relative residual of the DARE at `p` and the gain `K = (R + B'PB)^{-1} B'PA`
/// (None when `R + B'PB` is not positive definite).
pub fn dare_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> Option<(f64, DMatrix<f64>)> {
    let s = symmetrize(&(r + b.transpose() * p * b));
    let chol = s.cholesky()?;
    let k = chol.solve(&(b.transpose() * p * a));
    let apa = a.transpose() * p * a;
    let res = &apa - p - a.transpose() * p * b * &k + q;
    let scale = (q.norm() + apa.norm() + p.norm()).max(f64::MIN_POSITIVE);
    Some((res.norm() / scale, k))
}

/// `X = sum_j (M')^j C M^j`, the solution of the Stein equation `X = M'XM + C` for a stable
/// `M`, by doubling (`X += M'XM`, `M <- M^2`): converges like `rho(M)^(2^j)`.
fn stein_doubling(m: &DMatrix<f64>, c: &DMatrix<f64>) -> DMatrix<f64> {
    let mut x = c.clone();
    let mut mk = m.clone();
    for _ in 0..64 {
        let step = mk.transpose() * &x * &mk;
        let done = step.norm() <= 1e-17 * x.norm().max(f64::MIN_POSITIVE);
        x += step;
        if done || !x.iter().all(|v| v.is_finite()) {
            break;
        }
        mk = &mk * &mk;
    }
    symmetrize(&x)
}

/// A few Newton (Kleinman-Hewer) steps in correction form, `P += Delta` with
/// `Delta - F'Delta F = Res(P)`: doubling alone loses digits on ill-conditioned problems
/// (cond(P) ~ 1e8), Newton restores them. A step is kept only if it lowers the residual.
fn newton_refine(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    mut p: DMatrix<f64>,
) -> DMatrix<f64> {
    let Some((mut res_norm, _)) = dare_residual(a, b, q, r, &p) else {
        return p;
    };
    for _ in 0..4 {
        // NaN stops the polishing too
        if res_norm.is_nan() || res_norm <= 1e-15 {
            break;
        }
        let s = symmetrize(&(r + b.transpose() * &p * b));
        let Some(chol) = s.cholesky() else { break };
        let f = a - b * chol.solve(&(b.transpose() * &p * a));
        let res = symmetrize(&(q + a.transpose() * &p * &f - &p));
        let candidate = symmetrize(&(&p + stein_doubling(&f, &res)));
        match dare_residual(a, b, q, r, &candidate) {
            Some((cand_norm, _)) if cand_norm < res_norm => {
                p = candidate;
                res_norm = cand_norm;
            }
            _ => break,
        }
    }
    p
}

/// Stabilizing solution of the DARE. Fails with `NotStabilizable` when no stabilizing solution
/// exists or the computed one does not pass verification, and with `NoConvergence` when the
/// doubling iteration stalls.
pub fn solve_dare(a: &DMatrix<f64>, b: &DMatrix<f64>, q: &DMatrix<f64>, r: &DMatrix<f64>) -> Result<DMatrix<f64>> {
    let (n, _m) = validate_lq(a, b, q, r)?;
    let r_chol = symmetrize(r).cholesky().expect("checked by validate_lq");
    let mut ak = a.clone();
    let mut gk = symmetrize(&(b * r_chol.solve(&b.transpose())));
    let mut hk = symmetrize(q);
    let eye = DMatrix::<f64>::identity(n, n);
    let not_stab = |msg: &str| MpcError::NotStabilizable {
        msg: msg.to_string(),
        residual: f64::INFINITY,
        spectral_radius: f64::NAN,
    };
    let mut converged = false;
    let mut change = f64::INFINITY;
    for _ in 0..MAX_ITER {
        let w = &eye + &gk * &hk;
        let lu = w.lu();
        let x1 = lu
            .solve(&ak)
            .ok_or_else(|| not_stab("doubling step hit a singular I + GH"))?;
        let x2 = lu
            .solve(&gk)
            .ok_or_else(|| not_stab("doubling step hit a singular I + GH"))?;
        let h_next = symmetrize(&(&hk + ak.transpose() * &hk * &x1));
        let g_next = symmetrize(&(&gk + &ak * &x2 * ak.transpose()));
        let a_next = &ak * &x1;
        if !(h_next.iter().all(|v| v.is_finite())
            && g_next.iter().all(|v| v.is_finite())
            && a_next.iter().all(|v| v.is_finite()))
        {
            return Err(not_stab(
                "doubling iteration diverged (an uncontrollable or undetectable mode on or outside the unit circle)",
            ));
        }
        let denom = h_next.norm().max(f64::MIN_POSITIVE);
        change = (&h_next - &hk).norm() / denom;
        hk = h_next;
        gk = g_next;
        ak = a_next;
        // A_k -> 0 quadratically when a stabilizing solution exists; once H stops moving we are done.
        if change <= 1e-15 * (n as f64) || (change <= 1e-12 && ak.norm() <= 1e-12) {
            converged = true;
            break;
        }
    }
    let p = newton_refine(a, b, q, r, hk);
    let (residual, k) =
        dare_residual(a, b, q, r, &p).ok_or_else(|| not_stab("R + B'PB is not positive definite at the computed P"))?;
    let rho = spectral_radius(&(a - b * &k)).unwrap_or(f64::NAN);
    if rho.is_nan() || rho >= 1.0 {
        return Err(MpcError::NotStabilizable {
            msg: "A - BK is not stable at the computed P (is (A, B) stabilizable and (A, Q^1/2) detectable?)".into(),
            residual,
            spectral_radius: rho,
        });
    }
    if residual.is_nan() || residual > RESIDUAL_TOL {
        if !converged {
            return Err(MpcError::NoConvergence {
                method: "structured doubling (DARE)".into(),
                iterations: MAX_ITER,
                change,
            });
        }
        return Err(MpcError::NotStabilizable {
            msg: "residual above tolerance".into(),
            residual,
            spectral_radius: rho,
        });
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot() -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
        let a = DMatrix::from_row_slice(
            4,
            4,
            &[1., 0., 0.2, 0., 0., 1., 0., 0.2, 0., 0., 1., 0., 0., 0., 0., 1.],
        );
        let b = DMatrix::from_row_slice(4, 2, &[0., 0., 0., 0., 0.2, 0., 0., 0.2]);
        let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![1., 1., 0., 0.]));
        let r = DMatrix::identity(2, 2) * 1e-2;
        (a, b, q, r)
    }

    #[test]
    fn scalar_dare_matches_closed_form() {
        // n = m = 1: p = a^2 p - a^2 b^2 p^2 / (r + b^2 p) + q has the positive root below.
        let (a, b, q, r) = (1.5_f64, 0.7_f64, 2.0_f64, 0.3_f64);
        let p = solve_dare(
            &DMatrix::from_element(1, 1, a),
            &DMatrix::from_element(1, 1, b),
            &DMatrix::from_element(1, 1, q),
            &DMatrix::from_element(1, 1, r),
        )
        .unwrap()[(0, 0)];
        // Multiply through by (r + b^2 p): b^2 p^2 + (r - a^2 r - q b^2) p - q r = 0.
        let (qa, qb, qc) = (b * b, r - a * a * r - q * b * b, -q * r);
        let root = (-qb + (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa);
        assert!((p - root).abs() <= 1e-12 * root);
    }

    #[test]
    fn robot_dare_residual_and_stability() {
        let (a, b, q, r) = robot();
        let p = solve_dare(&a, &b, &q, &r).unwrap();
        let (res, k) = dare_residual(&a, &b, &q, &r, &p).unwrap();
        assert!(res < 1e-12, "residual {res}");
        assert!(spectral_radius(&(&a - &b * &k)).unwrap() < 1.0);
        assert!(asymmetry(&p) == 0.0);
    }

    #[test]
    fn uncontrollable_unstable_mode_is_rejected() {
        let a = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 1.5]);
        let b = DMatrix::from_row_slice(2, 1, &[1.0, 0.0]);
        let err = solve_dare(&a, &b, &DMatrix::identity(2, 2), &DMatrix::identity(1, 1)).unwrap_err();
        assert!(matches!(err, MpcError::NotStabilizable { .. }), "{err:?}");
    }

    #[test]
    fn bad_inputs_are_typed() {
        let (a, b, q, r) = robot();
        let mut rbad = r.clone();
        rbad[(0, 0)] = -1.0;
        assert!(matches!(
            solve_dare(&a, &b, &q, &rbad),
            Err(MpcError::NotPositiveDefinite { .. })
        ));
        let mut qbad = q.clone();
        qbad[(0, 1)] = 0.5;
        assert!(matches!(
            solve_dare(&a, &b, &qbad, &r),
            Err(MpcError::NotPositiveDefinite { .. })
        ));
        let mut anan = a.clone();
        anan[(1, 1)] = f64::NAN;
        assert!(matches!(solve_dare(&anan, &b, &q, &r), Err(MpcError::NonFinite { .. })));
        assert!(matches!(
            solve_dare(&a, &DMatrix::zeros(3, 2), &q, &r),
            Err(MpcError::Shape { .. })
        ));
    }
}
