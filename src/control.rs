//! One control step of the pipeline, shared by the daemon, `simulate` and
//! `replay`: intruder observations and their intent to predictions, scenario
//! trees and a robust MPC solve.
//!
//! The caller supplies the own state, the active target and what it knows of
//! each intruder ([`Observation`]); [`Controller::step`] returns the plan and
//! the solve report. Which prediction and tree are used depends on the
//! [`Variant`]: `tree` (scenario tree over the shared intent), `classic`
//! (nominal intent, one scenario), `no-intent` (scenario tree over a straight
//! line). The `none` variant does not avoid: [`nominal_plan`] gives the
//! mission flown as Dubins paths, which is also what a conflict is judged
//! against.
//!
//! Units: SI in the local NED frame of [`crate::model`].

use crate::baseline::Perpendicular;
use crate::config::{ControllerConfig, Variant};
use crate::dubins::{DubinsError, DubinsPath, turn_rate_schedule};
use crate::model::{Input, Limits, State};
use crate::mpc::{Mpc, MpcSettings, Plan, Problem, SolveReport};
use crate::prediction::{Intent, Predictor};
use crate::tree::{ScenarioSet, ScenarioTree, TreeError};
use thiserror::Error;

/// Errors building a controller.
#[derive(Debug, Error)]
pub enum ControlError {
    /// The tree shape is invalid.
    #[error(transparent)]
    Tree(#[from] TreeError),
    /// A Dubins computation failed (bad numbers).
    #[error(transparent)]
    Dubins(#[from] DubinsError),
    /// The variant flies without the MPC.
    #[error("variant {0} does not use the MPC")]
    NoMpc(Variant),
}

/// What the controller knows of one intruder at this step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Its state now.
    pub state: State,
    /// Its ground speed, m/s.
    pub speed: f64,
    /// Its assumed turn-rate bound, rad/s.
    pub turn_rate_max: f64,
    /// What it shares of its intent.
    pub intent: Intent,
}

/// The result of one control step.
#[derive(Debug, Clone)]
pub struct Decision {
    /// The plan; its first input is what to fly now.
    pub plan: Plan,
    /// The solve report.
    pub report: SolveReport,
    /// Intruders whose prediction failed and fell back to a straight line.
    pub prediction_fallbacks: usize,
}

/// Prediction, scenario trees and MPC with the buffers they reuse.
#[derive(Debug, Clone)]
pub struct Controller {
    variant: Variant,
    tree: ScenarioTree,
    mpc: Mpc,
    predictor: Predictor,
    limits: Limits,
    sets: Vec<ScenarioSet>,
    rates: Vec<f64>,
    /// The `perpendicular` variant flies ArduPilot's avoidance instead of
    /// the MPC (the tree's predictions still judge conflicts).
    baseline: Option<Perpendicular>,
    /// The speed of the last plan's first input (the baseline's own speed).
    last_speed: f64,
}

impl Controller {
    /// A controller for `variant` with the settings of `config` and the own
    /// aircraft's `limits`.
    pub fn new(
        config: &ControllerConfig,
        limits: Limits,
        variant: Variant,
    ) -> Result<Self, ControlError> {
        let tree = match variant {
            Variant::Classic => ScenarioTree::nominal(config.horizon),
            Variant::Tree | Variant::NoIntent | Variant::Perpendicular => {
                ScenarioTree::new(config.branches, config.robust_horizon, config.horizon)?
            }
            Variant::None => return Err(ControlError::NoMpc(variant)),
        };
        let baseline = (variant == Variant::Perpendicular).then(|| {
            Perpendicular::new(
                limits,
                config.sample_time_s,
                config.rho_m + crate::config::DEFAULT_CONFLICT_MARGIN_M,
            )
        });
        Ok(Self {
            variant,
            tree,
            mpc: Mpc::new(MpcSettings::from_config(config)),
            predictor: Predictor::new(),
            limits,
            sets: Vec::new(),
            rates: Vec::new(),
            baseline,
            last_speed: limits.speed_max,
        })
    }

    /// The MPC (for its settings and previous plan).
    pub fn mpc(&self) -> &Mpc {
        &self.mpc
    }

    /// Measure the MPC's time budget on `clock` ([`crate::mpc::FrozenClock`]
    /// in an in-process flight, so that its result does not depend on how
    /// loaded the machine is).
    pub fn set_solve_clock(&mut self, clock: std::sync::Arc<dyn crate::mpc::SolveClock>) {
        self.mpc.set_clock(clock);
    }

