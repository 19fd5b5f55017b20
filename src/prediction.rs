//! Intent prediction: from an intruder's state and what it shares of its
//! intent to the nominal turn-rate sequence `D(s0, sT, k)` over the horizon
//! (paper, section IV).
//!
//! - [`Intent::Route`]: a chain of waypoint poses known exactly. The intruder
//!   is predicted along chained Dubins paths (current state to the first
//!   waypoint, then waypoint to waypoint), each waypoint's heading being the
//!   one given or, by the source's rule, the bearing to the next.
//! - [`Intent::Next`]: only the next waypoint's position (what
//!   `UTM_GLOBAL_POSITION` carries): the point-target Dubins path to it, then
//!   straight on at the arrival heading.
//! - [`Intent::None`]: a straight line at the current heading (ADS-B only).
//!
//! Units: SI, local NED frame of [`crate::model`]; the turn radius is
//! `speed / turn_rate_max`.
//!
//! Limitations: the intruder is assumed to keep its current speed over the
//! horizon (the paper's constant `v`). A waypoint the intruder is about to
//! pass but has drifted beside would need a full loop to be flown exactly;
//! real aircraft accept it and go on, so a waypoint already passed or within
//! the acceptance radius is dropped, a waypoint closer than two turn radii
//! whose pose path would loop is approached as a point target instead, and
//! one that even the point path reaches only by a loop (it lies inside the
//! turn circle) is flown by: the prediction goes on to the next waypoint, or
//! straight on when it was the last. Predicting the loop instead made the
//! scenario tree see a kilometre-wide manoeuvre that never comes, and lose
//! separation in 7 of 1 000 encounters within the model.

use crate::dubins::{DubinsError, DubinsPath, turn_rate_schedule};
use crate::model::{Point, State};
use std::f64::consts::PI;
use thiserror::Error;

/// What an intruder shares of its intent.
#[derive(Debug, Clone, PartialEq)]
pub enum Intent {
    /// Nothing: position and velocity only.
    None,
    /// Its next waypoint only.
    Next(Point),
    /// The waypoints it will fly through, with the heading at each.
    Route(Vec<State>),
    /// An explicit predicted turn-rate sequence, rad/s per step (straight on
    /// after its end), for problems given in full (`intentcas solve`).
    Rates(Vec<f64>),
}

/// Why a prediction could not be made.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PredictionError {
    /// The intruder state or speed is not finite, or the speed is not positive.
    #[error("intruder state or speed is not usable (speed {speed})")]
    BadState {
        /// The speed given.
        speed: f64,
    },
    /// The turn-rate bound is not positive and finite.
    #[error("intruder turn-rate bound must be > 0 (got {0})")]
    BadTurnRate(f64),
    /// A waypoint of the intent is not finite.
    #[error("intent waypoint is not finite")]
    BadIntent,
    /// Path computation failed.
    #[error("intent path: {0}")]
    Path(#[from] DubinsError),
}

/// A waypoint counts as reached within this many steps of travel.
const ACCEPT_STEPS: f64 = 2.0;

/// Reusable prediction buffers (a prediction runs every control step for every
/// intruder).
#[derive(Debug, Default, Clone)]
pub struct Predictor {
    paths: Vec<DubinsPath>,
}

impl Predictor {
    /// A predictor with empty buffers.
    pub fn new() -> Self {
        Self::default()
    }

