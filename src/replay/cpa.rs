//! The closest approach of two aircraft known only by their reports.
//!
//! Two tracks of position reports (the own fixes, one intruder's reports)
//! are compared with both aircraft placed at the *same instant*, never a
//! report of one paired with whatever report of the other came last: at
//! 1 Hz and a closing speed of 40 m/s that pairing is off by up to 40 m, and
//! even sampling only at one track's report instants misses a closest
//! approach that falls between them (half a second at 40 m/s turns a 25 m
//! pass into 32 m).
//!
//! How an aircraft is placed at log time `t` ([`Track::at`]):
//! - at a report's instant: where it says;
//! - between two reports at most [`MAX_INTERPOLATION_GAP_S`] apart: linearly
//!   interpolated between them;
//! - after its last report, or after one followed by a longer gap:
//!   extrapolated from that report with the velocity it carries, for at
//!   most [`MAX_EXTRAPOLATION_S`] of the report's age; beyond that, and
//!   after a report that carries no velocity, it is not placed at all;
//! - before its first report: not placed (a report tells where an aircraft
//!   is going, not where it came from);
//! - reports of different clock epochs (the log's clock stepped back: see
//!   [`super::tracks`]) are never interpolated between.
//!
//! Each track is thus a series of legs (`Leg`) on which the aircraft moves at
//! constant velocity. Wherever both aircraft are placed, their relative
//! motion is linear on the overlap of one leg of each, so the smallest
//! distance there has a closed form: [`closest_approach`] takes the least
//! over all overlaps, exactly, without sampling time.
//!
//! Units and frames: seconds of log time; metres in the local NED plane
//! (`x` north, `y` east); m/s; altitudes in metres as reported.
//!
//! Limitations: between reports an aircraft is taken to fly straight, so a
//! turning one cuts the corner (a 40 m/s aircraft in a standard-rate turn,
//! reported at 1 Hz, by about 0.3 m; at the 5 s gap limit by about 7 m).
//! Extrapolation holds the altitude (vertical figures are for information
//! only). Reports that are not finite are dropped.

use crate::model::{Point, Vector};

/// Reports further apart than this are not interpolated between, s.
pub const MAX_INTERPOLATION_GAP_S: f64 = 5.0;
/// A report is extrapolated with its velocity for at most this long, s.
pub const MAX_EXTRAPOLATION_S: f64 = 3.0;

/// One position report of an aircraft.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Report {
    /// Clock epoch: reports of different epochs are never combined.
    pub epoch: u32,
    /// Log time, s.
    pub time_s: f64,
    /// Position in the local plane, m.
    pub position: Point,
    /// Ground velocity (north, east), m/s, when the report carries one.
    pub velocity: Option<Vector>,
    /// Altitude, m, when known.
    pub alt_m: Option<f64>,
}

/// An aircraft placed at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// Position in the local plane, m.
    pub position: Point,
    /// Altitude, m, when known.
    pub alt_m: Option<f64>,
    /// How far past its last report it was extrapolated, s (0 when it was
    /// interpolated or at a report).
    pub extrapolated_s: f64,
}

/// A stretch of time over which one aircraft moves at constant velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Leg {
    epoch: u32,
    start_s: f64,
    end_s: f64,
    /// Position at `start_s`.
    origin: Point,
    velocity: Vector,
    /// Altitude at `start_s`.
    alt_m: Option<f64>,
    alt_rate: f64,
    /// An extrapolation from the report at `start_s` (else interpolation
    /// or a single instant).
    extrapolated: bool,
}

impl Leg {
    /// A leg of one instant: a report's own position.
    fn instant(r: &Report) -> Self {
        Self {
            epoch: r.epoch,
            start_s: r.time_s,
            end_s: r.time_s,
            origin: r.position,
            velocity: Vector::zeros(),
            alt_m: r.alt_m,
            alt_rate: 0.0,
            extrapolated: false,
        }
    }

    /// Position at `t` (within the leg).
    fn position(&self, t: f64) -> Point {
        self.origin + self.velocity * (t - self.start_s)
    }

    fn at(&self, t: f64) -> Placed {
        let dt = t - self.start_s;
        Placed {
            position: self.position(t),
            alt_m: self.alt_m.map(|a| a + self.alt_rate * dt),
            extrapolated_s: if self.extrapolated { dt } else { 0.0 },
        }
    }

    fn covers(&self, epoch: u32, t: f64) -> bool {
        self.epoch == epoch && self.start_s <= t && t <= self.end_s
    }
}

/// One aircraft over time, from its reports: see the [module documentation](self).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Track {
    /// Sorted by epoch, then start, then end; consecutive legs overlap at
    /// most in their end points.
    legs: Vec<Leg>,
}

