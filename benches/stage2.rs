//! `make bench` (stage two): the Fig 7.1 scene (32 particles, R = 11.5, h = 0.6, τ = 0.001) for
//! 50 steps: seconds per step, GMRES and CG iterations per step, peak memory, and the projected
//! time of the full T = 1 run; the whole-grid φ solve with both DCT preconditioners and the band
//! solve. Then the 93-particle Fig 7.6 scene (VBS, M_N = 300, τ = 0.1, 78³ cells) for 5 steps,
//! whole grid against band, and the Fig 7.4 scene (VBS, 9 particles, τ = 0.1) for 20 steps with
//! both density preconditioners. Absolute times are noisy on shared machines; compare the rows of
//! one run.

use capsid::diffuse::evolution::{DensityPreconditioner, PhiPreconditioner, PhiSolver};
use capsid::scene::{self, PfcScene};
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, MorphScene, Outcome, Stage2Options};
use std::path::Path;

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

fn main() {
    let tmp = std::env::temp_dir().join(format!("capsid-bench2-{}", std::process::id()));
    let steps = 50;
    let mut sc = prepare(
        "stages/fig7_s1_n32.json",
        &tmp.join("s1"),
        "stages/fig7_1.json",
        steps,
    );
    let opts = Stage2Options {
        progress: false,
        ..Default::default()
    };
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
        let out = stage2::run(&sc, &tmp.join("s1/defects.json"), &tmp.join("s2"), &opts)
            .expect("stage two");
        let wall = t0.elapsed().as_secs_f64();
        if let Outcome::Finished(s) = out {
            println!(
                "| fig7_1 (first {steps} steps) | {label} | {} | {} | {:.3} | {:.1} | {:.1} | {:.0} | {:.1} |",
                s.grid_cells.iter().product::<usize>(),
                s.steps,
                s.seconds_per_step,
                s.mean_phi_iterations,
                s.mean_rho_iterations,
                s.peak_memory_mb,
                s.seconds_per_step * 1000.0 / 60.0
            );
            println!("(wall {wall:.1} s including set-up)");
        }
    }
    n93(&tmp, &opts);
    density_preconditioners(&tmp, &opts);
    let _ = std::fs::remove_dir_all(tmp);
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
                "| fig7_4 (first {steps} steps) | {pc:?} | {} | {} | {:.3} | {:.1} | {:.1} |",
                s.grid_cells.iter().product::<usize>(),
                s.steps,
                s.seconds_per_step,
                s.mean_phi_iterations,
                s.mean_rho_iterations,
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
                "| fig7_6_n93 (first {steps} steps) | {solver:?} | {} | {} | {:.3} | {:.1} | {:.1} | {:.0} |",
                s.grid_cells.iter().product::<usize>(),
                s.steps,
                s.seconds_per_step,
                s.mean_phi_iterations,
                s.mean_rho_iterations,
                s.peak_memory_mb,
            );
        }
    }
}
