//! The command-line contract: JSON on stdout and nothing else, one-line
//! errors with a non-zero exit.

use serde_json::Value;
use std::process::{Command, Output};

fn intentcas(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_intentcas"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout.clone()).expect("utf-8");
    assert_eq!(
        text.trim().lines().count(),
        1,
        "one JSON object on one line: {text}"
    );
    serde_json::from_str(text.trim()).expect("valid JSON")
}

fn fails_with_one_line(args: &[&str], needle: &str) {
    let out = intentcas(args);
    assert!(!out.status.success(), "{args:?} should fail");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        err.trim().lines().count(),
        1,
        "one line on stderr for {args:?}: {err}"
    );
    assert!(
        err.contains(needle),
        "{args:?}: '{err}' should mention '{needle}'"
    );
    assert!(out.stdout.is_empty(), "nothing on stdout on error");
}

#[test]
fn dubins_json_pose_to_pose() {
    let v = json(&intentcas(&[
        "dubins",
        "--from",
        "0,0,0",
        "--to",
        "0,-400,180",
        "--radius",
        "100",
        "--json",
    ]));
    let word = v["word"].as_str().unwrap();
    // Heading north, target west facing south: a left (counter-clockwise) turn first.
    assert!(word.starts_with('L'), "{word}");
    let segs = v["segments"].as_array().unwrap();
    let total: f64 = segs.iter().map(|s| s["length_m"].as_f64().unwrap()).sum();
    assert!((total - v["length_m"].as_f64().unwrap()).abs() < 1e-9);
    assert!(v.get("turn_rates_radps").is_none());
}

#[test]
fn dubins_json_with_schedule_and_point_target() {
    let v = json(&intentcas(&[
        "dubins",
        "--from",
        "0,0,0",
        "--to",
        "500,300",
        "--radius",
        "143",
        "--speed",
        "10",
        "--sample-time",
        "1",
        "--json",
    ]));
    let rates = v["turn_rates_radps"].as_array().unwrap();
    assert!(!rates.is_empty());
    // Point east of the track: a right turn, +v/r = 0.07 rad/s.
    let first = rates[0].as_f64().unwrap();
    assert!((first - 10.0 / 143.0).abs() < 1e-9, "{first}");
    assert_eq!(
        v["segments"].as_array().unwrap().len(),
        2,
        "a point target is CS or CC"
    );
}

#[test]
fn dubins_bad_arguments() {
    fails_with_one_line(
        &[
            "dubins", "--from", "0,0,0", "--to", "1,1,0", "--radius", "0",
        ],
        "radius",
    );
    fails_with_one_line(
        &[
            "dubins", "--from", "0,0,0", "--to", "1,1,0", "--radius", "-5",
        ],
        "radius",
    );
    fails_with_one_line(
        &["dubins", "--from", "0,0", "--to", "1,1,0", "--radius", "5"],
        "--from",
    );
    fails_with_one_line(
        &[
            "dubins", "--from", "0,NaN,0", "--to", "1,1,0", "--radius", "5",
        ],
        "--from",
    );
    fails_with_one_line(
        &[
            "dubins", "--from", "0,0,0", "--to", "1,x,0", "--radius", "5",
        ],
        "--to",
    );
    fails_with_one_line(
        &[
            "dubins", "--from", "0,0,0", "--to", "1,1,0", "--radius", "5", "--speed", "inf",
        ],
        "--speed",
    );
}

#[test]
fn simulate_json_contract() {
    let v = json(&intentcas(&[
        "simulate",
        "paper-crossing",
        "--variant",
        "classic",
        "--json",
    ]));
    assert_eq!(v["scenario"], "paper-crossing");
    assert_eq!(v["variant"], "classic");
    assert_eq!(v["rho_m"], 150.0);
    let run = &v["runs"][0];
    for key in [
        "seed",
        "min_separation_m",
        "reached_target",
        "time_to_target_s",
        "path_length_m",
        "fallbacks",
        "slack_steps",
    ] {
        assert!(run.get(key).is_some(), "runs[0].{key} missing");
    }
    for key in ["p50", "p99", "max"] {
        assert!(run["solve_ms"][key].as_f64().unwrap() > 0.0);
    }
    // What the daemon did: it engaged once and handed back.
    let engagements = run["engagements"].as_array().expect("engagements");
    assert_eq!(engagements.len(), 1, "{engagements:?}");
    let (start, end) = (
        engagements[0]["start_s"].as_f64().unwrap(),
        engagements[0]["end_s"].as_f64().unwrap(),
    );
    assert!(start > 0.0 && end > start, "{engagements:?}");
    let guided = run["guided_s"].as_f64().unwrap();
    assert!((guided - (end - start)).abs() < 1e-6, "guided {guided} s");
    assert_eq!(run["hand_backs"], 1);
    assert_eq!(run["failsafes"], 0);
    assert!(v["summary"].is_object());
}

