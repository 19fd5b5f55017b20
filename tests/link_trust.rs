//! Whom the link trusts, over real UDP on 127.0.0.1 (every port from binding
//! port 0): one autopilot endpoint, pinned by the autopilot's first heartbeat
//! or configured, gets everything we send (and so do the extra outputs),
//! while a third party's heartbeats and its frames under the autopilot's ids
//! are refused and counted; the signing timestamp survives a restart with the
//! clock set back; a signing key file others can read is refused.
//!
//! The floods are interleaved with our sends frame by frame (each third-party
//! frame is seen by the link before we send), the worst case for a link that
//! replies to the last sender, without any timing.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use intentcas::config::Config;
use intentcas::link::dialect::{
    ATTITUDE_DATA, COLLISION_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, MavAutopilot,
    MavModeFlag, MavState, MavType, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use intentcas::link::signing::{SigningClock, UNITS_PER_SECOND};
use intentcas::link::{
    AutopilotPeer, Identity, Link, LinkError, LinkOptions, MavMessage, Received, Rejection,
    Signing, frame,
};
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio::time::timeout;

mod flight;

use flight::encode;

const WAIT: Duration = Duration::from_secs(5);
/// Long enough to say nothing more is coming on loopback.
const QUIET: Duration = Duration::from_millis(200);

const DAEMON: Identity = Identity {
    system_id: 1,
    component_id: 191,
};
const AUTOPILOT: (u8, u8) = (1, 1);
/// A ground station's ids (QGroundControl's defaults).
const THIRD_PARTY: (u8, u8) = (255, 190);

fn heartbeat(custom_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn attitude(time_boot_ms: u32) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms,
        roll: 0.5,
        ..Default::default()
    })
}

fn position(time_boot_ms: u32) -> MavMessage {
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms,
        lat: 473_977_420,
        lon: 85_455_940,
        alt: 488_000,
        ..Default::default()
    })
}

async fn socket() -> (UdpSocket, SocketAddr) {
    let socket = UdpSocket::bind("127.0.0.1:0").await.expect("binds");
    let addr = socket.local_addr().expect("bound");
    (socket, addr)
}

fn daemon_options(autopilot: AutopilotPeer, outputs: Vec<SocketAddr>) -> LinkOptions {
    LinkOptions {
        outputs,
        ..LinkOptions::new(DAEMON).with_autopilot(autopilot)
    }
}

type Inbox = mpsc::UnboundedReceiver<Result<Received, LinkError>>;

/// Opens `udpin:127.0.0.1:0` with `options` and receives on it in a task.
async fn daemon(options: LinkOptions) -> (Arc<Link>, SocketAddr, Inbox) {
    let link = Arc::new(
        Link::open("udpin:127.0.0.1:0", options)
            .await
            .expect("binds"),
    );
    let addr = link.local_addr().expect("udp");
    let (tx, rx) = mpsc::unbounded_channel();
    let pump = Arc::clone(&link);
    tokio::spawn(async move {
        loop {
            let r = pump.recv_frame().await;
            if tx.send(r).is_err() {
                return;
            }
        }
    });
    (link, addr, rx)
}

async fn next(inbox: &mut Inbox) -> Result<Received, LinkError> {
    timeout(WAIT, inbox.recv())
        .await
        .expect("nothing within 5 s")
        .expect("receiver running")
}

fn rejection(r: Result<Received, LinkError>) -> Rejection {
    match r {
        Err(LinkError::Rejected { reason, .. }) => reason,
        Err(e) => panic!("expected a rejection, got error {e}"),
        Ok(r) => panic!(
            "expected a rejection, got {:?} from {:?}",
            r.message, r.from
        ),
    }
}

/// Every datagram waiting on `socket`, until it has been quiet for [`QUIET`].
async fn drain(socket: &UdpSocket) -> Vec<Vec<u8>> {
    let mut got = Vec::new();
    let mut buf = [0u8; 512];
    while let Ok(Ok((n, _))) = timeout(QUIET, socket.recv_from(&mut buf)).await {
        got.push(buf[..n].to_vec());
    }
    got
}

fn sender_ids(datagram: &[u8]) -> Vec<(u32, u8)> {
    let mut ids = Vec::new();
    frame::split_datagram(datagram, |_, layout| {
        ids.push((layout.header.system_id, layout.header.component_id));
    });
    ids
}

fn collision() -> MavMessage {
    MavMessage::COLLISION(COLLISION_DATA {
        id: 0xABC123,
        ..Default::default()
    })
}

fn setpoint() -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        target_system: 1,
        target_component: 1,
        vx: 8.0,
        ..Default::default()
    })
}

