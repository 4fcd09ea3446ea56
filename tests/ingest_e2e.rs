//! End-to-end tests of the recorder (`kneelog record udp`), the reference sender
//! (`kneelog replay`), crash safety, and the Xsens, sensbiotk and CSV importers. Loopback
//! only; every loop is bounded and every test stops by itself.

#![allow(clippy::unwrap_used)] // tests may unwrap

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use kneelog_ingest::recorder::{GAP_LABEL, RecordReport, Recorder, RecorderOptions};
use kneelog_ingest::udp::{self, ClockSkew, FaultPlan, LoopOptions, ReplayOptions, ReplayReport};
use kneelog_mcap::{Filter, Sample, SessionReader, SessionWriter, WriterOptions, topics};
use kneelog_tests::{
    kneelog_bin, kneelog_ok, replay_to, repo_root, sim_session, spawn_recorder, wait_bounded,
};

/// Topics the datagram protocol carries.
const CARRIED: &[&str] = &[
    topics::GONIOMETER,
    topics::THIGH_ACCEL,
    topics::SHANK_ACCEL,
    topics::THIGH_GYRO,
    topics::SHANK_GYRO,
    topics::THIGH_ORIENTATION,
    topics::SHANK_ORIENTATION,
];

/// Samples of the carried topics, as bit-exact text (`{:?}` of f64 is round-trip exact and
/// tells -0.0 from 0.0), sorted by (topic, time).
fn carried(path: &Path) -> Vec<(String, u64, String)> {
    let r = SessionReader::open(path).unwrap();
    let mut v: Vec<_> = r
        .samples(&Filter::topics(CARRIED.iter().copied()))
        .unwrap()
        .map(|s| {
            let s = s.unwrap();
            (s.topic().to_string(), s.t_ns(), format!("{s:?}"))
        })
        .collect();
    v.sort();
    v
}

fn events(path: &Path) -> Vec<kneelog_mcap::Event> {
    let r = SessionReader::open(path).unwrap();
    kneelog_mcap::events(&r).unwrap()
}

/// Runs the recorder in-process on an ephemeral loopback port while `send` replays into it.
fn record_in_process(
    out: &Path,
    send: impl FnOnce(SocketAddr) -> ReplayReport,
) -> (RecordReport, ReplayReport) {
    let (socket, _) = udp::bind("127.0.0.1:0".parse().unwrap(), 8 << 20).unwrap();
    let addr = socket.local_addr().unwrap();
    let writer = SessionWriter::create(out, WriterOptions::default()).unwrap();
    let rec = Recorder::new(writer, RecorderOptions::default()).unwrap();
    let handle = std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        let opts = LoopOptions {
            idle_stop: Some(Duration::from_millis(800)),
            duration: Some(Duration::from_secs(120)),
            ..LoopOptions::default()
        };
        udp::record(socket, rec, &stop, &opts, |_| {}).unwrap()
    });
    let sent = send(addr);
    (handle.join().unwrap(), sent)
}

#[test]
fn replay_at_100x_arrives_complete_and_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 20);
    let out = dir.path().join("rec.mcap");
    let (rep, sent) = record_in_process(&out, |addr| {
        let opts = ReplayOptions {
            speed: Some(100.0),
            ..ReplayOptions::default()
        };
        udp::replay(&src, addr, &opts, None).unwrap()
    });
    assert_eq!(
        sent.packets - sent.events,
        6000,
        "20 s x 100 Hz x (goniometer + 2 IMUs)"
    );
    assert_eq!(rep.counts.datagrams, sent.datagrams_sent);
    assert_eq!(rep.counts.missing(), 0);
    assert_eq!(rep.counts.duplicates(), 0);
    let a = carried(&src);
    let b = carried(&out);
    assert_eq!(a.len(), 14_000);
    assert!(a == b, "recorded samples differ from the source");
    // The clean recording has no gap events, and its summary says so.
    let ev = events(&out);
    assert!(ev.iter().all(|e| e.label != GAP_LABEL));
    assert!(
        ev.iter()
            .any(|e| e.label == "ingest_summary" && e.detail.contains("missing=0"))
    );
}

/// `kneelog record udp -o OUT EXTRA` on an ephemeral port (stderr drained); returns the
/// child and its address.
fn recorder_into(out: &Path, extra: &[&str], stdout: Stdio) -> (Child, SocketAddr) {
    let mut args = vec!["-o", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let (child, addr, _stderr) = spawn_recorder(&args, stdout);
    (child, addr)
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig}");
}

#[test]
fn cli_replay_at_10x_then_sigterm_finishes_a_complete_file() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 20);
    let out = dir.path().join("rec.mcap");
    let (mut child, addr) = recorder_into(&out, &["--gonio-cal", "0:10,90:-30"], Stdio::null());
    replay_to(&src, addr, "10");
    // Give the recorder a moment to take the last datagrams, then ask it to stop.
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, "-TERM");
    let st = wait_bounded(&mut child, Duration::from_secs(20));
    assert!(st.success(), "{st}");
    let r = SessionReader::open(&out).unwrap();
    assert_eq!(
        r.mode(),
        kneelog_mcap::ReadMode::Indexed,
        "SIGTERM must leave a finished file"
    );
    let cal = r
        .metadata_record("kneelog.goniometer_calibration")
        .unwrap()
        .unwrap();
    assert_eq!(cal["delta_r2"], "-30.0");
    let session = r.metadata_record("kneelog.session").unwrap().unwrap();
    assert_eq!(session["source"], "udp");
    assert!(r.metadata_record("kneelog.clock").unwrap().is_some());
    assert!(
        carried(&src) == carried(&out),
        "10x replay is not bit-exact"
    );
}

