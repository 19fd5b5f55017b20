//! The robust scenario-tree MPC of the paper (eq. RMPC), solved by sequential
//! convex programming on Clarabel.
//!
//! One own trajectory must be safe against every scenario of every intruder:
//!
//! ```text
//! min  (s_N - s_T)' Q_f (s_N - s_T) + sum_{k=1}^{N-1} (s_k - s_T)' Q (s_k - s_T) + R (u_k - u_{k-1})^2
//! s.t. s_{k+1} = f(s_k, v_k, u_k),  v_min <= v_k <= v_max,  |u_k| <= u_max,
//!      ||p_k - q^{i,j}_k|| >= rho   for every intruder i, scenario j, step k = 1..N.
//! ```
//!
//! Each SCP iteration linearises the dynamics about the current reference (an
//! exact roll-out of the current inputs), replaces every separation constraint
//! by the half-plane `n'(p_k - q) >= rho + margin` through the reference
//! (`n` from `q` toward the reference position; the half-plane lies inside the
//! feasible set, so a plan that meets it is separated), bounds the step by a
//! trust region on the inputs, and moves the violation into an exact-penalty
//! slack so an infeasible encounter still yields its least-violating plan. The
//! QP Hessian carries the curvature of the dynamics (the Lagrangian Hessian
//! from the previous iterate's multipliers, clipped to be positive
//! semidefinite), without which linearised SCP crawls. Steps are accepted on
//! the exact merit of the rolled-out plan (cost + penalty x violation). Rows
//! that cannot bind within the trust region are pruned. Every solve starts
//! from the previous plan shifted by one step.
//!
//! There are two ways round an intruder and SCP finds a local optimum, so when
//! the budget allows a second start is tried that passes the most critical
//! intruder on the other side (its relative position reflected across the
//! relative velocity), and the cheaper safe plan is kept.
//!
//! When no safe plan comes out (budget exhausted, Clarabel failing, or an
//! encounter with no safe plan) the fallback chain is: the best safe iterate,
//! else the previous plan shifted if it is still safe against the new
//! prediction, else the best of a few constant-input escape manoeuvres scored
//! against every scenario.
//!
//! Units: SI (m, s, rad) in the local NED frame of [`crate::model`]. The time
//! budget is wall time by nature; everything else is deterministic, and the
//! budget only cuts in when a solve is far slower than usual.

mod qp;

use crate::model::{self, Input, Limits, Point, State, Vector};
use crate::tree::ScenarioSet;
use qp::{Layout, Qp};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Settings of the controller (the paper's weights and horizon plus the SCP's
/// own knobs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MpcSettings {
    /// Sample time `t_e`, s.
    pub dt: f64,
    /// Horizon `N`, steps.
    pub horizon: usize,
    /// Diagonal of `Q` on (x, y, heading) error.
    pub q: [f64; 3],
    /// Diagonal of `Q_f`.
    pub qf: [f64; 3],
    /// `R` on `(u_k - u_{k-1})^2`.
    pub r: f64,
    /// Minimum horizontal separation `rho`, m.
    pub rho: f64,
    /// Extra margin on the linearised half-planes, m (the plan is checked
    /// against `rho` itself).
    pub margin: f64,
    /// SCP iteration cap per start.
    pub max_scp_iterations: usize,
    /// Wall-time budget per solve.
    pub budget: Duration,
    /// Also try a start passing the critical intruder on the other side.
    pub try_both_sides: bool,
    /// Initial trust region on speed changes, m/s.
    pub trust_speed: f64,
    /// Initial trust region on turn-rate changes, rad/s.
    pub trust_turn_rate: f64,
    /// Initial exact-penalty weight on separation violation (per metre).
    pub penalty: f64,
    /// Clarabel's interior-point iteration cap per QP.
    pub clarabel_max_iter: u32,
    /// Prune separation rows that cannot bind within the trust region.
    pub prune: bool,
    /// Explore the other side at most every this many solves while a safe
    /// plan exists (every solve when none does).
    pub side_check_period: usize,
    /// Fault injection for tests: from the given QP of a solve on, behave as
    /// if Clarabel failed or the budget ran out.
    #[serde(skip)]
    pub fault: Option<Fault>,
}

/// A fault to inject (tests of the fallback chain).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fault {
    /// QPs of a solve that run normally before the fault.
    pub after_qps: usize,
    /// What goes wrong.
    pub kind: FaultKind,
}

/// Kinds of injected faults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// Clarabel fails to solve.
    SolverFailure,
    /// The wall-time budget is exhausted.
    BudgetExpired,
    /// The solve dies (its thread panics): the step has no plan at all, as
    /// after a bug or an allocation failure in the solver.
    Crash,
}

impl Default for MpcSettings {
    /// The settings of the default configuration, so the defaults live in one
    /// place ([`crate::config`]).
    fn default() -> Self {
        Self::from_config(&crate::config::ControllerConfig::default())
    }
}

impl MpcSettings {
    /// Settings from the controller section of the configuration (an
    /// encounter's `[controller]` table is applied to it beforehand).
    pub fn from_config(c: &crate::config::ControllerConfig) -> Self {
        Self {
            dt: c.sample_time_s,
            horizon: c.horizon,
            q: c.q_diag,
            qf: c.qf_diag,
            r: c.r,
            rho: c.rho_m,
            margin: c.separation_margin_m,
            max_scp_iterations: c.max_scp_iterations,
            budget: c.solve_budget(),
            try_both_sides: c.try_both_sides,
            trust_speed: c.trust_region_speed_mps,
            trust_turn_rate: c.trust_region_turn_rate(),
            penalty: c.penalty_weight,
            // Solver knobs the configuration does not expose.
            clarabel_max_iter: 100,
            prune: true,
            side_check_period: 3,
            fault: None,
        }
    }
}

/// One MPC problem instance: the own aircraft now, where it is going, and the
/// predicted scenarios of every intruder over the same horizon.
#[derive(Debug, Clone, Copy)]
pub struct Problem<'a> {
    /// Own state `s_t` (the plan's `s_0`).
    pub state: State,
    /// Target state `s_T` (the active waypoint).
    pub target: State,
    /// Own input limits.
    pub limits: Limits,
    /// Scenario trajectories of each intruder, `N + 1` states each, step 0 now.
    pub intruders: &'a [ScenarioSet],
}

/// A plan: `N` inputs and the `N + 1` states they produce from `s_0`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Plan {
    /// `a_0 .. a_{N-1}`.
    pub inputs: Vec<Input>,
    /// `s_0 .. s_N`.
    pub states: Vec<State>,
}

impl Plan {
    /// Roll `inputs` out from `s0`.
    pub fn from_inputs(s0: State, inputs: Vec<Input>, dt: f64) -> Self {
        let states = model::rollout(s0, &inputs, dt);
        Self { inputs, states }
    }

