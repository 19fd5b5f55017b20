//! What a simulator run reports: the JSON of the contract's last section,
//! a few counters beyond it, and the trajectory for tests and plots.
//!
//! Times are simulated seconds since the start; distances metres in the
//! horizontal plane. A run without traffic has no separation (`null`).
//!
//! Separation is judged honestly against rho: `losses_of_separation` counts
//! the intruders that came within rho of the own aircraft, and
//! `time_within_rho_s` the simulated time any intruder was there; the
//! summary prints `LOST` beside the minimum when it is below rho.

use std::fmt::Write as _;
use std::path::PathBuf;

use serde::Serialize;

use super::lossy::LinkReport;
use super::modes::FlightMode;
use crate::config::Autopilot;
use crate::model::State;

/// The outcome of one simulator run (serialises to the contract's report).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SitlReport {
    /// The encounter's name.
    pub scenario: String,
    /// The seed of the traffic's disturbance and the report effects.
    pub seed: u64,
    /// The speed-up factor; `null` when run as fast as possible.
    pub speedup: Option<f64>,
    /// The autopilot flavour simulated.
    pub autopilot: Autopilot,
    /// Simulated time at the end, s.
    pub duration_s: f64,
    /// Smallest distance to any intruder over the run (checked every tick), m.
    pub min_separation_m: Option<f64>,
    /// When it happened, s.
    pub time_of_min_s: Option<f64>,
    /// The encounter's minimum allowed separation, m.
    pub rho_m: f64,
    /// Whether the own aircraft reached its last waypoint.
    pub mission_completed: bool,
    /// When it did, s.
    pub time_to_complete_s: Option<f64>,
    /// Simulated time spent in GUIDED / OFFBOARD, s.
    pub guided_s: f64,
    /// Each stretch of GUIDED / OFFBOARD.
    pub engagements: Vec<Engagement>,
    /// Every mode change, in order, with who made it.
    pub mode_changes: Vec<ModeChange>,
    /// The mode the autopilot was in when the run ended.
    pub final_mode: FlightMode,
    /// The flavour's name of [`SitlReport::final_mode`] (`GUIDED`, `OFFBOARD`, ...).
    pub final_mode_name: String,
    /// The longest stretch of GUIDED / OFFBOARD without a guided command
    /// arriving (a setpoint or keep-alive, an ArduPlane heading or speed
    /// command, a position target or reposition), from anyone, ms; from
    /// entry to the first command, between commands, and from the last one
    /// to the exit or the end of the run. 0 when never guided.
    pub longest_guided_without_setpoints_ms: u64,
    /// Commands the scripted ground station sent ([`super::GroundStation`]).
    pub ground_station_commands: u64,
    /// `SET_POSITION_TARGET_LOCAL_NED` messages addressed to the autopilot.
    pub setpoints_received: u64,
    /// Of those, the ones not flown (wrong frame or type mask, non-finite values).
    pub setpoints_rejected: u64,
    /// Of those flown, the ones asking for a speed or turn rate outside the
    /// own limits (flown clamped, as an autopilot would).
    pub setpoints_out_of_limits: u64,
    /// `COLLISION` reports received.
    pub collision_reports: u64,
    /// Control boundaries the clock went past without the daemon's `CAS_TICK`.
    pub lockstep_misses: u64,
    /// Control steps whose `CAS_TICK` arrived (repeats and duplicates of a
    /// tick already heard are not counted).
    pub cas_ticks: u64,
    /// Whether a daemon (a heartbeat from component 191) was heard.
    pub daemon_seen: bool,
    /// Arming, take-off, landing, parameter and mission writes refused: the
    /// daemon must never send them, so anything but 0 is a daemon bug.
    pub refused_commands: u64,
    /// Commands the simulator does not implement (answered `UNSUPPORTED`).
    pub unsupported_commands: u64,
    /// Mission downloads completed (a client's `MISSION_ACK`), any system.
    pub mission_downloads: u64,
    /// Intruders that came within rho of the own aircraft.
    pub losses_of_separation: usize,
    /// Simulated time with any intruder within rho, s.
    pub time_within_rho_s: f64,
    /// Per intruder, in encounter order, then generated ones as they appeared.
    pub per_intruder: Vec<IntruderReport>,
    /// Intruders the traffic generator put in the air.
    pub intruders_spawned: u64,
    /// Of those, retired again (far away and opening).
    pub intruders_retired: u64,
    /// What the lossy link did (`null` on a clean link).
    pub link: Option<LinkReport>,
    /// The tlog written, if any.
    pub tlog: Option<PathBuf>,
    /// Why the run ended.
    pub stopped_by: StopReason,
    /// Own and intruder states at every physics tick (not serialised).
    #[serde(skip)]
    pub trajectory: Vec<Sample>,
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    /// The mission was complete and the tail had been flown.
    MissionComplete,
    /// The encounter's `duration_s` was reached.
    Duration,
    /// The caller's shutdown future fired.
    Shutdown,
}

