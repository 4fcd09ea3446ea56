//! The overview of a long fused session reduced while it is read, so the loader holds a
//! bounded number of rows instead of the whole day.
//!
//! `log::Reducer` sends a long session as min/max bins (`Series::decimate_minmax`) and 10 Hz
//! poses (`Series::subsample`) outside the full-rate window. Both are bin by bin, so the
//! loader can apply them to every completed stretch of rows as the file streams and keep
//! only the rows either could send: the min/max rows, the pose rows, every gated update
//! (drawn one by one) and every row inside a trial or the requested window (the gait cycles
//! and the full-rate view read those). Applying the reducer to what is kept gives the rows
//! it gives on the whole series (`prereduce_then_reduce_is_reduce`), so the view is the same
//! as without this step.

use std::path::Path;

use kneelog_mcap::{SessionReader, topics};

use crate::session::{EventKind, Series, SessionData, innovation_col as ic};
use crate::{LoadOptions, ViewError, ViewOptions, load_session};

/// Rows of a frames block may lie this far past the block's log time, and a trial's BEGIN is
/// logged at its start: rows later than `now - SLACK_NS` are not reduced yet.
const SLACK_NS: i64 = 5_000_000_000;
/// Pending rows are reduced each time the session time advances by this much.
const EVERY_NS: i64 = 60_000_000_000;

/// What a series is sent as (see `log.rs`): which rows the reducer may pick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Role {
    /// Min/max bins only.
    MinMax,
    /// Subsampled poses only.
    Pose,
    /// Both (an angle that is a plotted series and the shank's pose; the accelerometers).
    Both,
    /// Min/max bins, and every row whose `gated` column is set.
    Innovation,
}

/// The reduction `log::Reducer` will apply, known before the file is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    /// Width of a min/max bin, ns (the reducer's).
    pub bin_ns: i64,
    /// Pose step, ns (the reducer's).
    pub pose_step_ns: i64,
    /// A session-time window kept at full rate besides the trials (`--from/--to`).
    pub window: Option<(i64, i64)>,
}

/// Loads `path` for `kneelog view`: a long fused session is reduced while it is read, by a
/// plan made from the file's chunk index. Should its messages not span the time range that
/// index gives (the plan's bins would then not be the reducer's), it is read again in full,
/// so the view never depends on the plan.
pub fn load_for_view(path: &Path, opts: &ViewOptions) -> Result<SessionData, ViewError> {
    let plain = LoadOptions::default();
    let Some((plan, origin, duration)) = plan_for(path, opts)? else {
        return load_session(path, &plain);
    };
    let reduced = LoadOptions {
        reduce: Some(plan),
        ..LoadOptions::default()
    };
    let data = load_session(path, &reduced)?;
    if data.origin_ns == origin && data.duration_ns == duration {
        Ok(data)
    } else {
        load_session(path, &plain)
    }
}

/// The plan for a fused session long enough to be decimated, with the origin and duration it
/// assumes; `None` for the rest (read in full, as before).
fn plan_for(path: &Path, opts: &ViewOptions) -> Result<Option<(Plan, u64, i64)>, ViewError> {
    let reader = SessionReader::open(path).map_err(|source| ViewError::Read {
        path: path.to_owned(),
        source,
    })?;
    if reader.channel(topics::FUSION_FRAMES).is_none() {
        return Ok(None);
    }
    let Some((start, end)) = reader.log_time_range() else {
        return Ok(None);
    };
    let duration = i64::try_from(end - start).unwrap_or(i64::MAX);
    let Some((bin_ns, pose_step_ns)) = crate::log::overview_steps(duration, &opts.log) else {
        return Ok(None);
    };
    // --from/--to of the whole session (with --trial the trial is kept whole anyway).
    let secs = |s: Option<f64>, default: i64| match s {
        Some(s) if s.is_finite() && s >= 0.0 => Some((s * 1e9).round() as i64),
        Some(_) => None,
        None => Some(default),
    };
    let window = if opts.trial.is_none() && (opts.from_s.is_some() || opts.to_s.is_some()) {
        secs(opts.from_s, 0).zip(secs(opts.to_s, duration))
    } else {
        None
    };
    let plan = Plan {
        bin_ns,
        pose_step_ns,
        window,
    };
    Ok(Some((plan, start, duration)))
}

