//! The traffic of an encounter: each intruder's true flight and what it
//! broadcasts about it.
//!
//! Flight, by [`TrafficModel`] (`SitlOptions::traffic_model`):
//! - `Paper` (the default): exactly as [`crate::sim`] flies it, so that a
//!   seed gives the same intruder paths here as in `intentcas simulate`:
//!   the open-loop Dubins turn-rate schedule through its route computed once
//!   from its start ([`crate::prediction::predict_turn_rates`]), plus a fresh
//!   disturbance `w ~ U[-d, d]` each control period, clamped to its turn
//!   bound, from a `ChaCha8Rng` per intruder seeded as the in-process
//!   simulation seeds it. Between control periods the state is the same
//!   Euler step taken part-way (a straight line), so positions at the period
//!   boundaries are bit for bit those of `intentcas simulate` in calm air.
//!   Drift is never corrected: the intruder wanders off its route.
//! - `Autopilot`: it follows its route's nominal path (that same Dubins
//!   schedule rolled out from its start: the path the daemon predicts for
//!   it) with an L1 guidance law ([`super::pathfollow`]: ArduPlane's,
//!   `NAVL1_PERIOD` 17 s, `NAVL1_DAMPING` 0.75, plus a curvature
//!   feed-forward), every physics tick ([`TICK_MS`]). The law commands a
//!   lateral acceleration from the ground velocity; it turns at `a / V`,
//!   limited to its true turn-rate limit; the seeded disturbance of the
//!   period (the same stream and draws as the paper's) is added to that
//!   command within the same limit, so there is still uncertainty within
//!   the declared bound, but the drift it causes is flown out. It keeps its
//!   airspeed (the declared speed) and appears crabbed onto its start
//!   heading. The Dubins path rather than straight legs between the
//!   waypoints: the path is what the encounter declares (waypoint headings
//!   included) and what the daemon predicts, so the model differs from the
//!   prediction only by what real traffic adds (disturbance, wind, the
//!   limit in wind), not by a different reading of the route.
//!
//! Wind (`SitlOptions::wind`, [`super::wind`]; the field is built from the
//! spec and seed the own aircraft's is): ground velocity = air velocity +
//! wind, in both models, sampled per tick. The paper's model flies through
//! the air mass and drifts with it uncorrected; path following holds the
//! ground track (it crabs). A Dubins arc is planned at the turn-rate limit,
//! so downwind it needs more than the limit: in wind a path-following
//! intruder is carried outside its turns by up to a few tens of metres
//! (5 m/s at 12 m/s: about 17 m) and converges again after them.
//!
//! Broadcasts, every [`REPORT_PERIOD_MS`] of simulated time:
//! - `ADSB_VEHICLE` from the own system's ADS-B receiver (component 156):
//!   degE7, geometric altitude in mm (the origin's), heading in cdeg (the
//!   course over ground, as the message defines it), horizontal velocity
//!   (the ground speed) in cm/s, valid-field flags as PX4 sets them. Report
//!   loss, Gaussian position noise and latency ([`ReportEffects`]) apply here,
//!   from their own seeded generator so that they never change the paths.
//! - `UTM_GLOBAL_POSITION` for intent `next` and `route`, from the intruder's
//!   own system id ([`crate::encounter::Encounter::intruder_system_id`],
//!   component 1), with the next waypoint and the ICAO address in the first
//!   three bytes of `uas_id`; its velocity is the ground velocity.
//! - For intent `route`, the intruder is a MAVLink system of its own:
//!   `HEARTBEAT`, `GLOBAL_POSITION_INT` (ground velocity; `hdg` the heading
//!   its nose points, the message's yaw) and `MISSION_CURRENT`, and it
//!   serves its route as a mission.
//!
//! In calm air course and heading coincide and every field is as before.
//!
//! The "next waypoint" is the first route waypoint its nominal path has not
//! passed yet, as [`crate::sim`] tells its controller: by the nominal
//! timing in the paper's model, by its progress along the path under path
//! following (wind makes it early or late).
//!
//! Faults and generated traffic ([`super::faults`]), in both models: an
//! intruder's true turn-rate limit may exceed the declared one (its paths
//! are planned, and flown, with the true one), it may pursue the own
//! aircraft for a while or divert from its route, each still announcing its
//! declared route; generated intruders appear on straight crossings ahead
//! of the own aircraft and are retired when far away and opening, or after
//! twice their time to closest approach plus two minutes. Every intruder
//! has a serial (its place in the run's roster) that the report's
//! per-intruder figures use. Under path following a diverting intruder
//! follows its diversion's Dubins path (planned from where it is along its
//! track); a pursuer steers onto a collision course reckoned in the air
//! mass, from the own aircraft's ground velocity (its last two positions),
//! and after the pursuit holds the ground track it had.
//!
//! Determinism: everything is a function of simulated time in whole ticks
//! and the seed (the disturbance, the report effects, the generator and the
//! gusts each from their own stream); nothing reads a clock.
//!
//! Limitation: the traffic is flat at the origin's altitude and flies at
//! constant airspeed; only a pursuer reacts to the own aircraft; there is
//! no roll dynamics (the turn rate changes at once).

use std::collections::VecDeque;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::TrafficModel;
use super::clock::TICK_MS;
use super::faults::{TrafficBehaviour, TrafficFault, TrafficGenerator};
use super::mission::{MissionServer, deg_e7};
use super::modes::{self, FlightMode};
use super::pathfollow::{Follower, Path};
use super::wind::{WindField, WindSpec};
use super::wire::{self, Sender, cdeg, cm_s};
use crate::config::Autopilot as Flavour;
use crate::encounter::{Encounter, FIRST_INTRUDER_SYSTEM_ID, IntentKind};
use crate::geo::LocalFrame;
use crate::link::MavMessage;
use crate::link::dialect::{
    ADSB_VEHICLE_DATA, AdsbAltitudeType, AdsbEmitterType, AdsbFlags, MavType,
    UTM_GLOBAL_POSITION_DATA, UtmDataAvailFlags, UtmFlightState,
};
use crate::model::{self, Input, Point, State, Vector, bearing, wrap_angle};
use crate::prediction::{Intent, predict_turn_rates};

/// Traffic reports go out this often, ms of simulated time.
pub const REPORT_PERIOD_MS: u64 = 1_000;
/// `MAV_COMP_ID_ADSB`: the ADS-B receiver on the own autopilot.
pub const ADSB_COMPONENT_ID: u8 = 156;
/// Generated intruders' ICAO addresses: this base plus their serial.
const GENERATED_ICAO_BASE: u32 = 0xE0_0000;
/// Addresses available to generated intruders (before they repeat).
const GENERATED_ICAO_SPAN: u32 = 0x10_0000;
/// A generated intruder lives twice its time to closest approach plus this, s.
const GENERATED_EXTRA_LIFE_S: f64 = 120.0;

/// `d` in whole milliseconds, saturated.
fn duration_ms(d: std::time::Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

/// What happens to ADS-B reports between the intruder and the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReportEffects {
    /// Probability that a report is lost, in `[0, 1]`.
    pub loss: f64,
    /// Standard deviation of the position noise on each axis, m.
    pub noise_m: f64,
    /// Delay of each report, ms of simulated time.
    pub latency_ms: u64,
}

