//! Bytes into the daemon's logic, the way the link hands them over: each
//! datagram is split into frames ([`frame::split_datagram`], what the UDP
//! link does), each frame decoded ([`frame::decode`]) and given both to a
//! bare [`World::apply`] and to the daemon's [`Pipeline::on_message`]; every
//! step the pipeline asks for is run (the real MPC for a few, "no decision"
//! for the rest) and its result given back. A small scripted autopilot
//! answers the pipeline's mission requests and mode commands, so that
//! random input also reaches downloads, engagements and setpoints.
//!
//! Every message the pipeline sends is checked as it goes ([`check_sent`]);
//! [`Harness::check`] checks the world model's promises: a finite own state,
//! finite tracks within the speed ceiling and the table's cap, at most
//! `MAX_TRAFFIC_SYSTEMS` traffic systems and their missions within
//! `traffic.max_mission_items_total`, counters that
//! add up against what each `apply` returned, snapshot observations that are
//! finite, nearest first and at most `traffic.max_threats`.

use intentcas::config::Config;
use intentcas::control::Controller;
use intentcas::daemon::pipeline::{CAS_TICK, Pipeline, StepRequest, StepResult, run_step};
use intentcas::guidance::{Assessment, GuidanceSettings, SETPOINT_TYPE_MASK};
use intentcas::link::dialect::{
    COMMAND_ACK_DATA, HEARTBEAT_DATA, MISSION_COUNT_DATA, MISSION_ITEM_INT_DATA, MavAutopilot,
    MavCmd, MavFrame, MavMissionType, MavModeFlag, MavResult, MavState, MavType,
};
use intentcas::link::frame::{self, FrameLayout};
use intentcas::link::{MavHeader, MavMessage};
use intentcas::prediction::Intent;
use intentcas::world::plausibility::Rejection;
use intentcas::world::traffic::MAX_TRACKS;
use intentcas::world::{MAX_TRAFFIC_SYSTEMS, Snapshot, World, WorldSettings};

use super::entropy::Entropy;
use super::inputs::{self, AUTOPILOT, DAEMON, Gen, ORIGIN_LAT_E7, ORIGIN_LON_E7};

/// What went through, for coverage assertions and the test's printout.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    /// Datagrams fed.
    pub datagrams: u64,
    /// Bytes fed.
    pub bytes: u64,
    /// Frames with a valid checksum.
    pub frames: u64,
    /// Bytes that were no valid frame.
    pub discarded_bytes: u64,
    /// Frames whose payload did not decode.
    pub decode_errors: u64,
    /// Messages given to `World::apply`.
    pub applied: u64,
    /// `Applied::own_position` seen.
    pub own_positions: u64,
    /// `Applied::clock_reset` seen.
    pub clock_resets: u64,
    /// `Applied::track` seen.
    pub track_updates: u64,
    /// `Applied::rejected`, by reason (the order of `Rejection::ALL`).
    pub rejected: [u64; Rejection::ALL.len()],
    /// `Applied::ignored_fields`, by reason.
    pub ignored_fields: [u64; Rejection::ALL.len()],
    /// Step requests.
    pub steps: u64,
    /// Steps solved with the real MPC.
    pub solves: u64,
    /// Setpoints and plane commands sent.
    pub setpoints: u64,
    /// Mode commands sent.
    pub mode_commands: u64,
    /// Mission requests sent.
    pub mission_requests: u64,
    /// Most tracks held at once.
    pub max_tracks: usize,
    /// Most observations in one step.
    pub max_observations: usize,
}

fn index(reason: Rejection) -> usize {
    Rejection::ALL
        .iter()
        .position(|&r| r == reason)
        .unwrap_or_default()
}

/// The daemon's logic fed with bytes: see the [module documentation](self).
pub struct Harness {
    /// The configuration both worlds and the pipeline run with.
    pub config: Config,
    /// A world model fed exactly what the pipeline's is.
    pub world: World,
    /// The daemon's logic.
    pub pipeline: Pipeline,
    controller: Controller,
    settings: GuidanceSettings,
    /// Real MPC solves left; later steps get "no decision".
    pub solves_left: u64,
    /// What went through.
    pub stats: Stats,
    /// The scripted autopilot's answers, waiting to be fed.
    pub replies: Vec<((u32, u8), MavMessage)>,
}

