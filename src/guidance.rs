//! Guidance: when to take the aircraft from its mission, what to send while
//! holding it, when to give it back, and how every engagement ends.
//!
//! [`Guidance`] is a pure, synchronous state machine. Once per control step
//! [`Guidance::on_control_step`] gets the world [`Snapshot`], the step's
//! [`Decision`] (the MPC plan) and its conflict [`Assessment`] and returns
//! the messages to send; between steps [`Guidance::on_setpoint_tick`] keeps
//! the setpoint stream alive on the vehicle clock. Every autopilot heartbeat
//! goes to [`Guidance::on_heartbeat`], every command a ground station sends
//! the autopilot to [`Guidance::on_foreign_command`]. Nothing here reads a
//! clock or touches a socket: the daemon decides *when* the stream has
//! failed and calls [`Guidance::failsafe`].
//!
//! ```text
//!            conflict, autopilot in an engage_from mode, armed, enabled
//!  Monitoring ─────────────────────────────────► Engaging ──(heartbeat shows GUIDED)──► Engaged
//!      ▲  ▲                                          │                                     │
//!      │  └──(heartbeat shows the mode we left)─ HandingBack ◄── clear for clear_steps ────┘
//!      │                                                  conflict again: Engaging
//!      ├── anyone else changed the mode, or sent the autopilot a target: stand down
//!      │     (latched: no new engagement until that conflict has cleared)
//!      └── Failsafe ◄── the stream cannot go on (link, position, reboot, solver,
//!            shutdown, restart): on_failure mode, asked until the heartbeat
//!            shows the autopilot out of GUIDED / OFFBOARD
//! ```
//!
//! Authority, which the pilot keeps:
//! - Control is taken only from the modes of `guidance.engage_from` (default
//!   the mission mode), of an armed aircraft, for a predicted conflict, while
//!   `CAS_ENABLE` is 1. Never from GUIDED / OFFBOARD: that is a ground
//!   station's target, not ours to fly over.
//! - Guidance knows which modes it asked for. While it holds control, a mode
//!   it did not ask for (the pilot's AUTO, a failsafe's RTL, PX4's offboard
//!   loss action) means someone else decided: it stands down at once, stops
//!   streaming, says so (`STATUSTEXT` WARNING) and does not engage again until
//!   that conflict has cleared (a step without conflict). A command from
//!   another station to the autopilot (a position target, a reposition, a
//!   mode change) does the same, since the mode may not change.
//! - `COLLISION` goes out for each threat every step, in every phase.
//! - Engaging sends the guided mode (ArduPilot: GUIDED at once, before the
//!   first setpoint; PX4: OFFBOARD only after setpoints have streamed for
//!   [`PX4_PRESTREAM_MS`], as PX4 requires) and streams from the first step.
//!   Mode changes are repeated while the heartbeat does not show them: at the
//!   next step after a refusing `COMMAND_ACK`, or [`MODE_CONFIRM_TIMEOUT_MS`]
//!   after the request.
//! - Handing back returns to the mode control was taken from; for the mission
//!   mode it first sends `MAV_CMD_DO_SET_MISSION_CURRENT` at the resume item
//!   (the one we flew to, unless a ground station moved the mission while we
//!   held control: then the autopilot's own item stands). It keeps streaming
//!   until the heartbeat shows the mode.
//! - Guidance never arms, disarms, takes off or writes autopilot parameters.
//!
//! A defined end to every engagement: [`Guidance::failsafe`] stops the
//! stream and asks for `guidance.on_failure` (resume the mission, loiter,
//! RTL, land), again at every [`Guidance::failsafe_retry`], until a heartbeat
//! shows any mode but the guided one. After an autopilot reboot or our own
//! restart while holding control ([`Guidance::recover`]), the first
//! heartbeat decides: still in GUIDED / OFFBOARD means the failsafe.
//!
//! Every setpoint comes from the plan of the step it belongs to: speed and
//! heading interpolated at the setpoint's own time (`heading = sigma_k + (t -
//! t_k) u_k` within step `k`), yaw rate the plan's turn rate, every value
//! clamped to the own limits. A plan with a non-finite number is replaced by
//! the safe hold (straight on at the current speed within the limits) and
//! logged. Timing (vehicle ms): setpoints are stamped with the vehicle time
//! they are for; the first of a step with the step's time. `STATUSTEXT`s are
//! rate-limited per kind ([`STATUS_TEXT_INTERVAL_MS`]).
//!
//! Limitations: the engagement test uses the nominal path of the active
//! mission; an aircraft flying something else (a GCS's GUIDED target, RTL)
//! is not protected, only warned about (`COLLISION`). A ground station's
//! commands are seen only where the link carries them to us (a MAVLink
//! router forwards them; a direct radio to the autopilot does not), so
//! without a router a GCS's guided target in the guided mode goes unseen
//! until the mode changes. ArduPlane is flown by heading and airspeed
//! commands once per step (see [`flavour`]), not by setpoints.

