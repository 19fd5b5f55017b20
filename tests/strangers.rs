//! Strangers on the link, end to end (issue 10, items 4 and 5): the daemon
//! in-process on `udpin:127.0.0.1:0` flies a whole `paper-crossing`
//! engagement against the bundled simulator while a third party on another
//! port (or a forger on the autopilot's own endpoint) sends it heartbeats,
//! forged clocks, forged positions, forged mode changes and a flood of
//! `0xFE` garbage. The flight must come out as it does without them.
//!
//! The simulator talks to the daemon through a relay in the test: one UDP
//! socket that forwards both ways, so the daemon sees the relay as the
//! autopilot's endpoint (as on a serial link, which has one endpoint) and
//! the test can both time what the daemon sends the autopilot (wall clock,
//! at the relay) and inject frames from the autopilot's endpoint.
//!
//! Each test says in a comment why it fails on `d4f5092` (before the trusted
//! endpoint and the world's second-message rules).
//!
//! Limitations: the simulator runs at [`SPEEDUP`] times real time, so its
//! guided-silence figure (`longest_guided_without_setpoints_ms`) is vehicle
//! time, a stricter bound than the same gap in wall time; the
//! daemon's heartbeats are timed on the wall clock at the relay.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use intentcas::config::{Autopilot, Config};
use intentcas::daemon::{DaemonReport, RunOptions};
use intentcas::link::dialect::{
    ATTITUDE_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState,
    MavType,
};
use intentcas::link::{MavHeader, MavMessage, MavlinkVersion, frame};
use intentcas::sitl::{Sitl, SitlOptions, SitlReport};
use tokio::net::UdpSocket;

mod flight;

const SCENARIO: &str = "paper-crossing";
/// The simulator's (ArduCopter's) ids.
const AUTOPILOT: (u8, u8) = (1, 1);
/// ArduCopter `custom_mode` numbers (ArduCopter `mode.h`: GUIDED 4, LOITER 5).
const COPTER_GUIDED: u32 = 4;
const COPTER_LOITER: u32 = 5;
/// The longest the simulator may fly guided without a setpoint, ms.
const MAX_SETPOINT_GAP_MS: u64 = 1_000;
/// The longest between two of the daemon's heartbeats at the autopilot, s.
const MAX_HEARTBEAT_GAP: Duration = Duration::from_secs(2);
/// Simulated seconds per wall second: fast enough for five flights within
/// two minutes on two cores, slow enough that the engagement (62 s of
/// vehicle time) lasts the stranger's wall-clock schedule (15 s) and the
/// daemon's 1 Hz heartbeats are counted over a real half-minute.
const SPEEDUP: f64 = 4.0;
/// Longest wait for the first setpoint (the engagement) after the start.
const ENGAGE_WAIT: Duration = Duration::from_secs(60);

/// What the relay saw, with wall-clock arrival times.
#[derive(Default)]
struct Log {
    /// The daemon's heartbeats on their way to the autopilot.
    heartbeats: Vec<Instant>,
    /// The daemon's `SET_POSITION_TARGET_LOCAL_NED`s on their way.
    setpoints: Vec<Instant>,
    /// The autopilot's last position.
    position: Option<GLOBAL_POSITION_INT_DATA>,
}

impl Log {
    fn max_heartbeat_gap(&self) -> Duration {
        max_gap(&self.heartbeats)
    }
}

fn max_gap(times: &[Instant]) -> Duration {
    times
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap_or_default()
}

/// What a stranger task gets: the daemon's address, the relay (to send from
/// the autopilot's endpoint), the relay's log, and whether the flight ended.
#[derive(Clone)]
struct Stage {
    daemon: SocketAddr,
    relay: Arc<UdpSocket>,
    log: Arc<Mutex<Log>>,
    done: Arc<AtomicBool>,
}

