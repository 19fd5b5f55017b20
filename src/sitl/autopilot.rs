//! The own aircraft's simulated autopilot: physics, modes, the mission it
//! flies by itself, and what it does with setpoints and mode commands.
//!
//! Physics: the paper's unicycle ([`crate::model::step`]) at a
//! [`super::clock::TICK_MS`] tick, with a first-order response (time
//! constant [`RESPONSE_TIME_CONSTANT_S`]) of speed and turn rate to their
//! commands, both within the encounter's own limits. The own speed limits
//! are the controller's, not the airframe's: a multicopter (ArduCopter, and
//! PX4, which is simulated as one) can also stop and hover, braking and
//! accelerating at [`ARDUCOPTER_WPNAV_ACCEL_MPS2`] / [`PX4_MPC_ACC_HOR_MPS2`]
//! while it does. Local NED frame, SI units, headings clockwise from north.
//!
//! Modes ([`FlightMode`]):
//! - AUTO flies the mission at top speed, each leg a Dubins path from where
//!   the aircraft is to the active waypoint, planned again whenever the active
//!   waypoint changes or AUTO is entered. A waypoint is reached within
//!   [`crate::sim::ARRIVAL_RADIUS_M`]; after the last one it circles it.
//!   Waypoints are only reached in AUTO, as on ArduPilot and PX4: a daemon
//!   that flew the aircraft past one in GUIDED chooses where the mission
//!   resumes (`MAV_CMD_DO_SET_MISSION_CURRENT`).
//! - GUIDED / OFFBOARD on a multicopter follows the speed `hypot(vx, vy)` and
//!   yaw rate of the latest setpoint of a control step (a keep-alive setpoint
//!   between steps only keeps the stream alive, see [`Setpoint::keepalive`]).
//!   When no setpoint of any kind has taken effect for one control period,
//!   the aircraft holds course and speed, as ArduCopter holds its last
//!   velocity target. The autopilot never goes back to AUTO by itself:
//!   - ArduCopter: [`GUID_TIMEOUT_MS`] (`GUID_TIMEOUT`, default 3 s) after the
//!     last setpoint it stops and hovers where it stopped, still in GUIDED
//!     (`ModeGuided::velaccel_control_run` in ArduCopter's `mode_guided.cpp`
//!     zeroes the velocity target). Entered without a fresh setpoint, it
//!     stops at once (`ModeGuided::init` zeroes it too).
//!   - PX4 enters OFFBOARD only with [`PX4_OFFBOARD_MIN_SETPOINTS`] setpoints
//!     in the last second and [`COM_OF_LOSS_T_MS`] (`COM_OF_LOSS_T`, default
//!     1 s) after the last one takes the offboard-loss failsafe,
//!     `COM_OBL_RC_ACT` ([`COM_OBL_RC_ACT_DEFAULT`]: 0, Position mode, which
//!     with centred or absent sticks brakes and holds position; configurable,
//!     [`super::SitlOptions::px4_offboard_loss_mode`]).
//!   - A position target (`SET_POSITION_TARGET_GLOBAL_INT`, a ground
//!     station's "fly to here", or `MAV_CMD_DO_REPOSITION`) flies there at
//!     top speed, brakes and hovers there, with no timeout (ArduCopter's
//!     position controller has none). The latest command wins: a later
//!     setpoint of a control step replaces it, as on the real autopilot.
//! - GUIDED on ArduPlane, as `ArduPlane/mode_guided.cpp` has it: entering
//!   sets the guided point to where the aircraft is and it loiters about it
//!   (`ModeGuided::_enter`, `navigate` → `update_loiter`), as it does about a
//!   `MAV_CMD_DO_REPOSITION` point. `MAV_CMD_GUIDED_CHANGE_HEADING` sets
//!   `guided_state.target_heading_type` and the heading is then flown with no
//!   timeout until the mode changes (`Mode::enter` resets it), a reposition,
//!   or `HEADING_TYPE_DEFAULT` clears it, back to loitering about the guided
//!   point; `MAV_CMD_GUIDED_CHANGE_SPEED` latches the airspeed the same way.
//!   The only 3 s timeouts there (`guided_state.last_forced_rpy_ms`,
//!   `last_forced_throttle_ms`) are for external roll, pitch and throttle,
//!   which the simulator does not take; nor does ArduPlane take velocity
//!   setpoints. Loiters fly at top speed (the cruise speed AUTO flies).
//! - LOITER and PX4 POSCTL: a multicopter brakes and hovers where it was
//!   (PX4 Hold after `MAV_CMD_DO_REPOSITION` flies to the point first); a
//!   plane circles clockwise from where it was entered. RTL flies to the
//!   start and circles there (a real copter would land).
//! - With `loop_mission`, the last waypoint leads back to the first (as a
//!   `DO_JUMP` to the start would) and the mission never completes.
//!
//! Holding position is a stop and a hover, not a circle, because the
//! copter itself can stop: the own speed range is only what the controller
//! may command, and a circle at its lowest speed would wander 75 m from
//! where the daemon let go, where the real aircraft stays put.
//!
//! Every time here is simulated time in milliseconds; nothing reads a clock.

use std::collections::VecDeque;

use tracing::{debug, info, warn};

use super::guidance::{Orbit, PathFollower, hold_heading};
use super::modes::{self, FlightMode};
use super::report::ModeChangeBy;
use crate::config::Autopilot as Flavour;
use crate::dubins::{DubinsError, DubinsPath};
use crate::link::dialect::{MavCmd, MavResult};
use crate::model::{Input, Limits, Point, State, bearing};
use crate::sim::ARRIVAL_RADIUS_M;

/// Time constant of the speed and turn-rate response to their commands, s.
pub const RESPONSE_TIME_CONSTANT_S: f64 = 0.5;
/// ArduCopter `GUID_TIMEOUT` (default 3 s): this long after the last
/// setpoint GUIDED stops and hovers (it stays in GUIDED), ms.
pub const GUID_TIMEOUT_MS: u64 = 3_000;
/// PX4 `COM_OF_LOSS_T` (default 1 s): this long after the last setpoint
/// OFFBOARD is lost and `COM_OBL_RC_ACT` is taken, ms.
pub const COM_OF_LOSS_T_MS: u64 = 1_000;
/// PX4 `COM_OBL_RC_ACT` default, 0 = Position mode (POSCTL): a multicopter
/// without stick input brakes and holds position.
pub const COM_OBL_RC_ACT_DEFAULT: FlightMode = FlightMode::PositionHold;
/// PX4: setpoints needed within the last second before OFFBOARD is accepted.
pub const PX4_OFFBOARD_MIN_SETPOINTS: usize = 2;
/// ArduCopter `WPNAV_ACCEL` default (250 cm/s²): how hard it brakes to a
/// stop and accelerates away from a hover, m/s².
pub const ARDUCOPTER_WPNAV_ACCEL_MPS2: f64 = 2.5;
/// PX4 `MPC_ACC_HOR` default (3 m/s²): the same for PX4, m/s².
pub const PX4_MPC_ACC_HOR_MPS2: f64 = 3.0;
/// A position target is reached (and hovered over) within this distance, m.
const POSITION_TARGET_REACHED_M: f64 = 1.0;
/// Loiter circles have this many times the tightest radius at the loiter speed.
const LOITER_RADIUS_FACTOR: f64 = 1.25;
/// How many of the latest setpoint times are kept for PX4's OFFBOARD rule.
const RECENT_SETPOINTS_KEPT: usize = 64;