impl Harness {
    /// A harness for `config`, solving at most `solves` steps with the MPC.
    pub fn new(config: Config, solves: u64) -> Self {
        let controller = Controller::new(
            &config.controller,
            config.ownship.limits(),
            config.controller.variant,
        )
        .expect("the configuration builds a controller");
        Self {
            world: World::new(WorldSettings::from_config(&config)),
            pipeline: Pipeline::new(&config),
            settings: GuidanceSettings::from_config(&config),
            controller,
            config,
            solves_left: solves,
            stats: Stats::default(),
            replies: Vec::new(),
        }
    }

    /// Feeds one datagram: every valid frame in it, in order.
    pub fn feed_datagram(&mut self, datagram: &[u8]) {
        self.stats.datagrams += 1;
        self.stats.bytes += datagram.len() as u64;
        let mut frames: Vec<(Vec<u8>, FrameLayout)> = Vec::new();
        let discarded = frame::split_datagram(datagram, |bytes, layout| {
            frames.push((bytes.to_vec(), layout));
        });
        self.stats.discarded_bytes += discarded as u64;
        let claimed: usize = frames.iter().map(|(b, _)| b.len()).sum();
        assert_eq!(
            claimed + discarded,
            datagram.len(),
            "every byte is a frame's or discarded"
        );
        for (bytes, layout) in frames {
            self.stats.frames += 1;
            assert_eq!(layout.len, bytes.len());
            match frame::decode(&bytes, &layout) {
                Ok(message) => self.feed_message(&layout.header, &message),
                Err(_) => self.stats.decode_errors += 1,
            }
        }
    }

    /// Feeds the scripted autopilot's answers (mutated now and then, as
    /// everything else).
    pub fn feed_replies(&mut self, g: &mut Gen, e: &mut impl Entropy) {
        for (from, message) in std::mem::take(&mut self.replies) {
            let mutate = e.chance(20);
            let bytes = g.frame(e, from, &message, mutate);
            self.feed_datagram(&bytes);
        }
    }

    /// One decoded message into both worlds and the pipeline.
    pub fn feed_message(&mut self, header: &MavHeader, message: &MavMessage) {
        let now = self.world.vehicle_time_ms().unwrap_or(0);
        let applied = self.world.apply(header, message, now);
        let s = &mut self.stats;
        s.applied += 1;
        s.own_positions += u64::from(applied.own_position.is_some());
        s.clock_resets += u64::from(applied.clock_reset);
        s.track_updates += u64::from(applied.track.is_some());
        if let Some(r) = applied.rejected {
            s.rejected[index(r)] += 1;
        }
        for &r in &applied.ignored_fields {
            s.ignored_fields[index(r)] += 1;
        }
        s.max_tracks = s.max_tracks.max(self.world.traffic().len());
        if let Some(t) = applied.track {
            assert!(
                self.world.traffic().get(t).is_some(),
                "the track it names exists"
            );
        }

        let incoming = self.pipeline.on_message(header, message);
        assert_eq!(
            incoming.clock_reset, applied.clock_reset,
            "the pipeline sees the reboot the world sees"
        );
        for m in &incoming.send {
            self.on_sent(m);
        }
        if let Some(request) = incoming.step {
            self.step(request);
        }
        // The pipeline's world was fed the very same: it must agree.
        assert_eq!(self.pipeline.world().counters(), self.world.counters());
        assert_eq!(self.pipeline.world().rejected(), self.world.rejected());
    }

