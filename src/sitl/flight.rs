//! One flight of the daemon that ships against the simulator: the driver
//! every closed loop uses (`simulate`, `evaluate`, `demo`, the tests).
//!
//! The daemon is [`crate::daemon::run_on_link_with`], its whole shell and
//! [`crate::daemon::Pipeline`]: world, guidance, controller, link watch,
//! keep-alive, failsafes. The simulator is [`super::Sitl`]. They differ from
//! `intentcas run` against `intentcas-sitl` only in their I/O:
//!
//! - [`Transport::InProcess`]: the two links are joined by an in-process
//!   datagram channel ([`Link::memory_pair`]): every message is a real
//!   MAVLink 2 frame through the same encode, framing and decode as on UDP,
//!   with no socket. Both run on one current-thread tokio runtime whose clock
//!   is paused ([`tokio::time::pause`]): it jumps to the next timer whenever
//!   both sides are idle, so the simulator flies "in real time" on a virtual
//!   clock, as fast as the machine allows, and every timer of the daemon
//!   (heartbeat, link watch, keep-alive, the stream watch's failsafe) keeps
//!   its real meaning in vehicle time. A solve runs on a blocking thread,
//!   during which tokio does not advance the paused clock: a step takes no
//!   virtual time, as in the lockstep contract. A run is a function of the
//!   encounter, the settings and the seed.
//! - [`Transport::Loopback`]: real UDP on 127.0.0.1 at the chosen speed-up
//!   on the wall clock, what `intentcas demo` shows a new user.
//!
//! Each flight's daemon keeps no state file ([`RunOptions::stateless`]):
//! every run is a fresh aircraft, and many run at once.
//!
//! What comes back is both sides' reports and, from a
//! [`crate::daemon::StepObserver`], every control step's plan report and
//! conflict assessment.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use thiserror::Error;

use super::{Sitl, SitlError, SitlOptions, SitlReport};
use crate::config::{Autopilot, Config, ConfigError};
use crate::daemon::{self, DaemonError, DaemonReport, RunOptions, StepObserver};
use crate::daemon::{StepRequest, StepResult};
use crate::encounter::Encounter;
use crate::link::{Link, LinkError};
use crate::mpc::SolveReport;

/// How the simulator and the daemon are joined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// An in-process channel on a paused clock: deterministic, as fast as
    /// the machine allows.
    InProcess,
    /// Real UDP on loopback, on the wall clock at the simulator's speed-up.
    Loopback,
}

