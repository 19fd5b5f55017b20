//! The world model's trust rules, one message at a time: the vehicle clock,
//! the own position's reach, the autopilot's heartbeat, `traffic.sources`
//! and the bounds on traffic missions.

use std::collections::VecDeque;
use std::net::SocketAddr;

use crate::config::{Config, TrafficSource};
use crate::geo::{Geodetic, LocalFrame};
use crate::link::dialect::{
    ADSB_VEHICLE_DATA, ATTITUDE_DATA, AdsbAltitudeType, AdsbFlags, GLOBAL_POSITION_INT_DATA,
    HEARTBEAT_DATA, MISSION_COUNT_DATA, MISSION_ITEM_INT_DATA, MavAutopilot, MavCmd, MavFrame,
    MavMissionType, MavModeFlag, MavState, MavType,
};
use crate::link::{MavHeader, MavMessage};
use crate::model::Point;

use super::plausibility::Rejection;
use super::traffic::JUMP_STRIKES;
use super::{MAX_CLOCK_STEP_MS, MAX_TRAFFIC_SYSTEMS, TrafficMissions, World, WorldSettings};

const ORIGIN: Geodetic = Geodetic::new(47.397_742, 8.545_594, 488.0);
const AUTOPILOT: (u32, u8) = (1, 1);
const ADSB_RECEIVER: (u32, u8) = (1, 156);
const AUTO: u32 = 3;
const LOITER: u32 = 5;

fn header((system_id, component_id): (u32, u8)) -> MavHeader {
    MavHeader {
        system_id,
        component_id,
        sequence: 0,
    }
}

fn deg_e7(north: f64, east: f64) -> (i32, i32) {
    let g = LocalFrame::new(ORIGIN)
        .unwrap()
        .from_local(Point::new(north, east))
        .unwrap();
    (
        (g.lat_deg * 1e7).round() as i32,
        (g.lon_deg * 1e7).round() as i32,
    )
}

/// A position at local (north, 0) flying north at 8 m/s.
fn gpi(t_ms: u64, north: f64) -> MavMessage {
    let (lat, lon) = deg_e7(north, 0.0);
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: t_ms as u32,
        lat,
        lon,
        alt: (ORIGIN.alt_m * 1000.0) as i32,
        vx: 800,
        hdg: 0,
        ..Default::default()
    })
}

fn attitude(t_ms: u64) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: t_ms as u32,
        yaw: 0.1,
        ..Default::default()
    })
}

