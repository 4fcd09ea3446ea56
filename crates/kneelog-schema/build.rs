//! Compiles schemas/ with protox (no system protoc) and generates the prost types plus, for
//! every message, the FileDescriptorSet that MCAP stores as the channel's schema data.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use prost::Message;
use prost_types::{FileDescriptorProto, FileDescriptorSet};

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../schemas");
    let root = root.canonicalize().expect("schemas/ directory");
    println!("cargo:rerun-if-changed={}", root.display());

    let mut files = Vec::new();
    collect_protos(&root, &root, &mut files);
    files.sort();
    for f in &files {
        println!("cargo:rerun-if-changed={}", root.join(f).display());
    }

    let fds = protox::compile(&files, [&root]).expect("schemas compile");
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("OUT_DIR"));

    prost_build::Config::new()
        .compile_fds(fds.clone())
        .expect("prost-build");

    // One descriptor set per message: its file and the transitive imports, dependencies first,
    // which is what Foxglove, the Python mcap-protobuf-support and Rerun's importer expect.
    let mut table = String::from(
        "/// (full message name, FileDescriptorSet bytes) for every schema message.\npub const DESCRIPTORS: &[(&str, &[u8])] = &[\n",
    );
    for file in &fds.file {
        for msg in &file.message_type {
            let full = format!("{}.{}", file.package(), msg.name());
            let mut ordered = Vec::new();
            let mut seen = BTreeSet::new();
            push_with_deps(&fds, file.name(), &mut seen, &mut ordered);
            let set = FileDescriptorSet { file: ordered };
            let path = out.join(format!("{full}.fds"));
            std::fs::write(&path, set.encode_to_vec()).expect("write descriptor");
            table.push_str(&format!(
                "    ({full:?}, include_bytes!(concat!(env!(\"OUT_DIR\"), \"/{full}.fds\"))),\n"
            ));
        }
    }
    table.push_str("];\n");
    std::fs::write(out.join("descriptors.rs"), table).expect("write descriptors.rs");
}

fn collect_protos(root: &Path, dir: &Path, out: &mut Vec<String>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .expect("read schemas dir")
        .map(|e| e.expect("dir entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            collect_protos(root, &p, out);
        } else if p.extension().is_some_and(|e| e == "proto") {
            let rel = p.strip_prefix(root).expect("under root");
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
}

fn push_with_deps(
    fds: &FileDescriptorSet,
    name: &str,
    seen: &mut BTreeSet<String>,
    ordered: &mut Vec<FileDescriptorProto>,
) {
    if !seen.insert(name.to_string()) {
        return;
    }
    let file = fds
        .file
        .iter()
        .find(|f| f.name() == name)
        .unwrap_or_else(|| panic!("dependency {name} not in descriptor set"));
    for dep in &file.dependency {
        push_with_deps(fds, dep, seen, ordered);
    }
    let mut file = file.clone();
    // Source info is only comments and spans: dropping it keeps schema records small.
    file.source_code_info = None;
    ordered.push(file);
}
