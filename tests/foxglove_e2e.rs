//! The channels `kneelog fuse` writes for Foxglove and Rerun (docs/format.md, "Channels for
//! Foxglove and Rerun"): their embedded schemas against Foxglove's published JSON schemas
//! (tests/data/foxglove-jsonschema, MIT, from foxglove-sdk), every message against the
//! schema's constraints, the transforms as one connected, moving tree per frame time, the
//! JointStates against `/fusion/theta_hy`, and Rerun's own importer (`rerun mcap convert`,
//! no kneelog) turning them into transforms, scalar series, points and a text log.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use kneelog_mcap::{Filter, SessionReader, meta, topics};
use kneelog_schema::{FrameTransforms, KneeAngle};
use kneelog_tests::{kneelog_ok, repo_root, rerun_cli};
use prost::Message;
use prost_reflect::{DescriptorPool, DynamicMessage, Kind, MessageDescriptor, Value as PValue};
use serde_json::Value;

/// A fused 45 s sample with reference IMUs, in a fresh directory.
fn fused_sample(dir: &Path) -> PathBuf {
    let out = dir.join("s.fused.mcap");
    let raw = repo_root().join("samples/S1-45s.raw.mcap");
    kneelog_ok(&[
        "fuse",
        raw.to_str().expect("utf-8"),
        "-o",
        out.to_str().expect("utf-8"),
    ]);
    out
}

fn json_schema(name: &str) -> Value {
    let p = repo_root().join(format!("tests/data/foxglove-jsonschema/{name}.json"));
    serde_json::from_str(&std::fs::read_to_string(&p).expect("vendored schema")).expect("json")
}

/// Every message of `topic` with the descriptor of its embedded schema.
fn messages(path: &Path, topic: &str) -> (MessageDescriptor, Vec<(u64, Vec<u8>)>) {
    let r = SessionReader::open(path).expect("open");
    let ch = r.channel(topic).unwrap_or_else(|| panic!("no {topic}"));
    assert_eq!(ch.message_encoding, "protobuf", "{topic}");
    let pool = DescriptorPool::decode(&ch.schema_data[..]).expect("descriptor set");
    let desc = pool
        .get_message_by_name(&ch.schema_name)
        .unwrap_or_else(|| panic!("{topic}: {} not in its schema", ch.schema_name));
    let msgs = r
        .messages(&Filter::topics([topic]))
        .expect("read")
        .map(|m| {
            let m = m.expect("message");
            (m.log_time_ns, m.data.to_vec())
        })
        .collect();
    (desc, msgs)
}

/// The descriptor has exactly the fields of the JSON schema, of matching kinds.
fn same_fields(desc: &MessageDescriptor, schema: &Value, at: &str) {
    let props = schema["properties"].as_object().expect("properties");
    let fields: BTreeSet<String> = desc.fields().map(|f| f.name().to_string()).collect();
    let names: BTreeSet<String> = props.keys().cloned().collect();
    assert_eq!(fields, names, "{at}: fields differ from Foxglove's schema");
    for (name, prop) in props {
        let f = desc.get_field_by_name(name).expect("field");
        let at = format!("{at}.{name}");
        let item = if prop["type"] == "array" {
            assert!(f.is_list(), "{at}: Foxglove has an array");
            &prop["items"]
        } else {
            assert!(!f.is_list(), "{at}: Foxglove has no array");
            prop
        };
        same_kind(&f.kind(), item, &at);
    }
}

