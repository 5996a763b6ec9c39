//! `make bench` (stage two): the Fig 7.1 scene (32 particles, R = 11.5, h = 0.6, τ = 0.001) for
//! 50 steps: seconds per step, GMRES and CG iterations per step, peak memory, and the projected
//! time of the full T = 1 run; the whole-grid φ solve with both DCT preconditioners and the band
//! solve. Then the 93-particle Fig 7.6 scene (VBS, M_N = 300, τ = 0.1, 78³ cells) for 5 steps,
//! whole grid against band, and the Fig 7.4 scene (VBS, 9 particles, τ = 0.1) for 20 steps with
//! both density preconditioners; the Fig 7.3 scene (342 particles, 173³ cells) for 2 steps with the
//! band solve (the whole-grid solve takes 200–244 s per step there, docs/performance.md); and a
//! diffuse sphere at the Fig 7.1 radius scaled by 1, 2, 3 (φ step alone, band solve), whose cost
//! should grow like R², and the Fig 7.1 sphere at κ = h = 0.6 and 0.3 (φ step alone), whose
//! ratio splits the cost of a thinner interface into core cells, iterations and cost per cell.
//! Absolute times are noisy on shared machines; compare the rows of one run.
//! `cargo bench --bench stage2 -- fig7_3 sphere` runs only the sections named (fig7_1, n93,
//! fig7_4, fig7_3, sphere, thin, margin); `fig7_3_full` runs the Fig 7.3 section with the
//! whole-grid solve after the band one (about 8 min, 5 GiB); `margin` (Fig 7.1 and the 93-particle scene with the box
//! margin doubled) runs only when named, and so does `adaptive` (the whole Fig 7.1 run, T = 1,
//! with the fixed τ = 0.001 and with the adaptive step of `stages/fig7_1_adaptive.json` at two
//! tolerances: time, steps and the final shape's distance to the fixed-step run), and `kappa`
//! (the whole Fig 7.1 step, 100 steps, at κ = h = 0.6 and 0.3, the latter with both factored
//! density combinations, in two interleaved rounds: the cost of halving κ and h).

use capsid::diffuse::evolution::{
    profile, DensityPreconditioner, Morph, MorphParams, PhiPreconditioner, PhiQCycle, PhiSolver,
};
use capsid::diffuse::grid::Grid;
use capsid::scene::{self, PfcScene};
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, MorphScene, MorphSummary, Outcome, Stage2Options};
use std::path::Path;

/// The columns every table shares: cells, steps, s/step, φ and ρ iterations per step, φ and ρ
/// unknowns (active cells) per step.
fn run_columns(s: &MorphSummary) -> String {
    let cells = |c: Option<f64>| c.map_or("—".to_string(), |c| format!("{c:.0}"));
    format!(
        "{} | {} | {:.3} | {:.1} | {:.1} | {} / {}",
        s.grid_cells.iter().product::<usize>(),
        s.steps,
        s.seconds_per_step,
        s.mean_phi_iterations,
        s.mean_rho_iterations,
        cells(s.mean_phi_cells),
        cells(s.mean_rho_cells)
    )
}

/// Stage one of `stage1_scene` into `dir`.
fn stage_one(stage1_scene: &str, dir: &Path) {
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
}

/// Stage one of `stage1_scene` into `dir`, and the stage-two `stage2_scene` cut to `steps` steps.
fn prepare(stage1_scene: &str, dir: &Path, stage2_scene: &str, steps: usize) -> MorphScene {
    stage_one(stage1_scene, dir);
    let mut sc: MorphScene = scene::load(Path::new(stage2_scene)).expect("stage-two scene");
    sc.t_end = steps as f64 * sc.tau;
    sc.output_times = vec![0.0, sc.t_end];
    sc
}