pub mod conflict;
pub mod flavour;
mod stream;

use tracing::{error, info, warn};

use crate::config::{Autopilot, Config, FailureAction, Policy};
use crate::control::Decision;
use crate::link::MavMessage;
use crate::link::dialect::{COMMAND_ACK_DATA, MavCmd, MavResult, MavSeverity, STATUSTEXT_DATA};
use crate::model::Limits;
use crate::mpc::Plan;
use crate::world::{AutopilotStatus, Snapshot};

pub use conflict::{Assessment, ThreatAssessment, assess, nominal_path};
pub use flavour::{FlightMode, SETPOINT_TYPE_MASK, Target};

/// PX4 leaves OFFBOARD alone unless setpoints have streamed this long, ms.
pub const PX4_PRESTREAM_MS: u64 = 500;
/// A mode change not shown by the heartbeat within this time is asked again, ms.
pub const MODE_CONFIRM_TIMEOUT_MS: u64 = 3_000;
/// ArduPlane heading commands aim this far ahead on the plan, in steps.
pub const PLANE_LOOKAHEAD_STEPS: f64 = 1.0;
/// The same kind of `STATUSTEXT` goes out at most once in this long, vehicle ms.
pub const STATUS_TEXT_INTERVAL_MS: u64 = 5_000;

/// What guidance needs from the configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct GuidanceSettings {
    /// The autopilot we command.
    pub target: Target,
    /// The own limits every setpoint is clamped to.
    pub limits: Limits,
    /// Control period `t_e`, s.
    pub dt: f64,
    /// MPC horizon, steps.
    pub horizon: usize,
    /// `rho`, m.
    pub rho_m: f64,
    /// Conflict threshold beyond `rho`, m.
    pub conflict_margin_m: f64,
    /// Clear steps before handing back.
    pub clear_steps: usize,
    /// Setpoint period on the vehicle clock, ms.
    pub setpoint_period_ms: u64,
    /// The modes control may be taken from, by name (`guidance.engage_from`).
    pub engage_from: Vec<String>,
    /// Where the aircraft goes when we cannot go on.
    pub on_failure: FailureAction,
    /// When control is taken (`guidance.policy`).
    pub policy: Policy,
    /// `CAS_ENABLE` at start.
    pub enabled: bool,
}

impl GuidanceSettings {
    /// The settings of `config`.
    pub fn from_config(config: &Config) -> Self {
        Self {
            target: Target {
                system: config.link.autopilot_system_id,
                component: config.link.autopilot_component_id,
            },
            limits: config.ownship.limits(),
            dt: config.controller.sample_time_s,
            horizon: config.controller.horizon,
            rho_m: config.controller.rho_m,
            conflict_margin_m: config.guidance.conflict_margin_m,
            clear_steps: config.guidance.clear_steps,
            setpoint_period_ms: ((1000.0 / config.guidance.setpoint_rate_hz).floor() as u64).max(1),
            engage_from: config.guidance.engage_from.clone(),
            on_failure: config.guidance.on_failure,
            policy: config.guidance.policy,
            enabled: config.guidance.enabled,
        }
    }

    /// `rho + conflict_margin`, m.
    pub fn conflict_threshold_m(&self) -> f64 {
        self.rho_m + self.conflict_margin_m
    }

    /// The nominal path and conflict assessment of `snapshot` against the
    /// scenario sets of its observations.
    pub fn assess(&self, snapshot: &Snapshot, sets: &[crate::tree::ScenarioSet]) -> Assessment {
        let nominal = nominal_path(
            snapshot.own,
            snapshot.own_speed,
            &snapshot.route,
            &self.limits,
            self.dt,
            self.horizon,
        );
        assess(&nominal, sets, self.conflict_threshold_m(), self.dt)
    }

    /// Whether always-on guidance wants control at `snapshot`: while there
    /// is a mission to fly and its last waypoint is not yet reached (then
    /// the autopilot finishes the mission, as the paper's run ends there).
    pub fn always_on_at(&self, snapshot: &Snapshot) -> bool {
        self.policy == Policy::AlwaysOn
            && match snapshot.route.as_slice() {
                [] => false,
                [last] => snapshot.own.distance_to(last) > crate::world::ARRIVAL_RADIUS_M,
                _ => true,
            }
    }

    /// True when `custom_mode` is one control may be taken from.
    pub fn may_engage_from(&self, flavour: Autopilot, custom_mode: u32) -> bool {
        flavour::mode_of(flavour, custom_mode) != FlightMode::Guided
            && self
                .engage_from
                .iter()
                .any(|n| flavour::mode_by_name(flavour, n) == Some(custom_mode))
    }
}

/// Where guidance stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// The autopilot flies its mission; we watch.
    Monitoring,
    /// We stream and have asked (or are about to ask) for the guided mode.
    Engaging,
    /// The autopilot follows our setpoints.
    Engaged,
    /// We asked for the mode we took control from and stream until it shows.
    HandingBack,
    /// We could not go on: we asked for `on_failure` and wait for the
    /// heartbeat to show the autopilot out of the guided mode. Nothing streams.
    Failsafe,
}