    /// This plan one step later: drop the first input, repeat the last, and
    /// roll out again from the state actually reached.
    pub fn shifted(&self, s0: State, dt: f64) -> Self {
        let mut inputs: Vec<Input> = self.inputs.iter().skip(1).copied().collect();
        if let Some(&last) = self.inputs.last() {
            inputs.push(last);
        }
        Self::from_inputs(s0, inputs, dt)
    }

    /// The first input (what is applied now).
    pub fn first(&self) -> Option<Input> {
        self.inputs.first().copied()
    }
}

/// How a solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SolveStatus {
    /// SCP converged to a plan separated from every scenario.
    Optimal,
    /// A separated plan, but SCP stopped before converging (iteration cap or budget).
    Feasible,
    /// No separated plan exists that SCP could find: the least-violating plan.
    Slack,
    /// The fallback chain supplied the plan (see the reason).
    Fallback,
}

impl std::fmt::Display for SolveStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Optimal => "optimal",
            Self::Feasible => "feasible",
            Self::Slack => "slack",
            Self::Fallback => "fallback",
        })
    }
}

/// Which side of the own aircraft the most critical intruder is at closest
/// approach, in the frame moving with the intruder (so a crossing intruder
/// passed behind is on one side and passed in front on the other).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PassSide {
    /// The intruder is to the left of the own relative path.
    Left,
    /// The intruder is to the right of the own relative path.
    Right,
    /// No intruder comes near the plan.
    Clear,
}

/// Where the fallback plan came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FallbackReason {
    /// The previous plan, shifted one step, is still separated.
    PreviousPlan,
    /// The best of the constant-input escape manoeuvres.
    Escape,
}

/// Why SCP stopped early, if it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Interruption {
    /// The wall-time budget ran out.
    Budget,
    /// Clarabel failed to solve a subproblem.
    SolverFailure,
}

/// What every solve reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolveReport {
    /// How the solve ended.
    pub status: SolveStatus,
    /// SCP iterations over all starts.
    pub scp_iterations: usize,
    /// Clarabel interior-point iterations over all QPs.
    pub clarabel_iterations: u32,
    /// Cost of the returned plan (eq. RMPC objective).
    pub cost: f64,
    /// Worst separation of the returned plan against every scenario of every
    /// intruder over steps 1..N, m; `None` without intruders.
    pub min_separation_m: Option<f64>,
    /// Wall time of the solve, ms.
    pub wall_ms: f64,
    /// Side of the chosen plan around the most critical intruder.
    pub side: PassSide,
    /// Starts tried (1, or 2 when the other side was explored).
    pub starts: usize,
    /// Separation rows in the last QP (after pruning).
    pub separation_rows: usize,
    /// Separation rows before pruning: one per distinct intruder position and step.
    pub separation_rows_unpruned: usize,
    /// The fallback used, when `status` is `fallback`.
    pub fallback: Option<FallbackReason>,
    /// Why SCP stopped early, if it did.
    pub interrupted: Option<Interruption>,
}

impl SolveReport {
    /// A report with `status` and nothing solved yet: no iterations, no
    /// cost, no rows (where a solve starts, and the `perpendicular`
    /// baseline's, whose plan no solver made).
    pub fn unsolved(status: SolveStatus) -> Self {
        Self {
            status,
            scp_iterations: 0,
            clarabel_iterations: 0,
            cost: 0.0,
            min_separation_m: None,
            wall_ms: 0.0,
            side: PassSide::Clear,
            starts: 0,
            separation_rows: 0,
            separation_rows_unpruned: 0,
            fallback: None,
            interrupted: None,
        }
    }
}

/// Exact evaluation of a rolled-out plan.
#[derive(Debug, Clone, Copy)]
struct Eval {
    cost: f64,
    /// Sum over steps of the worst violation of `rho` by the non-nominal
    /// scenarios, m (the merit's).
    violation: f64,
    /// The same against the nominal scenario, m.
    violation_nominal: f64,
    /// Worst separation over every scenario and step 1..N (infinite without intruders).
    min_sep: f64,
    /// Worst separation from the nominal scenarios.
    min_sep_nominal: f64,
}

impl Eval {
    fn merit(&self, mu: f64) -> f64 {
        self.cost + mu * self.penalised()
    }

    /// Violation as the merit weighs it.
    fn penalised(&self) -> f64 {
        self.violation + NOMINAL_WEIGHT * self.violation_nominal
    }

    /// Lexicographic quality of an unsafe plan: separation from the nominal
    /// scenario up to rho first, then from the worst scenario.
    fn unsafe_score(&self, rho: f64) -> (f64, f64) {
        (self.min_sep_nominal.min(rho), self.min_sep.min(1e6))
    }
}

/// A plan with its evaluation.
#[derive(Debug, Clone)]
struct Candidate {
    plan: Plan,
    eval: Eval,
}

/// Result of one SCP run from one start.
#[derive(Debug, Default)]
struct ScpOutcome {
    best_safe: Option<Candidate>,
    last: Option<Candidate>,
    converged: bool,
    interrupted: Option<Interruption>,
    iterations: usize,
    clarabel_iterations: u32,
    rows: usize,
}

/// Half-planes further than this beyond `rho + margin` from the reference
/// start inactive, m; they join the QP only if a step would violate them.
const LAZY_RADIUS: f64 = 10.0;

/// How much more a metre of violation against the nominal scenario weighs
/// than one against the others.
const NOMINAL_WEIGHT: f64 = 10.0;

/// SCP iterations an alternative start gets to become safe and cheaper
/// before it is abandoned.
const ALT_START_PATIENCE: usize = 8;

/// SCP iterations an explorer gets per solve.
const EXPLORE_ITERATIONS: usize = 3;

/// Solves an explorer lives before it is abandoned.
const EXPLORE_LIFETIME: usize = 4;

/// A plan from another start being improved a few iterations per solve.
#[derive(Debug, Clone)]
struct Explorer {
    plan: Plan,
    age: usize,
}

/// An alternative whose plan stays this close to the incumbent's at every
/// step has found the same local optimum, m.
const SAME_BASIN_M: f64 = 5.0;

/// Alternative starts this close to one already tried are skipped, m.
const SAME_START_M: f64 = 20.0;

/// Largest distance between the positions of two plans at the same step.
fn max_position_gap(a: &Plan, b: &Plan) -> f64 {
    a.states
        .iter()
        .zip(&b.states)
        .map(|(p, q)| (p.position() - q.position()).norm())
        .fold(0.0, f64::max)
}

