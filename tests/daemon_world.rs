//! The world model and the mission client from crafted messages: units and
//! flags of ADSB_VEHICLE, pressure vs geometric altitude, UTM fusion by
//! uas_id and by co-location, MAVLink traffic systems and their routes,
//! expiry, the vertical band, the nearest max_threats, refused values, own
//! state only from the configured autopilot, the vehicle clock, and the
//! mission protocol (retries, timeouts, legacy fallback, ArduPilot's home
//! item, re-download on change).

#[path = "support/shared.rs"]
mod shared;

use intentcas::config::Config;
use intentcas::geo::{Geodetic, LocalFrame};
use intentcas::link::dialect::{
    ADSB_VEHICLE_DATA, ATTITUDE_DATA, AdsbAltitudeType, AdsbFlags, GLOBAL_POSITION_INT_DATA,
    HEARTBEAT_DATA, MISSION_COUNT_DATA, MISSION_CURRENT_DATA, MISSION_ITEM_INT_DATA, MavAutopilot,
    MavCmd, MavFrame, MavMissionResult, MavMissionType, MavModeFlag, MavState, MavType,
    MissionState, UTM_GLOBAL_POSITION_DATA, UtmDataAvailFlags,
};
use intentcas::link::mission::{
    LEGACY_AFTER_TRIES, MissionClient, MissionSettings, Phase, UPLOAD_SETTLE_MS,
};
use intentcas::link::{Identity, MavHeader, MavMessage};
use intentcas::model::Point;
use intentcas::prediction::Intent;
use intentcas::world::plausibility::Rejection;
use intentcas::world::traffic::icao_from_uas_id;
use intentcas::world::{HeadingSource, World, WorldSettings};

const ORIGIN: Geodetic = Geodetic::new(47.397_742, 8.545_594, 488.0);
const AUTOPILOT: (u32, u8) = (1, 1);
const ADSB_RECEIVER: (u32, u8) = (1, 156);

fn frame() -> LocalFrame {
    LocalFrame::new(ORIGIN).unwrap()
}

fn header((system_id, component_id): (u32, u8)) -> MavHeader {
    MavHeader {
        system_id,
        component_id,
        sequence: 0,
    }
}

fn deg_e7(north: f64, east: f64) -> (i32, i32) {
    let g = frame().from_local(Point::new(north, east)).unwrap();
    (
        (g.lat_deg * 1e7).round() as i32,
        (g.lon_deg * 1e7).round() as i32,
    )
}

/// An own position at local (north, east), velocity (vn, ve) m/s.
fn gpi(t_ms: u32, north: f64, east: f64, vn: f64, ve: f64, hdg_cdeg: u16) -> MavMessage {
    let (lat, lon) = deg_e7(north, east);
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: t_ms,
        lat,
        lon,
        alt: (ORIGIN.alt_m * 1000.0) as i32,
        relative_alt: 0,
        vx: (vn * 100.0).round() as i16,
        vy: (ve * 100.0).round() as i16,
        vz: 0,
        hdg: hdg_cdeg,
    })
}

fn all_adsb_flags() -> AdsbFlags {
    AdsbFlags::ADSB_FLAGS_VALID_COORDS
        | AdsbFlags::ADSB_FLAGS_VALID_ALTITUDE
        | AdsbFlags::ADSB_FLAGS_VALID_HEADING
        | AdsbFlags::ADSB_FLAGS_VALID_VELOCITY
        | AdsbFlags::ADSB_FLAGS_VALID_CALLSIGN
        | AdsbFlags::ADSB_FLAGS_SIMULATED
}

struct Adsb {
    icao: u32,
    north: f64,
    east: f64,
    heading_deg: f64,
    speed: f64,
    alt_m: f64,
    flags: AdsbFlags,
    altitude_type: AdsbAltitudeType,
    tslc: u8,
}

impl Adsb {
    fn at(icao: u32, north: f64, east: f64, heading_deg: f64, speed: f64) -> Self {
        Self {
            icao,
            north,
            east,
            heading_deg,
            speed,
            alt_m: ORIGIN.alt_m,
            flags: all_adsb_flags(),
            altitude_type: AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC,
            tslc: 0,
        }
    }

    fn message(&self) -> MavMessage {
        let (lat, lon) = deg_e7(self.north, self.east);
        MavMessage::ADSB_VEHICLE(ADSB_VEHICLE_DATA {
            ICAO_address: self.icao,
            lat,
            lon,
            altitude: (self.alt_m * 1000.0).round() as i32,
            heading: (self.heading_deg * 100.0).round() as u16,
            hor_velocity: (self.speed * 100.0).round() as u16,
            ver_velocity: 0,
            flags: self.flags,
            squawk: 0,
            altitude_type: self.altitude_type,
            callsign: "TEST1".into(),
            emitter_type: Default::default(),
            tslc: self.tslc,
        })
    }
}

fn utm(
    uas_id: Option<[u8; 18]>,
    north: f64,
    east: f64,
    vn: f64,
    ve: f64,
    next: Option<(f64, f64)>,
) -> MavMessage {
    let (lat, lon) = deg_e7(north, east);
    let mut flags = UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
        | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
        | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE;
    let (next_lat, next_lon) = match next {
        Some((n, e)) => {
            flags |= UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_NEXT_WAYPOINT_AVAILABLE;
            deg_e7(n, e)
        }
        None => (0, 0),
    };
    if uas_id.is_some() {
        flags |= UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE;
    }
    MavMessage::UTM_GLOBAL_POSITION(UTM_GLOBAL_POSITION_DATA {
        lat,
        lon,
        alt: (ORIGIN.alt_m * 1000.0) as i32,
        next_lat,
        next_lon,
        next_alt: (ORIGIN.alt_m * 1000.0) as i32,
        vx: (vn * 100.0).round() as i16,
        vy: (ve * 100.0).round() as i16,
        uas_id: uas_id.unwrap_or([0; 18]),
        flags,
        ..Default::default()
    })
}

