//! Reading `/fusion/frames` back as rows, and joining them with per-message channels by
//! frame time: the columnar blocks arrive at their first frame's log time, so a plain
//! log-time merge of channels would put a block's later frames out of place.

use std::collections::VecDeque;

use kneelog_mcap::{Filter, SessionReader};
use kneelog_schema::{FusedFrames, FusedRow, prost::Message};

use crate::{Context, Error, Result, derived};

/// How far before a window's start a block holding frames of that window may begin, ns.
pub const BLOCK_LOOKBACK_NS: u64 = 1_000_000_000;

/// The rows of `/fusion/frames` with `start_ns <= t < end_ns` (bounds optional), in order.
pub struct FrameRows<'a> {
    messages: Box<dyn Iterator<Item = kneelog_mcap::Result<kneelog_mcap::RawMessage>> + 'a>,
    pending: VecDeque<FusedRow>,
    start_ns: u64,
    end_ns: u64,
    last_t: Option<u64>,
}

impl<'a> FrameRows<'a> {
    /// Rows of the reader's `/fusion/frames` channel within `[start_ns, end_ns)`.
    pub fn new(
        reader: &'a SessionReader,
        start_ns: Option<u64>,
        end_ns: Option<u64>,
    ) -> Result<Self> {
        let messages = reader.messages(&Filter {
            topics: Some(vec![derived::FRAMES.to_string()]),
            start_ns: start_ns.map(|s| s.saturating_sub(BLOCK_LOOKBACK_NS)),
            end_ns,
        })?;
        Ok(Self {
            messages: Box::new(messages),
            pending: VecDeque::new(),
            start_ns: start_ns.unwrap_or(0),
            end_ns: end_ns.unwrap_or(u64::MAX),
            last_t: None,
        })
    }
}

impl Iterator for FrameRows<'_> {
    type Item = Result<FusedRow>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(r) = self.pending.pop_front() {
                if r.t_ns < self.start_ns {
                    continue;
                }
                if r.t_ns >= self.end_ns {
                    self.pending.clear();
                    continue;
                }
                return Some(Ok(r));
            }
            let m = match self.messages.next()? {
                Ok(m) => m,
                Err(e) => return Some(Err(e.into())),
            };
            let block = match FusedFrames::decode(m.data.as_slice())
                .with_context(|| format!("decoding {} at {} ns", derived::FRAMES, m.log_time_ns))
            {
                Ok(b) => b,
                Err(e) => return Some(Err(e)),
            };
            let rows = match block.rows() {
                Ok(rows) => rows,
                Err(e) => {
                    return Some(Err(Error::msg(format!(
                        "{} at {} ns: {e}",
                        derived::FRAMES,
                        m.log_time_ns
                    ))));
                }
            };
            for r in rows {
                // Blocks never overlap when fuse wrote them; refuse rather than mis-join.
                if self.last_t.is_some_and(|l| r.t_ns <= l) {
                    return Some(Err(Error::msg(format!(
                        "{}: frame time {} ns does not increase (block at {} ns)",
                        derived::FRAMES,
                        r.t_ns,
                        m.log_time_ns
                    ))));
                }
                self.last_t = Some(r.t_ns);
                self.pending.push_back(r);
            }
        }
    }
}

/// The rows of one `/fusion/frames` message logged at `t_log` ns; decoding and ragged-block
/// errors name the topic and that time (the passes of eval, report, gait and day share it).
pub fn block_rows(data: &[u8], t_log: u64) -> Result<Vec<FusedRow>> {
    let topic = derived::FRAMES;
    let block =
        FusedFrames::decode(data).with_context(|| format!("decoding {topic} at {t_log} ns"))?;
    let rows = block
        .rows()
        .map_err(|e| Error::msg(format!("{topic} at {t_log} ns: {e}")))?;
    Ok(rows.collect())
}

/// A `/fusion/frames` block cut to its frames with `lo_ns <= t <= hi_ns`: `None` when no
/// frame is inside, the payload unchanged when every frame is, else the frames inside
/// re-encoded as a new block whose log time is its first frame's (the format's rule). A window
/// cut from a fused file thus ends its frames where its other channels end.
pub fn cut_block(data: &[u8], lo_ns: u64, hi_ns: u64) -> Result<Option<(u64, Vec<u8>)>> {
    let block = FusedFrames::decode(data).context("decoding a /fusion/frames block")?;
    let rows = block
        .rows()
        .map_err(|e| Error::msg(format!("{}: {e}", derived::FRAMES)))?;
    let mut cut = FusedFrames::default();
    let mut all = true;
    for r in rows {
        if (lo_ns..=hi_ns).contains(&r.t_ns) {
            cut.push(&r);
        } else {
            all = false;
        }
    }
    let Some(first) = cut.t_ns.first().copied() else {
        return Ok(None);
    };
    Ok(Some((
        first,
        if all {
            data.to_vec()
        } else {
            cut.encode_to_vec()
        },
    )))
}

/// A finite value, or `None` for NaN (what the columns use for "absent").
pub fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(times: &[u64]) -> Vec<u8> {
        let mut b = FusedFrames::default();
        for &t in times {
            b.push(&FusedRow {
                t_ns: t,
                theta_hy_deg: t as f64,
                ..FusedRow::default()
            });
        }
        b.encode_to_vec()
    }

    #[test]
    fn cut_block_keeps_the_frames_inside_the_window() {
        let data = block(&[10, 20, 30, 40]);
        assert_eq!(
            cut_block(&data, 0, 100).expect("ok"),
            Some((10, data.clone()))
        );
        assert_eq!(cut_block(&data, 41, 100).expect("ok"), None);
        let (t, cut) = cut_block(&data, 15, 30).expect("ok").expect("some");
        assert_eq!(t, 20);
        let b = FusedFrames::decode(cut.as_slice()).expect("decode");
        let kept: Vec<(u64, f64)> = b
            .rows()
            .expect("rows")
            .map(|r| (r.t_ns, r.theta_hy_deg))
            .collect();
        assert_eq!(kept, vec![(20, 20.0), (30, 30.0)]);
        assert!(cut_block(b"\xff\xff", 0, 1).is_err());
    }
}
