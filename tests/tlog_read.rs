//! The tlog reader against real logs (compared with what pymavlink 2.4.50
//! read in them, `summaries/*.json`) and against synthetic damage; the writer
//! against pymavlink's `mavlogdump.py`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use intentcas::link::dialect::{
    COLLISION_DATA, HEARTBEAT_DATA, MavCollisionAction, MavCollisionSrc, MavCollisionThreatLevel,
    MavFrame, MavModeFlag, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use intentcas::link::{MavHeader, MavMessage, MavlinkVersion, frame};
use intentcas::tlog::{TIMESTAMP_LEN, TlogEntry, TlogReader, TlogStats, TlogWriter};
use mavlink::{MAVLinkV2MessageRaw, Message, SigningConfig, SigningData};
use rand::{RngExt, SeedableRng};

#[path = "support/shared.rs"]
mod shared;

/// What pymavlink read in one log.
#[derive(serde::Deserialize)]
struct Summary {
    total_msgs: u64,
    counts: BTreeMap<String, u64>,
    mavlink1_msgs: u64,
    mavlink2_msgs: u64,
    parse_errors: BTreeMap<String, u64>,
    raw_v1_frames: u64,
    raw_v2_frames: u64,
    t_start: f64,
    t_end: f64,
}

fn counts_by_name(entries: &[TlogEntry]) -> BTreeMap<String, u64> {
    let mut counts = BTreeMap::new();
    for entry in entries {
        *counts
            .entry(entry.message.message_name().to_owned())
            .or_insert(0) += 1;
    }
    counts
}

fn read(path: &Path) -> (Vec<TlogEntry>, TlogStats) {
    TlogReader::open(path)
        .unwrap_or_else(|e| panic!("{e}"))
        .read_all()
}

#[test]
fn reference_logs_read_as_pymavlink_reads_them() {
    let Some(dir) = shared::path("reference-data/tlogs") else {
        return;
    };
    let mut logs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "tlog"))
        .collect();
    logs.sort();
    assert!(logs.len() >= 4, "expected the four reference logs");
    for log in logs {
        let name = log.file_stem().unwrap().to_string_lossy().into_owned();
        let summary_path = dir.join("summaries").join(format!("{name}.json"));
        let text = std::fs::read_to_string(&summary_path)
            .unwrap_or_else(|e| panic!("{}: {e}", summary_path.display()));
        let summary: Summary = serde_json::from_str(&text).unwrap();
        let (entries, stats) = read(&log);
        let ours = counts_by_name(&entries);
        eprintln!("{name}: {stats:?}");

        // Every message type pymavlink saw, we saw as often, except where the
        // `mavlink` crate refuses a payload pymavlink accepts: its generated
        // decoders reject enum values their definitions lack. In
        // uavlogviewer_vtol_sitl.tlog these are three COMMAND_ACKs answering
        // MAV_CMD 519 and 520 (REQUEST_PROTOCOL_VERSION,
        // REQUEST_AUTOPILOT_CAPABILITIES), which the current common.xml no
        // longer lists; pymavlink does not check enums. They are counted as
        // `undecodable`, never silently lost.
        let mut missing = 0;
        for (msg, &theirs) in &summary.counts {
            let id = MavMessage::message_id_from_name(msg);
            assert!(id.is_some(), "{name}: {msg} unknown to our dialect");
            let n = ours.get(msg).copied().unwrap_or(0);
            assert!(n <= theirs, "{name}: {msg}: pymavlink {theirs}, ours {n}");
            if n < theirs {
                eprintln!("  {msg}: pymavlink {theirs}, ours {n}");
                missing += theirs - n;
            }
        }
        for msg in ours.keys() {
            assert!(summary.counts.contains_key(msg), "{name}: extra {msg}");
        }
        assert_eq!(missing, stats.undecodable, "{name}");
        assert_eq!(stats.frames_read + stats.undecodable, summary.total_msgs);
        assert_eq!(
            stats.mavlink1 + stats.mavlink2 + stats.undecodable,
            summary.mavlink1_msgs + summary.mavlink2_msgs
        );
        if summary.mavlink2_msgs == 0 {
            assert_eq!(stats.mavlink2, 0);
        }
        if summary.mavlink1_msgs == 0 {
            assert_eq!(stats.mavlink1, 0);
        }
        // pymavlink reports bad checksums as "invalid MAVLink CRC" bad data
        // and skips the frame, as we do.
        let crc_errors: u64 = summary
            .parse_errors
            .iter()
            .filter(|(k, _)| k.contains("CRC"))
            .map(|(_, v)| v)
            .sum();
        assert_eq!(stats.bad_crc, crc_errors, "{name}");
        assert_eq!(stats.unknown_id, 0, "{name}");
        assert_eq!(
            stats.skipped_bytes, 0,
            "{name}: the reference logs are aligned"
        );
        // The summary's raw frame count includes a final frame cut short
        // (dronekit_flight_replay.tlog ends 11 bytes into one), which neither
        // pymavlink nor we decode.
        let truncated = u64::from(stats.truncated_tail > 0);
        assert_eq!(
            stats.frames_read + stats.bad_crc + stats.undecodable + truncated,
            summary.raw_v1_frames + summary.raw_v2_frames,
            "{name}"
        );
        let first = entries.first().unwrap().timestamp_us as f64 * 1e-6;
        let last = entries.last().unwrap().timestamp_us as f64 * 1e-6;
        assert!((first - summary.t_start).abs() < 1e-5, "{name}: {first}");
        assert!((last - summary.t_end).abs() < 1e-5, "{name}: {last}");
    }
}

