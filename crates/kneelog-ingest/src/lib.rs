//! Getting real devices into kneelog session files.
//!
//! - [`protocol`]: the UDP datagram codec (docs/protocol.md).
//! - [`clock`]: device clocks -> one session clock (offset and drift per clock domain).
//! - [`reorder`]: per-device reorder buffer (duplicates, gaps, late packets).
//! - [`recorder`]: datagrams -> session file, every fault counted; [`udp`]: the socket loop
//!   and the reference sender (`kneelog replay`) with fault injection.
//! - [`csv`]: CSV v1 import (docs/format.md); [`xsens`]: Xsens MT Manager text exports;
//!   [`sensbiotk`]: sensbiotk FOX IMU logs (thigh and shank, no goniometer);
//!   [`gonio_synth`]: a synthetic goniometer for recordings without one.

#![cfg_attr(test, allow(clippy::unwrap_used))] // tests may unwrap

pub mod clock;
pub mod csv;
pub mod gonio_synth;
pub mod marks;
pub mod protocol;
pub mod recorder;
pub mod reorder;
mod select;
pub mod sensbiotk;
mod session;
pub mod udp;
pub mod xsens;

use std::collections::BTreeMap;

use kneelog_mcap::meta;

/// Errors of the ingest crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Socket or file I/O.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// Reading or writing the session file.
    #[error(transparent)]
    Mcap(#[from] kneelog_mcap::Error),
    /// A CSV v1 file that does not follow docs/format.md.
    #[error("{path}: {}{message}", at_line(*.line))]
    Csv {
        /// File.
        path: String,
        /// 1-based line number (0: the file as a whole).
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// An Xsens export that cannot be read.
    #[error("{path}: {}{message}", at_line(*.line))]
    Xsens {
        /// File.
        path: String,
        /// 1-based line number (0: the file as a whole).
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A sensbiotk FOX IMU file that cannot be read.
    #[error("{path}: {}{message}", at_line(*.line))]
    Sensbiotk {
        /// File.
        path: String,
        /// 1-based line number (0: the file as a whole).
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Inconsistent inputs or options.
    #[error("{0}")]
    Invalid(String),
    /// Should not happen.
    #[error("internal error: {0}")]
    Internal(String),
}

/// `line N: ` for a line, nothing for the file as a whole (line 0).
fn at_line(line: usize) -> String {
    if line == 0 {
        String::new()
    } else {
        format!("line {line}: ")
    }
}

/// At most ~100 bytes of an input text, for error messages (a cell or line can be megabytes).
pub(crate) fn quote(text: &str) -> String {
    if text.len() <= 100 {
        return text.to_string();
    }
    let mut end = 100;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}... ({} bytes)", &text[..end], text.len())
}

/// A two-point goniometer calibration `(theta1_deg, delta_r1, theta2_deg, delta_r2)`.
pub type TwoPointCal = (f64, f64, f64, f64);

/// `kneelog.goniometer_calibration` fields of a two-point calibration.
pub fn calibration_fields(t1: f64, r1: f64, t2: f64, r2: f64) -> BTreeMap<String, String> {
    meta::GoniometerCalibration {
        theta1_deg: t1,
        delta_r1: r1,
        theta2_deg: t2,
        delta_r2: r2,
    }
    .to_fields()
}

/// Parses a two-point calibration `theta1:dR1,theta2:dR2` (e.g. `0:12.5,90:-40.1`) into
/// `(theta1_deg, delta_r1, theta2_deg, delta_r2)`; both points finite and distinct.
pub fn parse_gonio_cal(s: &str) -> Result<(f64, f64, f64, f64), String> {
    let bad = || {
        format!(
            "`{}` is not `theta1:dR1,theta2:dR2` (e.g. `0:12.5,90:-40.1`)",
            quote(s)
        )
    };
    let pts: Vec<(f64, f64)> = s
        .split(',')
        .map(|p| {
            let (a, b) = p.split_once(':').ok_or_else(bad)?;
            let a: f64 = a.trim().parse().map_err(|_| bad())?;
            let b: f64 = b.trim().parse().map_err(|_| bad())?;
            if a.is_finite() && b.is_finite() {
                Ok((a, b))
            } else {
                Err(bad())
            }
        })
        .collect::<Result<_, _>>()?;
    if pts.len() != 2 {
        return Err(bad());
    }
    if pts[0].0 == pts[1].0 || pts[0].1 == pts[1].1 {
        return Err(format!(
            "`{}`: the two calibration points must differ in angle and dR",
            quote(s)
        ));
    }
    Ok((pts[0].0, pts[0].1, pts[1].0, pts[1].1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gonio_cal_parses_and_rejects() {
        assert_eq!(
            parse_gonio_cal("0:12.5, 90:-40.25"),
            Ok((0.0, 12.5, 90.0, -40.25))
        );
        assert!(parse_gonio_cal("0:1").is_err());
        assert!(parse_gonio_cal("0:1,0:2").is_err());
        assert!(parse_gonio_cal("0:1,90:1").is_err());
        assert!(parse_gonio_cal("0:nan,90:1").is_err());
        assert!(parse_gonio_cal("a:b,c:d").is_err());
    }
}
