//! The factored multigrid density preconditioner (`src/diffuse/density_mg.rs`): with its cycles
//! combined as C E C E C (`factored_cubic`) its CG iteration count grows by at most 1.6× when h
//! is halved (with κ = h, the thin-interface case, down to h = 0.15, and at fixed κ) or τ grows
//! tenfold, and by a smaller factor than Jacobi's; the designed combination (`factored`) takes
//! no more iterations in any case and at least a seventh fewer on average (18 % measured); both
//! give the Jacobi solution.

use capsid::diffuse::evolution::{profile, DensityPreconditioner, Morph, MorphParams};
use capsid::diffuse::grid::Grid;

fn params(kappa: f64, tau: f64, pc: DensityPreconditioner) -> MorphParams {
    MorphParams {
        kappa,
        gamma: 1.0,
        m_a: 15.0,
        m_v: 0.0,
        tau,
        epsilon: 0.4,
        xi: 1e-6,
        band_cut: 1e-3,
        stabilization: 1.0,
        couple_density: true,
        solver_tol: 1e-8,
        max_iters: 3000,
        restart: 100,
        tension: Default::default(),
        phi_solver: Default::default(),
        phi_band_tol: capsid::diffuse::evolution::DEFAULT_PHI_BAND_TOL,
        phi_q_cycle: Default::default(),
        phi_guess: Default::default(),
        preconditioner: Default::default(),
        density_preconditioner: pc,
        printed_signs: false,
    }
}