fn heartbeat(custom_mode: u32, armed: bool) -> MavMessage {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn adsb(icao: u32, north: f64) -> MavMessage {
    let (lat, lon) = deg_e7(north, 0.0);
    MavMessage::ADSB_VEHICLE(ADSB_VEHICLE_DATA {
        ICAO_address: icao,
        lat,
        lon,
        altitude: (ORIGIN.alt_m * 1000.0) as i32,
        hor_velocity: 1000,
        flags: AdsbFlags::ADSB_FLAGS_VALID_COORDS
            | AdsbFlags::ADSB_FLAGS_VALID_ALTITUDE
            | AdsbFlags::ADSB_FLAGS_VALID_VELOCITY,
        altitude_type: AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC,
        ..Default::default()
    })
}

fn world_with(config: impl FnOnce(&mut Config)) -> World {
    let mut c = Config::default();
    config(&mut c);
    World::new(WorldSettings::from_config(&c))
}

/// A world whose own aircraft has flown north at 8 m/s, 10 Hz, from 1 s to
/// `until_ms`, with a track 900 m north.
fn flying_until(until_ms: u64) -> World {
    let mut w = world_with(|_| {});
    let mut t = 1_000;
    while t <= until_ms {
        let r = w.apply(&header(AUTOPILOT), &gpi(t, north_at(t)), t);
        assert_eq!(r.rejected, None, "at {t}");
        t += 100;
    }
    w.apply(&header(ADSB_RECEIVER), &adsb(0x77, 900.0), until_ms);
    assert_eq!(w.traffic().len(), 1);
    w
}

fn north_at(t_ms: u64) -> f64 {
    (t_ms as f64 - 1_000.0) / 1000.0 * 8.0
}

// ---------------------------------------------------------------------------
// The vehicle clock.

#[test]
fn a_forged_far_future_attitude_resets_nothing_and_the_genuine_stream_goes_on() {
    let mut w = flying_until(60_000);
    let r = w.apply(&header(AUTOPILOT), &attitude(0x7FFF_FFFF), 60_000);
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    assert_eq!(r.vehicle_time, None);
    assert_eq!(
        w.vehicle_time_ms(),
        Some(60_000),
        "the world keeps its clock"
    );
    // The genuine messages right after it: every one taken, no reset.
    for t in (60_100..=62_000).step_by(100) {
        let r = w.apply(&header(AUTOPILOT), &attitude(t), t);
        assert_eq!(r.rejected, None, "attitude at {t}");
        let r = w.apply(&header(AUTOPILOT), &gpi(t, north_at(t)), t);
        assert_eq!((r.rejected, r.own_position), (None, Some(t)), "at {t}");
        assert!(!r.clock_reset);
    }
    assert_eq!(w.vehicle_time_ms(), Some(62_000));
    assert_eq!(w.counters().clock_resets, 0);
    assert_eq!(w.traffic().len(), 1, "the track survives");
    assert_eq!(w.rejected().clock_jump, 1);
    assert_eq!(w.rejected().total(), 1);
}

#[test]
fn one_message_far_back_is_no_reboot_but_two_that_agree_are() {
    let mut w = flying_until(300_000);
    // One forged message "after a reboot", then the genuine clock.
    let r = w.apply(&header(AUTOPILOT), &gpi(500, 0.0), 300_000);
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    assert!(!r.clock_reset);
    let r = w.apply(
        &header(AUTOPILOT),
        &gpi(300_100, north_at(300_100)),
        300_000,
    );
    assert_eq!(r.own_position, Some(300_100));
    // However far back, one message is never enough.
    let r = w.apply(&header(AUTOPILOT), &attitude(0), 300_100);
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    assert_eq!(w.counters().clock_resets, 0);
    assert!(w.own().is_some() && w.traffic().len() == 1);

    // A real reboot: the new clock is confirmed by its second message.
    let r = w.apply(&header(AUTOPILOT), &gpi(4_000, 10.0), 300_100);
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    assert!(!r.clock_reset);
    let r = w.apply(&header(AUTOPILOT), &attitude(4_100), 300_100);
    assert!(r.clock_reset, "confirmed by the second message");
    assert_eq!(r.rejected, None);
    assert_eq!(w.vehicle_time_ms(), Some(4_100));
    assert_eq!(w.traffic().len(), 0, "tracks on the old clock are gone");
    assert!(w.own().is_none());
    let r = w.apply(&header(AUTOPILOT), &gpi(4_200, 10.0), 4_100);
    assert_eq!(r.own_position, Some(4_200));
    assert_eq!(w.counters().clock_resets, 1);
}

#[test]
fn a_forward_jump_of_60_s_with_a_position_5_km_away_is_refused() {
    let mut w = flying_until(10_000);
    let before = w.own().cloned().unwrap();
    let r = w.apply(&header(AUTOPILOT), &gpi(70_000, 5_000.0), 10_000);
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    assert_eq!(w.own(), Some(&before), "the own state is kept");
    assert_eq!(w.vehicle_time_ms(), Some(10_000));
    assert_eq!(w.traffic().len(), 1, "and no track expired for it");
    // The genuine stream goes on.
    let r = w.apply(&header(AUTOPILOT), &gpi(10_100, north_at(10_100)), 10_000);
    assert_eq!(r.own_position, Some(10_100));
    // Within one clock step, 5 km is still further than anything flies.
    let t = 10_100 + MAX_CLOCK_STEP_MS;
    let r = w.apply(&header(AUTOPILOT), &gpi(t, 5_000.0), 10_100);
    assert_eq!(r.rejected, Some(Rejection::Jump));
    assert_eq!(
        w.vehicle_time_ms(),
        Some(10_100),
        "a refused position moves no clock"
    );
}

#[test]
fn a_genuine_radio_outage_is_taken_on_the_second_message_after_it() {
    let mut w = flying_until(10_000);
    // 30 s without a word; the aircraft flew on at 8 m/s.
    let t = 40_000;
    let r = w.apply(&header(AUTOPILOT), &gpi(t, north_at(t)), 10_000);
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    let r = w.apply(&header(AUTOPILOT), &gpi(t + 100, north_at(t + 100)), 10_000);
    assert_eq!((r.rejected, r.own_position), (None, Some(t + 100)));
    assert_eq!(r.vehicle_time, Some(t + 100));
    assert!(!r.clock_reset);
    assert_eq!(w.counters().clock_resumes, 1);
    // The track is now 30 s old: it expired with the new position.
    assert_eq!(w.traffic().len(), 0);
}

#[test]
fn jump_strikes_count_only_while_the_refused_positions_agree() {
    let mut w = flying_until(10_000);
    let mut t = 10_000;
    // Forged positions scattered about: each a jump, none agreeing with
    // the one before; the genuine own position holds throughout.
    for k in 0..10u32 {
        t += 100;
        let north = 3_000.0 + f64::from(k % 2) * 4_000.0;
        let r = w.apply(&header(AUTOPILOT), &gpi(t, north), t);
        assert_eq!(r.rejected, Some(Rejection::Jump), "{k}");
    }
    assert!((w.own().unwrap().position.x - north_at(10_000)).abs() < 1.0);
    // A series that agrees (an EKF reset) is followed on its JUMP_STRIKES-th.
    for k in 1..=JUMP_STRIKES {
        t += 100;
        let r = w.apply(&header(AUTOPILOT), &gpi(t, 9_000.0 + 0.8 * f64::from(k)), t);
        let expect = (k < JUMP_STRIKES).then_some(Rejection::Jump);
        assert_eq!(r.rejected, expect, "strike {k}");
    }
    assert!((w.own().unwrap().position.x - 9_000.0).abs() < 5.0);
}

// ---------------------------------------------------------------------------
// The autopilot's heartbeat.

#[test]
fn a_lone_heartbeat_in_another_mode_or_disarmed_changes_nothing_two_in_a_row_do() {
    let mut w = flying_until(2_000);
    let ap = header(AUTOPILOT);
    w.apply(&ap, &heartbeat(AUTO, true), 2_000);
    let mode = |w: &World| w.autopilot().map(|a| (a.custom_mode, a.armed));
    assert_eq!(mode(&w), Some((AUTO, true)), "the first is believed");
    // A forged one in LOITER between two genuine ones.
    w.apply(&ap, &heartbeat(LOITER, true), 2_300);
    assert_eq!(mode(&w), Some((AUTO, true)));
    assert_eq!(
        w.autopilot_pending().map(|a| (a.custom_mode, a.armed)),
        Some((LOITER, true))
    );
    w.apply(&ap, &heartbeat(AUTO, true), 3_000);
    assert_eq!(mode(&w), Some((AUTO, true)));
    assert!(w.autopilot_pending().is_none());
    // A forged one showing the aircraft disarmed: the same.
    w.apply(&ap, &heartbeat(AUTO, false), 3_300);
    w.apply(&ap, &heartbeat(AUTO, true), 4_000);
    assert_eq!(mode(&w), Some((AUTO, true)));
    // Two different lone ones in a row are two lone ones, not a change.
    w.apply(&ap, &heartbeat(LOITER, true), 4_300);
    w.apply(&ap, &heartbeat(AUTO, false), 4_600);
    w.apply(&ap, &heartbeat(AUTO, true), 5_000);
    assert_eq!(mode(&w), Some((AUTO, true)));
    assert_eq!(w.counters().lone_heartbeats, 4);
    // A real change shows in two heartbeats in a row.
    w.apply(&ap, &heartbeat(LOITER, true), 6_000);
    assert_eq!(mode(&w), Some((AUTO, true)), "not yet");
    w.apply(&ap, &heartbeat(LOITER, true), 7_000);
    assert_eq!(mode(&w), Some((LOITER, true)));
    w.apply(&ap, &heartbeat(LOITER, false), 8_000);
    w.apply(&ap, &heartbeat(LOITER, false), 9_000);
    assert_eq!(mode(&w), Some((LOITER, false)));
    assert_eq!(w.counters().autopilot_changes, 2);
    assert_eq!(w.counters().lone_heartbeats, 4);
}

// ---------------------------------------------------------------------------
// traffic.sources.

#[test]
fn traffic_is_taken_only_from_the_sources_listed() {
    let endpoint: SocketAddr = "10.0.0.9:14555".parse().unwrap();
    let mut w = world_with(|c| {
        c.traffic.sources = vec![TrafficSource::System(7), TrafficSource::Endpoint(endpoint)];
    });
    w.apply(&header(AUTOPILOT), &gpi(1_000, 0.0), 1_000);
    // The own ADS-B receiver's system (1) is not listed.
    let r = w.apply(&header(ADSB_RECEIVER), &adsb(0x51, 900.0), 1_000);
    assert_eq!(r.rejected, Some(Rejection::Source));
    // From the listed endpoint, whatever ids it claims.
    let r = w.apply_from(
        &header(ADSB_RECEIVER),
        &adsb(0x51, 900.0),
        1_000,
        Some(endpoint),
    );
    assert_eq!(r.rejected, None);
    assert!(r.track.is_some());
    // The same ids from elsewhere, or with no endpoint known: refused.
    let elsewhere: SocketAddr = "10.0.0.9:14556".parse().unwrap();
    let r = w.apply_from(
        &header(ADSB_RECEIVER),
        &adsb(0x52, 950.0),
        1_000,
        Some(elsewhere),
    );
    assert_eq!(r.rejected, Some(Rejection::Source));
    // A MAVLink traffic system by its id, from anywhere.
    let r = w.apply_from(
        &header((7, 1)),
        &heartbeat(AUTO, true),
        1_000,
        Some(elsewhere),
    );
    assert_eq!(r.new_traffic_system, Some((7, 1)));
    let r = w.apply(&header((8, 1)), &heartbeat(AUTO, true), 1_000);
    assert_eq!(
        (r.rejected, r.new_traffic_system),
        (Some(Rejection::Source), None)
    );
    let r = w.apply(&header((8, 1)), &gpi(1_000, 500.0), 1_000);
    assert_eq!(r.rejected, Some(Rejection::Source));
    assert_eq!(w.systems().len(), 1);
    assert_eq!(w.rejected().source, 4);
    assert!(w.accepts_traffic_from(7, None) && !w.accepts_traffic_from(8, None));
    // The own autopilot is never traffic, and never refused as a source.
    let r = w.apply(&header(AUTOPILOT), &gpi(1_100, 0.8), 1_000);
    assert_eq!(r.rejected, None);
}

#[test]
fn no_more_than_max_traffic_systems_are_followed() {
    let mut w = world_with(|_| {});
    for s in 2..(2 + MAX_TRAFFIC_SYSTEMS as u32 + 8) {
        w.apply(&header((s, 1)), &heartbeat(AUTO, true), 1_000);
    }
    assert_eq!(w.systems().len(), MAX_TRAFFIC_SYSTEMS);
    assert_eq!(w.rejected().capacity, 8);
}

// ---------------------------------------------------------------------------
// Traffic missions.

/// Vehicles that claim `count` mission items each and answer every
/// request the daemon sends them; checks the bounds after every message.
struct Vehicles {
    count: u16,
    queue: VecDeque<(u8, MavMessage)>,
    most_held: usize,
}

impl Vehicles {
    fn new(count: u16) -> Self {
        Self {
            count,
            queue: VecDeque::new(),
            most_held: 0,
        }
    }

    fn answer(&mut self, sent: Vec<MavMessage>) {
        for m in sent {
            match m {
                MavMessage::MISSION_REQUEST_LIST(d) => self.queue.push_back((
                    d.target_system,
                    MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                        count: self.count,
                        target_system: 1,
                        target_component: 191,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                        opaque_id: 0,
                    }),
                )),
                MavMessage::MISSION_REQUEST_INT(d) => {
                    let (x, y) = deg_e7(f64::from(d.seq) * 10.0, f64::from(d.target_system));
                    self.queue.push_back((
                        d.target_system,
                        MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
                            x,
                            y,
                            z: 50.0,
                            seq: d.seq,
                            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
                            target_system: 1,
                            target_component: 191,
                            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
                            autocontinue: 1,
                            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                            ..Default::default()
                        }),
                    ));
                }
                _ => {}
            }
        }
    }

    /// Delivers what is queued, first `only` (when given) or everything,
    /// until nothing is left to answer.
    fn run(&mut self, w: &mut World, m: &mut TrafficMissions, only: Option<u8>) {
        let total = m.limits().total;
        loop {
            let next = match only {
                Some(s) => {
                    let i = self.queue.iter().position(|(from, _)| *from == s);
                    i.and_then(|i| self.queue.remove(i))
                }
                None => self.queue.pop_front(),
            };
            let Some((from, message)) = next else { return };
            let sent = m.on_message(w, &header((u32::from(from), 1)), &message, None, 2_000);
            self.answer(sent);
            let in_memory = w.system_mission_items() + m.items_pending();
            assert!(m.items_held() <= total, "{} held", m.items_held());
            assert!(in_memory <= total, "{in_memory} items in memory");
            self.most_held = self.most_held.max(in_memory);
        }
    }
}

