//! `kneelog record import ...`: sessions from files that existing hardware produces.

use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use kneelog_ingest::csv::{self, CsvOptions};
use kneelog_ingest::gonio_synth::GonioSynth;
use kneelog_ingest::sensbiotk::{self, SensbiotkOptions};
use kneelog_ingest::xsens::{self, XsensOptions};
use kneelog_mcap::{SessionWriter, WriterOptions, meta};

/// File formats that can be imported.
#[derive(Debug, clap::Subcommand)]
pub enum ImportCommand {
    /// CSV v1 (docs/format.md).
    Csv(CsvArgs),
    /// Xsens MT Manager text exports, one per sensor (docs/protocol.md, "Xsens import").
    Xsens(XsensArgs),
    /// sensbiotk FOX IMU logs, thigh and shank (docs/cli.md, "record import").
    Sensbiotk(SensbiotkArgs),
}

/// Options shared by the importers.
#[derive(Debug, clap::Args)]
pub struct Common {
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Print what was imported as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Goniometer two-point calibration `0:<dR at 0 deg>,90:<dR at 90 deg>` (overrides the
    /// file's).
    #[arg(long, value_parser = kneelog_ingest::parse_gonio_cal)]
    pub gonio_cal: Option<(f64, f64, f64, f64)>,
    /// Synthesise the goniometer from the reference angle with the simulator's textile
    /// model (off by default; the session then says `synthetic_goniometer = true`).
    #[arg(long)]
    pub synth_goniometer: bool,
    /// Simulated subject (1..5) whose goniometer parameters the synthesis uses.
    #[arg(long, default_value_t = 1)]
    pub synth_subject: u32,
    /// Seed of the synthetic goniometer's noise (default: the subject's own).
    #[arg(long)]
    pub synth_seed: Option<u64>,
    /// How the file is written.
    #[command(flatten)]
    pub write: super::shared::WriteArgs,
}

/// Arguments of `kneelog record import csv`.
#[derive(Debug, clap::Args)]
pub struct CsvArgs {
    /// Input CSV file.
    pub file: PathBuf,
    /// Shared options.
    #[command(flatten)]
    pub common: Common,
}

/// Arguments of `kneelog record import xsens`.
#[derive(Debug, clap::Args)]
pub struct XsensArgs {
    /// Export of the thigh sensor.
    #[arg(long)]
    pub thigh: PathBuf,
    /// Export of the shank sensor.
    #[arg(long)]
    pub shank: PathBuf,
    /// A goniometer recorded alongside: CSV with `gonio_delta_r` and `PacketCounter` or `t_s`.
    #[arg(long)]
    pub goniometer: Option<PathBuf>,
    /// Subject identifier.
    #[arg(long, default_value = "unknown")]
    pub subject: String,
    /// Instrumented side, `left` or `right`.
    #[arg(long, default_value = "right", value_parser = ["left", "right"])]
    pub side: String,
    /// Protocol name.
    #[arg(long, default_value = "xsens")]
    pub protocol: String,
    /// Shared options.
    #[command(flatten)]
    pub common: Common,
}

/// Arguments of `kneelog record import sensbiotk`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["trial", "thigh"])))]
pub struct SensbiotkArgs {
    /// Log of the thigh unit.
    #[arg(long, requires = "shank")]
    pub thigh: Option<PathBuf>,
    /// Log of the shank unit.
    #[arg(long, requires = "thigh")]
    pub shank: Option<PathBuf>,
    /// A trial directory: its `*_THIGH.csv` and `*_SHANK.csv` (those of `--side` when it
    /// holds both legs).
    #[arg(long, conflicts_with_all = ["thigh", "shank"])]
    pub trial: Option<PathBuf>,
    /// Subject identifier.
    #[arg(long, default_value = "unknown")]
    pub subject: String,
    /// Instrumented side, `left` or `right`.
    #[arg(long, default_value = "right", value_parser = ["left", "right"])]
    pub side: String,
    /// Protocol name.
    #[arg(long, default_value = "sensbiotk")]
    pub protocol: String,
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Print what was imported as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// How the file is written.
    #[command(flatten)]
    pub write: super::shared::WriteArgs,
}

/// The `--json` object of an import: the output file and its counts.
fn print_json(output: &Path, counts: serde_json::Value) {
    let mut v = serde_json::json!({ "output": output.display().to_string() });
    if let (Some(o), serde_json::Value::Object(c)) = (v.as_object_mut(), counts) {
        o.extend(c);
    }
    println!("{v}");
}

/// `kneelog.session` fields given on the command line.
fn session_fields(subject: &str, side: &str, protocol: &str) -> BTreeMap<String, String> {
    BTreeMap::from([
        (meta::session::SUBJECT.to_string(), subject.to_string()),
        (meta::session::SIDE.to_string(), side.to_string()),
        (meta::session::PROTOCOL.to_string(), protocol.to_string()),
    ])
}

fn synth(c: &Common) -> anyhow::Result<Option<GonioSynth>> {
    Ok(if c.synth_goniometer {
        Some(GonioSynth::new(c.synth_subject, c.synth_seed)?)
    } else {
        None
    })
}

/// Writes into `out` through `f` (the output policy of `kneelog_pipeline::output`: never over one of
/// `inputs`, renamed into place only when `f` and the writer succeeded).
fn write_session<T>(
    out: &Path,
    inputs: &[&Path],
    write: &super::shared::WriteArgs,
    f: impl FnOnce(&mut SessionWriter<std::io::BufWriter<std::fs::File>>) -> anyhow::Result<T>,
) -> anyhow::Result<T> {
    let staged = kneelog_pipeline::output::Staged::new(out, inputs)?;
    let mut w = SessionWriter::create(staged.path(), write.apply(WriterOptions::recording()))
        .with_context(|| format!("creating {}", out.display()))?;
    let v = f(&mut w)?;
    w.finish().context("finishing the MCAP file")?;
    staged.commit()?;
    Ok(v)
}

/// Runs `kneelog record import ...`.
pub fn run(cmd: ImportCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        ImportCommand::Csv(a) => {
            super::shared::refuse_json_to_dash(a.common.json, &a.common.output)?;
            let file = std::fs::File::open(&a.file)
                .with_context(|| format!("opening {}", a.file.display()))?;
            let opts = CsvOptions {
                gonio_cal: a.common.gonio_cal,
                synth: synth(&a.common)?,
            };
            let label = a.file.display().to_string();
            let r = write_session(&a.common.output, &[&a.file], &a.common.write, |w| {
                Ok(csv::import(BufReader::new(file), &label, w, opts)?)
            })?;
            if a.common.json {
                print_json(
                    &a.common.output,
                    serde_json::json!({ "rows": r.rows, "samples": r.samples }),
                );
            }
            crate::ui::say!(
                "kneelog: wrote {} ({} rows, {} samples)",
                a.common.output.display(),
                r.rows,
                r.samples
            );
        }
        ImportCommand::Xsens(a) => {
            super::shared::refuse_json_to_dash(a.common.json, &a.common.output)?;
            let mut inputs = vec![a.thigh.as_path(), a.shank.as_path()];
            inputs.extend(a.goniometer.as_deref());
            kneelog_pipeline::output::refuse_input(&a.common.output, &inputs)?;
            let rate_hz = xsens::update_rate(&a.thigh)?;
            let session = session_fields(&a.subject, &a.side, &a.protocol);
            let goniometer = match &a.goniometer {
                None => None,
                Some(p) => {
                    let f = std::fs::File::open(p)
                        .with_context(|| format!("opening {}", p.display()))?;
                    Some(xsens::read_goniometer_from(
                        BufReader::new(f),
                        &p.display().to_string(),
                        rate_hz,
                        a.common.gonio_cal,
                    )?)
                }
            };
            let no_goniometer = goniometer.is_none() && !a.common.synth_goniometer;
            let opts = XsensOptions {
                session,
                goniometer,
                synth: synth(&a.common)?,
            };
            let r = write_session(&a.common.output, &inputs, &a.common.write, |w| {
                Ok(xsens::import_files(&a.thigh, &a.shank, w, opts)?)
            })?;
            for l in r.lines() {
                eprintln!("kneelog: {l}");
            }
            if no_goniometer {
                crate::ui::say!(
                    "kneelog: note: no --goniometer and no --synth-goniometer: the session has no /goniometer channel"
                );
            }
            if a.common.json {
                print_json(
                    &a.common.output,
                    serde_json::json!({
                        "samples": r.samples,
                        "reference_angles": r.reference_angles,
                        "goniometer_samples": r.goniometer_samples,
                    }),
                );
            }
            crate::ui::say!(
                "kneelog: wrote {} ({} samples, {} reference angles, {} goniometer samples)",
                a.common.output.display(),
                r.samples,
                r.reference_angles,
                r.goniometer_samples
            );
        }
        ImportCommand::Sensbiotk(a) => {
            super::shared::refuse_json_to_dash(a.json, &a.output)?;
            let (thigh_path, shank_path) = match (&a.trial, &a.thigh, &a.shank) {
                (Some(dir), _, _) => sensbiotk::trial_files(dir, &a.side)?,
                (None, Some(t), Some(s)) => (t.clone(), s.clone()),
                _ => anyhow::bail!("give --trial DIR or both --thigh and --shank"),
            };
            let inputs = [thigh_path.as_path(), shank_path.as_path()];
            kneelog_pipeline::output::refuse_input(&a.output, &inputs)?;
            let thigh = sensbiotk::read(&thigh_path)?;
            let shank = sensbiotk::read(&shank_path)?;
            let opts = SensbiotkOptions {
                session: session_fields(&a.subject, &a.side, &a.protocol),
            };
            let r = write_session(&a.output, &inputs, &a.write, |w| {
                Ok(sensbiotk::import(&thigh, &shank, w, opts)?)
            })?;
            for l in r.lines() {
                eprintln!("kneelog: {l}");
            }
            if a.json {
                print_json(
                    &a.output,
                    serde_json::json!({ "samples": r.samples, "goniometer_samples": 0 }),
                );
            }
            crate::ui::say!(
                "kneelog: wrote {} ({} samples, no goniometer)",
                a.output.display(),
                r.samples
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
