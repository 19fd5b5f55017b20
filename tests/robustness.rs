//! Bad input and unwanted senders, without sockets (the daemon's logic is
//! the same code the UDP daemon runs: `tests/signing.rs` does it over UDP):
//!
//! - random and mutated frames never stop the daemon's logic and keep the
//!   world model consistent (the property test; `fuzz/` drives the same
//!   harness from libFuzzer);
//! - implausible values are refused, each under its own counter, and logged
//!   at a bounded rate; repeats and reordered reports are ignored and
//!   counted; a position that jumps faster than anything flies is refused
//!   and the track kept;
//! - an autopilot reboot (the vehicle clock going back) resets the control
//!   loop: no plan from before it is ever streamed;
//! - own state only from the configured autopilot; commands addressed to the
//!   daemon change nothing it does; every setpoint is within the own limits
//!   and finite, whatever the plan.
// Old senders still send SET_MODE, MISSION_SET_CURRENT and the *_INT frames: so
// do the tests.
#![allow(deprecated)]

mod support;

use std::io::Write;
use std::sync::{Arc, Mutex};

use intentcas::config::{Autopilot, Config, TrafficSource};
use intentcas::control::Decision;
use intentcas::daemon::pipeline::StepResult;
use intentcas::guidance::{Assessment, Phase, ThreatAssessment};
use intentcas::link::MavMessage;
use intentcas::link::dialect::{
    ATTITUDE_DATA, AdsbFlags, COMMAND_ACK_DATA, COMMAND_LONG_DATA, GLOBAL_POSITION_INT_DATA,
    HEARTBEAT_DATA, HOME_POSITION_DATA, MISSION_CLEAR_ALL_DATA, MISSION_COUNT_DATA,
    MISSION_CURRENT_DATA, MISSION_ITEM_INT_DATA, MISSION_SET_CURRENT_DATA, MavAutopilot, MavCmd,
    MavFrame, MavMissionType, MavModeFlag, MavParamType, MavResult, MavState, MavType,
    MissionState, PARAM_SET_DATA, SET_MODE_DATA, UTM_GLOBAL_POSITION_DATA, UtmDataAvailFlags,
};
use intentcas::model::{Input, Point, State, Vector};
use intentcas::mpc::{PassSide, Plan, SolveReport, SolveStatus};
use intentcas::world::plausibility::{REJECT_LOG_INTERVAL_MS, Rejection};
use intentcas::world::traffic::JUMP_STRIKES;
use intentcas::world::{World, WorldSettings};

use support::autopilot::{Flight, ORIGIN, adsb_at};
use support::entropy::{Entropy, SplitMix64};
use support::harness::{Harness, check_sent};
use support::inputs::{ADSB_RECEIVER, AUTOPILOT, DAEMON, GCS, Gen, header};

// ---------------------------------------------------------------------------
// Item 4: malformed input never stops the daemon.

#[test]
fn random_and_mutated_frames_never_panic_and_keep_the_world_consistent() {
    const FRAMES: u64 = 100_000;
    let mut config = Config::default();
    // The MPC on nonsense geometry must not make the test slow; a shorter
    // budget still exercises every fallback.
    config.controller.solve_budget_ms = 50;
    // Traffic from the own system (the ADS-B receiver) and two of the
    // generator's traffic systems; the others are refused as sources.
    config.traffic.sources = vec![
        TrafficSource::System(1),
        TrafficSource::System(2),
        TrafficSource::System(3),
    ];
    let mut h = Harness::new(config, 40);
    let mut g = Gen::new();
    let mut e = SplitMix64(0x5EED_0004);
    // Traffic before any own position: there is no local frame to put it in.
    h.feed_datagram(&support::harness::plain_frame(
        ADSB_RECEIVER,
        &adsb_at(
            &frame(),
            0xAB_0001,
            Point::new(100.0, 0.0),
            Vector::new(10.0, 0.0),
        ),
    ));
    let started = std::time::Instant::now();
    let mut datagrams = 0u64;
    while g.frames < FRAMES {
        let d = g.datagram(&mut e);
        h.feed_datagram(&d);
        h.feed_replies(&mut g, &mut e);
        datagrams += 1;
        if datagrams % 200 == 0 {
            h.check();
        }
    }
    h.check();
    let s = h.stats.clone();
    eprintln!(
        "{} frames generated in {datagrams} datagrams, {:?}: {s:#?}\nrejected {:#?}",
        g.frames,
        started.elapsed(),
        h.world.rejected()
    );
    // The run reached what it is meant to test: good frames and broken
    // ones, every refusal reason the generator can provoke, steps, solves,
    // mission downloads and setpoints.
    assert!(s.frames > FRAMES / 2, "{} valid frames", s.frames);
    assert!(s.decode_errors > 100 && s.discarded_bytes > 10_000);
    assert!(s.own_positions > 1_000 && s.clock_resets > 10 && s.track_updates > 1_000);
    // The track table's cap is the flood test's (tests/flood.rs).
    for r in Rejection::ALL {
        if r != Rejection::Capacity {
            assert!(h.world.rejected().get(r) > 0, "{r:?} never provoked");
        }
    }
    assert!(
        s.steps > 100 && s.solves > 10,
        "{} steps, {} solves",
        s.steps,
        s.solves
    );
    assert!(s.mission_requests > 0 && s.mode_commands > 0 && s.setpoints > 0);
    assert!(s.max_observations > 1);
}

