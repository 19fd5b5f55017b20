//! The daemon end to end over real UDP on 127.0.0.1 against a small scripted
//! autopilot (ArduCopter-like, lockstepped on CAS_TICK as the contract says):
//! it streams positions and one ADS-B intruder on a collision course, serves
//! a one-waypoint mission, obeys mode commands and setpoints. The daemon
//! must download the mission, engage (GUIDED), stream setpoints at >= 5 Hz
//! with the velocity + yaw-rate mask, send CAS_TICK for every step and hand
//! back once the intruder is gone. Ports come from binding port 0.

use std::time::{Duration, Instant};

use intentcas::config::Config;
use intentcas::daemon;
use intentcas::geo::{Geodetic, LocalFrame};
use intentcas::link::dialect::{
    ADSB_VEHICLE_DATA, AdsbAltitudeType, AdsbFlags, COMMAND_ACK_DATA, GLOBAL_POSITION_INT_DATA,
    HEARTBEAT_DATA, MISSION_COUNT_DATA, MISSION_CURRENT_DATA, MISSION_ITEM_INT_DATA, MavAutopilot,
    MavCmd, MavFrame, MavMissionType, MavModeFlag, MavResult, MavSeverity, MavState, MavType,
    MissionState,
};
use intentcas::link::{Identity, Link, MavMessage};
use intentcas::model::{Point, State, bearing, wrap_angle, wrap_heading};

const ORIGIN: Geodetic = Geodetic::new(47.397_742, 8.545_594, 488.0);
const AUTOPILOT: Identity = Identity {
    system_id: 1,
    component_id: 1,
};
const TICK_MS: u64 = 100;
/// Wall time of one 100 ms physics tick: 10x real time.
const TICK_WALL: Duration = Duration::from_millis(10);
const LOCKSTEP_GRACE: Duration = Duration::from_secs(2);
const WAYPOINT: (f64, f64) = (1500.0, 0.0);
const ICAO: u32 = 0x00A1B2;
/// The intruder is heard until this sim time, then vanishes.
const INTRUDER_UNTIL_MS: u64 = 20_000;
const END_MS: u64 = 40_000;

#[derive(Default, Debug)]
struct Record {
    daemon_heartbeats: u32,
    list_requests: u32,
    item_requests: Vec<u16>,
    mission_acked: bool,
    /// (sim ms, custom mode asked for)
    mode_commands: Vec<(u64, f32)>,
    /// (sim ms, item)
    set_current: Vec<(u64, f32)>,
    /// (sim ms received, time_boot_ms, type mask, frame is LOCAL_NED, vz)
    setpoints: Vec<(u64, u32, u16, bool, f32)>,
    /// Wall time each setpoint arrived.
    setpoint_wall: Vec<Instant>,
    cas_ticks: Vec<u32>,
    collisions: u32,
    /// STATUSTEXTs for the ground station, with their severity.
    status_texts: Vec<(MavSeverity, String)>,
    lockstep_misses: u32,
    /// (sim ms, mode) at every change.
    modes: Vec<(u64, u32)>,
    /// Sim time when the daemon was asked to stop.
    stopped_at: Option<u64>,
    /// How long it took to stop.
    stop_took: Option<Duration>,
}

struct Autopilot {
    link: Link,
    frame: LocalFrame,
    t_ms: u64,
    own: State,
    speed: f64,
    mode: u32,
    setpoint: Option<(f64, f64)>,
    intruder: State,
    record: Record,
}

