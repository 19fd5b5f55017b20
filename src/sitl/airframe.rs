//! The own aircraft's flight dynamics, as each autopilot's controllers
//! make it respond: what `autopilot` asks of it (a velocity or a point for a
//! multicopter, an airspeed and a bank angle for a plane) becomes motion
//! through the firmware's published default limits, never faster.
//!
//! - **ArduCopter** (`AC_PosControl`, as GUIDED and AUTO drive it): the
//!   request goes through the kinematic input shaping of
//!   `shape_vel_accel_xy` (a square-root controller on the velocity error
//!   whose acceleration is limited to `WPNAV_ACCEL` and whose change of
//!   acceleration is limited to `PSC_JERK_XY` in GUIDED, `WPNAV_JERK` in
//!   AUTO); the resulting desired trajectory (position, velocity,
//!   acceleration) is then tracked by the position P (`PSC_POSXY_P`) and
//!   velocity PI (`PSC_VELXY_P`, `_I`, `_IMAX`) loops with their output
//!   limited by the lean angle (`ANGLE_MAX`). Its jerk limit is chosen below
//!   what its attitude controller can follow (`set_max_speed_accel_NE_m`
//!   caps it by the attitude limits), so the lean is taken to follow its
//!   target. Yaw slews at `ATC_ACCEL_Y_MAX` up to `ATC_SLEW_YAW`.
//! - **PX4** OFFBOARD velocity setpoints bypass the trajectory generator
//!   (they go straight to `PositionControl::_velocityControl`; PX4 issue
//!   #27612, PR #20323): the velocity PI loop (`MPC_XY_VEL_P_ACC`,
//!   `_I_ACC`) with its output limited by the tilt (`MPC_TILTMAX_AIR`), the
//!   attitude following with the time constant `1 / MC_ROLL_P`. Its other
//!   modes (Hold, Position mode, the mission) are shaped as ArduCopter's are
//!   with `MPC_ACC_HOR` and `MPC_JERK_AUTO` (Position mode's own stick
//!   braking, `MPC_JERK_MAX`, is not modelled).
//! - **ArduPlane**: the bank angle follows its demand with the first-order
//!   `RLL2SRV_TCONST` (`RLL2SRV_RMAX` is 0 by default: no roll-rate limit),
//!   within `ROLL_LIMIT_DEG`; the heading turns at `g tan(bank) / V`; TECS
//!   slews the airspeed demand at half the climb and sink energy rates
//!   (`TECS_CLMB_MAX`, `TECS_SINK_MIN`, as `AP_TECS::_update_speed_demand`)
//!   and removes the rest of the error with `TECS_TIME_CONST`.
//!
//! Wind: a plane flies its airspeed through the air mass (ground velocity
//! = air velocity + wind, heading and track differ). A multicopter's
//! position and velocity loops regulate ground velocity; the wind reaches
//! it as a drag acceleration [`COPTER_DRAG_PER_S`] times the wind, which
//! the velocity loop's integrator cancels with its own lag (trimmed for
//! the wind at the start, as an aircraft already flying in it is).
//!
//! Integration: fixed substeps of [`SUBSTEP_S`] inside each simulator tick,
//! so the response is the same at any tick and any speed-up. Local NED,
//! SI units, headings clockwise from north. Every input is checked: a
//! non-finite request is taken as zero, never flown.
//!
//! Known limitations: flat (no altitude, no climb energy); no stick input;
//! the attitude is not simulated beyond the lags named above; the
//! multicopter's drag is linear and the same in every direction.

use crate::model::{Limits, Point, State, Vector, wrap_angle};

/// Standard gravity, m/s².
pub const G: f64 = 9.806_65;
/// The dynamics' own step inside a simulator tick, s.
pub const SUBSTEP_S: f64 = 0.01;

