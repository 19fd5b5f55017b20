//! End to end, the daemon against the simulator: the pilot keeps authority,
//! and every way the setpoint stream can fail ends out of the guided mode in
//! `guidance.on_failure`'s mode (issue 10, items 1-3).
//!
//! One encounter throughout, `paper-crossing`, whose engagement starts at
//! about 9-10 s of simulated time for every flavour; faults come at
//! [`FAULT_S`], while engaged, and runs stop a few seconds after the
//! failsafe can have shown.
//!
//! - Authority and failsafe runs fly in-process on a paused clock
//!   (`sitl::flight`): every timer of the daemon (the failsafe's
//!   `guidance.failsafe_after_s`, 2 s, its heartbeat, the link watch) and
//!   the shutdown at [`FAULT_S`] run on virtual time at speed-up 1, as fast
//!   as the machine goes and the same every run. The bound on the
//!   longest guided silence, 5 s, leaves `failsafe_after_s` (2 s), a
//!   heartbeat period (1 s) for the mode to show and a retry (1 s) of slack.
//! - The SIGKILL runs kill the daemon binary, a child process on loopback
//!   UDP and the wall clock: the kill waits, polling, for the flight to be
//!   [`FAULT_S`] in with the daemon holding control.
//! - For a total link outage the daemon cannot act until the link returns,
//!   so the bound is measured from the link's return (`until_s`) to the
//!   autopilot's exit from the guided mode in `mode_changes`.
//!
//! On the old main (d4f5092) these fail: the daemon had no failsafe of its
//! own (an ArduCopter stayed in GUIDED, hovering after `GUID_TIMEOUT`, an
//! ArduPlane loitered in GUIDED for ever), re-requested GUIDED over the
//! pilot's AUTO and streamed over a ground station's target, and the
//! simulator had neither outages, reboots nor LAND.

mod flight;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use intentcas::config::{Autopilot, Config, FailureAction};
use intentcas::daemon::{RunOptions, SolverFault};
use intentcas::link::dialect::{MavCmd, MavSeverity};
use intentcas::link::{MavMessage, frame};
use intentcas::model::Point;
use intentcas::mpc::{Fault, FaultKind};
use intentcas::sitl::flight::{self as sitl_flight, FlightOptions};
use intentcas::sitl::{
    FlightMode, GroundStation, ModeChangeBy, Outage, OutageKind, Sitl, SitlOptions, SitlReport,
};
use intentcas::tlog::TlogReader;

/// When the fault starts, simulated s: a few seconds into the engagement.
const FAULT_S: f64 = 14.0;
/// How long a fault-free run goes on after the fault, s: the failsafe's
/// worst case (5 s) with a margin.
const AFTER_S: f64 = 9.0;
/// The documented bound on a guided silence where the daemon can act, ms.
const SILENCE_BOUND_MS: u64 = 5_000;
/// A ground station's target wins within this long: the forwarded copy
/// reaches the daemon within a control step.
const STAND_DOWN_S: f64 = 1.0;

fn temp_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("authority-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// The encounter, stopped `until_s` in.
fn encounter(until_s: f64) -> intentcas::encounter::Encounter {
    let mut enc = flight::builtin("paper-crossing");
    enc.duration_s = until_s;
    enc
}

/// One flight to fly, on a thread of its own.
type Job<'a, T> = Box<dyn FnOnce() -> T + Send + 'a>;

/// Every job at once, each on a thread of its own (an in-process flight
/// has a runtime of its own); their results in order.
fn in_parallel<T: Send>(jobs: Vec<Job<'_, T>>) -> Vec<T> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = jobs.into_iter().map(|job| scope.spawn(job)).collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("the flight did not panic"))
            .collect()
    })
}

/// The daemon's configuration for `autopilot`, with a state directory of its own.
fn config(name: &str, autopilot: Autopilot) -> Config {
    let mut c = flight::daemon_config(&encounter(1.0), autopilot);
    c.daemon.state_dir = Some(temp_dir(name));
    c
}

/// The mode `on_failure` asks of the flavour.
fn failure_mode(action: FailureAction) -> FlightMode {
    match action {
        FailureAction::Resume => FlightMode::Auto,
        FailureAction::Loiter => FlightMode::Loiter,
        FailureAction::Rtl => FlightMode::Rtl,
        FailureAction::Land => FlightMode::Land,
    }
}