#[test]
fn record_udp_json_reports_what_was_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 5);
    let out = dir.path().join("rec.mcap");
    let (mut child, addr) = recorder_into(&out, &["--json", "--idle-stop", "1s"], Stdio::piped());
    let sent = udp::replay(
        &src,
        addr,
        &ReplayOptions {
            speed: Some(20.0),
            ..ReplayOptions::default()
        },
        None,
    )
    .unwrap();
    let st = wait_bounded(&mut child, Duration::from_secs(30));
    assert!(st.success(), "{st}");
    let mut stdout = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().unwrap(), &mut stdout).unwrap();
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    assert_eq!(j["output"], out.to_str().unwrap());
    assert_eq!(j["datagrams"].as_u64(), Some(sent.datagrams_sent));
    assert_eq!(j["samples"].as_u64(), Some(carried(&out).len() as u64));
    assert_eq!(j["samples"].as_u64(), Some(carried(&src).len() as u64));
    assert_eq!(j["missing"], 0);
    assert_eq!(j["duplicates"], 0);
    assert_eq!(j["gaps"], 0);
    let devices = j["devices"].as_object().expect("devices");
    assert_eq!(
        devices.len(),
        4,
        "goniometer, two IMUs and the replayed /events"
    );
    let written: u64 = devices
        .values()
        .map(|d| d["written"].as_u64().unwrap())
        .sum();
    assert_eq!(written, sent.packets);
    let clocks = j["clocks"].as_array().expect("clocks");
    assert_eq!(clocks.iter().filter(|c| c["master"] == true).count(), 1);
}

fn gap_set(path: &Path) -> BTreeMap<u32, BTreeSet<u64>> {
    let mut m: BTreeMap<u32, BTreeSet<u64>> = BTreeMap::new();
    for e in events(path).into_iter().filter(|e| e.label == GAP_LABEL) {
        let kv: BTreeMap<&str, u64> = e
            .detail
            .split_whitespace()
            .filter_map(|p| p.split_once('='))
            .map(|(k, v)| (k, v.parse().unwrap()))
            .collect();
        let set = m.entry(kv["device"] as u32).or_default();
        for s in kv["first_missing"]..kv["first_missing"] + kv["missing"] {
            set.insert(s);
        }
    }
    m
}

#[test]
fn fault_injection_counts_are_exact_and_everything_else_arrives() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 20);
    let out = dir.path().join("rec.mcap");
    let faults = FaultPlan {
        seed: 2026,
        drop: 0.02,
        duplicate: 0.02,
        reorder: 0.03,
        reorder_depth: 4,
        corrupt: 0.02,
        foreign: 0.02,
    };
    let (rep, sent) = record_in_process(&out, |addr| {
        let opts = ReplayOptions {
            speed: Some(100.0),
            faults,
            ..ReplayOptions::default()
        };
        udp::replay(&src, addr, &opts, None).unwrap()
    });
    // Every kind of fault happened.
    assert!(!sent.dropped.is_empty() && !sent.duplicated.is_empty() && !sent.corrupted.is_empty());
    assert!(sent.reordered > 0 && sent.foreign > 0);
    let c = &rep.counts;
    assert_eq!(c.datagrams, sent.datagrams_sent);
    assert_eq!(c.foreign, sent.foreign);
    assert_eq!(c.malformed, sent.corrupted.len() as u64);
    assert_eq!(c.duplicates(), sent.duplicated.len() as u64);
    assert_eq!(c.late(), 0, "reordering within the window is not lateness");
    // Missing = dropped + corrupted, except losses before a device's first or after its
    // last intact packet, which no receiver can see.
    let mut expected: BTreeMap<u32, BTreeSet<u64>> = BTreeMap::new();
    for (d, s) in sent.dropped.iter().chain(&sent.corrupted) {
        let (lo, hi) = sent.sent_range[d];
        if *s > lo && *s < hi {
            expected.entry(*d).or_default().insert(*s);
        }
    }
    let got = gap_set(&out);
    assert_eq!(
        got, expected,
        "gap events do not list exactly the lost packets"
    );
    let n_expected: usize = expected.values().map(BTreeSet::len).sum();
    assert_eq!(c.missing(), n_expected as u64);
    // The file holds exactly the source minus the lost packets, bit-exact.
    let lost: BTreeSet<(u32, u64)> = sent
        .dropped
        .iter()
        .chain(&sent.corrupted)
        .copied()
        .collect();
    let device = |topic: &str| match topic {
        t if t == topics::GONIOMETER => 1,
        t if t.starts_with("/thigh") => 2,
        _ => 3,
    };
    // Orientation samples carry no sequence; they share their packet with the accel.
    let seq_of: BTreeMap<(u32, u64), u64> = SessionReader::open(&src)
        .unwrap()
        .samples(&Filter::topics(CARRIED.iter().copied()))
        .unwrap()
        .filter_map(|s| match s.unwrap() {
            Sample::Goniometer { t_ns, sequence, .. } => Some(((1, t_ns), sequence)),
            Sample::Accel {
                segment,
                t_ns,
                sequence,
                ..
            } => Some((
                (
                    if segment == kneelog_mcap::Segment::Thigh {
                        2
                    } else {
                        3
                    },
                    t_ns,
                ),
                sequence,
            )),
            _ => None,
        })
        .collect();
    let want: Vec<_> = carried(&src)
        .into_iter()
        .filter(|(topic, t, _)| {
            let d = device(topic);
            !lost.contains(&(d, seq_of[&(d, *t)]))
        })
        .collect();
    let have = carried(&out);
    assert_eq!(have.len(), want.len());
    assert!(
        have == want,
        "recorded samples differ from the source minus the losses"
    );
}

