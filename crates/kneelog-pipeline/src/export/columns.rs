//! The columns of an export, spelled once for CSV and Parquet: which columns a session gets
//! (from its channels and the column set asked for) and each row's values as typed cells.

use kneelog_mcap::Frame;
use kneelog_schema::FusedRow;

/// Which columns an export has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ColumnSet {
    /// The CSV v1 columns (docs/format.md), which `record import csv` reads back.
    #[default]
    V1,
    /// The CSV v1 columns, then `t_ns`, the truth, the trial label, marks in `event`, and
    /// every other column of `/fusion/frames`.
    All,
}

/// Which optional column groups the export has (from the session's channels).
#[derive(Debug, Clone, Copy)]
pub(super) struct Layout {
    /// Rows on the goniometer's clock; without one, on the thigh accelerometer's.
    pub goniometer: bool,
    pub gyro: bool,
    pub quat: bool,
    pub reference: bool,
    pub events: bool,
    /// Any fused channel (`/fusion/theta_hy` or `/fusion/frames`): the four angles.
    pub fused: bool,
    /// `--columns all`.
    pub all: bool,
    /// `/truth/knee_angle` (only with `all`).
    pub truth: bool,
    /// `/fusion/frames` (its other columns only with `all`).
    pub frames: bool,
}

/// The type of a column's values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    /// Seconds since the session start (CSV: 9 decimals; Parquet: a double).
    Seconds,
    /// A signed integer that every row has.
    Int,
    /// A number, missing where the row has none.
    Float,
    /// A flag, missing where the row has none.
    Bool,
    /// A label, missing where the row has none.
    Text,
}

/// One column: its name and type.
#[derive(Debug, Clone, Copy)]
pub(super) struct Column {
    pub name: &'static str,
    pub kind: Kind,
}

/// One value of a row, of its column's [`Kind`].
#[derive(Debug, Clone, Copy)]
pub(super) enum Cell<'a> {
    Seconds(u64),
    Int(i64),
    Float(Option<f64>),
    Bool(Option<bool>),
    Text(Option<&'a str>),
}

/// A row as it is written: the aligned frame (its quaternions already in one hemisphere), the
/// event and trial labels that fall on it and its fused values.
#[derive(Debug, Clone)]
pub(super) struct ExportRow {
    pub frame: Frame,
    pub event: Option<String>,
    pub trial: Option<String>,
    /// `/fusion/theta_hy` at this frame, when valid.
    pub theta_hy: Option<f64>,
    /// The `/fusion/frames` row at this frame.
    pub fused: Option<FusedRow>,
}

/// Reads one value of a `/fusion/frames` row.
type FrameValue = fn(&FusedRow) -> f64;

/// The `/fusion/frames` columns that `all` adds after the four angles, with how to read each
/// from a [`FusedRow`]. The thigh quaternion is renamed `thigh_segment_q*`: CSV v1's
/// `thigh_q*` is the sensor's own orientation.
const FRAME_COLUMNS: [(&str, FrameValue); 20] = [
    ("theta_gyro_deg", |r| r.theta_gyro_deg),
    ("c1", |r| r.c1),
    ("c2", |r| r.c2),
    ("p11", |r| r.p[0]),
    ("p12", |r| r.p[1]),
    ("p22", |r| r.p[2]),
    ("zeta_x", |r| r.zeta[0]),
    ("zeta_y", |r| r.zeta[1]),
    ("zeta_z", |r| r.zeta[2]),
    ("s_xx", |r| r.s[0]),
    ("s_xy", |r| r.s[1]),
    ("s_yy", |r| r.s[2]),
    ("nis", |r| r.nis),
    ("r_used", |r| r.r_used),
    ("norm_difference", |r| r.norm_difference),
    ("acc_weight", |r| r.acc_weight),
    ("thigh_segment_qw", |r| r.thigh_q[0]),
    ("thigh_segment_qx", |r| r.thigh_q[1]),
    ("thigh_segment_qy", |r| r.thigh_q[2]),
    ("thigh_segment_qz", |r| r.thigh_q[3]),
];

