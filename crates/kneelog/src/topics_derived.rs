//! Short names for the channels `kneelog fuse` derives (defined in `kneelog_mcap::topics`).

pub use kneelog_mcap::topics::{
    FUSION_ALIGNMENT as ALIGNMENT, FUSION_EVENTS as EVENTS, FUSION_FRAMES as FRAMES,
    FUSION_MISALIGNMENT as MISALIGNMENT, FUSION_THETA_HY as THETA_HY,
};

/// Every derived topic: these are replaced, never copied, when a fused file is fused again.
pub const ALL: [&str; 5] = [THETA_HY, FRAMES, EVENTS, ALIGNMENT, MISALIGNMENT];
