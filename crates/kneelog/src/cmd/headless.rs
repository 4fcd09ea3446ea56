//! The build without the viewer (`cargo install --path crates/kneelog
//! --no-default-features`, for servers and cluster nodes: no Rerun compiled in): the items
//! of `viewer.rs`, refusing what needs the viewer with exit 4 and how to get it.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::ExitCode;

use super::shared::LiveViewArgs;
use super::view::Args;
use crate::exit;

/// What a command that needs the viewer says in this build.
pub fn no_viewer(what: &str) -> anyhow::Error {
    exit::coded(
        exit::MISSING_INPUT,
        format!(
            "{what} needs the Rerun viewer, which this kneelog was built without \
             (`--no-default-features`): install it with the default features \
             (`cargo install --path crates/kneelog`), or use `kneelog export` / `kneelog report` here"
        ),
    )
}

/// `kneelog view`: refused.
pub fn view(_args: Args) -> anyhow::Result<ExitCode> {
    Err(no_viewer("`kneelog view`"))
}

/// No live view exists in this build: the type has no values.
pub enum LiveViewer {}

impl LiveViewer {
    /// Never called: there is no live view to push to.
    pub fn push(&mut self, _: &kneelog_mcap::Sample) {
        match *self {}
    }

    /// Never called: there is no live view to flush.
    pub fn flush(&mut self) {
        match *self {}
    }
}

/// Refuses any live-view flag (before anything is recorded); none given: no live view.
pub fn open_live(
    args: &LiveViewArgs,
    _output: &Path,
    _metadata: &[(String, BTreeMap<String, String>)],
) -> anyhow::Result<Option<LiveViewer>> {
    if args.view || args.view_save.is_some() || args.view_connect.is_some() {
        return Err(no_viewer(
            "the live view (`--view`, `--view-save`, `--view-connect`)",
        ));
    }
    Ok(None)
}

/// Never called: there is no live view to finish.
pub fn finish_live(v: LiveViewer) {
    match v {}
}

/// The demo's viewer file: not written in this build (false).
pub fn save_rrd(_session: &Path, _rrd: &Path) -> anyhow::Result<bool> {
    Ok(false)
}

/// `demo --spawn`: refused.
pub fn spawn(_session: &Path) -> anyhow::Result<()> {
    Err(no_viewer("`demo --spawn`"))
}

/// Whether a viewer can be spawned in this build (the demo asks before its work).
pub fn can_spawn() -> anyhow::Result<()> {
    Err(no_viewer("`demo --spawn`"))
}
