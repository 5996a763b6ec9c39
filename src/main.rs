//! `capsid` command line: one subcommand per stage; all logic lives in the library.

use anyhow::{Context, Result};
use capsid::artifact::DefectsArtifact;
use capsid::scene::{self, PfcScene};
use capsid::stage1::{self, RunOptions};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "capsid",
    version,
    about = "PFC capsids: stage one (sharp sphere) and stage two (diffuse morphology)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Stage one: equilibrate the PFC density on a sphere and write defects.json + mesh.vtu.
    Pfc {
        /// Scene file (JSON), e.g. stages/n42.json.
        #[arg(long)]
        scene: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Continue from <out>/checkpoint.json.
        #[arg(long)]
        resume: bool,
        /// Wall-clock seconds between checkpoints (finite, ≥ 0).
        #[arg(long, default_value_t = 60.0, value_parser = seconds, allow_hyphen_values = true)]
        checkpoint_seconds: f64,
    },
    /// Stage two: the coupled diffuse evolution from a stage-one artifact.
    Morph {
        /// Scene file (JSON), e.g. stages/fig7_1.json.
        #[arg(long)]
        scene: PathBuf,
        /// Stage-one defects.json.
        #[arg(long)]
        from: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Continue from <out>/checkpoint.bin.
        #[arg(long)]
        resume: bool,
        /// Wall-clock seconds between checkpoints (finite, ≥ 0).
        #[arg(long, default_value_t = 120.0, value_parser = seconds, allow_hyphen_values = true)]
        checkpoint_seconds: f64,
        /// Stop after this many steps (writing a checkpoint), e.g. to test --resume.
        #[arg(long)]
        stop_after: Option<usize>,
    },
    /// R*(N): the radius of least stage-one energy per area that keeps the icosahedral N-particle
    /// state (golden section around the scene's radius; writes <out>/rstar.json and the points).
    Rstar {
        /// Stage-one scene (JSON), e.g. stages/fig5_n42.json.
        #[arg(long)]
        scene: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Bracket half-width relative to the scene's radius R0.
        #[arg(long, default_value_t = 0.06)]
        width: f64,
        /// Final bracket width relative to R0.
        #[arg(long, default_value_t = 2e-3)]
        tol: f64,
        /// Most stage-one runs.
        #[arg(long, default_value_t = 40)]
        max_evals: usize,
    },
    /// Print a readable summary of a defects artifact.
    Inspect {
        /// defects.json of a stage-one run.
        defects: PathBuf,
    },
    /// Whether a finished stage-two run (its summary.json) or a checkpoint (checkpoint.bin) was
    /// made by this build's numerics (exit 0) or by an older one whose results differ, or cannot
    /// be read (exit 1, saying why); `make` reruns such runs.
    CheckRun {
        /// summary.json or checkpoint.bin of a stage-two run.
        summary: PathBuf,
    },
    /// Grain-boundary scars of a stage-two run: its final defects grouped into chains along the
    /// Delaunay neighbours, as JSON on stdout.
    Scars {
        /// summary.json of a stage-two run.
        summary: PathBuf,
    },
    /// Speed-versus-accuracy charts, stability map and failure modes of stage one (SVG + JSON).
    Chart {
        /// Output directory.
        #[arg(long, default_value = "data/chart")]
        out: PathBuf,
        /// Fewer points (about 15 s), to test the pipeline.
        #[arg(long)]
        quick: bool,
        /// The stage-two chart (grid spacings, band and box) instead of the stage-one charts.
        #[arg(long)]
        stage2: bool,
    },
    /// Draw Figs 7.1–7.6 from the stage-two runs under a directory (default data/fig7).
    Fig7 {
        #[arg(long, default_value = "data/fig7")]
        data: PathBuf,
    },
    /// Draw Figs 5.1–5.4 from the stage-one runs under a directory (default data/fig5).
    Fig5 {
        #[arg(long, default_value = "data/fig5")]
        data: PathBuf,
    },
    /// Size study: Δe, Δg and R*/R(N) against N with fits, from the rstar.json under a directory
    /// (default data/study); writes study_*.svg/png and study.json there. When <data>/kappa holds
    /// stage-two runs named <family>_k<κ>, also the interface-width limit (study_kappa.*); when
    /// <data>/shape holds stage-two runs, also the asphericity against N (study_shape*.*).
    Study {
        #[arg(long, default_value = "data/study")]
        data: PathBuf,
        /// Only the interface-width limit, from <data>/kappa.
        #[arg(long, conflicts_with = "shape")]
        kappa: bool,
        /// Only the asphericity against N of both stiffness models, from <data>/shape.
        #[arg(long)]
        shape: bool,
        /// Print the stage-one artifact at R* of the R* search in this directory (its
        /// rstar.json's at_r_star.defects, as a path from where the directory is given) and exit.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["kappa", "shape"])]
        artifact_of: Option<PathBuf>,
    },
}

