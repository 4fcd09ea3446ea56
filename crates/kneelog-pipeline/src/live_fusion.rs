//! The fused angle while recording: once a static-stand and a calibration-flexions window
//! have both been marked (begin and end in `/events`), the two-step alignment of
//! kneelog-fusion (Eq. 5-6, the same `align_with` as `kneelog fuse`, lenient checks) runs
//! on their frames, and from the later window's end the paper's causal filter
//! (`--method tognetti2015`, `Fuser`) runs frame by frame. Nothing is fused before that
//! end: the filter is causal, and the offline `kneelog fuse` (which also smooths) stays the
//! reference; the live angle is shown, not written to the file. The recorder's caller
//! feeds it the samples it writes and hands what comes out to the live view.

use std::collections::{BTreeMap, VecDeque};

use kneelog_fusion::alignment::Checks;
use kneelog_fusion::goniometer::TwoPointCalibration;
use kneelog_fusion::params::Params;
use kneelog_fusion::pipeline::{Fuser, SensorFrame, align_with};
use kneelog_mcap::{AlignOptions, Aligner, EventKind, Frame, Sample, labels, meta};

use crate::fuse::read::to_sensor_frame;
use crate::fuse::two_point_calibration;

/// Frames kept while waiting for the windows (10 min at 100 Hz, about 10 MB): a window
/// longer than that is aligned on its last part.
pub const MAX_WAITING_FRAMES: usize = 60_000;

/// What the live fusion did, for the view's event log and the terminal.
#[derive(Debug, Clone, PartialEq)]
pub enum FusionNote {
    /// Aligned: the fused angle starts at `from_ns`.
    Started {
        /// Session time of the first fused frame's window end, ns.
        from_ns: u64,
        /// Alignment angles (thigh, shank), degrees.
        alpha_deg: (f64, f64),
    },
    /// Both windows were marked but the alignment failed: new windows are awaited.
    Failed {
        /// Session time of the later window end, ns.
        at_ns: u64,
        /// Why.
        reason: String,
    },
}

impl FusionNote {
    /// Session time the note is about, ns.
    pub fn t_ns(&self) -> u64 {
        match self {
            FusionNote::Started { from_ns, .. } => *from_ns,
            FusionNote::Failed { at_ns, .. } => *at_ns,
        }
    }

    /// True for a failure (shown as a warning).
    pub fn is_warning(&self) -> bool {
        matches!(self, FusionNote::Failed { .. })
    }

    /// The one line the view's event log and the terminal show.
    pub fn message(&self) -> String {
        match self {
            FusionNote::Started { alpha_deg, .. } => format!(
                "fused angle (tognetti2015) from here: aligned on the marked windows, alpha thigh {:.1} deg, shank {:.1} deg",
                alpha_deg.0, alpha_deg.1
            ),
            FusionNote::Failed { reason, .. } => format!(
                "no live fused angle: alignment on the marked windows failed ({reason}); mark them again"
            ),
        }
    }
}

/// A labelled window as marked so far: begin, and end once marked.
#[derive(Debug, Clone, Copy, Default)]
struct Window {
    begin: Option<u64>,
    end: Option<u64>,
}

impl Window {
    fn event(&mut self, kind: EventKind, t_ns: u64) {
        match kind {
            EventKind::Begin => {
                *self = Window {
                    begin: Some(t_ns),
                    end: None,
                }
            }
            EventKind::End if self.begin.is_some_and(|b| b < t_ns) => self.end = Some(t_ns),
            _ => {}
        }
    }

    fn closed(&self) -> Option<(u64, u64)> {
        self.begin.zip(self.end)
    }
}

/// Streaming alignment + tognetti2015 filter over the samples a recorder writes.
pub struct LiveFusion {
    calib: TwoPointCalibration,
    params: Params,
    aligner: Aligner,
    static_w: Window,
    flex_w: Window,
    waiting: VecDeque<SensorFrame>,
    fuser: Option<Box<Fuser>>,
    /// Window end the last failed alignment used (not retried until a window changes).
    failed_at: Option<u64>,
    frames: Vec<SensorFrame>,
}

impl std::fmt::Debug for LiveFusion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveFusion")
            .field("fusing", &self.fuser.is_some())
            .field("waiting", &self.waiting.len())
            .finish_non_exhaustive()
    }
}