    /// The nominal turn rates over `steps` steps of `dt` seconds, written
    /// into `out`. Returns how many waypoints of a route were still ahead.
    #[allow(clippy::too_many_arguments)]
    pub fn turn_rates(
        &mut self,
        state: State,
        speed: f64,
        turn_rate_max: f64,
        intent: &Intent,
        dt: f64,
        steps: usize,
        out: &mut Vec<f64>,
    ) -> Result<usize, PredictionError> {
        if !state.is_finite() || !speed.is_finite() || speed <= 0.0 {
            return Err(PredictionError::BadState { speed });
        }
        if !turn_rate_max.is_finite() || turn_rate_max <= 0.0 {
            return Err(PredictionError::BadTurnRate(turn_rate_max));
        }
        let radius = speed / turn_rate_max;
        let accept = ACCEPT_STEPS * speed * dt;
        self.paths.clear();
        let finite_point = |p: &Point| p.x.is_finite() && p.y.is_finite();
        let bad_intent = match intent {
            Intent::Next(p) => !finite_point(p),
            Intent::Route(wps) => wps.iter().any(|w| !w.is_finite()),
            _ => false,
        };
        if bad_intent {
            return Err(PredictionError::BadIntent);
        }
        let ahead = match intent {
            // Given in full: no paths to schedule.
            Intent::Rates(rates) => {
                if let Some(bad) = rates.iter().find(|r| !r.is_finite()) {
                    return Err(PredictionError::BadTurnRate(*bad));
                }
                out.clear();
                out.extend(rates.iter().take(steps).copied());
                out.resize(steps, 0.0);
                return Ok(0);
            }
            Intent::None => 0,
            Intent::Next(p) => {
                if (p - state.position()).norm() > accept
                    && let Some(path) = first_leg(state, *p, None, radius)?
                {
                    self.paths.push(path);
                    1
                } else {
                    0
                }
            }
            Intent::Route(wps) => {
                // The first waypoint not passed and reachable without a
                // loop (one reachable only by a loop is flown by).
                let mut rest = None;
                for (i, wp) in wps.iter().enumerate() {
                    if !passed(&state, wp.position(), accept, radius)
                        && let Some(path) =
                            first_leg(state, wp.position(), Some(wp.heading), radius)?
                    {
                        self.paths.push(path);
                        rest = Some(&wps[i + 1..]);
                        break;
                    }
                }
                let ahead = rest.map_or(0, |r| r.len() + 1);
                let mut from = self.paths.last().map_or(state, DubinsPath::end);
                for wp in rest.unwrap_or_default() {
                    if self.total_length() > speed * dt * steps as f64 {
                        break;
                    }
                    let path = DubinsPath::shortest(from, *wp, radius)?;
                    from = path.end();
                    self.paths.push(path);
                }
                ahead
            }
        };
        turn_rate_schedule(&self.paths, speed, dt, steps, out)?;
        Ok(ahead)
    }

    fn total_length(&self) -> f64 {
        self.paths.iter().map(|p| p.length()).sum()
    }
}

/// The path from the aircraft to the first waypoint still ahead, at `wp`
/// with `heading` when one is given: the pose path, unless the waypoint is
/// close and the pose path would loop, then the point path; `None` when that
/// loops too, because the aircraft has drifted beside a waypoint it is about
/// to reach (inside its turn circle). A real aircraft, and the open-loop
/// schedule the simulator flies, goes on past it rather than circling back,
/// so the caller treats it as flown by.
fn first_leg(
    state: State,
    wp: Point,
    heading: Option<f64>,
    radius: f64,
) -> Result<Option<DubinsPath>, DubinsError> {
    let dist = (wp - state.position()).norm();
    let loops = |p: &DubinsPath| dist < 2.0 * radius && p.length() > dist + PI * radius;
    if let Some(heading) = heading {
        let pose = DubinsPath::shortest(state, State::new(wp.x, wp.y, heading), radius)?;
        if !loops(&pose) {
            return Ok(Some(pose));
        }
    }
    let point = DubinsPath::to_point(state, wp, radius)?;
    Ok((!loops(&point)).then_some(point))
}

/// A waypoint is passed when within the acceptance radius, or behind the
/// aircraft and within a turn diameter (it flew by beside it).
fn passed(state: &State, wp: Point, accept: f64, radius: f64) -> bool {
    let rel = wp - state.position();
    let dist = rel.norm();
    dist <= accept || (rel.dot(&state.direction()) < 0.0 && dist < 2.0 * radius)
}