#[test]
fn the_rust_mavlink_log_gives_1426_frames() {
    let Some(log) = shared::path("reference-data/tlogs/rust_mavlink_log.tlog") else {
        return;
    };
    let (_, stats) = read(&log);
    assert_eq!(stats.frames_read, 1426);
    assert_eq!(stats.frames_dropped(), 0);
}

#[test]
fn the_dronekit_log_ends_in_a_truncated_frame() {
    let Some(log) = shared::path("reference-data/tlogs/dronekit_flight_replay.tlog") else {
        return;
    };
    let (_, stats) = read(&log);
    // 8 timestamp bytes and the first 11 bytes of a MAVLink 1 frame.
    assert_eq!(stats.truncated_tail, 19);
    assert_eq!(stats.bad_crc, 1314);
}

// ---- synthetic logs ----

const T0: u64 = 1_700_000_000_000_000;

fn hb(custom_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        ..HEARTBEAT_DATA::default()
    })
}

fn header(sequence: u8) -> MavHeader {
    MavHeader {
        system_id: 1,
        component_id: 1,
        sequence,
    }
}

fn frame_of(version: MavlinkVersion, seq: u8, msg: &MavMessage) -> Vec<u8> {
    frame::encode(version, header(seq), msg).unwrap()
}

fn record(ts: u64, frame_bytes: &[u8]) -> Vec<u8> {
    let mut r = ts.to_be_bytes().to_vec();
    r.extend_from_slice(frame_bytes);
    r
}

fn modes(entries: &[TlogEntry]) -> Vec<u32> {
    entries
        .iter()
        .map(|e| match &e.message {
            MavMessage::HEARTBEAT(h) => h.custom_mode,
            other => panic!("unexpected {other:?}"),
        })
        .collect()
}

#[test]
fn garbage_between_records_is_skipped_and_counted() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut data = Vec::new();
    let mut garbage_len = 0;
    for i in 0..50u32 {
        data.extend(record(
            T0 + u64::from(i),
            &frame_of(MavlinkVersion::V2, i as u8, &hb(i)),
        ));
        if i % 3 == 1 {
            let len = rng.random_range(1..300);
            let mut junk: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            // Magic bytes in the junk, one announcing a frame longer than the
            // junk itself, so the scanner must refuse candidates.
            junk[0] = frame::MAGIC_V2;
            if len > 2 {
                junk[1] = 0xFF;
            }
            garbage_len += junk.len();
            data.extend(junk);
        }
    }
    let (entries, stats) = TlogReader::from_bytes(data).read_all();
    assert_eq!(modes(&entries), (0..50).collect::<Vec<_>>());
    for (i, e) in entries.iter().enumerate() {
        assert_eq!(e.timestamp_us, T0 + i as u64, "timestamp of record {i}");
    }
    assert_eq!(stats.skipped_bytes, garbage_len as u64);
    assert_eq!(stats.frames_read, 50);
    assert_eq!(stats.truncated_tail, 0);
}