#[tokio::test]
async fn a_third_partys_heartbeats_never_take_our_frames_over() {
    let (autopilot, autopilot_addr) = socket().await;
    let (third, _) = socket().await;
    let (gcs, gcs_addr) = socket().await;
    let (link, addr, mut inbox) =
        daemon(daemon_options(AutopilotPeer::default(), vec![gcs_addr])).await;

    // Before the autopilot's heartbeat there is no endpoint: the extra
    // output gets the frame, and the send says so.
    assert!(matches!(
        link.send(&heartbeat(100)).await,
        Err(LinkError::NoPeer)
    ));
    // The third party speaks first: that pins nothing.
    third
        .send_to(&encode(THIRD_PARTY, 0, &heartbeat(0)), addr)
        .await
        .unwrap();
    assert!(next(&mut inbox).await.is_ok());
    assert_eq!(link.autopilot_endpoint(), None);

    autopilot
        .send_to(&encode(AUTOPILOT, 0, &heartbeat(0)), addr)
        .await
        .unwrap();
    assert_eq!(next(&mut inbox).await.unwrap().from, Some(autopilot_addr));
    assert_eq!(link.autopilot_endpoint(), Some(autopilot_addr));

    // Our 20 heartbeats, a COLLISION report and a setpoint, each sent right
    // after the link has taken in a heartbeat from the third party (50 Hz
    // of them against our 1 Hz: 50 per second of ours, 3 here).
    let mut ours = vec![heartbeat(1); 20];
    ours.push(collision());
    ours.push(setpoint());
    let mut sequence = 1u8;
    for message in &ours {
        for _ in 0..3 {
            third
                .send_to(&encode(THIRD_PARTY, sequence, &heartbeat(0)), addr)
                .await
                .unwrap();
            sequence = sequence.wrapping_add(1);
            let got = next(&mut inbox)
                .await
                .expect("a third party's own heartbeat is fine");
            assert_eq!(got.header.system_id, u32::from(THIRD_PARTY.0));
        }
        link.send(message).await.expect("sent to the autopilot");
    }

    let to_autopilot = drain(&autopilot).await;
    let to_gcs = drain(&gcs).await;
    let to_third = drain(&third).await;
    assert_eq!(to_third.len(), 0, "the third party got our frames");
    assert_eq!(to_autopilot.len(), ours.len());
    // The output also had the one sent before the autopilot was known.
    assert_eq!(to_gcs.len(), ours.len() + 1);
    for datagram in to_autopilot.iter().chain(&to_gcs) {
        assert_eq!(sender_ids(datagram), [(1, 191)]);
    }
    let ids = |d: &Vec<u8>| frame::split_datagram_counted(d, |_, _| {}).frames;
    assert!(to_autopilot.iter().all(|d| ids(d) == 1));
    let last_two: Vec<u32> = to_autopilot[20..]
        .iter()
        .filter_map(|d| {
            let mut id = None;
            frame::split_datagram(d, |_, layout| id = Some(layout.message_id));
            id
        })
        .collect();
    assert_eq!(last_two, [247, 84], "COLLISION and the setpoint");
    let stats = link.stats();
    assert_eq!(stats.frames_out, ours.len() as u64 + 1);
    assert_eq!(stats.rejected_wrong_endpoint, 0);
}