/// Something worth a line in the log and the report.
#[derive(Debug, Clone, PartialEq)]
pub enum GuidanceEvent {
    /// Took control at this vehicle time, ms, for these threats.
    Engaged {
        /// Vehicle ms.
        at_ms: u64,
        /// Threat count.
        threats: usize,
    },
    /// Gave control back (mission resume sent).
    HandedBack {
        /// Vehicle ms.
        at_ms: u64,
    },
    /// Stopped holding control because someone else took it.
    StoodDown {
        /// Vehicle ms.
        at_ms: u64,
        /// What was seen: the mode, or who sent what.
        mode: String,
    },
    /// Handed the aircraft to the failsafe.
    Failsafe {
        /// Vehicle ms.
        at_ms: u64,
        /// Why.
        reason: String,
    },
}

/// Counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GuidanceCounters {
    /// Setpoints (or plane heading/speed pairs) produced.
    pub setpoints: u64,
    /// `COLLISION` reports produced.
    pub collision_reports: u64,
    /// Mode commands produced.
    pub mode_commands: u64,
    /// Mode changes refused or not confirmed in time.
    pub mode_refusals: u64,
    /// Plans replaced by the safe hold for a non-finite number.
    pub non_finite_plans: u64,
    /// Plans with an input outside the own limits (clamped).
    pub clamped_plans: u64,
    /// Stand-downs: someone else changed the mode or commanded the autopilot.
    pub stand_downs: u64,
    /// Failsafes entered.
    pub failsafes: u64,
    /// Engagements ended by handing back (clear of conflict, or disabled).
    pub hand_backs: u64,
    /// Failsafes that ended with the heartbeat showing the autopilot out of
    /// the guided mode.
    pub failsafes_confirmed: u64,
    /// `STATUSTEXT`s produced.
    pub status_texts: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct ModeRequest {
    mode: FlightMode,
    sent_ms: u64,
    refused: bool,
}

/// What the failsafe asks for.
#[derive(Debug, Clone, PartialEq)]
struct FailsafeState {
    reason: String,
    since_ms: u64,
}

/// Kinds of `STATUSTEXT`, each rate-limited on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TextKind {
    Engage,
    StandDown,
    HandBack,
    Failsafe,
    Enable,
}

/// The engagement state machine: see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct Guidance {
    settings: GuidanceSettings,
    phase: Phase,
    flavour: Autopilot,
    plan: Option<(Plan, u64)>,
    streaming_since: Option<u64>,
    last_setpoint_ms: Option<u64>,
    link_up: bool,
    clear_count: usize,
    request: Option<ModeRequest>,
    blocked_reason: Option<String>,
    events: Vec<GuidanceEvent>,
    counters: GuidanceCounters,
    enabled: bool,
    /// Stood down: no engagement until a step without conflict.
    latched: bool,
    /// The `custom_mode` control was taken from (handed back to).
    taken_from: Option<u32>,
    /// The autopilot's own mission item when control was taken: if it
    /// changes while we hold control, a ground station moved the mission.
    seq_at_engage: Option<u16>,
    failsafe: Option<FailsafeState>,
    /// Rebooted autopilot or restarted daemon while holding control: the next
    /// heartbeat decides (why, for the log).
    recovering: Option<String>,
    last_text: Vec<(TextKind, u64)>,
    /// Vehicle time of the newest autopilot status looked at: a step's
    /// snapshot, taken before its solve, may hold an older one than a
    /// heartbeat seen meanwhile, and must not undo what that one showed.
    status_seen_ms: Option<u64>,
}

impl Guidance {
    /// Guidance for `settings`, watching.
    pub fn new(settings: GuidanceSettings) -> Self {
        Self {
            enabled: settings.enabled,
            settings,
            phase: Phase::Monitoring,
            flavour: Autopilot::default(),
            plan: None,
            streaming_since: None,
            last_setpoint_ms: None,
            link_up: true,
            clear_count: 0,
            request: None,
            blocked_reason: None,
            events: Vec::new(),
            counters: GuidanceCounters::default(),
            latched: false,
            taken_from: None,
            seq_at_engage: None,
            failsafe: None,
            recovering: None,
            last_text: Vec::new(),
            status_seen_ms: None,
        }
    }

    /// The settings.
    pub fn settings(&self) -> &GuidanceSettings {
        &self.settings
    }

    /// Where guidance stands.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// True while we hold (or are taking, or giving back) control, the
    /// failsafe included: the aircraft may be in the guided mode because of us.
    pub fn holds_control(&self) -> bool {
        self.phase != Phase::Monitoring || self.recovering.is_some()
    }

