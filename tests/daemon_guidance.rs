//! Guidance without sockets: engaging on a conflict found by the real
//! controller, PX4's setpoints before the OFFBOARD switch, the hand-back
//! after clear_steps, the setpoint type mask and frame, the plane's heading
//! and speed commands, clamping and no NaN from a crafted out-of-limit or NaN
//! plan, COLLISION per threat, refused mode changes, and standing down when
//! the pilot takes over.

use intentcas::config::{Autopilot, Config, Variant};
use intentcas::control::{Controller, Decision, Observation};
use intentcas::guidance::flavour::{self, px4_custom_mode};
use intentcas::guidance::{
    Assessment, Guidance, GuidanceEvent, GuidanceSettings, Phase, SETPOINT_TYPE_MASK,
    ThreatAssessment,
};
use intentcas::link::MavMessage;
use intentcas::link::dialect::{
    COMMAND_ACK_DATA, MavAutopilot, MavCmd, MavCollisionAction, MavCollisionThreatLevel, MavFrame,
    MavModeFlag, MavResult, MavType,
};
use intentcas::model::{Input, State};
use intentcas::mpc::{PassSide, Plan, SolveReport, SolveStatus};
use intentcas::prediction::Intent;
use intentcas::world::traffic::TrackId;
use intentcas::world::{AutopilotStatus, Snapshot, ThreatInfo};

fn config() -> Config {
    Config::default()
}

fn settings() -> GuidanceSettings {
    GuidanceSettings::from_config(&config())
}

fn autopilot(flavour: Autopilot, custom_mode: u32, armed: bool) -> AutopilotStatus {
    let (autopilot, mavtype) = match flavour {
        Autopilot::ArdupilotCopter => (
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            MavType::MAV_TYPE_QUADROTOR,
        ),
        Autopilot::ArdupilotPlane => (
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            MavType::MAV_TYPE_FIXED_WING,
        ),
        Autopilot::Px4 => (MavAutopilot::MAV_AUTOPILOT_PX4, MavType::MAV_TYPE_QUADROTOR),
    };
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    AutopilotStatus {
        custom_mode,
        base_mode,
        armed,
        mavtype,
        autopilot,
        heard_ms: 0,
    }
}

fn mission_mode(flavour: Autopilot) -> u32 {
    match flavour {
        Autopilot::ArdupilotCopter => flavour::COPTER_AUTO,
        Autopilot::ArdupilotPlane => flavour::PLANE_AUTO,
        Autopilot::Px4 => px4_custom_mode(flavour::PX4_MAIN_AUTO, flavour::PX4_SUB_MISSION),
    }
}

fn guided_mode(flavour: Autopilot) -> u32 {
    match flavour {
        Autopilot::ArdupilotCopter => flavour::COPTER_GUIDED,
        Autopilot::ArdupilotPlane => flavour::PLANE_GUIDED,
        Autopilot::Px4 => px4_custom_mode(flavour::PX4_MAIN_OFFBOARD, 0),
    }
}

/// Own at the origin flying north at 8 m/s to a waypoint 1500 m north, an
/// intruder crossing from the east toward the own path.
fn snapshot(t_ms: u64, flavour: Autopilot, custom_mode: u32) -> Snapshot {
    let intruder = Observation {
        state: State::new(300.0, 300.0, -std::f64::consts::FRAC_PI_2),
        speed: 10.0,
        turn_rate_max: 0.07,
        intent: Intent::None,
    };
    Snapshot {
        time_ms: t_ms,
        own: State::new(0.0, 0.0, 0.0),
        own_speed: 8.0,
        own_alt_m: 500.0,
        route: vec![State::new(1500.0, 0.0, 0.0)],
        active_seq: Some(1),
        reported_seq: Some(1),
        mission_complete: false,
        observations: vec![intruder],
        threats: vec![ThreatInfo {
            track: TrackId(0),
            icao: Some(0xABCDEF),
            system_id: None,
            distance_m: 424.0,
            vertical_m: Some(0.0),
        }],
        autopilot: Some(autopilot(flavour, custom_mode, true)),
        flavour,
    }
}

fn report() -> SolveReport {
    SolveReport {
        status: SolveStatus::Optimal,
        scp_iterations: 1,
        clarabel_iterations: 1,
        cost: 0.0,
        min_separation_m: Some(160.0),
        wall_ms: 1.0,
        side: PassSide::Clear,
        starts: 1,
        separation_rows: 0,
        separation_rows_unpruned: 0,
        fallback: None,
        interrupted: None,
    }
}

fn decision_with(inputs: Vec<Input>) -> Decision {
    Decision {
        plan: Plan::from_inputs(State::new(0.0, 0.0, 0.0), inputs, 1.0),
        report: report(),
        prediction_fallbacks: 0,
    }
}

