//! The one output policy of every command that writes a file.
//!
//! - An output that is one of the command's inputs is refused (exit 2) before anything is
//!   opened for writing: "the same file" means the same device and inode, so a symlink or a
//!   hard link to the input is the input too.
//! - The output is written under a temporary name beside its target
//!   (`.NAME.PID.partial`, same directory, so the final rename is atomic) and renamed only
//!   when the command succeeded. Every error path removes the temporary ([`Staged`]'s
//!   `Drop`); a killed process leaves only a temporary, never a plausible file under the
//!   final name, and the next run that writes the same target removes the temporaries of
//!   processes that no longer exist.
//! - The files are not fsynced: the policy protects against a failed or killed command, not
//!   against power loss.
//! - `-` names standard output: the output is staged in the temporary directory and copied
//!   to standard output when the command succeeded (a failed command prints nothing). A
//!   binary output (MCAP, .rrd) is refused (exit 2) when standard output is a terminal.

use std::path::{Path, PathBuf};

use crate::{Error, ErrorKind, Result};

/// An output being written under a temporary name; [`Staged::commit`] renames it to the
/// target, dropping it uncommitted removes it.
#[derive(Debug)]
pub struct Staged {
    target: PathBuf,
    tmp: PathBuf,
    committed: bool,
    stdout: bool,
}

/// Whether an output argument names standard output (`-`).
pub fn is_stdout(target: &Path) -> bool {
    target.as_os_str() == "-"
}

impl Staged {
    /// Refuses a `target` that is one of `inputs`, removes stale temporaries of `target`
    /// left by killed runs, and returns where to write. Nothing is created yet. The output
    /// is binary: `-` (standard output) is refused when that is a terminal.
    pub fn new(target: &Path, inputs: &[&Path]) -> Result<Self> {
        Self::stage(target, inputs, true)
    }

    /// As [`Staged::new`] for a text output (CSV, HTML), which `-` prints to a terminal too.
    pub fn new_text(target: &Path, inputs: &[&Path]) -> Result<Self> {
        Self::stage(target, inputs, false)
    }

    fn stage(target: &Path, inputs: &[&Path], binary: bool) -> Result<Self> {
        if is_stdout(target) {
            use std::io::IsTerminal as _;
            if binary && std::io::stdout().is_terminal() {
                return Err(Error::new(
                    ErrorKind::Usage,
                    "`-o -` writes the output to standard output, which is a terminal: \
                     refusing to print a binary file there; redirect it (`> out.mcap`, \
                     `| ...`) or name a file",
                ));
            }
            return Ok(Self {
                target: target.to_path_buf(),
                tmp: stdout_temp_path(),
                committed: false,
                stdout: true,
            });
        }
        refuse_input(target, inputs)?;
        clean_stale(target);
        Ok(Self {
            target: target.to_path_buf(),
            tmp: temp_path(target),
            committed: false,
            stdout: false,
        })
    }

    /// Whether the output goes to standard output (`-`), which then carries nothing else.
    pub fn is_stdout(&self) -> bool {
        self.stdout
    }

