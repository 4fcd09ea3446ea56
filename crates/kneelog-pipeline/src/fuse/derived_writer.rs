//! The derived channels: `/fusion/theta_hy` per frame, the rest of each frame gathered into
//! columnar `/fusion/frames` blocks, `/fusion/alignment` and `/fusion/misalignment`.

use kneelog_fusion::health::HealthReport;
use kneelog_fusion::joint_position::JointPosition;
use kneelog_fusion::pipeline::{AlignmentResult, FusedFrame, SensorFrame};
use kneelog_fusion::{hinge, metrics};
use kneelog_mcap::SessionWriter;
use kneelog_schema as schema;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

use super::foxglove::{ToolChannels, event_log};
use crate::hemisphere::Hemisphere;
use crate::{Result, derived};
pub use kneelog_schema::foxglove::log::Level;

/// Orientation of the thigh segment in the world: from the reference IMU when present,
/// otherwise its inclination from the aligned thigh accelerometer (sagittal plane).
fn thigh_pose(
    q_thigh: Option<[f64; 4]>,
    s_thigh: Option<&Matrix3<f64>>,
    acc_segment: Option<[f64; 3]>,
) -> Option<Matrix3<f64>> {
    if let (Some(q), Some(s)) = (q_thigh, s_thigh)
        && let Some(r) = hinge::quat_to_matrix(&q)
    {
        return Some(r * s.transpose());
    }
    let a = acc_segment?;
    let phi = a[1].atan2(a[0]);
    // Standing segment axes in world coordinates (docs/fusion.md): x_i up, y_i forward, z_i left.
    let m0 = Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0);
    Some(m0 * rz(-phi))
}

/// Active rotation about z (the knee axis) by `a` radians.
fn rz(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Segment-to-world quaternion `[w, x, y, z]` of a rotation matrix (closed form: the
/// iterative nearest-rotation search of `UnitQuaternion::from_matrix` cost a tenth of the
/// whole fuse).
fn quaternion(m: &Matrix3<f64>) -> [f64; 4] {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*m));
    [q.w, q.i, q.j, q.k]
}

/// Frames per `/fusion/frames` block at most (a second at 100 Hz is 100).
const BLOCK_MAX_FRAMES: usize = 256;
/// Time span of one `/fusion/frames` block at most, ns.
const BLOCK_SPAN_NS: u64 = 1_000_000_000;

/// Turns the fusion's outputs into derived channel messages: `/fusion/theta_hy` per frame,
/// everything else per frame gathered into columnar `/fusion/frames` blocks.
pub(super) struct DerivedWriter {
    s_thigh: Option<Matrix3<f64>>,
    block: schema::FusedFrames,
    /// Time of the last frame written: the last, partial health window ends there, not at
    /// its nominal end (which lies up to a window after the session's last sample).
    last_frame_ns: Option<u64>,
    /// The sign of the written thigh quaternions (one hemisphere over the session).
    thigh_q: Hemisphere,
    /// The channels other tools draw (transforms, JointStates, log, model).
    tools: ToolChannels,
}

impl DerivedWriter {
    /// A writer with no block pending; `s_thigh` is the reference thigh alignment, if any.
    pub fn new(s_thigh: Option<Matrix3<f64>>, tools: ToolChannels) -> Self {
        Self {
            s_thigh,
            block: schema::FusedFrames::default(),
            last_frame_ns: None,
            thigh_q: Hemisphere::default(),
            tools,
        }
    }

    /// Writes a mark of the fusion's own on `/fusion/events` and as a `/fusion/log` line.
    pub fn event<W: std::io::Write>(
        &mut self,
        w: &mut SessionWriter<W>,
        t_ns: u64,
        e: &schema::SessionEvent,
        level: Level,
    ) -> Result<()> {
        w.write(derived::EVENTS, t_ns, e)?;
        w.write(derived::LOG, t_ns, &event_log(e, "fusion", level))?;
        Ok(())
    }

