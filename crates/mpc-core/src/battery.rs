//! Constrained battery MPC (DESIGN §5), solved with Clarabel. Owned by the energy work.
