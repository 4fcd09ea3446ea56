//! `kneelog completions SHELL` (clap_complete) and `kneelog man [COMMAND]` (clap_mangen):
//! generated from the same clap definition the command parses with, so they never drift.

use std::io::Write as _;
use std::process::ExitCode;

use clap_complete::Shell;

use crate::exit;

/// Arguments of `kneelog completions`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The shell to complete for.
    pub shell: Shell,
}

/// Arguments of `kneelog man`.
#[derive(Debug, clap::Args)]
pub struct ManArgs {
    /// A command (`fuse`, `record sim`, ...) for its own page; the whole tool without one.
    pub command: Vec<String>,
}

/// Prints the completion script of `shell` for `cmd` to stdout.
pub fn run(args: Args, mut cmd: clap::Command) -> anyhow::Result<ExitCode> {
    // Generated into memory: clap_complete panics on a write error such as a closed pipe.
    let mut out = Vec::new();
    clap_complete::generate(args.shell, &mut cmd, "kneelog", &mut out);
    print(&out)
}

/// Prints the man page of `cmd` or of the subcommand named by `args` (`kneelog-fuse(1)`).
pub fn man(args: ManArgs, cmd: clap::Command) -> anyhow::Result<ExitCode> {
    let mut page = cmd;
    let mut name = String::from("kneelog");
    for sub in &args.command {
        let Some(s) = page.find_subcommand(sub).cloned() else {
            return Err(exit::coded(
                exit::USAGE,
                format!("`{name}` has no command `{sub}` (see `{name} --help`)"),
            ));
        };
        name = format!("{name}-{sub}");
        page = s;
    }
    let page = page.display_name(name).version(crate::VERSION);
    let mut out = Vec::new();
    clap_mangen::Man::new(page).render(&mut out)?;
    print(&out)
}

/// Writes `bytes` to stdout; a reader that stopped early (`| head`) is not an error.
fn print(bytes: &[u8]) -> anyhow::Result<ExitCode> {
    let mut stdout = std::io::stdout().lock();
    match stdout.write_all(bytes).and_then(|()| stdout.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(ExitCode::SUCCESS),
    }
}