fn heartbeat(autopilot: MavAutopilot, mavtype: MavType, custom_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype,
        autopilot,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn world_with(config: impl FnOnce(&mut Config)) -> World {
    let mut c = Config::default();
    config(&mut c);
    World::new(WorldSettings::from_config(&c))
}

/// A world with the own aircraft at the origin, heading north at 8 m/s.
fn world_at_origin(config: impl FnOnce(&mut Config)) -> World {
    let mut w = world_with(config);
    w.apply(&header(AUTOPILOT), &gpi(1000, 0.0, 0.0, 8.0, 0.0, 0), 0);
    assert!(w.own().is_some());
    w
}

fn icao_uas(icao: u32) -> [u8; 18] {
    let mut id = [0u8; 18];
    id[0] = (icao >> 16) as u8;
    id[1] = (icao >> 8) as u8;
    id[2] = icao as u8;
    id
}

#[test]
fn adsb_units_and_flags() {
    let mut w = world_at_origin(|_| {});
    let r = w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0xABCDEF, 1000.0, 500.0, 270.0, 12.34).message(),
        1000,
    );
    assert_eq!(r.rejected, None);
    let s = w.snapshot(1000).unwrap();
    assert_eq!(s.observations.len(), 1);
    let o = &s.observations[0];
    assert!((o.speed - 12.34).abs() < 1e-9, "cm/s to m/s: {}", o.speed);
    assert!((o.state.heading - 270f64.to_radians()).abs() < 1e-9);
    assert!((o.state.x - 1000.0).abs() < 0.05 && (o.state.y - 500.0).abs() < 0.05);
    assert_eq!(s.threats[0].icao, Some(0xABCDEF));
    // Dead-reckoned to the snapshot time: 2 s later, 24.68 m further west.
    let s = w.snapshot(3000).unwrap();
    assert!((s.observations[0].state.y - (500.0 - 24.68)).abs() < 0.05);
    let track = w.traffic().by_icao(0xABCDEF).unwrap();
    assert_eq!(track.callsign.as_deref(), Some("TEST1"));

    // Without the velocity flag the speed is the assumed one; without the
    // heading flag the course is toward the own aircraft (the worst case).
    let mut a = Adsb::at(0x000111, 0.0, 2000.0, 90.0, 30.0);
    a.flags = AdsbFlags::ADSB_FLAGS_VALID_COORDS;
    w.apply(&header(ADSB_RECEIVER), &a.message(), 1000);
    let s = w.snapshot(1000).unwrap();
    let i = s
        .threats
        .iter()
        .position(|t| t.icao == Some(0x111))
        .unwrap();
    let o = &s.observations[i];
    assert_eq!(o.speed, Config::default().traffic.assumed_speed_mps);
    let h = o.state.heading.rem_euclid(std::f64::consts::TAU);
    assert!(
        (h - 270f64.to_radians()).abs() < 1e-4,
        "heading {} deg, state {:?}",
        h.to_degrees(),
        o.state
    );
    assert_eq!(
        s.threats[i].vertical_m, None,
        "no altitude flag, no altitude"
    );

    // No coordinates: nothing to place.
    let mut a = Adsb::at(0x000222, 0.0, 3000.0, 90.0, 30.0);
    a.flags = AdsbFlags::ADSB_FLAGS_VALID_VELOCITY;
    let r = w.apply(&header(ADSB_RECEIVER), &a.message(), 1000);
    assert_eq!(r.rejected, Some(Rejection::NoPosition));
    assert!(w.traffic().by_icao(0x222).is_none());
}

