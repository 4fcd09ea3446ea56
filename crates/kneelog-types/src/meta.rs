//! Names and keys of the MCAP Metadata records kneelog writes (docs/format.md, "Metadata"),
//! and typed readers for the records whose values are numbers: one spelling and one parser
//! for every writer and reader (the simulator, the importers, fuse, export, the viewer).
//!
//! `kneelog.session` and `kneelog.truth` stay free maps of strings: importers add their own
//! keys and the tools show them as they are. The `kneelog.fusion` record is typed in
//! kneelog-pipeline (its `FusionRecord`), next to the job that writes it.

use std::collections::BTreeMap;
use std::fmt;

/// Session description record.
pub const SESSION: &str = "kneelog.session";
/// Two-point goniometer calibration (paper Eq. 4).
pub const GONIOMETER_CALIBRATION: &str = "kneelog.goniometer_calibration";
/// Sensor-to-segment rotations of the reference IMUs.
pub const REFERENCE_ALIGNMENT: &str = "kneelog.reference_alignment";
/// Simulator ground truth parameters (free keys).
pub const TRUTH: &str = "kneelog.truth";
/// Parameters and results of `kneelog fuse` (free keys).
pub const FUSION: &str = "kneelog.fusion";

/// Keys of [`SESSION`].
pub mod session {
    /// Subject identifier.
    pub const SUBJECT: &str = "subject";
    /// `left` or `right`.
    pub const SIDE: &str = "side";
    /// Protocol name.
    pub const PROTOCOL: &str = "protocol";
    /// Nominal sampling rate, Hz.
    pub const NOMINAL_RATE_HZ: &str = "nominal_rate_hz";
    /// Version of the software that recorded the session.
    pub const SOFTWARE_VERSION: &str = "software_version";
    /// Where the data came from: `sim`, `udp`, `xsens`, `csv`, ...
    pub const SOURCE: &str = "source";
    /// Subject height, m (optional).
    pub const HEIGHT_M: &str = "height_m";
    /// Thigh length, m (optional).
    pub const THIGH_LENGTH_M: &str = "thigh_length_m";
    /// Shank length, m (optional).
    pub const SHANK_LENGTH_M: &str = "shank_length_m";
    /// `true` when the goniometer channel was synthesised (optional).
    pub const SYNTHETIC_GONIOMETER: &str = "synthetic_goniometer";
}

/// Keys of [`FUSION`], written by `kneelog fuse` and read by batch fuse's up-to-date
/// check, `eval` and `report`: one spelling for writer and readers.
pub mod fusion {
    /// Version of the software that fused.
    pub const SOFTWARE_VERSION: &str = "software_version";
    /// Fusion method (`kneelog`, `tognetti2015`).
    pub const METHOD: &str = "method";
    /// The parameters as TOML.
    pub const PARAMS: &str = "params";
    /// Static window used, `START..END` ns.
    pub const STATIC_WINDOW_NS: &str = "static_window_ns";
    /// Flexion window used, `START..END` ns.
    pub const FLEXION_WINDOW_NS: &str = "flexion_window_ns";
    /// Thigh sensor-to-segment rotation, 9 numbers row-major.
    pub const THIGH_ROTATION: &str = "thigh_rotation";
    /// Shank sensor-to-segment rotation, 9 numbers row-major.
    pub const SHANK_ROTATION: &str = "shank_rotation";
    /// `true` when a failed alignment was passed with `--force`.
    pub const FORCED: &str = "forced";
    /// `degraded` or `goniometer_only`; absent when nothing is weak.
    pub const QUALITY: &str = "quality";
    /// What is weak, one line each; absent when nothing is.
    pub const WARNINGS: &str = "warnings";
    /// Where the windows came from: `flags`, `events`, `detected`.
    pub const WINDOWS_SOURCE: &str = "windows_source";
    /// Estimated gyro clock offset, ms (kneelog method with gyros).
    pub const GYRO_LAG_MS: &str = "gyro_lag_ms";
    /// SHA-256 of the input file, hex.
    pub const INPUT_SHA256: &str = "input_sha256";
}

