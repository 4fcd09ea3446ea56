//! `kneelog bench` on a tiny session: every figure present, and consistent with the files it
//! measured (sizes equal the kept files' sizes, counts equal `kneelog info`'s).

use std::path::Path;

use kneelog_tests::{kneelog, kneelog_ok, repo_root};
use serde_json::Value;

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

fn info(path: &str) -> Value {
    serde_json::from_str(&kneelog_ok(&["info", "--json", path])).expect("info json")
}

fn positive(v: &Value, what: &str) -> f64 {
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{what} is missing or not a number: {v}"));
    assert!(x.is_finite() && x > 0.0, "{what} = {x}");
    x
}

#[test]
fn bench_reports_every_figure_consistently() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let scratch = tmp.path().join("scratch");
    let json_path = tmp.path().join("perf.json");
    let md_path = tmp.path().join("perf.md");
    let mut args = vec![
        "bench",
        "--hours",
        "0.005",
        "--runs",
        "1",
        "--keep",
        "--dir",
        s(&scratch),
        "--out",
        s(&json_path),
        "--markdown",
        s(&md_path),
    ];
    // The Python peer runs when the test venv exists (.ci/run creates it).
    let py = repo_root().join("tests/.venv/bin/python");
    let have_py = py.is_file();
    if have_py {
        args.extend(["--python", s(&py)]);
    }
    let out = kneelog(&args);
    assert!(
        out.status.success(),
        "bench failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).expect("json")).expect("parse");

    let m = &r["machine"];
    assert!(m["logical_cpus"].as_u64().is_some_and(|n| n >= 1), "{m}");
    assert!(
        m["date_utc"].as_str().is_some_and(|d| d.ends_with('Z')),
        "{m}"
    );
    assert!(m["build_profile"].is_string());
    assert_eq!(r["settings"]["runs"], 1);

    let lengths = r["lengths"].as_array().expect("lengths");
    assert_eq!(lengths.len(), 1);
    let l = &lengths[0];
    assert_eq!(l["hours"].as_f64(), Some(0.005));
    assert!((l["duration_s"].as_f64().expect("duration") - 18.0).abs() < 1e-9);

    for kind in ["raw", "fused"] {
        let f = &l[kind];
        let path = f["path"].as_str().expect("path");
        let size = std::fs::metadata(path).expect("kept file").len();
        assert_eq!(f["bytes"].as_u64(), Some(size), "{kind} size");
        let bph = f["bytes_per_hour"].as_f64().expect("bytes per hour");
        assert!(
            (bph - size as f64 / 0.005).abs() < 1e-6 * bph,
            "{kind} per hour"
        );
        let i = info(path);
        assert_eq!(f["messages"], i["message_count"], "{kind} messages");
        assert_eq!(f["chunks"], i["chunk_count"], "{kind} chunks");
    }
    let raw_msgs = l["raw"]["messages"].as_u64().expect("raw messages");
    let fused_msgs = l["fused"]["messages"].as_u64().expect("fused messages");
    assert!(fused_msgs > raw_msgs, "fusion adds derived channels");

    let figs = &l["figures"];
    let mut expected = vec![
        "record_sim",
        "fuse",
        "cat_none_raw",
        "cat_none_fused",
        "zstd_floor_raw",
        "view_save",
        "doctor",
        "recover",
        "trim",
        "export",
    ];
    if have_py {
        expected.push("python_decode_raw");
    } else {
        assert!(figs["python_decode_raw"].is_null());
        assert!(r["notes"].to_string().contains("Python peer skipped"));
    }
    for name in &expected {
        let f = &figs[*name];
        assert_eq!(f["runs"], 1, "{name}");
        let med = positive(&f["wall_s"]["median"], &format!("{name} wall"));
        assert!(
            f["wall_s"]["min"].as_f64() <= Some(med) && Some(med) <= f["wall_s"]["max"].as_f64()
        );
        // No process runs in under 1 MiB; the streaming passes stay far below the 150 MiB memory target.
        let rss = positive(&f["max_rss_mib"]["median"], &format!("{name} rss"));
        assert!(rss > 1.0, "{name}: {rss} MiB");
        if [
            "fuse",
            "doctor",
            "recover",
            "trim",
            "export",
            "cat_none_raw",
        ]
        .contains(name)
        {
            assert!(rss < 150.0, "{name}: {rss} MiB");
        }
        let sph = positive(&f["s_per_hour"], name);
        assert!((sph - med / 0.005).abs() < 1e-9 * sph, "{name} per hour");
    }
    assert_eq!(figs["cat_none_raw"]["messages"].as_u64(), Some(raw_msgs));
    assert_eq!(
        figs["cat_none_fused"]["messages"].as_u64(),
        Some(fused_msgs)
    );
    let chunks = l["raw"]["chunks"].as_u64().expect("chunks");
    assert_eq!(figs["zstd_floor_raw"]["chunks"].as_u64(), Some(chunks));
    let comp = figs["zstd_floor_raw"]["compressed_bytes"]
        .as_u64()
        .expect("compressed");
    let dec = figs["zstd_floor_raw"]["decompressed_bytes"]
        .as_u64()
        .expect("decompressed");
    assert!(dec > comp, "zstd expands: {comp} -> {dec}");
    assert!(comp < l["raw"]["bytes"].as_u64().expect("bytes"));
    if have_py {
        assert_eq!(
            figs["python_decode_raw"]["script_count"].as_u64(),
            Some(raw_msgs)
        );
        assert_eq!(
            figs["python_decode_raw"]["script_decoded"].as_u64(),
            Some(raw_msgs)
        );
        positive(&l["ratios"]["python_over_fuse"], "python/fuse");
    }
    positive(&figs["view_save"]["rrd_bytes"], "rrd size");
    positive(&figs["export"]["output_bytes"], "csv size");
    let x = positive(&figs["record_sim"]["x_realtime"], "x realtime");
    let expect_x = 18.0
        / figs["record_sim"]["wall_s"]["median"]
            .as_f64()
            .expect("wall");
    assert!((x - expect_x).abs() < 1e-9 * x);

    let fuse = figs["fuse"]["wall_s"]["median"].as_f64().expect("fuse");
    let cat = figs["cat_none_raw"]["wall_s"]["median"]
        .as_f64()
        .expect("cat");
    let ratio = l["ratios"]["fuse_over_cat_floor"].as_f64().expect("ratio");
    assert!((ratio - fuse / cat).abs() < 1e-9 * ratio);
    assert!(l["targets"]["fuse_at_most_2x_cat_floor"].is_boolean());

    // The markdown printed and written agree and carry the table rows.
    let md = std::fs::read_to_string(&md_path).expect("markdown");
    assert!(String::from_utf8_lossy(&out.stdout).contains(md.trim()));
    for title in [
        "`fuse`",
        "`cat --format none` (raw; the floor)",
        "zstd decompression only",
    ] {
        assert!(md.contains(title), "markdown lacks {title}:\n{md}");
    }
    // The tables re-render from the JSON alone, identically, and splice into a document.
    let doc = tmp.path().join("doc.md");
    std::fs::write(
        &doc,
        "# Perf\n<!-- kneelog bench: begin (generated, do not edit) -->\nold\n<!-- kneelog bench: end -->\nprose\n",
    )
    .expect("doc");
    kneelog_ok(&["bench", "--render", s(&json_path), "--markdown", s(&doc)]);
    let doc = std::fs::read_to_string(&doc).expect("doc");
    assert!(
        doc.starts_with("# Perf\n<!-- kneelog bench: begin"),
        "{doc}"
    );
    assert!(
        doc.ends_with("<!-- kneelog bench: end -->\nprose\n"),
        "{doc}"
    );
    assert!(doc.contains(md.trim()) && !doc.contains("\nold\n"), "{doc}");
    // Kept: the scratch directory still holds the sessions (the test's tempdir removes it).
    assert!(scratch.join("0.005h/raw.mcap").is_file());
}

