//! The simulator and the daemon together over real UDP on loopback, as
//! `intentcas demo` runs them: the physical outcome of whole encounters.

use intentcas::config::Autopilot;
use intentcas::daemon::{DaemonReport, RunOptions};
use intentcas::encounter::Encounter;
use intentcas::sitl::{Sitl, SitlOptions, SitlReport};
use std::time::Duration;

mod flight;

fn encounter(name: &str) -> Encounter {
    flight::builtin(name)
}

/// The daemon on a free port, and a simulator of `enc` sending to it; returns
/// both reports.
async fn fly(
    enc: Encounter,
    autopilot: Autopilot,
    speedup: Option<f64>,
    tlog: Option<std::path::PathBuf>,
) -> (SitlReport, DaemonReport) {
    let config = flight::daemon_config(&enc, autopilot);
    let f = flight::fly(enc, config, RunOptions::default(), |o| {
        o.speedup = speedup;
        o.tlog = tlog;
    })
    .await;
    (f.sitl, f.daemon)
}

fn assert_safe_and_complete(name: &str, s: &SitlReport) {
    let min = s.min_separation_m.expect("traffic");
    assert!(min >= s.rho_m, "{name}: min separation {min:.1} m < rho");
    assert!(s.mission_completed, "{name}: mission not completed");
    assert_eq!(s.lockstep_misses, 0, "{name}: the daemon fell behind");
    assert_eq!(
        s.refused_commands, 0,
        "{name}: the daemon sent a forbidden command"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn paper_crossing_ardupilot_engages_and_hands_back() {
    let (s, d) = fly(
        encounter("paper-crossing"),
        Autopilot::ArdupilotCopter,
        None,
        None,
    )
    .await;
    assert_safe_and_complete("paper-crossing", &s);
    assert!(!s.engagements.is_empty(), "never engaged");
    let last = s.engagements.last().unwrap();
    let done = s.time_to_complete_s.unwrap();
    assert!(
        last.end_s < done,
        "handed back at {} s, mission done at {done} s",
        last.end_s
    );
    assert!(s.guided_s > 10.0);
    assert!(s.collision_reports > 0, "no COLLISION report");
    assert!(!d.engagements.is_empty() && d.engagements.iter().all(|e| e.end_s.is_some()));
    // The daemon's setpoints reached the simulator at >= 5 Hz while engaged.
    assert!(
        s.setpoints_received as f64 >= 5.0 * s.guided_s,
        "{} setpoints in {} s",
        s.setpoints_received,
        s.guided_s
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn paper_crossing_px4() {
    let (s, _) = fly(encounter("paper-crossing"), Autopilot::Px4, None, None).await;
    assert_safe_and_complete("paper-crossing px4", &s);
    assert!(!s.engagements.is_empty(), "never took OFFBOARD");
    assert!(
        s.mode_changes.iter().any(|m| m.mode.contains("OFFBOARD")),
        "{:?}",
        s.mode_changes
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_conflict_no_takeover() {
    // Traffic far to the east, flying away.
    let text = r#"
name = "clear"
description = "traffic that never comes near"
duration_s = 130.0
[ownship]
start = { x = 0.0, y = 0.0, heading_deg = 0.0 }
speed_mps = [6.0, 9.0]
turn_rate_max_dps = 5.7296
mission = [ { x = 900.0, y = 0.0 } ]
[[intruder]]
id = "far"
start = { x = 0.0, y = 2000.0, heading_deg = 90.0 }
speed_mps = 10.0
turn_rate_max_dps = 4.0107
route = [ { x = 0.0, y = 4000.0 } ]
intent = "route"
"#;
    let enc = Encounter::from_toml_str(text, "clear").unwrap();
    let (s, d) = fly(enc, Autopilot::ArdupilotCopter, None, None).await;
    assert!(s.mission_completed);
    assert!(
        s.engagements.is_empty(),
        "took control: {:?}",
        s.engagements
    );
    assert_eq!(s.setpoints_received, 0);
    assert!(d.engagements.is_empty());
    assert!(d.control_steps > 50, "the daemon kept stepping");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn intent_none_next_and_three_intruders() {
    // three-intruders mixes none, next and route; next-only shares next only.
    for name in ["three-intruders", "next-only"] {
        let (s, d) = fly(encounter(name), Autopilot::ArdupilotCopter, None, None).await;
        assert_safe_and_complete(name, &s);
        assert!(!s.engagements.is_empty(), "{name}: never engaged");
        assert!(d.tracks >= 1, "{name}: no tracks");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_seed_flies_the_same_at_any_speedup() {
    let (a, _) = fly(encounter("head-on"), Autopilot::ArdupilotCopter, None, None).await;
    let (b, _) = fly(
        encounter("head-on"),
        Autopilot::ArdupilotCopter,
        Some(40.0),
        None,
    )
    .await;
    // Say where they part, not a thousand samples.
    let first_difference = a
        .trajectory
        .iter()
        .zip(&b.trajectory)
        .find(|(x, y)| x != y)
        .map(|(x, y)| format!("at {} s: {x:?} vs {y:?}", x.t_s));
    assert_eq!(first_difference, None, "trajectories differ");
    let (mut a, mut b) = (a.outcome(), b.outcome());
    a.trajectory.clear();
    b.trajectory.clear();
    assert_eq!(a, b);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn link_loss_stops_the_stream_and_recovers() {
    let enc = encounter("paper-crossing");
    let config = flight::daemon_config(&enc, Autopilot::ArdupilotCopter);
    let d = flight::Daemon::start(config, RunOptions::default()).await;
    let port = d.port();
    // First flight: cut off in the middle of the engagement (40 s simulated).
    let mut so = SitlOptions::new(enc.clone(), format!("udpout:127.0.0.1:{port}"));
    so.speedup = Some(20.0);
    so.wait_for_daemon = Some(Duration::from_secs(10));
    let first = Sitl::bind(so).await.unwrap();
    let cut = tokio::time::sleep(Duration::from_millis(2000));
    let s1 = first.run(cut).await.unwrap();
    assert!(!s1.engagements.is_empty(), "engaged before the cut");
    // The daemon notices the silence (3 s) and keeps running.
    tokio::time::sleep(Duration::from_millis(4500)).await;
    assert!(
        !d.is_finished(),
        "the daemon must keep running without its autopilot"
    );
    // The autopilot comes back (a reboot: its clock starts again at 0).
    let mut so = SitlOptions::new(enc, format!("udpout:127.0.0.1:{port}"));
    so.speedup = None;
    so.wait_for_daemon = Some(Duration::from_secs(10));
    let s2 = Sitl::bind(so)
        .await
        .unwrap()
        .run(std::future::pending::<()>())
        .await
        .unwrap();
    let report = d.stop().await;
    assert!(report.link_losses >= 1, "link loss not noticed");
    assert_safe_and_complete("after the link came back", &s2);
    assert!(
        !s2.engagements.is_empty(),
        "did not engage again after the link returned"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pymavlink_reads_our_wire_format() {
    let has_pymavlink = std::process::Command::new("python3")
        .args(["-c", "import pymavlink"])
        .status()
        .is_ok_and(|s| s.success());
    if !has_pymavlink {
        eprintln!("skipped: python3 with pymavlink is not installed (pip install pymavlink)");
        return;
    }
    let dir = std::env::temp_dir().join(format!("intentcas-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let tlog = dir.join("run.tlog");
    let (s, _) = fly(
        encounter("paper-crossing"),
        Autopilot::ArdupilotCopter,
        None,
        Some(tlog.clone()),
    )
    .await;
    assert!(s.mission_completed);
    let script = r#"
import sys
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1], dialect='ardupilotmega')
ours_hb = sp = coll = bad = 0
while True:
    msg = m.recv_match()
    if msg is None:
        break
    t = msg.get_type()
    if t == 'BAD_DATA':
        bad += 1
    elif t == 'HEARTBEAT' and msg.get_srcComponent() == 191 and msg.type == 18:
        ours_hb += 1
    elif t == 'SET_POSITION_TARGET_LOCAL_NED' and msg.type_mask == 0x05C7 and msg.coordinate_frame == 1:
        sp += 1
    elif t == 'COLLISION':
        coll += 1
print(ours_hb, sp, coll, bad)
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script, tlog.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let n: Vec<u64> = text
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    assert!(
        n[0] > 0,
        "no HEARTBEAT of ours (MAV_TYPE_ONBOARD_CONTROLLER, component 191)"
    );
    assert!(
        n[1] > 0,
        "no SET_POSITION_TARGET_LOCAL_NED with mask 0x05C7 in MAV_FRAME_LOCAL_NED"
    );
    assert!(n[2] > 0, "no COLLISION");
    assert_eq!(n[3], 0, "pymavlink found bad data");
    let _ = std::fs::remove_dir_all(&dir);
}
