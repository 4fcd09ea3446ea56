//! `kneelog record ...`: the ways a session comes into being.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use kneelog_mcap::{SampleExt, SessionWriter, WriterOptions};
use kneelog_sim::{Protocol, SimConfig, Simulator};

use super::shared::{LiveViewArgs, WriteArgs, parse_duration_s};
use crate::progress;

/// Sources a session can be recorded from.
#[derive(Debug, clap::Subcommand)]
pub enum RecordCommand {
    /// Simulate a subject wearing the knee band (no hardware needed).
    Sim(SimCommand),
    /// Record live devices over UDP (docs/protocol.md).
    Udp(super::record_udp::Args),
    /// Import files that existing hardware produces.
    #[command(subcommand)]
    Import(super::import::ImportCommand),
}

/// Arguments of `kneelog record sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Protocol to perform: `tognetti2015` (the paper's trials), `daily` (hours of daily
    /// life), `tug` (Timed Up and Go, starting seated) or `sport` (drop landings, cutting,
    /// jumps, running).
    #[arg(long, default_value = "tognetti2015")]
    pub protocol: String,
    /// Default subject, 1 to 5 (body, mounting and goniometer differ per subject).
    #[arg(long, default_value_t = 1)]
    pub subject: u32,
    /// Random seed; defaults to the subject's own seed. Same seed, same bytes.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Session length, e.g. `90s`, `10m`, `24h` (defaults: the whole tognetti2015 protocol,
    /// one hour of `daily`).
    #[arg(long, value_parser = parse_duration_s)]
    pub duration: Option<f64>,
    /// Make one accelerometer slip in its pocket: `SEGMENT:RX,RY,RZ@SECONDS`, e.g.
    /// `thigh:0,12,9@600` (a rotation vector in degrees, segment frame, at SECONDS; for
    /// testing the slip watch of `kneelog fuse`, docs/simulator.md).
    #[arg(long, value_parser = parse_slip)]
    pub slip: Option<Slip>,
    /// Where the IMUs sit: `band` (the knee band's pockets, 5-8 cm from the joint line) or
    /// `mid-segment` (strapped 15-25 cm from it).
    #[arg(long, default_value = "band", value_parser = ["band", "mid-segment"])]
    pub placement: String,
    /// No calibration: no static-stand or calibration-flexion marks and no flexions (an
    /// unmarked quiet stand opens the session instead).
    #[arg(long)]
    pub no_calibration: bool,
    /// IMU error model: `basic` (white noise, turn-on biases, accelerometer scale) or
    /// `typical` (adds axis misalignment, gyro scale error, g-sensitivity and bias drift);
    /// both clip at +-16 g and +-2000 deg/s (docs/simulator.md).
    #[arg(long, default_value = "basic", value_parser = ["basic", "typical"])]
    pub imu_errors: String,
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// How the file is written.
    #[command(flatten)]
    pub write: WriteArgs,
}

/// A simulated sensor slip (`--slip`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slip {
    /// Which accelerometer slips.
    pub segment: kneelog_sim::Segment,
    /// Rotation vector in the segment frame, degrees.
    pub rotation_deg: [f64; 3],
    /// When, seconds from the start.
    pub at_s: f64,
}

/// Parses `SEGMENT:RX,RY,RZ@SECONDS`.
pub fn parse_slip(s: &str) -> Result<Slip, String> {
    let bad = || format!("`{s}`: expected SEGMENT:RX,RY,RZ@SECONDS, e.g. thigh:0,12,9@600");
    let (seg, rest) = s.split_once(':').ok_or_else(bad)?;
    let (rot, at) = rest.split_once('@').ok_or_else(bad)?;
    let segment = match seg.trim() {
        "thigh" => kneelog_sim::Segment::Thigh,
        "shank" => kneelog_sim::Segment::Shank,
        other => return Err(format!("`{other}`: the segment is `thigh` or `shank`")),
    };
    let v: Vec<f64> = rot
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    let [rx, ry, rz] = v[..] else {
        return Err(bad());
    };
    let at_s: f64 = at.trim().parse().map_err(|_| bad())?;
    if ![rx, ry, rz, at_s].iter().all(|x| x.is_finite()) || at_s < 0.0 {
        return Err(bad());
    }
    Ok(Slip {
        segment,
        rotation_deg: [rx, ry, rz],
        at_s,
    })
}

