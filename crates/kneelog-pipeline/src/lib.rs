//! Session-level jobs of kneelog, between the session I/O of kneelog-mcap and the math of
//! kneelog-fusion: fusing a session (and an archive of them), evaluating and summarising a
//! fused session, the benchmark's passes, and the one output policy every written file
//! follows. The `kneelog` binary is clap arguments and printing over these.

pub mod batch;
pub mod bench;
pub mod cat;
pub mod day;
pub mod error;
pub mod eval;
pub mod export;
pub mod frames;
pub mod fuse;
pub mod fusion_record;
pub mod gait;
pub mod hemisphere;
/// Event labels of the recording protocol (defined in kneelog-types).
pub use kneelog_types::labels;
pub mod live_fusion;
pub mod merge;
pub mod output;
pub mod report;
pub mod utc;

pub use error::{Context, Error, ErrorKind, Result};

/// Short names for the channels `kneelog fuse` derives (defined in `kneelog_mcap::topics`).
pub mod derived {
    pub use kneelog_mcap::topics::{
        FUSION_ALIGNMENT as ALIGNMENT, FUSION_ANGLES as ANGLES, FUSION_EVENTS as EVENTS,
        FUSION_FILTER as FILTER, FUSION_FRAMES as FRAMES, FUSION_LOG as LOG,
        FUSION_MISALIGNMENT as MISALIGNMENT, FUSION_MODEL_PREFIX as MODEL_PREFIX,
        FUSION_SCENE as SCENE, FUSION_TF as TF, FUSION_TF_STATIC as TF_STATIC,
        FUSION_THETA_HY as THETA_HY,
    };

    /// Every derived topic: these are replaced, never copied, when a fused file is fused
    /// again.
    pub const ALL: [&str; 11] = [
        THETA_HY,
        FRAMES,
        EVENTS,
        ALIGNMENT,
        MISALIGNMENT,
        TF,
        TF_STATIC,
        ANGLES,
        FILTER,
        LOG,
        SCENE,
    ];

    /// True for a topic `kneelog fuse` derives (the fixed ones and the leg model's).
    pub fn is_derived(topic: &str) -> bool {
        ALL.contains(&topic) || topic.starts_with(MODEL_PREFIX)
    }
}
