//! `make bench` (stage two): the Fig 7.1 scene (32 particles, R = 11.5, h = 0.6, τ = 0.001) for
//! 50 steps: seconds per step, GMRES and CG iterations per step, peak memory, and the projected
//! time of the full T = 1 run; the whole-grid φ solve with both DCT preconditioners and the band
//! solve. Then the 93-particle Fig 7.6 scene (VBS, M_N = 300, τ = 0.1, 78³ cells) for 5 steps,
//! whole grid against band, and the Fig 7.4 scene (VBS, 9 particles, τ = 0.1) for 20 steps with
//! both density preconditioners; the Fig 7.3 scene (342 particles, 173³ cells) for 2 steps with the
//! band solve (the whole-grid solve takes 200–244 s per step there, docs/performance.md); and a
//! diffuse sphere at the Fig 7.1 radius scaled by 1, 2, 3 (φ step alone, band solve), whose cost
//! should grow like R². Absolute times are noisy on shared machines; compare the rows of one run.
//! `cargo bench --bench stage2 -- fig7_3 sphere` runs only the sections named (fig7_1, n93,
//! fig7_4, fig7_3, sphere).

use capsid::diffuse::evolution::{
    profile, DensityPreconditioner, Morph, MorphParams, PhiPreconditioner, PhiSolver,
};
use capsid::diffuse::grid::Grid;
use capsid::scene::{self, PfcScene};
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, MorphScene, MorphSummary, Outcome, Stage2Options};
use std::path::Path;

/// The columns every table shares: cells, steps, s/step, φ and ρ iterations per step.
fn run_columns(s: &MorphSummary) -> String {
    format!(
        "{} | {} | {:.3} | {:.1} | {:.1}",
        s.grid_cells.iter().product::<usize>(),
        s.steps,
        s.seconds_per_step,
        s.mean_phi_iterations,
        s.mean_rho_iterations
    )
}

/// Stage one of `stage1_scene` into `dir`, and the stage-two `stage2_scene` cut to `steps` steps.
fn prepare(stage1_scene: &str, dir: &Path, stage2_scene: &str, steps: usize) -> MorphScene {
    let s1: PfcScene = scene::load(Path::new(stage1_scene)).expect("stage-one scene");
    stage1::run(
        &s1,
        dir,
        &RunOptions {
            progress: false,
            ..Default::default()
        },
    )
    .expect("stage one");
    let mut sc: MorphScene = scene::load(Path::new(stage2_scene)).expect("stage-two scene");
    sc.t_end = steps as f64 * sc.tau;
    sc.output_times = vec![0.0, sc.t_end];
    sc
}

/// The sections named on the command line (all without names).
fn wanted(name: &str) -> bool {
    let names: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    names.is_empty() || names.iter().any(|a| a == name)
}

fn main() {
    let tmp = std::env::temp_dir().join(format!("capsid-bench2-{}", std::process::id()));
    let opts = Stage2Options {
        progress: false,
        ..Default::default()
    };
    if wanted("fig7_1") {
        fig7_1(&tmp, &opts);
    }
    if wanted("n93") {
        n93(&tmp, &opts);
    }
    if wanted("fig7_4") {
        density_preconditioners(&tmp, &opts);
    }
    if wanted("fig7_3") {
        fig7_3(&tmp, &opts);
    }
    if wanted("sphere") {
        sphere_scaling();
    }
    let _ = std::fs::remove_dir_all(tmp);
}

/// Fig 7.1 for its first 50 steps with the three φ solves.
fn fig7_1(tmp: &Path, opts: &Stage2Options) {
    let steps = 50;
    let mut sc = prepare(
        "stages/fig7_s1_n32.json",
        &tmp.join("s1"),
        "stages/fig7_1.json",
        steps,
    );
    println!("| scene | φ solve | cells | steps | s/step | GMRES it/step | CG it/step | peak memory [MiB] | projected T = 1 [min] |");
    println!("|---|---|---|---|---|---|---|---|---|");
    // All φ solves in one run, so their ratios are measured under the same load.
    for (solver, pc) in [
        (PhiSolver::Full, PhiPreconditioner::Mean),
        (PhiSolver::Full, PhiPreconditioner::Scaled),
        (PhiSolver::Band, PhiPreconditioner::Scaled),
    ] {
        sc.phi_solver = solver;
        sc.phi_preconditioner = pc;
        let label = match solver {
            PhiSolver::Full => format!("full, DCT {pc:?}"),
            PhiSolver::Band => "band, FGMRES two-level".to_string(),
        };
        let t0 = std::time::Instant::now();
        let out = stage2::run(&sc, &tmp.join("s1/defects.json"), &tmp.join("s2"), opts)
            .expect("stage two");
        let wall = t0.elapsed().as_secs_f64();
        if let Outcome::Finished(s) = out {
            println!(
                "| fig7_1 (first {steps} steps) | {label} | {} | {:.0} | {:.1} |",
                run_columns(&s),
                s.peak_memory_mb,
                s.seconds_per_step * 1000.0 / 60.0
            );
            println!("(wall {wall:.1} s including set-up)");
        }
    }
}