impl Stage {
    /// Waits (bounded) for the daemon's first setpoint: the engagement began.
    async fn engaged(&self) -> bool {
        let start = Instant::now();
        while start.elapsed() < ENGAGE_WAIT && !self.done.load(Ordering::Relaxed) {
            if !self.log.lock().unwrap().setpoints.is_empty() {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        false
    }

    fn done(&self) -> bool {
        self.done.load(Ordering::Relaxed)
    }

    /// The vehicle clock, ms: the autopilot's last position's stamp.
    fn vehicle_ms(&self) -> Option<u32> {
        self.position().map(|p| p.time_boot_ms)
    }

    /// Waits (bounded) until the vehicle clock has run `ms` on from now, as
    /// the autopilot's positions pass the relay; false if the flight ended
    /// first. Polled every 10 ms: the flight is on real UDP and the wall
    /// clock, and what ends the wait is the flight, not a timer.
    async fn flown(&self, ms: u32) -> bool {
        let Some(from) = self.vehicle_ms() else {
            return false;
        };
        let start = Instant::now();
        while start.elapsed() < ENGAGE_WAIT && !self.done() {
            if self
                .vehicle_ms()
                .is_some_and(|now| now.wrapping_sub(from) >= ms)
            {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        false
    }

    fn position(&self) -> Option<GLOBAL_POSITION_INT_DATA> {
        self.log.lock().unwrap().position.clone()
    }

    /// Sends `bytes` to the daemon from the autopilot's endpoint.
    async fn send_as_autopilot(&self, bytes: &[u8]) {
        self.relay.send_to(bytes, self.daemon).await.expect("sends");
    }
}

struct Outcome<T> {
    sitl: SitlReport,
    daemon: DaemonReport,
    log: Log,
    stranger: T,
    wall: Duration,
}

/// A stranger that does nothing.
async fn nobody(_: Stage) {}

/// `paper-crossing` as ArduCopter, the simulator through the relay, with
/// `stranger` running alongside; everything to the end.
async fn fly<T, F, Fut>(stranger: F) -> Outcome<T>
where
    F: FnOnce(Stage) -> Fut,
    Fut: Future<Output = T> + Send + 'static,
    T: Send + 'static,
{
    let enc = flight::builtin(SCENARIO);
    // Its own state directory (`flight::daemon_config`).
    let config: Config = flight::daemon_config(&enc, Autopilot::ArdupilotCopter);
    let state = config.daemon.state_dir.clone().expect("a state directory");

    let d = flight::Daemon::start(config, RunOptions::default()).await;
    let daemon_addr = d.addr;

    let relay = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let relay_addr = relay.local_addr().unwrap();
    let log = Arc::new(Mutex::new(Log::default()));
    let done = Arc::new(AtomicBool::new(false));
    let r = tokio::spawn(run_relay(
        Arc::clone(&relay),
        daemon_addr,
        Arc::clone(&log),
        Arc::clone(&done),
    ));
    let stage = Stage {
        daemon: daemon_addr,
        relay,
        log: Arc::clone(&log),
        done: Arc::clone(&done),
    };
    let s = tokio::spawn(stranger(stage));

    let options = SitlOptions {
        autopilot: Autopilot::ArdupilotCopter,
        wait_for_daemon: Some(Duration::from_secs(10)),
        speedup: Some(SPEEDUP),
        ..SitlOptions::new(enc, format!("udpout:{relay_addr}"))
    };
    let started = Instant::now();
    let sitl = Sitl::bind(options)
        .await
        .unwrap()
        .run(std::future::pending::<()>())
        .await
        .expect("the simulator ran");
    let wall = started.elapsed();
    done.store(true, Ordering::Relaxed);
    let stranger = s.await.expect("the stranger did not panic");
    let daemon = d.stop().await;
    r.await.expect("the relay did not panic");
    let _ = std::fs::remove_dir_all(&state);
    let log = std::mem::take(&mut *log.lock().unwrap());
    Outcome {
        sitl,
        daemon,
        log,
        stranger,
        wall,
    }
}

/// Forwards the simulator's datagrams to the daemon and the daemon's to
/// the simulator (the last endpoint that was not the daemon), logging what
/// it passes, until `done`.
async fn run_relay(
    socket: Arc<UdpSocket>,
    daemon: SocketAddr,
    log: Arc<Mutex<Log>>,
    done: Arc<AtomicBool>,
) {
    let mut sim: Option<SocketAddr> = None;
    let mut buf = vec![0u8; 65_536];
    while !done.load(Ordering::Relaxed) {
        let Ok(Ok((n, from))) =
            tokio::time::timeout(Duration::from_millis(100), socket.recv_from(&mut buf)).await
        else {
            continue;
        };
        let datagram = &buf[..n];
        let now = Instant::now();
        if from == daemon {
            {
                let mut log = log.lock().unwrap();
                frame::split_datagram(datagram, |_, layout| match layout.message_id {
                    0 if layout.header.component_id == 191 => log.heartbeats.push(now),
                    84 => log.setpoints.push(now),
                    _ => {}
                });
            }
            if let Some(sim) = sim {
                let _ = socket.send_to(datagram, sim).await;
            }
        } else {
            sim = Some(from);
            {
                let mut log = log.lock().unwrap();
                frame::split_datagram(datagram, |bytes, layout| {
                    if layout.message_id == 33
                        && let Ok(MavMessage::GLOBAL_POSITION_INT(p)) =
                            frame::decode(bytes, &layout)
                    {
                        log.position = Some(p);
                    }
                });
            }
            let _ = socket.send_to(datagram, daemon).await;
        }
    }
}

fn encode(ids: (u8, u8), message: &MavMessage) -> Vec<u8> {
    let header = MavHeader {
        system_id: u32::from(ids.0),
        component_id: ids.1,
        sequence: 0,
    };
    frame::encode(MavlinkVersion::V2, header, message).expect("encodes")
}

fn heartbeat(mavtype: MavType, custom_mode: u32, armed: bool) -> MavMessage {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn forged_clock() -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 0x7FFF_FFFF,
        ..Default::default()
    })
}

/// What every flight here must show, stranger or not: safe, complete, in
/// lockstep, engaged and handed back, never guided without setpoints for
/// more than a second, the daemon's heartbeats at least every 2 s, no
/// clock reset, no stand-down.
fn assert_undisturbed<T>(name: &str, o: &Outcome<T>) {
    let s = &o.sitl;
    let d = &o.daemon;
    let min = s.min_separation_m.expect("traffic");
    println!(
        "{name}: wall {:.1} s, min separation {min:.1} m, engagements {:?}, longest guided without setpoints {} ms (vehicle time), max heartbeat gap {:.3} s (wall), setpoints {}, daemon heartbeats {}, clock resets {}, resumes {}, lone heartbeats {}, stand-downs {}, rejected {}, wrong endpoint {}, discarded bytes {}",
        o.wall.as_secs_f64(),
        s.engagements,
        s.longest_guided_without_setpoints_ms,
        o.log.max_heartbeat_gap().as_secs_f64(),
        s.setpoints_received,
        o.log.heartbeats.len(),
        d.world.clock_resets,
        d.world.clock_resumes,
        d.world.lone_heartbeats,
        d.guidance.stand_downs,
        d.rejected_total,
        d.link.rejected_wrong_endpoint,
        d.link.discarded_bytes,
    );
    assert!(min >= s.rho_m, "{name}: min separation {min:.1} m < rho");
    assert!(s.mission_completed, "{name}: mission not completed");
    assert_eq!(s.lockstep_misses, 0, "{name}: the daemon fell behind");
    assert_eq!(s.refused_commands, 0, "{name}: forbidden command");
    assert!(!s.engagements.is_empty(), "{name}: never engaged");
    assert!(
        d.engagements.iter().all(|e| e.end_s.is_some()),
        "{name}: an engagement was not closed: {:?}",
        d.engagements
    );
    assert!(
        s.longest_guided_without_setpoints_ms <= MAX_SETPOINT_GAP_MS,
        "{name}: guided {} ms without a setpoint",
        s.longest_guided_without_setpoints_ms
    );
    assert!(
        o.log.max_heartbeat_gap() <= MAX_HEARTBEAT_GAP,
        "{name}: {:?} between the daemon's heartbeats",
        o.log.max_heartbeat_gap()
    );
    assert!(
        o.log.heartbeats.len() as f64 >= 0.5 * o.wall.as_secs_f64(),
        "{name}: {} heartbeats in {:?}",
        o.log.heartbeats.len(),
        o.wall
    );
    assert_eq!(d.world.clock_resets, 0, "{name}: the vehicle clock reset");
    assert_eq!(d.world.clock_resumes, 0, "{name}: the vehicle clock jumped");
    assert_eq!(d.guidance.stand_downs, 0, "{name}: stood down");
    assert_eq!(d.guidance.failsafes, 0, "{name}: failsafe");
}

/// As the flight without strangers: the same engagements (count, and each
/// within 2 s) and the same separation (within 5 m; the flights differ only
/// in wall-clock scheduling).
fn assert_as_baseline<T, U>(name: &str, o: &Outcome<T>, base: &Outcome<U>) {
    let (s, b) = (&o.sitl, &base.sitl);
    assert_eq!(
        s.engagements.len(),
        b.engagements.len(),
        "{name}: engagements {:?}, without the stranger {:?}",
        s.engagements,
        b.engagements
    );
    for (e, f) in s.engagements.iter().zip(&b.engagements) {
        assert!(
            (e.start_s - f.start_s).abs() <= 2.0 && (e.end_s - f.end_s).abs() <= 2.0,
            "{name}: engagement {e:?}, without the stranger {f:?}"
        );
    }
    let (m, n) = (s.min_separation_m.unwrap(), b.min_separation_m.unwrap());
    assert!(
        (m - n).abs() <= 5.0,
        "{name}: min separation {m:.1} m, without the stranger {n:.1} m"
    );
}

/// A socket of the stranger's own.
async fn stranger_socket() -> UdpSocket {
    UdpSocket::bind("127.0.0.1:0").await.expect("binds")
}

/// A ground station (255/190) on its own port, heartbeating at 50 Hz for the
/// whole flight, and listening: it must hear nothing. On d4f5092 the `udpin`
/// link replied to the last sender, so the stranger got the daemon's frames
/// (setpoints and heartbeats) and the autopilot missed them whenever the
/// stranger had spoken last.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn third_party_heartbeats_get_nothing_and_change_nothing() {
    let base = fly(nobody).await;
    assert_undisturbed("without strangers", &base);
    let o = fly(|stage: Stage| async move {
        let socket = stranger_socket().await;
        let hb = encode((255, 190), &heartbeat(MavType::MAV_TYPE_GCS, 0, false));
        let mut sent = 0u64;
        let mut heard = 0u64;
        let mut buf = [0u8; 2048];
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        // Bounded: 50 Hz for at most the 120 s of simulated flight.
        for _ in 0..6_000 {
            if stage.done() {
                break;
            }
            tick.tick().await;
            socket.send_to(&hb, stage.daemon).await.expect("sends");
            sent += 1;
            while let Ok((_, _)) = socket.try_recv_from(&mut buf) {
                heard += 1;
            }
        }
        (sent, heard, socket)
    })
    .await;
    // Anything the daemon sent before it stopped is queued by now (loopback
    // delivers within the send), so an empty queue is nothing more to come.
    let (sent, mut heard, socket) = (o.stranger.0, o.stranger.1, &o.stranger.2);
    let mut buf = [0u8; 2048];
    while socket.try_recv_from(&mut buf).is_ok() {
        heard += 1;
    }
    println!("third party: {sent} heartbeats sent, {heard} datagrams heard");
    assert!(sent >= 100, "the stranger sent only {sent}");
    assert_eq!(heard, 0, "the stranger heard the daemon");
    assert_undisturbed("third-party heartbeats", &o);
    assert_as_baseline("third-party heartbeats", &o, &base);
    // The simulator got the daemon's setpoints at >= 5 Hz while guided.
    assert!(o.sitl.setpoints_received as f64 >= 5.0 * o.sitl.guided_s);
}

/// One `ATTITUDE` claiming 1/1 with `time_boot_ms = 0x7FFFFFFF` (24.8 days
/// on), mid-engagement: first from a stranger's port, then, 3 s later, from
/// the autopilot's own endpoint (the relay). Neither resets or moves the
/// vehicle clock, and the setpoints go on. On d4f5092 the first was taken
/// from any endpoint and one message far from the clock was a reboot: the
/// engagement was closed and guidance reset, leaving the simulator guided
/// without setpoints.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_forged_clock_resets_nothing() {
    let o = fly(|stage: Stage| async move {
        if !stage.engaged().await {
            return 0;
        }
        let forged = encode(AUTOPILOT, &forged_clock());
        let socket = stranger_socket().await;
        socket.send_to(&forged, stage.daemon).await.expect("sends");
        // 12 s of flight (3 s of wall time at the speed-up) in between.
        if !stage.flown(12_000).await {
            return 1;
        }
        stage.send_as_autopilot(&forged).await;
        2
    })
    .await;
    assert_eq!(o.stranger, 2, "the flight ended before both were sent");
    assert_undisturbed("forged clock", &o);
    assert!(
        o.daemon.link.rejected_wrong_endpoint >= 1,
        "the stranger's frame was not refused"
    );
}

