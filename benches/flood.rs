//! A traffic flood through the daemon's logic, timed: 1 000 distinct ICAO
//! addresses on ADS-B at 10 Hz each, as frames (split, decoded and given to
//! `Pipeline::on_message`, what the daemon does with every datagram), with
//! the own aircraft's position at 10 Hz on the vehicle clock, then further
//! populations of 1 000 replacing the one before (the table must give the
//! room back). Measured on this process:
//!
//! - the time to take in one ADS-B report with 1 000 tracks present, and
//!   one 10 Hz round of 1 000 of them;
//! - `World::snapshot` with 1 000 tracks (it ranks them all and keeps the
//!   nearest `traffic.max_threats`);
//! - a full control step (`run_step`: prediction, scenario trees, the MPC
//!   and the conflict assessment) on the 5 nearest of them;
//! - resident memory (`VmRSS` from `/proc/self/status`) before the flood
//!   and after each of four populations of 1 000 (each replacing the one
//!   before: 4 000 aircraft heard in all); `VmHWM` at the end.
//!
//! - the time to split one 60 KB UDP datagram of garbage into frames
//!   (`frame::split_datagram`, the first thing the link does with every
//!   datagram): all `0xFE` (a MAVLink 1 frame start at every byte), random
//!   bytes, and 60 KB of valid heartbeats for comparison.
//!
//! `cargo bench --bench flood` prints one JSON object on stdout
//! (`-- --seconds S` of vehicle time per population, default 15: longer
//! than `traffic.track_timeout_s`, so that each population ends up whole in
//! the table). `cargo bench --bench flood -- datagram` measures the
//! datagrams alone.

mod common;
#[path = "../tests/support/mod.rs"]
mod support;

use std::time::Instant;

use intentcas::config::Config;
use intentcas::control::Controller;
use intentcas::daemon::pipeline::{Pipeline, StepRequest, run_step};
use intentcas::geo::LocalFrame;
use intentcas::guidance::GuidanceSettings;
use intentcas::link::frame;
use intentcas::link::{MavHeader, MavMessage, MavlinkVersion};
use intentcas::model::{Point, State, Vector};
use serde_json::json;

use common::{arg, memory_kb};
use support::autopilot::{ORIGIN, adsb_at};

const AIRCRAFT: usize = 1_000;
/// Populations of `AIRCRAFT` flown one after the other: the resident memory
/// after each shows whether anything grows with the aircraft ever heard.
const POPULATIONS: u64 = 4;
const TICK_MS: u64 = 100;

/// `VmRSS` and `VmHWM` of this process, kB.
fn own_memory_kb() -> (u64, u64) {
    memory_kb("self").unwrap_or((0, 0))
}

/// An empty buffer for `n` samples whose pages are resident already.
fn buffer(n: usize) -> Vec<f64> {
    let mut v = Vec::with_capacity(n);
    v.extend(std::iter::repeat_n(1.0, n));
    v.clear();
    v
}

/// p50, p99 and max of `samples`, in the samples' unit.
fn percentiles(samples: &mut [f64]) -> serde_json::Value {
    samples.sort_by(f64::total_cmp);
    let at = |q: f64| {
        samples
            .get(((samples.len() as f64 - 1.0) * q).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    json!({"n": samples.len(), "p50": at(0.5), "p99": at(0.99), "max": at(1.0)})
}

struct Aircraft {
    icao: u32,
    position: Point,
    velocity: Vector,
}

/// `n` aircraft on a spiral around `centre` from 300 m out (the nearest
/// are in conflict: the step is a real avoidance solve), flying across the
/// line of sight at 10-60 m/s.
fn population(first_icao: u32, n: usize, centre: Point) -> Vec<Aircraft> {
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.399_963;
            let r = 300.0 + 8.0 * i as f64;
            let dir = Vector::new(a.cos(), a.sin());
            Aircraft {
                icao: first_icao + i as u32,
                position: centre + Vector::new(r * dir.x, r * dir.y),
                velocity: Vector::new(-dir.y, dir.x) * (10.0 + (i % 6) as f64 * 10.0),
            }
        })
        .collect()
}