fn changes(s: &SitlReport) -> Vec<(f64, String, ModeChangeBy)> {
    s.mode_changes
        .iter()
        .map(|m| (m.t_s, m.mode.clone(), m.by))
        .collect()
}

/// The daemon took the guided mode before `t_s`.
fn engaged_before(s: &SitlReport, t_s: f64) -> bool {
    s.mode_changes
        .iter()
        .any(|m| m.flight_mode == FlightMode::Guided && m.by == ModeChangeBy::Daemon && m.t_s < t_s)
}

/// The first change out of the guided mode at or after `t_s`.
fn first_exit_after(s: &SitlReport, t_s: f64) -> Option<&intentcas::sitl::ModeChange> {
    s.mode_changes
        .iter()
        .find(|m| m.t_s >= t_s && m.flight_mode != FlightMode::Guided)
}

/// Every message the daemon (component 191) sent, with its simulated time, s.
fn daemon_messages(tlog: &Path) -> Vec<(f64, MavMessage)> {
    let entries: Vec<_> = TlogReader::open(tlog).expect("the tlog").collect();
    let Some(t0) = entries.iter().map(|e| e.timestamp_us).min() else {
        return Vec::new();
    };
    entries
        .into_iter()
        .filter(|e| e.header.component_id == intentcas::sitl::DAEMON_COMPONENT_ID)
        .map(|e| ((e.timestamp_us - t0) as f64 / 1e6, e.message))
        .collect()
}

/// A command that steers the guided mode: a setpoint, or ArduPlane's
/// heading and speed commands.
fn is_guided_command(m: &MavMessage) -> bool {
    match m {
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)
        | MavMessage::SET_POSITION_TARGET_GLOBAL_INT(_) => true,
        MavMessage::COMMAND_LONG(c) => matches!(
            c.command,
            MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING | MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED
        ),
        MavMessage::COMMAND_INT(c) => matches!(
            c.command,
            MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING | MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED
        ),
        _ => false,
    }
}

// ---------------------------------------------------------------- authority

/// One run in-process with a ground station's `script`; the report and the
/// daemon's messages.
fn with_pilot(
    name: &str,
    autopilot: Autopilot,
    script: GroundStation,
) -> (SitlReport, Vec<(f64, MavMessage)>) {
    let tlog = temp_dir(&format!("{name}-tlog")).join("run.tlog");
    let mut o = FlightOptions::new(encounter(FAULT_S + AFTER_S));
    o.sitl.autopilot = autopilot;
    o.sitl.ground_station = script;
    o.sitl.tlog = Some(tlog.clone());
    let f = sitl_flight::fly_in_process(o).expect("flies");
    (f.sitl, daemon_messages(&tlog))
}

/// The pilot's AUTO mid-engagement: no GUIDED asked for after it, COLLISION
/// still sent, a WARNING said.
fn assert_pilot_auto_obeyed(ap: Autopilot, s: &SitlReport, sent: &[(f64, MavMessage)]) {
    let log = changes(s);
    assert!(
        engaged_before(s, FAULT_S),
        "{ap}: not engaged at the pilot's AUTO: {log:?}"
    );
    let auto = s
        .mode_changes
        .iter()
        .find(|m| m.by == ModeChangeBy::GroundStation)
        .unwrap_or_else(|| panic!("{ap}: the pilot's AUTO never took: {log:?}"));
    assert_eq!(auto.flight_mode, FlightMode::Auto, "{ap}: {log:?}");
    assert!(
        !s.mode_changes
            .iter()
            .any(|m| m.t_s > auto.t_s && m.by == ModeChangeBy::Daemon),
        "{ap}: the daemon changed the mode after the pilot's AUTO: {log:?}"
    );
    assert_eq!(s.final_mode, FlightMode::Auto, "{ap}: {log:?}");
    assert!(
        sent.iter()
            .any(|(t, m)| *t > auto.t_s + STAND_DOWN_S && matches!(m, MavMessage::COLLISION(_))),
        "{ap}: no COLLISION after the pilot's AUTO"
    );
    assert!(
        sent.iter().any(|(t, m)| *t >= auto.t_s
            && matches!(m, MavMessage::STATUSTEXT(st) if st.severity == MavSeverity::MAV_SEVERITY_WARNING)),
        "{ap}: no STATUSTEXT WARNING on standing down"
    );
    assert!(
        !sent
            .iter()
            .any(|(t, m)| *t > auto.t_s + STAND_DOWN_S && is_guided_command(m)),
        "{ap}: still steering after the pilot's AUTO"
    );
}