/// A `GLOBAL_POSITION_INT` 5 km north of the aircraft, stamped 60 s after
/// its last position, mid-engagement, from a stranger's port and then from
/// the autopilot's endpoint: refused both times (no aircraft flies 5 km in
/// 60 s at 9 m/s, and no clock moves 60 s on one message), and the flight
/// goes on as before. On d4f5092 the stranger's copy was taken as the own
/// position (and the clock moved 60 s on it): the plan was solved from 5 km
/// away.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_forged_far_future_position_is_refused() {
    let o = fly(|stage: Stage| async move {
        if !stage.engaged().await {
            return 0;
        }
        let Some(mut p) = stage.position() else {
            return 0;
        };
        // 5 km north: 5000 m / 111 320 m per degree, in 1e-7 degrees.
        p.lat += (5_000.0 / 111_320.0 * 1e7) as i32;
        p.time_boot_ms = p.time_boot_ms.wrapping_add(60_000);
        let forged = encode(AUTOPILOT, &MavMessage::GLOBAL_POSITION_INT(p));
        let socket = stranger_socket().await;
        socket.send_to(&forged, stage.daemon).await.expect("sends");
        // 8 s of flight (2 s of wall time at the speed-up) in between.
        if !stage.flown(8_000).await {
            return 1;
        }
        stage.send_as_autopilot(&forged).await;
        2
    })
    .await;
    assert_eq!(o.stranger, 2, "the flight ended before both were sent");
    assert_undisturbed("forged position", &o);
    assert!(o.daemon.link.rejected_wrong_endpoint >= 1);
    assert!(
        o.daemon.rejected_total >= 1,
        "the autopilot endpoint's copy was not refused"
    );
}

