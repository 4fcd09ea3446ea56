//! Which stretches of a session calibrate the alignment: the operator's windows (flags or
//! `/events`), else a static stand and slow flexions found in the data, else (degrading)
//! the session's quietest second (or half second) and all of its movement. Batch fuse's up-to-date check
//! asks the same functions, so both sides pick windows one way.

use kneelog_fusion::alignment::axis::axes_from_frames;
use kneelog_fusion::alignment::session::SEATED_MIN_DEG;
use kneelog_fusion::alignment::{Aligned, AlignmentError, Checks, SessionFit, calibrate};
use kneelog_fusion::detect::{DetectedWindow, Detector, WindowKind, choice_frames, choose};
use kneelog_fusion::goniometer::TwoPointCalibration;
use kneelog_fusion::params::Params;
use kneelog_fusion::pipeline::{SensorFrame, align_with};
use kneelog_mcap::{AlignOptions, Aligner, EventKind, Filter, Frame, SessionReader};
use kneelog_schema as schema;

use super::FuseOptions;
use super::read::to_sensor_frame;
mod pose;
use crate::{Context, Error, ErrorKind, Result};

/// Frames of `[start, end)` ns, aligned in time (with a margin so edges interpolate).
pub(crate) fn frames_in(reader: &SessionReader, start: u64, end: u64) -> Result<Vec<SensorFrame>> {
    let margin = 200_000_000;
    let mut aligner = Aligner::new(AlignOptions::default());
    let mut out = Vec::new();
    let mut keep = |f: Frame| {
        if f.t_ns >= start && f.t_ns < end {
            out.push(to_sensor_frame(&f));
        }
    };
    let (from, to) = (start.saturating_sub(margin), end.saturating_add(margin));
    if reader.chunks_in_time_order() {
        super::read::window_samples(reader, from, to, &mut |s| aligner.push(s, &mut keep))?;
    } else {
        for s in reader.samples(&Filter {
            topics: None,
            start_ns: Some(from),
            end_ns: Some(to),
        })? {
            aligner.push(s?, &mut keep);
        }
    }
    aligner.finish(&mut keep);
    Ok(out)
}

/// How far into a session the window detector looks for a stand and flexions, s.
const AUTO_SEARCH_S: f64 = 1800.0;

/// Label of the `/fusion/events` marks that say what is weak about a fusion.
pub const FUSION_WARNING_LABEL: &str = "fusion_warning";

/// Length of the quiet stretch [`fallback_windows`] takes as the static pose, s (at least
/// `min_static_frames` frames).
const FALLBACK_STATIC_S: f64 = 1.0;

/// The shorter stretch [`fallback_windows`] takes when no [`FALLBACK_STATIC_S`] one is
/// quiet (each accelerometer's spread within `detect.static_max_std_mps2`), s.
const FALLBACK_SHORT_S: f64 = 0.5;

/// At most this many frames go into Eq. 6 over a session's movement (evenly thinned), so
/// the alignment's cost does not grow with the session.
const FALLBACK_MAX_DYNAMIC_FRAMES: usize = 60_000;

