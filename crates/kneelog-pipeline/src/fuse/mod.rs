//! Fusing one session: the paper's method end to end. The accelerometers are aligned from
//! the static and calibration-flexion windows, the filter runs over every frame, and a copy
//! of the session is written with the derived channels added (replaced, when the input was
//! fused). The fusion itself is kneelog-fusion; this is its I/O.

use std::collections::{BTreeSet, VecDeque};
use std::io::Read;
use std::path::Path;

use kneelog_fusion::alignment::Checks;
use kneelog_fusion::detect::Detector;
use kneelog_fusion::goniometer::TwoPointCalibration;
use kneelog_fusion::joint_position::{self, Compensator, JointPosition};
use kneelog_fusion::method::{Method, MethodFuser};
use kneelog_fusion::params::Params;
use kneelog_fusion::pipeline::{AlignmentResult, FusedFrame, SensorFrame};
use kneelog_fusion::realign::Realigner;
use kneelog_mcap::{
    AlignOptions, Aligner, Filter, Frame, SessionReader, SessionWriter, WriterOptions, meta,
};
use kneelog_schema as schema;
use nalgebra::Matrix3;
use sha2::{Digest, Sha256};

use crate::fusion_record::FusionRecord;
use crate::{Context, Error, ErrorKind, Result, derived};

mod derived_writer;
mod foxglove;
mod imu_only;
pub mod read;
mod step;
pub mod windows;

use derived_writer::DerivedWriter;
use read::to_sensor_frame;
use read::{PreparedChunk, ReadItem};
use step::{SlipWatch, Step, static_only_alignment};
pub use windows::FUSION_WARNING_LABEL;
use windows::Windows;

/// Options of one fuse job (what the CLI flags become).
#[derive(Debug, Clone)]
pub struct FuseOptions {
    /// Parameters (defaults when not given).
    pub params: Params,
    /// Static window override, seconds from the session start.
    pub static_window: Option<(f64, f64)>,
    /// Flexion window override, seconds from the session start.
    pub flexion_window: Option<(f64, f64)>,
    /// Continue past a failed alignment check.
    pub force: bool,
    /// Refuse instead of degrading (no windows, failed alignment checks).
    pub strict: bool,
    /// Which fusion method runs after the alignment.
    pub method: Method,
    /// Write the output with direct I/O where the file system allows it (the CLI's
    /// `KNEELOG_NO_DIRECT_IO` turns it off); the bytes written are the same either way.
    pub direct_io: bool,
    /// Write message indexes after every chunk, the input's copied chunks included
    /// ([`WriterOptions::message_indexes`]). Default on: a fused file is what people open in
    /// Foxglove, and topic reads of the derived channels skip the input's chunks by them.
    pub message_indexes: bool,
    /// zstd level of the derived channels' chunks (the input's are copied as they are).
    /// Default [`DERIVED_ZSTD_LEVEL`].
    pub zstd_level: i32,
}

impl Default for FuseOptions {
    fn default() -> Self {
        Self {
            params: Params::default(),
            static_window: None,
            flexion_window: None,
            force: false,
            strict: false,
            method: Method::default(),
            direct_io: true,
            message_indexes: true,
            zstd_level: DERIVED_ZSTD_LEVEL,
        }
    }
}

/// What a fuse job did, and what its caller should tell the user.
#[derive(Debug, Clone, Default)]
pub struct FuseSummary {
    /// Frames fused.
    pub frames: u64,
    /// Input messages copied.
    pub copied: u64,
    /// Derived messages of the input dropped (they are derived again).
    pub replaced: u64,
    /// Measurement updates skipped by the gate.
    pub gated: u64,
    /// Automatic re-alignments after a sensor slipped.
    pub realignments: u64,
    /// Repairs the reader made to open the input (a damaged summary read past by a linear
    /// scan): the output is complete, but the input wants `kneelog recover`.
    pub reader_notes: Vec<String>,
    /// What is weak about this fusion (also in `/fusion/events` and `kneelog.fusion`).
    pub warnings: Vec<String>,
    /// Remarks that change nothing (e.g. a poorly defined angle that does not move theta).
    pub notes: Vec<String>,
}