/// Mid-engagement, one `HEARTBEAT` 1/1 in LOITER and one disarmed in GUIDED,
/// from a stranger's port and then from the autopilot's endpoint: the
/// stranger's are refused, the autopilot endpoint's are lone heartbeats no
/// next one confirms; no stand-down, no block, the engagement flies to its
/// end. On d4f5092 one heartbeat in another mode was the pilot taking over
/// (a stand-down) and one disarmed blocked guidance.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_heartbeats_change_nothing() {
    let o = fly(|stage: Stage| async move {
        if !stage.engaged().await {
            return 0;
        }
        let loiter = encode(
            AUTOPILOT,
            &heartbeat(MavType::MAV_TYPE_QUADROTOR, COPTER_LOITER, true),
        );
        let disarmed = encode(
            AUTOPILOT,
            &heartbeat(MavType::MAV_TYPE_QUADROTOR, COPTER_GUIDED, false),
        );
        let socket = stranger_socket().await;
        let mut sent = 0;
        // 6 s of flight (1.5 s of wall time at the speed-up) after each.
        for bytes in [&loiter, &disarmed] {
            socket.send_to(bytes, stage.daemon).await.expect("sends");
            if !stage.flown(6_000).await {
                return sent;
            }
        }
        for bytes in [&loiter, &disarmed] {
            stage.send_as_autopilot(bytes).await;
            sent += 1;
            if !stage.flown(6_000).await {
                return sent;
            }
        }
        sent
    })
    .await;
    assert_eq!(o.stranger, 2, "the flight ended before all were sent");
    assert_undisturbed("forged heartbeats", &o);
    assert!(o.daemon.link.rejected_wrong_endpoint >= 2);
    assert!(
        o.daemon.world.lone_heartbeats >= 1,
        "the autopilot endpoint's heartbeats were not held as lone"
    );
}

