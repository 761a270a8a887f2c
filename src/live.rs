//! Live hooks of a running trial: a [`LiveSink`] that sees every control step and every SEM
//! frame as it is produced, a stop request honoured at every control step (and between stage
//! events) as a safe stop, and wall-clock pacing of the simulation.
//!
//! Invariants: the hooks never change what a trial computes — a sink only observes (it must
//! return quickly and never block: slow consumers drop data, never delay control), pacing only
//! sleeps, so a paced or observed trial gives the same tables as an unobserved one. A stop
//! request ends the trial with outcome `aborted` and every axis stopped.

use crate::mpc::StepRecord;
use crate::vision::{Frame, Measurement};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Receives a trial's data while it runs (e.g. `nanompc serve`'s live view).
pub trait LiveSink: Send + Sync + std::fmt::Debug {
    /// One control step, once it was applied (a row of table `steps`).
    fn on_step(&self, step: &StepRecord);
    /// One SEM frame once scanned, with the localizer's measurement (None: not localized).
    fn on_frame(&self, frame: &Frame, measurement: Option<&Measurement>);
}

/// What the closed loop needs of the live hooks (copied from `script::RunOptions`).
#[derive(Debug, Clone, Default)]
pub struct LiveHooks {
    pub sink: Option<Arc<dyn LiveSink + Send + Sync>>,
    /// Set from outside to stop the trial safely (outcome `aborted`, axes stopped).
    pub stop_request: Option<Arc<AtomicBool>>,
    /// Simulated seconds per wall-clock second (1 = real time); None: as fast as possible.
    pub pace: Option<f64>,
    /// The run's interrupt flag (Ctrl-C, SIGTERM): the closed loop polls it at every event and
    /// ends the trial with [`crate::interrupt::Interrupted`] (issue 10 item 20).
    pub interrupt: Option<Arc<AtomicBool>>,
}

/// Hooks are compared by identity (configurations compare equal when they share the hooks).
impl PartialEq for LiveHooks {
    fn eq(&self, other: &Self) -> bool {
        let same = |a: &Option<Arc<AtomicBool>>, b: &Option<Arc<AtomicBool>>| match (a, b) {
            (Some(a), Some(b)) => Arc::ptr_eq(a, b),
            (None, None) => true,
            _ => false,
        };
        let sinks = match (&self.sink, &other.sink) {
            (Some(a), Some(b)) => std::ptr::addr_eq(Arc::as_ptr(a), Arc::as_ptr(b)),
            (None, None) => true,
            _ => false,
        };
        sinks
            && same(&self.stop_request, &other.stop_request)
            && same(&self.interrupt, &other.interrupt)
            && self.pace == other.pace
    }
}

impl LiveHooks {
    /// `Err(Interrupted)` once the run's interrupt flag is raised.
    pub fn check_interrupt(&self) -> Result<(), crate::interrupt::Interrupted> {
        match &self.interrupt {
            Some(f) => crate::interrupt::Interrupted::check(f),
            None => Ok(()),
        }
    }

    /// True once a stop was requested.
    pub fn stop_requested(&self) -> bool {
        self.stop_request
            .as_ref()
            .is_some_and(|f| f.load(Ordering::Relaxed))
    }

    /// A pacer starting at simulated time `sim_t0_s` now.
    pub fn pacer(&self, sim_t0_s: f64) -> Pacer {
        Pacer {
            pace: self.pace.filter(|p| p.is_finite() && *p > 0.0),
            wall0: Instant::now(),
            sim0_s: sim_t0_s,
        }
    }

    pub fn step(&self, step: &StepRecord) {
        if let Some(s) = &self.sink {
            s.on_step(step);
        }
    }
}

/// Holds the simulation to `pace` × real time: wall time ≥ (t_sim − t_sim0) / pace.
#[derive(Debug, Clone)]
pub struct Pacer {
    pace: Option<f64>,
    wall0: Instant,
    sim0_s: f64,
}

impl Pacer {
    /// Sleeps until the wall clock catches up with simulated time `sim_t_s`, in slices of at
    /// most 50 ms, returning early once `hooks` has a stop request.
    pub fn wait(&self, sim_t_s: f64, hooks: &LiveHooks) {
        let Some(pace) = self.pace else { return };
        let due = Duration::from_secs_f64(((sim_t_s - self.sim0_s) / pace).clamp(0.0, 1e7));
        loop {
            let elapsed = self.wall0.elapsed();
            if elapsed >= due || hooks.stop_requested() {
                return;
            }
            std::thread::sleep((due - elapsed).min(Duration::from_millis(50)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pacer_without_pace_never_sleeps_and_stop_cuts_a_wait_short() {
        let hooks = LiveHooks::default();
        // Would sleep 11 days if either were ignored (the test would hang).
        hooks.pacer(0.0).wait(1e6, &hooks);
        let flag = Arc::new(AtomicBool::new(true));
        let hooks = LiveHooks {
            stop_request: Some(flag),
            pace: Some(1.0),
            ..Default::default()
        };
        assert!(hooks.stop_requested());
        hooks.pacer(0.0).wait(1e6, &hooks);
    }

    #[test]
    fn hooks_compare_by_identity() {
        let flag = Arc::new(AtomicBool::new(false));
        let a = LiveHooks {
            stop_request: Some(flag.clone()),
            ..Default::default()
        };
        let b = LiveHooks {
            stop_request: Some(flag),
            ..Default::default()
        };
        let c = LiveHooks {
            stop_request: Some(Arc::new(AtomicBool::new(false))),
            ..Default::default()
        };
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
