//! MAVLink 2 message signing end to end, over real UDP on 127.0.0.1: the real
//! daemon (`daemon::run_on_link`) and the real simulator share a key and
//! require signatures; a third socket injects unsigned `SET_MODE` and
//! `COMMAND_LONG` frames, unsigned forged own positions from the autopilot's
//! ids and the same signed with the wrong key, all through the encounter.
//! The daemon refuses and counts every one of them, its world never sees
//! them, and it flies the encounter exactly as the signed simulator lets it
//! (which shows that what it sends is signed: the simulator refuses
//! anything else). Ports come from binding port 0.
// SET_MODE is deprecated, and still what an old ground station injects.
#![allow(deprecated)]

mod flight;
mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use intentcas::config::{Autopilot, Config};
use intentcas::daemon::{RunOptions, pipeline::Pipeline};
use intentcas::link::dialect::{
    COMMAND_LONG_DATA, GLOBAL_POSITION_INT_DATA, MavCmd, MavModeFlag, SET_MODE_DATA,
};
use intentcas::link::{LinkOptions, MavHeader, MavMessage, MavlinkVersion, Signing, frame};
use intentcas::sitl::{Sitl, SitlOptions};
use mavlink::{MAVLinkV2MessageRaw, SigningConfig, SigningData};

use support::inputs::{AUTOPILOT, GCS, ORIGIN_LAT_E7, ORIGIN_LON_E7, header};

const KEY: [u8; 32] = *b"intentcas-signing-test-key-32-by";
const WRONG_KEY: [u8; 32] = *b"not-the-key-the-autopilot-shares";

fn hex(key: &[u8; 32]) -> String {
    key.iter().map(|b| format!("{b:02x}")).collect()
}

/// A forged own position: 5 km north of the origin, and a vehicle clock
/// far ahead of the simulator's (believed, it would make every real
/// position after it look like a reboot).
fn forged_position(t_ms: u32) -> MavMessage {
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: 4_000_000_000 + t_ms,
        lat: ORIGIN_LAT_E7 + 450_000,
        lon: ORIGIN_LON_E7,
        alt: 488_000,
        relative_alt: 50_000,
        vx: 0,
        vy: 900,
        vz: 0,
        hdg: 9_000,
    })
}

fn injected_commands() -> Vec<((u32, u8), MavMessage)> {
    let long = |command, param1, param2, target_component| {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command,
            param1,
            param2,
            target_system: 1,
            target_component,
            ..Default::default()
        })
    };
    vec![
        (
            GCS,
            MavMessage::SET_MODE(SET_MODE_DATA {
                custom_mode: 9, // LAND
                target_system: 1,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            }),
        ),
        (GCS, long(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 9.0, 191)),
        (
            GCS,
            long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0, 191),
        ),
        // Spoofing the autopilot's ids does not help an unsigned frame.
        (AUTOPILOT, long(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 9.0, 191)),
    ]
}

fn unsigned(from: (u32, u8), m: &MavMessage, version: MavlinkVersion) -> Vec<u8> {
    frame::encode(version, header(from, 0), m).expect("encodes")
}

fn signed_with(key: [u8; 32], from: (u32, u8), m: &MavMessage) -> Vec<u8> {
    let signer = SigningData::from_config(SigningConfig::new(key, 0, true, false));
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message_for_signing(header(from, 0), m);
    signer.sign_message(&mut raw);
    raw.raw_bytes().to_vec()
}

/// Bytes queued for the IPv4 UDP socket bound to `port`, from
/// `/proc/net/udp` (Linux); `None` when there is no such socket.
fn udp_receive_queue(port: u16) -> Option<u64> {
    let table = std::fs::read_to_string("/proc/net/udp").expect("/proc/net/udp");
    table.lines().skip(1).find_map(|line| {
        let fields: Vec<&str> = line.split_whitespace().collect();
        let local_port = fields.get(1)?.rsplit(':').next()?;
        if u16::from_str_radix(local_port, 16).ok()? != port {
            return None;
        }
        let rx = fields.get(4)?.split(':').nth(1)?;
        u64::from_str_radix(rx, 16).ok()
    })
}