/// `kneelog record sim` as typed: the simulation, the live view and its pacing.
#[derive(Debug, clap::Args)]
pub struct SimCommand {
    /// What to simulate and where to write it.
    #[command(flatten)]
    pub sim: SimArgs,
    /// Where to show it while recording.
    #[command(flatten)]
    pub live: LiveViewArgs,
    /// Pace the simulation at wall-clock speed (for watching it live; the file is the same).
    #[arg(long)]
    pub realtime: bool,
    /// Print what was written as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Runs `kneelog record ...`.
pub fn run(cmd: RecordCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        RecordCommand::Sim(c) => {
            super::shared::refuse_json_to_dash(c.json, &c.sim.output)?;
            let stats = record_sim_live(&c, true)?;
            if c.json {
                println!(
                    "{}",
                    serde_json::json!({
                        "output": c.sim.output.display().to_string(),
                        "messages": stats.0,
                        "duration_s": stats.1,
                    })
                );
            }
            crate::ui::say!(
                "wrote {} ({} messages, {:.1} s of data)",
                c.sim.output.display(),
                stats.0,
                stats.1
            );
            Ok(ExitCode::SUCCESS)
        }
        RecordCommand::Udp(a) => super::record_udp::run(a),
        RecordCommand::Import(c) => super::import::run(c),
    }
}

/// Simulates one session into `a.output`; returns (messages written, seconds simulated).
pub fn record_sim(a: &SimArgs, show_progress: bool) -> anyhow::Result<(u64, f64)> {
    simulate(a, show_progress, None, false)
}

/// `record sim` with its live view and pacing.
fn record_sim_live(c: &SimCommand, show_progress: bool) -> anyhow::Result<(u64, f64)> {
    // The progress bar would only fight the viewer's output when paced.
    simulate(
        &c.sim,
        show_progress && !c.realtime,
        Some(&c.live),
        c.realtime,
    )
}

fn simulate(
    a: &SimArgs,
    show_progress: bool,
    live_args: Option<&LiveViewArgs>,
    realtime: bool,
) -> anyhow::Result<(u64, f64)> {
    let protocol: Protocol = a
        .protocol
        .parse()
        .map_err(|e| anyhow::anyhow!("--protocol: {e}"))?;
    let cfg = SimConfig {
        protocol,
        subject: a.subject,
        seed: a.seed,
        duration_s: a.duration,
        placement: a
            .placement
            .parse()
            .map_err(|e| anyhow::anyhow!("--placement: {e}"))?,
        calibration: !a.no_calibration,
        imu_errors: a
            .imu_errors
            .parse()
            .map_err(|e| anyhow::anyhow!("--imu-errors: {e}"))?,
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(cfg).context("configuring the simulator")?;
    if let Some(sl) = a.slip {
        sim = sim
            .with_sensor_slip(sl.segment, sl.at_s, sl.rotation_deg)
            .context("--slip")?;
    }
    let total_s = sim.duration_s();
    // The viewer is opened (a missing one reported) before the file is created.
    let mut live = match live_args {
        Some(l) => super::viewer::open_live(l, &a.output, &sim.metadata())?,
        None => None,
    };
    let staged = kneelog_pipeline::output::Staged::new(&a.output, &[])?;
    let mut w = SessionWriter::create(staged.path(), a.write.apply(WriterOptions::recording()))
        .with_context(|| format!("creating {}", a.output.display()))?;
    for (name, fields) in sim.metadata() {
        w.write_metadata(&name, &fields)?;
    }
    let bar = progress::bar(
        show_progress && total_s > 600.0,
        (total_s * 1000.0) as u64,
        "simulating",
    );
    let mut count = 0u64;
    let mut last_ms = 0u64;
    let mut t0: Option<u64> = None;
    let wall = std::time::Instant::now();
    let mut first_ns: Option<u64> = None;
    for rec in sim {
        if realtime {
            let start = *first_ns.get_or_insert(rec.t_ns());
            let due = Duration::from_nanos(rec.t_ns().saturating_sub(start));
            // Sleep only when ahead by a few ms: one sleep per sample would cost more than
            // the simulation itself.
            if let Some(ahead) = due.checked_sub(wall.elapsed())
                && ahead > Duration::from_millis(5)
            {
                std::thread::sleep(ahead);
            }
        }
        rec.write_to(&mut w)?;
        if let Some(v) = live.as_mut() {
            v.push(&rec);
        }
        count += 1;
        if count.is_multiple_of(4096) {
            let t = rec.t_ns();
            let start = *t0.get_or_insert(t);
            let ms = (t - start) / 1_000_000;
            if ms > last_ms {
                bar.set_position(ms);
                last_ms = ms;
            }
        }
    }
    bar.finish_and_clear();
    w.finish().context("finishing the MCAP file")?;
    staged.commit()?;
    if let Some(v) = live {
        super::viewer::finish_live(v);
    }
    Ok((count, total_s))
}

#[cfg(test)]
mod tests {
    use super::super::shared::parse_duration_s;

    #[test]
    fn durations_parse_with_units_and_reject_nonsense() {
        assert_eq!(parse_duration_s("90"), Ok(90.0));
        assert_eq!(parse_duration_s("90s"), Ok(90.0));
        assert_eq!(parse_duration_s("10m"), Ok(600.0));
        assert_eq!(parse_duration_s("24h"), Ok(86400.0));
        assert!(parse_duration_s("-3s").is_err());
        assert!(parse_duration_s("abc").is_err());
        assert!(parse_duration_s("0").is_err());
    }
}
