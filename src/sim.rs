//! The paper's own closed loop: an ideal own aircraft flying the plan's
//! first input, true intruder states, no daemon. `simulate`, `evaluate` and
//! `figures` no longer fly it (they fly the daemon, [`crate::sitl::flight`]);
//! it remains for `simulate --dump-problems` (whose dump needs the
//! controller's warm start at each step), for `evaluate`'s nominal mission
//! length, and for tests of the prediction in the world it was designed in.
//! [`RunResult`] is also the form in which a flight is reported.
//!
//! Each step of `t_e`: the controller sees every intruder's true state and the
//! intent its encounter says it shares, plans, and the own aircraft flies the
//! plan's first input through the discrete dynamics. The real intruders fly
//! their routes open loop, as in the paper's eq. (stoch): the Dubins schedule
//! `D` computed from their start plus a fresh disturbance `w ~ U[-d, d]` each
//! step, clamped to their turn-rate bound, from a seeded generator. The run
//! stops at `duration_s` or when the own aircraft is within
//! [`ARRIVAL_RADIUS_M`] of its last waypoint.
//!
//! Determinism: everything but the wall-time solve figures is a function of the
//! encounter, the variant, the settings and the seed (the solve budget only
//! cuts in far above the usual solve times).
//!
//! Units: SI inside, local NED frame of [`crate::model`].

use crate::baseline::Perpendicular;
use crate::config::{ControllerConfig, Variant};
use crate::control::{Controller, Observation, nominal_plan};
use crate::encounter::{Encounter, IntentKind};
use crate::guidance::conflict::{assess, nominal_path};
use crate::model::{self, Input, State};
use crate::mpc::{SolveReport, SolveStatus};
use crate::prediction::{Intent, PredictionError, predict_turn_rates};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The own aircraft has arrived within this distance of a waypoint, m.
pub const ARRIVAL_RADIUS_M: f64 = 50.0;

/// Errors setting up a simulation.
#[derive(Debug, Error)]
pub enum SimError {
    /// The encounter's controller settings are invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The controller could not be built.
    #[error(transparent)]
    Control(#[from] crate::control::ControlError),
    /// An intruder's route could not be turned into a path.
    #[error("intruder {id}: {source}")]
    Route {
        /// The intruder.
        id: String,
        /// What failed.
        source: crate::prediction::PredictionError,
    },
    /// The own mission could not be turned into a path.
    #[error("own mission: {0}")]
    Mission(#[from] crate::dubins::DubinsError),
}

/// Options of one run.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Which controller flies.
    pub variant: Variant,
    /// Seed of the intruders' disturbance.
    pub seed: u64,
    /// Scale on every intruder's disturbance bound (0 = the nominal run).
    pub disturbance_scale: f64,
    /// Times (s) at which to keep the plan and every scenario, for figure (c).
    pub snapshot_times: Vec<f64>,
    /// A conflict is a scenario within `rho + this` of the nominal path, m.
    pub conflict_margin_m: f64,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            variant: Variant::Tree,
            seed: 1,
            disturbance_scale: 1.0,
            snapshot_times: Vec::new(),
            conflict_margin_m: crate::config::DEFAULT_CONFLICT_MARGIN_M,
        }
    }
}

/// One simulated step.
#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    /// Time, s.
    pub t: f64,
    /// Own state at `t`.
    pub own: State,
    /// Input flown from `t` to `t + t_e`.
    pub input: Input,
    /// Every intruder's state at `t`.
    pub intruders: Vec<State>,
    /// Distance to each intruder at `t`, m.
    pub separations: Vec<f64>,
    /// The solve that produced `input` (`None` for the `none` variant).
    pub solve: Option<SolveReport>,
}

/// The plan and every scenario at one instant.
#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    /// Time, s.
    pub t: f64,
    /// The own plan's states.
    pub plan: Vec<State>,
    /// Per intruder, per scenario, the predicted states.
    pub scenarios: Vec<Vec<Vec<State>>>,
}

/// Percentiles of solve times, ms.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, Default, PartialEq)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles of `values` (empty gives zeros).
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            return Self::default();
        }
        let rank = |p: f64| {
            let i = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
            v[i]
        };
        Self {
            p50: rank(0.50),
            p99: rank(0.99),
            max: v[v.len() - 1],
        }
    }
}

