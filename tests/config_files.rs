//! The files in `config/` and `config/scenarios/` load, carry the values they
//! say, and bad files are refused with one line naming the key.

use intentcas::config::{Config, ControllerConfig, Variant};
use intentcas::encounter::{Encounter, IntentKind};
use std::path::{Path, PathBuf};

#[path = "support/shared.rs"]
mod shared;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn toml_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    files
}

fn scenario(name: &str) -> Encounter {
    Encounter::load(root().join("config/scenarios").join(name)).unwrap()
}

#[test]
fn every_config_file_loads() {
    let files = toml_files(&root().join("config"));
    assert!(!files.is_empty());
    for file in files {
        Config::load(&file).unwrap_or_else(|e| panic!("{e}"));
    }
}

#[test]
fn shipped_config_is_exactly_the_defaults() {
    let config = Config::load(root().join("config/intentcas.toml")).unwrap();
    assert_eq!(config, Config::default());
}

#[test]
fn every_scenario_loads_with_its_controller() {
    let files = toml_files(&root().join("config/scenarios"));
    assert!(files.len() >= 5, "{files:?}");
    for file in files {
        let e = Encounter::load(&file).unwrap_or_else(|e| panic!("{e}"));
        let c = e
            .controller_config(&ControllerConfig::default())
            .unwrap_or_else(|err| panic!("{}: {err}", file.display()));
        // Every public encounter pins the paper's controller (shared README).
        assert_eq!(c.sample_time_s, 1.0);
        assert_eq!((c.horizon, c.robust_horizon, c.branches), (30, 3, 3));
        assert_eq!(c.q_diag, [1e-3, 1e-3, 0.0]);
        assert_eq!(c.qf_diag, [1e-2, 1e-2, 0.0]);
        assert_eq!((c.r, c.rho_m), (100.0, 150.0));
        let own = e.ownship.limits();
        assert_eq!((own.speed_min, own.speed_max), (6.0, 9.0));
        assert!((own.turn_rate_max - 0.1).abs() < 1e-4);
        for i in &e.intruders {
            assert!((i.limits().turn_rate_max - 0.07).abs() < 1e-4, "{}", i.id);
            assert!((i.disturbance() - 0.5_f64.to_radians()).abs() < 1e-12);
        }
    }
}

#[test]
fn scenarios_are_unchanged_copies_of_the_public_encounters() {
    let Some(shared) = shared::path("encounters") else {
        return;
    };
    for file in toml_files(&shared) {
        let name = file.file_name().unwrap();
        let copy = root().join("config/scenarios").join(name);
        let original = std::fs::read(&file).unwrap();
        let ours = std::fs::read(&copy).unwrap_or_else(|e| panic!("{}: {e}", copy.display()));
        assert!(
            original == ours,
            "{} differs from {}",
            copy.display(),
            file.display()
        );
    }
}

#[test]
fn paper_crossing_values() {
    let e = scenario("paper-crossing.toml");
    assert_eq!(e.name, "paper-crossing");
    assert_eq!(e.duration_s, 120.0);
    assert_eq!(e.rho_m, 150.0);
    assert_eq!(e.origin, intentcas::encounter::DEFAULT_ORIGIN);
    let s = e.ownship.start_state();
    assert_eq!((s.x, s.y, s.heading), (0.0, 0.0, 0.0));
    // The single waypoint has no heading: the bearing from the start, north.
    let targets = e.ownship.mission_targets();
    assert_eq!(targets.len(), 1);
    assert_eq!((targets[0].x, targets[0].y), (900.0, 0.0));
    assert!(targets[0].heading.abs() < 1e-12);

    assert_eq!(e.intruders.len(), 1);
    let i = &e.intruders[0];
    assert_eq!(i.id, "traffic-1");
    let s = i.start_state();
    assert_eq!((s.x, s.y), (450.0, -350.0));
    assert!(s.heading.abs() < 1e-12);
    let limits = i.limits();
    assert_eq!((limits.speed_min, limits.speed_max), (10.0, 10.0));
    assert!((limits.turn_rate_max - 0.07).abs() < 1e-4);
    assert_eq!(i.intent, IntentKind::Route);
    let route = i.route_targets();
    assert_eq!(route.len(), 1);
    assert_eq!((route[0].x, route[0].y), (-100.0, 450.0));
    assert!((route[0].heading - 135f64.to_radians()).abs() < 1e-12);
    assert!(
        i.icao_address()
            .is_some_and(|a| (1..=0xFF_FFFF).contains(&a))
    );
}

