//! Path following for the simulated traffic: a nonlinear guidance law of
//! the L1 kind, as autopilots fly a route.
//!
//! The law is ArduPlane's (`libraries/AP_L1_Control/AP_L1_Control.cpp`,
//! after Park, Deyst & How, "A New Nonlinear Guidance Logic for Trajectory
//! Tracking", AIAA 2004-4900), with its defaults `NAVL1_PERIOD` = 17 s
//! ([`L1_PERIOD_S`]) and `NAVL1_DAMPING` = 0.75 ([`L1_DAMPING`]):
//!
//! - L1 distance `L1 = damping * period * Vg / pi`, gain `K = 4 damping^2`;
//! - `Nu1 = asin(clamp(e / L1, +-sin 45 deg))` from the cross-track error
//!   `e` (a track capture angle of at most 45 deg, as ArduPlane limits it),
//!   `Nu2` the angle of the ground velocity to the path's tangent;
//! - lateral acceleration `a = -K Vg^2 / L1 * sin(clamp(Nu1 + Nu2, +-90 deg))`,
//!   from the ground velocity `Vg`, so that a steady wind is flown out
//!   (the aircraft crabs) rather than drifted with;
//! - ArduPlane's guard against indecision when the path is straight behind.
//!
//! What differs from ArduPlane, and why:
//! - The path is not a leg between two waypoints but a polyline: the
//!   intruder's nominal path (its Dubins path through its route, as the
//!   paper's dynamics fly it, which is also what the daemon predicts for
//!   it). The foot of the aircraft on it is searched forward from the last
//!   one within a window, so progress never goes back and a path that comes
//!   close to itself is not short-cut.
//! - A curvature feed-forward `kappa * v_along^2` (as PX4's NPFG has, and
//!   ArduPlane's loiter its centripetal term), faded out with the track
//!   error: without it the L1 law flies a Dubins arc a few metres outside
//!   it in steady state.
//! - No cross-track integrator (`NAVL1_XTRACK_I`): it trims out sensor and
//!   trim errors the simulation does not have; on ground velocity the law
//!   has no steady error in a steady wind.
//!
//! Units: SI; the local NED plane of [`crate::model`] (x north, y east,
//! headings clockwise from north); a positive lateral acceleration turns
//! right. The caller turns it into a turn rate (`a / airspeed`, what a
//! bank of `atan(a / g)` gives) and applies its limit.
//!
//! Limitation: the law is kinematic; there is no roll dynamics, so the
//! turn rate may change at once (as in the paper's model).

use std::f64::consts::{FRAC_1_SQRT_2, FRAC_PI_2, PI};

use crate::model::{Point, State, Vector, wrap_angle};

/// ArduPlane's `NAVL1_PERIOD` default, s.
pub const L1_PERIOD_S: f64 = 17.0;
/// ArduPlane's `NAVL1_DAMPING` default.
pub const L1_DAMPING: f64 = 0.75;
/// Below this ground speed the velocity's direction is the heading's (as
/// ArduPlane does, 0.1 m/s).
const MIN_GROUND_SPEED: f64 = 0.1;
/// The foot is searched this many L1 distances ahead along the path.
const WINDOW_L1: f64 = 3.0;
/// ... and at least this far, m.
const WINDOW_MIN_M: f64 = 100.0;

/// A path on the ground: a polyline, straight on beyond its last point and
/// before its first.
#[derive(Debug, Clone)]
pub(crate) struct Path {
    points: Vec<Point>,
    /// Direction of each segment, rad.
    courses: Vec<f64>,
    lengths: Vec<f64>,
}

impl Path {
    /// Through the positions of `states` (consecutive equal positions
    /// skipped); a straight line along the first state's heading when they
    /// do not make one segment.
    pub fn through(states: &[State]) -> Self {
        let mut points: Vec<Point> = Vec::with_capacity(states.len());
        for s in states {
            let p = s.position();
            if !(p.x.is_finite() && p.y.is_finite()) {
                break;
            }
            if points.last().is_none_or(|q| (p - q).norm() > 1e-9) {
                points.push(p);
            }
        }
        match (points.len(), states.first()) {
            (0, _) | (_, None) => Self::ray(Point::origin(), 0.0),
            (1, Some(s)) => Self::ray(points[0], s.heading),
            _ => {
                let mut courses = Vec::with_capacity(points.len() - 1);
                let mut lengths = Vec::with_capacity(points.len() - 1);
                for w in points.windows(2) {
                    let d = w[1] - w[0];
                    courses.push(d.y.atan2(d.x));
                    lengths.push(d.norm());
                }
                Self {
                    points,
                    courses,
                    lengths,
                }
            }
        }
    }

