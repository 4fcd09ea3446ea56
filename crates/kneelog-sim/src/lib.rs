//! kneelog-sim
