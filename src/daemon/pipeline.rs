//! The daemon's logic without its I/O: world model, mission downloads,
//! control-step scheduling and guidance, driven by received messages.
//!
//! [`Pipeline::on_message`] takes one received message and returns what to
//! send and, when the message is the own position that crosses a control
//! boundary, a [`StepRequest`]. The caller runs [`run_step`] (prediction,
//! scenario trees, MPC and the conflict assessment: CPU-bound, so the daemon
//! runs it on a blocking thread) and gives the result back to
//! [`Pipeline::on_step_result`], which returns the step's messages ending
//! with `CAS_TICK`. A replay of a log can drive the same pipeline and call
//! `run_step` inline.
//!
//! Clocking (the contract's lockstep): a step runs at every vehicle-clock
//! boundary `T = k t_e`, triggered by the first own `GLOBAL_POSITION_INT`
//! with `time_boot_ms >= T`, and uses that position. Setpoints between steps
//! are due every setpoint period of vehicle time, checked on every message
//! that advances the vehicle clock; while a step is being solved they wait,
//! and go out after it from the new plan, so that no setpoint of step `T`'s
//! interval ever carries the previous plan. Mission-protocol timeouts run on
//! the vehicle clock too.
//!
//! Units: vehicle milliseconds for every time here.

use tracing::{info, warn};

use crate::config::{Autopilot, Config};
use crate::control::{ControlError, Controller, Decision};
use crate::guidance::{Assessment, Guidance, GuidanceEvent, GuidanceSettings, MissionPoint};
use crate::link::dialect::{MavAutopilot, NAMED_VALUE_FLOAT_DATA};
use crate::link::mission::{MissionClient, MissionListener, MissionSettings};
use crate::link::{MavHeader, MavMessage};
use crate::model::State;
use crate::world::{Snapshot, TrafficMissions, World, WorldSettings};

use super::params::{ParamServer, ParamValues, is_param_message};
use super::report::{DaemonReport, Engagement, MissionReport, Samples, StatusCounts};
use super::shadow::ShadowWatch;

/// Name of the `NAMED_VALUE_FLOAT` that ends every control step.
pub const CAS_TICK: &str = "CAS_TICK";

/// A control step to run.
#[derive(Debug, Clone)]
pub struct StepRequest {
    /// The boundary `T`, vehicle ms.
    pub t_ms: u64,
    /// What the step sees.
    pub snapshot: Snapshot,
    /// Predict and assess (there is traffic, or we hold control).
    pub solve: bool,
    /// Plan whatever the assessment says: we hold control, or the policy
    /// is always on.
    pub plan_needed: bool,
    /// Plan for a conflict: guidance is enabled (`CAS_ENABLE`), so a
    /// conflict may engage.
    pub may_engage: bool,
    /// The previous step solved too: its plan is a good warm start.
    pub warm: bool,
    /// Clock generation: a result from before a clock reset is dropped.
    pub generation: u64,
}

/// The controller `config` calls for. The pipeline holds none: its owner
/// runs the steps (the daemon on a blocking thread, a replay inline) and
/// builds one here, again after a failure.
pub fn controller_for(config: &Config) -> Result<Controller, ControlError> {
    Controller::new(
        &config.controller,
        config.ownship.limits(),
        config.controller.variant,
    )
}

/// What a step computed.
#[derive(Debug, Clone)]
pub struct StepResult {
    /// The MPC's decision, when it ran.
    pub decision: Option<Decision>,
    /// The conflict assessment.
    pub assessment: Assessment,
}

/// What one received message produced.
#[derive(Debug, Default)]
pub struct Incoming {
    /// Messages to send now, in order.
    pub send: Vec<MavMessage>,
    /// A control step to run.
    pub step: Option<StepRequest>,
    /// The message was the autopilot's heartbeat.
    pub autopilot_heartbeat: bool,
    /// The message was an own position.
    pub own_position: bool,
    /// The vehicle clock went backwards: reset the controller.
    pub clock_reset: bool,
}