/// The mode PX4 takes for a `COM_OBL_RC_ACT` value, among those the
/// simulator has: 0 Position mode (POSCTL), 3 Return (RTL), 5 Hold (AUTO
/// LOITER), 4 Land (AUTO.LAND); `None` for 1 Altitude, 2 Manual /
/// Stabilized, 6 Terminate, 7 Disarm and anything else.
pub fn com_obl_rc_act(value: i32) -> Option<FlightMode> {
    match value {
        0 => Some(FlightMode::PositionHold),
        3 => Some(FlightMode::Rtl),
        4 => Some(FlightMode::Land),
        5 => Some(FlightMode::Loiter),
        _ => None,
    }
}

/// Where a command's acknowledgement goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AckTo {
    pub command: MavCmd,
    pub system: u8,
    pub component: u8,
}

/// A velocity / yaw-rate setpoint, already reduced to what the model flies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Setpoint {
    /// Vehicle time it belongs to, ms.
    pub stamp_ms: u64,
    /// When it takes effect (stamp + latency), ms.
    pub effective_ms: u64,
    /// Commanded speed, m/s (not yet clamped).
    pub speed: f64,
    /// Commanded turn rate, rad/s (not yet clamped).
    pub yaw_rate: f64,
    /// Only keeps the stream alive: a lockstepped daemon's setpoint between
    /// control boundaries. Its speed and turn rate are the step's (up to the
    /// f32 rounding of `vx`, `vy` at another heading), and when it is applied
    /// depends on wall time, so it must not change the flight.
    pub keepalive: bool,
}

/// A command other than a velocity setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Command {
    /// Change mode to a `custom_mode` number.
    SetMode {
        custom: u32,
        ack: Option<AckTo>,
        by: ModeChangeBy,
    },
    /// Make mission item `seq` the active one.
    SetMissionCurrent { seq: u16, ack: Option<AckTo> },
    /// ArduPlane GUIDED: hold this course, rad; `None` (`HEADING_TYPE_DEFAULT`)
    /// clears it.
    ChangeHeading { heading: Option<f64>, ack: AckTo },
    /// ArduPlane GUIDED: fly at this speed, m/s.
    ChangeSpeed { speed: f64, ack: AckTo },
    /// `SET_POSITION_TARGET_GLOBAL_INT` with a position only: fly there and hold.
    PositionTarget { target: Point },
    /// `MAV_CMD_DO_REPOSITION` to `target`, changing mode when `change_mode`
    /// (`MAV_DO_REPOSITION_FLAGS_CHANGE_MODE`).
    Reposition {
        target: Point,
        change_mode: bool,
        ack: AckTo,
        by: ModeChangeBy,
    },
}

/// Something the rest of the simulator must send or record.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Event {
    Ack { to: AckTo, result: MavResult },
    ModeChanged { mode: FlightMode, by: ModeChangeBy },
    ItemReached { seq: u16 },
    MissionCurrentChanged,
    MissionComplete,
}

/// What GUIDED / OFFBOARD is steering by, for the `POSITION_TARGET_*`
/// telemetry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum GuidedTarget {
    /// Flying to a point and holding there.
    Position(Point),
    /// Following a velocity setpoint: speed (m/s) along the current course,
    /// and yaw rate (rad/s).
    Velocity { speed: f64, yaw_rate: f64 },
}

/// What the current mode asks of the airframe this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Steer {
    /// Speed, m/s (unclamped).
    v: f64,
    /// Turn rate, rad/s (unclamped).
    u: f64,
    /// A multicopter's stop or hover: the speed may go down to 0, at the
    /// braking acceleration rather than the first-order response.
    hover: bool,
}

impl Steer {
    const BRAKE: Steer = Steer {
        v: 0.0,
        u: 0.0,
        hover: true,
    };

    fn fly(v: f64, u: f64) -> Self {
        Self { v, u, hover: false }
    }
}

/// A position target being flown to.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FlyTo {
    target: Point,
    /// When it took effect, ms: setpoints of control steps from then on replace it.
    since_ms: u64,
}

/// The longest stretch in GUIDED without a guided command arriving. The
/// arrival times come in out of order (a keep-alive is applied when it
/// arrives in wall time, but counts at its effective time), so they are
/// kept and sorted; those a minute old are folded in, since nothing
/// arrives that late.
#[derive(Debug, Default)]
struct GuidedSilence {
    /// Entry into the current engagement, ms; `None` outside GUIDED.
    since: Option<u64>,
    arrivals: Vec<u64>,
    /// The latest instant folded in (the entry or an arrival), ms.
    folded_to: u64,
    longest_ms: u64,
}

/// Arrivals older than this are folded in once many are kept, ms.
const SILENCE_FOLD_AGE_MS: u64 = 60_000;
const SILENCE_FOLD_AT: usize = 4_096;

impl GuidedSilence {
    fn start(&mut self, now: u64) {
        self.since = Some(now);
        self.folded_to = now;
        self.arrivals.clear();
    }

    fn note(&mut self, at: u64) {
        if self.since.is_none() {
            return;
        }
        self.arrivals.push(at);
        if self.arrivals.len() > SILENCE_FOLD_AT {
            let old = at.saturating_sub(SILENCE_FOLD_AGE_MS);
            self.arrivals.sort_unstable();
            let keep = self.arrivals.partition_point(|t| *t < old);
            let folded: Vec<u64> = self.arrivals.drain(..keep).collect();
            let (to, longest) = Self::fold(self.folded_to, self.longest_ms, &folded);
            self.folded_to = to;
            self.longest_ms = longest;
        }
    }

    /// Through sorted `times` from `from`: the latest instant and the longest gap.
    fn fold(from: u64, longest: u64, times: &[u64]) -> (u64, u64) {
        times.iter().fold((from, longest), |(last, longest), &t| {
            (last.max(t), longest.max(t.saturating_sub(last)))
        })
    }

    /// The longest stretch so far, the current one counted up to `now`.
    fn longest_ms(&self, now: u64) -> u64 {
        if self.since.is_none() {
            return self.longest_ms;
        }
        let mut times = self.arrivals.clone();
        times.sort_unstable();
        let (last, longest) = Self::fold(self.folded_to, self.longest_ms, &times);
        longest.max(now.saturating_sub(last))
    }

    fn end(&mut self, now: u64) {
        self.longest_ms = self.longest_ms(now);
        self.since = None;
        self.arrivals.clear();
    }
}

/// The simulated autopilot of the own aircraft.
#[derive(Debug)]
pub(crate) struct Autopilot {
    flavour: Flavour,
    limits: Limits,
    state: State,
    speed: f64,
    turn_rate: f64,
    speed_cmd: f64,
    mode: FlightMode,
    mode_since_ms: u64,
    targets: Vec<State>,
    active: usize,
    complete: bool,
    home: State,
    follower: Option<PathFollower>,
    orbit: Option<Orbit>,
    /// The setpoint that steers: the latest of a control step.
    setpoint: Option<Setpoint>,
    /// When the latest setpoint of any kind took effect, ms.
    heard_ms: Option<u64>,
    recent_setpoints: VecDeque<u64>,
    /// A multicopter's position target (GUIDED, or PX4 Hold after a reposition).
    fly_to: Option<FlyTo>,
    /// ArduPlane GUIDED: the latched course, rad.
    heading_target: Option<f64>,
    /// ArduPlane GUIDED: the latched airspeed, m/s.
    plane_speed: Option<f64>,
    px4_loss_mode: FlightMode,
    loop_mission: bool,
    /// How long a setpoint steers after the stream was last heard, ms.
    freshness_ms: u64,
    control_period_ms: u64,
    silence: GuidedSilence,
}

