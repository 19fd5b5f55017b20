//! The simulator's main loop: one physics tick at a time, in the order that
//! makes the daemon's view of each instant complete and deterministic.
//!
//! Each tick at simulated time `t`:
//! 1. traffic and the autopilot's mode timeouts and mission progress at `t`
//!    (so a waypoint reached at `t` is announced before `t`'s position);
//! 2. telemetry of `t`: traffic reports, then (1 Hz) HEARTBEAT,
//!    MISSION_CURRENT and in GUIDED a `POSITION_TARGET_*`, ATTITUDE, and
//!    GLOBAL_POSITION_INT last;
//! 3. if `t = T + L` for a control boundary `T` the daemon is held to, wait
//!    for its `CAS_TICK` (at most the grace);
//! 4. take what has arrived; the scripted ground station's commands due at
//!    `t` are sent on the link and queued; apply the setpoints and then the
//!    commands due at `t`, answer them;
//! 5. fly to `t + TICK_MS`, then wait for the tick's wall deadline, still
//!    receiving.
//!
//! Incoming messages are handled in `inbox`. Over a lossy link
//! ([`super::lossy`]) what the link held back is delivered at the start of
//! the tick it falls due (downlink frames first, then uplink messages), and
//! while the clock waits for a `CAS_TICK` the held instant's position is
//! repeated every [`super::lossy::POSITION_REPEAT_PERIOD`] of wall time.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::time::Instant;
use tracing::{info, warn};

use super::autopilot::{AckTo, Autopilot, Command, Event, GuidedTarget, Setpoint};
use super::clock::{Lockstep, Pacer, SimClock, TICK_MS, take_due};
use super::ground_station::{GROUND_STATION, GroundStationCommand};
use super::lossy::{Direction, LinkModel, LinkReport, POSITION_REPEAT_PERIOD};
use super::mission::MissionServer;
use super::modes::{self, FlightMode};
use super::outage::Schedule;
use super::report::{ModeChangeBy, RunFacts, Sample, SitlReport, StopReason, Tally};
use super::traffic::{ReportEffects, Traffic, TrafficError};
use super::wire::{self, Outbox, Sender};
use super::{AUTOPILOT_COMPONENT_ID, AUTOPILOT_SYSTEM_ID, SitlError, SitlOptions};
use crate::config::Autopilot as Flavour;
use crate::geo::LocalFrame;
use crate::link::dialect::{COMMAND_ACK_DATA, MISSION_ITEM_REACHED_DATA, MavCmd, MavResult};
use crate::link::{Link, MavMessage, Received, SharedTlog};
use crate::tlog::{TlogWriter, unix_time_us};

/// Frames handled in one wait before the deadline is looked at again, so a
/// flood cannot stop the clock.
const MAX_FRAMES_PER_WAIT: usize = 256;

/// Heartbeats while the clock is held for mission downloads, wall time.
const HOLD_HEARTBEAT_PERIOD: Duration = Duration::from_millis(200);

/// A setpoint or command waiting for its simulated time.
pub(super) struct Pending {
    pub effective_ms: u64,
    pub arrival: u64,
    pub item: PendingItem,
}

pub(super) enum PendingItem {
    Setpoint(Setpoint),
    Command(Command),
}

/// What ended a wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Woke {
    Deadline,
    Condition,
    Shutdown,
}

/// What a wait is for, besides its deadline.
#[derive(Debug, Clone, Copy)]
enum Until {
    Deadline,
    Tick(u64),
    Daemon,
    Downloads(u64),
}

