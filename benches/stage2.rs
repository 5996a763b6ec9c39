//! `make bench` (stage two): the Fig 7.1 scene (32 particles, R = 11.5, h = 0.6, τ = 0.001) for
//! 50 steps: seconds per step, GMRES and CG iterations per step, peak memory, and the projected
//! time of the full T = 1 run; both φ preconditioners. Then the Fig 7.4 scene (VBS, 9 particles,
//! τ = 0.1) for 20 steps with both density preconditioners. Absolute times are noisy on shared
//! machines; compare the rows of one run.

use capsid::diffuse::evolution::{DensityPreconditioner, PhiPreconditioner};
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
    println!("| scene | φ preconditioner | cells | steps | s/step | GMRES it/step | CG it/step | peak memory [MiB] | projected T = 1 [min] |");
    println!("|---|---|---|---|---|---|---|---|---|");
    // Both preconditioners in one run, so their ratio is measured under the same load.
    for pc in [PhiPreconditioner::Mean, PhiPreconditioner::Scaled] {
        sc.phi_preconditioner = pc;
        let t0 = std::time::Instant::now();
        let out = stage2::run(&sc, &tmp.join("s1/defects.json"), &tmp.join("s2"), &opts)
            .expect("stage two");
        let wall = t0.elapsed().as_secs_f64();
        if let Outcome::Finished(s) = out {
            println!(
                "| fig7_1 (first {steps} steps) | {pc:?} | {} | {} | {:.3} | {:.1} | {:.1} | {:.0} | {:.1} |",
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