impl Autopilot {
    fn gpi(&self) -> MavMessage {
        let g = self.frame.from_local(self.own.position()).unwrap();
        let (s, c) = self.own.heading.sin_cos();
        MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: self.t_ms as u32,
            lat: (g.lat_deg * 1e7).round() as i32,
            lon: (g.lon_deg * 1e7).round() as i32,
            alt: (ORIGIN.alt_m * 1000.0) as i32,
            relative_alt: 0,
            vx: (self.speed * c * 100.0).round() as i16,
            vy: (self.speed * s * 100.0).round() as i16,
            vz: 0,
            hdg: (wrap_heading(self.own.heading).to_degrees() * 100.0).round() as u16 % 36_000,
        })
    }

    fn heartbeat(&self) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn adsb(&self) -> MavMessage {
        let g = self.frame.from_local(self.intruder.position()).unwrap();
        MavMessage::ADSB_VEHICLE(ADSB_VEHICLE_DATA {
            ICAO_address: ICAO,
            lat: (g.lat_deg * 1e7).round() as i32,
            lon: (g.lon_deg * 1e7).round() as i32,
            altitude: (ORIGIN.alt_m * 1000.0) as i32,
            heading: (wrap_heading(self.intruder.heading).to_degrees() * 100.0).round() as u16
                % 36_000,
            hor_velocity: 1000,
            ver_velocity: 0,
            flags: AdsbFlags::ADSB_FLAGS_VALID_COORDS
                | AdsbFlags::ADSB_FLAGS_VALID_ALTITUDE
                | AdsbFlags::ADSB_FLAGS_VALID_HEADING
                | AdsbFlags::ADSB_FLAGS_VALID_VELOCITY
                | AdsbFlags::ADSB_FLAGS_SIMULATED,
            squawk: 0,
            altitude_type: AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC,
            callsign: "INTRUDR".into(),
            emitter_type: Default::default(),
            tslc: 0,
        })
    }

    fn item(&self, seq: u16) -> MavMessage {
        let p = if seq == 0 {
            Point::new(0.0, 0.0)
        } else {
            Point::new(WAYPOINT.0, WAYPOINT.1)
        };
        let g = self.frame.from_local(p).unwrap();
        MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
            seq,
            x: (g.lat_deg * 1e7).round() as i32,
            y: (g.lon_deg * 1e7).round() as i32,
            z: 50.0,
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            target_system: 1,
            target_component: 191,
            autocontinue: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..Default::default()
        })
    }

    async fn send(&self, m: &MavMessage) {
        self.link.send(m).await.unwrap();
    }

    async fn handle(&mut self, m: MavMessage, from_daemon: bool) {
        if !from_daemon {
            return;
        }
        match m {
            MavMessage::HEARTBEAT(_) => self.record.daemon_heartbeats += 1,
            MavMessage::MISSION_REQUEST_LIST(_) => {
                self.record.list_requests += 1;
                self.send(&MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                    count: 2,
                    target_system: 1,
                    target_component: 191,
                    mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    opaque_id: 0,
                }))
                .await;
            }
            MavMessage::MISSION_REQUEST_INT(d) => {
                self.record.item_requests.push(d.seq);
                let item = self.item(d.seq);
                self.send(&item).await;
            }
            MavMessage::MISSION_ACK(_) => self.record.mission_acked = true,
            MavMessage::COMMAND_LONG(c) => {
                match c.command {
                    MavCmd::MAV_CMD_DO_SET_MODE => {
                        self.record.mode_commands.push((self.t_ms, c.param2));
                        self.mode = c.param2 as u32;
                        self.record.modes.push((self.t_ms, self.mode));
                    }
                    MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT => {
                        self.record.set_current.push((self.t_ms, c.param1));
                    }
                    other => panic!("the daemon sent {other:?}"),
                }
                self.send(&MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result: MavResult::MAV_RESULT_ACCEPTED,
                    target_system: 1,
                    target_component: 191,
                    ..Default::default()
                }))
                .await;
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                self.record.setpoints.push((
                    self.t_ms,
                    d.time_boot_ms,
                    d.type_mask.bits(),
                    d.coordinate_frame == MavFrame::MAV_FRAME_LOCAL_NED,
                    d.vz,
                ));
                self.record.setpoint_wall.push(Instant::now());
                let v = f64::from(d.vx).hypot(f64::from(d.vy));
                self.setpoint = Some((v, f64::from(d.yaw_rate)));
            }
            MavMessage::NAMED_VALUE_FLOAT(d) => {
                if d.name.to_str().unwrap_or_default() == "CAS_TICK" {
                    self.record.cas_ticks.push(d.time_boot_ms);
                }
            }
            MavMessage::COLLISION(_) => self.record.collisions += 1,
            MavMessage::STATUSTEXT(t) => self
                .record
                .status_texts
                .push((t.severity, t.text.to_str().unwrap_or_default().to_owned())),
            other => panic!("unexpected message from the daemon: {other:?}"),
        }
    }

    /// Serves the link until `deadline` or, when `tick` is given, until the
    /// CAS_TICK of that step arrived.
    async fn serve(&mut self, deadline: Instant, tick: Option<u64>) -> bool {
        loop {
            if let Some(t) = tick {
                if self.record.cas_ticks.iter().any(|&c| u64::from(c) >= t) {
                    return true;
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return tick.is_none();
            }
            if let Ok(Ok(r)) = tokio::time::timeout(deadline - now, self.link.recv_frame()).await {
                let from_daemon = r.header.system_id == 1 && r.header.component_id == 191;
                self.handle(r.message, from_daemon).await;
            }
        }
    }

    fn physics(&mut self) {
        let dt = TICK_MS as f64 / 1000.0;
        let (v, u) = if self.mode == 4 {
            let (v, u) = self.setpoint.unwrap_or((self.speed, 0.0));
            (v.clamp(6.0, 9.0), u.clamp(-0.1, 0.1))
        } else {
            let goal = Point::new(WAYPOINT.0, WAYPOINT.1);
            let error = wrap_angle(bearing(self.own.position(), goal) - self.own.heading);
            (8.0, (error / dt).clamp(-0.1, 0.1))
        };
        self.speed = v;
        let (s, c) = self.own.heading.sin_cos();
        self.own = State::new(
            self.own.x + v * c * dt,
            self.own.y + v * s * dt,
            self.own.heading + u * dt,
        );
        let (s, c) = self.intruder.heading.sin_cos();
        self.intruder.x += 10.0 * c * dt;
        self.intruder.y += 10.0 * s * dt;
    }
}

