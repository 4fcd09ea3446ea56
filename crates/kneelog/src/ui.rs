//! The global `--quiet` and `--color` flags: what goes to standard error, and how.

use std::io::IsTerminal as _;
use std::sync::atomic::{AtomicBool, Ordering};

static QUIET: AtomicBool = AtomicBool::new(false);
static COLOR: AtomicBool = AtomicBool::new(false);

/// When to colour (`--color`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ColorWhen {
    /// When standard error is a terminal and `NO_COLOR` is unset or empty.
    Auto,
    /// Always, even into a pipe or a file.
    Always,
    /// Never.
    Never,
}

impl ColorWhen {
    /// clap's setting for the same choice (help and usage errors).
    pub fn clap(self) -> clap::ColorChoice {
        match self {
            Self::Auto => clap::ColorChoice::Auto,
            Self::Always => clap::ColorChoice::Always,
            Self::Never => clap::ColorChoice::Never,
        }
    }

    /// The choice of the command line before it is parsed (clap's own errors need it):
    /// the last `--color WHEN` or `--color=WHEN`, else auto.
    pub fn from_args<I: IntoIterator<Item = std::ffi::OsString>>(args: I) -> Self {
        let mut when = Self::Auto;
        let mut next = false;
        for a in args {
            let a = a.to_string_lossy().into_owned();
            if a == "--" {
                break;
            }
            let v = if next {
                next = false;
                Some(a.as_str())
            } else if a == "--color" {
                next = true;
                None
            } else {
                a.strip_prefix("--color=")
            };
            if let Some(w) = v.and_then(|v| <Self as clap::ValueEnum>::from_str(v, true).ok()) {
                when = w;
            }
        }
        when
    }
}

/// Sets the flags for the rest of the run.
pub fn init(quiet: bool, color: ColorWhen) {
    let color = match color {
        ColorWhen::Always => true,
        ColorWhen::Never => false,
        ColorWhen::Auto => {
            std::io::stderr().is_terminal()
                && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
        }
    };
    QUIET.store(quiet, Ordering::Relaxed);
    COLOR.store(color, Ordering::Relaxed);
}

/// `--quiet`: no progress bars, no summary lines, no notes (warnings and errors still print).
pub fn quiet() -> bool {
    QUIET.load(Ordering::Relaxed)
}

/// `kneelog: error:`, bold red when colouring.
pub fn error_prefix() -> &'static str {
    if COLOR.load(Ordering::Relaxed) {
        "kneelog: \x1b[1;31merror\x1b[0m:"
    } else {
        "kneelog: error:"
    }
}

/// `kneelog: warning:`, bold yellow when colouring.
pub fn warning_prefix() -> &'static str {
    if COLOR.load(Ordering::Relaxed) {
        "kneelog: \x1b[1;33mwarning\x1b[0m:"
    } else {
        "kneelog: warning:"
    }
}

/// Prints an informational line (a summary, a note) on standard error unless `--quiet`.
macro_rules! say {
    ($($arg:tt)*) => {
        if !$crate::ui::quiet() {
            eprintln!($($arg)*);
        }
    };
}
pub(crate) use say;

/// Prints a warning line on standard error (also with `--quiet`).
macro_rules! warning {
    ($($arg:tt)*) => {
        eprintln!("{} {}", $crate::ui::warning_prefix(), format_args!($($arg)*))
    };
}
pub(crate) use warning;

/// Writes one line of a command's result to standard output. Unlike `println!`, a reader
/// that closed the pipe early (`kneelog eval --json | head`) is an error the caller can
/// return (main treats it as success), not a panic.
pub fn out_line(text: &str) -> std::io::Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes())?;
    out.write_all(b"\n")?;
    out.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_color_choice_is_read_before_parsing() {
        let args = |v: &[&str]| v.iter().map(std::ffi::OsString::from).collect::<Vec<_>>();
        assert_eq!(
            ColorWhen::from_args(args(&["kneelog", "info"])),
            ColorWhen::Auto
        );
        assert_eq!(
            ColorWhen::from_args(args(&["kneelog", "--color", "never", "info"])),
            ColorWhen::Never
        );
        assert_eq!(
            ColorWhen::from_args(args(&["kneelog", "info", "--color=always"])),
            ColorWhen::Always
        );
        assert_eq!(
            ColorWhen::from_args(args(&["kneelog", "--", "--color=always"])),
            ColorWhen::Auto
        );
    }
}