fn traffic_world(systems: u8) -> World {
    let mut w = world_with(|_| {});
    w.apply(&header(AUTOPILOT), &gpi(1_000, 0.0), 1_000);
    for s in 2..2 + systems {
        w.apply(&header((u32::from(s), 1)), &heartbeat(AUTO, true), 1_000);
    }
    assert_eq!(w.systems().len(), usize::from(systems));
    w
}

#[test]
fn thirty_two_systems_claiming_65535_items_each_stay_within_the_bounds() {
    let config = Config::default();
    let per_system = config.traffic.max_mission_items;
    let total = config.traffic.max_mission_items_total;
    let mut w = traffic_world(32);
    let mut m = TrafficMissions::from_config(&config);
    let mut v = Vehicles::new(u16::MAX);
    // One after the other: every download completes, capped, and the
    // oldest missions give way to the newest.
    for s in 2..34u8 {
        v.answer(m.add(&w, s, 1, 1_000));
        v.run(&mut w, &mut m, Some(s));
    }
    assert_eq!(m.stats().completed, 32);
    assert_eq!(m.stats().partial, 32);
    assert_eq!(m.missions_held(), total / per_system);
    assert_eq!(m.items_held(), total);
    assert_eq!(w.system_mission_items(), total);
    assert_eq!(m.stats().evicted, 32 - (total / per_system) as u64);
    for (s, sys) in w.systems() {
        let newest = *s >= 34 - (total / per_system) as u8;
        match &sys.mission {
            Some(mission) => {
                assert!(newest, "system {s} should have given way");
                assert_eq!(mission.len(), per_system);
                assert_eq!(mission.count, u16::MAX);
                assert!(mission.is_partial());
                assert!(mission.items.capacity() <= per_system);
            }
            None => assert!(!newest, "system {s} lost its mission"),
        }
    }
    assert_eq!(v.most_held, total);
    assert_eq!(m.items_pending(), 0);
}

