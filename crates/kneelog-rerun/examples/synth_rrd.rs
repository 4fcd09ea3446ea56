//! Writes the synthetic fused session as an .rrd with a layout, for screenshots and demos:
//! `cargo run -p kneelog-rerun --example synth_rrd -- OUT.rrd [clinician|alignment] [SECONDS]`

use kneelog_rerun::synth::{SynthOptions, session};
use kneelog_rerun::{Layout, LogOptions, Sink, blueprint, log_session, open_stream};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = args.next().unwrap_or_else(|| "synthetic.rrd".to_owned());
    let layout: Layout = args.next().as_deref().unwrap_or("clinician").parse()?;
    let secs: f64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(60.0);
    let data = session(&SynthOptions {
        duration_s: secs,
        ..SynthOptions::default()
    });
    let rec = open_stream(
        &Sink::Save(out.clone().into()),
        "kneelog",
        "synthetic",
        blueprint::blueprint(layout, None),
    )?;
    let sum = log_session(&rec, &data, &LogOptions::default())?;
    rec.flush_blocking()?;
    println!(
        "{out}: {} rows on {} entities",
        sum.total_rows,
        sum.rows.len()
    );
    Ok(())
}
