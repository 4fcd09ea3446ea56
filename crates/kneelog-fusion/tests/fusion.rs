//! The integration tests of kneelog-fusion, one module per file beside this one, linked as one
//! test binary (each separate binary was another link: CI time).

mod alignment;
mod common;
mod consistency;
mod filter;
mod gyro_rate;
mod imu_only;
mod method;
mod operator_free;
mod pipeline;
mod seel;
mod session_alignment;
mod simio;