/// Windows for a session with neither recorded nor detectable calibration windows: the
/// static pose from its quietest [`FALLBACK_STATIC_S`], else [`FALLBACK_SHORT_S`] when no
/// longer stretch is quiet (preferring a straight knee, since Eq. 5 assumes upright segments), and Eq. 6 over all of its movement in the first
/// [`AUTO_SEARCH_S`]. Says so in `warnings`. None when the session has too few frames with
/// a goniometer reading and both accelerations.
fn fallback_windows(
    reader: &SessionReader,
    calib: &TwoPointCalibration,
    params: &Params,
    t0: u64,
    warnings: &mut Vec<String>,
) -> Result<Option<FoundWindows>> {
    let nominal = calib
        .coefficients()
        .context("nominal goniometer calibration")?;
    let end = t0.saturating_add((AUTO_SEARCH_S * 1e9).round() as u64);
    let frames: Vec<SensorFrame> = frames_in(reader, t0, end)?
        .into_iter()
        .filter(|f| {
            let fin = |v: Option<[f64; 3]>| v.is_some_and(|v| v.iter().all(|x| x.is_finite()));
            f.delta_r.is_finite() && fin(f.acc_thigh) && fin(f.acc_shank)
        })
        .collect();
    let a = &params.alignment;
    if frames.len() < a.min_static_frames.max(2) {
        return Ok(None);
    }
    let n = frames.len();
    let pre = prefix_sums(&frames, &nominal);
    let times: Vec<u64> = frames.iter().map(|f| f.t_ns).collect();
    let scan = |len_s: f64| quietest(&times, &pre, len_s, a, params.gravity_mps2);
    // The longer window averages more, but only a quiet one is a pose: a session without
    // a stand (a Timed Up and Go) holds the knee straight only between rising and walking
    // off, and a second there takes in the end of the rise, the knee still flexed.
    let long = scan(FALLBACK_STATIC_S);
    let best = match long {
        Some(q) if q.max_std <= params.detect.static_max_std_mps2 => long,
        _ => match scan(FALLBACK_SHORT_S) {
            Some(s) if long.is_none_or(|l| s.rank >= l.rank) => Some(s),
            _ => long,
        },
    };
    let s = |t: u64| t.saturating_sub(t0) as f64 / 1e9;
    let Some(q) = best else {
        return Ok(None);
    };
    let Quiet {
        rank,
        score,
        i,
        j,
        len_s,
        ..
    } = q;
    let picks = pose::merged_pose(&times, &pre, &q, a, params.gravity_mps2);
    let static_frames: Vec<SensorFrame> = picks
        .iter()
        .flat_map(|&(pi, pj)| frames[pi..pj].iter().copied())
        .collect();
    let merged = picks
        .iter()
        .filter(|&&(pi, _)| pi != i)
        .map(|&(pi, pj)| format!("{:.2}..{:.2} s", s(frames[pi].t_ns), s(frames[pj - 1].t_ns)))
        .collect::<Vec<_>>();
    let static_w = (frames[i].t_ns, frames[j - 1].t_ns);
    let step = frames.len().div_ceil(FALLBACK_MAX_DYNAMIC_FRAMES);
    let flex_frames: Vec<SensorFrame> = frames.iter().step_by(step).copied().collect();
    let flex_w = (frames[0].t_ns, frames[n - 1].t_ns);
    warnings.push(format!(
        "no calibration windows recorded or found (static stand then slow flexions): static pose from the quietest {len_s} s at {:.2}..{:.2} s (accelerometer spread {score:.3} m/s^2{}{}), robust Eq. 6 over the session's movement {:.2}..{:.2} s",
        s(static_w.0),
        s(static_w.1),
        if merged.is_empty() {
            String::new()
        } else {
            format!("; averaged with the near-tied {}", merged.join(", "))
        },
        match rank {
            2 => "",
            1 => "; seated: no quiet stretch with a straight knee",
            _ => "; no quiet stretch with a straight or seated knee and gravity-sized readings",
        },
        s(flex_w.0),
        s(flex_w.1)
    ));
    Ok(Some(FoundWindows {
        static_w,
        flex_w,
        static_frames,
        flex_frames,
        static_score: score,
        flex_score: f64::NAN,
        episodes: 0,
        fallback: true,
    }))
}

/// A candidate static pose of [`fallback_windows`]: frames `i..j`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Quiet {
    /// Upright 2, seated 1, anything else 0.
    pub rank: u8,
    /// Sum of the two accelerometers' spreads, m/s^2.
    pub score: f64,
    /// The larger of the two spreads, m/s^2.
    pub max_std: f64,
    pub i: usize,
    pub j: usize,
    /// The window length asked for, s.
    pub len_s: f64,
}

/// The best window of `len_s` (at least `min_static_frames`): the best pose rank, then the
/// smallest spread. `pre` holds prefix sums per frame: each accelerometer's axes and their
/// squares, then `|theta_g|`.
pub(super) fn quietest(
    times: &[u64],
    pre: &[[f64; 13]],
    len_s: f64,
    a: &kneelog_fusion::alignment::AlignmentParams,
    g: f64,
) -> Option<Quiet> {
    let n = times.len();
    let win_ns = (len_s * 1e9).round() as u64;
    let mut best: Option<Quiet> = None;
    let mut j = 0usize;
    for i in 0..n {
        j = window_end(times, i, j, win_ns, a.min_static_frames);
        let m = j - i;
        if m < a.min_static_frames {
            continue;
        }
        let (rank, s1, s2) = window_quiet(pre, i, j, a, g);
        let better = match best {
            None => true,
            Some(b) => rank > b.rank || (rank == b.rank && s1 + s2 < b.score),
        };
        if better {
            best = Some(Quiet {
                rank,
                score: s1 + s2,
                max_std: s1.max(s2),
                i,
                j,
                len_s,
            });
        }
    }
    best
}