/// `--checkpoint-seconds`: a finite number ≥ 0.
fn seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        Ok(v) => Err(format!("must be a finite number ≥ 0 (got {v})")),
        Err(e) => Err(format!("not a number: {e}")),
    }
}

/// The error and its causes, each said once: a cause whose text the message already holds (an
/// error that quotes its source) is not repeated.
fn message(e: &anyhow::Error) -> String {
    let mut msg = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if msg.contains(&text) {
            continue;
        }
        if !msg.is_empty() {
            msg.push_str(": ");
        }
        msg.push_str(&text);
    }
    msg
}

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {}", message(&e));
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Pfc {
            scene,
            out,
            resume,
            checkpoint_seconds,
        } => {
            let sc: PfcScene = scene::load(&scene)?;
            let opts = RunOptions {
                resume,
                checkpoint_seconds,
                ..RunOptions::default()
            };
            let art = stage1::run(&sc, &out, &opts)
                .with_context(|| format!("running scene {}", scene.display()))?;
            println!("{}", stage1::describe(&art));
            println!("wrote {}", out.join("defects.json").display());
            if !art.run.converged {
                eprintln!(
                    "warning: {}: not steady: {}",
                    scene.display(),
                    art.run.stop_reason
                );
            }
        }
        Command::Morph {
            scene,
            from,
            out,
            resume,
            checkpoint_seconds,
            stop_after,
        } => {
            let sc: capsid::stage2::MorphScene = scene::load(&scene)?;
            let opts = capsid::stage2::Stage2Options {
                resume,
                checkpoint_seconds,
                stop_after,
                ..Default::default()
            };
            match capsid::stage2::run(&sc, &from, &out, &opts)
                .with_context(|| format!("running scene {}", scene.display()))?
            {
                capsid::stage2::Outcome::Finished(s) => {
                    println!(
                        "{}: {} steps, t = {}, particles {} (stage one {}), defects {} -> {}, asphericity {:.3e}, {:.3} s/step, φ {:.1} s + density {:.1} s in this process, GMRES {:.1} / CG {:.1} iterations per step, peak memory {:.0} MiB",
                        s.scene_name,
                        s.steps,
                        s.simulated_time,
                        s.particles_final,
                        s.particles_stage1,
                        s.defects_initial,
                        s.defects_final,
                        s.asphericity,
                        s.seconds_per_step,
                        s.phase_seconds.map_or(0.0, |p| p.phi),
                        s.phase_seconds.map_or(0.0, |p| p.density),
                        s.mean_phi_iterations,
                        s.mean_rho_iterations,
                        s.peak_memory_mb
                    );
                    println!("wrote {}", out.join("summary.json").display());
                }
                capsid::stage2::Outcome::Stopped { step } => {
                    println!(
                        "stopped after step {step}; checkpoint in {}",
                        out.join(capsid::stage2::CHECKPOINT_FILE).display()
                    );
                }
            }
        }
        Command::Rstar {
            scene,
            out,
            width,
            tol,
            max_evals,
        } => {
            let sc: PfcScene = scene::load(&scene)?;
            let opts = capsid::rstar::SearchOptions {
                rel_width: width,
                rel_tol: tol,
                max_evals,
            };
            let r = capsid::rstar::search(&sc, &scene.display().to_string(), &out, &opts)
                .with_context(|| format!("R* search for scene {}", scene.display()))?;
            let diff = |a: Option<f64>, b: Option<f64>| a.zip(b).map_or(f64::NAN, |(a, b)| a - b);
            let p = &r.at_r_star;
            println!(
                "{}: N = {}, R0 = {:.4}, R* = {:.4} (R*/R0 = {:.4}, bracket [{:.4}, {:.4}], {} points, converged {}, excluded ends {}/{}), e/A = {:.6}, e pent - hex = {:.4}, g pent - hex = {:.4}",
                r.scene_name,
                r.particles,
                r.radius_rule,
                r.r_star,
                r.r_star / r.radius_rule,
                r.final_bracket[0],
                r.final_bracket[1],
                r.points.len(),
                r.converged,
                r.excluded_lower,
                r.excluded_upper,
                r.energy_per_area_star,
                diff(p.e_pentamer, p.e_hexamer),
                diff(p.g_pentamer, p.g_hexamer)
            );
            println!("wrote {}", out.join("rstar.json").display());
        }
        Command::Inspect { defects } => {
            let (art, _) = DefectsArtifact::load_checked(&defects)?;
            println!("{}", stage1::describe(&art));
        }
        Command::CheckRun { summary } => {
            let version = if summary.extension().is_some_and(|e| e == "bin") {
                let (meta, _) = capsid::stage2::checkpoint::read_checkpoint(&summary)
                    .with_context(|| {
                        format!("{}: not a stage-two checkpoint", summary.display())
                    })?;
                meta["numerics_version"].as_u64().unwrap_or(1) as u32
            } else {
                capsid::study::read_morph_summary(&summary)?.numerics_version
            };
            let current = capsid::stage2::NUMERICS_VERSION;
            if version != current {
                anyhow::bail!(
                    "{}: made by numerics version {version} (field `numerics_version`), this build is {current}: rerun it",
                    summary.display(),
                );
            }
            println!("{}: numerics version {current}, current", summary.display());
        }
        Command::Scars { summary } => {
            let r = capsid::figures::run_scars(&summary)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::Chart {
            out,
            quick,
            stage2: true,
        } => {
            for f in capsid::chart::stage2::chart_stage2(&out, quick)? {
                println!("wrote {}", f.display());
            }
        }
        Command::Chart { out, quick, .. } => {
            use std::io::IsTerminal;
            let opts = capsid::chart::ChartOptions {
                quick,
                progress: std::io::stderr().is_terminal() && std::env::var_os("CI").is_none(),
            };
            let report = capsid::chart::chart(&out, &opts)
                .with_context(|| format!("capsid chart --out {}", out.display()))?;
            for f in &report.files {
                println!("wrote {}", f.display());
            }
            println!("chart: {:.0} s", report.wall_time_s);
        }
        Command::Fig7 { data } => {
            for w in capsid::figures::fig7(&data)? {
                println!("wrote {}", w.display());
            }
        }
        Command::Fig5 { data } => {
            let written = capsid::figures::fig5(&data)?;
            for w in written {
                println!("wrote {}", w.display());
            }
        }
        Command::Study {
            artifact_of: Some(dir),
            ..
        } => {
            let a = capsid::study::shape::artifact_of(&dir)
                .with_context(|| format!("capsid study --artifact-of {}", dir.display()))?;
            println!("{}", a.display());
        }
        Command::Study {
            data, kappa, shape, ..
        } => {
            use capsid::study::Only;
            let only = match (kappa, shape) {
                (true, _) => Only::Kappa,
                (_, true) => Only::Shape,
                _ => Only::All,
            };
            let all = capsid::study::study_only(&data, only)
                .with_context(|| format!("capsid study --data {}", data.display()))?;
            if let Some(r) = &all.size {
                print_size_study(r);
            }
            if let Some(k) = &all.kappa {
                print_kappa_study(k);
            }
            if let Some(why) = &all.kappa_skipped {
                eprintln!("κ study not drawn (`capsid study --kappa` shows why): {why}");
            }
            if let Some(s) = &all.shape {
                print_shape_study(s);
            }
            if let Some(why) = &all.shape_skipped {
                eprintln!("shape study not drawn (`capsid study --shape` shows why): {why}");
            }
        }
    }
    Ok(())
}

