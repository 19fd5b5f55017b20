//! End to end, daemon and simulator on loopback UDP: the pilot keeps
//! authority, and every way the setpoint stream can fail ends out of the
//! guided mode in `guidance.on_failure`'s mode (issue 10, items 1-3).
//!
//! One encounter throughout, `paper-crossing`, whose engagement starts at
//! about 9-10 s of simulated time for every flavour; faults come at
//! [`FAULT_S`], while engaged, and runs stop a few seconds after the
//! failsafe can have shown.
//!
//! - Authority runs (the pilot's AUTO, a ground station's target) go as
//!   fast as possible: lockstepped, their assertions are on simulated time.
//! - Failsafe runs go at speed-up 1, because the daemon's failsafe timer
//!   (`guidance.failsafe_after_s`, 2 s) is wall time. The bound on the
//!   longest guided silence, 5 s, leaves `failsafe_after_s` (2 s), a
//!   heartbeat period (1 s) for the mode to show and a retry (1 s) of slack.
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

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use intentcas::config::{Autopilot, Config, FailureAction};
use intentcas::daemon::{RunOptions, SolverFault};
use intentcas::link::MavMessage;
use intentcas::link::dialect::{MavCmd, MavSeverity};
use intentcas::model::Point;
use intentcas::mpc::{Fault, FaultKind};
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