/// Fig 7.3 (342 particles, R = 34.5, τ = 0.01, M_N = 1200, 173³ cells), 2 steps, band φ solve.
fn fig7_3(tmp: &Path, opts: &Stage2Options) {
    let steps = 2;
    let mut sc = prepare(
        "stages/fig7_s1_n344.json",
        &tmp.join("s1_n344"),
        "stages/fig7_3.json",
        steps,
    );
    sc.phi_solver = PhiSolver::Band;
    println!();
    println!("| scene | φ solve | cells | steps | s/step | GMRES it/step | CG it/step | peak memory [MiB] | projected T = 1 [min] |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let out = stage2::run(
        &sc,
        &tmp.join("s1_n344/defects.json"),
        &tmp.join("s2_n344"),
        opts,
    )
    .expect("stage two");
    if let Outcome::Finished(s) = out {
        println!(
            "| fig7_3 (first {steps} steps) | band | {} | {:.0} | {:.1} |",
            run_columns(&s),
            s.peak_memory_mb,
            s.seconds_per_step * 100.0 / 60.0
        );
    }
    println!("(whole-grid solve, not run here: 200–244 s/step, docs/performance.md#fig-73)");
}

/// The φ step alone (ρ frozen, uniform κ_N = 120) of a diffuse sphere at the Fig 7.1 radius
/// 11.5 scaled by 1, 2, 3 in the box of Fig 7.1 (15/11.5 R), h = 0.6, τ = 0.001, M_A = 15, band
/// solve, 3 steps each: the core grows like R², the grid like R³.
fn sphere_scaling() {
    println!();
    println!("| R | grid cells | φ core cells | s/step | s/step ÷ s/step(R = 11.5) | (R/11.5)² | GMRES it/step | inner CG it/step |");
    println!("|---|---|---|---|---|---|---|---|");
    let (h, kappa): (f64, f64) = (0.6, 0.6);
    let mut base = None;
    for scale in [1.0, 2.0, 3.0] {
        let r = 11.5 * scale;
        let half = (15.0 / 11.5 * r / h).ceil() * h;
        let grid = Grid::from_box([-half; 3], [half; 3], h).expect("grid");
        let phi =
            grid.sample(|x| profile(r - (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt(), kappa));
        let n = grid.len();
        let p = MorphParams {
            kappa,
            gamma: 1.0,
            m_a: 15.0,
            m_v: 0.0,
            tau: 0.001,
            epsilon: 0.4,
            xi: 1e-6,
            band_cut: 1e-3,
            stabilization: 1.0,
            couple_density: false,
            solver_tol: 1e-8,
            max_iters: 1000,
            restart: 100,
            tension: Default::default(),
            phi_solver: PhiSolver::Band,
            phi_band_tol: capsid::diffuse::evolution::DEFAULT_PHI_BAND_TOL,
            preconditioner: Default::default(),
            density_preconditioner: Default::default(),
            printed_signs: false,
        };
        let mut m = Morph::new(grid, p, vec![120.0; n], phi, vec![-0.3; n]).expect("morph");
        let steps = 3;
        let (mut its, mut inner, mut core) = (0, 0, 0);
        let t0 = std::time::Instant::now();
        for _ in 0..steps {
            let s = m.step().expect("step");
            its += s.phi_iterations;
            inner += s.phi_inner_iterations;
            core = s.phi_cells;
        }
        let sps = t0.elapsed().as_secs_f64() / steps as f64;
        let b = *base.get_or_insert(sps);
        println!(
            "| {r:.1} | {n} | {core} | {sps:.3} | {:.2} | {:.0} | {:.1} | {:.1} |",
            sps / b,
            scale * scale,
            its as f64 / steps as f64,
            inner as f64 / steps as f64
        );
    }
}

/// Fig 7.4 (VBS 9, τ = 0.1, where the density CG was ¾ of the step) with both density
/// preconditioners, 20 steps each.
fn density_preconditioners(tmp: &Path, opts: &Stage2Options) {
    let steps = 20;
    let mut sc = prepare(
        "stages/fig7_s1_n9.json",
        &tmp.join("s1_n9"),
        "stages/fig7_4.json",
        steps,
    );
    println!();
    println!(
        "| scene | density preconditioner | cells | steps | s/step | GMRES it/step | CG it/step |"
    );
    println!("|---|---|---|---|---|---|---|");
    for pc in [
        DensityPreconditioner::Jacobi,
        DensityPreconditioner::Spectral,
    ] {
        sc.density_preconditioner = pc;
        let out = stage2::run(
            &sc,
            &tmp.join("s1_n9/defects.json"),
            &tmp.join("s2_n9"),
            opts,
        )
        .expect("stage two");
        if let Outcome::Finished(s) = out {
            println!(
                "| fig7_4 (first {steps} steps) | {pc:?} | {} |",
                run_columns(&s)
            );
        }
    }
}

/// The 93-particle panel of Fig 7.6 (78³ cells), 5 steps, whole-grid against band φ solve.
fn n93(tmp: &Path, opts: &Stage2Options) {
    let steps = 5;
    let mut sc = prepare(
        "stages/fig7_s1_n93.json",
        &tmp.join("s1_n93"),
        "stages/fig7_6_n93.json",
        steps,
    );
    println!();
    println!("| scene | φ solve | cells | steps | s/step | GMRES it/step | CG it/step | peak memory [MiB] |");
    println!("|---|---|---|---|---|---|---|---|");
    for solver in [PhiSolver::Full, PhiSolver::Band] {
        sc.phi_solver = solver;
        let out = stage2::run(
            &sc,
            &tmp.join("s1_n93/defects.json"),
            &tmp.join("s2_n93"),
            opts,
        )
        .expect("stage two");
        if let Outcome::Finished(s) = out {
            println!(
                "| fig7_6_n93 (first {steps} steps) | {solver:?} | {} | {:.0} |",
                run_columns(&s),
                s.peak_memory_mb
            );
        }
    }
}