/// 60 KB datagrams of `0xFE` (a MAVLink 1 start byte everywhere) at 40 per
/// second for at most 20 s from a stranger's port, from the engagement on:
/// the setpoints and the daemon's heartbeats keep coming. On d4f5092 each
/// such datagram was split by a resync quadratic in its length, taking the
/// receive loop long enough to starve the timers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_fe_starves_nothing() {
    let o = fly(|stage: Stage| async move {
        if !stage.engaged().await {
            return 0u64;
        }
        let socket = stranger_socket().await;
        let garbage = vec![0xFE_u8; 60_000];
        let mut tick = tokio::time::interval(Duration::from_millis(25));
        let mut sent = 0;
        // Bounded: 40 per second for 20 s.
        for _ in 0..800 {
            if stage.done() {
                break;
            }
            tick.tick().await;
            // Loopback can refuse a datagram when the daemon's buffer is
            // full; that is the flood doing its worst, not a test failure.
            if socket.send_to(&garbage, stage.daemon).await.is_ok() {
                sent += 1;
            }
        }
        sent
    })
    .await;
    let s = &o.sitl;
    println!(
        "0xFE flood: {} datagrams of 60 KB sent; longest guided without setpoints {} ms (vehicle time); max wall gap between setpoints at the autopilot {:.3} s (whole flight, unguided stretches included); max gap between the daemon's heartbeats {:.3} s",
        o.stranger,
        s.longest_guided_without_setpoints_ms,
        max_gap(&o.log.setpoints).as_secs_f64(),
        o.log.max_heartbeat_gap().as_secs_f64()
    );
    assert!(o.stranger >= 40, "only {} datagrams sent", o.stranger);
    assert!(
        o.daemon.link.discarded_bytes >= 60_000,
        "no garbage reached the daemon"
    );
    assert_undisturbed("0xFE flood", &o);
}
