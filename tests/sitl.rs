//! The simulator over real UDP on 127.0.0.1, driven by scripted peers that
//! speak the daemon contract (`notes/contract.md`): a ground-station-like
//! client for the mission protocol and commands, and a fake daemon
//! (heartbeat from component 191, `CAS_TICK` at every control boundary,
//! scripted mode commands and setpoints) for everything that needs lockstep.
//! Every port comes from binding port 0.

// SET_MODE and the legacy MISSION_REQUEST are deprecated in the MAVLink XML,
// but real clients send them and the simulator must take them.
#![allow(deprecated)]

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use intentcas::config::{Autopilot, ControllerConfig, Variant};
use intentcas::encounter::Encounter;
use intentcas::link::dialect::{
    ADSB_VEHICLE_DATA, AdsbAltitudeType, AdsbFlags, COMMAND_ACK_DATA, COMMAND_LONG_DATA,
    HEARTBEAT_DATA, MISSION_ACK_DATA, MISSION_REQUEST_DATA, MISSION_REQUEST_INT_DATA,
    MISSION_REQUEST_LIST_DATA, MavAutopilot, MavCmd, MavFrame, MavMissionResult, MavMissionType,
    MavModeFlag, MavResult, MavState, MavType, NAMED_VALUE_FLOAT_DATA, PositionTargetTypemask,
    SET_MODE_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA, UTM_GLOBAL_POSITION_DATA,
};
use intentcas::link::{Identity, Link, MavMessage, Received};
use intentcas::model::{Point, State, bearing, wrap_angle, wrap_heading};
use intentcas::sim::{SimOptions, Simulation};
use intentcas::sitl::{
    self, FlightMode, GroundStation, ModeChangeBy, Sitl, SitlError, SitlOptions, SitlReport,
    StopReason, modes,
};
use intentcas::tlog::TlogReader;
use mavlink::Message as _;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio::time::timeout;

mod flight;

const WAIT: Duration = Duration::from_secs(10);
const DAEMON: Identity = Identity {
    system_id: 1,
    component_id: 191,
};
const GCS: Identity = Identity {
    system_id: 255,
    component_id: 190,
};

/// Two waypoints (one with a heading) and one intruder of each intent.
const TEST_ENCOUNTER: &str = r#"
name = "sitl-test"
duration_s = 600.0
[ownship]
start = { x = 0.0, y = 0.0, heading_deg = 0.0 }
mission = [ { x = 600.0, y = 0.0 }, { x = 700.0, y = 400.0, heading_deg = 90.0 } ]
[[intruder]]
id = "route-1"
start = { x = 900.0, y = -400.0, heading_deg = 90.0 }
route = [ { x = 900.0, y = 300.0 }, { x = 300.0, y = 700.0, heading_deg = 225.0 } ]
intent = "route"
[[intruder]]
id = "next-1"
start = { x = -300.0, y = 300.0, heading_deg = 0.0 }
route = [ { x = 500.0, y = 200.0 } ]
intent = "next"
disturbance_dps = 1.0
[[intruder]]
id = "0xABCDEF"
start = { x = 200.0, y = 800.0, heading_deg = 200.0 }
intent = "none"
"#;

fn test_encounter() -> Encounter {
    Encounter::from_toml_str(TEST_ENCOUNTER, "sitl-test").unwrap()
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("intentcas-sitl-{}-{name}", std::process::id()))
}

async fn udpin(identity: Identity) -> (Link, SocketAddr) {
    let link = Link::connect("udpin:127.0.0.1:0", identity).await.unwrap();
    let addr = link.local_addr().unwrap();
    (link, addr)
}

/// The next good frame `pick` accepts, within `WAIT`.
async fn next<T>(link: &Link, mut pick: impl FnMut(&Received) -> Option<T>) -> T {
    timeout(WAIT, async {
        loop {
            if let Ok(r) = link.recv_frame().await
                && let Some(t) = pick(&r)
            {
                return t;
            }
        }
    })
    .await
    .expect("expected message did not come within 10 s")
}

fn from_autopilot(r: &Received) -> bool {
    r.header.system_id == 1 && r.header.component_id == 1
}

fn heartbeat_mode(r: &Received) -> Option<u32> {
    match &r.message {
        MavMessage::HEARTBEAT(h) if from_autopilot(r) => Some(h.custom_mode),
        _ => None,
    }
}

fn gcs_heartbeat(component: u8) -> MavMessage {
    let mavtype = if component == 191 {
        MavType::MAV_TYPE_ONBOARD_CONTROLLER
    } else {
        MavType::MAV_TYPE_GCS
    };
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn command(command: MavCmd, p1: f32, p2: f32, p3: f32) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p1,
        param2: p2,
        param3: p3,
        command,
        target_system: 1,
        target_component: 1,
        ..COMMAND_LONG_DATA::default()
    })
}

fn set_mode(autopilot: Autopilot, mode: FlightMode) -> MavMessage {
    let custom = modes::custom_mode(autopilot, mode).unwrap();
    if autopilot == Autopilot::Px4 {
        let (main, sub) = ((custom >> 16) & 0xFF, custom >> 24);
        command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, main as f32, sub as f32)
    } else {
        command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, custom as f32, 0.0)
    }
}

/// The contract's setpoint: velocity + yaw rate, type mask 0x05C7.
fn setpoint(time_boot_ms: u64, speed: f32, yaw_rate: f32) -> MavMessage {
    setpoint_along(time_boot_ms, speed, yaw_rate, 0.8f32.atan2(0.6))
}

/// A velocity + yaw-rate setpoint with the velocity along `course` (rad).
fn setpoint_along(time_boot_ms: u64, speed: f32, yaw_rate: f32, course: f32) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: time_boot_ms as u32,
        vx: speed * course.cos(),
        vy: speed * course.sin(),
        yaw_rate,
        type_mask: PositionTargetTypemask::from_bits_truncate(0x05C7),
        target_system: 1,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..SET_POSITION_TARGET_LOCAL_NED_DATA::default()
    })
}

/// What the fake daemon does at control boundary `T` (ms), before `CAS_TICK`.
type Script = Box<dyn FnMut(u64) -> Vec<MavMessage> + Send>;

