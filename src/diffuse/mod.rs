//! Stage two: the diffuse-interface capsid model on a uniform 3-D grid.
//!
//! # The PDE system (paper §4, eqs. 4.17–4.22; H₀ = 0, projection P_κ dropped)
//! Unknowns on a box Ω with zero-flux boundary conditions for every field: the phase field φ
//! (≈ 1 inside the capsid, ≈ 0 outside, transition layer of width ~κ) and the protein density ρ.
//!
//! ```text
//! G(r) = r²(1 − r)² (the paper prints 36 r²(1 − r)²; see `evolution` for why),   e_κ(φ) = κ/2 |∇φ|² + κ⁻¹ G(φ),   A_κ = ∫ e_κ,   V_κ = ∫ φ
//! f(ρ) = ½(1 − ε) ρ² + ¼ ρ⁴
//!
//! ω = κ_N(ρ) (κ Δφ − κ⁻¹ G'(φ))                                               (4.19)
//! γκ ∂_t φ = −Δω + κ⁻² G''(φ) ω − ρ μ ω/κ_N + M_A (A_κ − A₀) ω/κ_N − M_V (V_κ − V₀)   (4.18)
//! e_κ ∂_t ρ = (κ ∇·(ρ∇φ) − κ⁻¹ G'(φ) ρ) ∂_t φ + ∇·(e_κ ∇μ)                      (4.20)
//! e_κ μ = e_κ f'(ρ) + 2 e_κ ν + ∇·(e_κ ∇ν)                                      (4.21)
//! e_κ ν = ∇·(e_κ ∇ρ)                                                           (4.22)
//! ```
//!
//! (4.18) is (4.17), `γκ ∂_t φ = −∂_φ F_Helfrich − ∂_φ P_A − ∂_φ P_V − ρ μ (κΔφ − κ⁻¹G'(φ))`,
//! with the variational derivatives `∂_φ F_Helfrich = Δω − κ⁻² G''(φ) ω`,
//! `∂_φ P_A = −M_A (A_κ − A₀) ω/κ_N`, `∂_φ P_V = M_V (V_κ − V₀)` written out. The signs of
//! `κ⁻² G'' ω` and of the volume term differ from the printed (4.18)/(6.1); see the reading notes:
//! energy decay of `F_Helfrich + P_A + P_V` with ρ frozen decides. The degenerate weight `e_κ`
//! is replaced by `e_κ + ξ`, ξ = 10⁻⁶, in (4.20)–(4.22), as in the paper.
//!
//! # Discretisation of this module's part
//! - [`grid`]: cell-centred uniform grid (unknowns at cell centres, flat arrays with x fastest),
//!   zero flux by mirrored ghost cells, i.e. conservative finite volumes. `∇·(a∇u)` uses
//!   harmonic-mean face coefficients (flux continuity; no leakage where `e_κ + ξ` is tiny), is
//!   symmetric and sums to zero over the grid, so ∫ρ is conserved by any scheme built on it;
//!   `Δ` is the 7-point Laplacian; `|∇u|²` is the cell share of the Dirichlet energy of that
//!   Laplacian (mean of squared face differences), so the discrete area functional has the discrete
//!   `−κΔ_h φ + κ⁻¹ G'(φ)` as its exact gradient. All second-order accurate.
//! - [`band`]: the density unknowns live on the band E = e_κ + ξ > 0 only, a compact cell list
//!   with its face coefficients; zero-coefficient faces to the outside decouple it exactly.
//! - [`isosurface`]: the capsid surface φ = ½ by marching tetrahedra (Freudenthal split of each
//!   cube), a closed, consistently oriented mesh with normals toward decreasing φ (outward),
//!   closed at the box walls, with point data (e.g. ρ, κ_N) interpolated onto its vertices.
//! - Linear systems of the implicit steps: matrix-free Krylov solvers in
//!   [`crate::solvers::krylov`] (GMRES(m), BiCGStab; the paper used BiCGStab(ℓ)).

pub mod band;
pub mod density_mg;
pub mod evolution;
pub mod grid;
pub mod init;
pub mod isosurface;
pub(crate) mod par;
pub mod phi_band;
pub mod spectral;