/// One linearised separation constraint `-n' dp_k - xi_k <= rhs`.
#[derive(Debug, Clone, Copy)]
struct HalfPlane {
    k: usize,
    normal: Vector,
    rhs: f64,
    active: bool,
    /// Against the nominal scenario (its own, heavier slack).
    nominal: bool,
}

/// The controller: settings plus what persists between solves (the previous
/// plan and multipliers for the warm start) and reusable QP buffers.
#[derive(Debug, Clone)]
pub struct Mpc {
    settings: MpcSettings,
    previous: Option<Plan>,
    duals: Vec<f64>,
    qp: Qp,
    half_planes: Vec<HalfPlane>,
    solves_since_side_check: usize,
    warm_start: Option<Vec<Input>>,
    /// QPs attempted in the current solve (for fault injection).
    qps: usize,
    /// Which kind of alternative start the next side check tries.
    alternative_turn: usize,
    /// The plan being explored from another start, if any.
    explorer: Option<Explorer>,
    /// What the budget is measured on.
    clock: Arc<dyn SolveClock>,
}

/// The clock a solve's time budget is measured on. The budget is a
/// property of the computer the daemon flies on; what `wall_ms` reports is
/// always the wall time the solve took.
pub trait SolveClock: Send + Sync + std::fmt::Debug {
    /// Now, on this clock.
    fn now(&self) -> Instant;
}

/// The wall clock: the daemon's.
#[derive(Debug, Clone, Copy, Default)]
pub struct WallClock;

impl SolveClock for WallClock {
    fn now(&self) -> Instant {
        Instant::now()
    }
}

/// A clock that never moves: the budget never runs out, so a solve is a
/// function of its problem alone. In-process flights use it so that a
/// loaded machine cannot change their result; they count the solves that
/// took longer than the budget instead.
#[derive(Debug, Clone, Copy)]
pub struct FrozenClock(Instant);

impl Default for FrozenClock {
    fn default() -> Self {
        Self(Instant::now())
    }
}

impl SolveClock for FrozenClock {
    fn now(&self) -> Instant {
        self.0
    }
}

impl Mpc {
    /// A controller with these settings and no history.
    pub fn new(settings: MpcSettings) -> Self {
        Self {
            settings,
            previous: None,
            duals: Vec::new(),
            qp: Qp::default(),
            half_planes: Vec::new(),
            solves_since_side_check: usize::MAX,
            warm_start: None,
            qps: 0,
            alternative_turn: 0,
            explorer: None,
            clock: Arc::new(WallClock),
        }
    }

    /// Measure the budget on `clock` from now on.
    pub fn set_clock(&mut self, clock: Arc<dyn SolveClock>) {
        self.clock = clock;
    }

