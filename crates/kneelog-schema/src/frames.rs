//! Row access to the columnar [`FusedFrames`] block: the writer pushes rows, readers get
//! rows back after checking that every column has one entry per frame.

use crate::FusedFrames;

/// One fused frame as plain numbers; NaN marks a value the frame does not have.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedRow {
    /// Frame time, ns.
    pub t_ns: u64,
    /// Fused angle, degrees.
    pub theta_hy_deg: f64,
    /// Goniometer-only angle, degrees.
    pub theta_g_deg: f64,
    /// Accelerometer-only angle, degrees.
    pub theta_acc_deg: f64,
    /// Reference-IMU angle, degrees.
    pub theta_r_deg: f64,
    /// Gyroscope baseline angle, degrees.
    pub theta_gyro_deg: f64,
    /// Sensitivity c1, degrees per ohm.
    pub c1: f64,
    /// Offset c2, degrees.
    pub c2: f64,
    /// Error-state covariance `[P11, P12, P22]`.
    pub p: [f64; 3],
    /// Innovation `[x, y, z]`, m/s^2.
    pub zeta: [f64; 3],
    /// Innovation covariance `[S_xx, S_xy, S_yy]`.
    pub s: [f64; 3],
    /// Normalised innovation squared.
    pub nis: f64,
    /// Measurement noise variance used.
    pub r_used: f64,
    /// | ||eta2|| - ||eta1|| |, m/s^2.
    pub norm_difference: f64,
    /// The update was skipped by a gate.
    pub gated: bool,
    /// Thigh segment-to-world quaternion `[w, x, y, z]`.
    pub thigh_q: [f64; 4],
    /// Weight (0..1) of the accelerometer correction.
    pub acc_weight: f64,
}

impl Default for FusedRow {
    fn default() -> Self {
        let n = f64::NAN;
        Self {
            t_ns: 0,
            theta_hy_deg: n,
            theta_g_deg: n,
            theta_acc_deg: n,
            theta_r_deg: n,
            theta_gyro_deg: n,
            c1: n,
            c2: n,
            p: [n; 3],
            zeta: [n; 3],
            s: [n; 3],
            nis: n,
            r_used: n,
            norm_difference: n,
            gated: false,
            thigh_q: [n; 4],
            acc_weight: n,
        }
    }
}

/// A block whose columns do not all have one entry per frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("FusedFrames column `{column}` has {len} entries for {frames} frames")]
pub struct RaggedBlock {
    /// The first short or long column.
    pub column: &'static str,
    /// Its length.
    pub len: usize,
    /// `t_ns.len()`.
    pub frames: usize,
}

macro_rules! columns {
    ($self:ident, $f:ident) => {
        [
            ("theta_hy_deg", $self.theta_hy_deg.$f()),
            ("theta_g_deg", $self.theta_g_deg.$f()),
            ("theta_acc_deg", $self.theta_acc_deg.$f()),
            ("theta_r_deg", $self.theta_r_deg.$f()),
            ("theta_gyro_deg", $self.theta_gyro_deg.$f()),
            ("c1", $self.c1.$f()),
            ("c2", $self.c2.$f()),
            ("p11", $self.p11.$f()),
            ("p12", $self.p12.$f()),
            ("p22", $self.p22.$f()),
            ("zeta_x", $self.zeta_x.$f()),
            ("zeta_y", $self.zeta_y.$f()),
            ("zeta_z", $self.zeta_z.$f()),
            ("s_xx", $self.s_xx.$f()),
            ("s_xy", $self.s_xy.$f()),
            ("s_yy", $self.s_yy.$f()),
            ("nis", $self.nis.$f()),
            ("r_used", $self.r_used.$f()),
            ("norm_difference", $self.norm_difference.$f()),
            ("gated", $self.gated.$f()),
            ("thigh_qw", $self.thigh_qw.$f()),
            ("thigh_qx", $self.thigh_qx.$f()),
            ("thigh_qy", $self.thigh_qy.$f()),
            ("thigh_qz", $self.thigh_qz.$f()),
        ]
    };
}

impl FusedFrames {
    /// Number of frames in the block.
    pub fn len(&self) -> usize {
        self.t_ns.len()
    }

    /// True when the block holds no frame.
    pub fn is_empty(&self) -> bool {
        self.t_ns.is_empty()
    }

    /// Appends one frame; the block's timestamp is its first frame's time.
    pub fn push(&mut self, r: &FusedRow) {
        if self.t_ns.is_empty() {
            self.timestamp = Some(crate::timestamp_from_ns(r.t_ns));
        }
        self.t_ns.push(r.t_ns);
        self.theta_hy_deg.push(r.theta_hy_deg);
        self.theta_g_deg.push(r.theta_g_deg);
        self.theta_acc_deg.push(r.theta_acc_deg);
        self.theta_r_deg.push(r.theta_r_deg);
        self.theta_gyro_deg.push(r.theta_gyro_deg);
        self.c1.push(r.c1);
        self.c2.push(r.c2);
        self.p11.push(r.p[0]);
        self.p12.push(r.p[1]);
        self.p22.push(r.p[2]);
        self.zeta_x.push(r.zeta[0]);
        self.zeta_y.push(r.zeta[1]);
        self.zeta_z.push(r.zeta[2]);
        self.s_xx.push(r.s[0]);
        self.s_xy.push(r.s[1]);
        self.s_yy.push(r.s[2]);
        self.nis.push(r.nis);
        self.r_used.push(r.r_used);
        self.norm_difference.push(r.norm_difference);
        self.gated.push(r.gated);
        self.thigh_qw.push(r.thigh_q[0]);
        self.thigh_qx.push(r.thigh_q[1]);
        self.thigh_qy.push(r.thigh_q[2]);
        self.thigh_qz.push(r.thigh_q[3]);
        self.acc_weight.push(r.acc_weight);
    }