#[test]
fn leading_garbage_and_garbage_at_the_end() {
    let mut data = b"not a tlog at all".to_vec();
    data.extend(record(T0, &frame_of(MavlinkVersion::V2, 0, &hb(7))));
    data.extend([0u8; 40]);
    let (entries, stats) = TlogReader::from_bytes(data).read_all();
    assert_eq!(modes(&entries), [7]);
    assert_eq!(entries[0].timestamp_us, T0);
    assert_eq!(stats.skipped_bytes, 17 + 40);
}

#[test]
fn a_bad_checksum_drops_one_frame_only() {
    let mut bad = frame_of(MavlinkVersion::V2, 1, &hb(1));
    let at = bad.len() - 3;
    bad[at] ^= 0x40;
    let mut data = record(T0, &frame_of(MavlinkVersion::V2, 0, &hb(0)));
    data.extend(record(T0 + 1, &bad));
    data.extend(record(T0 + 2, &frame_of(MavlinkVersion::V1, 2, &hb(2))));
    let (entries, stats) = TlogReader::from_bytes(data).read_all();
    assert_eq!(modes(&entries), [0, 2]);
    assert_eq!(stats.bad_crc, 1);
    assert_eq!(stats.skipped_bytes, 0);
    assert_eq!(entries[1].timestamp_us, T0 + 2);
}

#[test]
fn an_unknown_message_id_is_skipped_and_counted() {
    // A MAVLink 2 frame of an id the dialect lacks (its checksum cannot be
    // checked), and a MAVLink 1 one.
    let unknown_v2: u32 = 0x00AB_CDEF;
    assert!(!frame::is_known(unknown_v2));
    let mut v2 = vec![frame::MAGIC_V2, 3, 0, 0, 9, 1, 1];
    v2.extend(&unknown_v2.to_le_bytes()[..3]);
    v2.extend([1, 2, 3, 0x12, 0x34]);
    let unknown_v1 = (0..=255u32).find(|&id| !frame::is_known(id)).unwrap();
    let v1 = vec![
        frame::MAGIC_V1,
        2,
        5,
        1,
        1,
        unknown_v1 as u8,
        9,
        9,
        0xAA,
        0xBB,
    ];

    let mut data = record(T0, &frame_of(MavlinkVersion::V2, 0, &hb(0)));
    data.extend(record(T0 + 1, &v2));
    data.extend(record(T0 + 2, &v1));
    data.extend(record(T0 + 3, &frame_of(MavlinkVersion::V2, 1, &hb(1))));
    let (entries, stats) = TlogReader::from_bytes(data).read_all();
    assert_eq!(modes(&entries), [0, 1]);
    assert_eq!(stats.unknown_id, 2);
    assert_eq!(stats.skipped_bytes, 0);
}

#[test]
fn a_truncated_final_frame_is_reported() {
    let last = frame_of(MavlinkVersion::V2, 2, &hb(2));
    for cut in 1..last.len() + TIMESTAMP_LEN {
        let mut data = record(T0, &frame_of(MavlinkVersion::V2, 0, &hb(0)));
        data.extend(record(T0 + 1, &frame_of(MavlinkVersion::V1, 1, &hb(1))));
        let tail = record(T0 + 2, &last);
        data.extend(&tail[..cut]);
        let (entries, stats) = TlogReader::from_bytes(data).read_all();
        assert_eq!(modes(&entries), [0, 1], "cut at {cut}");
        assert_eq!(stats.truncated_tail, cut as u64, "cut at {cut}");
        assert_eq!(stats.skipped_bytes, 0, "cut at {cut}");
    }
}

fn signed_frame(seq: u8, msg: &MavMessage) -> Vec<u8> {
    let signer = SigningData::from_config(SigningConfig::new([9; 32], 1, true, false));
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message_for_signing(header(seq), msg);
    signer.sign_message(&mut raw);
    raw.raw_bytes().to_vec()
}