    /// The straight line from `from` along `course`.
    pub fn ray(from: Point, course: f64) -> Self {
        let course = if course.is_finite() { course } else { 0.0 };
        let from = if from.x.is_finite() && from.y.is_finite() {
            from
        } else {
            Point::origin()
        };
        let (sin, cos) = course.sin_cos();
        Self {
            points: vec![from, from + Vector::new(cos, sin)],
            courses: vec![course],
            lengths: vec![1.0],
        }
    }

    fn segments(&self) -> usize {
        self.courses.len()
    }

    /// Where `p` is relative to segment `k`: (distance to its nearest
    /// point, along-track position on it, signed cross-track, + right).
    fn relative(&self, k: usize, p: Point) -> (f64, f64, f64) {
        let a = self.points[k];
        let (sin, cos) = self.courses[k].sin_cos();
        let t = Vector::new(cos, sin);
        let n = Vector::new(-sin, cos);
        let r = p - a;
        let along = r.dot(&t);
        let last = k + 1 == self.segments();
        // The first segment goes on backwards and the last forwards.
        let lo = if k == 0 { f64::NEG_INFINITY } else { 0.0 };
        let hi = if last { f64::INFINITY } else { self.lengths[k] };
        let s = along.clamp(lo, hi);
        let dist = (r - t * s).norm();
        (dist, s, r.dot(&n))
    }

    /// The tangent's direction and the curvature (+ right) at `s` along
    /// segment `k`: the direction is interpolated between the segments'
    /// midpoints, so that it turns smoothly through a vertex as the curve
    /// the polyline samples does.
    fn tangent(&self, k: usize, s: f64) -> (f64, f64) {
        let len = self.lengths[k];
        let half = 0.5 * len;
        let here = self.courses[k];
        let (other, span, before) = if s < half && k > 0 {
            let span = 0.5 * (self.lengths[k - 1] + len);
            (self.courses[k - 1], span, true)
        } else if s >= half && k + 1 < self.segments() {
            let span = 0.5 * (len + self.lengths[k + 1]);
            (self.courses[k + 1], span, false)
        } else {
            return (here, 0.0);
        };
        if span <= 0.0 {
            return (here, 0.0);
        }
        let turn = if before {
            wrap_angle(here - other)
        } else {
            wrap_angle(other - here)
        };
        let kappa = turn / span;
        let from_mid = (s - half).clamp(-span, span);
        (here + kappa * from_mid, kappa)
    }
}

/// Where the aircraft is relative to its path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Foot {
    /// The segment it is abeam of.
    pub segment: usize,
    /// Signed cross-track error, m, + right of the path.
    pub cross_track: f64,
    /// The path's direction there, rad.
    pub course: f64,
    /// The path's curvature there, 1/m, + turning right.
    pub curvature: f64,
}

/// An L1 path follower on one path.
#[derive(Debug, Clone)]
pub(crate) struct Follower {
    path: Path,
    period_s: f64,
    damping: f64,
    segment: usize,
    last_nu: f64,
}

impl Follower {
    /// Following `path` with ArduPlane's default period and damping.
    pub fn new(path: Path) -> Self {
        Self::with_gains(path, L1_PERIOD_S, L1_DAMPING)
    }

    /// Following `path` with the given period (s) and damping.
    pub fn with_gains(path: Path, period_s: f64, damping: f64) -> Self {
        Self {
            path,
            period_s,
            damping,
            segment: 0,
            last_nu: 0.0,
        }
    }

    /// The L1 distance at ground speed `vg`, m.
    pub fn l1_distance(&self, vg: f64) -> f64 {
        (self.damping * self.period_s * vg / PI).max(1.0)
    }

    /// The segment the aircraft was last abeam of.
    pub fn segment(&self) -> usize {
        self.segment
    }

    /// Where `p` is on the path, searching from the last foot forward over
    /// `window` metres of path; the foot moves there.
    pub fn locate(&mut self, p: Point, window: f64) -> Foot {
        let n = self.path.segments();
        let from = self.segment.min(n - 1);
        let (mut best, mut best_d, mut best_s, mut best_e) = (from, f64::INFINITY, 0.0, 0.0);
        let mut ahead = 0.0;
        for k in from..n {
            let (d, s, e) = self.path.relative(k, p);
            if d < best_d {
                (best, best_d, best_s, best_e) = (k, d, s, e);
            }
            ahead += self.path.lengths[k];
            if ahead > window {
                break;
            }
        }
        self.segment = best;
        let (course, curvature) = self.path.tangent(best, best_s);
        // The distance to the path, signed by the side of the segment it is
        // abeam of (beyond a vertex the nearest point is the vertex).
        let e = if best_d.is_finite() && best_e != 0.0 {
            best_e.signum() * best_d
        } else {
            0.0
        };
        Foot {
            segment: best,
            cross_track: e,
            course,
            curvature,
        }
    }

