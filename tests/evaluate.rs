//! Evaluation: metrics, determinism, sharding and merging.

use intentcas::config::{Config, ControllerConfig, Variant};
use intentcas::evaluate::{self, EvaluateOptions, Evaluation};
use std::path::PathBuf;

fn files() -> Vec<PathBuf> {
    evaluate::encounter_files(concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios")).unwrap()
}

/// The daemon flown by ArduCopter through the paper's traffic in calm air.
fn options(variants: &[Variant]) -> EvaluateOptions {
    EvaluateOptions {
        variants: variants.to_vec(),
        jobs: 2,
        shard: None,
        config: Config::default(),
        autopilot: intentcas::config::Autopilot::ArdupilotCopter,
        traffic_model: intentcas::sitl::TrafficModel::Paper,
        wind: intentcas::sitl::wind::WindSpec::CALM,
    }
}

fn run(variants: &[Variant], shard: Option<(usize, usize)>) -> Evaluation {
    let opts = EvaluateOptions {
        shard,
        // The runs are compared result for result; a solve that runs into
        // its wall-clock budget on a loaded machine in one run and not in
        // another would tell them apart. No solve here comes near a minute.
        config: Config {
            controller: ControllerConfig {
                solve_budget_ms: 60_000,
                ..ControllerConfig::default()
            },
            ..Config::default()
        },
        ..options(variants)
    };
    evaluate::evaluate(&files(), &opts, &indicatif::ProgressBar::hidden()).unwrap()
}

/// Everything but the wall-time measurements.
fn deterministic(e: &Evaluation) -> String {
    let mut e = e.clone();
    e.elapsed_s = 0.0;
    e.encounters_per_s = 0.0;
    e.shard = None;
    for r in &mut e.rows {
        r.solve_ms.iter_mut().for_each(|t| *t = 0.0);
    }
    for m in e.variants.values_mut() {
        m.solve_ms = Default::default();
    }
    serde_json::to_string(&e).unwrap()
}

#[test]
fn shards_merge_into_the_single_run() {
    let variants = [Variant::None, Variant::Perpendicular, Variant::Classic];
    let whole = run(&variants, None);
    let parts: Vec<Evaluation> = (1..=3).map(|k| run(&variants, Some((k, 3)))).collect();
    assert_eq!(
        parts.iter().map(|p| p.rows.len()).sum::<usize>(),
        whole.rows.len()
    );
    let merged = evaluate::merge(parts.clone()).unwrap();
    assert_eq!(deterministic(&merged), deterministic(&whole));
    // A shard merged twice is refused.
    assert!(evaluate::merge(vec![parts[0].clone(), parts[0].clone()]).is_err());
    // Same result again: deterministic per encounter.
    assert_eq!(deterministic(&run(&variants, None)), deterministic(&whole));
}

#[test]
fn metrics_say_what_the_runs_did() {
    let e = run(&[Variant::None, Variant::Tree], None);
    let none = &e.variants[&Variant::None];
    let tree = &e.variants[&Variant::Tree];
    assert_eq!(none.encounters, files().len());
    // The built-in encounters are conflicts except intent-matters.
    assert!(none.los >= files().len() - 1, "none LoS {}", none.los);
    assert_eq!(none.alert_rate, 0.0);
    assert_eq!(tree.los, 0, "tree lost separation");
    assert!(tree.alert_rate > 0.9);
    assert_eq!(tree.risk_ratio, Some(tree.nmac_rate / none.nmac_rate));
    // Path overhead is measured against the nominal mission (Dubins legs at
    // top speed): none flies it through the simulator's autopilot, whose
    // lagging response cuts or widens a turn by a few metres, not more.
    let none_overhead = none.path_overhead_mean.unwrap();
    assert!(none_overhead.abs() < 0.02, "none overhead {none_overhead}");
    assert_eq!(none.guided_s_mean, 0.0);
    assert!(tree.guided_s_mean > 0.0 && tree.hand_backs > 0);
    assert!(tree.path_overhead_mean.unwrap() > 0.0);
}

#[test]
fn tree_keeps_rho_where_a_looping_prediction_lost_it() {
    // The seven encounters of the README's within-model set (seed 1) in which
    // `tree` lost separation while the prediction sent an intruder drifted
    // beside its waypoint round a loop (97-144 m at rho 150). Flown in the
    // paper's own loop (`sim`), where the prediction's fault was found and
    // is isolated: ideal own aircraft, true intruder states, the seeds
    // `evaluate` gives those files. Through the daemon and a real-response
    // autopilot several of them lose separation for other reasons (the
    // controller's traps, issue 12): those figures are the evaluation's.
    use intentcas::sim::{self, SimOptions};
    let d = intentcas::generate::Distributions::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/evaluation/within-model.toml"
    ))
    .unwrap();
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("evaluate-looping-prediction");
    std::fs::create_dir_all(&dir).unwrap();
    let files: Vec<PathBuf> = [150, 163, 246, 368, 443, 450, 836]
        .into_iter()
        .map(|i| {
            let mut e = intentcas::generate::generate(&d, 1, i).unwrap().encounter;
            e.rho_m = 150.0;
            let path = dir.join(intentcas::generate::file_name(i));
            e.save(&path).unwrap();
            path
        })
        .collect();
    assert_eq!(files.len(), 7);
    for f in &files {
        let name = f.file_name().unwrap().to_str().unwrap();
        let enc = intentcas::encounter::Encounter::load(f).unwrap();
        assert_eq!(enc.rho_m, 150.0);
        let opts = SimOptions {
            variant: Variant::Tree,
            seed: evaluate::seed_of(name),
            ..SimOptions::default()
        };
        let r = sim::run(&enc, &ControllerConfig::default(), &opts).unwrap();
        assert!(
            r.min_separation_m >= enc.rho_m,
            "{name} {:.1} m",
            r.min_separation_m
        );
    }
}