/// One control step's work: prediction, trees, MPC, conflict assessment.
pub fn run_step(
    controller: &mut Controller,
    request: &StepRequest,
    settings: &GuidanceSettings,
) -> StepResult {
    let snapshot = &request.snapshot;
    if !request.solve {
        return StepResult {
            decision: None,
            assessment: Assessment::clear(),
        };
    }
    let target = snapshot.target().unwrap_or_else(|| {
        // No mission: aim straight on, far enough that the horizon never
        // reaches it, so the MPC still predicts and reports the traffic.
        let reach = settings.limits.speed_max * settings.dt * settings.horizon as f64 * 2.0;
        let p = snapshot.own.position() + snapshot.own.direction() * reach;
        State::new(p.x, p.y, snapshot.own.heading)
    });
    let fallbacks = controller.predict_counting(&snapshot.observations);
    let assessment = settings.assess(snapshot, controller.scenario_sets());
    // A step without a conflict, while nobody needs a plan, does not solve:
    // the predictions alone tell guidance there is nothing to do.
    if !(request.plan_needed || (request.may_engage && assessment.conflict())) {
        return StepResult {
            decision: None,
            assessment,
        };
    }
    if !request.warm {
        // The last plan is from before a pause in solving: a stale warm
        // start is worse than none.
        controller.reset();
    }
    let decision = controller.plan(snapshot.own, target, &snapshot.observations, fallbacks);
    StepResult {
        decision: Some(decision),
        assessment,
    }
}

/// Control-step boundaries on the vehicle clock.
#[derive(Debug, Clone)]
struct Schedule {
    period_ms: u64,
    next: Option<u64>,
}

impl Schedule {
    fn due(&mut self, t: u64) -> Option<u64> {
        let p = self.period_ms;
        let next = *self.next.get_or_insert(t.div_ceil(p) * p);
        if t < next {
            return None;
        }
        let boundary = t / p * p;
        self.next = Some(boundary + p);
        Some(boundary)
    }
}

/// The daemon's logic: see the [module documentation](self).
#[derive(Debug)]
pub struct Pipeline {
    world: World,
    guidance: Guidance,
    own_mission: MissionClient,
    own_listener: MissionListener,
    overheard_missions: u64,
    own_mission_started: bool,
    traffic_missions: TrafficMissions,
    schedule: Schedule,
    in_flight: Option<u64>,
    deferred_tick: Option<u64>,
    solved_last_step: bool,
    generation: u64,
    // The record.
    control_steps: u64,
    solves: u64,
    overruns: u64,
    engagements: Vec<Engagement>,
    solve_ms: Samples,
    statuses: StatusCounts,
    prediction_fallbacks: u64,
    shadow: ShadowWatch,
    last_step_ms: u64,
    /// Steps in a row whose computation failed (no plan at all).
    failed_steps: u32,
    /// That many failed steps while we hold control call for the failsafe.
    failsafe_after_steps: u32,
    /// The parameter protocol of our component.
    params: ParamServer,
}

impl Pipeline {
    /// A pipeline for `config` (validated by the caller).
    pub fn new(config: &Config) -> Self {
        let mission_settings = MissionSettings::from_config(&config.link);
        let period_ms = ((config.controller.sample_time_s * 1000.0).round() as u64).max(1);
        let mut own_mission = MissionClient::new(
            config.link.autopilot_system_id,
            config.link.autopilot_component_id,
            mission_settings,
        );
        own_mission.set_home_item(config.link.autopilot != Autopilot::Px4);
        let mut own_listener = MissionListener::new(
            config.link.autopilot_system_id,
            config.link.autopilot_component_id,
            mission_settings,
        );
        own_listener.set_home_item(config.link.autopilot != Autopilot::Px4);
        Self {
            world: World::new(WorldSettings::from_config(config)),
            guidance: Guidance::new(GuidanceSettings::from_config(config)),
            own_mission,
            own_listener,
            overheard_missions: 0,
            own_mission_started: false,
            traffic_missions: TrafficMissions::from_config(config),
            schedule: Schedule {
                period_ms,
                next: None,
            },
            in_flight: None,
            deferred_tick: None,
            solved_last_step: false,
            generation: 0,
            control_steps: 0,
            solves: 0,
            overruns: 0,
            engagements: Vec::new(),
            solve_ms: Samples::default(),
            statuses: StatusCounts::default(),
            prediction_fallbacks: 0,
            shadow: ShadowWatch::default(),
            last_step_ms: 0,
            failed_steps: 0,
            failsafe_after_steps: ((config.guidance.failsafe_after_s
                / config.controller.sample_time_s)
                .ceil() as u32)
                .max(1),
            params: ParamServer::new(
                crate::link::Identity {
                    system_id: config.link.system_id,
                    component_id: config.link.component_id,
                },
                ParamValues::from_config(config, config.guidance.on_failure.index()),
            ),
        }
    }