fn same_kind(kind: &Kind, prop: &Value, at: &str) {
    if prop.get("oneOf").is_some() {
        let Kind::Enum(e) = kind else {
            panic!("{at}: Foxglove has an enum, kneelog {kind:?}")
        };
        let ours: BTreeSet<i64> = e.values().map(|v| i64::from(v.number())).collect();
        let theirs: BTreeSet<i64> = prop["oneOf"]
            .as_array()
            .expect("oneOf")
            .iter()
            .map(|v| v["const"].as_i64().expect("const"))
            .collect();
        assert_eq!(ours, theirs, "{at}: enum values");
        return;
    }
    match (prop["type"].as_str().expect("type"), kind) {
        ("number", Kind::Double | Kind::Float) | ("boolean", Kind::Bool) => {}
        ("integer", Kind::Int32 | Kind::Uint32 | Kind::Fixed32 | Kind::Int64 | Kind::Uint64) => {}
        ("string", Kind::String) => {}
        ("string", Kind::Bytes) => assert_eq!(prop["contentEncoding"], "base64", "{at}"),
        ("object", Kind::Message(m)) => match prop["title"].as_str() {
            Some("time") => assert_eq!(m.full_name(), "google.protobuf.Timestamp", "{at}"),
            Some("duration") => assert_eq!(m.full_name(), "google.protobuf.Duration", "{at}"),
            Some(title) => {
                assert_eq!(m.full_name(), title, "{at}");
                same_fields(m, prop, at);
            }
            None => panic!("{at}: untitled object"),
        },
        (t, k) => panic!("{at}: Foxglove has {t}, kneelog {k:?}"),
    }
}

/// A decoded message meets the schema's constraints: times in range, numbers finite (JSON,
/// which Foxglove's panels use, has no NaN), minimums and enum values respected.
fn valid_value(v: &PValue, prop: &Value, at: &str) {
    match v {
        PValue::List(items) => items
            .iter()
            .for_each(|i| valid_value(i, &prop["items"], at)),
        PValue::Message(m) => match prop["title"].as_str() {
            Some("time") | Some("duration") => {
                let get = |n: &str| m.get_field_by_name(n).expect("field").as_i64();
                let (s, ns) = (get("seconds").expect("i64"), i64::from(get_i32(m, "nanos")));
                assert!(
                    s >= 0 && (0..1_000_000_000).contains(&ns),
                    "{at}: {s} s {ns} ns"
                );
            }
            _ => valid_message(m, prop, at),
        },
        PValue::F64(x) => assert!(x.is_finite(), "{at}: {x}"),
        PValue::F32(x) => assert!(x.is_finite(), "{at}: {x}"),
        PValue::EnumNumber(n) => {
            let ok = prop["oneOf"]
                .as_array()
                .expect("enum")
                .iter()
                .any(|c| c["const"].as_i64() == Some(i64::from(*n)));
            assert!(ok, "{at}: enum value {n}");
        }
        PValue::U32(n) => {
            let min = prop["minimum"].as_u64().unwrap_or(0);
            assert!(u64::from(*n) >= min, "{at}");
        }
        _ => {}
    }
}

fn get_i32(m: &DynamicMessage, n: &str) -> i32 {
    m.get_field_by_name(n)
        .expect("field")
        .as_i32()
        .expect("i32")
}

fn valid_message(m: &DynamicMessage, schema: &Value, at: &str) {
    for (f, v) in m.fields() {
        valid_value(
            v,
            &schema["properties"][f.name()],
            &format!("{at}.{}", f.name()),
        );
    }
}

/// Checks a topic's schema and every message against Foxglove's JSON schema `name`.
fn check_against_foxglove(path: &Path, topic: &str, name: &str) -> usize {
    let schema = json_schema(name);
    let (desc, msgs) = messages(path, topic);
    assert_eq!(desc.full_name(), schema["title"].as_str().expect("title"));
    same_fields(&desc, &schema, name);
    for (t, data) in &msgs {
        let m = DynamicMessage::decode(desc.clone(), &data[..]).expect("decodes");
        valid_message(&m, &schema, &format!("{topic}@{t}"));
    }
    msgs.len()
}