/// The outcome of one run.
#[derive(Debug, Clone, Serialize)]
pub struct RunResult {
    /// The seed.
    pub seed: u64,
    /// Smallest horizontal distance to any intruder at any step, m.
    pub min_separation_m: f64,
    /// Time of that smallest distance, s.
    pub time_of_min_s: f64,
    /// Whether the own aircraft reached its last waypoint.
    pub reached_target: bool,
    /// When it did, s.
    pub time_to_target_s: Option<f64>,
    /// Distance flown until the run stopped, m.
    pub path_length_m: f64,
    /// Solve-time percentiles, ms.
    pub solve_ms: Percentiles,
    /// Solves that took longer than the time budget (an in-process flight
    /// measures the budget on a frozen clock, so they ran to the end).
    pub over_budget: usize,
    /// Steps whose plan came from the fallback chain.
    pub fallbacks: usize,
    /// Steps whose plan was the least-violating (slack) plan.
    pub slack_steps: usize,
    /// SCP iterations over the run.
    pub scp_iterations: usize,
    /// Clarabel interior-point iterations over the run.
    pub clarabel_iterations: u64,
    /// Steps at which the nominal path conflicted with a predicted scenario
    /// (where the daemon would have engaged).
    pub conflict_steps: usize,
    /// Time of the first conflict, s.
    pub first_conflict_s: Option<f64>,
    /// Steps spent avoiding: in a flight, the control steps flown under
    /// guided control; in the paper's loop, the perpendicular baseline's.
    pub avoiding_steps: usize,
    /// Stretches under guided control (GUIDED / OFFBOARD), as the
    /// simulator's autopilot flew them; always-on or own-loop runs: none.
    pub engagements: Vec<crate::sitl::Engagement>,
    /// Time under guided control, s.
    pub guided_s: f64,
    /// Times the daemon handed the aircraft to its failsafe.
    pub failsafes: u64,
    /// Times it stood down for someone else's command.
    pub stand_downs: u64,
    /// Engagements it ended by handing back.
    pub hand_backs: u64,
    /// The autopilot's mode at the end.
    pub final_mode: String,
    /// Every step of the run.
    #[serde(skip)]
    pub steps: Vec<StepRecord>,
    /// Snapshots requested in the options.
    #[serde(skip)]
    pub snapshots: Vec<Snapshot>,
    /// Each intruder's nominal (disturbance-free) path over the run.
    #[serde(skip)]
    pub intruder_nominal: Vec<Vec<State>>,
    /// The own nominal path (the mission as Dubins paths).
    #[serde(skip)]
    pub own_nominal: Vec<State>,
}

impl RunResult {
    /// The own states flown, one per step.
    pub fn own_track(&self) -> Vec<State> {
        self.steps.iter().map(|s| s.own).collect()
    }

    /// Intruder `j`'s states flown, one per step (empty for no such intruder).
    pub fn intruder_track(&self, j: usize) -> Vec<State> {
        self.steps
            .iter()
            .filter_map(|s| s.intruders.get(j).copied())
            .collect()
    }

    /// Every intruder's states flown, in encounter order.
    pub fn intruder_tracks(&self) -> Vec<Vec<State>> {
        let n = self.steps.first().map_or(0, |s| s.intruders.len());
        (0..n).map(|j| self.intruder_track(j)).collect()
    }
}

/// A real intruder of the simulation.
struct TrueIntruder {
    state: State,
    speed: f64,
    u_max: f64,
    disturbance: f64,
    schedule: Vec<f64>,
    /// Route targets and the time at which the nominal path reaches each.
    route: Vec<(State, f64)>,
    intent: IntentKind,
    rng: ChaCha8Rng,
}

impl TrueIntruder {
    /// What the controller is told of this intruder's intent at time `t`.
    fn shared_intent(&self, t: f64) -> Intent {
        let ahead: Vec<State> = self
            .route
            .iter()
            .filter(|(_, at)| *at > t)
            .map(|(s, _)| *s)
            .collect();
        match self.intent {
            IntentKind::Route if !ahead.is_empty() => Intent::Route(ahead),
            IntentKind::Next => ahead
                .first()
                .map_or(Intent::None, |s| Intent::Next(s.position())),
            _ => Intent::None,
        }
    }
}

