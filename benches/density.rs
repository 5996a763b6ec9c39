//! `cargo bench --bench density`: the density preconditioners, back to back in one run. The
//! Fig 7.1 scene (32 particles, τ = 0.001) at κ = h = 0.6 and at κ = h = 0.3 (the thin
//! interface of issue 10), the Fig 7.4 and Fig 7.6 N = 9 scenes (VBS, 9 particles, τ = 0.1) and
//! the first 5 steps of the Fig 7.6 N = 93 scene, each with the
//! Jacobi and the factored multigrid preconditioner: s/step (wall), CPU s/step (set-up included,
//! the column to compare on a loaded machine), GMRES and CG iterations per step,
//! and the final asphericity and energies (equal to solver tolerance). `CAPSID_BENCH_STEPS`
//! sets the steps per run (default 20); `cargo bench --bench density -- fig7_1` (or `fig7_4`,
//! `fig7_6_n9`, `fig7_6_n93`) runs one section. Absolute times are noisy on shared machines; compare rows of one run.

use capsid::diffuse::evolution::DensityPreconditioner;
use capsid::scene::{self, PfcScene};
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, MorphScene, Outcome, Stage2Options};
use std::path::{Path, PathBuf};

/// The stage-one artifact of `stage1_scene`: `data/fig7/<dir>/defects.json` when `make fig7`
/// made it, else computed into `tmp`.
fn artifact(stage1_scene: &str, dir: &str, tmp: &Path) -> PathBuf {
    let made = Path::new("data/fig7").join(dir).join("defects.json");
    if made.exists() {
        return made;
    }
    let s1: PfcScene = scene::load(Path::new(stage1_scene)).expect("stage-one scene");
    let out = tmp.join(dir);
    let opts = RunOptions {
        progress: false,
        ..Default::default()
    };
    stage1::run(&s1, &out, &opts).expect("stage one");
    out.join("defects.json")
}

fn wanted(name: &str) -> bool {
    let names: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    names.is_empty() || names.iter().any(|a| a == name)
}

/// CPU seconds (user + system, all threads) of this process so far; NaN off Linux. Less
/// sensitive than wall time to other work on a shared machine.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name: utime and stime are the 12th and 13th, in clock ticks.
    let f: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok());
    match (tick(11), tick(12)) {
        (Some(u), Some(s)) => (u + s) / 100.0,
        _ => f64::NAN,
    }
}

fn run_row(label: &str, sc: &MorphScene, from: &Path, out: &Path) {
    let opts = Stage2Options {
        progress: false,
        ..Default::default()
    };
    let cpu0 = cpu_seconds();
    let res = stage2::run(sc, from, out, &opts).expect("stage two");
    let cpu = cpu_seconds() - cpu0;
    if let Outcome::Finished(s) = res {
        let e = s.final_energies;
        println!(
            "| {label} | {:?} | {} | {} | {:.3} | {:.3} | {:.1} | {:.1} | {:.6e} | {:.9e} | {:.9e} |",
            sc.density_preconditioner,
            s.grid_cells.iter().product::<usize>(),
            s.steps,
            s.seconds_per_step,
            cpu / s.steps as f64,
            s.mean_phi_iterations,
            s.mean_rho_iterations,
            s.asphericity,
            e.helfrich,
            e.pfc
        );
    }
}

fn main() {
    let tmp = std::env::temp_dir().join(format!("capsid-bench-density-{}", std::process::id()));
    let steps: usize = std::env::var("CAPSID_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    println!("| scene | density preconditioner | cells | steps | s/step | CPU s/step (incl. set-up) | GMRES it/step | CG it/step | asphericity | F_Helfrich | F_PFC |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let pcs = [
        DensityPreconditioner::Jacobi,
        DensityPreconditioner::Factored,
    ];
    if wanted("fig7_1") {
        let from = artifact("stages/fig7_s1_n32.json", "s1_n32", &tmp);
        for kh in [0.6, 0.3] {
            let mut sc = first_steps("stages/fig7_1.json", steps);
            sc.kappa = kh;
            sc.h = kh;
            for pc in pcs {
                sc.density_preconditioner = pc;
                let label = format!("fig7_1 κ = h = {kh} (first {steps} steps)");
                run_row(&label, &sc, &from, &tmp.join("fig7_1"));
            }
        }
    }
    // The VBS scenes (the 93-particle one for a few steps; a stage one is computed when absent).
    for (name, s1, cap) in [
        ("fig7_4", "n9", steps),
        ("fig7_6_n9", "n9", steps),
        ("fig7_6_n93", "n93", steps.min(5)),
    ] {
        if !wanted(name) {
            continue;
        }
        let from = artifact(
            &format!("stages/fig7_s1_{s1}.json"),
            &format!("s1_{s1}"),
            &tmp,
        );
        let mut sc = first_steps(&format!("stages/{name}.json"), cap);
        for pc in pcs {
            sc.density_preconditioner = pc;
            let label = format!("{name} (first {cap} steps)");
            run_row(&label, &sc, &from, &tmp.join(name));
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// The scene at `path`, cut to its first `steps` steps with outputs at the start and the end.
fn first_steps(path: &str, steps: usize) -> MorphScene {
    let mut sc: MorphScene = scene::load(Path::new(path)).expect("stage-two scene");
    sc.t_end = steps as f64 * sc.tau;
    sc.output_times = vec![0.0, sc.t_end];
    sc
}
