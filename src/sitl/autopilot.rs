//! The own aircraft's simulated autopilot: physics, modes, the mission it
//! flies by itself, and what it does with setpoints and mode commands.
//!
//! Physics: [`super::airframe`], each flavour responding as its firmware's
//! controllers do with their published default parameters (ArduCopter's
//! jerk-limited input shaping at `WPNAV_ACCEL` / `PSC_JERK_XY`, PX4
//! OFFBOARD's unshaped velocity loop within `MPC_TILTMAX_AIR`, ArduPlane's
//! `RLL2SRV_TCONST` roll response within `ROLL_LIMIT_DEG` and TECS's
//! airspeed slewing), in the run's wind ([`super::wind`]): a plane flies its
//! airspeed through the air mass, a multicopter's loops hold its ground
//! velocity against it. A multicopter follows the setpoint's velocity
//! vector (not only its speed), and its yaw the yaw rate separately. The
//! own speed limits are the controller's, not the airframe's: a
//! multicopter can also stop and hover. Local NED frame, SI units, headings
//! clockwise from north; [`Autopilot::state`] carries the heading (where the
//! nose points, what `ATTITUDE.yaw` and `GLOBAL_POSITION_INT.hdg` report),
//! [`Autopilot::ground_velocity`] the velocity (`vx`, `vy`).
//!
//! Modes ([`FlightMode`]):
//! - AUTO flies the mission at top speed, each leg a Dubins path from where
//!   the aircraft is (along its track) to the active waypoint's position, at
//!   whatever heading it arrives (no firmware constrains it), followed on
//!   the ground track (a multicopter's velocity shaped at `WPNAV_ACCEL` and
//!   `WPNAV_JERK`, PX4 `MPC_ACC_HOR` and `MPC_JERK_AUTO`), planned again whenever the active
//!   waypoint changes or AUTO is entered. A waypoint is reached within
//!   [`crate::sim::ARRIVAL_RADIUS_M`]; after the last one it circles it.
//!   Waypoints are only reached in AUTO, as on ArduPilot and PX4: a daemon
//!   that flew the aircraft past one in GUIDED chooses where the mission
//!   resumes (`MAV_CMD_DO_SET_MISSION_CURRENT`).
//! - GUIDED / OFFBOARD on a multicopter follows the velocity `(vx, vy)`
//!   (its speed within the own limits) and the yaw rate of the latest
//!   setpoint of a control step; between steps the velocity is turned on at
//!   the yaw rate, as the daemon's keep-alives interpolated on its plan turn
//!   it (a keep-alive itself only keeps the stream alive, see
//!   [`Setpoint::keepalive`]: when it arrives is wall time). When no
//!   setpoint of any kind has taken effect for one control period, the
//!   velocity target stays as last heard and the yaw keeps its rate, as
//!   ArduCopter keeps both until `GUID_TIMEOUT`. The autopilot never goes
//!   back to AUTO by itself:
//!   - ArduCopter: [`GUID_TIMEOUT_MS`] (`GUID_TIMEOUT`, default 3 s) after the
//!     last setpoint it stops and hovers where it stopped, still in GUIDED
//!     (`ModeGuided::velaccel_control_run` in ArduCopter's `mode_guided.cpp`
//!     zeroes the velocity target and sets the yaw to HOLD), braking through
//!     the same shaping. Entered without a fresh setpoint, it stops at once
//!     (`ModeGuided::init` zeroes it too).
//!   - PX4 enters OFFBOARD only with [`PX4_OFFBOARD_MIN_SETPOINTS`] setpoints
//!     in the last second and [`COM_OF_LOSS_T_MS`] (`COM_OF_LOSS_T`, default
//!     1 s) after the last one takes the offboard-loss failsafe,
//!     `COM_OBL_RC_ACT` ([`COM_OBL_RC_ACT_DEFAULT`]: 0, Position mode, which
//!     with centred or absent sticks brakes and holds position; configurable,
//!     [`super::SitlOptions::px4_offboard_loss_mode`]).
//!   - A position target (`SET_POSITION_TARGET_GLOBAL_INT`, a ground
//!     station's "fly to here", or `MAV_CMD_DO_REPOSITION`) flies there at
//!     top speed through the position shaping (a square-root controller at
//!     the shaping's acceleration), stops and hovers there, with no timeout (ArduCopter's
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
//!   The heading is held as `ModeGuided::update` does: bank `guidedHeading`
//!   P (5000 cdeg/rad) times the error of the course over ground
//!   (`HEADING_TYPE_COURSE_OVER_GROUND`, what the daemon sends) or of the
//!   heading, within `atan(param3 / g)` and `ROLL_LIMIT_DEG`.
//!   The only 3 s timeouts there (`guided_state.last_forced_rpy_ms`,
//!   `last_forced_throttle_ms`) are for external roll, pitch and throttle,
//!   which the simulator does not take; nor does ArduPlane take velocity
//!   setpoints. Loiters fly at top speed (the cruise speed AUTO flies).
//!   Its path and circle laws act on the ground track, so that legs and
//!   loiters hold in wind, with the coordinated turn's bank for the track's
//!   rate at the ground speed, up to `ROLL_LIMIT_DEG` (not the own
//!   turn-rate limit, which binds the daemon, not L1).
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
//! where the daemon let go, where the real aircraft stays put. The hover
//! is held by the position loop, against the wind.
//!
//! Known limitations: the mission's speed is the encounter's top speed,
//! not `WPNAV_SPEED` / `AIRSPEED_CRUISE` / `MPC_XY_CRUISE`, and the
//! airspeed range the encounter's, not `AIRSPEED_MIN` / `_MAX` (the
//! encounter is what the daemon was told); a copter's AUTO legs are the
//! Dubins paths the daemon predicts, not ArduCopter's S-curves with their
//! corner acceleration; `MAV_CMD_GUIDED_CHANGE_SPEED`'s acceleration
//! (param3) is not applied; ArduPlane's L1 (`NAVL1_PERIOD`) is a pure
//! pursuit here.
//!
//! Every time here is simulated time in milliseconds; nothing reads a clock.

