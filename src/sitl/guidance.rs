//! The simulated autopilot's own guidance laws: following a Dubins path
//! (AUTO, RTL) and circling a point (LOITER, the end of a mission).
//!
//! Both turn a state and a speed into a commanded turn rate (rad/s, positive
//! right) within the turn bound; the autopilot then lags it
//! ([`super::autopilot`]). Local NED frame, metres, radians.
//!
//! Path following is pure pursuit on the path: the aircraft steers for the
//! point [`LOOKAHEAD_S`] seconds of flight ahead of its projection onto the
//! path. On an arc of the path's own radius that commands exactly the arc's
//! curvature, so a path flown at the speed it was planned for is tracked to
//! within a few metres (the lag overshoots a little where an arc begins at
//! the full turn rate). Real autopilots use L1 / TECS or position controllers;
//! what matters here is that the track is the Dubins path the daemon predicts.

use crate::dubins::DubinsPath;
use crate::model::{Point, State, Vector, bearing, wrap_angle};

/// Pure-pursuit look-ahead, in seconds of flight.
pub const LOOKAHEAD_S: f64 = 2.0;
/// Shortest look-ahead, m.
const LOOKAHEAD_MIN_M: f64 = 15.0;
/// How far back and ahead of the last projection the next one is searched, m.
const PROJECTION_BACK_M: f64 = 2.0;
const PROJECTION_AHEAD_M: f64 = 6.0;
const PROJECTION_STEP_M: f64 = 0.25;
/// Heading-error gain of the orbit and heading-hold laws, 1/s.
const HEADING_GAIN: f64 = 0.5;
/// How hard the orbit law steers back onto its circle (per unit radius error).
const ORBIT_RADIAL_GAIN: f64 = 2.0;

/// A Dubins path being flown, with the progress along it.
#[derive(Debug, Clone)]
pub struct PathFollower {
    path: DubinsPath,
    progress_m: f64,
}

impl PathFollower {
    /// Starts at the beginning of `path`.
    pub fn new(path: DubinsPath) -> Self {
        Self {
            path,
            progress_m: 0.0,
        }
    }

    /// The turn rate that steers `state` at `speed` along the path, unbounded.
    pub fn turn_rate(&mut self, state: &State, speed: f64) -> f64 {
        self.project(state.position());
        let lookahead = (speed * LOOKAHEAD_S).max(LOOKAHEAD_MIN_M);
        // sample() only fails on a non-finite length, and progress is finite;
        // holding course is the safe answer all the same.
        let Ok(aim) = self.path.sample(self.progress_m + lookahead) else {
            return 0.0;
        };
        pursuit(state, speed, aim.position())
    }

    /// Moves the progress to the nearest point of the path near the last one:
    /// a local search, so a path that doubles back is not short-cut.
    fn project(&mut self, p: Point) {
        let from = (self.progress_m - PROJECTION_BACK_M).max(0.0);
        let steps = ((PROJECTION_BACK_M + PROJECTION_AHEAD_M) / PROJECTION_STEP_M) as usize;
        let mut best = (self.progress_m, f64::INFINITY);
        for i in 0..=steps {
            let s = from + i as f64 * PROJECTION_STEP_M;
            if let Ok(q) = self.path.sample(s) {
                let d = (q.position() - p).norm_squared();
                if d < best.1 {
                    best = (s, d);
                }
            }
        }
        self.progress_m = best.0;
    }
}

/// Pure pursuit: the turn rate whose circle through `state` passes `aim`.
fn pursuit(state: &State, speed: f64, aim: Point) -> f64 {
    let to_aim: Vector = aim - state.position();
    let distance = to_aim.norm();
    if distance < 1e-6 {
        return 0.0;
    }
    let alpha = wrap_angle(bearing(state.position(), aim) - state.heading);
    2.0 * speed * alpha.sin() / distance
}

/// A clockwise circle to fly around.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Orbit {
    /// Centre, local NED.
    pub centre: Point,
    /// Radius, m.
    pub radius: f64,
}

impl Orbit {
    /// The circle of `radius` that `state` is already on, turning right.
    pub fn from_here(state: &State, radius: f64) -> Self {
        let right = Vector::new(-state.heading.sin(), state.heading.cos());
        Self {
            centre: state.position() + radius * right,
            radius,
        }
    }

    /// The turn rate that flies `state` at `speed` onto and around the circle,
    /// unbounded.
    pub fn turn_rate(&self, state: &State, speed: f64) -> f64 {
        let offset = state.position() - self.centre;
        let r = offset.norm();
        if r < 1e-6 {
            // At the centre every direction is as good: turn onto the circle.
            return speed / self.radius;
        }
        // Clockwise, the tangent is the outward bearing plus a quarter turn;
        // outside the circle steer further right (inwards), inside less.
        let outward = offset.y.atan2(offset.x);
        let correction = (ORBIT_RADIAL_GAIN * (r - self.radius) / self.radius).atan();
        let desired = outward + std::f64::consts::FRAC_PI_2 + correction;
        speed / self.radius + HEADING_GAIN * wrap_angle(desired - state.heading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Input, step};

    fn fly(
        mut s: State,
        v: f64,
        u_max: f64,
        secs: f64,
        mut law: impl FnMut(&State) -> f64,
    ) -> State {
        for _ in 0..(secs * 10.0) as usize {
            let u = law(&s).clamp(-u_max, u_max);
            s = step(s, Input::new(v, u), 0.1);
        }
        s
    }

    #[test]
    fn pursuit_reaches_the_end_of_a_turning_path() {
        let from = State::new(0.0, 0.0, 0.0);
        let to = State::new(300.0, 400.0, 1.0);
        let path = DubinsPath::shortest(from, to, 90.0).unwrap();
        let secs = path.length() / 9.0;
        let mut f = PathFollower::new(path);
        let end = fly(from, 9.0, 0.1, secs, |s| f.turn_rate(s, 9.0));
        assert!(end.distance_to(&to) < 10.0, "{end:?}");
    }

    #[test]
    fn orbit_captures_its_circle() {
        let o = Orbit {
            centre: Point::new(500.0, 0.0),
            radius: 75.0,
        };
        let end = fly(State::new(0.0, 0.0, 0.0), 6.0, 0.1, 300.0, |s| {
            o.turn_rate(s, 6.0)
        });
        let r = (end.position() - o.centre).norm();
        assert!((r - 75.0).abs() < 5.0, "r = {r}");
        let here = Orbit::from_here(&State::new(0.0, 0.0, 0.0), 75.0);
        assert!((here.centre - Point::new(0.0, 75.0)).norm() < 1e-9);
    }
}