/// One intruder's truth.
pub(crate) struct Intruder {
    pub id: String,
    pub icao: u32,
    pub system_id: u8,
    /// Its index in the run's roster (and the report's `per_intruder`).
    pub serial: usize,
    intent: IntentKind,
    /// Its airspeed (the declared speed), m/s.
    speed: f64,
    /// The true turn-rate limit (the declared one times the fault's factor).
    u_max: f64,
    disturbance: f64,
    behaviour: TrafficBehaviour,
    /// Turn rates from step `schedule_from` on (the paper's model flies
    /// them; the autopilot's follows the path they give).
    schedule: Vec<f64>,
    schedule_from: u64,
    diverted: bool,
    /// Route waypoints, when the nominal path passes each (ms) and at
    /// which of its steps.
    route: Vec<(State, u64, usize)>,
    /// Simulated time of its step 0, ms.
    born_ms: u64,
    /// Generated traffic only: retired when far and opening, or at this time.
    retire: Option<(f64, u64)>,
    k: u64,
    /// The paper's model: its state at step `k` relative to the air mass
    /// (its position plus the air mass's drift since its birth is where it
    /// is), and its turn rate over step `k`.
    state_k: State,
    u_k: f64,
    pilot: Pilot,
    rng: ChaCha8Rng,
    pub server: Option<MissionServer>,
}

/// How an intruder flies ([`TrafficModel`]).
enum Pilot {
    /// Open loop; the air mass had drifted this far when it was born.
    Paper { drift_from: Vector },
    /// Path following.
    Autopilot(Box<Autopiloted>),
}

/// An intruder under path following.
struct Autopiloted {
    /// Its true state at the traffic's clock (heading: where the nose points).
    state: State,
    follower: Follower,
    leg: Leg,
    /// The disturbance drawn for the current control period, rad/s.
    w: f64,
    /// Route waypoints passed, by its progress along the route's path.
    passed: usize,
}

/// What a path-following intruder is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Leg {
    /// Following its route's nominal path.
    Route,
    /// Following its diversion's path.
    Diverted,
    /// Steering onto a collision course (no path).
    Pursuing,
    /// Holding the ground track it had when the pursuit ended.
    StraightOn,
}

/// `s` moved by `offset`; `s` itself when there is no offset, so that calm
/// air changes no bit.
fn shifted(s: State, offset: Vector) -> State {
    if offset == Vector::zeros() {
        s
    } else {
        State::new(s.x + offset.x, s.y + offset.y, s.heading)
    }
}

/// The heading whose air velocity at `speed` plus `wind` lies along
/// `course` (the crab angle an autopilot holds on a track in wind).
fn crab(course: f64, speed: f64, wind: Vector) -> f64 {
    if wind == Vector::zeros() || speed <= 0.0 {
        return course;
    }
    let (sin, cos) = course.sin_cos();
    let across = wind.dot(&Vector::new(-sin, cos));
    course - (across / speed).clamp(-1.0, 1.0).asin()
}

impl Intruder {
    /// The turn rate of step `k`, from what it is meant to do and, when it
    /// pursues, where the own aircraft is now; `offset` is the air mass's
    /// drift since its birth (the paper's model flies relative to it).
    fn draw_turn_rate(
        &mut self,
        own: &State,
        own_speed: f64,
        dt: f64,
        total_steps: usize,
        offset: Vector,
    ) {
        // Drawn whatever happens next, so a behaviour never shifts the
        // disturbance of the steps after it.
        let w = self.draw_disturbance();
        let here = shifted(self.state_k, offset);
        let t_s = (self.born_ms as f64 / 1000.0) + self.k as f64 * dt;
        match self.behaviour {
            TrafficBehaviour::Pursue { from_s, for_s } if t_s >= from_s => {
                self.u_k = if t_s < from_s + for_s {
                    let aim = intercept(&here, self.speed, own, own_speed);
                    let to_own = bearing(here.position(), aim);
                    (wrap_angle(to_own - here.heading) / dt).clamp(-self.u_max, self.u_max)
                } else {
                    w.clamp(-self.u_max, self.u_max)
                };
                return;
            }
            TrafficBehaviour::Divert { from_s, to } if !self.diverted && t_s >= from_s => {
                self.diverted = true;
                let left =
                    total_steps.saturating_sub(usize::try_from(self.k).unwrap_or(usize::MAX));
                self.schedule = predict_turn_rates(
                    here,
                    self.speed,
                    self.u_max,
                    &Intent::Next(to),
                    dt,
                    left.max(1),
                )
                .unwrap_or_default();
                self.schedule_from = self.k;
            }
            _ => {}
        }
        let d = self
            .k
            .checked_sub(self.schedule_from)
            .and_then(|i| usize::try_from(i).ok())
            .and_then(|i| self.schedule.get(i))
            .copied()
            .unwrap_or(0.0);
        self.u_k = (d + w).clamp(-self.u_max, self.u_max);
    }

    /// This control period's disturbance, from its own stream.
    fn draw_disturbance(&mut self) -> f64 {
        if self.disturbance > 0.0 {
            self.rng.random_range(-self.disturbance..=self.disturbance)
        } else {
            0.0
        }
    }

    /// The start of control period `k` under path following: the
    /// disturbance of the period, and whether a fault changes what it
    /// follows (`wind` is the wind now).
    fn autopilot_period(&mut self, dt: f64, total_steps: usize, wind: Vector) {
        let w = self.draw_disturbance();
        let t_s = (self.born_ms as f64 / 1000.0) + self.k as f64 * dt;
        let (speed, u_max, k) = (self.speed, self.u_max, self.k);
        let behaviour = self.behaviour;
        let Pilot::Autopilot(ap) = &mut self.pilot else {
            return;
        };
        ap.w = w;
        let here = ap.state;
        let v = here.direction() * speed + wind;
        let course = if v.norm() > 0.0 {
            v.y.atan2(v.x)
        } else {
            here.heading
        };
        match behaviour {
            TrafficBehaviour::Pursue { from_s, for_s } if t_s >= from_s => {
                if t_s < from_s + for_s {
                    ap.leg = Leg::Pursuing;
                } else if ap.leg != Leg::StraightOn {
                    // As the paper's pursuer flies straight on after, but
                    // holding that ground track in the wind.
                    ap.leg = Leg::StraightOn;
                    ap.follower = Follower::new(Path::ray(here.position(), course));
                }
            }
            TrafficBehaviour::Divert { from_s, to } if !self.diverted && t_s >= from_s => {
                self.diverted = true;
                // Planned over the ground from where it is, along its
                // track, with its true limit, as the paper's model plans it.
                let left = total_steps.saturating_sub(usize::try_from(k).unwrap_or(usize::MAX));
                let from = State::new(here.x, here.y, course);
                let rates =
                    predict_turn_rates(from, speed, u_max, &Intent::Next(to), dt, left.max(1))
                        .unwrap_or_default();
                let mut path = Vec::with_capacity(rates.len() + 1);
                model::rollout_turn_rates(from, speed, &rates, dt, &mut path);
                ap.follower = Follower::new(Path::through(&path));
                ap.leg = Leg::Diverted;
            }
            _ => {}
        }
    }