/// Why a flight could not be flown.
#[derive(Debug, Error)]
pub enum FlightError {
    /// The daemon could not start or failed.
    #[error("daemon: {0}")]
    Daemon(#[from] DaemonError),
    /// The simulator could not start.
    #[error("simulator: {0}")]
    Sitl(#[from] SitlError),
    /// A link could not be opened.
    #[error("link: {0}")]
    Link(#[from] LinkError),
    /// The configuration is unusable for this encounter.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The runtime could not be built, or the daemon's task died.
    #[error("{0}")]
    Runtime(String),
}

/// What to fly.
#[derive(Debug, Clone)]
pub struct FlightOptions {
    /// The simulator: encounter, autopilot, seed, wind, traffic, faults.
    pub sitl: SitlOptions,
    /// The daemon's configuration; the encounter's controller settings and
    /// own limits are applied on top ([`daemon_config`]).
    pub config: Config,
    /// How they are joined.
    pub transport: Transport,
    /// How the daemon runs beyond its configuration.
    pub run: RunOptions,
    /// Vehicle times (s) at which to keep the step's plan and every
    /// predicted scenario, for the paper's figure (c).
    pub snapshot_times: Vec<f64>,
    /// Shut the daemon down (as Ctrl-C would) this long after the flight
    /// starts, on the runtime's clock, while the simulator flies on: a
    /// daemon that goes away mid-flight. `None`: when the simulator ends.
    pub stop_daemon_after: Option<Duration>,
}

impl FlightOptions {
    /// `encounter` on ArduCopter with the default daemon, in-process.
    pub fn new(encounter: Encounter) -> Self {
        let mut sitl = SitlOptions::new(encounter, "memory");
        sitl.speedup = Some(1.0);
        Self {
            sitl,
            config: Config::default(),
            transport: Transport::InProcess,
            run: RunOptions::default(),
            snapshot_times: Vec::new(),
            stop_daemon_after: None,
        }
    }
}

/// One control step as the daemon completed it.
#[derive(Debug, Clone)]
pub struct StepLog {
    /// The step's boundary, vehicle ms.
    pub t_ms: u64,
    /// The plan's report, when the step planned.
    pub solve: Option<SolveReport>,
    /// The conflict assessment found a conflict.
    pub conflict: bool,
}

/// Both sides of a flight.
#[derive(Debug, Clone)]
pub struct Flight {
    /// The simulator's report: the truth (separation, modes, the mission).
    pub sitl: SitlReport,
    /// The daemon's report.
    pub daemon: DaemonReport,
    /// Every control step the daemon completed, in order.
    pub steps: Vec<StepLog>,
    /// The daemon's control period, ms.
    pub control_period_ms: u64,
    /// The MPC's time budget, ms (on the wall clock in a real daemon).
    pub solve_budget_ms: u64,
    /// The plans and scenarios at [`FlightOptions::snapshot_times`].
    pub snapshots: Vec<crate::sim::Snapshot>,
}

/// A step kept for a snapshot: its time (s), its plan and the
/// observations it planned from.
type Kept = (
    f64,
    Vec<crate::model::State>,
    Vec<crate::control::Observation>,
);

/// The scenarios of each kept step, predicted again from what the daemon
/// saw by a controller of the same settings (prediction is a pure function
/// of the observations, so they are the ones the daemon planned against).
fn snapshots(config: &Config, kept: Vec<Kept>) -> Vec<crate::sim::Snapshot> {
    let Ok(mut c) = daemon::pipeline::controller_for(config) else {
        return Vec::new();
    };
    kept.into_iter()
        .map(|(t, plan, observations)| crate::sim::Snapshot {
            t,
            plan,
            scenarios: c
                .predict(&observations)
                .iter()
                .map(|set| (0..set.len()).map(|j| set.scenario(j).to_vec()).collect())
                .collect(),
        })
        .collect()
}

/// Each intruder's nominal (disturbance-free) path over `n` steps of `dt`,
/// for the plots; empty where a route has no path.
fn nominal_tracks(encounter: &Encounter, dt: f64, n: usize) -> Vec<Vec<crate::model::State>> {
    encounter
        .intruders
        .iter()
        .map(|i| {
            crate::sim::route_schedule(
                i.start_state(),
                i.speed_mps,
                i.limits().turn_rate_max,
                &i.route_targets(),
                dt,
                n,
            )
            .map(|(_, path)| path)
            .unwrap_or_default()
        })
        .collect()
}

#[derive(Default)]
struct Recorder {
    steps: Mutex<Vec<StepLog>>,
    /// Snapshot instants still wanted, vehicle ms, and the control period.
    wanted: Vec<u64>,
    period_ms: u64,
    /// The steps kept at the wanted instants.
    kept: Mutex<Vec<Kept>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl StepObserver for Recorder {
    fn on_step(&self, request: &StepRequest, result: &StepResult) {
        let log = StepLog {
            t_ms: request.t_ms,
            solve: result.decision.as_ref().map(|d| d.report.clone()),
            conflict: result.assessment.conflict(),
        };
        lock(&self.steps).push(log);
        if let Some(d) = &result.decision
            && self
                .wanted
                .iter()
                .any(|&w| w.abs_diff(request.t_ms) * 2 < self.period_ms)
        {
            lock(&self.kept).push((
                request.t_ms as f64 / 1000.0,
                d.plan.states.clone(),
                request.snapshot.observations.clone(),
            ));
        }
    }
}

/// The daemon's configuration for flying `encounter` on `autopilot`: the
/// encounter's `[controller]` table and `rho_m` over `config`'s, and the
/// encounter's own limits (the daemon must know the aircraft it flies).
pub fn daemon_config(
    config: &Config,
    encounter: &Encounter,
    autopilot: Autopilot,
) -> Result<Config, ConfigError> {
    let mut c = config.clone();
    c.controller = encounter.controller_config(&config.controller)?;
    c.link.autopilot = autopilot;
    c.ownship.speed_mps = encounter.ownship.speed_mps;
    c.ownship.turn_rate_max_dps = encounter.ownship.turn_rate_max_dps;
    c.validate()?;
    Ok(c)
}

/// Flies `options` to the end of the encounter in the current runtime
/// (`Transport::InProcess` needs a paused clock for determinism: use
/// [`fly_in_process`]). `interrupt` stops the simulator early (the demo's
/// Ctrl-C).
pub async fn fly(
    options: FlightOptions,
    interrupt: impl Future<Output = ()> + Send,
) -> Result<Flight, FlightError> {
    let FlightOptions {
        mut sitl,
        config,
        transport,
        mut run,
        snapshot_times,
        stop_daemon_after,
    } = options;
    let config = daemon_config(&config, &sitl.encounter, sitl.autopilot)?;
    let control_period_ms = (config.controller.sample_time_s * 1000.0).round() as u64;
    let solve_budget_ms = config.controller.solve_budget_ms;
    run.stateless = true;
    if transport == Transport::InProcess {
        // A paused clock makes the flight deterministic; a wall-clock
        // budget would not be (a loaded machine would cut solves short).
        run.solve_clock
            .get_or_insert_with(|| Arc::new(crate::mpc::FrozenClock::default()));
    }
    let recorder = Arc::new(Recorder {
        wanted: snapshot_times
            .iter()
            .map(|t| (t * 1000.0).round().max(0.0) as u64)
            .collect(),
        period_ms: control_period_ms.max(1),
        ..Recorder::default()
    });
    let predictor_config = (!snapshot_times.is_empty()).then(|| config.clone());
    run.observer = Some(recorder.clone());
    // The simulator waits for the daemon's first heartbeat, so that the
    // whole run is lockstepped and the same at any speed-up.
    sitl.wait_for_daemon.get_or_insert(Duration::from_secs(10));
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let stop = async move {
        match stop_daemon_after {
            Some(after) => tokio::select! {
                _ = stop_rx => {}
                () = tokio::time::sleep(after) => {}
            },
            None => {
                let _ = stop_rx.await;
            }
        }
    };
    let (sim, daemon) = match transport {
        Transport::InProcess => {
            let (sim_link, daemon_link) = Link::memory_pair(
                Sitl::link_options(sitl.signing.clone()),
                daemon::link_options(&config)?,
            )?;
            let sim = Sitl::on_link(sitl, sim_link)?;
            let daemon = tokio::spawn(daemon::run_on_link_with(config, daemon_link, run, stop));
            (sim, daemon)
        }
        Transport::Loopback => {
            let mut config = config;
            config.link.connect = "udpin:127.0.0.1:0".to_owned();
            let link = Link::open(&config.link.connect, daemon::link_options(&config)?).await?;
            let port = link
                .local_addr()
                .map(|a| a.port())
                .ok_or_else(|| FlightError::Runtime("the daemon's socket has no address".into()))?;
            sitl.connect_url = format!("udpout:127.0.0.1:{port}");
            let daemon = tokio::spawn(daemon::run_on_link_with(config, link, run, stop));
            (Sitl::bind(sitl).await?, daemon)
        }
    };
    let sitl_report = sim.run(interrupt).await;
    let _ = stop_tx.send(());
    let daemon_report = daemon
        .await
        .map_err(|e| FlightError::Runtime(format!("the daemon's task failed: {e}")))??;
    let sitl_report = sitl_report?;
    let steps = std::mem::take(&mut *lock(&recorder.steps));
    let kept = std::mem::take(&mut *lock(&recorder.kept));
    Ok(Flight {
        sitl: sitl_report,
        daemon: daemon_report,
        steps,
        control_period_ms,
        solve_budget_ms,
        snapshots: predictor_config
            .map(|c| snapshots(&c, kept))
            .unwrap_or_default(),
    })
}

/// Flies `options` in-process on a paused clock of a runtime of its own
/// (call it from any thread, e.g. a rayon worker; not from inside a tokio
/// runtime).
pub fn fly_in_process(mut options: FlightOptions) -> Result<Flight, FlightError> {
    options.transport = Transport::InProcess;
    // Virtual real time: the paused clock makes it as fast as possible.
    options.sitl.speedup = Some(1.0);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()
        .map_err(|e| FlightError::Runtime(format!("cannot build a runtime: {e}")))?;
    runtime.block_on(fly(options, std::future::pending::<()>()))
}

impl Flight {
    /// The flight as `simulate` and `evaluate` report a run: one record per
    /// control step of what the simulator's autopilot flew (the truth), with
    /// the daemon's plan report of that step, and what the daemon did.
    ///
    /// Separation is the simulator's, at every physics tick; the path length
    /// and the time to the target stop where the mission completed.
    pub fn run_result(&self, encounter: &Encounter) -> crate::sim::RunResult {
        use crate::sim::{Percentiles, RunResult, StepRecord};
        let s = &self.sitl;
        let dt_ms = self.control_period_ms.max(1);
        let dt = dt_ms as f64 / 1000.0;
        let mut guided_steps = 0;
        let end_s = s.time_to_complete_s.unwrap_or(f64::INFINITY);
        let mut path = 0.0;
        let mut prev: Option<crate::model::State> = None;
        let mut steps = Vec::new();
        let mut logs = self.steps.iter().peekable();
        for x in &s.trajectory {
            if x.t_s <= end_s + 1e-9 {
                if let Some(p) = prev {
                    path += p.distance_to(&x.own);
                }
                prev = Some(x.own);
            }
            let t_ms = (x.t_s * 1000.0).round() as u64;
            if t_ms % dt_ms != 0 {
                continue;
            }
            if x.mode == super::FlightMode::Guided {
                guided_steps += 1;
            }
            while logs.peek().is_some_and(|l| l.t_ms < t_ms) {
                logs.next();
            }
            let solve = logs
                .peek()
                .filter(|l| l.t_ms == t_ms)
                .and_then(|l| l.solve.clone());
            steps.push(StepRecord {
                t: x.t_s,
                own: x.own,
                input: crate::model::Input::new(x.speed, x.turn_rate),
                intruders: x.intruders.clone(),
                separations: x.intruders.iter().map(|q| x.own.distance_to(q)).collect(),
                solve,
            });
        }
        let solves: Vec<&SolveReport> =
            self.steps.iter().filter_map(|l| l.solve.as_ref()).collect();
        let count = |status| solves.iter().filter(|r| r.status == status).count();
        let first_conflict = self.steps.iter().find(|l| l.conflict);
        let g = &self.daemon.guidance;
        let n = steps.len();
        RunResult {
            seed: s.seed,
            min_separation_m: s.min_separation_m.unwrap_or(f64::INFINITY),
            time_of_min_s: s.time_of_min_s.unwrap_or(0.0),
            reached_target: s.mission_completed,
            time_to_target_s: s.time_to_complete_s,
            path_length_m: path,
            solve_ms: Percentiles::of(&solves.iter().map(|r| r.wall_ms).collect::<Vec<_>>()),
            over_budget: solves
                .iter()
                .filter(|r| r.wall_ms > self.solve_budget_ms as f64)
                .count(),
            fallbacks: count(crate::mpc::SolveStatus::Fallback),
            slack_steps: count(crate::mpc::SolveStatus::Slack),
            scp_iterations: solves.iter().map(|r| r.scp_iterations).sum(),
            clarabel_iterations: solves
                .iter()
                .map(|r| u64::from(r.clarabel_iterations))
                .sum(),
            conflict_steps: self.steps.iter().filter(|l| l.conflict).count(),
            first_conflict_s: first_conflict.map(|l| l.t_ms as f64 / 1000.0),
            avoiding_steps: guided_steps,
            engagements: s.engagements.clone(),
            guided_s: s.guided_s,
            // The hand-over at the daemon's shutdown, after the simulator
            // stopped, is the end of the run, not a failsafe it flew.
            failsafes: g
                .failsafes
                .saturating_sub(u64::from(self.daemon.held_control_at_shutdown)),
            stand_downs: g.stand_downs,
            hand_backs: g.hand_backs,
            final_mode: s.final_mode_name.clone(),
            steps,
            snapshots: self.snapshots.clone(),
            intruder_nominal: nominal_tracks(encounter, dt, n),
            own_nominal: crate::control::nominal_plan(
                encounter.ownship.start_state(),
                &encounter.ownship.mission_targets(),
                &encounter.ownship.limits(),
                dt,
                n,
            )
            .map(|p| p.states)
            .unwrap_or_default(),
        }
    }
}

/// One run of `simulate` or `evaluate`: who flies and in what world.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// The controller; `none` is the daemon disabled (`CAS_ENABLE` 0: it
    /// watches and advises, never takes control), `perpendicular` the
    /// baseline flown by the daemon.
    pub variant: crate::config::Variant,
    /// Seed of the traffic's disturbance, the wind and the ADS-B effects.
    pub seed: u64,
    /// The autopilot the simulator speaks as.
    pub autopilot: Autopilot,
    /// How the traffic flies.
    pub traffic_model: super::TrafficModel,
    /// The wind.
    pub wind: super::wind::WindSpec,
    /// When the daemon takes control.
    pub policy: crate::config::Policy,
    /// Scale on every intruder's disturbance bound.
    pub disturbance_scale: f64,
}

impl RunSpec {
    /// `variant` seeded `seed` on ArduCopter, the paper's traffic, calm air,
    /// on conflict.
    pub fn new(variant: crate::config::Variant, seed: u64) -> Self {
        Self {
            variant,
            seed,
            autopilot: Autopilot::default(),
            traffic_model: super::TrafficModel::Paper,
            wind: super::wind::WindSpec::CALM,
            policy: crate::config::Policy::OnConflict,
            disturbance_scale: 1.0,
        }
    }

    /// The flight of `encounter` with `config`'s daemon under this spec.
    pub fn options(&self, encounter: &Encounter, config: &Config) -> FlightOptions {
        use crate::config::Variant;
        let mut encounter = encounter.clone();
        for i in &mut encounter.intruders {
            i.disturbance_dps *= self.disturbance_scale;
        }
        let mut options = FlightOptions::new(encounter);
        options.config = config.clone();
        let c = &mut options.config;
        c.guidance.policy = self.policy;
        match self.variant {
            Variant::None => {
                // The same daemon, switched off: it predicts and advises
                // with the tree, and never takes control.
                c.controller.variant = Variant::Tree;
                c.guidance.enabled = false;
            }
            v => c.controller.variant = v,
        }
        options.sitl.seed = self.seed;
        options.sitl.autopilot = self.autopilot;
        options.sitl.traffic_model = self.traffic_model;
        options.sitl.wind = self.wind;
        options
    }
}