fn finite(r: &Report) -> bool {
    r.time_s.is_finite()
        && r.position.x.is_finite()
        && r.position.y.is_finite()
        && r.alt_m.is_none_or(f64::is_finite)
}

impl Track {
    /// The track of `reports`, in any order.
    pub fn new(reports: impl IntoIterator<Item = Report>) -> Self {
        let mut reports: Vec<Report> = reports
            .into_iter()
            .filter(finite)
            .map(|mut r| {
                r.velocity = r.velocity.filter(|v| v.x.is_finite() && v.y.is_finite());
                r
            })
            .collect();
        reports.sort_by(|a, b| a.epoch.cmp(&b.epoch).then(a.time_s.total_cmp(&b.time_s)));
        let mut legs = Vec::with_capacity(2 * reports.len());
        for (i, r) in reports.iter().enumerate() {
            legs.push(Leg::instant(r));
            let next = reports.get(i + 1).filter(|n| n.epoch == r.epoch);
            match next {
                // Reports at the same instant: each holds only there.
                Some(n) if n.time_s == r.time_s => {}
                Some(n) if n.time_s - r.time_s <= MAX_INTERPOLATION_GAP_S => {
                    let dt = n.time_s - r.time_s;
                    legs.push(Leg {
                        end_s: n.time_s,
                        velocity: (n.position - r.position) / dt,
                        alt_rate: match (r.alt_m, n.alt_m) {
                            (Some(a), Some(b)) => (b - a) / dt,
                            _ => 0.0,
                        },
                        // Without both altitudes none is claimed between.
                        alt_m: r.alt_m.filter(|_| n.alt_m.is_some()),
                        ..Leg::instant(r)
                    });
                }
                _ => {
                    if let Some(v) = r.velocity {
                        legs.push(Leg {
                            end_s: r.time_s + MAX_EXTRAPOLATION_S,
                            velocity: v,
                            extrapolated: true,
                            ..Leg::instant(r)
                        });
                    }
                }
            }
        }
        Self { legs }
    }

    /// True when no report was usable.
    pub fn is_empty(&self) -> bool {
        self.legs.is_empty()
    }

    /// The aircraft at log time `t` of clock epoch `epoch`, when it can be
    /// placed there.
    pub fn at(&self, epoch: u32, t: f64) -> Option<Placed> {
        if !t.is_finite() {
            return None;
        }
        // Legs overlap only at their end points, so one of the last two
        // starting at or before `t` covers it if any does.
        let i = self
            .legs
            .partition_point(|l| (l.epoch, l.start_s) <= (epoch, t));
        let from = i.saturating_sub(2);
        self.legs
            .get(from..i)?
            .iter()
            .rev()
            .find(|l| l.covers(epoch, t))
            .map(|l| l.at(t))
    }
}

/// Where and when two aircraft came closest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Approach {
    /// Clock epoch of the instant.
    pub epoch: u32,
    /// Log time, s.
    pub time_s: f64,
    /// Horizontal distance, m.
    pub distance_m: f64,
    /// The first aircraft then.
    pub a: Placed,
    /// The second aircraft then.
    pub b: Placed,
}