/// Whether `name` is on the command line.
fn named(name: &str) -> bool {
    std::env::args().skip(1).any(|a| a == name)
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
    if wanted("fig7_3") || named("fig7_3_full") {
        fig7_3(&tmp, &opts);
    }
    if wanted("sphere") {
        sphere_scaling();
    }
    if wanted("thin") {
        thin_interface();
    }
    if named("margin") {
        margin(&tmp, &opts);
    }
    if named("adaptive") {
        adaptive(&tmp, &opts);
    }
    if named("kappa") {
        kappa_ratio(&tmp, &opts);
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
    println!("| scene | φ solve | cells | steps | s/step | GMRES it/step | CG it/step | φ / ρ unknowns per step | peak memory [MiB] | projected T = 1 [min] |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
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
            PhiSolver::Band => format!("band, FGMRES, Q cycle {:?}", sc.phi_q_cycle),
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

/// Fig 7.3 (342 particles, R = 34.5, τ = 0.01, M_N = 1200, 173³ cells), 2 steps, band φ solve,
/// and the whole-grid solve after it when `fig7_3_full` is named (about 8 min and 5 GiB).
fn fig7_3(tmp: &Path, opts: &Stage2Options) {
    let steps = 2;
    let mut sc = prepare(
        "stages/fig7_s1_n344.json",
        &tmp.join("s1_n344"),
        "stages/fig7_3.json",
        steps,
    );
    println!();
    println!("| scene | φ solve | cells | steps | s/step | GMRES it/step | CG it/step | φ / ρ unknowns per step | peak memory [MiB] | projected T = 1 [min] |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let full = named("fig7_3_full");
    let solvers: &[PhiSolver] = if full {
        &[PhiSolver::Band, PhiSolver::Full]
    } else {
        &[PhiSolver::Band]
    };
    for &solver in solvers {
        sc.phi_solver = solver;
        let out = stage2::run(
            &sc,
            &tmp.join("s1_n344/defects.json"),
            &tmp.join("s2_n344"),
            opts,
        )
        .expect("stage two");
        if let Outcome::Finished(s) = out {
            // The peak is the process's so far: the whole-grid row runs second.
            println!(
                "| fig7_3 (first {steps} steps) | {solver:?} | {} | {:.0} | {:.1} |",
                run_columns(&s),
                s.peak_memory_mb,
                s.seconds_per_step * 100.0 / 60.0
            );
        }
    }
    if !full {
        println!(
            "(whole-grid solve not run: `cargo bench --bench stage2 -- fig7_3_full`; 200–244 s/step, docs/performance.md#fig-73)"
        );
    }
}

/// The φ step alone (ρ frozen, uniform κ_N = 120) of a diffuse sphere at the Fig 7.1 radius
/// 11.5 scaled by 1, 2, 3 in the box of Fig 7.1 (15/11.5 R), h = 0.6, τ = 0.001, M_A = 15, band
/// solve, 3 steps each: the core grows like R², the grid like R³.
fn sphere_scaling() {
    println!();
    println!("| R | grid cells | φ core cells | s/step | s/step ÷ s/step(R = 11.5) | (R/11.5)² | µs per core cell | GMRES it/step | inner CG it/step |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut base = None;
    for scale in [1.0, 2.0, 3.0] {
        let r = 11.5 * scale;
        let row = phi_sphere(r, 0.6, 0.6, 15.0 / 11.5 * r, PhiQCycle::default());
        let b = *base.get_or_insert(row.sps);
        println!(
            "| {r:.1} | {} | {} | {:.3} | {:.2} | {:.0} | {:.2} | {:.1} | {:.1} |",
            row.cells,
            row.core,
            row.sps,
            row.sps / b,
            scale * scale,
            row.sps * 1e6 / row.core as f64,
            row.its,
            row.inner
        );
    }
}

/// The φ step alone of the Fig 7.1 sphere (R = 11.5) at κ = h = 0.6 and κ = h = 0.3, 3 steps
/// each: how the cost of a thinner interface splits into core cells, iterations and cost per cell
/// and iteration, in the box of Fig 7.1 (half-width 15, which cuts the κ = 0.6 band: it reaches
/// r ≈ 18.6) and in one of half-width 20 (`cargo bench --bench stage2 -- thin`).
fn thin_interface() {
    println!();
    println!("| box half-width | Q cycle | κ = h | grid cells | φ core cells | s/step | GMRES it/step | inner CG it/step | µs per core cell per GMRES it. |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for half in [15.0, 20.0] {
        for cycle in [
            PhiQCycle::TwoLevel,
            PhiQCycle::ThreeLevel,
            PhiQCycle::RedBlack,
        ] {
            let rows: Vec<PhiSphere> = [0.6, 0.3]
                .iter()
                .map(|&k| phi_sphere(11.5, k, k, half, cycle))
                .collect();
            for (k, row) in [0.6, 0.3].iter().zip(&rows) {
                println!(
                    "| {half} | {cycle:?} | {k} | {} | {} | {:.3} | {:.1} | {:.1} | {:.3} |",
                    row.cells,
                    row.core,
                    row.sps,
                    row.its,
                    row.inner,
                    row.sps * 1e6 / (row.core as f64 * row.its)
                );
            }
            let (a, b) = (&rows[0], &rows[1]);
            println!(
                "| {half} | {cycle:?} | ratio 0.3 / 0.6 | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
                b.cells as f64 / a.cells as f64,
                b.core as f64 / a.core as f64,
                b.sps / a.sps,
                b.its / a.its,
                b.inner / a.inner,
                (b.sps / (b.core as f64 * b.its)) / (a.sps / (a.core as f64 * a.its))
            );
        }
    }
}

/// One row of [`sphere_scaling`] / [`thin_interface`].
struct PhiSphere {
    cells: usize,
    core: usize,
    sps: f64,
    its: f64,
    inner: f64,
}

/// Three φ steps (ρ frozen, κ_N = 120, τ = 0.001, M_A = 15, band solve) of a tanh sphere of
/// radius `r` and width `kappa` on a grid of spacing `h` over [−half, half]³ (rounded up to h),
/// the inner Q solves preconditioned by `cycle`.
fn phi_sphere(r: f64, h: f64, kappa: f64, half: f64, cycle: PhiQCycle) -> PhiSphere {
    let half = (half / h).ceil() * h;
    let grid = Grid::from_box([-half; 3], [half; 3], h).expect("grid");
    let phi = grid.sample(|x| profile(r - (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt(), kappa));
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
        phi_q_cycle: cycle,
        phi_guess: Default::default(),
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
    PhiSphere {
        cells: n,
        core,
        sps: t0.elapsed().as_secs_f64() / steps as f64,
        its: its as f64 / steps as f64,
        inner: inner as f64 / steps as f64,
    }
}

/// Fig 7.4 (VBS 9, τ = 0.1, where the Jacobi density CG was ¾ of the step) with each density
/// preconditioner, 20 steps each: Jacobi, the whole-grid spectral one, the factored multigrid
/// with its designed combination of cycles (what `auto` picks here) and with C E C E C.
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
        "| scene | density preconditioner | cells | steps | s/step | GMRES it/step | CG it/step | φ / ρ unknowns per step |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for pc in [
        DensityPreconditioner::Jacobi,
        DensityPreconditioner::Spectral,
        DensityPreconditioner::Factored,
        DensityPreconditioner::FactoredCubic,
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
    println!("| scene | φ solve | cells | steps | s/step | GMRES it/step | CG it/step | φ / ρ unknowns per step | peak memory [MiB] |");
    println!("|---|---|---|---|---|---|---|---|---|");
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

/// The box margin L − R at the scene's value and doubled (L' = 2L − R, `box_half_width`), one
/// after the other in this process: s/step, iterations, peak memory (VmHWM, so the doubled
/// margin's row is the peak of both runs), final asphericity, the symmetric Hausdorff distance
/// between the final isosurfaces and the relative change of the final energies. Fig 7.1 for
/// 100 steps, the 93-particle scene for 5.
fn margin(tmp: &Path, opts: &Stage2Options) {
    println!();
    println!("| scene | margin L − R | cells | steps | s/step | GMRES it/step | CG it/step | φ / ρ unknowns per step | peak memory [MiB] | asphericity | Hausdorff to normal | max rel. Δ energies |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (s1, s2, dir, steps) in [
        ("stages/fig7_s1_n32.json", "stages/fig7_1.json", "s1", 100),
        (
            "stages/fig7_s1_n93.json",
            "stages/fig7_6_n93.json",
            "s1_n93",
            5,
        ),
    ] {
        let mut sc = prepare(s1, &tmp.join(dir), s2, steps);
        let from = tmp.join(dir).join("defects.json");
        let mut normal: Option<(capsid::io::TriMeshData, MorphSummary)> = None;
        for doubled in [false, true] {
            if let Some((_, s0)) = &normal {
                // L' − R ≥ 2(L − R), L the rounded half-width of the normal run, with a cell
                // count of the same parity (cell centres at the same points).
                let n0 = s0.grid_cells[0];
                let mut n1 = (2.0 * (2.0 * s0.box_half_width - s0.radius) / sc.h).ceil() as usize;
                n1 += (n1 - n0) % 2;
                sc.box_half_width = Some(0.5 * (n1 as f64 - 1e-6) * sc.h);
            }
            let out_dir = tmp.join(format!("{dir}_margin"));
            let out = stage2::run(&sc, &from, &out_dir, opts).expect("stage two");
            let Outcome::Finished(s) = out else { continue };
            let last = s.surfaces.last().expect("final surface");
            let mesh = capsid::io::read_vtu(&out_dir.join(&last.file)).expect("surface");
            let (hd, de) = match &normal {
                None => (0.0, 0.0),
                Some((m0, s0)) => {
                    let (a, b) = (&s0.final_energies, &s.final_energies);
                    let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(1e-300);
                    let de = [
                        rel(a.a_kappa, b.a_kappa),
                        rel(a.v_kappa, b.v_kappa),
                        rel(a.helfrich, b.helfrich),
                        rel(a.pfc, b.pfc),
                        rel(a.rho_mass, b.rho_mass),
                    ]
                    .into_iter()
                    .fold(0.0, f64::max);
                    (
                        capsid::chart::stage2::hausdorff(m0, &mesh).expect("hausdorff"),
                        de,
                    )
                }
            };
            println!(
                "| {} (first {steps} steps) | {:.2} | {} | {:.0} | {:.6e} | {hd:.2e} | {de:.1e} |",
                sc.name,
                s.box_half_width - s.radius,
                run_columns(&s),
                s.peak_memory_mb,
                s.asphericity
            );
            let _ = std::fs::remove_dir_all(&out_dir);
            if !doubled {
                normal = Some((mesh, *s));
            }
        }
    }
}

/// The whole Fig 7.1 run with the fixed step and with the adaptive step (tol 10⁻² as in
/// `stages/fig7_1_adaptive.json`, and 10⁻³), one after the other.
fn adaptive(tmp: &Path, opts: &Stage2Options) {
    let dir = tmp.join("s1a");
    stage_one("stages/fig7_s1_n32.json", &dir);
    let fixed: MorphScene = scene::load(Path::new("stages/fig7_1.json")).expect("stage-two scene");
    let ad: MorphScene =
        scene::load(Path::new("stages/fig7_1_adaptive.json")).expect("stage-two scene");
    let mut fine = ad.clone();
    if let Some(a) = &mut fine.adaptive {
        a.tol = 1e-3;
    }
    println!("| scene | step | wall [s] | cells | steps | s/step | GMRES it/step | CG it/step | φ / ρ unknowns per step | rejected / retried | asphericity | Hausdorff to fixed [h] |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut reference = None;
    for (label, sc) in [
        ("fixed τ = 0.001", &fixed),
        ("adaptive, tol 1e-2", &ad),
        ("adaptive, tol 1e-3", &fine),
    ] {
        let out = tmp.join("s2a");
        let t0 = std::time::Instant::now();
        let Outcome::Finished(s) =
            stage2::run(sc, &dir.join("defects.json"), &out, opts).expect("stage two")
        else {
            continue;
        };
        let wall = t0.elapsed().as_secs_f64();
        let surf = capsid::io::read_vtu(&out.join(&s.surfaces.last().expect("surface").file))
            .expect("final surface");
        let hd = reference.as_ref().map_or("–".to_string(), |r| {
            let d = capsid::stage2::outputs::hausdorff(r, &surf).expect("hausdorff");
            format!("{:.3}", d / sc.h)
        });
        let counts = s.step_control.as_ref().map_or("–".to_string(), |c| {
            format!("{} / {}", c.rejected, c.retried)
        });
        println!(
            "| fig7_1 (T = 1) | {label} | {wall:.1} | {} | {counts} | {:.4e} | {hd} |",
            run_columns(&s),
            s.asphericity
        );
        if reference.is_none() {
            reference = Some(surf);
        }
        let _ = std::fs::remove_dir_all(&out);
    }
}

/// Fig 7.1 for 100 steps at κ = h = 0.6 (`stages/fig7_1.json`, Jacobi density CG as `auto`
/// picks it there) and at κ = h = 0.3 (`stages/study/kappa/fig7_1_k0.3.json`, factored, and
/// the same with `factored_cubic`), in the order 0.6, 0.3, 0.3 cubic, 0.6, twice: wall and
/// phase times and the ratio of each 0.3 run to the mean of its round's two 0.6 runs.
fn kappa_ratio(tmp: &Path, opts: &Stage2Options) {
    let steps = 100;
    let dir = tmp.join("s1k");
    let thick = prepare("stages/fig7_s1_n32.json", &dir, "stages/fig7_1.json", steps);
    let mut thin: MorphScene =
        scene::load(Path::new("stages/study/kappa/fig7_1_k0.3.json")).expect("stage-two scene");
    thin.t_end = steps as f64 * thin.tau;
    thin.output_times = vec![0.0, thin.t_end];
    let mut cubic = thin.clone();
    cubic.density_preconditioner = DensityPreconditioner::FactoredCubic;
    let from = dir.join("defects.json");
    println!();
    println!("| round | κ = h | density CG | wall [s] | φ [s] | density [s] | cells | steps | s/step | GMRES it/step | CG it/step | φ / ρ unknowns per step | wall ÷ κ = 0.6 |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for round in 1..=2 {
        let mut rows = Vec::new();
        for (sc, label) in [
            (&thick, "auto (jacobi)"),
            (&thin, "factored"),
            (&cubic, "factored_cubic"),
            (&thick, "auto (jacobi)"),
        ] {
            let out = stage2::run(sc, &from, &tmp.join("s2k"), opts).expect("stage two");
            let Outcome::Finished(s) = out else { continue };
            rows.push((sc.kappa, label, *s));
        }
        let base: Vec<f64> = rows
            .iter()
            .filter(|r| r.0 == thick.kappa)
            .map(|r| r.2.wall_time_s)
            .collect();
        // NaN when neither κ = 0.6 run of the round finished.
        let base = base.iter().sum::<f64>() / base.len() as f64;
        for (kappa, label, s) in &rows {
            let (phi, rho) = s
                .phase_seconds
                .as_ref()
                .map_or((f64::NAN, f64::NAN), |p| (p.phi, p.density));
            println!(
                "| {round} | {kappa} | {label} | {:.2} | {phi:.2} | {rho:.2} | {} | {:.2} |",
                s.wall_time_s,
                run_columns(s),
                s.wall_time_s / base
            );
        }
    }
}