    /// True while a setpoint stream is owed to the autopilot.
    pub fn owes_setpoints(&self) -> bool {
        matches!(
            self.phase,
            Phase::Engaging | Phase::Engaged | Phase::HandingBack
        )
    }

    /// True while setpoints go out.
    pub fn is_streaming(&self) -> bool {
        self.streaming_since.is_some() && self.link_up
    }

    /// False when `CAS_ENABLE` is 0.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Counters.
    pub fn counters(&self) -> GuidanceCounters {
        self.counters
    }

    /// The events since the last call.
    pub fn take_events(&mut self) -> Vec<GuidanceEvent> {
        std::mem::take(&mut self.events)
    }

    /// The plan being flown, with the vehicle time of its first state.
    pub fn plan(&self) -> Option<(&Plan, u64)> {
        self.plan.as_ref().map(|(p, t)| (p, *t))
    }

    /// The autopilot rebooted (its clock went back): forget the plan and the
    /// stream; if we held control, the next heartbeat decides whether the
    /// aircraft is left in the guided mode ([`Guidance::recover`]).
    pub fn reset(&mut self) {
        let held = self.holds_control();
        let settings = self.settings.clone();
        let counters = self.counters;
        let enabled = self.enabled;
        let last_text = std::mem::take(&mut self.last_text);
        *self = Self::new(settings);
        self.counters = counters;
        self.enabled = enabled;
        self.last_text = last_text;
        if held {
            warn!(
                "guidance: the autopilot rebooted while we held control; the next heartbeat decides"
            );
            self.recover("the autopilot rebooted while we held control");
        }
    }

    /// We held control when we last ran (a restart after a crash) or the
    /// autopilot rebooted under us: the next heartbeat that shows the guided
    /// mode gets the failsafe; any other mode means nothing is left to do.
    pub fn recover(&mut self, why: &str) {
        self.recovering = Some(why.to_owned());
    }

    /// The link to the autopilot is gone: stop streaming (nothing would
    /// arrive), keep the rest.
    pub fn on_link_lost(&mut self) {
        self.link_up = false;
    }

    /// The link is back; the next step looks at the mode again.
    pub fn on_link_restored(&mut self) {
        self.link_up = true;
    }

    /// `CAS_ENABLE` changed. Disabled while holding control: hand back at
    /// once (`resume_seq`: the active item, for the mission resume).
    pub fn set_enabled(
        &mut self,
        enabled: bool,
        flavour: Autopilot,
        at: MissionPoint,
        t_ms: u64,
    ) -> Vec<MavMessage> {
        let resume_seq = self.resume_seq_for(at);
        let mut out = Vec::new();
        if enabled == self.enabled {
            return out;
        }
        self.enabled = enabled;
        self.flavour = flavour;
        if enabled {
            info!("guidance: enabled (CAS_ENABLE = 1)");
            self.status(
                TextKind::Enable,
                MavSeverity::MAV_SEVERITY_NOTICE,
                "CAS enabled",
                t_ms,
                &mut out,
            );
            return out;
        }
        warn!("guidance: disabled (CAS_ENABLE = 0): no engagement until it is enabled again");
        self.status(
            TextKind::Enable,
            MavSeverity::MAV_SEVERITY_WARNING,
            "CAS disabled",
            t_ms,
            &mut out,
        );
        if matches!(self.phase, Phase::Engaging | Phase::Engaged) {
            info!("guidance: disabled while in control: handing back");
            self.events.push(GuidanceEvent::HandedBack { at_ms: t_ms });
            self.counters.hand_backs += 1;
            self.phase = Phase::HandingBack;
            self.request = None;
            self.send_hand_back(resume_seq, t_ms, &mut out);
        }
        out
    }

    /// One control step at vehicle time `t_ms`: returns mode commands first,
    /// then the step's first setpoint, then `COLLISION` reports, then any
    /// `STATUSTEXT`.
    pub fn on_control_step(
        &mut self,
        snapshot: &Snapshot,
        decision: Option<&Decision>,
        assessment: &Assessment,
        t_ms: u64,
    ) -> Vec<MavMessage> {
        self.flavour = snapshot.flavour;
        // The plan starts at the state it was computed from, which may be a
        // little after the step's boundary `t_ms` it is stamped with.
        let start = snapshot.time_ms;
        if let Some(d) = decision {
            self.plan = Some((self.sanitize(&d.plan, snapshot), start));
        } else if self.owes_setpoints() && self.plan.is_none() {
            self.plan = Some((self.hold(snapshot), start));
        }
        let mut out = Vec::new();
        // The paper's controller flies every step: while there is a mission
        // to fly, always-on guidance treats each step as one to hold.
        let conflict = assessment.conflict() || self.settings.always_on_at(snapshot);
        if !conflict && self.latched {
            info!("guidance: the conflict we stood down from has cleared");
            self.latched = false;
        }
        if let Some(status) = snapshot.autopilot
            && self
                .status_seen_ms
                .is_none_or(|seen| status.heard_ms >= seen)
        {
            self.check_authority(&status, t_ms, &mut out);
        }
        match self.phase {
            Phase::Monitoring => {
                if conflict {
                    self.try_engage(snapshot, assessment, t_ms, &mut out);
                } else {
                    self.blocked_reason = None;
                }
            }
            Phase::Failsafe => {}
            _ => self.while_holding(snapshot, assessment, conflict, t_ms, &mut out),
        }
        // Mode commands, then the setpoint, then advisories: `STATUSTEXT`s
        // go last so that nothing waits behind words for people.
        let (texts, mut out): (Vec<_>, Vec<_>) = out
            .into_iter()
            .partition(|m| matches!(m, MavMessage::STATUSTEXT(_)));
        if self.is_streaming() {
            out.extend(self.plan_messages(t_ms));
        }
        out.extend(self.collisions(snapshot, assessment));
        out.extend(texts);
        out
    }