impl Autopilot {
    /// In AUTO at `start`, at top speed, flying to the first of `targets`.
    pub fn new(
        flavour: Flavour,
        limits: Limits,
        start: State,
        targets: Vec<State>,
        control_period_ms: u64,
        px4_loss_mode: FlightMode,
        loop_mission: bool,
    ) -> Result<Self, DubinsError> {
        let mut ap = Self {
            flavour,
            limits,
            state: start,
            speed: limits.speed_max,
            turn_rate: 0.0,
            speed_cmd: limits.speed_max,
            mode: FlightMode::Auto,
            mode_since_ms: 0,
            targets,
            active: 0,
            complete: false,
            home: start,
            follower: None,
            orbit: None,
            setpoint: None,
            heard_ms: None,
            recent_setpoints: VecDeque::new(),
            fly_to: None,
            heading_target: None,
            plane_speed: None,
            px4_loss_mode,
            loop_mission,
            freshness_ms: control_period_ms,
            control_period_ms,
            silence: GuidedSilence::default(),
        };
        if let Some(target) = ap.targets.first() {
            ap.follower = Some(PathFollower::new(DubinsPath::shortest(
                start,
                *target,
                ap.cruise_radius(),
            )?));
        }
        Ok(ap)
    }

    pub fn state(&self) -> State {
        self.state
    }

    pub fn speed(&self) -> f64 {
        self.speed
    }

    pub fn turn_rate(&self) -> f64 {
        self.turn_rate
    }

    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    /// Whether a commanded speed and turn rate are within the own limits
    /// (to the rounding of MAVLink's `f32` fields).
    pub fn within_limits(&self, speed: f64, yaw_rate: f64) -> bool {
        const SLACK: f64 = 1e-3;
        // Refused whatever the limits, even unbounded ones.
        speed.is_finite()
            && yaw_rate.is_finite()
            && self.limits.contains(Input::new(speed, yaw_rate), SLACK)
    }

    pub fn is_complete(&self) -> bool {
        self.complete
    }

    /// The active mission item's sequence number (the last one once complete).
    pub fn active_seq(&self) -> u16 {
        let index = self.active.min(self.targets.len().saturating_sub(1));
        modes::waypoint_seq(self.flavour, index)
    }

    /// The longest stretch in GUIDED / OFFBOARD without a guided command,
    /// the current one counted up to `now`, ms.
    pub fn longest_guided_silence_ms(&self, now: u64) -> u64 {
        self.silence.longest_ms(now)
    }

    /// What a multicopter in GUIDED / OFFBOARD steers by at `now`, if anything.
    pub fn guided_target(&self, now: u64) -> Option<GuidedTarget> {
        if self.mode != FlightMode::Guided || !self.is_multicopter() {
            return None;
        }
        if let Some(f) = self.fly_to {
            return Some(GuidedTarget::Position(f.target));
        }
        self.setpoint.filter(|_| self.fresh(now)).map(|sp| {
            let flown = self.limits.clamp(Input::new(sp.speed, sp.yaw_rate));
            GuidedTarget::Velocity {
                speed: flown.v,
                yaw_rate: flown.u,
            }
        })
    }

    fn is_multicopter(&self) -> bool {
        self.flavour != Flavour::ArdupilotPlane
    }

    /// How hard a multicopter brakes and accelerates in a hover, m/s².
    fn hover_accel(&self) -> f64 {
        match self.flavour {
            Flavour::Px4 => PX4_MPC_ACC_HOR_MPS2,
            _ => ARDUCOPTER_WPNAV_ACCEL_MPS2,
        }
    }

    fn cruise_radius(&self) -> f64 {
        self.limits.turn_radius(self.limits.speed_max)
    }

    fn loiter_radius(&self) -> f64 {
        LOITER_RADIUS_FACTOR * self.limits.turn_radius(self.limits.speed_min)
    }

    /// ArduPlane's GUIDED loiter, flown at cruise speed.
    fn plane_guided_orbit(&self, centre: Point) -> Orbit {
        Orbit {
            centre,
            radius: LOITER_RADIUS_FACTOR * self.cruise_radius(),
        }
    }

    /// Whether the setpoint stream was heard within the freshness at `now`.
    fn fresh(&self, now: u64) -> bool {
        self.heard_ms
            .is_some_and(|h| now.saturating_sub(h) <= self.freshness_ms)
    }

    /// Takes a setpoint that is due. Every one keeps the stream alive; one
    /// of a control step steers, unless it is older than the one steering
    /// (it crossed a newer one on the link), and a keep-alive steers only
    /// when nothing else has yet. A keep-alive cannot overtake its step's
    /// setpoint: when that one comes late (reordered on a lossy link) it
    /// still steers, whenever the keep-alives around it arrived in wall time.
    /// A setpoint of a control step that takes effect after a position
    /// target replaces it (the latest command wins); a keep-alive does not,
    /// since when it is applied is wall time.
    pub fn apply_setpoint(&mut self, sp: Setpoint) {
        self.heard(sp.effective_ms);
        self.guided_command(sp.effective_ms);
        if !sp.keepalive
            && self.mode == FlightMode::Guided
            && self.fly_to.is_some_and(|f| sp.effective_ms >= f.since_ms)
        {
            self.fly_to = None;
        }
        match self.setpoint {
            Some(_) if sp.keepalive => {}
            Some(last) if sp.stamp_ms < last.stamp_ms => {}
            _ => self.setpoint = Some(sp),
        }
    }

    /// A keep-alive known only at a later control boundary (over a lossy
    /// link): it proves the stream was alive at its effective time.
    pub fn note_keepalive(&mut self, sp: Setpoint) {
        self.heard(sp.effective_ms);
        self.guided_command(sp.effective_ms);
        if self.setpoint.is_none() {
            self.setpoint = Some(sp);
        }
    }

    /// The setpoint stream was alive at `at_ms`. Only the latest are kept
    /// for PX4's OFFBOARD rule, which looks at the last second alone.
    fn heard(&mut self, at_ms: u64) {
        self.heard_ms = Some(self.heard_ms.map_or(at_ms, |h| h.max(at_ms)));
        self.recent_setpoints.push_back(at_ms);
        while self.recent_setpoints.len() > RECENT_SETPOINTS_KEPT {
            self.recent_setpoints.pop_front();
        }
    }

    /// A guided command took effect at `at_ms` (for the silence measure).
    fn guided_command(&mut self, at_ms: u64) {
        if self.mode == FlightMode::Guided {
            self.silence.note(at_ms);
        }
    }

    /// A setpoint keeps steering this long after the stream was last heard, ms.
    pub fn set_freshness(&mut self, ms: u64) {
        self.freshness_ms = ms;
    }

    /// How much later than on a clean link the stream is known to have been
    /// alive, ms: over a lossy link keep-alives count at the next control
    /// boundary ([`Autopilot::note_keepalive`]), so `GUID_TIMEOUT` and
    /// `COM_OF_LOSS_T` are counted from as late, or a lost step setpoint
    /// would look like a second of silence that the real autopilot, hearing
    /// the keep-alives at once, never sees.
    fn accounting_lag_ms(&self) -> u64 {
        self.freshness_ms.saturating_sub(self.control_period_ms)
    }