use std::collections::VecDeque;

use tracing::{debug, info, warn};

use super::airframe::{
    ARDUPLANE_GUIDED_HEADING_ACCEL_MIN_MPS2, ARDUPLANE_GUIDED_HEADING_P, ARDUPLANE_ROLL_LIMIT_DEG,
    Copter, CopterDemand, CopterTarget, G, Plane, PlaneDemand, Shaping, Yaw, bank_for,
};
use super::guidance::{Orbit, PathFollower};
use super::modes::{self, FlightMode};
use super::report::ModeChangeBy;
use crate::config::Autopilot as Flavour;
use crate::dubins::{DubinsError, DubinsPath};
use crate::link::dialect::{MavCmd, MavResult};
use crate::model::{Input, Limits, Point, State, Vector, wrap_angle};
use crate::sim::ARRIVAL_RADIUS_M;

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
    /// Direction of the commanded velocity `(vx, vy)`, rad; `None` for a
    /// nil one, or to take the course flown when it takes effect.
    pub course: Option<f64>,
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
    /// ArduPlane GUIDED: hold this course over ground (`over_ground`,
    /// `HEADING_TYPE_COURSE_OVER_GROUND`) or heading, rad, turning with at
    /// most `accel` m/s² (`param3`); `None` (`HEADING_TYPE_DEFAULT`) clears it.
    ChangeHeading {
        heading: Option<f64>,
        over_ground: bool,
        accel: f64,
        ack: AckTo,
    },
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
    /// Following a velocity setpoint: speed (m/s) along `course` (rad), and
    /// yaw rate (rad/s).
    Velocity {
        course: f64,
        speed: f64,
        yaw_rate: f64,
    },
}

/// The own aircraft's dynamics ([`super::airframe`]).
#[derive(Debug, Clone)]
enum Body {
    Copter(Copter),
    Plane(Plane),
}