    fn step(&mut self, request: StepRequest) {
        self.stats.steps += 1;
        check_snapshot(&self.config, &request.snapshot);
        self.stats.max_observations = self
            .stats
            .max_observations
            .max(request.snapshot.observations.len());
        // The MPC is the slow part: spend the budget where it matters, on
        // steps that can engage (a mission, an armed autopilot flying it),
        // and on every 25th of the others.
        let eligible = !request.snapshot.route.is_empty()
            && request.snapshot.autopilot.is_some_and(|a| a.armed);
        let result =
            if request.solve && self.solves_left > 0 && (eligible || self.stats.steps % 25 == 0) {
                self.solves_left -= 1;
                self.stats.solves += 1;
                run_step(&mut self.controller, &request, &self.settings)
            } else {
                StepResult {
                    decision: None,
                    assessment: Assessment::clear(),
                }
            };
        let out = self.pipeline.on_step_result(&request, &result);
        assert!(
            out.iter()
                .any(|m| matches!(m, MavMessage::NAMED_VALUE_FLOAT(_))),
            "every step ends with CAS_TICK"
        );
        for m in &out {
            self.on_sent(m);
        }
    }

    /// Checks one message the pipeline sent and lets the scripted
    /// autopilot answer it.
    fn on_sent(&mut self, m: &MavMessage) {
        check_sent(&self.config, m);
        match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) | MavMessage::COMMAND_INT(_) => {
                self.stats.setpoints += 1;
            }
            MavMessage::MISSION_REQUEST_LIST(d) => {
                self.stats.mission_requests += 1;
                self.replies.push((
                    (u32::from(d.target_system), d.target_component.max(1)),
                    MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                        count: 3,
                        target_system: DAEMON.0 as u8,
                        target_component: DAEMON.1,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                        opaque_id: 0,
                    }),
                ));
            }
            MavMessage::MISSION_REQUEST_INT(d) => {
                self.stats.mission_requests += 1;
                let north = i32::from(d.seq) * 12_000;
                self.replies.push((
                    (u32::from(d.target_system), d.target_component.max(1)),
                    MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
                        x: ORIGIN_LAT_E7 + north,
                        y: ORIGIN_LON_E7,
                        z: 50.0,
                        seq: d.seq,
                        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
                        target_system: DAEMON.0 as u8,
                        target_component: DAEMON.1,
                        frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        autocontinue: 1,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                        ..Default::default()
                    }),
                ));
            }
            MavMessage::COMMAND_LONG(d) if d.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                self.stats.mode_commands += 1;
                self.replies.push((
                    AUTOPILOT,
                    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                        command: d.command,
                        result: MavResult::MAV_RESULT_ACCEPTED,
                        target_system: DAEMON.0 as u8,
                        target_component: DAEMON.1,
                        ..Default::default()
                    }),
                ));
                self.replies.push((
                    AUTOPILOT,
                    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                        custom_mode: d.param2 as u32,
                        mavtype: MavType::MAV_TYPE_QUADROTOR,
                        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                            | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                        system_status: MavState::MAV_STATE_ACTIVE,
                        mavlink_version: 3,
                    }),
                ));
            }
            _ => {}
        }
    }

    /// Checks every promise of the world model (and that both worlds agree).
    pub fn check(&self) {
        let w = &self.world;
        let c = w.counters();
        let s = &self.stats;
        assert_eq!(c.messages, s.applied, "messages counted");
        assert_eq!(c.own_positions, s.own_positions, "own positions counted");
        assert_eq!(c.clock_resets, s.clock_resets, "clock resets counted");
        assert_eq!(
            c.traffic_reports, s.track_updates,
            "traffic reports counted"
        );
        let rejected = w.rejected();
        for r in Rejection::ALL {
            assert_eq!(
                rejected.get(r),
                s.rejected[index(r)] + s.ignored_fields[index(r)],
                "{r:?}: counted refusals match what apply said"
            );
        }
        assert_eq!(
            rejected.total(),
            s.rejected.iter().sum::<u64>() + s.ignored_fields.iter().sum::<u64>()
        );
        check_world(&self.config, w);
        check_world(&self.config, self.pipeline.world());
        if let Some(t) = w.vehicle_time_ms() {
            match w.snapshot(t) {
                Some(snapshot) => check_snapshot(&self.config, &snapshot),
                None => assert!(
                    w.own().is_none(),
                    "a snapshot once the own aircraft is known"
                ),
            }
        }
    }
}