/// The series of [`SessionData`] with their roles, in a fixed order.
fn series_mut(d: &mut SessionData) -> [(Role, &mut Series); 16] {
    [
        (Role::MinMax, &mut d.delta_r),
        (Role::Both, &mut d.thigh_accel),
        (Role::Both, &mut d.shank_accel),
        (Role::Pose, &mut d.thigh_orientation),
        (Role::MinMax, &mut d.shank_orientation),
        (Role::Both, &mut d.reference_knee_angle),
        (Role::Both, &mut d.theta_hy),
        (Role::MinMax, &mut d.theta_g),
        (Role::MinMax, &mut d.theta_acc),
        (Role::Both, &mut d.theta_r),
        (Role::MinMax, &mut d.calibration),
        (Role::Innovation, &mut d.innovation),
        (Role::MinMax, &mut d.acc_weight),
        (Role::MinMax, &mut d.misalignment),
        (Role::Pose, &mut d.thigh_segment),
        // Not sent (the shank's pose is drawn from theta_hy), but read: reduced like the rest.
        (Role::MinMax, &mut d.shank_segment),
    ]
}

/// Reduces the pending rows of a [`SessionData`] as the file streams.
pub(crate) struct Prereducer {
    plan: Plan,
    /// What has been reduced, per series in [`series_mut`]'s order.
    done: Vec<Series>,
    /// Each series' subsample state (the bin of the last pose row taken).
    pose_bin: Vec<Option<i64>>,
    /// Session time at which the pending rows are reduced next.
    next_ns: i64,
}

impl Prereducer {
    /// A reducer for `plan`.
    pub(crate) fn new(plan: Plan) -> Self {
        Self {
            plan,
            done: Vec::new(),
            pose_bin: Vec::new(),
            next_ns: EVERY_NS,
        }
    }

    /// Rows held by the reduced part (what stays bounded).
    #[cfg(test)]
    pub(crate) fn held(&self) -> usize {
        self.done.iter().map(Series::len).sum()
    }

    /// Called after each message at session time `now_ns`: reduces the complete bins.
    pub(crate) fn advance(&mut self, d: &mut SessionData, now_ns: i64) {
        if now_ns >= self.next_ns {
            self.reduce(d, now_ns.saturating_sub(SLACK_NS));
            self.next_ns = now_ns.saturating_add(EVERY_NS);
        }
    }

    /// Reduces every pending row and puts the reduced series back into `d`.
    pub(crate) fn finish(mut self, d: &mut SessionData) {
        self.reduce(d, i64::MAX);
        for ((_, s), done) in series_mut(d).into_iter().zip(self.done) {
            *s = done;
        }
    }

    /// Reduces the rows of the bins that end at or before `cut_ns`.
    fn reduce(&mut self, d: &mut SessionData, cut_ns: i64) {
        let keep = keep_windows(d, self.plan.window);
        let bin = self.plan.bin_ns.max(1);
        let cut = if cut_ns == i64::MAX {
            i64::MAX
        } else {
            cut_ns.div_euclid(bin).saturating_mul(bin)
        };
        let n_series = series_mut(d).len();
        self.done.resize_with(n_series, || Series::new(0));
        self.pose_bin.resize(n_series, None);
        for (k, (role, s)) in series_mut(d).into_iter().enumerate() {
            if self.done[k].width == 0 {
                self.done[k].width = s.width;
            }
            let n = s.session_ns.partition_point(|t| *t < cut);
            if n == 0 {
                continue;
            }
            let head: Vec<usize> = (0..n).collect();
            let head = s.select(&head);
            let rest: Vec<usize> = (n..s.len()).collect();
            *s = s.select(&rest);
            let kept = self.kept(role, &head, &keep, k);
            let done = &mut self.done[k];
            done.session_ns.extend_from_slice(&kept.session_ns);
            done.sensor_ns.extend_from_slice(&kept.sensor_ns);
            done.values.extend_from_slice(&kept.values);
        }
    }