/// ArduCopter `WPNAV_ACCEL` default, 250 cm/s² (`AC_WPNav.h`
/// `WPNAV_ACCELERATION_MS`): the horizontal acceleration limit of GUIDED
/// (`ModeGuided::pva_control_start` sets it) and of AUTO, m/s².
pub const ARDUCOPTER_WPNAV_ACCEL_MPS2: f64 = 2.5;
/// ArduCopter `WPNAV_JERK` default, 1 m/s³: the jerk of AUTO's legs, m/s³.
pub const ARDUCOPTER_WPNAV_JERK_MPS3: f64 = 1.0;
/// ArduCopter `PSC_JERK_XY` default, 5 m/s³ (`AC_PosControl.h`
/// `POSCONTROL_JERK_NE_MSSS`): the jerk of the input shaping in GUIDED, m/s³.
pub const ARDUCOPTER_PSC_JERK_XY_MPS3: f64 = 5.0;
/// ArduCopter `PSC_POSXY_P` default (`POSCONTROL_POS_XY_P`), 1/s.
pub const ARDUCOPTER_PSC_POSXY_P: f64 = 1.0;
/// ArduCopter `PSC_VELXY_P` default (`POSCONTROL_VEL_XY_P`), 1/s.
pub const ARDUCOPTER_PSC_VELXY_P: f64 = 2.0;
/// ArduCopter `PSC_VELXY_I` default (`POSCONTROL_VEL_XY_I`), 1/s².
pub const ARDUCOPTER_PSC_VELXY_I: f64 = 1.0;
/// ArduCopter `PSC_VELXY_D` default (`POSCONTROL_VEL_XY_D`), s.
pub const ARDUCOPTER_PSC_VELXY_D: f64 = 0.25;
/// ArduCopter `PSC_VELXY_FLTD` default (`POSCONTROL_VEL_XY_FILT_D_HZ`),
/// 5 Hz: the D term's filter.
pub const ARDUCOPTER_PSC_VELXY_FLTD_HZ: f64 = 5.0;
/// ArduCopter `PSC_VELXY_IMAX` default, 1000 cm/s², m/s².
pub const ARDUCOPTER_PSC_VELXY_IMAX_MPS2: f64 = 10.0;
/// ArduCopter `ANGLE_MAX` default, 30° (`AC_ATTITUDE_CONTROL_ANGLE_MAX_DEFAULT`).
pub const ARDUCOPTER_ANGLE_MAX_DEG: f64 = 30.0;
/// ArduCopter `ATC_SLEW_YAW` default, 6000 cdeg/s: what limits a GUIDED
/// yaw rate (`ATC_RATE_Y_MAX` is 0, disabled, by default), deg/s.
pub const ARDUCOPTER_ATC_SLEW_YAW_DEGS: f64 = 60.0;
/// ArduCopter `ATC_ACCEL_Y_MAX` default, 27000 cdeg/s², deg/s².
pub const ARDUCOPTER_ATC_ACCEL_Y_MAX_DEGSS: f64 = 270.0;
/// ArduCopter `ATC_ANG_YAW_P` default, 4.5 1/s: turning to face the travel.
pub const ARDUCOPTER_ATC_ANG_YAW_P: f64 = 4.5;

/// PX4 `MPC_ACC_HOR` default, 3 m/s²: its Hold, Position mode and mission
/// trajectories (not OFFBOARD velocity), m/s².
pub const PX4_MPC_ACC_HOR_MPS2: f64 = 3.0;
/// PX4 `MPC_JERK_AUTO` default, 4 m/s³, m/s³.
pub const PX4_MPC_JERK_AUTO_MPS3: f64 = 4.0;
/// PX4 `MPC_XY_P` default, 0.95 1/s.
pub const PX4_MPC_XY_P: f64 = 0.95;
/// PX4 `MPC_XY_VEL_P_ACC` default, 1.8 1/s.
pub const PX4_MPC_XY_VEL_P_ACC: f64 = 1.8;
/// PX4 `MPC_XY_VEL_I_ACC` default, 0.4 1/s².
pub const PX4_MPC_XY_VEL_I_ACC: f64 = 0.4;
/// PX4 `MPC_XY_VEL_D_ACC` default, 0.2 s.
pub const PX4_MPC_XY_VEL_D_ACC: f64 = 0.2;
/// PX4 `MPC_TILTMAX_AIR` default, 45°.
pub const PX4_MPC_TILTMAX_AIR_DEG: f64 = 45.0;
/// PX4 `MC_ROLL_P` default, 6.5 1/s: the attitude follows with `1 / MC_ROLL_P`.
pub const PX4_MC_ROLL_P: f64 = 6.5;
/// PX4 `MC_YAW_P` default, 2.8 1/s.
pub const PX4_MC_YAW_P: f64 = 2.8;
/// PX4 `MPC_YAWRAUTO_MAX` default, 45 deg/s.
pub const PX4_MPC_YAWRAUTO_MAX_DEGS: f64 = 45.0;