#[test]
fn raw_garbage_and_truncated_streams_never_panic() {
    // Byte soup straight into the splitter: random lengths, magic bytes
    // everywhere, frames cut at every length.
    let mut h = Harness::new(Config::default(), 0);
    let mut g = Gen::new();
    let mut e = SplitMix64(7);
    let frame = support::harness::plain_frame(AUTOPILOT, &g.message(&mut e));
    for cut in 0..=frame.len() {
        h.feed_datagram(&frame[..cut]);
    }
    for _ in 0..2_000 {
        let n = e.below(600) as usize;
        let soup = support::inputs::garbage(&mut e, n);
        h.feed_datagram(&soup);
    }
    h.check();
    assert!(h.stats.discarded_bytes > 100_000);
}

// ---------------------------------------------------------------------------
// Item 5: implausible values are refused and logged.

fn frame() -> intentcas::geo::LocalFrame {
    intentcas::geo::LocalFrame::new(ORIGIN).unwrap()
}

fn deg_e7(p: Point) -> (i32, i32) {
    let g = frame().from_local(p).unwrap();
    (
        (g.lat_deg * 1e7).round() as i32,
        (g.lon_deg * 1e7).round() as i32,
    )
}

fn gpi(t_ms: u32, north: f64, east: f64, vn: f64, ve: f64, hdg: u16) -> MavMessage {
    let (lat, lon) = deg_e7(Point::new(north, east));
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: t_ms,
        lat,
        lon,
        alt: (ORIGIN.alt_m * 1000.0) as i32,
        relative_alt: 0,
        vx: (vn * 100.0).round() as i16,
        vy: (ve * 100.0).round() as i16,
        vz: 0,
        hdg,
    })
}

fn adsb(icao: u32, north: f64, east: f64, speed: f64) -> MavMessage {
    adsb_at(
        &frame(),
        icao,
        Point::new(north, east),
        Vector::new(speed, 0.0),
    )
}

fn with_adsb(
    icao: u32,
    north: f64,
    f: impl FnOnce(&mut intentcas::link::dialect::ADSB_VEHICLE_DATA),
) -> MavMessage {
    let mut m = adsb(icao, north, 0.0, 10.0);
    if let MavMessage::ADSB_VEHICLE(d) = &mut m {
        f(d);
    }
    m
}

fn with_gpi(t_ms: u32, f: impl FnOnce(&mut GLOBAL_POSITION_INT_DATA)) -> MavMessage {
    let mut m = gpi(t_ms, 0.0, 0.0, 8.0, 0.0, 0);
    if let MavMessage::GLOBAL_POSITION_INT(d) = &mut m {
        f(d);
    }
    m
}

fn utm(north: f64, ve: f64, next: Option<(i32, i32)>) -> MavMessage {
    let (lat, lon) = deg_e7(Point::new(north, 0.0));
    let mut flags = UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
        | UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE;
    let (next_lat, next_lon) = next.unwrap_or((0, 0));
    if next.is_some() {
        flags |= UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_NEXT_WAYPOINT_AVAILABLE;
    }
    MavMessage::UTM_GLOBAL_POSITION(UTM_GLOBAL_POSITION_DATA {
        lat,
        lon,
        vy: (ve * 100.0) as i16,
        next_lat,
        next_lon,
        flags,
        ..Default::default()
    })
}

fn aircraft_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 3,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A world with the own aircraft at the origin at 1 s, flying north at 8 m/s.
fn world() -> World {
    let mut c = Config::default();
    c.traffic.speed_ceiling_mps = 100.0;
    let mut w = World::new(WorldSettings::from_config(&c));
    let r = w.apply(&header(AUTOPILOT, 0), &gpi(1_000, 0.0, 0.0, 8.0, 0.0, 0), 0);
    assert_eq!(r.own_position, Some(1_000));
    w
}

/// Log lines written while `f` runs, at warning level and above.
fn captured_warnings(f: impl FnOnce()) -> String {
    #[derive(Clone)]
    struct Capture(Arc<Mutex<Vec<u8>>>);
    impl Write for Capture {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buf = Arc::new(Mutex::new(Vec::new()));
    let writer = Capture(Arc::clone(&buf));
    let subscriber = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::WARN)
        .with_ansi(false)
        .with_writer(move || writer.clone())
        .finish();
    tracing::subscriber::with_default(subscriber, f);
    let bytes = buf.lock().unwrap().clone();
    String::from_utf8(bytes).unwrap()
}