/// SHA-256 of a file, hex, streamed.
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Parses a row-major 3x3 matrix written as 9 comma-separated numbers (`meta::parse_matrix`).
pub fn parse_matrix(s: &str) -> Option<Matrix3<f64>> {
    meta::parse_matrix(s).map(|rows| Matrix3::from_row_slice(rows.as_flattened()))
}

/// Formats a matrix row-major for `kneelog.fusion` (Display, not `meta::format_matrix`'s
/// Debug form: fused files have always been written this way).
fn format_matrix(m: &Matrix3<f64>) -> String {
    (0..3)
        .flat_map(|r| (0..3).map(move |c| (r, c)))
        .map(|(r, c)| format!("{}", m[(r, c)]))
        .collect::<Vec<_>>()
        .join(",")
}

/// The reference IMUs' sensor-to-segment rotations (thigh, shank), when the session has them.
pub type ReferenceS = (Matrix3<f64>, Matrix3<f64>);

/// The session's goniometer calibration (Eq. 4) and reference alignment, read before any
/// frame: without the calibration there is no theta_g to fuse.
fn session_inputs(
    input: &Path,
    reader: &SessionReader,
) -> Result<(TwoPointCalibration, Option<ReferenceS>)> {
    // The frames are built on the goniometer's clock: without it there is nothing to fuse
    // (`--strict` refuses; otherwise fuse_file took the IMU-only path before this), which is
    // a missing input, not an alignment failure.
    if reader.channel(kneelog_mcap::topics::GONIOMETER).is_none() {
        return Err(Error::new(
            ErrorKind::MissingInput,
            format!(
                "{}: no {} channel: fuse needs the goniometer (the accelerometers are aligned and the filter runs on its readings); without --strict it writes the IMU-only angle instead",
                input.display(),
                kneelog_mcap::topics::GONIOMETER
            ),
        ));
    }
    let (calib, reference_s) = calibration_records(reader)?;
    let calib = calib.ok_or_else(|| {
        Error::new(
            ErrorKind::MissingInput,
            format!(
                "{}: no `{}` metadata record: the goniometer's two-point calibration (theta1_deg, delta_r1, theta2_deg, delta_r2) is needed",
                input.display(),
                meta::GONIOMETER_CALIBRATION
            ),
        )
    })?;
    Ok((calib, reference_s))
}

/// The goniometer's two-point calibration (Eq. 4) of a `kneelog.goniometer_calibration`
/// record's fields.
pub fn two_point_calibration(
    fields: &std::collections::BTreeMap<String, String>,
) -> std::result::Result<TwoPointCalibration, meta::MetaError> {
    let c = meta::GoniometerCalibration::from_fields(fields)?;
    Ok(TwoPointCalibration {
        theta1_deg: c.theta1_deg,
        delta_r1: c.delta_r1,
        theta2_deg: c.theta2_deg,
        delta_r2: c.delta_r2,
    })
}

/// The session's goniometer calibration (Eq. 4) and the reference IMUs' sensor-to-segment
/// rotations, from their metadata records: `None` for an absent record, an error for a
/// calibration that does not parse (a reference alignment that does not parse is left out:
/// only the evaluation against the reference needs it).
pub fn calibration_records(
    reader: &SessionReader,
) -> Result<(Option<TwoPointCalibration>, Option<ReferenceS>)> {
    let calib = match reader.metadata_record(meta::GONIOMETER_CALIBRATION)? {
        None => None,
        Some(fields) => Some(two_point_calibration(&fields).map_err(|e| {
            let kind = match e {
                meta::MetaError::Missing { .. } => ErrorKind::MissingInput,
                meta::MetaError::Invalid { .. } => ErrorKind::Failure,
            };
            Error::new(kind, e.to_string())
        })?),
    };
    let matrix = |m: &[[f64; 3]; 3]| Matrix3::from_row_slice(m.as_flattened());
    let reference_s = reader
        .metadata_record(meta::REFERENCE_ALIGNMENT)?
        .and_then(|m| meta::ReferenceAlignment::from_fields(&m).ok())
        .map(|r| (matrix(&r.thigh_s), matrix(&r.shank_s)));
    Ok((calib, reference_s))
}

/// The alignment the filter starts from, and how far it can be trusted.
struct Aligned {
    alignment: AlignmentResult,
    /// Continued past a failed check because of `--force`.
    forced: bool,
    /// The alignment could not be computed: the accelerometers and gyros are left out.
    gonio_only: bool,
}