/// What the fake daemon saw.
#[derive(Debug, Default)]
struct DaemonLog {
    /// Own positions: (time_boot_ms, local position, hdg in rad).
    positions: Vec<(u64, Point, f64)>,
    /// ADS-B reports with the instant they belong to.
    adsb: Vec<(u64, ADSB_VEHICLE_DATA)>,
    utm: Vec<(u64, u8, UTM_GLOBAL_POSITION_DATA)>,
    acks: Vec<(u64, COMMAND_ACK_DATA)>,
    modes: Vec<(u64, u32)>,
    /// Frames from the ground station (255/190), forwarded to the daemon.
    ground_station: Vec<(u64, MavMessage)>,
    /// `POSITION_TARGET_GLOBAL_INT` from the autopilot: (instant, local point).
    position_targets: Vec<(u64, Point)>,
}

/// Speaks the daemon's side of the lockstep until `stop`.
async fn fake_daemon(
    link: Link,
    encounter: Encounter,
    mut script: Script,
    intermediate: bool,
    stall_at: u64,
    mut stop: oneshot::Receiver<()>,
) -> DaemonLog {
    let frame = encounter.local_frame().unwrap();
    let mut log = DaemonLog::default();
    let mut greeted = false;
    let mut last_heartbeat = tokio::time::Instant::now();
    let mut last_gpi: Option<u64> = None;
    let mut last_setpoint: Option<(f32, f32)> = None;
    let mut stopping = false;
    loop {
        // After the run, read what is still in flight, then stop.
        let r = if stopping {
            match timeout(Duration::from_millis(100), link.recv_frame()).await {
                Ok(r) => r,
                Err(_) => break,
            }
        } else {
            tokio::select! {
                _ = &mut stop => {
                    stopping = true;
                    continue;
                }
                r = link.recv_frame() => r,
            }
        };
        let Ok(r) = r else { continue };
        if !greeted || last_heartbeat.elapsed() > Duration::from_secs(1) {
            greeted = true;
            last_heartbeat = tokio::time::Instant::now();
            let _ = link.send(&gcs_heartbeat(191)).await;
        }
        let instant = last_gpi.map_or(0, |t| t + sitl::TICK_MS);
        match &r.message {
            MavMessage::GLOBAL_POSITION_INT(p) if from_autopilot(&r) => {
                let t = u64::from(p.time_boot_ms);
                last_gpi = Some(t);
                let pos = frame
                    .to_local(f64::from(p.lat) / 1e7, f64::from(p.lon) / 1e7)
                    .unwrap();
                log.positions
                    .push((t, pos, f64::from(p.hdg).to_radians() / 100.0));
                if t % 1000 == 0 {
                    // Intermediate setpoints repeat this step's only.
                    last_setpoint = None;
                    for m in script(t) {
                        if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) = &m {
                            last_setpoint = Some((sp.vx.hypot(sp.vy), sp.yaw_rate));
                        }
                        link.send(&m).await.unwrap();
                    }
                    let tick = MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                        time_boot_ms: t as u32,
                        value: -1.0,
                        name: "CAS_TICK".into(),
                    });
                    if t < stall_at {
                        link.send(&tick).await.unwrap();
                    }
                } else if intermediate && let Some((v, u)) = last_setpoint {
                    link.send(&setpoint(t, v, u)).await.unwrap();
                }
            }
            MavMessage::ADSB_VEHICLE(a) => log.adsb.push((instant, a.clone())),
            MavMessage::UTM_GLOBAL_POSITION(u) => {
                log.utm.push((instant, r.header.system_id as u8, u.clone()))
            }
            MavMessage::COMMAND_ACK(a) => log.acks.push((last_gpi.unwrap_or(0), a.clone())),
            MavMessage::HEARTBEAT(h) if from_autopilot(&r) => {
                log.modes.push((instant, h.custom_mode))
            }
            MavMessage::POSITION_TARGET_GLOBAL_INT(p) if from_autopilot(&r) => {
                let at = frame
                    .to_local(f64::from(p.lat_int) / 1e7, f64::from(p.lon_int) / 1e7)
                    .unwrap();
                log.position_targets.push((instant, at));
            }
            m if (r.header.system_id, r.header.component_id) == (255, 190) => {
                log.ground_station.push((instant, m.clone()))
            }
            _ => {}
        }
    }
    log
}

/// Runs the simulator against the fake daemon (held at 0 until it is heard).
async fn run_with_daemon(
    mut options: SitlOptions,
    script: Script,
    intermediate: bool,
    stall_at: u64,
) -> (SitlReport, DaemonLog) {
    let (link, addr) = udpin(DAEMON).await;
    options.connect_url = format!("udpout:{addr}");
    options
        .wait_for_daemon
        .get_or_insert(Duration::from_secs(5));
    let (stop_tx, stop_rx) = oneshot::channel();
    let daemon = tokio::spawn(fake_daemon(
        link,
        options.encounter.clone(),
        script,
        intermediate,
        stall_at,
        stop_rx,
    ));
    let report = timeout(
        Duration::from_secs(120),
        sitl::run_sitl(options, std::future::pending::<()>()),
    )
    .await
    .expect("simulator run took over 2 minutes")
    .unwrap();
    let _ = stop_tx.send(());
    (report, daemon.await.unwrap())
}

/// A free-running simulator to `addr`, stopped by the returned sender.
fn spawn_free(
    options: SitlOptions,
) -> (
    oneshot::Sender<()>,
    JoinHandle<Result<SitlReport, SitlError>>,
) {
    let (tx, rx) = oneshot::channel::<()>();
    let handle = tokio::spawn(sitl::run_sitl(options, async move {
        let _ = rx.await;
    }));
    (tx, handle)
}