/// ArduPlane `ROLL_LIMIT_DEG` default, 45° (`ArduPlane/config.h`).
pub const ARDUPLANE_ROLL_LIMIT_DEG: f64 = 45.0;
/// ArduPlane `RLL2SRV_TCONST` default, 0.5 s: demanded to achieved bank.
pub const ARDUPLANE_RLL2SRV_TCONST_S: f64 = 0.5;
/// ArduPlane `g2.guidedHeading` P default, 5000 cdeg of bank per rad of
/// heading error (`Parameters.h`; its I and D are 0).
pub const ARDUPLANE_GUIDED_HEADING_P: f64 = 5000.0;
/// ArduPlane floor of `MAV_CMD_GUIDED_CHANGE_HEADING`'s acceleration
/// (`MAX(param3, 0.05)`), m/s².
pub const ARDUPLANE_GUIDED_HEADING_ACCEL_MIN_MPS2: f64 = 0.05;
/// ArduPlane `TECS_CLMB_MAX` default, 5 m/s.
pub const ARDUPLANE_TECS_CLMB_MAX_MPS: f64 = 5.0;
/// ArduPlane `TECS_SINK_MIN` default, 2 m/s.
pub const ARDUPLANE_TECS_SINK_MIN_MPS: f64 = 2.0;
/// ArduPlane `TECS_TIME_CONST` default, 5 s.
pub const ARDUPLANE_TECS_TIME_CONST_S: f64 = 5.0;

/// The simulator's own multicopter drag, 1/s: linear, so that at
/// `ANGLE_MAX` (30°) a copter of this size would reach about 14 m/s. Not
/// an autopilot parameter: it only sets how hard the wind pushes.
pub const COPTER_DRAG_PER_S: f64 = 0.4;

/// Below this ground speed a multicopter's course is its yaw, m/s.
const COURSE_MIN_SPEED_MPS: f64 = 0.5;

/// `AP_Math`'s `sqrt_controller`: proportional near zero, the square root
/// of twice the limit times the error beyond, never past the error in one
/// step.
pub fn sqrt_controller(error: f64, p: f64, second_order_limit: f64, dt: f64) -> f64 {
    let rate = if second_order_limit <= 0.0 {
        error * p
    } else if p <= 0.0 {
        error.signum() * (2.0 * second_order_limit * error.abs()).sqrt()
    } else {
        let linear = second_order_limit / (p * p);
        if error.abs() > linear {
            error.signum() * (2.0 * second_order_limit * (error.abs() - linear / 2.0)).sqrt()
        } else {
            error * p
        }
    };
    if dt > 0.0 {
        rate.clamp(-error.abs() / dt, error.abs() / dt)
    } else {
        rate
    }
}

fn limit_length(v: Vector, max: f64) -> Vector {
    let n = v.norm();
    if n > max && n > 0.0 { v * (max / n) } else { v }
}

fn finite_or_zero(v: Vector) -> Vector {
    if v.x.is_finite() && v.y.is_finite() {
        v
    } else {
        Vector::zeros()
    }
}

fn unit(angle: f64) -> Vector {
    Vector::new(angle.cos(), angle.sin())
}

/// Which of the firmware's controllers a multicopter request goes through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Shaping {
    /// GUIDED's input shaping (ArduCopter: `WPNAV_ACCEL`, `PSC_JERK_XY`;
    /// PX4's position targets: `MPC_ACC_HOR`, `MPC_JERK_AUTO`).
    Guided,
    /// The mission's (ArduCopter `WPNAV_ACCEL`, `WPNAV_JERK`; PX4
    /// `MPC_ACC_HOR`, `MPC_JERK_AUTO`).
    Auto,
    /// PX4 OFFBOARD velocity: straight to the velocity loop.
    Direct,
}

/// What a multicopter is asked to follow.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum CopterTarget {
    /// A ground velocity (m/s) with a feed-forward acceleration (m/s²).
    Velocity { v: Vector, a: Vector },
    /// A point to fly to and hold, at most at `speed` m/s.
    Point { at: Point, speed: f64 },
}

/// What a multicopter's yaw does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Yaw {
    /// Turn at this rate, rad/s.
    Rate(f64),
    /// Face the direction of travel (ArduCopter `WP_YAW_BEHAVIOR` default,
    /// PX4 `MPC_YAW_MODE` default); hold it in a hover.
    FaceTravel,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CopterDemand {
    pub target: CopterTarget,
    pub shaping: Shaping,
    pub yaw: Yaw,
}

/// A multicopter flavour's controller constants.
#[derive(Debug, Clone, Copy)]
struct CopterTuning {
    accel_max: f64,
    guided_jerk: f64,
    auto_jerk: f64,
    pos_p: f64,
    vel_p: f64,
    vel_i: f64,
    vel_d: f64,
    /// PX4 takes its D term on the measured velocity's rate (no kick at a
    /// setpoint step), ArduCopter on the error's (its target is shaped).
    d_on_measurement: bool,
    vel_imax: f64,
    lean_accel: f64,
    /// The attitude's time constant, when it is slower than its input.
    attitude_tau: Option<f64>,
    yaw_p: f64,
    yaw_rate_max: f64,
    yaw_accel_max: Option<f64>,
}

