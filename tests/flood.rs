//! A traffic flood through the daemon's pipeline, on the vehicle clock:
//! 1 000 distinct aircraft on ADS-B at 10 Hz each, more aircraft than the
//! track table holds, and a whole population replaced by another. The table
//! stays within `MAX_TRACKS` (the farthest make room, the silent expire), a
//! step runs at every boundary, and only the nearest `traffic.max_threats`
//! enter the MPC. How long each of those takes is `benches/flood.rs`' job
//! (a timed unit test would measure the machine, not the code).

mod support;

use intentcas::config::Config;
use intentcas::model::{Point, Vector};
use intentcas::world::traffic::MAX_TRACKS;

use support::autopilot::{Flight, Intruder};

/// `n` aircraft on a spiral around the own start, the `i`-th at
/// `first_m + spacing_m * i` from it, each flying at 10 m/s across the line
/// of sight (so that the distances change slowly and never tie).
fn spiral(n: usize, first_icao: u32, first_m: f64, spacing_m: f64) -> Vec<Intruder> {
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.399_963; // the golden angle: evenly spread
            let r = first_m + spacing_m * i as f64;
            let dir = Vector::new(a.cos(), a.sin());
            Intruder {
                icao: first_icao + i as u32,
                position: Point::new(r * dir.x, r * dir.y),
                velocity: Vector::new(-dir.y, dir.x) * 10.0,
            }
        })
        .collect()
}

/// The ICAO addresses of the `k` aircraft nearest the own one, nearest first.
fn nearest(f: &Flight, k: usize) -> Vec<u32> {
    let own = f.own.position();
    let mut d: Vec<(f64, u32)> = f
        .intruders
        .iter()
        .map(|i| ((i.position - own).norm(), i.icao))
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0));
    d.into_iter().take(k).map(|(_, icao)| icao).collect()
}

/// The ICAO addresses the last step's MPC got, nearest first.
fn threat_icaos(f: &Flight) -> Vec<u32> {
    let last = f.steps.last().expect("a step");
    last.snapshot
        .threats
        .iter()
        .filter_map(|t| t.icao)
        .collect()
}

#[test]
fn a_thousand_aircraft_at_ten_hertz_stay_in_the_table_and_only_the_nearest_enter_the_mpc() {
    let config = Config::default();
    let max_threats = config.traffic.max_threats;
    let mut f = Flight::new(config);
    // 2 km and more away: no conflict, so the run stays a flood and nothing else.
    f.intruders = spiral(1_000, 0x10_0000, 2_000.0, 10.0);
    let mut checked = 0;
    while f.t_ms < 21_000 {
        let steps = f.steps.len();
        f.tick();
        assert!(f.pipeline.world().traffic().len() <= MAX_TRACKS);
        if f.steps.len() > steps {
            // This tick's step saw the positions of this tick.
            let request = f.steps.last().unwrap();
            assert_eq!(request.snapshot.observations.len(), max_threats);
            assert_eq!(
                threat_icaos(&f),
                nearest(&f, max_threats),
                "at {} ms the MPC got other aircraft than the nearest",
                f.t_ms
            );
            assert!(
                request.solve,
                "traffic about: the step predicts and assesses"
            );
            checked += 1;
        }
    }
    let w = f.pipeline.world();
    assert_eq!(w.traffic().len(), 1_000, "every aircraft has its track");
    assert_eq!(w.counters().max_tracks, 1_000);
    // The first round came before the first own position (no local frame
    // yet); every report after it was taken.
    let rejected = w.rejected();
    assert_eq!((rejected.no_origin, rejected.total()), (1_000, 1_000));
    assert_eq!(w.counters().traffic_reports, 199 * 1_000);
    // A step at every boundary of the 20 s: none skipped for the flood.
    let boundaries: Vec<u64> = f.steps.iter().map(|s| s.t_ms).collect();
    assert_eq!(boundaries, (2..=21).map(|s| s * 1_000).collect::<Vec<_>>());
    assert_eq!(checked, 20);
    // 2 km away nothing conflicts: every step predicted and assessed the
    // nearest, and none needed to solve.
    let report = f.pipeline.report();
    assert_eq!((report.overruns, report.solves), (0, 0));
}

#[test]
fn more_aircraft_than_the_table_holds_keep_the_nearest_and_the_silent_expire() {
    let config = Config::default();
    let max_threats = config.traffic.max_threats;
    let timeout_ms = (config.traffic.track_timeout_s * 1000.0) as u64;
    let mut f = Flight::new(config);
    // Three times the table, farthest first in each round (the order that
    // fills the table with the wrong ones before the right ones arrive).
    let mut crowd = spiral(3 * MAX_TRACKS, 0x20_0000, 1_000.0, 5.0);
    crowd.reverse();
    f.intruders = crowd;
    f.run_until(6_000);
    let w = f.pipeline.world();
    assert_eq!(
        w.traffic().len(),
        MAX_TRACKS,
        "the table is full, and no more"
    );
    assert!(
        w.rejected().capacity > 0,
        "the farthest are refused once it is full"
    );
    let mut held: Vec<u32> = w.traffic().tracks().filter_map(|t| t.keys.icao).collect();
    held.sort_unstable();
    let mut expected = nearest(&f, MAX_TRACKS);
    expected.sort_unstable();
    assert_eq!(held, expected, "the table holds the nearest aircraft");
    assert_eq!(threat_icaos(&f), nearest(&f, max_threats));

    // The whole crowd goes silent and 1 000 others arrive: the old tracks
    // expire, the new ones get the room.
    let t0 = f.t_ms;
    f.intruders = spiral(1_000, 0x40_0000, 1_500.0, 7.0);
    f.run_until(t0 + timeout_ms + 2_000);
    let w = f.pipeline.world();
    assert_eq!(w.traffic().len(), 1_000);
    assert!(
        w.traffic()
            .tracks()
            .all(|t| t.keys.icao.is_some_and(|i| i >= 0x40_0000))
    );
    assert!(w.counters().expired_tracks > 0);
    assert!(w.counters().max_tracks <= MAX_TRACKS);
    assert_eq!(threat_icaos(&f), nearest(&f, max_threats));
    let report = f.pipeline.report();
    assert_eq!(report.overruns, 0);
    assert_eq!(report.control_steps, f.steps.len() as u64);
}
