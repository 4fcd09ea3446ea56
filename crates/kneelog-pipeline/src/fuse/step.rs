//! One frame through the fusion: the fuser, the goniometer-only mode and the slip watch
//! (re-alignment after a sensor moved in its pocket).

use kneelog_fusion::detect::{DetectedWindow, Detector};
use kneelog_fusion::health::HealthReport;
use kneelog_fusion::hinge;
use kneelog_fusion::joint_position::Compensator;
use kneelog_fusion::method::MethodFuser;
use kneelog_fusion::pipeline::{AlignmentResult, FusedFrame, SensorFrame};
use kneelog_fusion::realign::{RealignReason, Realigner, RealignmentEvent};
use kneelog_mcap::SessionWriter;
use kneelog_schema as schema;
use nalgebra::{Matrix3, Vector3};

use crate::{Context, Result};

/// The slip watch of the kneelog method: detector, realigner and the windows of one push.
pub(super) struct SlipWatch {
    pub det: Detector,
    pub re: Realigner,
    pub wins: Vec<DetectedWindow>,
}

/// One frame through the fuser and, when enabled, the slip watch.
pub(super) struct Step {
    pub fuser: MethodFuser,
    pub watch: Option<SlipWatch>,
    /// The accelerometers and gyros are not fed to the filter (no usable alignment).
    pub gonio_only: bool,
    /// Re-alignment events not yet written.
    pub events: Vec<(u64, schema::SessionEvent)>,
    /// Re-alignments so far.
    pub realignments: u64,
    /// Moves the accelerations to the joint centre before the fusion (frames come out later).
    pub compensator: Option<Compensator>,
    /// Compensated frames not yet fused.
    pub ready: Vec<SensorFrame>,
}

impl Step {
    /// Fuses one frame (outputs may come later), compensated when a joint position is known.
    pub fn push(&mut self, input: &SensorFrame, outputs: &mut Vec<FusedFrame>) -> Result<()> {
        let Some(c) = self.compensator.as_mut() else {
            return self.push_one(input, outputs);
        };
        c.push(input, &mut self.ready);
        self.drain_ready(outputs)
    }

    /// Ends the run: the frames still in the compensator, then the fuser's remaining frames;
    /// returns the last partial health window.
    pub fn finish(&mut self, outputs: &mut Vec<FusedFrame>) -> Result<Option<HealthReport>> {
        if let Some(c) = self.compensator.as_mut() {
            c.finish(&mut self.ready);
            self.drain_ready(outputs)?;
        }
        Ok(self.fuser.finish(outputs))
    }

    fn drain_ready(&mut self, outputs: &mut Vec<FusedFrame>) -> Result<()> {
        let ready = std::mem::take(&mut self.ready);
        for f in &ready {
            self.push_one(f, outputs)?;
        }
        self.ready = ready;
        self.ready.clear();
        Ok(())
    }

    /// Fuses one frame (outputs may come later) and watches it for a slip.
    fn push_one(&mut self, input: &SensorFrame, outputs: &mut Vec<FusedFrame>) -> Result<()> {
        let before = outputs.len();
        if self.gonio_only {
            let bare = SensorFrame {
                acc_thigh: None,
                acc_shank: None,
                gyro_thigh: None,
                gyro_shank: None,
                ..*input
            };
            self.fuser.push(&bare, outputs);
        } else {
            self.fuser.push(input, outputs);
        }
        let Some(wt) = self.watch.as_mut() else {
            return Ok(());
        };
        wt.wins.clear();
        wt.det.push(input, &mut wt.wins);
        let health = outputs[before..].iter().rev().find_map(|o| o.health);
        if let Some(ev) = wt.re.push(
            input.t_ns,
            health.as_ref(),
            &wt.wins,
            self.fuser.alignment(),
        ) {
            self.fuser
                .set_alignment(ev.new.0, ev.new.1)
                .context("applying a re-alignment")?;
            wt.det.set_alignment(Some(ev.new));
            self.realignments += 1;
            self.events.push((ev.t_ns, realignment_event(&ev)));
        }
        Ok(())
    }

    /// Writes the re-alignment marks not yet written.
    pub fn write_events<W: std::io::Write>(
        &mut self,
        w: &mut SessionWriter<W>,
        sink: &mut super::DerivedWriter,
    ) -> Result<()> {
        for (t, e) in self.events.drain(..) {
            sink.event(w, t, &e, super::derived_writer::Level::Warning)?;
        }
        Ok(())
    }
}

/// A re-alignment as a `/fusion/events` mark.
fn realignment_event(ev: &RealignmentEvent) -> schema::SessionEvent {
    let segs: Vec<&str> = ev
        .segments
        .iter()
        .map(|s| match s {
            kneelog_fusion::Segment::Thigh => "thigh",
            kneelog_fusion::Segment::Shank => "shank",
        })
        .collect();
    let how = match &ev.reason {
        RealignReason::FullAlignment { residual_rms_mps2 } => {
            format!("full (Eq. 5-6, residual {residual_rms_mps2:.2} m/s^2)")
        }
        RealignReason::StaticOnly => "static only (Eq. 5; alpha kept)".to_string(),
    };
    let tilts: Vec<String> = ev.mis_tilt_deg.iter().map(|x| format!("{x:.1}")).collect();
    schema::SessionEvent {
        timestamp: Some(schema::timestamp_from_ns(ev.t_ns)),
        kind: schema::session_event::Kind::Mark as i32,
        label: "realignment".into(),
        detail: format!(
            "{} re-aligned, {how}; change thigh {:.1} deg, shank {:.1} deg; tilt {} deg since {} ns; static window {}..{} ns",
            segs.join("+"),
            ev.change_deg[0],
            ev.change_deg[1],
            tilts.join(","),
            ev.flagged_since_ns,
            ev.static_window_ns.0,
            ev.static_window_ns.1
        ),
    }
}

/// Sensor-to-segment rotations from the static step alone (Eq. 5), alpha = 0: the
/// `--force` fallback when the flexion step cannot be trusted.
pub(super) fn static_only_alignment(static_frames: &[SensorFrame]) -> AlignmentResult {
    let mean = |pick: fn(&SensorFrame) -> Option<[f64; 3]>| -> Option<Vector3<f64>> {
        let mut sum = Vector3::zeros();
        let mut n = 0usize;
        for v in static_frames.iter().filter_map(pick) {
            if v.iter().all(|x| x.is_finite()) {
                sum += Vector3::from(v);
                n += 1;
            }
        }
        (n > 0 && sum.norm() > 0.0).then(|| sum / n as f64)
    };
    let rot = |m: Option<Vector3<f64>>| {
        m.map_or_else(Matrix3::identity, |v| {
            let (b, g) = hinge::static_angles(&v);
            hinge::rs(b, g)
        })
    };
    AlignmentResult::from_rotations(rot(mean(|f| f.acc_thigh)), rot(mean(|f| f.acc_shank)))
}