    /// The settings.
    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }

    /// Mutable settings (e.g. to inject a tiny budget in a test).
    pub fn settings_mut(&mut self) -> &mut MpcSettings {
        &mut self.settings
    }

    /// Forget the previous plan (after a clock jump or a hand-back).
    pub fn reset(&mut self) {
        self.previous = None;
        self.duals.clear();
        self.solves_since_side_check = usize::MAX;
        self.explorer = None;
    }

    /// Start the next solve from these inputs (instead of the previous plan
    /// shifted, or the pursuit of the target when there is none).
    pub fn set_warm_start(&mut self, inputs: Vec<Input>) {
        self.warm_start = Some(inputs);
    }

    /// The plan returned by the last solve.
    pub fn previous_plan(&self) -> Option<&Plan> {
        self.previous.as_ref()
    }

    /// Solve one instance. Always returns a plan of `N` finite inputs within
    /// the limits, whatever happens inside.
    pub fn solve(&mut self, problem: &Problem<'_>) -> (Plan, SolveReport) {
        let started = Instant::now();
        let budget_start = self.clock.now();
        let deadline = budget_start + self.settings.budget;
        self.qps = 0;
        let n = self.settings.horizon.max(1);
        let dt = self.settings.dt;
        let limits = problem.limits;

        let shifted_previous = self
            .previous
            .as_ref()
            .filter(|p| p.inputs.len() == n)
            .map(|p| p.shifted(problem.state, dt));
        let warm = match (self.warm_start.take(), &shifted_previous) {
            (Some(mut w), _) if !w.is_empty() => {
                let last = w[w.len() - 1];
                w.resize(n, last);
                w
            }
            (_, Some(p)) => p.inputs.clone(),
            _ => pursuit_inputs(problem.state, problem.target.position(), &limits, n, dt),
        };
        if self.duals.len() == 3 * n && n >= 2 {
            // Shift the dynamics multipliers with the plan.
            self.duals.rotate_left(3);
            let len = self.duals.len();
            let (head, tail) = self.duals.split_at_mut(len - 3);
            tail.copy_from_slice(&head[len - 6..len - 3]);
        } else {
            self.duals = vec![0.0; 3 * n];
        }

        let unpruned = count_rows(problem, n);
        let mut report = SolveReport {
            starts: 1,
            separation_rows_unpruned: unpruned,
            ..SolveReport::unsolved(SolveStatus::Fallback)
        };

        let first = self.scp(
            problem,
            warm,
            deadline,
            None,
            self.settings.max_scp_iterations,
        );
        let mut outcomes = vec![first];

        self.solves_since_side_check = self.solves_since_side_check.saturating_add(1);
        // Other local optima. There are two ways round an intruder (and more
        // with several), and the warm start stays in its basin. An explorer
        // plan from another start gets a few SCP iterations per solve, over a
        // few solves, so that exploring costs a bounded slice of every solve
        // instead of one long solve; it is adopted when it is safe and cheaper.
        // With no safe plan at all, every alternative runs to the end at once.
        let emergency = outcomes[0].best_safe.is_none();
        if self.settings.try_both_sides && !problem.intruders.is_empty() {
            let mut starts: Vec<(Vec<Input>, usize)> = Vec::with_capacity(2);
            if let Some(ex) = self.explorer.take() {
                starts.push((ex.plan.shifted(problem.state, dt).inputs, ex.age + 1));
            }
            let due = emergency
                || (starts.is_empty()
                    && self.solves_since_side_check >= self.settings.side_check_period);
            if due {
                self.solves_since_side_check = 0;
                let reference = outcomes[0]
                    .best_safe
                    .as_ref()
                    .or(outcomes[0].last.as_ref())
                    .map(|c| c.plan.clone());
                let turn = self.alternative_turn;
                self.alternative_turn = self.alternative_turn.wrapping_add(1);
                // The other side of the most critical intruder, or straight
                // for the target (out of a detour no longer needed, or between
                // several intruders); taking turns, both in an emergency.
                if (emergency || turn % 2 == 0)
                    && let Some(reference) = &reference
                    && let Some(alt) = other_side_start(problem, reference, &self.settings)
                {
                    starts.push((alt, 0));
                }
                if (emergency || turn % 2 == 1) && shifted_previous.is_some() {
                    starts.push((
                        pursuit_inputs(problem.state, problem.target.position(), &limits, n, dt),
                        0,
                    ));
                }
            }
            let per_start = self.clock.now().saturating_duration_since(budget_start);
            let mut tried: Vec<Plan> = Vec::new();
            for (alt, age) in starts {
                let remaining = deadline.saturating_duration_since(self.clock.now());
                if remaining <= per_start {
                    break;
                }
                let start_plan = Plan::from_inputs(problem.state, alt.clone(), dt);
                if tried
                    .iter()
                    .any(|p| max_position_gap(p, &start_plan) < SAME_START_M)
                {
                    continue;
                }
                tried.push(start_plan);
                report.starts += 1;
                let saved_duals = self.duals.clone();
                self.duals.iter_mut().for_each(|d| *d = 0.0);
                let incumbent = outcomes
                    .iter()
                    .filter_map(|o| o.best_safe.as_ref())
                    .min_by(|a, b| a.eval.cost.total_cmp(&b.eval.cost))
                    .cloned();
                let iterations = if emergency {
                    self.settings.max_scp_iterations
                } else {
                    EXPLORE_ITERATIONS
                };
                let other = self.scp(problem, alt, deadline, incumbent.as_ref(), iterations);
                tracing::debug!(
                    bound = incumbent.as_ref().map(|c| c.eval.cost),
                    found = other.best_safe.as_ref().map(|c| c.eval.cost),
                    violation = other.last.as_ref().map(|c| c.eval.penalised()),
                    iterations = other.iterations,
                    age,
                    "alternative start"
                );
                let improves = match (&incumbent, &other.best_safe) {
                    (Some(b), Some(c)) => c.eval.cost < b.eval.cost,
                    (None, Some(_)) => true,
                    _ => false,
                };
                if !improves {
                    self.duals = saved_duals;
                    // Keep exploring from where it got to, unless it has
                    // settled (a worse optimum), joined the incumbent's basin
                    // or run out of time.
                    let keep = !other.converged
                        && age + 1 < EXPLORE_LIFETIME
                        && other.last.as_ref().is_some_and(|l| {
                            incumbent.as_ref().is_none_or(|inc| {
                                max_position_gap(&l.plan, &inc.plan) >= SAME_BASIN_M
                            })
                        });
                    if keep && let Some(l) = &other.last {
                        self.explorer = Some(Explorer {
                            plan: l.plan.clone(),
                            age,
                        });
                    }
                }
                outcomes.push(other);
            }
        }

        for o in &outcomes {
            report.scp_iterations += o.iterations;
            report.clarabel_iterations += o.clarabel_iterations;
            report.interrupted = report.interrupted.or(o.interrupted);
            report.separation_rows = o.rows;
        }

        // Best safe plan over all starts.
        let best = outcomes
            .iter()
            .enumerate()
            .filter_map(|(i, o)| o.best_safe.as_ref().map(|c| (i, c)))
            .min_by(|a, b| a.1.eval.cost.total_cmp(&b.1.eval.cost));
        let chosen: Candidate = if let Some((i, c)) = best {
            let o = &outcomes[i];
            report.status = if o.converged && o.interrupted.is_none() {
                SolveStatus::Optimal
            } else {
                SolveStatus::Feasible
            };
            c.clone()
        } else {
            // No safe iterate: the fallback chain.
            let prev_safe = shifted_previous.and_then(|p| {
                let e = self.evaluate(problem, &p);
                (e.min_sep >= self.settings.rho).then_some(Candidate { plan: p, eval: e })
            });
            if let Some(c) = prev_safe {
                report.fallback = Some(FallbackReason::PreviousPlan);
                c
            } else {
                let escape = self.best_escape(problem);
                let slack = outcomes
                    .iter()
                    .filter_map(|o| o.last.as_ref())
                    .max_by(|a, b| {
                        let (x, y) = (
                            a.eval.unsafe_score(self.settings.rho),
                            b.eval.unsafe_score(self.settings.rho),
                        );
                        x.0.total_cmp(&y.0).then(x.1.total_cmp(&y.1))
                    });
                match slack {
                    Some(s)
                        if report.interrupted.is_none()
                            && s.eval.unsafe_score(self.settings.rho)
                                >= escape.eval.unsafe_score(self.settings.rho) =>
                    {
                        report.status = SolveStatus::Slack;
                        s.clone()
                    }
                    _ => {
                        report.fallback = Some(FallbackReason::Escape);
                        escape
                    }
                }
            }
        };

        let plan = sanitize(chosen.plan, problem.state, &limits, n, dt);
        let eval = self.evaluate(problem, &plan);
        report.cost = eval.cost;
        report.min_separation_m = eval.min_sep.is_finite().then_some(eval.min_sep);
        report.side = pass_side(problem, &plan, self.settings.rho).0;
        report.wall_ms = started.elapsed().as_secs_f64() * 1e3;
        self.previous = Some(plan.clone());
        (plan, report)
    }

    /// Exact cost, violation and worst separation of a plan.
    fn evaluate(&self, problem: &Problem<'_>, plan: &Plan) -> Eval {
        let s = &self.settings;
        let n = plan.inputs.len();
        let target = problem.target;
        let mut cost = 0.0;
        for k in 1..=n {
            let w = if k == n { &s.qf } else { &s.q };
            let st = plan.states[k];
            let dx = st.x - target.x;
            let dy = st.y - target.y;
            let dh = model::wrap_angle(st.heading - target.heading);
            cost += w[0] * dx * dx + w[1] * dy * dy + w[2] * dh * dh;
            if k < n {
                let du = plan.inputs[k].u - plan.inputs[k - 1].u;
                cost += s.r * du * du;
            }
        }
        let mut violation = 0.0;
        let mut violation_nominal = 0.0;
        let mut min_sep = f64::INFINITY;
        let mut min_sep_nominal = f64::INFINITY;
        for k in 1..=n {
            let p = plan.states[k].position();
            let mut closest = f64::INFINITY;
            let mut closest_nominal = f64::INFINITY;
            for set in problem.intruders {
                if k > set.tree().horizon() {
                    continue;
                }
                let nominal = set.tree().nominal_scenario();
                for (range, q) in set.distinct_at(k) {
                    let d = (p - q).norm();
                    if range.contains(&nominal) {
                        closest_nominal = closest_nominal.min(d);
                    } else {
                        closest = closest.min(d);
                    }
                }
            }
            min_sep = min_sep.min(closest).min(closest_nominal);
            min_sep_nominal = min_sep_nominal.min(closest_nominal);
            violation += (s.rho - closest).max(0.0);
            violation_nominal += (s.rho - closest_nominal).max(0.0);
        }
        Eval {
            cost,
            violation,
            violation_nominal,
            min_sep,
            min_sep_nominal,
        }
    }

    /// One SCP run from the start `inputs`.
    fn scp(
        &mut self,
        problem: &Problem<'_>,
        inputs: Vec<Input>,
        deadline: Instant,
        incumbent: Option<&Candidate>,
        max_iterations: usize,
    ) -> ScpOutcome {
        let give_up_above = incumbent.map(|c| c.eval.cost);
        let s = self.settings.clone();
        let n = s.horizon.max(1);
        let limits = problem.limits;
        let layout = Layout { n };
        let mut out = ScpOutcome::default();

        let inputs: Vec<Input> = inputs.into_iter().map(|a| limits.clamp(a)).collect();
        let mut reference = Plan::from_inputs(problem.state, inputs, s.dt);
        let mut ref_eval = self.evaluate(problem, &reference);
        let mut mu = s.penalty;
        let consider = |out: &mut ScpOutcome, c: &Candidate, rho: f64| {
            if c.eval.min_sep >= rho
                && out
                    .best_safe
                    .as_ref()
                    .is_none_or(|b| c.eval.cost < b.eval.cost)
            {
                out.best_safe = Some(c.clone());
            }
        };
        let start = Candidate {
            plan: reference.clone(),
            eval: ref_eval,
        };
        // The start counts as an iterate only once a QP has confirmed it
        // (see below): a budget that runs out or a solver that fails before
        // then leaves the fallback chain to decide.
        out.last = Some(start.clone());
        let mut start = Some(start);

        let tr_v_max = (limits.speed_max - limits.speed_min).max(1e-3);
        let tr_u_max = 2.0 * limits.turn_rate_max;
        let mut tr_v = s.trust_speed.min(tr_v_max).max(1e-3);
        let mut tr_u = s.trust_turn_rate.min(tr_u_max).max(1e-5);
        // Heading deviations are what the linearisation is sensitive to
        // (position error ~ v dt dsigma^2 / 2 per step), so they get a trust
        // region of their own.
        let tr_h_max = std::f64::consts::FRAC_PI_2;
        let mut tr_h: f64 = 0.3;
        let mut failures = 0;

        for iteration in 0..max_iterations {
            if let Some(bound) = give_up_above
                && iteration >= ALT_START_PATIENCE
                && (ref_eval.penalised() > 0.0 || ref_eval.cost >= bound)
            {
                break;
            }
            // An alternative that has fallen into the incumbent's basin
            // will only reproduce it.
            if let Some(inc) = incumbent
                && iteration >= 2
                && ref_eval.penalised() == 0.0
                && max_position_gap(&reference, &inc.plan) < SAME_BASIN_M
            {
                break;
            }
            let now = self.clock.now();
            if now >= deadline {
                out.interrupted = Some(Interruption::Budget);
                break;
            }
            out.iterations += 1;
            let trust = [tr_v, tr_u, tr_h];
            self.half_planes(problem, &reference, trust);
            let mut result;
            let mut rounds = 0;
            loop {
                let rows = self.assemble(problem, &reference, &layout, trust, mu);
                out.rows = rows;
                let remaining = deadline
                    .saturating_duration_since(self.clock.now())
                    .as_secs_f64();
                self.qps += 1;
                if let Some(f) = s.fault
                    && self.qps > f.after_qps
                {
                    match f.kind {
                        FaultKind::SolverFailure => {
                            result = None;
                            out.interrupted = Some(Interruption::SolverFailure);
                            break;
                        }
                        FaultKind::BudgetExpired => {
                            result = None;
                            out.interrupted = Some(Interruption::Budget);
                            break;
                        }
                        // An injected fault that stands for a solver bug: the
                        // daemon runs solves on a blocking task and must
                        // survive its death.
                        FaultKind::Crash => panic!("injected solver crash"),
                    }
                }
                result = match self.qp.solve(layout.cols(), remaining, s.clarabel_max_iter) {
                    Ok(r) => Some(r),
                    Err(e) => {
                        tracing::warn!("QP setup failed: {e}");
                        None
                    }
                };
                rounds += 1;
                let Some(r) = &result else { break };
                out.clarabel_iterations += r.iterations;
                if !r.usable() || rounds >= 4 || self.activate_violated(&layout, &r.x) == 0 {
                    break;
                }
            }
            let Some(result) = result else {
                out.interrupted.get_or_insert(Interruption::SolverFailure);
                break;
            };
            if !result.usable() {
                failures += 1;
                tracing::debug!(status = ?result.status, "QP not solved");
                if failures >= 2 || self.clock.now() >= deadline {
                    out.interrupted = Some(if self.clock.now() >= deadline {
                        Interruption::Budget
                    } else {
                        Interruption::SolverFailure
                    });
                    break;
                }
                tr_v *= 0.5;
                tr_u *= 0.5;
                tr_h *= 0.5;
                continue;
            }
            if let Some(c) = start.take() {
                consider(&mut out, &c, s.rho);
            }
            let z = &result.x;
            // Predicted reduction of the merit by the QP model. At z = 0 the
            // model equals the exact merit of the reference (the half-planes
            // are tangent there and pruned rows are slack), so this is
            // model(0) - model(z).
            // The QP's half-planes carry the margin but the merit counts
            // violation of rho itself, so the model's violation is the slack
            // beyond the margin.
            let slack = |f: &dyn Fn(f64) -> f64| -> f64 {
                (1..=n)
                    .map(|k| f(z[layout.xi(k)]) + NOMINAL_WEIGHT * f(z[layout.nu(k)]))
                    .sum()
            };
            let slack_total = slack(&|x| x.max(0.0));
            let slack_beyond = slack(&|x| (x - s.margin).max(0.0));
            let model = self.qp.objective(z) - mu * slack_total + mu * slack_beyond;
            let pred = mu * ref_eval.penalised() - model;
            let mut candidate_inputs = Vec::with_capacity(n);
            let mut tr_binding = false;
            for k in 0..n {
                let dv = z[layout.v(k)];
                let du = z[layout.u(k)];
                if dv.abs() >= 0.98 * tr_v
                    || du.abs() >= 0.98 * tr_u
                    || z[layout.s(k + 1)].abs() >= 0.98 * tr_h
                {
                    tr_binding = true;
                }
                let a = reference.inputs[k];
                candidate_inputs.push(limits.clamp(Input::new(a.v + dv, a.u + du)));
            }
            let candidate = Plan::from_inputs(problem.state, candidate_inputs, s.dt);
            let cand_eval = self.evaluate(problem, &candidate);
            let actual = ref_eval.merit(mu) - cand_eval.merit(mu);
            let tol = 1e-3 * (1.0 + ref_eval.merit(mu).abs());
            if pred <= tol {
                out.converged = true;
                break;
            }
            let ratio = actual / pred;
            tracing::trace!(
                pred,
                actual,
                ratio,
                tr_v,
                tr_u,
                tr_h,
                mu,
                slack_beyond,
                tr_binding,
                rows = out.rows,
                "scp step"
            );
            if ratio >= 0.1 {
                reference = candidate;
                ref_eval = cand_eval;
                self.duals.copy_from_slice(&result.z[..3 * n]);
                let c = Candidate {
                    plan: reference.clone(),
                    eval: ref_eval,
                };
                consider(&mut out, &c, s.rho);
                out.last = Some(c);
                if ratio > 0.75 && tr_binding {
                    tr_v = (tr_v * 2.0).min(tr_v_max);
                    tr_u = (tr_u * 2.0).min(tr_u_max);
                    tr_h = (tr_h * 2.0).min(tr_h_max);
                }
                if actual.abs() <= tol && !tr_binding {
                    out.converged = true;
                    break;
                }
            } else {
                tr_v *= 0.5;
                tr_u *= 0.5;
                tr_h *= 0.5;
                if tr_u < 1e-7 && tr_v < 1e-5 {
                    out.converged = true;
                    break;
                }
            }
            // Raise the penalty only when the slack is positive although the
            // trust region did not hold the step back: then the weight itself
            // is what keeps the violation.
            if slack_beyond > 1e-6 && !tr_binding && mu < 1e8 {
                mu *= 10.0;
            }
        }
        out
    }

    /// Build the QP about `reference`; returns the number of separation rows.
    fn assemble(
        &mut self,
        problem: &Problem<'_>,
        reference: &Plan,
        layout: &Layout,
        trust: [f64; 3],
        mu: f64,
    ) -> usize {
        let [tr_v, tr_u, tr_h] = trust;
        let s = &self.settings;
        let n = layout.n;
        let dt = s.dt;
        let limits = problem.limits;
        let target = problem.target;
        let qp = &mut self.qp;
        qp.clear(layout.cols());

        // Cost on states.
        for k in 1..=n {
            let w = if k == n { &s.qf } else { &s.q };
            let st = reference.states[k];
            let err = [
                st.x - target.x,
                st.y - target.y,
                model::wrap_angle(st.heading - target.heading),
            ];
            let cols = [layout.x(k), layout.y(k), layout.s(k)];
            for c in 0..3 {
                if w[c] > 0.0 {
                    qp.p.add(cols[c], cols[c], 2.0 * w[c]);
                    qp.q[cols[c]] += 2.0 * w[c] * err[c];
                }
            }
        }
        // R (u_k - u_{k-1})^2 for k = 1..N-1.
        for k in 1..n {
            let d = reference.inputs[k].u - reference.inputs[k - 1].u;
            let (a, b) = (layout.u(k - 1), layout.u(k));
            qp.p.add(a, a, 2.0 * s.r);
            qp.p.add(b, b, 2.0 * s.r);
            qp.p.add(a, b, -2.0 * s.r);
            qp.q[b] += 2.0 * s.r * d;
            qp.q[a] -= 2.0 * s.r * d;
        }
        // Curvature of the dynamics: Lagrangian Hessian of the position
        // updates in (v_k, sigma_k), clipped to its positive part.
        for k in 1..n {
            let yx = self.duals[3 * k];
            let yy = self.duals[3 * k + 1];
            let st = reference.states[k];
            let v = reference.inputs[k].v;
            let (sn, cs) = st.heading.sin_cos();
            let b = dt * (yx * sn - yy * cs);
            let d = dt * v * (yx * cs + yy * sn);
            if let Some((hvv, hvs, hss)) = psd_part(0.0, b, d) {
                let (cv, cs_) = (layout.v(k), layout.s(k));
                qp.p.add(cv, cv, hvv);
                qp.p.add(cs_, cv, hvs);
                qp.p.add(cs_, cs_, hss);
            }
        }
        // Tiny regularisation keeps the KKT system well posed when weights vanish.
        for k in 0..n {
            qp.p.add(layout.v(k), layout.v(k), 1e-6);
            qp.p.add(layout.u(k), layout.u(k), 1e-6);
        }
        for k in 1..=n {
            qp.q[layout.xi(k)] = mu;
            qp.q[layout.nu(k)] = NOMINAL_WEIGHT * mu;
        }

        // Linearised dynamics, deviation form: zero right-hand side because
        // the reference is an exact roll-out.
        for k in 0..n {
            let st = reference.states[k];
            let v = reference.inputs[k].v;
            let (sn, cs) = st.heading.sin_cos();
            // x row
            qp.eq_row(0.0);
            if k >= 1 {
                qp.push(layout.x(k), -1.0);
                qp.push(layout.s(k), dt * v * sn);
            }
            qp.push(layout.x(k + 1), 1.0);
            qp.push(layout.v(k), -dt * cs);
            // y row
            qp.eq_row(0.0);
            if k >= 1 {
                qp.push(layout.y(k), -1.0);
                qp.push(layout.s(k), -dt * v * cs);
            }
            qp.push(layout.y(k + 1), 1.0);
            qp.push(layout.v(k), -dt * sn);
            // heading row
            qp.eq_row(0.0);
            if k >= 1 {
                qp.push(layout.s(k), -1.0);
            }
            qp.push(layout.s(k + 1), 1.0);
            qp.push(layout.u(k), -dt);
        }
        // Columns must be sorted by row within the CSC; rows above were
        // emitted in increasing order, and within a row the column order does
        // not matter for the CSC fill.

        // Input boxes: limits intersected with the trust region.
        for k in 0..n {
            let a = reference.inputs[k];
            let v_lo = (limits.speed_min - a.v).max(-tr_v).min(0.0);
            let v_hi = (limits.speed_max - a.v).min(tr_v).max(0.0);
            let u_lo = (-limits.turn_rate_max - a.u).max(-tr_u).min(0.0);
            let u_hi = (limits.turn_rate_max - a.u).min(tr_u).max(0.0);
            qp.ineq_row(v_hi);
            qp.push(layout.v(k), 1.0);
            qp.ineq_row(-v_lo);
            qp.push(layout.v(k), -1.0);
            qp.ineq_row(u_hi);
            qp.push(layout.u(k), 1.0);
            qp.ineq_row(-u_lo);
            qp.push(layout.u(k), -1.0);
        }
        for k in 1..=n {
            qp.ineq_row(0.0);
            qp.push(layout.xi(k), -1.0);
            qp.ineq_row(0.0);
            qp.push(layout.nu(k), -1.0);
        }
        for k in 2..=n {
            qp.ineq_row(tr_h);
            qp.push(layout.s(k), 1.0);
            qp.ineq_row(tr_h);
            qp.push(layout.s(k), -1.0);
        }

        // Separation half-planes: the active ones only (see `half_planes`).
        let mut rows = 0;
        for h in self.half_planes.iter().filter(|h| h.active) {
            qp.ineq_row(h.rhs);
            qp.push(layout.x(h.k), -h.normal.x);
            qp.push(layout.y(h.k), -h.normal.y);
            qp.push(layout.slack(h.k, h.nominal), -1.0);
            rows += 1;
        }
        rows
    }

    /// Every separation half-plane about `reference` (one per distinct intruder
    /// position and step), marking active those that can bind soon: within
    /// the reach of the linearised step, `|dp_k| <= dt sum_{i<k} (tr_v + v_i
    /// |dsigma_i|)` with `|dsigma_i| <= min(dt i tr_u, tr_h)`, and at most
    /// `LAZY_RADIUS` beyond `rho + margin`. Rows left out are checked after
    /// each QP and added if the step violates them.
    fn half_planes(&mut self, problem: &Problem<'_>, reference: &Plan, trust: [f64; 3]) {
        let s = &self.settings;
        let [tr_v, tr_u, tr_h] = trust;
        let n = s.horizon.max(1);
        let dt = s.dt;
        let limits = problem.limits;
        let need = s.rho + s.margin;
        let tr_v_eff = tr_v.min(limits.speed_max - limits.speed_min);
        let tr_u_eff = tr_u.min(2.0 * limits.turn_rate_max);
        let mut reach = 0.0;
        self.half_planes.clear();
        for k in 1..=n {
            let i = k - 1;
            let dsigma = (dt * i as f64 * tr_u_eff).min(tr_h);
            reach += dt * (tr_v_eff + reference.inputs[i].v * dsigma);
            let window = reach.min(LAZY_RADIUS) + 1.0;
            let p = reference.states[k].position();
            for set in problem.intruders {
                if k > set.tree().horizon() {
                    continue;
                }
                let nominal = set.tree().nominal_scenario();
                for (range, q) in set.distinct_at(k) {
                    let rel: Vector = p - q;
                    let dist = rel.norm();
                    // Degenerate coincidence: push away along the reference heading.
                    let normal = if dist > 1e-9 {
                        rel / dist
                    } else {
                        reference.states[k].direction()
                    };
                    self.half_planes.push(HalfPlane {
                        k,
                        normal,
                        rhs: normal.dot(&rel) - need,
                        active: !s.prune || dist - need <= window,
                        nominal: range.contains(&nominal),
                    });
                }
            }
        }
    }

    /// Activate the inactive half-planes that the QP step `z` violates;
    /// returns how many were added.
    fn activate_violated(&mut self, layout: &Layout, z: &[f64]) -> usize {
        let mut added = 0;
        for h in self.half_planes.iter_mut().filter(|h| !h.active) {
            let dp = Vector::new(z[layout.x(h.k)], z[layout.y(h.k)]);
            // Row: -n'dp - slack <= rhs.
            if -h.normal.dot(&dp) - z[layout.slack(h.k, h.nominal)].max(0.0) > h.rhs + 1e-6 {
                h.active = true;
                added += 1;
            }
        }
        added
    }

    /// The best of a few constant-input escape manoeuvres: clear of the
    /// nominal scenario first, then the largest worst-case separation, then the
    /// lowest cost.
    fn best_escape(&self, problem: &Problem<'_>) -> Candidate {
        let n = self.settings.horizon.max(1);
        let l = problem.limits;
        let mut best: Option<Candidate> = None;
        for v in [l.speed_max, l.speed_min] {
            for f in [-1.0, -0.5, 0.0, 0.5, 1.0] {
                let inputs = vec![Input::new(v, f * l.turn_rate_max); n];
                let plan = Plan::from_inputs(problem.state, inputs, self.settings.dt);
                let eval = self.evaluate(problem, &plan);
                let rho = self.settings.rho;
                let better = match &best {
                    None => true,
                    Some(b) => {
                        let (ea, eb) = (eval.unsafe_score(rho), b.eval.unsafe_score(rho));
                        ea > eb || (ea == eb && eval.cost < b.eval.cost)
                    }
                };
                if better {
                    best = Some(Candidate { plan, eval });
                }
            }
        }
        // The loop always runs at least once.
        best.unwrap_or_else(|| {
            let plan = Plan::from_inputs(
                problem.state,
                vec![Input::new(l.speed_min, 0.0); n],
                self.settings.dt,
            );
            let eval = self.evaluate(problem, &plan);
            Candidate { plan, eval }
        })
    }
}