    /// A heartbeat of the autopilot (the world's confirmed status): a mode we
    /// did not ask for stands us down, the mode we asked for ends a
    /// hand-back or a failsafe, and after a reboot or restart it decides
    /// whether the failsafe is owed.
    pub fn on_heartbeat(
        &mut self,
        status: &AutopilotStatus,
        flavour: Autopilot,
        at: MissionPoint,
        t_ms: u64,
    ) -> Vec<MavMessage> {
        self.flavour = flavour;
        let mut out = Vec::new();
        let resume_seq = self.resume_seq_for(at);
        if let Some(why) = self.recovering.take() {
            let mode = flavour::mode_of(self.flavour, status.custom_mode);
            let name = flavour::mode_name(self.flavour, mode);
            if mode == FlightMode::Guided && self.phase == Phase::Monitoring {
                warn!(
                    "guidance: {why}, and the autopilot is in {name}: handing it to the failsafe"
                );
                self.enter_failsafe(&why, resume_seq, t_ms, &mut out);
            } else if self.phase == Phase::Monitoring {
                info!("guidance: {why}; the autopilot is in {name}, nothing to hand back");
            }
            return out;
        }
        self.check_authority(status, t_ms, &mut out);
        out
    }

    fn check_authority(&mut self, status: &AutopilotStatus, t_ms: u64, out: &mut Vec<MavMessage>) {
        self.status_seen_ms = Some(
            self.status_seen_ms
                .map_or(status.heard_ms, |s| s.max(status.heard_ms)),
        );
        let mode = flavour::mode_of(self.flavour, status.custom_mode);
        let name = flavour::mode_name(self.flavour, mode);
        match self.phase {
            Phase::Monitoring => {}
            Phase::Failsafe => {
                if mode != FlightMode::Guided {
                    info!("guidance: the autopilot is in {name}: failsafe complete");
                    self.counters.failsafes_confirmed += 1;
                    self.stop();
                }
            }
            Phase::HandingBack => {
                if Some(status.custom_mode) == self.taken_from {
                    info!("guidance: the autopilot flies {name} again: handed back");
                    self.stop();
                } else if mode != FlightMode::Guided {
                    self.stand_down(&format!("the autopilot switched to {name}"), t_ms, out);
                }
            }
            Phase::Engaging => {
                let still_where_taken = Some(status.custom_mode) == self.taken_from;
                if mode == FlightMode::Guided {
                    if self.request.is_some_and(|r| r.mode == FlightMode::Guided) {
                        info!("guidance: the autopilot is in {name}: avoiding");
                    }
                    self.phase = Phase::Engaged;
                    self.request = None;
                } else if !still_where_taken {
                    self.stand_down(&format!("the autopilot switched to {name}"), t_ms, out);
                }
            }
            Phase::Engaged => {
                if mode != FlightMode::Guided {
                    self.stand_down(&format!("the autopilot switched to {name}"), t_ms, out);
                }
            }
        }
    }

    /// Another station (`from`: system, component) sent the autopilot
    /// `what` (a position target, a reposition, a mode change): it has taken
    /// the aircraft, even where the mode stays the guided one.
    pub fn on_foreign_command(&mut self, what: &str, from: (u8, u8), t_ms: u64) -> Vec<MavMessage> {
        let mut out = Vec::new();
        if matches!(
            self.phase,
            Phase::Engaging | Phase::Engaged | Phase::HandingBack | Phase::Failsafe
        ) {
            self.stand_down(
                &format!("{}/{} sent the autopilot {what}", from.0, from.1),
                t_ms,
                &mut out,
            );
        }
        out
    }

    fn stand_down(&mut self, why: &str, t_ms: u64, out: &mut Vec<MavMessage>) {
        warn!("guidance: {why} while we held control: standing down until this conflict clears");
        self.events.push(GuidanceEvent::StoodDown {
            at_ms: t_ms,
            mode: why.to_owned(),
        });
        self.counters.stand_downs += 1;
        let text = format!("CAS stood down: {why}");
        self.status(
            TextKind::StandDown,
            MavSeverity::MAV_SEVERITY_WARNING,
            &text,
            t_ms,
            out,
        );
        self.stop();
        self.latched = true;
    }