#[test]
fn mavlink1_mavlink2_and_signed_frames_mix() {
    let mut data = Vec::new();
    let mut expected = Vec::new();
    for i in 0..30u32 {
        let bytes = match i % 3 {
            0 => frame_of(MavlinkVersion::V1, i as u8, &hb(i)),
            1 => frame_of(MavlinkVersion::V2, i as u8, &hb(i)),
            _ => signed_frame(i as u8, &hb(i)),
        };
        expected.push(bytes.clone());
        data.extend(record(T0 + u64::from(i), &bytes));
    }
    let reader = TlogReader::from_bytes(data);
    let stats_before = *reader.stats();
    assert_eq!(stats_before, TlogStats::default());
    let mut reader = reader;
    let entries: Vec<_> = reader.by_ref().collect();
    let stats = *reader.stats();
    assert_eq!(modes(&entries), (0..30).collect::<Vec<_>>());
    assert_eq!((stats.mavlink1, stats.mavlink2, stats.signed), (10, 20, 10));
    for (i, e) in entries.iter().enumerate() {
        assert_eq!(reader.frame_bytes(e), expected[i].as_slice());
        assert_eq!(e.signed, i % 3 == 2);
        assert_eq!(e.header.sequence, i as u8);
    }
}

#[test]
fn mavlink2_zero_truncated_payloads_decode() {
    // A heartbeat whose trailing zero fields are cut off on the wire: only
    // custom_mode's first byte is left of its 9-byte payload.
    let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 7,
        base_mode: MavModeFlag::empty(),
        mavlink_version: 0,
        ..HEARTBEAT_DATA::default()
    });
    let bytes = frame_of(MavlinkVersion::V2, 0, &msg);
    assert_eq!(bytes[1], 1, "payload not truncated: {bytes:?}");
    let (entries, _) = TlogReader::from_bytes(record(T0, &bytes)).read_all();
    assert_eq!(modes(&entries), [7]);
    assert_eq!(entries[0].message, msg);
}

fn sample_messages() -> Vec<(MavlinkVersion, MavMessage)> {
    let setpoint = MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: 1234,
        vx: 6.5,
        vy: -1.25,
        yaw_rate: 0.05,
        // ArduCopter's velocity + yaw-rate mask: ignore position,
        // acceleration and yaw.
        type_mask: PositionTargetTypemask::from_bits_retain(0x05C7),
        target_system: 1,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    });
    let collision = MavMessage::COLLISION(COLLISION_DATA {
        id: 0x00AB_CDEF,
        time_to_minimum_delta: 12.5,
        altitude_minimum_delta: 3.0,
        horizontal_minimum_delta: 140.0,
        src: MavCollisionSrc::MAV_COLLISION_SRC_ADSB,
        action: MavCollisionAction::MAV_COLLISION_ACTION_MOVE_HORIZONTALLY,
        threat_level: MavCollisionThreatLevel::MAV_COLLISION_THREAT_LEVEL_HIGH,
    });
    vec![
        (MavlinkVersion::V2, hb(4)),
        (MavlinkVersion::V1, hb(5)),
        (MavlinkVersion::V2, setpoint),
        (MavlinkVersion::V2, collision.clone()),
        (MavlinkVersion::V1, collision),
    ]
}

#[test]
fn what_the_writer_writes_the_reader_reads() {
    let mut writer = TlogWriter::new(Vec::new());
    let messages = sample_messages();
    for (i, (version, msg)) in messages.iter().enumerate() {
        writer
            .write_message(T0 + 1000 * i as u64, *version, header(i as u8), msg)
            .unwrap();
    }
    assert_eq!(writer.frames_written(), messages.len() as u64);
    let bytes = writer.into_inner().unwrap();
    let (entries, stats) = TlogReader::from_bytes(bytes).read_all();
    assert_eq!(stats.frames_read, messages.len() as u64);
    assert_eq!(
        stats.frames_dropped() + stats.skipped_bytes + stats.truncated_tail,
        0
    );
    for (i, (e, (version, msg))) in entries.iter().zip(&messages).enumerate() {
        assert_eq!(e.timestamp_us, T0 + 1000 * i as u64);
        assert_eq!(e.version, *version);
        assert_eq!(e.header, header(i as u8));
        assert_eq!(&e.message, msg);
    }
}

