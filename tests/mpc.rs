//! The MPC against known solutions, its row counts, and every path of its
//! fallback chain made to happen.

use intentcas::model::{Input, OWNSHIP_LIMITS, State};
use intentcas::mpc::{
    FallbackReason, Fault, FaultKind, Interruption, Mpc, MpcSettings, PassSide, Problem,
    SolveStatus,
};
use intentcas::tree::{ScenarioSet, ScenarioTree};
use std::f64::consts::PI;
use std::time::Duration;

fn tree() -> ScenarioTree {
    ScenarioTree::new(3, 3, 30).unwrap()
}

/// A straight-flying intruder at `(x, y)` with heading `h` (rad), 10 m/s.
fn intruder(x: f64, y: f64, h: f64) -> ScenarioSet {
    tree().trajectories(State::new(x, y, h), 10.0, &[0.0; 30], 0.07, 1.0)
}

fn problem<'a>(own: State, intruders: &'a [ScenarioSet]) -> Problem<'a> {
    Problem {
        state: own,
        target: State::new(2000.0, 0.0, 0.0),
        limits: OWNSHIP_LIMITS,
        intruders,
    }
}

fn assert_valid(plan: &intentcas::mpc::Plan) {
    assert_eq!(plan.inputs.len(), 30);
    for a in &plan.inputs {
        assert!(a.v.is_finite() && a.u.is_finite());
        assert!(
            OWNSHIP_LIMITS.contains(*a, 1e-9),
            "{a:?} outside the limits"
        );
    }
    assert!(plan.states.iter().all(|s| s.is_finite()));
}

#[test]
fn no_traffic_flies_straight_at_top_speed() {
    // Known optimum: the target is dead ahead, every term of the cost falls
    // with progress, so v = v_max and u = 0 throughout.
    let mut mpc = Mpc::new(MpcSettings::default());
    let (plan, report) = mpc.solve(&problem(State::new(0.0, 0.0, 0.0), &[]));
    assert_eq!(report.status, SolveStatus::Optimal);
    assert_valid(&plan);
    for a in &plan.inputs {
        assert!((a.v - 9.0).abs() < 1e-4 && a.u.abs() < 1e-5, "{a:?}");
    }
    assert!(report.min_separation_m.is_none());
    assert_eq!(report.side, PassSide::Clear);
}

#[test]
fn head_on_intruder_is_avoided_with_a_side() {
    let sets = [intruder(600.0, 30.0, PI)];
    let mut mpc = Mpc::new(MpcSettings::default());
    let (plan, report) = mpc.solve(&problem(State::new(0.0, 0.0, 0.0), &sets));
    assert_valid(&plan);
    assert!(
        matches!(report.status, SolveStatus::Optimal | SolveStatus::Feasible),
        "{report:?}"
    );
    let sep = report.min_separation_m.unwrap();
    assert!(sep >= 150.0, "plan separation {sep}");
    assert_ne!(report.side, PassSide::Clear);
    assert_eq!(
        report.starts, 2,
        "a cold solve in conflict explores the other side"
    );
    // The worst separation reported is the true one over every scenario.
    let worst = (1..=30)
        .map(|k| sets[0].min_distance_at(k, plan.states[k].position()))
        .fold(f64::INFINITY, f64::min);
    assert!((worst - sep).abs() < 1e-9);
}

#[test]
fn separation_rows_grow_linearly_with_intruders() {
    // One row per distinct scenario position and step: 3 + 9 + 27 * 28.
    const PER_INTRUDER: usize = 3 + 9 + 27 * 28;
    for n in [1usize, 2, 5] {
        let sets: Vec<ScenarioSet> = (0..n)
            .map(|i| intruder(500.0 + 100.0 * i as f64, 300.0 + 50.0 * i as f64, PI * 1.5))
            .collect();
        let mut mpc = Mpc::new(MpcSettings {
            prune: false,
            try_both_sides: false,
            ..MpcSettings::default()
        });
        let (_, report) = mpc.solve(&problem(State::new(0.0, 0.0, 0.0), &sets));
        assert_eq!(report.separation_rows_unpruned, n * PER_INTRUDER);
        assert_eq!(
            report.separation_rows,
            n * PER_INTRUDER,
            "nothing pruned when pruning is off"
        );
    }
}