fn unit(angle: f64) -> Vector {
    Vector::new(angle.cos(), angle.sin())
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
    body: Body,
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
    /// ArduPlane GUIDED: whether the latched course is over ground.
    heading_over_ground: bool,
    /// ArduPlane GUIDED: the latched course's turn acceleration, m/s².
    heading_accel: f64,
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
            body: Self::body_at(flavour, limits, start, Vector::zeros()),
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
            heading_over_ground: true,
            heading_accel: 0.0,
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

    /// The dynamics at `start`, at top speed, trimmed for `wind`.
    fn body_at(flavour: Flavour, limits: Limits, start: State, wind: Vector) -> Body {
        match flavour {
            Flavour::ArdupilotPlane => {
                Body::Plane(Plane::new(start, limits.speed_max, limits, wind))
            }
            f => Body::Copter(Copter::new(
                f == Flavour::Px4,
                start,
                limits.speed_max,
                wind,
            )),
        }
    }

    /// Trims the aircraft at its start for the wind there (a plane crabs
    /// so that its track is the start heading, a copter's velocity loop
    /// already holds against it): call before the first tick.
    pub fn trim_for_wind(&mut self, wind: Vector) {
        self.body = Self::body_at(self.flavour, self.limits, self.home, wind);
    }

    /// Position and heading (where the nose points: a copter's yaw, a
    /// plane's heading), as `ATTITUDE.yaw` and `GLOBAL_POSITION_INT.hdg`
    /// report it.
    pub fn state(&self) -> State {
        let (p, heading) = match &self.body {
            Body::Copter(c) => (c.position(), c.yaw()),
            Body::Plane(p) => (p.position(), p.heading()),
        };
        State::new(p.x, p.y, heading)
    }

    /// Position and course over ground (the yaw in a hover): what the path
    /// laws steer and new paths start from.
    fn track_state(&self) -> State {
        let (p, course) = match &self.body {
            Body::Copter(c) => (c.position(), c.course()),
            Body::Plane(p) => (p.position(), p.course()),
        };
        State::new(p.x, p.y, course)
    }

    /// Ground velocity (north, east), m/s: `GLOBAL_POSITION_INT.vx, vy`.
    pub fn ground_velocity(&self) -> Vector {
        match &self.body {
            Body::Copter(c) => c.velocity(),
            Body::Plane(p) => p.velocity(),
        }
    }

    /// Ground speed, m/s.
    pub fn speed(&self) -> f64 {
        self.ground_velocity().norm()
    }

    /// Rate of turn of the heading, rad/s (a copter's yaw rate).
    pub fn turn_rate(&self) -> f64 {
        match &self.body {
            Body::Copter(c) => c.yaw_rate(),
            Body::Plane(p) => p.turn_rate(),
        }
    }

    /// Bank angle, rad (right positive): `ATTITUDE.roll`.
    pub fn roll(&self) -> f64 {
        match &self.body {
            Body::Copter(c) => c.roll(),
            Body::Plane(p) => p.bank(),
        }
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
            let course = sp.course.unwrap_or(0.0)
                + flown.u * now.saturating_sub(sp.effective_ms) as f64 / 1000.0;
            GuidedTarget::Velocity {
                course: wrap_angle(course),
                speed: flown.v,
                yaw_rate: flown.u,
            }
        })
    }

    fn is_multicopter(&self) -> bool {
        self.flavour != Flavour::ArdupilotPlane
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
        let sp = self.with_course(sp);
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
        let sp = self.with_course(sp);
        self.heard(sp.effective_ms);
        self.guided_command(sp.effective_ms);
        if self.setpoint.is_none() {
            self.setpoint = Some(sp);
        }
    }

    /// A setpoint without a direction is flown along the course of now.
    fn with_course(&self, sp: Setpoint) -> Setpoint {
        Setpoint {
            course: Some(sp.course.unwrap_or(self.track_state().heading)),
            ..sp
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
            Command::ChangeHeading {
                heading,
                over_ground,
                accel,
                ack: to,
            } => {
                let result = self.plane_guided(now, |ap| {
                    ap.heading_target = heading;
                    ap.heading_over_ground = over_ground;
                    ap.heading_accel = if accel.is_finite() { accel } else { 0.0 };
                });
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
                    self.orbit = Some(Orbit::from_here(&self.track_state(), self.loiter_radius()));
                }
            }
            FlightMode::Rtl => {
                match DubinsPath::to_point(
                    self.track_state(),
                    self.home.position(),
                    self.cruise_radius(),
                ) {
                    Ok(path) => self.follower = Some(PathFollower::new(path)),
                    Err(e) => {
                        warn!(error = %e, "sitl: no path home; circling here");
                        self.orbit =
                            Some(Orbit::from_here(&self.track_state(), self.loiter_radius()));
                    }
                }
            }
            FlightMode::Guided => {
                self.silence.start(now);
                if !self.is_multicopter() {
                    self.orbit = Some(self.plane_guided_orbit(self.track_state().position()));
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
            Some(target) => {
                // To the point, at any arrival heading: neither ArduPilot's
                // WPNAV / L1 nor PX4's mission navigation constrains the
                // heading at a waypoint, and a pose target would make an
                // aircraft handed back beside its waypoint fly a loop.
                match DubinsPath::to_point(
                    self.track_state(),
                    target.position(),
                    self.cruise_radius(),
                ) {
                    Ok(path) => self.follower = Some(PathFollower::new(path)),
                    Err(e) => {
                        warn!(error = %e, "sitl: no Dubins path to the waypoint; holding course")
                    }
                }
            }
            None => {
                let centre = self
                    .targets
                    .last()
                    .map_or(self.track_state().position(), State::position);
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
                    .is_some_and(|t| self.track_state().distance_to(t) <= ARRIVAL_RADIUS_M);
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
                    && self.track_state().distance_to(&self.home) <= ARRIVAL_RADIUS_M =>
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

    /// What a multicopter's mode asks of its controllers at `now`.
    fn copter_demand(&mut self, now: u64) -> CopterDemand {
        // Stop, hold the point, hold the yaw (GUIDED's timeout sets AutoYaw
        // HOLD; LOITER and Position mode yaw only on the sticks).
        let hold = CopterDemand {
            target: CopterTarget::Velocity {
                v: Vector::zeros(),
                a: Vector::zeros(),
            },
            shaping: Shaping::Guided,
            yaw: Yaw::Rate(0.0),
        };
        match self.mode {
            FlightMode::Guided => {
                if let Some(f) = self.fly_to {
                    return self.copter_to(f.target);
                }
                let fresh = self.fresh(now);
                let timeout = GUID_TIMEOUT_MS + self.accounting_lag_ms();
                let timed_out = self.flavour == Flavour::ArdupilotCopter
                    && self
                        .heard_ms
                        .is_none_or(|h| now.saturating_sub(h) > timeout);
                match self.setpoint {
                    Some(sp) if fresh => self.copter_velocity(sp, now),
                    // The last velocity target, as it was last heard, until
                    // GUID_TIMEOUT (PX4 leaves OFFBOARD before it matters);
                    // the yaw keeps its rate, as ArduCopter's AutoYaw does.
                    Some(sp) if !timed_out => {
                        let last = self.heard_ms.map_or(now, |h| h.min(now));
                        self.copter_velocity(sp, last)
                    }
                    _ => hold,
                }
            }
            FlightMode::Land => hold,
            FlightMode::Loiter | FlightMode::PositionHold => match self.fly_to {
                Some(f) => self.copter_to(f.target),
                None => hold,
            },
            _ => {
                let v = self.path_speed();
                let track = self.track_state();
                let u = self
                    .path_turn_rate(&track, v)
                    .clamp(-self.limits.turn_rate_max, self.limits.turn_rate_max);
                let along = unit(track.heading);
                let right = Vector::new(-along.y, along.x);
                CopterDemand {
                    target: CopterTarget::Velocity {
                        v: along * v,
                        a: right * (v * u),
                    },
                    shaping: Shaping::Auto,
                    yaw: Yaw::FaceTravel,
                }
            }
        }
    }

    /// The velocity of setpoint `sp` at `at`: its speed and turn rate
    /// within the own limits, its direction turned on at its turn rate from
    /// when it took effect, as the daemon's keep-alives (interpolated on
    /// its plan) turn it; they are not flown themselves, since when they
    /// arrive is wall time.
    fn copter_velocity(&self, sp: Setpoint, at: u64) -> CopterDemand {
        let flown = self.limits.clamp(Input::new(sp.speed, sp.yaw_rate));
        let course =
            sp.course.unwrap_or(0.0) + flown.u * at.saturating_sub(sp.effective_ms) as f64 / 1000.0;
        let shaping = if self.flavour == Flavour::Px4 {
            Shaping::Direct
        } else {
            Shaping::Guided
        };
        CopterDemand {
            target: CopterTarget::Velocity {
                v: unit(course) * flown.v,
                a: Vector::zeros(),
            },
            shaping,
            yaw: Yaw::Rate(flown.u),
        }
    }

    /// A multicopter flying to `target` and holding there, at most at top
    /// speed.
    fn copter_to(&self, target: Point) -> CopterDemand {
        CopterDemand {
            target: CopterTarget::Point {
                at: target,
                speed: self.limits.speed_max,
            },
            shaping: Shaping::Guided,
            yaw: Yaw::FaceTravel,
        }
    }

    /// The speed a path or circle is flown at: the lowest in a hold (and
    /// on the circle at the end), else the top (the mission's cruise).
    fn path_speed(&self) -> f64 {
        let slow = matches!(self.mode, FlightMode::Loiter | FlightMode::PositionHold)
            || (self.follower.is_none() && self.orbit.is_some());
        if slow {
            self.limits.speed_min
        } else {
            self.limits.speed_max
        }
    }

    /// The turn rate of the track that follows the path or circle.
    fn path_turn_rate(&mut self, track: &State, speed: f64) -> f64 {
        if let Some(f) = self.follower.as_mut() {
            f.turn_rate(track, speed)
        } else if let Some(o) = self.orbit {
            o.turn_rate(track, speed)
        } else {
            0.0
        }
    }

    /// What a plane's mode asks of it: an airspeed and a bank angle. The
    /// path and circle laws act on the ground track (course and ground
    /// speed), as L1 does, so that they hold in wind; the bank is the
    /// coordinated turn's for the track's rate at the ground speed.
    fn plane_demand(&mut self) -> PlaneDemand {
        let track = self.track_state();
        let ground_speed = self.speed();
        match self.mode {
            FlightMode::Guided => {
                let airspeed = self.plane_speed.unwrap_or(self.limits.speed_max);
                let bank = match (self.heading_target, self.orbit) {
                    (Some(h), _) => self.plane_heading_bank(h),
                    (None, Some(o)) => bank_for(ground_speed, o.turn_rate(&track, ground_speed)),
                    (None, None) => 0.0,
                };
                PlaneDemand { airspeed, bank }
            }
            _ => {
                let airspeed = self.path_speed();
                let u = self.path_turn_rate(&track, ground_speed);
                PlaneDemand {
                    airspeed,
                    bank: bank_for(ground_speed, u),
                }
            }
        }
    }

    /// ArduPlane GUIDED's heading hold (`ModeGuided::update`): bank
    /// `guidedHeading` P times the error of the course over ground (or of
    /// the heading), within the command's acceleration's bank and
    /// `ROLL_LIMIT_DEG`.
    fn plane_heading_bank(&self, target: f64) -> f64 {
        let (course, heading) = match &self.body {
            Body::Plane(p) => (p.course(), p.heading()),
            Body::Copter(c) => (c.course(), c.yaw()),
        };
        let flown = if self.heading_over_ground {
            course
        } else {
            heading
        };
        let error = wrap_angle(target - flown);
        let accel = self
            .heading_accel
            .max(ARDUPLANE_GUIDED_HEADING_ACCEL_MIN_MPS2);
        let limit = (accel / G)
            .atan()
            .min(ARDUPLANE_ROLL_LIMIT_DEG.to_radians());
        let p = (ARDUPLANE_GUIDED_HEADING_P / 100.0).to_radians();
        (p * error).clamp(-limit, limit)
    }

    /// Flies from `now` for `dt_s` seconds in `wind` (m/s, north, east).
    pub fn integrate(&mut self, now: u64, dt_s: f64, wind: Vector) {
        if self.is_multicopter() {
            let demand = self.copter_demand(now);
            if let Body::Copter(c) = &mut self.body {
                c.step(demand, wind, dt_s);
            }
        } else {
            let demand = self.plane_demand();
            if let Body::Plane(p) = &mut self.body {
                p.step(demand, wind, dt_s);
            }
        }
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
            ap.integrate(t, 0.1, Vector::zeros());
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
                course: None,
                yaw_rate: 0.05,
                keepalive: false,
            });
            run(&mut ap, k * 1_000, (k + 1) * 1_000);
        }
        assert!((ap.turn_rate() - 0.05).abs() < 1e-3);
        assert!((ap.speed() - 7.0).abs() < 0.05);
        // The last setpoint, at 9 s, is stale after 10 s: the aircraft holds
        // the velocity target as last heard until GUID_TIMEOUT, 3 s after
        // that setpoint, and the yaw keeps turning (ArduCopter's AutoYaw
        // holds its rate until the timeout).
        // (The velocity settles on the held target with the shaping's lag.)
        let events = run(&mut ap, 10_000, 11_000);
        assert_eq!(events, vec![]);
        let course = |ap: &Autopilot| ap.ground_velocity().y.atan2(ap.ground_velocity().x);
        let held = course(&ap);
        let events = run(&mut ap, 11_000, 12_000);
        assert_eq!(events, vec![]);
        assert!((course(&ap) - held).abs() < 0.01, "the velocity is held");
        assert!((ap.turn_rate() - 0.05).abs() < 1e-3, "{}", ap.turn_rate());
        assert!((ap.speed() - 7.0).abs() < 0.05);
        let let_go = ap.state();
        // At 12 s it brakes at WPNAV_ACCEL with PSC_JERK_XY (7 m/s: 9.8 m
        // at the acceleration, about 0.25 s more of 7 m/s for the jerk and
        // the square-root controller's last approach) and hovers there: no
        // mode change, ever.
        let events = run(&mut ap, 12_000, 20_000);
        assert_eq!(events, vec![]);
        // (The square-root controller's last approach is exponential.)
        assert!(ap.speed() < 1e-3, "{}", ap.speed());
        assert_eq!(ap.turn_rate(), 0.0);
        let stopped = ap.state();
        let braking = stopped.distance_to(&let_go);
        // A tick at 7 m/s (the timeout is passed after 12.0 s), then the
        // braking distance.
        assert!((11.0..13.5).contains(&braking), "{braking} m");
        let events = run(&mut ap, 20_000, 300_000);
        assert_eq!(events, vec![]);
        assert_eq!(ap.mode(), FlightMode::Guided);
        assert!(ap.state().distance_to(&stopped) < 0.01, "it drifted");
        assert_eq!(ap.longest_guided_silence_ms(300_000), 291_000);
        // Setpoints again: it gets going from the hover, its acceleration
        // ramping at PSC_JERK_XY (2.5 m/s² after 0.5 s), then at
        // WPNAV_ACCEL: 1.9 m/s after a second, 8 m/s some 5 s later.
        stream(&mut ap, 300_000, 301_000, 8.0, 0.0);
        assert!((ap.speed() - 1.875).abs() < 0.1, "{}", ap.speed());
        stream(&mut ap, 301_000, 307_000, 8.0, 0.0);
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
        assert!(ap.speed() < 1e-6, "{}", ap.speed());
        // 9 m/s braked at WPNAV_ACCEL: 16.2 m, plus about 0.25 s of 9 m/s
        // for PSC_JERK_XY's ramp and the last approach, plus a tick.
        let d = ap.state().distance_to(&entered);
        assert!((17.0..20.0).contains(&d), "{d} m");
        assert_eq!(ap.mode(), FlightMode::Guided);
    }

    fn setpoint(stamp_ms: u64, yaw_rate: f64, keepalive: bool) -> Setpoint {
        Setpoint {
            stamp_ms,
            effective_ms: stamp_ms + 100,
            speed: 8.0,
            course: None,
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
        // Without more the setpoint goes stale at 6.1 s: the velocity is
        // held, and the yaw turns on until GUID_TIMEOUT (3 s and the
        // period the accounting lags after 4.1 s), then stops.
        run(&mut ap, 6_000, 7_000);
        assert_eq!(ap.mode(), FlightMode::Guided);
        assert!((ap.turn_rate() + 0.08).abs() < 1e-3, "{}", ap.turn_rate());
        run(&mut ap, 7_000, 9_500);
        assert_eq!(ap.turn_rate(), 0.0);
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
            over_ground: true,
            accel: 0.9,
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
                course: None,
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
                course: None,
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
        assert!(ap.speed() < 1e-6, "{}", ap.speed());
        // 8 m/s braked at MPC_ACC_HOR: 10.7 m, plus about 0.4 s of 8 m/s
        // for MPC_JERK_AUTO's ramp and the last approach.
        let d = ap.state().distance_to(&lost);
        assert!((12.0..15.0).contains(&d), "{d} m");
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
            ap.integrate(t, 0.1, Vector::zeros());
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
                over_ground: true,
                accel: 0.9,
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
                over_ground: true,
                accel: 0.9,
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
                course: None,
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
        assert!(ap.speed() < 1e-6, "{}", ap.speed());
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
            course: None,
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
            ap.integrate(t, 0.1, Vector::zeros());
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

    fn run_in_wind(ap: &mut Autopilot, from: u64, to: u64, wind: Vector) -> Vec<Event> {
        let mut events = Vec::new();
        let mut t = from;
        while t < to {
            events.extend(ap.update(t));
            ap.integrate(t, 0.1, wind);
            t += 100;
        }
        events
    }

    #[test]
    fn in_wind_a_plane_crabs_flies_its_mission_and_loiters_over_the_ground() {
        // 4 m/s from the west on a 6-9 m/s aircraft.
        let wind = Vector::new(0.0, 4.0);
        let mut ap = Autopilot::new(
            Flavour::ArdupilotPlane,
            OWNSHIP_LIMITS,
            State::new(0.0, 0.0, 0.0),
            vec![
                State::new(800.0, 300.0, 0.0),
                State::new(300.0, -600.0, 3.0),
            ],
            1_000,
            FlightMode::Auto,
            false,
        )
        .unwrap();
        ap.trim_for_wind(wind);
        // Heading and track differ; GLOBAL_POSITION_INT reports the ground
        // velocity, the air velocity plus the wind.
        let g = ap.ground_velocity();
        assert!(g.y.abs() < 1e-9 && ap.state().heading < -0.4, "{g:?}");
        let events = run_in_wind(&mut ap, 0, 600_000, wind);
        assert!(
            events.contains(&Event::ItemReached { seq: 1 }),
            "{events:?}"
        );
        assert!(events.contains(&Event::MissionComplete), "{events:?}");
        // GUIDED: the loiter about the entry point holds over the ground.
        let entry = ap.state().position();
        ap.apply_command(600_000, set_mode(15));
        run_in_wind(&mut ap, 600_000, 900_000, wind);
        let radius = LOITER_RADIUS_FACTOR * OWNSHIP_LIMITS.turn_radius(9.0);
        let mut far: f64 = 0.0;
        let mut t = 900_000;
        while t < 1_000_000 {
            run_in_wind(&mut ap, t, t + 100, wind);
            far = far.max((ap.state().position() - entry).norm());
            t += 100;
        }
        assert!(far < radius + 40.0, "{far} m from the guided point");
        // Never banked past ROLL_LIMIT_DEG.
        assert!(ap.roll().abs() <= ARDUPLANE_ROLL_LIMIT_DEG.to_radians() + 1e-9);
    }

    #[test]
    fn in_wind_a_copter_hovers_on_its_point() {
        let wind = Vector::new(3.0, -2.0);
        let mut ap = copter(vec![State::new(5_000.0, 0.0, 0.0)]);
        ap.trim_for_wind(wind);
        run_in_wind(&mut ap, 0, 5_000, wind);
        ap.apply_command(5_000, set_mode(5));
        run_in_wind(&mut ap, 5_000, 30_000, wind);
        let held = ap.state().position();
        run_in_wind(&mut ap, 30_000, 120_000, wind);
        assert!((ap.state().position() - held).norm() < 0.05);
        assert!(ap.speed() < 0.01, "{}", ap.speed());
        // A gust it was not trimmed for pushes it, and the loop brings it back.
        run_in_wind(&mut ap, 120_000, 125_000, wind + Vector::new(3.0, 0.0));
        let pushed = (ap.state().position() - held).norm();
        assert!(pushed > 0.02, "{pushed}");
        run_in_wind(&mut ap, 125_000, 200_000, wind);
        assert!((ap.state().position() - held).norm() < 0.1);
    }
}