#[test]
fn second_clock_domain_is_mapped_with_estimated_offset_and_drift() {
    let dir = tempfile::tempdir().unwrap();
    // 60 s at 5x: 12 s of arrivals. The drift is a slope over the host's receive times, so
    // its error is the scheduling jitter over that span: over 4 s (a 20 s session) a loaded
    // 2-core machine put it 75 ppm off (-155 for -80); over 12 s it stays within the bound.
    let src = sim_session(dir.path(), 60);
    let out = dir.path().join("rec.mcap");
    let skew = ClockSkew {
        offset_ns: 5_000_000_000,
        drift_ppm: 80.0,
    };
    let (rep, _) = record_in_process(&out, |addr| {
        let mut opts = ReplayOptions {
            speed: Some(5.0),
            skew: Some(skew),
            ..ReplayOptions::default()
        };
        opts.ids.imu_domain = 1;
        udp::replay(&src, addr, &opts, None).unwrap()
    });
    assert_eq!(rep.master_domain, Some(0));
    let est = rep.clocks.iter().find(|c| c.domain == 1).unwrap();
    let want_drift = (1.0 / (1.0 + 80e-6) - 1.0) * 1e6;
    assert!(
        (est.offset_ns - 5e9).abs() < 10e6,
        "offset estimate {est:?}"
    );
    assert!(
        (est.drift_ppm - want_drift).abs() < 60.0,
        "drift estimate {est:?}"
    );
    let r = SessionReader::open(&out).unwrap();
    let clock = r.metadata_record("kneelog.clock").unwrap().unwrap();
    assert_eq!(clock["master_domain"], "0");
    assert!(clock.contains_key("domain.1.drift_ppm"));
    // Goniometer samples keep their times exactly; IMU times come back close to the truth.
    let a = carried(&src);
    let b = carried(&out);
    assert_eq!(a.len(), b.len());
    let mut errs: Vec<f64> = Vec::new();
    for ((ta, ra, sa), (tb, rb, sb)) in a.iter().zip(&b) {
        assert_eq!(ta, tb);
        if ta == topics::GONIOMETER {
            assert_eq!((ra, sa), (rb, sb));
        } else {
            errs.push((*ra as f64 - *rb as f64).abs());
        }
    }
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    assert!(median < 5e6, "median IMU time error {median} ns");
}

#[test]
fn kill_9_loses_at_most_the_last_second() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 20);
    let out = dir.path().join("rec.mcap");
    let (mut child, addr) = recorder_into(&out, &[], Stdio::null());
    // Real time: the recorder is killed about 4 s into the session.
    let sender = {
        let src = src.clone();
        std::thread::spawn(move || {
            let opts = ReplayOptions {
                speed: Some(1.0),
                ..ReplayOptions::default()
            };
            let stop = AtomicBool::new(false);
            let t0 = Instant::now();
            let st = &stop;
            std::thread::scope(|s| {
                s.spawn(|| {
                    while t0.elapsed() < Duration::from_millis(5500) {
                        std::thread::sleep(Duration::from_millis(10));
                    }
                    st.store(true, std::sync::atomic::Ordering::Relaxed);
                });
                udp::replay(&src, addr, &opts, Some(st)).unwrap()
            })
        })
    };
    std::thread::sleep(Duration::from_millis(4000));
    signal(&child, "-KILL");
    let st = wait_bounded(&mut child, Duration::from_secs(10));
    assert!(!st.success());
    let sent = sender.join().unwrap();
    assert!(sent.packets > 0);
    // The crashed file has no summary: the reader scans it (what `kneelog recover` builds on).
    let recovered = recover_or_scan(&out, dir.path());
    let r = SessionReader::open(&recovered).unwrap();
    let session = r.metadata_record("kneelog.session").unwrap();
    assert!(
        session.is_some(),
        "session metadata is written first, so it survives"
    );
    let have = carried(&recovered);
    let src_all = carried(&src);
    let t_first = src_all.iter().map(|x| x.1).min().unwrap();
    let t_have = have.iter().map(|x| x.1).max().unwrap_or(t_first);
    // About 4 s were sent before the kill; at most the last second (one chunk) is lost.
    let kept_s = (t_have - t_first) as f64 * 1e-9;
    eprintln!("kill -9 after ~4 s of real time: {kept_s:.3} s of session survived");
    assert!(
        kept_s > 4.0 - 1.0 - 0.5,
        "only {kept_s:.2} s survived a kill at ~4 s"
    );
    // What survived is exactly the source up to that time: no holes, bit-exact.
    let want: Vec<_> = src_all.into_iter().filter(|x| x.1 <= t_have).collect();
    let have_set: BTreeSet<_> = have.iter().cloned().collect();
    let missing: Vec<_> = want.iter().filter(|x| !have_set.contains(*x)).collect();
    // Samples of the very last instant may be split across the cut.
    assert!(
        missing.iter().all(|x| x.1 + 20_000_000 >= t_have),
        "holes before the cut: {:?}",
        &missing[..missing.len().min(5)]
    );
    assert!(have.iter().all(|x| want.contains(x)));
}