#[test]
fn the_own_transponder_heard_over_adsb_is_not_traffic() {
    // traffic.own_icao as a config file gives it (a TOML hex integer).
    let c = Config::from_toml_str("[traffic]\nown_icao = 0xABC123\n").unwrap();
    assert_eq!(c.traffic.own_icao, Some(0xABC123));
    let mut w = world_at_origin(|cfg| cfg.traffic = c.traffic.clone());
    // Our own ADS-B out, heard 30 m away by our own receiver.
    let r = w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0xABC123, 30.0, 0.0, 0.0, 8.0).message(),
        1000,
    );
    assert_eq!(r.rejected, None);
    assert!(w.traffic().by_icao(0xABC123).is_none());
    assert_eq!(w.counters().own_echoes, 1);
    // Any other address is traffic.
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0xABC124, 30.0, 0.0, 0.0, 8.0).message(),
        1000,
    );
    assert!(w.traffic().by_icao(0xABC124).is_some());
    // Unset (the default), the same report is traffic.
    let mut w = world_at_origin(|_| {});
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0xABC123, 30.0, 0.0, 0.0, 8.0).message(),
        1000,
    );
    assert!(w.traffic().by_icao(0xABC123).is_some());
    // An address that is not 24 bits is refused with the key named.
    for bad in ["0", "0x1000000"] {
        let e = Config::from_toml_str(&format!("[traffic]\nown_icao = {bad}\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("traffic.own_icao") && !e.contains('\n'), "{e}");
    }
}

/// The own aircraft flies north at 8 m/s for `steps` control steps with
/// ADS-B reports of `0xABC123` at `offset(k)` metres ahead of it and of
/// crossing traffic `0x000777` 40 m to the side; the steps at which the
/// shadow watch names an address.
fn shadow_flight(steps: u32, offset: impl Fn(u32) -> f64) -> (Vec<(u32, u32)>, Vec<u32>) {
    use intentcas::daemon::shadow::ShadowWatch;
    let mut w = world_with(|_| {});
    let mut watch = ShadowWatch::default();
    let mut flagged = Vec::new();
    for k in 0..steps {
        let t = 1000 * (k + 1);
        let north = 8.0 * f64::from(k);
        w.apply(
            &header(AUTOPILOT),
            &gpi(t, north, 0.0, 8.0, 0.0, 0),
            u64::from(t),
        );
        let echo = Adsb::at(0xABC123, north + offset(k), 0.0, 0.0, 8.0);
        w.apply(&header(ADSB_RECEIVER), &echo.message(), u64::from(t));
        let crossing = Adsb::at(0x000777, north, 40.0, 90.0, 8.0);
        w.apply(&header(ADSB_RECEIVER), &crossing.message(), u64::from(t));
        if let Some(icao) = watch.observe(&w.snapshot(u64::from(t)).unwrap()) {
            flagged.push((k, icao));
        }
    }
    (flagged, watch.suspects())
}

#[test]
fn a_track_that_flies_with_us_is_suspected_as_our_own_transponder() {
    use intentcas::daemon::shadow::SHADOW_STEPS;
    // Our own transponder, 12 m off (another antenna), is named once, after
    // SHADOW_STEPS steps in a row; the crossing traffic as close never is.
    let (flagged, suspects) = shadow_flight(SHADOW_STEPS + 5, |_| 12.0);
    assert_eq!(flagged, vec![(SHADOW_STEPS - 1, 0xABC123)]);
    assert_eq!(suspects, vec![0xABC123]);
    // A streak is steps in a row: one step away starts it again.
    let away = SHADOW_STEPS - 2;
    let (flagged, _) = shadow_flight(2 * SHADOW_STEPS, |k| if k == away { 300.0 } else { 12.0 });
    assert_eq!(flagged, vec![(away + SHADOW_STEPS, 0xABC123)]);
}

#[test]
fn adsb_tslc_ages_the_report_and_stale_reports_are_refused() {
    let mut w = world_at_origin(|_| {});
    let mut a = Adsb::at(0x0000AA, 1000.0, 0.0, 180.0, 10.0);
    a.tslc = 2;
    w.apply(&header(ADSB_RECEIVER), &a.message(), 5000);
    // The position was true 2 s before arrival: at arrival it is 20 m south.
    let s = w.snapshot(5000).unwrap();
    assert!((s.observations[0].state.x - 980.0).abs() < 0.05);
    a.tslc = 200;
    let r = w.apply(&header(ADSB_RECEIVER), &a.message(), 5000);
    assert_eq!(r.rejected, Some(Rejection::Stale));
}

#[test]
fn pressure_altitude_widens_the_band_honestly() {
    // Own at the origin's altitude (488 m MSL), band 300 m.
    let mut w = world_at_origin(|_| {});
    let mut geometric = Adsb::at(0x000001, 500.0, 0.0, 0.0, 10.0);
    geometric.alt_m = ORIGIN.alt_m + 350.0;
    let mut pressure = Adsb::at(0x000002, 600.0, 0.0, 0.0, 10.0);
    pressure.alt_m = ORIGIN.alt_m + 350.0;
    pressure.altitude_type = AdsbAltitudeType::ADSB_ALTITUDE_TYPE_PRESSURE_QNH;
    let mut far_pressure = Adsb::at(0x000003, 700.0, 0.0, 0.0, 10.0);
    far_pressure.alt_m = ORIGIN.alt_m + 450.0;
    far_pressure.altitude_type = AdsbAltitudeType::ADSB_ALTITUDE_TYPE_PRESSURE_QNH;
    for a in [&geometric, &pressure, &far_pressure] {
        w.apply(&header(ADSB_RECEIVER), &a.message(), 1000);
    }
    assert_eq!(w.traffic().len(), 3);
    let s = w.snapshot(1000).unwrap();
    let icaos: Vec<_> = s.threats.iter().filter_map(|t| t.icao).collect();
    // 350 m geometric is outside the band; 350 m pressure might be inside it
    // (QNH error), 450 m pressure is outside even the widened band.
    assert_eq!(icaos, vec![2]);
}

#[test]
fn utm_fuses_with_adsb_by_the_icao_in_uas_id_and_gives_next_intent() {
    let mut w = world_at_origin(|_| {});
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0xABCDEF, 800.0, 800.0, 270.0, 10.0).message(),
        1000,
    );
    let r = w.apply(
        &header(ADSB_RECEIVER),
        &utm(
            Some(icao_uas(0xABCDEF)),
            805.0,
            790.0,
            0.0,
            -10.0,
            Some((800.0, -500.0)),
        ),
        1000,
    );
    assert_eq!(r.rejected, None);
    assert_eq!(w.traffic().len(), 1, "one aircraft, one track");
    let s = w.snapshot(1000).unwrap();
    match &s.observations[0].intent {
        Intent::Next(p) => assert!((p.x - 800.0).abs() < 0.1 && (p.y + 500.0).abs() < 0.1),
        other => panic!("expected next-waypoint intent, got {other:?}"),
    }
    // The same the other way round, with the ICAO right-aligned in uas_id.
    let mut right = [0u8; 18];
    right[15..].copy_from_slice(&[0x12, 0x34, 0x56]);
    assert_eq!(icao_from_uas_id(&right), Some(0x123456));
    assert_eq!(icao_from_uas_id(&icao_uas(0x123456)), Some(0x123456));
    w.apply(
        &header(ADSB_RECEIVER),
        &utm(Some(right), -900.0, 0.0, 10.0, 0.0, None),
        1000,
    );
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x123456, -895.0, 5.0, 0.0, 10.0).message(),
        1000,
    );
    assert_eq!(w.traffic().len(), 2);
    let t = w.traffic().by_icao(0x123456).unwrap();
    assert_eq!(t.keys.uas_id, Some(right));
}