pub(super) struct Engine {
    pub flavour: Flavour,
    pub frame: LocalFrame,
    pub out: Outbox,
    pub clock: SimClock,
    pub lockstep: Lockstep,
    pub autopilot: Autopilot,
    pub own_mission: MissionServer,
    pub traffic: Traffic,
    /// The wind on the own aircraft (the traffic builds its own from the
    /// same spec and seed: the same air mass).
    wind: super::wind::WindField,
    pub queue: Vec<Pending>,
    pub arrivals: u64,
    /// Simulated time of the latest telemetry sent.
    pub sent: Option<u64>,
    pub tally: Tally,
    /// Scheduled outages and reboot.
    pub outages: Schedule,
    /// The uplink's faults, once the flight has started.
    up: Option<LinkModel>,
    faults_on: bool,
    /// Uplink messages held back by the link: (due, order, frame).
    inbox_held: Vec<(u64, u64, Received)>,
    inbox_order: u64,
    /// Extra delay of the uplink copy being handled, ms (reordering).
    pub incoming_extra_ms: u64,
    /// Keep-alive setpoints received over a lossy link, counted at the next
    /// control boundary after their stamp.
    keepalives_held: Vec<Setpoint>,
    /// The latest own position sent, repeated while the clock is held.
    last_position: Option<MavMessage>,
    position_repeats: u64,
    pacer: Pacer,
    /// The ground station's script, in time order (ms), and how far it has run.
    ground_station: Vec<(u64, GroundStationCommand)>,
    ground_station_next: usize,
    ground_station_sent: u64,
    tlog: Option<SharedTlog>,
    tlog_path: Option<std::path::PathBuf>,
    options: SitlOptions,
    duration_ms: u64,
    tail_ms: Option<u64>,
}

impl Engine {
    pub async fn new(options: SitlOptions) -> Result<Self, SitlError> {
        // Checked before the link opens: a bad option must not bind a port.
        let timing = options.check()?;
        let link = Link::open(
            &options.connect_url,
            super::Sitl::link_options(options.signing.clone()),
        )
        .await?;
        Self::build(options, timing, link)
    }

    /// The engine on a link already open (an in-process one, see
    /// [`Link::memory_pair`]); `options.connect_url` is then only a label.
    pub fn on_link(options: SitlOptions, link: Link) -> Result<Self, SitlError> {
        let timing = options.check()?;
        Self::build(options, timing, link)
    }