fn max_speed(encounter: Encounter) -> SitlOptions {
    SitlOptions {
        speedup: None,
        ..SitlOptions::new(encounter, "udpout:127.0.0.1:9")
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mission_download_gives_the_encounter_waypoints_for_each_flavour() {
    let encounter = test_encounter();
    let frame = encounter.local_frame().unwrap();
    for autopilot in [Autopilot::ArdupilotCopter, Autopilot::Px4] {
        let (gcs, addr) = udpin(GCS).await;
        let (stop, handle) = spawn_free(SitlOptions {
            autopilot,
            speedup: Some(2.0),
            ..SitlOptions::new(encounter.clone(), format!("udpout:{addr}"))
        });
        next(&gcs, heartbeat_mode).await;
        let home = usize::from(autopilot != Autopilot::Px4);
        // The own mission, then the route intruder's (system 101).
        let own_points: Vec<Point> = std::iter::once(Point::new(0.0, 0.0))
            .take(home)
            .chain(encounter.ownship.mission.iter().map(|w| w.position()))
            .collect();
        let intruder = &encounter.intruders[0];
        let route_points: Vec<Point> = std::iter::once(intruder.start.state().position())
            .take(home)
            .chain(intruder.route.iter().map(|w| w.position()))
            .collect();
        for (system, points) in [(1u8, &own_points), (101u8, &route_points)] {
            gcs.send(&MavMessage::MISSION_REQUEST_LIST(
                MISSION_REQUEST_LIST_DATA {
                    target_system: system,
                    target_component: 1,
                    mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                },
            ))
            .await
            .unwrap();
            let count = next(&gcs, |r| match &r.message {
                MavMessage::MISSION_COUNT(c) if r.header.system_id == u32::from(system) => {
                    Some(c.count)
                }
                _ => None,
            })
            .await;
            assert_eq!(
                usize::from(count),
                points.len(),
                "{autopilot} system {system}"
            );
            for seq in 0..count {
                // The last item by the legacy request, the rest by the _INT one.
                let request = if seq + 1 == count {
                    MavMessage::MISSION_REQUEST(MISSION_REQUEST_DATA {
                        seq,
                        target_system: system,
                        target_component: 1,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    })
                } else {
                    MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                        seq,
                        target_system: system,
                        target_component: 1,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    })
                };
                gcs.send(&request).await.unwrap();
                let item = next(&gcs, |r| match &r.message {
                    MavMessage::MISSION_ITEM_INT(i) if r.header.system_id == u32::from(system) => {
                        Some(i.clone())
                    }
                    _ => None,
                })
                .await;
                assert_eq!(item.seq, seq);
                assert_eq!(item.command, MavCmd::MAV_CMD_NAV_WAYPOINT);
                assert_eq!((item.target_system, item.target_component), (255, 190));
                let p = frame
                    .to_local(f64::from(item.x) / 1e7, f64::from(item.y) / 1e7)
                    .unwrap();
                let want = points[usize::from(seq)];
                assert!(
                    (p - want).norm() < 0.05,
                    "{autopilot} {system}/{seq}: {p} vs {want}"
                );
            }
            gcs.send(&MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                target_system: system,
                target_component: 1,
                mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                opaque_id: 0,
            }))
            .await
            .unwrap();
        }
        // The explicit heading of the last waypoint travels as param4.
        let last = own_points.len() as u16 - 1;
        gcs.send(&MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
            seq: last,
            target_system: 1,
            target_component: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        }))
        .await
        .unwrap();
        let item = next(&gcs, |r| match &r.message {
            MavMessage::MISSION_ITEM_INT(i) if from_autopilot(r) => Some(i.clone()),
            _ => None,
        })
        .await;
        assert_eq!(item.param4, 90.0);
        tokio::time::sleep(Duration::from_millis(100)).await;
        stop.send(()).unwrap();
        let report = handle.await.unwrap().unwrap();
        assert_eq!(report.mission_downloads, 2, "{autopilot}");
        assert_eq!(report.stopped_by, StopReason::Shutdown);
        assert!(!report.daemon_seen);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mode_commands_are_acknowledged_and_bad_input_is_survived() {
    // The other wiring: the simulator listens, the client connects to it.
    let sim = Sitl::bind(SitlOptions {
        speedup: Some(5.0),
        ..SitlOptions::new(test_encounter(), "udpin:127.0.0.1:0")
    })
    .await
    .unwrap();
    let addr = sim.local_addr().unwrap();
    assert_ne!(addr.port(), 0);
    let (stop, rx) = oneshot::channel::<()>();
    let handle = tokio::spawn(sim.run(async move {
        let _ = rx.await;
    }));
    let gcs = Link::connect(&format!("udpout:{addr}"), GCS).await.unwrap();
    // Garbage first: it must not stop the simulator.
    let raw = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    for junk in [&[0xFDu8, 0xFF, 0x00][..], &[0u8; 300][..], b"hello"] {
        raw.send_to(junk, addr).await.unwrap();
    }
    gcs.send(&gcs_heartbeat(190)).await.unwrap();
    assert_eq!(next(&gcs, heartbeat_mode).await, 3, "starts in AUTO");

    let ack = |r: &Received| match &r.message {
        MavMessage::COMMAND_ACK(a) if from_autopilot(r) => Some(a.clone()),
        _ => None,
    };
    gcs.send(&set_mode(Autopilot::ArdupilotCopter, FlightMode::Loiter))
        .await
        .unwrap();
    let a = next(&gcs, ack).await;
    assert_eq!(
        (a.command, a.result),
        (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED)
    );
    assert_eq!((a.target_system, a.target_component), (255, 190));
    next(&gcs, |r| (heartbeat_mode(r) == Some(5)).then_some(())).await;

    gcs.send(&command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 99.0, 0.0))
        .await
        .unwrap();
    assert_eq!(next(&gcs, ack).await.result, MavResult::MAV_RESULT_DENIED);
    gcs.send(&command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, f32::NAN, 0.0))
        .await
        .unwrap();
    assert_eq!(next(&gcs, ack).await.result, MavResult::MAV_RESULT_DENIED);
    gcs.send(&command(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        0.0,
        0.0,
        0.0,
    ))
    .await
    .unwrap();
    let a = next(&gcs, ack).await;
    assert_eq!(
        (a.command, a.result),
        (
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_DENIED
        )
    );
    // A setpoint full of NaN is counted, not flown.
    gcs.send(&setpoint(0, f32::NAN, f32::NAN)).await.unwrap();

    // The deprecated SET_MODE message works too (ArduPilot takes it).
    let back = MavMessage::SET_MODE(SET_MODE_DATA {
        custom_mode: 3,
        target_system: 1,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    });
    gcs.send(&back).await.unwrap();
    next(&gcs, |r| (heartbeat_mode(r) == Some(3)).then_some(())).await;
    stop.send(()).unwrap();
    let report = handle.await.unwrap().unwrap();
    let modes: Vec<&str> = report
        .mode_changes
        .iter()
        .map(|m| m.mode.as_str())
        .collect();
    assert_eq!(modes, ["LOITER", "AUTO"]);
    // Both from 255/190, a ground station's identity.
    assert!(
        report
            .mode_changes
            .iter()
            .all(|m| m.by == ModeChangeBy::GroundStation)
    );
    assert_eq!(report.final_mode, FlightMode::Auto);
    assert_eq!(report.refused_commands, 1);
    assert_eq!(
        (report.setpoints_received, report.setpoints_rejected),
        (1, 1)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn arducopter_guided_follows_setpoints_then_hovers_after_guid_timeout_and_stays_guided() {
    let script: Script = Box::new(|t| {
        let mut out = Vec::new();
        if t == 5_000 {
            out.push(set_mode(Autopilot::ArdupilotCopter, FlightMode::Guided));
        }
        if (5_000..=15_000).contains(&t) {
            // As a real daemon does: the velocity along its plan's heading,
            // which turns at the yaw rate (the copter flies the vector).
            let course = 0.8f32.atan2(0.6) + 0.05 * (t - 5_000) as f32 / 1000.0;
            out.push(setpoint_along(t, 7.0, 0.05, course));
        }
        out
    });
    let options = SitlOptions {
        mission_tail: None,
        encounter: Encounter {
            duration_s: 30.0,
            ..test_encounter()
        },
        ..max_speed(test_encounter())
    };
    let (report, log) = run_with_daemon(options, script, true, u64::MAX).await;
    assert!(report.daemon_seen);
    assert_eq!(report.lockstep_misses, 0);
    // Boundaries 0..=29 s; the run ends with the telemetry of 30 s.
    assert_eq!(report.cas_ticks, 30);
    let changes: Vec<(f64, &str, ModeChangeBy)> = report
        .mode_changes
        .iter()
        .map(|m| (m.t_s, m.mode.as_str(), m.by))
        .collect();
    // Commands stamped T act at T + 100 ms. The script's last setpoint is
    // stamped 15.0 s, but the daemon repeats it at every position until the
    // next step (as a real one streams at 10 Hz): the last one, stamped 15.9 s,
    // acts at 16.0 s. ArduCopter never leaves GUIDED by itself.
    assert_eq!(changes, [(5.1, "GUIDED", ModeChangeBy::Daemon)]);
    assert_eq!(report.final_mode, FlightMode::Guided);
    assert_eq!(report.final_mode_name, "GUIDED");
    assert!((report.guided_s - 24.9).abs() < 1e-9, "{}", report.guided_s);
    assert_eq!(report.engagements.len(), 1);
    // From the last setpoint at 16.0 s to the end at 30 s.
    assert_eq!(report.longest_guided_without_setpoints_ms, 14_000);
    assert_eq!(
        log.acks
            .iter()
            .filter(|(_, a)| a.result == MavResult::MAV_RESULT_ACCEPTED)
            .count(),
        1
    );

    // On the wire: the course through successive positions turns at the
    // commanded 0.05 rad/s, at the commanded 7 m/s.
    let at = |t: u64| {
        log.positions
            .iter()
            .find(|p| p.0 == t)
            .map(|p| p.1)
            .unwrap()
    };
    let course = |t: u64| bearing(at(t), at(t + 1_000));
    // (From 10 s: the first 4 s swing the velocity from the mission's
    // course onto the setpoints' at WPNAV_ACCEL.)
    let rate = wrap_angle(course(15_000) - course(10_000)) / 5.0;
    assert!((rate - 0.05).abs() < 2e-3, "turn rate {rate}");
    let speed = (at(13_000) - at(12_000)).norm();
    assert!((speed - 7.0).abs() < 0.05, "speed {speed}");
    // Setpoints stale (one control period after the last): course and speed
    // held, the turn rate dies away, until GUID_TIMEOUT.
    let held = wrap_angle(course(18_000) - course(17_800)).abs();
    assert!(held < 0.01, "course change while holding {held}");
    let sample = |t: f64| {
        report
            .trajectory
            .iter()
            .find(|s| s.t_s == t)
            .unwrap()
            .clone()
    };
    assert_eq!(sample(17.0).mode, FlightMode::Guided);
    assert!(
        (sample(17.0).turn_rate - 0.05).abs() < 1e-3,
        "still fresh at 17.0 s"
    );
    // The yaw keeps its rate until GUID_TIMEOUT, as ArduCopter's AutoYaw
    // does, and holds after it.
    assert!((sample(19.0).turn_rate - 0.05).abs() < 1e-3);
    assert!((sample(19.0).speed - 7.0).abs() < 0.01, "speed held");
    assert_eq!(sample(20.0).turn_rate, 0.0);
    // 3 s after 16.0 s it brakes at WPNAV_ACCEL (2.5 m/s²), the braking
    // ramping in at PSC_JERK_XY (5 m/s³), and hovers where it stopped,
    // 12 m on, in GUIDED, and stays there (braking from the tick at 19.1 s:
    // 0.625 m/s in the ramp's 0.5 s, 1 m/s in the next 0.4 s).
    assert!(
        (5.2..5.6).contains(&sample(20.0).speed),
        "braking {}",
        sample(20.0).speed
    );
    let stopped = sample(25.0);
    // (The square-root controller's last approach is exponential.)
    assert!(stopped.speed < 0.01, "{}", stopped.speed);
    assert_eq!(stopped.mode, FlightMode::Guided);
    let braked = (stopped.own.position() - sample(19.0).own.position()).norm();
    assert!((11.0..13.5).contains(&braked), "{braked} m");
    let last = report.trajectory.last().unwrap();
    assert!((last.own.position() - stopped.own.position()).norm() < 0.01);
    assert_eq!(last.mode, FlightMode::Guided);
    // The position on the wire says so too.
    assert!((at(29_000) - at(25_000)).norm() < 0.05);
    // GUIDED on a velocity: POSITION_TARGET_LOCAL_NED, not GLOBAL_INT.
    assert!(log.position_targets.is_empty());
}

async fn px4_loss_run(loss: Option<FlightMode>) -> (SitlReport, DaemonLog) {
    let script: Script = Box::new(|t| {
        let mut out = Vec::new();
        if (5_000..=10_000).contains(&t) {
            out.push(setpoint(t, 8.0, -0.03));
        }
        if t == 3_000 || t == 6_000 {
            out.push(set_mode(Autopilot::Px4, FlightMode::Guided));
        }
        out
    });
    let mut options = SitlOptions {
        autopilot: Autopilot::Px4,
        mission_tail: None,
        encounter: Encounter {
            duration_s: 20.0,
            ..test_encounter()
        },
        ..max_speed(test_encounter())
    };
    if let Some(mode) = loss {
        options.px4_offboard_loss_mode = mode;
    }
    run_with_daemon(options, script, false, u64::MAX).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_refuses_offboard_without_setpoints_and_takes_com_obl_rc_act_when_they_stop() {
    let (report, log) = px4_loss_run(None).await;
    let results: Vec<MavResult> = log
        .acks
        .iter()
        .filter(|(_, a)| a.command == MavCmd::MAV_CMD_DO_SET_MODE)
        .map(|(_, a)| a.result)
        .collect();
    assert_eq!(
        results,
        [
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            MavResult::MAV_RESULT_ACCEPTED
        ]
    );
    let changes: Vec<(f64, &str, ModeChangeBy)> = report
        .mode_changes
        .iter()
        .map(|m| (m.t_s, m.mode.as_str(), m.by))
        .collect();
    // Last setpoint acts at 10.1 s; COM_OF_LOSS_T = 1 s later PX4 takes
    // COM_OBL_RC_ACT's default, Position mode, by itself.
    assert_eq!(
        changes,
        [
            (6.1, "OFFBOARD", ModeChangeBy::Daemon),
            (11.2, "POSCTL", ModeChangeBy::Failsafe)
        ]
    );
    assert_eq!(report.final_mode, FlightMode::PositionHold);
    assert_eq!(report.longest_guided_without_setpoints_ms, 1_100);
    let offboard = modes::custom_mode(Autopilot::Px4, FlightMode::Guided).unwrap();
    assert!(
        log.modes.iter().any(|(_, m)| *m == offboard),
        "OFFBOARD in a heartbeat"
    );
    // And it holds position: braked at MPC_ACC_HOR (3 m/s²) from 8 m/s,
    // the braking ramping in at MPC_JERK_AUTO (4 m/s³); centimetres a
    // second are left while the velocity integrator unwinds.
    let last = report.trajectory.last().unwrap();
    assert!(last.speed < 0.05, "{}", last.speed);
    let lost = report.trajectory.iter().find(|s| s.t_s == 11.2).unwrap();
    let d = (last.own.position() - lost.own.position()).norm();
    assert!((12.0..15.0).contains(&d), "{d} m");

    // The kinder choice stays available.
    let (report, _) = px4_loss_run(Some(FlightMode::Auto)).await;
    let changes: Vec<(f64, &str)> = report
        .mode_changes
        .iter()
        .map(|m| (m.t_s, m.mode.as_str()))
        .collect();
    assert_eq!(changes, [(6.1, "OFFBOARD"), (11.2, "MISSION")]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ground_station_takes_over_and_the_daemon_is_told() {
    // The daemon takes over at 5 s and streams until 12 s. At 10 s the pilot
    // puts the aircraft back in AUTO; at 15 s repositions it ("go to
    // location"); at 50 s sends it elsewhere ("fly to here").
    let script: Script = Box::new(|t| {
        let mut out = Vec::new();
        if t == 5_000 {
            out.push(set_mode(Autopilot::ArdupilotCopter, FlightMode::Guided));
        }
        if (5_000..=12_000).contains(&t) {
            out.push(setpoint(t, 8.0, 0.0));
        }
        out
    });
    let (p1, p2) = (Point::new(250.0, 50.0), Point::new(250.0, 150.0));
    let options = SitlOptions {
        mission_tail: None,
        encounter: Encounter {
            duration_s: 80.0,
            ..test_encounter()
        },
        ground_station: GroundStation::new()
            .set_mode(10.0, FlightMode::Auto)
            .reposition(15.0, p1)
            .fly_to(50.0, p2),
        ..max_speed(test_encounter())
    };
    let (report, log) = run_with_daemon(options, script, true, u64::MAX).await;
    let changes: Vec<(f64, &str, ModeChangeBy)> = report
        .mode_changes
        .iter()
        .map(|m| (m.t_s, m.mode.as_str(), m.by))
        .collect();
    // The daemon's setpoints after 10 s change nothing in AUTO.
    assert_eq!(
        changes,
        [
            (5.1, "GUIDED", ModeChangeBy::Daemon),
            (10.0, "AUTO", ModeChangeBy::GroundStation),
            (15.0, "GUIDED", ModeChangeBy::GroundStation),
        ]
    );
    assert_eq!(report.ground_station_commands, 3);
    assert_eq!(report.final_mode, FlightMode::Guided);
    // Flew to the first point, then to the second, and holds there.
    let at = |t: f64| report.trajectory.iter().find(|s| s.t_s == t).unwrap();
    assert!(
        (at(49.0).own.position() - p1).norm() <= 1.5,
        "{:?}",
        at(49.0)
    );
    let last = report.trajectory.last().unwrap();
    assert!((last.own.position() - p2).norm() <= 1.5, "{:?}", last.own);
    assert!(last.speed < 1e-3, "{}", last.speed);
    // Silent in GUIDED from the fly-to at 50 s to the end at 80 s (the
    // reposition at 15 s and the fly-to are guided commands).
    assert_eq!(report.longest_guided_without_setpoints_ms, 35_000);

    // The daemon got every command the ground station sent, as a router
    // forwards it, and the autopilot's answers to 255/190.
    let sent: Vec<(u64, MavCmd)> = log
        .ground_station
        .iter()
        .filter_map(|(t, m)| match m {
            MavMessage::COMMAND_LONG(c) => Some((*t, c.command)),
            MavMessage::COMMAND_INT(c) => Some((*t, c.command)),
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(_) => {
                Some((*t, MavCmd::MAV_CMD_NAV_WAYPOINT))
            }
            _ => None,
        })
        .collect();
    assert_eq!(
        sent,
        [
            (10_100, MavCmd::MAV_CMD_DO_SET_MODE),
            (15_100, MavCmd::MAV_CMD_DO_REPOSITION),
            (50_100, MavCmd::MAV_CMD_NAV_WAYPOINT),
        ]
    );
    let Some(MavMessage::SET_POSITION_TARGET_GLOBAL_INT(target)) = log
        .ground_station
        .iter()
        .map(|(_, m)| m)
        .find(|m| matches!(m, MavMessage::SET_POSITION_TARGET_GLOBAL_INT(_)))
    else {
        panic!("no position target forwarded");
    };
    let frame = test_encounter().local_frame().unwrap();
    let told = frame
        .to_local(
            f64::from(target.lat_int) / 1e7,
            f64::from(target.lon_int) / 1e7,
        )
        .unwrap();
    assert!((told - p2).norm() < 0.05, "{told:?}");
    let to_gcs: Vec<(MavCmd, MavResult)> = log
        .acks
        .iter()
        .filter(|(_, a)| (a.target_system, a.target_component) == (255, 190))
        .map(|(_, a)| (a.command, a.result))
        .collect();
    assert_eq!(
        to_gcs,
        [
            (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
            (
                MavCmd::MAV_CMD_DO_REPOSITION,
                MavResult::MAV_RESULT_ACCEPTED
            ),
        ]
    );
    // In GUIDED on a position target the autopilot streams it.
    let last_target = log.position_targets.last().unwrap();
    assert!(last_target.0 >= 51_000 && (last_target.1 - p2).norm() < 0.05);
    assert!(
        log.position_targets
            .iter()
            .any(|(t, p)| *t < 50_000 && (*p - p1).norm() < 0.05)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn arduplane_guided_flies_its_last_heading_with_no_timeout() {
    let heading = |deg: f32| {
        MavMessage::COMMAND_INT(intentcas::link::dialect::COMMAND_INT_DATA {
            command: MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
            param1: 0.0,
            param2: deg,
            param3: 1.0,
            target_system: 1,
            target_component: 1,
            ..intentcas::link::dialect::COMMAND_INT_DATA::default()
        })
    };
    let script: Script = Box::new(move |t| match t {
        5_000 => vec![set_mode(Autopilot::ArdupilotPlane, FlightMode::Guided)],
        // One heading, due east, and one velocity setpoint (not taken).
        6_000 => vec![heading(90.0), setpoint(t, 8.0, 0.1)],
        _ => Vec::new(),
    });
    let options = SitlOptions {
        autopilot: Autopilot::ArdupilotPlane,
        mission_tail: None,
        encounter: Encounter {
            duration_s: 60.0,
            ..test_encounter()
        },
        ..max_speed(test_encounter())
    };
    let (report, log) = run_with_daemon(options, script, false, u64::MAX).await;
    let changes: Vec<(f64, &str)> = report
        .mode_changes
        .iter()
        .map(|m| (m.t_s, m.mode.as_str()))
        .collect();
    assert_eq!(changes, [(5.1, "GUIDED")]);
    assert_eq!(report.final_mode, FlightMode::Guided);
    assert_eq!(
        (report.setpoints_received, report.setpoints_rejected),
        (1, 1)
    );
    assert!(
        log.acks
            .iter()
            .any(|(_, a)| a.command == MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING
                && a.result == MavResult::MAV_RESULT_ACCEPTED)
    );
    // Still due east 54 s after the only heading command.
    let last = report.trajectory.last().unwrap();
    let east = std::f64::consts::FRAC_PI_2;
    assert!(
        wrap_angle(last.own.heading - east).abs() < 0.01,
        "{:?}",
        last.own
    );
    assert_eq!(report.longest_guided_without_setpoints_ms, 53_900);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn adsb_and_utm_carry_the_true_intruder_positions_in_mavlink_units() {
    let encounter = Encounter {
        duration_s: 40.0,
        ..test_encounter()
    };
    let seed = 7;
    let options = SitlOptions {
        seed,
        mission_tail: None,
        ..max_speed(encounter.clone())
    };
    let (_, log) = run_with_daemon(options, Box::new(|_| Vec::new()), false, u64::MAX).await;
    // The truth, as `intentcas simulate` flies it with the same seed.
    let mut sim = Simulation::new(
        &encounter,
        &ControllerConfig::default(),
        &SimOptions {
            variant: Variant::None,
            seed,
            ..SimOptions::default()
        },
    )
    .unwrap();
    let mut truth = Vec::new();
    while truth.len() < 30 {
        truth.push(
            sim.observations()
                .iter()
                .map(|o| o.state)
                .collect::<Vec<State>>(),
        );
        sim.advance();
    }
    let frame = encounter.local_frame().unwrap();
    let mut checked = 0;
    for (t, a) in &log.adsb {
        let k = (*t / 1000) as usize;
        let Some(states) = truth.get(k) else { continue };
        let i = encounter
            .intruders
            .iter()
            .position(|s| s.icao_address() == Some(a.ICAO_address))
            .expect("ICAO address of an encounter intruder");
        let s = states[i];
        let p = frame
            .to_local(f64::from(a.lat) / 1e7, f64::from(a.lon) / 1e7)
            .unwrap();
        assert!(
            (p - s.position()).norm() < 1.0,
            "t {t} {}: {p} vs {s:?}",
            encounter.intruders[i].id
        );
        let hdg = wrap_heading(s.heading).to_degrees() * 100.0;
        let diff = (f64::from(a.heading) - hdg).abs();
        assert!(
            diff <= 1.0 || diff >= 35_999.0,
            "heading {} cdeg vs {hdg}",
            a.heading
        );
        assert_eq!(a.hor_velocity, 1_000, "10 m/s in cm/s");
        assert_eq!(a.altitude, 300_000, "origin altitude in mm");
        assert_eq!(
            a.altitude_type,
            AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC
        );
        assert!(
            a.flags
                .contains(AdsbFlags::ADSB_FLAGS_VALID_COORDS | AdsbFlags::ADSB_FLAGS_SIMULATED)
        );
        checked += 1;
    }
    assert_eq!(
        checked,
        3 * 30,
        "one report a second from each of 3 intruders"
    );
    assert_eq!(encounter.intruders[2].icao_address(), Some(0xABCDEF));

    // UTM: only the `next` and `route` intruders, from their own system ids.
    let mut systems: Vec<u8> = log.utm.iter().map(|(_, s, _)| *s).collect();
    systems.sort_unstable();
    systems.dedup();
    assert_eq!(systems, [101, 102]);
    for (t, system, u) in log.utm.iter().filter(|(t, _, _)| *t < 30_000) {
        let i = usize::from(*system - 101);
        let spec = &encounter.intruders[i];
        let icao = spec.icao_address().unwrap().to_be_bytes();
        assert_eq!(&u.uas_id[..3], &icao[1..]);
        let s = truth[(*t / 1000) as usize][i];
        let p = frame
            .to_local(f64::from(u.lat) / 1e7, f64::from(u.lon) / 1e7)
            .unwrap();
        assert!((p - s.position()).norm() < 1.0);
        let v = (f64::from(u.vx) / 100.0, f64::from(u.vy) / 100.0);
        assert!(
            (v.0 - 10.0 * s.heading.cos()).abs() < 0.01
                && (v.1 - 10.0 * s.heading.sin()).abs() < 0.01
        );
        // Early on, the next waypoint is the first of the route.
        if *t <= 5_000 {
            let next = frame
                .to_local(f64::from(u.next_lat) / 1e7, f64::from(u.next_lon) / 1e7)
                .unwrap();
            assert!((next - spec.route[0].position()).norm() < 1.0, "{next}");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn free_running_missions_complete_for_every_flavour() {
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let url = format!("udpout:{}", sink.local_addr().unwrap());
    for autopilot in Autopilot::ALL {
        let report = sitl::run_sitl(
            SitlOptions {
                autopilot,
                connect_url: url.clone(),
                ..max_speed(test_encounter())
            },
            std::future::pending::<()>(),
        )
        .await
        .unwrap();
        assert!(report.mission_completed, "{autopilot}");
        assert_eq!(report.stopped_by, StopReason::MissionComplete);
        assert!(!report.daemon_seen);
        let done = report.time_to_complete_s.unwrap();
        let at = report.trajectory.iter().find(|s| s.t_s == done).unwrap();
        let last = encounter_last(&test_encounter());
        assert!(
            at.own.distance_to(&last) <= 50.0,
            "{autopilot}: {:?}",
            at.own
        );
        assert!((report.duration_s - done - 5.0).abs() < 1e-9, "5 s tail");
        // The first waypoint came first: the track passed within 50 m of it.
        let first = test_encounter().ownship.mission[0].position();
        assert!(
            report
                .trajectory
                .iter()
                .any(|s| (s.own.position() - first).norm() <= 50.0)
        );
    }
}

fn encounter_last(e: &Encounter) -> State {
    let w = e.ownship.mission.last().unwrap();
    State::new(w.x, w.y, 0.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lockstepped_run_is_identical_at_any_speedup() {
    // Take over at 20 s, turn right for 15 s, hand back with the mission
    // resumed at its only waypoint.
    let script = || -> Script {
        Box::new(|t| {
            let ap = Autopilot::ArdupilotCopter;
            match t {
                20_000 => vec![set_mode(ap, FlightMode::Guided), setpoint(t, 8.5, 0.08)],
                20_001..=35_000 => vec![setpoint(t, 8.5, if t < 28_000 { 0.08 } else { -0.02 })],
                36_000 => vec![
                    command(MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT, 1.0, 0.0, 0.0),
                    set_mode(ap, FlightMode::Auto),
                ],
                _ => Vec::new(),
            }
        })
    };
    let base = SitlOptions {
        seed: 42,
        ..max_speed(flight::builtin("paper-crossing"))
    };
    let (fast, _) = run_with_daemon(base.clone(), script(), true, u64::MAX).await;
    let (paced, _) = run_with_daemon(
        SitlOptions {
            speedup: Some(25.0),
            ..base
        },
        script(),
        true,
        u64::MAX,
    )
    .await;
    assert_eq!(fast.speedup, None);
    assert_eq!(paced.speedup, Some(25.0));
    assert!(fast.mission_completed && fast.guided_s > 15.0);
    assert_eq!(fast.lockstep_misses, 0);
    let diverged = fast
        .trajectory
        .iter()
        .zip(&paced.trajectory)
        .find(|(a, b)| a != b);
    assert!(diverged.is_none(), "trajectories diverge: {diverged:?}");
    assert_eq!(fast.trajectory.len(), paced.trajectory.len());
    assert_eq!(
        SitlReport {
            trajectory: Vec::new(),
            ..fast.outcome()
        },
        SitlReport {
            trajectory: Vec::new(),
            ..paced.outcome()
        }
    );
    let changes: Vec<(f64, &str)> = fast
        .mode_changes
        .iter()
        .map(|m| (m.t_s, m.mode.as_str()))
        .collect();
    assert_eq!(changes, [(20.1, "GUIDED"), (36.1, "AUTO")]);
    // The avoidance moved the closest approach away from the nominal 2 m.
    assert!(fast.min_separation_m.unwrap() > 10.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_tlog_reads_back_clean_here_and_in_pymavlink() {
    let path = tmp("run.tlog");
    let options = SitlOptions {
        tlog: Some(path.clone()),
        mission_tail: None,
        encounter: Encounter {
            duration_s: 12.0,
            ..test_encounter()
        },
        ..max_speed(test_encounter())
    };
    let script: Script = Box::new(|t| {
        if t >= 2_000 {
            vec![setpoint(t, 8.0, 0.0)]
        } else {
            Vec::new()
        }
    });
    let (report, _) = run_with_daemon(options, script, false, u64::MAX).await;
    assert_eq!(report.tlog.as_deref(), Some(path.as_path()));
    let (entries, stats) = TlogReader::open(&path).unwrap().read_all();
    assert_eq!(
        (stats.bad_crc, stats.skipped_bytes, stats.truncated_tail),
        (0, 0, 0)
    );
    assert_eq!(stats.frames_dropped(), 0);
    let has = |name: &str, system: u32, component: u8| {
        entries.iter().any(|e| {
            e.message.message_name() == name
                && e.header.system_id == system
                && e.header.component_id == component
        })
    };
    assert!(has("HEARTBEAT", 1, 1) && has("GLOBAL_POSITION_INT", 1, 1) && has("ATTITUDE", 1, 1));
    assert!(has("ADSB_VEHICLE", 1, 156) && has("UTM_GLOBAL_POSITION", 101, 1));
    // Received frames are in it too.
    assert!(has("HEARTBEAT", 1, 191) && has("NAMED_VALUE_FLOAT", 1, 191));
    assert!(has("SET_POSITION_TARGET_LOCAL_NED", 1, 191));
    // Stamps are the simulated clock from an epoch: 12 s apart, in order.
    let first = entries.first().unwrap().timestamp_us;
    let last = entries.last().unwrap().timestamp_us;
    assert_eq!(last - first, 12_000_000);

    let python = std::process::Command::new("python3")
        .arg("-c")
        .arg(
            "import sys\n\
             from pymavlink import mavutil\n\
             m = mavutil.mavlink_connection(sys.argv[1])\n\
             n = {}\n\
             while True:\n\
             \x20   msg = m.recv_match()\n\
             \x20   if msg is None: break\n\
             \x20   n[msg.get_type()] = n.get(msg.get_type(), 0) + 1\n\
             print(' '.join(f'{k}={v}' for k, v in sorted(n.items())))\n",
        )
        .arg(&path)
        .output();
    match python {
        Ok(out) if out.status.success() => {
            let text = String::from_utf8_lossy(&out.stdout);
            for name in [
                "HEARTBEAT=",
                "GLOBAL_POSITION_INT=",
                "ADSB_VEHICLE=",
                "SET_POSITION_TARGET_LOCAL_NED=",
            ] {
                assert!(text.contains(name), "pymavlink read: {text}");
            }
            assert!(!text.contains("BAD_DATA"), "pymavlink read: {text}");
        }
        _ => {
            eprintln!("skipped: pymavlink not available (python3 -m pip install pymavlink==2.4.50)")
        }
    }
    let _ = std::fs::remove_file(&path);
}

#[tokio::test]
async fn bad_options_are_refused_before_anything_runs() {
    let bad = [
        SitlOptions {
            latency: Duration::from_secs(1),
            ..max_speed(test_encounter())
        },
        SitlOptions {
            adsb_loss: 1.5,
            ..max_speed(test_encounter())
        },
        SitlOptions {
            speedup: Some(f64::NAN),
            ..max_speed(test_encounter())
        },
        // ArduCopter has no POSCTL.
        SitlOptions {
            ground_station: GroundStation::new().set_mode(3.0, FlightMode::PositionHold),
            ..max_speed(test_encounter())
        },
    ];
    for options in bad {
        assert!(matches!(
            Sitl::bind(options).await,
            Err(SitlError::Option { .. })
        ));
    }
    let url = SitlOptions {
        connect_url: "carrier-pigeon:1".into(),
        ..max_speed(test_encounter())
    };
    assert!(matches!(Sitl::bind(url).await, Err(SitlError::Link(_))));
    let tlog = SitlOptions {
        tlog: Some(PathBuf::from("/nonexistent-dir/x.tlog")),
        ..max_speed(test_encounter())
    };
    assert!(matches!(Sitl::bind(tlog).await, Err(SitlError::Tlog(_))));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_daemon_costs_one_grace_per_step_and_is_counted() {
    let options = SitlOptions {
        lockstep_grace: Duration::from_millis(200),
        mission_tail: None,
        encounter: Encounter {
            duration_s: 8.0,
            ..test_encounter()
        },
        ..max_speed(test_encounter())
    };
    let started = std::time::Instant::now();
    let (report, _) = run_with_daemon(options, Box::new(|_| Vec::new()), false, 3_000).await;
    // CAS_TICK for 0, 1 and 2 s; none for 3..=7 s, each waited for 200 ms.
    assert_eq!((report.cas_ticks, report.lockstep_misses), (3, 5));
    assert_eq!(report.stopped_by, StopReason::Duration);
    assert_eq!(report.duration_s, 8.0);
    let wall = started.elapsed();
    assert!(wall >= Duration::from_millis(1_000), "{wall:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn adsb_loss_noise_and_latency_are_seeded_and_never_move_the_traffic() {
    let encounter = Encounter {
        duration_s: 40.0,
        ..test_encounter()
    };
    let options = |effects: bool| SitlOptions {
        seed: 3,
        mission_tail: None,
        adsb_loss: if effects { 0.3 } else { 0.0 },
        adsb_noise_m: if effects { 20.0 } else { 0.0 },
        adsb_latency: Duration::from_millis(if effects { 2_000 } else { 0 }),
        ..max_speed(encounter.clone())
    };
    let none: Script = Box::new(|_| Vec::new());
    let (clean, clean_log) = run_with_daemon(options(false), none, false, u64::MAX).await;
    let none: Script = Box::new(|_| Vec::new());
    let (noisy, noisy_log) = run_with_daemon(options(true), none, false, u64::MAX).await;
    let none: Script = Box::new(|_| Vec::new());
    let (_, again_log) = run_with_daemon(options(true), none, false, u64::MAX).await;
    assert_eq!(
        clean.trajectory, noisy.trajectory,
        "report effects moved an aircraft"
    );

    let got = noisy_log.adsb.len();
    // Reports at 0..=40 s from 3 intruders.
    assert_eq!(clean_log.adsb.len(), 3 * 41);
    // Delayed 2 s, 39 are due by the end; 30 % are lost.
    assert!((60..100).contains(&got), "{got} reports arrived");
    let key = |log: &DaemonLog| -> Vec<(u64, u32, i32, i32)> {
        log.adsb
            .iter()
            .map(|(t, a)| (*t, a.ICAO_address, a.lat, a.lon))
            .collect()
    };
    assert_eq!(key(&noisy_log), key(&again_log), "same seed, same reports");
    assert!(noisy_log.adsb.iter().all(|(_, a)| a.tslc == 2));
    // Each report is the truth of 2 s earlier plus noise of about 20 m.
    let frame = encounter.local_frame().unwrap();
    let mut errors = Vec::new();
    for (t, a) in &noisy_log.adsb {
        let i = encounter
            .intruders
            .iter()
            .position(|s| s.icao_address() == Some(a.ICAO_address))
            .unwrap();
        assert!(
            *t >= 2_000 && *t % 1_000 == 0,
            "due at whole seconds from 2 s, got {t}"
        );
        let truth = clean
            .trajectory
            .iter()
            .find(|s| s.t_s * 1000.0 == (*t - 2_000) as f64)
            .unwrap();
        let p = frame
            .to_local(f64::from(a.lat) / 1e7, f64::from(a.lon) / 1e7)
            .unwrap();
        errors.push((p - truth.intruders[i].position()).norm());
    }
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    // 2-D error of two 20 m axes: RMS 28 m.
    assert!((18.0..40.0).contains(&rms), "rms {rms}");
}

#[tokio::test]
async fn the_report_is_the_contracts_json() {
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let report = sitl::run_sitl(
        SitlOptions {
            connect_url: format!("udpout:{}", sink.local_addr().unwrap()),
            ..max_speed(flight::builtin("paper-crossing"))
        },
        std::future::pending::<()>(),
    )
    .await
    .unwrap();
    let json = serde_json::to_value(&report).unwrap();
    for key in [
        "scenario",
        "seed",
        "speedup",
        "autopilot",
        "duration_s",
        "min_separation_m",
        "time_of_min_s",
        "rho_m",
        "mission_completed",
        "time_to_complete_s",
        "guided_s",
        "engagements",
        "mode_changes",
        "final_mode",
        "final_mode_name",
        "longest_guided_without_setpoints_ms",
        "ground_station_commands",
        "setpoints_received",
        "collision_reports",
        "lockstep_misses",
        "daemon_seen",
        "per_intruder",
        "tlog",
    ] {
        assert!(json.get(key).is_some(), "missing {key}");
    }
    assert_eq!(json["autopilot"], "ardupilot-copter");
    assert_eq!(json["speedup"], serde_json::Value::Null);
    assert_eq!(json["scenario"], "paper-crossing");
    let intruder = &json["per_intruder"][0];
    for key in ["id", "icao", "min_separation_m", "time_of_min_s"] {
        assert!(intruder.get(key).is_some(), "per_intruder missing {key}");
    }
    assert!(json.get("trajectory").is_none());
    assert_eq!(json["final_mode"], "auto");
    // Nothing avoided: the paper's nominal path loses separation (about 2 m).
    assert!(report.min_separation_m.unwrap() < report.rho_m);
}