#[test]
fn random_damage_never_panics_and_every_entry_is_a_checked_frame() {
    let mut clean = Vec::new();
    for i in 0..200u32 {
        let bytes = match i % 4 {
            0 => frame_of(MavlinkVersion::V1, i as u8, &hb(i)),
            1 => signed_frame(i as u8, &hb(i)),
            _ => frame_of(MavlinkVersion::V2, i as u8, &hb(i)),
        };
        clean.extend(record(T0 + u64::from(i), &bytes));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    for round in 0..300 {
        let mut data = clean.clone();
        for _ in 0..rng.random_range(1..40) {
            let at = rng.random_range(0..data.len());
            match rng.random_range(0..3) {
                0 => data[at] = rng.random(),
                1 => {
                    data.remove(at);
                }
                _ => data.insert(at, rng.random()),
            }
        }
        let cut = rng.random_range(0..=data.len());
        data.truncate(cut);
        let len = data.len() as u64;
        let reader = TlogReader::from_bytes(data);
        let mut reader = reader;
        let entries: Vec<_> = reader.by_ref().collect();
        let stats = *reader.stats();
        let mut consumed = stats.skipped_bytes + stats.truncated_tail;
        for e in &entries {
            let bytes = reader.frame_bytes(e);
            let frame::Scan::Frame(layout) = frame::scan(bytes) else {
                panic!("round {round}: entry is not a frame");
            };
            assert_eq!(frame::check(bytes, &layout), frame::Checksum::Valid);
            consumed += (TIMESTAMP_LEN + bytes.len()) as u64;
        }
        assert_eq!(stats.frames_read, entries.len() as u64);
        // Dropped frames are the rest: every byte is accounted for once.
        assert!(consumed <= len, "round {round}: {stats:?}");
    }
}

// ---- pymavlink reads what we write ----

/// `mavlogdump.py`'s message types, one per line of its standard output, or
/// `None` (with a message) where pymavlink is not installed.
fn mavlogdump_types(path: &Path) -> Option<Vec<String>> {
    let output = match Command::new("mavlogdump.py").arg(path).output() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("skipping: mavlogdump.py not runnable ({e}); pip install pymavlink");
            return None;
        }
    };
    assert!(
        output.status.success(),
        "mavlogdump.py failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    // Lines read "2023-11-14 22:13:20.00: HEARTBEAT {type : 0, ...}".
    Some(
        text.lines()
            .filter_map(|line| line.split(": ").nth(1))
            .filter_map(|rest| rest.split(' ').next())
            .map(str::to_owned)
            .collect(),
    )
}

#[test]
fn mavlogdump_reads_our_files() {
    let dir = std::env::temp_dir().join(format!("intentcas-tlog-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("ours.tlog");
    let mut writer = TlogWriter::create(&path).unwrap();
    let messages = sample_messages();
    for (i, (version, msg)) in messages.iter().enumerate() {
        writer
            .write_message(T0 + 100_000 * i as u64, *version, header(i as u8), msg)
            .unwrap();
    }
    writer
        .write_frame(T0 + 900_000, &signed_frame(9, &hb(9)))
        .unwrap();
    writer.flush().unwrap();
    drop(writer);

    let Some(types) = mavlogdump_types(&path) else {
        return;
    };
    assert_eq!(
        types,
        [
            "HEARTBEAT",
            "HEARTBEAT",
            "SET_POSITION_TARGET_LOCAL_NED",
            "COLLISION",
            "COLLISION",
            "HEARTBEAT"
        ]
    );
    // The velocity + yaw-rate mask and the values survive, as pymavlink sees them.
    let output = Command::new("mavlogdump.py")
        .args(["--types", "SET_POSITION_TARGET_LOCAL_NED"])
        .arg(&path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(text.contains("type_mask : 1479"), "{text}");
    assert!(
        text.contains("vx : 6.5") && text.contains("vy : -1.25"),
        "{text}"
    );
    assert!(text.contains("coordinate_frame : 1"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}
