//! Rejected requests, logged without flooding: the first rejection of each interval in full,
//! then one summary line per interval with the counts per status. A client stuck in a loop of
//! bad requests would otherwise write one line per request (tens of MB of stderr).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use didsee_proto::ResponseHeader;
use tracing::warn;

pub struct RejectionLog {
    interval: Duration,
    window_start: Instant,
    /// Rejections of the current interval, per status name.
    window: BTreeMap<String, u64>,
    /// Every rejection since start, per status name (`didsee status`).
    pub totals: BTreeMap<String, u64>,
}

impl RejectionLog {
    pub fn new(interval: Duration, now: Instant) -> Self {
        Self {
            interval,
            window_start: now,
            window: BTreeMap::new(),
            totals: BTreeMap::new(),
        }
    }

    /// Counts one rejection; logs it in full when it is the first of its interval.
    pub fn record(&mut self, status: &str, request_id: u64, message: &str, now: Instant) {
        self.flush_if_due(now);
        if self.window.is_empty() {
            warn!(request_id, status, "rejected: {message}");
        }
        *self.window.entry(status.to_string()).or_default() += 1;
        *self.totals.entry(status.to_string()).or_default() += 1;
    }

    /// Counts `answer` when it is a rejection (a non-zero status), named by its status.
    pub fn record_answer(&mut self, answer: &ResponseHeader, now: Instant) {
        if answer.status == 0 {
            return;
        }
        let status = answer
            .status()
            .map_or_else(|| answer.status.to_string(), |s| format!("{s:?}"));
        self.record(&status, answer.request_id, &answer.error_message(), now);
    }

    /// Ends the interval when it is over: one summary line for the rejections not yet logged.
    /// Returns whether a line was written.
    pub fn flush_if_due(&mut self, now: Instant) -> bool {
        if now.duration_since(self.window_start) < self.interval {
            return false;
        }
        let total: u64 = self.window.values().sum();
        let wrote = total > 1;
        if wrote {
            let counts: Vec<String> = self
                .window
                .iter()
                .map(|(s, n)| format!("{s} {n}"))
                .collect();
            warn!(
                "{total} requests rejected in the last {:.0} s ({}; the first was logged in full)",
                now.duration_since(self.window_start).as_secs_f64(),
                counts.join(", ")
            );
        }
        self.window.clear();
        self.window_start = now;
        wrote
    }

    /// Whether the next rejection will be logged in full.
    #[cfg(test)]
    fn logs_next_in_full(&self) -> bool {
        self.window.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_is_one_full_line_and_one_summary_per_interval() {
        let t0 = Instant::now();
        let mut log = RejectionLog::new(Duration::from_secs(10), t0);
        let mut lines = 0;
        for i in 0..100_000u64 {
            // 100 000 rejections over 50 s.
            let now = t0 + Duration::from_micros(i * 500);
            if log.logs_next_in_full() {
                lines += 1;
            }
            let status = if i % 2 == 0 {
                "InvalidDimensions"
            } else {
                "InvalidFlags"
            };
            log.record(status, i, "bad", now);
            if log.flush_if_due(now) {
                lines += 1;
            }
        }
        if log.flush_if_due(t0 + Duration::from_secs(60)) {
            lines += 1;
        }
        assert!(lines <= 12, "{lines} lines");
        assert_eq!(log.totals["InvalidDimensions"], 50_000);
        assert_eq!(log.totals["InvalidFlags"], 50_000);
    }

    #[test]
    fn answers_are_counted_by_their_status_name_and_ok_is_not() {
        let t0 = Instant::now();
        let mut log = RejectionLog::new(Duration::from_secs(10), t0);
        let mut answer = ResponseHeader::default();
        log.record_answer(&answer, t0);
        assert!(log.totals.is_empty());
        answer.status = didsee_proto::Status::OverMemoryBudget as u32;
        log.record_answer(&answer, t0);
        assert_eq!(log.totals["OverMemoryBudget"], 1);
    }

    #[test]
    fn a_lone_rejection_is_logged_once_without_a_summary() {
        let t0 = Instant::now();
        let mut log = RejectionLog::new(Duration::from_secs(10), t0);
        assert!(log.logs_next_in_full());
        log.record("InvalidFlags", 1, "bad", t0);
        assert!(!log.flush_if_due(t0 + Duration::from_secs(11)));
        assert!(log.logs_next_in_full());
    }
}
