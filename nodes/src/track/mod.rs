//! Tracking through a sequence (paper §3): the coarse region model per frame, then the
//! fine FFD fit initialised from it.

pub mod coarse;
pub mod fine;
pub mod kernel;