    /// Flies one tick of `h` seconds under path following in `wind`,
    /// pursuers steering on `own` moving at `own_velocity` over the
    /// ground; `dt` is the control period.
    fn autopilot_tick(&mut self, h: f64, wind: Vector, own: &State, own_velocity: Vector, dt: f64) {
        let (speed, u_max) = (self.speed, self.u_max);
        let Pilot::Autopilot(ap) = &mut self.pilot else {
            return;
        };
        let s = ap.state;
        let v = s.direction() * speed + wind;
        let u = if ap.leg == Leg::Pursuing {
            // The paper's pursuit law, on a collision course reckoned in
            // the air mass (where it flies at its airspeed in any
            // direction and the own aircraft moves at its ground velocity
            // less the wind): turn to it within a control period.
            let aim = intercept_moving(s.position(), speed, own.position(), own_velocity - wind);
            (wrap_angle(bearing(s.position(), aim) - s.heading) / dt).clamp(-u_max, u_max)
        } else {
            let a = ap.follower.lateral_acceleration(s.position(), v, s.heading);
            // A coordinated turn at the bank `atan(a / g)` turns at `a / V`;
            // the limit is the bank's (its turn-rate limit), and the
            // disturbance perturbs what it commands within the same limit.
            let commanded = if speed > 0.0 {
                (a / speed).clamp(-u_max, u_max)
            } else {
                0.0
            };
            (commanded + ap.w).clamp(-u_max, u_max)
        };
        // The heading at mid-tick: the arc's chord, to second order.
        let mid = s.heading + 0.5 * u * h;
        let (sin, cos) = mid.sin_cos();
        let next = State::new(
            s.x + (speed * cos + wind.x) * h,
            s.y + (speed * sin + wind.y) * h,
            wrap_angle(s.heading + u * h),
        );
        if next.is_finite() {
            ap.state = next;
        }
        if ap.leg == Leg::Route {
            let seg = ap.follower.segment();
            ap.passed = self
                .route
                .iter()
                .take_while(|(_, _, step)| *step <= seg)
                .count()
                .max(ap.passed);
        }
    }

    /// Index of the first route waypoint not yet passed at `t`: by the
    /// nominal path's timing in the paper's model; by its progress along
    /// the path under path following (wind makes it early or late), and
    /// once it has left its route (while still announcing it), by the
    /// timing again, never going back.
    fn next_index(&self, t: u64) -> usize {
        let by_time = self.route.iter().take_while(|(_, at, _)| *at <= t).count();
        match &self.pilot {
            Pilot::Paper { .. } => by_time,
            Pilot::Autopilot(ap) if ap.leg == Leg::Route => ap.passed,
            Pilot::Autopilot(ap) => ap.passed.max(by_time),
        }
    }

    /// Simulated time of its current step, ms.
    fn step_ms(&self, step_ms: u64) -> u64 {
        self.born_ms + self.k * step_ms
    }

    /// Its true state at `t`, the traffic's clock being at `clock_ms` with
    /// the air mass drifted by `drift` and blowing `wind`.
    fn state_at(&self, t: u64, step_ms: u64, clock_ms: u64, drift: Vector, wind: Vector) -> State {
        let beyond = t.saturating_sub(clock_ms) as f64 / 1000.0;
        match &self.pilot {
            Pilot::Paper { drift_from } => {
                let into = t.saturating_sub(self.step_ms(step_ms)) as f64 / 1000.0;
                let air = model::step(self.state_k, Input::new(self.speed, self.u_k), into);
                let offset = if beyond > 0.0 {
                    drift + wind * beyond - drift_from
                } else {
                    drift - drift_from
                };
                shifted(air, offset)
            }
            Pilot::Autopilot(ap) if beyond > 0.0 => {
                let v = ap.state.direction() * self.speed + wind;
                State::new(
                    ap.state.x + v.x * beyond,
                    ap.state.y + v.y * beyond,
                    ap.state.heading,
                )
            }
            Pilot::Autopilot(ap) => ap.state,
        }
    }
}

/// What an intruder flies and shares, whether from the encounter or generated.
struct Flight {
    id: String,
    icao: u32,
    system_id: u8,
    start: State,
    speed: f64,
    declared_u_max: f64,
    fault: Option<TrafficFault>,
    disturbance: f64,
    intent: IntentKind,
    /// Route waypoints with their headings as declared (`None`: derived).
    route: Vec<(Point, Option<f64>)>,
    targets: Vec<State>,
    born_ms: u64,
    steps: usize,
    retire: Option<(f64, u64)>,
    seed: u64,
}

/// Every intruder of an encounter and the reports they make.
pub(crate) struct Traffic {
    pub intruders: Vec<Intruder>,
    /// Each intruder's state at the time of the latest advance, in order.
    states: Vec<State>,
    /// Id and ICAO address of every intruder ever flown, by serial.
    pub roster: Vec<(String, u32)>,
    step_ms: u64,
    /// Steps of the encounter's duration.
    total_steps: usize,
    frame: LocalFrame,
    flavour: Flavour,
    own_system: u8,
    epoch_us: u64,
    effects: ReportEffects,
    effects_rng: ChaCha8Rng,
    delayed: VecDeque<(u64, MavMessage)>,
    generator: Option<Generator>,
    model: TrafficModel,
    wind: WindField,
    /// The time the traffic has been flown to in whole ticks, ms.
    clock_ms: u64,
    /// How far the air mass has moved since time 0 by `clock_ms`, m.
    drift: Vector,
    /// The wind at the latest advance, m/s.
    wind_now: Vector,
    /// The own aircraft's position at the latest advance and its time.
    own_last: Option<(u64, Point)>,
}

/// The state of the traffic generator.
struct Generator {
    spec: TrafficGenerator,
    rng: ChaCha8Rng,
    next_ms: u64,
    /// System ids free for generated intruders that share their route.
    free_ids: Vec<u8>,
    spawned: u64,
    retired: u64,
}

/// Why the traffic could not be set up.
pub(crate) enum TrafficError {
    Route(String, crate::prediction::PredictionError),
    Geo(crate::geo::GeoError),
    UnknownIntruder(String),
}