/// Pose rank (upright 2, seated 1, else 0) and the two accelerometers' spreads (m/s^2) of
/// frames `i..j` from the prefix sums of [`prefix_sums`].
pub(super) fn window_quiet(
    pre: &[[f64; 13]],
    i: usize,
    j: usize,
    a: &kneelog_fusion::alignment::AlignmentParams,
    g: f64,
) -> (u8, f64, f64) {
    let mf = (j - i).max(1) as f64;
    let seg = |o: usize| {
        let mean: [f64; 3] = std::array::from_fn(|q| (pre[j][o + q] - pre[i][o + q]) / mf);
        let var: f64 = (0..3)
            .map(|q| ((pre[j][o + 3 + q] - pre[i][o + 3 + q]) / mf - mean[q] * mean[q]).max(0.0))
            .sum();
        let norm = (mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]).sqrt();
        (var.sqrt(), (norm - g).abs())
    };
    let (s1, d1) = seg(0);
    let (s2, d2) = seg(6);
    let knee = (pre[j][12] - pre[i][12]) / mf;
    // A quiet, gravity-sized stretch ranks by its pose: upright (Eq. 5), then seated
    // (the goniometer's angle in the model), then anything else.
    let usable = d1 <= a.max_static_gravity_deviation_mps2
        && d2 <= a.max_static_gravity_deviation_mps2
        && s1 <= a.max_static_std_mps2
        && s2 <= a.max_static_std_mps2;
    let rank = match usable {
        true if knee < 20.0 => 2u8,
        true if knee > SEATED_MIN_DEG => 1,
        _ => 0,
    };
    (rank, s1, s2)
}

/// Prefix sums per frame (row `k` sums frames `0..k`): each accelerometer's axes and their
/// squares, then `|theta_g|` at the nominal calibration; every window's mean and spread in
/// O(1). The frames must hold both accelerations.
pub(super) fn prefix_sums(
    frames: &[SensorFrame],
    nominal: &kneelog_fusion::goniometer::Coefficients,
) -> Vec<[f64; 13]> {
    let mut pre = vec![[0.0f64; 13]; frames.len() + 1];
    for (k, f) in frames.iter().enumerate() {
        let (a1, a2) = (
            f.acc_thigh.unwrap_or_default(),
            f.acc_shank.unwrap_or_default(),
        );
        let mut row = pre[k];
        for i in 0..3 {
            row[i] += a1[i];
            row[3 + i] += a1[i] * a1[i];
            row[6 + i] += a2[i];
            row[9 + i] += a2[i] * a2[i];
        }
        row[12] += nominal.theta_deg(f.delta_r).abs();
        pre[k + 1] = row;
    }
    pre
}

/// End (exclusive) of the window starting at `i`: it spans `win_ns` and at least `min_frames`
/// frames where the session has them; `j` is the previous window's end (ends never move back).
pub(super) fn window_end(
    times: &[u64],
    i: usize,
    j: usize,
    win_ns: u64,
    min_frames: usize,
) -> usize {
    let mut j = j.max(i);
    while j < times.len() && (times[j] < times[i].saturating_add(win_ns) || j - i < min_frames) {
        j += 1;
    }
    j
}

/// Windows found in the data by [`detect_windows`].
struct FoundWindows {
    static_w: (u64, u64),
    flex_w: (u64, u64),
    static_frames: Vec<SensorFrame>,
    flex_frames: Vec<SensorFrame>,
    static_score: f64,
    flex_score: f64,
    episodes: usize,
    /// From [`fallback_windows`]: a quiet stretch and all movement, not calibration windows.
    fallback: bool,
}