#[test]
fn tool_channels_follow_foxglove_schemas_and_the_tree_is_connected_per_frame() {
    let dir = tempfile::tempdir().expect("tmp");
    let fused = fused_sample(dir.path());
    let frames = check_against_foxglove(&fused, topics::FUSION_TF, "FrameTransforms");
    check_against_foxglove(&fused, topics::FUSION_TF_STATIC, "FrameTransforms");
    assert!(check_against_foxglove(&fused, topics::FUSION_LOG, "Log") >= 4);
    assert_eq!(
        check_against_foxglove(&fused, topics::FUSION_SCENE, "SceneUpdate"),
        1
    );
    for seg in ["thigh", "shank", "reference_thigh", "reference_shank"] {
        let topic = format!("{}{seg}", topics::FUSION_MODEL_PREFIX);
        assert_eq!(check_against_foxglove(&fused, &topic, "PointCloud"), 1);
    }

    // Lengths from the session record.
    let r = SessionReader::open(&fused).expect("open");
    let session = r
        .metadata_record(meta::SESSION)
        .expect("meta")
        .expect("session");
    let len = |k: &str| session[k].parse::<f64>().expect("number");
    let (thigh_m, shank_m) = (
        len(meta::session::THIGH_LENGTH_M),
        len(meta::session::SHANK_LENGTH_M),
    );

    let theta_hy: BTreeMap<u64, f64> = messages(&fused, topics::FUSION_THETA_HY)
        .1
        .iter()
        .map(|(t, d)| (*t, KneeAngle::decode(&d[..]).expect("angle")))
        .filter(|(_, a)| a.valid)
        .map(|(t, a)| (t, a.degrees))
        .collect();
    assert_eq!(
        frames,
        theta_hy.len(),
        "one transform message per fused angle"
    );
    // The fixed frames once, at or before the first moving ones.
    let fixed = messages(&fused, topics::FUSION_TF_STATIC).1;
    assert_eq!(fixed.len(), 1, "one /fusion/tf_static message");
    let (t_fixed, fixed) = (
        fixed[0].0,
        FrameTransforms::decode(&fixed[0].1[..]).expect("tf"),
    );
    let moving = messages(&fused, topics::FUSION_TF).1;
    assert!(moving.first().is_some_and(|(t, _)| *t >= t_fixed));
    // The tree as Foxglove builds it: each frame's latest transform at or before the time
    // (playback), and the latest message of each channel alone (what it loads after a seek).
    let mut played: BTreeMap<String, String> = BTreeMap::new();
    for x in &fixed.transforms {
        played.insert(x.child_frame_id.clone(), x.parent_frame_id.clone());
    }
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut with_reference = 0;
    for (t, data) in moving {
        let tf = FrameTransforms::decode(&data[..]).expect("decodes");
        // After a seek: one parent per frame, every frame reaches `world`.
        let mut parent = BTreeMap::new();
        for x in fixed.transforms.iter().chain(&tf.transforms) {
            assert!(
                parent
                    .insert(x.child_frame_id.clone(), x.parent_frame_id.clone())
                    .is_none(),
                "{t}: two parents for {}",
                x.child_frame_id
            );
            let q = x.rotation.expect("rotation");
            let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
            assert!((n - 1.0).abs() < 1e-6, "{t}: |q| = {n}");
        }
        for x in &tf.transforms {
            assert_eq!(x.timestamp, Some(kneelog_schema::timestamp_from_ns(t)));
            played.insert(x.child_frame_id.clone(), x.parent_frame_id.clone());
        }
        // The reference shank is there wherever theta_r is (nearly every frame here).
        assert!(
            matches!(parent.len(), 5 | 6),
            "{t}: {} frames",
            parent.len()
        );
        with_reference += usize::from(parent.len() == 6);
        for tree in [&parent, &played] {
            for child in tree.keys() {
                let mut f = child.as_str();
                for _ in 0..=tree.len() {
                    match tree.get(f) {
                        Some(p) => f = p,
                        None => break,
                    }
                }
                assert_eq!(f, "world", "{t}: {child} does not reach world");
            }
        }
        let by_child = |c: &str| {
            fixed
                .transforms
                .iter()
                .chain(&tf.transforms)
                .find(|x| x.child_frame_id == c)
                .unwrap_or_else(|| panic!("{t}: no {c}"))
        };
        let knee = by_child("knee").translation.expect("translation");
        assert!((knee.x + thigh_m).abs() < 1e-7, "{t}: thigh length");
        let hip = by_child("thigh").translation.expect("translation");
        assert!((hip.z - thigh_m - shank_m).abs() < 1e-7, "{t}: hip height");
        // The knee's rotation is the fused angle about z.
        let r = by_child("shank").rotation.expect("rotation");
        let angle = 2.0 * r.z.atan2(r.w).to_degrees();
        let want = theta_hy[&t];
        assert!(
            (angle - want).abs() < 1e-4,
            "{t}: knee {angle} vs theta_hy {want}"
        );
        lo = lo.min(angle);
        hi = hi.max(angle);
    }
    assert_eq!(played.len(), 6, "the whole tree once played: {played:?}");
    assert!(hi - lo > 30.0, "the leg moves: knee from {lo} to {hi} deg");
    assert!(
        with_reference * 10 > frames * 9,
        "reference leg in {with_reference} of {frames}"
    );
}

