//! The daemon: one MAVLink link to the autopilot, the [`pipeline`] behind
//! it, and the tasks that keep both going.
//!
//! [`run`] opens the link from the configuration and serves it until the
//! `shutdown` future completes (the binary passes SIGINT/SIGTERM, tests pass
//! their own, as mini-redis does). One task owns the link and selects over:
//!
//! - received frames: into the [`Pipeline`]; what it returns goes out at
//!   once, and a control step that falls due is handed to
//!   [`tokio::task::spawn_blocking`] with the controller, so the MPC solve
//!   never stalls the link;
//! - the finished solve: its messages (mode command, first setpoint,
//!   `COLLISION`, `CAS_TICK`) go out, and the latency from the triggering
//!   `GLOBAL_POSITION_INT` to the first setpoint is recorded;
//! - our `HEARTBEAT` (`MAV_TYPE_ONBOARD_CONTROLLER`, `MAV_AUTOPILOT_INVALID`)
//!   at `link.heartbeat_hz` of wall time: it tells the link we are alive,
//!   which is a wall-clock matter. Its `system_status` says how we are:
//!   `ACTIVE`, `CRITICAL` while the link or position is lost, the solver
//!   fails or the failsafe is on, `STANDBY` while disabled (`CAS_ENABLE` 0);
//! - housekeeping every [`HOUSEKEEPING_PERIOD`] of wall time: link loss (no
//!   autopilot heartbeat or position for [`LINK_LOSS_TIMEOUT`]: streaming
//!   stops and resumes when the link returns; a silent TCP or serial link is
//!   reopened), warnings when the autopilot is silent or sends no positions,
//!   a keep-alive setpoint when the vehicle clock has gone quiet while we
//!   stream, and the [`watch::StreamWatch`]: a setpoint stream we owe that
//!   has stopped for `guidance.failsafe_after_s`, whatever the cause, hands
//!   the aircraft to `guidance.on_failure`, asked again each second until
//!   the heartbeat shows it out of GUIDED / OFFBOARD.
//!
//! The timers come before the receive branch in the `biased` select, so a
//! flood of datagrams cannot starve them (a timer is ready only when due).
//!
//! While it holds control the daemon keeps [`state::CONTROL_FILE`] in its
//! state directory; one that starts and finds it hands the aircraft to the
//! failsafe if the autopilot's first heartbeat still shows the guided mode
//! (a crash, a SIGKILL, a power cut of the companion computer).
//!
//! The control logic runs on the vehicle clock only; the wall clock
//! ([`Instant`]) is used for the heartbeat, link-loss timeouts, the
//! keep-alive and latency figures, never for a decision about the aircraft.
//!
//! On shutdown, if it holds control, the daemon hands the aircraft to
//! `guidance.on_failure` first (mission resume by default, repeated until the
//! heartbeat shows it out of the guided mode or [`SHUTDOWN_HANDBACK_WAIT`]
//! passes), then returns its [`DaemonReport`].
//!
//! Over a lossy link a lockstepped simulator (see `notes/contract.md`) may
//! lose the step's `CAS_TICK` and wait for it. The daemon sends its last
//! `CAS_TICK` again when the autopilot repeats the newest position it has
//! heard, of that step's interval (what the bundled simulator does while it
//! waits), and, for simulators that do not, when no position at all has
//! come for [`TICK_REPEAT_AFTER`] after it ([`MAX_QUIET_TICK_REPEATS`] times
//! at most). A tick says only that the step is done, so a repeat changes
//! nothing but when a waiting simulator goes on; a real autopilot ignores it.
//!
//! The report says honestly how close traffic came: the smallest distance
//! from the own aircraft to any track the world model held at a control
//! step, and the steps at which a track was within rho (warned in the log
//! as the separation is lost and regained).
//!
//! Limitations: one autopilot per daemon; the heartbeat and the link-loss
//! timeout are wall time, so a simulator far slower than real time looks
//! like a lost link.

pub mod params;
pub mod pipeline;
pub mod report;
pub mod shadow;
pub mod state;
pub mod watch;

use std::future::Future;
use std::time::Duration;

use tokio::time::Instant;

use thiserror::Error;
use tokio::task::JoinHandle;
use tokio::time::{MissedTickBehavior, interval};
use tracing::{debug, error, info, warn};

use crate::config::{Config, ConfigError};
use crate::control::{ControlError, Controller};
use crate::link::dialect::{HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState, MavType};
use crate::link::{Link, LinkError, LinkOptions, MavMessage};
use crate::mpc::Fault;