#[test]
fn utm_without_icao_fuses_by_position_and_motion_only() {
    let mut w = world_at_origin(|_| {});
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x00BEEF, 0.0, 1000.0, 270.0, 10.0).message(),
        1000,
    );
    // A PX4-style board id: no ICAO in it.
    let board: [u8; 18] = *b"PX4-BOARD-00000042";
    assert_eq!(icao_from_uas_id(&board), None);
    // Co-located (30 m) and co-moving (1 m/s apart): the same aircraft.
    w.apply(
        &header((7, 1)),
        &utm(Some(board), 20.0, 1020.0, 0.0, -9.0, None),
        1000,
    );
    assert_eq!(w.traffic().len(), 1);
    assert_eq!(
        w.traffic().by_icao(0xBEEF).unwrap().keys.uas_id,
        Some(board)
    );
    // Co-located but flying another way: another aircraft.
    let other: [u8; 18] = *b"PX4-BOARD-00000043";
    w.apply(
        &header((8, 1)),
        &utm(Some(other), 10.0, 1010.0, 10.0, 0.0, None),
        1000,
    );
    assert_eq!(w.traffic().len(), 2);
    // Far away: another aircraft too.
    let third: [u8; 18] = *b"PX4-BOARD-00000044";
    w.apply(
        &header((9, 1)),
        &utm(Some(third), 3000.0, 0.0, 0.0, -10.0, None),
        1000,
    );
    assert_eq!(w.traffic().len(), 3);
    // An anonymous UTM report (no uas_id) fuses by position with the first.
    w.apply(
        &header(ADSB_RECEIVER),
        &utm(None, 5.0, 1001.0, 0.0, -10.0, None),
        1000,
    );
    assert_eq!(w.traffic().len(), 3);
}

#[test]
fn a_traffic_system_fuses_with_its_adsb_track_and_its_mission_is_its_route() {
    let mut w = world_at_origin(|_| {});
    let r = w.apply(
        &header((11, 1)),
        &heartbeat(
            MavAutopilot::MAV_AUTOPILOT_PX4,
            MavType::MAV_TYPE_FIXED_WING,
            0,
        ),
        1000,
    );
    assert_eq!(r.new_traffic_system, Some((11, 1)));
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x0C0FFE, 1500.0, 0.0, 180.0, 10.0).message(),
        1000,
    );
    w.apply(
        &header((11, 1)),
        &gpi(77_000, 1503.0, 2.0, -10.0, 0.0, 18000),
        1000,
    );
    assert_eq!(
        w.traffic().len(),
        1,
        "ADS-B and its own position are one aircraft"
    );
    let t = w.traffic().by_icao(0x0C0FFE).unwrap();
    assert_eq!(t.keys.system_id, Some(11));
    // Its mission makes the intent a route, from its current item on.
    let mission = mission_of(&[(1000.0, 0.0), (500.0, 500.0), (0.0, 1500.0)], false);
    w.set_system_mission(11, mission);
    w.apply(
        &header((11, 1)),
        &MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq: 1,
            ..Default::default()
        }),
        1000,
    );
    let s = w.snapshot(1000).unwrap();
    match &s.observations[0].intent {
        Intent::Route(r) => {
            assert_eq!(r.len(), 2);
            assert!((r[0].x - 500.0).abs() < 0.1 && (r[0].y - 500.0).abs() < 0.1);
            // Heading toward the next waypoint: east-south-east.
            let expected = (1000.0f64).atan2(-500.0);
            assert!((r[0].heading - expected).abs() < 1e-3);
        }
        other => panic!("expected a route, got {other:?}"),
    }
    // A ground station is not traffic.
    let r = w.apply(
        &header((255, 190)),
        &heartbeat(
            MavAutopilot::MAV_AUTOPILOT_INVALID,
            MavType::MAV_TYPE_GCS,
            0,
        ),
        1000,
    );
    assert_eq!(r.new_traffic_system, None);
}

fn mission_of(points: &[(f64, f64)], home: bool) -> intentcas::link::mission::Mission {
    let mut items = Vec::new();
    let offset = u16::from(home);
    for (i, &(n, e)) in points.iter().enumerate() {
        let g = frame().from_local(Point::new(n, e)).unwrap();
        items.push(intentcas::link::mission::MissionItem {
            seq: i as u16 + offset,
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: 50.0,
            params: [0.0; 4],
            current: false,
            autocontinue: true,
        });
    }
    intentcas::link::mission::Mission {
        home: None,
        count: points.len() as u16 + offset,
        items,
        opaque_id: 0,
    }
}

#[test]
fn tracks_expire_after_the_timeout() {
    let mut w = world_at_origin(|c| c.traffic.track_timeout_s = 5.0);
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x0000F1, 900.0, 0.0, 0.0, 10.0).message(),
        1000,
    );
    w.apply(
        &header(AUTOPILOT),
        &gpi(5_900, 40.0, 0.0, 8.0, 0.0, 0),
        5_900,
    );
    assert_eq!(w.traffic().len(), 1);
    assert_eq!(w.snapshot(5_900).unwrap().observations.len(), 1);
    w.apply(
        &header(AUTOPILOT),
        &gpi(6_100, 42.0, 0.0, 8.0, 0.0, 0),
        6_100,
    );
    assert_eq!(w.traffic().len(), 0);
    assert_eq!(w.counters().expired_tracks, 1);
}

#[test]
fn only_the_nearest_max_threats_enter_nearest_first() {
    let mut w = world_at_origin(|c| c.traffic.max_threats = 3);
    let distances = [5000.0, 800.0, 3000.0, 1200.0, 400.0, 2500.0, 9000.0, 1600.0];
    for (i, d) in distances.iter().enumerate() {
        w.apply(
            &header(ADSB_RECEIVER),
            &Adsb::at(0x100 + i as u32, *d, 0.0, 180.0, 0.0).message(),
            1000,
        );
    }
    // Out of the band: the nearest of all, but 1 km above.
    let mut above = Adsb::at(0x999, 100.0, 0.0, 0.0, 10.0);
    above.alt_m = ORIGIN.alt_m + 1000.0;
    w.apply(&header(ADSB_RECEIVER), &above.message(), 1000);
    let s = w.snapshot(1000).unwrap();
    let got: Vec<f64> = s.threats.iter().map(|t| t.distance_m.round()).collect();
    assert_eq!(got, vec![400.0, 800.0, 1200.0]);
    assert_eq!(s.observations.len(), 3);
}

