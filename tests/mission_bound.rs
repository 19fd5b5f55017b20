//! The traffic-mission bound, end to end (issue 10, item 5): the real daemon
//! binary (`intentcas run`) on `udpout` to a socket of this test, which
//! plays an autopilot (1/1) and, over the same link (a radio that relays
//! other aircraft), 32 fixed-wing systems (101..=132) that each claim a
//! mission of 65 535 items and answer every item request at once. The
//! daemon's resident memory (`VmRSS` of `/proc/PID/status`) must stay below
//! [`MAX_RSS_KB`] and grow by less than [`MAX_GROWTH_KB`] over
//! [`FLOOD`].
//!
//! On d4f5092 every download ran to the end with no bound per system or in
//! total: 32 x 65 535 items held some 230 MB (`src/world/missions.rs`).
//! Measured here the daemon asks for some 1 700 items/s, so in [`FLOOD`] the
//! old code would hold about 34 000 items (a few MB): this test bounds the
//! growth but does not by itself catch the old code in 20 s; the bound
//! itself is shown by the items held staying at the defaults
//! (`traffic.max_mission_items` 1 000, `traffic.max_mission_items_total`
//! 8 000), a few hundred kB.
//!
//! Limitations: Linux only (`/proc`); RSS includes the allocator's
//! retained pages, so the bounds are loose by design.

use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use intentcas::link::dialect::{
    ATTITUDE_DATA, HEARTBEAT_DATA, MISSION_COUNT_DATA, MISSION_ITEM_INT_DATA, MavAutopilot, MavCmd,
    MavFrame, MavModeFlag, MavState, MavType,
};
use intentcas::link::{MavMessage, frame};
use tokio::net::UdpSocket;

mod flight;

use flight::encode;

/// How long the 32 systems keep answering.
const FLOOD: Duration = Duration::from_secs(20);
/// Resident memory of the daemon at the end, at most, kB.
const MAX_RSS_KB: u64 = 64 * 1024;
/// Growth of the daemon's resident memory over [`FLOOD`], at most, kB.
const MAX_GROWTH_KB: u64 = 20 * 1024;
const SYSTEMS: std::ops::RangeInclusive<u8> = 101..=132;
const CLAIMED_ITEMS: u16 = 65_535;

/// The daemon child, killed when dropped (a failing assertion must not
/// leave it running).
struct Daemon(Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS")
}

fn heartbeat(mavtype: MavType) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// What the fake systems answer to one of the daemon's frames.
fn answer(message: &MavMessage, to: (u8, u8)) -> Option<(u8, MavMessage)> {
    match message {
        MavMessage::MISSION_REQUEST_LIST(m) if SYSTEMS.contains(&m.target_system) => Some((
            m.target_system,
            MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                count: CLAIMED_ITEMS,
                target_system: to.0,
                target_component: to.1,
                mission_type: m.mission_type,
                opaque_id: 0,
            }),
        )),
        // The own autopilot has no mission.
        MavMessage::MISSION_REQUEST_LIST(m) if m.target_system == 1 => Some((
            1,
            MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                count: 0,
                target_system: to.0,
                target_component: to.1,
                mission_type: m.mission_type,
                opaque_id: 0,
            }),
        )),
        MavMessage::MISSION_REQUEST_INT(m) if SYSTEMS.contains(&m.target_system) => {
            Some((m.target_system, item(m.seq, m.mission_type, to)))
        }
        #[allow(deprecated)] // MISSION_REQUEST: the legacy form, answered the same
        MavMessage::MISSION_REQUEST(m) if SYSTEMS.contains(&m.target_system) => {
            Some((m.target_system, item(m.seq, m.mission_type, to)))
        }
        _ => None,
    }
}