/// A CDR reader (little endian; alignment counted from after the 4-byte header).
struct Cdr<'a> {
    d: &'a [u8],
    at: usize,
}

impl<'a> Cdr<'a> {
    fn new(d: &'a [u8]) -> Self {
        assert_eq!(&d[..4], &[0, 1, 0, 0], "CDR little endian");
        Self { d, at: 4 }
    }
    fn align(&mut self, n: usize) {
        self.at += (n - (self.at - 4) % n) % n;
    }
    fn u32(&mut self) -> u32 {
        self.align(4);
        let v = u32::from_le_bytes(self.d[self.at..self.at + 4].try_into().expect("4"));
        self.at += 4;
        v
    }
    fn string(&mut self) -> String {
        let n = self.u32() as usize;
        let s = String::from_utf8(self.d[self.at..self.at + n - 1].to_vec()).expect("utf-8");
        self.at += n;
        s
    }
    fn f64s(&mut self) -> Vec<f64> {
        let n = self.u32() as usize;
        if n > 0 {
            self.align(8);
        }
        (0..n)
            .map(|_| {
                let v = f64::from_le_bytes(self.d[self.at..self.at + 8].try_into().expect("8"));
                self.at += 8;
                v
            })
            .collect()
    }
    fn done(&self) {
        assert_eq!(self.at, self.d.len(), "trailing bytes");
    }
}

/// A decoded `sensor_msgs/msg/JointState`.
struct JointState {
    stamp_ns: u64,
    names: Vec<String>,
    position: Vec<f64>,
    velocity: Vec<f64>,
    effort: Vec<f64>,
}

/// Decodes a CDR `sensor_msgs/msg/JointState`.
fn joint_state(d: &[u8]) -> JointState {
    let mut c = Cdr::new(d);
    let stamp_ns = u64::from(c.u32()) * 1_000_000_000 + u64::from(c.u32());
    c.string();
    let names = (0..c.u32()).map(|_| c.string()).collect();
    let js = JointState {
        stamp_ns,
        names,
        position: c.f64s(),
        velocity: c.f64s(),
        effort: c.f64s(),
    };
    c.done();
    js
}

/// Decodes a CDR `std_msgs/msg/Float64MultiArray`: (dimension labels, data).
fn float64_multi_array(d: &[u8]) -> (Vec<String>, Vec<f64>) {
    let mut c = Cdr::new(d);
    let labels = (0..c.u32())
        .map(|_| {
            let label = c.string();
            c.u32();
            c.u32();
            label
        })
        .collect();
    c.u32();
    let data = c.f64s();
    c.done();
    (labels, data)
}