#[test]
fn implausible_values_are_refused_each_under_its_counter_and_logged() {
    let mut w = world();
    let ap = header(AUTOPILOT, 0);
    let rx = header(ADSB_RECEIVER, 0);
    let other = header((7, 1), 0);
    w.apply(&other, &aircraft_heartbeat(), 1_000);
    // (message, sender, the reason it must be refused for)
    let cases: Vec<(MavMessage, _, Rejection)> = vec![
        // NaN and infinite floats: the only float the world reads is the yaw.
        (
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: 1_010,
                yaw: f32::NAN,
                ..Default::default()
            }),
            ap,
            Rejection::NonFinite,
        ),
        (
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: 1_020,
                yaw: f32::NEG_INFINITY,
                ..Default::default()
            }),
            ap,
            Rejection::NonFinite,
        ),
        (
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: 1_030,
                yaw: 1e6,
                ..Default::default()
            }),
            ap,
            Rejection::Heading,
        ),
        // Latitude beyond +-90 deg and longitude beyond +-180, everywhere.
        (
            with_adsb(0x11, 500.0, |d| d.lat = 900_000_001),
            rx,
            Rejection::Latitude,
        ),
        (
            with_adsb(0x12, 500.0, |d| d.lat = -900_000_001),
            rx,
            Rejection::Latitude,
        ),
        (
            with_adsb(0x13, 500.0, |d| d.lon = 1_800_000_001),
            rx,
            Rejection::Longitude,
        ),
        (
            with_gpi(1_100, |d| d.lat = i32::MAX),
            ap,
            Rejection::Latitude,
        ),
        (
            with_gpi(1_200, |d| d.lon = i32::MIN),
            ap,
            Rejection::Longitude,
        ),
        // Speeds above traffic.speed_ceiling_mps (100 m/s here).
        (
            with_adsb(0x14, 500.0, |d| d.hor_velocity = 10_001),
            rx,
            Rejection::Speed,
        ),
        (utm(500.0, 150.0, None), rx, Rejection::Speed),
        (with_gpi(1_300, |d| d.vx = 10_100), ap, Rejection::Speed),
        (with_gpi(1_300, |d| d.vx = 10_100), other, Rejection::Speed),
        // ICAO address 0, also hidden above the 24 address bits.
        (with_adsb(0, 500.0, |_| {}), rx, Rejection::IcaoZero),
        (
            with_adsb(0x0100_0000, 500.0, |_| {}),
            rx,
            Rejection::IcaoZero,
        ),
        // Headings out of range: ADS-B above 359.99 deg, a traffic system's
        // hdg above 35999 (its velocity would give a course: still refused).
        (
            with_adsb(0x15, 500.0, |d| d.heading = 36_000),
            rx,
            Rejection::Heading,
        ),
        (
            with_adsb(0x16, 500.0, |d| d.heading = u16::MAX),
            rx,
            Rejection::Heading,
        ),
        (
            with_gpi(1_400, |d| {
                d.hdg = 36_000;
                d.lat += 5_000;
            }),
            other,
            Rejection::Heading,
        ),
        // No position at all, and a "fix" at 0, 0.
        (
            with_adsb(0x17, 500.0, |d| d.flags = AdsbFlags::empty()),
            rx,
            Rejection::NoPosition,
        ),
        (
            with_gpi(1_500, |d| {
                d.lat = 0;
                d.lon = 0;
            }),
            ap,
            Rejection::NoFix,
        ),
    ];
    let mut expected = [0u64; Rejection::ALL.len()];
    let logs = captured_warnings(|| {
        for (i, (m, h, reason)) in cases.iter().enumerate() {
            let r = w.apply(h, m, 1_000);
            assert_eq!(r.rejected, Some(*reason), "case {i}: {m:?}");
            assert_eq!(r.track, None, "case {i}: a refused report touches no track");
            expected[Rejection::ALL.iter().position(|x| x == reason).unwrap()] += 1;
        }
    });
    for (r, n) in Rejection::ALL.iter().zip(expected) {
        assert_eq!(w.rejected().get(*r), n, "{r:?}");
    }
    // Nothing refused got in: no track, the own aircraft where it was.
    assert_eq!(w.traffic().len(), 0);
    assert_eq!(w.counters().traffic_reports, 0);
    let own = w.own().unwrap();
    assert!(own.position.coords.norm() < 1e-6 && own.time_ms == 1_000);
    assert!(
        w.vehicle_time_ms() == Some(1_000),
        "no refused message moved the clock"
    );
    // One line per reason at first, naming the reason.
    for reason in [
        Rejection::NonFinite,
        Rejection::Latitude,
        Rejection::Speed,
        Rejection::IcaoZero,
        Rejection::Heading,
    ] {
        assert_eq!(
            logs.matches(reason.as_str()).count(),
            1,
            "{reason:?}: {logs}"
        );
    }

    // The edges are fine: 359.99 deg, 90 deg latitude, the ceiling itself,
    // hdg "unknown" (UINT16_MAX) on GLOBAL_POSITION_INT.
    let ok = [
        (with_adsb(0x21, 500.0, |d| d.heading = 35_999), rx),
        (with_adsb(0x22, 900.0, |d| d.hor_velocity = 10_000), rx),
        (with_gpi(1_600, |d| d.hdg = u16::MAX), ap),
    ];
    for (m, h) in &ok {
        let r = w.apply(h, m, 1_600);
        assert_eq!(r.rejected, None, "{m:?}");
        assert!(r.ignored_fields.is_empty());
    }
    // An own hdg out of range costs the heading, not the position.
    let r = w.apply(&ap, &with_gpi(1_700, |d| d.hdg = 40_000), 1_600);
    assert_eq!(r.rejected, None);
    assert_eq!(r.ignored_fields, vec![Rejection::Heading]);
    assert_eq!(w.own().unwrap().time_ms, 1_700);
    assert_ne!(
        w.own().unwrap().heading_source,
        intentcas::world::HeadingSource::Reported
    );
}

