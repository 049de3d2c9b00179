//! Shared fixtures of the unit tests: the paper's robot plant and deterministic noise.

use nalgebra::{DMatrix, DVector};

use crate::lq_mpc::LqMpc;

/// The robot-tracking plant (A, B, Q, R of the paper) with MPC horizon `k`.
pub fn robot(k: i64) -> LqMpc {
    let a = DMatrix::from_row_slice(
        4,
        4,
        &[1., 0., 0.2, 0., 0., 1., 0., 0.2, 0., 0., 1., 0., 0., 0., 0., 1.],
    );
    let b = DMatrix::from_row_slice(4, 2, &[0., 0., 0., 0., 0.2, 0., 0., 0.2]);
    let q = DMatrix::from_diagonal(&DVector::from_vec(vec![1., 1., 0., 0.]));
    LqMpc::new(a, b, q, DMatrix::identity(2, 2) * 1e-2, k).unwrap()
}

/// Deterministic pseudo-random numbers in [-1, 1] (no rand dependency in the crate).
pub fn noise(len: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}