    /// The parameters of our component.
    pub fn params(&self) -> &ParamServer {
        &self.params
    }

    /// The parameters, to restore a persisted `CAS_ENABLE`.
    pub fn params_mut(&mut self) -> &mut ParamServer {
        &mut self.params
    }

    /// The world model.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Guidance.
    pub fn guidance(&self) -> &Guidance {
        &self.guidance
    }

    /// True while we hold (or are taking) control.
    pub fn holds_control(&self) -> bool {
        self.guidance.holds_control()
    }

    /// True while a step is being solved.
    pub fn step_in_flight(&self) -> bool {
        self.in_flight.is_some()
    }

    /// Takes in one received message.
    pub fn on_message(&mut self, header: &MavHeader, message: &MavMessage) -> Incoming {
        self.on_message_from(header, message, None)
    }

    /// [`Pipeline::on_message`] for a message from the link endpoint `from`
    /// (checked against `traffic.sources`; `None` where none is known).
    pub fn on_message_from(
        &mut self,
        header: &MavHeader,
        message: &MavMessage,
        from: Option<std::net::SocketAddr>,
    ) -> Incoming {
        let mut out = Incoming::default();
        // ---- parameter protocol (params.rs) ----
        if is_param_message(message) {
            let p = self.params.on_message(header, message);
            out.send.extend(p.send);
            if let Some(enabled) = p.enable_changed {
                let sent = self.set_enabled(enabled);
                out.send.extend(sent);
            }
        }
        // ---- end parameter protocol ----
        let now = self.world.vehicle_time_ms().unwrap_or(0);
        let applied = self.world.apply_from(header, message, now, from);
        let now = self.world.vehicle_time_ms().unwrap_or(now);
        out.autopilot_heartbeat = applied.autopilot_heartbeat;
        out.own_position = applied.own_position.is_some();
        if applied.clock_reset {
            self.on_clock_reset(now, &mut out);
        }
        if applied.autopilot_heartbeat
            && let Some(status) = self.world.autopilot().copied()
        {
            let at = self.mission_point();
            let flavour = self.world.flavour();
            out.send
                .extend(self.guidance.on_heartbeat(&status, flavour, at, now));
            self.record_events();
        }
        if let Some(what) = self.foreign_command(header, message) {
            let from = (
                u8::try_from(header.system_id).unwrap_or(u8::MAX),
                header.component_id,
            );
            out.send
                .extend(self.guidance.on_foreign_command(&what, from, now));
            self.record_events();
        }
        if applied.autopilot_heartbeat && !self.own_mission_started {
            let home = self
                .world
                .autopilot()
                .map(|a| a.autopilot == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA)
                .unwrap_or(true);
            self.own_mission.set_home_item(home);
            self.own_listener.set_home_item(home);
            self.own_mission_started = true;
            out.send.extend(self.own_mission.start(now));
        }
        if let Some((system, component)) = applied.new_traffic_system {
            out.send.extend(
                self.traffic_missions
                    .add(&self.world, system, component, now),
            );
        }
        if is_mission_message(message) {
            self.missions_on_message(header, message, now, &mut out);
        }
        if let MavMessage::COMMAND_ACK(ack) = message {
            let me = self.world.settings().identity;
            let from_autopilot = header.system_id
                == u32::from(self.world.settings().autopilot_system_id)
                && header.component_id == self.world.settings().autopilot_component_id;
            let to_us = (ack.target_system == 0 || ack.target_system == me.system_id)
                && (ack.target_component == 0 || ack.target_component == me.component_id);
            if from_autopilot && to_us {
                self.guidance.on_command_ack(ack);
            }
        }
        if let Some(t) = applied.vehicle_time {
            out.send.extend(self.own_mission.on_timeout(t));
            out.send.extend(self.traffic_missions.on_timeout(t));
            // A time at or past the next boundary belongs to the step that
            // boundary starts, not to the plan flown now: it waits for it.
            let step_pending = self.schedule.next.is_some_and(|next| t >= next);
            if self.in_flight.is_some() || step_pending {
                self.deferred_tick = Some(t);
            } else if let Some(sp) = self.guidance.on_setpoint_tick(t) {
                out.send.push(sp);
            }
        }
        if let Some(t) = applied.own_position {
            self.traffic_missions.retain_followed(&self.world);
            if let Some(boundary) = self.schedule.due(t) {
                if self.in_flight.is_some() {
                    self.overruns += 1;
                    warn!(
                        "control: the step before {boundary} ms is still being solved; skipping this one"
                    );
                } else if let Some(snapshot) = self.world.snapshot(t) {
                    if let Some(icao) = self.shadow.observe(&snapshot) {
                        let hint = match self.world.settings().traffic.own_icao {
                            None => format!(
                                "if it is our own transponder, set traffic.own_icao = {icao:#08X}"
                            ),
                            Some(own) => format!(
                                "traffic.own_icao is {own:#08X}: if this is our own transponder, that is wrong"
                            ),
                        };
                        warn!(
                            "traffic: ICAO {icao:#08X} has flown with us (within {} m, same speed and course) for {} steps; {hint}",
                            super::shadow::SHADOW_DISTANCE_M,
                            super::shadow::SHADOW_STEPS
                        );
                    }
                    let holds = self.guidance.holds_control();
                    let solve = !snapshot.observations.is_empty() || holds;
                    let always = self.guidance.settings().always_on_at(&snapshot);
                    let may_engage = self.guidance.enabled();
                    self.in_flight = Some(boundary);
                    out.step = Some(StepRequest {
                        t_ms: boundary,
                        snapshot,
                        solve,
                        plan_needed: holds || (may_engage && always),
                        may_engage,
                        warm: self.solved_last_step,
                        generation: self.generation,
                    });
                }
            }
        }
        out
    }