#[test]
fn refusals_are_logged_at_a_bounded_rate_with_their_count() {
    let mut w = world();
    let rx = header(ADSB_RECEIVER, 0);
    let ap = header(AUTOPILOT, 0);
    let logs = captured_warnings(|| {
        // 10 Hz of ICAO-0 reports for 25 s of vehicle time (the rate limit
        // runs on the autopilot's clock).
        for k in 0..250u32 {
            let t = 1_000 + k * 100;
            if k > 0 {
                w.apply(&ap, &gpi(t, 0.8 * f64::from(k), 0.0, 8.0, 0.0, 0), 0);
            }
            w.apply(&rx, &with_adsb(0, 500.0, |_| {}), u64::from(t));
        }
    });
    let lines: Vec<&str> = logs
        .lines()
        .filter(|l| l.contains("ICAO address 0"))
        .collect();
    assert_eq!(w.rejected().icao_zero, 250);
    // One line at the start and one per REJECT_LOG_INTERVAL_MS after it.
    let expected = 1 + (24_900 / REJECT_LOG_INTERVAL_MS) as usize;
    assert_eq!(lines.len(), expected, "{logs}");
    assert!(
        lines[1].contains("100 refused for this reason since the last report"),
        "{}",
        lines[1]
    );
}

#[test]
fn duplicated_and_out_of_order_reports_are_ignored_and_counted() {
    let mut w = world();
    let rx = header(ADSB_RECEIVER, 0);
    let ap = header(AUTOPILOT, 0);
    let first = adsb(0x31, 800.0, 0.0, 10.0);
    assert!(w.apply(&rx, &first, 1_000).track.is_some());
    // The same datagram again before the clock moved: a duplicate.
    let r = w.apply(&rx, &first, 1_000);
    assert_eq!(r.rejected, Some(Rejection::Duplicate));
    // A newer report at the same vehicle time (reports arrive faster than
    // the clock ticks) is news, not a repeat.
    let moved = adsb(0x31, 801.0, 0.0, 10.0);
    assert_eq!(w.apply(&rx, &moved, 1_000).rejected, None);
    assert_eq!(
        w.apply(&rx, &moved, 1_000).rejected,
        Some(Rejection::Duplicate)
    );
    // A report that says it is 2 s old after one that was fresh: reordered.
    w.apply(&ap, &gpi(2_000, 8.0, 0.0, 8.0, 0.0, 0), 1_000);
    let fresh = adsb(0x31, 810.0, 0.0, 10.0);
    assert_eq!(w.apply(&rx, &fresh, 2_000).rejected, None);
    let mut stale = adsb(0x31, 790.0, 0.0, 10.0);
    if let MavMessage::ADSB_VEHICLE(d) = &mut stale {
        d.tslc = 2;
    }
    assert_eq!(
        w.apply(&rx, &stale, 2_000).rejected,
        Some(Rejection::OutOfOrder)
    );
    let track = w.traffic().by_icao(0x31).unwrap();
    assert!(
        (track.position.x - 810.0).abs() < 0.5,
        "the newest report holds"
    );
    assert_eq!(track.reports, 3);
    let id = track.id;
    // Another source of the same aircraft at the same time is not a repeat.
    let mut icao_id = [0u8; 18];
    icao_id[..3].copy_from_slice(&[0x00, 0x00, 0x31]);
    let mut u = utm(810.0, 0.0, None);
    if let MavMessage::UTM_GLOBAL_POSITION(d) = &mut u {
        d.uas_id = icao_id;
        d.flags |= UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE;
    }
    let r = w.apply(&header((9, 1), 0), &u, 2_000);
    assert_eq!(r.rejected, None);
    assert_eq!(r.track, Some(id));
    // Own positions: the same time_boot_ms again, then an older one.
    assert_eq!(
        w.apply(&ap, &gpi(2_000, 8.0, 0.0, 8.0, 0.0, 0), 2_000)
            .rejected,
        Some(Rejection::Duplicate)
    );
    assert_eq!(
        w.apply(&ap, &gpi(1_900, 7.0, 0.0, 8.0, 0.0, 0), 2_000)
            .rejected,
        Some(Rejection::OutOfOrder)
    );
    assert_eq!(w.own().unwrap().time_ms, 2_000);
    let c = w.rejected();
    assert_eq!((c.duplicate, c.out_of_order, c.total()), (3, 2, 5));
    assert_eq!(w.counters().traffic_reports, 4);
}