#[test]
fn every_derived_angle_is_one_plottable_series_per_frame() {
    let dir = tempfile::tempdir().expect("tmp");
    let fused = fused_sample(dir.path());
    let r = SessionReader::open(&fused).expect("open");
    let ch = r.channel(topics::FUSION_ANGLES).expect("angles");
    assert_eq!(
        (ch.message_encoding.as_str(), ch.schema_encoding.as_str()),
        ("cdr", "ros2msg")
    );
    assert_eq!(ch.schema_name, topics::JOINT_STATE_SCHEMA);
    let hy: Vec<(u64, KneeAngle)> = messages(&fused, topics::FUSION_THETA_HY)
        .1
        .iter()
        .map(|(t, d)| (*t, KneeAngle::decode(&d[..]).expect("angle")))
        .collect();
    let angles: Vec<_> = r
        .messages(&Filter::topics([topics::FUSION_ANGLES]))
        .expect("read")
        .map(|m| {
            let m = m.expect("message");
            (m.log_time_ns, joint_state(&m.data))
        })
        .collect();
    assert_eq!(angles.len(), hy.len(), "one JointState per frame");
    let mut previous: Option<(u64, Vec<f64>)> = None;
    let mut rates = 0;
    for ((t, js), (t_hy, a)) in angles.iter().zip(&hy) {
        assert_eq!((t, &js.stamp_ns), (t_hy, t_hy));
        assert_eq!(js.names[0], "theta_hy_deg");
        assert_eq!((js.names.len(), js.position.len()), (5, 5));
        // Float32 precision (a double rounded to it: the low mantissa bits zero).
        assert!(
            js.position
                .iter()
                .all(|p| f64::from(*p as f32).to_bits() == p.to_bits())
        );
        if a.valid {
            assert_eq!(js.position[0], f64::from(a.degrees as f32), "{t}");
        }
        // Velocities are the angles' rates (deg/s); no efforts, so no empty series.
        assert_eq!((js.velocity.len(), js.effort.len()), (5, 0), "{t}");
        if let Some((t0, p0)) = &previous {
            let want = (js.position[0] - p0[0]) / ((t - t0) as f64 * 1e-9);
            if want.is_finite() {
                assert!(
                    (js.velocity[0] - want).abs() < 1e-5 * want.abs().max(1.0),
                    "{t}: rate"
                );
                rates += 1;
            }
        }
        previous = Some((*t, js.position.clone()));
    }
    assert!(rates * 10 > angles.len() * 9, "rates in {rates} frames");
    let reference = angles
        .iter()
        .filter(|(_, js)| js.position[3].is_finite())
        .count();
    assert!(
        reference * 10 > angles.len() * 9,
        "theta_r is in the sample"
    );
    let ch = r.channel(topics::FUSION_FILTER).expect("filter");
    assert_eq!(ch.schema_name, topics::FLOAT64_MULTI_ARRAY_SCHEMA);
    let filter: Vec<_> = r
        .messages(&Filter::topics([topics::FUSION_FILTER]))
        .expect("read")
        .map(|m| float64_multi_array(&m.expect("message").data))
        .collect();
    assert_eq!(filter.len(), hy.len());
    assert_eq!(filter[0].0, ["c1_deg_per_ohm,c2_deg,nis,acc_weight"]);
    assert!(filter.iter().all(|(_, d)| d.len() == 4));
    assert!(
        filter.iter().any(|(_, d)| d[2].is_finite() && d[2] > 0.0),
        "NIS"
    );
}

