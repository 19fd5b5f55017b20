//! `intentcas replay`: the daemon's pipeline over recorded logs.
//!
//! - the real reference logs (`../shared/reference-data/tlogs`, compared with
//!   what pymavlink read in them): no traffic, so nothing to avoid, with their
//!   real own track and duration;
//! - a log the simulator wrote while the daemon flew `paper-crossing`
//!   in-process (`sitl::flight`): the replay finds the intruder with the separation the
//!   simulator measured, and conflicts and an engagement when the daemon had
//!   them; the same log damaged (garbage, a bad checksum, an unknown id, a
//!   truncated tail) gives the right counts;
//! - `--to`: the simulator's log played onto a UDP socket bound here.

use std::collections::BTreeMap;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use indicatif::ProgressBar;
use intentcas::config::{Autopilot, Config};
use intentcas::daemon::DaemonReport;
use intentcas::encounter::Encounter;
use intentcas::link::{MavMessage, frame};
use intentcas::replay::{
    self, OwnChoice, PlayOptions, Rate, ReplayError, ReplayOptions, ReplayReport,
};
use intentcas::sitl::SitlReport;
use intentcas::sitl::flight::{self as sitl_flight, FlightOptions};
use intentcas::tlog::{TIMESTAMP_LEN, TlogReader};

#[path = "support/shared.rs"]
mod shared;

