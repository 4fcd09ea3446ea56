//! The end-to-end tests, one module per file beside this one, linked as one test binary.

mod bench_e2e;
mod cli_e2e;
mod conformance;
mod damage;
mod day_e2e;
mod demo_e2e;
mod export_e2e;
mod foxglove_e2e;
mod fuse_batch;
mod fuse_e2e;
mod gait_e2e;
mod guard_e2e;
mod ingest_e2e;
mod joint_position_e2e;
mod lean_files;
mod live_marks;
mod live_view;
mod outputs;
mod python_client;
mod report_e2e;
mod sensbiotk_e2e;
mod slip_step_e2e;
mod tidy;
mod tools_e2e;
mod view;
