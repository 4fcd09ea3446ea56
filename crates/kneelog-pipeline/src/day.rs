//! The daily-life summary of a fused session (`eval --json` and `info --json` `day`, the
//! report's day page, the viewer's day overview): one streamed pass over `/fusion/frames`
//! (theta_hy) and the two accelerometers into [`kneelog_fusion::day::DayAccumulator`].

use std::path::Path;

use kneelog_fusion::day::{DayAccumulator, DayParams, DaySummary};
use kneelog_mcap::{Filter, Sample, SessionReader, topics};

use serde::Serialize;

use crate::{Context, Result, derived};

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
    let mut day = DayCollector::default();
    for m in reader.messages(&Filter::topics(DayCollector::TOPICS))? {
        day.push(&m?)?;
    }
    Ok(day.finish())
}

/// The day summary fed one message at a time (so it can share a pass over the file).
pub struct DayCollector {
    acc: DayAccumulator,
    start: Option<u64>,
}

impl Default for DayCollector {
    fn default() -> Self {
        Self {
            acc: DayAccumulator::new(DayParams::default()),
            start: None,
        }
    }
}

impl DayCollector {
    /// The channels [`DayCollector::push`] reads.
    pub const TOPICS: [&'static str; 3] =
        [derived::FRAMES, topics::THIGH_ACCEL, topics::SHANK_ACCEL];

    /// One message of the file, in log-time order; other topics are ignored.
    pub fn push(&mut self, m: &kneelog_mcap::RawMessage) -> Result<()> {
        let topic = m.channel.topic.as_str();
        if !Self::TOPICS.contains(&topic) {
            return Ok(());
        }
        let t0 = *self.start.get_or_insert(m.log_time_ns);
        let rel = |t: u64| (t as f64 - t0 as f64) * 1e-9;
        let t_log = m.log_time_ns;
        let ctx = || format!("decoding {topic} at {t_log} ns");
        if topic == derived::FRAMES {
            let rows = crate::frames::block_rows(m.data.as_slice(), t_log)?;
            for r in rows {
                self.acc.push_knee(rel(r.t_ns), r.theta_hy_deg);
            }
        } else if let Some(Sample::Accel {
            segment, t_ns, v, ..
        }) = kneelog_mcap::decode_sample(m).with_context(ctx)?
        {
            let sensor = usize::from(segment != kneelog_mcap::Segment::Thigh);
            self.acc.push_accel(sensor, rel(t_ns), v);
        }
        Ok(())
    }

    /// The summary; `None` when no message was read.
    pub fn finish(self) -> Option<Day> {
        self.start.map(|start_ns| Day {
            start_ns,
            summary: self.acc.finish(),
        })
    }
}
