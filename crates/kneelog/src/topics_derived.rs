//! Short names for the channels `kneelog fuse` derives (defined in `kneelog_mcap::topics`).

pub use kneelog_mcap::topics::{
    FUSION_ALIGNMENT as ALIGNMENT, FUSION_CALIBRATION as CALIBRATION,
    FUSION_INNOVATION as INNOVATION, FUSION_MISALIGNMENT as MISALIGNMENT,
    FUSION_SEGMENTS as SEGMENTS, FUSION_THETA_ACC as THETA_ACC, FUSION_THETA_G as THETA_G,
    FUSION_THETA_HY as THETA_HY, REFERENCE_THETA_R as THETA_R,
};

/// Every derived topic: these are replaced, never copied, when a fused file is fused again.
pub const ALL: [&str; 9] = [
    THETA_HY,
    THETA_G,
    THETA_ACC,
    THETA_R,
    CALIBRATION,
    INNOVATION,
    ALIGNMENT,
    MISALIGNMENT,
    SEGMENTS,
];