impl Traffic {
    /// The traffic of `encounter`, stepped every `step_ms` as the in-process
    /// simulation steps it with `seed`. `epoch_us` is the Unix time of
    /// simulated time 0 (UTM reports carry UTC). `faults` change what some
    /// intruders fly; `generator` adds traffic over time; `model` is how
    /// they fly their routes, in `wind` (the field the own aircraft gets
    /// from the same spec and seed).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        encounter: &Encounter,
        frame: LocalFrame,
        flavour: Flavour,
        own_system: u8,
        step_ms: u64,
        seed: u64,
        epoch_us: u64,
        effects: ReportEffects,
        faults: &[TrafficFault],
        generator: Option<&TrafficGenerator>,
        model: TrafficModel,
        wind: WindSpec,
    ) -> Result<Self, TrafficError> {
        if let Some(f) = faults
            .iter()
            .find(|f| !encounter.intruders.iter().any(|i| i.id == f.intruder))
        {
            return Err(TrafficError::UnknownIntruder(f.intruder.clone()));
        }
        let dt = step_ms as f64 / 1000.0;
        // As crate::sim: the schedule is as long as the encounter.
        let total_steps = (encounter.duration_s / dt).ceil() as usize;
        let mut traffic = Self {
            intruders: Vec::with_capacity(encounter.intruders.len()),
            states: Vec::new(),
            roster: Vec::new(),
            step_ms,
            total_steps,
            frame,
            flavour,
            own_system,
            epoch_us,
            effects,
            // Its own stream: report effects must not move the intruders.
            effects_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_AD5B_0000_0001),
            delayed: VecDeque::new(),
            generator: None,
            model,
            wind: WindField::new(wind, seed, TICK_MS),
            clock_ms: 0,
            drift: Vector::zeros(),
            wind_now: Vector::zeros(),
            own_last: None,
        };
        traffic.wind_now = traffic.wind.at(0);
        for (i, spec) in encounter.intruders.iter().enumerate() {
            let lim = spec.limits();
            let flight = Flight {
                id: spec.id.clone(),
                icao: spec.icao_address().unwrap_or(0),
                system_id: encounter.intruder_system_id(i).unwrap_or(u8::MAX),
                start: spec.start_state(),
                speed: spec.speed_mps,
                declared_u_max: lim.turn_rate_max,
                fault: faults.iter().find(|f| f.intruder == spec.id).cloned(),
                disturbance: spec.disturbance(),
                intent: spec.intent,
                route: spec
                    .route
                    .iter()
                    .map(|w| (w.position(), w.heading_deg))
                    .collect(),
                targets: spec.route_targets(),
                born_ms: 0,
                steps: total_steps,
                retire: None,
                seed: crate::sim::intruder_seed(seed, i),
            };
            traffic.add(
                flight,
                &encounter.ownship.start_state(),
                encounter.ownship.limits().speed_max,
            )?;
        }
        if let Some(spec) = generator {
            let first_free = usize::from(FIRST_INTRUDER_SYSTEM_ID) + encounter.intruders.len();
            traffic.generator = Some(Generator {
                spec: spec.clone(),
                rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6E4E_7A70_0000_0002),
                next_ms: duration_ms(spec.every).max(step_ms).div_ceil(step_ms) * step_ms,
                free_ids: (first_free..=254)
                    .rev()
                    .filter_map(|id| u8::try_from(id).ok())
                    .collect(),
                spawned: 0,
                retired: 0,
            });
        }
        Ok(traffic)
    }

    /// Puts one intruder in the air, the own aircraft being at `own` flying
    /// at `own_speed`.
    fn add(&mut self, f: Flight, own: &State, own_speed: f64) -> Result<(), TrafficError> {
        let dt = self.step_ms as f64 / 1000.0;
        let factor = f.fault.as_ref().map_or(1.0, |x| x.turn_rate_factor);
        let u_max = f.declared_u_max * factor;
        // Its paths are planned with its true limit: one that can turn
        // harder than it declares really does.
        let (schedule, path) =
            crate::sim::route_schedule(f.start, f.speed, u_max, &f.targets, dt, f.steps)
                .map_err(|e| TrafficError::Route(f.id.clone(), e))?;
        let route: Vec<(State, u64, usize)> = crate::sim::route_steps(&path, &f.targets)
            .map(|(wp, i)| (wp, i as u64 * self.step_ms + f.born_ms, i))
            .collect();
        let pilot = match self.model {
            TrafficModel::Paper => Pilot::Paper {
                drift_from: self.drift,
            },
            // Already established on its track when it appears: crabbed
            // into the wind so that its ground track is its heading.
            TrafficModel::Autopilot => Pilot::Autopilot(Box::new(Autopiloted {
                state: State::new(
                    f.start.x,
                    f.start.y,
                    crab(f.start.heading, f.speed, self.wind_now),
                ),
                follower: Follower::new(Path::through(&path)),
                leg: Leg::Route,
                w: 0.0,
                passed: 0,
            })),
        };
        let server = match f.intent {
            IntentKind::Route => Some(
                MissionServer::new(self.flavour, &self.frame, f.start.position(), &f.route)
                    .map_err(TrafficError::Geo)?,
            ),
            _ => None,
        };
        let serial = self.roster.len();
        self.roster.push((f.id.clone(), f.icao));
        let mut intruder = Intruder {
            id: f.id,
            icao: f.icao,
            system_id: f.system_id,
            serial,
            intent: f.intent,
            speed: f.speed,
            u_max,
            disturbance: f.disturbance,
            behaviour: f.fault.map_or(TrafficBehaviour::Route, |x| x.behaviour),
            schedule,
            schedule_from: 0,
            diverted: false,
            route,
            born_ms: f.born_ms,
            retire: f.retire,
            k: 0,
            state_k: f.start,
            u_k: 0.0,
            pilot,
            rng: ChaCha8Rng::seed_from_u64(f.seed),
            server,
        };
        match intruder.pilot {
            Pilot::Paper { .. } => {
                intruder.draw_turn_rate(own, own_speed, dt, self.total_steps, Vector::zeros());
            }
            Pilot::Autopilot(_) => intruder.autopilot_period(dt, self.total_steps, self.wind_now),
        }
        self.intruders.push(intruder);
        Ok(())
    }

    /// Flies every intruder to `t`, pursuers steering on `own` (the own
    /// aircraft at `t`, flying at `own_speed`); then retires and spawns
    /// generated traffic. The wind is taken tick by tick: the paper's model
    /// steps its control periods through the air mass, which drifts under
    /// it; path following flies each tick.
    pub fn advance_to(&mut self, t: u64, own: &State, own_speed: f64) {
        let dt = self.step_ms as f64 / 1000.0;
        let total = self.total_steps;
        let step_ms = self.step_ms;
        let h = TICK_MS as f64 / 1000.0;
        let own_velocity = self.own_velocity(t, own, own_speed);
        while self.clock_ms + TICK_MS <= t {
            let wind = self.wind.at(self.clock_ms);
            let next = self.clock_ms + TICK_MS;
            let drift = if wind == Vector::zeros() {
                self.drift
            } else {
                self.drift + wind * h
            };
            for i in &mut self.intruders {
                match &i.pilot {
                    Pilot::Paper { drift_from } => {
                        let drift_from = *drift_from;
                        while i.step_ms(step_ms) + step_ms <= next {
                            i.state_k = model::step(i.state_k, Input::new(i.speed, i.u_k), dt);
                            i.k += 1;
                            i.draw_turn_rate(own, own_speed, dt, total, drift - drift_from);
                        }
                    }
                    Pilot::Autopilot(_) => {
                        // Born at `next` or later: nothing to fly yet.
                        if i.born_ms <= self.clock_ms {
                            i.autopilot_tick(h, wind, own, own_velocity, dt);
                        }
                        while i.step_ms(step_ms) + step_ms <= next {
                            i.k += 1;
                            i.autopilot_period(dt, total, wind);
                        }
                    }
                }
            }
            self.drift = drift;
            self.clock_ms = next;
        }
        self.wind_now = self.wind.at(t.max(self.clock_ms));
        let (clock, drift, wind) = (self.clock_ms, self.drift, self.wind_now);
        self.states.clear();
        self.states.extend(
            self.intruders
                .iter()
                .map(|i| i.state_at(t, step_ms, clock, drift, wind)),
        );
        if self.generator.is_some() {
            self.retire(t, own, own_speed);
            self.spawn_due(t, own, own_speed);
            let known = self.states.len();
            self.states.extend(
                self.intruders[known..]
                    .iter()
                    .map(|i| i.state_at(t, step_ms, clock, drift, wind)),
            );
        }
    }

    /// The own aircraft's ground velocity at `t`: from its positions at
    /// this advance and the one before (whatever wind it flies in), else
    /// along its heading at `own_speed`.
    fn own_velocity(&mut self, t: u64, own: &State, own_speed: f64) -> Vector {
        let along = own.direction() * own_speed;
        let v = match self.own_last {
            Some((at, p)) if t > at => (own.position() - p) / ((t - at) as f64 / 1000.0),
            _ => along,
        };
        self.own_last = Some((t, own.position()));
        if v.x.is_finite() && v.y.is_finite() {
            v
        } else {
            along
        }
    }

    /// Ground course (rad), ground speed (m/s) and ground velocity of an
    /// intruder in state `s` flying at airspeed `speed`: its air velocity
    /// plus the wind (exactly its air velocity in calm air).
    fn ground(&self, s: &State, speed: f64) -> (f64, f64, Vector) {
        let air = s.direction() * speed;
        if self.wind_now == Vector::zeros() {
            return (s.heading, speed, air);
        }
        let v = air + self.wind_now;
        let course = if v.norm() > 0.0 {
            v.y.atan2(v.x)
        } else {
            s.heading
        };
        (course, v.norm(), v)
    }

    /// Generated intruders far away and opening, or past their time, leave.
    fn retire(&mut self, t: u64, own: &State, own_speed: f64) {
        let own_velocity = own.direction() * own_speed;
        let mut keep = Vec::with_capacity(self.states.len());
        for (i, s) in self.intruders.iter().zip(&self.states) {
            let gone = i.retire.is_some_and(|(beyond, until)| {
                let rel = s.position() - own.position();
                let (_, _, v) = self.ground(s, i.speed);
                let closing = (v - own_velocity).dot(&rel) < 0.0;
                t >= until || (rel.norm() > beyond && !closing)
            });
            keep.push(!gone);
        }
        if keep.iter().all(|k| *k) {
            return;
        }
        let before = self.intruders.len();
        let mut flags = keep.iter();
        self.states
            .retain(|_| flags.next().copied().unwrap_or(true));
        let mut flags = keep.into_iter();
        let mut freed = Vec::new();
        self.intruders.retain(|i| {
            let stay = flags.next().unwrap_or(true);
            if !stay {
                tracing::debug!(id = %i.id, t_s = t as f64 / 1000.0, "sitl: intruder retired");
                if i.server.is_some() {
                    freed.push(i.system_id);
                }
            }
            stay
        });
        let removed = before - self.intruders.len();
        if let Some(g) = self.generator.as_mut() {
            g.retired += removed as u64;
            g.free_ids.extend(freed);
        }
    }

    /// A new generated intruder when one is due (and there is room).
    fn spawn_due(&mut self, t: u64, own: &State, own_speed: f64) {
        let Some(g) = self.generator.as_mut() else {
            return;
        };
        if t < g.next_ms {
            return;
        }
        let every = duration_ms(g.spec.every).max(self.step_ms);
        g.next_ms = (t + every).div_ceil(self.step_ms) * self.step_ms;
        let alive = self.intruders.iter().filter(|i| i.retire.is_some()).count();
        if alive >= g.spec.max_alive {
            return;
        }
        let spec = g.spec.clone();
        let draw = |rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)| {
            if hi > lo {
                rng.random_range(lo..=hi)
            } else {
                lo
            }
        };
        // Every draw is made in the same order whatever it gives.
        let tau = draw(&mut g.rng, spec.time_to_cpa_s);
        let speed = draw(&mut g.rng, spec.speed_mps);
        // Not from within 30 deg of the own heading: those would be
        // overtakes lasting longer than the run.
        let crossing = g.rng.random_range(30f64..=330.0).to_radians();
        let miss = draw(&mut g.rng, spec.miss_distance_m)
            * if g.rng.random_range(0.0..1.0) < 0.5 {
                -1.0
            } else {
                1.0
            };
        let intent_draw = g.rng.random_range(0u8..3);
        let seed_i = g.rng.random_range(0..u64::MAX);
        let serial = self.roster.len();
        let heading = own.heading + crossing;
        let (sin, cos) = heading.sin_cos();
        let along = Vector::new(cos, sin);
        let across = Vector::new(-sin, cos);
        let own_cpa = own.position() + own.direction() * (own_speed.max(0.0) * tau);
        let cpa = own_cpa + across * miss;
        let start_p = cpa - along * (speed * tau);
        let end_p = cpa + along * (speed * tau);
        let mut intent = match intent_draw {
            0 => IntentKind::Route,
            1 => IntentKind::Next,
            _ => IntentKind::None,
        };
        let system_id = if intent == IntentKind::Route {
            match g.free_ids.pop() {
                Some(id) => id,
                None => {
                    intent = IntentKind::Next;
                    u8::MAX
                }
            }
        } else {
            u8::MAX
        };
        let mut icao = GENERATED_ICAO_BASE + (serial as u32 % GENERATED_ICAO_SPAN);
        while self.roster.iter().any(|(_, a)| *a == icao) {
            icao = GENERATED_ICAO_BASE + (icao + 1 - GENERATED_ICAO_BASE) % GENERATED_ICAO_SPAN;
        }
        let heading_deg = crate::model::wrap_heading(heading).to_degrees();
        let start = State::new(start_p.x, start_p.y, heading);
        let target = State::new(end_p.x, end_p.y, heading);
        let life_ms = ((2.0 * tau + GENERATED_EXTRA_LIFE_S) * 1000.0) as u64;
        let flight = Flight {
            id: format!("gen-{serial}"),
            icao,
            system_id,
            start,
            speed,
            declared_u_max: spec.turn_rate_max_dps.to_radians(),
            fault: None,
            disturbance: spec.disturbance_dps.to_radians(),
            intent,
            route: vec![(end_p, Some(heading_deg))],
            targets: vec![target],
            born_ms: t,
            steps: (life_ms / self.step_ms) as usize + 1,
            retire: Some((spec.retire_beyond_m, t + life_ms)),
            seed: seed_i,
        };
        g.spawned += 1;
        tracing::debug!(
            id = %flight.id,
            t_s = t as f64 / 1000.0,
            speed,
            miss_m = miss,
            tau_s = tau,
            "sitl: intruder spawned"
        );
        if let Err(TrafficError::Route(id, e)) = self.add(flight, own, own_speed) {
            tracing::warn!(%id, error = %e, "sitl: generated intruder has no path; skipped");
        }
    }

    /// Generated intruders so far: (spawned, retired).
    pub fn generated(&self) -> (u64, u64) {
        self.generator
            .as_ref()
            .map_or((0, 0), |g| (g.spawned, g.retired))
    }

    /// The serial of each intruder in the air, in order.
    pub fn serials(&self) -> impl Iterator<Item = usize> + '_ {
        self.intruders.iter().map(|i| i.serial)
    }

    /// Every intruder's state at the time of the latest
    /// [`Traffic::advance_to`], in order.
    pub fn states(&self) -> &[State] {
        &self.states
    }

    /// The active mission item of intruder `index` at `t`.
    pub fn active_seq(&self, index: usize, t: u64) -> u16 {
        self.intruders.get(index).map_or(0, |i| {
            let n = i.route.len();
            modes::waypoint_seq(self.flavour, i.next_index(t).min(n.saturating_sub(1)))
        })
    }

    /// The heartbeat of every intruder that is a MAVLink system.
    pub fn heartbeats(&self) -> Vec<(Sender, MavMessage)> {
        self.intruders
            .iter()
            .filter(|i| i.server.is_some())
            .map(|i| ((i.system_id, 1), self.intruder_heartbeat()))
            .collect()
    }

    /// A route intruder's heartbeat: a fixed-wing flying its mission.
    fn intruder_heartbeat(&self) -> MavMessage {
        let auto = modes::custom_mode(self.flavour, FlightMode::Auto).unwrap_or(0);
        wire::heartbeat(
            MavType::MAV_TYPE_FIXED_WING,
            modes::autopilot_type(self.flavour),
            auto,
        )
    }

    /// Everything the traffic sends at `t` (after [`Traffic::advance_to`]
    /// `t`), in order.
    pub fn reports(&mut self, t: u64) -> Vec<(Sender, MavMessage)> {
        let mut out = Vec::new();
        let adsb_sender = (self.own_system, ADSB_COMPONENT_ID);
        while self.delayed.front().is_some_and(|(due, _)| *due <= t) {
            if let Some((_, m)) = self.delayed.pop_front() {
                out.push((adsb_sender, m));
            }
        }
        if t % REPORT_PERIOD_MS != 0 {
            return out;
        }
        let alt_mm = (self.frame.origin().alt_m * 1000.0).round() as i32;
        for (index, (i, s)) in self.intruders.iter().zip(&self.states).enumerate() {
            let me = (i.system_id, 1);
            if let Some(server) = &i.server {
                out.push((me, self.intruder_heartbeat()));
                if let Some(mut m) = wire::global_position(&self.frame, t, s, i.speed) {
                    // Its velocity over the ground; `hdg` stays where the
                    // nose points, as the message defines it.
                    if let MavMessage::GLOBAL_POSITION_INT(g) = &mut m
                        && self.wind_now != Vector::zeros()
                    {
                        let (_, _, v) = self.ground(s, i.speed);
                        g.vx = cm_s(v.x);
                        g.vy = cm_s(v.y);
                    }
                    out.push((me, m));
                }
                let done = i.next_index(t) >= i.route.len();
                let seq = self.active_seq(index, t);
                let current =
                    wire::mission_current(seq, i.route.len(), done, true, server.opaque_id());
                out.push((me, current));
            }
            if matches!(i.intent, IntentKind::Next | IntentKind::Route)
                && let Some(m) = self.utm(i, s, t, alt_mm)
            {
                out.push((me, m));
            }
        }
        // Draw for every intruder in a fixed order, whatever is lost, so each
        // report's fate depends only on the seed and its place in the run.
        for (i, s) in self.intruders.iter().zip(&self.states) {
            let lost = self.effects_rng.random_range(0.0..1.0) < self.effects.loss;
            let (dn, de) = if self.effects.noise_m > 0.0 {
                gaussian_pair(&mut self.effects_rng, self.effects.noise_m)
            } else {
                (0.0, 0.0)
            };
            if lost {
                continue;
            }
            let noisy = State::new(s.x + dn, s.y + de, s.heading);
            let Ok(g) = self.frame.from_local(noisy.position()) else {
                continue;
            };
            let tslc = (self.effects.latency_ms as f64 / 1000.0).round().min(255.0) as u8;
            // ADS-B's heading is the course over ground and its velocity the
            // ground speed (as the message defines them).
            let (course, ground_speed, _) = self.ground(s, i.speed);
            let m = MavMessage::ADSB_VEHICLE(ADSB_VEHICLE_DATA {
                ICAO_address: i.icao,
                lat: deg_e7(g.lat_deg),
                lon: deg_e7(g.lon_deg),
                altitude: alt_mm,
                heading: cdeg(course),
                hor_velocity: (ground_speed * 100.0)
                    .round()
                    .clamp(0.0, f64::from(u16::MAX)) as u16,
                ver_velocity: 0,
                flags: AdsbFlags::ADSB_FLAGS_VALID_COORDS
                    | AdsbFlags::ADSB_FLAGS_VALID_ALTITUDE
                    | AdsbFlags::ADSB_FLAGS_VALID_HEADING
                    | AdsbFlags::ADSB_FLAGS_VALID_VELOCITY
                    | AdsbFlags::ADSB_FLAGS_VALID_CALLSIGN
                    | AdsbFlags::ADSB_FLAGS_SIMULATED,
                squawk: 0,
                altitude_type: AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC,
                callsign: i.id.get(..i.id.len().min(8)).unwrap_or("").into(),
                emitter_type: AdsbEmitterType::ADSB_EMITTER_TYPE_UAV,
                tslc,
            });
            if self.effects.latency_ms == 0 {
                out.push((adsb_sender, m));
            } else {
                self.delayed.push_back((t + self.effects.latency_ms, m));
            }
        }
        out
    }

    fn utm(&self, i: &Intruder, s: &State, t: u64, alt_mm: i32) -> Option<MavMessage> {
        let g = self.frame.from_local(s.position()).ok()?;
        // Ground velocity, as the message's "ground speed" fields.
        let (_, _, v) = self.ground(s, i.speed);
        let next = i
            .route
            .get(i.next_index(t))
            .and_then(|(wp, _, _)| self.frame.from_local(wp.position()).ok());
        let mut uas_id = [0u8; 18];
        uas_id[..3].copy_from_slice(&i.icao.to_be_bytes()[1..]);
        let mut flags = UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_TIME_VALID
            | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE
            | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
            | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
            | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_RELATIVE_ALTITUDE_AVAILABLE
            | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE
            | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_VERTICAL_VELO_AVAILABLE;
        if next.is_some() {
            flags |= UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_NEXT_WAYPOINT_AVAILABLE;
        }
        Some(MavMessage::UTM_GLOBAL_POSITION(UTM_GLOBAL_POSITION_DATA {
            time: self.epoch_us + t * 1000,
            lat: deg_e7(g.lat_deg),
            lon: deg_e7(g.lon_deg),
            alt: alt_mm,
            relative_alt: 0,
            next_lat: next.map_or(0, |n| deg_e7(n.lat_deg)),
            next_lon: next.map_or(0, |n| deg_e7(n.lon_deg)),
            next_alt: if next.is_some() { alt_mm } else { 0 },
            vx: cm_s(v.x),
            vy: cm_s(v.y),
            vz: 0,
            h_acc: 1_000,
            v_acc: 1_000,
            vel_acc: 10,
            update_rate: (REPORT_PERIOD_MS / 10) as u16,
            uas_id,
            flight_state: UtmFlightState::UTM_FLIGHT_STATE_AIRBORNE,
            flags,
        }))
    }
}