#[test]
fn budget_overrun_falls_back_to_the_shifted_previous_plan() {
    // Traffic well clear to the east: the plan stays safe when shifted.
    let sets = [intruder(700.0, 400.0, PI)];
    let mut mpc = Mpc::new(MpcSettings::default());
    let own = State::new(0.0, 0.0, 0.0);
    let (plan, first) = mpc.solve(&problem(own, &sets));
    assert!(first.min_separation_m.unwrap() >= 150.0);
    // One step later, with no time at all to solve.
    let own = intentcas::model::step(own, plan.inputs[0], 1.0);
    let moved = [intruder(690.0, 400.0, PI)];
    mpc.settings_mut().budget = Duration::ZERO;
    let (plan2, report) = mpc.solve(&problem(own, &moved));
    assert_valid(&plan2);
    assert_eq!(report.interrupted, Some(Interruption::Budget));
    assert_eq!(report.status, SolveStatus::Fallback);
    assert_eq!(report.fallback, Some(FallbackReason::PreviousPlan));
    assert!(report.min_separation_m.unwrap() >= 150.0);
    assert_eq!(plan2.inputs[..29], plan.inputs[1..]);
}

#[test]
fn solver_failure_keeps_the_best_safe_iterate() {
    // Abeam at 250 m: the straight start is safe, so once a QP has run there
    // is a safe iterate to fall back on.
    let sets = [intruder(600.0, 250.0, PI)];
    for kind in [FaultKind::SolverFailure, FaultKind::BudgetExpired] {
        // One QP goes through, then Clarabel "fails" (or time is up). The
        // start (slow, straight) is safe but far from optimal, so SCP is
        // still improving when the fault strikes.
        let mut mpc = Mpc::new(MpcSettings {
            fault: Some(Fault { after_qps: 1, kind }),
            try_both_sides: false,
            ..MpcSettings::default()
        });
        mpc.set_warm_start(vec![Input::new(6.0, 0.0); 30]);
        let (plan, report) = mpc.solve(&problem(State::new(0.0, 0.0, 0.0), &sets));
        assert_valid(&plan);
        let expect = match kind {
            FaultKind::SolverFailure => Interruption::SolverFailure,
            FaultKind::BudgetExpired => Interruption::Budget,
            FaultKind::Crash => unreachable!("not among the kinds flown here"),
        };
        assert_eq!(report.interrupted, Some(expect));
        assert_eq!(report.status, SolveStatus::Feasible, "{report:?}");
        assert!(report.min_separation_m.unwrap() >= 150.0);
    }
}

#[test]
fn solver_failure_without_a_safe_plan_escapes() {
    // Head-on, 40 m offset: the straight start is unsafe and the QP cannot run.
    let sets = [intruder(500.0, 40.0, PI)];
    let mut mpc = Mpc::new(MpcSettings {
        clarabel_max_iter: 1,
        ..MpcSettings::default()
    });
    let (plan, report) = mpc.solve(&problem(State::new(0.0, 0.0, 0.0), &sets));
    assert_valid(&plan);
    assert_eq!(report.status, SolveStatus::Fallback);
    assert_eq!(report.fallback, Some(FallbackReason::Escape));
    // The escape is a constant-input manoeuvre and turns away.
    assert!(plan.inputs.windows(2).all(|w| w[0] == w[1]));
    assert!(plan.inputs[0].u != 0.0);
}

#[test]
fn previous_plan_unsafe_after_a_surprise_escapes() {
    let mut mpc = Mpc::new(MpcSettings::default());
    let own = State::new(0.0, 0.0, 0.0);
    let (plan, _) = mpc.solve(&problem(own, &[]));
    // An intruder appears right on the planned path, and there is no time.
    let own = intentcas::model::step(own, plan.inputs[0], 1.0);
    let sets = [intruder(300.0, 0.0, PI)];
    mpc.settings_mut().budget = Duration::ZERO;
    let (plan2, report) = mpc.solve(&problem(own, &sets));
    assert_valid(&plan2);
    assert_eq!(report.status, SolveStatus::Fallback);
    assert_eq!(report.fallback, Some(FallbackReason::Escape));
}

#[test]
fn starting_inside_rho_gives_a_finite_least_violating_plan() {
    let sets = [intruder(80.0, 20.0, PI)];
    let mut mpc = Mpc::new(MpcSettings::default());
    let (plan, report) = mpc.solve(&problem(State::new(0.0, 0.0, 0.0), &sets));
    assert_valid(&plan);
    assert!(
        matches!(report.status, SolveStatus::Slack | SolveStatus::Fallback),
        "{report:?}"
    );
    assert!(report.min_separation_m.unwrap() < 150.0);
    assert!(report.cost.is_finite());
}

#[test]
fn warm_start_is_used() {
    let mut mpc = Mpc::new(MpcSettings::default());
    mpc.set_warm_start(vec![Input::new(9.0, 0.0); 30]);
    let (plan, report) = mpc.solve(&problem(State::new(0.0, 0.0, 0.0), &[]));
    assert_eq!(report.status, SolveStatus::Optimal);
    assert!(report.scp_iterations <= 2, "already optimal: {report:?}");
    assert_valid(&plan);
}