fn encode(sender: (u32, u8), m: &MavMessage) -> Vec<u8> {
    let header = MavHeader {
        system_id: sender.0,
        component_id: sender.1,
        sequence: 0,
    };
    frame::encode(MavlinkVersion::V2, header, m).unwrap_or_default()
}

/// What the daemon does with one datagram, minus the socket.
fn feed(p: &mut Pipeline, bytes: &[u8]) -> Option<StepRequest> {
    let mut step = None;
    frame::split_datagram(bytes, |b, layout| {
        if let Ok(m) = frame::decode(b, &layout) {
            if let Some(s) = p.on_message(&layout.header, &m).step {
                step = Some(s);
            }
        }
    });
    step
}

fn gpi(f: &LocalFrame, t_ms: u64, own: State) -> MavMessage {
    let g = f.from_local(own.position()).unwrap_or(ORIGIN);
    MavMessage::GLOBAL_POSITION_INT(intentcas::link::dialect::GLOBAL_POSITION_INT_DATA {
        time_boot_ms: t_ms as u32,
        lat: (g.lat_deg * 1e7).round() as i32,
        lon: (g.lon_deg * 1e7).round() as i32,
        alt: (ORIGIN.alt_m * 1000.0) as i32,
        relative_alt: 50_000,
        vx: 800,
        vy: 0,
        vz: 0,
        hdg: 0,
    })
}

/// The size of the garbage datagrams, bytes: near the largest UDP payload.
const DATAGRAM_BYTES: usize = 60_000;
/// Splits of each datagram timed.
const DATAGRAM_RUNS: usize = 200;

/// Median and max time to split each kind of 60 KB datagram, µs.
fn datagrams() -> serde_json::Value {
    let mut state = 0x2545_F491_u32;
    let random: Vec<u8> = (0..DATAGRAM_BYTES)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state as u8
        })
        .collect();
    let heartbeat = encode(
        support::inputs::AUTOPILOT,
        &MavMessage::HEARTBEAT(intentcas::link::dialect::HEARTBEAT_DATA::default()),
    );
    let heartbeats: Vec<u8> = heartbeat
        .iter()
        .copied()
        .cycle()
        .take(DATAGRAM_BYTES / heartbeat.len().max(1) * heartbeat.len())
        .collect();
    let mut out = serde_json::Map::new();
    for (name, datagram) in [
        ("all_0xfe", vec![frame::MAGIC_V1; DATAGRAM_BYTES]),
        ("random", random),
        ("heartbeats", heartbeats),
    ] {
        let mut us = buffer(DATAGRAM_RUNS);
        let mut frames = 0;
        for _ in 0..DATAGRAM_RUNS {
            frames = 0;
            let t0 = Instant::now();
            let discarded = frame::split_datagram(std::hint::black_box(&datagram), |_, _| {
                frames += 1;
            });
            us.push(t0.elapsed().as_secs_f64() * 1e6);
            std::hint::black_box(discarded);
        }
        let mut summary = percentiles(&mut us);
        summary["bytes"] = json!(datagram.len());
        summary["frames"] = json!(frames);
        out.insert(format!("{name}_us"), summary);
    }
    serde_json::Value::Object(out)
}