#[test]
fn downloads_at_once_beyond_the_total_take_what_is_left_or_wait() {
    let mut config = Config::default();
    config.traffic.max_mission_items = 300;
    config.traffic.max_mission_items_total = 1_000;
    let mut w = traffic_world(8);
    let mut m = TrafficMissions::from_config(&config);
    let mut v = Vehicles::new(u16::MAX);
    for s in 2..10u8 {
        v.answer(m.add(&w, s, 1, 1_000));
    }
    // Every vehicle answers its count before any item flows.
    v.run(&mut w, &mut m, None);
    let lens: Vec<usize> = w
        .systems()
        .values()
        .filter_map(|s| s.mission.as_ref().map(|m| m.len()))
        .collect();
    assert_eq!(
        lens,
        [300, 300, 300, 100],
        "three whole, one with what was left"
    );
    assert_eq!(m.stats().abandoned, 4);
    assert_eq!(m.items_held(), 1_000);
    assert!(v.most_held <= 1_000);
}

#[test]
fn a_reordered_older_heartbeat_changes_no_mode() {
    use crate::link::dialect::{HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState, MavType};
    let hb = |mode: u32| {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    };
    let h = |sequence: u8| MavHeader {
        system_id: 1,
        component_id: 1,
        sequence,
    };
    let mut w = World::new(WorldSettings::from_config(&Config::default()));
    w.apply(&h(10), &hb(3), 0);
    w.apply(&h(11), &hb(4), 1000);
    w.apply(&h(12), &hb(4), 2000);
    assert_eq!(w.autopilot().map(|a| a.custom_mode), Some(4));
    // Two late copies of the AUTO heartbeat (sequence 10, behind 12).
    w.apply(&h(10), &hb(3), 2100);
    w.apply(&h(10), &hb(3), 2200);
    assert_eq!(w.autopilot().map(|a| a.custom_mode), Some(4));
    assert_eq!(w.counters().stale_heartbeats, 2);
    // Numbers wrap: 100, 200, 255, then 0 is newer.
    for (i, seq) in [100u8, 200, 255, 0].into_iter().enumerate() {
        w.apply(&h(seq), &hb(4), 3000 + 1000 * i as u64);
    }
    assert_eq!(w.counters().stale_heartbeats, 2);
}