/// Eq. 5-6 over the windows. Without `--strict` a failed quality check is a warning, and an
/// alignment that cannot be computed at all leaves the goniometer alone.
fn align_session(
    w: &Windows,
    calib: &TwoPointCalibration,
    opts: &FuseOptions,
    t0: u64,
    summary: &mut FuseSummary,
) -> Result<Aligned> {
    let checks = if opts.strict {
        Checks::Strict
    } else {
        Checks::Lenient
    };
    let (static_w, flex_w) = (w.static_w, w.flex_w);
    match windows::align_windows(w, calib, &opts.params, checks) {
        Ok(a) => {
            summary
                .warnings
                .extend(a.warnings.iter().map(|w| w.to_string()));
            summary.notes.extend(a.notes.iter().cloned());
            Ok(Aligned {
                alignment: a.result,
                forced: false,
                gonio_only: false,
            })
        }
        Err(e) if !opts.strict && !opts.force => {
            summary.warnings.push(format!(
                "{e}; the accelerometers are left out and the fused angle is the goniometer's alone"
            ));
            Ok(Aligned {
                alignment: static_only_alignment(&w.static_frames),
                forced: false,
                gonio_only: true,
            })
        }
        Err(e) if opts.force => {
            summary
                .notes
                .push(format!("{e}; continuing because of --force"));
            Ok(Aligned {
                alignment: static_only_alignment(&w.static_frames),
                forced: true,
                gonio_only: false,
            })
        }
        Err(e) => Err(Error::new(
            ErrorKind::Alignment,
            format!(
                "alignment failed: {e}\n  windows used: static {:.2}..{:.2} s, flexions {:.2}..{:.2} s from the start.\n  \
                 Choose them by hand with --static-window / --flexion-window, or continue anyway with --force.",
                (static_w.0 - t0) as f64 / 1e9,
                (static_w.1 - t0) as f64 / 1e9,
                (flex_w.0 - t0) as f64 / 1e9,
                (flex_w.1 - t0) as f64 / 1e9
            ),
        )),
    }
}

/// The filter and, for the kneelog method, its slip watch. The paper's method stays the
/// paper's: only `kneelog` watches for slips (and not without the accelerometers).
fn start_fusion(
    a: &Aligned,
    calib: &TwoPointCalibration,
    opts: &FuseOptions,
    reference_s: Option<ReferenceS>,
) -> Result<Step> {
    let alignment = &a.alignment;
    let fuser = MethodFuser::new(opts.method, alignment, calib, &opts.params, reference_s)
        .context("starting the filter")?;
    let watch = if opts.method == Method::Kneelog && opts.params.realign.enabled && !a.gonio_only {
        let nominal = calib
            .coefficients()
            .context("nominal goniometer calibration")?;
        let rotations = Some((alignment.thigh.rotation, alignment.shank.rotation));
        let mut det = Detector::new(
            &opts.params.detect,
            opts.params.gravity_mps2,
            nominal,
            rotations,
        )
        .context("starting the window detector")?;
        det.set_alignment(rotations);
        Some(SlipWatch {
            det,
            re: Realigner::new(&opts.params, calib).context("starting the slip watch")?,
            wins: Vec::new(),
        })
    } else {
        None
    };
    Ok(Step {
        fuser,
        watch,
        gonio_only: a.gonio_only,
        events: Vec::new(),
        realignments: 0,
        compensator: None,
        ready: Vec::new(),
    })
}

/// The sensor positions relative to the joint centre (`joint_position`) from the first
/// `estimate_s` of the session, when the method compensates and both gyroscopes are
/// recorded; why there is none goes into `notes` (the accelerations are then left as measured).
fn estimate_joint_position(
    reader: &SessionReader,
    opts: &FuseOptions,
    t0: u64,
    notes: &mut Vec<String>,
) -> Result<Option<JointPosition>> {
    let p = &opts.params.joint_position;
    let gyros = [
        kneelog_mcap::topics::THIGH_GYRO,
        kneelog_mcap::topics::SHANK_GYRO,
    ]
    .iter()
    .all(|t| reader.channel(t).is_some());
    if !p.enabled || !gyros || (opts.method == Method::Tognetti2015 && !p.paper_method) {
        return Ok(None);
    }
    let end = t0.saturating_add((p.estimate_s * 1e9).round() as u64);
    let samples = joint_position::samples_from_frames(&windows::frames_in(reader, t0, end)?, p);
    match joint_position::estimate(&samples, p) {
        Ok(jp) => Ok(Some(jp)),
        Err(e) => {
            notes.push(format!(
                "{e}: the accelerations are not moved to the joint centre"
            ));
            Ok(None)
        }
    }
}