/// A ground station's target mid-engagement: no guided command from the
/// daemon a control step after it.
fn assert_target_not_streamed_over(
    ap: Autopilot,
    s: &SitlReport,
    sent: &[(f64, MavMessage)],
    at_s: f64,
) {
    let log = changes(s);
    assert!(
        engaged_before(s, at_s),
        "{ap}: not engaged at the target: {log:?}"
    );
    assert!(
        s.ground_station_commands >= 1,
        "{ap}: the target was never sent"
    );
    let late: Vec<f64> = sent
        .iter()
        .filter(|(t, m)| *t > at_s + STAND_DOWN_S && is_guided_command(m))
        .map(|(t, _)| *t)
        .collect();
    assert!(
        late.is_empty(),
        "{ap}: steered over the ground station's target at {late:?}"
    );
    assert!(
        !s.mode_changes
            .iter()
            .any(|m| m.t_s > at_s && m.by == ModeChangeBy::Daemon),
        "{ap}: the daemon changed the mode after the ground station's target: {log:?}"
    );
}

#[test]
fn the_pilot_and_a_ground_station_keep_authority() {
    use Autopilot::{ArdupilotCopter as Copter, ArdupilotPlane as Plane, Px4};
    let to = Point::new(300.0, 200.0);
    let auto = || GroundStation::new().set_mode(FAULT_S, FlightMode::Auto);
    let runs: Vec<(&str, Autopilot, GroundStation)> = vec![
        ("auto-copter", Copter, auto()),
        ("auto-px4", Px4, auto()),
        ("auto-plane", Plane, auto()),
        (
            "flyto-copter",
            Copter,
            GroundStation::new().fly_to(FAULT_S, to),
        ),
        (
            "repos-copter",
            Copter,
            GroundStation::new().reposition(FAULT_S, to),
        ),
        ("flyto-px4", Px4, GroundStation::new().fly_to(FAULT_S, to)),
        (
            "repos-plane",
            Plane,
            GroundStation::new().reposition(FAULT_S, to),
        ),
    ];
    let done = in_parallel(
        runs.iter()
            .map(|(name, ap, script)| {
                let script = script.clone();
                Box::new(move || with_pilot(name, *ap, script))
                    as Job<'_, (SitlReport, Vec<(f64, MavMessage)>)>
            })
            .collect(),
    );
    for ((name, ap, _), (s, sent)) in runs.iter().zip(&done) {
        if name.starts_with("auto") {
            assert_pilot_auto_obeyed(*ap, s, sent);
        } else {
            assert_target_not_streamed_over(*ap, s, sent, FAULT_S);
        }
    }
}

// ---------------------------------------------------------------- failsafes

/// A fault while engaged.
#[derive(Debug, Clone, Copy, PartialEq)]
enum FaultCase {
    /// Both directions silent over `[FAULT_S, FAULT_S + s)`.
    Link(f64),
    /// No own position over `[FAULT_S, FAULT_S + s)`.
    Position(f64),
    /// The autopilot reboots at `FAULT_S`.
    Reboot,
    /// The daemon's shutdown future completes at about `FAULT_S`.
    Shutdown,
    /// Every solve from about `FAULT_S` on dies (its thread panics): no plan.
    SolverCrash,
}