#[tokio::test]
async fn the_autopilots_ids_from_another_port_are_refused_and_counted() {
    let (autopilot, autopilot_addr) = socket().await;
    let (spoofer, _) = socket().await;
    let (link, addr, mut inbox) = daemon(daemon_options(AutopilotPeer::default(), vec![])).await;

    // Before the autopilot's first heartbeat, only a heartbeat may speak for it.
    spoofer
        .send_to(&encode(AUTOPILOT, 0, &attitude(1)), addr)
        .await
        .unwrap();
    assert_eq!(rejection(next(&mut inbox).await), Rejection::WrongEndpoint);

    autopilot
        .send_to(&encode(AUTOPILOT, 0, &heartbeat(0)), addr)
        .await
        .unwrap();
    next(&mut inbox).await.expect("the autopilot's heartbeat");
    assert_eq!(link.autopilot_endpoint(), Some(autopilot_addr));

    // One ATTITUDE, one position, one heartbeat and a mission count under
    // the autopilot's ids from another port: all refused.
    let mission_count = MavMessage::MISSION_COUNT(intentcas::link::dialect::MISSION_COUNT_DATA {
        count: 3,
        target_system: 1,
        target_component: 191,
        ..Default::default()
    });
    for (k, message) in [attitude(2), position(2), heartbeat(7), mission_count]
        .iter()
        .enumerate()
    {
        spoofer
            .send_to(&encode(AUTOPILOT, k as u8, message), addr)
            .await
            .unwrap();
        assert_eq!(rejection(next(&mut inbox).await), Rejection::WrongEndpoint);
    }
    // The autopilot's own are taken, and it is still the endpoint.
    for message in [attitude(3), position(3)] {
        autopilot
            .send_to(&encode(AUTOPILOT, 5, &message), addr)
            .await
            .unwrap();
        let got = next(&mut inbox).await.expect("the autopilot's own");
        assert_eq!(got.message, message);
    }
    assert_eq!(link.autopilot_endpoint(), Some(autopilot_addr));
    let stats = link.stats();
    assert_eq!(stats.rejected_wrong_endpoint, 5);
    assert_eq!(stats.frames_in, 3);

    // After a link loss the daemon forgets the endpoint: the autopilot,
    // rebooted on a new port, is learned from its next heartbeat.
    assert_eq!(link.forget_autopilot_endpoint(), Some(autopilot_addr));
    assert!(matches!(
        link.send(&heartbeat(1)).await,
        Err(LinkError::NoPeer)
    ));
    let (rebooted, rebooted_addr) = socket().await;
    rebooted
        .send_to(&encode(AUTOPILOT, 0, &heartbeat(0)), addr)
        .await
        .unwrap();
    next(&mut inbox).await.expect("the rebooted autopilot");
    assert_eq!(link.autopilot_endpoint(), Some(rebooted_addr));
    autopilot
        .send_to(&encode(AUTOPILOT, 9, &attitude(4)), addr)
        .await
        .unwrap();
    assert_eq!(rejection(next(&mut inbox).await), Rejection::WrongEndpoint);
    link.send(&heartbeat(2)).await.unwrap();
    assert_eq!(drain(&rebooted).await.len(), 1);
    assert_eq!(drain(&autopilot).await.len(), 0);
}

#[tokio::test]
async fn a_configured_endpoint_is_never_redirected() {
    let (autopilot, autopilot_addr) = socket().await;
    let (third, _) = socket().await;
    let configured = AutopilotPeer {
        endpoint: Some(autopilot_addr),
        ..AutopilotPeer::default()
    };
    let (link, addr, mut inbox) = daemon(daemon_options(configured, vec![])).await;
    // Known from the start: no heartbeat needed to send.
    assert_eq!(link.autopilot_endpoint(), Some(autopilot_addr));
    link.send(&heartbeat(1)).await.unwrap();

    // Heartbeats from elsewhere, under the autopilot's ids and under others.
    for k in 0..10u8 {
        let ids = if k % 2 == 0 { AUTOPILOT } else { THIRD_PARTY };
        third
            .send_to(&encode(ids, k, &heartbeat(0)), addr)
            .await
            .unwrap();
        let got = next(&mut inbox).await;
        if ids == AUTOPILOT {
            assert_eq!(rejection(got), Rejection::WrongEndpoint);
        } else {
            assert!(got.is_ok());
        }
        link.send(&heartbeat(2)).await.unwrap();
    }
    // Forgetting keeps a configured endpoint.
    assert_eq!(link.forget_autopilot_endpoint(), None);
    link.send(&heartbeat(3)).await.unwrap();
    assert_eq!(drain(&autopilot).await.len(), 12);
    assert_eq!(drain(&third).await.len(), 0);
    assert_eq!(link.stats().rejected_wrong_endpoint, 5);
}

/// A clock the test sets, in signing units (10 µs since 2015).
#[derive(Default)]
struct TestClock(AtomicU64);