fn main() {
    if std::env::args().skip(1).any(|a| a == "datagram") {
        println!("{}", json!({ "split_60kb_datagram": datagrams() }));
        return;
    }
    let seconds = arg("--seconds", 15.0).max(2.0);
    let config = Config::default();
    let settings = GuidanceSettings::from_config(&config);
    let mut controller = Controller::new(
        &config.controller,
        config.ownship.limits(),
        config.controller.variant,
    )
    .expect("controller");
    let local = LocalFrame::new(ORIGIN).expect("origin");
    let mut pipeline = Pipeline::new(&config);
    let autopilot = support::inputs::AUTOPILOT;
    let receiver = support::inputs::ADSB_RECEIVER;

    let ticks = (seconds * 1000.0 / TICK_MS as f64) as u64;
    let steps = (POPULATIONS * ticks) as usize / 10 + 1;
    // The samples' own memory is taken (and touched) before the first
    // reading, so that the readings show the daemon's memory alone.
    let mut per_report_us = buffer(POPULATIONS as usize * ticks as usize * AIRCRAFT);
    let mut round_ms = buffer(POPULATIONS as usize * ticks as usize);
    let mut snapshot_us = buffer(steps);
    let mut step_ms = buffer(steps);
    let mut observations = Vec::with_capacity(steps);
    let mut rss_after_kb = Vec::with_capacity(POPULATIONS as usize);
    let (rss_before_kb, _) = own_memory_kb();
    let mut own = State::new(0.0, 0.0, 0.0);
    let mut t_ms = 1_000;
    let mut max_tracks = 0;
    let mut crowd = Vec::new();
    for tick in 0..POPULATIONS * ticks {
        if tick % ticks == 0 {
            if tick > 0 {
                rss_after_kb.push(own_memory_kb().0);
            }
            // A new population: the old one goes silent and expires.
            let first_icao = 0x10_0000 * (1 + (tick / ticks) as u32);
            crowd = population(first_icao, AIRCRAFT, own.position());
        }
        t_ms += TICK_MS;
        let dt = TICK_MS as f64 / 1000.0;
        own.x += 8.0 * dt;
        for a in &mut crowd {
            a.position += a.velocity * dt;
        }
        // Encoding is the sender's work, not the daemon's: outside the timing.
        let frames: Vec<Vec<u8>> = crowd
            .iter()
            .map(|a| encode(receiver, &adsb_at(&local, a.icao, a.position, a.velocity)))
            .collect();
        let full = pipeline.world().traffic().len() >= AIRCRAFT;
        let started = Instant::now();
        for bytes in &frames {
            let t0 = Instant::now();
            feed(&mut pipeline, bytes);
            if full {
                per_report_us.push(t0.elapsed().as_secs_f64() * 1e6);
            }
        }
        if full {
            round_ms.push(started.elapsed().as_secs_f64() * 1e3);
        }
        max_tracks = max_tracks.max(pipeline.world().traffic().len());
        let own_frame = encode(autopilot, &gpi(&local, t_ms, own));
        if let Some(request) = feed(&mut pipeline, &own_frame) {
            let t0 = Instant::now();
            let snapshot = pipeline.world().snapshot(t_ms);
            snapshot_us.push(t0.elapsed().as_secs_f64() * 1e6);
            observations.push(snapshot.map_or(0, |s| s.observations.len()));
            let t0 = Instant::now();
            let result = run_step(&mut controller, &request, &settings);
            step_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            pipeline.on_step_result(&request, &result);
        }
    }
    rss_after_kb.push(own_memory_kb().0);
    let (_, hwm_kb) = own_memory_kb();
    let world = pipeline.world();
    let report = json!({
        "aircraft": AIRCRAFT,
        "report_rate_hz": 1000 / TICK_MS,
        "populations": POPULATIONS,
        "vehicle_seconds": POPULATIONS as f64 * seconds,
        "reports": world.counters().traffic_reports,
        "tracks_max": max_tracks,
        "tracks_end": world.traffic().len(),
        "max_tracks_cap": intentcas::world::traffic::MAX_TRACKS,
        "expired_tracks": world.counters().expired_tracks,
        "observations_per_step_max": observations.iter().max(),
        "max_threats": config.traffic.max_threats,
        "per_report_us": percentiles(&mut per_report_us),
        "per_10hz_round_of_1000_ms": percentiles(&mut round_ms),
        "snapshot_us": percentiles(&mut snapshot_us),
        "control_step_ms": percentiles(&mut step_ms),
        "control_period_ms": config.controller.sample_time_s * 1000.0,
        "vm_rss_kb": {
            "before": rss_before_kb,
            "after_each_population": rss_after_kb,
            "peak_hwm": hwm_kb,
        },
        "overruns": pipeline.report().overruns,
        "split_60kb_datagram": datagrams(),
    });
    println!("{report}");
}