/// Finds a static stand followed by slow flexions in the first [`AUTO_SEARCH_S`] of the
/// session (stopping as soon as a chain is complete), for sessions without an operator.
fn detect_windows(
    reader: &SessionReader,
    calib: &TwoPointCalibration,
    params: &Params,
) -> Result<Option<FoundWindows>> {
    let nominal = calib
        .coefficients()
        .context("nominal goniometer calibration")?;
    let mut det = Detector::new(&params.detect, params.gravity_mps2, nominal, None)
        .context("starting the window detector")?;
    let gap_ns = (params.detect.max_gap_s * 1e9).round() as u64;
    let limit_ns = (AUTO_SEARCH_S * 1e9).round() as u64;
    let mut wins: Vec<DetectedWindow> = Vec::new();
    let mut first: Option<u64> = None;
    // Shared between the per-frame closure and the read loop that stops on it.
    let done = std::cell::Cell::new(false);
    let mut frames = 0u64;
    let mut step = |f: Frame, det: &mut Detector, wins: &mut Vec<DetectedWindow>| {
        if done.get() {
            return;
        }
        let sf = to_sensor_frame(&f);
        let start = *first.get_or_insert(sf.t_ns);
        let before = wins.len();
        det.push(&sf, wins);
        frames += 1;
        if sf.t_ns.saturating_sub(start) > limit_ns {
            done.set(true);
        } else if wins.len() > before
            || (frames.is_multiple_of(100) && wins.iter().any(|w| w.kind == WindowKind::Flexion))
        {
            // Complete once the gap after the chosen chain has passed with nothing new.
            if let Some(c) = choose(wins, params.detect.max_gap_s)
                && let Some(end) = c
                    .flexion_indices
                    .iter()
                    .filter_map(|&k| wins.get(k))
                    .map(|w| w.t_end_ns)
                    .max()
                && sf.t_ns > end.saturating_add(gap_ns)
            {
                done.set(true);
            }
        }
    };
    let mut aligner = Aligner::new(AlignOptions::default());
    for s in reader.samples(&Filter::default())? {
        aligner.push(s?, &mut |f| step(f, &mut det, &mut wins));
        if done.get() {
            break;
        }
    }
    if !done.get() {
        aligner.finish(&mut |f| step(f, &mut det, &mut wins));
        det.finish(&mut wins);
    }
    let Some(c) = choose(&wins, params.detect.max_gap_s) else {
        return Ok(None);
    };
    if c.flexion_indices.is_empty() {
        return Ok(None);
    }
    let (static_frames, flex_frames) = choice_frames(&wins, &c);
    let st = &wins[c.static_index];
    let flex: Vec<&DetectedWindow> = c
        .flexion_indices
        .iter()
        .filter_map(|&k| wins.get(k))
        .collect();
    let flex_w = (
        flex.iter()
            .map(|w| w.t_start_ns)
            .min()
            .unwrap_or(st.t_end_ns),
        flex.iter().map(|w| w.t_end_ns).max().unwrap_or(st.t_end_ns),
    );
    Ok(Some(FoundWindows {
        static_w: (st.t_start_ns, st.t_end_ns),
        flex_w,
        static_frames,
        flex_frames,
        static_score: st.score,
        flex_score: flex.iter().map(|w| w.score).fold(0.0, f64::max),
        episodes: flex.len(),
        fallback: false,
    }))
}

/// Where the calibration windows of a fusion came from (`kneelog.fusion` `windows_source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WindowsSource {
    /// Both from `/events` (the operator marked them while recording).
    Events,
    /// At least one from `--static-window` / `--flexion-window`.
    Flags,
    /// Found in the data (detected, or the degraded fallback).
    Detected,
}

impl WindowsSource {
    /// The value written to metadata.
    pub fn as_str(self) -> &'static str {
        match self {
            WindowsSource::Events => "events",
            WindowsSource::Flags => "flags",
            WindowsSource::Detected => "detected",
        }
    }
}

/// The calibration windows of a fusion and their frames.
pub(crate) struct Windows {
    pub static_w: (u64, u64),
    pub flex_w: (u64, u64),
    pub static_frames: Vec<SensorFrame>,
    pub flex_frames: Vec<SensorFrame>,
    /// The `auto_windows` mark saying what was found, when the data chose.
    pub auto_event: Option<schema::SessionEvent>,
    pub source: WindowsSource,
    /// The flexion frames are a session's movement, not calibration flexions: the alignment
    /// is [`align_windows`]'s session fit.
    pub session_fit: bool,
}

/// A `[start, end)` window, ns.
pub type Span = (u64, u64);

