//! The one error type of the crate and the input checks shared by its modules. Each variant
//! maps to its own Python exception class (the `From<MpcError> for PyErr` of
//! `python/convert.rs`); input errors name the offending argument.

use thiserror::Error;

/// Everything that can go wrong in `mpc-core`.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MpcError {
    /// An array has the wrong number of dimensions or a size that does not match the others.
    #[error("{arg}: {msg}")]
    Shape { arg: String, msg: String },

    /// An array holds NaN or ±inf.
    #[error("{arg}: contains NaN or inf at flat index {index}")]
    NonFinite { arg: String, index: usize },

    /// A matrix that must be symmetric positive (semi)definite is not.
    #[error("{arg}: {msg}")]
    NotPositiveDefinite { arg: String, msg: String },

    /// A prediction horizon below 1.
    #[error("{arg}: horizon must be >= 1, got {value}")]
    InvalidHorizon { arg: String, value: i64 },

    /// A scalar parameter outside its admissible range (capacity <= 0, SoC outside [0, 1], ...).
    #[error("{arg}: {msg}")]
    InvalidParameter { arg: String, msg: String },

    /// A result overflowed to inf/NaN because the inputs are too large in magnitude.
    #[error("{arg}: {msg}")]
    Overflow { arg: String, msg: String },

    /// The DARE has no stabilizing solution (or the one found failed verification).
    #[error("no stabilizing DARE solution: {msg} (relative residual {residual:.3e}, spectral radius of A-BK {spectral_radius:.6})")]
    NotStabilizable {
        msg: String,
        residual: f64,
        spectral_radius: f64,
    },

    /// An iterative method stopped before meeting its tolerance.
    #[error("{method} did not converge after {iterations} iterations (relative change {change:.3e})")]
    NoConvergence {
        method: String,
        iterations: usize,
        change: f64,
    },

    /// The QP solver reported a failure; the caller received the documented fallback.
    #[error("QP solver failed with status {status}")]
    Solver { status: String },

    /// A bug: a panic caught at the boundary.
    #[error("internal error (please report): {0}")]
    Internal(String),
}

pub type Result<T> = std::result::Result<T, MpcError>;

impl MpcError {
    pub(crate) fn shape(arg: &str, msg: impl Into<String>) -> Self {
        MpcError::Shape {
            arg: arg.to_string(),
            msg: msg.into(),
        }
    }
    pub(crate) fn param(arg: &str, msg: impl Into<String>) -> Self {
        MpcError::InvalidParameter {
            arg: arg.to_string(),
            msg: msg.into(),
        }
    }
}

/// Fails with `Shape` naming `arg` unless a flat row-major buffer of `actual` values holds the
/// `dims` it must have (their product). The message spells the layout and, unless `meaning` is
/// empty, what the dims are: "expected 10x4 = 40 values (T x n), got 39".
pub fn check_len(arg: &str, actual: usize, dims: &[usize], meaning: &str) -> Result<()> {
    let expected: usize = dims.iter().product();
    if actual == expected {
        return Ok(());
    }
    let layout = dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join("x");
    let total = if dims.len() > 1 {
        format!(" = {expected}")
    } else {
        String::new()
    };
    let meaning = if meaning.is_empty() {
        String::new()
    } else {
        format!(" ({meaning})")
    };
    Err(MpcError::shape(
        arg,
        format!("expected {layout}{total} values{meaning}, got {actual}"),
    ))
}

/// Fails with `Overflow` naming `what` if a computed value is not finite.
pub fn check_result(what: &str, values: &[f64]) -> Result<()> {
    if values.iter().fold(true, |ok, v| ok & v.is_finite()) {
        Ok(())
    } else {
        Err(MpcError::Overflow {
            arg: what.to_string(),
            msg: "overflowed to inf/NaN: the inputs are too large in magnitude".into(),
        })
    }
}

/// As [`check_finite`] for a slice that starts at flat index `offset` of the argument `arg`.
pub fn check_finite_at(arg: &str, values: &[f64], offset: usize) -> Result<()> {
    check_finite(arg, values).map_err(|err| match err {
        MpcError::NonFinite { arg, index } => MpcError::NonFinite {
            arg,
            index: index + offset,
        },
        other => other,
    })
}

/// Fails with `NonFinite` naming `arg` if any value is NaN or infinite.
pub fn check_finite(arg: &str, values: &[f64]) -> Result<()> {
    // Branch-free scan first (vectorises); the index is looked up only on failure.
    if values.iter().fold(true, |ok, v| ok & v.is_finite()) {
        return Ok(());
    }
    let index = values.iter().position(|v| !v.is_finite()).unwrap_or(0);
    Err(MpcError::NonFinite {
        arg: arg.to_string(),
        index,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_len_names_the_argument_and_spells_the_layout() {
        assert_eq!(check_len("w", 40, &[10, 4], "T x n"), Ok(()));
        assert_eq!(
            check_len("w", 39, &[10, 4], "T x n").unwrap_err().to_string(),
            "w: expected 10x4 = 40 values (T x n), got 39"
        );
        assert_eq!(
            check_len("prices", 23, &[24], "the horizon h").unwrap_err().to_string(),
            "prices: expected 24 values (the horizon h), got 23"
        );
        assert_eq!(
            check_len("B", 5, &[2, 3], "").unwrap_err().to_string(),
            "B: expected 2x3 = 6 values, got 5"
        );
    }
}
