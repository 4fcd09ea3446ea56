//! Per-device reorder buffer: releases packets in sequence order, drops duplicates, and
//! declares a gap when a missing sequence number has not come within the window.

use std::collections::BTreeMap;

/// A sequence number this far below the next expected one (and never declared missing) is
/// taken as a device restart rather than a very late packet.
pub const RESTART_DISTANCE: u64 = 1024;
/// How many declared-missing sequence numbers are remembered to recognise late arrivals.
const MISSING_MEMORY: usize = 65_536;

/// What became of a pushed packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Buffered (or released at once).
    Accepted,
    /// Already seen: dropped.
    Duplicate,
    /// Its number had already been declared missing: released at once, out of order
    /// (nothing that arrives is lost), and counted.
    Late,
    /// The device restarted its numbering: the buffer was flushed and restarted here.
    Restart,
}

/// Something the buffer releases, in the order it must be written.
#[derive(Debug, Clone, PartialEq)]
pub enum Release<T> {
    /// A packet, with its sequence number.
    Item(u64, T),
    /// Sequence numbers `first .. first + count` never came within the window.
    Gap {
        /// First missing number.
        first: u64,
        /// How many are missing.
        count: u64,
    },
}

/// Reorder buffer of one device.
#[derive(Debug)]
pub struct ReorderBuffer<T> {
    window_ns: u64,
    max_pending: usize,
    next: Option<u64>,
    /// seq -> (arrival time ns, item).
    pending: BTreeMap<u64, (u64, T)>,
    missing: MissingSet,
}

/// The declared-missing numbers a buffer remembers, as disjoint ranges, so that a gap of any
/// size costs the same bounded work: at most [`MISSING_MEMORY`] numbers in all (the first
/// ones of each gap; the lowest forgotten first) in at most that many ranges.
#[derive(Debug, Default)]
struct MissingSet {
    /// start -> end (exclusive).
    ranges: BTreeMap<u64, u64>,
    len: u64,
}

impl MissingSet {
    /// Remembers `start..end` (above every range already held: gaps are declared in order).
    fn insert(&mut self, start: u64, end: u64) {
        let start = match self.ranges.last_key_value() {
            Some((_, &top)) => start.max(top),
            None => start,
        };
        if start < end {
            self.ranges.insert(start, end);
            self.len += end - start;
        }
        let cap = MISSING_MEMORY as u64;
        while self.len > cap || self.ranges.len() > MISSING_MEMORY {
            let Some(first) = self.ranges.first_entry() else {
                break;
            };
            let (lo, hi) = (*first.key(), *first.get());
            let excess = self.len.saturating_sub(cap);
            if excess == 0 || hi - lo <= excess {
                first.remove();
                self.len -= hi - lo;
            } else {
                first.remove();
                self.ranges.insert(lo + excess, hi);
                self.len -= excess;
            }
        }
    }

    /// Forgets `seq` if it is remembered; true when it was.
    fn remove(&mut self, seq: u64) -> bool {
        let Some((&lo, &hi)) = self.ranges.range(..=seq).next_back() else {
            return false;
        };
        if seq >= hi {
            return false;
        }
        self.ranges.remove(&lo);
        if lo < seq {
            self.ranges.insert(lo, seq);
        }
        if seq + 1 < hi {
            self.ranges.insert(seq + 1, hi);
        }
        self.len -= 1;
        true
    }

    fn clear(&mut self) {
        self.ranges.clear();
        self.len = 0;
    }
}

impl<T> ReorderBuffer<T> {
    /// A buffer that waits at most `window_ns` (host time) for a missing packet, and holds
    /// at most `max_pending` packets.
    pub fn new(window_ns: u64, max_pending: usize) -> Self {
        Self {
            window_ns,
            max_pending: max_pending.max(1),
            next: None,
            pending: BTreeMap::new(),
            missing: MissingSet::default(),
        }
    }

    /// Packets waiting for an earlier number.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Arrival time of the packet that would be released next, if any waits.
    pub fn head_arrival(&self) -> Option<u64> {
        self.pending.first_key_value().map(|(_, (t, _))| *t)
    }

    /// Releases the lowest waiting packet now (declaring the hole before it a gap) and what
    /// follows it in order: for a memory bound across buffers.
    pub fn release_head(&mut self, out: &mut Vec<Release<T>>) {
        self.force_head(out);
    }