#[test]
fn implausible_values_are_refused_and_counted() {
    let mut w = world_at_origin(|c| c.traffic.speed_ceiling_mps = 100.0);
    let r = w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0, 500.0, 0.0, 0.0, 10.0).message(),
        1000,
    );
    assert_eq!(r.rejected, Some(Rejection::IcaoZero));
    let r = w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x51, 500.0, 0.0, 0.0, 150.0).message(),
        1000,
    );
    assert_eq!(r.rejected, Some(Rejection::Speed));
    let mut bad_heading = Adsb::at(0x52, 500.0, 0.0, 0.0, 10.0).message();
    if let MavMessage::ADSB_VEHICLE(d) = &mut bad_heading {
        d.heading = 36_000;
    }
    let r = w.apply(&header(ADSB_RECEIVER), &bad_heading, 1000);
    assert_eq!(r.rejected, Some(Rejection::Heading));
    let mut bad_lat = Adsb::at(0x53, 500.0, 0.0, 0.0, 10.0).message();
    if let MavMessage::ADSB_VEHICLE(d) = &mut bad_lat {
        d.lat = 910_000_000;
    }
    let r = w.apply(&header(ADSB_RECEIVER), &bad_lat, 1000);
    assert_eq!(r.rejected, Some(Rejection::Latitude));
    let nan_yaw = MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 1100,
        yaw: f32::NAN,
        ..Default::default()
    });
    let r = w.apply(&header(AUTOPILOT), &nan_yaw, 1000);
    assert_eq!(r.rejected, Some(Rejection::NonFinite));
    // A track that jumps faster than anything flies.
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x54, 500.0, 0.0, 0.0, 10.0).message(),
        1000,
    );
    let r = w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x54, 5000.0, 0.0, 0.0, 10.0).message(),
        2000,
    );
    assert_eq!(r.rejected, Some(Rejection::Jump));
    let counts = w.rejected();
    assert_eq!(counts.icao_zero, 1);
    assert_eq!(counts.speed, 1);
    assert_eq!(counts.heading, 1);
    assert_eq!(counts.latitude, 1);
    assert_eq!(counts.non_finite, 1);
    assert_eq!(counts.jump, 1);
    assert_eq!(counts.total(), 6);
    // Only the plausible track is held, where it was.
    assert_eq!(w.traffic().len(), 1);
    assert!((w.traffic().by_icao(0x54).unwrap().position.x - 500.0).abs() < 1.0);
}

#[test]
fn own_state_comes_only_from_the_configured_autopilot() {
    let mut w = world_with(|_| {});
    // Another component of the own system, and our own component: ignored.
    w.apply(&header((1, 2)), &gpi(1000, 100.0, 0.0, 8.0, 0.0, 0), 0);
    w.apply(&header((1, 191)), &gpi(1000, 100.0, 0.0, 8.0, 0.0, 0), 0);
    assert!(w.own().is_none());
    assert_eq!(w.counters().foreign_own_state, 1);
    // A heartbeat from a component that is not the autopilot sets no mode.
    w.apply(
        &header((1, 2)),
        &heartbeat(
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            MavType::MAV_TYPE_QUADROTOR,
            4,
        ),
        0,
    );
    assert!(w.autopilot().is_none());
    // Another system's position without its heartbeat is not traffic either.
    w.apply(&header((2, 1)), &gpi(1000, 100.0, 0.0, 8.0, 0.0, 0), 0);
    assert!(w.own().is_none());
    w.apply(&header(AUTOPILOT), &gpi(1000, 0.0, 0.0, 0.0, 8.0, 9000), 0);
    let own = w.own().unwrap();
    assert!(
        own.position.coords.norm() < 0.01,
        "the origin is the first own position"
    );
    assert!((own.heading - 90f64.to_radians()).abs() < 1e-9);
    w.apply(
        &header(AUTOPILOT),
        &heartbeat(
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            MavType::MAV_TYPE_QUADROTOR,
            3,
        ),
        0,
    );
    let ap = w.autopilot().unwrap();
    assert_eq!(ap.custom_mode, 3);
    assert!(ap.armed);
    assert_eq!(w.flavour(), intentcas::config::Autopilot::ArdupilotCopter);
}

#[test]
fn moving_the_course_over_ground_wins_over_the_nose() {
    // A plane crabbing 20 deg into a crosswind: nose 70 deg, track 90 deg.
    let mut w = world_with(|_| {});
    w.apply(
        &header(AUTOPILOT),
        &gpi(1000, 0.0, 0.0, 0.0, 15.0, 7_000),
        0,
    );
    let own = w.own().unwrap();
    assert_eq!(own.heading_source, HeadingSource::Velocity);
    assert!((own.heading - 90f64.to_radians()).abs() < 1e-9);
    // Hovering, the nose is all there is.
    w.apply(
        &header(AUTOPILOT),
        &gpi(1100, 0.0, 1.5, 0.0, 0.2, 7_000),
        1000,
    );
    let own = w.own().unwrap();
    assert_eq!(own.heading_source, HeadingSource::Reported);
    assert!((own.heading - 70f64.to_radians()).abs() < 1e-6);
}

#[test]
fn unknown_heading_falls_back_to_velocity_then_attitude() {
    let mut w = world_with(|_| {});
    w.apply(
        &header(AUTOPILOT),
        &gpi(1000, 0.0, 0.0, 0.0, 5.0, u16::MAX),
        0,
    );
    let own = w.own().unwrap();
    assert_eq!(own.heading_source, HeadingSource::Velocity);
    assert!((own.heading - 90f64.to_radians()).abs() < 1e-9);
    w.apply(
        &header(AUTOPILOT),
        &MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 1050,
            yaw: -0.5,
            ..Default::default()
        }),
        1000,
    );
    w.apply(
        &header(AUTOPILOT),
        &gpi(1100, 0.0, 0.5, 0.0, 0.2, u16::MAX),
        1050,
    );
    let own = w.own().unwrap();
    assert_eq!(own.heading_source, HeadingSource::Attitude);
    assert!((own.heading + 0.5).abs() < 1e-6);
}

