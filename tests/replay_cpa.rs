//! The replay's closest approach, measured on a real flight.
//!
//! A real ArduCopter log (`../shared/reference-data/tlogs/dronekit_flight_replay.tlog`,
//! read in place; the test skips where it is absent, fails then under
//! `INTENTCAS_REQUIRE_SHARED`) is copied with the crate's own tlog reader
//! and writer into a temporary file, with an ADS-B intruder added: 1 Hz
//! `ADSB_VEHICLE` from the own system's ADS-B receiver (component 156, as
//! the simulator sends them), on a straight path chosen from the log's own
//! positions to cross the own track about 25 m away while the copter flies
//! its fastest, its closest approach half-way between two reports.
//!
//! The truth is computed here, independently of the replay: the own track
//! from the log's `GLOBAL_POSITION_INT` fixes, interpolated every
//! millisecond, against the intruder's analytic path. The replay must find
//! the closest approach within 2 m and 1 s of it, twice: with every report,
//! and with the reports stopping 1.5 s before the closest approach (reached
//! then by extrapolating the last one with its velocity). The geometry is
//! chosen so that measuring at the report instants only (what the replay
//! did before: 33.6 m at 663.4 s against a truth of 25.0 m at 663.9 s), or
//! pairing each own fix with the last intruder report before it (34.0 m),
//! misses the truth by far more than 2 m: the test catches either.

use std::path::{Path, PathBuf};

use indicatif::ProgressBar;
use intentcas::config::Config;
use intentcas::geo::{Geodetic, LocalFrame};
use intentcas::link::dialect::{ADSB_VEHICLE_DATA, AdsbAltitudeType, AdsbEmitterType, AdsbFlags};
use intentcas::link::{MavHeader, MavMessage, MavlinkVersion};
use intentcas::model::{Point, Vector};
use intentcas::replay::{self, ReplayOptions, cpa};
use intentcas::tlog::{TlogReader, TlogWriter};

#[path = "support/shared.rs"]
mod shared;

const LOG: &str = "reference-data/tlogs/dronekit_flight_replay.tlog";
/// The intruder's ICAO address.
const ICAO: u32 = 0x00C0_FFEE;
/// Its ground speed, m/s: a light aircraft (87 kt).
const INTRUDER_SPEED_MPS: f64 = 45.0;
/// Horizontal miss distance aimed at (for straight own flight), m.
const AIMED_MISS_M: f64 = 25.0;
/// Reports before and after the aimed closest approach.
const REPORTS_EACH_SIDE: i32 = 40;
/// The own system's ADS-B receiver (`MAV_COMP_ID_ADSB`).
const ADSB_COMPONENT: u8 = 156;

