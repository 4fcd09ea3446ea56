//! Architecture invariants (docs/ARCHITECTURE.md) checked on the workspace itself, from
//! `cargo metadata` and the sources: only kneelog-rerun and the binary reach `rerun`;
//! kneelog-fusion depends on an allow-list and does no I/O; no library reads the
//! environment.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use kneelog_tests::repo_root;
use serde_json::Value;

/// Crates that may depend on `rerun`, directly or through others.
const RERUN_ALLOWED: &[&str] = &["kneelog-rerun", "kneelog"];
/// The only normal dependencies of the pure-math crate.
const FUSION_DEPS: &[&str] = &["nalgebra", "serde", "thiserror", "toml"];
/// Crates that are not libraries: the binary and the end-to-end tests may read the
/// environment.
const NOT_LIBRARIES: &[&str] = &["kneelog", "kneelog-tests"];

struct Workspace {
    /// Workspace member name -> manifest directory.
    members: BTreeMap<String, PathBuf>,
    /// Workspace member name -> its declared dependencies (name, is a normal or build one).
    declared: BTreeMap<String, Vec<(String, bool)>>,
    /// Cargo.lock: package name -> the names its locked versions depend on (every
    /// platform's, so the check is conservative).
    locked: BTreeMap<String, BTreeSet<String>>,
}

/// The workspace from `cargo metadata --no-deps` (members and what they declare) and
/// Cargo.lock (the resolved graph, all platforms): both offline.
fn workspace() -> Workspace {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--locked",
            "--offline",
        ])
        .current_dir(repo_root())
        .output()
        .expect("run cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("metadata JSON");
    let mut members = BTreeMap::new();
    let mut declared = BTreeMap::new();
    for p in v["packages"].as_array().expect("packages") {
        let name = p["name"].as_str().expect("name").to_owned();
        let manifest = PathBuf::from(p["manifest_path"].as_str().expect("manifest"));
        members.insert(
            name.clone(),
            manifest.parent().expect("manifest dir").to_path_buf(),
        );
        let deps = p["dependencies"]
            .as_array()
            .expect("dependencies")
            .iter()
            .map(|d| {
                (
                    d["name"].as_str().expect("dep name").to_owned(),
                    d["kind"].as_str() != Some("dev"),
                )
            })
            .collect();
        declared.insert(name, deps);
    }
    let lock = std::fs::read_to_string(repo_root().join("Cargo.lock")).expect("Cargo.lock");
    Workspace {
        members,
        declared,
        locked: parse_lock(&lock),
    }
}

/// Package name -> dependency names, from Cargo.lock's `[[package]]` tables (a dependency
/// is written `"name"` or `"name version"`).
fn parse_lock(text: &str) -> BTreeMap<String, BTreeSet<String>> {
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut name: Option<String> = None;
    let mut in_deps = false;
    for line in text.lines() {
        let line = line.trim();
        if line == "[[package]]" {
            name = None;
            in_deps = false;
        } else if let Some(n) = line.strip_prefix("name = ") {
            let n = n.trim_matches('"').to_owned();
            out.entry(n.clone()).or_default();
            name = Some(n);
        } else if line.starts_with("dependencies = [") {
            in_deps = !line.ends_with(']');
        } else if in_deps && line == "]" {
            in_deps = false;
        } else if in_deps && let Some(n) = &name {
            let dep = line.trim_end_matches(',').trim_matches('"');
            let dep = dep.split(' ').next().unwrap_or_default().to_owned();
            out.entry(n.clone()).or_default().insert(dep);
        }
    }
    out
}

impl Workspace {
    /// Names of every package `member` reaches: its own declared dependencies of every kind
    /// (dev ones are built for its tests), then theirs through Cargo.lock.
    fn reach(&self, member: &str) -> BTreeSet<String> {
        let mut seen = BTreeSet::new();
        let mut todo: Vec<String> = self.declared[member]
            .iter()
            .map(|(d, _)| d.clone())
            .collect();
        while let Some(n) = todo.pop() {
            if seen.insert(n.clone()) {
                todo.extend(self.locked.get(&n).into_iter().flatten().cloned());
            }
        }
        seen
    }

    /// Names of `member`'s declared normal (non-dev) dependencies.
    fn direct_normal(&self, member: &str) -> BTreeSet<String> {
        self.declared[member]
            .iter()
            .filter(|(_, normal)| *normal)
            .map(|(d, _)| d.clone())
            .collect()
    }
}

/// Every `.rs` file under `dir`, sorted.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                todo.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// Lines of the `src/` files of `crate_dir` that contain one of `needles` (comments
/// excluded), as `path:line: text`.
fn offending_lines(crate_dir: &Path, needles: &[&str]) -> Vec<String> {
    let mut hits = Vec::new();
    for f in rust_files(&crate_dir.join("src")) {
        let text = std::fs::read_to_string(&f).expect("read source");
        for (k, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or_default();
            if needles.iter().any(|n| code.contains(n)) {
                hits.push(format!("{}:{}: {}", f.display(), k + 1, line.trim()));
            }
        }
    }
    hits
}

#[test]
fn only_the_viewer_crate_and_the_binary_depend_on_rerun() {
    let ws = workspace();
    assert!(ws.members.len() >= 8, "members: {:?}", ws.members.keys());
    let mut reaching = Vec::new();
    for m in ws.members.keys() {
        if ws.reach(m).contains("rerun") {
            reaching.push(m.clone());
        }
    }
    let allowed: Vec<String> = RERUN_ALLOWED.iter().map(|s| s.to_string()).collect();
    assert!(
        reaching.iter().all(|m| allowed.contains(m)),
        "crates reaching rerun: {reaching:?}; only {RERUN_ALLOWED:?} may"
    );
    assert!(
        reaching.contains(&"kneelog-rerun".to_string()),
        "the check sees rerun at all"
    );
}

#[test]
fn the_fusion_crate_is_pure_math() {
    let ws = workspace();
    let deps = ws.direct_normal("kneelog-fusion");
    let extra: Vec<&String> = deps
        .iter()
        .filter(|d| !FUSION_DEPS.contains(&d.as_str()))
        .collect();
    assert!(
        extra.is_empty(),
        "kneelog-fusion depends on {extra:?}: only {FUSION_DEPS:?} are allowed (no I/O crates)"
    );
    let io = offending_lines(
        &ws.members["kneelog-fusion"],
        &[
            "std::fs",
            "std::net",
            "std::env",
            "std::process",
            "File::",
            "TcpStream",
            "UdpSocket",
        ],
    );
    assert!(io.is_empty(), "kneelog-fusion does I/O:\n{}", io.join("\n"));
}

#[test]
fn no_library_reads_the_environment() {
    let ws = workspace();
    let mut hits = Vec::new();
    for (name, dir) in &ws.members {
        if NOT_LIBRARIES.contains(&name.as_str()) {
            continue;
        }
        hits.extend(offending_lines(dir, &["env::var", "var_os(", "env::vars"]));
    }
    assert!(
        hits.is_empty(),
        "libraries reading environment variables (read them in the binary and pass values):\n{}",
        hits.join("\n")
    );
}
