//! `kneelog view`: show a session in the Rerun viewer (spawned, saved as .rrd, or streamed
//! to a running viewer). See docs/viewer.md.

use std::path::PathBuf;

/// Arguments of `kneelog view`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("sink").args(["spawn", "save", "connect"])))]
pub struct Args {
    /// Session file (.mcap), raw or fused.
    pub file: PathBuf,
    /// Start a Rerun viewer (the default when `rerun` is on PATH).
    #[arg(long)]
    pub spawn: bool,
    /// Write an .rrd file instead of showing it.
    #[arg(long, value_name = "OUT.rrd")]
    pub save: Option<PathBuf>,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL")]
    pub connect: Option<String>,
    /// Show this trial (its `trial:<NAME>` events) at full rate.
    #[arg(long, value_name = "NAME")]
    pub trial: Option<String>,
    /// Start of the full-rate window, seconds of session time (of the trial with --trial).
    #[arg(long, value_name = "T")]
    pub from: Option<f64>,
    /// End of the full-rate window, seconds of session time (of the trial with --trial).
    #[arg(long, value_name = "T")]
    pub to: Option<f64>,
    /// Viewer layout.
    #[arg(long, default_value = "clinician", value_parser = ["clinician", "alignment"])]
    pub layout: String,
}
