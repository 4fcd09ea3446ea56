//! Reading the input for the fusion: a thread reads, decompresses, decodes and aligns the
//! next chunks while the fusing thread fuses and writes.

use std::collections::BTreeSet;
use std::sync::mpsc::SyncSender;

use kneelog_fusion::pipeline::SensorFrame;
use kneelog_mcap::{AlignOptions, Aligner, Frame, Sample, SampleDecoder, SessionReader};

use super::ChannelPlan;
use crate::Result;

/// Chunks per hand-over from the reading thread to the fusing one; at most three batches
/// are decoded ahead (a few MB).
pub(super) const READ_AHEAD_BATCH: usize = 8;

/// What the reading thread hands over: a chunk, or the aligner's last frames at the end.
pub(super) enum ReadItem<'r> {
    /// The next input chunk, prepared.
    Chunk(Box<PreparedChunk<'r>>),
    /// The frames the aligner completes after the last chunk.
    Tail(Vec<SensorFrame>),
}

/// An input chunk, decompressed, decoded and aligned into frames off the fusing thread.
pub(super) struct PreparedChunk<'r> {
    /// The chunk as read (copied to the output whole unless `rewrite`).
    pub chunk: kneelog_mcap::Chunk<'r>,
    /// The chunk holds derived channels of an earlier fuse: its other messages are rewritten
    /// one by one instead of copying the chunk.
    pub rewrite: bool,
    /// Frames the aligner completed with this chunk's samples, in order.
    pub frames: Vec<SensorFrame>,
    /// Messages kept (copied).
    pub copied: u64,
    /// Messages dropped (derived, replaced).
    pub replaced: u64,
}

/// What the reading thread does with the messages of one input channel, looked up by
/// channel id (once per message, instead of set lookups and a topic match per message).
#[derive(Debug, Clone, Copy)]
enum Route {
    /// A derived channel of an earlier fuse: dropped.
    Derived,
    /// Copied, never decoded (the fusion does not read it, or it is no input topic).
    Copied,
    /// Copied and decoded into the aligner.
    Decoded(SampleDecoder),
}

/// Routes by channel id (`None`: an id the reader does not know, which
/// [`kneelog_mcap::Chunk::message_views`] refuses first).
struct Routes(Vec<Option<Route>>);

impl Routes {
    fn new(reader: &SessionReader, plan: &ChannelPlan) -> Self {
        Self::with(reader, &plan.derived, &plan.unused)
    }

    /// Routes of the inputs alone: the simulator's truth is copied, not decoded.
    fn inputs(reader: &SessionReader) -> Self {
        let truth = reader
            .channel_ids()
            .into_iter()
            .filter(|(_, _, c)| c.topic == kneelog_mcap::topics::TRUTH_KNEE_ANGLE)
            .map(|(id, _, _)| id)
            .collect();
        Self::with(reader, &BTreeSet::new(), &truth)
    }

    fn with(reader: &SessionReader, derived: &BTreeSet<u16>, unused: &BTreeSet<u16>) -> Self {
        let ids = reader.channel_ids();
        let len = ids.iter().map(|(id, _, _)| usize::from(*id) + 1).max();
        let mut routes = vec![None; len.unwrap_or(0)];
        for (id, _, spec) in ids {
            let decoder = SampleDecoder::new(&spec);
            routes[usize::from(id)] = Some(if derived.contains(&id) {
                Route::Derived
            } else if unused.contains(&id) || !decoder.is_input() {
                Route::Copied
            } else {
                Route::Decoded(decoder)
            });
        }
        Self(routes)
    }

    fn get(&self, id: u16) -> Option<Route> {
        self.0.get(usize::from(id)).copied().flatten()
    }
}

impl<'r> PreparedChunk<'r> {
    fn new(chunk: kneelog_mcap::Chunk<'r>, routes: &Routes, aligner: &mut Aligner) -> Result<Self> {
        let views = chunk.message_views()?;
        let (mut copied, mut replaced) = (0, 0);
        let mut frames = Vec::with_capacity(views.len() / 4 + 1);
        for v in &views {
            let decoder = match routes.get(v.channel_id) {
                Some(Route::Derived) => {
                    replaced += 1;
                    continue;
                }
                Some(Route::Decoded(d)) => d,
                // An id outside the table is refused by message_views before this.
                Some(Route::Copied) | None => {
                    copied += 1;
                    continue;
                }
            };
            copied += 1;
            if let Some(s) = decoder.decode(v, chunk.offset())? {
                aligner.push(s, &mut |f| frames.push(to_sensor_frame(&f)));
            }
        }
        drop(views);
        Ok(Self {
            chunk,
            rewrite: replaced > 0,
            frames,
            copied,
            replaced,
        })
    }
}

/// The reading thread's body: prepares every chunk in file order and sends them in
/// batches; the time alignment runs here too, so frames, not samples, cross over. Stops at
/// the first error (sent) or when the fusing side hangs up.
pub(super) fn read_ahead<'r>(
    reader: &'r SessionReader,
    plan: &ChannelPlan,
    tx: SyncSender<Vec<Result<ReadItem<'r>>>>,
) {
    let mut aligner = Aligner::new(AlignOptions::default());
    let routes = Routes::new(reader, plan);
    let mut batch = Vec::with_capacity(READ_AHEAD_BATCH);
    for c in reader.chunks() {
        let item = c
            .map_err(crate::Error::from)
            .and_then(|c| PreparedChunk::new(c, &routes, &mut aligner))
            .map(|p| ReadItem::Chunk(Box::new(p)));
        let failed = item.is_err();
        batch.push(item);
        if batch.len() >= READ_AHEAD_BATCH || failed {
            // A closed channel: the fusing side stopped on an error of its own.
            if tx.send(std::mem::take(&mut batch)).is_err() || failed {
                return;
            }
        }
    }
    let mut tail = Vec::new();
    aligner.finish(&mut |f| tail.push(to_sensor_frame(&f)));
    batch.push(Ok(ReadItem::Tail(tail)));
    let _ = tx.send(batch);
}

/// The input samples logged in the inclusive window `[start_ns, end_ns]`, in log-time order,
/// into `push`: what `reader.samples` gives for that window (the simulator's truth left
/// out, which no frame carries), read chunk by chunk through borrowed views and the
/// decoders of [`Routes`] instead of an owned copy and a topic match per message. The chunks
/// must be in time order ([`SessionReader::chunks_in_time_order`]); only those meeting the
/// window are read.
pub(super) fn window_samples(
    reader: &SessionReader,
    start_ns: u64,
    end_ns: u64,
    push: &mut impl FnMut(Sample),
) -> Result<()> {
    let routes = Routes::inputs(reader);
    for chunk in reader.chunks_between(start_ns, end_ns) {
        let chunk = chunk?;
        for v in chunk.message_views()? {
            if v.log_time_ns < start_ns || v.log_time_ns > end_ns {
                continue;
            }
            if let Some(Route::Decoded(d)) = routes.get(v.channel_id)
                && let Some(s) = d.decode(&v, chunk.offset())?
            {
                push(s);
            }
        }
    }
    Ok(())
}

/// The fusion's view of an aligned frame.
pub fn to_sensor_frame(f: &Frame) -> SensorFrame {
    SensorFrame {
        t_ns: f.t_ns,
        delta_r: f.delta_r.unwrap_or(f64::NAN),
        acc_thigh: f.thigh_acc,
        acc_shank: f.shank_acc,
        q_thigh: f.thigh_q,
        q_shank: f.shank_q,
        gyro_thigh: f.thigh_gyro,
        gyro_shank: f.shank_gyro,
    }
}