/// The smallest horizontal distance between `a` and `b` at any instant at
/// which both are placed (the earliest, of equal ones); `None` when there is
/// no such instant.
pub fn closest_approach(a: &Track, b: &Track) -> Option<Approach> {
    let mut best: Option<(u32, f64, f64, Leg, Leg)> = None;
    let (mut i, mut j) = (0, 0);
    while let (Some(la), Some(lb)) = (a.legs.get(i), b.legs.get(j)) {
        if la.epoch == lb.epoch {
            let lo = la.start_s.max(lb.start_s);
            let hi = la.end_s.min(lb.end_s);
            if lo <= hi {
                // Both move straight over [lo, hi]: relative position
                // r(lo) + dv s, least at s = -r.dv / |dv|^2, within the overlap.
                let r = lb.position(lo) - la.position(lo);
                let dv = lb.velocity - la.velocity;
                let dv2 = dv.norm_squared();
                let s = if dv2 > 0.0 {
                    (-r.dot(&dv) / dv2).clamp(0.0, hi - lo)
                } else {
                    0.0
                };
                let d = (r + dv * s).norm();
                if d.is_finite() && best.is_none_or(|(_, _, bd, _, _)| d < bd) {
                    best = Some((la.epoch, lo + s, d, *la, *lb));
                }
            }
        }
        // Move on the leg that ends first (legs of an earlier epoch end
        // before any of a later one).
        if (la.epoch, la.end_s) <= (lb.epoch, lb.end_s) {
            i += 1;
        } else {
            j += 1;
        }
    }
    best.map(|(epoch, t, d, la, lb)| Approach {
        epoch,
        time_s: t,
        distance_m: d,
        a: la.at(t),
        b: lb.at(t),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(t: f64, x: f64, y: f64, v: Option<(f64, f64)>) -> Report {
        Report {
            epoch: 0,
            time_s: t,
            position: Point::new(x, y),
            velocity: v.map(|(n, e)| Vector::new(n, e)),
            alt_m: Some(100.0),
        }
    }

    fn x_at(track: &Track, t: f64) -> Option<f64> {
        track.at(0, t).map(|p| p.position.x)
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn a_single_report_is_extrapolated_with_its_velocity_and_not_too_far() {
        let track = Track::new([report(10.0, 0.0, 0.0, Some((2.0, 0.0)))]);
        assert_eq!(x_at(&track, 10.0), Some(0.0));
        assert!(close(x_at(&track, 11.5).unwrap(), 3.0));
        let end = track.at(0, 10.0 + MAX_EXTRAPOLATION_S).unwrap();
        assert!(close(end.position.x, 2.0 * MAX_EXTRAPOLATION_S));
        assert!(close(end.extrapolated_s, MAX_EXTRAPOLATION_S));
        assert_eq!(x_at(&track, 10.0 + MAX_EXTRAPOLATION_S + 0.01), None);
        // Not back in time, and not in another epoch.
        assert_eq!(x_at(&track, 9.99), None);
        assert_eq!(track.at(1, 10.0), None);
        // Without a velocity: only at its instant.
        let still = Track::new([report(10.0, 5.0, 0.0, None)]);
        assert_eq!(x_at(&still, 10.0), Some(5.0));
        assert_eq!(x_at(&still, 10.1), None);
        assert!(Track::new([]).is_empty());
        assert_eq!(Track::new([]).at(0, 0.0), None);
    }

    #[test]
    fn reports_are_interpolated_in_time_order_whatever_order_they_came_in() {
        let reports = [
            report(2.0, 20.0, 0.0, Some((10.0, 0.0))),
            report(0.0, 0.0, 0.0, Some((10.0, 0.0))),
            report(1.0, 8.0, 0.0, Some((10.0, 0.0))),
        ];
        let track = Track::new(reports);
        let mut sorted = reports;
        sorted.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
        assert_eq!(track, Track::new(sorted));
        // Between the reports their positions, not their velocities, count.
        assert!(close(x_at(&track, 0.5).unwrap(), 4.0));
        assert!(close(x_at(&track, 1.5).unwrap(), 14.0));
        assert_eq!(track.at(0, 0.5).unwrap().extrapolated_s, 0.0);
        assert_eq!(x_at(&track, 1.0), Some(8.0));
        // After the last one, extrapolated.
        let after = track.at(0, 3.0).unwrap();
        assert!(close(after.position.x, 30.0) && close(after.extrapolated_s, 1.0));
    }

    #[test]
    fn a_long_gap_is_bridged_only_as_far_as_extrapolation_reaches() {
        let gap = MAX_INTERPOLATION_GAP_S + 5.0;
        let track = Track::new([
            report(0.0, 0.0, 0.0, Some((1.0, 0.0))),
            report(gap, 100.0, 0.0, Some((1.0, 0.0))),
        ]);
        assert!(close(x_at(&track, 2.0).unwrap(), 2.0), "extrapolated");
        assert_eq!(x_at(&track, MAX_EXTRAPOLATION_S + 0.5), None);
        assert_eq!(x_at(&track, gap - 0.5), None);
        assert_eq!(x_at(&track, gap), Some(100.0));
        // A gap within the limit is interpolated, not extrapolated.
        let short = Track::new([
            report(0.0, 0.0, 0.0, Some((1.0, 0.0))),
            report(MAX_INTERPOLATION_GAP_S, 50.0, 0.0, Some((1.0, 0.0))),
        ]);
        assert!(close(x_at(&short, 4.0).unwrap(), 40.0));
    }

    #[test]
    fn reports_at_one_instant_and_epochs_are_kept_apart() {
        // Two sources of one aircraft at the same time: no division by zero.
        let track = Track::new([
            report(0.0, 0.0, 0.0, None),
            report(1.0, 10.0, 0.0, None),
            report(1.0, 12.0, 0.0, None),
            report(2.0, 22.0, 0.0, None),
        ]);
        assert!(close(x_at(&track, 0.5).unwrap(), 5.0));
        assert!(close(x_at(&track, 1.5).unwrap(), 17.0));
        let x1 = x_at(&track, 1.0).unwrap();
        assert!(x1 == 10.0 || x1 == 12.0, "{x1}");
        // The log's clock went back: epoch 1 restarts at 0 s.
        let mut later = report(0.5, 500.0, 0.0, None);
        later.epoch = 1;
        let mut after = report(1.5, 600.0, 0.0, None);
        after.epoch = 1;
        let track = Track::new([
            report(0.0, 0.0, 0.0, None),
            later,
            report(1.0, 10.0, 0.0, None),
            after,
        ]);
        assert!(close(x_at(&track, 0.8).unwrap(), 8.0));
        assert!(close(track.at(1, 1.0).unwrap().position.x, 550.0));
        assert_eq!(track.at(1, 0.2), None);
        // Nothing that is not finite gets in.
        let track = Track::new([
            report(f64::NAN, 0.0, 0.0, None),
            report(0.0, f64::INFINITY, 0.0, None),
            report(1.0, 1.0, 0.0, Some((f64::NAN, 0.0))),
        ]);
        assert_eq!(x_at(&track, 1.0), Some(1.0));
        assert_eq!(x_at(&track, 1.5), None, "no velocity to extrapolate with");
        assert_eq!(track.at(0, f64::NAN), None);
    }

    /// Two straight crossing tracks sampled at 1 Hz, out of phase: the
    /// closest approach falls between the samples of both and is found
    /// exactly (checked by brute force at 1 ms).
    #[test]
    fn the_closest_approach_is_found_between_reports() {
        // Own north at 10 m/s from the origin, fixes on the second;
        // intruder east at 40 m/s crossing the own path 25 m ahead of the
        // own aircraft at 20.25 s, reports at 0.9 s past each second: the
        // closest approach (24.3 m at 20.4 s) falls between the reports of
        // both.
        let own_at = |t: f64| Point::new(10.0 * t, 0.0);
        let intruder_at = |t: f64| Point::new(227.5, 40.0 * (t - 20.25));
        let own = Track::new((0..40).map(|k| {
            let t = f64::from(k) * 1.0;
            let p = own_at(t);
            report(t, p.x, p.y, Some((10.0, 0.0)))
        }));
        let intruder = Track::new((0..40).map(|k| {
            let t = f64::from(k) + 0.9;
            let p = intruder_at(t);
            report(t, p.x, p.y, Some((0.0, 40.0)))
        }));
        let (t_true, d_true) = (0..40_000)
            .map(|ms| f64::from(ms) * 1e-3 + 0.9)
            .filter(|&t| t <= 39.0)
            .map(|t| (t, (intruder_at(t) - own_at(t)).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let cpa = closest_approach(&own, &intruder).unwrap();
        assert!(
            (cpa.distance_m - d_true).abs() < 1e-3,
            "{cpa:?} vs {d_true}"
        );
        assert!((cpa.time_s - t_true).abs() < 2e-3, "{cpa:?} vs {t_true}");
        assert!(cpa.a.extrapolated_s == 0.0 && cpa.b.extrapolated_s == 0.0);
        let d = cpa.b.position - cpa.a.position;
        assert!((d.norm() - cpa.distance_m).abs() < 1e-9);
        // Symmetric.
        let back = closest_approach(&intruder, &own).unwrap();
        assert!((back.distance_m - cpa.distance_m).abs() < 1e-9);
        assert!((back.time_s - cpa.time_s).abs() < 1e-9);
        // Sampled at the intruder's report instants it would be far off.
        let sampled = (0..40)
            .map(|k| f64::from(k) + 0.9)
            .map(|t| (intruder_at(t) - own_at(t)).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(sampled - d_true > 5.0, "{sampled} vs {d_true}");
    }

    #[test]
    fn the_closest_approach_stops_where_a_track_can_no_longer_be_placed() {
        // The intruder's reports stop at 10 s, heading straight for the own
        // aircraft, which hovers: extrapolated for 3 s, not to the collision.
        let own = Track::new((0..30).map(|k| report(f64::from(k), 0.0, 0.0, Some((0.0, 0.0)))));
        let intruder = Track::new((0..=10).map(|k| {
            let t = f64::from(k);
            report(t, 300.0 - 20.0 * t, 0.0, Some((-20.0, 0.0)))
        }));
        let cpa = closest_approach(&own, &intruder).unwrap();
        let limit = 10.0 + MAX_EXTRAPOLATION_S;
        assert!(close(cpa.time_s, limit), "{cpa:?}");
        assert!(close(cpa.distance_m, 300.0 - 20.0 * limit));
        assert!(close(cpa.b.extrapolated_s, MAX_EXTRAPOLATION_S));
        // No instant in common: none.
        let early = Track::new([report(0.0, 0.0, 0.0, None)]);
        let late = Track::new([report(5.0, 0.0, 0.0, None)]);
        assert_eq!(closest_approach(&early, &late), None);
        assert_eq!(closest_approach(&Track::default(), &late), None);
        // Other epochs never meet, even at equal times.
        let mut other = report(0.0, 1.0, 0.0, None);
        other.epoch = 1;
        assert_eq!(closest_approach(&early, &Track::new([other])), None);
    }
}