pub use pipeline::{CAS_TICK, Incoming, Pipeline, StepRequest, StepResult, run_step};
pub use report::{DaemonReport, Engagement, InterruptionCounts};

/// No heartbeat or position from the autopilot for this long: the link is lost.
pub const LINK_LOSS_TIMEOUT: Duration = Duration::from_secs(3);
/// How often the link is watched and the keep-alive checked.
pub const HOUSEKEEPING_PERIOD: Duration = Duration::from_millis(50);
/// Longest wait for the autopilot to show its mission mode at shutdown.
pub const SHUTDOWN_HANDBACK_WAIT: Duration = Duration::from_secs(3);
/// Interval between hand-back requests at shutdown.
const SHUTDOWN_RETRY: Duration = Duration::from_secs(1);
/// Interval between warnings about a silent autopilot.
const SILENCE_WARNING_PERIOD: Duration = Duration::from_secs(10);
/// Longest vehicle-time extrapolation of a keep-alive setpoint, ms.
const KEEPALIVE_MAX_EXTRAPOLATION_MS: u64 = 1_000;
/// Wall time after a `CAS_TICK` without any own position before it is sent again.
pub const TICK_REPEAT_AFTER: Duration = Duration::from_millis(250);
/// Repeats of one `CAS_TICK` for want of positions (about the simulator's
/// default lockstep grace).
pub const MAX_QUIET_TICK_REPEATS: u32 = 8;
/// Repeats of one `CAS_TICK` in answer to repeated positions.
const MAX_ANSWERED_TICK_REPEATS: u32 = 64;

/// Why the daemon could not run.
#[derive(Debug, Error)]
pub enum DaemonError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The link could not be opened.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The controller could not be built.
    #[error(transparent)]
    Control(#[from] ControlError),
}

/// The link options of `config`: our ids, the autopilot whose endpoint is
/// trusted, extra outputs, signing (with its persisted timestamp),
/// reconnection.
pub fn link_options(config: &Config) -> Result<LinkOptions, DaemonError> {
    Ok(LinkOptions::from_config(config)?)
}

/// Sees every control step the daemon completes: an in-process flight
/// records the plans and conflicts of its steps through one (the daemon
/// itself needs none).
pub trait StepObserver: Send + Sync {
    /// A step's request and what it computed, as guidance took it.
    fn on_step(&self, request: &StepRequest, result: &StepResult);
}

/// How to run the daemon beyond its configuration.
#[derive(Clone, Default)]
pub struct RunOptions {
    /// Test hook, not a configuration key: make the MPC fail in the running
    /// daemon, to test the fallback chain end to end.
    #[doc(hidden)]
    pub solver_fault: Option<SolverFault>,
    /// Keep no state file: a flight of the simulator run in-process, where
    /// each run is a fresh aircraft and many run at once.
    pub stateless: bool,
    /// Told of every completed control step.
    pub observer: Option<std::sync::Arc<dyn StepObserver>>,
    /// What the MPC's time budget is measured on (`None`: the wall clock).
    pub solve_clock: Option<std::sync::Arc<dyn crate::mpc::SolveClock>>,
}

impl std::fmt::Debug for RunOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("solver_fault", &self.solver_fault)
            .field("stateless", &self.stateless)
            .field("observer", &self.observer.is_some())
            .field("solve_clock", &self.solve_clock)
            .finish()
    }
}

/// A solver fault injected into every `every`-th MPC solve (the first
/// solve is number 0, so `every = 1` is every solve).
#[doc(hidden)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SolverFault {
    /// What goes wrong, and after how many QPs of the solve.
    pub fault: Fault,
    /// Which solves: those whose number is a multiple of this (>= 1).
    pub every: u64,
    /// No solve before this one is hit (0: from the first), so that a fault
    /// can strike an engagement already under way.
    pub from: u64,
}

/// Runs the daemon on `config.link.connect` until `shutdown` completes.
pub async fn run(
    config: Config,
    shutdown: impl Future<Output = ()>,
) -> Result<DaemonReport, DaemonError> {
    run_with(config, RunOptions::default(), shutdown).await
}