#[test]
fn a_position_that_jumps_faster_than_the_ceiling_is_refused_and_the_track_kept() {
    let mut w = world();
    let rx = header(ADSB_RECEIVER, 0);
    let ap = header(AUTOPILOT, 0);
    w.apply(&rx, &adsb(0x41, 800.0, 0.0, 10.0), 1_000);
    w.apply(&ap, &gpi(2_000, 8.0, 0.0, 8.0, 0.0, 0), 1_000);
    // 1 s later, 5 km away: 5000 m/s against a 100 m/s ceiling.
    let r = w.apply(&rx, &adsb(0x41, 5_800.0, 0.0, 10.0), 2_000);
    assert_eq!(r.rejected, Some(Rejection::Jump));
    let t = w.traffic().by_icao(0x41).unwrap();
    assert!(
        (t.position.x - 800.0).abs() < 0.5 && t.reports == 1,
        "kept: {t:?}"
    );
    // A plausible report in between clears the strikes; the track goes on.
    w.apply(&ap, &gpi(3_000, 16.0, 0.0, 8.0, 0.0, 0), 2_000);
    assert_eq!(
        w.apply(&rx, &adsb(0x41, 820.0, 0.0, 10.0), 3_000).rejected,
        None
    );
    // The own position jumping is refused too: the autopilot's clock and
    // state stay where they were.
    let r = w.apply(&ap, &gpi(3_100, 9_000.0, 0.0, 8.0, 0.0, 0), 3_000);
    assert_eq!(r.rejected, Some(Rejection::Jump));
    assert_eq!(w.own().unwrap().time_ms, 3_000);
    assert_eq!(w.vehicle_time_ms(), Some(3_000));
    // ... until JUMP_STRIKES positions in a row say so: then the estimate
    // really moved (an EKF reset) and the world follows the autopilot.
    for k in 1..JUMP_STRIKES {
        let r = w.apply(&ap, &gpi(3_100 + 100 * k, 9_000.0, 0.0, 8.0, 0.0, 0), 3_000);
        let expect = if k + 1 == JUMP_STRIKES {
            None
        } else {
            Some(Rejection::Jump)
        };
        assert_eq!(r.rejected, expect, "strike {k}");
    }
    assert!((w.own().unwrap().position.x - 9_000.0).abs() < 1.0);
    assert_eq!(w.rejected().jump, u64::from(JUMP_STRIKES));
}

#[test]
fn late_datagrams_are_no_reboot_and_a_reboot_needs_two_messages_on_the_new_clock() {
    let mut w = world();
    let ap = header(AUTOPILOT, 0);
    let rx = header(ADSB_RECEIVER, 0);
    for k in 1..=60u32 {
        w.apply(
            &ap,
            &gpi(1_000 + 100 * k, 0.8 * f64::from(k), 0.0, 8.0, 0.0, 0),
            0,
        );
    }
    w.apply(&rx, &adsb(0x51, 900.0, 0.0, 10.0), 7_000);
    // Positions from 3 s ago arrive late, several in a row (a radio that
    // retried): refused, never a reboot, the world keeps going.
    for k in 0..3u32 {
        let r = w.apply(
            &ap,
            &gpi(4_000 + 100 * k, 24.0 + 0.8 * f64::from(k), 0.0, 8.0, 0.0, 0),
            7_000,
        );
        assert_eq!(r.rejected, Some(Rejection::OutOfOrder), "late {k}");
        assert!(!r.clock_reset);
    }
    let r = w.apply(&ap, &gpi(7_100, 48.8, 0.0, 8.0, 0.0, 0), 7_000);
    assert!(r.own_position.is_some() && !r.clock_reset);
    assert_eq!(w.traffic().len(), 1, "the track survives late datagrams");
    // A clock that restarted less than LATE_DATAGRAM_MAX_MS behind cannot
    // be told from a late datagram: refused as one, no reboot.
    let r = w.apply(&ap, &gpi(100, 0.0, 0.0, 8.0, 0.0, 0), 7_100);
    assert_eq!(r.rejected, Some(Rejection::OutOfOrder));
    let r = w.apply(&ap, &gpi(7_200, 49.6, 0.0, 8.0, 0.0, 0), 7_100);
    assert!(r.own_position.is_some() && !r.clock_reset);
    // The autopilot really restarted, 60 s into the flight: its clock is far
    // behind, and the second message on it confirms the reboot.
    for k in 1..=520u32 {
        w.apply(&ap, &gpi(7_200 + 100 * k, 49.6, 0.0, 0.0, 0.0, 0), 0);
    }
    w.apply(&rx, &adsb(0x52, 900.0, 0.0, 10.0), 59_200);
    let r = w.apply(&ap, &gpi(3_000, 0.0, 0.0, 8.0, 0.0, 0), 59_200);
    assert_eq!(r.rejected, Some(Rejection::ClockJump));
    assert!(!r.clock_reset);
    let r = w.apply(
        &ap,
        &MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 3_050,
            ..Default::default()
        }),
        59_200,
    );
    assert!(r.clock_reset, "confirmed");
    assert_eq!(w.vehicle_time_ms(), Some(3_050));
    assert_eq!(w.traffic().len(), 0);
    assert_eq!(w.counters().clock_resets, 1);
}