    /// The rows of `head` (complete bins) that the reducer may send, in time order.
    fn kept(&mut self, role: Role, head: &Series, keep: &[(i64, i64)], k: usize) -> Series {
        let minmax = !matches!(role, Role::Pose);
        let pose = matches!(role, Role::Pose | Role::Both);
        let inside = |t: i64| keep.iter().any(|(a, b)| (*a..=*b).contains(&t));
        // Original rows picked by the subsample or as gated updates.
        let mut picked = vec![false; head.len()];
        if pose {
            let step = self.plan.pose_step_ns.max(1);
            let last = &mut self.pose_bin[k];
            for (i, p) in picked.iter_mut().enumerate() {
                let t = head.session_ns[i];
                if inside(t) {
                    *last = None;
                    continue;
                }
                let b = t.div_euclid(step);
                if *last != Some(b) {
                    *p = true;
                    *last = Some(b);
                }
            }
        }
        if role == Role::Innovation && head.width > ic::GATED {
            for (i, p) in picked.iter_mut().enumerate() {
                *p |= head.row(i)[ic::GATED] > 0.5;
            }
        }
        if !minmax {
            let idx: Vec<usize> = (0..head.len())
                .filter(|&i| picked[i] || inside(head.session_ns[i]))
                .collect();
            return head.select(&idx);
        }
        let mut mm = decimate_minmax_keep(head, self.plan.bin_ns, &inside);
        if role == Role::Innovation && head.width > ic::GATED {
            // A made row is no update: the gated markers come from the original rows only
            // (the column is not plotted, so its min/max need not survive).
            for it in &mut mm {
                if let Item::Made(_, _, v) = it {
                    v[ic::GATED] = 0.0;
                }
            }
        }
        merge(head, &picked, mm)
    }
}

/// A row of a min/max reduction: an original row, or a per-column extreme (multi-value).
enum Item {
    Row(usize),
    Made(i64, i64, Vec<f64>),
}

/// `Series::decimate_minmax` with several full-rate windows, as original row indices where
/// it keeps rows (so they are not added twice).
fn decimate_minmax_keep(s: &Series, bin_ns: i64, inside: &dyn Fn(i64) -> bool) -> Vec<Item> {
    let bin_ns = bin_ns.max(1);
    let mut out = Vec::new();
    let mut i = 0;
    while i < s.len() {
        let t = s.session_ns[i];
        if inside(t) {
            out.push(Item::Row(i));
            i += 1;
            continue;
        }
        let b = t.div_euclid(bin_ns);
        let mut j = i;
        while j < s.len() && s.session_ns[j].div_euclid(bin_ns) == b && !inside(s.session_ns[j]) {
            j += 1;
        }
        extremes(s, i, j, &mut out);
        i = j;
    }
    out
}

/// The rows `decimate_minmax` keeps of the run `[start, end)` (same rules, same order).
fn extremes(s: &Series, start: usize, end: usize, out: &mut Vec<Item>) {
    if end - start <= 2 {
        out.extend((start..end).map(Item::Row));
        return;
    }
    if s.width == 1 {
        let (mut lo, mut hi) = (start, start);
        for k in start..end {
            if s.values[k] < s.values[lo] || s.values[lo].is_nan() {
                lo = k;
            }
            if s.values[k] > s.values[hi] || s.values[hi].is_nan() {
                hi = k;
            }
        }
        let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        out.push(Item::Row(a));
        out.push(Item::Row(b));
        return;
    }
    let mut lo = s.row(start).to_vec();
    let mut hi = lo.clone();
    for k in start..end {
        for (c, &v) in s.row(k).iter().enumerate() {
            if v < lo[c] || lo[c].is_nan() {
                lo[c] = v;
            }
            if v > hi[c] || hi[c].is_nan() {
                hi[c] = v;
            }
        }
    }
    out.push(Item::Made(s.session_ns[start], s.sensor_ns[start], lo));
    out.push(Item::Made(s.session_ns[end - 1], s.sensor_ns[end - 1], hi));
}

