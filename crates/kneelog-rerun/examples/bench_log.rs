//! Hand-run benchmark: a synthetic 1-hour, 100 Hz fused session logged to an .rrd file
//! columnar (`send_columns`, what `kneelog view` does), then the same scalar channels row by
//! row (`set_time` + `log` per sample). Prints wall times and file sizes.
//!
//! `cargo run --release -p kneelog-rerun --example bench_log [-- MINUTES]`

use std::time::Instant;

use kneelog_rerun::log::{TIMELINE_SENSOR, TIMELINE_SESSION};
use kneelog_rerun::synth::{SynthOptions, session};
use kneelog_rerun::{LogOptions, Series, log_session};

fn size(p: &std::path::Path) -> f64 {
    std::fs::metadata(p).map_or(0.0, |m| m.len() as f64 / 1e6)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let minutes: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let dir = std::env::temp_dir().join("kneelog-bench");
    std::fs::create_dir_all(&dir)?;
    let t0 = Instant::now();
    let data = session(&SynthOptions {
        duration_s: minutes * 60.0,
        ..SynthOptions::default()
    });
    println!(
        "synthetic {minutes} min session: {} frames, built in {:.2} s",
        data.theta_hy.len(),
        t0.elapsed().as_secs_f64()
    );

    for (label, opts) in [
        (
            "send_columns, full rate",
            LogOptions {
                full_rate_limit_ns: i64::MAX,
                ..LogOptions::default()
            },
        ),
        (
            "send_columns, min/max overview (default for > 10 min)",
            LogOptions::default(),
        ),
        (
            "send_columns, overview + 60 s full-rate window",
            LogOptions {
                window: Some((600_000_000_000, 660_000_000_000)),
                ..LogOptions::default()
            },
        ),
    ] {
        let out = dir.join("columns.rrd");
        let t = Instant::now();
        let rec = rerun::RecordingStreamBuilder::new("kneelog_bench").save(&out)?;
        let sum = log_session(&rec, &data, &opts)?;
        rec.flush_blocking()?;
        drop(rec);
        println!(
            "{label}: {} rows on {} entities in {:.2} s, {:.1} MB",
            sum.total_rows,
            sum.rows.len(),
            t.elapsed().as_secs_f64(),
            size(&out)
        );
    }

    // Row by row, only the seven scalar channels (the 3D poses would add as many again).
    let series: [(&str, &Series, usize); 7] = [
        ("angles/fused", &data.theta_hy, 0),
        ("angles/goniometer", &data.theta_g, 0),
        ("angles/accelerometers", &data.theta_acc, 0),
        ("angles/reference", &data.theta_r, 0),
        ("raw/goniometer/delta_r", &data.delta_r, 0),
        ("raw/thigh/accel", &data.thigh_accel, 3),
        ("raw/shank/accel", &data.shank_accel, 3),
    ];
    let rows: usize = series.iter().map(|s| s.1.len()).sum();
    for (label, columnar) in [("send_columns", true), ("log per sample", false)] {
        let out = dir.join("rows.rrd");
        let t = Instant::now();
        let rec = rerun::RecordingStreamBuilder::new("kneelog_bench").save(&out)?;
        for (path, s, w) in series {
            let w = w.max(1);
            if columnar {
                rec.send_columns(
                    path,
                    [
                        rerun::TimeColumn::new_duration_nanos(
                            TIMELINE_SESSION,
                            s.session_ns.iter().copied(),
                        ),
                        rerun::TimeColumn::new_duration_nanos(
                            TIMELINE_SENSOR,
                            s.sensor_ns.iter().copied(),
                        ),
                    ],
                    rerun::Scalars::update_fields()
                        .with_scalars(s.values.iter().copied())
                        .columns(std::iter::repeat_n(w, s.len()))?,
                )?;
            } else {
                for i in 0..s.len() {
                    rec.set_time(
                        TIMELINE_SESSION,
                        std::time::Duration::from_nanos(s.session_ns[i] as u64),
                    );
                    rec.set_time(
                        TIMELINE_SENSOR,
                        std::time::Duration::from_nanos(s.sensor_ns[i] as u64),
                    );
                    rec.log(path, &rerun::Scalars::new(s.row(i).iter().copied()))?;
                }
            }
        }
        rec.flush_blocking()?;
        drop(rec);
        println!(
            "7 scalar channels, {rows} rows, {label}: {:.2} s, {:.1} MB",
            t.elapsed().as_secs_f64(),
            size(&out)
        );
    }
    Ok(())
}