/// A link outage: from sim time `at_ms` the autopilot says nothing for
/// `wall` (it still listens), then comes back in AUTO, as an autopilot that
/// lost its setpoints would. With `heartbeats` it keeps sending those, once a
/// second, and only its positions stop (a lost GPS fix, not a lost link).
#[derive(Clone, Copy)]
struct Outage {
    at_ms: u64,
    wall: Duration,
    heartbeats: bool,
}

struct Flight {
    record: Record,
    report: daemon::DaemonReport,
    outage_window: Option<(Instant, Instant)>,
}

/// Flies until sim time `end_ms`, then stops the daemon and serves the link
/// until it has returned.
async fn fly(outage: Option<Outage>, end_ms: u64) -> Flight {
    let link = Link::connect("udpin:127.0.0.1:0", AUTOPILOT).await.unwrap();
    let port = link.local_addr().unwrap().port();
    let mut config = Config::default();
    config.link.connect = format!("udpout:127.0.0.1:{port}");
    config.link.mission_timeout_s = 0.5;
    config.traffic.track_timeout_s = 3.0;
    config.guidance.clear_steps = 3;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let daemon = tokio::spawn(daemon::run(config, async {
        let _ = stopped.await;
    }));

    let mut ap = Autopilot {
        link,
        frame: LocalFrame::new(ORIGIN).unwrap(),
        t_ms: 0,
        own: State::new(0.0, 0.0, 0.0),
        speed: 8.0,
        mode: 3,
        setpoint: None,
        // Crossing from the east: it reaches the own path when we do.
        intruder: State::new(200.0, 250.0, -std::f64::consts::FRAC_PI_2),
        record: Record::default(),
    };
    // The daemon speaks first (udpout); udpin can answer once it has.
    let wait = Instant::now() + Duration::from_secs(10);
    while ap.record.daemon_heartbeats == 0 {
        assert!(Instant::now() < wait, "no heartbeat from the daemon");
        ap.serve(Instant::now() + Duration::from_millis(50), None)
            .await;
    }

    let mut outage_window = None;
    while ap.t_ms <= end_ms {
        let t = ap.t_ms;
        if let Some(o) = outage.filter(|o| o.at_ms == t) {
            let start = Instant::now();
            while start.elapsed() < o.wall {
                if o.heartbeats {
                    ap.send(&ap.heartbeat()).await;
                }
                let chunk = (start + o.wall).min(Instant::now() + Duration::from_secs(1));
                ap.serve(chunk, None).await;
            }
            outage_window = Some((start, Instant::now()));
            ap.mode = 3;
            ap.record.modes.push((t, 3));
        }
        if t % 1000 == 0 {
            ap.send(&ap.heartbeat()).await;
            ap.send(&MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
                seq: 1,
                total: 1,
                mission_state: MissionState::MISSION_STATE_ACTIVE,
                ..Default::default()
            }))
            .await;
            if t < INTRUDER_UNTIL_MS {
                ap.send(&ap.adsb()).await;
            }
        }
        ap.send(&ap.gpi()).await;
        let deadline = Instant::now() + TICK_WALL;
        ap.serve(deadline, None).await;
        // Lockstep: not past T + 100 ms before the daemon's CAS_TICK for T.
        if t % 1000 == 100 {
            let step = t - 100;
            if !ap.serve(Instant::now() + LOCKSTEP_GRACE, Some(step)).await {
                ap.record.lockstep_misses += 1;
            }
        }
        ap.physics();
        ap.t_ms += TICK_MS;
    }
    // Let the last messages in, then stop the daemon, still answering it
    // (it may hand back first).
    ap.serve(Instant::now() + Duration::from_millis(200), None)
        .await;
    ap.record.stopped_at = Some(ap.t_ms);
    stop.send(()).unwrap();
    let stopping = Instant::now();
    while !daemon.is_finished() {
        assert!(
            stopping.elapsed() < Duration::from_secs(10),
            "the daemon stops when asked"
        );
        ap.send(&ap.heartbeat()).await;
        ap.serve(Instant::now() + Duration::from_millis(100), None)
            .await;
    }
    ap.record.stop_took = Some(stopping.elapsed());
    let report = daemon.await.unwrap().expect("the daemon ran");
    Flight {
        record: ap.record,
        report,
        outage_window,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn daemon_downloads_engages_streams_ticks_and_hands_back_over_udp() {
    let Flight { record, report, .. } = fly(None, END_MS).await;
    let r = &record;
    eprintln!(
        "modes {:?}, set_current {:?}, {} setpoints, {} collisions, report {}",
        r.modes,
        r.set_current,
        r.setpoints.len(),
        r.collisions,
        serde_json::to_string(&report).unwrap()
    );

    // The mission was downloaded with the mission protocol.
    assert!(r.list_requests >= 1);
    assert!(
        r.item_requests.contains(&0) && r.item_requests.contains(&1),
        "{:?}",
        r.item_requests
    );
    assert!(r.mission_acked);
    assert_eq!(report.missions.own_items, 1);

    // Engaged: GUIDED asked for, then AUTO at the active item after the
    // intruder was gone.
    let guided = r
        .mode_commands
        .iter()
        .find(|(_, m)| *m == 4.0)
        .expect("GUIDED")
        .0;
    let auto = r
        .mode_commands
        .iter()
        .find(|(_, m)| *m == 3.0)
        .expect("AUTO")
        .0;
    assert!(guided < INTRUDER_UNTIL_MS, "engaged at {guided} ms");
    assert!(
        auto > INTRUDER_UNTIL_MS,
        "handed back at {auto} ms, after the intruder left"
    );
    assert!(
        r.set_current
            .iter()
            .any(|&(t, seq)| seq == 1.0 && t <= auto)
    );
    assert!(r.collisions > 0);

    // Setpoints: the right mask and frame, at >= 5 Hz of vehicle time while guided.
    assert!(!r.setpoints.is_empty());
    for &(_, _, mask, local, vz) in &r.setpoints {
        assert_eq!(mask, 0x05C7);
        assert!(local);
        assert_eq!(vz, 0.0);
    }
    let stamps: Vec<u64> = r
        .setpoints
        .iter()
        .map(|s| u64::from(s.1))
        .filter(|&s| s >= guided && s <= auto)
        .collect();
    let gaps = stamps.windows(2).map(|w| w[1].saturating_sub(w[0]));
    let worst = gaps.max().unwrap_or(u64::MAX);
    assert!(
        worst <= 200,
        "largest gap between setpoints {worst} ms of vehicle time"
    );
    let rate = stamps.len() as f64 / ((auto - guided) as f64 / 1000.0);
    assert!(rate >= 5.0, "setpoint rate {rate} Hz");

    // A CAS_TICK for every step, in order, and no lockstep miss.
    let expected: Vec<u32> = (0..=END_MS / 1000 - 1).map(|k| (k * 1000) as u32).collect();
    let ticks: Vec<u32> = r
        .cas_ticks
        .iter()
        .copied()
        .filter(|&t| u64::from(t) < END_MS)
        .collect();
    assert_eq!(ticks, expected, "one CAS_TICK per control step");
    assert_eq!(r.lockstep_misses, 0);

    // The daemon's own account agrees.
    assert!(!report.engagements.is_empty());
    let e = report.engagements[0];
    assert!(e.end_s.is_some(), "{e:?}");
    assert!(report.control_steps >= END_MS / 1000);
    assert!(report.solves > 0);
    assert!(report.setpoint_latency_ms.max > 0.0);
    assert_eq!(
        r.modes.last().map(|m| m.1),
        Some(3),
        "the mission flies again"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_link_stops_the_stream_and_the_daemon_takes_over_again_when_it_returns() {
    let outage = Outage {
        at_ms: 8_500,
        wall: Duration::from_millis(4_500),
        heartbeats: false,
    };
    let Flight {
        record,
        report,
        outage_window,
    } = fly(Some(outage), END_MS).await;
    let r = &record;
    let (start, end) = outage_window.expect("the outage happened");
    // Engaged before the outage.
    let first_guided = r.mode_commands.iter().find(|(_, m)| *m == 4.0).unwrap().0;
    assert!(first_guided < outage.at_ms);
    // Within LINK_LOSS_TIMEOUT of the silence the stream stops, and stays
    // stopped until the autopilot speaks again.
    let quiet_from = start + daemon::LINK_LOSS_TIMEOUT + Duration::from_millis(200);
    let during: Vec<_> = r
        .setpoint_wall
        .iter()
        .filter(|&&w| w >= quiet_from && w < end)
        .collect();
    assert!(
        during.is_empty(),
        "{} setpoints while the link was lost",
        during.len()
    );
    assert_eq!(report.link_losses, 1);
    assert_eq!(report.position_losses, 0, "heartbeats stopped too");
    // Back, in AUTO with the intruder still there: GUIDED again, streaming again.
    let again = r
        .mode_commands
        .iter()
        .find(|&&(t, m)| m == 4.0 && t >= outage.at_ms)
        .expect("takes control again after the outage");
    let after = r.setpoints.iter().filter(|s| s.0 > again.0).count();
    assert!(after > 20, "{after} setpoints after the link returned");
    // And still hands back in the end.
    assert_eq!(r.modes.last().map(|m| m.1), Some(3));
    assert!(report.engagements.iter().all(|e| e.end_s.is_some()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn positions_stopping_while_heartbeats_go_on_is_told_apart_from_a_lost_link() {
    let outage = Outage {
        at_ms: 8_500,
        wall: Duration::from_millis(4_500),
        heartbeats: true,
    };
    let Flight { record, report, .. } = fly(Some(outage), END_MS).await;
    // The same stand-down: nothing to steer from, so no setpoints.
    assert_eq!(report.link_losses, 1);
    assert_eq!(report.position_losses, 1);
    // And the same recovery.
    assert!(
        record
            .mode_commands
            .iter()
            .any(|&(t, m)| m == 4.0 && t >= outage.at_ms),
        "takes control again once positions return"
    );
    assert_eq!(record.modes.last().map(|m| m.1), Some(3));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_while_in_control_hands_back_first() {
    let Flight { record, report, .. } = fly(None, 10_000).await;
    let r = &record;
    let stopped = r.stopped_at.unwrap();
    assert!(
        r.mode_commands
            .iter()
            .any(|&(t, m)| m == 4.0 && t < stopped),
        "engaged before"
    );
    let resume = r
        .set_current
        .iter()
        .find(|&&(t, _)| t >= stopped)
        .expect("mission item set");
    assert_eq!(resume.1, 1.0);
    let auto = r
        .mode_commands
        .iter()
        .find(|&&(t, m)| m == 3.0 && t >= stopped);
    assert!(
        auto.is_some(),
        "AUTO asked for at shutdown: {:?}",
        r.mode_commands
    );
    assert_eq!(r.modes.last().map(|m| m.1), Some(3));
    // It returned once the heartbeat showed AUTO, not after the full wait.
    assert!(
        r.stop_took.unwrap() < daemon::SHUTDOWN_HANDBACK_WAIT,
        "{:?}",
        r.stop_took
    );
    assert_eq!(report.engagements.len(), 1);
    assert!(report.engagements[0].end_s.is_some());
}