/// What the attacker sent, by the refusal it must get.
#[derive(Default)]
struct Sent {
    unsigned: AtomicU64,
    bad_signature: AtomicU64,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_signing_daemon_ignores_unsigned_commands_and_forged_positions_and_flies_on() {
    let enc = flight::builtin("paper-crossing");
    let mut config = flight::daemon_config(&enc, Autopilot::default());
    config.link.signing_key = Some(hex(&KEY));
    config.link.require_signing = true;
    // The signing timestamp goes to a state directory of the test's own.
    let state_dir = std::env::temp_dir().join(format!("intentcas-signing-{}", std::process::id()));
    config.daemon.state_dir = Some(state_dir.clone());
    // The daemon's options, autopilot endpoint pinning included: the
    // attacker's frames under the autopilot's ids come from another port,
    // but the signature is checked first, so every one still counts as
    // unsigned or badly signed.
    let options = LinkOptions::from_config(&config).expect("options");
    assert_eq!(
        options.signing_timestamp_file,
        Some(state_dir.join("signing-timestamp"))
    );
    // The daemon opens its link with the same options.
    let d = flight::Daemon::start(config, RunOptions::default()).await;
    let daemon_addr = d.addr;

    // The attacker: its own socket on loopback, sending until told to stop.
    let sent = Arc::new(Sent::default());
    let done = Arc::new(AtomicBool::new(false));
    let attacker = {
        let (sent, done) = (Arc::clone(&sent), Arc::clone(&done));
        tokio::spawn(async move {
            let socket = tokio::net::UdpSocket::bind("127.0.0.1:0")
                .await
                .expect("binds");
            let mut k = 0u32;
            while !done.load(Ordering::Relaxed) {
                k += 1;
                let mut unsigned_frames: Vec<Vec<u8>> = injected_commands()
                    .iter()
                    .map(|(from, m)| unsigned(*from, m, MavlinkVersion::V2))
                    .collect();
                unsigned_frames.push(unsigned(AUTOPILOT, &forged_position(k), MavlinkVersion::V2));
                // MAVLink 1 cannot be signed at all.
                unsigned_frames.push(unsigned(AUTOPILOT, &forged_position(k), MavlinkVersion::V1));
                let forged = [
                    signed_with(WRONG_KEY, AUTOPILOT, &forged_position(k)),
                    signed_with(WRONG_KEY, GCS, &injected_commands()[1].1),
                ];
                for bytes in &unsigned_frames {
                    if socket.send_to(bytes, daemon_addr).await.is_ok() {
                        sent.unsigned.fetch_add(1, Ordering::Relaxed);
                    }
                }
                for bytes in &forged {
                    if socket.send_to(bytes, daemon_addr).await.is_ok() {
                        sent.bad_signature.fetch_add(1, Ordering::Relaxed);
                    }
                }
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
        })
    };

    let mut so = SitlOptions::new(enc, format!("udpout:127.0.0.1:{}", daemon_addr.port()));
    so.speedup = None;
    so.wait_for_daemon = Some(Duration::from_secs(10));
    so.signing = Some(Signing {
        key: KEY,
        link_id: 3,
        require: true,
    });
    let s = Sitl::bind(so)
        .await
        .expect("binds")
        .run(std::future::pending::<()>())
        .await
        .expect("runs");
    done.store(true, Ordering::Relaxed);
    attacker.await.expect("attacker");
    // Let the daemon read what is still queued before it stops: its socket
    // is real (the attacker needs an endpoint of its own), so this polls the
    // kernel's receive queue for it until empty (the link counts a frame in
    // the same poll that takes its datagram off the queue).
    let drained = std::time::Instant::now();
    while udp_receive_queue(daemon_addr.port()).is_some_and(|bytes| bytes > 0) {
        assert!(
            drained.elapsed() < Duration::from_secs(10),
            "the daemon did not read what was queued for it"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let d = d.stop().await;
    assert!(state_dir.join("signing-timestamp").exists());
    let _ = std::fs::remove_dir_all(&state_dir);

    let (n_unsigned, n_forged) = (
        sent.unsigned.load(Ordering::Relaxed),
        sent.bad_signature.load(Ordering::Relaxed),
    );
    eprintln!(
        "attacker sent {n_unsigned} unsigned and {n_forged} wrongly signed frames; daemon link {:?}; world {:?}",
        d.link, d.world
    );
    assert!(
        n_unsigned > 100 && n_forged > 30,
        "the attack ran through the encounter"
    );
    // Every injected frame was refused at the link and counted, and
    // nothing the simulator signed was (the counts are exact).
    assert_eq!(d.link.rejected_unsigned, n_unsigned);
    assert_eq!(d.link.rejected_bad_signature, n_forged);
    assert_eq!(d.link.rejected_wrong_endpoint, 0);
    // The world saw only what the link accepted: no forged own state, no
    // clock from the future, no reboot.
    assert_eq!(d.world.messages, d.link.frames_in);
    assert_eq!(d.world.foreign_own_state, 0);
    assert_eq!(d.world.clock_resets, 0);
    let vehicle_s = d.vehicle_time_s.expect("heard the autopilot");
    assert!(
        vehicle_s <= s.duration_s + 1.0,
        "vehicle clock {vehicle_s} s"
    );
    // The signed simulator took the daemon's (signed) commands: it engaged,
    // streamed, handed back, and the encounter was flown safely.
    assert!(
        s.daemon_seen && s.cas_ticks > 100,
        "{} CAS_TICKs",
        s.cas_ticks
    );
    assert!(!s.engagements.is_empty() && s.setpoints_received > 50);
    assert_eq!(s.lockstep_misses, 0, "the daemon kept the lockstep");
    assert_eq!(s.refused_commands, 0);
    assert!(s.mission_completed);
    let min = s.min_separation_m.expect("traffic");
    assert!(min >= s.rho_m, "min separation {min:.1} m < rho");
}

#[test]
fn the_injected_frames_would_move_a_world_that_took_them() {
    // The same bytes the attacker sends, decoded and given to a pipeline
    // without a signing link: they are well-formed and would have moved the
    // own state and the vehicle clock, so the test above refuses something
    // that matters.
    let mut p = Pipeline::new(&Config::default());
    let real = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: 1_000,
        lat: ORIGIN_LAT_E7,
        lon: ORIGIN_LON_E7,
        alt: 488_000,
        ..Default::default()
    });
    p.on_message(
        &MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        },
        &real,
    );
    let before = p.world().own().expect("own").position;
    for bytes in [
        unsigned(AUTOPILOT, &forged_position(1), MavlinkVersion::V2),
        signed_with(WRONG_KEY, AUTOPILOT, &forged_position(2)),
    ] {
        let mut decoded = Vec::new();
        frame::split_datagram(&bytes, |b, layout| {
            decoded.push((layout.header, frame::decode(b, &layout).expect("decodes")));
        });
        assert_eq!(decoded.len(), 1);
        for (h, m) in decoded {
            p.on_message(&h, &m);
        }
    }
    let after = p.world().own().expect("own");
    assert!(
        (after.position - before).norm() > 4_000.0,
        "the forgery moved it"
    );
    assert!(p.world().vehicle_time_ms() > Some(4_000_000_000));
}
