//! `kneelog replay`: send a session over UDP as its devices would (docs/protocol.md): the
//! protocol's reference sender and the load generator of the recorder's tests. The
//! session's `/events` go as event packets at their times.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use kneelog_ingest::udp::{ClockSkew, FaultPlan, ReplayOptions, replay};

/// Arguments of `kneelog replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Session file to send.
    pub file: PathBuf,
    /// Recorder address, e.g. 127.0.0.1:7447.
    #[arg(long)]
    pub to: SocketAddr,
    /// Speed over real time (`--speed 10`); 0 sends as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Probability of dropping a packet (fault injection).
    #[arg(long, default_value_t = 0.0)]
    pub drop: f64,
    /// Probability of sending a packet twice.
    #[arg(long, default_value_t = 0.0)]
    pub duplicate: f64,
    /// Probability of holding a packet back behind the next `--reorder-depth` ones.
    #[arg(long, default_value_t = 0.0)]
    pub reorder: f64,
    /// How many packets overtake a reordered one.
    #[arg(long, default_value_t = 3)]
    pub reorder_depth: usize,
    /// Probability of flipping one bit of a packet (the CRC catches it).
    #[arg(long, default_value_t = 0.0)]
    pub corrupt: f64,
    /// Probability of sending a foreign datagram before a packet.
    #[arg(long, default_value_t = 0.0)]
    pub foreign: f64,
    /// Seed of the fault generator.
    #[arg(long, default_value_t = 1)]
    pub fault_seed: u64,
    /// Put the IMUs in their own clock domain, offset from the goniometer's by this, ms.
    #[arg(long)]
    pub imu_clock_offset_ms: Option<f64>,
    /// ... and running this much fast, ppm.
    #[arg(long, default_value_t = 0.0)]
    pub imu_clock_drift_ppm: f64,
}

/// Runs `kneelog replay`.
pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    for (n, p) in [
        ("--drop", a.drop),
        ("--duplicate", a.duplicate),
        ("--reorder", a.reorder),
        ("--corrupt", a.corrupt),
        ("--foreign", a.foreign),
    ] {
        if !(0.0..=1.0).contains(&p) {
            anyhow::bail!("{n} must be a probability in [0, 1], got {p}");
        }
    }
    if !(a.speed.is_finite() && a.speed >= 0.0) {
        anyhow::bail!("--speed must be >= 0 (0: as fast as possible)");
    }
    let mut opts = ReplayOptions {
        speed: (a.speed > 0.0).then_some(a.speed),
        faults: FaultPlan {
            seed: a.fault_seed,
            drop: a.drop,
            duplicate: a.duplicate,
            reorder: a.reorder,
            reorder_depth: a.reorder_depth,
            corrupt: a.corrupt,
            foreign: a.foreign,
        },
        ..ReplayOptions::default()
    };
    if let Some(off) = a.imu_clock_offset_ms {
        opts.ids.imu_domain = 1;
        opts.skew = Some(ClockSkew {
            offset_ns: (off * 1e6).round() as i64,
            drift_ppm: a.imu_clock_drift_ppm,
        });
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let r = replay(&a.file, a.to, &opts, Some(&stop))
        .with_context(|| format!("replaying {}", a.file.display()))?;
    if r.summaries_skipped > 0 {
        crate::ui::say!(
            "kneelog: {} ingest_summary event(s) of the earlier recording not sent (the receiving recorder writes its own)",
            r.summaries_skipped
        );
    }
    if r.events_cut > 0 {
        eprintln!(
            "kneelog: {} event(s) had a label and detail longer than {} bytes: sent cut at a character boundary",
            r.events_cut,
            kneelog_ingest::protocol::MAX_EVENT_TEXT
        );
    }
    eprintln!(
        "kneelog: sent {} packets ({} events, {} datagrams) of {:.1} s in {:.2} s ({:.0} packets/s); faults: {} dropped, {} duplicated, {} reordered, {} corrupted, {} foreign",
        r.packets,
        r.events,
        r.datagrams_sent,
        r.session_s,
        r.wall_s,
        r.packets as f64 / r.wall_s.max(1e-9),
        r.dropped.len(),
        r.duplicated.len(),
        r.reordered,
        r.corrupted.len(),
        r.foreign
    );
    Ok(ExitCode::SUCCESS)
}
