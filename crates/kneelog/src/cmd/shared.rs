//! Flags and helpers that several commands share (defined once, so they parse alike).

use std::path::PathBuf;

use kneelog_mcap::WriterOptions;

use crate::exit;

/// How a command writes its output session (docs/format.md, "Writing"): the defaults are
/// per kind of file; these flags override them.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct WriteArgs {
    /// Leave out the message indexes (16 bytes per message, uncompressed: about a third of
    /// a raw recording). kneelog, the Python `mcap` reader and Rerun read such a file;
    /// Foxglove does not (`kneelog trim` without a window writes them back).
    #[arg(long)]
    pub no_message_indexes: bool,
    /// zstd level of the chunks this command compresses (-7..=22; default per kind of file).
    #[arg(long, allow_hyphen_values = true,
          value_parser = clap::value_parser!(i32).range(-7..=22))]
    pub zstd_level: Option<i32>,
}

impl WriteArgs {
    /// `defaults` (the kind of file's) with these overrides.
    pub fn apply(&self, defaults: WriterOptions) -> WriterOptions {
        WriterOptions {
            message_indexes: defaults.message_indexes && !self.no_message_indexes,
            zstd_level: self.zstd_level.unwrap_or(defaults.zstd_level),
            ..defaults
        }
    }
}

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
    refuse_json_with(json, staged.is_stdout())
}

/// [`refuse_json_on_stdout`] for a command that stages its output later: `output` is the
/// path as given.
pub fn refuse_json_to_dash(json: bool, output: &std::path::Path) -> anyhow::Result<()> {
    refuse_json_with(json, kneelog_pipeline::output::is_stdout(output))
}

fn refuse_json_with(json: bool, stdout: bool) -> anyhow::Result<()> {
    if json && stdout {
        return Err(exit::coded(
            exit::USAGE,
            "--json and `-o -` both want standard output: name an output file",
        ));
    }
    Ok(())
}