#[test]
fn the_vehicle_clock_going_back_is_a_reboot_once_the_next_message_agrees() {
    let mut w = world_at_origin(|_| {});
    // 59 s of silence: the first message after it is refused, the second
    // agrees with it and the clock resumes.
    let r = w.apply(
        &header(AUTOPILOT),
        &gpi(60_000, 10.0, 0.0, 8.0, 0.0, 0),
        1000,
    );
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    let r = w.apply(
        &header(AUTOPILOT),
        &gpi(60_100, 10.8, 0.0, 8.0, 0.0, 0),
        1000,
    );
    assert_eq!(r.own_position, Some(60_100));
    w.apply(
        &header(ADSB_RECEIVER),
        &Adsb::at(0x77, 900.0, 0.0, 0.0, 10.0).message(),
        60_100,
    );
    let r = w.apply(
        &header(AUTOPILOT),
        &gpi(59_900, 9.0, 0.0, 8.0, 0.0, 0),
        60_100,
    );
    assert_eq!(r.rejected, Some(Rejection::OutOfOrder));
    assert!(!r.clock_reset);
    // The autopilot reboots. Until this change one message on the new clock
    // was a reboot at once; now the next one must agree.
    let r = w.apply(
        &header(AUTOPILOT),
        &gpi(2_000, 10.0, 0.0, 8.0, 0.0, 0),
        60_100,
    );
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    assert!(!r.clock_reset);
    assert_eq!(w.traffic().len(), 1);
    let r = w.apply(
        &header(AUTOPILOT),
        &gpi(2_100, 10.8, 0.0, 8.0, 0.0, 0),
        60_100,
    );
    assert!(r.clock_reset);
    assert_eq!(r.own_position, Some(2_100));
    assert_eq!(w.vehicle_time_ms(), Some(2_100));
    assert_eq!(
        w.traffic().len(),
        0,
        "tracks stamped on the old clock are gone"
    );
    assert_eq!(w.counters().clock_resets, 1);
    assert_eq!(w.rejected().clock_jump, 2);
}

#[test]
fn the_route_starts_at_the_active_item_and_heads_to_the_next() {
    let mut w = world_at_origin(|_| {});
    w.set_own_mission(mission_of(
        &[(0.0, 0.0), (1000.0, 0.0), (1000.0, 1000.0)],
        true,
    ));
    w.apply(
        &header(AUTOPILOT),
        &MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq: 2,
            total: 3,
            mission_state: MissionState::MISSION_STATE_ACTIVE,
            ..Default::default()
        }),
        1000,
    );
    let s = w.snapshot(1000).unwrap();
    assert_eq!(s.active_seq, Some(2));
    assert_eq!(s.route.len(), 2);
    let target = s.target().unwrap();
    assert!((target.x - 1000.0).abs() < 0.1 && target.y.abs() < 0.1);
    assert!(
        (target.heading - 90f64.to_radians()).abs() < 1e-3,
        "toward the next item"
    );
    // The last item heads away from the one before it.
    assert!((s.route[1].heading - 90f64.to_radians()).abs() < 1e-3);
    // While we fly, reaching the active item moves the route on (19 s
    // later: a clock jump, taken when the next message agrees).
    w.set_tracking_progress(true);
    let r = w.apply(
        &header(AUTOPILOT),
        &gpi(19_900, 990.0, 9.2, 0.0, 8.0, 9000),
        1000,
    );
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    w.apply(
        &header(AUTOPILOT),
        &gpi(20_000, 990.0, 10.0, 0.0, 8.0, 9000),
        1000,
    );
    let s = w.snapshot(20_000).unwrap();
    assert_eq!(s.active_seq, Some(3));
    w.set_tracking_progress(false);
    assert_eq!(w.snapshot(20_000).unwrap().active_seq, Some(2));
}

// ---- the mission client ----

const US: Identity = Identity {
    system_id: 1,
    component_id: 191,
};

fn client() -> MissionClient {
    MissionClient::new(
        1,
        1,
        MissionSettings {
            identity: US,
            timeout_ms: 1500,
            retries: 3,
            retry_after_failure_ms: 6000,
        },
    )
}

fn count(n: u16) -> MavMessage {
    MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: n,
        target_system: 1,
        target_component: 191,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: 0,
    })
}

fn item(seq: u16, north: f64, east: f64) -> MavMessage {
    let (x, y) = deg_e7(north, east);
    MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
        seq,
        x,
        y,
        z: 50.0,
        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
        frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
        target_system: 1,
        target_component: 191,
        autocontinue: 1,
        ..Default::default()
    })
}

fn requested_seq(m: &[MavMessage]) -> Option<u16> {
    #[allow(deprecated)]
    m.iter().find_map(|m| match m {
        MavMessage::MISSION_REQUEST_INT(d) => Some(d.seq),
        MavMessage::MISSION_REQUEST(d) => Some(d.seq),
        _ => None,
    })
}

#[test]
fn mission_download_with_ardupilot_home_item() {
    let mut c = client();
    c.set_home_item(true);
    let ap = header(AUTOPILOT);
    let sent = c.start(0);
    assert!(matches!(sent[..], [MavMessage::MISSION_REQUEST_LIST(_)]));
    let out = c.on_message(&ap, &count(3), 10);
    assert_eq!(requested_seq(&out.send), Some(0));
    let out = c.on_message(&ap, &item(0, 0.0, 0.0), 20);
    assert_eq!(requested_seq(&out.send), Some(1));
    let out = c.on_message(&ap, &item(1, 1000.0, 0.0), 30);
    assert_eq!(requested_seq(&out.send), Some(2));
    let out = c.on_message(&ap, &item(2, 1000.0, 1000.0), 40);
    let ack = out.send.iter().any(|m| {
        matches!(m, MavMessage::MISSION_ACK(d) if d.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED)
    });
    assert!(ack, "the download ends with an accepted MISSION_ACK");
    let mission = out.completed.expect("complete");
    assert!(mission.home.is_some(), "item 0 is ArduPilot's home");
    assert_eq!(mission.items.len(), 2);
    assert_eq!(mission.items[0].seq, 1, "the first waypoint is seq 1");
    assert_eq!(c.phase(), Phase::Done);
    // PX4 numbers waypoints from 0.
    let mut c = client();
    c.start(0);
    c.on_message(&ap, &count(1), 10);
    let out = c.on_message(&ap, &item(0, 1000.0, 0.0), 20);
    let m = out.completed.unwrap();
    assert!(m.home.is_none());
    assert_eq!(m.items[0].seq, 0);
}