/// One failsafe run in-process on a paused clock; the simulator's report.
fn with_fault(autopilot: Autopilot, fault: FaultCase, on_failure: FailureAction) -> SitlReport {
    let mut until_s = FAULT_S + AFTER_S;
    if let FaultCase::Link(s) | FaultCase::Position(s) = fault {
        until_s += s;
    }
    let mut o = FlightOptions::new(encounter(until_s));
    o.config.guidance.on_failure = on_failure;
    o.sitl.autopilot = autopilot;
    if fault == FaultCase::SolverCrash {
        // A solve runs at every 1 s step from the first (the intruder is
        // heard from the start): solve number FAULT_S is at about FAULT_S.
        o.run = RunOptions {
            solver_fault: Some(SolverFault {
                fault: Fault {
                    after_qps: 0,
                    kind: FaultKind::Crash,
                },
                every: 1,
                from: FAULT_S as u64,
            }),
            ..RunOptions::default()
        };
    }
    match fault {
        FaultCase::Link(s) => {
            o.sitl.outages = vec![Outage::new(OutageKind::Link, FAULT_S, FAULT_S + s)]
        }
        FaultCase::Position(s) => {
            o.sitl.outages = vec![Outage::new(OutageKind::Position, FAULT_S, FAULT_S + s)]
        }
        FaultCase::Reboot => o.sitl.reboot_at_s = Some(FAULT_S),
        FaultCase::Shutdown => {
            // On the runtime's (virtual) clock: the simulator's clock
            // started within a heartbeat of the flight, so this lands
            // about FAULT_S into it, well inside the engagement.
            o.stop_daemon_after = Some(Duration::from_secs_f64(FAULT_S));
            // Without a daemon every control boundary would wait the whole grace.
            o.sitl.lockstep_grace = Duration::from_millis(200);
        }
        FaultCase::SolverCrash => {}
    }
    let s = sitl_flight::fly_in_process(o).expect("flies").sitl;
    if fault == FaultCase::Shutdown {
        // The daemon did go: the simulator's lockstep missed it after.
        assert!(
            s.lockstep_misses > 0,
            "{autopilot}: the daemon was never shut down"
        );
    }
    s
}

/// What the run must show: engaged before the fault, out of the guided mode
/// in `expected` after it, within the bound. Returns the measured silence,
/// ms.
fn assert_failsafe(
    what: &str,
    fault: FaultCase,
    s: &SitlReport,
    expected: FlightMode,
    by: ModeChangeBy,
) -> u64 {
    let log = changes(s);
    // A shutdown is timed on the runtime's clock, which runs a little ahead
    // of the simulator's (it starts once the daemon is heard); a kill waits
    // for the simulator's clock but lands a poll or so after it.
    // The solver fault is counted in solves, about one a second.
    let from_s = if matches!(fault, FaultCase::Shutdown | FaultCase::SolverCrash) {
        FAULT_S - 2.0
    } else {
        FAULT_S
    };
    assert!(
        engaged_before(s, from_s),
        "{what}: not engaged at the fault: {log:?}"
    );
    // PX4 may leave OFFBOARD first by itself (COM_OF_LOSS_T, 1 s, then
    // COM_OBL_RC_ACT): the daemon's failsafe then still asks for its mode.
    // Either way no guided mode comes between the fault and that mode.
    let first = first_exit_after(s, from_s)
        .unwrap_or_else(|| panic!("{what}: never left the guided mode: {log:?}"));
    let exit = s
        .mode_changes
        .iter()
        .find(|m| m.t_s >= first.t_s && m.flight_mode == expected)
        .unwrap_or_else(|| panic!("{what}: never in {expected:?}: {log:?}"));
    assert!(
        !s.mode_changes
            .iter()
            .any(|m| m.t_s > first.t_s && m.t_s < exit.t_s && m.flight_mode == FlightMode::Guided),
        "{what}: guided again before the failsafe's mode: {log:?}"
    );
    assert_eq!(exit.flight_mode, expected, "{what}: {log:?}");
    assert_eq!(exit.by, by, "{what}: {log:?}");
    // The failsafe hands the aircraft back; once the stream can go on
    // again (the link or position is back, a new daemon runs) the same
    // conflict may engage again, which is not a failure. The run must end
    // in the failsafe's mode or back under control.
    assert!(
        s.final_mode == expected || s.final_mode == FlightMode::Guided,
        "{what}: ended in {:?}: {log:?}",
        s.final_mode
    );
    let silence = match fault {
        // The daemon cannot act while nothing gets through: measured from
        // the link's return to the exit.
        FaultCase::Link(out_s) => {
            let back = FAULT_S + out_s;
            ((exit.t_s - back).max(0.0) * 1000.0).round() as u64
        }
        _ => s.longest_guided_without_setpoints_ms,
    };
    assert!(
        silence <= SILENCE_BOUND_MS,
        "{what}: {silence} ms in the guided mode without setpoints: {log:?}"
    );
    eprintln!(
        "{what}: silence {silence} ms, longest {} ms, exit {:.1} s",
        s.longest_guided_without_setpoints_ms, exit.t_s
    );
    silence
}