    /// Writes the `/fusion/alignment` message of the alignment the filter starts from, with
    /// the lever arms when the accelerations were moved to the joint centre.
    pub fn alignment<W: std::io::Write>(
        &mut self,
        w: &mut SessionWriter<W>,
        a: &AlignmentResult,
        reference_s: Option<&(Matrix3<f64>, Matrix3<f64>)>,
        t_ns: u64,
        windows: ((u64, u64), (u64, u64)),
        joint: Option<&JointPosition>,
    ) -> Result<()> {
        let seg = |name: &str,
                   s: &kneelog_fusion::alignment::SegmentAlignment,
                   refs: Option<&Matrix3<f64>>| {
            schema::SegmentAlignment {
                segment: name.into(),
                alpha_deg: s.alpha_deg,
                beta_deg: s.beta_deg,
                gamma_deg: s.gamma_deg,
                rotation: s.rotation.transpose().as_slice().to_vec(),
                mis_s: refs.map_or(f64::NAN, |r| metrics::mis_s(&s.rotation, r)),
                mis_s_identity: refs.map_or(f64::NAN, |r| metrics::mis_s(&Matrix3::identity(), r)),
                ..schema::SegmentAlignment::default()
            }
        };
        let lever = |s: &mut schema::SegmentAlignment, r: &Matrix3<f64>, o: [f64; 3], sd: f64| {
            s.lever_arm_m = (r * nalgebra::Vector3::from(o)).as_slice().to_vec();
            s.lever_arm_sd_m = sd;
        };
        let mut segments = vec![
            seg("thigh", &a.thigh, reference_s.map(|r| &r.0)),
            seg("shank", &a.shank, reference_s.map(|r| &r.1)),
        ];
        if let Some(jp) = joint {
            lever(&mut segments[0], &a.thigh.rotation, jp.thigh_m, jp.sd_m[0]);
            lever(&mut segments[1], &a.shank.rotation, jp.shank_m, jp.sd_m[1]);
        }
        let msg = schema::Alignment {
            timestamp: Some(schema::timestamp_from_ns(t_ns)),
            segments,
            residual_rms: a.residual_rms_mps2,
            alpha1_sd_deg: a.alpha1_sd_deg,
            alpha2_sd_deg: a.alpha2_sd_deg,
            static_start_ns: windows.0.0,
            static_end_ns: windows.0.1,
            flexion_start_ns: windows.1.0,
            flexion_end_ns: windows.1.1,
            lever_arm_samples: joint.map_or(0, |j| j.samples as u32),
            lever_arm_residual_before: joint.map_or(0.0, |j| j.residual_rms_zero_mps2),
            lever_arm_residual_after: joint.map_or(0.0, |j| j.residual_rms_mps2),
        };
        w.write(derived::ALIGNMENT, t_ns, &msg)?;
        Ok(())
    }

    /// Writes one fused frame: its `/fusion/theta_hy` and a row of the current block.
    pub fn frame<W: std::io::Write>(
        &mut self,
        w: &mut SessionWriter<W>,
        input: &SensorFrame,
        out: &FusedFrame,
    ) -> Result<()> {
        let t = out.t_ns;
        self.last_frame_ns = Some(t);
        w.write(
            derived::THETA_HY,
            t,
            &schema::KneeAngle {
                timestamp: Some(schema::timestamp_from_ns(t)),
                degrees: out.theta_hy_deg.unwrap_or(f64::NAN),
                valid: out.theta_hy_deg.is_some(),
            },
        )?;
        if let Some(first) = self.block.t_ns.first()
            && (t.saturating_sub(*first) >= BLOCK_SPAN_NS || self.block.len() >= BLOCK_MAX_FRAMES)
        {
            self.flush(w)?;
        }
        let nan = f64::NAN;
        let c = &out.calibration;
        let mut row = schema::FusedRow {
            t_ns: t,
            theta_hy_deg: out.theta_hy_deg.unwrap_or(nan),
            theta_g_deg: out.theta_g_deg.unwrap_or(nan),
            theta_acc_deg: out.theta_acc_deg.unwrap_or(nan),
            theta_r_deg: out.theta_r_deg.unwrap_or(nan),
            theta_gyro_deg: out.theta_gyro_deg.unwrap_or(nan),
            c1: c.c1,
            c2: c.c2,
            p: [c.p[0][0], c.p[0][1], c.p[1][1]],
            acc_weight: out.acc_weight.unwrap_or(nan),
            ..schema::FusedRow::default()
        };
        if let Some(i) = &out.innovation {
            row.zeta = i.zeta;
            row.s = [i.s[0][0], i.s[0][1], i.s[1][1]];
            row.nis = i.nis;
            row.r_used = i.r_used;
            row.gated = i.gated;
            row.norm_difference = i.norm_difference;
        }
        if out.theta_hy_deg.is_some()
            && let Some(thigh) =
                thigh_pose(input.q_thigh, self.s_thigh.as_ref(), out.acc_thigh_segment)
        {
            row.thigh_q = self.thigh_q.keep(quaternion(&thigh));
        }
        self.block.push(&row);
        self.tools.frame(w, &row)?;
        if let Some(h) = &out.health {
            self.health(w, h)?;
        }
        Ok(())
    }

    /// Writes the pending `/fusion/frames` block and the `/fusion/log` lines left.
    pub fn finish<W: std::io::Write>(&mut self, w: &mut SessionWriter<W>) -> Result<()> {
        self.flush(w)?;
        self.tools.finish(w)
    }

    /// Writes the pending `/fusion/frames` block, if any.
    pub fn flush<W: std::io::Write>(&mut self, w: &mut SessionWriter<W>) -> Result<()> {
        if let Some(first) = self.block.t_ns.first().copied() {
            w.write(derived::FRAMES, first, &self.block)?;
            self.block.clear();
        }
        Ok(())
    }

    /// Writes a health report as `/fusion/misalignment`, stamped at the window's end or, for
    /// the last window, at the last frame written when that comes first.
    pub fn health<W: std::io::Write>(
        &mut self,
        w: &mut SessionWriter<W>,
        h: &HealthReport,
    ) -> Result<()> {
        if let Some(f) = &h.figures {
            let t = self.last_frame_ns.map_or(h.t_end_ns, |l| h.t_end_ns.min(l));
            w.write(
                derived::MISALIGNMENT,
                t,
                &schema::Misalignment {
                    timestamp: Some(schema::timestamp_from_ns(t)),
                    value: f.value,
                    tilt_deg: f.tilt_deg,
                    frames: h.frames,
                },
            )?;
        }
        Ok(())
    }
}