/// The fuse note giving the estimated lever arms in the segment frames.
fn joint_position_note(jp: &JointPosition, a: &AlignmentResult) -> String {
    let cm = |r: &Matrix3<f64>, o: [f64; 3]| {
        let v = r * nalgebra::Vector3::from(o) * 100.0;
        format!("({:.1}, {:.1}, {:.1}) cm", v.x, v.y, v.z)
    };
    format!(
        "joint centre from {} frames of motion: thigh sensor at {}, shank sensor at {} (segment x, y, z; sd {:.1} / {:.1} cm); norm residual {:.2} -> {:.2} m/s^2 RMS: accelerations moved to the joint centre",
        jp.samples,
        cm(&a.thigh.rotation, jp.thigh_m),
        cm(&a.shank.rotation, jp.shank_m),
        jp.sd_m[0] * 100.0,
        jp.sd_m[1] * 100.0,
        jp.residual_rms_zero_mps2,
        jp.residual_rms_mps2
    )
}

/// The `kneelog.fusion` record without what is only known at the end (gyro lag, input hash).
fn fusion_record(
    opts: &FuseOptions,
    w: &Windows,
    a: &Aligned,
    warnings: &[String],
) -> Result<FusionRecord> {
    // Written only when something is weak, so a clean fusion's metadata is as it was.
    let weak = a.gonio_only || !warnings.is_empty();
    let quality = if a.gonio_only {
        "goniometer_only"
    } else {
        "degraded"
    };
    Ok(FusionRecord {
        software_version: Some(env!("CARGO_PKG_VERSION").into()),
        method: Some(opts.method.as_str().into()),
        params: Some(
            opts.params
                .to_toml_string()
                .context("serialising parameters")?,
        ),
        static_window_ns: Some(format!("{}..{}", w.static_w.0, w.static_w.1)),
        flexion_window_ns: Some(format!("{}..{}", w.flex_w.0, w.flex_w.1)),
        thigh_rotation: Some(format_matrix(&a.alignment.thigh.rotation)),
        shank_rotation: Some(format_matrix(&a.alignment.shank.rotation)),
        forced: Some(a.forced.to_string()),
        quality: weak.then(|| quality.into()),
        warnings: weak.then(|| warnings.join("\n")),
        windows_source: Some(w.source.as_str().into()),
        gyro_lag_ms: None,
        input_sha256: None,
    })
}

/// zstd level of the output's own (derived-channel) chunks: one of zstd's fast levels.
pub const DERIVED_ZSTD_LEVEL: i32 = -4;

/// Log-time span of the output's own (derived-channel) chunks, ns.
const DERIVED_CHUNK_NS: u64 = 5_000_000_000;

/// Creates the output writer. Writes run on a thread of their own: the kernel's page-cache
/// copy of a 5 GB day is 8-13 s of system time on our machines, which would otherwise land
/// on the fusing thread.
fn create_output(output: &Path, opts: &FuseOptions) -> Result<Output> {
    SessionWriter::create_background(
        output,
        WriterOptions {
            background_compression: true,
            // Only the derived channels go through this writer's chunks (input chunks are
            // copied as they are): longer chunks mean fewer hand-overs to the compressing
            // thread and a smaller chunk index; crash safety does not apply to a fuse.
            chunk_duration_ns: DERIVED_CHUNK_NS,
            // Derived data is mostly floats, which zstd hardly compresses (to ~80 %): its
            // fast level -4 makes a fused hour 3 % larger than level 1 (213.4 vs 207.5 MB) for
            // ~45 % fewer compression instructions (docs/performance.md).
            zstd_level: opts.zstd_level,
            direct_io: opts.direct_io,
            message_indexes: opts.message_indexes,
            ..WriterOptions::default()
        },
    )
    .with_context(|| format!("creating {}", output.display()))
}

/// The writer fuse writes through.
type Output = SessionWriter<kneelog_mcap::BackgroundFile>;