    /// We cannot keep streaming valid setpoints (`reason`): stop, and ask
    /// for `guidance.on_failure`. Nothing when we do not hold control.
    pub fn failsafe(
        &mut self,
        reason: &str,
        flavour: Autopilot,
        at: MissionPoint,
        t_ms: u64,
    ) -> Vec<MavMessage> {
        self.flavour = flavour;
        let resume_seq = self.resume_seq_for(at);
        let mut out = Vec::new();
        if self.owes_setpoints() {
            self.enter_failsafe(reason, resume_seq, t_ms, &mut out);
        }
        out
    }

    fn enter_failsafe(
        &mut self,
        reason: &str,
        resume_seq: Option<u16>,
        t_ms: u64,
        out: &mut Vec<MavMessage>,
    ) {
        let action = self.settings.on_failure;
        error!("guidance: {reason}: handing the aircraft to the failsafe ({action})");
        self.events.push(GuidanceEvent::Failsafe {
            at_ms: t_ms,
            reason: reason.to_owned(),
        });
        self.counters.failsafes += 1;
        self.phase = Phase::Failsafe;
        self.streaming_since = None;
        self.last_setpoint_ms = None;
        self.request = None;
        self.failsafe = Some(FailsafeState {
            reason: reason.to_owned(),
            since_ms: t_ms,
        });
        self.send_failsafe(resume_seq, t_ms, out);
        let text = format!("CAS failsafe {action}: {reason}");
        self.status(
            TextKind::Failsafe,
            MavSeverity::MAV_SEVERITY_CRITICAL,
            &text,
            t_ms,
            out,
        );
    }

    /// The failsafe's mode command again (the daemon calls this while the
    /// heartbeat still shows the guided mode).
    pub fn failsafe_retry(&mut self, at: MissionPoint, t_ms: u64) -> Vec<MavMessage> {
        let resume_seq = self.resume_seq_for(at);
        let mut out = Vec::new();
        if self.phase == Phase::Failsafe {
            self.send_failsafe(resume_seq, t_ms, &mut out);
        }
        out
    }

    /// Why the failsafe was entered, while it is on.
    pub fn failsafe_reason(&self) -> Option<&str> {
        self.failsafe
            .as_ref()
            .filter(|_| self.phase == Phase::Failsafe)
            .map(|f| f.reason.as_str())
    }

    fn send_failsafe(&mut self, resume_seq: Option<u16>, t_ms: u64, out: &mut Vec<MavMessage>) {
        let action = self.settings.on_failure;
        let Some(custom) = flavour::failsafe_mode(self.flavour, action) else {
            // Refused by the configuration check; a flavour detected from the
            // heartbeat may differ from the configured one: hold instead.
            if let Some(m) = flavour::failsafe_mode(self.flavour, FailureAction::Loiter) {
                self.request_mode(flavour::mode_of(self.flavour, m), t_ms, out);
            }
            return;
        };
        let mode = flavour::mode_of(self.flavour, custom);
        if mode == FlightMode::Mission
            && let Some(seq) = resume_seq
        {
            out.push(flavour::set_mission_current(seq, self.settings.target));
        }
        self.request_mode(mode, t_ms, out);
    }

    fn try_engage(
        &mut self,
        snapshot: &Snapshot,
        assessment: &Assessment,
        t_ms: u64,
        out: &mut Vec<MavMessage>,
    ) {
        let status = snapshot.autopilot;
        let armed = status.is_some_and(|a| a.armed);
        let blocked = if !self.enabled {
            Some("disabled (CAS_ENABLE = 0)".to_owned())
        } else if self.latched {
            Some("we stood down from this conflict; waiting for it to clear".to_owned())
        } else if !self.link_up {
            Some("the link is down".to_owned())
        } else if self.recovering.is_some() {
            Some("waiting for a heartbeat after a restart".to_owned())
        } else if status.is_none() {
            Some("no heartbeat from the autopilot yet".to_owned())
        } else if !armed {
            Some("the autopilot is disarmed".to_owned())
        } else if let Some(s) = status
            && !self.settings.may_engage_from(self.flavour, s.custom_mode)
        {
            let m = flavour::mode_name(self.flavour, flavour::mode_of(self.flavour, s.custom_mode));
            Some(format!(
                "the autopilot is in {m}, not a mode of guidance.engage_from ({})",
                self.settings.engage_from.join(", ")
            ))
        } else if snapshot.route.is_empty() {
            Some("there is no mission to resume".to_owned())
        } else if self.plan.is_none() {
            Some("there is no plan".to_owned())
        } else {
            None
        };
        if let Some(reason) = blocked {
            if self.blocked_reason.as_deref() != Some(reason.as_str()) {
                warn!("guidance: conflict, but not taking control: {reason}");
                self.blocked_reason = Some(reason);
            }
            return;
        }
        self.blocked_reason = None;
        let threats = assessment.conflicts().count();
        let closest = assessment
            .conflicts()
            .map(|t| t.min_distance_m)
            .fold(f64::INFINITY, f64::min);
        let soonest = assessment
            .conflicts()
            .map(|t| t.time_s)
            .fold(f64::INFINITY, f64::min);
        info!(
            "guidance: conflict with {threats} intruder(s) (closest {closest:.0} m in {soonest:.0} s): taking control at {t_ms} ms"
        );
        self.events.push(GuidanceEvent::Engaged {
            at_ms: t_ms,
            threats,
        });
        self.phase = Phase::Engaging;
        self.clear_count = 0;
        self.streaming_since = Some(t_ms);
        self.last_setpoint_ms = None;
        self.request = None;
        self.taken_from = status.map(|s| s.custom_mode);
        self.seq_at_engage = snapshot.reported_seq;
        if self.flavour != Autopilot::Px4 {
            self.request_mode(FlightMode::Guided, t_ms, out);
        }
        let text =
            format!("CAS avoiding {threats} intruder(s), closest {closest:.0} m in {soonest:.0} s");
        self.status(
            TextKind::Engage,
            MavSeverity::MAV_SEVERITY_WARNING,
            &text,
            t_ms,
            out,
        );
    }