#[test]
fn other_public_encounters_values() {
    let e = scenario("intent-matters.toml");
    let i = &e.intruders[0];
    assert_eq!(i.speed_mps, 20.0);
    assert_eq!(i.route.len(), 2);
    assert_eq!((i.route[1].x, i.route[1].y), (594.3, 1100.0));
    assert_eq!(e.ownship.mission_targets()[0].x, 900.0);

    let e = scenario("head-on.toml");
    let s = e.intruders[0].start_state();
    assert_eq!((s.x, s.y), (1100.0, 45.0));
    assert!((s.heading - std::f64::consts::PI).abs() < 1e-12);
    assert_eq!(e.duration_s, 150.0);

    let e = scenario("overtaking.toml");
    assert_eq!(e.intruders[0].route.len(), 3);
    assert!((e.intruders[0].route_targets()[2].heading - 300f64.to_radians()).abs() < 1e-12);

    let e = scenario("three-intruders.toml");
    let kinds: Vec<_> = e.intruders.iter().map(|i| i.intent).collect();
    assert_eq!(
        kinds,
        [IntentKind::None, IntentKind::Next, IntentKind::Route]
    );
    let ids: Vec<_> = e.intruders.iter().map(|i| i.id.as_str()).collect();
    assert_eq!(ids, ["crossing-right", "head-on", "turning-in"]);
    let mut addresses: Vec<_> = e.intruders.iter().map(|i| i.icao_address()).collect();
    addresses.dedup();
    assert_eq!(addresses.len(), 3);
    let system_ids: Vec<_> = (0..3).map(|k| e.intruder_system_id(k)).collect();
    assert_eq!(system_ids, [Some(101), Some(102), Some(103)]);
}

#[test]
fn scenario_controller_overlays_a_base() {
    let e = scenario("paper-crossing.toml");
    let base = ControllerConfig {
        variant: Variant::NoIntent,
        horizon: 50,
        rho_m: 300.0,
        ..ControllerConfig::default()
    };
    let c = e.controller_config(&base).unwrap();
    // The file pins N and rho; what it leaves out stays the base's.
    assert_eq!(c.horizon, 30);
    assert_eq!(c.rho_m, 150.0);
    assert_eq!(c.variant, Variant::NoIntent);
}

/// The paper's crossing encounter, written here so each bad case below is one
/// edit away from a good file.
const GOOD: &str = r#"name = "bad-cases"
description = "edited below"
duration_s = 120.0
origin = { lat_deg = 49.4432, lon_deg = 7.7689, alt_m = 300.0 }
rho_m = 150.0

[ownship]
start = { x = 0.0, y = 0.0, heading_deg = 0.0 }
speed_mps = [6.0, 9.0]
turn_rate_max_dps = 5.7296
mission = [ { x = 900.0, y = 0.0 } ]

[[intruder]]
id = "traffic-1"
start = { x = 450.0, y = -350.0, heading_deg = 0.0 }
speed_mps = 10.0
turn_rate_max_dps = 4.0107
route = [ { x = -100.0, y = 450.0, heading_deg = 135.0 } ]
intent = "route"
disturbance_dps = 0.5

[controller]
horizon = 30
"#;

const SECOND: &str = r#"
[[intruder]]
id = "traffic-1"
start = { x = 0.0, y = 800.0, heading_deg = 270.0 }
"#;

