//! Fusing a session that has no goniometer: the IMU-only path (docs/fusion.md, "IMU-only
//! path"). The frames are made on the thigh IMU's clock, kneelog-fusion's `imu_only`
//! finds the zero pose, the joint axes and their signs, and the angle is the gyro baseline's
//! (Seel et al. 2014). `theta_hy` is that angle: there is nothing to fuse it with.

use std::path::Path;

use kneelog_fusion::baselines;
use kneelog_fusion::imu_only::{self, ImuOnlyFrame, ImuOnlySetup};
use kneelog_fusion::kalman::CalibrationState;
use kneelog_fusion::pipeline::{AlignmentResult, FrameFlags, FusedFrame, SensorFrame};
use kneelog_mcap::{AlignOptions, Aligner, Clock, Filter, SessionReader, meta};
use kneelog_schema as schema;

use super::derived_writer::DerivedWriter;
use super::read::to_sensor_frame;
use super::windows::FUSION_WARNING_LABEL;
use super::{
    FuseOptions, FuseSummary, ReferenceS, copy_attachments, copy_session_records, create_output,
    format_matrix, parse_matrix, sha256_file,
};
use crate::fusion_record::FusionRecord;
use crate::{Context, Error, ErrorKind, Result, derived};

/// `quality` of `kneelog.fusion` for a session fused without a goniometer.
pub const QUALITY_IMU_ONLY: &str = "imu_only";

/// The first warning of every IMU-only fusion (stderr, `/fusion/events`, `kneelog.fusion`).
pub const NOTE_IMU_ONLY: &str = "imu-only: no goniometer: theta_hy is the IMU-only angle (gyro integration about the identified joint axes, drift-corrected by the accelerometers), not a fusion";

/// Frames whose accelerometer quality is below this count as weakly backed.
const WEAK_QUALITY: f64 = 0.5;

/// Every frame of the session on the thigh IMU's clock.
fn imu_frames(reader: &SessionReader) -> Result<Vec<SensorFrame>> {
    let mut aligner = Aligner::with_clock(AlignOptions::default(), Clock::ThighImu);
    let mut out = Vec::new();
    for s in reader.samples(&Filter::default())? {
        aligner.push(s?, &mut |f| out.push(to_sensor_frame(&f)));
    }
    aligner.finish(&mut |f| out.push(to_sensor_frame(&f)));
    Ok(out)
}

/// The reference IMUs' sensor-to-segment rotations, when the session records them.
fn reference_alignment(reader: &SessionReader) -> Result<Option<ReferenceS>> {
    Ok(reader
        .metadata_record(meta::REFERENCE_ALIGNMENT)?
        .and_then(|m| {
            Some((
                parse_matrix(m.get("thigh_s")?)?,
                parse_matrix(m.get("shank_s")?)?,
            ))
        }))
}

/// What the derived channels of one IMU-only frame hold.
fn fused_frame(
    o: &ImuOnlyFrame,
    input: &SensorFrame,
    reference_s: Option<&ReferenceS>,
) -> FusedFrame {
    let theta_r_deg = match (input.q_thigh, input.q_shank, reference_s) {
        (Some(q1), Some(q2), Some((s1, s2))) => baselines::theta_r_deg(&q1, &q2, s1, s2),
        _ => None,
    };
    FusedFrame {
        t_ns: o.t_ns,
        theta_hy_deg: o.theta_deg,
        theta_prior_deg: None,
        theta_g_deg: None,
        theta_acc_deg: o.theta_acc_deg,
        theta_r_deg,
        theta_gyro_deg: o.theta_deg,
        calibration: CalibrationState {
            c1: f64::NAN,
            c2: f64::NAN,
            p: [[f64::NAN; 2]; 2],
        },
        innovation: None,
        health: None,
        acc_thigh_segment: o.acc_thigh_segment,
        acc_shank_segment: o.acc_shank_segment,
        flags: FrameFlags::default(),
        // How well the accelerometers back this frame's angle: the IMU-only counterpart of
        // the filter's accelerometer weight.
        acc_weight: o.quality.is_finite().then_some(o.quality),
    }
}

/// The warnings of an IMU-only fusion: the note first, then the setup's doubts and how much
/// of the session the accelerometers back.
fn warnings(setup: &ImuOnlySetup, out: &[ImuOnlyFrame]) -> Vec<String> {
    let mut w = vec![NOTE_IMU_ONLY.to_string()];
    w.extend(setup.warnings.iter().cloned());
    let with_angle: Vec<f64> = out
        .iter()
        .filter(|o| o.theta_deg.is_some())
        .map(|o| o.quality)
        .collect();
    if !with_angle.is_empty() {
        let n = with_angle.len() as f64;
        let mean = with_angle.iter().sum::<f64>() / n;
        let weak = with_angle.iter().filter(|q| **q < WEAK_QUALITY).count() as f64 / n;
        w.push(format!(
            "imu-only: accelerometer quality {mean:.2} on average; {:.0} % of the frames below {WEAK_QUALITY} (gyro integration alone there)",
            weak * 100.0
        ));
    }
    w
}