/// The min/max items and the picked original rows in time order; at equal times original
/// rows first (the subsample then finds the row it would pick on the whole series).
fn merge(s: &Series, picked: &[bool], mm: Vec<Item>) -> Series {
    let mut in_mm = vec![false; s.len()];
    for it in &mm {
        if let Item::Row(i) = it {
            in_mm[*i] = true;
        }
    }
    let mut extra = (0..s.len()).filter(|&i| picked[i] && !in_mm[i]).peekable();
    let mut out = Series::new(s.width);
    let push_row = |out: &mut Series, i: usize| {
        out.session_ns.push(s.session_ns[i]);
        out.sensor_ns.push(s.sensor_ns[i]);
        out.values.extend_from_slice(s.row(i));
    };
    for it in mm {
        let (t, orig) = match &it {
            Item::Row(i) => (s.session_ns[*i], Some(*i)),
            Item::Made(t, _, _) => (*t, None),
        };
        while let Some(&e) = extra.peek() {
            let before = match orig {
                Some(i) => e < i,
                None => s.session_ns[e] <= t,
            };
            if !before {
                break;
            }
            push_row(&mut out, e);
            extra.next();
        }
        match it {
            Item::Row(i) => push_row(&mut out, i),
            Item::Made(t, st, v) => {
                out.session_ns.push(t);
                out.sensor_ns.push(st);
                out.values.extend_from_slice(&v);
            }
        }
    }
    for e in extra {
        push_row(&mut out, e);
    }
    out
}