#[test]
fn bad_encounters_name_the_key_in_one_line() {
    Encounter::from_toml_str(GOOD, "bad.toml").unwrap();
    let cases: &[(&str, &str, &str)] = &[
        ("name = \"bad-cases\"\n", "", "name"),
        ("duration_s = 120.0", "", "duration_s"),
        ("duration_s = 120.0", "duration_s = 0.0", "duration_s"),
        ("duration_s = 120.0", "duration_s = -5", "duration_s"),
        ("duration_s = 120.0", "duration_s = nan", "duration_s"),
        ("duration_s = 120.0", "duration_s = \"long\"", "duration_s"),
        ("rho_m = 150.0", "rho = 150.0", "rho"),
        ("rho_m = 150.0", "rho_m = 0.0", "rho_m"),
        ("lat_deg = 49.4432", "lat_deg = 95.0", "origin"),
        ("alt_m = 300.0", "height_m = 300.0", "origin.height_m"),
        (
            "start = { x = 0.0, y = 0.0, heading_deg = 0.0 }\n",
            "",
            "ownship.start",
        ),
        (
            "x = 0.0, y = 0.0, heading_deg = 0.0",
            "x = 0.0, y = 0.0",
            "ownship.start.heading_deg",
        ),
        (
            "x = 0.0, y = 0.0, heading_deg = 0.0",
            "x = inf, y = 0.0, heading_deg = 0.0",
            "ownship.start.x",
        ),
        (
            "speed_mps = [6.0, 9.0]",
            "speed_mps = [9.0, 6.0]",
            "ownship.speed_mps",
        ),
        (
            "speed_mps = [6.0, 9.0]",
            "speed_mps = 9.0",
            "ownship.speed_mps",
        ),
        (
            "turn_rate_max_dps = 5.7296",
            "turn_rate_max_dps = 0.0",
            "ownship.turn_rate_max_dps",
        ),
        (
            "turn_rate_max_dps = 5.7296",
            "turn_rate_max_dps = -1.0",
            "ownship.turn_rate_max_dps",
        ),
        (
            "mission = [ { x = 900.0, y = 0.0 } ]",
            "mission = []",
            "ownship.mission",
        ),
        (
            "mission = [ { x = 900.0, y = 0.0 } ]\n",
            "",
            "ownship.mission",
        ),
        (
            "{ x = 900.0, y = 0.0 }",
            "{ x = 900.0, y = 0.0, z = 1.0 }",
            "ownship.mission[0].z",
        ),
        (
            "{ x = 900.0, y = 0.0 }",
            "{ x = 900.0, y = nan }",
            "ownship.mission[0].y",
        ),
        (
            "{ x = 900.0, y = 0.0 }",
            "{ x = 0.0, y = 0.0 }",
            "ownship.mission[0].heading_deg",
        ),
        ("id = \"traffic-1\"\n", "", "intruder[0].id"),
        ("id = \"traffic-1\"", "id = \"\"", "intruder[0].id"),
        ("id = \"traffic-1\"", "id = \"traffic 1\"", "intruder[0].id"),
        ("id = \"traffic-1\"", "id = \"0\"", "intruder[0].id"),
        ("id = \"traffic-1\"", "id = \"0x1000000\"", "intruder[0].id"),
        ("id = \"traffic-1\"", "id = 7", "intruder[0].id"),
        (
            "start = { x = 450.0, y = -350.0, heading_deg = 0.0 }\n",
            "",
            "intruder[0].start",
        ),
        (
            "speed_mps = 10.0",
            "speed_mps = [10.0, 12.0]",
            "intruder[0].speed_mps",
        ),
        (
            "speed_mps = 10.0",
            "speed_mps = 0.0",
            "intruder[0].speed_mps",
        ),
        (
            "turn_rate_max_dps = 4.0107",
            "turn_rate_max_dps = 0.0",
            "intruder[0].turn_rate_max_dps",
        ),
        (
            "intent = \"route\"",
            "intent = \"maybe\"",
            "intruder[0].intent",
        ),
        (
            "disturbance_dps = 0.5",
            "disturbance_dps = -0.5",
            "intruder[0].disturbance_dps",
        ),
        (
            "heading_deg = 135.0",
            "heading_deg = nan",
            "intruder[0].route[0].heading_deg",
        ),
        ("route = [", "routes = [", "intruder[0].routes"),
        ("[[intruder]]", "[[intruders]]", "intruders"),
        (
            "[controller]\nhorizon = 30",
            "[controller]\nhorizon = 2",
            "controller.horizon",
        ),
        (
            "[controller]\nhorizon = 30",
            "[controller]\nhorizon = \"30\"",
            "controller.horizon",
        ),
        (
            "[controller]\nhorizon = 30",
            "[controller]\nhorizonn = 30",
            "controller.horizonn",
        ),
        (
            "[controller]\nhorizon = 30",
            "[controller]\nrho_m = 100.0",
            "controller.rho_m",
        ),
        (
            "[controller]\nhorizon = 30",
            "[controller]\nvariant = \"fast\"",
            "controller.variant",
        ),
        (
            "[controller]\nhorizon = 30",
            "[controller]\nbranches = 4",
            "controller.branches",
        ),
    ];
    for &(from, to, key) in cases {
        assert!(GOOD.contains(from), "{from:?}");
        let text = GOOD.replacen(from, to, 1);
        let e = match Encounter::from_toml_str(&text, "bad.toml") {
            Ok(_) => panic!("accepted {from:?} -> {to:?}"),
            Err(e) => e,
        };
        let msg = e.to_string();
        assert_eq!(e.key(), Some(key), "{from:?} -> {to:?}: {msg}");
        assert!(msg.starts_with("bad.toml"), "{msg}");
        assert!(msg.contains(key), "{msg}");
        assert!(!msg.contains('\n'), "{msg:?}");
    }

    // Two intruders with one id.
    let e = Encounter::from_toml_str(&format!("{GOOD}{SECOND}"), "bad.toml").unwrap_err();
    assert_eq!(e.key(), Some("intruder[1].id"), "{e}");
    assert!(e.to_string().contains("repeats intruder[0].id"), "{e}");
    // Two ids, one ICAO address.
    let text = format!("{GOOD}{SECOND}")
        .replacen("id = \"traffic-1\"", "id = \"10\"", 1)
        .replacen("id = \"traffic-1\"", "id = \"0xA\"", 1);
    let e = Encounter::from_toml_str(&text, "bad.toml").unwrap_err();
    assert_eq!(e.key(), Some("intruder[1].id"), "{e}");
    // No intruder at all is fine.
    let none = GOOD.split("[[intruder]]").next().unwrap();
    assert!(
        Encounter::from_toml_str(none, "ok.toml")
            .unwrap()
            .intruders
            .is_empty()
    );
}