fn print_size_study(r: &capsid::study::StudyReport) {
    for row in &r.rows {
        let rule = row.at_rule.as_ref();
        let f = |v: Option<f64>| v.map_or("missing".to_string(), |v| format!("{v:.4}"));
        println!(
            "N = {}: R*/R(N) = {:.4}{}, Δe at R* {:.4}, at R(N) {}, Δg at R* {:.4}, at R(N) {}",
            row.n,
            row.r_star_over_r_rule,
            match (row.excluded_lower, row.excluded_upper) {
                (true, _) => " (lower edge)",
                (_, true) => " (upper edge)",
                _ => "",
            },
            row.at_r_star.delta_e,
            f(rule.map(|d| d.delta_e)),
            row.at_r_star.delta_g,
            f(rule.map(|d| d.delta_g)),
        );
    }
    for w in &r.files {
        println!("wrote {}", w.display());
    }
}

fn print_kappa_study(k: &capsid::study::kappa::KappaReport) {
    for f in &k.families {
        for r in &f.runs {
            println!(
                "{}: κ = h = {}, {} steps to t = {} ({}), asphericity {:.4e}",
                r.scene_name,
                r.kappa,
                r.steps,
                r.simulated_time,
                r.stop_reason.as_deref().unwrap_or("stop not recorded"),
                r.asphericity
            );
        }
        for s in &f.steps {
            println!(
                "{}: κ {} -> {}: Hausdorff {:.4} (= {:.3e} R), asphericity change {:+.2}%",
                f.family,
                s.kappa_coarse,
                s.kappa_fine,
                s.hausdorff,
                s.hausdorff_over_r,
                100.0 * s.asphericity_rel_change
            );
        }
        if let Some(o) = &f.observed_rate {
            match o.order {
                Some(p) => println!(
                    "{}: observed rate p = {p:.2} over κ = {:?}; κ = {} is about {:.4} (= {:.3e} R) from the κ -> 0 shape at that rate",
                    f.family,
                    o.kappas,
                    o.kappas[0],
                    o.extrapolated_error.unwrap_or(f64::NAN),
                    o.extrapolated_error_over_r.unwrap_or(f64::NAN)
                ),
                None => println!("{}: {}", f.family, o.note),
            }
        }
    }
    for u in &k.unfinished {
        println!("unfinished (not used): {u}");
    }
    for w in &k.files {
        println!("wrote {}", w.display());
    }
}

fn print_shape_study(s: &capsid::study::shape::ShapeReport) {
    println!(
        "{:<28} {:>6} {:>12} {:>7} {:>10}",
        "series", "N", "asphericity", "steady", "t"
    );
    for ser in &s.series {
        for p in &ser.points {
            println!(
                "{:<28} {:>6} {:>12.4e} {:>7} {:>10}",
                ser.label,
                p.n,
                p.asphericity,
                if p.steady { "yes" } else { "t_end" },
                p.simulated_time
            );
        }
        if let Some(f) = &ser.fit {
            println!(
                "{}: asphericity ~ N^{:.3} (R² = {:.3}, {} steady points, N = {}-{})",
                ser.label, f.slope, f.r2, f.points, f.n_min, f.n_max
            );
        }
    }
    println!("regular icosahedron: {:.4e}", s.icosahedron);
    for r in s.runs.iter().filter(|r| r.lost_particles) {
        println!(
            "lost particles (not plotted): {} ({} -> {})",
            r.summary, r.particles_initial, r.particles_final
        );
    }
    for k in &s.skipped {
        println!("skipped: {}: {}", k.dir, k.reason);
    }
    for w in &s.files {
        println!("wrote {}", w.display());
    }
}