#[test]
fn bench_rejects_nonsense_lengths() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = kneelog(&[
        "bench",
        "--hours",
        "-1",
        "--out",
        s(&tmp.path().join("x.json")),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(!tmp.path().join("x.json").exists());
}

#[test]
fn cat_none_decodes_every_message_with_the_fast_path() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let f = tmp.path().join("a.mcap");
    kneelog_ok(&["record", "sim", "--duration", "5s", "-o", s(&f)]);
    let out = kneelog(&["cat", "--format", "none", s(&f)]);
    assert!(out.status.success());
    let n = info(s(&f))["message_count"].as_u64().expect("count");
    assert_eq!(
        String::from_utf8_lossy(&out.stderr).trim(),
        format!("decoded {n} messages")
    );
    assert!(out.stdout.is_empty());
}

#[test]
fn cat_none_reports_a_payload_that_does_not_decode_on_a_known_channel() {
    use kneelog_mcap::{ChannelSpec, SessionWriter, WriterOptions};
    let tmp = tempfile::tempdir().expect("tempdir");
    let f = tmp.path().join("bad.mcap");
    let ch = ChannelSpec::for_message::<kneelog_schema::GoniometerSample>("/goniometer");
    let mut w = SessionWriter::create(&f, WriterOptions::default()).expect("create");
    let good = {
        use prost::Message;
        kneelog_schema::GoniometerSample::default().encode_to_vec()
    };
    w.write_raw(&ch, 1_000, 1_000, &good).expect("write");
    // A length-delimited field whose length runs past the end: no protobuf decoder accepts it.
    w.write_raw(&ch, 2_000, 2_000, &[0x0a, 0x7f, 0x01])
        .expect("write");
    w.finish().expect("finish");
    let out = kneelog(&["cat", "--format", "none", s(&f)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("decoded 2 messages"), "{err}");
    assert!(
        err.contains("1 messages did not decode") && err.contains("/goniometer at 2000 ns"),
        "{err}"
    );
}
