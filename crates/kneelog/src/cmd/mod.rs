//! One module per subcommand.

pub mod demo;
pub mod eval;
pub mod fuse;
pub mod info;
pub mod record;