    /// `conflict`: the step's, as [`Guidance::on_control_step`] judged it
    /// (always, under the always-on policy while the mission goes on).
    fn while_holding(
        &mut self,
        snapshot: &Snapshot,
        assessment: &Assessment,
        conflict: bool,
        t_ms: u64,
        out: &mut Vec<MavMessage>,
    ) {
        if conflict {
            self.clear_count = 0;
        } else {
            self.clear_count += 1;
        }
        let resume = self.resume_seq_for(MissionPoint::of(snapshot));
        match self.phase {
            Phase::HandingBack if conflict && self.enabled => {
                info!("guidance: conflict again while handing back: keeping control");
                self.events.push(GuidanceEvent::Engaged {
                    at_ms: t_ms,
                    threats: assessment.conflicts().count(),
                });
                // Our hand-back command may already have taken effect
                // though no heartbeat shows it yet: ask for the guided mode
                // again and wait for it, so that the mode we handed back to
                // (ours, not a pilot's) showing next is no stand-down.
                self.phase = Phase::Engaging;
                self.request = None;
                self.request_mode(FlightMode::Guided, t_ms, out);
                return;
            }
            Phase::HandingBack => {
                self.retry_if_due(resume, t_ms, out);
                return;
            }
            _ => {}
        }
        // Engaging or Engaged.
        if self.clear_count >= self.settings.clear_steps {
            self.hand_back(resume, t_ms, out);
            return;
        }
        if self.phase == Phase::Engaging {
            let prestreamed = self
                .streaming_since
                .is_some_and(|s| t_ms.saturating_sub(s) >= PX4_PRESTREAM_MS)
                && self.last_setpoint_ms.is_some();
            if self.request.is_none() && (self.flavour != Autopilot::Px4 || prestreamed) {
                self.request_mode(FlightMode::Guided, t_ms, out);
            } else {
                self.retry_if_due(resume, t_ms, out);
            }
        }
    }

    /// Where the mission resumes: the item we flew to, unless the autopilot's
    /// own item changed while we held control (a ground station moved the
    /// mission: its choice wins, so nothing is sent and the autopilot keeps it).
    fn resume_seq_for(&self, at: MissionPoint) -> Option<u16> {
        if at.reported_seq.is_some() && at.reported_seq != self.seq_at_engage {
            return None;
        }
        at.active_seq
    }

    fn hand_back(&mut self, resume_seq: Option<u16>, t_ms: u64, out: &mut Vec<MavMessage>) {
        info!(
            "guidance: clear of conflict for {} steps: handing back{}",
            self.clear_count,
            resume_seq.map_or_else(String::new, |s| format!(" to the mission at item {s}"))
        );
        self.events.push(GuidanceEvent::HandedBack { at_ms: t_ms });
        self.counters.hand_backs += 1;
        self.phase = Phase::HandingBack;
        self.request = None;
        self.send_hand_back(resume_seq, t_ms, out);
        self.status(
            TextKind::HandBack,
            MavSeverity::MAV_SEVERITY_INFO,
            "CAS clear of conflict: handing back",
            t_ms,
            out,
        );
    }

    /// The mode we took control from again; for the mission mode, at the
    /// resume item first.
    fn send_hand_back(&mut self, resume_seq: Option<u16>, t_ms: u64, out: &mut Vec<MavMessage>) {
        let mode = self
            .taken_from
            .map_or(FlightMode::Mission, |m| flavour::mode_of(self.flavour, m));
        if mode == FlightMode::Mission
            && let Some(seq) = resume_seq
        {
            out.push(flavour::set_mission_current(seq, self.settings.target));
        }
        self.request_mode(mode, t_ms, out);
    }