/// The positive semidefinite part of the symmetric 2x2 matrix `[[a, b], [b, d]]`,
/// returned as its (00, 01, 11) entries, or `None` when it is zero.
fn psd_part(a: f64, b: f64, d: f64) -> Option<(f64, f64, f64)> {
    if !(a.is_finite() && b.is_finite() && d.is_finite()) {
        return None;
    }
    let tr = a + d;
    let det = a * d - b * b;
    let disc = (0.25 * tr * tr - det).max(0.0).sqrt();
    let l1 = 0.5 * tr + disc;
    let l2 = 0.5 * tr - disc;
    if l1 <= 0.0 {
        return None;
    }
    if l2 >= 0.0 {
        return Some((a, b, d));
    }
    // Eigenvector of l1: (b, l1 - a) or (l1 - d, b).
    let (ex, ey) = if b.abs() > 1e-300 {
        (b, l1 - a)
    } else if a >= d {
        (1.0, 0.0)
    } else {
        (0.0, 1.0)
    };
    let nrm = (ex * ex + ey * ey).sqrt();
    let (ex, ey) = (ex / nrm, ey / nrm);
    Some((l1 * ex * ex, l1 * ex * ey, l1 * ey * ey))
}

/// Separation rows before pruning: one per distinct intruder position and step.
fn count_rows(problem: &Problem<'_>, n: usize) -> usize {
    problem
        .intruders
        .iter()
        .map(|set| {
            (1..=n.min(set.tree().horizon()))
                .map(|k| set.distinct_at(k).count())
                .sum::<usize>()
        })
        .sum()
}