/// The `kneelog.fusion` record of an IMU-only fusion.
fn record(opts: &FuseOptions, setup: &ImuOnlySetup, warnings: &[String]) -> Result<FusionRecord> {
    let (a, b) = setup.pose_ns;
    Ok(FusionRecord {
        software_version: Some(env!("CARGO_PKG_VERSION").into()),
        method: Some(opts.method.as_str().into()),
        params: Some(
            opts.params
                .to_toml_string()
                .context("serialising parameters")?,
        ),
        static_window_ns: Some(format!("{a}..{b}")),
        flexion_window_ns: None,
        thigh_rotation: Some(format_matrix(&setup.rotations[0])),
        shank_rotation: Some(format_matrix(&setup.rotations[1])),
        forced: Some(opts.force.to_string()),
        quality: Some(QUALITY_IMU_ONLY.into()),
        warnings: Some(warnings.join("\n")),
        windows_source: Some("imu_only".into()),
        gyro_lag_ms: None,
        input_sha256: None,
    })
}

/// Fuses `input`, which has no goniometer, into `output` (the caller checked both).
pub(super) fn fuse_imu_only(
    input: &Path,
    output: &Path,
    opts: &FuseOptions,
    reader: &SessionReader,
    mut summary: FuseSummary,
) -> Result<FuseSummary> {
    let sha_input = input.to_path_buf();
    let input_sha = std::thread::spawn(move || sha256_file(&sha_input));
    let reference_s = reference_alignment(reader)?;
    let frames = imu_frames(reader)?;
    let (setup, out) = imu_only::estimate(&frames, &opts.params.seel, opts.params.gravity_mps2)
        .map_err(|e| {
            Error::new(
                ErrorKind::MissingInput,
                format!(
                    "{}: no {} channel, and no IMU-only angle either: {e}",
                    input.display(),
                    kneelog_mcap::topics::GONIOMETER
                ),
            )
        })?;
    summary.warnings = warnings(&setup, &out);
    let t0 = reader.start_ns()?.unwrap_or(0);
    let (p0, p1) = setup.pose_ns;
    let ax = |j: [f64; 3]| format!("[{:.3}, {:.3}, {:.3}]", j[0], j[1], j[2]);
    summary.notes.push(format!(
        "imu-only: zero pose {:.2}..{:.2} s ({}, the units' gravity {:.1} deg apart); joint axes thigh {} shank {} (Seel residual {:.3} rad/s over {} frames, pairing contrast {:.2})",
        p0.saturating_sub(t0) as f64 * 1e-9,
        p1.saturating_sub(t0) as f64 * 1e-9,
        if setup.pose_quiet { "quiet" } else { "calm movement" },
        setup.pose_alike_deg,
        ax(setup.axes.j1),
        ax(setup.axes.j2),
        setup.axes.rms_rad_s,
        setup.axes.frames,
        setup.pairing_contrast
    ));

    let mut w = create_output(output, opts)?;
    copy_session_records(reader, &mut w)?;
    copy_attachments(reader, &mut w)?;
    let t_first = frames.first().map_or(0, |f| f.t_ns);
    let mut alignment = AlignmentResult::from_rotations(setup.rotations[0], setup.rotations[1]);
    (alignment.static_start_ns, alignment.static_end_ns) = setup.pose_ns;
    let tools = super::foxglove::for_session(reader)?;
    let mut sink = DerivedWriter::new(reference_s.map(|s| s.0), tools);
    sink.alignment(
        &mut w,
        &alignment,
        reference_s.as_ref(),
        t_first,
        (setup.pose_ns, (0, 0)),
        None,
    )?;
    for text in &summary.warnings {
        let e = schema::SessionEvent {
            timestamp: Some(schema::timestamp_from_ns(t_first)),
            kind: schema::session_event::Kind::Mark as i32,
            label: FUSION_WARNING_LABEL.into(),
            detail: text.clone(),
        };
        sink.event(&mut w, t_first, &e, super::derived_writer::Level::Warning)?;
    }

    // Input messages and derived frames interleaved in time, so the output's chunks stay in
    // time order as the main path's do.
    let mut next = 0;
    for m in reader.messages(&Filter::default())? {
        let m = m?;
        if derived::is_derived(&m.channel.topic) {
            summary.replaced += 1;
            continue;
        }
        while next < out.len() && out[next].t_ns < m.log_time_ns {
            sink.frame(
                &mut w,
                &frames[next],
                &fused_frame(&out[next], &frames[next], reference_s.as_ref()),
            )?;
            next += 1;
        }
        w.write_raw(&m.channel, m.log_time_ns, m.publish_time_ns, &m.data)?;
        summary.copied += 1;
    }
    for (o, f) in out[next..].iter().zip(&frames[next..]) {
        sink.frame(&mut w, f, &fused_frame(o, f, reference_s.as_ref()))?;
    }
    sink.finish(&mut w)?;
    summary.frames = out.len() as u64;

    let mut rec = record(opts, &setup, &summary.warnings)?;
    let input_sha = input_sha
        .join()
        .map_err(|_| Error::msg("internal: the hashing thread panicked"))??;
    rec.input_sha256 = Some(input_sha);
    w.write_metadata(meta::FUSION, &rec.to_fields())?;
    let (file, _) = w.finish_into_inner().context("finishing the output")?;
    file.finish()
        .with_context(|| format!("writing {}", output.display()))?;
    Ok(summary)
}