#[test]
fn every_failsafe_path_hands_an_arducopter_to_its_mission() {
    let ap = Autopilot::ArdupilotCopter;
    let resume = FailureAction::Resume;
    let runs = [
        (FaultCase::Link(6.0), resume),
        (FaultCase::Position(8.0), resume),
        (FaultCase::Reboot, resume),
        (FaultCase::Shutdown, resume),
        (FaultCase::Position(8.0), FailureAction::Land),
        (FaultCase::SolverCrash, resume),
    ];
    let mut done = in_parallel(
        runs.iter()
            .map(|&(fault, on_failure)| {
                Box::new(move || with_fault(ap, fault, on_failure)) as Job<'_, SitlReport>
            })
            .collect(),
    )
    .into_iter();
    let mut next = || done.next().expect("a report per run");
    let (link, position, reboot, shutdown, land, crash) =
        (next(), next(), next(), next(), next(), next());
    assert_failsafe(
        "copter solver crash",
        FaultCase::SolverCrash,
        &crash,
        FlightMode::Auto,
        ModeChangeBy::Daemon,
    );
    let d = ModeChangeBy::Daemon;
    assert_failsafe(
        "copter link",
        FaultCase::Link(6.0),
        &link,
        FlightMode::Auto,
        d,
    );
    assert_failsafe(
        "copter position",
        FaultCase::Position(8.0),
        &position,
        FlightMode::Auto,
        d,
    );
    assert_failsafe(
        "copter reboot",
        FaultCase::Reboot,
        &reboot,
        FlightMode::Auto,
        d,
    );
    assert_failsafe(
        "copter shutdown",
        FaultCase::Shutdown,
        &shutdown,
        FlightMode::Auto,
        d,
    );
    assert_failsafe(
        "copter position, on_failure = land",
        FaultCase::Position(8.0),
        &land,
        failure_mode(FailureAction::Land),
        d,
    );
}

#[test]
fn px4_and_arduplane_failsafes_end_out_of_the_guided_mode() {
    use Autopilot::{ArdupilotPlane as Plane, Px4};
    let runs = [
        ("px4 link", Px4, FaultCase::Link(6.0)),
        ("px4 position", Px4, FaultCase::Position(8.0)),
        ("px4 shutdown", Px4, FaultCase::Shutdown),
        ("plane link", Plane, FaultCase::Link(6.0)),
        ("plane position", Plane, FaultCase::Position(8.0)),
        ("plane shutdown", Plane, FaultCase::Shutdown),
        ("px4 reboot", Px4, FaultCase::Reboot),
        ("px4 solver crash", Px4, FaultCase::SolverCrash),
        ("plane reboot", Plane, FaultCase::Reboot),
        ("plane solver crash", Plane, FaultCase::SolverCrash),
    ];
    let done = in_parallel(
        runs.iter()
            .map(|&(_, ap, fault)| {
                Box::new(move || with_fault(ap, fault, FailureAction::Resume))
                    as Job<'_, SitlReport>
            })
            .collect(),
    );
    // PX4 leaves OFFBOARD by itself COM_OF_LOSS_T (1 s) after the last
    // setpoint, for COM_OBL_RC_ACT (default 0, Position mode) when the link
    // or the positions fail; the daemon's failsafe then puts it in
    // on_failure's mode (MISSION): `assert_failsafe` allows that order.
    for ((what, _, fault), s) in runs.iter().zip(&done) {
        assert_failsafe(what, *fault, s, FlightMode::Auto, ModeChangeBy::Daemon);
    }
}

// ---------------------------------------------------------------- SIGKILL

/// The daemon binary on `config_file`, its log in `log`.
fn spawn_daemon(config_file: &Path, log: &Path) -> Child {
    let out = std::fs::File::create(log).expect("log file");
    Command::new(env!("CARGO_BIN_EXE_intentcas"))
        .arg("run")
        .arg("--config")
        .arg(config_file)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(out)
        .spawn()
        .expect("the daemon starts")
}

/// Kills the child on every way out of the test, so no daemon outlives it.
struct Reaper(Option<Child>);