/// Channels of the input sorted by what fuse does with them.
struct ChannelPlan {
    /// Derived channels of an earlier fuse: dropped (they are derived again).
    derived: BTreeSet<u16>,
    /// Channels the fusion never reads (the simulator's truth): copied, not decoded.
    unused: BTreeSet<u16>,
    /// Whole input chunks can be copied (they are in time order).
    verbatim: bool,
}

/// Copies the input's channels, metadata (except an earlier `kneelog.fusion`) and
/// attachments to the output. Input channels keep their ids so whole chunks can be copied.
fn copy_session_records(reader: &SessionReader, w: &mut Output) -> Result<ChannelPlan> {
    let derived_ids: BTreeSet<u16> = reader
        .channel_ids()
        .iter()
        .filter(|(_, _, c)| derived::is_derived(&c.topic))
        .map(|(id, _, _)| *id)
        .collect();
    let unused: BTreeSet<u16> = reader
        .channel_ids()
        .iter()
        .filter(|(_, _, c)| c.topic == kneelog_mcap::topics::TRUTH_KNEE_ANGLE)
        .map(|(id, _, _)| *id)
        .collect();
    let verbatim = reader.chunks_in_time_order();
    if verbatim {
        let keep: Vec<_> = reader
            .channel_ids()
            .into_iter()
            .filter(|(id, _, _)| !derived_ids.contains(id))
            .collect();
        w.adopt_channels(&keep)?;
    }
    for (name, fields) in reader.metadata()? {
        if name != meta::FUSION {
            w.write_metadata(&name, &fields)?;
        }
    }
    Ok(ChannelPlan {
        derived: derived_ids,
        unused,
        verbatim,
    })
}

/// Attachments travel with the session (one at a time: they may be large).
fn copy_attachments(reader: &SessionReader, w: &mut Output) -> Result<()> {
    for a in reader.attachments() {
        let data = reader
            .attachment_data(a)
            .with_context(|| format!("reading attachment `{}`", a.name))?;
        w.write_attachment(&a.name, &a.media_type, a.log_time_ns, &data)?;
    }
    Ok(())
}