impl CopterTuning {
    const ARDUCOPTER: CopterTuning = CopterTuning {
        accel_max: ARDUCOPTER_WPNAV_ACCEL_MPS2,
        guided_jerk: ARDUCOPTER_PSC_JERK_XY_MPS3,
        auto_jerk: ARDUCOPTER_WPNAV_JERK_MPS3,
        pos_p: ARDUCOPTER_PSC_POSXY_P,
        vel_p: ARDUCOPTER_PSC_VELXY_P,
        vel_i: ARDUCOPTER_PSC_VELXY_I,
        vel_d: ARDUCOPTER_PSC_VELXY_D,
        d_on_measurement: false,
        vel_imax: ARDUCOPTER_PSC_VELXY_IMAX_MPS2,
        lean_accel: 5.661_686, // G tan(ANGLE_MAX 30°)
        attitude_tau: None,
        yaw_p: ARDUCOPTER_ATC_ANG_YAW_P,
        yaw_rate_max: ARDUCOPTER_ATC_SLEW_YAW_DEGS * std::f64::consts::PI / 180.0,
        yaw_accel_max: Some(ARDUCOPTER_ATC_ACCEL_Y_MAX_DEGSS * std::f64::consts::PI / 180.0),
    };

    const PX4: CopterTuning = CopterTuning {
        accel_max: PX4_MPC_ACC_HOR_MPS2,
        guided_jerk: PX4_MPC_JERK_AUTO_MPS3,
        auto_jerk: PX4_MPC_JERK_AUTO_MPS3,
        pos_p: PX4_MPC_XY_P,
        vel_p: PX4_MPC_XY_VEL_P_ACC,
        vel_i: PX4_MPC_XY_VEL_I_ACC,
        vel_d: PX4_MPC_XY_VEL_D_ACC,
        d_on_measurement: true,
        // PX4 bounds the integrator by the tilt, as its output.
        vel_imax: G,
        lean_accel: G, // G tan(MPC_TILTMAX_AIR 45°)
        attitude_tau: Some(1.0 / PX4_MC_ROLL_P),
        yaw_p: PX4_MC_YAW_P,
        yaw_rate_max: PX4_MPC_YAWRAUTO_MAX_DEGS * std::f64::consts::PI / 180.0,
        yaw_accel_max: None,
    };
}

/// A multicopter's horizontal state: the firmware's desired trajectory and
/// the aircraft following it.
#[derive(Debug, Clone)]
pub(crate) struct Copter {
    tuning: CopterTuning,
    p: Point,
    v: Vector,
    /// The acceleration flown (the lean's), m/s².
    a: Vector,
    /// The shaped desired trajectory (`_pos_desired`, `_vel_desired`,
    /// `_accel_desired`).
    p_d: Point,
    v_d: Vector,
    a_d: Vector,
    /// The velocity loop's integrator, m/s².
    integ: Vector,
    /// The velocity error of the last substep, for the D term, m/s.
    last_err: Vector,
    /// The D term's filtered rate of the error, m/s².
    err_rate: Vector,
    yaw: f64,
    yaw_rate: f64,
}

impl Copter {
    /// ArduCopter's (`px4` false) or PX4's, at `start` flying `speed` m/s
    /// along its heading, trimmed for `wind`.
    pub fn new(px4: bool, start: State, speed: f64, wind: Vector) -> Self {
        let tuning = if px4 {
            CopterTuning::PX4
        } else {
            CopterTuning::ARDUCOPTER
        };
        let speed = if speed.is_finite() { speed } else { 0.0 };
        let v = unit(start.heading) * speed;
        Self {
            tuning,
            p: start.position(),
            v,
            a: Vector::zeros(),
            p_d: start.position(),
            v_d: v,
            a_d: Vector::zeros(),
            integ: -finite_or_zero(wind) * COPTER_DRAG_PER_S,
            last_err: Vector::zeros(),
            err_rate: Vector::zeros(),
            yaw: start.heading,
            yaw_rate: 0.0,
        }
    }

    pub fn position(&self) -> Point {
        self.p
    }

    pub fn velocity(&self) -> Vector {
        self.v
    }

    pub fn yaw(&self) -> f64 {
        self.yaw
    }

    pub fn yaw_rate(&self) -> f64 {
        self.yaw_rate
    }