impl StopReason {
    /// The name used in the JSON report.
    pub const fn as_str(self) -> &'static str {
        match self {
            StopReason::MissionComplete => "mission-complete",
            StopReason::Duration => "duration",
            StopReason::Shutdown => "shutdown",
        }
    }
}

/// One stretch of guided control.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Engagement {
    /// Entry into GUIDED / OFFBOARD, s.
    pub start_s: f64,
    /// Exit, s (the end of the run if it never left).
    pub end_s: f64,
}

/// One mode change.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModeChange {
    /// When, s.
    pub t_s: f64,
    /// The flavour's name of the new mode (`GUIDED`, `OFFBOARD`, `AUTO`, ...).
    pub mode: String,
    /// The new mode, whatever the flavour calls it.
    pub flight_mode: FlightMode,
    /// Who changed it.
    pub by: ModeChangeBy,
}

/// Who made a mode change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModeChangeBy {
    /// A command from the daemon's component ([`super::DAEMON_COMPONENT_ID`]).
    Daemon,
    /// A command from the ground station, system 255 / component 190
    /// (the scripted one, [`super::GroundStation`], or any other speaking as it).
    GroundStation,
    /// The autopilot itself: PX4's offboard-loss failsafe (`COM_OBL_RC_ACT`
    /// after `COM_OF_LOSS_T`).
    Failsafe,
    /// A command from any other sender.
    Other,
}

impl ModeChangeBy {
    /// Who a command from `system` / `component` comes from.
    pub fn of_sender(system: u8, component: u8) -> Self {
        if component == super::DAEMON_COMPONENT_ID {
            ModeChangeBy::Daemon
        } else if (system, component) == super::ground_station::GROUND_STATION {
            ModeChangeBy::GroundStation
        } else {
            ModeChangeBy::Other
        }
    }
}

/// Separation from one intruder.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntruderReport {
    /// Its id in the encounter.
    pub id: String,
    /// Its ICAO address.
    pub icao: u32,
    /// Smallest distance to the own aircraft, m.
    pub min_separation_m: f64,
    /// When, s.
    pub time_of_min_s: f64,
}

/// The state of everything at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Time, s.
    pub t_s: f64,
    /// Own state.
    pub own: State,
    /// Own speed, m/s.
    pub speed: f64,
    /// Own turn rate, rad/s.
    pub turn_rate: f64,
    /// Own mode.
    pub mode: FlightMode,
    /// Every intruder's state (those in the air).
    pub intruders: Vec<State>,
    /// Which intruder each state is: its index in [`SitlReport::per_intruder`].
    pub intruder_serials: Vec<usize>,
}

impl SitlReport {
    /// The report without what legitimately differs between two runs of the
    /// same encounter and seed: the speed-up, the tlog path, and the count of
    /// setpoints received (a daemon's setpoints between control steps that
    /// are still on their way when the run ends are counted or not,
    /// depending on wall time; they never change the flight).
    pub fn outcome(&self) -> SitlReport {
        SitlReport {
            speedup: None,
            tlog: None,
            setpoints_received: 0,
            ..self.clone()
        }
    }