/// Fuses `input` into `output`.
pub fn fuse_file(input: &Path, output: &Path, opts: &FuseOptions) -> Result<FuseSummary> {
    crate::output::refuse_input(output, &[input])?;
    let reader =
        SessionReader::open(input).with_context(|| format!("opening {}", input.display()))?;
    let mut summary = FuseSummary {
        reader_notes: reader.notes(),
        ..FuseSummary::default()
    };
    if let Some(off) = reader.truncated_at() {
        summary.warnings.push(format!(
            "the input is cut at byte {off} of {} (a crashed recording?): fused up to the cut; `kneelog recover` rewrites it whole",
            reader.file_len()
        ));
    }
    if !opts.strict && reader.channel(kneelog_mcap::topics::GONIOMETER).is_none() {
        return imu_only::fuse_imu_only(input, output, opts, &reader, summary);
    }
    let (calib, reference_s) = session_inputs(input, &reader)?;
    // Hashing reads the whole input: it runs beside the fusion and is written at the end.
    let sha_input = input.to_path_buf();
    let input_sha = std::thread::spawn(move || sha256_file(&sha_input));

    let t0 = reader.start_ns()?.unwrap_or(0);
    let mut win = windows::choose_windows(&reader, &calib, opts, t0, &mut summary.warnings)?;
    let joint = estimate_joint_position(&reader, opts, t0, &mut summary.notes)?;
    if let Some(jp) = &joint {
        let p = &opts.params.joint_position;
        // Eq. 5's pose is static, where the terms vanish: compensating it adds only the
        // gyro derivative's noise (measured: worse alignments on quiet-but-not-still stands).
        win.flex_frames = joint_position::compensate_frames(&win.flex_frames, jp, p);
    }
    let aligned = align_session(&win, &calib, opts, t0, &mut summary)?;
    // Along the knee axis the motion defines the positions least (measured: compensating
    // with the in-plane parts alone is better on walking).
    let a = &aligned.alignment;
    let joint = joint
        .filter(|_| !aligned.gonio_only)
        .map(|jp| jp.in_knee_plane(&a.thigh.rotation, &a.shank.rotation));
    let mut fuser = start_fusion(&aligned, &calib, opts, reference_s)?;
    if let Some(jp) = &joint {
        summary
            .notes
            .push(joint_position_note(jp, &aligned.alignment));
        fuser.compensator = Some(Compensator::new(jp, &opts.params.joint_position));
    }

    let mut w = create_output(output, opts)?;
    let plan = copy_session_records(&reader, &mut w)?;
    let mut fusion_meta = fusion_record(opts, &win, &aligned, &summary.warnings)?;
    copy_attachments(&reader, &mut w)?;

    let tools = foxglove::for_session(&reader)?;
    let mut sink = DerivedWriter::new(reference_s.map(|s| s.0), tools);
    sink.alignment(
        &mut w,
        &aligned.alignment,
        reference_s.as_ref(),
        win.flex_w.1,
        (win.static_w, win.flex_w),
        joint.as_ref(),
    )?;
    if let Some(e) = &win.auto_event {
        sink.event(&mut w, win.flex_w.1, e, derived_writer::Level::Info)?;
    }
    for text in &summary.warnings {
        let e = schema::SessionEvent {
            timestamp: Some(schema::timestamp_from_ns(win.flex_w.1)),
            kind: schema::session_event::Kind::Mark as i32,
            label: FUSION_WARNING_LABEL.into(),
            detail: text.clone(),
        };
        sink.event(&mut w, win.flex_w.1, &e, derived_writer::Level::Warning)?;
    }

    let mut run = Run {
        w: &mut w,
        fuser: &mut fuser,
        sink: &mut sink,
        inputs: VecDeque::new(),
        outputs: Vec::new(),
        frames: 0,
    };
    let (copied, replaced) = if plan.verbatim {
        run.copy_chunks(&reader, &plan)?
    } else {
        run.copy_messages(&reader, &plan)?
    };
    let last_health = run.fuser.finish(&mut run.outputs)?;
    run.emit()?;
    run.fuser.write_events(run.w, run.sink)?;
    summary.frames = run.frames;
    summary.copied = copied;
    summary.replaced = replaced;
    summary.realignments = fuser.realignments;
    sink.finish(&mut w)?;
    if let Some(h) = last_health {
        sink.health(&mut w, &h)?;
    }
    summary.gated = fuser.fuser.gated();
    if let Some(lag) = fuser.fuser.gyro_lag_s() {
        // Engineers debugging a band read the clock offset between gyros and goniometer here.
        fusion_meta.gyro_lag_ms = Some(format!("{:.2}", lag * 1e3));
    }
    let input_sha = input_sha
        .join()
        .map_err(|_| Error::msg("internal: the hashing thread panicked"))??;
    fusion_meta.input_sha256 = Some(input_sha);
    let skipped = reader.skipped();
    if !skipped.is_empty() {
        // Damaged chunks are found only when read: the record says what the fusion lacks.
        let mut lines: Vec<String> = fusion_meta.warning_lines();
        lines.extend(skipped.iter().cloned());
        fusion_meta.warnings = Some(lines.join("\n"));
        fusion_meta.quality.get_or_insert_with(|| "degraded".into());
        summary.reader_notes = reader.notes();
    }
    w.write_metadata(meta::FUSION, &fusion_meta.to_fields())?;
    let (file, _) = w.finish_into_inner().context("finishing the output")?;
    file.finish()
        .with_context(|| format!("writing {}", output.display()))?;
    Ok(summary)
}

/// The frame loop's state: frames go in, fused frames come out (late, for a smoothing
/// method: the inputs wait in `inputs` until their output comes).
struct Run<'a> {
    w: &'a mut Output,
    fuser: &'a mut Step,
    sink: &'a mut DerivedWriter,
    inputs: VecDeque<SensorFrame>,
    outputs: Vec<FusedFrame>,
    frames: u64,
}