#[test]
fn a_capped_client_downloads_the_first_items_and_cancels_the_rest() {
    let mut c = client();
    c.set_home_item(true);
    c.set_max_items(3);
    let ap = header(AUTOPILOT);
    c.start(0);
    let out = c.on_message(&ap, &count(u16::MAX), 10);
    assert_eq!(requested_seq(&out.send), Some(0));
    assert_eq!(c.download_target(), Some(3));
    c.on_message(&ap, &item(0, 0.0, 0.0), 20);
    c.on_message(&ap, &item(1, 100.0, 0.0), 30);
    let out = c.on_message(&ap, &item(2, 200.0, 0.0), 40);
    let cancelled = out.send.iter().any(|m| {
        matches!(m, MavMessage::MISSION_ACK(d) if d.mavtype == MavMissionResult::MAV_MISSION_OPERATION_CANCELLED)
    });
    assert!(cancelled, "the vehicle's transfer is ended: {:?}", out.send);
    assert!(requested_seq(&out.send).is_none(), "no item 3 asked for");
    let mission = out.completed.expect("complete, in part");
    assert_eq!(
        (mission.len(), mission.items.len(), mission.count),
        (3, 2, u16::MAX)
    );
    assert!(mission.is_partial());
    assert_eq!(c.phase(), Phase::Done);
    assert_eq!(c.held().map(|h| (h.count, h.items)), Some((u16::MAX, 3)));
    assert_eq!(c.items_pending(), 0);
    // The same count again is the mission held: nothing to download.
    assert!(c.on_message(&ap, &count(u16::MAX), 50).send.is_empty());
}

/// `m` as the vehicle sends it to a ground station (255/190) instead of us.
fn to_gcs(m: MavMessage) -> MavMessage {
    match m {
        MavMessage::MISSION_COUNT(mut d) => {
            (d.target_system, d.target_component) = (255, 190);
            MavMessage::MISSION_COUNT(d)
        }
        MavMessage::MISSION_ITEM_INT(mut d) => {
            (d.target_system, d.target_component) = (255, 190);
            MavMessage::MISSION_ITEM_INT(d)
        }
        other => other,
    }
}

#[test]
fn a_mission_sent_to_a_ground_station_is_overheard_in_any_order_with_repeats() {
    use intentcas::link::mission::MissionListener;
    let settings = MissionSettings {
        identity: US,
        timeout_ms: 1500,
        retries: 3,
        retry_after_failure_ms: 6000,
    };
    let ap = header(AUTOPILOT);
    let mut l = MissionListener::new(1, 1, settings);
    assert!(l.on_message(&ap, &to_gcs(count(3))).is_none());
    // The ground station's retries repeat and reorder items.
    for (seq, n, e) in [(0, 0.0, 0.0), (2, 1000.0, 1000.0), (0, 0.0, 0.0)] {
        assert!(l.on_message(&ap, &to_gcs(item(seq, n, e))).is_none());
    }
    // Not from the vehicle, or addressed to us (the client's): not counted.
    assert!(
        l.on_message(&header((255, 190)), &to_gcs(item(1, 1000.0, 0.0)))
            .is_none()
    );
    assert!(l.on_message(&ap, &item(1, 1000.0, 0.0)).is_none());
    let m = l
        .on_message(&ap, &to_gcs(item(1, 1000.0, 0.0)))
        .expect("complete");
    assert!(m.home.is_some());
    assert_eq!(
        m.items.iter().map(|i| i.seq).collect::<Vec<_>>(),
        vec![1, 2]
    );
    assert_eq!(m.count, 3);

    // The pipeline takes it as the own mission, once.
    let mut p = intentcas::daemon::Pipeline::new(&Config::default());
    p.on_message(&ap, &gpi(1000, 0.0, 0.0, 8.0, 0.0, 0));
    let download = [
        count(3),
        item(0, 0.0, 0.0),
        item(1, 1000.0, 0.0),
        item(2, 1000.0, 1000.0),
    ];
    for msg in download.clone() {
        p.on_message(&ap, &to_gcs(msg));
    }
    let held = p.world().mission().expect("the overheard mission");
    assert!(held.same_items(&m));
    for msg in download {
        p.on_message(&ap, &to_gcs(msg));
    }
    assert_eq!(
        p.report().missions.overheard,
        1,
        "the same mission again is no news"
    );
}