/// Where an aircraft at `from` flying at `speed` meets `target` flying
/// straight at `target_speed` soonest (a collision course); the target's
/// position when there is no such point.
fn intercept(from: &State, speed: f64, target: &State, target_speed: f64) -> Point {
    intercept_moving(
        from.position(),
        speed,
        target.position(),
        target.direction() * target_speed,
    )
}

/// [`intercept`] of a target at `target` moving at velocity `v`.
fn intercept_moving(from: Point, speed: f64, target: Point, v: Vector) -> Point {
    let r = target - from;
    // |r + v t| = speed t, a quadratic in t.
    let a = v.dot(&v) - speed * speed;
    let b = 2.0 * r.dot(&v);
    let c = r.dot(&r);
    let t = if a.abs() < 1e-9 {
        (b < 0.0).then(|| -c / b)
    } else {
        let disc = b * b - 4.0 * a * c;
        (disc >= 0.0)
            .then(|| {
                let q = disc.sqrt();
                [(-b - q) / (2.0 * a), (-b + q) / (2.0 * a)]
                    .into_iter()
                    .filter(|t| *t > 0.0 && t.is_finite())
                    .fold(f64::INFINITY, f64::min)
            })
            .filter(|t| t.is_finite())
    };
    match t {
        Some(t) => target + v * t,
        None => target,
    }
}

