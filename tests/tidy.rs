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
fn the_vocabulary_crate_depends_on_serde_alone() {
    let ws = workspace();
    let deps = ws.direct_normal("kneelog-types");
    assert_eq!(
        deps.iter().map(String::as_str).collect::<Vec<_>>(),
        ["serde"],
        "kneelog-types is the dependency-free vocabulary every crate shares"
    );
    let io = offending_lines(
        &ws.members["kneelog-types"],
        &["std::fs", "std::net", "std::io"],
    );
    assert!(io.is_empty(), "kneelog-types does I/O:\n{}", io.join("\n"));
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

/// The module path of a source file under `src` (`""` for the crate root).
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).ok()?;
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop()?;
    let stem = last.strip_suffix(".rs")?;
    if !matches!(stem, "lib" | "main" | "mod") || !parts.is_empty() && stem != "mod" {
        parts.push(stem.to_string());
    }
    // `src/bin/x.rs` and the like are separate crates: their modules are not this tree.
    if parts.first().is_some_and(|p| p == "bin") {
        return None;
    }
    Some(parts.join("::"))
}

/// The module paths a source text names through `crate::` and `super::` (the first path
/// segments of each, outside tests), relative to the file's module `module`.
fn named_paths(text: &str, module: &str) -> Vec<Vec<String>> {
    let code = text.split("#[cfg(test)]").next().unwrap_or_default();
    let code: String = code
        .lines()
        .map(|l| l.split("//").next().unwrap_or_default())
        .collect::<Vec<_>>()
        .join("\n");
    let ident = |s: &str| -> Vec<String> {
        s.split("::")
            .map(|seg| {
                seg.chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect::<String>()
            })
            .take_while(|seg| !seg.is_empty())
            .collect()
    };
    let base: Vec<String> = if module.is_empty() {
        Vec::new()
    } else {
        module.split("::").map(str::to_owned).collect()
    };
    let mut out = Vec::new();
    for (prefix, root) in [
        ("crate::", Vec::new()),
        ("super::", {
            let mut b = base.clone();
            b.pop();
            b
        }),
    ] {
        for (at, _) in code.match_indices(prefix) {
            // `kneelog_mcap::crate::` cannot occur; skip identifiers ending in the prefix.
            if code[..at]
                .chars()
                .next_back()
                .is_some_and(|c| c.is_alphanumeric() || c == '_')
            {
                continue;
            }
            let rest = &code[at + prefix.len()..];
            let items: Vec<&str> = if let Some(group) = rest.strip_prefix('{') {
                let end = group.find('}').unwrap_or(group.len());
                group[..end].split(',').map(str::trim).collect()
            } else {
                vec![rest]
            };
            for item in items {
                let mut p = root.clone();
                p.extend(ident(item));
                out.push(p);
            }
        }
    }
    out
}

