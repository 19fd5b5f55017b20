//! Faults the daemon must live through, flown through the simulator and the
//! daemon in-process on a paused clock (`sitl::flight`): traffic worse than modelled (pursuing, turning
//! harder than it declares, leaving its declared route, starting inside rho)
//! and trouble in the solver (Clarabel failing, the time budget running out)
//! injected into the running daemon.
//!
//! Each encounter is also flown without the daemon (the own aircraft flies
//! its mission, the `none` baseline) so that the daemon's separation can be
//! compared with what not avoiding gives. The physical outcome is judged on
//! the simulator's truth; the daemon's own report is checked for honesty
//! against it.

use intentcas::config::Autopilot;
use intentcas::daemon::{DaemonReport, RunOptions, SolverFault};
use intentcas::encounter::Encounter;
use intentcas::model::Point;
use intentcas::mpc::{Fault, FaultKind};
use intentcas::sitl::flight::{self, FlightOptions};
use intentcas::sitl::{
    Sitl, SitlError, SitlOptions, SitlReport, TrafficBehaviour, TrafficFault, run_sitl,
};

fn fault_encounter(name: &str) -> Encounter {
    let path = format!(
        "{}/config/scenarios/faults/{name}.toml",
        env!("CARGO_MANIFEST_DIR")
    );
    Encounter::load(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn builtin(name: &str) -> Encounter {
    let text = intentcas::scenarios::builtin(name).expect("built in");
    Encounter::from_toml_str(text, name).expect("parses")
}

/// The simulator of `enc` with `faults` and the daemon with `run`, to the
/// end, in-process on a paused clock (`sitl::flight`); the daemon's task
/// must end cleanly (no panic, no error).
async fn fly(
    enc: Encounter,
    faults: Vec<TrafficFault>,
    run: RunOptions,
) -> (SitlReport, DaemonReport) {
    let mut options = FlightOptions::new(enc);
    options.sitl.autopilot = Autopilot::ArdupilotCopter;
    options.sitl.traffic_faults = faults;
    options.run = run;
    let f = tokio::task::spawn_blocking(move || flight::fly_in_process(options))
        .await
        .expect("the flight's thread")
        .expect("flies");
    (f.sitl, f.daemon)
}

/// The same encounter without any daemon: the mission flown as planned.
async fn fly_without_avoidance(enc: Encounter, faults: Vec<TrafficFault>) -> SitlReport {
    let options = SitlOptions {
        speedup: None,
        traffic_faults: faults,
        ..SitlOptions::new(enc, "udpout:127.0.0.1:9")
    };
    run_sitl(options, std::future::pending::<()>())
        .await
        .expect("the simulator ran")
}

fn min_sep(s: &SitlReport) -> f64 {
    s.min_separation_m.expect("traffic")
}

/// Figures for the record (run with `--nocapture`).
fn show(what: &str, none: &SitlReport, s: &SitlReport, d: &DaemonReport) {
    eprintln!(
        "{what}: none {:.1} m, daemon {:.1} m at {:.1} s (rho {}), {:.1} s within rho, daemon saw \
         {:.1} m and {} steps within rho; completed {}; statuses {:?}; {} setpoints ({} rejected, \
         {} out of limits) in {:.0} s guided; misses {}",
        min_sep(none),
        min_sep(s),
        s.time_of_min_s.unwrap_or(f64::NAN),
        s.rho_m,
        s.time_within_rho_s,
        d.min_observed_separation_m.unwrap_or(f64::NAN),
        d.steps_within_rho,
        s.mission_completed,
        d.statuses,
        s.setpoints_received,
        s.setpoints_rejected,
        s.setpoints_out_of_limits,
        s.guided_s,
        s.lockstep_misses,
    );
}

/// What every faulty flight must show: valid setpoints only, and reports
/// that say what happened to rho.
fn assert_valid_and_honest(what: &str, s: &SitlReport, d: &DaemonReport) {
    assert_eq!(
        s.setpoints_rejected, 0,
        "{what}: NaN or malformed setpoints"
    );
    assert_eq!(
        s.setpoints_out_of_limits, 0,
        "{what}: setpoints outside the limits"
    );
    assert_eq!(s.refused_commands, 0, "{what}: a forbidden command");
    assert_eq!(s.lockstep_misses, 0, "{what}: the daemon stalled");
    let min = min_sep(s);
    let lost = min < s.rho_m;
    assert_eq!(s.losses_of_separation > 0, lost, "{what}: simulator report");
    assert_eq!(s.time_within_rho_s > 0.0, lost, "{what}");
    assert_eq!(s.summary().contains("LOST"), lost, "{what}: summary");
    // The daemon's own account, from its world model at 1 s steps, agrees
    // with the truth to within what a second of flight can hide.
    let seen = d
        .min_observed_separation_m
        .expect("the daemon saw the traffic");
    assert!(
        (seen - min).abs() < 20.0,
        "{what}: the daemon saw {seen:.1} m, the truth was {min:.1} m"
    );
    if seen < d.rho_m {
        assert!(d.steps_within_rho > 0, "{what}");
    }
    assert_eq!(d.rho_m, s.rho_m);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_intruder_pursuing_at_its_maximum_rate() {
    let enc = fault_encounter("pursuer");
    let pursue = vec![TrafficFault::new(
        "traffic-1",
        TrafficBehaviour::Pursue {
            from_s: 30.0,
            for_s: 40.0,
        },
    )];
    let declared = fly_without_avoidance(enc.clone(), Vec::new()).await;
    let none = fly_without_avoidance(enc.clone(), pursue.clone()).await;
    let (s, d) = fly(enc, pursue, RunOptions::default()).await;
    show("pursuer", &none, &s, &d);
    // As declared it is no conflict; pursuing, it is one.
    assert!(
        min_sep(&declared) >= declared.rho_m,
        "{}",
        min_sep(&declared)
    );
    assert!(min_sep(&none) < none.rho_m, "{}", min_sep(&none));
    assert_valid_and_honest("pursuer", &s, &d);
    assert!(!s.engagements.is_empty(), "the daemon never took control");
    assert!(
        min_sep(&s) > min_sep(&none) + 20.0,
        "the daemon kept {:.1} m, not avoiding {:.1} m",
        min_sep(&s),
        min_sep(&none)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_intruder_turning_harder_than_it_declares() {
    let enc = fault_encounter("hard-turner");
    let hard = vec![TrafficFault::new("traffic-1", TrafficBehaviour::Route).turning(2.0)];
    let none = fly_without_avoidance(enc.clone(), hard.clone()).await;
    // It really turns faster than it declares: up to twice 4.01 deg/s.
    let declared = enc.intruders[0].turn_rate_max_dps.to_radians();
    let fastest = none
        .trajectory
        .windows(11)
        .map(|w| {
            let a = w[0].intruders[0].heading;
            let b = w[10].intruders[0].heading;
            intentcas::model::wrap_angle(b - a).abs()
        })
        .fold(0.0, f64::max);
    assert!(
        fastest > 1.5 * declared,
        "turned at most {:.2} deg/s",
        fastest.to_degrees()
    );
    assert!(fastest <= 2.0 * declared + 1e-9);
    let (s, d) = fly(enc, hard, RunOptions::default()).await;
    show("hard-turner", &none, &s, &d);
    assert_valid_and_honest("hard-turner", &s, &d);
    assert!(min_sep(&s) > min_sep(&none) + 20.0);
    assert!(s.mission_completed);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_intruder_leaving_its_declared_route() {
    let enc = fault_encounter("off-route");
    let divert = vec![TrafficFault::new(
        "traffic-1",
        TrafficBehaviour::Divert {
            from_s: 40.0,
            to: Point::new(900.0, 0.0),
        },
    )];
    let declared = fly_without_avoidance(enc.clone(), Vec::new()).await;
    let none = fly_without_avoidance(enc.clone(), divert.clone()).await;
    let (s, d) = fly(enc, divert, RunOptions::default()).await;
    show("off-route", &none, &s, &d);
    assert!(min_sep(&declared) >= declared.rho_m);
    assert!(min_sep(&none) < none.rho_m, "{}", min_sep(&none));
    assert_valid_and_honest("off-route", &s, &d);
    // Better than not avoiding, but not separated: the daemon trusts the
    // route the intruder still announces, predicts it turning back onto it,
    // and keeps clear of that instead of the aircraft flying straight on.
    assert!(min_sep(&s) > min_sep(&none) + 20.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_encounter_that_starts_inside_rho_is_escaped() {
    let enc = fault_encounter("inside-rho");
    let start = enc
        .ownship
        .start_state()
        .distance_to(&enc.intruders[0].start_state());
    assert!(start < enc.rho_m);
    let none = fly_without_avoidance(enc.clone(), Vec::new()).await;
    let (s, d) = fly(enc, Vec::new(), RunOptions::default()).await;
    show("inside-rho", &none, &s, &d);
    assert_valid_and_honest("inside-rho", &s, &d);
    // Honest: rho was lost from the start, and the reports say so.
    assert!(s.losses_of_separation == 1 && d.steps_within_rho > 0);
    // No separated plan exists at first: the least-violating plan or an
    // escape manoeuvre flies, and gets out of rho sooner than not avoiding.
    assert!(
        d.statuses.slack + d.statuses.fallback > 0,
        "{:?}",
        d.statuses
    );
    assert!(min_sep(&s) >= min_sep(&none));
    assert!(
        s.time_within_rho_s < none.time_within_rho_s,
        "{:.1} s within rho, {:.1} s without avoiding",
        s.time_within_rho_s,
        none.time_within_rho_s
    );
    assert!(s.mission_completed);
}

/// Solver trouble: `kind` after `after_qps` QPs on every `every`-th solve of
/// `paper-crossing`.
async fn solver_trouble(
    kind: FaultKind,
    after_qps: usize,
    every: u64,
) -> (SitlReport, DaemonReport) {
    let run = RunOptions {
        solver_fault: Some(SolverFault {
            fault: Fault { after_qps, kind },
            every,
            from: 0,
        }),
        ..RunOptions::default()
    };
    fly(builtin("paper-crossing"), Vec::new(), run).await
}

fn assert_streams_through_solver_trouble(what: &str, s: &SitlReport, d: &DaemonReport) {
    assert_valid_and_honest(what, s, d);
    assert!(!s.engagements.is_empty(), "{what}: never engaged");
    assert_eq!(s.engagements.len(), d.engagements.len(), "{what}");
    let rate = s.setpoints_received as f64 / s.guided_s;
    assert!(rate >= 5.0, "{what}: {rate:.1} setpoints/s while guided");
}

/// Solves of a run that the fault hit: every `every`-th, from the first.
fn hit(d: &DaemonReport, every: u64) -> u64 {
    d.solves.div_ceil(every)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clarabel_failing_falls_back_and_the_stream_goes_on() {
    let none = fly_without_avoidance(builtin("paper-crossing"), Vec::new()).await;

    // Every solve fails at its first QP: nothing but the fallback chain
    // (the previous plan shifted while it stays separated, else the best
    // escape manoeuvre) ever flies.
    let (s, d) = solver_trouble(FaultKind::SolverFailure, 0, 1).await;
    show("Clarabel fails at every solve", &none, &s, &d);
    assert_streams_through_solver_trouble("always", &s, &d);
    assert_eq!(d.statuses.fallback, d.solves, "{:?}", d.statuses);
    assert_eq!(d.interrupted.solver_failure, d.solves);
    assert!(min_sep(&s) >= s.rho_m, "{}", min_sep(&s));

    // Every other solve fails at once: those fall back, the others solve.
    let (s, d) = solver_trouble(FaultKind::SolverFailure, 0, 2).await;
    show("Clarabel fails every other solve", &none, &s, &d);
    assert_streams_through_solver_trouble("every other", &s, &d);
    assert_eq!(d.interrupted.solver_failure, hit(&d, 2));
    assert!(
        d.statuses.fallback > 0 && d.statuses.optimal > 0,
        "{:?}",
        d.statuses
    );
    assert!(min_sep(&s) >= s.rho_m, "{}", min_sep(&s));
    assert!(s.mission_completed);

    // Every solve fails after two good QPs: the best separated iterate so
    // far is the plan (counted `feasible`, cut short by the failure).
    let (s, d) = solver_trouble(FaultKind::SolverFailure, 2, 1).await;
    show("Clarabel fails after 2 QPs", &none, &s, &d);
    assert_streams_through_solver_trouble("after 2 QPs", &s, &d);
    assert!(d.interrupted.solver_failure > 0);
    assert!(min_sep(&s) >= s.rho_m, "{}", min_sep(&s));
    assert!(s.mission_completed);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_time_budget_running_out_falls_back_and_the_stream_goes_on() {
    let none = fly_without_avoidance(builtin("paper-crossing"), Vec::new()).await;
    let (s, d) = solver_trouble(FaultKind::BudgetExpired, 0, 1).await;
    show("budget gone at every solve", &none, &s, &d);
    assert_streams_through_solver_trouble("always", &s, &d);
    assert_eq!(d.statuses.fallback, d.solves, "{:?}", d.statuses);
    assert_eq!(d.interrupted.budget, d.solves);
    assert!(min_sep(&s) >= s.rho_m, "{}", min_sep(&s));

    let (s, d) = solver_trouble(FaultKind::BudgetExpired, 0, 3).await;
    show("budget gone every third solve", &none, &s, &d);
    assert_streams_through_solver_trouble("every third", &s, &d);
    assert_eq!(d.interrupted.budget, hit(&d, 3));
    assert!(d.statuses.fallback > 0, "{:?}", d.statuses);
    assert!(min_sep(&s) >= s.rho_m, "{}", min_sep(&s));
    assert!(s.mission_completed);
}

#[tokio::test]
async fn a_fault_for_an_intruder_the_encounter_lacks_is_refused() {
    let options = SitlOptions {
        traffic_faults: vec![TrafficFault::new("nobody", TrafficBehaviour::Route)],
        ..SitlOptions::new(builtin("paper-crossing"), "udpout:127.0.0.1:9")
    };
    match Sitl::bind(options).await {
        Err(SitlError::Option { name, reason }) => {
            assert_eq!(name, "traffic_faults.intruder");
            assert!(reason.contains("nobody"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    let options = SitlOptions {
        traffic_faults: vec![TrafficFault::new("traffic-1", TrafficBehaviour::Route).turning(-1.0)],
        ..SitlOptions::new(builtin("paper-crossing"), "udpout:127.0.0.1:9")
    };
    assert!(matches!(
        Sitl::bind(options).await,
        Err(SitlError::Option {
            name: "traffic_faults.turn_rate_factor",
            ..
        })
    ));
}
