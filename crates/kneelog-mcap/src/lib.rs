//! kneelog-mcap