fn temp_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("replay-{name}"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn analyse(path: &Path, config: &Config) -> ReplayReport {
    replay::analyse_file(
        path,
        &ReplayOptions::new(config.clone()),
        &ProgressBar::hidden(),
    )
    .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// What pymavlink read in one log.
#[derive(serde::Deserialize)]
struct Summary {
    total_msgs: u64,
    duration_s: f64,
    counts: BTreeMap<String, u64>,
    parse_errors: BTreeMap<String, u64>,
    first_global_pos: Option<[f64; 3]>,
    sysids: BTreeMap<String, u64>,
}

#[test]
fn reference_logs_have_nothing_to_avoid() {
    let Some(dir) = shared::path("reference-data/tlogs") else {
        return;
    };
    let mut logs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "tlog"))
        .collect();
    logs.sort();
    assert!(!logs.is_empty(), "no .tlog in {}", dir.display());
    let out = temp_dir("reference");
    for log in logs {
        let name = log.file_stem().unwrap().to_string_lossy().into_owned();
        let summary_path = dir.join("summaries").join(format!("{name}.json"));
        let summary: Summary =
            serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
        let r = analyse(&log, &Config::default());
        eprintln!(
            "{name}: {:.1} s, {:?}, own {}/{} {:?} {:?} -> {:?}, {} fixes, {:.0} m, {} steps, {:.2} s\n  {}\n  notes: {:#?}",
            r.duration_s,
            r.frames,
            r.own.system_id,
            r.own.component_id,
            r.own.autopilot,
            r.own.vehicle_type,
            r.own.flavour_detected,
            r.own.fixes,
            r.own.distance_flown_m,
            r.control_steps,
            r.replay_wall_s,
            r.verdict,
            r.notes
        );

        // The frames, as tests/tlog_read.rs checks the reader against pymavlink.
        let crc_errors: u64 = summary
            .parse_errors
            .iter()
            .filter(|(k, _)| k.contains("CRC"))
            .map(|(_, v)| v)
            .sum();
        assert_eq!(
            r.frames.read + r.frames.undecodable,
            summary.total_msgs,
            "{name}"
        );
        assert_eq!(r.frames.bad_crc, crc_errors, "{name}");
        assert_eq!(r.frames.unknown_id, 0, "{name}");
        assert_eq!(r.frames.skipped_bytes, 0, "{name}");
        let mut missing = 0;
        for (msg, &theirs) in &summary.counts {
            let ours = r.messages.get(msg).copied().unwrap_or(0);
            assert!(
                ours <= theirs,
                "{name}: {msg}: pymavlink {theirs}, ours {ours}"
            );
            missing += theirs - ours;
        }
        assert_eq!(missing, r.frames.undecodable, "{name}");
        assert!(
            (r.duration_s - summary.duration_s).abs() < 1e-3,
            "{name}: duration {} vs pymavlink {}",
            r.duration_s,
            summary.duration_s
        );
        let senders: u64 = r.senders.values().map(|s| s.frames).sum();
        assert_eq!(senders, r.frames.read, "{name}");
        let pymavlink_by_system: u64 = summary.sysids.values().sum();
        assert_eq!(pymavlink_by_system, summary.total_msgs, "{name}");

        // No traffic: nothing to avoid, nothing done.
        assert!(!r.traffic, "{name}");
        assert!(
            r.verdict.starts_with("nothing to avoid"),
            "{name}: {}",
            r.verdict
        );
        assert!(r.tracks.is_empty() && r.conflicts.is_empty() && r.engagements.is_empty());
        assert_eq!(r.setpoints.count, 0, "{name}");
        assert_eq!(r.solves, 0, "{name}");
        assert!(!r.would_send.contains_key("SET_POSITION_TARGET_LOCAL_NED"));
        assert!(
            !r.would_send.contains_key("COMMAND_LONG"),
            "{name}: {:?}",
            r.would_send
        );

        // The real own track.
        assert_eq!((r.own.system_id, r.own.component_id), (1, 1), "{name}");
        let positions = summary
            .counts
            .get("GLOBAL_POSITION_INT")
            .copied()
            .unwrap_or(0);
        assert_eq!(r.own.positions, positions, "{name}");
        match summary.first_global_pos {
            Some([lat, lon, alt]) => {
                assert_eq!(r.own.chosen, OwnChoice::Configured, "{name}");
                let [our_lat, our_lon, our_alt] = r.own.first_fix.expect("a first fix");
                assert!(
                    (our_lat - lat).abs() < 1e-7 && (our_lon - lon).abs() < 1e-7,
                    "{name}"
                );
                assert!((our_alt - alt).abs() < 1e-3, "{name}: {our_alt} vs {alt}");
                assert!(r.own.fixes > 0 && r.own.fixes as u64 <= positions);
                assert!(r.control_steps > 0, "{name}: the daemon kept stepping");
                let first = r.own_track.first().unwrap();
                let last = r.own_track.last().unwrap();
                assert!(first.time_s >= 0.0 && last.time_s <= r.duration_s + 1e-6);
                assert!(r.own_track.windows(2).all(|w| w[0].time_s <= w[1].time_s));
                // The first fix is the local origin.
                assert!(first.x_m.abs() < 1e-6 && first.y_m.abs() < 1e-6, "{name}");
            }
            None => {
                assert_eq!(r.own.fixes, 0, "{name}");
                assert_eq!(r.own.chosen, OwnChoice::NotFound, "{name}");
                assert_eq!(r.control_steps, 0, "{name}");
                assert!(
                    r.notes.iter().any(|n| n.contains("no own track")),
                    "{name}: {:?}",
                    r.notes
                );
            }
        }
        if r.frames.bad_crc > 0 {
            assert!(r.notes.iter().any(|n| n.contains("bad checksum")), "{name}");
        }

        // The files, and the JSON a reader gets.
        let files = replay::write_outputs(&out.join(&name), &r).unwrap();
        for f in &files {
            let len = std::fs::metadata(f).unwrap().len();
            assert!(len > 0, "{}", f.display());
        }
        let own_csv = std::fs::read_to_string(out.join(&name).join("own.csv")).unwrap();
        assert_eq!(own_csv.lines().count(), r.own.fixes + 1, "{name}");
        let json: serde_json::Value = serde_json::to_value(&r).unwrap();
        for key in [
            "duration_s",
            "frames",
            "tracks",
            "conflicts",
            "engagements",
            "own",
            "verdict",
        ] {
            assert!(json.get(key).is_some(), "{name}: no {key}");
        }
        for key in [
            "read",
            "bad_crc",
            "unknown_id",
            "skipped_bytes",
            "undecodable",
            "truncated_tail",
        ] {
            assert!(json["frames"].get(key).is_some(), "{name}: no frames.{key}");
        }
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn the_dronekit_log_is_a_real_copter_flight_cut_short() {
    let Some(log) = shared::path("reference-data/tlogs/dronekit_flight_replay.tlog") else {
        return;
    };
    let r = analyse(&log, &Config::default());
    assert_eq!(r.frames.truncated_tail, 19);
    assert_eq!(r.frames.bad_crc, 1314);
    assert_eq!(r.frames.mavlink2, 0);
    assert_eq!(r.own.flavour_detected, Some(Autopilot::ArdupilotCopter));
    // A 23-minute flight that went somewhere.
    assert!(r.duration_s > 1300.0);
    assert!(r.own.distance_flown_m > 100.0, "{}", r.own.distance_flown_m);
}

// ---- logs the simulator writes ----

/// `paper-crossing` flown by the simulator and the daemon over loopback UDP
/// (`tests/flight/`, as `tests/end_to_end.rs` does), with the simulator's
/// tlog.
struct Flight {
    tlog: PathBuf,
    sitl: SitlReport,
    daemon: DaemonReport,
    config: Config,
}

fn flight() -> &'static Flight {
    static FLIGHT: OnceLock<Flight> = OnceLock::new();
    FLIGHT.get_or_init(|| fly(Autopilot::ArdupilotCopter))
}

fn px4_flight() -> &'static Flight {
    static FLIGHT: OnceLock<Flight> = OnceLock::new();
    FLIGHT.get_or_init(|| fly(Autopilot::Px4))
}