/// The `[start, end)` ns window of the first `label` begin/end pair of `events`.
pub fn event_window(events: &[kneelog_mcap::Event], label: &str) -> Option<(u64, u64)> {
    let b = events
        .iter()
        .find(|e| e.kind == EventKind::Begin && e.label == label)?;
    let e = events
        .iter()
        .find(|e| e.kind == EventKind::End && e.label == label && e.t_ns > b.t_ns)?;
    Some((b.t_ns, e.t_ns))
}

/// The windows the operator gave, ns: the flags, else the recorded `static_stand` and
/// `calibration_flexions` events (a fused input's own `auto_windows` mark is not one).
pub fn requested_windows(
    reader: &SessionReader,
    opts: &FuseOptions,
    t0: u64,
) -> Result<(Option<Span>, Option<Span>)> {
    let events = kneelog_mcap::events(reader)?;
    let secs = |w: (f64, f64)| {
        (
            t0 + (w.0 * 1e9).round() as u64,
            t0 + (w.1 * 1e9).round() as u64,
        )
    };
    let static_w = opts
        .static_window
        .map(secs)
        .or_else(|| event_window(&events, crate::labels::STATIC_STAND));
    let flex_w = opts
        .flexion_window
        .map(secs)
        .or_else(|| event_window(&events, crate::labels::CALIBRATION_FLEXIONS));
    Ok((static_w, flex_w))
}

/// The windows of a fusion: the operator's where given, else found in the data
/// (docs/fusion.md, "detect"), else (unless `strict`) the degraded fallback, which says so
/// in `warnings`. An error of kind alignment when there are none.
pub(crate) fn choose_windows(
    reader: &SessionReader,
    calib: &TwoPointCalibration,
    opts: &FuseOptions,
    t0: u64,
    warnings: &mut Vec<String>,
) -> Result<Windows> {
    let (sw, fw) = requested_windows(reader, opts, t0)?;
    if let (Some(sw), Some(fw)) = (sw, fw) {
        let flagged = opts.static_window.is_some() || opts.flexion_window.is_some();
        return Ok(Windows {
            static_w: sw,
            flex_w: fw,
            static_frames: frames_in(reader, sw.0, sw.1)?,
            flex_frames: frames_in(reader, fw.0, fw.1)?,
            auto_event: None,
            source: if flagged {
                WindowsSource::Flags
            } else {
                WindowsSource::Events
            },
            session_fit: false,
        });
    }
    let found = match detect_windows(reader, calib, &opts.params)? {
        Some(f) => Some(f),
        None if !opts.strict => fallback_windows(reader, calib, &opts.params, t0, warnings)?,
        None => None,
    };
    let Some(found) = found else {
        return Err(Error::new(
            ErrorKind::Alignment,
            format!(
                "alignment failed: no {} given and none found in the data (a quiet stand with the knee straight followed within {} s by slow flexions, searched over the first {} s).\n  \
                 Choose them by hand with --static-window FROM..TO and --flexion-window FROM..TO (seconds from the session start), e.g. from `kneelog info`.",
                if sw.is_none() {
                    "static standing window (no `static_stand` begin/end in /events)"
                } else {
                    "calibration flexion window (no `calibration_flexions` begin/end in /events)"
                },
                opts.params.detect.max_gap_s,
                AUTO_SEARCH_S
            ),
        ));
    };
    let auto_event = Some(schema::SessionEvent {
        timestamp: Some(schema::timestamp_from_ns(found.static_w.0)),
        kind: schema::session_event::Kind::Mark as i32,
        label: "auto_windows".into(),
        detail: format!(
            "static {:.2}..{:.2} s (score {:.2}), flexions {:.2}..{:.2} s ({} episodes, score {:.2}), from the data",
            (found.static_w.0 - t0) as f64 / 1e9,
            (found.static_w.1 - t0) as f64 / 1e9,
            found.static_score,
            (found.flex_w.0 - t0) as f64 / 1e9,
            (found.flex_w.1 - t0) as f64 / 1e9,
            found.episodes,
            found.flex_score
        ),
    });
    // A window the operator gave wins over the detected one.
    let (static_w, static_frames) = match sw {
        Some(w) => (w, frames_in(reader, w.0, w.1)?),
        None => (found.static_w, found.static_frames),
    };
    let session_fit = found.fallback && fw.is_none();
    let (flex_w, flex_frames) = match fw {
        Some(w) => (w, frames_in(reader, w.0, w.1)?),
        None => (found.flex_w, found.flex_frames),
    };
    Ok(Windows {
        static_w,
        flex_w,
        static_frames,
        flex_frames,
        auto_event,
        source: WindowsSource::Detected,
        session_fit,
    })
}