    /// The path to write to (the temporary).
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Renames the finished temporary to the target (replacing an older file of that name).
    pub fn commit(mut self) -> Result<()> {
        if self.stdout {
            let copied = std::fs::File::open(&self.tmp).and_then(|mut f| {
                let mut out = std::io::stdout().lock();
                std::io::copy(&mut f, &mut out)?;
                std::io::Write::flush(&mut out)
            });
            match copied {
                // A reader that stopped early (`| head`) is not a failure.
                Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
                    return Err(Error::msg(format!(
                        "cannot write the output to standard output: {e}"
                    )));
                }
                _ => {}
            }
            // The temporary is removed by `Drop` (`committed` stays false).
            return Ok(());
        }
        std::fs::rename(&self.tmp, &self.target).map_err(|e| {
            Error::msg(format!(
                "cannot rename {} to {}: {e}",
                self.tmp.display(),
                self.target.display()
            ))
        })?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            // The command failed (or never created the file): leave nothing behind.
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Refuses (exit 2) a `target` that is the same file as one of `inputs` (by device and
/// inode, so through symlinks and hard links). A target or input that does not exist is
/// not the same file as anything.
pub fn refuse_input(target: &Path, inputs: &[&Path]) -> Result<()> {
    let Some(t) = file_id(target) else {
        return Ok(());
    };
    for input in inputs {
        if file_id(input) == Some(t) {
            return Err(Error::new(
                ErrorKind::Usage,
                format!(
                    "the output {} is the input {} (the same file): refusing to write over it",
                    target.display(),
                    input.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Refuses (exit 2) to replace an existing recording unless `overwrite` is set.
pub fn refuse_existing(target: &Path, overwrite: bool, hint: &str) -> Result<()> {
    if !overwrite && std::fs::symlink_metadata(target).is_ok() {
        return Err(Error::new(
            ErrorKind::Usage,
            format!(
                "{} exists: {hint}; --overwrite replaces it",
                target.display()
            ),
        ));
    }
    Ok(())
}

/// Device and inode of the file `path` names (following symlinks).
#[cfg(unix)]
fn file_id(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

/// Without inodes, the canonical path stands for the file (hard links are not seen).
#[cfg(not(unix))]
fn file_id(path: &Path) -> Option<PathBuf> {
    path.canonicalize().ok()
}

/// The temporary of an output to standard output: in the temporary directory, unique in
/// this process.
fn stdout_temp_path() -> PathBuf {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    std::env::temp_dir().join(format!(
        ".kneelog-stdout.{}.{}.partial",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
}

/// The temporary name of `target` for this process: `.NAME.PID.partial` beside it.
pub fn temp_path(target: &Path) -> PathBuf {
    target.with_file_name(format!(
        ".{}.{}.partial",
        file_name(target),
        std::process::id()
    ))
}

fn file_name(target: &Path) -> String {
    target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Removes `.NAME.PID.partial` files of `target` whose process is gone (Linux: no
/// `/proc/PID`). Temporaries of live processes, and all of them where liveness cannot be
/// told, are left alone.
fn clean_stale(target: &Path) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let prefix = format!(".{}.", file_name(target));
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix(&prefix)
            .and_then(|rest| rest.strip_suffix(".partial"))
            .and_then(|pid| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;

    #[test]
    fn the_input_is_refused_through_symlinks_and_hard_links() {
        let d = tempfile_dir();
        let input = d.join("in.mcap");
        std::fs::write(&input, b"data").expect("write");
        let sym = d.join("sym.mcap");
        let hard = d.join("hard.mcap");
        std::os::unix::fs::symlink(&input, &sym).expect("symlink");
        std::fs::hard_link(&input, &hard).expect("hard link");
        for target in [&input, &sym, &hard] {
            let e = Staged::new(target, &[&input]).expect_err("same file");
            assert_eq!(e.kind(), ErrorKind::Usage);
        }
        let other = d.join("other.mcap");
        assert!(Staged::new(&other, &[&input]).is_ok());
        assert!(Staged::new(&other, &[&d.join("missing.mcap")]).is_ok());
        assert_eq!(std::fs::read(&input).expect("read"), b"data");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn uncommitted_outputs_leave_nothing_and_stale_temporaries_are_removed() {
        let d = tempfile_dir();
        let target = d.join("out.mcap");
        {
            let s = Staged::new(&target, &[]).expect("stage");
            std::fs::write(s.path(), b"half").expect("write");
        }
        assert_eq!(std::fs::read_dir(&d).expect("dir").count(), 0);

        // A temporary of a process that no longer exists (pid far above pid_max).
        let stale = d.join(".out.mcap.4294967294.partial");
        std::fs::write(&stale, b"stale").expect("write");
        let unrelated = d.join(".other.mcap.4294967294.partial");
        std::fs::write(&unrelated, b"x").expect("write");
        let s = Staged::new(&target, &[]).expect("stage");
        assert!(!stale.exists(), "stale temporary removed");
        assert!(
            unrelated.exists(),
            "another target's temporary is left alone"
        );
        std::fs::write(s.path(), b"done").expect("write");
        s.commit().expect("commit");
        assert_eq!(std::fs::read(&target).expect("read"), b"done");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn an_existing_recording_needs_overwrite() {
        let d = tempfile_dir();
        let target = d.join("live.mcap");
        assert!(refuse_existing(&target, false, "recover it").is_ok());
        std::fs::write(&target, b"rec").expect("write");
        let e = refuse_existing(&target, false, "recover it").expect_err("exists");
        assert!(e.to_string().contains("recover it"), "{e}");
        assert!(refuse_existing(&target, true, "recover it").is_ok());
        let _ = std::fs::remove_dir_all(&d);
    }

    fn tempfile_dir() -> PathBuf {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let d = std::env::temp_dir().join(format!(
            "kneelog-output-test-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("mkdir");
        d
    }
}
