//! Sets `KNEELOG_COMMIT` for `kneelog --version`: `KNEELOG_COMMIT` from the environment when
//! set (packagers, reproducible builds), else `git rev-parse --short=12 HEAD` of the checkout,
//! else `unknown` (a tarball build without git). Only the commit, never a date or the dirty
//! state, so the same commit always builds the same binary.

use std::path::Path;
use std::process::Command;

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(dir)
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let s = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (!s.is_empty()).then_some(s)
}

fn main() {
    println!("cargo:rerun-if-env-changed=KNEELOG_COMMIT");
    let dir: std::path::PathBuf =
        std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| ".".into(), Into::into);
    let dir = dir.as_path();
    let commit = match std::env::var("KNEELOG_COMMIT") {
        Ok(c) if !c.is_empty() => c,
        _ => {
            // Rebuild when HEAD moves: HEAD itself, the branch it names, packed refs.
            for what in ["HEAD", "packed-refs"] {
                if let Some(p) = git(dir, &["rev-parse", "--git-path", what]) {
                    println!("cargo:rerun-if-changed={}", dir.join(p).display());
                }
            }
            if let Some(r) = git(dir, &["symbolic-ref", "-q", "HEAD"])
                && let Some(p) = git(dir, &["rev-parse", "--git-path", &r])
            {
                println!("cargo:rerun-if-changed={}", dir.join(p).display());
            }
            git(dir, &["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into())
        }
    };
    println!("cargo:rustc-env=KNEELOG_COMMIT={commit}");
}