fn item(
    seq: u16,
    mission_type: intentcas::link::dialect::MavMissionType,
    to: (u8, u8),
) -> MavMessage {
    MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
        x: 473_977_420 + i32::from(seq),
        y: 85_455_940,
        z: 100.0,
        seq,
        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
        target_system: to.0,
        target_component: to.1,
        frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
        autocontinue: 1,
        mission_type,
        ..Default::default()
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn thirty_two_systems_claiming_65535_items_stay_bounded() {
    let socket = UdpSocket::bind("127.0.0.1:0").await.expect("binds");
    let here = socket.local_addr().expect("bound");
    let dir = std::env::temp_dir().join(format!("intentcas-mission-bound-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let config = dir.join("intentcas.toml");
    std::fs::write(
        &config,
        format!(
            "[link]\nconnect = \"udpout:{here}\"\n\n[daemon]\nstate_dir = \"{}\"\n",
            dir.display()
        ),
    )
    .expect("config written");
    let child = Command::new(env!("CARGO_BIN_EXE_intentcas"))
        .args(["run", "--config"])
        .arg(&config)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the daemon starts");
    let daemon = Daemon(child);
    let pid = daemon.0.id();

    // The daemon's address, from its first heartbeat.
    let mut buf = vec![0u8; 65_536];
    let (_, daemon_addr): (usize, SocketAddr) =
        tokio::time::timeout(Duration::from_secs(20), socket.recv_from(&mut buf))
            .await
            .expect("the daemon heartbeats within 20 s")
            .expect("receives");
    let start = Instant::now();
    let mut seq = 0u8;
    let mut send = async |ids: (u8, u8), m: &MavMessage| {
        seq = seq.wrapping_add(1);
        let _ = socket.send_to(&encode(ids, seq, m), daemon_addr).await;
    };
    // The own autopilot first (the daemon learns the vehicle clock from it),
    // until the daemon has taken it: it asks for its mission, answered
    // (none). The daemon is a child process on a real socket, so this polls
    // the socket in 50 ms steps, up to a deadline.
    let taken = Instant::now();
    let mut beat: Option<Instant> = None;
    loop {
        assert!(
            taken.elapsed() < Duration::from_secs(20),
            "the daemon never asked the autopilot for its mission"
        );
        if beat.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            beat = Some(Instant::now());
            send((1, 1), &heartbeat(MavType::MAV_TYPE_QUADROTOR)).await;
        }
        let Ok(Ok((n, from))) =
            tokio::time::timeout(Duration::from_millis(50), socket.recv_from(&mut buf)).await
        else {
            continue;
        };
        if from != daemon_addr {
            continue;
        }
        let mut own = None;
        frame::split_datagram(&buf[..n], |bytes, layout| {
            let to = (
                u8::try_from(layout.header.system_id).unwrap_or(0),
                layout.header.component_id,
            );
            if let Ok(m @ MavMessage::MISSION_REQUEST_LIST(_)) = frame::decode(bytes, &layout)
                && let Some((1, reply)) = answer(&m, to)
            {
                own = Some(reply);
            }
        });
        if let Some(reply) = own {
            send((1, 1), &reply).await;
            break;
        }
    }
    let before = rss_kb(pid);

    let mut items = 0u64;
    let mut last_item = Duration::ZERO;
    let mut lists = 0u64;
    let mut last_beat: Option<Instant> = None;
    let flood_start = Instant::now();
    // Bounded by FLOOD.
    while flood_start.elapsed() < FLOOD {
        if last_beat.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            last_beat = Some(Instant::now());
            let ms = u32::try_from(start.elapsed().as_millis()).unwrap_or(u32::MAX);
            send((1, 1), &heartbeat(MavType::MAV_TYPE_QUADROTOR)).await;
            send(
                (1, 1),
                &MavMessage::ATTITUDE(ATTITUDE_DATA {
                    time_boot_ms: ms,
                    ..Default::default()
                }),
            )
            .await;
            for s in SYSTEMS {
                send((s, 1), &heartbeat(MavType::MAV_TYPE_FIXED_WING)).await;
            }
        }
        let Ok(Ok((n, from))) =
            tokio::time::timeout(Duration::from_millis(50), socket.recv_from(&mut buf)).await
        else {
            continue;
        };
        if from != daemon_addr {
            continue;
        }
        let mut replies = Vec::new();
        frame::split_datagram(&buf[..n], |bytes, layout| {
            let to = (
                u8::try_from(layout.header.system_id).unwrap_or(0),
                layout.header.component_id,
            );
            if let Ok(m) = frame::decode(bytes, &layout)
                && let Some(r) = answer(&m, to)
            {
                replies.push(r);
            }
        });
        for (system, reply) in replies {
            match reply {
                MavMessage::MISSION_ITEM_INT(_) => {
                    items += 1;
                    last_item = flood_start.elapsed();
                }
                MavMessage::MISSION_COUNT(_) => lists += 1,
                _ => {}
            }
            send((system, 1), &reply).await;
        }
    }
    let after = rss_kb(pid);
    drop(daemon);
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "mission bound: VmRSS before {before} kB, after {after} kB, growth {} kB; {lists} mission counts and {items} items served, the last {:.1} s in ({:.0} items/s)",
        after.saturating_sub(before),
        last_item.as_secs_f64(),
        items as f64 / last_item.as_secs_f64().max(1e-3)
    );
    assert!(
        lists >= 32,
        "only {lists} downloads were started: the systems were not followed"
    );
    assert!(items >= 8_000, "only {items} items were asked for");
    assert!(after < MAX_RSS_KB, "VmRSS {after} kB at the end");
    assert!(
        after.saturating_sub(before) < MAX_GROWTH_KB,
        "VmRSS grew from {before} kB to {after} kB"
    );
}