/// One-shot form of [`Predictor::turn_rates`].
pub fn predict_turn_rates(
    state: State,
    speed: f64,
    turn_rate_max: f64,
    intent: &Intent,
    dt: f64,
    steps: usize,
) -> Result<Vec<f64>, PredictionError> {
    let mut out = Vec::with_capacity(steps);
    Predictor::new().turn_rates(state, speed, turn_rate_max, intent, dt, steps, &mut out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{rollout_turn_rates, wrap_angle};

    fn roll(s0: State, v: f64, rates: &[f64]) -> Vec<State> {
        let mut out = Vec::new();
        rollout_turn_rates(s0, v, rates, 1.0, &mut out);
        out
    }

    #[test]
    fn no_intent_is_straight() {
        let r = predict_turn_rates(
            State::new(0.0, 0.0, 1.0),
            10.0,
            0.07,
            &Intent::None,
            1.0,
            30,
        )
        .unwrap();
        assert_eq!(r.len(), 30);
        assert!(r.iter().all(|&u| u == 0.0));
    }

    #[test]
    fn next_waypoint_is_reached() {
        let s0 = State::new(0.0, 0.0, 0.0);
        let wp = Point::new(0.0, 800.0);
        let r = predict_turn_rates(s0, 10.0, 0.07, &Intent::Next(wp), 1.0, 120).unwrap();
        let traj = roll(s0, 10.0, &r);
        let closest = traj
            .iter()
            .map(|s| (s.position() - wp).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(closest < 10.0, "closest approach to the waypoint {closest}");
        // It turned right (east) first: positive rates.
        assert!(r[0] > 0.0);
        // After arriving it flies straight.
        assert!(r[119] == 0.0);
    }

    #[test]
    fn route_chain_passes_every_waypoint_with_heading() {
        // The overtaking encounter's intruder route.
        let s0 = State::new(-150.0, -200.0, 15f64.to_radians());
        let wps = vec![
            State::new(400.0, -70.0, 0.0),
            State::new(850.0, -70.0, 0.0),
            State::new(1200.0, -450.0, 300f64.to_radians()),
        ];
        let r = predict_turn_rates(s0, 10.0, 0.07, &Intent::Route(wps.clone()), 1.0, 200).unwrap();
        let traj = roll(s0, 10.0, &r);
        for wp in &wps {
            let (i, d) = traj
                .iter()
                .enumerate()
                .map(|(i, s)| (i, (s.position() - wp.position()).norm()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            assert!(d < 10.0, "waypoint {wp:?} missed by {d}");
            let dh = wrap_angle(traj[i].heading - wp.heading).abs();
            assert!(dh < 0.1, "heading at waypoint off by {dh}");
        }
    }

    #[test]
    fn passed_waypoints_are_dropped() {
        // Just past the first waypoint: it must not loop back to it.
        let s0 = State::new(405.0, -68.0, 0.0);
        let wps = vec![State::new(400.0, -70.0, 0.0), State::new(850.0, -70.0, 0.0)];
        let r = predict_turn_rates(s0, 10.0, 0.07, &Intent::Route(wps), 1.0, 40).unwrap();
        let total_turn: f64 = r.iter().map(|u| u.abs()).sum();
        assert!(total_turn < 0.5, "no loop: total turning {total_turn}");
    }

    #[test]
    fn a_waypoint_inside_the_turn_circle_is_flown_by() {
        // Generated within-model encounter 450 at t = 50 s: 15 m/s, 0.06 rad/s
        // (radius 250 m), 90 m short of its waypoint and 14 deg off the
        // bearing to it. Both the pose path and the point path to that
        // waypoint are loops of about a kilometre and a half; the simulated
        // intruder (and a real one) finishes its turn onto the next leg.
        let s0 = State::new(-161.99, -601.19, 154.725f64.to_radians());
        let wps = vec![
            State::new(-232.44, -543.62, 133.175f64.to_radians()),
            State::new(-1829.87, 1158.94, 133.175f64.to_radians()),
        ];
        let (v, u_max) = (14.964, 3.4385f64.to_radians());
        let r = predict_turn_rates(s0, v, u_max, &Intent::Route(wps.clone()), 1.0, 30).unwrap();
        let total_turn: f64 = r.iter().map(|u| u.abs()).sum();
        // The turn onto the leg is 21.5 deg (0.375 rad); a loop would be 2 pi.
        assert!(total_turn < 0.45, "no loop: total turning {total_turn} rad");
        // It ends on the leg to the last waypoint, heading along it.
        let end = *roll(s0, v, &r).last().unwrap();
        let leg = wps[1].position() - wps[0].position();
        let off = (end.position() - wps[0].position())
            .perp(&leg.normalize())
            .abs();
        assert!(off < 15.0, "{off} m off the leg");
        assert!(wrap_angle(end.heading - wps[1].heading).abs() < 0.05);

        // Only the next waypoint shared, and inside the turn circle: straight on.
        let next = Intent::Next(wps[0].position());
        let r = predict_turn_rates(s0, v, u_max, &next, 1.0, 30).unwrap();
        assert!(r.iter().all(|&u| u == 0.0), "{r:?}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let s = State::new(f64::NAN, 0.0, 0.0);
        assert!(predict_turn_rates(s, 10.0, 0.07, &Intent::None, 1.0, 5).is_err());
        let s = State::new(0.0, 0.0, 0.0);
        assert!(predict_turn_rates(s, 0.0, 0.07, &Intent::None, 1.0, 5).is_err());
        assert!(predict_turn_rates(s, 10.0, 0.0, &Intent::None, 1.0, 5).is_err());
        let nan_wp = Intent::Next(Point::new(f64::NAN, 1.0));
        assert!(predict_turn_rates(s, 10.0, 0.07, &nan_wp, 1.0, 5).is_err());
    }
}
