//! Small dense helpers shared by the modules: conversions between nalgebra matrices and the
//! row-major flat buffers used in hot loops, symmetric checks, and tight mat-vec kernels.

use nalgebra::DMatrix;

use crate::error::{check_finite, check_len, Result};

/// Builds an `rows x cols` matrix from a row-major slice; checks the length and finiteness.
pub fn from_row_major(arg: &str, data: &[f64], rows: usize, cols: usize) -> Result<DMatrix<f64>> {
    check_len(arg, data.len(), &[rows, cols], "")?;
    check_finite(arg, data)?;
    Ok(DMatrix::from_row_slice(rows, cols, data))
}

/// Row-major copy of a matrix (the layout of every hot loop in this crate).
pub fn to_row_major(m: &DMatrix<f64>) -> Vec<f64> {
    let mut out = Vec::with_capacity(m.nrows() * m.ncols());
    for i in 0..m.nrows() {
        for j in 0..m.ncols() {
            out.push(m[(i, j)]);
        }
    }
    out
}

/// Largest |m_ij - m_ji| relative to max(1, max |m_ij|).
pub fn asymmetry(m: &DMatrix<f64>) -> f64 {
    let scale = m.amax().max(1.0);
    (m - m.transpose()).amax() / scale
}

/// `(m + m') / 2`.
pub fn symmetrize(m: &DMatrix<f64>) -> DMatrix<f64> {
    (m + m.transpose()) * 0.5
}

/// Dot product with four independent partial sums: the hot loops are short dot products
/// whose cost is the latency of one long chain of dependent adds, not the multiplies.
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let len = a.len().min(b.len());
    let (a, b) = (&a[..len], &b[..len]);
    let mut acc = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        acc[0] += x[0] * y[0];
        acc[1] += x[1] * y[1];
        acc[2] += x[2] * y[2];
        acc[3] += x[3] * y[3];
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// `y += alpha * M x` with `M` row-major `rows x x.len()`.
#[inline]
pub fn gemv_acc(y: &mut [f64], m: &[f64], x: &[f64], alpha: f64) {
    let cols = x.len();
    for (yi, row) in y.iter_mut().zip(m.chunks_exact(cols.max(1))) {
        *yi += alpha * dot(row, x);
    }
}

/// `x' M x` with `M` row-major `n x n`.
#[inline]
pub fn quad_form(m: &[f64], x: &[f64]) -> f64 {
    let n = x.len();
    let mut total = 0.0;
    for (xi, row) in x.iter().zip(m.chunks_exact(n.max(1))) {
        total += xi * dot(row, x);
    }
    total
}

/// Spectral radius of a square matrix, through a real Schur decomposition.
pub fn spectral_radius(m: &DMatrix<f64>) -> Option<f64> {
    let schur = nalgebra::linalg::Schur::try_new(m.clone(), 1e-14, 10_000)?;
    let eig = schur.complex_eigenvalues();
    Some(eig.iter().map(|z| z.norm()).fold(0.0, f64::max))
}
