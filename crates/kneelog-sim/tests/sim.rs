//! The integration tests of kneelog-sim, one module per file beside this one, linked as one
//! test binary (each separate binary was another link: CI time).

mod contacts;
mod imu_errors;
mod physics;
mod placement;
mod properties;
mod realism;
mod sport;
