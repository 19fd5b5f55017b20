//! `CAS_ENABLE` set to 0 and back from a pymavlink ground station
//! (`tests/python/param_gcs.py`, playing QGroundControl or Mission Planner)
//! over real UDP on 127.0.0.1, against the real daemon with a scripted
//! autopilot beside it; and the read-only `CAS_RHO_M` refused.
//!
//! Without python3 and pymavlink the test skips with a message, unless
//! `INTENTCAS_REQUIRE_PYMAVLINK` is set, when it fails (a run meant to check
//! against pymavlink cannot then pass by finding none). Ports come from
//! binding port 0: the ground station binds its own and prints it, then is
//! told the daemon's.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::Duration;

use intentcas::config::Config;
use intentcas::daemon::RunOptions;
use intentcas::link::dialect::{HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState, MavType};
use intentcas::link::{Identity, Link, LinkOptions, MavMessage};
use serde_json::Value;

mod flight;

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/param_gcs.py");
const RHO_M: f64 = 60.0;

/// True when python3 can import pymavlink; false (after saying so) when it
/// cannot and it is not required.
fn pymavlink_available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import pymavlink"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("INTENTCAS_REQUIRE_PYMAVLINK").is_none(),
            "python3 with pymavlink is not available and INTENTCAS_REQUIRE_PYMAVLINK is set"
        );
        eprintln!(
            "skipped: python3 with pymavlink is not available (python3 -m pip install pymavlink==2.4.50)"
        );
    }
    ok
}

fn autopilot_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 3,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    })
}

fn number(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key}: no answer ({v})"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cas_enable_is_set_to_zero_and_back_from_a_pymavlink_ground_station() {
    if !pymavlink_available() {
        return;
    }
    let mut config = Config::default();
    config.link.connect = "udpin:127.0.0.1:0".into();
    config.daemon.state_dir = Some(flight::state_dir("params"));
    config.controller.rho_m = RHO_M;
    let (system, component) = (config.link.system_id, config.link.component_id);

    let mut gcs = Command::new("python3")
        .arg(SCRIPT)
        .args([system.to_string(), component.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs");
    let stdout = gcs.stdout.take().expect("piped");
    let mut stdin = gcs.stdin.take().expect("piped");
    let (mut lines, gs_port) = tokio::task::spawn_blocking(move || {
        let mut lines = BufReader::new(stdout).lines();
        let first = lines.next().and_then(Result::ok).unwrap_or_default();
        (lines, first)
    })
    .await
    .unwrap();
    let gs_port: Value = serde_json::from_str(&gs_port)
        .unwrap_or_else(|e| panic!("the ground station's first line {gs_port:?}: {e}"));
    let gs_port = gs_port["gs_port"].as_u64().expect("gs_port") as u16;
    // On `udpin` the daemon answers only the autopilot's endpoint and the
    // configured outputs: the station is one of them, as a ground station
    // beside a companion computer is configured.
    config.link.outputs = vec![format!("127.0.0.1:{gs_port}")];
    eprintln!("ground station on 127.0.0.1:{gs_port}");

    let d = flight::Daemon::start(config, RunOptions::default()).await;
    let port = d.port();

    // The autopilot beside the ground station, as on a real vehicle.
    let (ap_stop, mut ap_stopped) = tokio::sync::oneshot::channel::<()>();
    let ap = tokio::spawn(async move {
        let autopilot = Link::open(
            &format!("udpout:127.0.0.1:{port}"),
            LinkOptions::new(Identity {
                system_id: system,
                component_id: 1,
            }),
        )
        .await
        .unwrap();
        let mut beat = tokio::time::interval(Duration::from_millis(500));
        loop {
            tokio::select! {
                _ = &mut ap_stopped => break,
                _ = beat.tick() => { let _ = autopilot.send(&autopilot_heartbeat()).await; }
                _ = autopilot.recv_frame() => {}
            }
        }
    });

    writeln!(stdin, "{port}").unwrap();
    drop(stdin);
    let (last, status, stderr) = tokio::task::spawn_blocking(move || {
        let last = lines.by_ref().map_while(Result::ok).last();
        let mut stderr = String::new();
        if let Some(mut e) = gcs.stderr.take() {
            let _ = std::io::Read::read_to_string(&mut e, &mut stderr);
        }
        (last, gcs.wait(), stderr)
    })
    .await
    .unwrap();
    let _ = ap_stop.send(());
    ap.await.unwrap();
    d.stop().await;
    assert!(
        status.as_ref().is_ok_and(|s| s.success()),
        "the ground station failed ({status:?}): {stderr}"
    );
    let last = last.unwrap_or_default();
    let seen: Value = serde_json::from_str(&last)
        .unwrap_or_else(|e| panic!("the ground station's report {last:?}: {e}\n{stderr}"));

    // The list: every parameter once, REAL32, indices 0..count.
    let list = seen["list"].as_object().expect("list");
    let names = [
        "CAS_ENABLE",
        "CAS_RHO_M",
        "CAS_FAILSAFE",
        "CAS_CLEAR_STEPS",
        "CAS_MARGIN_M",
    ];
    for name in names {
        let p = &list
            .get(name)
            .unwrap_or_else(|| panic!("{name} not listed: {seen}"));
        assert_eq!(p["type"], 9, "{name} is not MAV_PARAM_TYPE_REAL32: {p}");
        assert_eq!(p["count"], names.len(), "{name}: {p}");
    }
    let mut indices: Vec<u64> = list
        .values()
        .map(|p| p["index"].as_u64().unwrap())
        .collect();
    indices.sort_unstable();
    assert_eq!(indices, (0..names.len() as u64).collect::<Vec<_>>());
    assert_eq!(list["CAS_ENABLE"]["value"], 1.0);
    assert_eq!(list["CAS_RHO_M"]["value"], RHO_M);

    // CAS_ENABLE: 1, set to 0, read back 0 by name and by index, set to 1.
    assert_eq!(number(&seen, "enable"), 1.0);
    assert_eq!(number(&seen, "set_enable_0"), 0.0);
    assert_eq!(number(&seen, "read_enable_0"), 0.0);
    assert_eq!(number(&seen, "read_index_enable_0"), 0.0);
    assert_eq!(number(&seen, "set_enable_1"), 1.0);
    assert_eq!(number(&seen, "read_enable_1"), 1.0);
    // The read-only radius: refused, answered with its value.
    assert_eq!(number(&seen, "set_rho"), RHO_M);
    assert_eq!(number(&seen, "read_rho"), RHO_M);
}