    /// Where the own mission stands, for a hand-back or failsafe (without
    /// building a snapshot: this runs at every heartbeat).
    fn mission_point(&self) -> MissionPoint {
        MissionPoint {
            active_seq: self.world.active_seq(),
            reported_seq: self.world.reported_seq(),
        }
    }

    /// `Some(what)` when `message` is another station's command that takes
    /// the autopilot over: a position or attitude target, a guided waypoint,
    /// a reposition or a mode change, addressed to the autopilot, from
    /// anyone but us (a ground station through a router, a second companion).
    fn foreign_command(&self, header: &MavHeader, message: &MavMessage) -> Option<String> {
        use crate::link::dialect::MavCmd;
        use mavlink::Message as _;
        let settings = self.world.settings();
        let me = settings.identity;
        if header.system_id == u32::from(me.system_id) && header.component_id == me.component_id {
            return None;
        }
        let from_autopilot = header.system_id == u32::from(settings.autopilot_system_id)
            && header.component_id == settings.autopilot_component_id;
        if from_autopilot {
            return None;
        }
        let to_autopilot = message.target_system_id() == Some(settings.autopilot_system_id)
            && matches!(message.target_component_id(), Some(c) if c == 0 || c == settings.autopilot_component_id);
        if !to_autopilot {
            return None;
        }
        let command = |c: MavCmd| -> Option<String> {
            matches!(
                c,
                MavCmd::MAV_CMD_DO_SET_MODE
                    | MavCmd::MAV_CMD_DO_REPOSITION
                    | MavCmd::MAV_CMD_NAV_WAYPOINT
                    | MavCmd::MAV_CMD_NAV_LOITER_UNLIM
                    | MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH
                    | MavCmd::MAV_CMD_NAV_LAND
                    | MavCmd::MAV_CMD_DO_PAUSE_CONTINUE
                    | MavCmd::MAV_CMD_MISSION_START
                    | MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING
                    | MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED
                    | MavCmd::MAV_CMD_GUIDED_CHANGE_ALTITUDE
            )
            .then(|| format!("{c:?}"))
        };
        #[allow(deprecated)] // MISSION_ITEM and SET_MODE: still spoken by ground stations
        match message {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) => {
                Some("its own position target (SET_POSITION_TARGET_LOCAL_NED)".to_owned())
            }
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(_) => {
                Some("its own position target (SET_POSITION_TARGET_GLOBAL_INT)".to_owned())
            }
            MavMessage::SET_ATTITUDE_TARGET(_) => Some("an attitude target".to_owned()),
            MavMessage::SET_MODE(_) => Some("a mode change (SET_MODE)".to_owned()),
            // `current = 2`: ArduPilot's "guided mode waypoint" (fly to here).
            MavMessage::MISSION_ITEM_INT(m) if m.current == 2 => {
                Some("a guided waypoint (MISSION_ITEM_INT current = 2)".to_owned())
            }
            MavMessage::MISSION_ITEM(m) if m.current == 2 => {
                Some("a guided waypoint (MISSION_ITEM current = 2)".to_owned())
            }
            MavMessage::COMMAND_LONG(c) => command(c.command),
            MavMessage::COMMAND_INT(c) => command(c.command),
            _ => None,
        }
    }

    /// We cannot keep streaming valid setpoints (`reason`): hand the
    /// aircraft to `guidance.on_failure` if we hold control.
    pub fn failsafe(&mut self, reason: &str) -> Vec<MavMessage> {
        let t = self.world.vehicle_time_ms().unwrap_or(self.last_step_ms);
        let at = self.mission_point();
        let out = self.guidance.failsafe(reason, self.world.flavour(), at, t);
        self.record_events();
        out
    }

    /// The failsafe's mode command again, while it is on.
    pub fn failsafe_retry(&mut self) -> Vec<MavMessage> {
        let t = self.world.vehicle_time_ms().unwrap_or(self.last_step_ms);
        let at = self.mission_point();
        self.guidance.failsafe_retry(at, t)
    }

    /// `CAS_ENABLE` changed: disabling while in control hands back.
    pub fn set_enabled(&mut self, enabled: bool) -> Vec<MavMessage> {
        let t = self.world.vehicle_time_ms().unwrap_or(self.last_step_ms);
        let at = self.mission_point();
        let out = self
            .guidance
            .set_enabled(enabled, self.world.flavour(), at, t);
        self.record_events();
        out
    }

    /// We held control when we last ran: the first heartbeat decides
    /// whether the aircraft was left in the guided mode.
    pub fn recover(&mut self, why: &str) {
        self.guidance.recover(why);
    }

    fn on_clock_reset(&mut self, now: u64, out: &mut Incoming) {
        if self.guidance.holds_control() {
            self.close_engagement(self.last_step_ms);
        }
        self.guidance.reset();
        self.schedule.next = None;
        self.in_flight = None;
        self.deferred_tick = None;
        self.solved_last_step = false;
        self.generation += 1;
        self.own_mission.reset();
        out.send.extend(self.traffic_missions.on_clock_reset(now));
        self.world.set_tracking_progress(false);
        out.send.extend(self.own_mission.start(now));
        self.own_mission_started = true;
        out.clock_reset = true;
    }

    fn missions_on_message(
        &mut self,
        header: &MavHeader,
        message: &MavMessage,
        now: u64,
        out: &mut Incoming,
    ) {
        let own = self.own_mission.on_message(header, message, now);
        out.send.extend(own.send);
        if let Some(mission) = own.completed {
            self.world.set_own_mission(mission);
        }
        // A ground station downloading the mission: the vehicle's replies
        // are its mission too (in a replay, often the only copy in the log).
        if let Some(mission) = self.own_listener.on_message(header, message)
            && self
                .world
                .mission()
                .is_none_or(|held| !held.same_items(&mission))
        {
            info!(
                items = mission.items.len(),
                "mission: heard the autopilot send its mission to another station; using it"
            );
            self.overheard_missions += 1;
            self.world.set_own_mission(mission);
        }
        out.send.extend(self.traffic_missions.on_message(
            &mut self.world,
            header,
            message,
            None,
            now,
        ));
    }

    /// The result of the step asked for by `request`: the step's messages,
    /// ending with `CAS_TICK`. A result from before a clock reset gives
    /// nothing.
    pub fn on_step_result(
        &mut self,
        request: &StepRequest,
        result: &StepResult,
    ) -> Vec<MavMessage> {
        if request.generation != self.generation {
            return Vec::new();
        }
        self.in_flight = None;
        self.control_steps += 1;
        self.last_step_ms = request.t_ms;
        self.failed_steps = 0;
        self.solved_last_step = result.decision.is_some();
        if let Some(d) = &result.decision {
            self.solves += 1;
            self.solve_ms.push(d.report.wall_ms);
            self.statuses.add(d.report.status);
            self.prediction_fallbacks += d.prediction_fallbacks as u64;
        }
        let mut out = self.guidance.on_control_step(
            &request.snapshot,
            result.decision.as_ref(),
            &result.assessment,
            request.t_ms,
        );
        self.record_events();
        self.world
            .set_tracking_progress(self.guidance.holds_control());
        let value = match &result.decision {
            Some(d) if self.guidance.is_streaming() => d.report.min_separation_m.unwrap_or(-1.0),
            _ => -1.0,
        };
        out.push(cas_tick(request.t_ms, value));
        if let Some(t) = self.deferred_tick.take() {
            if t > request.t_ms {
                out.extend(self.guidance.on_setpoint_tick(t));
            }
        }
        out
    }

    /// The step at `t_ms` whose computation failed (the solver thread
    /// died): keep flying the previous plan, end the step.
    pub fn on_step_failed(&mut self, t_ms: u64, generation: u64) -> Vec<MavMessage> {
        if generation != self.generation {
            return Vec::new();
        }
        self.in_flight = None;
        self.control_steps += 1;
        self.failed_steps += 1;
        let mut out: Vec<MavMessage> = Vec::new();
        if self.guidance.owes_setpoints() && self.failed_steps >= self.failsafe_after_steps {
            let reason = format!("the solver found no plan for {} steps", self.failed_steps);
            out.extend(self.failsafe(&reason));
        }
        if self.guidance.is_streaming() {
            out.extend(self.guidance.setpoint(t_ms));
        }
        out.push(cas_tick(t_ms, -1.0));
        out
    }

    fn record_events(&mut self) {
        for event in self.guidance.take_events() {
            match event {
                GuidanceEvent::Engaged { at_ms, .. } => {
                    if self.engagements.last().is_none_or(|e| e.end_s.is_some()) {
                        self.engagements.push(Engagement {
                            start_s: at_ms as f64 / 1000.0,
                            end_s: None,
                        });
                    }
                }
                GuidanceEvent::HandedBack { at_ms }
                | GuidanceEvent::StoodDown { at_ms, .. }
                | GuidanceEvent::Failsafe { at_ms, .. } => {
                    self.close_engagement(at_ms);
                }
            }
        }
    }

    fn close_engagement(&mut self, at_ms: u64) {
        if let Some(e) = self.engagements.last_mut() {
            if e.end_s.is_none() {
                e.end_s = Some(at_ms as f64 / 1000.0);
            }
        }
    }

    /// The link to the autopilot is gone.
    pub fn on_link_lost(&mut self) {
        self.guidance.on_link_lost();
    }

    /// The link is back.
    pub fn on_link_restored(&mut self) {
        self.guidance.on_link_restored();
    }

    /// A setpoint at vehicle time `t_ms` when the vehicle clock has gone
    /// quiet but the stream must go on (none while a step is solved).
    pub fn keepalive(&mut self, t_ms: u64) -> Option<MavMessage> {
        let step_pending = self.schedule.next.is_some_and(|next| t_ms >= next);
        if self.in_flight.is_some() || step_pending {
            return None;
        }
        self.guidance.on_setpoint_tick(t_ms)
    }

    /// Shutdown: hand the aircraft to `guidance.on_failure` now if we hold control.
    pub fn hand_back(&mut self) -> Vec<MavMessage> {
        let t = self.world.vehicle_time_ms().unwrap_or(self.last_step_ms);
        let Some(snapshot) = self.world.snapshot(t) else {
            return Vec::new();
        };
        let out = self.guidance.hand_back_now(&snapshot, t);
        self.record_events();
        out
    }

    /// True once the autopilot shows a mode other than the guided one
    /// (after a hand-back or failsafe).
    pub fn autopilot_out_of_guided(&self) -> bool {
        let flavour = self.world.flavour();
        self.world.autopilot().is_some_and(|a| {
            crate::guidance::flavour::mode_of(flavour, a.custom_mode)
                != crate::guidance::FlightMode::Guided
        })
    }

    /// The engagements so far, as [`Pipeline::report`] lists them, without
    /// building the rest of the report.
    pub fn engagements(&self) -> &[Engagement] {
        &self.engagements
    }

    /// The record so far (latencies and link figures are the caller's).
    pub fn report(&self) -> DaemonReport {
        let rejected = self.world.rejected();
        DaemonReport {
            control_steps: self.control_steps,
            solves: self.solves,
            overruns: self.overruns,
            engagements: self.engagements.clone(),
            solve_ms: self.solve_ms.percentiles(),
            statuses: self.statuses,
            prediction_fallbacks: self.prediction_fallbacks,
            suspected_own_icao: self.shadow.suspects(),
            rejected,
            rejected_total: rejected.total(),
            tracks: self.world.traffic().len(),
            world: self.world.counters(),
            guidance: self.guidance.counters(),
            missions: MissionReport {
                own: self.own_mission.stats(),
                own_items: self.world.mission().map_or(0, |m| m.items.len()),
                overheard: self.overheard_missions,
                traffic_missions: self
                    .world
                    .systems()
                    .values()
                    .filter(|s| s.mission.is_some())
                    .count(),
            },
            vehicle_time_s: self.world.vehicle_time_ms().map(|t| t as f64 / 1000.0),
            ..DaemonReport::default()
        }
    }

    /// Logs the state at shutdown.
    pub fn log_summary(&self) {
        info!(
            "daemon: {} control steps, {} solves, {} engagements, {} tracks",
            self.control_steps,
            self.solves,
            self.engagements.len(),
            self.world.traffic().len()
        );
    }
}

fn is_mission_message(message: &MavMessage) -> bool {
    #[allow(deprecated)] // MISSION_ITEM: the legacy form is still spoken
    let mission = matches!(
        message,
        MavMessage::MISSION_COUNT(_)
            | MavMessage::MISSION_ITEM_INT(_)
            | MavMessage::MISSION_ITEM(_)
            | MavMessage::MISSION_ACK(_)
            | MavMessage::MISSION_CURRENT(_)
            | MavMessage::MISSION_ITEM_REACHED(_)
            | MavMessage::MISSION_CLEAR_ALL(_)
    );
    mission
}

/// The `NAMED_VALUE_FLOAT` that ends the step at `t_ms`.
pub fn cas_tick(t_ms: u64, value: f64) -> MavMessage {
    let value = if value.is_finite() {
        value as f32
    } else {
        -1.0
    };
    MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
        time_boot_ms: t_ms as u32,
        value,
        name: CAS_TICK.into(),
    })
}
