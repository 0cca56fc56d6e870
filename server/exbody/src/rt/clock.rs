//! The clock the loop runs on: the wall clock live, a simulated one headless.

use super::*;

/// The clock the loop runs on.
pub trait Clock: Send {
    /// Waits until `deadline_secs` after the loop's start (a simulated clock returns at once).
    fn wait_until(&mut self, deadline_secs: f64);
    /// Seconds since the loop's start.
    fn now_secs(&self) -> f64;
    /// A wall clock: how late a tick starts is measured (and recorded) only on one.
    fn is_wall(&self) -> bool {
        false
    }
}

/// Wall-clock pacing.
pub struct RealClock {
    start: Instant,
}

impl RealClock {
    pub fn new() -> Self {
        Self { start: Instant::now() }
    }
}

impl Clock for RealClock {
    fn wait_until(&mut self, deadline_secs: f64) {
        let now = self.now_secs();
        if deadline_secs > now {
            std::thread::sleep(Duration::from_secs_f64(deadline_secs - now));
        }
    }
    fn now_secs(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
    fn is_wall(&self) -> bool {
        true
    }
}

/// As fast as possible: headless runs, tests, replays.
#[derive(Default)]
pub struct SimClock {
    now: f64,
}

impl Clock for SimClock {
    fn wait_until(&mut self, deadline_secs: f64) {
        self.now = self.now.max(deadline_secs);
    }
    fn now_secs(&self) -> f64 {
        self.now
    }
}
