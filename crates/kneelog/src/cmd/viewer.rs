//! The viewer's side of the commands (built with the `viewer` feature, the default): `view`,
//! the live view of `record sim` / `record udp`, and the demo's .rrd. The build without it
//! uses `headless.rs` instead, with the same items.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::ExitCode;

use kneelog_pipeline::live_fusion::LiveFusion;
use kneelog_rerun::{INSTALL_HINT, Layout, LiveOptions, Sink, ViewError, ViewOptions};

use super::shared::LiveViewArgs;
use super::view::Args;
use crate::exit;

/// The live view of a recording: what it shows of each sample, and the fused angle that
/// kneelog-pipeline's live fusion computes once the calibration windows are marked.
pub struct LiveViewer {
    view: kneelog_rerun::LiveViewer,
    /// Present when the session has a usable goniometer calibration.
    fusion: Option<LiveFusion>,
    fused: Vec<(u64, f64)>,
}

impl LiveViewer {
    /// Takes one recorded sample (in the order it was written).
    pub fn push(&mut self, s: &kneelog_mcap::Sample) {
        self.view.push(s);
        let Some(fusion) = self.fusion.as_mut().filter(|_| self.view.is_active()) else {
            return;
        };
        self.fused.clear();
        let note = fusion.push(s, &mut self.fused);
        self.view.log_fused(&self.fused);
        if let Some(n) = note {
            let text = n.message();
            // Over the recorder's progress line, when there is one.
            let pre = if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
                "\r\x1b[K"
            } else {
                ""
            };
            eprintln!("{pre}kneelog: live view: {text}");
            self.view.log_fusion_note(n.t_ns(), &text, n.is_warning());
        }
    }

    /// Sends every buffered row now.
    pub fn flush(&mut self) {
        self.view.flush();
    }
}

/// `kneelog view`.
pub fn view(args: Args) -> anyhow::Result<ExitCode> {
    let layout: Layout = args
        .layout
        .parse()
        .map_err(|e: String| exit::coded(exit::USAGE, e))?;
    let mut staged = None;
    let sink = if let Some(p) = &args.save {
        let s = kneelog_pipeline::output::Staged::new(p, &[&args.file])?;
        let sink = Sink::Save(s.path().to_path_buf());
        staged = Some(s);
        sink
    } else if let Some(url) = args.connect {
        Sink::Connect(url)
    } else if kneelog_rerun::rerun_on_path(std::env::var_os("PATH").as_deref()).is_some() {
        Sink::Spawn
    } else {
        return Err(exit::coded(
            exit::MISSING_INPUT,
            format!("no `rerun` viewer on PATH: {INSTALL_HINT}"),
        ));
    };
    // A long fused session opens with its day overview (a second pass over the file).
    let day = kneelog_pipeline::day::day_of_file(&args.file)
        .map_err(|e| anyhow::anyhow!("{}: day summary: {e}", args.file.display()))?
        .filter(|d| d.summary.totals.recorded_s >= kneelog_fusion::day::DAY_OVERVIEW_MIN_S)
        .map(|d| kneelog_rerun::DayOverview {
            start_ns: d.start_ns,
            summary: d.summary,
        });
    let opts = ViewOptions {
        layout,
        trial: args.trial,
        from_s: args.from,
        to_s: args.to,
        day,
        ..ViewOptions::default()
    };
    match kneelog_rerun::view_file(&args.file, &sink, &opts) {
        Ok(summary) => {
            if let Some(s) = staged {
                s.commit()?;
            }
            let what = match &sink {
                Sink::Save(_) => format!(
                    "wrote {}",
                    args.save.as_deref().unwrap_or(Path::new("")).display()
                ),
                Sink::Spawn => "sent to the Rerun viewer".to_owned(),
                Sink::Connect(u) => format!("sent to {u}"),
            };
            let mode = if summary.decimated {
                match summary.window {
                    Some((a, b)) => format!(
                        "full rate {:.1}-{:.1} s, min/max overview elsewhere",
                        a as f64 * 1e-9,
                        b as f64 * 1e-9
                    ),
                    None => {
                        "min/max overview (use --trial or --from/--to for full rate)".to_owned()
                    }
                }
            } else {
                "full rate".to_owned()
            };
            eprintln!(
                "{what}: {} rows on {} entities ({mode}), layout {}",
                summary.total_rows,
                summary.rows.len(),
                layout.name()
            );
            Ok(ExitCode::SUCCESS)
        }
        Err(e @ (ViewError::NoSuchTrial { .. } | ViewError::BadWindow(_))) => {
            Err(exit::coded(exit::USAGE, e.to_string()))
        }
        Err(e) => Err(e.into()),
    }
}

/// The sink the live-view flags ask for, if any; `--view` without `rerun` on PATH is an
/// error (exit 4) raised before anything is recorded.
fn live_sink(args: &LiveViewArgs) -> anyhow::Result<Option<Sink>> {
    if let Some(p) = &args.view_save {
        return Ok(Some(Sink::Save(p.clone())));
    }
    if let Some(u) = &args.view_connect {
        return Ok(Some(Sink::Connect(u.clone())));
    }
    if !args.view {
        return Ok(None);
    }
    if kneelog_rerun::rerun_on_path(std::env::var_os("PATH").as_deref()).is_none() {
        return Err(exit::coded(
            exit::MISSING_INPUT,
            format!("--view: no `rerun` viewer on PATH: {INSTALL_HINT}"),
        ));
    }
    Ok(Some(Sink::Spawn))
}

/// Opens the live view (recording name `output`'s file name) when one was asked for.
pub fn open_live(
    args: &LiveViewArgs,
    output: &Path,
    metadata: &[(String, BTreeMap<String, String>)],
) -> anyhow::Result<Option<LiveViewer>> {
    let Some(sink) = live_sink(args)? else {
        return Ok(None);
    };
    let name = output
        .file_name()
        .map_or_else(|| "live".to_owned(), |n| n.to_string_lossy().into_owned());
    match kneelog_rerun::LiveViewer::open(&sink, &name, metadata, LiveOptions::default()) {
        Ok(view) => Ok(Some(LiveViewer {
            view,
            fusion: LiveFusion::from_metadata(metadata, Default::default()),
            fused: Vec::new(),
        })),
        Err(e) => Err(anyhow::Error::new(e).context("opening the live view")),
    }
}

/// Finishes the live view and prints one line saying what it sent.
pub fn finish_live(v: LiveViewer) {
    let sum = v.view.finish();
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

/// Writes the demo's viewer file of `session` to `rrd`; true when written (always, here).
pub fn save_rrd(session: &Path, rrd: &Path) -> anyhow::Result<bool> {
    kneelog_rerun::view_file(
        session,
        &Sink::Save(rrd.to_path_buf()),
        &ViewOptions::default(),
    )?;
    Ok(true)
}

/// Shows `session` in a spawned viewer.
pub fn spawn(session: &Path) -> anyhow::Result<()> {
    kneelog_rerun::view_file(session, &Sink::Spawn, &ViewOptions::default())
        .map_err(|e| anyhow::anyhow!("{e}: {INSTALL_HINT}"))?;
    Ok(())
}

/// Whether a viewer can be spawned in this build (the demo asks before its work).
pub fn can_spawn() -> anyhow::Result<()> {
    Ok(())
}
