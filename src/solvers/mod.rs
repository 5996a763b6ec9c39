//! Linear solvers: sparse direct (faer) and matrix-free Krylov methods.
pub mod direct;
pub mod krylov;