impl Drop for Reaper {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_daemon_restarted_hands_the_aircraft_to_the_failsafe() {
    let (copter, px4, plane) = tokio::join!(
        killed_and_restarted(Autopilot::ArdupilotCopter),
        killed_and_restarted(Autopilot::Px4),
        killed_and_restarted(Autopilot::ArdupilotPlane),
    );
    for (what, s) in [
        ("copter SIGKILL", copter),
        ("px4 SIGKILL", px4),
        ("plane SIGKILL", plane),
    ] {
        assert_failsafe(
            what,
            FaultCase::Shutdown,
            &s,
            FlightMode::Auto,
            ModeChangeBy::Daemon,
        );
    }
}

/// Between the simulator (`udpin`) and the daemon binary (`udpout` to the
/// relay): forwards both ways until `done`, the daemon being whoever spoke
/// last that is not the simulator (a restarted daemon has a new port), and
/// keeps the simulator's latest vehicle time, ms, in `vehicle_ms`.
async fn run_relay(
    socket: tokio::net::UdpSocket,
    sim: SocketAddr,
    vehicle_ms: Arc<AtomicU64>,
    done: Arc<AtomicBool>,
) {
    let mut daemon: Option<SocketAddr> = None;
    let mut buf = vec![0u8; 65_536];
    while !done.load(Ordering::Relaxed) {
        let Ok(Ok((n, from))) =
            tokio::time::timeout(Duration::from_millis(100), socket.recv_from(&mut buf)).await
        else {
            continue;
        };
        let datagram = &buf[..n];
        if from == sim {
            frame::split_datagram(datagram, |bytes, layout| {
                if let Ok(MavMessage::GLOBAL_POSITION_INT(p)) = frame::decode(bytes, &layout) {
                    vehicle_ms.store(u64::from(p.time_boot_ms), Ordering::Relaxed);
                }
            });
            if let Some(daemon) = daemon {
                let _ = socket.send_to(datagram, daemon).await;
            }
        } else {
            daemon = Some(from);
            let _ = socket.send_to(datagram, sim).await;
        }
    }
}

/// The daemon binary SIGKILLed `FAULT_S` into a flight of `ap`, while it
/// holds control, and started again on the same state directory; the
/// simulator's report.
///
/// On the wall clock at speed-up 1, by necessity: the daemon is a child
/// process on real UDP. The kill waits for the flight itself, polled every
/// 50 ms: the simulator's clock (read by a relay between the two) at
/// `FAULT_S` and the daemon's `control.json` saying it holds control.
async fn killed_and_restarted(ap: Autopilot) -> SitlReport {
    let name = format!("sigkill-{ap}");
    let dir = temp_dir(&name);
    let sim = Sitl::bind(SitlOptions {
        autopilot: ap,
        wait_for_daemon: Some(Duration::from_secs(20)),
        // While no daemon runs every control boundary would wait the grace.
        lockstep_grace: Duration::from_millis(300),
        ..SitlOptions::new(encounter(FAULT_S + AFTER_S + 3.0), "udpin:127.0.0.1:0")
    })
    .await
    .expect("the simulator binds");
    let sim_addr = sim.local_addr().expect("bound");
    let relay = tokio::net::UdpSocket::bind("127.0.0.1:0")
        .await
        .expect("binds");
    let relay_port = relay.local_addr().expect("bound").port();
    let vehicle_ms = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let relaying = tokio::spawn(run_relay(
        relay,
        sim_addr,
        Arc::clone(&vehicle_ms),
        Arc::clone(&done),
    ));
    let mut c = config(&format!("{name}-state"), ap);
    c.link.connect = format!("udpout:127.0.0.1:{relay_port}");
    let control = c
        .daemon
        .state_dir
        .clone()
        .expect("a state directory")
        .join(intentcas::daemon::state::CONTROL_FILE);
    let file = dir.join("intentcas.toml");
    std::fs::write(&file, toml::to_string(&c).expect("the config serialises")).expect("config");
    let first = Reaper(Some(spawn_daemon(&file, &dir.join("first.log"))));
    let killer = async move {
        let mut first = first;
        let fault_ms = (FAULT_S * 1000.0) as u64;
        let deadline = Instant::now() + Duration::from_secs(120);
        while vehicle_ms.load(Ordering::Relaxed) < fault_ms || !control.exists() {
            assert!(
                Instant::now() < deadline,
                "{ap}: the flight never reached {FAULT_S} s with the daemon in control"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        if let Some(mut child) = first.0.take() {
            // std's kill is SIGKILL on Unix: no shutdown path runs.
            child.kill().expect("SIGKILL");
            let _ = child.wait();
        }
        Reaper(Some(spawn_daemon(&file, &dir.join("second.log"))))
    };
    let (report, second) = tokio::join!(sim.run(std::future::pending::<()>()), killer);
    drop(second);
    done.store(true, Ordering::Relaxed);
    relaying.await.expect("the relay did not panic");
    report.expect("the simulator ran")
}