#[test]
#[allow(deprecated)] // the log speaks the legacy MISSION_ITEM
fn the_reference_vtol_log_holds_only_part_of_its_mission_which_is_not_taken() {
    // A ground station asked for 14 items and heard only 0-4, many times
    // over (pymavlink reads the same): an incomplete mission is no mission.
    let Some(log) = shared::path("reference-data/tlogs/uavlogviewer_vtol_sitl.tlog") else {
        return;
    };
    let settings = MissionSettings::from_config(&Config::default().link);
    let mut l = intentcas::link::mission::MissionListener::new(1, 1, settings);
    let mut seqs = std::collections::BTreeSet::new();
    let mut complete = 0;
    for e in intentcas::tlog::TlogReader::open(&log).unwrap() {
        if let MavMessage::MISSION_ITEM(d) = &e.message {
            seqs.insert(d.seq);
        }
        complete += usize::from(l.on_message(&e.header, &e.message).is_some());
    }
    assert_eq!(seqs.into_iter().collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    assert_eq!(complete, 0);
}

#[test]
fn mission_requests_are_retried_then_fall_back_to_legacy_then_fail_and_start_over() {
    let mut c = client();
    let ap = header(AUTOPILOT);
    c.start(0);
    // Nothing before the timeout.
    assert!(c.on_timeout(1000).is_empty());
    let again = c.on_timeout(1500);
    assert!(matches!(again[..], [MavMessage::MISSION_REQUEST_LIST(_)]));
    c.on_message(&ap, &count(2), 1600);
    // Item 0 unanswered: MISSION_REQUEST_INT, then the legacy form.
    let mut t = 1600;
    let mut forms = Vec::new();
    for _ in 0..3 {
        t += 1500;
        let m = c.on_timeout(t);
        #[allow(deprecated)]
        forms.push(matches!(m[..], [MavMessage::MISSION_REQUEST(_)]));
    }
    let legacy_from = LEGACY_AFTER_TRIES as usize - 1;
    assert!(forms[..legacy_from].iter().all(|&legacy| !legacy));
    assert!(
        forms[legacy_from..].iter().all(|&legacy| legacy),
        "{forms:?}"
    );
    // Retries exhausted: the download fails, and starts over later.
    t += 1500;
    assert!(c.on_timeout(t).is_empty());
    assert_eq!(c.phase(), Phase::Failed);
    assert_eq!(c.stats().failures, 1);
    assert!(c.on_timeout(t + 5000).is_empty());
    let restart = c.on_timeout(t + 6000);
    assert!(matches!(restart[..], [MavMessage::MISSION_REQUEST_LIST(_)]));
    // Items from another vehicle, or for another GCS, are not ours.
    c.on_message(&ap, &count(1), t + 6100);
    let mut foreign = item(0, 1.0, 1.0);
    if let MavMessage::MISSION_ITEM_INT(d) = &mut foreign {
        d.target_component = 190;
    }
    assert!(c.on_message(&ap, &foreign, t + 6200).completed.is_none());
    assert!(
        c.on_message(&header((5, 1)), &item(0, 1.0, 1.0), t + 6200)
            .completed
            .is_none()
    );
    assert!(
        c.on_message(&ap, &item(0, 1.0, 1.0), t + 6300)
            .completed
            .is_some()
    );
}

#[test]
fn a_changed_mission_is_downloaded_again() {
    let mut c = client();
    let ap = header(AUTOPILOT);
    c.start(0);
    c.on_message(&ap, &count(1), 10);
    c.on_message(&ap, &item(0, 1000.0, 0.0), 20);
    assert_eq!(c.phase(), Phase::Done);
    let current = |seq, total, state| {
        MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq,
            total,
            mission_state: state,
            mission_id: 0,
            ..Default::default()
        })
    };
    // Agreeing reports change nothing.
    c.on_message(&ap, &current(0, 1, MissionState::MISSION_STATE_ACTIVE), 100);
    assert!(c.on_timeout(200).is_empty());
    // A different total: download again.
    c.on_message(&ap, &current(0, 3, MissionState::MISSION_STATE_ACTIVE), 300);
    let again = c.on_timeout(300);
    assert!(matches!(again[..], [MavMessage::MISSION_REQUEST_LIST(_)]));
    c.on_message(&ap, &count(3), 310);
    for seq in 0..3 {
        c.on_message(
            &ap,
            &item(seq, 100.0 * f64::from(seq), 0.0),
            320 + u64::from(seq),
        );
    }
    assert_eq!(c.held().unwrap().items, 3);
    assert_eq!(c.stats().changes, 1);
    // An unsolicited count with another size goes straight to the items.
    let out = c.on_message(&ap, &count(2), 500);
    assert_eq!(requested_seq(&out.send), Some(0));
    c.on_message(&ap, &item(0, 5.0, 5.0), 510);
    c.on_message(&ap, &item(1, 6.0, 6.0), 520);
    assert_eq!(c.held().unwrap().items, 2);
    // Someone else uploading: download again once the upload is quiet.
    let gcs = header((255, 190));
    let upload = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: 4,
        target_system: 1,
        target_component: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: 0,
    });
    c.on_message(&gcs, &upload, 1000);
    assert!(c.on_timeout(1000 + UPLOAD_SETTLE_MS - 1).is_empty());
    let again = c.on_timeout(1000 + UPLOAD_SETTLE_MS);
    assert!(matches!(again[..], [MavMessage::MISSION_REQUEST_LIST(_)]));
}

#[test]
fn a_flood_of_distinct_aircraft_stays_bounded_and_keeps_the_nearest() {
    use intentcas::world::traffic::MAX_TRACKS;
    let mut w = world_at_origin(|_| {});
    let n = MAX_TRACKS + 500;
    let started = std::time::Instant::now();
    for round in 0..3u64 {
        for i in 0..n {
            // Along a 30 km line, the far ones first.
            let k = (n - 1 - i) as f64;
            let (north, east) = (200.0 + 20.0 * k, (k * 37.0) % 3000.0);
            let a = Adsb::at(
                0x1000 + i as u32,
                north + round as f64 * 10.0,
                east,
                0.0,
                10.0,
            );
            w.apply(&header(ADSB_RECEIVER), &a.message(), 1000 + round * 1000);
        }
    }
    let elapsed = started.elapsed();
    // Full, and the far ones coming back in later rounds were refused
    // rather than evicting nearer aircraft.
    assert_eq!(w.traffic().len(), MAX_TRACKS);
    assert!(w.rejected().capacity > 0, "{:?}", w.rejected());
    let s = w.snapshot(3000).unwrap();
    assert_eq!(s.observations.len(), Config::default().traffic.max_threats);
    // The nearest aircraft of all made it in despite the flood.
    assert_eq!(s.threats[0].icao, Some(0x1000 + n as u32 - 1));
    eprintln!("{} reports in {elapsed:?}", 3 * n);
}
