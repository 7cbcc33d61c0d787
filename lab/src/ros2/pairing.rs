//! Pairs colour and depth frames by header stamp.
//!
//! Each stream's stamps are taken to rise (a camera driver's do). A frame waits for a partner
//! of the other stream within the tolerance; it is dropped once the other stream has moved
//! past it by more than the tolerance, since no later partner can be close enough.

use std::collections::VecDeque;

/// At most this many frames of one stream wait for a partner (a stream whose stamps never
/// come near the other's would otherwise grow without bound).
const MAX_WAITING: usize = 64;

/// Waiting frames of both streams.
#[derive(Debug)]
pub struct Pairer<C, D> {
    tolerance_ns: i64,
    colour: VecDeque<(i64, C)>,
    depth: VecDeque<(i64, D)>,
    newest_colour: Option<i64>,
    newest_depth: Option<i64>,
    pub dropped_colour: u64,
    pub dropped_depth: u64,
}

impl<C, D> Pairer<C, D> {
    pub fn new(tolerance_ns: i64) -> Self {
        Self {
            tolerance_ns,
            colour: VecDeque::new(),
            depth: VecDeque::new(),
            newest_colour: None,
            newest_depth: None,
            dropped_colour: 0,
            dropped_depth: 0,
        }
    }

    /// A colour frame stamped `stamp_ns`; its depth partner if one waits.
    pub fn push_colour(&mut self, stamp_ns: i64, c: C) -> Option<(C, D)> {
        self.newest_colour = Some(self.newest_colour.map_or(stamp_ns, |n| n.max(stamp_ns)));
        let found = take_nearest(&mut self.depth, stamp_ns, self.tolerance_ns);
        let paired = match found {
            Some((skipped, d)) => {
                self.dropped_depth += skipped;
                Some((c, d))
            }
            None => {
                self.colour.push_back((stamp_ns, c));
                None
            }
        };
        self.dropped_depth += expire(&mut self.depth, stamp_ns, self.tolerance_ns);
        self.dropped_colour += cap(&mut self.colour);
        paired
    }

    /// A depth frame stamped `stamp_ns`; its colour partner if one waits.
    pub fn push_depth(&mut self, stamp_ns: i64, d: D) -> Option<(C, D)> {
        self.newest_depth = Some(self.newest_depth.map_or(stamp_ns, |n| n.max(stamp_ns)));
        let found = take_nearest(&mut self.colour, stamp_ns, self.tolerance_ns);
        let paired = match found {
            Some((skipped, c)) => {
                self.dropped_colour += skipped;
                Some((c, d))
            }
            None => {
                self.depth.push_back((stamp_ns, d));
                None
            }
        };
        self.dropped_colour += expire(&mut self.colour, stamp_ns, self.tolerance_ns);
        self.dropped_depth += cap(&mut self.depth);
        paired
    }

    /// Counts the frames still waiting as dropped; (colour, depth) dropped in all.
    pub fn finish(&mut self) -> (u64, u64) {
        self.dropped_colour += self.colour.drain(..).count() as u64;
        self.dropped_depth += self.depth.drain(..).count() as u64;
        (self.dropped_colour, self.dropped_depth)
    }
}

/// Removes the waiting frame nearest `stamp` within `tol` and every older one; returns how
/// many older ones went with it and the frame.
fn take_nearest<T>(queue: &mut VecDeque<(i64, T)>, stamp: i64, tol: i64) -> Option<(u64, T)> {
    let best = queue
        .iter()
        .enumerate()
        .map(|(i, (s, _))| (i, (s - stamp).abs()))
        .filter(|&(_, gap)| gap <= tol)
        .min_by_key(|&(_, gap)| gap)?
        .0;
    let skipped = queue.drain(..best).count() as u64;
    queue.pop_front().map(|(_, t)| (skipped, t))
}

/// Drops the frames the other stream (now at `newest_other`) has passed by more than `tol`.
fn expire<T>(queue: &mut VecDeque<(i64, T)>, newest_other: i64, tol: i64) -> u64 {
    let mut n = 0;
    while queue.front().is_some_and(|(s, _)| s + tol < newest_other) {
        queue.pop_front();
        n += 1;
    }
    n
}

fn cap<T>(queue: &mut VecDeque<(i64, T)>) -> u64 {
    let mut n = 0;
    while queue.len() > MAX_WAITING {
        queue.pop_front();
        n += 1;
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    #[test]
    fn pairs_within_the_tolerance_in_either_order() {
        let mut p = Pairer::new(5 * MS);
        assert!(p.push_colour(0, "c0").is_none());
        assert_eq!(p.push_depth(MS, "d0"), Some(("c0", "d0")));
        // Depth first this time.
        assert!(p.push_depth(33 * MS, "d1").is_none());
        assert_eq!(p.push_colour(34 * MS, "c1"), Some(("c1", "d1")));
        assert_eq!(p.finish(), (0, 0));
    }

    #[test]
    fn frames_without_a_partner_are_dropped_and_counted() {
        let mut p = Pairer::new(5 * MS);
        // A colour frame whose depth never came (a driver hiccup), then the stream goes on.
        assert!(p.push_colour(0, 0).is_none());
        assert!(p.push_colour(33 * MS, 1).is_none());
        assert_eq!(p.push_depth(34 * MS, 10), Some((1, 10)));
        assert_eq!(p.dropped_colour, 1);
        // A depth frame with no colour near it is dropped once colour passes it.
        assert!(p.push_depth(50 * MS, 11).is_none());
        assert!(p.push_colour(66 * MS, 2).is_none());
        assert_eq!(p.dropped_depth, 1);
        assert_eq!(p.finish(), (2, 1), "the last colour frame waits in vain");
    }

    #[test]
    fn the_nearest_partner_wins() {
        let mut p = Pairer::new(20 * MS);
        p.push_colour(0, "far");
        p.push_colour(9 * MS, "near");
        assert_eq!(p.push_depth(10 * MS, "d"), Some(("near", "d")));
        assert_eq!(p.dropped_colour, 1);
    }

    #[test]
    fn streams_on_different_clocks_stay_bounded() {
        let mut p = Pairer::new(MS);
        for i in 0..1000 {
            assert!(p.push_colour(i * 33 * MS, i).is_none());
            assert!(p.push_depth(1_000_000 * MS + i * 33 * MS, i).is_none());
        }
        assert!(p.colour.len() <= MAX_WAITING && p.depth.len() <= MAX_WAITING);
        assert_eq!(p.finish(), (1000, 1000));
    }
}