impl Run<'_> {
    /// One aligned frame into the fusion.
    fn push(&mut self, input: SensorFrame) -> Result<()> {
        self.inputs.push_back(input);
        self.fuser.push(&input, &mut self.outputs)?;
        self.frames += 1;
        Ok(())
    }

    /// Writes the fused frames that are out, each with its input.
    fn emit(&mut self) -> Result<()> {
        // By reference: both kinds of frame are a few hundred bytes, and this runs per frame.
        for out in self.outputs.iter() {
            let input = self
                .inputs
                .front()
                .filter(|i| i.t_ns == out.t_ns)
                .ok_or_else(|| {
                    Error::msg(format!(
                        "internal: fused frame {} ns has no input",
                        out.t_ns
                    ))
                })?;
            self.sink.frame(self.w, input, out)?;
            self.inputs.pop_front();
        }
        self.outputs.clear();
        Ok(())
    }

    /// The fast path: input chunks go to the output as they are (no re-compression); only
    /// chunks holding derived channels of an earlier fuse are rewritten. A second thread
    /// reads, decompresses and decodes the next chunks while this one fuses and writes
    /// (docs/performance.md); the output is the same bytes either way, because every write
    /// still happens here, in chunk order. Returns the messages copied and replaced.
    fn copy_chunks(&mut self, reader: &SessionReader, plan: &ChannelPlan) -> Result<(u64, u64)> {
        let (mut copied, mut replaced) = (0, 0);
        std::thread::scope(|scope| -> Result<()> {
            // Chunks travel in batches: every hand-over between threads costs a wake-up,
            // which on this kind of VM is tens of microseconds.
            let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<Result<ReadItem>>>(2);
            let read_ahead = std::thread::Builder::new()
                .name("kneelog-read".into())
                .spawn_scoped(scope, move || read::read_ahead(reader, plan, tx));
            read_ahead.context("starting the reading thread")?;
            for item in rx.into_iter().flatten() {
                let p = match item? {
                    ReadItem::Chunk(p) => p,
                    ReadItem::Tail(frames) => {
                        for input in frames {
                            self.push(input)?;
                        }
                        continue;
                    }
                };
                self.chunk(*p, plan, &mut copied, &mut replaced)?;
            }
            Ok(())
        })?;
        Ok((copied, replaced))
    }

    /// One prepared input chunk: copied (or its kept messages rewritten), its frames fused.
    fn chunk(
        &mut self,
        p: PreparedChunk<'_>,
        plan: &ChannelPlan,
        copied: &mut u64,
        replaced: &mut u64,
    ) -> Result<()> {
        let c = &p.chunk;
        *copied += p.copied;
        *replaced += p.replaced;
        if p.rewrite {
            for v in &c.message_views()? {
                if !plan.derived.contains(&v.channel_id) {
                    self.w
                        .write_raw(v.channel, v.log_time_ns, v.publish_time_ns, v.data)?;
                }
            }
        }
        for input in p.frames {
            self.push(input)?;
        }
        if !p.rewrite {
            self.w.copy_chunk(c)?;
        }
        self.emit()?;
        self.fuser.write_events(self.w, self.sink)
    }

    /// The general path (chunks out of time order): message by message, in log-time order.
    fn copy_messages(&mut self, reader: &SessionReader, plan: &ChannelPlan) -> Result<(u64, u64)> {
        let (mut copied, mut replaced) = (0, 0);
        let mut aligner = Aligner::new(AlignOptions::default());
        let mut pending: Vec<Frame> = Vec::new();
        for m in reader.messages(&Filter::default())? {
            let m = m?;
            if derived::is_derived(&m.channel.topic) {
                replaced += 1;
                continue;
            }
            self.w
                .write_raw(&m.channel, m.log_time_ns, m.publish_time_ns, &m.data)?;
            copied += 1;
            if !plan.unused.contains(&m.channel_id)
                && let Some(s) = kneelog_mcap::decode_sample(&m)?
            {
                aligner.push(s, &mut |f| pending.push(f));
            }
            for f in pending.drain(..) {
                self.push(to_sensor_frame(&f))?;
            }
            self.emit()?;
            self.fuser.write_events(self.w, self.sink)?;
        }
        aligner.finish(&mut |f| pending.push(f));
        for f in pending.drain(..) {
            self.push(to_sensor_frame(&f))?;
        }
        Ok((copied, replaced))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrices_parse_row_major() {
        let m = parse_matrix("1,2,3,4,5,6,7,8,9").expect("parses");
        assert_eq!(m[(0, 1)], 2.0);
        assert_eq!(m[(1, 0)], 4.0);
        assert_eq!(parse_matrix(&format_matrix(&m)), Some(m));
        assert!(parse_matrix("1,2,3").is_none());
        assert!(parse_matrix("1,2,3,4,5,6,7,8,NaN").is_none());
    }
}