    /// The course over ground, or the yaw in a hover.
    pub fn course(&self) -> f64 {
        if self.v.norm() >= COURSE_MIN_SPEED_MPS {
            self.v.y.atan2(self.v.x)
        } else {
            self.yaw
        }
    }

    /// The bank angle the flown acceleration needs, rad (right positive).
    pub fn roll(&self) -> f64 {
        let right = Vector::new(-self.yaw.sin(), self.yaw.cos());
        (self.a.dot(&right) / G).atan()
    }

    /// Flies `dt` seconds of `demand` in `wind` (m/s, north, east).
    pub fn step(&mut self, demand: CopterDemand, wind: Vector, dt: f64) {
        let wind = finite_or_zero(wind);
        let n = substeps(dt);
        let h = dt / n as f64;
        for _ in 0..n {
            self.substep(&demand, wind, h);
        }
    }

    fn substep(&mut self, demand: &CopterDemand, wind: Vector, h: f64) {
        let t = self.tuning;
        // Move: the desired trajectory on its own acceleration, the
        // aircraft on the one it flies plus the wind's push.
        let push = wind * COPTER_DRAG_PER_S;
        self.p_d += self.v_d * h + self.a_d * (0.5 * h * h);
        self.v_d += self.a_d * h;
        let a = self.a + push;
        self.p += self.v * h + a * (0.5 * h * h);
        self.v += a * h;

        let velocity_target = if demand.shaping == Shaping::Direct {
            // No trajectory: the velocity loop alone, from where it is.
            let v = match demand.target {
                CopterTarget::Velocity { v, .. } => finite_or_zero(v),
                CopterTarget::Point { .. } => Vector::zeros(),
            };
            self.p_d = self.p;
            self.v_d = v;
            self.a_d = Vector::zeros();
            v
        } else {
            let jerk = if demand.shaping == Shaping::Auto {
                t.auto_jerk
            } else {
                t.guided_jerk
            };
            let (v_in, a_in) = match demand.target {
                CopterTarget::Velocity { v, a } => (finite_or_zero(v), finite_or_zero(a)),
                CopterTarget::Point { at, speed } => {
                    let e = finite_or_zero(at - self.p_d);
                    let d = e.norm();
                    let speed = if speed.is_finite() {
                        speed.max(0.0)
                    } else {
                        0.0
                    };
                    let v = if d > 0.0 {
                        let s = sqrt_controller(d, 0.5 * jerk / t.accel_max, t.accel_max, h);
                        e * (s.min(speed) / d)
                    } else {
                        Vector::zeros()
                    };
                    (v, Vector::zeros())
                }
            };
            self.shape(v_in, a_in, jerk, h);
            self.v_d + (self.p_d - self.p) * t.pos_p
        };

        // The velocity PID, limited by the lean; the integrator stops while
        // the output is saturated the way it would grow (anti-windup, as
        // both firmwares have), and the D term acts on the velocity error's
        // rate.
        let err = velocity_target - self.v;
        let d = if t.d_on_measurement {
            -(self.a + push) * t.vel_d
        } else {
            let rc = 1.0 / (std::f64::consts::TAU * ARDUCOPTER_PSC_VELXY_FLTD_HZ);
            let raw = (err - self.last_err) / h;
            self.err_rate += (raw - self.err_rate) * (h / (h + rc));
            self.err_rate * t.vel_d
        };
        self.last_err = err;
        let unlimited = self.a_d + err * t.vel_p + self.integ + d;
        let saturated = unlimited.norm() > t.lean_accel && unlimited.dot(&err) > 0.0;
        if !saturated {
            self.integ = limit_length(self.integ + err * (t.vel_i * h), t.vel_imax);
        }
        let cmd = limit_length(unlimited, t.lean_accel);
        self.a = match t.attitude_tau {
            Some(tau) => self.a + (cmd - self.a) * (h / (tau + h)),
            None => cmd,
        };
        self.yaw_step(demand.yaw, h);
    }

    /// `shape_vel_accel_xy`: the desired acceleration towards the velocity
    /// `v_in` plus the feed-forward `a_in`, both within the acceleration
    /// limit, changed no faster than `jerk`.
    fn shape(&mut self, v_in: Vector, a_in: Vector, jerk: f64, h: f64) {
        let a_max = self.tuning.accel_max;
        let e = v_in - self.v_d;
        let len = e.norm();
        let mut target = if len > 0.0 {
            e * (sqrt_controller(len, jerk / a_max, jerk, h) / len)
        } else {
            Vector::zeros()
        };
        target = limit_length(target, a_max);
        target = limit_length(target + a_in, a_max);
        self.a_d += limit_length(target - self.a_d, jerk * h);
    }

