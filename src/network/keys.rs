//! The keys of the routing's priority queues: a node and its time, ordered by time, then
//! node. [`pack`]'s 16 bytes hold the time exactly (the columns' Dijkstra); [`Near`]'s 8 round
//! it down by under `2^-28` of itself, cheaper to move and compare, and exact enough wherever
//! the landmark bound's margin holds (the search and the landmarks' own Dijkstra).

use super::MAX_NODES;

/// A key that holds the time exactly: its `f64` bits above the node's 32.
#[inline]
pub(super) fn pack(d: f64, node: u32) -> std::cmp::Reverse<u128> {
    std::cmp::Reverse(((d.to_bits() as u128) << 32) | node as u128)
}

#[inline]
pub(super) fn unpack(k: std::cmp::Reverse<u128>) -> (f64, usize) {
    (
        f64::from_bits((k.0 >> 32) as u64),
        (k.0 & 0xffff_ffff) as usize,
    )
}

/// A search's queue key: a node and its time (`f64`, non-negative), ordered by time, then
/// node.
pub(super) trait Key: Ord + Copy {
    fn new(time: f64, node: u32) -> Self;
    fn time(self) -> f64;
    fn node(self) -> usize;
}

impl Key for std::cmp::Reverse<u128> {
    #[inline]
    fn new(time: f64, node: u32) -> Self {
        pack(time, node)
    }

    #[inline]
    fn time(self) -> f64 {
        unpack(self).0
    }

    #[inline]
    fn node(self) -> usize {
        unpack(self).1
    }
}

/// A key in 8 bytes: the time's `f64` bits with the low 24 (of the mantissa's 52) replaced by
/// the node ([`MAX_NODES`]), so the time is rounded down by less than `2^-28` of itself.
/// Cheaper to move and compare than [`pack`]'s 16 bytes; exact enough wherever the landmark
/// bound's margin holds ([`Landmarks::new`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(super) struct Near(std::cmp::Reverse<u64>);

impl Near {
    /// The key's bits that hold the node: every node id fits them ([`MAX_NODES`]).
    const NODE: u64 = MAX_NODES as u64;
}

impl Key for Near {
    #[inline]
    fn new(time: f64, node: u32) -> Self {
        Near(std::cmp::Reverse(
            (time.to_bits() & !Self::NODE) | node as u64,
        ))
    }

    #[inline]
    fn time(self) -> f64 {
        f64::from_bits(self.0.0 & !Self::NODE)
    }

    #[inline]
    fn node(self) -> usize {
        (self.0.0 & Self::NODE) as usize
    }
}
