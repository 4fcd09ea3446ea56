//! The integration tests of kneelog-mcap, one module per file beside this one, linked as one
//! test binary (each separate binary was another link: CI time).

mod doctor;
mod sample_decoder;
mod session_io;
mod wcore;
