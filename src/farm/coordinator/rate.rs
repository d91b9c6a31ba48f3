//! A job's recent render rate, for its ETA.
//!
//! The rate is measured over the last [`WINDOW`] of the job's run, not its
//! whole run, so that workers added or lost mid-job show in the estimate
//! within that time. Checkpoints of `(time, samples done)` are kept at most
//! one per [`SPACING`], which bounds the memory (a few dozen entries) at any
//! merge rate.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// How far back the rate looks.
pub const WINDOW: Duration = Duration::from_secs(15);

/// A wait with nothing in flight after which the rate starts again.
pub const IDLE: Duration = Duration::from_secs(1);

/// The least time between two checkpoints.
pub const SPACING: Duration = Duration::from_millis(250);

/// Pixel samples done over time since the job (re)started running.
///
/// Invariant: checkpoints are in time order with non-decreasing samples,
/// at least [`SPACING`] apart, and only the first is older than [`WINDOW`]
/// before the newest.
#[derive(Debug, Clone)]
pub struct RateWindow {
    checkpoints: VecDeque<(Instant, u64)>,
    last_merge: Option<Instant>,
}

impl RateWindow {
    /// Starts measuring at `now`, with `samples` already done (restored
    /// after a restart, or done before the job was requeued).
    pub fn new(now: Instant, samples: u64) -> RateWindow {
        RateWindow {
            checkpoints: VecDeque::from([(now, samples)]),
            last_merge: None,
        }
    }

    /// Notes that `samples` are done at `now` (a merge).
    pub fn record(&mut self, now: Instant, samples: u64) {
        self.last_merge = Some(now);
        if self
            .checkpoints
            .back()
            .is_some_and(|c| now.saturating_duration_since(c.0) < SPACING)
        {
            return;
        }
        self.checkpoints.push_back((now, samples));
        // Keep one checkpoint at least WINDOW old, as the base.
        while self.checkpoints.len() > 2
            && now.saturating_duration_since(self.checkpoints[1].0) >= WINDOW
        {
            self.checkpoints.pop_front();
        }
    }

    /// Leaves out `samples` just merged that were rendered before the
    /// window began (a lease from before a restart): counted, they would
    /// make the rate seem to be anything up to infinite.
    pub fn exclude(&mut self, samples: u64) {
        for c in &mut self.checkpoints {
            c.1 += samples;
        }
    }

    /// Starts again at `now` if nothing has happened for [`IDLE`]: the job
    /// had nothing in flight (pre-empted, or every worker gone) and gets a
    /// unit again; the wait is not its speed.
    pub fn resume(&mut self, now: Instant, samples: u64) {
        let last = self
            .last_merge
            .or(self.checkpoints.back().map(|c| c.0))
            .unwrap_or(now);
        if now.saturating_duration_since(last) >= IDLE {
            *self = RateWindow::new(now, samples);
        }
    }

    /// Samples per second from the base checkpoint to `now` with `samples`
    /// done; `None` before any progress.
    pub fn rate(&self, now: Instant, samples: u64) -> Option<f64> {
        let &(t0, base) = self.checkpoints.front()?;
        let done = samples.checked_sub(base).filter(|&d| d > 0)?;
        let secs = now.saturating_duration_since(t0).as_secs_f64();
        (secs > 0.0).then(|| done as f64 / secs)
    }

    /// Samples done at the newest checkpoint.
    #[cfg(test)]
    pub fn newest(&self) -> Option<u64> {
        self.checkpoints.back().map(|c| c.1)
    }

    /// When the last merge was noted.
    pub fn last_merge(&self) -> Option<Instant> {
        self.last_merge
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(t0: Instant, secs: f64) -> Instant {
        t0 + Duration::from_secs_f64(secs)
    }

    #[test]
    fn the_rate_follows_a_change_of_speed_within_the_window() {
        let t0 = Instant::now();
        let mut r = RateWindow::new(t0, 0);
        assert_eq!(r.rate(t0, 0), None, "no progress, no rate");
        assert_eq!(r.last_merge(), None);
        // 60 s at 100 samples/s, merged every 0.1 s, then 60 s at 400.
        let mut samples = 0;
        for i in 1..=600 {
            samples += 10;
            r.record(at(t0, f64::from(i) * 0.1), samples);
        }
        let slow = r.rate(at(t0, 60.0), samples).expect("a rate");
        assert!((slow - 100.0).abs() < 1e-6, "{slow}");
        for i in 1..=600 {
            samples += 40;
            r.record(at(t0, 60.0 + f64::from(i) * 0.1), samples);
        }
        let fast = r.rate(at(t0, 120.0), samples).expect("a rate");
        // The window spans WINDOW plus at most one SPACING of the old speed.
        assert!(fast > 390.0 && fast <= 400.0 + 1e-6, "{fast}");
        // The whole-run average would still say 250.
        assert_eq!(r.last_merge(), Some(at(t0, 120.0)));
        assert!(r.checkpoints.len() <= 2 + (WINDOW.as_millis() / SPACING.as_millis()) as usize);
    }

    #[test]
    fn a_short_run_is_measured_from_its_start() {
        let t0 = Instant::now();
        let mut r = RateWindow::new(t0, 1000);
        r.record(at(t0, 2.0), 1200);
        r.record(at(t0, 2.1), 1210);
        let rate = r.rate(at(t0, 4.0), 1210).expect("a rate");
        assert!((rate - 210.0 / 4.0).abs() < 1e-9, "{rate}");
        assert_eq!(r.last_merge(), Some(at(t0, 2.1)));
    }

    /// A unit rendered before the window began (a lease from before a
    /// restart) is not this run's speed: left out, the first fresh merges
    /// alone make the rate.
    #[test]
    fn samples_from_before_the_window_are_left_out() {
        let t0 = Instant::now();
        let mut r = RateWindow::new(t0, 0);
        r.record(at(t0, 0.001), 5000);
        r.exclude(5000);
        assert_eq!(r.rate(at(t0, 0.002), 5000), None, "no fresh progress yet");
        r.record(at(t0, 2.0), 5200);
        let rate = r.rate(at(t0, 2.0), 5200).expect("a rate");
        assert!((rate - 100.0).abs() < 1e-9, "{rate}");
    }

    /// A job that waited with nothing in flight starts its rate again when
    /// it gets a unit; a short gap between a merge and the next lease does
    /// not.
    #[test]
    fn a_wait_with_nothing_in_flight_starts_the_rate_again() {
        let t0 = Instant::now();
        let mut r = RateWindow::new(t0, 0);
        r.record(at(t0, 1.0), 1000);
        r.resume(at(t0, 1.01), 1000);
        assert_eq!(r.rate(at(t0, 2.0), 2000), Some(1000.0), "kept");
        // Pre-empted from 2 s to 60 s: without the restart the rate would
        // average in the wait (1000 samples over 61 s).
        r.record(at(t0, 2.0), 2000);
        r.resume(at(t0, 60.0), 2000);
        r.record(at(t0, 61.0), 3000);
        assert_eq!(r.rate(at(t0, 61.0), 3000), Some(1000.0));
    }
}
