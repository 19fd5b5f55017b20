//! How the simulated traffic flies its declared routes, run through the
//! simulator: the paper's open-loop model drifts off its route with the
//! disturbance and the wind; the autopilot model's path following holds it.
//!
//! Cross-track is the distance from the intruder's true position (the
//! simulator's trajectory) to its nominal path: the Dubins schedule through
//! its route from its start, rolled through the paper's dynamics, which is
//! also what the daemon predicts for it. No daemon runs: the own aircraft
//! flies its mission far away, and the traffic does not react to it.

use intentcas::config::ControllerConfig;
use intentcas::encounter::Encounter;
use intentcas::model::{State, rollout_turn_rates, wrap_angle};
use intentcas::prediction::{Intent, predict_turn_rates};
use intentcas::sitl::wind::WindSpec;
use intentcas::sitl::{
    SitlOptions, SitlReport, TrafficBehaviour, TrafficFault, TrafficModel, run_sitl,
};

/// Three intruders on long routes (one straight, one with a gentle turn,
/// one straight ahead with no route), the own aircraft 20 km away.
const ROUTES: &str = r#"
name = "traffic-model"
duration_s = 300.0
[ownship]
start = { x = -20000.0, y = -20000.0, heading_deg = 0.0 }
mission = [ { x = 20000.0, y = -20000.0 } ]
[[intruder]]
id = "straight"
start = { x = 0.0, y = 0.0, heading_deg = 0.0 }
speed_mps = 15.0
route = [ { x = 5000.0, y = 0.0 } ]
intent = "route"
disturbance_dps = 1.0
[[intruder]]
id = "gentle"
start = { x = 0.0, y = 1000.0, heading_deg = 90.0 }
speed_mps = 12.0
turn_rate_max_dps = 6.0
route = [ { x = 0.0, y = 2200.0 }, { x = 1500.0, y = 4800.0 } ]
intent = "next"
disturbance_dps = 1.0
[[intruder]]
id = "0xC0FFEE"
start = { x = 2000.0, y = -1000.0, heading_deg = 200.0 }
intent = "none"
disturbance_dps = 0.5
"#;

async fn run(encounter: Encounter, model: TrafficModel, wind: WindSpec, seed: u64) -> SitlReport {
    run_with(encounter, model, wind, seed, Vec::new()).await
}

async fn run_with(
    encounter: Encounter,
    model: TrafficModel,
    wind: WindSpec,
    seed: u64,
    faults: Vec<TrafficFault>,
) -> SitlReport {
    let options = SitlOptions {
        speedup: None,
        seed,
        mission_tail: None,
        traffic_model: model,
        wind,
        traffic_faults: faults,
        ..SitlOptions::new(encounter, "udpout:127.0.0.1:9")
    };
    run_sitl(options, std::future::pending::<()>())
        .await
        .expect("the simulator ran")
}

/// Intruder `i`'s nominal path, as the daemon would predict it from its start.
fn nominal(e: &Encounter, i: usize) -> Vec<State> {
    let dt = e
        .controller_config(&ControllerConfig::default())
        .unwrap()
        .sample_time_s;
    let steps = (e.duration_s / dt).ceil() as usize;
    let spec = &e.intruders[i];
    let rates = predict_turn_rates(
        spec.start_state(),
        spec.speed_mps,
        spec.limits().turn_rate_max,
        &Intent::Route(spec.route_targets()),
        dt,
        steps,
    )
    .unwrap();
    let mut path = Vec::new();
    rollout_turn_rates(spec.start_state(), spec.speed_mps, &rates, dt, &mut path);
    path
}