#[test]
fn simulate_always_on_flies_the_papers_controller() {
    let v = json(&intentcas(&[
        "simulate",
        "paper-crossing",
        "--policy",
        "always-on",
        "--json",
    ]));
    let run = &v["runs"][0];
    let engagements = run["engagements"].as_array().expect("engagements");
    assert_eq!(engagements.len(), 1, "{engagements:?}");
    assert!(
        engagements[0]["start_s"].as_f64().unwrap() < 2.0,
        "always on engages at the first step: {engagements:?}"
    );
    // ... and holds control to the mission's end, where the on-conflict
    // daemon hands back at 71 s.
    assert!(
        engagements[0]["end_s"].as_f64().unwrap() > 100.0,
        "{engagements:?}"
    );
    assert!(run["min_separation_m"].as_f64().unwrap() >= 150.0);
}

#[test]
fn simulate_writes_plots_and_csv() {
    let dir = std::env::temp_dir().join(format!("intentcas-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = intentcas(&["simulate", "head-on", "--out", dir.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "trajectories.svg",
        "separation.svg",
        "inputs.svg",
        "summary.json",
        "steps-seed1.csv",
    ] {
        let p = dir.join(f);
        assert!(p.exists(), "{f} missing");
        assert!(std::fs::metadata(&p).unwrap().len() > 100, "{f} empty");
    }
    let csv = std::fs::read_to_string(dir.join("steps-seed1.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    assert!(header.contains("traffic-1_separation_m") && header.contains("solve_status"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn simulate_bad_input() {
    fails_with_one_line(
        &["simulate", "paper-crossing", "--variant", "fast"],
        "variant",
    );
    fails_with_one_line(&["simulate", "no-such-encounter"], "no-such-encounter");
    let dir = std::env::temp_dir().join(format!("intentcas-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "name = \"x\"\nduration_s = -1.0\n[ownship]\nstart = { x = 0.0, y = 0.0, heading_deg = 0.0 }\nspeed_mps = [6.0, 9.0]\nturn_rate_max_dps = 5.0\nmission = [ { x = 100.0, y = 0.0 } ]\n").unwrap();
    fails_with_one_line(&["simulate", bad.to_str().unwrap()], "duration_s");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn solve_a_problem_file() {
    let dir = std::env::temp_dir().join(format!("intentcas-solve-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("problem.json");
    std::fs::write(
        &p,
        r#"{"own": {"x": 0, "y": 0, "heading_deg": 0}, "target": {"x": 900, "y": 0},
            "intruders": [{"state": {"x": 600, "y": 30, "heading_deg": 180}, "speed_mps": 10,
                           "turn_rate_max_dps": 4.0107, "intent": {"route": [{"x": -300, "y": 30}]}}]}"#,
    )
    .unwrap();
    let v = json(&intentcas(&["solve", p.to_str().unwrap(), "--scenarios"]));
    assert_eq!(v["plan"]["inputs"].as_array().unwrap().len(), 30);
    assert_eq!(v["plan"]["states"].as_array().unwrap().len(), 31);
    assert!(v["report"]["min_separation_m"].as_f64().unwrap() >= 150.0);
    assert_eq!(v["scenarios"][0].as_array().unwrap().len(), 27);
    std::fs::write(
        &p,
        r#"{"own": {"x": 0, "y": 0, "heading_deg": 0}, "target": {"x": 1, "y": 0}, "bogus": 1}"#,
    )
    .unwrap();
    fails_with_one_line(&["solve", p.to_str().unwrap()], "bogus");
    std::fs::write(&p, r#"{"own": {"x": 0, "y": 0, "heading_deg": 0}, "target": {"x": 1, "y": 0}, "controller": {"horizon": 2, "robust_horizon": 3}}"#).unwrap();
    fails_with_one_line(&["solve", p.to_str().unwrap()], "horizon");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn figures_are_written() {
    let dir = std::env::temp_dir().join(format!("intentcas-fig-{}", std::process::id()));
    let out = intentcas(&["figures", "--out", dir.to_str().unwrap(), "--runs", "2"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "fig-a-trajectories.svg",
        "fig-b-distance.svg",
        "fig-c-scenarios.svg",
        "fig-d-intent.svg",
        "fig-e-montecarlo.svg",
        "fig-f-montecarlo-distance.svg",
        "fig-g-inputs.svg",
    ] {
        let text = std::fs::read_to_string(dir.join(f)).unwrap_or_default();
        assert!(text.contains("<svg"), "{f} is not an SVG");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