impl LiveFusion {
    /// A live fusion with the goniometer's two-point calibration and the fusion parameters.
    pub fn new(calib: TwoPointCalibration, params: Params) -> Self {
        Self {
            calib,
            params,
            aligner: Aligner::new(AlignOptions::default()),
            static_w: Window::default(),
            flex_w: Window::default(),
            waiting: VecDeque::new(),
            fuser: None,
            failed_at: None,
            frames: Vec::new(),
        }
    }

    /// A live fusion from a session's metadata records (the `kneelog.goniometer_calibration`
    /// one); `None` without a usable calibration, since Eq. 4 is needed to fuse.
    pub fn from_metadata(
        metadata: &[(String, BTreeMap<String, String>)],
        params: Params,
    ) -> Option<Self> {
        let (_, fields) = metadata
            .iter()
            .find(|(n, _)| n == meta::GONIOMETER_CALIBRATION)?;
        let calib = two_point_calibration(fields).ok()?;
        calib.coefficients().ok()?;
        Some(Self::new(calib, params))
    }

    /// True once the filter runs.
    pub fn is_fusing(&self) -> bool {
        self.fuser.is_some()
    }

    /// Takes one written sample; appends `(t_ns, fused angle deg)` of every frame fused now
    /// to `out`, and returns what changed, if anything.
    pub fn push(&mut self, s: &Sample, out: &mut Vec<(u64, f64)>) -> Option<FusionNote> {
        if let Sample::Event {
            t_ns, kind, label, ..
        } = s
        {
            // Windows after the filter started change nothing: it keeps its alignment.
            if self.fuser.is_none() {
                match label.as_str() {
                    labels::STATIC_STAND => self.static_w.event(*kind, *t_ns),
                    labels::CALIBRATION_FLEXIONS => self.flex_w.event(*kind, *t_ns),
                    _ => {}
                }
            }
            return None;
        }
        let mut frames = std::mem::take(&mut self.frames);
        self.aligner
            .push(s.clone(), &mut |f: Frame| frames.push(to_sensor_frame(&f)));
        let mut note = None;
        for f in frames.drain(..) {
            if let Some(n) = self.frame(f, out) {
                note = Some(n);
            }
        }
        self.frames = frames;
        note
    }

    fn frame(&mut self, f: SensorFrame, out: &mut Vec<(u64, f64)>) -> Option<FusionNote> {
        if let Some(fuser) = self.fuser.as_mut() {
            if let Some(theta) = fuser.push(&f).theta_hy_deg {
                out.push((f.t_ns, theta));
            }
            return None;
        }
        self.waiting.push_back(f);
        if self.waiting.len() > MAX_WAITING_FRAMES {
            self.waiting.pop_front();
        }
        let (s, c) = (self.static_w.closed()?, self.flex_w.closed()?);
        let end = s.1.max(c.1);
        if f.t_ns < end || self.failed_at == Some(end) {
            return None;
        }
        let within = |w: (u64, u64)| -> Vec<SensorFrame> {
            self.waiting
                .iter()
                .filter(|f| f.t_ns >= w.0 && f.t_ns < w.1)
                .copied()
                .collect()
        };
        let (static_frames, flex_frames) = (within(s), within(c));
        let aligned = align_with(
            &static_frames,
            &flex_frames,
            &self.calib,
            &self.params,
            Checks::Lenient,
        )
        .map_err(|e| e.to_string())
        .and_then(|a| {
            Fuser::new(&a.result, &self.calib, &self.params, None)
                .map(|x| (a, x))
                .map_err(|e| e.to_string())
        });
        match aligned {
            Ok((a, fuser)) => {
                let mut fuser = Box::new(fuser);
                for f in self.waiting.drain(..).filter(|f| f.t_ns >= end) {
                    if let Some(theta) = fuser.push(&f).theta_hy_deg {
                        out.push((f.t_ns, theta));
                    }
                }
                self.fuser = Some(fuser);
                Some(FusionNote::Started {
                    from_ns: end,
                    alpha_deg: (a.result.thigh.alpha_deg, a.result.shank.alpha_deg),
                })
            }
            Err(reason) => {
                self.failed_at = Some(end);
                Some(FusionNote::Failed { at_ns: end, reason })
            }
        }
    }
}