/// The input that turns from `heading` toward `want` as fast as `limits`
/// allow (reaching it within one step of `dt` when it can), at speed `v`.
pub(crate) fn turn_toward(heading: f64, want: f64, v: f64, limits: &Limits, dt: f64) -> Input {
    let err = model::wrap_angle(want - heading);
    limits.clamp(Input::new(v, err / dt))
}

/// Inputs that turn toward `goal` as fast as allowed and fly at top speed.
pub fn pursuit_inputs(s0: State, goal: Point, limits: &Limits, n: usize, dt: f64) -> Vec<Input> {
    let mut s = s0;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let want = model::bearing(s.position(), goal);
        let a = turn_toward(s.heading, want, limits.speed_max, limits, dt);
        out.push(a);
        s = model::step(s, a, dt);
    }
    out
}

/// The most critical intruder of a plan: `(side, intruder index, step)` of the
/// smallest distance between the plan and any intruder's nominal scenario,
/// if it comes within `2 rho`.
fn pass_side(problem: &Problem<'_>, plan: &Plan, rho: f64) -> (PassSide, Option<(usize, usize)>) {
    let mut best: Option<(f64, usize, usize)> = None;
    for (i, set) in problem.intruders.iter().enumerate() {
        let j = set.tree().nominal_scenario();
        for k in 1..plan.states.len().min(set.tree().horizon() + 1) {
            let d = (plan.states[k].position() - set.position(j, k)).norm();
            if best.is_none_or(|b| d < b.0) {
                best = Some((d, i, k));
            }
        }
    }
    let Some((d, i, k)) = best else {
        return (PassSide::Clear, None);
    };
    if d > 2.0 * rho {
        return (PassSide::Clear, Some((i, k)));
    }
    let set = &problem.intruders[i];
    let j = set.tree().nominal_scenario();
    let (e, r) = relative_geometry(plan, set, j, k);
    let cross = e.x * r.y - e.y * r.x;
    // In NED (x north, y east) a positive cross product puts r clockwise of e,
    // i.e. to the right.
    let side = if cross >= 0.0 {
        PassSide::Right
    } else {
        PassSide::Left
    };
    (side, Some((i, k)))
}