    /// A short table for people.
    pub fn summary(&self) -> String {
        let mut s = String::new();
        let opt =
            |v: Option<f64>, unit: &str| v.map_or("-".to_owned(), |v| format!("{v:.1} {unit}"));
        let _ = writeln!(
            s,
            "scenario            {} ({}, seed {})",
            self.scenario, self.autopilot, self.seed
        );
        let _ = writeln!(
            s,
            "simulated           {:.1} s, stopped by {}",
            self.duration_s,
            self.stopped_by.as_str()
        );
        let _ = writeln!(
            s,
            "min separation      {} at {} (rho {:.0} m){}",
            opt(self.min_separation_m, "m"),
            opt(self.time_of_min_s, "s"),
            self.rho_m,
            match self.min_separation_m {
                Some(d) if d < self.rho_m => "  LOST",
                _ => "",
            }
        );
        let _ = writeln!(
            s,
            "mission completed   {}{}",
            if self.mission_completed { "yes" } else { "no" },
            self.time_to_complete_s
                .map_or(String::new(), |t| format!(" at {t:.1} s"))
        );
        let _ = writeln!(
            s,
            "guided control      {:.1} s in {} engagement(s), at most {:.1} s without a setpoint",
            self.guided_s,
            self.engagements.len(),
            self.longest_guided_without_setpoints_ms as f64 / 1000.0
        );
        let _ = writeln!(
            s,
            "final mode          {}{}",
            self.final_mode_name,
            if self.ground_station_commands > 0 {
                format!(
                    " ({} ground-station command(s))",
                    self.ground_station_commands
                )
            } else {
                String::new()
            }
        );
        if self.losses_of_separation > 0 {
            let _ = writeln!(
                s,
                "SEPARATION LOST     {} intruder(s) within rho, {:.1} s in all",
                self.losses_of_separation, self.time_within_rho_s
            );
        }
        let _ = writeln!(
            s,
            "daemon              {}, {} CAS_TICK, {} lockstep misses, {} setpoints ({} rejected, {} out of limits), {} COLLISION",
            if self.daemon_seen { "seen" } else { "not seen" },
            self.cas_ticks,
            self.lockstep_misses,
            self.setpoints_received,
            self.setpoints_rejected,
            self.setpoints_out_of_limits,
            self.collision_reports
        );
        if let Some(l) = &self.link {
            let _ = writeln!(
                s,
                "lossy link          down {} lost of {}, up {} lost of {}; {} position repeats",
                l.down.lost, l.down.datagrams, l.up.lost, l.up.datagrams, l.position_repeats
            );
        }
        if self.intruders_spawned > 0 {
            let _ = writeln!(
                s,
                "generated traffic   {} spawned, {} retired",
                self.intruders_spawned, self.intruders_retired
            );
        }
        if self.refused_commands > 0 {
            let _ = writeln!(
                s,
                "REFUSED COMMANDS    {} (arm/takeoff/land/param/mission writes)",
                self.refused_commands
            );
        }
        for i in &self.per_intruder {
            let _ = writeln!(
                s,
                "  {:<18} icao {:06X}  min {:.1} m at {:.1} s",
                i.id, i.icao, i.min_separation_m, i.time_of_min_s
            );
        }
        if let Some(p) = &self.tlog {
            let _ = writeln!(s, "tlog                {}", p.display());
        }
        s
    }
}

/// What a run knows about itself at the end, besides its tally.
pub(crate) struct RunFacts {
    pub scenario: String,
    pub seed: u64,
    pub speedup: Option<f64>,
    pub autopilot: Autopilot,
    pub rho_m: f64,
    pub lockstep_misses: u64,
    pub cas_ticks: u64,
    pub daemon_seen: bool,
    /// Id and ICAO address of each intruder, by serial.
    pub intruders: Vec<(String, u32)>,
    /// Generated intruders: (spawned, retired).
    pub generated: (u64, u64),
    pub link: Option<LinkReport>,
    pub tlog: Option<PathBuf>,
    pub stopped_by: StopReason,
    pub final_mode: (FlightMode, String),
    pub longest_guided_without_setpoints_ms: u64,
    pub ground_station_commands: u64,
}

/// The counters and records a run accumulates into its report. Times in
/// ms of simulated time.
#[derive(Debug, Default)]
pub(crate) struct Tally {
    pub setpoints_received: u64,
    pub setpoints_rejected: u64,
    pub setpoints_out_of_limits: u64,
    pub collision_reports: u64,
    pub refused_commands: u64,
    pub unsupported_commands: u64,
    pub mission_downloads: u64,
    mode_changes: Vec<ModeChange>,
    /// Each stretch of GUIDED, (start, end).
    engagements: Vec<(u64, u64)>,
    guided_since: Option<u64>,
    completed_at: Option<u64>,
    /// Smallest distance to each intruder and when, by serial.
    per_intruder: Vec<(f64, u64)>,
    within_rho_ms: u64,
    within_last: bool,
    last_sample_ms: Option<u64>,
    record_trajectory: bool,
    trajectory: Vec<Sample>,
}

fn seconds(ms: u64) -> f64 {
    ms as f64 / 1000.0
}

impl Tally {
    pub fn new(intruders: usize, record_trajectory: bool) -> Self {
        Self {
            per_intruder: vec![(f64::INFINITY, 0); intruders],
            record_trajectory,
            ..Self::default()
        }
    }

    /// The mode became `mode` (named `name`) at `t`, changed `by`.
    pub fn mode_changed(&mut self, t: u64, mode: FlightMode, name: &str, by: ModeChangeBy) {
        if mode == FlightMode::Guided {
            self.guided_since.get_or_insert(t);
        } else if let Some(start) = self.guided_since.take() {
            self.engagements.push((start, t));
        }
        self.mode_changes.push(ModeChange {
            t_s: seconds(t),
            mode: name.to_owned(),
            flight_mode: mode,
            by,
        });
    }