    /// Shutdown: if we hold control, hand the aircraft to `on_failure`
    /// (resume the mission by default) at once: the messages to send.
    pub fn hand_back_now(&mut self, snapshot: &Snapshot, t_ms: u64) -> Vec<MavMessage> {
        let mut out = Vec::new();
        self.flavour = snapshot.flavour;
        let resume = self.resume_seq_for(MissionPoint::of(snapshot));
        if self.owes_setpoints() {
            self.enter_failsafe("the daemon is shutting down", resume, t_ms, &mut out);
        } else if self.phase == Phase::Failsafe {
            self.send_failsafe(resume, t_ms, &mut out);
        }
        out
    }

    fn stop(&mut self) {
        self.phase = Phase::Monitoring;
        self.streaming_since = None;
        self.last_setpoint_ms = None;
        self.request = None;
        self.clear_count = 0;
        self.taken_from = None;
        self.seq_at_engage = None;
        self.failsafe = None;
    }

    fn request_mode(&mut self, mode: FlightMode, t_ms: u64, out: &mut Vec<MavMessage>) {
        if let Some(m) = flavour::set_mode(self.flavour, mode, self.settings.target) {
            out.push(m);
            self.counters.mode_commands += 1;
            self.request = Some(ModeRequest {
                mode,
                sent_ms: t_ms,
                refused: false,
            });
        }
    }

    fn retry_if_due(&mut self, resume_seq: Option<u16>, t_ms: u64, out: &mut Vec<MavMessage>) {
        let Some(req) = self.request else { return };
        let late = t_ms.saturating_sub(req.sent_ms) >= MODE_CONFIRM_TIMEOUT_MS;
        if !(req.refused || late) {
            return;
        }
        let name = flavour::mode_name(self.flavour, req.mode);
        if late && !req.refused {
            self.counters.mode_refusals += 1;
            error!(
                "guidance: the autopilot has not shown {name} {} ms after we asked; asking again",
                t_ms.saturating_sub(req.sent_ms)
            );
        }
        if self.phase == Phase::HandingBack {
            self.send_hand_back(resume_seq, t_ms, out);
        } else {
            self.request_mode(req.mode, t_ms, out);
        }
    }

    /// A `STATUSTEXT` for the ground station, at most once per
    /// [`STATUS_TEXT_INTERVAL_MS`] per kind.
    fn status(
        &mut self,
        kind: TextKind,
        severity: MavSeverity,
        text: &str,
        t_ms: u64,
        out: &mut Vec<MavMessage>,
    ) {
        let due = self
            .last_text
            .iter()
            .find(|(k, _)| *k == kind)
            .is_none_or(|(_, at)| t_ms >= at + STATUS_TEXT_INTERVAL_MS || t_ms < *at);
        if !due {
            return;
        }
        self.last_text.retain(|(k, _)| *k != kind);
        self.last_text.push((kind, t_ms));
        self.counters.status_texts += 1;
        out.push(status_text(severity, text));
    }

    /// A `COMMAND_ACK` from the autopilot.
    pub fn on_command_ack(&mut self, ack: &COMMAND_ACK_DATA) {
        let Some(req) = &mut self.request else { return };
        match (ack.command, ack.result) {
            (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED)
            | (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_IN_PROGRESS) => {}
            (MavCmd::MAV_CMD_DO_SET_MODE, result) => {
                self.counters.mode_refusals += 1;
                req.refused = true;
                error!(
                    "guidance: the autopilot refused the change to {} ({result:?}); asking again at the next step (setpoints keep streaming)",
                    flavour::mode_name(self.flavour, req.mode)
                );
            }
            (MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT, r) if r != MavResult::MAV_RESULT_ACCEPTED => {
                warn!(
                    "guidance: the autopilot refused to set the mission item ({r:?}); the mission resumes where the autopilot left it"
                );
            }
            _ => {}
        }
    }
}

/// Where the mission stands: the item we would resume at, and the autopilot's
/// own report of it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MissionPoint {
    /// The active item, with the progress we tracked while in control.
    pub active_seq: Option<u16>,
    /// The autopilot's last `MISSION_CURRENT`.
    pub reported_seq: Option<u16>,
}

impl MissionPoint {
    /// The mission point of `snapshot`.
    pub fn of(snapshot: &Snapshot) -> Self {
        Self {
            active_seq: snapshot.active_seq,
            reported_seq: snapshot.reported_seq,
        }
    }
}

/// A `STATUSTEXT` of at most 50 characters (longer text is cut: one chunk).
pub fn status_text(severity: MavSeverity, text: &str) -> MavMessage {
    let mut cut = text.to_owned();
    if cut.len() > 50 {
        let mut end = 50;
        while !cut.is_char_boundary(end) {
            end -= 1;
        }
        cut.truncate(end);
    }
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: cut.as_str().into(),
        id: 0,
        chunk_seq: 0,
    })
}