/// Distance from `p` to the polyline `path` (straight on beyond its end).
fn off_path(path: &[State], p: &State) -> f64 {
    let p = p.position();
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

/// Each intruder's (largest, root-mean-square) cross-track error, m.
fn cross_track(e: &Encounter, r: &SitlReport) -> Vec<(f64, f64)> {
    (0..e.intruders.len())
        .map(|i| {
            let path = nominal(e, i);
            let errors: Vec<f64> = r
                .trajectory
                .iter()
                .filter_map(|s| {
                    let k = s.intruder_serials.iter().position(|&n| n == i)?;
                    Some(off_path(&path, &s.intruders[k]))
                })
                .collect();
            assert!(errors.len() > 2_000, "{} samples", errors.len());
            let max = errors.iter().copied().fold(0.0, f64::max);
            let rms = (errors.iter().map(|x| x * x).sum::<f64>() / errors.len() as f64).sqrt();
            (max, rms)
        })
        .collect()
}

fn show(what: &str, e: &Encounter, figures: &[(f64, f64)]) {
    for (spec, (max, rms)) in e.intruders.iter().zip(figures) {
        eprintln!("{what:<28} {:<9} max {max:8.2} m  rms {rms:8.2} m", spec.id);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn autopilot_traffic_holds_its_routes_in_wind_where_the_paper_model_drifts() {
    let e = Encounter::from_toml_str(ROUTES, "traffic-model").unwrap();
    let wind: WindSpec = "5@250+1".parse().unwrap();
    let seed = 3;
    let mut figures = Vec::new();
    for (model, w, what) in [
        (TrafficModel::Paper, WindSpec::CALM, "paper, calm"),
        (TrafficModel::Autopilot, WindSpec::CALM, "autopilot, calm"),
        (TrafficModel::Paper, wind, "paper, 5 m/s gusting 1"),
        (TrafficModel::Autopilot, wind, "autopilot, 5 m/s gusting 1"),
    ] {
        let f = cross_track(&e, &run(e.clone(), model, w, seed).await);
        show(what, &e, &f);
        figures.push(f);
    }
    let [paper_calm, ap_calm, paper_wind, ap_wind] = &figures[..] else {
        unreachable!()
    };
    for i in 0..e.intruders.len() {
        let id = &e.intruders[i].id;
        // Within a few metres, wind or not; the one turn (at its limit,
        // 6 deg/s) is where the wind pushes it furthest.
        let bound = if id == "gentle" { 25.0 } else { 6.0 };
        for (what, (max, rms)) in [("calm", ap_calm[i]), ("wind", ap_wind[i])] {
            assert!(max < bound, "{id} {what}: {max} m");
            assert!(rms < 3.0, "{id} {what}: rms {rms} m");
        }
        // The same seed, open loop: the disturbance alone takes it further,
        // and the wind takes it the wind's way, uncorrected.
        assert!(paper_calm[i].0 > 2.0 * ap_calm[i].0, "{id}: {paper_calm:?}");
        assert!(paper_wind[i].0 > 500.0, "{id}: {paper_wind:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn faults_still_fly_under_path_following_in_wind() {
    let path = |name: &str| {
        format!(
            "{}/config/scenarios/faults/{name}.toml",
            env!("CARGO_MANIFEST_DIR")
        )
    };
    // From behind the own aircraft (which flies north), so that a collision
    // course exists for the slower pursuer: a head wind on the own
    // aircraft's track would let it outrun the intruder through the air.
    let wind: WindSpec = "4@180".parse().unwrap();
    let model = TrafficModel::Autopilot;

    // A pursuer closes to within rho of an own aircraft it would have
    // missed: on a collision course reckoned in the air mass.
    let pursuer = Encounter::load(path("pursuer")).unwrap();
    let pursue = vec![TrafficFault::new(
        "traffic-1",
        TrafficBehaviour::Pursue {
            from_s: 30.0,
            for_s: 40.0,
        },
    )];
    let declared = run(pursuer.clone(), model, wind, 1).await;
    let pursued = run_with(pursuer, model, wind, 1, pursue).await;
    let (d, p) = (
        declared.min_separation_m.unwrap(),
        pursued.min_separation_m.unwrap(),
    );
    eprintln!(
        "pursuer: declared {d:.1} m, pursuing {p:.1} m (rho {})",
        pursued.rho_m
    );
    assert!(d >= declared.rho_m, "{d}");
    assert!(p < pursued.rho_m, "{p}");

    // A diverter leaves its route for its point and passes over it.
    let off_route = Encounter::load(path("off-route")).unwrap();
    let to = intentcas::model::Point::new(900.0, 0.0);
    let divert = vec![TrafficFault::new(
        "traffic-1",
        TrafficBehaviour::Divert { from_s: 40.0, to },
    )];
    let r = run_with(off_route, model, wind, 1, divert).await;
    let closest = r
        .trajectory
        .iter()
        .filter_map(|s| s.intruders.first())
        .map(|s| (s.position() - to).norm())
        .fold(f64::INFINITY, f64::min);
    eprintln!("diverter: passed {closest:.1} m from its point");
    assert!(closest < 15.0, "{closest} m");

    // One that turns twice as hard as it declares does so, and no harder.
    let hard_turner = Encounter::load(path("hard-turner")).unwrap();
    let declared_rate = hard_turner.intruders[0].turn_rate_max_dps.to_radians();
    let hard = vec![TrafficFault::new("traffic-1", TrafficBehaviour::Route).turning(2.0)];
    let r = run_with(hard_turner, model, wind, 1, hard).await;
    let rates: Vec<f64> = r
        .trajectory
        .windows(2)
        .map(|w| {
            let dt = w[1].t_s - w[0].t_s;
            wrap_angle(w[1].intruders[0].heading - w[0].intruders[0].heading).abs() / dt
        })
        .collect();
    let fastest = rates.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "hard-turner: up to {:.2} deg/s (declared {:.2})",
        fastest.to_degrees(),
        declared_rate.to_degrees()
    );
    assert!(fastest > 1.5 * declared_rate);
    assert!(fastest <= 2.0 * declared_rate + 1e-9);
}
