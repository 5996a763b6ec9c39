//! Convergence of the P1 surface FEM against analytic solutions.

use capsid::assembly::SurfaceFem;
use capsid::mesh::SphereMesh;
use nalgebra::DMatrix;

/// Lowest eigenvalues of K v = λ M v with consistent mass (dense; meshes are small).
fn eigenvalues(mesh: &SphereMesh, lumped: bool) -> Vec<f64> {
    let fem = SurfaceFem::from_mesh(mesh);
    let n = mesh.n_vertices();
    let mut k = DMatrix::zeros(n, n);
    let mut m = DMatrix::zeros(n, n);
    for (i, j, v) in fem.stiffness.triplets() {
        k[(i, j)] = v;
    }
    for (i, j, v) in fem.mass.triplets() {
        m[(i, j)] = v;
    }
    if lumped {
        m = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(fem.mass_lumped.clone()));
    }
    // L⁻¹ K L⁻ᵀ with M = L Lᵀ is symmetric with the same eigenvalues.
    let l = m.cholesky().expect("mass SPD").l();
    let linv = l.clone().try_inverse().unwrap();
    let a = &linv * k * linv.transpose();
    let a = (&a + a.transpose()) * 0.5;
    let mut ev: Vec<f64> = a.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(f64::total_cmp);
    ev
}

#[test]
fn laplace_beltrami_eigenvalues_converge_at_second_order() {
    let r = 2.0;
    for lumped in [false, true] {
        let mut errs = Vec::new();
        let mut hs = Vec::new();
        for n in [2, 4, 8] {
            let mesh = SphereMesh::geodesic(n, r);
            let ev = eigenvalues(&mesh, lumped);
            assert!(ev[0].abs() < 1e-10, "constant mode");
            // l = 1 (3 modes) and l = 2 (5 modes): exact l(l+1)/R².
            let e1: f64 = ev[1..4]
                .iter()
                .map(|x| (x - 2.0 / (r * r)).abs())
                .fold(0.0, f64::max);
            let e2: f64 = ev[4..9]
                .iter()
                .map(|x| (x - 6.0 / (r * r)).abs())
                .fold(0.0, f64::max);
            errs.push(e1.max(e2) / (6.0 / (r * r)));
            hs.push(mesh.edge_stats().mean);
        }
        for w in 0..2 {
            let rate = (errs[w] / errs[w + 1]).ln() / (hs[w] / hs[w + 1]).ln();
            println!("lumped={lumped} h {:.4} -> {:.4}: rel. error {:.3e} -> {:.3e}, observed order {rate:.3}", hs[w], hs[w + 1], errs[w], errs[w + 1]);
            assert!(
                (1.8..2.3).contains(&rate),
                "observed order {rate} (lumped = {lumped})"
            );
        }
    }
}

#[test]
fn poisson_on_the_sphere_converges_at_second_order() {
    // −Δu = 6/R² u for u = spherical harmonic z² − r²/3 (l = 2); solve (K + M) u = (6/R² + 1) M f.
    let r = 1.5;
    let mut errs = Vec::new();
    let mut hs = Vec::new();
    for n in [4, 8, 16] {
        let mesh = SphereMesh::geodesic(n, r);
        let fem = SurfaceFem::from_mesh(&mesh);
        let exact: Vec<f64> = mesh
            .vertices
            .iter()
            .map(|x| x[2] * x[2] - r * r / 3.0)
            .collect();
        let mut a = fem.stiffness.clone();
        a = a.axpby_into_pattern(1.0, &fem.mass, 1.0);
        let mut rhs = fem.mass.apply(&exact);
        for v in &mut rhs {
            *v *= 6.0 / (r * r) + 1.0;
        }
        capsid::solvers::direct::Cholesky::new(&a)
            .unwrap()
            .solve_in_place(&mut rhs)
            .unwrap();
        let err = rhs
            .iter()
            .zip(&exact)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        errs.push(err);
        hs.push(mesh.edge_stats().mean);
    }
    for w in 0..2 {
        let rate = (errs[w] / errs[w + 1]).ln() / (hs[w] / hs[w + 1]).ln();
        println!(
            "Poisson: max nodal error {:.3e} -> {:.3e}, observed order {rate:.3}",
            errs[w],
            errs[w + 1]
        );
        assert!(rate > 1.8, "observed order {rate}");
    }
}
