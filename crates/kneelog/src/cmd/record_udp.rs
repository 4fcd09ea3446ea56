//! `kneelog record udp`: record live devices speaking the datagram protocol of
//! docs/protocol.md into a session file. Ctrl-C or SIGTERM finishes the file properly.
//! Operator marks come from standard input (`record_marks`).

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use kneelog_ingest::recorder::{Recorder, RecorderOptions};
use kneelog_ingest::udp::{self, LoopOptions};
use kneelog_mcap::{SessionWriter, WriterOptions, meta};

/// Arguments of `kneelog record udp`.
#[derive(Debug, clap::Args)]
#[command(after_help = kneelog_ingest::marks::KEY_HELP)]
pub struct Args {
    /// Address to listen on; loopback unless another address is given explicitly.
    #[arg(long, default_value = "127.0.0.1:7447")]
    pub bind: SocketAddr,
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Live view while recording (`--view`, `--view-save`, `--view-connect`).
    #[command(flatten)]
    pub live: super::shared::LiveViewArgs,
    /// How the file is written.
    #[command(flatten)]
    pub write: super::shared::WriteArgs,
    /// Subject identifier written into `kneelog.session`.
    #[arg(long, default_value = "unknown")]
    pub subject: String,
    /// Instrumented side, `left` or `right`.
    #[arg(long, default_value = "right", value_parser = ["left", "right"])]
    pub side: String,
    /// Protocol name written into `kneelog.session`.
    #[arg(long, default_value = "live")]
    pub protocol: String,
    /// Nominal sampling rate of the devices, Hz.
    #[arg(long, default_value_t = 100.0)]
    pub rate_hz: f64,
    /// Goniometer two-point calibration, `0:<dR at 0 deg>,90:<dR at 90 deg>`.
    #[arg(long, value_parser = kneelog_ingest::parse_gonio_cal)]
    pub gonio_cal: Option<(f64, f64, f64, f64)>,
    /// How long a packet waits for a missing earlier one, ms.
    #[arg(long, default_value_t = 200)]
    pub reorder_ms: u64,
    /// UDP receive buffer to ask the kernel for, bytes.
    #[arg(long, default_value_t = 8 << 20)]
    pub recv_buffer: usize,
    /// Stop after this long (e.g. `90s`, `2h`).
    #[arg(long, value_parser = super::shared::parse_duration_s)]
    pub duration: Option<f64>,
    /// Stop once nothing has arrived for this long, after the first packet (e.g. `3s`).
    #[arg(long, value_parser = super::shared::parse_duration_s)]
    pub idle_stop: Option<f64>,
    /// Replace an existing output file (by default an existing recording is never
    /// overwritten: it may be the one a crash left, which `kneelog recover` can save).
    #[arg(long)]
    pub overwrite: bool,
    /// Do not read operator marks from standard input (keys at a terminal, else lines; see
    /// below).
    #[arg(long)]
    pub no_marks: bool,
    /// Print what was recorded as one JSON object on stdout at the end.
    #[arg(long)]
    pub json: bool,
}

/// The `kneelog.session` record of a UDP recording.
fn session_record(a: &Args) -> BTreeMap<String, String> {
    let mut session = BTreeMap::new();
    session.insert(meta::session::SUBJECT.to_string(), a.subject.clone());
    session.insert(meta::session::SIDE.to_string(), a.side.clone());
    session.insert(meta::session::PROTOCOL.to_string(), a.protocol.clone());
    session.insert(
        meta::session::NOMINAL_RATE_HZ.to_string(),
        format!("{:?}", a.rate_hz),
    );
    session.insert(meta::session::SOURCE.to_string(), "udp".to_string());
    session.insert(
        meta::session::SYNTHETIC_GONIOMETER.to_string(),
        "false".to_string(),
    );
    session
}

/// One status line of a running recording.
fn progress_line(s: &udp::Status, out_path: &std::path::Path) -> String {
    let size = std::fs::metadata(out_path).map(|m| m.len()).unwrap_or(0);
    // Overrun counters only when the recorder was overrun.
    let overrun = [
        ("device-limit", s.counts.device_limit_dropped),
        ("overflow", s.counts.receive_overflow),
        ("forced", s.counts.forced_early),
    ]
    .iter()
    .filter(|(_, n)| *n > 0)
    .map(|(k, n)| format!("  {k} {n}"))
    .collect::<String>();
    format!(
        "{:>7.1} s  {:>7.0} pkt/s  {:>7.0} samples/s  missing {}  dup {}  late {}  malformed {}  foreign {}  buffered {}{overrun}  file {:.2} MB",
        s.elapsed.as_secs_f64(),
        s.datagram_rate,
        s.sample_rate,
        s.counts.missing(),
        s.counts.duplicates(),
        s.counts.late(),
        s.counts.malformed,
        s.counts.foreign,
        s.buffered,
        size as f64 / 1e6
    )
}

/// What a finished recording wrote and how its clocks were mapped.
fn print_summary(output: &std::path::Path, report: &kneelog_ingest::recorder::RecordReport) {
    eprintln!(
        "kneelog: wrote {} ({} samples; {})",
        output.display(),
        report.counts.samples_written,
        report.counts.summary_line()
    );
    for c in &report.clocks {
        eprintln!(
            "  clock domain {}{}: offset {:.3} ms, drift {:.2} ppm ({} packets)",
            c.domain,
            if Some(c.domain) == report.master_domain {
                " (master)"
            } else {
                ""
            },
            c.offset_ns * 1e-6,
            c.drift_ppm,
            c.points
        );
    }
}

