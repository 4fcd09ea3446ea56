//! The `kneelog.fusion` metadata record as a type: written once at the end of a fused
//! session by fuse, read by batch fuse's up-to-date check, by eval and by the report, so the
//! keys (`kneelog_mcap::meta::fusion`) are spelled in one place and both sides agree.

use std::collections::BTreeMap;

use kneelog_mcap::meta::fusion as key;

/// What fuse did to a session. Every field is optional on reading (a file from another
/// version may lack one); fuse writes all but `quality`, `warnings` (written only when
/// something is weak) and `gyro_lag_ms` (only when it was estimated).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FusionRecord {
    /// Version of the software that fused.
    pub software_version: Option<String>,
    /// Fusion method (`kneelog`, `tognetti2015`).
    pub method: Option<String>,
    /// The parameters as TOML.
    pub params: Option<String>,
    /// Static window used, `START..END` ns.
    pub static_window_ns: Option<String>,
    /// Flexion window used, `START..END` ns.
    pub flexion_window_ns: Option<String>,
    /// Thigh sensor-to-segment rotation, 9 numbers row-major.
    pub thigh_rotation: Option<String>,
    /// Shank sensor-to-segment rotation, 9 numbers row-major.
    pub shank_rotation: Option<String>,
    /// A failed alignment was passed with `--force` (as written: `true` or `false`).
    pub forced: Option<String>,
    /// `degraded`, `goniometer_only` or `imu_only` (no goniometer); None when nothing is weak.
    pub quality: Option<String>,
    /// What is weak, one line each; None when nothing is.
    pub warnings: Option<String>,
    /// Where the windows came from: `flags`, `events`, `detected`.
    pub windows_source: Option<String>,
    /// Estimated gyro clock offset, ms.
    pub gyro_lag_ms: Option<String>,
    /// SHA-256 of the input file, hex.
    pub input_sha256: Option<String>,
}

impl FusionRecord {
    /// The fields of each key, in one table for reading and writing.
    fn slots(&mut self) -> [(&'static str, &mut Option<String>); 13] {
        [
            (key::SOFTWARE_VERSION, &mut self.software_version),
            (key::METHOD, &mut self.method),
            (key::PARAMS, &mut self.params),
            (key::STATIC_WINDOW_NS, &mut self.static_window_ns),
            (key::FLEXION_WINDOW_NS, &mut self.flexion_window_ns),
            (key::THIGH_ROTATION, &mut self.thigh_rotation),
            (key::SHANK_ROTATION, &mut self.shank_rotation),
            (key::FORCED, &mut self.forced),
            (key::QUALITY, &mut self.quality),
            (key::WARNINGS, &mut self.warnings),
            (key::WINDOWS_SOURCE, &mut self.windows_source),
            (key::GYRO_LAG_MS, &mut self.gyro_lag_ms),
            (key::INPUT_SHA256, &mut self.input_sha256),
        ]
    }

    /// Reads the record from its metadata fields (unknown keys are ignored).
    pub fn from_fields(fields: &BTreeMap<String, String>) -> Self {
        let mut r = Self::default();
        for (k, slot) in r.slots() {
            *slot = fields.get(k).cloned();
        }
        r
    }

    /// The metadata fields to write (absent fields are left out).
    pub fn to_fields(&self) -> BTreeMap<String, String> {
        let mut r = self.clone();
        r.slots()
            .into_iter()
            .filter_map(|(k, v)| v.take().map(|v| (k.to_string(), v)))
            .collect()
    }

    /// True when the alignment was forced past a failed check.
    pub fn was_forced(&self) -> bool {
        self.forced.as_deref() == Some("true")
    }

    /// The warnings, one per line (empty when there are none).
    pub fn warning_lines(&self) -> Vec<String> {
        self.warnings
            .as_deref()
            .map(|w| w.lines().map(str::to_owned).collect())
            .unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_round_trip_and_absent_ones_stay_absent() {
        let mut m = BTreeMap::new();
        m.insert(key::METHOD.to_string(), "kneelog".to_string());
        m.insert(key::FORCED.to_string(), "true".to_string());
        m.insert(key::WARNINGS.to_string(), "a\nb".to_string());
        m.insert("unrelated".to_string(), "x".to_string());
        let r = FusionRecord::from_fields(&m);
        assert_eq!(r.method.as_deref(), Some("kneelog"));
        assert!(r.was_forced());
        assert_eq!(r.warning_lines(), vec!["a", "b"]);
        assert_eq!(r.quality, None);
        m.remove("unrelated");
        assert_eq!(r.to_fields(), m);
        assert!(FusionRecord::default().to_fields().is_empty());
    }
}