// ---------------------------------------------------------------------------
// Item 5 (the clock): an autopilot reboot resets the control loop.

fn engaged_flight(config: Config) -> Flight {
    let mut f = Flight::new(config).with_crossing_intruder();
    f.run_until(20_000);
    assert!(
        f.pipeline.holds_control(),
        "engaged by 20 s: {:?}",
        f.pipeline.guidance().phase()
    );
    assert!(f.pipeline.guidance().is_streaming());
    assert!(f.setpoints().len() > 20);
    f
}

#[test]
fn a_reboot_resets_the_control_loop_and_no_stale_plan_is_streamed() {
    let mut f = engaged_flight(Config::default());
    assert!(f.pipeline.guidance().plan().is_some());
    // Hold the next step in flight, as the daemon's solver thread does.
    f.hold_steps = true;
    f.run_until(f.t_ms + 1000);
    assert_eq!(f.held.len(), 1, "a step in flight");
    let in_flight = f.held.pop().unwrap();
    f.hold_steps = false;
    let sent_before = f.sent.len();
    let steps_before = f.steps.len();

    // The autopilot reboots: its clock restarts near zero. One message on
    // the new clock is no reboot (until this change it was); the next one
    // that agrees is.
    f.t_ms = 2_000;
    let gpi = f.gpi();
    f.deliver(AUTOPILOT, gpi);
    assert_eq!(f.clock_resets, 0, "one message is no reboot");
    assert!(f.pipeline.holds_control());
    f.t_ms = 2_100;
    let gpi = f.gpi();
    f.deliver(AUTOPILOT, gpi);
    assert_eq!(f.clock_resets, 1);
    let g = f.pipeline.guidance();
    assert_eq!(g.phase(), Phase::Monitoring);
    assert!(
        !g.is_streaming() && g.plan().is_none(),
        "the old plan is gone"
    );
    assert_eq!(f.pipeline.world().counters().clock_resets, 1);
    assert_eq!(
        f.pipeline.world().traffic().len(),
        0,
        "tracks on the old clock are gone"
    );

    // The step that was in flight comes back: it belongs to the old clock.
    let late = StepResult {
        decision: Some(decision(vec![Input::new(9.0, 0.1); 30])),
        assessment: conflict(),
    };
    assert!(f.pipeline.on_step_result(&in_flight, &late).is_empty());
    assert!(!f.pipeline.guidance().is_streaming());

    // Telemetry on the new clock: no setpoint from any old plan, and the
    // first step after the reboot starts the MPC cold.
    for _ in 0..9 {
        f.tick();
    }
    let after: Vec<&MavMessage> = f.sent[sent_before..].iter().map(|(_, m)| m).collect();
    assert!(
        !after
            .iter()
            .any(|m| matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))),
        "streamed after the reboot: {after:?}"
    );
    let first_new = f.steps[steps_before..]
        .first()
        .expect("a step on the new clock");
    assert!(first_new.t_ms < 10_000);
    assert!(!first_new.warm, "the MPC starts cold after a reboot");
    assert!(first_new.generation > in_flight.generation);
    // The mission is asked for again from the rebooted autopilot.
    assert!(
        after
            .iter()
            .any(|m| matches!(m, MavMessage::MISSION_REQUEST_LIST(_)))
    );
    // And the daemon goes on on the new clock: a step every second, the
    // intruder heard again and solved for.
    f.run_until(8_000);
    let new_steps: Vec<u64> = f.steps[steps_before..].iter().map(|s| s.t_ms).collect();
    assert_eq!(new_steps, [3_000, 4_000, 5_000, 6_000, 7_000, 8_000]);
    let last = f.steps.last().unwrap();
    assert!(last.solve && last.snapshot.observations.len() == 1);
}

// ---------------------------------------------------------------------------
// Item 11: who may talk to it.

/// Runs `f` for 40 s of vehicle time, calling `inject` after every tick.
fn fly_with(config: Config, mut inject: impl FnMut(&mut Flight)) -> Flight {
    let mut f = Flight::new(config).with_crossing_intruder();
    while f.t_ms < 40_000 {
        f.tick();
        inject(&mut f);
    }
    f
}

/// Asserts that two flights sent the same messages, naming the first
/// difference (the lists are long).
fn assert_same_output(a: &Flight, b: &Flight, what: &str) {
    let first = a
        .sent
        .iter()
        .zip(&b.sent)
        .position(|(x, y)| x != y)
        .or((a.sent.len() != b.sent.len()).then_some(a.sent.len().min(b.sent.len())));
    if let Some(i) = first {
        panic!(
            "{what}: message {i} differs ({} vs {} sent):\n  {:?}\n  {:?}",
            a.sent.len(),
            b.sent.len(),
            a.sent.get(i),
            b.sent.get(i)
        );
    }
}