#[test]
fn syntax_errors_are_one_line_with_file_line_and_column() {
    let text = GOOD.replacen("speed_mps = [6.0, 9.0]", "speed_mps = [6.0, 9.0", 1);
    let msg = Encounter::from_toml_str(&text, "bad.toml")
        .unwrap_err()
        .to_string();
    assert!(msg.starts_with("bad.toml:10:1: missing comma"), "{msg}");
    assert!(!msg.contains('\n'), "{msg:?}");

    let dir = std::env::temp_dir().join(format!("intentcas-config-files-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad-intentcas.toml");
    std::fs::write(&path, "[controller]\nhorizon = 30\nrobust_horizon = 40\n").unwrap();
    let msg = Config::load(&path).unwrap_err().to_string();
    assert_eq!(
        msg,
        format!(
            "{}: controller.horizon must be >= controller.robust_horizon (30 < 40)",
            path.display()
        )
    );
    std::fs::write(&path, "[link]\nsystem_id = 300\n").unwrap();
    let msg = Config::load(&path).unwrap_err().to_string();
    assert!(
        msg.starts_with(&format!("{}:2:13: link.system_id: ", path.display())),
        "{msg}"
    );
    let path = dir.join("bad-encounter.toml");
    std::fs::write(
        &path,
        GOOD.replacen("duration_s = 120.0", "duration_s = -1.0", 1),
    )
    .unwrap();
    let msg = Encounter::load(&path).unwrap_err().to_string();
    assert_eq!(
        msg,
        format!("{}: duration_s must be > 0 (got -1)", path.display())
    );
    std::fs::remove_dir_all(&dir).unwrap();
    let msg = Encounter::load(dir.join("gone.toml"))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("gone.toml: cannot read: "), "{msg}");
}