    fn yaw_step(&mut self, yaw: Yaw, h: f64) {
        let t = self.tuning;
        let wanted = match yaw {
            Yaw::Rate(r) if r.is_finite() => r,
            Yaw::Rate(_) => 0.0,
            Yaw::FaceTravel if self.v_d.norm() >= COURSE_MIN_SPEED_MPS => {
                t.yaw_p * wrap_angle(self.v_d.y.atan2(self.v_d.x) - self.yaw)
            }
            Yaw::FaceTravel => 0.0,
        }
        .clamp(-t.yaw_rate_max, t.yaw_rate_max);
        self.yaw_rate = match t.yaw_accel_max {
            Some(acc) => self.yaw_rate + (wanted - self.yaw_rate).clamp(-acc * h, acc * h),
            None => wanted,
        };
        self.yaw = wrap_angle(self.yaw + self.yaw_rate * h);
    }
}

/// What a plane is asked to fly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PlaneDemand {
    /// Airspeed, m/s.
    pub airspeed: f64,
    /// Bank angle, rad (right positive), before `ROLL_LIMIT_DEG`.
    pub bank: f64,
}

/// A fixed-wing aircraft in the air mass.
#[derive(Debug, Clone)]
pub(crate) struct Plane {
    p: Point,
    /// Heading (where the nose points), rad.
    heading: f64,
    airspeed: f64,
    bank: f64,
    /// TECS's rate-limited airspeed demand (`_TAS_dem_adj`), m/s.
    airspeed_demand: f64,
    turn_rate: f64,
    wind: Vector,
    speed_min: f64,
    speed_max: f64,
}

impl Plane {
    /// At `start`, its track along the start heading in `wind`, at
    /// `airspeed` within `limits`.
    pub fn new(start: State, airspeed: f64, limits: Limits, wind: Vector) -> Self {
        let wind = finite_or_zero(wind);
        let (lo, hi) = (limits.speed_min.max(0.1), limits.speed_max.max(0.1));
        let airspeed = if airspeed.is_finite() {
            airspeed.clamp(lo.min(hi), hi)
        } else {
            hi
        };
        // Crab into the wind so that the track is the start heading.
        let right = Vector::new(-start.heading.sin(), start.heading.cos());
        let crab = (-wind.dot(&right) / airspeed).clamp(-1.0, 1.0).asin();
        Self {
            p: start.position(),
            heading: wrap_angle(start.heading + crab),
            airspeed,
            bank: 0.0,
            airspeed_demand: airspeed,
            turn_rate: 0.0,
            wind,
            speed_min: lo.min(hi),
            speed_max: hi,
        }
    }

    pub fn position(&self) -> Point {
        self.p
    }

    pub fn heading(&self) -> f64 {
        self.heading
    }

    #[cfg(test)]
    pub fn airspeed(&self) -> f64 {
        self.airspeed
    }

    pub fn bank(&self) -> f64 {
        self.bank
    }

    pub fn turn_rate(&self) -> f64 {
        self.turn_rate
    }

    /// Ground velocity: air velocity plus the wind, m/s.
    pub fn velocity(&self) -> Vector {
        unit(self.heading) * self.airspeed + self.wind
    }

    /// Course over ground, rad (the heading when the ground speed is nil).
    pub fn course(&self) -> f64 {
        let g = self.velocity();
        if g.norm() > 1e-6 {
            g.y.atan2(g.x)
        } else {
            self.heading
        }
    }

    /// Flies `dt` seconds of `demand` in `wind`.
    pub fn step(&mut self, demand: PlaneDemand, wind: Vector, dt: f64) {
        self.wind = finite_or_zero(wind);
        let roll_limit = ARDUPLANE_ROLL_LIMIT_DEG.to_radians();
        let bank_demand = if demand.bank.is_finite() {
            demand.bank.clamp(-roll_limit, roll_limit)
        } else {
            0.0
        };
        let speed_demand = if demand.airspeed.is_finite() {
            demand.airspeed.clamp(self.speed_min, self.speed_max)
        } else {
            self.airspeed_demand
        };
        let n = substeps(dt);
        let h = dt / n as f64;
        for _ in 0..n {
            // TECS: the demand slewed at half the energy rates, then the
            // rest of the error removed with its time constant.
            let v = self.airspeed.max(0.1);
            let up = 0.5 * ARDUPLANE_TECS_CLMB_MAX_MPS * G / v;
            let down = 0.5 * ARDUPLANE_TECS_SINK_MIN_MPS * G / v;
            let rate = ((speed_demand - self.airspeed_demand) / h).clamp(-down, up);
            self.airspeed_demand += rate * h;
            // Within the full energy rates: what the engine and drag allow
            // in level flight.
            let dv = (rate + (self.airspeed_demand - self.airspeed) / ARDUPLANE_TECS_TIME_CONST_S)
                .clamp(-2.0 * down, 2.0 * up);
            self.airspeed = (self.airspeed + dv * h).clamp(self.speed_min, self.speed_max);
            // The roll loop, first order.
            self.bank += (bank_demand - self.bank) * (h / ARDUPLANE_RLL2SRV_TCONST_S);
            self.bank = self.bank.clamp(-roll_limit, roll_limit);
            self.turn_rate = G * self.bank.tan() / self.airspeed.max(0.1);
            self.heading = wrap_angle(self.heading + self.turn_rate * h);
            self.p += self.velocity() * h;
        }
    }
}