    /// Offers a packet that arrived at host time `now_ns`; releases what became ready.
    /// The device's first packets wait the window like any other, so that one overtaken
    /// by a later number still comes out first (and is not taken for a duplicate).
    pub fn push(&mut self, seq: u64, item: T, now_ns: u64, out: &mut Vec<Release<T>>) -> Admission {
        let Some(next) = self.next else {
            if self.pending.contains_key(&seq) {
                return Admission::Duplicate;
            }
            self.pending.insert(seq, (now_ns, item));
            while self.pending.len() > self.max_pending {
                self.force_head(out);
            }
            return Admission::Accepted;
        };
        if seq < next {
            if self.missing.remove(seq) {
                out.push(Release::Item(seq, item));
                return Admission::Late;
            }
            if next - seq > RESTART_DISTANCE {
                self.flush(out);
                self.missing.clear();
                self.next = Some(seq);
                self.pending.insert(seq, (now_ns, item));
                self.release_ready(out);
                return Admission::Restart;
            }
            return Admission::Duplicate;
        }
        if self.pending.contains_key(&seq) {
            return Admission::Duplicate;
        }
        self.pending.insert(seq, (now_ns, item));
        self.release_ready(out);
        while self.pending.len() > self.max_pending {
            self.force_head(out);
        }
        Admission::Accepted
    }

    /// Releases packets whose wait for an earlier number has exceeded the window.
    pub fn poll(&mut self, now_ns: u64, out: &mut Vec<Release<T>>) {
        while let Some((_, (arrived, _))) = self.pending.first_key_value() {
            if now_ns.saturating_sub(*arrived) < self.window_ns {
                break;
            }
            self.force_head(out);
        }
    }

    /// Releases everything still buffered (end of recording), declaring the holes as gaps.
    pub fn flush(&mut self, out: &mut Vec<Release<T>>) {
        while !self.pending.is_empty() {
            self.force_head(out);
        }
    }

    fn force_head(&mut self, out: &mut Vec<Release<T>>) {
        let Some((&head, _)) = self.pending.first_key_value() else {
            return;
        };
        let next = self.next.unwrap_or(head);
        if head > next {
            out.push(Release::Gap {
                first: next,
                count: head - next,
            });
            // Remember (a bounded number of) the missing numbers to tell late from duplicate.
            self.missing
                .insert(next, head.min(next.saturating_add(MISSING_MEMORY as u64)));
        }
        self.next = Some(head);
        self.release_ready(out);
    }