    /// The mission was complete at `t` (the first time counts).
    pub fn completed(&mut self, t: u64) {
        self.completed_at.get_or_insert(t);
    }

    pub fn completed_at(&self) -> Option<u64> {
        self.completed_at
    }

    /// The own aircraft at `own` and each intruder in the air, by serial,
    /// at `t`; `rho` is the separation to keep. `sample` is the state of
    /// everything then, only built when the trajectory is recorded.
    pub fn sample<'a>(
        &mut self,
        t: u64,
        own: &State,
        intruders: impl IntoIterator<Item = (usize, &'a State)>,
        rho: f64,
        sample: impl FnOnce() -> Sample,
    ) {
        let mut within = false;
        for (serial, s) in intruders {
            let d = own.distance_to(s);
            if self.per_intruder.len() <= serial {
                self.per_intruder.resize(serial + 1, (f64::INFINITY, 0));
            }
            if let Some(best) = self.per_intruder.get_mut(serial)
                && d < best.0
            {
                *best = (d, t);
            }
            within |= d < rho;
        }
        // Each sample stands for the tick until the next one.
        if let Some(last) = self.last_sample_ms.replace(t)
            && self.within_last
        {
            self.within_rho_ms += t.saturating_sub(last);
        }
        self.within_last = within;
        if self.record_trajectory {
            self.trajectory.push(sample());
        }
    }

    /// The report of a run that ended at `end`.
    pub fn into_report(mut self, end: u64, facts: RunFacts) -> SitlReport {
        if let Some(start) = self.guided_since.take() {
            self.engagements.push((start, end));
        }
        // The engine makes a tick's mode changes before it flies the tick,
        // so the stretches between changes are exactly the time flown guided.
        let guided_ms: u64 = self
            .engagements
            .iter()
            .map(|(start, end)| end - start)
            .sum();
        // The earliest of the smallest, as a running minimum over every
        // sample would keep; an intruder never sampled is still infinitely far.
        let min_separation = self
            .per_intruder
            .iter()
            .copied()
            .filter(|(d, _)| *d < f64::INFINITY)
            .reduce(|best, x| if x < best { x } else { best });
        SitlReport {
            scenario: facts.scenario,
            seed: facts.seed,
            speedup: facts.speedup,
            autopilot: facts.autopilot,
            duration_s: seconds(end),
            min_separation_m: min_separation.map(|(d, _)| d),
            time_of_min_s: min_separation.map(|(_, t)| seconds(t)),
            rho_m: facts.rho_m,
            mission_completed: self.completed_at.is_some(),
            time_to_complete_s: self.completed_at.map(seconds),
            guided_s: seconds(guided_ms),
            engagements: self
                .engagements
                .iter()
                .map(|&(start, end)| Engagement {
                    start_s: seconds(start),
                    end_s: seconds(end),
                })
                .collect(),
            mode_changes: self.mode_changes,
            final_mode: facts.final_mode.0,
            final_mode_name: facts.final_mode.1,
            longest_guided_without_setpoints_ms: facts.longest_guided_without_setpoints_ms,
            ground_station_commands: facts.ground_station_commands,
            setpoints_received: self.setpoints_received,
            setpoints_rejected: self.setpoints_rejected,
            setpoints_out_of_limits: self.setpoints_out_of_limits,
            collision_reports: self.collision_reports,
            lockstep_misses: facts.lockstep_misses,
            cas_ticks: facts.cas_ticks,
            daemon_seen: facts.daemon_seen,
            refused_commands: self.refused_commands,
            unsupported_commands: self.unsupported_commands,
            mission_downloads: self.mission_downloads,
            losses_of_separation: self
                .per_intruder
                .iter()
                .filter(|(d, _)| *d < facts.rho_m)
                .count(),
            time_within_rho_s: seconds(self.within_rho_ms),
            per_intruder: facts
                .intruders
                .into_iter()
                .zip(&self.per_intruder)
                .map(|((id, icao), (d, t))| IntruderReport {
                    id,
                    icao,
                    min_separation_m: *d,
                    time_of_min_s: seconds(*t),
                })
                .collect(),
            intruders_spawned: facts.generated.0,
            intruders_retired: facts.generated.1,
            link: facts.link,
            tlog: facts.tlog,
            stopped_by: facts.stopped_by,
            trajectory: self.trajectory,
        }
    }
}