/// Keys of [`GONIOMETER_CALIBRATION`].
pub mod goniometer_calibration {
    /// First calibration angle, degrees.
    pub const THETA1_DEG: &str = "theta1_deg";
    /// Resistance difference at the first angle, ohm.
    pub const DELTA_R1: &str = "delta_r1";
    /// Second calibration angle, degrees.
    pub const THETA2_DEG: &str = "theta2_deg";
    /// Resistance difference at the second angle, ohm.
    pub const DELTA_R2: &str = "delta_r2";
}

/// Keys of [`REFERENCE_ALIGNMENT`].
pub mod reference_alignment {
    /// Thigh IMU sensor-to-segment rotation, 9 comma-separated numbers, row-major.
    pub const THIGH_S: &str = "thigh_s";
    /// Shank IMU sensor-to-segment rotation, 9 comma-separated numbers, row-major.
    pub const SHANK_S: &str = "shank_s";
}

/// Formats a 3x3 matrix as the 9 comma-separated row-major numbers the metadata uses
/// (shortest round-trip representation, so parse(format(m)) == m).
pub fn format_matrix(m: &[[f64; 3]; 3]) -> String {
    m.iter()
        .flatten()
        .map(|v| format!("{v:?}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// Parses 9 comma-separated row-major numbers; `None` unless exactly 9 finite numbers.
pub fn parse_matrix(s: &str) -> Option<[[f64; 3]; 3]> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect::<Option<Vec<_>>>()?;
    if v.len() != 9 {
        return None;
    }
    Some([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]])
}

/// Why a metadata record could not be read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MetaError {
    /// The record lacks a key its reader needs.
    Missing {
        /// Record name, e.g. `kneelog.goniometer_calibration`.
        record: &'static str,
        /// The missing key.
        key: &'static str,
    },
    /// A key holds a value that does not parse (not a finite number, not 9 numbers).
    Invalid {
        /// Record name.
        record: &'static str,
        /// The key.
        key: &'static str,
        /// The value as written (at most 100 bytes of it).
        value: String,
        /// What was expected.
        expected: &'static str,
    },
}

impl fmt::Display for MetaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MetaError::Missing { record, key } => write!(f, "metadata `{record}` has no `{key}`"),
            MetaError::Invalid {
                record,
                key,
                value,
                expected,
            } => write!(
                f,
                "metadata `{record}`.`{key}` = `{value}` is not {expected}"
            ),
        }
    }
}

impl std::error::Error for MetaError {}

fn field<'a>(
    fields: &'a BTreeMap<String, String>,
    record: &'static str,
    key: &'static str,
) -> Result<&'a str, MetaError> {
    fields
        .get(key)
        .map(String::as_str)
        .ok_or(MetaError::Missing { record, key })
}

fn invalid(record: &'static str, key: &'static str, v: &str, expected: &'static str) -> MetaError {
    let mut end = v.len().min(100);
    while !v.is_char_boundary(end) {
        end -= 1;
    }
    MetaError::Invalid {
        record,
        key,
        value: v[..end].to_string(),
        expected,
    }
}

fn finite(
    fields: &BTreeMap<String, String>,
    record: &'static str,
    key: &'static str,
) -> Result<f64, MetaError> {
    let v = field(fields, record, key)?;
    v.trim()
        .parse::<f64>()
        .ok()
        .filter(|x| x.is_finite())
        .ok_or_else(|| invalid(record, key, v, "a finite number"))
}

/// The `kneelog.goniometer_calibration` record: the two points of the paper's Eq. 4.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoniometerCalibration {
    /// First calibration angle, degrees.
    pub theta1_deg: f64,
    /// Resistance difference at the first angle, ohm.
    pub delta_r1: f64,
    /// Second calibration angle, degrees.
    pub theta2_deg: f64,
    /// Resistance difference at the second angle, ohm.
    pub delta_r2: f64,
}

impl GoniometerCalibration {
    /// Reads the record's four numbers; extra keys are ignored.
    pub fn from_fields(fields: &BTreeMap<String, String>) -> Result<Self, MetaError> {
        use goniometer_calibration as k;
        let r = GONIOMETER_CALIBRATION;
        Ok(Self {
            theta1_deg: finite(fields, r, k::THETA1_DEG)?,
            delta_r1: finite(fields, r, k::DELTA_R1)?,
            theta2_deg: finite(fields, r, k::THETA2_DEG)?,
            delta_r2: finite(fields, r, k::DELTA_R2)?,
        })
    }