impl SigningClock for TestClock {
    fn now(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("intentcas-trust-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// The signature timestamp of a signed MAVLink 2 datagram, read from its
/// bytes: the 6 bytes after the link id that opens the 13-byte signature.
fn signature_timestamp(datagram: &[u8]) -> u64 {
    assert_eq!(datagram[0], frame::MAGIC_V2);
    assert_eq!(
        datagram[2] & frame::IFLAG_SIGNED,
        frame::IFLAG_SIGNED,
        "unsigned"
    );
    let signature = &datagram[datagram.len() - frame::SIGNATURE_LEN..];
    let mut le = [0u8; 8];
    le[..6].copy_from_slice(&signature[1..7]);
    u64::from_le_bytes(le)
}

async fn signing_link(
    destination: SocketAddr,
    clock: &Arc<TestClock>,
    timestamp_file: Option<PathBuf>,
) -> Link {
    let options = LinkOptions {
        signing: Some(Signing {
            key: [0x3C; 32],
            link_id: 0,
            require: true,
        }),
        signing_timestamp_file: timestamp_file,
        signing_clock: clock.clone(),
        ..LinkOptions::new(DAEMON)
    };
    Link::open(&format!("udpout:{destination}"), options)
        .await
        .expect("opens")
}

/// Runs a link for ten minutes of its clock from `start` (a frame every
/// 10 s), then one more on a link opened with the clock set back a day:
/// the last timestamp of the first and the first of the second.
async fn restart_with_clock_back(timestamp_file: Option<PathBuf>) -> (u64, u64) {
    let (receiver, receiver_addr) = socket().await;
    // 2025-01-01, in signing units.
    let start = 315_532_800 * UNITS_PER_SECOND;
    let clock = Arc::new(TestClock(AtomicU64::new(start)));
    let first = signing_link(receiver_addr, &clock, timestamp_file.clone()).await;
    for k in 0..60 {
        clock
            .0
            .store(start + k * 10 * UNITS_PER_SECOND, Ordering::Relaxed);
        first.send(&heartbeat(1)).await.expect("sends");
    }
    drop(first);
    let sent = drain(&receiver).await;
    assert_eq!(sent.len(), 60);
    let stamps: Vec<u64> = sent.iter().map(|d| signature_timestamp(d)).collect();
    assert!(stamps.windows(2).all(|w| w[0] < w[1]), "not increasing");
    let last = *stamps.last().expect("sent");

    // The companion computer reboots without a real-time clock: a day back.
    clock
        .0
        .store(start - 86_400 * UNITS_PER_SECOND, Ordering::Relaxed);
    let second = signing_link(receiver_addr, &clock, timestamp_file).await;
    second.send(&heartbeat(2)).await.expect("sends");
    let again = drain(&receiver).await;
    assert_eq!(again.len(), 1);
    (last, signature_timestamp(&again[0]))
}

#[tokio::test]
async fn the_signing_timestamp_survives_a_restart_with_the_clock_set_back() {
    let dir = temp_dir("timestamp");
    let file = dir.join("state").join("signing-timestamp");
    let (last, first_after) = restart_with_clock_back(Some(file.clone())).await;
    assert!(
        first_after > last,
        "the restarted link went back: {first_after} <= {last}"
    );
    assert!(file.exists());
    // Without the file, the same restart goes back a day: what the file prevents.
    let (last, first_after) = restart_with_clock_back(None).await;
    assert!(first_after < last);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_signing_key_file_others_can_read_is_refused() {
    use std::os::unix::fs::PermissionsExt;
    let dir = temp_dir("keyfile");
    let path = dir.join("signing.key");
    let hex = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
    std::fs::write(&path, format!("{hex}\n")).unwrap();
    let config_text = format!(
        "[link]\nsigning_key_file = \"{}\"\nrequire_signing = true\n[daemon]\nstate_dir = \"{}\"\n",
        path.display(),
        dir.display()
    );

    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
    let err = Config::from_toml_str(&config_text).unwrap_err();
    let message = err.to_string();
    assert_eq!(err.key(), Some("link.signing_key_file"), "{message}");
    assert!(message.contains(&path.display().to_string()), "{message}");
    assert!(message.contains("readable by group or others"), "{message}");
    assert!(message.contains("0644"), "{message}");
    assert!(!message.contains('\n'), "{message}");

    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    let config = Config::from_toml_str(&config_text).expect("0600 is accepted");
    let options = LinkOptions::from_config(&config).expect("options");
    let signing = options.signing.expect("signing");
    assert_eq!(
        (signing.key[0], signing.key[1], signing.key[31]),
        (0x00, 0x11, 0xff)
    );
    assert!(signing.require);
    assert_eq!(
        options.signing_timestamp_file,
        Some(dir.join("signing-timestamp"))
    );

    // Both a key and a key file: one line naming both.
    let both = config_text.replace("[link]\n", &format!("[link]\nsigning_key = \"{hex}\"\n"));
    let err = Config::from_toml_str(&both).unwrap_err().to_string();
    assert!(
        err.contains("link.signing_key and link.signing_key_file are both set"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_daemons_options_come_from_its_config() {
    let config = Config::from_toml_str(
        "[link]\nconnect = \"udpin:0.0.0.0:14550\"\nautopilot_system_id = 3\n\
         autopilot_component_id = 4\nautopilot_endpoint = \"10.0.0.2:14555\"\n\
         outputs = [\"10.0.0.9:14550\"]\n",
    )
    .expect("valid");
    let options = LinkOptions::from_config(&config).expect("options");
    assert_eq!(
        options.autopilot,
        Some(AutopilotPeer {
            system_id: 3,
            component_id: 4,
            endpoint: Some("10.0.0.2:14555".parse().unwrap()),
        })
    );
    assert_eq!(options.outputs, ["10.0.0.9:14550".parse().unwrap()]);
    assert!(options.signing.is_none() && options.signing_timestamp_file.is_none());
    assert_eq!(options.identity, DAEMON);
}