    /// The lateral acceleration (m/s^2, + right) that brings an aircraft at
    /// `p` with ground velocity `v` and heading `heading` onto the path.
    pub fn lateral_acceleration(&mut self, p: Point, v: Vector, heading: f64) -> f64 {
        let (v, vg) = {
            let vg = v.norm();
            if vg.is_finite() && vg >= MIN_GROUND_SPEED {
                (v, vg)
            } else {
                let (sin, cos) = heading.sin_cos();
                (Vector::new(cos, sin) * MIN_GROUND_SPEED, MIN_GROUND_SPEED)
            }
        };
        let l1 = self.l1_distance(vg);
        let foot = self.locate(p, (WINDOW_L1 * l1).max(WINDOW_MIN_M));
        let (sin, cos) = foot.course.sin_cos();
        let t = Vector::new(cos, sin);
        let n = Vector::new(-sin, cos);
        // Both + when the aircraft is right of the path or heading right
        // of it, i.e. when it must turn left.
        let nu2 = v.dot(&n).atan2(v.dot(&t));
        let nu1 = (foot.cross_track / l1)
            .clamp(-FRAC_1_SQRT_2, FRAC_1_SQRT_2)
            .asin();
        let mut nu = nu1 + nu2;
        // ArduPlane's `_prevent_indecision`: flying away from the path, a
        // sign change of Nu near +-180 deg would flip the turn each step.
        let limit = 0.9 * PI;
        if nu.abs() > limit && self.last_nu.abs() > limit && nu * self.last_nu < 0.0 {
            nu = self.last_nu;
        }
        self.last_nu = nu;
        let k = 4.0 * self.damping * self.damping;
        let feedback = -k * vg * vg / l1 * nu.clamp(-FRAC_PI_2, FRAC_PI_2).sin();
        // The path's own turn, fed forward near the path only: far from it
        // the aircraft is capturing, not flying the curve.
        let along = v.dot(&t).max(0.0);
        let near = (1.0 - foot.cross_track.abs() / l1).max(0.0);
        let a = feedback + near * foot.curvature * along * along;
        if a.is_finite() { a } else { 0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_straight_path_measures_signed_cross_track() {
        let path = Path::through(&[State::new(0.0, 0.0, 0.0), State::new(100.0, 0.0, 0.0)]);
        let mut f = Follower::new(path);
        let right = f.locate(Point::new(50.0, 20.0), 100.0);
        assert!((right.cross_track - 20.0).abs() < 1e-9, "{right:?}");
        let left = f.locate(Point::new(300.0, -5.0), 500.0);
        assert!((left.cross_track + 5.0).abs() < 1e-9, "{left:?}");
        assert_eq!(left.curvature, 0.0);
        // Right of the path and flying along it: turn left.
        assert!(f.lateral_acceleration(Point::new(50.0, 20.0), Vector::new(10.0, 0.0), 0.0) < 0.0);
    }

    #[test]
    fn degenerate_paths_are_rays() {
        let p = Path::through(&[]);
        assert_eq!(p.segments(), 1);
        let s = State::new(1.0, 2.0, 0.5);
        let p = Path::through(&[s, s]);
        assert_eq!(p.courses, vec![0.5]);
        let p = Path::ray(Point::new(f64::NAN, 0.0), f64::INFINITY);
        assert!(p.points.iter().all(|q| q.x.is_finite()));
        let mut f = Follower::new(p);
        let a = f.lateral_acceleration(Point::new(3.0, 4.0), Vector::zeros(), f64::NAN);
        assert!(a.is_finite());
    }

    #[test]
    fn the_tangent_turns_smoothly_through_a_vertex() {
        // A 90 deg right corner of 10 m segments.
        let path = Path::through(&[
            State::new(0.0, 0.0, 0.0),
            State::new(10.0, 0.0, 0.0),
            State::new(10.0, 10.0, 0.0),
        ]);
        // Straight before the first segment's middle, then turning at the
        // corner's 90 deg over the 10 m between the middles.
        assert_eq!(path.tangent(0, 4.0), (0.0, 0.0));
        let (past_mid, k0) = path.tangent(0, 6.0);
        let (at, k1) = path.tangent(0, 10.0);
        let (early, k2) = path.tangent(1, 2.0);
        assert!((k0 - FRAC_PI_2 / 10.0).abs() < 1e-12 && k0 == k1 && k1 == k2);
        assert!((past_mid - FRAC_PI_2 / 10.0).abs() < 1e-12);
        assert!((at - FRAC_PI_2 / 2.0).abs() < 1e-12, "{at}");
        assert!((early - 0.7 * FRAC_PI_2).abs() < 1e-12, "{early}");
        assert_eq!(path.tangent(1, 6.0), (FRAC_PI_2, 0.0));
    }
}