    /// The record's fields, numbers in their shortest round-trip form.
    pub fn to_fields(&self) -> BTreeMap<String, String> {
        use goniometer_calibration as k;
        BTreeMap::from([
            (k::THETA1_DEG.to_string(), format!("{:?}", self.theta1_deg)),
            (k::DELTA_R1.to_string(), format!("{:?}", self.delta_r1)),
            (k::THETA2_DEG.to_string(), format!("{:?}", self.theta2_deg)),
            (k::DELTA_R2.to_string(), format!("{:?}", self.delta_r2)),
        ])
    }
}

/// The `kneelog.reference_alignment` record: the reference IMUs' sensor-to-segment rotations
/// (row-major), so a reference orientation becomes a segment orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceAlignment {
    /// Thigh reference IMU, sensor to segment.
    pub thigh_s: [[f64; 3]; 3],
    /// Shank reference IMU, sensor to segment.
    pub shank_s: [[f64; 3]; 3],
}

impl ReferenceAlignment {
    /// Reads both matrices; extra keys (e.g. how they were estimated) are ignored.
    pub fn from_fields(fields: &BTreeMap<String, String>) -> Result<Self, MetaError> {
        use reference_alignment as k;
        let r = REFERENCE_ALIGNMENT;
        let matrix = |key: &'static str| {
            let v = field(fields, r, key)?;
            parse_matrix(v).ok_or_else(|| invalid(r, key, v, "9 finite comma-separated numbers"))
        };
        Ok(Self {
            thigh_s: matrix(k::THIGH_S)?,
            shank_s: matrix(k::SHANK_S)?,
        })
    }

    /// The record's two matrix fields ([`format_matrix`]).
    pub fn to_fields(&self) -> BTreeMap<String, String> {
        use reference_alignment as k;
        BTreeMap::from([
            (k::THIGH_S.to_string(), format_matrix(&self.thigh_s)),
            (k::SHANK_S.to_string(), format_matrix(&self.shank_s)),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_metadata_round_trip() {
        let m = [[1.0, 0.1, -0.2], [0.0, 1.0 / 3.0, 2.5e-9], [7.0, 8.0, 9.0]];
        assert_eq!(parse_matrix(&format_matrix(&m)), Some(m));
        assert_eq!(parse_matrix("1,2,3"), None);
        assert_eq!(parse_matrix("1,2,3,4,5,6,7,8,nan"), None);
    }

    #[test]
    fn calibration_round_trips_and_names_what_is_wrong() {
        let c = GoniometerCalibration {
            theta1_deg: 0.0,
            delta_r1: 12.5,
            theta2_deg: 90.0,
            delta_r2: -40.1,
        };
        assert_eq!(GoniometerCalibration::from_fields(&c.to_fields()), Ok(c));
        let mut f = c.to_fields();
        f.remove(goniometer_calibration::DELTA_R2);
        assert_eq!(
            GoniometerCalibration::from_fields(&f)
                .expect_err("no delta_r2")
                .to_string(),
            "metadata `kneelog.goniometer_calibration` has no `delta_r2`"
        );
        f.insert(goniometer_calibration::DELTA_R2.into(), "NaN".into());
        assert!(matches!(
            GoniometerCalibration::from_fields(&f),
            Err(MetaError::Invalid {
                key: "delta_r2",
                ..
            })
        ));
        f.insert(goniometer_calibration::DELTA_R2.into(), "é".repeat(80));
        let MetaError::Invalid { value, .. } =
            GoniometerCalibration::from_fields(&f).expect_err("too long")
        else {
            panic!("expected an invalid value")
        };
        assert_eq!(value.len(), 100);
    }

    #[test]
    fn reference_alignment_round_trips_and_ignores_extra_keys() {
        let a = ReferenceAlignment {
            thigh_s: [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
            shank_s: [[0.5, 0.25, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0 / 3.0]],
        };
        let mut f = a.to_fields();
        f.insert("method".into(), "estimated".into());
        assert_eq!(ReferenceAlignment::from_fields(&f), Ok(a));
        f.insert(reference_alignment::SHANK_S.into(), "1,2".into());
        assert!(matches!(
            ReferenceAlignment::from_fields(&f),
            Err(MetaError::Invalid { key: "shank_s", .. })
        ));
    }
}