/// The world's state is finite and within its limits.
pub fn check_world(config: &Config, w: &World) {
    let ceiling = config.traffic.speed_ceiling_mps;
    let c = w.counters();
    assert!(
        w.traffic().len() <= MAX_TRACKS,
        "{} tracks",
        w.traffic().len()
    );
    assert!(c.max_tracks <= MAX_TRACKS);
    assert!(w.systems().len() <= MAX_TRAFFIC_SYSTEMS);
    let items: usize = w
        .systems()
        .values()
        .filter_map(|s| s.mission.as_ref())
        .map(|m| m.len())
        .sum();
    assert!(
        items <= config.traffic.max_mission_items_total,
        "{items} mission items"
    );
    let reports: u64 = w.traffic().tracks().map(|t| t.reports).sum();
    assert!(
        reports <= c.traffic_reports,
        "{reports} > {}",
        c.traffic_reports
    );
    if let Some(own) = w.own() {
        assert!(
            own.position.x.is_finite() && own.position.y.is_finite(),
            "{own:?}"
        );
        assert!(
            own.velocity.x.is_finite() && own.velocity.y.is_finite(),
            "{own:?}"
        );
        assert!(own.speed.is_finite() && own.speed <= ceiling, "{own:?}");
        assert!(own.heading.is_finite(), "{own:?}");
        assert!(
            own.lat_deg.abs() <= 90.0 && own.lon_deg.abs() <= 180.0,
            "{own:?}"
        );
        assert!(own.alt_m.is_finite() && own.relative_alt_m.is_finite());
        assert!(w.vehicle_time_ms().is_some_and(|t| t >= own.time_ms));
    }
    let now = w.vehicle_time_ms().unwrap_or(0);
    for t in w.traffic().tracks() {
        assert!(
            t.position.x.is_finite() && t.position.y.is_finite(),
            "{t:?}"
        );
        assert!(t.time_ms <= now, "a track from the future: {t:?} at {now}");
        if let Some(v) = t.speed {
            assert!(v.is_finite() && (0.0..=ceiling).contains(&v), "{t:?}");
        }
        if let Some(course) = t.course {
            assert!(course.is_finite(), "{t:?}");
        }
        if let Some(a) = t.altitude {
            assert!(a.m.is_finite(), "{t:?}");
        }
        if let Some((p, _)) = t.next_waypoint {
            assert!(p.x.is_finite() && p.y.is_finite(), "{t:?}");
        }
        assert!(t.reports > 0);
    }
}

/// What a step sees is finite, nearest first and at most `max_threats`.
pub fn check_snapshot(config: &Config, s: &Snapshot) {
    let t = &config.traffic;
    assert!(s.observations.len() <= t.max_threats);
    assert_eq!(s.observations.len(), s.threats.len());
    assert!(s.own.is_finite() && s.own_speed.is_finite() && s.own_alt_m.is_finite());
    for state in &s.route {
        assert!(state.is_finite(), "{:?}", s.route);
    }
    let top = t.speed_ceiling_mps.max(t.assumed_speed_mps);
    for (o, info) in s.observations.iter().zip(&s.threats) {
        assert!(o.state.is_finite(), "{o:?}");
        assert!(
            o.speed.is_finite() && o.speed > 0.0 && o.speed <= top,
            "{o:?}"
        );
        assert!(o.turn_rate_max.is_finite() && o.turn_rate_max > 0.0);
        match &o.intent {
            Intent::None => {}
            Intent::Next(p) => assert!(p.x.is_finite() && p.y.is_finite(), "{o:?}"),
            Intent::Route(r) => assert!(r.iter().all(|s| s.is_finite()), "{o:?}"),
            Intent::Rates(r) => assert!(r.iter().all(|u| u.is_finite()), "{o:?}"),
        }
        assert!(info.distance_m.is_finite() && info.distance_m >= 0.0);
        assert!(info.vertical_m.is_none_or(f64::is_finite));
    }
    assert!(
        s.threats
            .windows(2)
            .all(|w| w[0].distance_m <= w[1].distance_m),
        "nearest first"
    );
}

