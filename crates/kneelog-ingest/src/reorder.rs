//! Per-device reorder buffer: releases packets in sequence order, drops duplicates, and
//! declares a gap when a missing sequence number has not come within the window.

use std::collections::{BTreeMap, BTreeSet};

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
    missing: BTreeSet<u64>,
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
            missing: BTreeSet::new(),
        }
    }

    /// Packets waiting for an earlier number.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Offers a packet that arrived at host time `now_ns`; releases what became ready.
    pub fn push(&mut self, seq: u64, item: T, now_ns: u64, out: &mut Vec<Release<T>>) -> Admission {
        let next = *self.next.get_or_insert(seq);
        if seq < next {
            if self.missing.remove(&seq) {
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
            for s in next..head.min(next + MISSING_MEMORY as u64) {
                self.missing.insert(s);
            }
            while self.missing.len() > MISSING_MEMORY {
                self.missing.pop_first();
            }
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
            next += 1;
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