/// A closed-loop simulation that can be advanced one control step at a time
/// (benchmarks and tests stop it at a chosen instant and look inside).
pub struct Simulation {
    dt: f64,
    total_steps: usize,
    limits: crate::model::Limits,
    targets: Vec<State>,
    own_nominal: crate::mpc::Plan,
    intruders: Vec<TrueIntruder>,
    intruder_nominal: Vec<Vec<State>>,
    controller: Option<Controller>,
    /// Predictions for conflict detection of the variants without an MPC
    /// (only its trees are used); an MPC variant is judged on the scenario
    /// sets its controller has just built, which are the same.
    judge: Option<Controller>,
    baseline: Option<Perpendicular>,
    conflict_threshold: f64,
    horizon: usize,
    last_speed: f64,
    conflict_steps: usize,
    first_conflict_s: Option<f64>,
    seed: u64,
    own: State,
    wp: usize,
    k: usize,
    done: bool,
    steps: Vec<StepRecord>,
    snapshots: Vec<Snapshot>,
    pending_snapshots: Vec<f64>,
    min_sep: f64,
    time_of_min: f64,
    path_length: f64,
    reached_at: Option<f64>,
    solve_ms: Vec<f64>,
    fallbacks: usize,
    slack_steps: usize,
    scp_iterations: usize,
    clarabel_iterations: u64,
    avoiding_steps: usize,
}

impl Simulation {
    /// Set up `encounter` with `base` controller settings (the encounter's
    /// `[controller]` table and `rho_m` applied on top).
    pub fn new(
        encounter: &Encounter,
        base: &ControllerConfig,
        opts: &SimOptions,
    ) -> Result<Self, SimError> {
        let config = encounter.controller_config(base)?;
        let dt = config.sample_time_s;
        let total_steps = (encounter.duration_s / dt).ceil() as usize;
        let limits = encounter.ownship.limits();
        let targets = encounter.ownship.mission_targets();
        let start = encounter.ownship.start_state();
        let own_nominal = nominal_plan(start, &targets, &limits, dt, total_steps)?;

        let mut intruders = Vec::with_capacity(encounter.intruders.len());
        let mut intruder_nominal = Vec::with_capacity(encounter.intruders.len());
        for (i, spec) in encounter.intruders.iter().enumerate() {
            let s0 = spec.start_state();
            let lim = spec.limits();
            let route = spec.route_targets();
            let (schedule, path) = route_schedule(
                s0,
                spec.speed_mps,
                lim.turn_rate_max,
                &route,
                dt,
                total_steps,
            )
            .map_err(|source| SimError::Route {
                id: spec.id.clone(),
                source,
            })?;
            let timed = route_times(&path, &route, dt);
            intruder_nominal.push(path);
            intruders.push(TrueIntruder {
                state: s0,
                speed: spec.speed_mps,
                u_max: lim.turn_rate_max,
                disturbance: spec.disturbance() * opts.disturbance_scale,
                schedule,
                route: timed,
                intent: spec.intent,
                rng: ChaCha8Rng::seed_from_u64(intruder_seed(opts.seed, i)),
            });
        }
        // Conflicts are judged with the variant's own predictions (what its
        // daemon would see); variants without an MPC are judged as `tree`.
        let (controller, judge) = if opts.variant.uses_mpc() {
            (Some(Controller::new(&config, limits, opts.variant)?), None)
        } else {
            (None, Some(Controller::new(&config, limits, Variant::Tree)?))
        };
        let conflict_threshold = config.rho_m + opts.conflict_margin_m;
        let baseline = (opts.variant == Variant::Perpendicular)
            .then(|| Perpendicular::new(limits, dt, conflict_threshold));
        Ok(Self {
            dt,
            total_steps,
            limits,
            targets,
            own_nominal,
            intruders,
            intruder_nominal,
            controller,
            baseline,
            conflict_threshold,
            horizon: config.horizon,
            last_speed: limits.speed_max,
            conflict_steps: 0,
            first_conflict_s: None,
            judge,
            seed: opts.seed,
            own: start,
            wp: 0,
            k: 0,
            done: false,
            steps: Vec::with_capacity(total_steps + 1),
            snapshots: Vec::new(),
            pending_snapshots: opts.snapshot_times.clone(),
            min_sep: f64::INFINITY,
            time_of_min: 0.0,
            path_length: 0.0,
            reached_at: None,
            solve_ms: Vec::new(),
            fallbacks: 0,
            slack_steps: 0,
            scp_iterations: 0,
            clarabel_iterations: 0,
            avoiding_steps: 0,
        })
    }