/// The `--json` object of a finished recording: the counters of the summary line, per
/// device and per clock domain.
fn summary_json(
    output: &std::path::Path,
    r: &kneelog_ingest::recorder::RecordReport,
) -> serde_json::Value {
    let c = &r.counts;
    let devices: serde_json::Map<String, serde_json::Value> = c
        .devices
        .iter()
        .map(|(id, d)| {
            let v = serde_json::json!({
                "kind": d.kind,
                "clock_domain": d.clock_domain,
                "received": d.received,
                "written": d.written,
                "duplicates": d.duplicates,
                "late": d.late,
                "gaps": d.gaps,
                "missing": d.missing,
                "restarts": d.restarts,
                "non_finite": d.non_finite,
                "conflicting": d.conflicting,
            });
            (id.to_string(), v)
        })
        .collect();
    let clocks: Vec<serde_json::Value> = r
        .clocks
        .iter()
        .map(|k| {
            serde_json::json!({
                "domain": k.domain,
                "master": Some(k.domain) == r.master_domain,
                "offset_ns": k.offset_ns,
                "drift_ppm": k.drift_ppm,
                "points": k.points,
            })
        })
        .collect();
    serde_json::json!({
        "output": output.display().to_string(),
        "samples": c.samples_written,
        "messages": r.write.messages,
        "datagrams": c.datagrams,
        "foreign": c.foreign,
        "malformed": c.malformed,
        "missing": c.missing(),
        "duplicates": c.duplicates(),
        "late": c.late(),
        "gaps": c.devices.values().map(|d| d.gaps).sum::<u64>(),
        "device_limit_dropped": c.device_limit_dropped,
        "receive_overflow": c.receive_overflow,
        "forced_early": c.forced_early,
        "devices": devices,
        "clocks": clocks,
    })
}

/// Runs `kneelog record udp`.
pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    if !(a.rate_hz.is_finite() && a.rate_hz > 0.0) {
        anyhow::bail!("--rate-hz must be a positive number");
    }
    // The recorder writes straight into its output (a crash leaves a recoverable file):
    // standard output cannot be that file, and it must not start over an earlier recording.
    if kneelog_pipeline::output::is_stdout(&a.output) {
        return Err(crate::exit::coded(
            crate::exit::USAGE,
            "record udp writes straight into its output so that a crash leaves a file \
             `kneelog recover` can save: `-o -` (standard output) cannot be that file; name one",
        ));
    }
    kneelog_pipeline::output::refuse_existing(
        &a.output,
        a.overwrite,
        "it may be a recording a crash left (`kneelog recover` saves what it holds)",
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C / SIGTERM handler")?;
    }
    let (socket, granted) =
        udp::bind(a.bind, a.recv_buffer).with_context(|| format!("binding {}", a.bind))?;
    let local = socket.local_addr()?;
    let session = session_record(&a);
    // The viewer is opened (a missing one reported) before the file is created; it gets
    // the records the recorder writes first.
    let mut live_meta = vec![(meta::SESSION.to_string(), session.clone())];
    if let Some((t1, r1, t2, r2)) = a.gonio_cal {
        live_meta.push((
            meta::GONIOMETER_CALIBRATION.to_string(),
            kneelog_ingest::calibration_fields(t1, r1, t2, r2),
        ));
    }
    let live =
        super::viewer::open_live(&a.live, &a.output, &live_meta)?.map(|v| Arc::new(Mutex::new(v)));
    let writer = SessionWriter::create(&a.output, a.write.apply(WriterOptions::live()))
        .with_context(|| format!("creating {}", a.output.display()))?;
    let opts = RecorderOptions {
        reorder_window_ns: a.reorder_ms * 1_000_000,
        session,
        gonio_calibration: a.gonio_cal,
        ..RecorderOptions::default()
    };
    let mut recorder = Recorder::new(writer, opts)?;
    if let Some(v) = &live {
        let v = Arc::clone(v);
        // Samples reach the view after the reorder buffer, in file order.
        recorder.set_tap(Box::new(move |s: &kneelog_mcap::Sample| {
            if let Ok(mut v) = v.lock() {
                v.push(s);
            }
        }));
    }
    // Restores the terminal when dropped, whichever way this function returns.
    let _terminal = (!a.no_marks).then(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        recorder.set_marks(rx);
        super::record_marks::start(tx)
    });
    // Tests and scripts read this line to learn the port when binding port 0.
    eprintln!(
        "kneelog: recording on {local} (receive buffer {granted} bytes) into {}",
        a.output.display()
    );
    let loop_opts = LoopOptions {
        duration: a.duration.map(Duration::from_secs_f64),
        idle_stop: a.idle_stop.map(Duration::from_secs_f64),
        ..LoopOptions::default()
    };
    let tty = std::io::stderr().is_terminal();
    let out_path = a.output.clone();
    let quiet = crate::ui::quiet();
    let live_tick = live.clone();
    let report = udp::record(socket, recorder, &stop, &loop_opts, |s| {
        // Also on wall-clock time, so a quiet spell does not hold the last rows back.
        if let Some(v) = &live_tick
            && let Ok(mut v) = v.lock()
        {
            v.flush();
        }
        if quiet {
            return;
        }
        let line = progress_line(s, &out_path);
        if tty {
            eprint!("\r{line}\x1b[K");
        } else {
            eprintln!("{line}");
        }
    })?;
    if tty && !quiet {
        eprintln!();
    }
    // The recorder (and its tap) is gone once `record` returns: the view is ours again.
    drop(live_tick);
    if let Some(v) = live {
        match Arc::try_unwrap(v).map(Mutex::into_inner) {
            Ok(Ok(v)) => super::viewer::finish_live(v),
            _ => eprintln!("kneelog: live view: could not be finished (still shared)"),
        }
    }
    print_summary(&a.output, &report);
    if a.json {
        crate::ui::out_line(&summary_json(&a.output, &report).to_string())?;
    }
    Ok(ExitCode::SUCCESS)
}
