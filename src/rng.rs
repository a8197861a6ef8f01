//! The one RNG type of a run. Every random choice (the fleet's start, the requests' points
//! inside a cell, RR's draws, the dispatcher's ties) takes its stream from a seed through this
//! type, so the same seed gives the same run. It lives apart from [`crate::sim`] and
//! [`crate::rebalance`] so that both import it without importing each other.

/// The one RNG of a run (portable: the same seed gives the same stream on every platform).
pub type SimRng = rand::rngs::Xoshiro256PlusPlus;