    /// Applies a command that is due at `now`.
    pub fn apply_command(&mut self, now: u64, command: Command) -> Vec<Event> {
        let mut events = Vec::new();
        let ack = |to: Option<AckTo>, result: MavResult, events: &mut Vec<Event>| {
            if let Some(to) = to {
                events.push(Event::Ack { to, result });
            }
        };
        match command {
            Command::SetMode {
                custom,
                ack: to,
                by,
            } => {
                let result = match modes::mode_from_custom(self.flavour, custom) {
                    None => {
                        warn!(custom, autopilot = %self.flavour, "sitl: refused unknown mode");
                        MavResult::MAV_RESULT_DENIED
                    }
                    Some(FlightMode::Guided)
                        if self.flavour == Flavour::Px4
                            && self.mode != FlightMode::Guided
                            && !self.setpoints_streaming(now) =>
                    {
                        warn!("sitl: OFFBOARD refused: setpoints must stream before the switch");
                        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
                    }
                    Some(mode) => {
                        self.set_mode(now, mode, by, "commanded", &mut events);
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                };
                ack(to, result, &mut events);
            }
            Command::SetMissionCurrent { seq, ack: to } => {
                let result = match modes::waypoint_index(self.flavour, seq, self.targets.len()) {
                    Some(index) => {
                        self.active = index;
                        self.complete = false;
                        if self.mode == FlightMode::Auto {
                            self.plan_leg();
                        }
                        events.push(Event::MissionCurrentChanged);
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                    None => {
                        warn!(seq, "sitl: refused mission item that is not a waypoint");
                        MavResult::MAV_RESULT_DENIED
                    }
                };
                ack(to, result, &mut events);
            }
            Command::ChangeHeading { heading, ack: to } => {
                let result = self.plane_guided(now, |ap| ap.heading_target = heading);
                ack(Some(to), result, &mut events);
            }
            Command::ChangeSpeed { speed, ack: to } => {
                const SLACK: f64 = 1e-3;
                let in_range = speed >= self.limits.speed_min - SLACK
                    && speed <= self.limits.speed_max + SLACK;
                let result = if self.flavour == Flavour::ArdupilotPlane && !in_range {
                    // ArduPlane refuses airspeeds outside AIRSPEED_MIN..MAX.
                    MavResult::MAV_RESULT_FAILED
                } else {
                    self.plane_guided(now, |ap| ap.plane_speed = Some(speed))
                };
                ack(Some(to), result, &mut events);
            }
            Command::PositionTarget { target } => self.position_target(now, target),
            Command::Reposition {
                target,
                change_mode,
                ack: to,
                by,
            } => {
                let result = self.reposition(now, target, change_mode, by, &mut events);
                ack(Some(to), result, &mut events);
            }
        }
        events
    }

    /// Runs `f` if this is ArduPlane in GUIDED, as ArduPlane requires for
    /// its guided heading and speed commands (`MAV_RESULT_FAILED` outside
    /// GUIDED, as its `handle_command_int_guided_slew_commands` answers).
    fn plane_guided(&mut self, now: u64, f: impl FnOnce(&mut Self)) -> MavResult {
        if self.flavour != Flavour::ArdupilotPlane {
            MavResult::MAV_RESULT_UNSUPPORTED
        } else if self.mode != FlightMode::Guided {
            MavResult::MAV_RESULT_FAILED
        } else {
            f(self);
            self.heard(now);
            self.guided_command(now);
            MavResult::MAV_RESULT_ACCEPTED
        }
    }

    /// `SET_POSITION_TARGET_GLOBAL_INT`: ArduCopter flies it in GUIDED only;
    /// to PX4 it is an offboard setpoint like any other (it keeps the
    /// stream alive) and is flown in OFFBOARD; ArduPlane takes only the
    /// altitude from it, which the simulator does not have.
    fn position_target(&mut self, now: u64, target: Point) {
        match self.flavour {
            Flavour::ArdupilotPlane => {
                debug!("sitl: ArduPlane flies no SET_POSITION_TARGET_GLOBAL_INT position");
            }
            Flavour::Px4 => self.heard(now),
            Flavour::ArdupilotCopter => {}
        }
        if self.is_multicopter() && self.mode == FlightMode::Guided {
            self.fly_to = Some(FlyTo {
                target,
                since_ms: now,
            });
            self.guided_command(now);
        } else {
            debug!(mode = ?self.mode, "sitl: position target outside GUIDED ignored");
        }
    }

    /// `MAV_CMD_DO_REPOSITION`, as each firmware's handler does it:
    /// ArduCopter (`handle_command_int_do_reposition`) refuses it outside
    /// GUIDED without the change-mode flag, else switches to GUIDED and flies
    /// there; ArduPlane switches to GUIDED and loiters about the point (it
    /// fails outside GUIDED without the flag); PX4's commander takes it only
    /// with the flag and switches to Hold (AUTO LOITER), which flies there.
    fn reposition(
        &mut self,
        now: u64,
        target: Point,
        change_mode: bool,
        by: ModeChangeBy,
        events: &mut Vec<Event>,
    ) -> MavResult {
        match self.flavour {
            Flavour::ArdupilotCopter => {
                if self.mode != FlightMode::Guided && !change_mode {
                    return MavResult::MAV_RESULT_DENIED;
                }
                self.set_mode(now, FlightMode::Guided, by, "reposition", events);
                self.fly_to = Some(FlyTo {
                    target,
                    since_ms: now,
                });
            }
            Flavour::ArdupilotPlane => {
                if self.mode != FlightMode::Guided && !change_mode {
                    return MavResult::MAV_RESULT_FAILED;
                }
                self.set_mode(now, FlightMode::Guided, by, "reposition", events);
                self.heading_target = None;
                self.orbit = Some(self.plane_guided_orbit(target));
            }
            Flavour::Px4 => {
                if !change_mode {
                    return MavResult::MAV_RESULT_UNSUPPORTED;
                }
                self.set_mode(now, FlightMode::Loiter, by, "reposition", events);
                self.fly_to = Some(FlyTo {
                    target,
                    since_ms: now,
                });
            }
        }
        self.guided_command(now);
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// PX4's rule for entering OFFBOARD.
    fn setpoints_streaming(&self, now: u64) -> bool {
        let window = now.saturating_sub(1_000)..=now;
        self.recent_setpoints
            .iter()
            .filter(|t| window.contains(t))
            .count()
            >= PX4_OFFBOARD_MIN_SETPOINTS
    }

    fn set_mode(
        &mut self,
        now: u64,
        mode: FlightMode,
        by: ModeChangeBy,
        why: &str,
        events: &mut Vec<Event>,
    ) {
        if mode == self.mode {
            return;
        }
        info!(
            t_s = now as f64 / 1000.0,
            from = modes::mode_name(self.flavour, self.mode),
            to = modes::mode_name(self.flavour, mode),
            ?by,
            why,
            "sitl: mode change"
        );
        if self.mode == FlightMode::Guided {
            self.silence.end(now);
        }
        self.mode = mode;
        self.mode_since_ms = now;
        self.heading_target = None;
        self.plane_speed = None;
        self.fly_to = None;
        self.follower = None;
        self.orbit = None;
        match mode {
            FlightMode::Auto => self.plan_leg(),
            // LAND: stops here and stays (no altitude is simulated); only
            // multicopters have it (see `modes`).
            FlightMode::Loiter | FlightMode::PositionHold | FlightMode::Land => {
                // A multicopter brakes and hovers here.
                if !self.is_multicopter() {
                    self.orbit = Some(Orbit::from_here(&self.state, self.loiter_radius()));
                }
            }
            FlightMode::Rtl => {
                match DubinsPath::to_point(self.state, self.home.position(), self.cruise_radius()) {
                    Ok(path) => self.follower = Some(PathFollower::new(path)),
                    Err(e) => {
                        warn!(error = %e, "sitl: no path home; circling here");
                        self.orbit = Some(Orbit::from_here(&self.state, self.loiter_radius()));
                    }
                }
            }
            FlightMode::Guided => {
                self.silence.start(now);
                if !self.is_multicopter() {
                    self.orbit = Some(self.plane_guided_orbit(self.state.position()));
                } else if !self.fresh(now) {
                    // No velocity target to keep: ArduCopter starts GUIDED
                    // with a zero one.
                    self.setpoint = None;
                }
            }
        }
        events.push(Event::ModeChanged { mode, by });
    }

    /// Plans the Dubins leg from here to the active waypoint, or the circle
    /// over the last one when the mission is complete.
    fn plan_leg(&mut self) {
        self.follower = None;
        self.orbit = None;
        match self.targets.get(self.active).filter(|_| !self.complete) {
            Some(target) => match DubinsPath::shortest(self.state, *target, self.cruise_radius()) {
                Ok(path) => self.follower = Some(PathFollower::new(path)),
                Err(e) => warn!(error = %e, "sitl: no Dubins path to the waypoint; holding course"),
            },
            None => {
                let centre = self
                    .targets
                    .last()
                    .map_or(self.state.position(), State::position);
                self.orbit = Some(Orbit {
                    centre,
                    radius: self.loiter_radius(),
                });
            }
        }
    }

    /// Mode timeouts and mission progress at `now`.
    pub fn update(&mut self, now: u64) -> Vec<Event> {
        let mut events = Vec::new();
        match self.mode {
            FlightMode::Auto if !self.complete => {
                let reached = self
                    .targets
                    .get(self.active)
                    .is_some_and(|t| self.state.distance_to(t) <= ARRIVAL_RADIUS_M);
                if reached {
                    events.push(Event::ItemReached {
                        seq: self.active_seq(),
                    });
                    self.active += 1;
                    if self.active >= self.targets.len() && self.loop_mission {
                        self.active = 0;
                    } else if self.active >= self.targets.len() {
                        self.active = self.targets.len();
                        self.complete = true;
                        events.push(Event::MissionComplete);
                    }
                    self.plan_leg();
                    events.push(Event::MissionCurrentChanged);
                }
            }
            FlightMode::Rtl
                if self.follower.is_some()
                    && self.state.distance_to(&self.home) <= ARRIVAL_RADIUS_M =>
            {
                self.follower = None;
                self.orbit = Some(Orbit {
                    centre: self.home.position(),
                    radius: self.loiter_radius(),
                });
            }
            // ArduPilot never leaves GUIDED by itself; PX4 takes its
            // offboard-loss failsafe.
            FlightMode::Guided if self.flavour == Flavour::Px4 => {
                let last = self
                    .heard_ms
                    .map_or(self.mode_since_ms, |h| h.max(self.mode_since_ms));
                if now.saturating_sub(last) > COM_OF_LOSS_T_MS + self.accounting_lag_ms() {
                    let to = self.px4_loss_mode;
                    self.set_mode(
                        now,
                        to,
                        ModeChangeBy::Failsafe,
                        "offboard setpoints lost (COM_OF_LOSS_T)",
                        &mut events,
                    );
                }
            }
            _ => {}
        }
        events
    }

    /// What the current mode asks for at `now`.
    fn command(&mut self, now: u64) -> Steer {
        let state = self.state;
        match self.mode {
            FlightMode::Guided if !self.is_multicopter() => {
                let v = self.plane_speed.unwrap_or(self.limits.speed_max);
                self.speed_cmd = v;
                let u = match (self.heading_target, self.orbit) {
                    (Some(heading), _) => hold_heading(&state, heading),
                    (None, Some(o)) => o.turn_rate(&state, v),
                    (None, None) => 0.0,
                };
                Steer::fly(v, u)
            }
            FlightMode::Guided => {
                if let Some(f) = self.fly_to {
                    return self.steer_to(f.target);
                }
                let fresh = self.fresh(now);
                let timeout = GUID_TIMEOUT_MS + self.accounting_lag_ms();
                let timed_out = self.flavour == Flavour::ArdupilotCopter
                    && self
                        .heard_ms
                        .is_none_or(|h| now.saturating_sub(h) > timeout);
                match self.setpoint {
                    Some(sp) if fresh => {
                        self.speed_cmd = sp.speed;
                        Steer::fly(sp.speed, sp.yaw_rate)
                    }
                    // The last velocity target, until GUID_TIMEOUT (PX4
                    // leaves OFFBOARD before it matters).
                    Some(_) if !timed_out => Steer::fly(self.speed_cmd, 0.0),
                    _ => Steer::BRAKE,
                }
            }
            FlightMode::Land => Steer::BRAKE,
            FlightMode::Loiter | FlightMode::PositionHold if self.is_multicopter() => {
                match self.fly_to {
                    Some(f) => self.steer_to(f.target),
                    None => Steer::BRAKE,
                }
            }
            _ => {
                let slow = matches!(self.mode, FlightMode::Loiter | FlightMode::PositionHold)
                    || (self.follower.is_none() && self.orbit.is_some());
                let v = if slow {
                    self.limits.speed_min
                } else {
                    self.limits.speed_max
                };
                self.speed_cmd = v;
                let u = if let Some(f) = self.follower.as_mut() {
                    f.turn_rate(&state, v)
                } else if let Some(o) = self.orbit {
                    o.turn_rate(&state, v)
                } else {
                    0.0
                };
                Steer::fly(v, u)
            }
        }
    }

    /// A multicopter flying to `target` and stopping there: top speed,
    /// slowing so as to stop at it with the hover acceleration, and slower
    /// still while it faces away (it turns toward the point at a standstill
    /// rather than circle it).
    fn steer_to(&self, target: Point) -> Steer {
        let d = (target - self.state.position()).norm();
        if d <= POSITION_TARGET_REACHED_M {
            return Steer::BRAKE;
        }
        let to = bearing(self.state.position(), target);
        let facing = (to - self.state.heading).cos().max(0.0);
        let v = self
            .limits
            .speed_max
            .min((2.0 * self.hover_accel() * (d - POSITION_TARGET_REACHED_M)).sqrt())
            * facing;
        Steer {
            v,
            u: hold_heading(&self.state, to),
            hover: true,
        }
    }

    /// Flies from `now` for `dt_s` seconds.
    pub fn integrate(&mut self, now: u64, dt_s: f64) {
        let steer = self.command(now);
        let lowest = if steer.hover {
            0.0
        } else {
            self.limits.speed_min
        };
        let v = if steer.v.is_nan() {
            lowest
        } else {
            steer.v.clamp(lowest, self.limits.speed_max)
        };
        let u = self.limits.clamp(Input::new(v, steer.u)).u;
        let alpha = 1.0 - (-dt_s / RESPONSE_TIME_CONSTANT_S).exp();
        // Stopping, hovering, and getting going again from below the
        // controller's lowest speed: at the multicopter's acceleration.
        let slow = self.is_multicopter() && self.speed < self.limits.speed_min;
        if steer.hover || slow {
            let step = self.hover_accel() * dt_s;
            self.speed += (v - self.speed).clamp(-step, step);
        } else {
            self.speed += alpha * (v - self.speed);
        }
        self.turn_rate += alpha * (u - self.turn_rate);
        // Only a multicopter flies below the controller's lowest speed.
        let floor = if self.is_multicopter() {
            0.0
        } else {
            self.limits.speed_min
        };
        let flown = Input::new(
            self.speed.clamp(floor, self.limits.speed_max),
            self.limits.clamp(Input::new(v, self.turn_rate)).u,
        );
        self.state = crate::model::step(self.state, flown, dt_s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::OWNSHIP_LIMITS;

    fn copter(targets: Vec<State>) -> Autopilot {
        Autopilot::new(
            Flavour::ArdupilotCopter,
            OWNSHIP_LIMITS,
            State::new(0.0, 0.0, 0.0),
            targets,
            1_000,
            FlightMode::Auto,
            false,
        )
        .unwrap()
    }

    fn run(ap: &mut Autopilot, from: u64, to: u64) -> Vec<Event> {
        let mut events = Vec::new();
        let mut t = from;
        while t < to {
            events.extend(ap.update(t));
            ap.integrate(t, 0.1);
            t += 100;
        }
        events
    }

    #[test]
    fn auto_flies_the_mission_and_circles_at_the_end() {
        let mut ap = copter(vec![
            State::new(600.0, 200.0, 0.0),
            State::new(900.0, -300.0, -1.0),
        ]);
        let events = run(&mut ap, 0, 300_000);
        assert!(events.contains(&Event::ItemReached { seq: 1 }));
        assert!(events.contains(&Event::ItemReached { seq: 2 }));
        assert!(events.contains(&Event::MissionComplete));
        let d = ap.state().distance_to(&State::new(900.0, -300.0, 0.0));
        assert!(d < 100.0, "circles the last waypoint, {d} m away");
    }

    fn set_mode(custom: u32) -> Command {
        Command::SetMode {
            custom,
            ack: None,
            by: ModeChangeBy::Daemon,
        }
    }

    #[test]
    fn arducopter_guided_follows_then_hovers_after_guid_timeout_and_stays_guided() {
        let mut ap = copter(vec![State::new(5_000.0, 0.0, 0.0)]);
        ap.apply_command(0, set_mode(4));
        assert_eq!(ap.mode(), FlightMode::Guided);
        for k in 0..10u64 {
            ap.apply_setpoint(Setpoint {
                stamp_ms: k * 1_000,
                effective_ms: k * 1_000,
                speed: 7.0,
                yaw_rate: 0.05,
                keepalive: false,
            });
            run(&mut ap, k * 1_000, (k + 1) * 1_000);
        }
        assert!((ap.turn_rate() - 0.05).abs() < 1e-3);
        assert!((ap.speed() - 7.0).abs() < 0.05);
        // The last setpoint, at 9 s, is stale after 10 s: the aircraft holds
        // course and speed until GUID_TIMEOUT, 3 s after that setpoint.
        let events = run(&mut ap, 10_000, 12_000);
        assert_eq!(events, vec![]);
        assert!(ap.turn_rate().abs() < 0.01, "{}", ap.turn_rate());
        assert!((ap.speed() - 7.0).abs() < 0.05);
        let let_go = ap.state();
        // At 12 s it brakes at WPNAV_ACCEL (7 m/s in 2.8 s, 9.8 m) and
        // hovers there: no mode change, ever.
        let events = run(&mut ap, 12_000, 15_000);
        assert_eq!(events, vec![]);
        assert_eq!(ap.speed(), 0.0);
        let stopped = ap.state();
        let braking = stopped.distance_to(&let_go);
        // A tick at 7 m/s (the timeout is passed after 12.0 s), then the
        // braking distance.
        assert!((9.5..11.5).contains(&braking), "{braking} m");
        let events = run(&mut ap, 15_000, 300_000);
        assert_eq!(events, vec![]);
        assert_eq!(ap.mode(), FlightMode::Guided);
        assert!(ap.state().distance_to(&stopped) < 1e-6, "it drifted");
        assert_eq!(ap.longest_guided_silence_ms(300_000), 291_000);
        // Setpoints again: it gets going from the hover at WPNAV_ACCEL up
        // to the controller's lowest speed, then as usual.
        stream(&mut ap, 300_000, 301_000, 8.0, 0.0);
        assert!((ap.speed() - 2.5).abs() < 0.01, "{}", ap.speed());
        stream(&mut ap, 301_000, 305_000, 8.0, 0.0);
        assert!((ap.speed() - 8.0).abs() < 0.05, "{}", ap.speed());
    }

    #[test]
    fn arducopter_entering_guided_without_a_setpoint_stops_at_once() {
        let mut ap = copter(vec![State::new(5_000.0, 0.0, 0.0)]);
        run(&mut ap, 0, 5_000);
        let events = ap.apply_command(5_000, set_mode(4));
        assert_eq!(
            events,
            [Event::ModeChanged {
                mode: FlightMode::Guided,
                by: ModeChangeBy::Daemon
            }]
        );
        let entered = ap.state();
        run(&mut ap, 5_000, 60_000);
        assert_eq!(ap.speed(), 0.0);
        // 9 m/s braked at 2.5 m/s²: 16 m (plus a tick).
        let d = ap.state().distance_to(&entered);
        assert!((15.0..18.5).contains(&d), "{d} m");
        assert_eq!(ap.mode(), FlightMode::Guided);
    }

    fn setpoint(stamp_ms: u64, yaw_rate: f64, keepalive: bool) -> Setpoint {
        Setpoint {
            stamp_ms,
            effective_ms: stamp_ms + 100,
            speed: 8.0,
            yaw_rate,
            keepalive,
        }
    }

    #[test]
    fn a_keepalive_never_overtakes_its_steps_setpoint() {
        let mut ap = copter(vec![State::new(5_000.0, 0.0, 0.0)]);
        // As the engine sets it over a lossy link, where a keep-alive is
        // known a control period late.
        ap.set_freshness(2_000);
        ap.apply_command(0, set_mode(4));
        ap.apply_setpoint(setpoint(0, 0.05, false));
        // Step 1000's setpoint comes late (reordered), after a keep-alive of
        // its own interval: it still steers, and the keep-alive only kept
        // the stream alive.
        ap.apply_setpoint(setpoint(1_100, 0.05, true));
        ap.apply_setpoint(setpoint(1_000, -0.08, false));
        // 0.8 s after it took effect the turn has swung from +0.05 well
        // toward -0.08 (it follows its command with a lag); had the
        // keep-alive overtaken it, it would still be turning at +0.05.
        run(&mut ap, 1_200, 2_000);
        assert!(ap.turn_rate() < -0.05, "{}", ap.turn_rate());
        ap.apply_setpoint(setpoint(2_000, -0.08, false));
        run(&mut ap, 2_000, 4_000);
        assert!((ap.turn_rate() + 0.08).abs() < 1e-3, "{}", ap.turn_rate());
        // An older step's setpoint arriving later still is stale.
        ap.apply_setpoint(setpoint(0, 0.05, false));
        run(&mut ap, 4_000, 4_100);
        assert!((ap.turn_rate() + 0.08).abs() < 1e-3, "{}", ap.turn_rate());
        // A keep-alive known late counts for the stream all the same.
        ap.note_keepalive(setpoint(4_000, 0.0, true));
        run(&mut ap, 4_100, 6_000);
        assert_eq!(ap.mode(), FlightMode::Guided);
        assert!((ap.turn_rate() + 0.08).abs() < 1e-3, "{}", ap.turn_rate());
        // Without more the setpoint goes stale at 6.1 s: the turn dies away
        // (GUID_TIMEOUT, 3 s after 4.1 s, has not come yet).
        run(&mut ap, 6_000, 7_000);
        assert_eq!(ap.mode(), FlightMode::Guided);
        assert!(ap.turn_rate() > -0.03, "{}", ap.turn_rate());
    }

    #[test]
    fn a_looped_mission_goes_round_again_and_never_completes() {
        let mut ap = Autopilot::new(
            Flavour::ArdupilotCopter,
            OWNSHIP_LIMITS,
            State::new(0.0, 0.0, 0.0),
            vec![State::new(600.0, 0.0, 0.0), State::new(600.0, 600.0, 0.0)],
            1_000,
            FlightMode::Auto,
            true,
        )
        .unwrap();
        let events = run(&mut ap, 0, 600_000);
        let reached = |seq| {
            events
                .iter()
                .filter(|e| **e == Event::ItemReached { seq })
                .count()
        };
        assert!(
            reached(1) >= 2 && reached(2) >= 2,
            "{} {}",
            reached(1),
            reached(2)
        );
        assert!(!events.contains(&Event::MissionComplete));
        assert!(!ap.is_complete());
    }

    #[test]
    fn arduplane_takes_guided_heading_and_speed_commands() {
        let mut ap = Autopilot::new(
            Flavour::ArdupilotPlane,
            OWNSHIP_LIMITS,
            State::default(),
            vec![State::new(5_000.0, 0.0, 0.0)],
            1_000,
            FlightMode::Auto,
            false,
        )
        .unwrap();
        let to = AckTo {
            command: MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
            system: 1,
            component: 191,
        };
        let heading = Command::ChangeHeading {
            heading: Some(std::f64::consts::FRAC_PI_2),
            ack: to,
        };
        let failed = ap.apply_command(0, heading);
        assert_eq!(
            failed,
            vec![Event::Ack {
                to,
                result: MavResult::MAV_RESULT_FAILED
            }]
        );
        ap.apply_command(0, set_mode(15));
        for k in 0..25u64 {
            ap.apply_command(k * 1_000, heading);
            ap.apply_command(
                k * 1_000,
                Command::ChangeSpeed {
                    speed: 6.5,
                    ack: to,
                },
            );
            run(&mut ap, k * 1_000, (k + 1) * 1_000);
        }
        assert_eq!(ap.mode(), FlightMode::Guided);
        assert!((ap.state().heading - std::f64::consts::FRAC_PI_2).abs() < 0.01);
        assert!((ap.speed() - 6.5).abs() < 0.01);
        let mut copter = copter(vec![State::new(5_000.0, 0.0, 0.0)]);
        let ev = copter.apply_command(0, heading);
        assert_eq!(
            ev,
            vec![Event::Ack {
                to,
                result: MavResult::MAV_RESULT_UNSUPPORTED
            }]
        );
    }

    #[test]
    fn px4_wants_setpoints_before_offboard() {
        let mut ap = Autopilot::new(
            Flavour::Px4,
            OWNSHIP_LIMITS,
            State::default(),
            vec![State::new(5_000.0, 0.0, 0.0)],
            1_000,
            FlightMode::Loiter,
            false,
        )
        .unwrap();
        let offboard = modes::custom_mode(Flavour::Px4, FlightMode::Guided).unwrap();
        let to = AckTo {
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            system: 1,
            component: 191,
        };
        let ev = ap.apply_command(
            0,
            Command::SetMode {
                custom: offboard,
                ack: Some(to),
                by: ModeChangeBy::Daemon,
            },
        );
        assert_eq!(
            ev,
            vec![Event::Ack {
                to,
                result: MavResult::MAV_RESULT_TEMPORARILY_REJECTED
            }]
        );
        for t in [100, 600] {
            ap.apply_setpoint(Setpoint {
                stamp_ms: t,
                effective_ms: t,
                speed: 8.0,
                yaw_rate: 0.0,
                keepalive: false,
            });
        }
        let ev = ap.apply_command(
            700,
            Command::SetMode {
                custom: offboard,
                ack: Some(to),
                by: ModeChangeBy::Daemon,
            },
        );
        assert!(ev.contains(&Event::Ack {
            to,
            result: MavResult::MAV_RESULT_ACCEPTED
        }));
        let ev = run(&mut ap, 700, 2_000);
        assert_eq!(
            ev,
            vec![Event::ModeChanged {
                mode: FlightMode::Loiter,
                by: ModeChangeBy::Failsafe
            }]
        );
    }

    fn flavour(f: Flavour, loss: FlightMode) -> Autopilot {
        Autopilot::new(
            f,
            OWNSHIP_LIMITS,
            State::default(),
            vec![State::new(5_000.0, 0.0, 0.0)],
            1_000,
            loss,
            false,
        )
        .unwrap()
    }

    fn stream(ap: &mut Autopilot, from: u64, to: u64, speed: f64, yaw_rate: f64) {
        let mut t = from;
        while t < to {
            ap.apply_setpoint(Setpoint {
                stamp_ms: t,
                effective_ms: t,
                speed,
                yaw_rate,
                keepalive: t % 1_000 != 0,
            });
            run(ap, t, t + 100);
            t += 100;
        }
    }

    #[test]
    fn px4_takes_com_obl_rc_act_after_com_of_loss_t_and_holds_position() {
        let mut ap = flavour(Flavour::Px4, COM_OBL_RC_ACT_DEFAULT);
        let offboard = modes::custom_mode(Flavour::Px4, FlightMode::Guided).unwrap();
        stream(&mut ap, 0, 1_000, 8.0, 0.02);
        ap.apply_command(1_000, set_mode(offboard));
        assert_eq!(ap.mode(), FlightMode::Guided);
        stream(&mut ap, 1_000, 10_000, 8.0, 0.02);
        // The last setpoint took effect at 9.9 s: more than COM_OF_LOSS_T
        // later, at 11.0 s, PX4 takes Position mode by itself.
        let events = run(&mut ap, 10_000, 10_900);
        assert_eq!(events, []);
        let events = run(&mut ap, 10_900, 11_100);
        assert_eq!(
            events,
            [Event::ModeChanged {
                mode: FlightMode::PositionHold,
                by: ModeChangeBy::Failsafe
            }]
        );
        let lost = ap.state();
        let events = run(&mut ap, 11_100, 200_000);
        assert_eq!(events, [], "it never goes back to the mission by itself");
        assert_eq!(ap.speed(), 0.0);
        // 8 m/s braked at MPC_ACC_HOR: 11 m.
        let d = ap.state().distance_to(&lost);
        assert!((9.0..13.0).contains(&d), "{d} m");
        assert_eq!(ap.longest_guided_silence_ms(200_000), 1_100);
        assert_eq!(com_obl_rc_act(0), Some(COM_OBL_RC_ACT_DEFAULT));
        assert_eq!(com_obl_rc_act(5), Some(FlightMode::Loiter));
        assert_eq!(com_obl_rc_act(4), Some(FlightMode::Land));
    }

    #[test]
    fn arduplane_guided_loiters_about_the_guided_point_and_latches_a_heading() {
        let mut ap = flavour(Flavour::ArdupilotPlane, FlightMode::Auto);
        run(&mut ap, 0, 10_000);
        let entry = ap.state().position();
        ap.apply_command(10_000, set_mode(15));
        // No command at all: it loiters about where it entered, for ever.
        let mut farthest: f64 = 0.0;
        let mut t = 10_000;
        while t < 400_000 {
            assert_eq!(ap.update(t), []);
            ap.integrate(t, 0.1);
            farthest = farthest.max((ap.state().position() - entry).norm());
            t += 100;
        }
        let radius = LOITER_RADIUS_FACTOR * OWNSHIP_LIMITS.turn_radius(9.0);
        let r = (ap.state().position() - entry).norm();
        assert!((r - radius).abs() < 10.0, "{r} m from the guided point");
        assert!(farthest < 2.0 * radius + 20.0, "{farthest}");
        // One heading command, then silence: the heading is flown for good.
        let to = AckTo {
            command: MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
            system: 1,
            component: 191,
        };
        let east = std::f64::consts::FRAC_PI_2;
        let ev = ap.apply_command(
            t,
            Command::ChangeHeading {
                heading: Some(east),
                ack: to,
            },
        );
        assert_eq!(
            ev,
            [Event::Ack {
                to,
                result: MavResult::MAV_RESULT_ACCEPTED
            }]
        );
        assert_eq!(run(&mut ap, t, t + 300_000), []);
        t += 300_000;
        assert_eq!(ap.mode(), FlightMode::Guided);
        assert!(crate::model::wrap_angle(ap.state().heading - east).abs() < 1e-3);
        assert!((ap.state().position() - entry).norm() > 2_000.0);
        // HEADING_TYPE_DEFAULT clears it: back to the guided point.
        ap.apply_command(
            t,
            Command::ChangeHeading {
                heading: None,
                ack: to,
            },
        );
        run(&mut ap, t, t + 600_000);
        let r = (ap.state().position() - entry).norm();
        assert!((r - radius).abs() < 10.0, "{r} m from the guided point");
        // Airspeeds outside the range are refused, as ArduPlane does.
        let ev = ap.apply_command(
            t,
            Command::ChangeSpeed {
                speed: 3.0,
                ack: to,
            },
        );
        assert_eq!(
            ev,
            [Event::Ack {
                to,
                result: MavResult::MAV_RESULT_FAILED
            }]
        );
    }

    fn gcs_ack(command: MavCmd) -> AckTo {
        AckTo {
            command,
            system: 255,
            component: 190,
        }
    }

    #[test]
    fn a_position_target_is_flown_to_and_held_until_a_later_setpoint() {
        let mut ap = copter(vec![State::new(5_000.0, 0.0, 0.0)]);
        ap.apply_command(0, set_mode(4));
        stream(&mut ap, 0, 5_000, 9.0, 0.0);
        let target = Point::new(200.0, 150.0);
        assert_eq!(
            ap.apply_command(5_000, Command::PositionTarget { target }),
            []
        );
        // The daemon's keep-alives still arriving do not take it back.
        for k in 1..5 {
            ap.apply_setpoint(Setpoint {
                stamp_ms: 4_000 + 100 * k,
                effective_ms: 5_000 + 100 * k,
                speed: 9.0,
                yaw_rate: 0.0,
                keepalive: true,
            });
        }
        assert_eq!(
            ap.guided_target(5_500),
            Some(GuidedTarget::Position(target))
        );
        let events = run(&mut ap, 5_000, 120_000);
        assert_eq!(events, []);
        let d = (ap.state().position() - target).norm();
        assert!(d <= 1.5, "{d} m from the target");
        assert_eq!(ap.speed(), 0.0);
        // A keep-alive does not take it back; a setpoint of a control step
        // after it wins.
        stream(&mut ap, 120_500, 121_000, 8.0, 0.0);
        assert_eq!(
            ap.guided_target(121_000),
            Some(GuidedTarget::Position(target))
        );
        stream(&mut ap, 121_000, 126_000, 8.0, 0.0);
        assert!(ap.speed() > 7.5, "{}", ap.speed());
        assert!(matches!(
            ap.guided_target(125_900),
            Some(GuidedTarget::Velocity { .. })
        ));
        // Outside GUIDED ArduCopter ignores a position target.
        ap.apply_command(126_000, set_mode(3));
        ap.apply_command(126_000, Command::PositionTarget { target });
        assert_eq!(ap.guided_target(126_000), None);
        assert_eq!(ap.mode(), FlightMode::Auto);
    }

    #[test]
    fn reposition_as_each_firmware_takes_it() {
        let target = Point::new(-300.0, 400.0);
        let reposition = |change_mode| Command::Reposition {
            target,
            change_mode,
            ack: gcs_ack(MavCmd::MAV_CMD_DO_REPOSITION),
            by: ModeChangeBy::GroundStation,
        };
        let result = |events: &[Event]| {
            events.iter().find_map(|e| match e {
                Event::Ack { result, .. } => Some(*result),
                _ => None,
            })
        };
        for (f, mode_then, refused) in [
            (
                Flavour::ArdupilotCopter,
                FlightMode::Guided,
                MavResult::MAV_RESULT_DENIED,
            ),
            (
                Flavour::ArdupilotPlane,
                FlightMode::Guided,
                MavResult::MAV_RESULT_FAILED,
            ),
            (
                Flavour::Px4,
                FlightMode::Loiter,
                MavResult::MAV_RESULT_UNSUPPORTED,
            ),
        ] {
            let mut ap = flavour(f, COM_OBL_RC_ACT_DEFAULT);
            run(&mut ap, 0, 3_000);
            let ev = ap.apply_command(3_000, reposition(false));
            assert_eq!(result(&ev), Some(refused), "{f}");
            assert_eq!(ap.mode(), FlightMode::Auto, "{f}");
            let ev = ap.apply_command(3_000, reposition(true));
            assert_eq!(
                ev,
                [
                    Event::ModeChanged {
                        mode: mode_then,
                        by: ModeChangeBy::GroundStation
                    },
                    Event::Ack {
                        to: gcs_ack(MavCmd::MAV_CMD_DO_REPOSITION),
                        result: MavResult::MAV_RESULT_ACCEPTED
                    }
                ],
                "{f}"
            );
            assert_eq!(run(&mut ap, 3_000, 300_000), [], "{f}");
            let d = (ap.state().position() - target).norm();
            if f == Flavour::ArdupilotPlane {
                let radius = LOITER_RADIUS_FACTOR * OWNSHIP_LIMITS.turn_radius(9.0);
                assert!((d - radius).abs() < 10.0, "{f}: {d} m");
            } else {
                assert!(d <= 1.5, "{f}: {d} m");
            }
        }
    }

    #[test]
    fn over_a_lossy_link_a_lost_step_setpoint_is_no_offboard_loss() {
        // As the engine runs it over a lossy link: control period 1 s,
        // setpoints stamped T act at T + 500 ms, the keep-alives of step T
        // are noted at the next boundary's wait point, T + 1.5 s.
        let mut ap = flavour(Flavour::Px4, COM_OBL_RC_ACT_DEFAULT);
        ap.set_freshness(2_000);
        let sp = |stamp_ms: u64, keepalive| Setpoint {
            stamp_ms,
            effective_ms: stamp_ms + 500,
            speed: 8.0,
            yaw_rate: 0.0,
            keepalive,
        };
        let offboard = modes::custom_mode(Flavour::Px4, FlightMode::Guided).unwrap();
        let mut t = 0;
        let mut events = Vec::new();
        while t < 20_000 {
            events.extend(ap.update(t));
            let boundary = t.checked_sub(500).filter(|b| b % 1_000 == 0);
            if let Some(b) = boundary.filter(|b| (1_000..=13_000).contains(b)) {
                for k in 1..10 {
                    ap.note_keepalive(sp(b - 1_000 + 100 * k, true));
                }
            }
            // The step setpoint of 8 s is lost; the stream stops after 12 s.
            if let Some(b) = boundary.filter(|b| *b != 8_000 && *b <= 12_000) {
                ap.apply_setpoint(sp(b, false));
            }
            if t == 1_500 {
                events.extend(ap.apply_command(t, set_mode(offboard)));
            }
            ap.integrate(t, 0.1);
            t += 100;
        }
        let changes: Vec<(FlightMode, ModeChangeBy)> = events
            .iter()
            .filter_map(|e| match e {
                Event::ModeChanged { mode, by } => Some((*mode, *by)),
                _ => None,
            })
            .collect();
        assert_eq!(
            changes,
            [
                (FlightMode::Guided, ModeChangeBy::Daemon),
                (FlightMode::PositionHold, ModeChangeBy::Failsafe)
            ]
        );
        // The last keep-alive took effect at 13.4 s (noted at 13.5 s):
        // COM_OF_LOSS_T plus the period the accounting lags, and a tick.
        assert_eq!(ap.mode_since_ms, 15_500);
    }

    #[test]
    fn the_silence_measure_takes_arrivals_in_any_order() {
        let mut s = GuidedSilence::default();
        s.note(5);
        assert_eq!(s.longest_ms(100), 0, "not in GUIDED");
        s.start(1_000);
        for t in [1_300, 1_100, 2_500, 1_200, 900] {
            s.note(t);
        }
        assert_eq!(s.longest_ms(2_600), 1_200);
        assert_eq!(s.longest_ms(5_000), 2_500);
        s.end(3_000);
        assert_eq!(s.longest_ms(9_000), 1_200);
        s.start(10_000);
        for k in 1..=10_000u64 {
            s.note(10_000 + 100 * k);
        }
        assert_eq!(s.longest_ms(1_010_050), 1_200);
        s.note(1_012_000);
        assert_eq!(s.longest_ms(1_012_000), 2_000);
    }
}