    fn build(options: SitlOptions, timing: super::Timing, link: Link) -> Result<Self, SitlError> {
        let encounter = &options.encounter;
        let frame = encounter.local_frame()?;
        let start = encounter.ownship.start_state();
        let mut wind = super::wind::WindField::new(options.wind, options.seed, TICK_MS);
        let mut autopilot = Autopilot::new(
            options.autopilot,
            encounter.ownship.limits(),
            start,
            encounter.ownship.mission_targets(),
            timing.control_period_ms,
            options.px4_offboard_loss_mode,
            options.loop_mission,
        )?;
        autopilot.trim_for_wind(wind.at(0));
        let own_mission = MissionServer::for_targets(
            options.autopilot,
            &frame,
            &start,
            &encounter.ownship.mission,
        )?;
        let epoch_us = unix_time_us();
        let effects = ReportEffects {
            loss: options.adsb_loss,
            noise_m: options.adsb_noise_m,
            latency_ms: timing.adsb_latency_ms,
        };
        let traffic = Traffic::new(
            encounter,
            frame,
            options.autopilot,
            AUTOPILOT_SYSTEM_ID,
            timing.control_period_ms,
            options.seed,
            epoch_us,
            effects,
            &options.traffic_faults,
            options.traffic_generator.as_ref(),
            options.traffic_model,
            options.wind,
        )
        .map_err(|e| match e {
            TrafficError::Route(id, source) => SitlError::Route { id, source },
            TrafficError::Geo(e) => SitlError::Geo(e),
            TrafficError::UnknownIntruder(id) => SitlError::Option {
                name: "traffic_faults.intruder",
                reason: format!("the encounter has no intruder {id:?}"),
            },
        })?;

        let clock = SimClock::default();
        let tlog = match &options.tlog {
            Some(path) => {
                let shared: SharedTlog = Arc::new(Mutex::new(TlogWriter::create(path)?));
                let now = clock.handle();
                link.attach_tlog_with_clock(Arc::clone(&shared), move || {
                    epoch_us + now.load(std::sync::atomic::Ordering::Relaxed) * 1000
                });
                Some(shared)
            }
            None => None,
        };
        let out = Outbox::new(Arc::new(link), options.signing.as_ref())
            .with_faults(LinkModel::new(options.link, Direction::Down, options.seed));
        let up = LinkModel::new(options.link, Direction::Up, options.seed);
        let n = encounter.intruders.len();
        Ok(Self {
            flavour: options.autopilot,
            frame,
            out,
            clock,
            lockstep: Lockstep::new(
                timing.control_period_ms,
                timing.latency_ms,
                options.lockstep_grace,
            ),
            autopilot,
            own_mission,
            traffic,
            wind,
            queue: Vec::new(),
            arrivals: 0,
            sent: None,
            tally: Tally::new(n, options.record_trajectory),
            outages: Schedule::new(&options.outages, options.reboot_at_s),
            up,
            faults_on: false,
            inbox_held: Vec::new(),
            inbox_order: 0,
            incoming_extra_ms: 0,
            keepalives_held: Vec::new(),
            last_position: None,
            position_repeats: 0,
            pacer: Pacer::new(options.speedup),
            ground_station: options.ground_station.schedule(),
            ground_station_next: 0,
            ground_station_sent: 0,
            tlog,
            tlog_path: options.tlog.clone(),
            duration_ms: timing.duration_ms,
            tail_ms: timing.tail_ms,
            options,
        })
    }

    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.out.link().local_addr()
    }

    /// The own aircraft's start (home).
    pub fn options_start(&self) -> crate::model::State {
        self.options.encounter.ownship.start_state()
    }

    pub fn own(&self) -> Sender {
        (AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID)
    }

    pub async fn run<F: Future + Send>(mut self, shutdown: F) -> SitlReport {
        let mut stop: Pin<Box<dyn Future<Output = ()> + Send + '_>> = Box::pin(async move {
            shutdown.await;
        });
        let unpaced = !self.options.speedup.is_some_and(|k| k > 0.0);
        info!(
            scenario = %self.options.encounter.name,
            autopilot = %self.flavour,
            url = %self.options.connect_url,
            local = ?self.local_addr(),
            "sitl: starting"
        );
        let mut stopped_by = None;
        if let Some(limit) = self.options.wait_for_daemon
            && self.hold_for_daemon(limit, &mut stop).await == Woke::Shutdown
        {
            stopped_by = Some(StopReason::Shutdown);
        }
        // The link's faults start once the daemon has run its first step:
        // while the clock was held at 0 how many heartbeats went out was wall
        // time, and a daemon whose first position is lost starts stepping a
        // control period later than the lockstep holds it to.
        let mut faults_pending = self.up.is_some();
        if faults_pending && self.options.wait_for_daemon.is_none() {
            self.start_faults();
            faults_pending = false;
        }
        let mut t = 0;
        while stopped_by.is_none() {
            self.clock.set(t);
            self.out.flush_due(t).await;
            self.deliver_held(t).await;
            let own = self.autopilot.state();
            self.traffic.advance_to(t, &own, self.autopilot.speed());
            let events = self.autopilot.update(t);
            self.dispatch(t, events).await;
            self.record(t);
            self.telemetry(t).await;
            self.sent = Some(t);
            if let Some(why) = self.finished(t) {
                // The daemon's answer to this last telemetry belongs in the
                // log too: without it a replay of the log takes one step
                // more than the log shows the daemon taking.
                if let Some(boundary) = self.lockstep.waiting_for(t)
                    && !self.outages.free_running(t)
                    && self.wait_for_tick(boundary, &mut stop).await == Woke::Deadline
                {
                    self.lockstep.misses += 1;
                }
                stopped_by = Some(why);
                break;
            }
            // At the first instant the daemon's first step must be in by (a
            // simulated instant, whether or not its tick had to be waited for).
            let start_faults_now = faults_pending && self.lockstep.is_wait_point(t);
            if let Some(boundary) = self
                .lockstep
                .waiting_for(t)
                .filter(|_| !self.outages.free_running(t))
            {
                let woke = self.wait_for_tick(boundary, &mut stop).await;
                match woke {
                    Woke::Shutdown => break,
                    Woke::Condition => {}
                    Woke::Deadline => {
                        self.lockstep.misses += 1;
                        if self.lockstep.misses == 1 || self.lockstep.misses % 10 == 0 {
                            warn!(
                                boundary_s = boundary as f64 / 1000.0,
                                misses = self.lockstep.misses,
                                "sitl: no CAS_TICK from the daemon within the grace; going on"
                            );
                        }
                    }
                }
            }
            if start_faults_now {
                self.start_faults();
                faults_pending = false;
            }
            if self.faults_on && self.lockstep.is_wait_point(t) {
                self.note_keepalives(t - self.lockstep.latency_ms());
            }
            if self.wait(Instant::now(), Until::Deadline, &mut stop).await == Woke::Shutdown {
                break;
            }
            self.ground_station_acts(t).await;
            self.apply_due(t).await;
            let wind = self.wind.at(t);
            self.autopilot.integrate(t, TICK_MS as f64 / 1000.0, wind);
            t += TICK_MS;
            let deadline = self.pacer.deadline(t);
            if self.wait(deadline, Until::Deadline, &mut stop).await == Woke::Shutdown {
                break;
            }
            if unpaced {
                // As fast as possible must still let the daemon's tasks run
                // when both share a runtime.
                tokio::task::yield_now().await;
            }
        }
        drop(stop);
        self.finish(t, stopped_by.unwrap_or(StopReason::Shutdown))
    }

    /// Heartbeats at 1 Hz wall time with the clock at 0 until the daemon is
    /// heard or `limit` passes; over a lossy link, also until it has
    /// downloaded the own mission and every route intruder's.
    async fn hold_for_daemon(
        &mut self,
        limit: Duration,
        stop: &mut Pin<Box<dyn Future<Output = ()> + Send + '_>>,
    ) -> Woke {
        let until = Instant::now() + limit;
        info!(
            limit_s = limit.as_secs_f64(),
            "sitl: holding the clock until the daemon is heard"
        );
        while !self.lockstep.daemon_seen() && Instant::now() < until {
            let hb = self.own_heartbeat();
            let own = self.own();
            self.out.send(own, &hb).await;
            let next = (Instant::now() + Duration::from_secs(1)).min(until);
            if self.wait(next, Until::Daemon, stop).await == Woke::Shutdown {
                return Woke::Shutdown;
            }
        }
        if !self.lockstep.daemon_seen() {
            warn!("sitl: no daemon heard; free-running");
            return Woke::Deadline;
        }
        if self.up.is_some() {
            // Over a lossy link a download would run for seconds of simulated
            // time, its end depending on wall time: let it finish first, on
            // the clean link the hold still has.
            let missions = 1 + self
                .traffic
                .intruders
                .iter()
                .filter(|i| i.server.is_some())
                .count();
            let mut beat = Instant::now();
            while self.tally.mission_downloads < missions as u64 && Instant::now() < until {
                if Instant::now() >= beat {
                    let mut batch = self.traffic.heartbeats();
                    batch.push((self.own(), self.own_heartbeat()));
                    self.out.send_all(batch).await;
                    beat = Instant::now() + HOLD_HEARTBEAT_PERIOD;
                }
                let next = beat.min(until);
                if self
                    .wait(next, Until::Downloads(missions as u64), stop)
                    .await
                    == Woke::Shutdown
                {
                    return Woke::Shutdown;
                }
            }
            if self.tally.mission_downloads < missions as u64 {
                warn!(
                    downloads = self.tally.mission_downloads,
                    missions, "sitl: the daemon has not downloaded every mission; starting anyway"
                );
            }
        }
        Woke::Deadline
    }

    fn start_faults(&mut self) {
        self.faults_on = self.up.is_some();
        self.out.start_faults();
        if self.faults_on {
            // A keep-alive counts one control step late (see
            // `note_keepalives`): a setpoint steers until then.
            let period = self.lockstep.control_period_ms();
            self.autopilot.set_freshness(2 * period);
        }
    }

    /// True while the link's faults apply.
    pub fn faults_on(&self) -> bool {
        self.faults_on
    }

    /// Holds a keep-alive setpoint until its stamp's control step is over.
    pub fn hold_keepalive(&mut self, sp: Setpoint) {
        self.keepalives_held.push(sp);
    }

    /// At the boundary `T`'s wait point every keep-alive stamped before `T`
    /// has arrived (the daemon sent it before `T`'s `CAS_TICK`): they count
    /// now, the same whichever wall time each arrived at.
    fn note_keepalives(&mut self, boundary: u64) {
        let now = take_due(
            &mut self.keepalives_held,
            |sp| sp.stamp_ms < boundary,
            |sp| (sp.effective_ms, sp.stamp_ms),
        );
        for sp in now {
            self.autopilot.note_keepalive(sp);
        }
    }

    /// Waits for the `CAS_TICK` of `boundary`, at most the grace. Over a
    /// lossy link the held instant's position is repeated meanwhile, so a
    /// lost position or tick costs a repeat, not the grace.
    async fn wait_for_tick(
        &mut self,
        boundary: u64,
        stop: &mut Pin<Box<dyn Future<Output = ()> + Send + '_>>,
    ) -> Woke {
        let grace = Instant::now() + self.lockstep.grace();
        if !self.faults_on {
            return self.wait(grace, Until::Tick(boundary), stop).await;
        }
        loop {
            let slice = (Instant::now() + POSITION_REPEAT_PERIOD).min(grace);
            match self.wait(slice, Until::Tick(boundary), stop).await {
                Woke::Deadline if Instant::now() < grace => {
                    if let Some(m) = self.last_position.clone() {
                        self.position_repeats += 1;
                        let own = self.own();
                        self.out.repeat(own, &m).await;
                    }
                }
                woke => return woke,
            }
        }
    }

    /// Takes in a received frame, through the lossy uplink if there is one:
    /// each copy that arrives is handled now (`CAS_TICK` always; setpoints and
    /// commands with their hold-back added to when they take effect) or held
    /// until the clock has passed its arrival by the latency.
    async fn receive(&mut self, frame: Received) {
        if self.outages.link_down(self.sent.unwrap_or(0)) {
            return;
        }
        let Some(up) = self.up.as_mut().filter(|_| self.faults_on) else {
            return self.on_frame(frame).await;
        };
        let now = self.sent.unwrap_or(0);
        let from = (
            u8::try_from(frame.header.system_id).unwrap_or(u8::MAX),
            frame.header.component_id,
        );
        let latency = up.latency_ms();
        let copies = up.fate(from, &frame.message, now);
        let stamped = is_stamped(&frame.message);
        for extra in copies {
            if stamped {
                // Their latency is in the lockstep's: they act at stamp + L'.
                self.incoming_extra_ms = extra;
                self.on_frame(frame.clone()).await;
                self.incoming_extra_ms = 0;
            } else if latency + extra == 0 || is_cas_tick(&frame.message) {
                self.on_frame(frame.clone()).await;
            } else {
                self.inbox_order += 1;
                self.inbox_held
                    .push((now + latency + extra, self.inbox_order, frame.clone()));
            }
        }
    }

    /// Handles the uplink messages the link held back until `t`.
    async fn deliver_held(&mut self, t: u64) {
        let due = take_due(&mut self.inbox_held, |h| h.0 <= t, |h| (h.0, h.1));
        for (_, _, frame) in due {
            self.on_frame(frame).await;
        }
    }

    /// Receives and handles frames until `deadline`, or until the condition
    /// holds, or shutdown.
    async fn wait(
        &mut self,
        deadline: Instant,
        until: Until,
        stop: &mut Pin<Box<dyn Future<Output = ()> + Send + '_>>,
    ) -> Woke {
        let link = Arc::clone(self.out.link());
        let mut handled = 0;
        loop {
            let met = match until {
                Until::Deadline => false,
                Until::Tick(t) => self.lockstep.has_tick(t),
                Until::Daemon => self.lockstep.daemon_seen(),
                Until::Downloads(n) => self.tally.mission_downloads >= n,
            };
            if met {
                return Woke::Condition;
            }
            // A timer for an instant already past still waits for the next
            // timer tick (a millisecond): poll once instead.
            let expired = Instant::now() >= deadline;
            let received = tokio::select! {
                biased;
                _ = stop.as_mut() => return Woke::Shutdown,
                r = link.recv_frame() => r,
                _ = std::future::ready(()), if expired => return Woke::Deadline,
                _ = tokio::time::sleep_until(deadline), if !expired => return Woke::Deadline,
            };
            match received {
                Ok(frame) => {
                    self.receive(frame).await;
                    handled += 1;
                    if handled >= MAX_FRAMES_PER_WAIT && Instant::now() >= deadline {
                        return Woke::Deadline;
                    }
                }
                Err(e) if e.is_transient() => {
                    tracing::debug!(error = %e, "sitl: bad frame ignored");
                }
                Err(e) => {
                    warn!(error = %e, "sitl: link receive failed");
                    // A closed link answers at once: do not spin on it.
                    let pause = (Instant::now() + Duration::from_millis(50)).min(deadline);
                    tokio::select! {
                        biased;
                        _ = stop.as_mut() => return Woke::Shutdown,
                        _ = tokio::time::sleep_until(pause) => {}
                    }
                }
            }
        }
    }

    /// Queues a setpoint or command for its simulated time.
    pub fn enqueue(&mut self, effective_ms: u64, item: PendingItem) {
        self.arrivals += 1;
        self.queue.push(Pending {
            effective_ms,
            arrival: self.arrivals,
            item,
        });
    }

    /// Applies what is due at `t`: setpoints first (PX4 counts the stream
    /// of the same instant before a switch), then commands, each in stamp and
    /// arrival order.
    async fn apply_due(&mut self, t: u64) {
        let due = take_due(
            &mut self.queue,
            |p| p.effective_ms <= t,
            |p| {
                let is_command = matches!(p.item, PendingItem::Command(_));
                (is_command, p.effective_ms, p.arrival)
            },
        );
        let mut events = Vec::new();
        for p in due {
            match p.item {
                PendingItem::Setpoint(sp) => self.autopilot.apply_setpoint(sp),
                PendingItem::Command(c) => events.extend(self.autopilot.apply_command(t, c)),
            }
        }
        self.dispatch(t, events).await;
    }

    /// Sends and records what the autopilot did.
    async fn dispatch(&mut self, t: u64, events: Vec<Event>) {
        let own = self.own();
        for event in events {
            match event {
                Event::Ack { to, result } => {
                    self.send_ack(to.command, result, to.system, to.component)
                        .await;
                }
                Event::ModeChanged { mode, by } => {
                    self.tally
                        .mode_changed(t, mode, modes::mode_name(self.flavour, mode), by);
                }
                Event::ItemReached { seq } => {
                    info!(t_s = t as f64 / 1000.0, seq, "sitl: waypoint reached");
                    let m = MavMessage::MISSION_ITEM_REACHED(MISSION_ITEM_REACHED_DATA { seq });
                    self.out.send(own, &m).await;
                }
                Event::MissionCurrentChanged => {
                    let m = self.mission_current();
                    self.out.send(own, &m).await;
                }
                Event::MissionComplete => {
                    info!(t_s = t as f64 / 1000.0, "sitl: mission complete");
                    self.tally.completed(t);
                }
            }
        }
    }

    /// Whether frames from the ground station's identity are our own echo.
    pub fn has_ground_station(&self) -> bool {
        !self.ground_station.is_empty()
    }

    /// The ground station's commands due at `t`: each sent on the link, as
    /// a router forwards them, and queued to act at `t`.
    async fn ground_station_acts(&mut self, t: u64) {
        while let Some(&(at, command)) = self.ground_station.get(self.ground_station_next) {
            if at > t {
                break;
            }
            self.ground_station_next += 1;
            let Some((message, cmd)) = self.ground_station_message(t, command) else {
                warn!(
                    ?command,
                    "sitl: ground-station command not expressible; skipped"
                );
                continue;
            };
            info!(t_s = t as f64 / 1000.0, ?command, "sitl: ground station");
            self.ground_station_sent += 1;
            self.out.send(GROUND_STATION, &message).await;
            self.enqueue(t, PendingItem::Command(cmd));
        }
    }

    /// What the ground station sends for `command`, and what it does to the
    /// autopilot.
    fn ground_station_message(
        &self,
        t: u64,
        command: GroundStationCommand,
    ) -> Option<(MavMessage, Command)> {
        let own = self.own();
        let by = ModeChangeBy::GroundStation;
        let ack = |command| AckTo {
            command,
            system: GROUND_STATION.0,
            component: GROUND_STATION.1,
        };
        Some(match command {
            GroundStationCommand::SetMode(mode) => {
                let custom = modes::custom_mode(self.flavour, mode)?;
                (
                    wire::set_mode_command(self.flavour == Flavour::Px4, custom, own),
                    Command::SetMode {
                        custom,
                        ack: Some(ack(MavCmd::MAV_CMD_DO_SET_MODE)),
                        by,
                    },
                )
            }
            GroundStationCommand::FlyTo(target) => (
                wire::set_position_target_global(&self.frame, t, target, own)?,
                Command::PositionTarget { target },
            ),
            GroundStationCommand::Reposition(target) => (
                wire::reposition_command(&self.frame, target, own)?,
                Command::Reposition {
                    target,
                    change_mode: true,
                    ack: ack(MavCmd::MAV_CMD_DO_REPOSITION),
                    by,
                },
            ),
        })
    }

    pub async fn send_ack(
        &mut self,
        command: crate::link::dialect::MavCmd,
        result: MavResult,
        system: u8,
        component: u8,
    ) {
        let m = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: system,
            target_component: component,
        });
        let own = self.own();
        self.out.send(own, &m).await;
    }

    pub fn own_heartbeat(&self) -> MavMessage {
        let custom = modes::custom_mode(self.flavour, self.autopilot.mode()).unwrap_or(0);
        wire::heartbeat(
            modes::vehicle_type(self.flavour),
            modes::autopilot_type(self.flavour),
            custom,
        )
    }

    fn mission_current(&self) -> MavMessage {
        wire::mission_current(
            self.autopilot.active_seq(),
            self.options.encounter.ownship.mission.len(),
            self.autopilot.is_complete(),
            self.autopilot.mode() == FlightMode::Auto,
            self.own_mission.opaque_id(),
        )
    }

    /// Everything sent about instant `t`.
    async fn telemetry(&mut self, t: u64) {
        if self.outages.link_down(t) {
            return;
        }
        let own = self.own();
        let mut batch = self.traffic.reports(t);
        let s = self.autopilot.state();
        let t_boot = self.outages.vehicle_ms(t);
        if t % 1000 == 0 {
            batch.push((own, self.own_heartbeat()));
            batch.push((own, self.mission_current()));
            match self.autopilot.guided_target(t) {
                Some(GuidedTarget::Position(p)) => {
                    if let Some(m) = wire::position_target_global(&self.frame, t_boot, p) {
                        batch.push((own, m));
                    }
                }
                Some(GuidedTarget::Velocity {
                    course,
                    speed,
                    yaw_rate,
                }) => {
                    batch.push((
                        own,
                        wire::position_target_local(t_boot, course, speed, yaw_rate),
                    ));
                }
                None => {}
            }
        }
        let (roll, u) = (self.autopilot.roll(), self.autopilot.turn_rate());
        batch.push((own, wire::attitude(t_boot, &s, roll, u)));
        if self.outages.position_lost(t) {
            self.out.send_all(batch).await;
            return;
        }
        let v = self.autopilot.ground_velocity();
        if let Some(m) = wire::global_position_moving(&self.frame, t_boot, &s, v) {
            self.last_position = Some(m.clone());
            batch.push((own, m));
        }
        self.out.send_all(batch).await;
    }

    fn record(&mut self, t: u64) {
        let rho = self.rho_m();
        let own = self.autopilot.state();
        let (traffic, autopilot) = (&self.traffic, &self.autopilot);
        self.tally.sample(
            t,
            &own,
            traffic.serials().zip(traffic.states()),
            rho,
            || Sample {
                t_s: t as f64 / 1000.0,
                own,
                speed: autopilot.speed(),
                turn_rate: autopilot.turn_rate(),
                mode: autopilot.mode(),
                intruders: traffic.states().to_vec(),
                intruder_serials: traffic.serials().collect(),
            },
        );
    }

    fn rho_m(&self) -> f64 {
        self.options.encounter.rho_m
    }

    fn finished(&self, t: u64) -> Option<StopReason> {
        if let (Some(done), Some(tail)) = (self.tally.completed_at(), self.tail_ms)
            && t >= done + tail
        {
            return Some(StopReason::MissionComplete);
        }
        (t >= self.duration_ms).then_some(StopReason::Duration)
    }

    fn finish(mut self, t: u64, stopped_by: StopReason) -> SitlReport {
        if let Some(tlog) = self.out.link().detach_tlog().or(self.tlog.take()) {
            let result = tlog.lock().map_err(|_| ()).and_then(|mut w| {
                w.flush().map_err(|e| {
                    warn!(error = %e, "sitl: tlog could not be written out");
                })
            });
            if result.is_err() {
                warn!("sitl: the tlog may be incomplete");
            }
        }
        let stats = self.out.link().stats();
        info!(
            frames_out = stats.frames_out,
            frames_in = stats.frames_in,
            no_peer = self.out.no_peer,
            send_failures = self.out.failed,
            lockstep_misses = self.lockstep.misses,
            "sitl: finished"
        );
        let encounter = &self.options.encounter;
        let facts = RunFacts {
            scenario: encounter.name.clone(),
            seed: self.options.seed,
            speedup: self.options.speedup.filter(|k| *k > 0.0),
            autopilot: self.flavour,
            rho_m: encounter.rho_m,
            lockstep_misses: self.lockstep.misses,
            cas_ticks: self.lockstep.ticks,
            daemon_seen: self.lockstep.daemon_seen(),
            intruders: self.traffic.roster.clone(),
            generated: self.traffic.generated(),
            link: self.out.link_report().map(|down| LinkReport {
                faults: self.options.link,
                down,
                up: self.up.as_ref().map(|m| m.report).unwrap_or_default(),
                position_repeats: self.position_repeats,
            }),
            tlog: self.tlog_path,
            stopped_by,
            final_mode: (
                self.autopilot.mode(),
                modes::mode_name(self.flavour, self.autopilot.mode()).to_owned(),
            ),
            longest_guided_without_setpoints_ms: self.autopilot.longest_guided_silence_ms(t),
            ground_station_commands: self.ground_station_sent,
        };
        self.tally.into_report(t, facts)
    }
}

/// Messages stamped with the control step they belong to (or taken as of
/// the boundary they arrive in): queued for their simulated time.
#[allow(deprecated)] // SET_MODE, MISSION_SET_CURRENT: what ArduPilot takes
fn is_stamped(m: &MavMessage) -> bool {
    matches!(
        m,
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)
            | MavMessage::SET_POSITION_TARGET_GLOBAL_INT(_)
            | MavMessage::SET_MODE(_)
            | MavMessage::COMMAND_LONG(_)
            | MavMessage::COMMAND_INT(_)
            | MavMessage::MISSION_SET_CURRENT(_)
    )
}

pub(super) fn is_cas_tick(m: &MavMessage) -> bool {
    matches!(m, MavMessage::NAMED_VALUE_FLOAT(v) if v.name.to_str().is_ok_and(|n| n == crate::daemon::CAS_TICK))
}