/// One lockstepped run at full speed with a ground station's `script`; the
/// report and the daemon's messages.
async fn with_pilot(
    name: &str,
    autopilot: Autopilot,
    script: GroundStation,
) -> (SitlReport, Vec<(f64, MavMessage)>) {
    let tlog = temp_dir(&format!("{name}-tlog")).join("run.tlog");
    let path = tlog.clone();
    let f = flight::fly(
        encounter(FAULT_S + AFTER_S),
        config(name, autopilot),
        RunOptions::default(),
        move |o| {
            o.speedup = None;
            o.ground_station = script;
            o.tlog = Some(path);
        },
    )
    .await;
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_pilot_and_a_ground_station_keep_authority() {
    let to = Point::new(300.0, 200.0);
    let auto = |ap: Autopilot| async move {
        with_pilot(
            &format!("auto-{ap}"),
            ap,
            GroundStation::new().set_mode(FAULT_S, FlightMode::Auto),
        )
        .await
    };
    let ((c_auto, c_auto_sent), (p_auto, p_auto_sent), (a_auto, a_auto_sent)) = tokio::join!(
        auto(Autopilot::ArdupilotCopter),
        auto(Autopilot::Px4),
        auto(Autopilot::ArdupilotPlane)
    );
    assert_pilot_auto_obeyed(Autopilot::ArdupilotCopter, &c_auto, &c_auto_sent);
    assert_pilot_auto_obeyed(Autopilot::Px4, &p_auto, &p_auto_sent);
    assert_pilot_auto_obeyed(Autopilot::ArdupilotPlane, &a_auto, &a_auto_sent);

    let ((c_fly, c_fly_sent), (c_rep, c_rep_sent), (p_fly, p_fly_sent), (a_rep, a_rep_sent)) = tokio::join!(
        with_pilot(
            "flyto-copter",
            Autopilot::ArdupilotCopter,
            GroundStation::new().fly_to(FAULT_S, to)
        ),
        with_pilot(
            "repos-copter",
            Autopilot::ArdupilotCopter,
            GroundStation::new().reposition(FAULT_S, to)
        ),
        with_pilot(
            "flyto-px4",
            Autopilot::Px4,
            GroundStation::new().fly_to(FAULT_S, to)
        ),
        with_pilot(
            "repos-plane",
            Autopilot::ArdupilotPlane,
            GroundStation::new().reposition(FAULT_S, to)
        ),
    );
    assert_target_not_streamed_over(Autopilot::ArdupilotCopter, &c_fly, &c_fly_sent, FAULT_S);
    assert_target_not_streamed_over(Autopilot::ArdupilotCopter, &c_rep, &c_rep_sent, FAULT_S);
    assert_target_not_streamed_over(Autopilot::Px4, &p_fly, &p_fly_sent, FAULT_S);
    assert_target_not_streamed_over(Autopilot::ArdupilotPlane, &a_rep, &a_rep_sent, FAULT_S);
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

/// One failsafe run at speed-up 1; the simulator's report and how long it
/// took.
async fn with_fault(
    name: &str,
    autopilot: Autopilot,
    fault: FaultCase,
    on_failure: FailureAction,
) -> SitlReport {
    let mut c = config(name, autopilot);
    c.guidance.on_failure = on_failure;
    let run = match fault {
        // A solve runs at every 1 s step from the first (the intruder is
        // heard from the start): solve number FAULT_S is at about FAULT_S.
        FaultCase::SolverCrash => RunOptions {
            solver_fault: Some(SolverFault {
                fault: Fault {
                    after_qps: 0,
                    kind: FaultKind::Crash,
                },
                every: 1,
                from: FAULT_S as u64,
            }),
            ..RunOptions::default()
        },
        _ => RunOptions::default(),
    };
    let mut until_s = FAULT_S + AFTER_S;
    let mut d = flight::Daemon::start(c, run).await;
    let port = d.port();
    let mut o = SitlOptions {
        autopilot,
        wait_for_daemon: Some(Duration::from_secs(10)),
        ..SitlOptions::new(encounter(until_s), format!("udpout:127.0.0.1:{port}"))
    };
    match fault {
        FaultCase::Link(s) => o.outages = vec![Outage::new(OutageKind::Link, FAULT_S, FAULT_S + s)],
        FaultCase::Position(s) => {
            o.outages = vec![Outage::new(OutageKind::Position, FAULT_S, FAULT_S + s)]
        }
        FaultCase::Reboot => o.reboot_at_s = Some(FAULT_S),
        FaultCase::Shutdown | FaultCase::SolverCrash => {}
    }
    if let FaultCase::Link(s) | FaultCase::Position(s) = fault {
        until_s += s;
        o.encounter.duration_s = until_s;
    }
    if fault == FaultCase::Shutdown {
        // Without a daemon every control boundary would wait the whole grace.
        o.lockstep_grace = Duration::from_millis(200);
    }
    let sim = Sitl::bind(o).await.expect("the simulator binds");
    let shutdown_at = (fault == FaultCase::Shutdown).then_some(Duration::from_secs_f64(FAULT_S));
    let report = if let Some(at) = shutdown_at {
        let stop = d.stopper();
        let trigger = async move {
            // Wall time at speed-up 1: the simulator's clock started within a
            // heartbeat of now, so this lands about 1 s into the engagement
            // at the earliest and well inside it.
            tokio::time::sleep(at).await;
            if let Some(s) = stop {
                let _ = s.send(());
            }
        };
        let (r, ()) = tokio::join!(sim.run(std::future::pending::<()>()), trigger);
        r
    } else {
        sim.run(std::future::pending::<()>()).await
    }
    .expect("the simulator ran");
    d.stop().await;
    report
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
    // A shutdown or kill is timed on the wall clock, which runs a little
    // ahead of the simulator's (it starts once the daemon is heard).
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_failsafe_path_hands_an_arducopter_to_its_mission() {
    let ap = Autopilot::ArdupilotCopter;
    let resume = FailureAction::Resume;
    let (link, position, reboot, shutdown, land, crash) = tokio::join!(
        with_fault("c-link", ap, FaultCase::Link(6.0), resume),
        with_fault("c-position", ap, FaultCase::Position(8.0), resume),
        with_fault("c-reboot", ap, FaultCase::Reboot, resume),
        with_fault("c-shutdown", ap, FaultCase::Shutdown, resume),
        with_fault("c-land", ap, FaultCase::Position(8.0), FailureAction::Land),
        with_fault("c-crash", ap, FaultCase::SolverCrash, resume),
    );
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_and_arduplane_failsafes_end_out_of_the_guided_mode() {
    use Autopilot::{ArdupilotPlane as Plane, Px4};
    let resume = FailureAction::Resume;
    let run = |what: &'static str, ap: Autopilot, fault: FaultCase| async move {
        (
            what,
            fault,
            with_fault(&what.replace(' ', "-"), ap, fault, resume).await,
        )
    };
    let done = tokio::join!(
        run("px4 link", Px4, FaultCase::Link(6.0)),
        run("px4 position", Px4, FaultCase::Position(8.0)),
        run("px4 shutdown", Px4, FaultCase::Shutdown),
        run("plane link", Plane, FaultCase::Link(6.0)),
        run("plane position", Plane, FaultCase::Position(8.0)),
        run("plane shutdown", Plane, FaultCase::Shutdown),
        run("px4 reboot", Px4, FaultCase::Reboot),
        run("px4 solver crash", Px4, FaultCase::SolverCrash),
        run("plane reboot", Plane, FaultCase::Reboot),
        run("plane solver crash", Plane, FaultCase::SolverCrash),
    );
    // PX4 leaves OFFBOARD by itself COM_OF_LOSS_T (1 s) after the last
    // setpoint, for COM_OBL_RC_ACT (default 0, Position mode) when the link
    // or the positions fail; the daemon's failsafe then puts it in
    // on_failure's mode (MISSION): `assert_failsafe` allows that order.
    for (what, fault, s) in [
        done.0, done.1, done.2, done.3, done.4, done.5, done.6, done.7, done.8, done.9,
    ] {
        assert_failsafe(what, fault, &s, FlightMode::Auto, ModeChangeBy::Daemon);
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

/// The daemon binary SIGKILLed about `FAULT_S` into a flight of `ap` and
/// started again on the same state directory; the simulator's report.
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
    let port = sim.local_addr().expect("bound").port();
    let mut c = config(&format!("{name}-state"), ap);
    c.link.connect = format!("udpout:127.0.0.1:{port}");
    let file = dir.join("intentcas.toml");
    std::fs::write(&file, toml::to_string(&c).expect("the config serialises")).expect("config");
    let first = Reaper(Some(spawn_daemon(&file, &dir.join("first.log"))));
    let killer = async move {
        let mut first = first;
        // Wall time at speed-up 1, from before the simulator's clock starts
        // (the daemon binary takes a moment to start): about 1-4 s into the
        // engagement.
        tokio::time::sleep(Duration::from_secs_f64(FAULT_S)).await;
        if let Some(mut child) = first.0.take() {
            // std's kill is SIGKILL on Unix: no shutdown path runs.
            child.kill().expect("SIGKILL");
            let _ = child.wait();
        }
        Reaper(Some(spawn_daemon(&file, &dir.join("second.log"))))
    };
    let (report, second) = tokio::join!(sim.run(std::future::pending::<()>()), killer);
    drop(second);
    report.expect("the simulator ran")
}