/// Unit relative velocity (own minus intruder) and relative position (intruder
/// minus own) at step `k`.
fn relative_geometry(plan: &Plan, set: &ScenarioSet, j: usize, k: usize) -> (Vector, Vector) {
    let n = plan.states.len() - 1;
    let (k0, k1) = if k < n.min(set.tree().horizon()) {
        (k, k + 1)
    } else {
        (k - 1, k)
    };
    let v_own = plan.states[k1].position() - plan.states[k0].position();
    let v_int = set.position(j, k1) - set.position(j, k0);
    let mut e = v_own - v_int;
    let norm = e.norm();
    if norm > 1e-9 {
        e /= norm;
    } else {
        e = plan.states[k].direction();
    }
    let r = set.position(j, k) - plan.states[k].position();
    (e, r)
}

/// A start that passes the most critical intruder on the other side: aim at
/// the mirror image of the closest-approach point across the relative
/// velocity, arriving at the same step, then head for the target.
fn other_side_start(problem: &Problem<'_>, plan: &Plan, s: &MpcSettings) -> Option<Vec<Input>> {
    let (side, crit) = pass_side(problem, plan, s.rho);
    if side == PassSide::Clear {
        return None;
    }
    let (i, k) = crit?;
    let set = &problem.intruders[i];
    let j = set.tree().nominal_scenario();
    let (e, r) = relative_geometry(plan, set, j, k);
    let q = set.position(j, k);
    // Mirror r across e, and keep at least rho + margin of distance.
    let mut r_alt = 2.0 * e.dot(&r) * e - r;
    let dist = r_alt.norm();
    if dist < s.rho + s.margin {
        let lateral = Vector::new(-e.y, e.x);
        let sign = if lateral.dot(&r_alt) >= 0.0 {
            1.0
        } else {
            -1.0
        };
        r_alt = e * e.dot(&r_alt) + lateral * sign * (s.rho + 2.0 * s.margin + 10.0);
    }
    let aim = q - r_alt;
    let n = s.horizon.max(1);
    let l = problem.limits;
    let mut st = problem.state;
    let mut out = Vec::with_capacity(n);
    let dist = (aim - st.position()).norm();
    let v_aim = (dist / (k as f64 * s.dt)).clamp(l.speed_min, l.speed_max);
    for step in 0..n {
        let (goal, v) = if step < k {
            (aim, v_aim)
        } else {
            (problem.target.position(), l.speed_max)
        };
        let a = turn_toward(st.heading, model::bearing(st.position(), goal), v, &l, s.dt);
        out.push(a);
        st = model::step(st, a, s.dt);
    }
    Some(out)
}

