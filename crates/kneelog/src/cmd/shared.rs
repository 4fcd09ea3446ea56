//! Flags and helpers that several commands share (defined once, so they parse alike).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use kneelog_rerun::{LiveOptions, LiveSummary, LiveViewer, Sink};

use crate::exit;

/// The live-view flags shared by `record sim` and `record udp` (docs/viewer.md, "Live").
#[derive(Debug, Clone, Default, clap::Args)]
#[command(group(clap::ArgGroup::new("live").args(["view", "view_save", "view_connect"])))]
pub struct LiveViewArgs {
    /// Stream to a Rerun viewer while recording (spawns `rerun` from PATH).
    #[arg(long)]
    pub view: bool,
    /// Stream the live view into an .rrd file instead of a viewer.
    #[arg(long, value_name = "OUT.rrd")]
    pub view_save: Option<PathBuf>,
    /// Stream the live view to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL")]
    pub view_connect: Option<String>,
}

impl LiveViewArgs {
    /// The sink asked for, if any; `--view` without `rerun` on PATH is an error (exit 4)
    /// raised before anything is recorded.
    pub fn sink(&self) -> anyhow::Result<Option<Sink>> {
        if let Some(p) = &self.view_save {
            return Ok(Some(Sink::Save(p.clone())));
        }
        if let Some(u) = &self.view_connect {
            return Ok(Some(Sink::Connect(u.clone())));
        }
        if !self.view {
            return Ok(None);
        }
        if kneelog_rerun::rerun_on_path(std::env::var_os("PATH").as_deref()).is_none() {
            return Err(exit::coded(
                exit::MISSING_INPUT,
                format!(
                    "--view: no `rerun` viewer on PATH: {}",
                    kneelog_rerun::INSTALL_HINT
                ),
            ));
        }
        Ok(Some(Sink::Spawn))
    }

    /// Opens the live view (recording name `output`'s file name) when one was asked for.
    pub fn open(
        &self,
        output: &Path,
        metadata: &[(String, BTreeMap<String, String>)],
    ) -> anyhow::Result<Option<LiveViewer>> {
        let Some(sink) = self.sink()? else {
            return Ok(None);
        };
        let name = output
            .file_name()
            .map_or_else(|| "live".to_owned(), |n| n.to_string_lossy().into_owned());
        match LiveViewer::open(&sink, &name, metadata, LiveOptions::default()) {
            Ok(v) => Ok(Some(v)),
            Err(e) => Err(anyhow::Error::new(e).context("opening the live view")),
        }
    }
}

/// One line saying what the live view sent (also with `--quiet`: it is the live view's
/// result, and says when it stopped early).
pub fn live_report(sum: &LiveSummary) {
    let status = match &sum.error {
        Some(e) => format!(", stopped early: {e}"),
        None => String::new(),
    };
    eprintln!(
        "kneelog: live view: {} rows on {} entities in {} batches{status}",
        sum.total_rows,
        sum.rows.len(),
        sum.flushes
    );
}

/// Parses `90`, `90s`, `10m`, `1.5h` into seconds.
pub fn parse_duration_s(s: &str) -> Result<f64, String> {
    let s = s.trim();
    let (num, mult) = match s.chars().last() {
        Some('s') => (&s[..s.len() - 1], 1.0),
        Some('m') => (&s[..s.len() - 1], 60.0),
        Some('h') => (&s[..s.len() - 1], 3600.0),
        Some('d') => (&s[..s.len() - 1], 86400.0),
        _ => (s, 1.0),
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a duration (examples: 90s, 10m, 24h)"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("duration must be positive, got `{s}`"));
    }
    Ok(v * mult)
}

/// Refuses `--json` with `-o -`: standard output then carries the output file alone.
pub fn refuse_json_on_stdout(
    staged: &kneelog_pipeline::output::Staged,
    json: bool,
) -> anyhow::Result<()> {
    if json && staged.is_stdout() {
        return Err(exit::coded(
            exit::USAGE,
            "--json and `-o -` both want standard output: name an output file",
        ));
    }
    Ok(())
}