/// `kneelog recover` turns the crashed file into a finished one; the reader's scanned mode
/// reads the crashed file itself, and both must hold the same samples.
fn recover_or_scan(crashed: &Path, dir: &Path) -> PathBuf {
    let r = SessionReader::open(crashed).unwrap();
    assert_eq!(
        r.mode(),
        kneelog_mcap::ReadMode::Scanned,
        "a killed recording has no summary"
    );
    let fixed = dir.join("recovered.mcap");
    let out = Command::new(kneelog_bin())
        .args([
            "recover",
            crashed.to_str().unwrap(),
            "-o",
            fixed.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "kneelog recover: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = SessionReader::open(&fixed).unwrap();
    assert_eq!(
        r.mode(),
        kneelog_mcap::ReadMode::Indexed,
        "recover gives a finished file"
    );
    assert!(
        carried(&fixed) == carried(crashed),
        "recover and the scanning reader disagree"
    );
    fixed
}

fn xsens_file(name: &str) -> PathBuf {
    repo_root().join("tests/data/xsens").join(name)
}

#[test]
fn xsens_walking_import_with_synthetic_goniometer() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.mcap");
    let thigh = xsens_file("MT_012005D6_009-001_00B4227C.txt");
    let shank = xsens_file("MT_012005D6_009-001_00B4227D.txt");
    kneelog_ok(&[
        "record",
        "import",
        "xsens",
        "--thigh",
        thigh.to_str().unwrap(),
        "--shank",
        shank.to_str().unwrap(),
        "--synth-goniometer",
        "--side",
        "right",
        "-o",
        out.to_str().unwrap(),
    ]);
    let r = SessionReader::open(&out).unwrap();
    let session = r.metadata_record("kneelog.session").unwrap().unwrap();
    assert_eq!(session["source"], "xsens");
    assert_eq!(session["synthetic_goniometer"], "true");
    assert!(
        r.metadata_record("kneelog.reference_alignment")
            .unwrap()
            .is_some()
    );
    let imp = r.metadata_record("kneelog.import").unwrap().unwrap();
    // Rows = lines - 6 header lines.
    assert_eq!(imp["thigh.rows"], "2474");
    assert_eq!(imp["shank.rows"], "2505");
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut angles = Vec::new();
    let mut gonio = Vec::new();
    for s in r.samples(&Filter::default()).unwrap() {
        let s = s.unwrap();
        *counts.entry(s.topic().to_string()).or_default() += 1;
        match s {
            Sample::ReferenceAngle { t_ns, degrees } => angles.push((t_ns, degrees)),
            Sample::Goniometer { t_ns, delta_r, .. } => gonio.push((t_ns, delta_r)),
            _ => {}
        }
    }
    assert_eq!(counts[topics::THIGH_ACCEL], 2474);
    assert_eq!(counts[topics::SHANK_ORIENTATION], 2505);
    assert_eq!(
        counts[topics::REFERENCE_KNEE_ANGLE],
        counts[topics::GONIOMETER]
    );
    let common: u64 = imp["common_frames"].parse().unwrap();
    assert_eq!(counts[topics::GONIOMETER], common);
    // Walking: knee near 0 in the N-pose, swing-phase flexion of 40-80 deg, little hyperextension.
    let max = angles.iter().map(|a| a.1).fold(f64::MIN, f64::max);
    let min = angles.iter().map(|a| a.1).fold(f64::MAX, f64::min);
    assert!(
        angles[..50].iter().all(|a| a.1.abs() < 3.0),
        "N-pose is not ~0 deg"
    );
    assert!((40.0..85.0).contains(&max), "max flexion {max}");
    assert!(min > -15.0, "min {min}");
    // The synthetic dR, through the bench calibration, follows the reference angle.
    let cal = r
        .metadata_record("kneelog.goniometer_calibration")
        .unwrap()
        .unwrap();
    let f = |k: &str| cal[k].parse::<f64>().unwrap();
    let (t1, r1, t2, r2) = (
        f("theta1_deg"),
        f("delta_r1"),
        f("theta2_deg"),
        f("delta_r2"),
    );
    let c1 = (t1 - t2) / (r1 - r2);
    let c2 = (r1 * t2 - r2 * t1) / (r1 - r2);
    let mse: f64 = gonio
        .iter()
        .zip(&angles)
        .map(|((tg, dr), (ta, th))| {
            assert_eq!(tg, ta);
            (c1 * dr + c2 - th).powi(2)
        })
        .sum::<f64>()
        / gonio.len() as f64;
    assert!(
        mse.sqrt() < 12.0,
        "synthetic goniometer RMSE {:.1} deg",
        mse.sqrt()
    );
}

#[test]
fn xsens_files_with_offset_start_repeats_and_skips_are_aligned_by_counter() {
    let dir = tempfile::tempdir().unwrap();
    let read = |n: &str| std::fs::read_to_string(xsens_file(n)).unwrap();
    let thigh = read("MT_012005D6_009-001_00B4227C.txt");
    let shank = read("MT_012005D6_009-001_00B4227D.txt");
    // Shank starts 7 counters later, repeats one row and skips two.
    let mut sl: Vec<&str> = shank.lines().collect();
    sl.drain(6..13);
    let dup = sl[100];
    sl.insert(101, dup);
    sl.remove(300);
    sl.remove(300);
    let shank_mod = sl.join("\n");
    let (tp, sp) = (dir.path().join("t.txt"), dir.path().join("s.txt"));
    std::fs::write(&tp, &thigh).unwrap();
    std::fs::write(&sp, &shank_mod).unwrap();
    let out = dir.path().join("x.mcap");
    let so = Command::new(kneelog_bin())
        .args([
            "record",
            "import",
            "xsens",
            "--thigh",
            tp.to_str().unwrap(),
            "--shank",
        ])
        .args([sp.to_str().unwrap(), "-o", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        so.status.success(),
        "{}",
        String::from_utf8_lossy(&so.stderr)
    );
    let msg = String::from_utf8_lossy(&so.stderr);
    assert!(
        msg.contains("1 duplicate(s) dropped, 1 gap(s) (2 counter(s) missing)"),
        "{msg}"
    );
    let r = SessionReader::open(&out).unwrap();
    let imp = r.metadata_record("kneelog.import").unwrap().unwrap();
    assert_eq!(imp["shank.duplicates"], "1");
    assert_eq!(imp["shank.skipped_counters"], "2");
    assert_eq!(imp["shank.first_counter"], "479");
    assert_eq!(imp["thigh.first_counter"], "472");
    let shank_rows: u64 = imp["shank.rows"].parse().unwrap();
    assert_eq!(shank_rows, 2505 - 7 - 2);
    // Samples with the same counter have the same time on both segments.
    let thigh_t: BTreeSet<u64> = r
        .samples(&Filter::topics([topics::THIGH_ACCEL]))
        .unwrap()
        .map(|s| s.unwrap().t_ns())
        .collect();
    let shank_t: Vec<u64> = r
        .samples(&Filter::topics([topics::SHANK_ACCEL]))
        .unwrap()
        .map(|s| s.unwrap().t_ns())
        .collect();
    assert_eq!(shank_t[0], 4_790_000_000);
    let common = shank_t.iter().filter(|t| thigh_t.contains(t)).count() as u64;
    assert_eq!(imp["common_frames"], common.to_string());
    // No goniometer was given and none synthesised: there is none, and no claim of one.
    assert!(r.channel(topics::GONIOMETER).is_none());
}

#[test]
fn xsens_stray_counter_and_byte_order_mark_cost_one_row() {
    let dir = tempfile::tempdir().unwrap();
    let thigh = std::fs::read_to_string(xsens_file("MT_012005D6_009-001_00B4227C.txt")).unwrap();
    // A byte order mark, and one counter 526 ahead of its neighbours (data row 95: 00566).
    let edited = format!("\u{feff}{}", thigh.replacen("\n00566\t", "\n01092\t", 1));
    assert!(edited.contains("\n01092\t"));
    let tp = dir.path().join("t.txt");
    std::fs::write(&tp, edited).unwrap();
    let shank = xsens_file("MT_012005D6_009-001_00B4227D.txt");
    let out = dir.path().join("x.mcap");
    let so = Command::new(kneelog_bin())
        .args(["record", "import", "xsens", "--thigh", tp.to_str().unwrap()])
        .args([
            "--shank",
            shank.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let msg = String::from_utf8_lossy(&so.stderr);
    assert!(so.status.success(), "{msg}");
    assert!(
        msg.contains("thigh: 2473 rows, counters 472..2945, 0 duplicate(s) dropped, 1 gap(s) (1 counter(s) missing), 0 out-of-order dropped, 1 stray row(s) dropped"),
        "{msg}"
    );
    let r = SessionReader::open(&out).unwrap();
    let imp = r.metadata_record("kneelog.import").unwrap().unwrap();
    assert_eq!(imp["thigh.stray"], "1");
    assert_eq!(imp["thigh.non_monotonic"], "0");
    assert_eq!(imp["thigh.rows"], "2473");
}

#[test]
fn csv_v1_import_round_trips_values_and_names_bad_lines() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("s.csv");
    let mut text = String::from(
        "# subject: p07\n# side: left\n# gonio_cal: 0:100.5,90:10.25\n\
         t_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az,thigh_qw,thigh_qx,thigh_qy,thigh_qz,ref_knee_deg,event,theta_hy_deg\n",
    );
    for k in 0..50 {
        let t = k as f64 * 0.01;
        let ev = match k {
            0 => "begin:static_stand",
            20 => "end:static_stand",
            _ => "",
        };
        let q = if k % 10 == 3 {
            ",,,".to_string()
        } else {
            "1,0,0,0".to_string()
        };
        text.push_str(&format!(
            "{t},{},9.81,0.{k},-0.0,9.7,0.1,0.2,{q},{},{ev},\n",
            100.0 - k as f64,
            k as f64 * 0.5
        ));
    }
    std::fs::write(&csv, &text).unwrap();
    let out = dir.path().join("c.mcap");
    kneelog_ok(&[
        "record",
        "import",
        "csv",
        csv.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    let r = SessionReader::open(&out).unwrap();
    let s = r.metadata_record("kneelog.session").unwrap().unwrap();
    assert_eq!(
        (
            s["subject"].as_str(),
            s["side"].as_str(),
            s["source"].as_str()
        ),
        ("p07", "left", "csv")
    );
    assert_eq!(s["nominal_rate_hz"], "100.0");
    let cal = r
        .metadata_record("kneelog.goniometer_calibration")
        .unwrap()
        .unwrap();
    assert_eq!(
        (cal["delta_r1"].as_str(), cal["delta_r2"].as_str()),
        ("100.5", "10.25")
    );
    let all: Vec<Sample> = r
        .samples(&Filter::default())
        .unwrap()
        .map(|s| s.unwrap())
        .collect();
    let n = |t: &str| all.iter().filter(|s| s.topic() == t).count();
    assert_eq!(n(topics::GONIOMETER), 50);
    assert_eq!(
        n(topics::THIGH_ORIENTATION),
        45,
        "rows with empty quaternions have none"
    );
    assert_eq!(n(topics::REFERENCE_KNEE_ANGLE), 50);
    assert_eq!(n(topics::EVENTS), 2);
    assert!(all.contains(&Sample::Accel {
        segment: kneelog_mcap::Segment::Thigh,
        t_ns: 70_000_000,
        v: [9.81, 0.7, -0.0],
        sequence: 7
    }));
    assert!(all.contains(&Sample::Goniometer {
        t_ns: 490_000_000,
        delta_r: 51.0,
        sequence: 49
    }));

    // Errors name the problem and the line.
    let bad = |body: &str, needle: &str| {
        let p = dir.path().join("bad.csv");
        std::fs::write(&p, body).unwrap();
        let o = dir.path().join("bad.mcap");
        let so = Command::new(kneelog_bin())
            .args([
                "record",
                "import",
                "csv",
                p.to_str().unwrap(),
                "-o",
                o.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(!so.status.success());
        let e = String::from_utf8_lossy(&so.stderr);
        assert!(e.contains(needle), "expected {needle:?} in {e}");
        assert!(!o.exists(), "a failed import leaves no half file");
    };
    let head = "# gonio_cal: 0:1,90:2\nt_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az";
    bad(
        &format!("{head},foo,bar\n0,1,1,1,1,1,1,1,1,1\n"),
        "unknown columns: foo, bar",
    );
    bad(
        &format!("{head}\n0,1,1,1,1,1,1,1\n0.01,1,1,x,1,1,1,1\n"),
        "line 4",
    );
    bad(
        &format!("{head}\n0.02,1,1,1,1,1,1,1\n0.01,1,1,1,1,1,1,1\n"),
        "does not increase",
    );
    bad(
        "t_s,gonio_delta_r,thigh_ax,thigh_ay,thigh_az,shank_ax,shank_ay,shank_az\n0,1,1,1,1,1,1,1\n",
        "gonio_cal",
    );
    bad(
        "# gonio_cal: 0:1,90:2\nt_s,gonio_delta_r,thigh_ax,thigh_ay\n",
        "thigh_az",
    );
}

#[test]
fn csv_written_by_export_imports_back() {
    let dir = tempfile::tempdir().unwrap();
    let src = sim_session(dir.path(), 5);
    let csv = dir.path().join("s.csv");
    kneelog_ok(&["export", src.to_str().unwrap(), "-o", csv.to_str().unwrap()]);
    let out = dir.path().join("back.mcap");
    kneelog_ok(&[
        "record",
        "import",
        "csv",
        csv.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    let gonio = |p: &Path| -> Vec<(u64, f64)> {
        SessionReader::open(p)
            .unwrap()
            .samples(&Filter::topics([topics::GONIOMETER]))
            .unwrap()
            .map(|s| match s.unwrap() {
                Sample::Goniometer { t_ns, delta_r, .. } => (t_ns, delta_r),
                other => panic!("{other:?}"),
            })
            .collect()
    };
    let (a, b) = (gonio(&src), gonio(&out));
    assert_eq!(a.len(), b.len());
    // Export counts t_s from the session start (the earliest log time, as cat and trim do)
    // and writes that start as `# t0_ns`: the import puts every sample back at its own
    // absolute time.
    let start = SessionReader::open(&src)
        .unwrap()
        .messages(&Filter::default())
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .log_time_ns;
    assert!(start > 0, "a session start of 0 would not test the origin");
    for ((ta, ra), (tb, rb)) in a.iter().zip(&b) {
        assert!(ta.abs_diff(*tb) <= 1_000, "time {ta} came back as {tb}");
        assert!(
            (ra - rb).abs() <= 1e-9 * ra.abs().max(1.0),
            "dR {ra} came back as {rb}"
        );
    }
    let r = SessionReader::open(&out).unwrap();
    let s = r.metadata_record("kneelog.session").unwrap().unwrap();
    assert_eq!(s["source"], "csv");
    assert_eq!(s["synthetic_goniometer"], "false");
}

/// The sensbiotk FOX recordings (GPL v3, read from ../shared/data, never copied here).
fn sensbiotk_dir() -> Option<PathBuf> {
    let d = repo_root().join("../shared/data/sensbiotk-fox-imu");
    if d.is_dir() {
        Some(d)
    } else {
        println!(
            "skipped: {} is absent (the GPL v3 recordings are not in the repository; CI has them)",
            d.display()
        );
        None
    }
}

#[test]
fn sensbiotk_trial_imports_by_directory_or_files_and_bad_rows_name_line_and_column() {
    let Some(data) = sensbiotk_dir() else { return };
    let dir = tempfile::tempdir().unwrap();
    let by_dir = dir.path().join("d.mcap");
    let trial = data.join("tug/1");
    kneelog_ok(&[
        "record",
        "import",
        "sensbiotk",
        "--trial",
        trial.to_str().unwrap(),
        "--side",
        "left",
        "-o",
        by_dir.to_str().unwrap(),
    ]);
    let r = SessionReader::open(&by_dir).unwrap();
    let session = r.metadata_record("kneelog.session").unwrap().unwrap();
    assert_eq!(session["source"], "sensbiotk");
    assert_eq!(session["side"], "left");
    assert_eq!(session["nominal_rate_hz"], "200.0");
    let imp = r.metadata_record("kneelog.import").unwrap().unwrap();
    assert_eq!(imp["thigh.unit"], "IMU9");
    assert_eq!(imp["shank.unit"], "IMU5");
    assert!(r.channel(topics::GONIOMETER).is_none());
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    for s in r.samples(&Filter::default()).unwrap() {
        *counts.entry(s.unwrap().topic().to_string()).or_default() += 1;
    }
    let kept = |seg: &str| {
        let n = |k: &str| imp[&format!("{seg}.{k}")].parse::<u64>().unwrap();
        n("rows") - n("trimmed_start") - n("trimmed_end")
    };
    assert_eq!(counts[topics::THIGH_ACCEL], kept("thigh"));
    assert_eq!(counts[topics::THIGH_GYRO], kept("thigh"));
    assert_eq!(counts[topics::SHANK_ACCEL], kept("shank"));
    assert_eq!(counts[topics::SHANK_GYRO], kept("shank"));
    assert_eq!(counts.len(), 4, "{counts:?}");
    // The same two files named one by one: the same session but for the file names.
    let by_files = dir.path().join("f.mcap");
    let thigh = trial.join("1_IMU9_LEFT_THIGH.csv");
    let shank = trial.join("1_IMU5_LEFT_SHANK.csv");
    kneelog_ok(&[
        "record",
        "import",
        "sensbiotk",
        "--thigh",
        thigh.to_str().unwrap(),
        "--shank",
        shank.to_str().unwrap(),
        "--side",
        "left",
        "-o",
        by_files.to_str().unwrap(),
    ]);
    let same: Vec<_> = SessionReader::open(&by_files)
        .unwrap()
        .samples(&Filter::default())
        .unwrap()
        .map(|s| s.unwrap())
        .collect();
    let first: Vec<_> = r
        .samples(&Filter::default())
        .unwrap()
        .map(|s| s.unwrap())
        .collect();
    assert_eq!(same, first);
    // A NaN in data row 100 of the shank: the file, line and column are named.
    let text = std::fs::read_to_string(&shank).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let k = lines.iter().position(|l| l.starts_with("100\t")).unwrap();
    let mut cells: Vec<&str> = lines[k].split('\t').collect();
    cells[10] = "nan";
    lines[k] = cells.join("\t");
    let bad = dir.path().join("bad_SHANK.csv");
    std::fs::write(&bad, lines.join("\n")).unwrap();
    let out = dir.path().join("bad.mcap");
    let so = Command::new(kneelog_bin())
        .args([
            "record",
            "import",
            "sensbiotk",
            "--thigh",
            thigh.to_str().unwrap(),
        ])
        .args([
            "--shank",
            bad.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let msg = String::from_utf8_lossy(&so.stderr);
    assert!(!so.status.success(), "{msg}");
    assert!(
        msg.contains(&format!(
            "bad_SHANK.csv: line {}: column 11 (gy): `nan` is not a finite number",
            k + 1
        )),
        "{msg}"
    );
    assert!(!out.exists(), "no output after an error");
}

/// Peak resident memory of a running process, KiB (`VmHWM`).
fn vm_hwm_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// A hostile sender beside three good streams: valid-CRC packets whose sequence numbers
/// jump at random over 64 bits, 10 k device ids, NaN payloads, and malformed datagrams
/// (garbage, cut packets, bad CRCs). The recorder stays under 100 MB resident, ends
/// promptly on SIGTERM, and every good packet is in the file, bit for bit.
#[test]
fn a_hostile_sender_neither_stalls_nor_bloats_the_recorder() {
    use kneelog_ingest::protocol::{Packet, Payload};
    use kneelog_mcap::Segment;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec.mcap");
    let (mut child, addr) = recorder_into(&out, &[], Stdio::null());
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut buf = Vec::new();
    let send = |p: &Packet, buf: &mut Vec<u8>| {
        buf.clear();
        p.encode(buf);
        sock.send_to(buf, addr).unwrap();
    };
    const T0: u64 = 1_000_000_000;
    const N: u64 = 1_000;
    // Hostile numbers live far above the good streams' 0..N.
    const HOSTILE: u64 = 1 << 40;
    let good = |dev: u32, seq: u64| -> Packet {
        let x = seq as f64 * 0.01;
        Packet {
            device_id: dev,
            clock_domain: 0,
            sequence: seq,
            device_time_ns: T0 + seq * 10_000_000,
            payload: match dev {
                1 => Payload::Goniometer { delta_r: x.sin() },
                _ => Payload::Imu {
                    segment: if dev == 2 {
                        Segment::Thigh
                    } else {
                        Segment::Shank
                    },
                    accel: Some([9.81, x.cos(), -1.0 - x]),
                    gyro: None,
                    orientation: None,
                },
            },
        }
    };
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let mut peak = 0u64;
    let t_burst = Instant::now();
    for seq in 0..N {
        for dev in 1..=3u32 {
            send(&good(dev, seq), &mut buf);
        }
        if seq < 50 {
            continue; // the good devices announce themselves first
        }
        for k in 0..40u64 {
            let mut p = good(1 + (k % 3) as u32, seq);
            match k % 4 {
                // Random 64-bit sequence jumps on devices of their own.
                0 => {
                    p.device_id = 10 + (k % 8) as u32;
                    p.sequence = next() | HOSTILE;
                }
                // Ten thousand device ids over the burst.
                1 => {
                    p.device_id = 1_000 + ((seq * 10 + k / 4) % 10_000) as u32;
                    p.sequence = HOSTILE + seq;
                }
                // NaN payloads.
                2 => {
                    p.device_id = 20 + (k % 3) as u32;
                    p.sequence = HOSTILE + seq * 10 + k;
                    p.payload = match p.payload {
                        Payload::Goniometer { .. } => Payload::Goniometer { delta_r: f64::NAN },
                        Payload::Imu { segment, .. } => Payload::Imu {
                            segment,
                            accel: Some([f64::NAN, f64::INFINITY, 1.0]),
                            gyro: None,
                            orientation: None,
                        },
                        other => other,
                    };
                }
                // Malformed: garbage, a cut packet, a bad CRC.
                _ => {
                    buf.clear();
                    match seq % 3 {
                        0 => buf.extend((0..(next() % 120)).map(|_| next() as u8)),
                        1 => {
                            p.encode(&mut buf);
                            buf.truncate(buf.len() / 2);
                        }
                        _ => {
                            p.encode(&mut buf);
                            let n = buf.len();
                            buf[n - 1] ^= 0xFF;
                        }
                    }
                    sock.send_to(&buf, addr).unwrap();
                    continue;
                }
            }
            send(&p, &mut buf);
        }
        // Paced (about 20 k datagrams/s) so that no good packet is lost to a full receive
        // queue: what is under test is the recorder's work per hostile packet.
        std::thread::sleep(Duration::from_millis(2));
        if seq % 10 == 0 {
            peak = peak.max(vm_hwm_kib(child.id()).unwrap_or(0));
        }
    }
    let burst = t_burst.elapsed();
    std::thread::sleep(Duration::from_millis(500));
    peak = peak.max(vm_hwm_kib(child.id()).unwrap_or(0));
    let t_term = Instant::now();
    signal(&child, "-TERM");
    let st = wait_bounded(&mut child, Duration::from_secs(5));
    let stop = t_term.elapsed();
    eprintln!(
        "hostile burst of {:.2} s ({} datagrams): recorder peak {peak} KiB resident, exit {stop:?} after SIGTERM",
        burst.as_secs_f64(),
        N * 3 + (N - 50) * 40
    );
    assert!(st.success(), "{st}");
    assert!(peak > 0 && peak < 100 << 10, "peak {peak} KiB");
    // Every good packet, bit for bit, on its topic.
    let r = SessionReader::open(&out).unwrap();
    let mut got: BTreeMap<&str, Vec<(u64, String)>> = BTreeMap::new();
    for s in r.samples(&Filter::default()).unwrap() {
        match s.unwrap() {
            Sample::Goniometer {
                sequence, delta_r, ..
            } if sequence < HOSTILE => got
                .entry("gonio")
                .or_default()
                .push((sequence, format!("{delta_r:?}"))),
            Sample::Accel {
                segment,
                sequence,
                v,
                ..
            } if sequence < HOSTILE => got
                .entry(if segment == Segment::Thigh {
                    "thigh"
                } else {
                    "shank"
                })
                .or_default()
                .push((sequence, format!("{v:?}"))),
            _ => {}
        }
    }
    for (name, dev) in [("gonio", 1u32), ("thigh", 2), ("shank", 3)] {
        let want: Vec<(u64, String)> = (0..N)
            .map(|s| match good(dev, s).payload {
                Payload::Goniometer { delta_r } => (s, format!("{delta_r:?}")),
                Payload::Imu { accel, .. } => (s, format!("{:?}", accel.unwrap())),
                Payload::Event { label, .. } => (s, label),
            })
            .collect();
        let have = got.remove(name).unwrap_or_default();
        assert!(
            have == want,
            "{name}: {} of {N} good samples, first difference {:?}",
            have.len(),
            have.iter().zip(&want).find(|(a, b)| a != b)
        );
    }
}