/// Make sure a plan has `n` finite inputs within the limits and states rolled
/// out from `s0`; anything else is replaced by straight flight at minimum speed.
fn sanitize(plan: Plan, s0: State, limits: &Limits, n: usize, dt: f64) -> Plan {
    let mut inputs: Vec<Input> = plan.inputs.into_iter().map(|a| limits.clamp(a)).collect();
    inputs.resize(n, Input::new(limits.speed_min, 0.0));
    Plan::from_inputs(s0, inputs, dt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config;

    #[test]
    fn default_settings_are_the_config_defaults() {
        let s = MpcSettings::default();
        assert_eq!(s.dt, config::DEFAULT_SAMPLE_TIME_S);
        assert_eq!(s.horizon, config::DEFAULT_HORIZON);
        assert_eq!(s.q, config::DEFAULT_Q_DIAG);
        assert_eq!(s.qf, config::DEFAULT_QF_DIAG);
        assert_eq!(s.r, config::DEFAULT_R);
        assert_eq!(s.rho, config::DEFAULT_RHO_M);
        assert_eq!(s.margin, config::DEFAULT_SEPARATION_MARGIN_M);
        assert_eq!(s.max_scp_iterations, config::DEFAULT_MAX_SCP_ITERATIONS);
        assert_eq!(
            s.budget,
            Duration::from_millis(config::DEFAULT_SOLVE_BUDGET_MS)
        );
        assert_eq!(s.try_both_sides, config::DEFAULT_TRY_BOTH_SIDES);
        assert_eq!(s.trust_speed, config::DEFAULT_TRUST_REGION_SPEED_MPS);
        assert_eq!(
            s.trust_turn_rate,
            config::DEFAULT_TRUST_REGION_TURN_RATE_DPS.to_radians()
        );
        assert_eq!(s.penalty, config::DEFAULT_PENALTY_WEIGHT);
        assert_eq!(s.clarabel_max_iter, 100);
        assert!(s.prune);
        assert_eq!(s.side_check_period, 3);
        assert_eq!(s.fault, None);
    }

    #[test]
    fn psd_part_clips() {
        // [[0, 1], [1, 0]] has eigenvalues +-1; positive part is 0.5 [[1,1],[1,1]].
        let (a, b, d) = psd_part(0.0, 1.0, 0.0).unwrap();
        assert!((a - 0.5).abs() < 1e-12 && (b - 0.5).abs() < 1e-12 && (d - 0.5).abs() < 1e-12);
        assert!(psd_part(-1.0, 0.0, -2.0).is_none());
        assert_eq!(psd_part(2.0, 0.0, 1.0), Some((2.0, 0.0, 1.0)));
    }
}