/// Whatever the daemon's logic sends is one of the messages it may send,
/// finite, for the autopilot, and within the own limits. It never arms,
/// takes off, lands, writes parameters or missions, or sends `SET_MODE`.
pub fn check_sent(config: &Config, m: &MavMessage) {
    let limits = config.ownship.limits();
    let autopilot = (
        config.link.autopilot_system_id,
        config.link.autopilot_component_id,
    );
    let eps = 1e-4;
    match m {
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
            for x in [d.vx, d.vy, d.vz, d.yaw_rate, d.x, d.y, d.z, d.yaw] {
                assert!(x.is_finite(), "{d:?}");
            }
            let v = f64::from(d.vx).hypot(f64::from(d.vy));
            assert!(
                v <= limits.speed_max + eps && v >= limits.speed_min - eps,
                "setpoint speed {v} outside the limits: {d:?}"
            );
            assert!(
                f64::from(d.yaw_rate).abs() <= limits.turn_rate_max + eps,
                "yaw rate outside the limits: {d:?}"
            );
            assert_eq!(d.type_mask.bits(), SETPOINT_TYPE_MASK);
            assert_eq!(d.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
            assert_eq!((d.target_system, d.target_component), autopilot);
        }
        MavMessage::COMMAND_INT(d) => {
            assert_eq!((d.target_system, d.target_component), autopilot);
            match d.command {
                MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED => {
                    let v = f64::from(d.param2);
                    assert!(
                        v.is_finite() && v <= limits.speed_max + eps && v >= limits.speed_min - eps,
                        "{d:?}"
                    );
                }
                MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING => {
                    assert!((0.0..360.0).contains(&d.param2), "{d:?}");
                    assert!(d.param3.is_finite() && d.param3 >= 0.0, "{d:?}");
                }
                c => panic!("COMMAND_INT {c:?} is not a command the daemon sends"),
            }
        }
        MavMessage::COMMAND_LONG(d) => {
            assert_eq!((d.target_system, d.target_component), autopilot);
            assert!(
                matches!(
                    d.command,
                    MavCmd::MAV_CMD_DO_SET_MODE | MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT
                ),
                "COMMAND_LONG {:?} is not a command the daemon sends",
                d.command
            );
            for x in [d.param1, d.param2, d.param3, d.param4] {
                assert!(x.is_finite(), "{d:?}");
            }
        }
        MavMessage::COLLISION(d) => {
            for x in [
                d.time_to_minimum_delta,
                d.altitude_minimum_delta,
                d.horizontal_minimum_delta,
            ] {
                assert!(x.is_finite(), "{d:?}");
            }
        }
        MavMessage::NAMED_VALUE_FLOAT(d) => {
            assert_eq!(d.name.to_str().unwrap_or_default(), CAS_TICK);
            assert!(d.value.is_finite());
        }
        // Words for the ground station on engage, stand-down, hand-back and
        // failsafe, and the answers of our own parameter server.
        MavMessage::STATUSTEXT(t) => {
            assert!(!t.text.to_str().unwrap_or_default().is_empty(), "{t:?}");
        }
        MavMessage::PARAM_VALUE(p) => assert!(p.param_value.is_finite(), "{p:?}"),
        // The mission client reads missions; it never writes one.
        MavMessage::MISSION_REQUEST_LIST(_)
        | MavMessage::MISSION_REQUEST_INT(_)
        | MavMessage::MISSION_ACK(_) => {}
        #[allow(deprecated)] // the legacy request, for autopilots without _INT
        MavMessage::MISSION_REQUEST(_) => {}
        other => panic!("the daemon may not send {other:?}"),
    }
}

/// A frame of `message` from `sender`, unmutated (for fixed sequences).
pub fn plain_frame(sender: (u32, u8), message: &MavMessage) -> Vec<u8> {
    frame::encode(
        intentcas::link::MavlinkVersion::V2,
        inputs::header(sender, 0),
        message,
    )
    .unwrap_or_default()
}