/// [`run`] with `options`.
pub async fn run_with(
    config: Config,
    options: RunOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<DaemonReport, DaemonError> {
    config.validate()?;
    let link = Link::open(&config.link.connect, link_options(&config)?).await?;
    match link.local_addr() {
        Some(addr) => info!(url = %config.link.connect, %addr, "daemon: link open"),
        None => info!(url = %config.link.connect, "daemon: link open"),
    }
    run_on_link_with(config, link, options, shutdown).await
}

/// Our heartbeat, every field set (`HEARTBEAT_DATA::default()` would claim
/// to be armed), active.
pub fn heartbeat() -> MavMessage {
    heartbeat_with(MavState::MAV_STATE_ACTIVE)
}

/// Our heartbeat saying `state`: `ACTIVE` while we watch or fly,
/// `CRITICAL` while the link, the position or the solver fails us or the
/// failsafe is on, `STANDBY` while disabled (`CAS_ENABLE` = 0).
pub fn heartbeat_with(state: MavState) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: state,
        mavlink_version: 3,
    })
}

type Solve = JoinHandle<(Controller, StepRequest, StepResult)>;

/// The state of the shell around the pipeline.
struct Shell {
    link: Link,
    pipeline: Pipeline,
    config: Config,
    controller: Option<Controller>,
    reset_controller: bool,
    solve: Option<InFlight>,
    watch: AutopilotWatch,
    setpoint_latency: report::Samples,
    step_latency: report::Samples,
    heartbeat_sent: bool,
    last_setpoint: Option<Instant>,
    last_vehicle_time: Option<(u64, Instant)>,
    send_errors: u64,
    options: RunOptions,
    solves_started: u64,
    last_tick: Option<LastTick>,
    /// The latest own position heard: its time and when it came.
    last_position: Option<(u64, Instant)>,
    tick_repeats: u64,
    separation: SeparationWatch,
    interrupted: report::InterruptionCounts,
    stream: watch::StreamWatch,
    state: Option<state::StateFile>,
    last_reopen: Option<Instant>,
    solver_failing: bool,
}

/// The last `CAS_TICK` sent, to repeat for a simulator that lost it.
#[derive(Debug, Clone)]
struct LastTick {
    message: MavMessage,
    t_ms: u64,
    sent_at: Instant,
    quiet_repeats: u32,
    answered_repeats: u32,
}

/// How close the traffic came, as the world model saw it at control steps.
#[derive(Debug, Default)]
struct SeparationWatch {
    min: Option<(f64, u64)>,
    steps_within_rho: u64,
    within: bool,
    min_planned: Option<f64>,
}

/// When the autopilot was last heard, on seconds of wall time from `started`.
#[derive(Debug)]
struct AutopilotWatch {
    started: Instant,
    link: watch::LinkWatch,
    last_warning: Option<Instant>,
}

impl AutopilotWatch {
    fn seconds(&self, t: Instant) -> f64 {
        t.duration_since(self.started).as_secs_f64()
    }
}

/// Runs the daemon on an open `link` until `shutdown` completes.
pub async fn run_on_link(
    config: Config,
    link: Link,
    shutdown: impl Future<Output = ()>,
) -> Result<DaemonReport, DaemonError> {
    run_on_link_with(config, link, RunOptions::default(), shutdown).await
}