/// `paper-crossing` on `autopilot`, flown in-process on a paused clock
/// (`sitl::flight`) with the simulator's tlog kept.
fn fly(autopilot: Autopilot) -> Flight {
    let enc = Encounter::from_toml_str(
        intentcas::scenarios::builtin("paper-crossing").expect("built in"),
        "paper-crossing",
    )
    .expect("parses");
    let config = sitl_flight::daemon_config(&Config::default(), &enc, autopilot).expect("config");
    let tlog = temp_dir("flight").join(format!("paper-crossing-{autopilot}.tlog"));
    let mut options = FlightOptions::new(enc);
    options.sitl.autopilot = autopilot;
    options.sitl.tlog = Some(tlog.clone());
    let flown = sitl_flight::fly_in_process(options).expect("flies");
    Flight {
        tlog,
        sitl: flown.sitl,
        daemon: flown.daemon,
        config,
    }
}

#[test]
fn the_simulators_log_replays_what_the_daemon_did() {
    let f = flight();
    let s = &f.sitl;
    assert!(
        s.mission_completed && s.lockstep_misses == 0,
        "the flight itself"
    );
    let r = analyse(&f.tlog, &f.config);
    eprintln!("{}", r.table());
    eprintln!(
        "sitl: min {:?} at {:?}, engagements {:?}; daemon engagements {:?}, setpoints received {}",
        s.min_separation_m,
        s.time_of_min_s,
        s.engagements,
        f.daemon.engagements,
        s.setpoints_received
    );

    // A clean log: everything read, nothing skipped.
    assert_eq!(
        r.frames.bad_crc + r.frames.unknown_id + r.frames.undecodable,
        0
    );
    assert_eq!(r.frames.skipped_bytes + r.frames.truncated_tail, 0);
    assert!(
        (r.duration_s - s.duration_s).abs() < 1.0,
        "{} vs {}",
        r.duration_s,
        s.duration_s
    );
    assert_eq!(r.own.chosen, OwnChoice::Configured);
    assert_eq!(r.own.flavour_detected, Some(Autopilot::ArdupilotCopter));
    assert!(r.own.mission_items >= 1, "the own mission was downloaded");

    // The intruder, heard as ADS-B, UTM and a MAVLink system: one track, at
    // the separation the simulator measured (degE7 positions, 1 Hz reports).
    assert!(r.traffic);
    assert_eq!(r.tracks.len(), 1, "{:#?}", r.tracks);
    let track = &r.tracks[0];
    let truth = &s.per_intruder[0];
    assert_eq!(track.icao, Some(truth.icao));
    assert!(
        track.system_id.is_some(),
        "the intruder's own system id joined its track"
    );
    assert!(track.by_source.adsb > 0 && track.by_source.utm > 0 && track.by_source.mavlink > 0);
    let min = track.min_separation_m.expect("a separation");
    assert!(
        (min - truth.min_separation_m).abs() < 3.0,
        "replay {min:.2} m vs simulator {:.2} m",
        truth.min_separation_m
    );
    let t = track.time_of_min_s.unwrap();
    assert!(
        (t - truth.time_of_min_s).abs() <= 2.0,
        "at {t} s vs {} s",
        truth.time_of_min_s
    );

    // What the daemon did, found again from the log alone.
    assert!(!r.conflicts.is_empty(), "no conflict");
    let c = &r.conflicts[0];
    assert_eq!(c.icao, Some(truth.icao));
    assert!(c.predicted_min_separation_m < r.conflict_threshold_m);
    assert!(
        c.time_s < t,
        "the conflict is seen before the closest approach"
    );
    let flown = &f.daemon.engagements;
    assert!(!flown.is_empty() && !r.engagements.is_empty());
    assert_eq!(
        r.engagements.len(),
        flown.len(),
        "{:?} vs {flown:?}",
        r.engagements
    );
    for (ours, theirs) in r.engagements.iter().zip(flown) {
        assert!(
            (ours.start_s - theirs.start_s).abs() <= 1.5,
            "engaged at {} s, the daemon at {} s",
            ours.start_s,
            theirs.start_s
        );
        assert!((ours.vehicle_start_s - theirs.start_s).abs() < 1e-9);
        let (a, b) = (ours.end_s.unwrap(), theirs.end_s.unwrap());
        assert!(
            (a - b).abs() <= 1.5,
            "handed back at {a} s, the daemon at {b} s"
        );
        assert_eq!(ours.vehicle_end_s, theirs.end_s);
    }
    assert!(
        (c.time_s - flown[0].start_s).abs() <= 1.5,
        "conflict at {} s, engaged at {} s",
        c.time_s,
        flown[0].start_s
    );

    // The same pipeline fed the same messages sends the same: what the daemon
    // sent is in the log (its heartbeat is the shell's, on the wall clock).
    let mut recorded = r.recorded_daemon.clone();
    assert!(recorded.remove("HEARTBEAT").is_some());
    assert_eq!(r.would_send, recorded);
    assert_eq!(
        r.would_send["SET_POSITION_TARGET_LOCAL_NED"] as usize,
        r.setpoints.count
    );
    assert_eq!(r.setpoints.count as u64, s.setpoints_received);
    // Value for value. Only a solve that ran into its wall-clock budget in
    // one run and not the other could tell them apart.
    let theirs: Vec<(u32, f32, f32, f32)> = TlogReader::open(&f.tlog)
        .unwrap()
        .filter(|e| (e.header.system_id, e.header.component_id) == (1, 191))
        .filter_map(|e| match e.message {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                Some((d.time_boot_ms, d.vx, d.vy, d.yaw_rate))
            }
            _ => None,
        })
        .collect();
    let ours: Vec<(u32, f32, f32, f32)> = r
        .setpoint_list
        .iter()
        .map(|s| {
            (
                s.vehicle_time_ms as u32,
                s.vx_mps.unwrap() as f32,
                s.vy_mps.unwrap() as f32,
                s.yaw_rate_radps.unwrap() as f32,
            )
        })
        .collect();
    let first_difference = ours.iter().zip(&theirs).position(|(a, b)| a != b);
    assert_eq!(
        first_difference,
        None,
        "setpoints differ from the daemon's first at {:?}",
        first_difference.map(|i| (ours[i], theirs[i]))
    );
    assert!(r.solves > 0 && r.solve_ms.max > 0.0);

    // Deterministic: a second replay is the same.
    let again = analyse(&f.tlog, &f.config);
    assert_eq!(again.setpoint_list, r.setpoint_list);
    assert_eq!(again.conflicts, r.conflicts);
    assert_eq!(again.engagements, r.engagements);

    let out = temp_dir("flight-out");
    replay::write_outputs(&out, &r).unwrap();
    let setpoints = std::fs::read_to_string(out.join("setpoints.csv")).unwrap();
    assert_eq!(setpoints.lines().count(), r.setpoints.count + 1);
    let tracks = std::fs::read_to_string(out.join("tracks.csv")).unwrap();
    assert_eq!(tracks.lines().count() as u64, track.reports + 1);
    let conflicts = std::fs::read_to_string(out.join("conflicts.csv")).unwrap();
    assert!(conflicts.lines().count() > r.conflicts.len());
    let svg = std::fs::read_to_string(out.join("map.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("ICAO"));
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn a_px4_flight_replays_the_same() {
    let f = px4_flight();
    assert!(
        !f.sitl.engagements.is_empty(),
        "the PX4 flight took OFFBOARD"
    );
    let r = analyse(&f.tlog, &f.config);
    assert_eq!(r.own.flavour_detected, Some(Autopilot::Px4));
    let mut recorded = r.recorded_daemon.clone();
    recorded.remove("HEARTBEAT");
    assert_eq!(r.would_send, recorded);
    let flown = &f.daemon.engagements;
    assert_eq!(r.engagements.len(), flown.len());
    for (ours, theirs) in r.engagements.iter().zip(flown) {
        assert_eq!(ours.vehicle_start_s, theirs.start_s);
        assert_eq!(ours.vehicle_end_s, theirs.end_s);
    }
}

#[test]
fn an_autopilot_with_other_ids_is_found() {
    let f = flight();
    let mut config = f.config.clone();
    config.link.autopilot_system_id = 7;
    config.link.system_id = 7;
    let r = analyse(&f.tlog, &config);
    assert_eq!(r.own.chosen, OwnChoice::Detected);
    assert_eq!((r.own.system_id, r.own.component_id), (1, 1));
    assert!(
        r.notes
            .iter()
            .any(|n| n.contains("replayed as the own aircraft")),
        "{:?}",
        r.notes
    );
    let as_configured = analyse(&f.tlog, &f.config);
    assert_eq!(r.setpoint_list, as_configured.setpoint_list);
    assert_eq!(r.tracks.len(), 1);

    let options = ReplayOptions {
        config,
        detect_autopilot: false,
    };
    let r = replay::analyse_file(&f.tlog, &options, &ProgressBar::hidden()).unwrap();
    assert_eq!(r.own.chosen, OwnChoice::NotFound);
    assert_eq!((r.own.fixes, r.control_steps), (0, 0));
    assert!(r.conflicts.is_empty() && r.setpoint_list.is_empty());
}

/// Start offsets of every record of a clean log.
fn record_starts(bytes: &[u8]) -> Vec<usize> {
    let reader = TlogReader::from_bytes(bytes.to_vec());
    reader.map(|e| e.frame.start - TIMESTAMP_LEN).collect()
}

#[test]
fn a_damaged_simulator_log_is_counted_right() {
    let f = flight();
    let clean = std::fs::read(&f.tlog).unwrap();
    let starts = record_starts(&clean);
    let n = starts.len() as u64;
    assert!(n > 1000);

    // Garbage without a magic byte between two records, a third of the way in.
    let garbage: Vec<u8> = (0..137u32).map(|i| (i * 7 % 200) as u8 + 1).collect();
    assert!(!garbage.contains(&frame::MAGIC_V1) && !garbage.contains(&frame::MAGIC_V2));
    let at_garbage = starts[starts.len() / 3];
    // A bad checksum in a record two thirds of the way in.
    let bad = starts.len() * 2 / 3;
    let bad_crc_at = starts[bad + 1] - 1;
    // An unknown MAVLink 2 message id in a record of its own.
    let unknown_v2: u32 = 0x00AB_CDEF;
    assert!(!frame::is_known(unknown_v2));
    let at_unknown = starts[starts.len() / 2];
    let mut unknown = clean[at_unknown..at_unknown + TIMESTAMP_LEN].to_vec();
    unknown.extend([frame::MAGIC_V2, 3, 0, 0, 9, 1, 1]);
    unknown.extend(&unknown_v2.to_le_bytes()[..3]);
    unknown.extend([1, 2, 3, 0x12, 0x34]);

    let mut damaged = Vec::with_capacity(clean.len() + 400);
    for (i, &b) in clean.iter().enumerate() {
        if i == at_garbage {
            damaged.extend(&garbage);
        }
        if i == at_unknown {
            damaged.extend(&unknown);
        }
        damaged.push(if i == bad_crc_at { b ^ 0x55 } else { b });
    }
    // A final record cut short: its timestamp and 5 bytes of a frame.
    let last = *starts.last().unwrap();
    let cut = TIMESTAMP_LEN + 5;
    damaged.extend(&clean[last..last + cut]);
    let path = temp_dir("damaged").join("damaged.tlog");
    std::fs::write(&path, &damaged).unwrap();

    let r = analyse(&path, &f.config);
    assert_eq!(
        r.frames.read,
        n - 1,
        "every frame but the one with the bad checksum"
    );
    assert_eq!(r.frames.bad_crc, 1);
    assert_eq!(r.frames.unknown_id, 1);
    assert_eq!(r.frames.skipped_bytes, garbage.len() as u64);
    assert_eq!(r.frames.truncated_tail, cut as u64);
    assert!(
        r.notes.iter().any(|n| n.contains("bad checksum")),
        "{:?}",
        r.notes
    );
    // The damage costs one frame: the encounter reads the same.
    let clean_r = analyse(&f.tlog, &f.config);
    assert_eq!(r.tracks.len(), 1);
    let (a, b) = (
        r.tracks[0].min_separation_m.unwrap(),
        clean_r.tracks[0].min_separation_m.unwrap(),
    );
    assert!((a - b).abs() < 0.5, "{a} vs {b}");
    assert_eq!(r.engagements.len(), clean_r.engagements.len());
    std::fs::remove_dir_all(path.parent().unwrap()).ok();
}

#[test]
fn random_damage_never_panics() {
    use rand::{RngExt, SeedableRng};
    let f = flight();
    let clean = std::fs::read(&f.tlog).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let options = ReplayOptions::new(f.config.clone());
    for round in 0..12 {
        let mut data = clean[..rng.random_range(0..clean.len() / 2)].to_vec();
        for _ in 0..rng.random_range(1..200) {
            if data.is_empty() {
                break;
            }
            let at = rng.random_range(0..data.len());
            match rng.random_range(0..3) {
                0 => data[at] = rng.random(),
                1 => {
                    data.remove(at);
                }
                _ => data.insert(at, rng.random()),
            }
        }
        let len = data.len() as u64;
        match replay::analyse(
            TlogReader::from_bytes(data),
            &options,
            &ProgressBar::hidden(),
        ) {
            Ok(r) => {
                let f = r.frames;
                assert!(f.read > 0, "round {round}");
                assert!(f.skipped_bytes + f.truncated_tail <= len, "round {round}");
                let senders: u64 = r.senders.values().map(|s| s.frames).sum();
                assert_eq!(senders, f.read, "round {round}");
                assert!(serde_json::to_string(&r).is_ok());
                assert!(!r.table().is_empty());
            }
            Err(e) => assert!(
                matches!(e, ReplayError::NoFrames { .. }),
                "round {round}: {e}"
            ),
        }
    }
}

#[test]
fn what_is_not_a_tlog_is_one_clear_error() {
    let dir = temp_dir("bad");
    let text = dir.join("notes.txt");
    std::fs::write(&text, "this is not a telemetry log\n".repeat(50)).unwrap();
    let empty = dir.join("empty.tlog");
    std::fs::write(&empty, b"").unwrap();
    for path in [&text, &empty] {
        let e = replay::analyse_file(
            path,
            &ReplayOptions::new(Config::default()),
            &ProgressBar::hidden(),
        )
        .unwrap_err();
        assert!(matches!(e, ReplayError::NoFrames { .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("no MAVLink frame") && !msg.contains('\n'),
            "{msg}"
        );
    }
    let missing = replay::analyse_file(
        dir.join("absent.tlog"),
        &ReplayOptions::new(Config::default()),
        &ProgressBar::hidden(),
    )
    .unwrap_err();
    assert!(missing.to_string().contains("absent.tlog"), "{missing}");

    // The binary says it in one line and fails.
    let out = Command::new(env!("CARGO_BIN_EXE_intentcas"))
        .args(["replay", text.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(out.stdout.is_empty());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("no MAVLink frame"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_binary_prints_one_json_object() {
    let f = flight();
    let out = Command::new(env!("CARGO_BIN_EXE_intentcas"))
        .args(["replay", f.tlog.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["tracks"].as_array().unwrap().len(), 1);
    assert!(v["tracks"][0]["min_separation_m"].as_f64().unwrap() > 0.0);
    assert!(!v["conflicts"].as_array().unwrap().is_empty());
    assert!(v["engagements"][0]["start_s"].as_f64().is_some());
    assert_eq!(v["frames"]["bad_crc"], 0);
    assert!(v["traffic"].as_bool().unwrap());
}

// ---- --to ----

/// Counts datagrams on `socket` until it has been quiet for `quiet`.
/// Every datagram that reaches `socket` until `played` is set and the
/// socket has then gone quiet. Real UDP (what `--to` writes to), so read in
/// steps of 100 ms; the end of the play, not a timer, ends the wait.
fn receive_all(socket: UdpSocket, played: &AtomicBool) -> Vec<Vec<u8>> {
    socket
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 2048];
    loop {
        let done = played.load(Ordering::Acquire);
        match socket.recv(&mut buf) {
            Ok(n) => got.push(buf[..n].to_vec()),
            Err(_) if done => return got,
            Err(_) => {}
        }
    }
}

fn play_to_socket(tlog_bytes: Vec<u8>, rate: Rate) -> (replay::PlayReport, Vec<Vec<u8>>) {
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = socket.local_addr().unwrap().port();
    let played = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let receiver = scope.spawn(|| receive_all(socket, &played));
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let options = PlayOptions {
            rate,
            ..PlayOptions::default()
        };
        let report = runtime
            .block_on(replay::play(
                TlogReader::from_bytes(tlog_bytes),
                &format!("udpout:127.0.0.1:{port}"),
                &options,
                &ProgressBar::hidden(),
            ))
            .unwrap();
        played.store(true, Ordering::Release);
        (report, receiver.join().unwrap())
    })
}

#[test]
fn to_plays_the_simulators_log_onto_a_socket_at_its_rate() {
    let f = flight();
    let bytes = std::fs::read(&f.tlog).unwrap();
    let (entries, stats) = TlogReader::from_bytes(bytes.clone()).read_all();
    let k = 40.0;
    let (report, got) = play_to_socket(bytes.clone(), Rate::Times(k));
    eprintln!("{}", report.summary());
    assert_eq!(report.frames_sent, stats.frames_read);
    assert_eq!(report.send_errors, 0);
    assert_eq!(got.len() as u64, report.frames_sent, "datagrams received");
    // Untouched: the first datagram is the first recorded frame.
    let reader = TlogReader::from_bytes(bytes);
    assert_eq!(got[0], reader.frame_bytes(&entries[0]));
    assert_eq!(
        got.last().unwrap().as_slice(),
        reader.frame_bytes(entries.last().unwrap())
    );
    // Paced by the log: its duration over K, give or take scheduling.
    let expected = report.log_duration_s / k;
    assert!(
        report.wall_s >= expected * 0.95 && report.wall_s <= expected * 1.5 + 0.5,
        "{:.2} s for {:.2} s of log at {k}x",
        report.wall_s,
        report.log_duration_s
    );
}

#[test]
fn to_at_max_rate_and_bad_arguments() {
    let f = flight();
    let clean = std::fs::read(&f.tlog).unwrap();
    // 200 records: few enough that the socket's buffer holds them all even
    // if this machine's receiver thread is slow to run.
    let starts = record_starts(&clean);
    let short = clean[..starts[200]].to_vec();
    let (report, got) = play_to_socket(short, Rate::Max);
    assert_eq!(report.frames_sent, 200);
    assert_eq!(got.len(), 200);
    assert!(report.wall_s < 2.0, "{} s", report.wall_s);

    assert_eq!("max".parse::<Rate>(), Ok(Rate::Max));
    assert_eq!("0".parse::<Rate>(), Ok(Rate::Max));
    assert_eq!("2.5".parse::<Rate>(), Ok(Rate::Times(2.5)));
    for bad in ["-1", "fast", "nan", "inf", ""] {
        assert!(bad.parse::<Rate>().is_err(), "{bad}");
    }
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let e = runtime
        .block_on(replay::play(
            TlogReader::from_bytes(clean.clone()),
            "file:/dev/null",
            &PlayOptions::default(),
            &ProgressBar::hidden(),
        ))
        .unwrap_err();
    assert!(e.to_string().contains("sends nothing"), "{e}");
    // udpin with nobody sending: a clear error after the wait.
    let options = PlayOptions {
        connect_timeout: Duration::from_millis(300),
        ..PlayOptions::default()
    };
    let e = runtime
        .block_on(replay::play(
            TlogReader::from_bytes(clean),
            "udpin:127.0.0.1:0",
            &options,
            &ProgressBar::hidden(),
        ))
        .unwrap_err();
    assert!(e.to_string().contains("no peer"), "{e}");

    let out = Command::new(env!("CARGO_BIN_EXE_intentcas"))
        .args([
            "replay",
            f.tlog.to_str().unwrap(),
            "--to",
            "udpout:127.0.0.1:9",
            "--rate",
            "fast",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--rate") && err.trim().lines().count() == 1,
        "{err}"
    );
}