/// Two independent normal draws (Box-Muller) of standard deviation `sigma`.
fn gaussian_pair(rng: &mut ChaCha8Rng, sigma: f64) -> (f64, f64) {
    // 1 - U keeps the logarithm's argument in (0, 1].
    let u1: f64 = 1.0 - rng.random_range(0.0..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    let r = sigma * (-2.0 * u1.ln()).sqrt();
    let theta = std::f64::consts::TAU * u2;
    (r * theta.cos(), r * theta.sin())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ControllerConfig, Variant};
    use crate::sim::{SimOptions, Simulation};

    /// Straight north for 20 km at 20 m/s (turn limit 5 deg/s), no
    /// disturbance unless asked; the own aircraft far away.
    fn straight(disturbance_dps: f64) -> String {
        format!(
            r#"
name = "t"
duration_s = 600.0
[ownship]
start = {{ x = -50000.0, y = -50000.0, heading_deg = 0.0 }}
mission = [ {{ x = -20000.0, y = -50000.0 }} ]
[[intruder]]
id = "a"
start = {{ x = 0.0, y = 0.0, heading_deg = 0.0 }}
speed_mps = 20.0
turn_rate_max_dps = 5.0
route = [ {{ x = 20000.0, y = 0.0 }} ]
intent = "route"
disturbance_dps = {disturbance_dps}
"#
        )
    }

    /// A route with a right and a left turn, 15 m/s, the default
    /// disturbance.
    const TURNS: &str = r#"
name = "t"
duration_s = 400.0
[ownship]
start = { x = -50000.0, y = -50000.0, heading_deg = 0.0 }
mission = [ { x = -20000.0, y = -50000.0 } ]
[[intruder]]
id = "b"
start = { x = 0.0, y = 0.0, heading_deg = 0.0 }
speed_mps = 15.0
turn_rate_max_dps = 6.0
route = [ { x = 1500.0, y = 0.0 }, { x = 1500.0, y = 1500.0 }, { x = 3000.0, y = 1500.0 } ]
intent = "route"
disturbance_dps = 1.0
"#;

    const OWN: State = State::new(-50_000.0, -50_000.0, 0.0);

    fn traffic(toml: &str, model: TrafficModel, wind: WindSpec, seed: u64) -> (Encounter, Traffic) {
        let e = Encounter::from_toml_str(toml, "t").unwrap();
        let frame = e.local_frame().unwrap();
        let Ok(t) = Traffic::new(
            &e,
            frame,
            Flavour::default(),
            1,
            1_000,
            seed,
            0,
            ReportEffects::default(),
            &[],
            None,
            model,
            wind,
        ) else {
            panic!("no traffic");
        };
        (e, t)
    }

    /// Every intruder's true state at every tick to `until_ms`.
    fn fly(t: &mut Traffic, until_ms: u64) -> Vec<Vec<State>> {
        (0..=until_ms / TICK_MS)
            .map(|k| {
                t.advance_to(k * TICK_MS, &OWN, 0.0);
                t.states().to_vec()
            })
            .collect()
    }

    /// The intruder's nominal path: its Dubins schedule through its route
    /// from its start, through the paper's dynamics.
    fn nominal(e: &Encounter, i: usize) -> Vec<State> {
        let spec = &e.intruders[i];
        let steps = e.duration_s as usize;
        let (_, path) = crate::sim::route_schedule(
            spec.start_state(),
            spec.speed_mps,
            spec.limits().turn_rate_max,
            &spec.route_targets(),
            1.0,
            steps,
        )
        .unwrap();
        path
    }

    /// Distance from `p` to the polyline `path` (straight on beyond its end).
    fn off_path(path: &[State], p: Point) -> f64 {
        let mut best = f64::INFINITY;
        for (k, w) in path.windows(2).enumerate() {
            let (a, b) = (w[0].position(), w[1].position());
            let d = b - a;
            let len2 = d.dot(&d);
            if len2 == 0.0 {
                continue;
            }
            let hi = if k + 2 == path.len() {
                f64::INFINITY
            } else {
                1.0
            };
            let f = ((p - a).dot(&d) / len2).clamp(0.0, hi);
            best = best.min((p - (a + d * f)).norm());
        }
        best
    }

    fn turn_rates(track: &[State]) -> impl Iterator<Item = f64> + '_ {
        let h = TICK_MS as f64 / 1000.0;
        track
            .windows(2)
            .map(move |w| wrap_angle(w[1].heading - w[0].heading).abs() / h)
    }

    fn displace(t: &mut Traffic, east_m: f64) {
        let Pilot::Autopilot(ap) = &mut t.intruders[0].pilot else {
            panic!("not path following");
        };
        ap.state.y += east_m;
    }

    #[test]
    fn a_displaced_autopilot_intruder_converges_without_overshoot() {
        // At 20 m/s a 5 deg/s limit (a 10 deg bank) cannot unwind the 45 deg
        // capture in time and overshoots by under a tenth of the offset; a
        // 10 deg/s one (20 deg) stays within ArduPlane's linear figure for
        // damping 0.75, e^(-pi 0.75 / sqrt(1 - 0.75^2)) = 2.8 %.
        for (limit_dps, bound_m) in [(5.0_f64, 20.0), (10.0, 6.0)] {
            let toml = straight(0.0).replace(
                "turn_rate_max_dps = 5.0",
                &format!("turn_rate_max_dps = {limit_dps}"),
            );
            let (_, mut t) = traffic(&toml, TrafficModel::Autopilot, WindSpec::CALM, 1);
            displace(&mut t, 200.0);
            let track: Vec<State> = fly(&mut t, 200_000).into_iter().map(|s| s[0]).collect();
            // The path runs north along y = 0: the cross-track error is y.
            let settled_at = track
                .iter()
                .rposition(|s| s.y.abs() > 2.0)
                .map_or(0.0, |k| (k + 1) as f64 * TICK_MS as f64 / 1000.0);
            let overshoot = track.iter().map(|s| -s.y).fold(0.0, f64::max);
            eprintln!(
                "{limit_dps} deg/s: within 2 m after {settled_at} s; overshoot {overshoot:.2} m"
            );
            // Captured at 45 deg (about 14 s for 200 m at 20 m/s), then
            // settled at the L1 loop's pace: within two of its periods.
            assert!(
                settled_at < 2.0 * crate::sitl::pathfollow::L1_PERIOD_S,
                "{settled_at} s"
            );
            assert!(overshoot < bound_m, "overshoot {overshoot} m");
            let u_max = limit_dps.to_radians();
            assert!(turn_rates(&track).all(|u| u <= u_max + 1e-9));
        }
    }

    #[test]
    fn path_following_never_exceeds_the_true_turn_rate_limit() {
        let gusty: WindSpec = "8@300+2".parse().unwrap();
        for (wind, offset) in [(WindSpec::CALM, -300.0), (gusty, 250.0)] {
            let (e, mut t) = traffic(TURNS, TrafficModel::Autopilot, wind, 3);
            displace(&mut t, offset);
            let track: Vec<State> = fly(&mut t, 400_000).into_iter().map(|s| s[0]).collect();
            let u_max = e.intruders[0].limits().turn_rate_max;
            let top = turn_rates(&track).fold(0.0, f64::max);
            assert!(top <= u_max + 1e-9, "{top} > {u_max}");
            assert!(track.iter().all(State::is_finite));
        }
    }

    #[test]
    fn a_10_m_s_crosswind_is_flown_out_and_the_paper_model_drifts() {
        // From the west, across a northbound route, with gusts.
        let wind: WindSpec = "10@270+1".parse().unwrap();
        let (e, mut ap) = traffic(&straight(0.5), TrafficModel::Autopilot, wind, 5);
        let (_, mut paper) = traffic(&straight(0.5), TrafficModel::Paper, wind, 5);
        let path = nominal(&e, 0);
        let worst = |t: &mut Traffic| {
            fly(t, 300_000)
                .iter()
                .map(|s| off_path(&path, s[0].position()))
                .fold(0.0, f64::max)
        };
        let (held, drifted) = (worst(&mut ap), worst(&mut paper));
        eprintln!("crosswind 10 m/s: autopilot {held:.2} m, paper {drifted:.0} m");
        assert!(held < 5.0, "autopilot {held} m off its route");
        // 10 m/s for 300 s, less what the disturbance turned it.
        assert!(drifted > 2_000.0, "paper {drifted} m");
    }

    #[test]
    fn the_paper_model_in_calm_air_is_the_in_process_simulation_bit_for_bit() {
        let seed = 11;
        let (e, mut t) = traffic(TURNS, TrafficModel::Paper, WindSpec::CALM, seed);
        let mut sim = Simulation::new(
            &e,
            &ControllerConfig::default(),
            &SimOptions {
                variant: Variant::None,
                seed,
                ..SimOptions::default()
            },
        )
        .unwrap();
        for k in 0..300u64 {
            t.advance_to(k * 1_000, &OWN, 0.0);
            let truth: Vec<State> = sim.observations().iter().map(|o| o.state).collect();
            assert_eq!(t.states(), &truth[..], "step {k}");
            assert!(sim.advance(), "the simulation ended at {k} s");
        }
    }

    #[test]
    fn the_paper_model_drifts_with_a_steady_wind_uncorrected() {
        let wind: WindSpec = "6@45".parse().unwrap();
        let (_, mut calm) = traffic(TURNS, TrafficModel::Paper, WindSpec::CALM, 2);
        let (_, mut windy) = traffic(TURNS, TrafficModel::Paper, wind, 2);
        let (a, b) = (fly(&mut calm, 100_000), fly(&mut windy, 100_000));
        for (k, (c, w)) in a.iter().zip(&b).enumerate() {
            let t_s = (k as u64 * TICK_MS) as f64 / 1000.0;
            let expected = wind.steady() * t_s;
            let got = w[0].position() - c[0].position();
            assert!((got - expected).norm() < 1e-6, "{t_s} s: {got:?}");
            assert_eq!(w[0].heading, c[0].heading);
        }
    }

    #[test]
    fn reports_carry_the_ground_track_and_velocity_in_wind() {
        let wind: WindSpec = "8@270".parse().unwrap();
        for model in [TrafficModel::Paper, TrafficModel::Autopilot] {
            let (_, mut t) = traffic(TURNS, model, wind, 1);
            for k in 0..=10 {
                t.advance_to(k * TICK_MS, &OWN, 0.0);
            }
            let s = t.states()[0];
            let v = s.direction() * 15.0 + wind.steady();
            let course = v.y.atan2(v.x);
            let mut seen = 0;
            for (_, m) in t.reports(1_000) {
                match m {
                    MavMessage::ADSB_VEHICLE(a) => {
                        assert_eq!(a.heading, cdeg(course), "{model}");
                        assert_eq!(a.hor_velocity, (v.norm() * 100.0).round() as u16);
                        seen += 1;
                    }
                    MavMessage::GLOBAL_POSITION_INT(g) => {
                        assert_eq!((g.vx, g.vy), (cm_s(v.x), cm_s(v.y)));
                        assert_eq!(g.hdg, cdeg(s.heading), "the nose, not the track");
                        seen += 1;
                    }
                    MavMessage::UTM_GLOBAL_POSITION(u) => {
                        assert_eq!((u.vx, u.vy), (cm_s(v.x), cm_s(v.y)));
                        seen += 1;
                    }
                    _ => {}
                }
            }
            assert_eq!(seen, 3, "{model}");
            // A westerly across the nose: the track is right of it.
            assert!(wrap_angle(course - s.heading) > 0.4, "{model}");
        }
    }

    #[test]
    fn the_intercept_is_where_both_arrive_together() {
        // Own flying north at 9 m/s from the origin; a 10 m/s intruder 1 km east.
        let own = State::new(0.0, 0.0, 0.0);
        let from = State::new(0.0, 1_000.0, std::f64::consts::PI);
        let p = intercept(&from, 10.0, &own, 9.0);
        let t_own = p.x / 9.0;
        let t_from = (p - from.position()).norm() / 10.0;
        assert!(p.x > 0.0 && p.y.abs() < 1e-9, "{p:?}");
        assert!((t_own - t_from).abs() < 1e-6, "{t_own} vs {t_from}");
        // A slower intruder behind cannot catch up: it aims at the aircraft.
        let behind = State::new(-1_000.0, 0.0, 0.0);
        assert_eq!(intercept(&behind, 5.0, &own, 9.0), own.position());
    }
}
