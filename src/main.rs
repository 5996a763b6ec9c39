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
        /// Wall-clock seconds between checkpoints.
        #[arg(long, default_value_t = 60.0)]
        checkpoint_seconds: f64,
    },
    /// Print a readable summary of a defects artifact.
    Inspect {
        /// defects.json of a stage-one run.
        defects: PathBuf,
    },
    /// Draw Figs 5.1–5.4 from the stage-one runs under a directory (default data/fig5).
    Fig5 {
        #[arg(long, default_value = "data/fig5")]
        data: PathBuf,
    },
}

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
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
        Command::Inspect { defects } => {
            let (art, _) = DefectsArtifact::load(&defects)?;
            println!("{}", stage1::describe(&art));
        }
        Command::Fig5 { data } => {
            let written = capsid::figures::fig5(&data)?;
            for w in written {
                println!("wrote {}", w.display());
            }
        }
    }
    Ok(())
}
