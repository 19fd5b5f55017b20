//! The simulator and the daemon together, as `intentcas simulate` and
//! `intentcas demo` fly them ([`intentcas::sitl::flight`]): the physical
//! outcome of whole encounters. They fly in-process on a paused clock
//! (real MAVLink frames over an in-process link, every timer of the daemon
//! on virtual time: deterministic, as fast as the machine goes), except the
//! one test of what only real sockets on the wall clock can show: that a
//! lockstepped flight over loopback UDP is the same at any speed-up.

use std::sync::Arc;
use std::time::Duration;

use intentcas::config::{Autopilot, Config};
use intentcas::daemon::{self, DaemonReport, RunOptions};
use intentcas::encounter::Encounter;
use intentcas::link::{Identity, Link, LinkOptions};
use intentcas::sitl::flight::{self, FlightOptions, Transport};
use intentcas::sitl::{Sitl, SitlOptions, SitlReport};

fn encounter(name: &str) -> Encounter {
    let text = intentcas::scenarios::builtin(name).expect("built in");
    Encounter::from_toml_str(text, name).expect("parses")
}

/// `enc` on `autopilot` flown in-process to the end, with `tlog` written;
/// both reports.
fn fly(
    enc: Encounter,
    autopilot: Autopilot,
    tlog: Option<std::path::PathBuf>,
) -> (SitlReport, DaemonReport) {
    let mut options = FlightOptions::new(enc);
    options.sitl.autopilot = autopilot;
    options.sitl.tlog = tlog;
    let f = flight::fly_in_process(options).expect("flies");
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

#[test]
fn paper_crossing_ardupilot_engages_and_hands_back() {
    let (s, d) = fly(
        encounter("paper-crossing"),
        Autopilot::ArdupilotCopter,
        None,
    );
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

#[test]
fn paper_crossing_px4() {
    let (s, _) = fly(encounter("paper-crossing"), Autopilot::Px4, None);
    assert_safe_and_complete("paper-crossing px4", &s);
    assert!(!s.engagements.is_empty(), "never took OFFBOARD");
    assert!(
        s.mode_changes.iter().any(|m| m.mode.contains("OFFBOARD")),
        "{:?}",
        s.mode_changes
    );
}

#[test]
fn no_conflict_no_takeover() {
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
    let (s, d) = fly(enc, Autopilot::ArdupilotCopter, None);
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

#[test]
fn intent_none_next_and_three_intruders() {
    // three-intruders mixes none, next and route; next-only shares next only.
    for name in ["three-intruders", "next-only"] {
        let (s, d) = fly(encounter(name), Autopilot::ArdupilotCopter, None);
        assert_safe_and_complete(name, &s);
        assert!(!s.engagements.is_empty(), "{name}: never engaged");
        assert!(d.tracks >= 1, "{name}: no tracks");
    }
}

/// On loopback UDP and the wall clock, by necessity: what this shows is
/// that the lockstep makes a flight over real sockets independent of how
/// fast the wall clock lets the simulator go.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_seed_flies_the_same_at_any_speedup() {
    let on_loopback = |speedup: Option<f64>| async move {
        let mut options = FlightOptions::new(encounter("head-on"));
        options.transport = Transport::Loopback;
        options.sitl.speedup = speedup;
        flight::fly(options, std::future::pending::<()>())
            .await
            .expect("flies")
            .sitl
    };
    let a = on_loopback(None).await;
    let b = on_loopback(Some(40.0)).await;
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

/// Forwards every frame that arrives on `from` to `to` exactly as it came
/// (ids, sequence, signature untouched), or drops it with no `to` (an
/// autopilot that is not there), until `from` closes.
async fn relay(from: Arc<Link>, to: Option<Arc<Link>>) {
    loop {
        match from.recv_frame().await {
            Ok(r) => {
                if let Some(to) = &to {
                    let _ = to.send_frame_bytes(&r.frame).await;
                }
            }
            Err(e) if e.is_transient() => {}
            Err(_) => return,
        }
    }
}

/// The daemon's end of a relay to simulators that come and go, the way
/// an autopilot's UDP endpoint stays while the autopilot reboots; the
/// relay's tasks.
struct Relay {
    daemon_side: Arc<Link>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Relay {
    fn stop(&mut self) {
        for t in self.tasks.drain(..) {
            t.abort();
        }
    }

    /// A link for a new simulator, joined to the daemon's side.
    fn connect(&mut self) -> Link {
        self.stop();
        let (sim, sim_side) = Link::memory_pair(
            Sitl::link_options(None),
            LinkOptions::new(Identity {
                system_id: 1,
                component_id: 191,
            }),
        )
        .expect("a memory pair");
        let sim_side = Arc::new(sim_side);
        self.tasks = vec![
            tokio::spawn(relay(
                Arc::clone(&self.daemon_side),
                Some(Arc::clone(&sim_side)),
            )),
            tokio::spawn(relay(sim_side, Some(Arc::clone(&self.daemon_side)))),
        ];
        sim
    }

    /// No simulator: what the daemon sends goes nowhere.
    fn disconnect(&mut self) {
        self.stop();
        self.tasks = vec![tokio::spawn(relay(Arc::clone(&self.daemon_side), None))];
    }
}

/// In-process on a paused clock: the 40 s of flight before the cut, the
/// daemon's 3 s link watch and the silence after are virtual time.
#[tokio::test(start_paused = true)]
async fn link_loss_stops_the_stream_and_recovers() {
    let enc = encounter("paper-crossing");
    let config = flight::daemon_config(&Config::default(), &enc, Autopilot::ArdupilotCopter)
        .expect("a configuration");
    let (daemon_link, daemon_side) = Link::memory_pair(
        daemon::link_options(&config).expect("link options"),
        Sitl::link_options(None),
    )
    .expect("a memory pair");
    let mut relay = Relay {
        daemon_side: Arc::new(daemon_side),
        tasks: Vec::new(),
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let run = RunOptions {
        stateless: true,
        ..RunOptions::default()
    };
    let d = tokio::spawn(daemon::run_on_link_with(config, daemon_link, run, async {
        let _ = stopped.await;
    }));
    let sim_options = || SitlOptions {
        wait_for_daemon: Some(Duration::from_secs(10)),
        ..SitlOptions::new(enc.clone(), "memory")
    };
    // First flight: cut off in the middle of the engagement (40 s simulated).
    let first = Sitl::on_link(sim_options(), relay.connect()).expect("the simulator");
    let s1 = first
        .run(tokio::time::sleep(Duration::from_secs(40)))
        .await
        .unwrap();
    assert!(!s1.engagements.is_empty(), "engaged before the cut");
    // The daemon notices the silence (3 s) and keeps running.
    relay.disconnect();
    tokio::time::sleep(Duration::from_millis(4500)).await;
    assert!(
        !d.is_finished(),
        "the daemon must keep running without its autopilot"
    );
    // The autopilot comes back (a reboot: its clock starts again at 0).
    let second = Sitl::on_link(sim_options(), relay.connect()).expect("the simulator");
    let s2 = second.run(std::future::pending::<()>()).await.unwrap();
    let _ = stop.send(());
    let report = d.await.expect("no panic").expect("the daemon ran");
    assert!(report.link_losses >= 1, "link loss not noticed");
    assert_safe_and_complete("after the link came back", &s2);
    assert!(
        !s2.engagements.is_empty(),
        "did not engage again after the link returned"
    );
}

#[test]
fn pymavlink_reads_our_wire_format() {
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
        Some(tlog.clone()),
    );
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
