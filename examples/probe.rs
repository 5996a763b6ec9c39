//! Timing and memory probe of the stage-two step without a stage-one artifact:
//! a sphere of radius R in [−L, L]³ with a DDL κ_N from 12 icosahedral defects and a synthetic
//! density. Used for the Fig 7.3 estimate in the README:
//! `/usr/bin/time -v target/release/examples/probe 23 30 0.6 0.01 3 1` (R L h τ steps couple [printed_signs]).
use capsid::diffuse::evolution::*;
use capsid::diffuse::grid::Grid;
use capsid::stiffness::Ddl;
fn main() {
    let a: Vec<f64> = std::env::args()
        .skip(1)
        .map(|s| s.parse().unwrap())
        .collect();
    let (r, l, h, tau, steps, couple) = (a[0], a[1], a[2], a[3], a[4] as usize, a[5] > 0.0);
    let grid = Grid::from_box([-l; 3], [l; 3], h).unwrap();
    let kappa = 0.6;
    let phi = grid.sample(|x| profile(r - (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt(), kappa));
    let (ico, _) = capsid::mesh::icosahedron();
    let defects: Vec<[f64; 3]> = ico.iter().map(|p| [p[0] * r, p[1] * r, p[2] * r]).collect();
    let ddl = Ddl::new(defects, 120.0, capsid::pfc::lattice_spacing(), 1e-4).unwrap();
    let centres: Vec<[f64; 3]> = (0..grid.len())
        .map(|i| {
            let [x, y, z] = grid.ijk(i);
            grid.centre(x, y, z)
        })
        .collect();
    let kn = ddl.kappa_many(&centres);
    let rho = grid.sample(|x| -0.3 + 0.3 * (x[0] * 0.9).cos() * (x[1] * 0.9).cos());
    let p = MorphParams {
        kappa,
        gamma: 1.0,
        m_a: 15.0,
        m_v: 0.0,
        tau,
        epsilon: 0.4,
        xi: 1e-6,
        band_cut: 1e-3,
        stabilization: 1.0,
        couple_density: couple,
        solver_tol: 1e-8,
        max_iters: 2000,
        restart: 60,
        tension: TensionScheme::default(),
        phi_solver: Default::default(),
        phi_band_tol: capsid::diffuse::evolution::DEFAULT_PHI_BAND_TOL,
        phi_q_cycle: Default::default(),
        phi_guess: Default::default(),
        preconditioner: Default::default(),
        density_preconditioner: Default::default(),
        printed_signs: a.get(6).is_some_and(|v| *v > 0.0),
    };
    let mut m = Morph::new(grid, p, kn, phi, rho).unwrap();
    println!("cells {} E0 {:?}", m.grid.len(), m.energies().unwrap());
    let t0 = std::time::Instant::now();
    for s in 0..steps {
        let st = m.step().unwrap();
        if s % 10 == 0 || s + 1 == steps {
            let e = m.energies().unwrap();
            println!("step {} t {:.4} it {:?} H {:.4} A {:.4} PA {:.3e} pfc {:.4} mass {:.6} total {:.6}", s + 1, m.state.time, st, e.helfrich, e.a_kappa, e.penalty_area, e.pfc, e.rho_mass, e.helfrich + e.penalty_area + e.penalty_volume);
        }
    }
    println!("per step {:?}", t0.elapsed() / steps as u32);
}
