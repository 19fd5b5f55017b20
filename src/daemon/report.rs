//! What the daemon did, for `intentcas run --json-status` and the tests.
//!
//! Engagement intervals are in vehicle time (seconds of `time_boot_ms`);
//! latencies and solve times are wall-clock milliseconds measured on this
//! machine. Percentiles are over the last [`SAMPLE_WINDOW`] control steps,
//! so a daemon that runs for weeks keeps a bounded record.

use std::collections::VecDeque;

use serde::Serialize;

use crate::guidance::GuidanceCounters;
use crate::link::LinkStats;
use crate::link::mission::MissionStats;
use crate::mpc::{Interruption, SolveStatus};
use crate::sim::Percentiles;
use crate::world::WorldCounters;
use crate::world::plausibility::RejectCounts;

/// Samples kept for the percentiles (about 4.5 hours of 1 s steps).
pub const SAMPLE_WINDOW: usize = 16_384;

/// One interval under our control, vehicle time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Engagement {
    /// When we took control, s.
    pub start_s: f64,
    /// When we handed back (or stood down), s; `None` while holding.
    pub end_s: Option<f64>,
}

/// Solves by status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StatusCounts {
    /// Converged and separated.
    pub optimal: u64,
    /// Separated, not converged.
    pub feasible: u64,
    /// Least-violating plan.
    pub slack: u64,
    /// From the fallback chain.
    pub fallback: u64,
}

impl StatusCounts {
    /// Counts one solve.
    pub fn add(&mut self, status: SolveStatus) {
        match status {
            SolveStatus::Optimal => self.optimal += 1,
            SolveStatus::Feasible => self.feasible += 1,
            SolveStatus::Slack => self.slack += 1,
            SolveStatus::Fallback => self.fallback += 1,
        }
    }
}

/// The mission downloads.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct MissionReport {
    /// The own mission client.
    pub own: MissionStats,
    /// Items of the own mission held at the end (home excluded).
    pub own_items: usize,
    /// Own missions taken from the autopilot's replies to another station's
    /// download.
    pub overheard: u64,
    /// Traffic systems whose mission was downloaded.
    pub traffic_missions: usize,
}

/// Everything the daemon reports at exit.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DaemonReport {
    /// Control steps run (a `CAS_TICK` each).
    pub control_steps: u64,
    /// MPC solves.
    pub solves: u64,
    /// Step boundaries skipped because the previous solve was still running.
    pub overruns: u64,
    /// Intervals under our control, vehicle time.
    pub engagements: Vec<Engagement>,
    /// From a step's `GLOBAL_POSITION_INT` arriving to the step's first
    /// setpoint going out, wall ms (steps that sent one).
    pub setpoint_latency_ms: Percentiles,
    /// From a step's `GLOBAL_POSITION_INT` arriving to its `CAS_TICK` going out, wall ms.
    pub step_latency_ms: Percentiles,
    /// MPC solve wall time, ms.
    pub solve_ms: Percentiles,
    /// Solves by status.
    pub statuses: StatusCounts,
    /// Intruders whose intent could not be predicted at a solve (a broken
    /// state or route) and were flown straight instead.
    pub prediction_fallbacks: u64,
    /// ICAO addresses whose track flew with the own aircraft for
    /// [`super::shadow::SHADOW_STEPS`] steps in a row: probably our own
    /// transponder (see `traffic.own_icao`).
    pub suspected_own_icao: Vec<u32>,
    /// Reports refused, by reason.
    pub rejected: RejectCounts,
    /// All refused reports.
    pub rejected_total: u64,
    /// Traffic tracks held at exit.
    pub tracks: usize,
    /// World-model counters.
    pub world: WorldCounters,
    /// Guidance counters.
    pub guidance: GuidanceCounters,
    /// Mission downloads.
    pub missions: MissionReport,
    /// Link counters.
    pub link: LinkStats,
    /// Times the autopilot link was lost (no heartbeat or position for 3 s).
    pub link_losses: u64,
    /// Of those, the times heartbeats kept coming but positions stopped (the
    /// autopilot lost its GPS fix or estimate, not the link).
    pub position_losses: u64,
    /// Last vehicle time heard, s.
    pub vehicle_time_s: Option<f64>,
    /// The separation to keep (`controller.rho_m`), m.
    pub rho_m: f64,
    /// Smallest distance from the own aircraft to any track at a control
    /// step, as the world model had them, m; `None` without traffic.
    pub min_observed_separation_m: Option<f64>,
    /// When, vehicle s.
    pub time_of_min_observed_s: Option<f64>,
    /// Control steps at which a track was within rho: separation lost.
    pub steps_within_rho: u64,
    /// Smallest worst-case separation of a plan the MPC returned (against
    /// every predicted scenario), m.
    pub min_planned_separation_m: Option<f64>,
    /// `CAS_TICK`s sent again for a lockstepped simulator that lost them.
    pub cas_tick_repeats: u64,
    /// The longest silence of the setpoint stream while it was owed to the
    /// autopilot, wall s (the failsafe comes at `guidance.failsafe_after_s`).
    pub longest_setpoint_gap_s: f64,
    /// It held control when told to stop, and handed the aircraft to
    /// `guidance.on_failure` on the way out (counted in the failsafes).
    #[serde(default)]
    pub held_control_at_shutdown: bool,
    /// Solves cut short, by why (whatever plan the fallback chain then gave).
    pub interrupted: InterruptionCounts,
}

/// Solves whose SCP stopped early.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct InterruptionCounts {
    /// The wall-time budget ran out.
    pub budget: u64,
    /// Clarabel failed on a subproblem.
    pub solver_failure: u64,
}

impl InterruptionCounts {
    /// Counts one solve's interruption, if any.
    pub fn add(&mut self, why: Option<Interruption>) {
        match why {
            Some(Interruption::Budget) => self.budget += 1,
            Some(Interruption::SolverFailure) => self.solver_failure += 1,
            None => {}
        }
    }
}

/// A bounded window of samples.
#[derive(Debug, Clone, Default)]
pub struct Samples {
    values: VecDeque<f64>,
}

impl Samples {
    /// Adds one sample, dropping the oldest beyond [`SAMPLE_WINDOW`].
    pub fn push(&mut self, value: f64) {
        if self.values.len() == SAMPLE_WINDOW {
            self.values.pop_front();
        }
        self.values.push_back(value);
    }

    /// Percentiles of the window.
    pub fn percentiles(&self) -> Percentiles {
        let v: Vec<f64> = self.values.iter().copied().collect();
        Percentiles::of(&v)
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// True without samples.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
}
