//! `mpc-core`: the numerics of instructmpc. Pure Rust; the Python bindings live in `python/`
//! behind the `python` feature.
//!
//! - [`riccati`]: the discrete algebraic Riccati equation (structured doubling, verified).
//! - [`lq_mpc`]: closed-form LQ MPC with terminal cost P and precomputed feed-forward gains.
//! - [`rollout`]: closed-loop episodes, parallel batches, offline optimum, cost-gap terms
//!   (small n, m go through the compile-time specialised kernel of `fixed_kernel`).
//! - [`battery`]: the constrained battery MPC (a QP solved with Clarabel).

pub mod battery;
pub mod error;
mod fixed_kernel;
pub mod linalg;
pub mod lq_mpc;
pub mod riccati;
pub mod rollout;
pub mod theory;

#[cfg(test)]
mod test_util;

#[cfg(feature = "python")]
mod python;

pub use error::{MpcError, Result};
pub use lq_mpc::LqMpc;
pub use riccati::solve_dare;
pub use rollout::Rollout;
