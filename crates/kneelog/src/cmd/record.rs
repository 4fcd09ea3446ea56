//! `kneelog record ...`: the ways a session comes into being.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use kneelog_mcap::{SessionWriter, WriterOptions, topics};
use kneelog_schema as schema;
use kneelog_sim::{Protocol, Record, SimConfig, Simulator};

use crate::progress;

/// Sources a session can be recorded from.
#[derive(Debug, clap::Subcommand)]
pub enum RecordCommand {
    /// Simulate a subject wearing the knee band (no hardware needed).
    Sim(SimArgs),
    /// Record live devices over UDP (docs/protocol.md).
    Udp(super::record_udp::Args),
    /// Import files that existing hardware produces.
    #[command(subcommand)]
    Import(super::import::ImportCommand),
}

/// Arguments of `kneelog record sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Protocol to perform: `tognetti2015` (the paper's trials) or `daily` (hours of daily life).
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
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Runs `kneelog record ...`.
pub fn run(cmd: RecordCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        RecordCommand::Sim(a) => {
            let stats = record_sim(&a, true)?;
            eprintln!(
                "wrote {} ({} messages, {:.1} s of data)",
                a.output.display(),
                stats.0,
                stats.1
            );
            Ok(ExitCode::SUCCESS)
        }
        RecordCommand::Udp(a) => super::record_udp::run(a),
        RecordCommand::Import(c) => super::import::run(c),
    }
}

/// Parses `90`, `90s`, `10m`, `1.5h` into seconds.
pub fn parse_duration_s(s: &str) -> Result<f64, String> {
    let s = s.trim();
    let (num, mult) = match s.chars().last() {
        Some('s') => (&s[..s.len() - 1], 1.0),
        Some('m') => (&s[..s.len() - 1], 60.0),
        Some('h') => (&s[..s.len() - 1], 3600.0),
        Some('d') => (&s[..s.len() - 1], 86400.0),
        _ => (s, 1.0),
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a duration (examples: 90s, 10m, 24h)"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("duration must be positive, got `{s}`"));
    }
    Ok(v * mult)
}

/// Simulates one session into `a.output`; returns (messages written, seconds simulated).
pub fn record_sim(a: &SimArgs, show_progress: bool) -> anyhow::Result<(u64, f64)> {
    let protocol: Protocol = a
        .protocol
        .parse()
        .map_err(|e| anyhow::anyhow!("--protocol: {e}"))?;
    let cfg = SimConfig {
        protocol,
        subject: a.subject,
        seed: a.seed,
        duration_s: a.duration,
        ..SimConfig::default()
    };
    let sim = Simulator::new(cfg).context("configuring the simulator")?;
    let total_s = sim.duration_s();
    let mut w = SessionWriter::create(&a.output, WriterOptions::default())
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
    for rec in sim {
        write_record(&mut w, &rec)?;
        count += 1;
        if count.is_multiple_of(4096) {
            let t = record_time(&rec);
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
    Ok((count, total_s))
}

fn record_time(r: &Record) -> u64 {
    match r {
        Record::Goniometer { t_ns, .. }
        | Record::Accel { t_ns, .. }
        | Record::Gyro { t_ns, .. }
        | Record::Orientation { t_ns, .. }
        | Record::Truth { t_ns, .. }
        | Record::Event { t_ns, .. } => *t_ns,
    }
}

fn vec3(v: &[f64; 3]) -> (f64, f64, f64) {
    (v[0], v[1], v[2])
}

/// Maps one simulator record onto its channel (the simulator knows nothing of MCAP).
fn write_record<W: std::io::Write + std::io::Seek>(
    w: &mut SessionWriter<W>,
    rec: &Record,
) -> anyhow::Result<()> {
    use kneelog_sim::Segment;
    let ts = |t: u64| Some(schema::timestamp_from_ns(t));
    match rec {
        Record::Goniometer {
            t_ns,
            delta_r,
            sequence,
        } => w.write(
            topics::GONIOMETER,
            *t_ns,
            &schema::GoniometerSample {
                timestamp: ts(*t_ns),
                delta_r: *delta_r,
                r_a: None,
                r_b: None,
                sequence: *sequence,
            },
        )?,
        Record::Accel {
            segment,
            t_ns,
            v,
            sequence,
        } => {
            let topic = match segment {
                Segment::Thigh => topics::THIGH_ACCEL,
                Segment::Shank => topics::SHANK_ACCEL,
            };
            let (x, y, z) = vec3(v);
            w.write(
                topic,
                *t_ns,
                &schema::Acceleration {
                    timestamp: ts(*t_ns),
                    x,
                    y,
                    z,
                    sequence: *sequence,
                },
            )?
        }
        Record::Gyro {
            segment,
            t_ns,
            v,
            sequence,
        } => {
            let topic = match segment {
                Segment::Thigh => topics::THIGH_GYRO,
                Segment::Shank => topics::SHANK_GYRO,
            };
            let (x, y, z) = vec3(v);
            w.write(
                topic,
                *t_ns,
                &schema::AngularVelocity {
                    timestamp: ts(*t_ns),
                    x,
                    y,
                    z,
                    sequence: *sequence,
                },
            )?
        }
        Record::Orientation { segment, t_ns, q } => {
            let (topic, child) = match segment {
                Segment::Thigh => (topics::THIGH_ORIENTATION, "thigh_imu"),
                Segment::Shank => (topics::SHANK_ORIENTATION, "shank_imu"),
            };
            w.write(
                topic,
                *t_ns,
                &schema::FrameTransform {
                    timestamp: ts(*t_ns),
                    parent_frame_id: "world".into(),
                    child_frame_id: child.into(),
                    translation: Some(schema::Vector3::default()),
                    rotation: Some(schema::Quaternion {
                        w: q[0],
                        x: q[1],
                        y: q[2],
                        z: q[3],
                    }),
                },
            )?
        }
        Record::Truth { t_ns, degrees } => w.write(
            topics::TRUTH_KNEE_ANGLE,
            *t_ns,
            &schema::KneeAngle {
                timestamp: ts(*t_ns),
                degrees: *degrees,
                valid: true,
            },
        )?,
        Record::Event {
            t_ns,
            kind,
            label,
            detail,
        } => {
            use kneelog_sim::EventKind;
            let kind = match kind {
                EventKind::Begin => schema::session_event::Kind::Begin,
                EventKind::End => schema::session_event::Kind::End,
                EventKind::Mark => schema::session_event::Kind::Mark,
            };
            w.write(
                topics::EVENTS,
                *t_ns,
                &schema::SessionEvent {
                    timestamp: ts(*t_ns),
                    kind: kind as i32,
                    label: label.clone(),
                    detail: detail.clone(),
                },
            )?
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_duration_s;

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