/// A cycle of modules that import each other (siblings or unrelated modules; a module and
/// its own submodules may name each other), if there is one.
fn module_cycle(src: &Path) -> Option<Vec<String>> {
    let files: Vec<(String, String)> = rust_files(src)
        .into_iter()
        .filter_map(|f| {
            let m = module_of(src, &f)?;
            Some((m, std::fs::read_to_string(&f).expect("read source")))
        })
        .collect();
    let modules: BTreeSet<String> = files.iter().map(|(m, _)| m.clone()).collect();
    let related = |a: &str, b: &str| {
        a.is_empty()
            || b.is_empty()
            || a == b
            || a.starts_with(&format!("{b}::"))
            || b.starts_with(&format!("{a}::"))
    };
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, text) in &files {
        for path in named_paths(text, m) {
            // The longest prefix of the path that is a module of this crate.
            let target = (1..=path.len())
                .rev()
                .map(|n| path[..n].join("::"))
                .find(|c| modules.contains(c));
            if let Some(t) = target
                && !related(m, &t)
            {
                edges.entry(m.clone()).or_default().insert(t);
            }
        }
    }
    // Depth-first search for a back edge.
    fn visit(
        n: &str,
        edges: &BTreeMap<String, BTreeSet<String>>,
        stack: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = stack.iter().position(|s| s == n) {
            let mut c = stack[i..].to_vec();
            c.push(n.to_string());
            return Some(c);
        }
        if done.contains(n) {
            return None;
        }
        stack.push(n.to_string());
        for t in edges.get(n).into_iter().flatten() {
            if let Some(c) = visit(t, edges, stack, done) {
                return Some(c);
            }
        }
        stack.pop();
        done.insert(n.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for m in &modules {
        if let Some(c) = visit(m, &edges, &mut Vec::new(), &mut done) {
            return Some(c);
        }
    }
    None
}

#[test]
fn no_module_imports_a_module_that_imports_it() {
    let ws = workspace();
    let mut cycles = Vec::new();
    for (name, dir) in &ws.members {
        if let Some(c) = module_cycle(&dir.join("src")) {
            cycles.push(format!("{name}: {}", c.join(" -> ")));
        }
    }
    assert!(
        cycles.is_empty(),
        "module cycles (a module and its own submodules may name each other; siblings may not):\n{}",
        cycles.join("\n")
    );
}

#[test]
fn the_module_cycle_check_sees_sibling_imports() {
    let dir = std::env::temp_dir().join(format!("kneelog-tidy-{}", std::process::id()));
    let src = dir.join("src");
    std::fs::create_dir_all(src.join("a")).expect("mkdir");
    std::fs::write(src.join("lib.rs"), "mod a;\nmod b;\n").expect("write");
    std::fs::write(src.join("a/mod.rs"), "mod c;\nuse crate::b::X;\n").expect("write");
    std::fs::write(src.join("a/c.rs"), "use super::Y;\n").expect("write");
    std::fs::write(src.join("b.rs"), "use crate::{a::Y, other};\n").expect("write");
    assert_eq!(
        module_cycle(&src),
        Some(vec!["a".to_string(), "b".to_string(), "a".to_string()])
    );
    std::fs::write(src.join("b.rs"), "pub struct X;\n").expect("write");
    assert_eq!(
        module_cycle(&src),
        None,
        "a module and its submodule may name each other"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_viewer_is_an_optional_default_feature_of_the_binary() {
    let dir = repo_root().join("crates/kneelog");
    let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).expect("manifest");
    let dep = manifest
        .lines()
        .find(|l| l.trim_start().starts_with("kneelog-rerun"))
        .expect("kneelog-rerun in crates/kneelog/Cargo.toml");
    assert!(dep.contains("optional = true"), "{dep}");
    let features: Vec<&str> = manifest
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("default =") || l.starts_with("viewer ="))
        .collect();
    assert_eq!(
        features,
        ["default = [\"viewer\"]", "viewer = [\"dep:kneelog-rerun\"]"],
        "the `viewer` feature, on by default, is what pulls kneelog-rerun in"
    );
    // Rerun is named in one module only, which is compiled with the feature alone (the
    // headless build swaps in cmd/headless.rs under the same name).
    let users: Vec<String> = offending_lines(&dir, &["kneelog_rerun"])
        .into_iter()
        .filter(|l| !l.contains("src/cmd/viewer.rs:"))
        .collect();
    assert!(
        users.is_empty(),
        "kneelog_rerun outside cmd/viewer.rs: {users:?}"
    );
    let cmd = std::fs::read_to_string(dir.join("src/cmd/mod.rs")).expect("cmd/mod.rs");
    assert!(
        cmd.contains("#[cfg(feature = \"viewer\")]\npub mod viewer;"),
        "cmd/viewer.rs is compiled only with the `viewer` feature"
    );
    assert!(
        cmd.contains(
            "#[cfg(not(feature = \"viewer\"))]\n#[path = \"headless.rs\"]\npub mod viewer;"
        )
    );
}

/// Files named `-` anywhere in the checkout: what a command leaves when it takes the
/// standard-output marker for a file name.
fn dash_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name();
        if name == "target" || name == ".git" || name.to_string_lossy().starts_with(".venv") {
            continue;
        }
        if path.is_dir() {
            dash_files(&path, out);
        } else if name == "-" {
            out.push(path);
        }
    }
}

#[test]
fn no_file_in_the_checkout_is_named_dash() {
    let mut found = Vec::new();
    dash_files(&repo_root(), &mut found);
    assert!(
        found.is_empty(),
        "`-` means standard output; these files took it for a name: {found:?}"
    );
}