fn turning_decision() -> Decision {
    decision_with(vec![Input::new(8.0, 0.1); 30])
}

fn conflict(index: usize, distance: f64) -> ThreatAssessment {
    ThreatAssessment {
        index,
        min_distance_m: distance,
        step: 12,
        time_s: 12.0,
        conflict: true,
    }
}

fn conflict_assessment() -> Assessment {
    Assessment {
        threats: vec![conflict(0, 80.0)],
        threshold_m: 200.0,
    }
}

fn set_mode_params(m: &MavMessage) -> Option<(f32, f32, f32)> {
    match m {
        MavMessage::COMMAND_LONG(d) if d.command == MavCmd::MAV_CMD_DO_SET_MODE => {
            Some((d.param1, d.param2, d.param3))
        }
        _ => None,
    }
}

fn setpoints(
    ms: &[MavMessage],
) -> Vec<&intentcas::link::dialect::SET_POSITION_TARGET_LOCAL_NED_DATA> {
    ms.iter()
        .filter_map(|m| match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => Some(d),
            _ => None,
        })
        .collect()
}

#[test]
fn a_conflict_found_by_the_controller_engages_guided_with_setpoints_and_collision() {
    let c = config();
    let s = settings();
    let snap = snapshot(10_000, Autopilot::ArdupilotCopter, flavour::COPTER_AUTO);
    let mut controller = Controller::new(&c.controller, c.ownship.limits(), Variant::Tree).unwrap();
    let target = snap.target().unwrap();
    let decision = controller.step(snap.own, target, &snap.observations);
    let assessment = s.assess(&snap, controller.scenario_sets());
    assert!(assessment.conflict(), "{assessment:?}");
    assert!(assessment.threats[0].min_distance_m < s.conflict_threshold_m());

    let mut g = Guidance::new(s.clone());
    let out = g.on_control_step(&snap, Some(&decision), &assessment, 10_000);
    // Mode command first, then the step's setpoint, then COLLISION.
    let (p1, p2, _) = set_mode_params(&out[0]).expect("GUIDED first");
    assert_eq!(p1, 1.0, "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED");
    assert_eq!(p2, 4.0, "ArduCopter GUIDED");
    let sp = match &out[1] {
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => d,
        other => panic!("expected the setpoint second, got {other:?}"),
    };
    assert_eq!(sp.time_boot_ms, 10_000);
    assert_eq!(sp.type_mask.bits(), SETPOINT_TYPE_MASK);
    assert_eq!(sp.type_mask.bits(), 0x05C7);
    assert_eq!(sp.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
    assert_eq!(sp.vz, 0.0);
    assert_eq!((sp.target_system, sp.target_component), (1, 1));
    let speed = f64::from(sp.vx).hypot(f64::from(sp.vy));
    let first = decision.plan.inputs[0];
    assert!(
        (speed - first.v).abs() < 1e-4,
        "speed {speed} vs plan {}",
        first.v
    );
    assert!((f64::from(sp.yaw_rate) - first.u).abs() < 1e-6);
    match &out[2] {
        MavMessage::COLLISION(d) => {
            assert_eq!(d.id, 0xABCDEF);
            assert_eq!(
                d.action,
                MavCollisionAction::MAV_COLLISION_ACTION_MOVE_HORIZONTALLY
            );
        }
        other => panic!("expected COLLISION third, got {other:?}"),
    }
    assert_eq!(g.phase(), Phase::Engaging);
    assert!(g.is_streaming());
    assert!(matches!(
        g.take_events()[..],
        [GuidanceEvent::Engaged { at_ms: 10_000, .. }]
    ));

    // Without a conflict nothing is sent at all.
    let mut idle = Guidance::new(s);
    let out = idle.on_control_step(&snap, Some(&decision), &Assessment::clear(), 10_000);
    assert!(out.is_empty(), "{out:?}");
    assert!(idle.on_setpoint_tick(10_100).is_none());
}

#[test]
fn px4_gets_setpoints_streaming_before_the_offboard_switch() {
    let px4 = Autopilot::Px4;
    let mut g = Guidance::new(settings());
    let d = turning_decision();
    let snap = snapshot(20_000, px4, mission_mode(px4));
    let out = g.on_control_step(&snap, Some(&d), &conflict_assessment(), 20_000);
    assert!(
        out.iter().all(|m| set_mode_params(m).is_none()),
        "no switch yet: {out:?}"
    );
    let first = setpoints(&out);
    assert_eq!(first.len(), 1);
    // Vehicle stamps of the setpoints actually sent, not of the ticks asked.
    let mut streamed = vec![u64::from(first[0].time_boot_ms)];
    for t in (20_100..21_000).step_by(100) {
        let sp = g.on_setpoint_tick(t).expect("a setpoint every 100 ms");
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = &sp else {
            panic!("expected a setpoint at {t}, got {sp:?}");
        };
        assert_eq!(
            u64::from(d.time_boot_ms),
            t,
            "stamped with its own vehicle time"
        );
        streamed.push(u64::from(d.time_boot_ms));
        // Not twice for the same period.
        assert!(g.on_setpoint_tick(t + 10).is_none());
    }
    assert_eq!(
        g.counters().setpoints,
        streamed.len() as u64,
        "every setpoint counted was one returned"
    );
    let snap = snapshot(21_000, px4, mission_mode(px4));
    let out = g.on_control_step(&snap, Some(&d), &conflict_assessment(), 21_000);
    let (_, main, sub) = set_mode_params(&out[0]).expect("OFFBOARD now");
    assert_eq!((main, sub), (6.0, 0.0));
    // PX4 refuses OFFBOARD without a stream of at least 2 Hz; this one is 10 Hz.
    let in_last_second = streamed.iter().filter(|&&t| t + 1000 > 21_000).count();
    assert_eq!(
        in_last_second, 9,
        "setpoints in the second before the switch: {streamed:?}"
    );
    assert_eq!(setpoints(&out).len(), 1);
}

#[test]
fn hands_back_after_clear_steps_and_stops_when_the_mission_flies() {
    let copter = Autopilot::ArdupilotCopter;
    let s = settings();
    let mut g = Guidance::new(s.clone());
    let d = turning_decision();
    g.on_control_step(
        &snapshot(0, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    let guided = snapshot(1000, copter, guided_mode(copter));
    g.on_control_step(&guided, Some(&d), &conflict_assessment(), 1000);
    assert_eq!(g.phase(), Phase::Engaged);
    let mut t = 1000;
    for _ in 1..s.clear_steps {
        t += 1000;
        let out = g.on_control_step(
            &snapshot(t, copter, guided_mode(copter)),
            Some(&d),
            &Assessment::clear(),
            t,
        );
        assert!(
            out.iter()
                .all(|m| !matches!(m, MavMessage::COMMAND_LONG(_))),
            "not yet"
        );
        assert_eq!(setpoints(&out).len(), 1, "still streaming while clear");
    }
    t += 1000;
    let out = g.on_control_step(
        &snapshot(t, copter, guided_mode(copter)),
        Some(&d),
        &Assessment::clear(),
        t,
    );
    match &out[0] {
        MavMessage::COMMAND_LONG(c) => {
            assert_eq!(c.command, MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT);
            assert_eq!(c.param1, 1.0, "resume at the active item");
        }
        other => panic!("expected DO_SET_MISSION_CURRENT first, got {other:?}"),
    }
    assert_eq!(
        set_mode_params(&out[1]).map(|p| p.1),
        Some(3.0),
        "then AUTO"
    );
    assert_eq!(g.phase(), Phase::HandingBack);
    assert!(g.is_streaming(), "streams until the heartbeat shows AUTO");
    t += 1000;
    let out = g.on_control_step(
        &snapshot(t, copter, mission_mode(copter)),
        Some(&d),
        &Assessment::clear(),
        t,
    );
    assert!(setpoints(&out).is_empty());
    assert_eq!(g.phase(), Phase::Monitoring);
    assert!(g.on_setpoint_tick(t + 100).is_none());
    let events = g.take_events();
    assert!(
        matches!(
            events[..],
            [
                GuidanceEvent::Engaged { .. },
                GuidanceEvent::HandedBack { .. }
            ]
        ),
        "{events:?}"
    );
}

#[test]
fn setpoints_between_steps_follow_the_plan_at_their_own_time() {
    let copter = Autopilot::ArdupilotCopter;
    let mut g = Guidance::new(settings());
    let d = turning_decision();
    g.on_control_step(
        &snapshot(5_000, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        5_000,
    );
    let sp = g.on_setpoint_tick(5_500).unwrap();
    let MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) = sp else {
        panic!()
    };
    // Half a step into a 0.1 rad/s turn from north: heading 0.05 rad.
    let heading = f64::from(sp.vy).atan2(f64::from(sp.vx));
    assert!((heading - 0.05).abs() < 1e-5, "heading {heading}");
    assert!((f64::from(sp.vx).hypot(f64::from(sp.vy)) - 8.0).abs() < 1e-4);
    assert!((sp.yaw_rate - 0.1).abs() < 1e-6);
    assert_eq!(sp.type_mask.bits(), 0x05C7);
}

#[test]
fn the_plane_gets_heading_and_speed_commands_not_velocity_setpoints() {
    let plane = Autopilot::ArdupilotPlane;
    let mut g = Guidance::new(settings());
    let d = turning_decision();
    let out = g.on_control_step(
        &snapshot(0, plane, mission_mode(plane)),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    assert_eq!(
        set_mode_params(&out[0]).map(|p| p.1),
        Some(15.0),
        "ArduPlane GUIDED"
    );
    assert!(setpoints(&out).is_empty());
    let speed = out.iter().find_map(|m| match m {
        MavMessage::COMMAND_INT(c) if c.command == MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED => Some(c),
        _ => None,
    });
    let heading = out.iter().find_map(|m| match m {
        MavMessage::COMMAND_INT(c) if c.command == MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING => Some(c),
        _ => None,
    });
    let (speed, heading) = (speed.expect("speed"), heading.expect("heading"));
    assert_eq!(speed.param1, 0.0, "airspeed");
    assert!((speed.param2 - 8.0).abs() < 1e-4);
    assert_eq!(heading.param1, 0.0, "course over ground");
    // One step ahead on a 0.1 rad/s turn from north.
    assert!(
        (heading.param2 - 0.1f32.to_degrees()).abs() < 1e-3,
        "{}",
        heading.param2
    );
    assert!((0.0..360.0).contains(&heading.param2));
    assert!(heading.param3 > 0.0);
    assert!(
        g.on_setpoint_tick(100).is_none(),
        "the plane is not streamed"
    );
}

#[test]
fn out_of_limit_and_nan_plans_never_reach_the_autopilot() {
    let copter = Autopilot::ArdupilotCopter;
    let limits = config().ownship.limits();
    let mut g = Guidance::new(settings());
    let wild = decision_with(vec![Input::new(100.0, 5.0); 30]);
    let out = g.on_control_step(
        &snapshot(0, copter, mission_mode(copter)),
        Some(&wild),
        &conflict_assessment(),
        0,
    );
    let mut all = setpoints(&out).into_iter().cloned().collect::<Vec<_>>();
    for t in (100..3000).step_by(100) {
        if let Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(d)) = g.on_setpoint_tick(t) {
            all.push(d);
        }
    }
    // Turning and slower than the own 8 m/s, so flying it would show.
    let mut nan = decision_with(vec![Input::new(6.5, 0.05); 30]);
    nan.plan.inputs[3].u = f64::NAN;
    nan.plan.states[7].x = f64::INFINITY;
    let out = g.on_control_step(
        &snapshot(3000, copter, guided_mode(copter)),
        Some(&nan),
        &conflict_assessment(),
        3000,
    );
    let hold_from = all.len();
    all.extend(setpoints(&out).into_iter().cloned());
    for t in (3100..8000).step_by(100) {
        if let Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(d)) = g.on_setpoint_tick(t) {
            all.push(d);
        }
    }
    assert!(all.len() > 70);
    for sp in &all {
        for x in [sp.vx, sp.vy, sp.vz, sp.yaw_rate] {
            assert!(x.is_finite(), "{sp:?}");
        }
        let v = f64::from(sp.vx).hypot(f64::from(sp.vy));
        assert!(
            v <= limits.speed_max + 1e-4 && v >= limits.speed_min - 1e-4,
            "speed {v}"
        );
        assert!(f64::from(sp.yaw_rate).abs() <= limits.turn_rate_max + 1e-6);
    }
    let c = g.counters();
    assert_eq!(c.clamped_plans, 1);
    assert_eq!(c.non_finite_plans, 1);
    // The safe hold flies straight on (north) at the own 8 m/s.
    assert!(all.len() - hold_from > 40);
    for sp in &all[hold_from..] {
        assert_eq!(
            (sp.vx, sp.vy, sp.vz, sp.yaw_rate),
            (8.0, 0.0, 0.0, 0.0),
            "at {} ms",
            sp.time_boot_ms
        );
    }
}

#[test]
fn one_collision_report_per_threat() {
    let copter = Autopilot::ArdupilotCopter;
    let mut snap = snapshot(0, copter, mission_mode(copter));
    snap.observations.push(snap.observations[0].clone());
    snap.observations.push(snap.observations[0].clone());
    snap.threats.push(ThreatInfo {
        track: TrackId(1),
        icao: None,
        system_id: Some(42),
        distance_m: 500.0,
        vertical_m: None,
    });
    snap.threats.push(ThreatInfo {
        track: TrackId(2),
        icao: Some(0x222222),
        system_id: None,
        distance_m: 600.0,
        vertical_m: None,
    });
    let assessment = Assessment {
        threats: vec![
            conflict(0, 80.0),
            conflict(1, 180.0),
            ThreatAssessment {
                conflict: false,
                ..conflict(2, 900.0)
            },
        ],
        threshold_m: 200.0,
    };
    // Disarmed: reported, not acted on.
    snap.autopilot = Some(autopilot(copter, mission_mode(copter), false));
    let mut g = Guidance::new(settings());
    let out = g.on_control_step(&snap, Some(&turning_decision()), &assessment, 0);
    let collisions: Vec<_> = out
        .iter()
        .filter_map(|m| match m {
            MavMessage::COLLISION(c) => Some(c),
            _ => None,
        })
        .collect();
    assert_eq!(
        collisions.len(),
        2,
        "one per threat, none for the clear one"
    );
    assert_eq!(collisions[0].id, 0xABCDEF);
    assert_eq!(
        collisions[0].threat_level,
        MavCollisionThreatLevel::MAV_COLLISION_THREAT_LEVEL_HIGH
    );
    assert_eq!(collisions[1].id, 42, "a MAVLink system by its system id");
    assert_eq!(
        collisions[1].threat_level,
        MavCollisionThreatLevel::MAV_COLLISION_THREAT_LEVEL_LOW
    );
    assert!(
        collisions
            .iter()
            .all(|c| c.action == MavCollisionAction::MAV_COLLISION_ACTION_REPORT)
    );
    assert!(
        setpoints(&out).is_empty(),
        "a disarmed aircraft is not taken over"
    );
    assert_eq!(g.phase(), Phase::Monitoring);
}

#[test]
fn a_refused_mode_change_is_logged_and_asked_again_while_streaming() {
    let copter = Autopilot::ArdupilotCopter;
    let mut g = Guidance::new(settings());
    let d = turning_decision();
    let auto = mission_mode(copter);
    g.on_control_step(
        &snapshot(0, copter, auto),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    g.on_command_ack(&COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        result: MavResult::MAV_RESULT_DENIED,
        ..Default::default()
    });
    let out = g.on_control_step(
        &snapshot(1000, copter, auto),
        Some(&d),
        &conflict_assessment(),
        1000,
    );
    assert!(
        out.iter().any(|m| set_mode_params(m).is_some()),
        "asked again after the refusal"
    );
    assert_eq!(setpoints(&out).len(), 1, "still streaming");
    // No answer and no change in the heartbeat: asked again after the timeout.
    let out = g.on_control_step(
        &snapshot(2000, copter, auto),
        Some(&d),
        &conflict_assessment(),
        2000,
    );
    assert!(out.iter().all(|m| set_mode_params(m).is_none()));
    let out = g.on_control_step(
        &snapshot(4000, copter, auto),
        Some(&d),
        &conflict_assessment(),
        4000,
    );
    assert!(out.iter().any(|m| set_mode_params(m).is_some()));
    assert_eq!(g.counters().mode_refusals, 2);
}

#[test]
fn the_pilot_taking_over_makes_guidance_stand_down() {
    let copter = Autopilot::ArdupilotCopter;
    let mut g = Guidance::new(settings());
    let d = turning_decision();
    g.on_control_step(
        &snapshot(0, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    g.on_control_step(
        &snapshot(1000, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        1000,
    );
    // LOITER (5): a pilot's choice.
    let out = g.on_control_step(
        &snapshot(2000, copter, 5),
        Some(&d),
        &conflict_assessment(),
        2000,
    );
    assert!(setpoints(&out).is_empty());
    assert!(
        out.iter()
            .all(|m| !matches!(m, MavMessage::COMMAND_LONG(_))),
        "we never fight the pilot"
    );
    assert_eq!(g.phase(), Phase::Monitoring);
    assert!(
        g.take_events()
            .iter()
            .any(|e| matches!(e, GuidanceEvent::StoodDown { .. }))
    );
    // And LOITER is not the mission: a conflict does not engage again.
    let out = g.on_control_step(
        &snapshot(3000, copter, 5),
        Some(&d),
        &conflict_assessment(),
        3000,
    );
    assert!(setpoints(&out).is_empty());
}

/// The mode command among `out`, as `custom_mode` param2 (ArduPilot).
fn mode_param(out: &[MavMessage]) -> Option<f32> {
    out.iter().find_map(set_mode_params).map(|p| p.1)
}

fn status_texts(out: &[MavMessage]) -> Vec<(intentcas::link::dialect::MavSeverity, String)> {
    out.iter()
        .filter_map(|m| match m {
            MavMessage::STATUSTEXT(t) => {
                Some((t.severity, t.text.to_str().unwrap_or("").to_owned()))
            }
            _ => None,
        })
        .collect()
}

/// Engaged in GUIDED at 1 s on the copter.
fn engaged_copter() -> Guidance {
    let copter = Autopilot::ArdupilotCopter;
    let mut g = Guidance::new(settings());
    let d = turning_decision();
    let out = g.on_control_step(
        &snapshot(0, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    assert_eq!(mode_param(&out), Some(4.0), "GUIDED asked");
    let texts = status_texts(&out);
    assert!(
        texts.iter().any(|(_, t)| t.starts_with("CAS avoiding")),
        "the engagement is told: {texts:?}"
    );
    g.on_control_step(
        &snapshot(1000, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        1000,
    );
    assert_eq!(g.phase(), Phase::Engaged);
    g.take_events();
    g
}

#[test]
fn the_pilots_auto_mid_engagement_is_obeyed_until_the_conflict_clears() {
    let copter = Autopilot::ArdupilotCopter;
    let mut g = engaged_copter();
    let d = turning_decision();
    // A ground station sets AUTO while we hold GUIDED: the heartbeat shows it.
    let out = g.on_heartbeat(
        &autopilot(copter, mission_mode(copter), true),
        copter,
        Default::default(),
        1500,
    );
    assert_eq!(g.phase(), Phase::Monitoring, "stood down at the heartbeat");
    assert_eq!(mode_param(&out), None, "no GUIDED asked again");
    let texts = status_texts(&out);
    assert!(
        texts.iter().any(|(sev, t)| *sev
            == intentcas::link::dialect::MavSeverity::MAV_SEVERITY_WARNING
            && t.contains("stood down")),
        "{texts:?}"
    );
    // The conflict goes on: AUTO is a mode we may engage from, but not for
    // this conflict. COLLISION advisories keep coming.
    for t in [2000, 3000, 4000] {
        let out = g.on_control_step(
            &snapshot(t, copter, mission_mode(copter)),
            Some(&d),
            &conflict_assessment(),
            t,
        );
        assert_eq!(mode_param(&out), None, "at {t}: we never fight the pilot");
        assert!(setpoints(&out).is_empty());
        assert!(out.iter().any(|m| matches!(m, MavMessage::COLLISION(_))));
        assert_eq!(g.phase(), Phase::Monitoring);
    }
    // Cleared, then a new conflict: we may engage again.
    g.on_control_step(
        &snapshot(5000, copter, mission_mode(copter)),
        Some(&d),
        &Assessment::clear(),
        5000,
    );
    let out = g.on_control_step(
        &snapshot(6000, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        6000,
    );
    assert_eq!(mode_param(&out), Some(4.0), "a new conflict engages");
    assert_eq!(g.counters().stand_downs, 1);
}

#[test]
fn a_ground_stations_guided_target_is_never_streamed_over() {
    let copter = Autopilot::ArdupilotCopter;
    // Engaged, then a GCS sends its own target: the mode stays GUIDED.
    let mut g = engaged_copter();
    let out = g.on_foreign_command("its own position target", (255, 190), 1500);
    assert_eq!(g.phase(), Phase::Monitoring);
    assert!(!g.is_streaming());
    assert!(
        status_texts(&out)
            .iter()
            .any(|(_, t)| t.contains("255/190"))
    );
    let d = turning_decision();
    let out = g.on_control_step(
        &snapshot(2000, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        2000,
    );
    assert!(setpoints(&out).is_empty(), "nothing streamed over the GCS");
    assert_eq!(mode_param(&out), None);
    // And an aircraft a GCS put in GUIDED is never taken: GUIDED is not a
    // mode of engage_from.
    let mut fresh = Guidance::new(settings());
    let out = fresh.on_control_step(
        &snapshot(0, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    assert!(setpoints(&out).is_empty());
    assert_eq!(mode_param(&out), None);
    assert_eq!(fresh.phase(), Phase::Monitoring);
}

#[test]
fn engage_from_names_the_modes_control_may_be_taken_from() {
    let copter = Autopilot::ArdupilotCopter;
    let d = turning_decision();
    let mut c = config();
    c.guidance.engage_from = vec!["mission".into(), "LOITER".into()];
    c.validate().unwrap();
    let mut g = Guidance::new(GuidanceSettings::from_config(&c));
    let out = g.on_control_step(&snapshot(0, copter, 5), Some(&d), &conflict_assessment(), 0);
    assert_eq!(mode_param(&out), Some(4.0), "taken from LOITER");
    // Handed back to LOITER, not AUTO, and no mission item is set.
    g.on_control_step(
        &snapshot(1000, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        1000,
    );
    let mut out = Vec::new();
    for k in 0..settings().clear_steps as u64 {
        let t = 2000 + 1000 * k;
        out = g.on_control_step(
            &snapshot(t, copter, guided_mode(copter)),
            Some(&d),
            &Assessment::clear(),
            t,
        );
    }
    assert_eq!(g.phase(), Phase::HandingBack);
    assert_eq!(mode_param(&out), Some(5.0), "back to LOITER");
    assert!(out.iter().all(|m| !matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT)));
    // The guided mode is refused as a mode to engage from.
    c.guidance.engage_from = vec!["GUIDED".into()];
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("guidance.engage_from"), "{e}");
    c.guidance.engage_from = vec!["WARP".into()];
    assert!(c.validate().unwrap_err().to_string().contains("WARP"));
}

#[test]
fn a_failsafe_asks_for_on_failure_until_the_heartbeat_shows_it() {
    use intentcas::config::FailureAction;
    for (action, flavour_, expect) in [
        (FailureAction::Resume, Autopilot::ArdupilotCopter, 3.0),
        (FailureAction::Loiter, Autopilot::ArdupilotCopter, 5.0),
        (FailureAction::Rtl, Autopilot::ArdupilotCopter, 6.0),
        (FailureAction::Land, Autopilot::ArdupilotCopter, 9.0),
        (FailureAction::Loiter, Autopilot::ArdupilotPlane, 12.0),
        (FailureAction::Rtl, Autopilot::Px4, 4.0),
    ] {
        let mut c = config();
        c.link.autopilot = flavour_;
        c.guidance.on_failure = action;
        c.validate().unwrap();
        let mut g = Guidance::new(GuidanceSettings::from_config(&c));
        let d = turning_decision();
        for t in [0, 1000] {
            let mode = if t == 0 {
                mission_mode(flavour_)
            } else {
                guided_mode(flavour_)
            };
            g.on_control_step(
                &snapshot(t, flavour_, mode),
                Some(&d),
                &conflict_assessment(),
                t,
            );
        }
        let point = intentcas::guidance::MissionPoint {
            active_seq: Some(2),
            reported_seq: Some(1),
        };
        let out = g.failsafe("no position for 2.0 s", flavour_, point, 1500);
        assert_eq!(g.phase(), Phase::Failsafe, "{action}");
        assert!(!g.is_streaming());
        assert!(g.holds_control());
        assert_eq!(mode_param(&out), Some(expect), "{action} on {flavour_}");
        if action == FailureAction::Resume {
            // A GCS moved the mission (1 at engagement is still 1): our item 2.
            assert!(out.iter().any(|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT && c.param1 == 2.0)));
        }
        assert!(
            status_texts(&out).iter().any(
                |(sev, _)| *sev == intentcas::link::dialect::MavSeverity::MAV_SEVERITY_CRITICAL
            )
        );
        // Still GUIDED: asked again; then out of it: done.
        let again = g.failsafe_retry(point, 2500);
        assert_eq!(mode_param(&again), Some(expect));
        g.on_heartbeat(
            &autopilot(flavour_, guided_mode(flavour_), true),
            flavour_,
            point,
            2600,
        );
        assert_eq!(g.phase(), Phase::Failsafe);
        let custom = intentcas::guidance::flavour::failsafe_mode(flavour_, action).unwrap();
        g.on_heartbeat(&autopilot(flavour_, custom, true), flavour_, point, 3600);
        assert_eq!(g.phase(), Phase::Monitoring, "{action} on {flavour_}");
        assert!(!g.holds_control());
        assert_eq!(g.counters().failsafes_confirmed, 1);
    }
    // ArduPlane cannot land where it is: refused at load.
    let mut c = config();
    c.link.autopilot = Autopilot::ArdupilotPlane;
    c.guidance.on_failure = FailureAction::Land;
    assert!(
        c.validate()
            .unwrap_err()
            .to_string()
            .contains("guidance.on_failure")
    );
}

#[test]
fn a_ground_station_moving_the_mission_wins_the_hand_back() {
    let copter = Autopilot::ArdupilotCopter;
    let d = turning_decision();
    let mut g = engaged_copter();
    let mut out = Vec::new();
    for k in 0..settings().clear_steps as u64 {
        let t = 2000 + 1000 * k;
        let mut snap = snapshot(t, copter, guided_mode(copter));
        // We flew past item 1 (our progress says 2); the GCS set item 4.
        snap.active_seq = Some(4);
        snap.reported_seq = Some(4);
        out = g.on_control_step(&snap, Some(&d), &Assessment::clear(), t);
    }
    assert_eq!(g.phase(), Phase::HandingBack);
    assert_eq!(mode_param(&out), Some(3.0));
    assert!(
        out.iter().all(|m| !matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT)),
        "the autopilot's own item (the GCS's choice) stands: {out:?}"
    );
}

#[test]
fn after_a_restart_the_first_heartbeat_decides() {
    let copter = Autopilot::ArdupilotCopter;
    // Left in GUIDED: the failsafe.
    let mut g = Guidance::new(settings());
    g.recover("the daemon restarted while it held control");
    assert!(g.holds_control());
    let out = g.on_heartbeat(
        &autopilot(copter, guided_mode(copter), true),
        copter,
        Default::default(),
        100,
    );
    assert_eq!(mode_param(&out), Some(3.0), "resume the mission");
    assert_eq!(g.phase(), Phase::Failsafe);
    // Not in GUIDED: nothing to do.
    let mut g = Guidance::new(settings());
    g.recover("the daemon restarted while it held control");
    let out = g.on_heartbeat(
        &autopilot(copter, mission_mode(copter), true),
        copter,
        Default::default(),
        100,
    );
    assert!(out.is_empty());
    assert!(!g.holds_control());
}

#[test]
fn disabled_never_engages_and_hands_back_if_in_control() {
    let copter = Autopilot::ArdupilotCopter;
    let d = turning_decision();
    let mut g = engaged_copter();
    let out = g.set_enabled(false, copter, Default::default(), 1500);
    assert_eq!(g.phase(), Phase::HandingBack);
    assert_eq!(mode_param(&out), Some(3.0), "AUTO again");
    g.on_heartbeat(
        &autopilot(copter, mission_mode(copter), true),
        copter,
        Default::default(),
        2500,
    );
    assert_eq!(g.phase(), Phase::Monitoring);
    let out = g.on_control_step(
        &snapshot(3000, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        3000,
    );
    assert_eq!(mode_param(&out), None, "disabled: never engages");
    assert!(
        out.iter().any(|m| matches!(m, MavMessage::COLLISION(_))),
        "still advises"
    );
    g.set_enabled(true, copter, Default::default(), 4000);
    let out = g.on_control_step(
        &snapshot(5000, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        5000,
    );
    assert_eq!(mode_param(&out), Some(4.0));
}

#[test]
fn a_steps_older_snapshot_does_not_undo_a_newer_heartbeat() {
    // The step's snapshot is taken before its solve; the heartbeat that
    // shows GUIDED may be heard while it runs. Found over a lossy link: the
    // daemon stood down from its own engagement 0.5 s after OFFBOARD showed.
    let copter = Autopilot::ArdupilotCopter;
    let d = turning_decision();
    let mut g = Guidance::new(settings());
    g.on_control_step(
        &snapshot(0, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    let mut guided = autopilot(copter, guided_mode(copter), true);
    guided.heard_ms = 1500;
    g.on_heartbeat(&guided, copter, Default::default(), 1500);
    assert_eq!(g.phase(), Phase::Engaged);
    let mut stale = snapshot(2000, copter, mission_mode(copter));
    if let Some(a) = stale.autopilot.as_mut() {
        a.heard_ms = 1000;
    }
    let out = g.on_control_step(&stale, Some(&d), &conflict_assessment(), 2000);
    assert_eq!(g.phase(), Phase::Engaged, "no stand-down on an old status");
    assert_eq!(setpoints(&out).len(), 1);
    // A newer status in a snapshot still counts.
    let mut pilot = snapshot(3000, copter, mission_mode(copter));
    if let Some(a) = pilot.autopilot.as_mut() {
        a.heard_ms = 2500;
    }
    g.on_control_step(&pilot, Some(&d), &conflict_assessment(), 3000);
    assert_eq!(g.phase(), Phase::Monitoring);
}

#[test]
fn a_conflict_during_the_hand_back_re_engages_and_our_own_auto_is_no_stand_down() {
    // Found by `evaluate` flying the daemon: handing back, the conflict came
    // again before the heartbeat showed the AUTO we had asked for; guidance
    // kept control as if still in GUIDED, then took its own AUTO for a
    // pilot's and stood down, 23 times in 1 000 encounters.
    let copter = Autopilot::ArdupilotCopter;
    let s = settings();
    let mut g = Guidance::new(s.clone());
    let d = turning_decision();
    g.on_control_step(
        &snapshot(0, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        0,
    );
    let mut t = 1000;
    g.on_control_step(
        &snapshot(t, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        t,
    );
    assert_eq!(g.phase(), Phase::Engaged);
    for _ in 0..s.clear_steps {
        t += 1000;
        g.on_control_step(
            &snapshot(t, copter, guided_mode(copter)),
            Some(&d),
            &Assessment::clear(),
            t,
        );
    }
    assert_eq!(g.phase(), Phase::HandingBack);
    // The conflict is back; the heartbeat still shows GUIDED.
    t += 1000;
    let out = g.on_control_step(
        &snapshot(t, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        t,
    );
    assert_eq!(
        out.iter().find_map(set_mode_params).map(|p| p.1),
        Some(4.0),
        "GUIDED asked for again"
    );
    assert_eq!(g.phase(), Phase::Engaging);
    // Now the heartbeat shows the AUTO we handed back to: ours, no stand-down.
    t += 1000;
    g.on_control_step(
        &snapshot(t, copter, mission_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        t,
    );
    assert!(g.holds_control(), "{:?}", g.phase());
    assert_eq!(g.counters().stand_downs, 0);
    t += 1000;
    let out = g.on_control_step(
        &snapshot(t, copter, guided_mode(copter)),
        Some(&d),
        &conflict_assessment(),
        t,
    );
    assert_eq!(g.phase(), Phase::Engaged);
    assert_eq!(setpoints(&out).len(), 1);
}