/// The bank for a coordinated turn of rate `turn_rate` at `speed`, rad.
pub fn bank_for(speed: f64, turn_rate: f64) -> f64 {
    let b = (speed * turn_rate / G).atan();
    if b.is_finite() { b } else { 0.0 }
}

fn substeps(dt: f64) -> usize {
    if dt.is_finite() && dt > 0.0 {
        ((dt / SUBSTEP_S).round() as usize).clamp(1, 100_000)
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fly_copter(c: &mut Copter, demand: CopterDemand, secs: f64, mut each: impl FnMut(&Copter)) {
        for _ in 0..(secs * 10.0).round() as usize {
            c.step(demand, Vector::zeros(), 0.1);
            each(c);
        }
    }

    fn velocity(v: Vector, shaping: Shaping) -> CopterDemand {
        CopterDemand {
            target: CopterTarget::Velocity {
                v,
                a: Vector::zeros(),
            },
            shaping,
            yaw: Yaw::Rate(0.0),
        }
    }

    #[test]
    fn arducopter_steps_no_faster_than_wpnav_accel_and_psc_jerk_xy() {
        let mut c = Copter::new(false, State::new(0.0, 0.0, 0.0), 0.0, Vector::zeros());
        let mut last_v = c.velocity();
        let mut last_a = Vector::zeros();
        let mut t = 0.0;
        let mut reached = None;
        fly_copter(
            &mut c,
            velocity(Vector::new(8.0, 0.0), Shaping::Guided),
            10.0,
            |c| {
                t += 0.1;
                let a = (c.velocity() - last_v) / 0.1;
                // Each tick's mean acceleration and its change.
                assert!(a.norm() <= ARDUCOPTER_WPNAV_ACCEL_MPS2 + 1e-9, "{a:?}");
                assert!((a - last_a).norm() <= ARDUCOPTER_PSC_JERK_XY_MPS3 * 0.1 + 1e-9);
                last_v = c.velocity();
                last_a = a;
                if reached.is_none() && c.velocity().x > 7.99 {
                    reached = Some(t);
                }
            },
        );
        // A jerk-limited ramp: a/j to reach the acceleration, v/a at it:
        // no sooner than 0.5 + 3.2 s.
        let reached = reached.expect("reached 8 m/s");
        assert!(reached >= 3.7, "{reached} s");
        assert!(reached < 6.0, "{reached} s");
        assert!((c.velocity() - Vector::new(8.0, 0.0)).norm() < 1e-3);
    }

    #[test]
    fn px4_offboard_velocity_is_the_velocity_loop_within_the_tilt() {
        let mut c = Copter::new(true, State::new(0.0, 0.0, 0.0), 0.0, Vector::zeros());
        let mut last_v = c.velocity();
        let mut t = 0.0;
        let mut half = None;
        fly_copter(
            &mut c,
            velocity(Vector::new(8.0, 0.0), Shaping::Direct),
            6.0,
            |c| {
                t += 0.1;
                let a = (c.velocity() - last_v) / 0.1;
                assert!(a.norm() <= G * PX4_MPC_TILTMAX_AIR_DEG.to_radians().tan() + 1e-9);
                last_v = c.velocity();
                if half.is_none() && c.velocity().x >= 4.0 {
                    half = Some(t);
                }
            },
        );
        // The loop's time constant 1 / MPC_XY_VEL_P_ACC (0.56 s) behind the
        // attitude's: half way in well under a second, not at MPC_ACC_HOR;
        // then a few per cent of overshoot that the integrator (0.4 1/s²)
        // takes seconds to give back.
        let half = half.expect("half way");
        assert!((0.4..1.0).contains(&half), "{half} s");
        assert!((c.velocity().x - 8.0).abs() < 0.5, "{:?}", c.velocity());
    }

    #[test]
    fn a_copter_holds_its_point_in_a_gusty_wind() {
        let mut c = Copter::new(false, State::new(0.0, 0.0, 0.0), 0.0, Vector::zeros());
        let hold = CopterDemand {
            target: CopterTarget::Velocity {
                v: Vector::zeros(),
                a: Vector::zeros(),
            },
            shaping: Shaping::Guided,
            yaw: Yaw::FaceTravel,
        };
        let mut field = crate::sitl::wind::WindField::new("6@90+2".parse().unwrap(), 3, 100);
        let mut farthest: f64 = 0.0;
        for k in 0..3_000u64 {
            c.step(hold, field.at(k * 100), 0.1);
            farthest = farthest.max(c.position().coords.norm());
        }
        // Pushed at first (untrimmed), then held within metres.
        assert!(farthest > 0.1, "the wind does something");
        assert!(farthest < 15.0, "{farthest} m");
        assert!(c.position().coords.norm() < 3.0, "{:?}", c.position());
    }

    #[test]
    fn a_plane_turns_no_faster_than_its_roll_limit_allows() {
        let limits = Limits {
            speed_min: 12.0,
            speed_max: 20.0,
            turn_rate_max: 2.0,
        };
        let mut p = Plane::new(State::new(0.0, 0.0, 0.0), 15.0, limits, Vector::zeros());
        let cap = G * ARDUPLANE_ROLL_LIMIT_DEG.to_radians().tan() / 15.0;
        let mut fastest: f64 = 0.0;
        for _ in 0..200 {
            p.step(
                PlaneDemand {
                    airspeed: 15.0,
                    bank: 1.5,
                },
                Vector::zeros(),
                0.1,
            );
            assert!(p.turn_rate() <= cap + 1e-9, "{}", p.turn_rate());
            fastest = fastest.max(p.turn_rate());
        }
        assert!(fastest > 0.98 * cap, "{fastest} of {cap}");
        // The bank takes RLL2SRV_TCONST to get 63 % of the way.
        let mut q = Plane::new(State::new(0.0, 0.0, 0.0), 15.0, limits, Vector::zeros());
        let demand = PlaneDemand {
            airspeed: 15.0,
            bank: 0.5,
        };
        q.step(demand, Vector::zeros(), ARDUPLANE_RLL2SRV_TCONST_S);
        assert!((q.bank() / 0.5 - 0.63).abs() < 0.02, "{}", q.bank());
    }

    #[test]
    fn tecs_slews_the_airspeed_at_its_energy_rates() {
        let limits = Limits {
            speed_min: 6.0,
            speed_max: 9.0,
            turn_rate_max: 0.1,
        };
        let mut p = Plane::new(State::new(0.0, 0.0, 0.0), 9.0, limits, Vector::zeros());
        let slow = PlaneDemand {
            airspeed: 6.0,
            bank: 0.0,
        };
        let mut last = p.airspeed();
        for _ in 0..300 {
            p.step(slow, Vector::zeros(), 0.1);
            let rate = (p.airspeed() - last) / 0.1;
            // Never faster than TECS_SINK_MIN's energy rate (the demand
            // itself slews at half of it).
            let bound = ARDUPLANE_TECS_SINK_MIN_MPS * G / last.max(6.0);
            assert!(rate >= -bound - 1e-9, "{rate}");
            last = p.airspeed();
        }
        assert!((p.airspeed() - 6.0).abs() < 0.01);
    }

    #[test]
    fn a_plane_flies_through_the_air_mass() {
        let limits = Limits {
            speed_min: 6.0,
            speed_max: 9.0,
            turn_rate_max: 0.1,
        };
        // 4 m/s from the west: crabbed into it, the track is north.
        let wind = Vector::new(0.0, 4.0);
        let mut p = Plane::new(State::new(0.0, 0.0, 0.0), 9.0, limits, wind);
        assert!(p.course().abs() < 1e-9, "{}", p.course());
        assert!(p.heading() < -0.4, "{}", p.heading());
        p.step(
            PlaneDemand {
                airspeed: 9.0,
                bank: 0.0,
            },
            wind,
            10.0,
        );
        assert!(p.position().y.abs() < 1e-6, "{:?}", p.position());
        let g = p.velocity();
        assert!((g.x - (81.0f64 - 16.0).sqrt()).abs() < 1e-6, "{g:?}");
        assert!((sqrt_controller(0.0, 1.0, 1.0, 0.1)).abs() < 1e-12);
        assert!(!bank_for(f64::NAN, 1.0).is_nan());
    }
}
