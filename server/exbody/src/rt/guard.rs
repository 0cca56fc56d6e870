//! The hang guard: a live loop with an inference budget runs the active controller's `act` on
//! a worker thread and waits for it at most [`super::WATCHDOG_STALL_FACTOR`] budgets. An
//! inference that does not come back by then (it never returns, or it panicked) is
//! abandoned: the controller stays with its stuck thread, an [`Abandoned`] stand-in takes its
//! place (it asks for the fallback, so the standing controller acts in this very tick), and
//! the tick's record says so, so that a replay puts the same stand-in there at the same tick
//! instead of running the controller (a replay runs no guard).
//!
//! The controller itself is moved to the worker and back each tick (a pointer; its slot holds
//! a zero-sized placeholder meanwhile), the sensors are copied (plain numbers) and the
//! reference shared: nothing is allocated on the way.

use std::sync::Arc;
use std::time::Duration;

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, bounded};
use exbody_schema::{ACTION_DIM, MotionFrame};
use exbody_twin::{ControlInput, Controller, Gains, Sensors};

struct Job {
    controller: Box<dyn Controller>,
    sensors: Sensors,
    reference: Option<Arc<MotionFrame>>,
    velocity_cmd: [f64; 3],
    base_height_cmd: Option<f64>,
}

struct Done {
    controller: Box<dyn Controller>,
    targets: [f64; ACTION_DIM],
}

/// The worker thread and its two channels; a new one after an abandoned inference.
pub(super) struct HangGuard {
    jobs: Sender<Job>,
    done: Receiver<Done>,
}

/// Why an inference was abandoned.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Abandon {
    /// Still running after the wait.
    TimedOut(Duration),
    /// Its thread ended without an answer (the controller panicked).
    Panicked,
}

impl std::fmt::Display for Abandon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TimedOut(d) => write!(f, "the inference did not return within {:.0} ms", d.as_secs_f64() * 1e3),
            Self::Panicked => write!(f, "the inference panicked"),
        }
    }
}

impl HangGuard {
    /// Spawned from the loop's thread, so it inherits its scheduling (priority, CPU).
    pub(super) fn spawn() -> std::io::Result<Self> {
        let (jobs, job_rx) = bounded::<Job>(1);
        let (done_tx, done) = bounded::<Done>(1);
        std::thread::Builder::new().name("exbody-inference".into()).spawn(move || {
            for mut job in job_rx {
                let input = ControlInput {
                    sensors: &job.sensors,
                    reference: job.reference.as_deref(),
                    velocity_cmd: job.velocity_cmd,
                    base_height_cmd: job.base_height_cmd,
                };
                let targets = job.controller.act(&input);
                if done_tx.send(Done { controller: job.controller, targets }).is_err() {
                    break;
                }
            }
        })?;
        Ok(Self { jobs, done })
    }

    /// `controller.act(input)` on the worker (`reference`: the input's, shared rather than
    /// copied); the controller back with its targets, or why not (then the controller is gone
    /// with its thread and this guard is spent).
    pub(super) fn act(
        &self,
        controller: Box<dyn Controller>,
        input: &ControlInput<'_>,
        reference: Option<Arc<MotionFrame>>,
        wait: Duration,
    ) -> Result<(Box<dyn Controller>, [f64; ACTION_DIM]), Abandon> {
        let job = Job {
            controller,
            sensors: input.sensors.clone(),
            reference,
            velocity_cmd: input.velocity_cmd,
            base_height_cmd: input.base_height_cmd,
        };
        if self.jobs.send(job).is_err() {
            return Err(Abandon::Panicked);
        }
        match self.done.recv_timeout(wait) {
            Ok(d) => Ok((d.controller, d.targets)),
            Err(RecvTimeoutError::Timeout) => Err(Abandon::TimedOut(wait)),
            Err(RecvTimeoutError::Disconnected) => Err(Abandon::Panicked),
        }
    }
}

/// The slot's placeholder while its controller is on the worker (zero-sized: boxing it
/// allocates nothing). Nothing calls it: the loop waits for the worker.
pub(super) struct Away;

impl Controller for Away {
    fn name(&self) -> &str {
        "(on the inference thread)"
    }

    fn gains(&self) -> Gains {
        Gains { kp: [0.0; ACTION_DIM], kd: [0.0; ACTION_DIM] }
    }

    fn act(&mut self, _input: &ControlInput<'_>) -> [f64; ACTION_DIM] {
        [0.0; ACTION_DIM]
    }
}

/// What stands in for a controller whose inference was abandoned: it holds the last targets
/// and asks for the fallback; selecting it again falls back again.
#[derive(Debug, Clone)]
pub(super) struct Abandoned {
    pub name: String,
    pub gains: Gains,
    pub hold: [f64; ACTION_DIM],
    pub why: String,
}

impl Controller for Abandoned {
    fn name(&self) -> &str {
        &self.name
    }

    fn gains(&self) -> Gains {
        self.gains.clone()
    }

    fn act(&mut self, _input: &ControlInput<'_>) -> [f64; ACTION_DIM] {
        self.hold
    }

    fn needs_fallback(&self) -> bool {
        true
    }

    fn failure(&self) -> Option<String> {
        Some(self.why.clone())
    }

    fn boxed_clone(&self) -> Option<Box<dyn Controller>> {
        Some(Box::new(self.clone()))
    }
}