/// [`run_on_link`] with `options`.
pub async fn run_on_link_with(
    config: Config,
    link: Link,
    options: RunOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<DaemonReport, DaemonError> {
    config.validate()?;
    let mut controller = pipeline::controller_for(&config)?;
    if let Some(clock) = &options.solve_clock {
        controller.set_solve_clock(clock.clone());
    }
    let failsafe_after = Duration::from_secs_f64(config.guidance.failsafe_after_s);
    let state_dir = if options.stateless {
        None
    } else {
        config.daemon.state_dir()
    };
    let state = match state_dir {
        _ if options.stateless => None,
        Some(dir) => Some(state::StateFile::new(
            &dir,
            config.link.autopilot_system_id,
            config.link.autopilot_component_id,
        )),
        None => {
            warn!(
                "daemon: no state directory ([daemon] state_dir, $STATE_DIRECTORY or $HOME): a restart will not know whether we held control"
            );
            None
        }
    };
    let mut shell = Shell {
        link,
        pipeline: Pipeline::new(&config),
        config,
        controller: Some(controller),
        reset_controller: false,
        solve: None,
        watch: AutopilotWatch {
            started: Instant::now(),
            link: watch::LinkWatch::new(LINK_LOSS_TIMEOUT),
            last_warning: None,
        },
        setpoint_latency: report::Samples::default(),
        step_latency: report::Samples::default(),
        heartbeat_sent: false,
        last_setpoint: None,
        last_vehicle_time: None,
        send_errors: 0,
        options,
        solves_started: 0,
        last_tick: None,
        last_position: None,
        tick_repeats: 0,
        separation: SeparationWatch::default(),
        interrupted: report::InterruptionCounts::default(),
        stream: watch::StreamWatch::new(failsafe_after),
        state,
        last_reopen: None,
        solver_failing: false,
    };
    if let Some(f) = &shell.state
        && f.held_before()
    {
        warn!(
            path = %f.path().display(),
            "daemon: the last run held control when it stopped; the autopilot's first heartbeat decides whether it is left in the guided mode"
        );
        shell
            .pipeline
            .recover("the daemon restarted while it held control");
    }
    let mut heartbeat_timer = interval(shell.config.link.heartbeat_period());
    heartbeat_timer.set_missed_tick_behavior(MissedTickBehavior::Delay);
    let mut housekeeping = interval(HOUSEKEEPING_PERIOD);
    housekeeping.set_missed_tick_behavior(MissedTickBehavior::Delay);
    tokio::pin!(shutdown);
    loop {
        // Timers before the receive branch: a flood of datagrams must not
        // starve the heartbeat, the link watch, the keep-alive or the
        // failsafe (each timer is ready only when due, so they cannot
        // starve receiving either; tokio's cooperative budget makes a busy
        // socket yield).
        tokio::select! {
            biased;
            () = &mut shutdown => break,
            joined = wait_solve(&mut shell.solve) => shell.on_solved(joined).await,
            _ = heartbeat_timer.tick() => shell.send_heartbeat().await,
            _ = housekeeping.tick() => shell.housekeeping().await,
            received = shell.link.recv_frame() => {
                match received {
                    Ok(r) => shell.on_received(&r.header, &r.message, r.from).await,
                    Err(e) if e.is_transient() => debug!("link: {e}"),
                    Err(LinkError::Closed) if !shell.link.is_connected() && shell.link.url().starts_with("file:") => {
                        info!("link: end of the file");
                        break;
                    }
                    Err(e) => {
                        warn!("link: {e}");
                        // Reconnection happens in the next recv; do not spin.
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                }
            }
        }
        shell.record_control();
    }
    let held = shell.pipeline.holds_control();
    shell.shutdown().await;
    shell.record_control();
    if let Err(e) = shell.link.save_signing_timestamp() {
        warn!("link: the signing timestamp could not be saved: {e}");
    }
    let mut report = shell.report();
    report.held_control_at_shutdown = held;
    Ok(report)
}

/// A step being solved on a blocking thread.
struct InFlight {
    handle: Solve,
    /// When its `GLOBAL_POSITION_INT` arrived.
    arrived: Instant,
    t_ms: u64,
    generation: u64,
}

type Solved = (
    Result<(Controller, StepRequest, StepResult), tokio::task::JoinError>,
    InFlight,
);

async fn wait_solve(solve: &mut Option<InFlight>) -> Solved {
    match solve {
        Some(in_flight) => {
            let r = (&mut in_flight.handle).await;
            match solve.take() {
                Some(done) => (r, done),
                // Cannot be: `solve` was `Some` just above and only this
                // future touches it.
                None => std::future::pending().await,
            }
        }
        None => std::future::pending().await,
    }
}

impl Shell {
    async fn send_all(&mut self, messages: Vec<MavMessage>) -> bool {
        let mut setpoint = false;
        for m in &messages {
            match self.link.send(m).await {
                Ok(()) => {
                    if matches!(
                        m,
                        MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) | MavMessage::COMMAND_INT(_)
                    ) {
                        setpoint = true;
                        let now = Instant::now();
                        self.last_setpoint = Some(now);
                        self.stream.sent(self.watch.seconds(now));
                    }
                }
                Err(LinkError::NoPeer) => debug!("link: nobody to send to yet"),
                Err(e) => {
                    self.send_errors += 1;
                    if self.send_errors.is_power_of_two() {
                        warn!("link: send failed ({} so far): {e}", self.send_errors);
                    }
                }
            }
        }
        setpoint
    }

    /// What our heartbeat says of us.
    fn mav_state(&self) -> MavState {
        let guidance = self.pipeline.guidance();
        if !guidance.enabled() {
            MavState::MAV_STATE_STANDBY
        } else if self.watch.link.is_lost()
            || guidance.phase() == crate::guidance::Phase::Failsafe
            || self.solver_failing
        {
            MavState::MAV_STATE_CRITICAL
        } else {
            MavState::MAV_STATE_ACTIVE
        }
    }

    /// The state file follows whether we hold control.
    fn record_control(&mut self) {
        let held = self.pipeline.holds_control();
        if let Some(f) = &mut self.state {
            f.record(held);
        }
    }

    async fn send_heartbeat(&mut self) {
        match self.link.send(&heartbeat_with(self.mav_state())).await {
            Ok(()) => self.heartbeat_sent = true,
            Err(LinkError::NoPeer) => {}
            Err(e) => debug!("link: heartbeat not sent: {e}"),
        }
    }

    async fn on_received(
        &mut self,
        header: &crate::link::MavHeader,
        message: &MavMessage,
        from: Option<std::net::SocketAddr>,
    ) {
        if !self.heartbeat_sent {
            // On `udpin` the first frame gives us a peer: say who we are now
            // rather than at the next tick (the simulator waits for it).
            self.send_heartbeat().await;
        }
        let now = Instant::now();
        let repeated = self.note_position(header, message, now);
        let incoming = self.pipeline.on_message_from(header, message, from);
        let now_s = self.watch.seconds(now);
        self.watch
            .link
            .heard(now_s, incoming.autopilot_heartbeat, incoming.own_position);
        if let Some(t) = self.pipeline.world().vehicle_time_ms() {
            if self.last_vehicle_time.is_none_or(|(last, _)| t != last) {
                self.last_vehicle_time = Some((t, now));
            }
        }
        if incoming.clock_reset {
            // A tick of the old clock would release a rebooted simulator's
            // lockstep far too early.
            self.last_tick = None;
            self.reset_controller = true;
            if let Some(c) = &mut self.controller {
                c.reset();
                self.reset_controller = false;
            }
        }
        self.send_all(incoming.send).await;
        if let Some(request) = incoming.step {
            self.spawn_step(request, now);
        } else if let Some(t) = repeated {
            self.answer_repeated_position(t).await;
        }
    }

    /// Notes an own position; `Some(time)` when it repeats the newest one
    /// heard (a duplicate or reordered older position is not a repeat: the
    /// simulator waiting for a tick repeats the newest it sent).
    fn note_position(
        &mut self,
        header: &crate::link::MavHeader,
        message: &MavMessage,
        now: Instant,
    ) -> Option<u64> {
        let MavMessage::GLOBAL_POSITION_INT(p) = message else {
            return None;
        };
        let from_autopilot = header.system_id == u32::from(self.config.link.autopilot_system_id)
            && header.component_id == self.config.link.autopilot_component_id;
        if !from_autopilot {
            return None;
        }
        let t = u64::from(p.time_boot_ms);
        let repeated = self.last_position.is_some_and(|(last, _)| t == last);
        let latest = self.last_position.map_or(t, |(last, _)| last.max(t));
        self.last_position = Some((latest, now));
        repeated.then_some(t)
    }

    /// A position of the last step's interval came again: the simulator
    /// waits for the step's `CAS_TICK`, which it may have lost.
    async fn answer_repeated_position(&mut self, t: u64) {
        if self.solve.is_some() {
            return;
        }
        let Some(tick) = self.last_tick.as_mut() else {
            return;
        };
        // Only the interval the tick ends: an older position (a reboot, a
        // stray duplicate) must not release a later step.
        if t < tick.t_ms || tick.answered_repeats >= MAX_ANSWERED_TICK_REPEATS {
            return;
        }
        tick.answered_repeats += 1;
        let m = tick.message.clone();
        self.tick_repeats += 1;
        self.send_all(vec![m]).await;
    }

    /// Remembers the `CAS_TICK` among `messages` just sent.
    fn remember_tick(&mut self, messages: &[MavMessage]) {
        if let Some(m) = messages
            .iter()
            .rev()
            .find(|m| matches!(m, MavMessage::NAMED_VALUE_FLOAT(_)))
            && let MavMessage::NAMED_VALUE_FLOAT(d) = m
        {
            self.last_tick = Some(LastTick {
                message: m.clone(),
                t_ms: u64::from(d.time_boot_ms),
                sent_at: Instant::now(),
                quiet_repeats: 0,
                answered_repeats: 0,
            });
        }
    }

    /// The separation the world model saw at a step, and the plan's.
    fn watch_separation(&mut self, request: &StepRequest, result: &StepResult) {
        let snapshot = &request.snapshot;
        let rho = self.config.controller.rho_m;
        let nearest = snapshot
            .observations
            .iter()
            .map(|o| snapshot.own.distance_to(&o.state))
            .filter(|d| d.is_finite())
            .min_by(f64::total_cmp);
        if let Some(d) = nearest {
            let w = &mut self.separation;
            if w.min.is_none_or(|(m, _)| d < m) {
                w.min = Some((d, request.t_ms));
            }
            let within = d < rho;
            if within {
                w.steps_within_rho += 1;
            }
            if within && !w.within {
                warn!(
                    "separation: a track is {d:.1} m away at {:.1} s, within rho ({rho} m): separation lost",
                    request.t_ms as f64 / 1000.0
                );
            } else if !within && w.within {
                info!(
                    "separation: regained at {:.1} s (nearest track {d:.1} m)",
                    request.t_ms as f64 / 1000.0
                );
            }
            w.within = within;
        }
        if let Some(d) = &result.decision {
            self.interrupted.add(d.report.interrupted);
        }
        if let Some(planned) = result
            .decision
            .as_ref()
            .and_then(|d| d.report.min_separation_m)
        {
            let w = &mut self.separation;
            w.min_planned = Some(w.min_planned.map_or(planned, |m| m.min(planned)));
        }
    }

    fn spawn_step(&mut self, request: StepRequest, arrived: Instant) {
        let mut controller = match self.controller.take() {
            Some(c) => c,
            None => match pipeline::controller_for(&self.config) {
                Ok(mut c) => {
                    if let Some(clock) = &self.options.solve_clock {
                        c.set_solve_clock(clock.clone());
                    }
                    c
                }
                Err(e) => {
                    error!("control: cannot rebuild the controller: {e}");
                    return;
                }
            },
        };
        if let Some(f) = self.options.solver_fault
            && request.solve
        {
            let hit = self.solves_started >= f.from && self.solves_started % f.every.max(1) == 0;
            controller.mpc_mut().settings_mut().fault = hit.then_some(f.fault);
        }
        if request.solve {
            self.solves_started += 1;
        }
        let settings = self.pipeline.guidance().settings().clone();
        let (t_ms, generation) = (request.t_ms, request.generation);
        let handle = tokio::task::spawn_blocking(move || {
            let result = run_step(&mut controller, &request, &settings);
            (controller, request, result)
        });
        self.solve = Some(InFlight {
            handle,
            arrived,
            t_ms,
            generation,
        });
    }

    async fn on_solved(&mut self, solved: Solved) {
        let (result, in_flight) = solved;
        let arrived = in_flight.arrived;
        match result {
            Ok((mut controller, request, result)) => {
                if self.reset_controller {
                    controller.reset();
                    self.reset_controller = false;
                }
                self.controller = Some(controller);
                self.solver_failing = result.decision.as_ref().is_some_and(|d| {
                    d.report.interrupted == Some(crate::mpc::Interruption::SolverFailure)
                });
                let messages = self.pipeline.on_step_result(&request, &result);
                let (step, rest) = split_at_tick(messages);
                if step.is_empty() {
                    return;
                }
                self.watch_separation(&request, &result);
                if let Some(o) = &self.options.observer {
                    o.on_step(&request, &result);
                }
                self.remember_tick(&step);
                if self.send_all(step).await {
                    self.setpoint_latency
                        .push(arrived.elapsed().as_secs_f64() * 1000.0);
                }
                self.step_latency
                    .push(arrived.elapsed().as_secs_f64() * 1000.0);
                self.send_all(rest).await;
            }
            Err(e) => {
                error!("control: the solver task failed ({e}); keeping the previous plan");
                self.solver_failing = true;
                // The controller went down with the task: a new one is built
                // at the next step.
                self.controller = None;
                let messages = self
                    .pipeline
                    .on_step_failed(in_flight.t_ms, in_flight.generation);
                self.remember_tick(&messages);
                self.send_all(messages).await;
            }
        }
    }

    async fn housekeeping(&mut self) {
        let now = Instant::now();
        let now_s = self.watch.seconds(now);
        match self.watch.link.update(now_s) {
            Some(watch::LinkChange::Lost { heartbeat_heard }) => {
                let (system, component) = (
                    self.config.link.autopilot_system_id,
                    self.config.link.autopilot_component_id,
                );
                let timeout = LINK_LOSS_TIMEOUT.as_secs();
                if heartbeat_heard {
                    // The link is up: the autopilot has no position to give
                    // (GPS fix or EKF lost), which no setpoint can mend.
                    warn!(
                        "link: the autopilot {system}/{component} is heard but has sent no position for {timeout} s (GPS fix or EKF lost?); setpoints stopped"
                    );
                } else {
                    warn!(
                        "link: nothing from the autopilot {system}/{component} for {timeout} s (heartbeat or position): link lost; setpoints stopped"
                    );
                }
                self.pipeline.on_link_lost();
                self.last_tick = None;
                // A rebooted autopilot (or SITL) may come back from another
                // port: its next heartbeat on our ids is trusted again.
                if let Some(old) = self.link.forget_autopilot_endpoint() {
                    info!(%old, "link: the autopilot's endpoint is learned again from its next heartbeat");
                }
            }
            Some(watch::LinkChange::Restored) => {
                info!("link: the autopilot is back");
                self.pipeline.on_link_restored();
                self.last_reopen = None;
            }
            None => {}
        }
        self.reopen_if_silent(now);
        self.supervise_stream(now).await;
        let w = &mut self.watch;
        let quiet_since = w.started;
        let due = w
            .last_warning
            .is_none_or(|t| now.duration_since(t) >= SILENCE_WARNING_PERIOD);
        if due && now.duration_since(quiet_since) >= SILENCE_WARNING_PERIOD {
            if !w.link.heartbeat_ever() {
                warn!(
                    "link: no heartbeat from the autopilot {}/{} on {} yet (check link.connect and link.autopilot_system_id)",
                    self.config.link.autopilot_system_id,
                    self.config.link.autopilot_component_id,
                    self.config.link.connect
                );
                w.last_warning = Some(now);
            } else if !w.link.position_ever() {
                warn!(
                    "link: the autopilot sends no GLOBAL_POSITION_INT: set its stream rates (ArduPilot SRn_POSITION, PX4 MAV_n_CONFIG); no control step can run"
                );
                w.last_warning = Some(now);
            }
        }
        self.keepalive(now).await;
        self.repeat_quiet_tick(now).await;
    }

    /// A TCP or serial link that has gone silent without an I/O error is
    /// reopened every link-loss timeout while the loss lasts (an adapter
    /// that hangs, a TCP peer that vanished without a FIN).
    fn reopen_if_silent(&mut self, now: Instant) {
        if !self.watch.link.is_lost() {
            return;
        }
        let url = self.link.url();
        if !(url.starts_with("tcp") || url.starts_with("serial")) {
            return;
        }
        let due = self
            .last_reopen
            .is_none_or(|t| now.duration_since(t) >= LINK_LOSS_TIMEOUT);
        if due {
            warn!("link: {url} is silent: reopening it");
            self.link.disconnect();
            self.last_reopen = Some(now);
        }
    }

    /// The setpoint stream we owe: a failsafe when it has stopped for
    /// `guidance.failsafe_after_s`, the failsafe's command again each second
    /// while the autopilot still shows the guided mode.
    async fn supervise_stream(&mut self, now: Instant) {
        let now_s = self.watch.seconds(now);
        let guidance = self.pipeline.guidance();
        let owed = guidance.owes_setpoints();
        let failsafe_on = guidance.phase() == crate::guidance::Phase::Failsafe;
        match self.stream.update(now_s, owed, failsafe_on) {
            Some(watch::StreamAction::Failsafe { quiet_s }) => {
                let reason = self.why_quiet(quiet_s);
                let messages = self.pipeline.failsafe(&reason);
                self.send_all(messages).await;
                self.record_control();
            }
            Some(watch::StreamAction::Retry) => {
                let messages = self.pipeline.failsafe_retry();
                self.send_all(messages).await;
            }
            None => {}
        }
    }

    /// Why the stream stopped, for the log and the ground station.
    fn why_quiet(&self, quiet_s: f64) -> String {
        // The stream usually gives up before the link watch calls the link
        // lost, so look at what has been heard while it was quiet.
        let now_s = self.watch.seconds(Instant::now());
        match self.watch.link.heard_within(now_s, quiet_s) {
            (false, _) => format!("nothing from the autopilot for {quiet_s:.1} s"),
            (true, false) => format!("no position for {quiet_s:.1} s"),
            _ if self.solve.is_some() => format!("the solver is {quiet_s:.1} s late"),
            _ if self.solver_failing => "the solver finds no plan".to_owned(),
            _ => format!("no setpoint for {quiet_s:.1} s"),
        }
    }

    /// The last `CAS_TICK` again when nothing has come from the autopilot
    /// since it went out: a lockstepped simulator that lost it waits.
    async fn repeat_quiet_tick(&mut self, now: Instant) {
        if self.watch.link.is_lost() || self.solve.is_some() {
            return;
        }
        let heard_since = self.last_position;
        let Some(tick) = self.last_tick.as_mut() else {
            return;
        };
        let position_since = heard_since.is_some_and(|(_, at)| at > tick.sent_at);
        if position_since
            || tick.quiet_repeats >= MAX_QUIET_TICK_REPEATS
            || now.duration_since(tick.sent_at) < TICK_REPEAT_AFTER
        {
            return;
        }
        tick.quiet_repeats += 1;
        tick.sent_at = now;
        let m = tick.message.clone();
        self.tick_repeats += 1;
        debug!("lockstep: no position since the last CAS_TICK; sending it again");
        self.send_all(vec![m]).await;
    }

    /// A setpoint when the vehicle clock has gone quiet while we stream, so
    /// the stream never drops below its rate (PX4 leaves OFFBOARD after 1 s).
    async fn keepalive(&mut self, now: Instant) {
        let period = self.config.guidance.setpoint_period();
        if self.watch.link.is_lost()
            || !self.pipeline.guidance().is_streaming()
            || self.pipeline.step_in_flight()
        {
            return;
        }
        let quiet = self
            .last_setpoint
            .is_none_or(|t| now.duration_since(t) > period * 5 / 2);
        let Some((t, at)) = self.last_vehicle_time else {
            return;
        };
        if !quiet {
            return;
        }
        let ahead = (now.duration_since(at).as_millis() as u64).min(KEEPALIVE_MAX_EXTRAPOLATION_MS);
        if let Some(m) = self.pipeline.keepalive(t + ahead) {
            self.send_all(vec![m]).await;
        }
    }

    async fn shutdown(&mut self) {
        if !self.pipeline.holds_control() {
            return;
        }
        info!(
            "daemon: shutting down while in control: handing the aircraft to {} first",
            self.config.guidance.on_failure
        );
        let deadline = Instant::now() + SHUTDOWN_HANDBACK_WAIT;
        let mut next_request = Instant::now();
        loop {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            if now >= next_request {
                let messages = self.pipeline.hand_back();
                self.send_all(messages).await;
                next_request = now + SHUTDOWN_RETRY;
            }
            let wait = next_request
                .min(deadline)
                .saturating_duration_since(Instant::now());
            match tokio::time::timeout(wait, self.link.recv_frame()).await {
                Ok(Ok(r)) => {
                    let incoming = self.pipeline.on_message(&r.header, &r.message);
                    // Mission traffic may still want answers; steps do not.
                    self.send_all(incoming.send).await;
                    // Only a heartbeat heard after the request counts.
                    if incoming.autopilot_heartbeat && self.pipeline.autopilot_out_of_guided() {
                        info!("daemon: the autopilot is out of the guided mode");
                        return;
                    }
                }
                Ok(Err(e)) => debug!("link: {e}"),
                Err(_) => {}
            }
        }
        warn!(
            "daemon: the autopilot did not leave the guided mode within {} s of the hand-back; exiting anyway (the state file says we held control, so a restart hands it to the failsafe)",
            SHUTDOWN_HANDBACK_WAIT.as_secs()
        );
    }

    fn report(&self) -> DaemonReport {
        self.pipeline.log_summary();
        let mut report = self.pipeline.report();
        report.setpoint_latency_ms = self.setpoint_latency.percentiles();
        report.step_latency_ms = self.step_latency.percentiles();
        report.link = self.link.stats();
        report.link_losses = self.watch.link.losses();
        report.position_losses = self.watch.link.position_losses();
        report.rho_m = self.config.controller.rho_m;
        report.min_observed_separation_m = self.separation.min.map(|(d, _)| d);
        report.time_of_min_observed_s = self.separation.min.map(|(_, t)| t as f64 / 1000.0);
        report.steps_within_rho = self.separation.steps_within_rho;
        report.min_planned_separation_m = self.separation.min_planned;
        report.cas_tick_repeats = self.tick_repeats;
        report.longest_setpoint_gap_s = self.stream.longest_gap_s();
        report.interrupted = self.interrupted;
        report
    }
}

/// Splits a step's messages after its `CAS_TICK` (what follows is a deferred
/// setpoint, not part of the step).
fn split_at_tick(messages: Vec<MavMessage>) -> (Vec<MavMessage>, Vec<MavMessage>) {
    let end = messages
        .iter()
        .position(|m| matches!(m, MavMessage::NAMED_VALUE_FLOAT(_)))
        .map_or(messages.len(), |i| i + 1);
    let mut step = messages;
    let rest = step.split_off(end);
    (step, rest)
}