/// A diffuse sphere of radius 4 in [−6, 6]³ with a hexagonal-ish density pattern on it.
fn sphere(kappa: f64, h: f64, tau: f64, pc: DensityPreconditioner) -> Morph {
    let g = Grid::from_box([-6.0; 3], [6.0; 3], h).unwrap();
    let phi = g.sample(|x| {
        profile(
            4.0 - (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt(),
            kappa,
        )
    });
    let rho =
        g.sample(|x| -0.3 + 0.4 * (1.7 * x[0]).cos() * (1.7 * x[1]).cos() * (1.7 * x[2]).cos());
    let n = g.len();
    Morph::new(g, params(kappa, tau, pc), vec![1.0; n], phi, rho).unwrap()
}

/// CG iterations of one density step (φ fixed) and the new ρ.
fn density_step(kappa: f64, h: f64, tau: f64, pc: DensityPreconditioner) -> (usize, Vec<f64>) {
    let mut m = sphere(kappa, h, tau, pc);
    let its = m.relax_density(tau, 1).unwrap()[0];
    (its, m.state.rho)
}

#[test]
fn factored_cg_grows_slower_than_jacobi() {
    use DensityPreconditioner::{Factored, FactoredCubic, Jacobi};
    // (κ, h, τ): the base, h halved with κ = h, h halved at fixed κ, τ × 10 at both h.
    let cases = [
        (0.6, 0.6, 1e-3),
        (0.3, 0.3, 1e-3),
        (0.6, 0.3, 1e-3),
        (0.6, 0.6, 1e-2),
        (0.3, 0.3, 1e-2),
    ];
    let (mut its, mut fewer) = (Vec::new(), Vec::new());
    for &(kappa, h, tau) in &cases {
        let (f, _) = density_step(kappa, h, tau, FactoredCubic);
        let (j, _) = density_step(kappa, h, tau, Jacobi);
        let (d, _) = density_step(kappa, h, tau, Factored);
        println!(
            "κ = {kappa}, h = {h}, τ = {tau}: CG factored_cubic {f}, jacobi {j}, factored {d}"
        );
        // The designed combination never takes more.
        assert!(
            d <= f,
            "{:?}: factored {d} against factored_cubic {f}",
            (kappa, h, tau)
        );
        its.push((f, j));
        fewer.push(d as f64 / f as f64);
    }
    // Bound: halving h (at κ = h or at fixed κ) or τ × 10 grows the count by at most 1.6× (not
    // flat: 12 → 18 measured, ×1.28–1.50; the Jacobi-smoothed, Galerkin multigrid of numerics
    // version 3 grew ×1.45–1.83); Jacobi's grows 8× when h is halved ((τλ_max³)^½, λ_max ∝ h⁻²;
    // 9–11× measured) and 1.7–3.4× for τ × 10, and the factored count grows by less in every pair.
    let pairs = [(0, 1), (0, 2), (0, 3), (3, 4), (1, 4)];
    for (a, b) in pairs {
        assert!(
            10 * its[b].0 <= 16 * its[a].0,
            "factored CG: {} iterations at {:?} against {} at {:?}",
            its[b].0,
            cases[b],
            its[a].0,
            cases[a]
        );
        let growth = |x: usize, y: usize| y as f64 / x as f64;
        let (gf, gj) = (growth(its[a].0, its[b].0), growth(its[a].1, its[b].1));
        println!(
            "{:?} -> {:?}: factored ×{gf:.2}, jacobi ×{gj:.2}",
            cases[a], cases[b]
        );
        assert!(
            gf < gj,
            "factored ×{gf} against jacobi ×{gj}, {:?} -> {:?}",
            cases[a],
            cases[b]
        );
    }
    // Jacobi is not flat (so the bound above is a property of the preconditioner).
    assert!(its[1].1 > 3 * its[0].1, "{its:?}");
    // Over the five cases the designed combination saves at least a seventh of the iterations.
    let mean = fewer.iter().sum::<f64>() / fewer.len() as f64;
    println!("factored / factored_cubic: {fewer:.3?}, mean {mean:.3}");
    assert!(mean <= 6.0 / 7.0, "{fewer:?}");
}

/// κ = h halved twice (0.6 → 0.3 → 0.15, τ = 10⁻³): the `factored_cubic` count grows by at
/// most 1.6× at each halving (12 → 18 → 23 measured; version 3's multigrid 12 → 22 → 49, where
/// the Jacobi smoother and the Galerkin coarse levels lose the high-wave-number stiffness τK³).
/// The designed `factored` stays below it at every h and grows by at most 1.7× per halving
/// (9 → 15 → 22 measured: it gains most where the grid's spectrum is shortest, and at h = 0.15
/// the cycle, not the spectrum, bounds it; `v_cycle_costs_few_iterations_over_the_exact_factor`).
#[test]
fn factored_cg_count_stays_nearly_flat_down_to_h_0_15() {
    let count = |pc| -> Vec<usize> {
        [0.6, 0.3, 0.15]
            .iter()
            .map(|&h| density_step(h, h, 1e-3, pc).0)
            .collect()
    };
    let cubic = count(DensityPreconditioner::FactoredCubic);
    let designed = count(DensityPreconditioner::Factored);
    println!("κ = h = 0.6, 0.3, 0.15: CG factored_cubic {cubic:?}, factored {designed:?}");
    for w in cubic.windows(2) {
        assert!(10 * w[1] <= 16 * w[0], "{cubic:?}");
    }
    for w in designed.windows(2) {
        assert!(10 * w[1] <= 17 * w[0], "{designed:?}");
    }
    assert!(
        designed.iter().zip(&cubic).all(|(d, c)| d <= c),
        "{designed:?} {cubic:?}"
    );
}

#[test]
fn factored_density_solution_equals_the_jacobi_solution() {
    use DensityPreconditioner::{Factored, FactoredCubic, Jacobi};
    for (kappa, h, tau, pc) in [
        (0.6, 0.6, 1e-3, Factored),
        (0.3, 0.3, 1e-2, Factored),
        (0.3, 0.3, 1e-2, FactoredCubic),
    ] {
        let (_, a) = density_step(kappa, h, tau, pc);
        let (_, b) = density_step(kappa, h, tau, Jacobi);
        let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let diff = a
            .iter()
            .zip(&b)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        println!("κ = {kappa}, h = {h}, τ = {tau}: max |Δρ| = {diff:.3e} (max |ρ| = {scale:.3})");
        assert!(diff <= 1e-6 * scale, "max |Δρ| = {diff:e}");
    }
}

/// The stiffness rule (`DensityPreconditioner::by_stiffness`): factored where τ/h⁶ reaches
/// `FACTORED_STIFFNESS`, Jacobi below, at the parameters of the Fig 7 scenes.
#[test]
fn stiffness_rule_picks_factored_where_tau_over_h6_is_large() {
    use capsid::diffuse::evolution::FACTORED_STIFFNESS;
    use DensityPreconditioner::{Factored, Jacobi};
    // (scene, τ, h, the rule's choice).
    let scenes = [
        ("Fig 7.1, κ = h = 0.6", 1e-3, 0.6, Jacobi),
        ("Fig 7.1, κ = h = 0.42", 1e-3, 0.42, Factored),
        ("Fig 7.1, κ = h = 0.3", 1e-3, 0.3, Factored),
        ("Fig 7.3", 1e-2, 0.6, Factored),
        ("Figs 7.4-7.6", 0.1, 0.6, Factored),
        ("relaxation, relax_tau = 1", 1.0, 0.6, Factored),
    ];
    for (name, tau, h, want) in scenes {
        let stiff = tau / f64::powi(h, 6);
        assert_eq!(stiff >= FACTORED_STIFFNESS, want == Factored, "{name}");
        assert_eq!(
            DensityPreconditioner::by_stiffness(tau, h),
            want,
            "{name}: τ/h⁶ = {stiff}"
        );
    }
    // Either side of the threshold at h = 0.6.
    let tau0 = FACTORED_STIFFNESS * f64::powi(0.6, 6);
    assert_eq!(
        DensityPreconditioner::by_stiffness(tau0 * 1.01, 0.6),
        Factored
    );
    assert_eq!(
        DensityPreconditioner::by_stiffness(tau0 * 0.99, 0.6),
        Jacobi
    );
}