/// The alignment over the chosen windows: the paper's two-step procedure (Eq. 5-6) on
/// calibration windows, else the session fit (any quiet pose, upright or seated, robust
/// Eq. 6 over all movement, the gyros' joint axes where recorded).
pub(crate) fn align_windows(
    w: &Windows,
    calib: &TwoPointCalibration,
    params: &Params,
    checks: Checks,
) -> std::result::Result<Aligned, AlignmentError> {
    if !w.session_fit {
        return align_with(&w.static_frames, &w.flex_frames, calib, params, checks);
    }
    let joint_axes = match calib.coefficients() {
        Ok(nominal) => axes_from_frames(&w.flex_frames, &nominal, &params.seel).ok(),
        Err(_) => None,
    };
    let fit = SessionFit {
        robust: true,
        allow_seated: true,
        joint_axes,
    };
    calibrate(
        &w.static_frames,
        &w.flex_frames,
        calib,
        &params.alignment,
        params.gravity_mps2,
        checks,
        &fit,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// The frames of a window as the merged, owned-copy reader gives them (what `frames_in`
    /// read before it went chunk by chunk).
    fn frames_merged(reader: &SessionReader, start: u64, end: u64) -> Vec<SensorFrame> {
        let mut aligner = Aligner::new(AlignOptions::default());
        let mut out = Vec::new();
        let mut keep = |f: Frame| {
            if f.t_ns >= start && f.t_ns < end {
                out.push(to_sensor_frame(&f));
            }
        };
        let filter = Filter::default().between(start - 200_000_000, end + 200_000_000);
        for s in reader.samples(&filter).expect("samples") {
            aligner.push(s.expect("sample"), &mut keep);
        }
        aligner.finish(&mut keep);
        out
    }

    #[test]
    fn frames_in_reads_chunk_by_chunk_what_the_merged_reader_gives() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../samples/S1-45s.raw.mcap");
        let reader = SessionReader::open(&path).expect("golden sample");
        assert!(reader.chunks_in_time_order());
        let t0 = reader.start_ns().expect("start").expect("messages");
        let s = 1_000_000_000;
        // Window edges inside chunks and on chunk boundaries (chunks are one second).
        for (a, b) in [(0, 45 * s), (s / 2, 3 * s + s / 3), (10 * s, 11 * s)] {
            let (start, end) = (t0 + a, t0 + b);
            // The samples too: the frames alone hide a lost sample at an edge, where the
            // margin and the shared sample times make the frames come out the same.
            let mut samples = Vec::new();
            super::super::read::window_samples(&reader, start, end, &mut |s| samples.push(s))
                .expect("window samples");
            let merged: Vec<_> = reader
                .samples(&Filter::default().between(start, end))
                .expect("samples")
                .map(|s| s.expect("sample"))
                .filter(|s| !matches!(s, kneelog_mcap::Sample::TruthAngle { .. }))
                .collect();
            assert_eq!(format!("{samples:?}"), format!("{merged:?}"));
            let fast = frames_in(&reader, start, end).expect("frames");
            assert!(!fast.is_empty());
            assert_eq!(
                format!("{fast:?}"),
                format!("{:?}", frames_merged(&reader, start, end))
            );
        }
    }

    #[test]
    fn fallback_window_spans_its_length_and_the_minimum_frame_count() {
        // 100 Hz: half a second is 50 frames.
        let t100: Vec<u64> = (0..300).map(|k| k * 10_000_000).collect();
        assert_eq!(window_end(&t100, 10, 0, 500_000_000, 50), 60);
        // 40 Hz: half a second is 20 frames, so the frame count sets the length.
        let t40: Vec<u64> = (0..300).map(|k| k * 25_000_000).collect();
        assert_eq!(window_end(&t40, 10, 0, 500_000_000, 50), 60);
        // Near the end the window stops at the last frame.
        assert_eq!(window_end(&t100, 280, 0, 500_000_000, 50), 300);
    }
}