    /// Simulated time now, s.
    pub fn time(&self) -> f64 {
        self.k as f64 * self.dt
    }

    /// True once the run has stopped.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The own state now.
    pub fn own(&self) -> State {
        self.own
    }

    /// The active target (the last one once the mission is complete).
    pub fn target(&self) -> State {
        self.targets[self.wp.min(self.targets.len() - 1)]
    }

    /// The controller (`None` for the `none` variant).
    pub fn controller(&self) -> Option<&Controller> {
        self.controller.as_ref()
    }

    /// What the controller sees of every intruder now.
    pub fn observations(&self) -> Vec<Observation> {
        let t = self.time();
        self.intruders
            .iter()
            .map(|i| Observation {
                state: i.state,
                speed: i.speed,
                turn_rate_max: i.u_max,
                intent: i.shared_intent(t),
            })
            .collect()
    }

    /// One control step; returns false once the run has stopped.
    pub fn advance(&mut self) -> bool {
        if self.done {
            return false;
        }
        let t = self.time();
        let own = self.own;
        let seps: Vec<f64> = self
            .intruders
            .iter()
            .map(|i| own.distance_to(&i.state))
            .collect();
        for &d in &seps {
            if d < self.min_sep {
                self.min_sep = d;
                self.time_of_min = t;
            }
        }
        while self.wp < self.targets.len()
            && own.distance_to(&self.targets[self.wp]) <= ARRIVAL_RADIUS_M
        {
            self.wp += 1;
        }
        let reached = self.wp >= self.targets.len();
        if reached || self.k == self.total_steps {
            if reached {
                self.reached_at = Some(t);
            }
            self.steps.push(StepRecord {
                t,
                own,
                input: Input::default(),
                intruders: self.intruders.iter().map(|i| i.state).collect(),
                separations: seps,
                solve: None,
            });
            self.done = true;
            return false;
        }

        let target = self.targets[self.wp];
        let obs = self.observations();
        let (input, solve) = if let Some(b) = self.baseline.as_mut() {
            let a = b.step(own, self.last_speed, target, &obs);
            if b.is_avoiding() {
                self.avoiding_steps += 1;
            }
            (a, None)
        } else {
            match self.controller.as_mut() {
                None => (self.own_nominal.inputs[self.k], None),
                Some(c) => {
                    let decision = c.step(own, target, &obs);
                    self.solve_ms.push(decision.report.wall_ms);
                    self.scp_iterations += decision.report.scp_iterations;
                    self.clarabel_iterations += u64::from(decision.report.clarabel_iterations);
                    match decision.report.status {
                        SolveStatus::Fallback => self.fallbacks += 1,
                        SolveStatus::Slack => self.slack_steps += 1,
                        _ => {}
                    }
                    let dt = self.dt;
                    if let Some(pos) = self
                        .pending_snapshots
                        .iter()
                        .position(|&ts| (ts - t).abs() < 0.5 * dt)
                    {
                        self.pending_snapshots.remove(pos);
                        self.snapshots.push(Snapshot {
                            t,
                            plan: decision.plan.states.clone(),
                            scenarios: c
                                .scenario_sets()
                                .iter()
                                .map(|set| {
                                    (0..set.len()).map(|j| set.scenario(j).to_vec()).collect()
                                })
                                .collect(),
                        });
                    }
                    (
                        decision.plan.first().unwrap_or_default(),
                        Some(decision.report),
                    )
                }
            }
        };
        // Would the daemon see a conflict? The nominal path from here through
        // the remaining waypoints against every scenario of every intruder.
        if !obs.is_empty() {
            let sets = match self.judge.as_mut() {
                Some(judge) => judge.predict(&obs),
                None => self
                    .controller
                    .as_ref()
                    .map(Controller::scenario_sets)
                    .unwrap_or_default(),
            };
            let nominal = nominal_path(
                own,
                self.last_speed,
                &self.targets[self.wp..],
                &self.limits,
                self.dt,
                self.horizon,
            );
            if assess(&nominal, sets, self.conflict_threshold, self.dt).conflict() {
                self.conflict_steps += 1;
                self.first_conflict_s.get_or_insert(t);
            }
        }
        let input = self.limits.clamp(input);
        self.last_speed = input.v;
        self.steps.push(StepRecord {
            t,
            own,
            input,
            intruders: self.intruders.iter().map(|i| i.state).collect(),
            separations: seps,
            solve,
        });
        let next = model::step(own, input, self.dt);
        self.path_length += own.distance_to(&next);
        self.own = next;
        let k = self.k;
        for i in self.intruders.iter_mut() {
            let d = i.schedule.get(k).copied().unwrap_or(0.0);
            let w = if i.disturbance > 0.0 {
                i.rng.random_range(-i.disturbance..=i.disturbance)
            } else {
                0.0
            };
            let u = (d + w).clamp(-i.u_max, i.u_max);
            i.state = model::step(i.state, Input::new(i.speed, u), self.dt);
        }
        self.k += 1;
        true
    }