fn temp_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("replay-cpa-{name}"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// One own fix: log time (s from the first record) and position.
#[derive(Debug, Clone, Copy)]
struct Fix {
    t: f64,
    lat: f64,
    lon: f64,
    alt: f64,
    /// Reported ground velocity (north, east), m/s.
    v: Vector,
}

/// The own position at `t`, linearly interpolated between the fixes around
/// it (`fixes` sorted by time, at most 1 s apart: the stretch the test uses).
fn own_at(fixes: &[(f64, Point)], t: f64) -> Option<Point> {
    let i = fixes.partition_point(|f| f.0 <= t);
    let (t0, p0) = *fixes.get(i.checked_sub(1)?)?;
    let (t1, p1) = *fixes.get(i)?;
    if t1 - t0 > 1.0 || t1 <= t0 {
        return None;
    }
    let w = (t - t0) / (t1 - t0);
    Some(p0 + (p1 - p0) * w)
}

fn deg_e7(deg: f64) -> i32 {
    (deg * 1e7).round() as i32
}

#[test]
fn the_closest_approach_is_found_between_reports_on_a_real_flight() {
    let Some(log) = shared::path(LOG) else {
        return;
    };
    let reader = TlogReader::open(&log).unwrap();
    let (entries, _) = reader.clone().read_all();
    let t0_us = entries.first().expect("records").timestamp_us;
    let log_s = |us: u64| (i128::from(us) - i128::from(t0_us)) as f64 * 1e-6;

    // The own fixes, as the log has them.
    let fixes: Vec<Fix> = entries
        .iter()
        .filter(|e| (e.header.system_id, e.header.component_id) == (1, 1))
        .filter_map(|e| match &e.message {
            MavMessage::GLOBAL_POSITION_INT(d) if d.lat != 0 || d.lon != 0 => Some(Fix {
                t: log_s(e.timestamp_us),
                lat: f64::from(d.lat) * 1e-7,
                lon: f64::from(d.lon) * 1e-7,
                alt: f64::from(d.alt) / 1000.0,
                v: Vector::new(f64::from(d.vx), f64::from(d.vy)) / 100.0,
            }),
            _ => None,
        })
        .collect();
    assert!(fixes.len() > 1000, "{} fixes", fixes.len());
    assert!(
        fixes.windows(2).all(|w| w[0].t <= w[1].t),
        "log time runs on"
    );

    // Where the copter flies fastest (by its reported velocity: the
    // positions' reception times jitter by a few tenths of a second) with
    // fixes close together all around: the closest approach is aimed there.
    let dense = |t: f64| {
        let inside: Vec<f64> = fixes
            .iter()
            .map(|f| f.t)
            .filter(|&ft| (ft - t).abs() <= 20.0)
            .collect();
        inside.first().is_some_and(|&a| a < t - 19.0)
            && inside.last().is_some_and(|&b| b > t + 19.0)
            && inside.windows(2).all(|w| w[1] - w[0] < 1.0)
    };
    let aim = *fixes
        .iter()
        .filter(|f| dense(f.t))
        .max_by(|a, b| a.v.norm().total_cmp(&b.v.norm()))
        .expect("a stretch of flight with dense fixes");
    let t_aim = aim.t;

    // The intruder: straight and level at the own altitude, crossing the
    // own course at right angles, AIMED_MISS_M abeam of the own aircraft
    // at t_aim (square to the relative velocity, so that is the closest
    // approach if the copter flies straight).
    let frame = LocalFrame::new(Geodetic::new(aim.lat, aim.lon, aim.alt)).unwrap();
    let own_track: Vec<(f64, Point)> = fixes
        .iter()
        .map(|f| (f.t, frame.to_local(f.lat, f.lon).unwrap()))
        .collect();
    let p_aim = own_track[fixes.iter().position(|f| f.t == t_aim).unwrap()].1;
    let v_own = aim.v;
    let course = v_own.y.atan2(v_own.x) + std::f64::consts::FRAC_PI_2;
    let v_intruder = Vector::new(course.cos(), course.sin()) * INTRUDER_SPEED_MPS;
    let v_rel = v_intruder - v_own;
    let abeam = Vector::new(-v_rel.y, v_rel.x) / v_rel.norm();
    let p_intruder = p_aim + abeam * AIMED_MISS_M;
    let intruder_at = |t: f64| p_intruder + v_intruder * (t - t_aim);
    // Reports half a second either side of t_aim: the closest approach
    // falls between two of them.
    let report_times: Vec<f64> = (-REPORTS_EACH_SIDE..REPORTS_EACH_SIDE)
        .map(|k| t_aim + 0.5 + f64::from(k))
        .collect();

    // The truth: every millisecond over the reports' span.
    let (span_start, span_end) = (report_times[0], *report_times.last().unwrap());
    let (truth_t, truth_d) = (0..=((span_end - span_start) * 1000.0) as i64)
        .map(|ms| span_start + ms as f64 * 1e-3)
        .filter_map(|t| Some((t, (intruder_at(t) - own_at(&own_track, t)?).norm())))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    // What sampling gives: at the report instants, and each own fix with
    // the last report before it.
    let at_reports = report_times
        .iter()
        .filter_map(|&t| Some((intruder_at(t) - own_at(&own_track, t)?).norm()))
        .fold(f64::INFINITY, f64::min);
    let last_report_pairing = own_track
        .iter()
        .filter(|(t, _)| (span_start..=span_end).contains(t))
        .filter_map(|&(t, p)| {
            let last = report_times.iter().rev().find(|&&r| r <= t)?;
            Some((intruder_at(*last) - p).norm())
        })
        .fold(f64::INFINITY, f64::min);
    eprintln!(
        "aimed at {t_aim:.2} s (own {:.1} m/s); truth {truth_d:.2} m at {truth_t:.3} s; \
         at the report instants {at_reports:.2} m; last report with each own fix \
         {last_report_pairing:.2} m",
        v_own.norm()
    );
    assert!(
        (15.0..35.0).contains(&truth_d),
        "the geometry passes close: {truth_d}"
    );
    assert!(
        at_reports - truth_d > 5.0 && last_report_pairing - truth_d > 5.0,
        "the geometry must tell a sampled closest approach from the true one"
    );

    // Two copies: with every report, and with the reports stopping 1.5 s
    // before the closest approach, which must then be reached by
    // extrapolating the last one with its velocity.
    let last_before = report_times
        .iter()
        .copied()
        .filter(|&t| t < truth_t - 1.0)
        .fold(f64::NEG_INFINITY, f64::max);
    let cut: Vec<f64> = report_times
        .iter()
        .copied()
        .filter(|&t| t <= last_before)
        .collect();
    assert!(truth_t - last_before < cpa::MAX_EXTRAPOLATION_S);
    let dir = temp_dir("injected");
    let alt_mm = (aim.alt * 1000.0).round() as i32;
    let heading_cdeg = (course.to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000;
    let report = |k: usize, t: f64| {
        let g = frame.from_local(intruder_at(t)).unwrap();
        let header = MavHeader {
            system_id: 1,
            component_id: ADSB_COMPONENT,
            sequence: k as u8,
        };
        let message = MavMessage::ADSB_VEHICLE(ADSB_VEHICLE_DATA {
            ICAO_address: ICAO,
            lat: deg_e7(g.lat_deg),
            lon: deg_e7(g.lon_deg),
            altitude: alt_mm,
            heading: heading_cdeg,
            hor_velocity: (INTRUDER_SPEED_MPS * 100.0).round() as u16,
            ver_velocity: 0,
            flags: AdsbFlags::ADSB_FLAGS_VALID_COORDS
                | AdsbFlags::ADSB_FLAGS_VALID_ALTITUDE
                | AdsbFlags::ADSB_FLAGS_VALID_HEADING
                | AdsbFlags::ADSB_FLAGS_VALID_VELOCITY
                | AdsbFlags::ADSB_FLAGS_VALID_CALLSIGN,
            squawk: 1200,
            altitude_type: AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC,
            callsign: "CPATEST".into(),
            emitter_type: AdsbEmitterType::ADSB_EMITTER_TYPE_LIGHT,
            tslc: 0,
        });
        (header, message)
    };
    let to_us = |t: f64| t0_us + (t * 1e6).round() as u64;
    for (name, times) in [("all-reports", &report_times), ("reports-stop-early", &cut)] {
        // The copy, with the intruder's reports among the log's own records.
        let injected = dir.join(format!("{name}.tlog"));
        let mut writer = TlogWriter::create(&injected).unwrap();
        let mut next = 0;
        for e in &entries {
            while let Some(&t) = times.get(next) {
                if to_us(t) > e.timestamp_us {
                    break;
                }
                let (header, message) = report(next, t);
                writer
                    .write_message(to_us(t), MavlinkVersion::V1, header, &message)
                    .unwrap();
                next += 1;
            }
            writer
                .write_frame(e.timestamp_us, reader.frame_bytes(e))
                .unwrap();
        }
        assert_eq!(next, times.len(), "every report written");
        writer.flush().unwrap();
        drop(writer);

        let r = replay::analyse_file(
            &injected,
            &ReplayOptions::new(Config::default()),
            &ProgressBar::hidden(),
        )
        .unwrap();
        eprintln!("{name}:\n{}", r.table());
        let track = r
            .tracks
            .iter()
            .find(|t| t.icao == Some(ICAO))
            .expect("the intruder's track");
        assert_eq!(track.by_source.adsb, times.len() as u64);
        assert_eq!(track.callsign.as_deref(), Some("CPATEST"));
        // The daemon's world took the reports as traffic too.
        assert_eq!(r.daemon.world.traffic_reports, times.len() as u64);

        let min = track.min_separation_m.expect("a closest approach");
        let at = track.time_of_min_s.expect("its time");
        let extrapolated = track.extrapolated_at_min_s.expect("placed");
        let at_reports = track.min_separation_at_reports_m.expect("at reports");
        eprintln!(
            "{name}: replay {min:.2} m at {at:.3} s (extrapolated {extrapolated:.2} s); \
             at its report instants {at_reports:.2} m"
        );
        assert!(
            (min - truth_d).abs() <= 2.0,
            "{name}: replay {min:.2} m vs truth {truth_d:.2} m"
        );
        assert!(
            (at - truth_t).abs() <= 1.0,
            "{name}: replay at {at:.3} s vs truth at {truth_t:.3} s"
        );
        assert!(at_reports - min > 5.0, "{name}: {at_reports} vs {min}");
        if name == "all-reports" {
            assert_eq!(extrapolated, 0.0, "between reports, interpolated");
        } else {
            assert!(
                (extrapolated - (at - last_before)).abs() < 1e-6,
                "{name}: extrapolated {extrapolated} s"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