    /// Mutable MPC (tests inject budgets and failures through its settings).
    pub fn mpc_mut(&mut self) -> &mut Mpc {
        &mut self.mpc
    }

    /// The scenario sets of the last step, one per intruder.
    pub fn scenario_sets(&self) -> &[ScenarioSet] {
        &self.sets
    }

    /// Forget the previous plan (after a clock jump or a hand-back).
    pub fn reset(&mut self) {
        self.mpc.reset();
    }

    /// Predict every intruder and build its scenario set, without solving.
    pub fn predict(&mut self, intruders: &[Observation]) -> &[ScenarioSet] {
        self.predict_all(intruders);
        &self.sets
    }

    /// [`Controller::predict`], returning how many predictions fell back
    /// to a straight line: the first half of [`Controller::step`], for a
    /// caller that solves only when the predictions call for it.
    pub fn predict_counting(&mut self, intruders: &[Observation]) -> usize {
        self.predict_all(intruders)
    }

    /// The second half of [`Controller::step`]: plan against the scenario
    /// sets of the last prediction (`prediction_fallbacks` is reported).
    pub fn plan(
        &mut self,
        own: State,
        target: State,
        intruders: &[Observation],
        prediction_fallbacks: usize,
    ) -> Decision {
        if let Some(b) = self.baseline.as_mut() {
            let started = std::time::Instant::now();
            let input = b.step(own, self.last_speed, target, intruders);
            let s = self.mpc.settings();
            let plan = Plan::from_inputs(own, vec![input; s.horizon.max(1)], s.dt);
            self.last_speed = input.v;
            let report = SolveReport {
                wall_ms: started.elapsed().as_secs_f64() * 1000.0,
                ..SolveReport::unsolved(crate::mpc::SolveStatus::Optimal)
            };
            return Decision {
                plan,
                report,
                prediction_fallbacks,
            };
        }
        let problem = Problem {
            state: own,
            target,
            limits: self.limits,
            intruders: &self.sets,
        };
        let (plan, report) = self.mpc.solve(&problem);
        if let Some(first) = plan.first() {
            self.last_speed = first.v;
        }
        Decision {
            plan,
            report,
            prediction_fallbacks,
        }
    }

    /// Fill `self.sets`; returns how many predictions fell back to straight.
    fn predict_all(&mut self, intruders: &[Observation]) -> usize {
        let s = self.mpc.settings().clone();
        let mut prediction_fallbacks = 0;
        self.sets.resize_with(intruders.len(), ScenarioSet::default);
        for (obs, set) in intruders.iter().zip(self.sets.iter_mut()) {
            let intent = match self.variant {
                Variant::NoIntent => &Intent::None,
                _ => &obs.intent,
            };
            let r = self.predictor.turn_rates(
                obs.state,
                obs.speed,
                obs.turn_rate_max,
                intent,
                s.dt,
                s.horizon,
                &mut self.rates,
            );
            if let Err(e) = r {
                tracing::warn!("intruder prediction failed, flying it straight: {e}");
                prediction_fallbacks += 1;
                self.rates.clear();
                self.rates.resize(s.horizon, 0.0);
            }
            self.tree.trajectories_into(
                obs.state,
                obs.speed,
                &self.rates,
                obs.turn_rate_max,
                s.dt,
                set,
            );
        }
        prediction_fallbacks
    }

    /// Predict every intruder and solve.
    pub fn step(&mut self, own: State, target: State, intruders: &[Observation]) -> Decision {
        let prediction_fallbacks = self.predict_all(intruders);
        self.plan(own, target, intruders, prediction_fallbacks)
    }
}

/// The mission flown as chained Dubins paths at top speed from `start`
/// through `targets`: `steps` inputs, straight on after the last target.
pub fn nominal_plan(
    start: State,
    targets: &[State],
    limits: &Limits,
    dt: f64,
    steps: usize,
) -> Result<Plan, DubinsError> {
    let v = limits.speed_max;
    let radius = limits.turn_radius(v);
    let mut paths = Vec::with_capacity(targets.len());
    let mut from = start;
    for t in targets {
        let p = DubinsPath::shortest(from, *t, radius)?;
        from = p.end();
        paths.push(p);
    }
    let mut rates = Vec::with_capacity(steps);
    turn_rate_schedule(&paths, v, dt, steps, &mut rates)?;
    let inputs = rates
        .iter()
        .map(|&u| limits.clamp(Input::new(v, u)))
        .collect();
    Ok(Plan::from_inputs(start, inputs, dt))
}