    /// Empties the block, keeping its allocations for the next one.
    pub fn clear(&mut self) {
        self.timestamp = None;
        self.t_ns.clear();
        self.theta_hy_deg.clear();
        self.theta_g_deg.clear();
        self.theta_acc_deg.clear();
        self.theta_r_deg.clear();
        self.theta_gyro_deg.clear();
        self.c1.clear();
        self.c2.clear();
        self.p11.clear();
        self.p12.clear();
        self.p22.clear();
        self.zeta_x.clear();
        self.zeta_y.clear();
        self.zeta_z.clear();
        self.s_xx.clear();
        self.s_xy.clear();
        self.s_yy.clear();
        self.nis.clear();
        self.r_used.clear();
        self.norm_difference.clear();
        self.gated.clear();
        self.thigh_qw.clear();
        self.thigh_qx.clear();
        self.thigh_qy.clear();
        self.thigh_qz.clear();
        self.acc_weight.clear();
    }

    /// Checks that every column has one entry per frame (a producer's bug or a damaged
    /// message otherwise; readers refuse such a block rather than misalign its columns).
    /// `acc_weight` may also be empty: blocks written before it existed.
    pub fn check(&self) -> Result<(), RaggedBlock> {
        let frames = self.t_ns.len();
        let optional = [("acc_weight", self.acc_weight.len())];
        for (column, len) in columns!(self, len) {
            if len != frames {
                return Err(RaggedBlock {
                    column,
                    len,
                    frames,
                });
            }
        }
        for (column, len) in optional {
            if len != frames && len != 0 {
                return Err(RaggedBlock {
                    column,
                    len,
                    frames,
                });
            }
        }
        Ok(())
    }

    /// The frames of a checked block as rows.
    pub fn rows(&self) -> Result<impl Iterator<Item = FusedRow> + '_, RaggedBlock> {
        self.check()?;
        Ok((0..self.len()).map(move |i| FusedRow {
            t_ns: self.t_ns[i],
            theta_hy_deg: self.theta_hy_deg[i],
            theta_g_deg: self.theta_g_deg[i],
            theta_acc_deg: self.theta_acc_deg[i],
            theta_r_deg: self.theta_r_deg[i],
            theta_gyro_deg: self.theta_gyro_deg[i],
            c1: self.c1[i],
            c2: self.c2[i],
            p: [self.p11[i], self.p12[i], self.p22[i]],
            zeta: [self.zeta_x[i], self.zeta_y[i], self.zeta_z[i]],
            s: [self.s_xx[i], self.s_xy[i], self.s_yy[i]],
            nis: self.nis[i],
            r_used: self.r_used[i],
            norm_difference: self.norm_difference[i],
            gated: self.gated[i],
            thigh_q: [
                self.thigh_qw[i],
                self.thigh_qx[i],
                self.thigh_qy[i],
                self.thigh_qz[i],
            ],
            acc_weight: self.acc_weight.get(i).copied().unwrap_or(f64::NAN),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn row(i: u64) -> FusedRow {
        let x = i as f64;
        FusedRow {
            t_ns: 1_000 + i * 10,
            theta_hy_deg: x,
            theta_g_deg: x + 0.5,
            theta_acc_deg: if i.is_multiple_of(2) {
                f64::NAN
            } else {
                x - 1.0
            },
            c1: 2.0,
            c2: -x,
            p: [1.0, 2.0, 3.0],
            zeta: [x, -x, 0.25],
            gated: i.is_multiple_of(3),
            thigh_q: [1.0, 0.0, 0.0, 0.0],
            acc_weight: 1.0 / (1.0 + x),
            ..FusedRow::default()
        }
    }

    #[test]
    fn rows_round_trip_through_protobuf() {
        let mut b = FusedFrames::default();
        for i in 0..7 {
            b.push(&row(i));
        }
        assert_eq!(b.timestamp, Some(crate::timestamp_from_ns(1_000)));
        let back = FusedFrames::decode(b.encode_to_vec().as_slice()).expect("decodes");
        let rows: Vec<FusedRow> = back.rows().expect("checked").collect();
        assert_eq!(rows.len(), 7);
        for (i, r) in rows.iter().enumerate() {
            let want = row(i as u64);
            // NaN != NaN: compare bit patterns.
            assert_eq!(format!("{r:?}"), format!("{want:?}"));
        }
        b.clear();
        assert!(b.is_empty() && b.timestamp.is_none() && b.check().is_ok());
    }

    #[test]
    fn a_block_without_acc_weight_reads_as_nan_weights() {
        let mut b = FusedFrames::default();
        b.push(&row(0));
        b.push(&row(1));
        // A block written before the column existed.
        b.acc_weight.clear();
        let back = FusedFrames::decode(b.encode_to_vec().as_slice()).expect("decodes");
        let rows: Vec<FusedRow> = back
            .rows()
            .expect("an absent column is not ragged")
            .collect();
        assert!(rows.iter().all(|r| r.acc_weight.is_nan()));
        assert_eq!(rows[1].theta_hy_deg, 1.0);
        b.acc_weight.push(0.5);
        assert_eq!(b.check().expect_err("one of two").column, "acc_weight");
    }

    #[test]
    fn a_ragged_block_is_refused_naming_the_column() {
        let mut b = FusedFrames::default();
        b.push(&row(0));
        b.push(&row(1));
        b.nis.pop();
        let e = b.check().expect_err("ragged");
        assert_eq!(
            e,
            RaggedBlock {
                column: "nis",
                len: 1,
                frames: 2
            }
        );
        assert!(b.rows().is_err());
    }
}
