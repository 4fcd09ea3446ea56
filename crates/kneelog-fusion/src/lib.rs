//! kneelog-fusion
