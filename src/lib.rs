//! capsid: phase-field-crystal (PFC) capsids after Aland, Rätz, Röger, Voigt (2012).
//!
//! Stage one ([`stage1`]): the PFC density on a triangulated sphere ([`mesh`], [`assembly`],
//! [`pfc`]), its particles and defects ([`particles`]), written as the defects artifact
//! ([`artifact`], [`io`]). Stage two consumes only that artifact.
pub mod artifact;
pub mod assembly;
pub mod chart;
pub mod diffuse;
pub mod figures;
pub mod io;
pub mod mesh;
pub mod particles;
pub mod pfc;
pub mod plot;
pub mod potential;
pub mod rng;
pub mod rstar;
pub mod scene;
pub mod solvers;
pub mod stage1;
pub mod stage2;
pub mod stiffness;
pub mod study;