/// The trial windows of the events read so far (one still open runs to the end), and
/// `window`. `SessionData::windows` would end an open one at the duration, not known yet.
fn keep_windows(d: &SessionData, window: Option<(i64, i64)>) -> Vec<(i64, i64)> {
    let mut open: Vec<(&str, i64)> = Vec::new();
    let mut keep: Vec<(i64, i64)> = Vec::new();
    for e in d.events.iter().filter(|e| e.label.starts_with("trial:")) {
        match e.kind {
            EventKind::Begin => open.push((&e.label, e.session_ns)),
            EventKind::End => {
                if let Some(i) = open.iter().position(|o| o.0 == e.label) {
                    keep.push((open.remove(i).1, e.session_ns));
                }
            }
            EventKind::Mark => {}
        }
    }
    keep.extend(open.iter().map(|o| (o.1, i64::MAX)));
    keep.extend(window);
    keep
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::Event;

    fn wave(width: usize, n: i64, dt: i64) -> Series {
        let mut s = Series::new(width);
        for i in 0..n {
            let row: Vec<f64> = (0..width)
                .map(|c| {
                    (((i * 37 + c as i64 * 11) % 101) as f64)
                        - if i % 97 == 0 { 500.0 } else { 0.0 }
                })
                .collect();
            s.push(i * dt, 7 + i * dt, &row).expect("row");
        }
        s
    }

    fn session(n: i64, dt: i64) -> SessionData {
        let mut d = SessionData::empty();
        d.theta_hy = wave(1, n, dt);
        d.theta_g = wave(1, n, dt);
        d.thigh_accel = wave(3, n, dt);
        d.thigh_segment = wave(4, n, dt);
        let mut inn = wave(ic::WIDTH, n, dt);
        for i in 0..inn.len() {
            inn.values[i * ic::WIDTH + ic::GATED] = if i % 50 == 3 { 1.0 } else { 0.0 };
        }
        d.innovation = inn;
        for (t, kind) in [(40_000, EventKind::Begin), (41_000, EventKind::End)] {
            d.events.push(Event {
                session_ns: t * dt,
                sensor_ns: 0,
                kind,
                label: "trial:walk".into(),
                detail: String::new(),
            });
        }
        d
    }

    /// Feeds `full` to a prereducer row by row (as the loader does): its output, and the
    /// most rows held at once (pending and reduced).
    fn streamed(full: &SessionData, plan: Plan) -> (SessionData, usize) {
        let mut p = Prereducer::new(plan);
        let mut d = SessionData::empty();
        d.events = full.events.clone();
        let mut src = full.clone();
        for ((_, a), (_, b)) in series_mut(&mut src).into_iter().zip(series_mut(&mut d)) {
            b.width = a.width;
        }
        let mut most = 0;
        for i in 0..full.theta_hy.len() {
            let t = full.theta_hy.session_ns[i];
            for ((_, a), (_, b)) in series_mut(&mut src).into_iter().zip(series_mut(&mut d)) {
                if i < a.len() {
                    b.push(a.session_ns[i], a.sensor_ns[i], a.row(i))
                        .expect("row");
                }
            }
            p.advance(&mut d, t);
            let pending: usize = series_mut(&mut d).iter().map(|s| s.1.len()).sum();
            most = most.max(p.held() + pending);
        }
        p.finish(&mut d);
        (d, most)
    }

    #[test]
    fn prereduce_then_reduce_is_reduce() {
        let dt = 10_000_000; // 100 Hz
        let full = session(60_000, dt); // 10 min
        let plan = Plan {
            bin_ns: 3_000_000_000 / 7,
            pose_step_ns: 100_000_000,
            window: Some((20_000 * dt, 21_000 * dt)),
        };
        let (pre, _) = streamed(&full, plan);
        let keep = Some((20_000 * dt + 3, 20_500 * dt));
        for (a, b) in [
            (&full.theta_hy, &pre.theta_hy),
            (&full.theta_g, &pre.theta_g),
            (&full.thigh_accel, &pre.thigh_accel),
            (&full.innovation, &pre.innovation),
        ] {
            assert_eq!(
                a.decimate_minmax(plan.bin_ns, keep),
                b.decimate_minmax(plan.bin_ns, keep)
            );
            assert!(b.len() < a.len() / 3, "{} of {}", b.len(), a.len());
        }
        for (a, b) in [
            (&full.theta_hy, &pre.theta_hy),
            (&full.thigh_accel, &pre.thigh_accel),
            (&full.thigh_segment, &pre.thigh_segment),
        ] {
            assert_eq!(
                a.subsample(plan.pose_step_ns, keep),
                b.subsample(plan.pose_step_ns, keep)
            );
        }
        // Gated updates and the trial's rows survive at full rate.
        let gated = |s: &Series| {
            let idx: Vec<usize> = (0..s.len())
                .filter(|&i| s.row(i)[ic::GATED] != 0.0)
                .collect();
            s.select(&idx)
        };
        assert_eq!(gated(&full.innovation), gated(&pre.innovation));
        let (a, b) = (40_000 * dt, 41_000 * dt);
        assert_eq!(full.theta_hy.window(a, b), pre.theta_hy.window(a, b));
    }

    #[test]
    fn rows_held_do_not_grow_with_the_session() {
        let dt = 10_000_000;
        // As `log::Reducer` plans a long session: a fixed number of bins and of poses.
        let plan = |n: i64| Plan {
            bin_ns: n * dt / 400,
            pose_step_ns: n * dt / 1000,
            window: None,
        };
        let quiet = |n: i64| {
            let mut d = session(n, dt);
            d.innovation.values.iter_mut().for_each(|v| *v = v.min(0.0));
            d
        };
        let (_, short) = streamed(&quiet(60_000), plan(60_000));
        let (_, long) = streamed(&quiet(360_000), plan(360_000));
        // Five series of 360 000 rows; held: the pending minute (and slack and a bin) of
        // each, at most 2 rows per bin and series, 1000 poses per pose series, the trial.
        let pending = ((EVERY_NS + SLACK_NS + plan(360_000).bin_ns) / dt + 1) as usize;
        let bound = 5 * pending + 5 * 2 * 400 + 3 * 1000 + 5 * 1_001;
        assert!(long <= bound, "held {long}, bound {bound}");
        assert!(
            long < short + short / 4,
            "held {long} on 1 h vs {short} on 10 min"
        );
    }
}