fn rerun(cli: &Path, args: &[&std::ffi::OsStr]) -> String {
    let o = Command::new(cli)
        .args(args)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .expect("spawn rerun");
    assert!(
        o.status.success(),
        "rerun {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn rerun_imports_the_fused_session_as_transforms_series_points_and_a_log() {
    let Some(cli) = rerun_cli() else {
        println!("note: no `rerun` CLI (pip install rerun-sdk==0.36.3): skipped");
        return;
    };
    let dir = tempfile::tempdir().expect("tmp");
    let fused = fused_sample(dir.path());
    let rrd = dir.path().join("s.rrd");
    rerun(
        &cli,
        &[
            "mcap".as_ref(),
            "convert".as_ref(),
            fused.as_os_str(),
            "-o".as_ref(),
            rrd.as_os_str(),
        ],
    );
    let printed = rerun(&cli, &["rrd".as_ref(), "print".as_ref(), rrd.as_os_str()]);
    rerun_expectations(&printed);
}

/// What `rerun rrd print` must list for the fused sample: a non-empty 3D scene, plots and log.
fn rerun_expectations(printed: &str) {
    // `rrd print` names a chunk's entity as ` - ENTITY - `: matched whole, so `/fusion/tf`
    // is not satisfied by `/fusion/tf_static`.
    let has = |entity: &str, component: &str| {
        let name = format!(" - {entity} - ");
        printed
            .lines()
            .any(|l| l.contains(&name) && l.contains(component))
    };
    for (entity, component) in [
        ("/fusion/tf", "Transform3D"),
        ("/fusion/tf_static", "Transform3D"),
        ("/fusion/angles/position", "Scalars"),
        ("/fusion/angles/velocity", "Scalars"),
        ("/fusion/filter", "Scalars"),
        ("/fusion/log", "TextLog"),
        ("/fusion/model/shank", "Points3D"),
        ("/fusion/model/thigh", "Points3D"),
    ] {
        assert!(
            has(entity, component),
            "no {component} on {entity}:\n{printed}"
        );
    }
}

/// Something the screenshot test needs, absent: a skip on a developer's machine, a failure
/// in CI (`.ci/run` installs all of it).
fn missing(what: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{what} is missing, and CI must run the Rerun screenshot test (.ci/run installs it)"
    );
    println!("note: {what} is missing: the Rerun screenshot test is skipped");
}

#[test]
fn rerun_opens_the_fused_sample_with_its_views_drawn() {
    // The real viewer, headless (../shared/tools/rerun-screenshot.sh: Xvfb and Mesa's software
    // Vulkan), on the committed fused sample as a user opens it: `rerun S1-45s.fused.mcap`,
    // no kneelog and no blueprint. Before the tool channels, this opened with no view at all:
    // an empty viewport, one flat colour.
    let Some(cli) = rerun_cli() else {
        return missing("the rerun CLI (pip install rerun-sdk==0.36.3)");
    };
    let script = repo_root().join("../shared/tools/rerun-screenshot.sh");
    if !script.is_file() {
        return missing("../shared/tools/rerun-screenshot.sh");
    }
    let has_xvfb = std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join("xvfb-run").is_file()));
    if !has_xvfb {
        return missing("xvfb-run (apt-get install xvfb xauth mesa-vulkan-drivers)");
    }
    let python = cli.with_file_name("python");
    let dir = tempfile::tempdir().expect("tempdir");
    let shot = dir.path().join("rerun.png");
    let bin = cli.parent().expect("bin dir").as_os_str().to_owned();
    let path = std::env::join_paths(std::iter::once(PathBuf::from(&bin)).chain(
        std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()),
    ))
    .expect("PATH");
    let o = Command::new("bash")
        .arg(&script)
        .arg(repo_root().join("samples/S1-45s.fused.mcap"))
        .arg(&shot)
        .arg("1400x900")
        .env("PATH", path)
        .output()
        .expect("run rerun-screenshot.sh");
    assert!(
        o.status.success() && shot.is_file(),
        "no screenshot: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let m = Command::new(&python)
        .arg(repo_root().join("tests/python/check_viewer_shot.py"))
        .arg(&shot)
        .output()
        .expect("run check_viewer_shot.py");
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    let v: Value = serde_json::from_slice(&m.stdout).expect("json");
    let drawn = v["drawn"].as_f64().expect("drawn");
    let coloured = v["coloured"].as_f64().expect("coloured");
    if let Some(keep) = std::env::var_os("KNEELOG_RERUN_SCREENSHOT") {
        std::fs::copy(&shot, keep).expect("keep the screenshot");
    }
    // Measured: no view at all 0 and 0; with the tool channels 0.25 and 0.0075 (the views'
    // frames, axes and titles; the angle lines, the leg's points, the log's rows).
    assert!(drawn > 0.05, "the viewport is (nearly) empty: {v}");
    assert!(coloured > 0.001, "the views hold no drawn data: {v}");
}