    fn release_ready(&mut self, out: &mut Vec<Release<T>>) {
        let Some(mut next) = self.next else { return };
        while let Some(entry) = self.pending.first_entry() {
            if *entry.key() != next {
                break;
            }
            let (_, item) = entry.remove();
            out.push(Release::Item(next, item));
            // A device may send u64::MAX; the number after it is not wrapped to 0.
            next = next.saturating_add(1);
        }
        self.next = Some(next);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn items(out: &[Release<u64>]) -> Vec<u64> {
        out.iter()
            .filter_map(|r| match r {
                Release::Item(s, _) => Some(*s),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn reorders_within_window_and_drops_duplicates() {
        let mut b = ReorderBuffer::new(1000, 100);
        let mut out = Vec::new();
        for (i, s) in [10u64, 12, 11, 11, 13, 10, 15, 14].iter().enumerate() {
            let a = b.push(*s, *s, i as u64, &mut out);
            let dup = (i == 3) || (i == 5);
            assert_eq!(a == Admission::Duplicate, dup, "push {s}");
        }
        b.poll(7 + 1000, &mut out);
        assert_eq!(items(&out), vec![10, 11, 12, 13, 14, 15]);
        assert!(out.iter().all(|r| matches!(r, Release::Item(..))));
    }

    #[test]
    fn declares_gap_after_window_and_accepts_late_arrival() {
        let mut b = ReorderBuffer::new(1000, 100);
        let mut out = Vec::new();
        b.push(0, 0, 0, &mut out);
        b.push(3, 3, 10, &mut out);
        b.poll(500, &mut out);
        assert!(out.is_empty());
        b.poll(1000, &mut out);
        assert_eq!(items(&out), vec![0]);
        b.poll(1010, &mut out);
        assert_eq!(out[1], Release::Gap { first: 1, count: 2 });
        assert_eq!(items(&out), vec![0, 3]);
        assert_eq!(b.push(2, 2, 2000, &mut out), Admission::Late);
        assert_eq!(b.push(2, 2, 2001, &mut out), Admission::Duplicate);
        assert_eq!(items(&out), vec![0, 3, 2]);
    }

    #[test]
    fn overflow_forces_release_and_restart_is_detected() {
        let mut b = ReorderBuffer::new(u64::MAX, 3);
        let mut out = Vec::new();
        for s in [0u64, 2, 3, 4, 5] {
            b.push(s, s, 0, &mut out);
        }
        assert_eq!(items(&out), vec![0, 2, 3, 4, 5]);
        assert_eq!(out[1], Release::Gap { first: 1, count: 1 });
        for s in 6..3000 {
            b.push(s, s, 0, &mut out);
        }
        out.clear();
        assert_eq!(b.push(0, 0, 0, &mut out), Admission::Restart);
        assert_eq!(b.push(1, 1, 0, &mut out), Admission::Accepted);
        assert_eq!(items(&out), vec![0, 1]);
    }

    #[test]
    fn sequence_jumps_cost_bounded_bookkeeping() {
        // Random 64-bit jumps (a hostile or broken sender): every gap is one range, the
        // memory stays within MISSING_MEMORY numbers, and late arrivals are still told apart.
        let mut b = ReorderBuffer::new(0, 4);
        let mut out = Vec::new();
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut seqs = Vec::new();
        for _ in 0..5000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            seqs.push(x);
            b.push(x, x, 0, &mut out);
            b.poll(1, &mut out);
        }
        assert!(b.missing.len <= MISSING_MEMORY as u64, "{}", b.missing.len);
        assert!(b.missing.ranges.len() <= MISSING_MEMORY);
        let held: u64 = b.missing.ranges.iter().map(|(lo, hi)| hi - lo).sum();
        assert_eq!(held, b.missing.len);

        // A fresh buffer: gap 1..100_000 declared; its first MISSING_MEMORY numbers are
        // remembered, so they arrive late (and split the one range they were in).
        let mut b = ReorderBuffer::new(0, 100);
        let mut out = Vec::new();
        b.push(0, 0, 0, &mut out);
        b.push(100_000, 1, 0, &mut out);
        b.poll(1, &mut out);
        assert_eq!(
            out[1],
            Release::Gap {
                first: 1,
                count: 99_999
            }
        );
        assert_eq!(b.push(5, 5, 2, &mut out), Admission::Late);
        assert_eq!(b.push(6, 6, 2, &mut out), Admission::Late);
        assert_eq!(b.push(1000, 7, 2, &mut out), Admission::Late);
        assert_eq!(b.missing.len, MISSING_MEMORY as u64 - 3);
        assert_eq!(b.missing.ranges.len(), 3, "{:?}", b.missing.ranges);
        // The end of the sequence space does not wrap.
        let mut b = ReorderBuffer::new(0, 100);
        let mut out = Vec::new();
        b.push(u64::MAX - 1, 0, 0, &mut out);
        b.push(u64::MAX, 1, 0, &mut out);
        b.poll(0, &mut out);
        assert_eq!(items(&out), vec![u64::MAX - 1, u64::MAX]);
    }

    #[test]
    fn a_packet_overtaken_before_the_first_is_not_a_duplicate() {
        let mut b = ReorderBuffer::new(1000, 100);
        let mut out = Vec::new();
        assert_eq!(b.push(6, 6, 0, &mut out), Admission::Accepted);
        assert_eq!(b.push(5, 5, 1, &mut out), Admission::Accepted);
        assert_eq!(b.push(7, 7, 2, &mut out), Admission::Accepted);
        assert_eq!(b.push(5, 5, 3, &mut out), Admission::Duplicate);
        assert!(out.is_empty(), "nothing leaves before the window");
        b.poll(500, &mut out);
        assert!(out.is_empty());
        b.poll(1001, &mut out);
        assert_eq!(items(&out), vec![5, 6, 7]);
        assert!(out.iter().all(|r| matches!(r, Release::Item(..))));
        // Once started, packets leave as soon as they are in order.
        assert_eq!(b.push(8, 8, 1002, &mut out), Admission::Accepted);
        assert_eq!(items(&out), vec![5, 6, 7, 8]);
        // A full buffer starts the device too.
        let mut b = ReorderBuffer::new(u64::MAX, 2);
        let mut out = Vec::new();
        for s in [3u64, 2, 4] {
            b.push(s, s, 0, &mut out);
        }
        assert_eq!(items(&out), vec![2, 3, 4]);
    }

    #[test]
    fn flush_releases_everything_in_order() {
        let mut b = ReorderBuffer::new(u64::MAX, 100);
        let mut out = Vec::new();
        for s in [5u64, 9, 7] {
            b.push(s, s, 0, &mut out);
        }
        b.flush(&mut out);
        assert_eq!(items(&out), vec![5, 7, 9]);
        let gaps: u64 = out
            .iter()
            .map(|r| match r {
                Release::Gap { count, .. } => *count,
                _ => 0,
            })
            .sum();
        assert_eq!(gaps, 2);
        assert_eq!(b.pending(), 0);
    }
}