#[test]
fn own_state_comes_only_from_the_configured_autopilot() {
    let clean = fly_with(Config::default(), |_| {});
    assert!(clean.setpoints().len() > 50, "the clean run engages");
    // Everyone else claims to be the own aircraft, 3 km away, in LAND, with
    // a new home and mission state: another component of the own system,
    // our own ids, a ground station, another system without a heartbeat.
    let forgers = [(1, 2), DAEMON, GCS, (42, 1)];
    // A heartbeat from another *system* that says it flies is traffic (and
    // is followed as such): the forged autopilot heartbeat comes from the
    // own system's other components only.
    let own_system_forgers = [(1, 2), DAEMON];
    let forged = fly_with(Config::default(), |f| {
        let t = f.t_ms as u32;
        let mut land = f.heartbeat();
        if let MavMessage::HEARTBEAT(d) = &mut land {
            d.custom_mode = 9;
        }
        let (lat, lon) = deg_e7(Point::new(3_000.0, 3_000.0));
        for from in own_system_forgers {
            f.deliver(from, land.clone());
        }
        for from in forgers {
            for m in [
                gpi(t + 50, 3_000.0, 3_000.0, 0.0, 20.0, 9_000),
                MavMessage::ATTITUDE(ATTITUDE_DATA {
                    time_boot_ms: t + 50,
                    yaw: 2.0,
                    ..Default::default()
                }),
                MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                    latitude: lat,
                    longitude: lon,
                    ..Default::default()
                }),
                MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
                    seq: 0,
                    mission_state: MissionState::MISSION_STATE_COMPLETE,
                    ..Default::default()
                }),
            ] {
                f.deliver(from, m);
            }
        }
    });
    assert_same_output(
        &clean,
        &forged,
        "forged own state changed what the daemon did",
    );
    let (a, b) = (clean.pipeline.world(), forged.pipeline.world());
    assert_eq!(a.own(), b.own());
    assert_eq!(a.counters().own_positions, b.counters().own_positions);
    assert!(b.counters().foreign_own_state > 0);

    // The same holds for an autopilot configured elsewhere: 1/1 is then
    // just another sender.
    let mut config = Config::default();
    config.link.autopilot_system_id = 7;
    let mut w = World::new(WorldSettings::from_config(&config));
    w.apply(&header(AUTOPILOT, 0), &gpi(1_000, 0.0, 0.0, 8.0, 0.0, 0), 0);
    assert!(w.own().is_none());
    w.apply(&header((7, 1), 0), &gpi(1_000, 0.0, 0.0, 8.0, 0.0, 0), 0);
    assert!(w.own().is_some());
}

fn commands_to(target: (u8, u8), t: u32) -> Vec<MavMessage> {
    let (target_system, target_component) = target;
    let long = |command, param1, param2| {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command,
            param1,
            param2,
            target_system,
            target_component,
            ..Default::default()
        })
    };
    vec![
        long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0),
        long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0),
        long(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 9.0),
        long(MavCmd::MAV_CMD_NAV_LAND, 0.0, 0.0),
        long(MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH, 0.0, 0.0),
        long(MavCmd::MAV_CMD_DO_SET_PARAMETER, 1.0, 0.0),
        long(MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0, 0.0),
        MavMessage::SET_MODE(SET_MODE_DATA {
            custom_mode: 9,
            target_system,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        }),
        MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 0.0,
            target_system,
            target_component,
            param_id: "AVD_ENABLE".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        }),
        MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 2,
            target_system,
            target_component,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: t,
        }),
        MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
            seq: 1,
            x: 473_000_000,
            y: 85_000_000,
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            target_system,
            target_component,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..Default::default()
        }),
        MavMessage::MISSION_CLEAR_ALL(MISSION_CLEAR_ALL_DATA {
            target_system,
            target_component,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        }),
        MavMessage::MISSION_SET_CURRENT(MISSION_SET_CURRENT_DATA {
            seq: 0,
            target_system,
            target_component,
        }),
        // A refusal of our mode change that the autopilot never sent.
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            result: MavResult::MAV_RESULT_DENIED,
            target_system,
            target_component,
            ..Default::default()
        }),
    ]
}

