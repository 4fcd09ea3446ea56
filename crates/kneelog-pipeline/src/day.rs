//! The daily-life summary of a fused session (`eval --json` and `info --json` `day`, the
//! report's day page, the viewer's day overview): one streamed pass over `/fusion/frames`
//! (theta_hy) and the two accelerometers into [`kneelog_fusion::day::DayAccumulator`].

use std::path::Path;

use kneelog_fusion::day::{DayAccumulator, DayParams, DaySummary};
use kneelog_mcap::{Filter, Sample, SessionReader, topics};
use kneelog_schema::FusedFrames;
use kneelog_schema::prost::Message;
use serde::Serialize;

use crate::{Context, Error, Result, derived};

/// The summary with the instant its hours count from.
#[derive(Debug, Clone, Serialize)]
pub struct Day {
    /// Start of hour 0: the session's first frame or accelerometer sample, log time ns.
    pub start_ns: u64,
    /// The figures; times in seconds since `start_ns`.
    #[serde(flatten)]
    pub summary: DaySummary,
}

/// The daily-life summary of the fused session at `path`; `None` for a file without
/// `/fusion/frames` (not fused).
pub fn day_of_file(path: &Path) -> Result<Option<Day>> {
    let reader =
        SessionReader::open(path).with_context(|| format!("opening {}", path.display()))?;
    day_of_session(&reader)
}

/// [`day_of_file`] on an open reader.
pub fn day_of_session(reader: &SessionReader) -> Result<Option<Day>> {
    if reader.channel(derived::FRAMES).is_none() {
        return Ok(None);
    }
    let mut acc = DayAccumulator::new(DayParams::default());
    let mut start: Option<u64> = None;
    let rel = |start: u64, t: u64| (t as f64 - start as f64) * 1e-9;
    let want = [derived::FRAMES, topics::THIGH_ACCEL, topics::SHANK_ACCEL];
    for m in reader.messages(&Filter::topics(want))? {
        let m = m?;
        let t0 = *start.get_or_insert(m.log_time_ns);
        let topic = m.channel.topic.as_str();
        let t_log = m.log_time_ns;
        let ctx = || format!("decoding {topic} at {t_log} ns");
        if topic == derived::FRAMES {
            let block = FusedFrames::decode(m.data.as_slice()).with_context(ctx)?;
            let rows = block
                .rows()
                .map_err(|e| Error::msg(format!("{topic} at {t_log} ns: {e}")))?;
            for r in rows {
                acc.push_knee(rel(t0, r.t_ns), r.theta_hy_deg);
            }
        } else if let Some(Sample::Accel {
            segment, t_ns, v, ..
        }) = kneelog_mcap::decode_sample(&m).with_context(ctx)?
        {
            let sensor = usize::from(segment != kneelog_mcap::Segment::Thigh);
            acc.push_accel(sensor, rel(t0, t_ns), v);
        }
    }
    Ok(start.map(|start_ns| Day {
        start_ns,
        summary: acc.finish(),
    }))
}
