//! `kneelog demo`: simulate the five default subjects, fuse them, evaluate them against the
//! paper's Table 1 and say where the files are. Needs no hardware.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use rayon::prelude::*;

use kneelog_pipeline::fuse::{FuseOptions, fuse_file};

use super::{eval, fuse, record, report};
use crate::progress;

/// Arguments of `kneelog demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder for `<subject>.raw.mcap`, `<subject>.fused.mcap`, `eval.json`.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Parallel jobs (default: all cores). Output does not depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Open the Rerun viewer on subject S1's fused session when done.
    #[arg(long)]
    pub spawn: bool,
}

/// Number of default subjects the simulator provides.
const SUBJECTS: u32 = 5;

/// Runs `kneelog demo`.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    if args.spawn {
        // Refused before the work in a build without the viewer.
        super::viewer::can_spawn()?;
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.jobs.unwrap_or(0))
        .build()
        .context("thread pool")?;
    let steps = u64::from(SUBJECTS) * 3 + 1;
    let bar = progress::bar(true, steps, "demo");

    let fused: Vec<PathBuf> = pool.install(|| {
        (1..=SUBJECTS)
            .into_par_iter()
            .map(|s| -> anyhow::Result<PathBuf> {
                let name = format!("S{s}");
                let raw = args.out.join(format!("{name}.raw.mcap"));
                let out = args.out.join(format!("{name}.fused.mcap"));
                bar.set_message(format!("simulate {name}"));
                record::record_sim(
                    &record::SimArgs {
                        protocol: "tognetti2015".into(),
                        subject: s,
                        seed: None,
                        duration: None,
                        slip: None,
                        placement: "band".into(),
                        no_calibration: false,
                        imu_errors: "basic".into(),
                        output: raw.clone(),
                        write: Default::default(),
                    },
                    false,
                )
                .with_context(|| format!("simulating subject {s}"))?;
                bar.inc(1);
                bar.set_message(format!("fuse {name}"));
                fuse_file(
                    &raw,
                    &out,
                    &FuseOptions {
                        direct_io: fuse::direct_io(),
                        ..FuseOptions::default()
                    },
                )
                .with_context(|| format!("fusing {}", raw.display()))?;
                bar.inc(1);
                bar.set_message(format!("report {name}"));
                let html_path = args.out.join(format!("{name}.report.html"));
                let html = report::render(
                    &out,
                    &report::Args::with_defaults(out.clone(), html_path.clone()),
                )
                .with_context(|| format!("reporting {}", out.display()))?;
                std::fs::write(&html_path, html)
                    .with_context(|| format!("writing {}", html_path.display()))?;
                bar.inc(1);
                Ok(out)
            })
            .collect::<anyhow::Result<Vec<_>>>()
    })?;

    bar.set_message("evaluate");
    let sessions = fused
        .iter()
        .map(|f| kneelog_pipeline::eval::evaluate_session(f))
        .collect::<Result<Vec<_>, _>>()?;
    let report =
        kneelog_pipeline::eval::summarise(sessions, kneelog_pipeline::eval::Against::Reference);
    let json_path = args.out.join("eval.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    bar.inc(1);
    bar.set_message("viewer file");
    let first = fused
        .first()
        .ok_or_else(|| anyhow::anyhow!("no session was fused"))?;
    let rrd = args.out.join("S1.rrd");
    let rrd_written = super::viewer::save_rrd(first, &rrd)
        .with_context(|| format!("writing {}", rrd.display()))?;
    bar.finish_and_clear();

    print!("{}", eval::render_table(&report));
    println!("\nFiles in {}:", args.out.display());
    for s in 1..=SUBJECTS {
        println!("  S{s}.raw.mcap  S{s}.fused.mcap  S{s}.report.html");
    }
    println!("  eval.json  (kneelog eval --json of the five fused sessions)");
    if rrd_written {
        println!(
            "  S1.rrd     (S1 for the Rerun viewer: `rerun {}`)",
            rrd.display()
        );
    }
    println!(
        "Next: kneelog info {0}/S1.fused.mcap; kneelog eval --against truth {0}/*.fused.mcap",
        args.out.display()
    );
    if args.spawn {
        super::viewer::spawn(first)?;
    }
    Ok(ExitCode::SUCCESS)
}