#[test]
fn commands_addressed_to_the_daemon_change_nothing_it_does() {
    let clean = fly_with(Config::default(), |_| {});
    let me = (DAEMON.0 as u8, DAEMON.1);
    let injected = fly_with(Config::default(), |f| {
        // Now and then rather than at every tick: a mission client that
        // waits for uploads to settle must get the chance to act on one.
        if f.t_ms % 3_000 != 1_500 {
            return;
        }
        let t = f.t_ms as u32;
        // From a ground station and another component, to us and (commands
        // only) to all. A mission upload to all components reaches the
        // autopilot too, and the daemon rightly reads its mission again.
        for from in [GCS, (1, 2), (3, 1)] {
            for target in [me, (0, 0), (me.0, 0)] {
                for m in commands_to(target, t) {
                    let mission = matches!(
                        m,
                        MavMessage::MISSION_COUNT(_)
                            | MavMessage::MISSION_ITEM_INT(_)
                            | MavMessage::MISSION_CLEAR_ALL(_)
                    );
                    // A command to every component of our system reaches
                    // the autopilot too: that is a station taking it over,
                    // and the daemon rightly stands down
                    // (`tests/daemon_guidance.rs`, `tests/authority.rs`).
                    let takes_over = target == (me.0, 0)
                        && matches!(
                            m,
                            MavMessage::COMMAND_LONG(_)
                                | MavMessage::COMMAND_INT(_)
                                | MavMessage::SET_MODE(_)
                        );
                    if target == me || !(mission || takes_over) {
                        f.deliver(from, m);
                    }
                }
            }
        }
        // Even the autopilot cannot command us (it never tries): commands
        // and parameter writes from its ids are ignored too.
        for m in commands_to(me, t).into_iter().take(9) {
            f.deliver(AUTOPILOT, m);
        }
    });
    assert!(clean.setpoints().len() > 50, "the clean run engages");
    assert_same_output(
        &clean,
        &injected,
        "a command addressed to the daemon changed what it sent",
    );
    assert_eq!(
        injected.pipeline.guidance().counters(),
        clean.pipeline.guidance().counters()
    );
    // Nothing it sent arms, changes a parameter, writes a mission or
    // commands anything but the modes and the mission item.
    let config = Config::default();
    for (_, m) in &injected.sent {
        check_sent(&config, m);
    }
}

fn report() -> SolveReport {
    SolveReport {
        status: SolveStatus::Optimal,
        scp_iterations: 1,
        clarabel_iterations: 1,
        cost: 0.0,
        min_separation_m: Some(f64::NAN),
        wall_ms: 1.0,
        side: PassSide::Clear,
        starts: 1,
        separation_rows: 0,
        separation_rows_unpruned: 0,
        fallback: None,
        interrupted: None,
    }
}

fn decision(inputs: Vec<Input>) -> Decision {
    Decision {
        plan: Plan::from_inputs(State::new(0.0, 0.0, 0.0), inputs, 1.0),
        report: report(),
        prediction_fallbacks: 0,
    }
}

fn conflict() -> Assessment {
    Assessment {
        threats: vec![ThreatAssessment {
            index: 0,
            min_distance_m: 10.0,
            step: 10,
            time_s: 10.0,
            conflict: true,
        }],
        threshold_m: 200.0,
    }
}

#[test]
fn every_setpoint_is_clamped_and_finite_whatever_the_plan() {
    let wild: Vec<Decision> = {
        let mut nan = decision(vec![Input::new(8.0, 0.0); 30]);
        nan.plan.inputs[0].v = f64::NAN;
        let mut inf_state = decision(vec![Input::new(8.0, 0.0); 30]);
        inf_state.plan.states[5].heading = f64::INFINITY;
        vec![
            decision(vec![Input::new(50.0, 3.0); 30]),
            decision(vec![Input::new(-50.0, -3.0); 30]),
            decision(vec![Input::new(0.0, 1e9); 30]),
            nan,
            inf_state,
            decision(Vec::new()),
            decision(vec![Input::new(f64::INFINITY, f64::NEG_INFINITY); 30]),
        ]
    };
    for autopilot in [
        Autopilot::ArdupilotCopter,
        Autopilot::Px4,
        Autopilot::ArdupilotPlane,
    ] {
        let mut config = Config::default();
        config.link.autopilot = autopilot;
        // A flight whose steps get the crafted plans instead of the MPC's.
        let mut f = Flight::new(config.clone()).with_crossing_intruder();
        f.hold_steps = true;
        let mut given = 0;
        let mut produced = 0;
        while f.t_ms < 40_000 {
            f.tick();
            for request in std::mem::take(&mut f.held) {
                let d = &wild[given % wild.len()];
                given += 1;
                let result = StepResult {
                    decision: Some(d.clone()),
                    assessment: conflict(),
                };
                for m in f.pipeline.on_step_result(&request, &result) {
                    check_sent(&config, &m);
                    produced += 1;
                    f.sent.push((f.t_ms, m));
                }
            }
        }
        for (_, m) in &f.sent {
            check_sent(&config, m);
        }
        let streamed = f
            .sent
            .iter()
            .filter(|(_, m)| {
                matches!(
                    m,
                    MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) | MavMessage::COMMAND_INT(_)
                )
            })
            .count();
        assert!(given > 30 && produced > 30, "{autopilot}: {given} plans");
        assert!(streamed > 30, "{autopilot}: only {streamed} setpoints");
        let c = f.pipeline.guidance().counters();
        assert!(
            c.clamped_plans > 0 && c.non_finite_plans > 0,
            "{autopilot}: {c:?}"
        );
    }
}