/// The columns of an export with layout `l`, in order.
pub(super) fn columns(l: &Layout) -> Vec<Column> {
    let float = |name| Column {
        name,
        kind: Kind::Float,
    };
    let mut cols = vec![Column {
        name: "t_s",
        kind: Kind::Seconds,
    }];
    cols.extend(
        [
            "gonio_delta_r",
            "thigh_ax",
            "thigh_ay",
            "thigh_az",
            "shank_ax",
            "shank_ay",
            "shank_az",
        ]
        .map(float),
    );
    if l.gyro {
        cols.extend(
            [
                "thigh_gx", "thigh_gy", "thigh_gz", "shank_gx", "shank_gy", "shank_gz",
            ]
            .map(float),
        );
    }
    if l.quat {
        cols.extend(
            [
                "thigh_qw", "thigh_qx", "thigh_qy", "thigh_qz", "shank_qw", "shank_qx", "shank_qy",
                "shank_qz",
            ]
            .map(float),
        );
    }
    if l.reference {
        cols.push(float("ref_knee_deg"));
    }
    if l.events {
        cols.push(Column {
            name: "event",
            kind: Kind::Text,
        });
    }
    if l.fused {
        cols.extend(
            [
                "theta_hy_deg",
                "theta_g_deg",
                "theta_acc_deg",
                "theta_r_deg",
            ]
            .map(float),
        );
    }
    if !l.all {
        return cols;
    }
    cols.push(Column {
        name: "t_ns",
        kind: Kind::Int,
    });
    if l.truth {
        cols.push(float("truth_knee_deg"));
    }
    if l.events {
        cols.push(Column {
            name: "trial",
            kind: Kind::Text,
        });
    }
    if l.frames {
        cols.extend(FRAME_COLUMNS.iter().take(15).map(|(n, _)| float(n)));
        cols.push(Column {
            name: "gated",
            kind: Kind::Bool,
        });
        cols.extend(FRAME_COLUMNS.iter().skip(15).map(|(n, _)| float(n)));
    }
    cols
}

/// A finite value, else missing (a fused value the frame does not have is NaN in the file).
fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// Appends the `n` values of a vector sample (missing when the frame has none).
fn push_vec<'a>(cells: &mut Vec<Cell<'a>>, v: Option<&[f64]>, n: usize) {
    cells.extend((0..n).map(|i| Cell::Float(v.map(|a| a[i]))));
}

/// The cells of row `r` for layout `l`, in the order of [`columns`]; `t0` is the origin of
/// `t_s`.
pub(super) fn cells<'a>(l: &Layout, t0: u64, r: &'a ExportRow, out: &mut Vec<Cell<'a>>) {
    out.clear();
    let f = &r.frame;
    out.push(Cell::Seconds(f.t_ns.saturating_sub(t0)));
    out.push(Cell::Float(if l.goniometer { f.delta_r } else { None }));
    push_vec(out, f.thigh_acc.as_ref().map(|a| &a[..]), 3);
    push_vec(out, f.shank_acc.as_ref().map(|a| &a[..]), 3);
    if l.gyro {
        push_vec(out, f.thigh_gyro.as_ref().map(|a| &a[..]), 3);
        push_vec(out, f.shank_gyro.as_ref().map(|a| &a[..]), 3);
    }
    if l.quat {
        push_vec(out, f.thigh_q.as_ref().map(|a| &a[..]), 4);
        push_vec(out, f.shank_q.as_ref().map(|a| &a[..]), 4);
    }
    if l.reference {
        out.push(Cell::Float(f.reference_deg));
    }
    if l.events {
        out.push(Cell::Text(r.event.as_deref()));
    }
    let fused = r.fused.as_ref();
    if l.fused {
        out.push(Cell::Float(r.theta_hy));
        for v in [
            fused.map(|x| x.theta_g_deg),
            fused.map(|x| x.theta_acc_deg),
            fused.map(|x| x.theta_r_deg),
        ] {
            out.push(Cell::Float(v.and_then(finite)));
        }
    }
    if !l.all {
        return;
    }
    out.push(Cell::Int(i64::try_from(f.t_ns).unwrap_or(i64::MAX)));
    if l.truth {
        out.push(Cell::Float(f.truth_deg));
    }
    if l.events {
        out.push(Cell::Text(r.trial.as_deref()));
    }
    if l.frames {
        let value = |get: FrameValue| Cell::Float(fused.map(get).and_then(finite));
        out.extend(FRAME_COLUMNS.iter().take(15).map(|(_, get)| value(*get)));
        out.push(Cell::Bool(fused.map(|x| x.gated)));
        out.extend(FRAME_COLUMNS.iter().skip(15).map(|(_, get)| value(*get)));
    }
}