    /// Run to the end and return the result.
    pub fn finish(mut self) -> RunResult {
        while self.advance() {}
        RunResult {
            seed: self.seed,
            min_separation_m: self.min_sep,
            time_of_min_s: self.time_of_min,
            reached_target: self.reached_at.is_some(),
            time_to_target_s: self.reached_at,
            path_length_m: self.path_length,
            solve_ms: Percentiles::of(&self.solve_ms),
            over_budget: 0,
            fallbacks: self.fallbacks,
            slack_steps: self.slack_steps,
            scp_iterations: self.scp_iterations,
            clarabel_iterations: self.clarabel_iterations,
            conflict_steps: self.conflict_steps,
            first_conflict_s: self.first_conflict_s,
            avoiding_steps: self.avoiding_steps,
            engagements: Vec::new(),
            guided_s: 0.0,
            failsafes: 0,
            stand_downs: 0,
            hand_backs: 0,
            final_mode: String::new(),
            steps: self.steps,
            snapshots: self.snapshots,
            intruder_nominal: self.intruder_nominal,
            own_nominal: self.own_nominal.states,
        }
    }
}

/// Run one closed-loop simulation of `encounter` with `base` controller
/// settings (the encounter's `[controller]` table and `rho_m` applied on top).
pub fn run(
    encounter: &Encounter,
    base: &ControllerConfig,
    opts: &SimOptions,
) -> Result<RunResult, SimError> {
    Ok(Simulation::new(encounter, base, opts)?.finish())
}

/// The seed of intruder `i`'s disturbance in a run seeded `seed`: one stream
/// per intruder, decorrelated from the run seed. The simulator's traffic
/// draws from the same streams.
pub(crate) fn intruder_seed(seed: u64, i: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(i as u64)
}

/// An intruder's nominal flight from `start` at `speed`: the Dubins
/// turn-rate schedule through `route` over `steps` of `dt` (what it flies
/// before any disturbance) and the path that schedule gives (`steps + 1`
/// states). The generator checks its encounters against this path.
pub(crate) fn route_schedule(
    start: State,
    speed: f64,
    turn_rate_max: f64,
    route: &[State],
    dt: f64,
    steps: usize,
) -> Result<(Vec<f64>, Vec<State>), PredictionError> {
    let schedule = predict_turn_rates(
        start,
        speed,
        turn_rate_max,
        &Intent::Route(route.to_vec()),
        dt,
        steps,
    )?;
    let mut path = Vec::with_capacity(steps + 1);
    model::rollout_turn_rates(start, speed, &schedule, dt, &mut path);
    Ok((schedule, path))
}

/// The time at which the nominal path passes each route target (its closest
/// approach in order along the path).
fn route_times(path: &[State], route: &[State], dt: f64) -> Vec<(State, f64)> {
    route_steps(path, route)
        .map(|(wp, i)| (wp, i as f64 * dt))
        .collect()
}

/// The step at which `path` passes each target of `route`: its closest
/// approach, in order along the path. The simulator's traffic times its
/// waypoints with this too, so that both tell the same intent.
pub(crate) fn route_steps<'a>(
    path: &'a [State],
    route: &'a [State],
) -> impl Iterator<Item = (State, usize)> + 'a {
    let mut from = 0;
    route.iter().map(move |wp| {
        let (i, _) = path
            .iter()
            .enumerate()
            .skip(from)
            .map(|(i, s)| (i, (s.position() - wp.position()).norm()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((path.len(), 0.0));
        from = i;
        (*wp, i)
    })
}
