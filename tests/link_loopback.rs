//! The link over real sockets on 127.0.0.1: UDP both ways, MAVLink 1 in,
//! garbage that must not stop the receiver, TCP reconnection, signing, the
//! tlog tap and cancel-safety. Every port is chosen by the system (port 0) and
//! read back; nothing here uses a fixed port.
//!
//! The daemon side of the `udpin` tests serves an autopilot
//! ([`AutopilotPeer`], as the daemon does): it replies to the sender of the
//! autopilot's first heartbeat, not to the last sender (`tests/link_trust.rs`
//! tests that rule against a third party).

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use intentcas::link::dialect::{HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState, MavType};
use intentcas::link::{
    AutopilotPeer, Backoff, Identity, Link, LinkError, LinkOptions, MavHeader, MavMessage,
    MavlinkVersion, Received, Rejection, Signing, frame,
};
use intentcas::tlog::{TlogReader, TlogWriter};
use rand::{RngExt, SeedableRng};
use tokio::net::UdpSocket;
use tokio::time::timeout;

const WAIT: Duration = Duration::from_secs(5);

const DAEMON: Identity = Identity {
    system_id: 1,
    component_id: 191,
};
const AUTOPILOT: Identity = Identity {
    system_id: 1,
    component_id: 1,
};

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

fn custom_mode(message: &MavMessage) -> Option<u32> {
    match message {
        MavMessage::HEARTBEAT(hb) => Some(hb.custom_mode),
        _ => None,
    }
}

fn options(identity: Identity) -> LinkOptions {
    LinkOptions {
        reconnect: Some(Backoff {
            initial: Duration::from_millis(20),
            max: Duration::from_millis(200),
        }),
        ..LinkOptions::new(identity)
    }
}

/// The daemon's options: our ids, serving the autopilot at 1/1.
fn daemon_options() -> LinkOptions {
    LinkOptions::new(DAEMON).with_autopilot(AutopilotPeer::default())
}

async fn udpin() -> (Link, SocketAddr) {
    let link = Link::connect_with("udpin:127.0.0.1:0", daemon_options())
        .await
        .unwrap();
    let addr = link.local_addr().unwrap();
    assert_ne!(addr.port(), 0);
    (link, addr)
}

async fn next(link: &Link) -> Result<Received, LinkError> {
    timeout(WAIT, link.recv_frame())
        .await
        .expect("no frame within 5 s")
}

/// The next frame that is not refused or undecodable.
async fn next_good(link: &Link) -> Received {
    loop {
        match next(link).await {
            Ok(r) => return r,
            Err(e) if e.is_transient() => continue,
            Err(e) => panic!("link failed: {e}"),
        }
    }
}

fn header(identity: Identity, sequence: u8) -> MavHeader {
    MavHeader {
        system_id: u32::from(identity.system_id),
        component_id: identity.component_id,
        sequence,
    }
}

#[tokio::test]
async fn udpin_and_udpout_talk_both_ways_and_reply_to_the_autopilot() {
    let (daemon, addr) = udpin().await;
    // The autopilot has not spoken to the daemon yet: nowhere to send, and
    // it says so.
    assert!(matches!(
        daemon.send(&heartbeat(0)).await,
        Err(LinkError::NoPeer)
    ));

    let sim = Link::connect(&format!("udpout:{addr}"), AUTOPILOT)
        .await
        .unwrap();
    let sim_addr: SocketAddr = ([127, 0, 0, 1], sim.local_addr().unwrap().port()).into();
    for mode in 0..3 {
        sim.send(&heartbeat(mode)).await.unwrap();
    }
    for mode in 0..3u8 {
        let got = next_good(&daemon).await;
        assert_eq!(got.version, MavlinkVersion::V2);
        assert_eq!(got.header, header(AUTOPILOT, mode), "per-link sequence");
        assert_eq!(custom_mode(&got.message), Some(u32::from(mode)));
        assert_eq!(got.from, Some(sim_addr));
    }
    assert_eq!(daemon.peer(), Some(sim_addr));
    assert_eq!(daemon.autopilot_endpoint(), Some(sim_addr));

    daemon.send(&heartbeat(42)).await.unwrap();
    daemon.send(&heartbeat(43)).await.unwrap();
    let a = next_good(&sim).await;
    let b = next_good(&sim).await;
    assert_eq!(a.header, header(DAEMON, 0));
    assert_eq!(b.header, header(DAEMON, 1));
    assert_eq!(custom_mode(&b.message), Some(43));
    assert_eq!(daemon.stats().frames_in, 3);
    assert_eq!(daemon.stats().frames_out, 2);
}

#[tokio::test]
async fn mavlink1_frames_are_accepted() {
    let (daemon, addr) = udpin().await;
    let old_autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let v1 = frame::encode(MavlinkVersion::V1, header(AUTOPILOT, 7), &heartbeat(5)).unwrap();
    assert_eq!(v1[0], frame::MAGIC_V1);
    old_autopilot.send_to(&v1, addr).await.unwrap();
    let got = next_good(&daemon).await;
    assert_eq!(got.version, MavlinkVersion::V1);
    assert_eq!(got.header, header(AUTOPILOT, 7));
    assert_eq!(custom_mode(&got.message), Some(5));
    assert_eq!(got.frame, v1);
    // We answer in MAVLink 2 all the same.
    daemon.send(&heartbeat(1)).await.unwrap();
    let mut buf = [0u8; 300];
    let (n, _) = timeout(WAIT, old_autopilot.recv_from(&mut buf))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(buf[0], frame::MAGIC_V2);
    assert!(n > frame::V2_HEADER_LEN);
}

#[tokio::test]
async fn garbage_datagrams_do_not_stop_the_receiver() {
    let (daemon, addr) = udpin().await;
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let good = |mode| frame::encode(MavlinkVersion::V2, header(AUTOPILOT, 0), &heartbeat(mode));

    let mut bad_crc = good(1).unwrap();
    let last = bad_crc.len() - 1;
    bad_crc[last] ^= 0xFF;
    // A frame start announcing a 255-byte payload, cut off at the end of the
    // datagram: a stream reader would wait for 267 more bytes here.
    let cliffhanger = vec![0x55, frame::MAGIC_V2, 0xFF, 0, 0, 1, 1, 1, 0, 0];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut garbage: Vec<Vec<u8>> = vec![vec![], vec![0], bad_crc, cliffhanger];
    for _ in 0..200 {
        let len = rng.random_range(1..600);
        let mut bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        // Sprinkle magic bytes so the decoder has candidates to refuse.
        for _ in 0..len / 20 {
            let at = rng.random_range(0..len);
            bytes[at] = if rng.random() {
                frame::MAGIC_V1
            } else {
                frame::MAGIC_V2
            };
        }
        garbage.push(bytes);
    }
    // Valid frames with bytes flipped, the likeliest garbage on a real link.
    for i in 0..100 {
        let mut bytes = good(i).unwrap();
        let at = rng.random_range(1..bytes.len());
        bytes[at] ^= 1 << rng.random_range(0..8);
        garbage.push(bytes);
    }
    // A good frame inside a datagram of garbage, then one on its own.
    let mut mixed = vec![0xFD, 0x01, 0x02];
    mixed.extend(good(1000).unwrap());
    mixed.extend([0xFE, 0x09]);
    garbage.push(mixed);
    garbage.push(good(1001).unwrap());
    let send = async {
        for (i, datagram) in garbage.iter().enumerate() {
            sender.send_to(datagram, addr).await.unwrap();
            // Paced, so that the socket's receive buffer never overflows.
            if i % 20 == 19 {
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
        }
    };
    // Only the two good frames come out (the flipped ones fail their checksum,
    // bar a flip that still decodes to a valid heartbeat: none with this seed).
    let receive = async {
        let mut modes = Vec::new();
        while modes.len() < 2 {
            let got = next_good(&daemon).await;
            modes.push(custom_mode(&got.message).unwrap());
        }
        modes
    };
    let ((), modes) = tokio::join!(send, receive);
    assert_eq!(modes, [1000, 1001]);
    let stats = daemon.stats();
    assert!(stats.discarded_bytes > 10_000, "{stats:?}");
    assert_eq!(stats.frames_in, 2);
}

#[tokio::test]
async fn recv_is_cancel_safe_in_select() {
    let (daemon, addr) = udpin().await;
    let sim = Link::connect(&format!("udpout:{addr}"), AUTOPILOT)
        .await
        .unwrap();
    const N: u32 = 200;
    let sender = async {
        for mode in 0..N {
            sim.send(&heartbeat(mode)).await.unwrap();
            // Bursts with pauses, so that the timer fires both between
            // frames and while a datagram is queued.
            if mode % 20 == 19 {
                tokio::time::sleep(Duration::from_millis(3)).await;
            }
        }
    };
    let receiver = async {
        let mut got = Vec::new();
        let mut ticks = 0u32;
        let deadline = tokio::time::Instant::now() + WAIT;
        while got.len() < N as usize && tokio::time::Instant::now() < deadline {
            tokio::select! {
                r = daemon.recv() => got.push(custom_mode(&r.unwrap().1).unwrap()),
                // A timer that fires between frames cancels the pending recv.
                _ = tokio::time::sleep(Duration::from_micros(500)) => ticks += 1,
            }
        }
        (got, ticks)
    };
    let ((), (got, ticks)) = tokio::join!(sender, receiver);
    assert_eq!(got, (0..N).collect::<Vec<_>>(), "lost or reordered frames");
    assert!(ticks > 0, "the timer never cancelled a recv");
}

type Inbox = tokio::sync::mpsc::UnboundedReceiver<Result<Received, String>>;

/// Receives on `link` in a task, forwarding everything; abort the task to let
/// go of the link.
fn pump(link: Arc<Link>) -> (Inbox, tokio::task::JoinHandle<()>) {
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let task = tokio::spawn(async move {
        loop {
            let r = link.recv_frame().await.map_err(|e| e.to_string());
            if tx.send(r).is_err() {
                return;
            }
        }
    });
    (rx, task)
}

async fn next_message(rx: &mut Inbox) -> Received {
    loop {
        match timeout(WAIT, rx.recv()).await.expect("nothing within 5 s") {
            Some(Ok(r)) => return r,
            Some(Err(_)) => continue,
            None => panic!("receiver task ended"),
        }
    }
}

async fn eventually(what: &str, cond: impl Fn() -> bool) {
    let deadline = tokio::time::Instant::now() + WAIT;
    while !cond() {
        assert!(tokio::time::Instant::now() < deadline, "timed out: {what}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test]
async fn tcp_client_reconnects_when_the_server_comes_back() {
    let server = Arc::new(
        Link::open("tcpin:127.0.0.1:0", options(AUTOPILOT))
            .await
            .unwrap(),
    );
    let port = server.local_addr().unwrap().port();
    let (mut server_rx, server_task) = pump(Arc::clone(&server));

    let client = Arc::new(
        Link::open(&format!("tcpout:127.0.0.1:{port}"), options(DAEMON))
            .await
            .unwrap(),
    );
    assert!(!client.is_connected());
    let (mut client_rx, _client_task) = pump(Arc::clone(&client));
    eventually("client connects", || client.is_connected()).await;

    client.send(&heartbeat(1)).await.unwrap();
    assert_eq!(
        custom_mode(&next_message(&mut server_rx).await.message),
        Some(1)
    );
    server.send(&heartbeat(2)).await.unwrap();
    assert_eq!(
        custom_mode(&next_message(&mut client_rx).await.message),
        Some(2)
    );

    // The server goes away: its listener and its connection close.
    server_task.abort();
    let _ = server_task.await;
    let weak = Arc::downgrade(&server);
    drop(server);
    assert_eq!(weak.strong_count(), 0);
    eventually("client sees the drop", || client.stats().drops == 1).await;
    assert!(matches!(
        client.send(&heartbeat(3)).await,
        Err(LinkError::Closed)
    ));
    // A few reconnection attempts fail against the closed port (real TCP:
    // the wait is on the attempts the kernel refuses, not a fixed time).
    let failed = client.stats().connect_failures;
    eventually("reconnection attempts fail", || {
        client.stats().connect_failures >= failed + 3
    })
    .await;
    assert!(!client.is_connected());

    // The server comes back on the same port.
    let server = Arc::new(
        Link::open(&format!("tcpin:127.0.0.1:{port}"), options(AUTOPILOT))
            .await
            .unwrap(),
    );
    let (mut server_rx, _server_task) = pump(Arc::clone(&server));
    eventually("client reconnects", || client.is_connected()).await;
    assert_eq!(client.stats().connects, 2);

    client.send(&heartbeat(4)).await.unwrap();
    let got = next_message(&mut server_rx).await;
    assert_eq!(custom_mode(&got.message), Some(4));
    server.send(&heartbeat(5)).await.unwrap();
    assert_eq!(
        custom_mode(&next_message(&mut client_rx).await.message),
        Some(5)
    );
}

#[tokio::test]
async fn reconnection_progresses_while_a_fast_timer_cancels_recv() {
    // Nothing listens on this port yet.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let client = Arc::new(
        Link::open(&format!("tcpout:127.0.0.1:{port}"), options(DAEMON))
            .await
            .unwrap(),
    );
    let spinning = {
        let client = Arc::clone(&client);
        tokio::spawn(async move {
            let mut timer_fired = 0u64;
            loop {
                // A control loop: its 5 ms tick cancels recv far more often
                // than the backoff (up to 200 ms) lets an attempt start.
                tokio::select! {
                    r = client.recv() => if let Ok((_, msg)) = r { return (msg, timer_fired) },
                    _ = tokio::time::sleep(Duration::from_millis(5)) => timer_fired += 1,
                }
            }
        })
    };
    // Attempts fail until the backoff is at its longest (20, 40, 80, 160,
    // then 200 ms from the fifth failure) and one attempt has waited it out:
    // real TCP, so the failures are counted, not timed.
    eventually("the backoff reaches its longest", || {
        client.stats().connect_failures >= 6
    })
    .await;
    assert!(!client.is_connected());
    let server = Arc::new(
        Link::open(&format!("tcpin:127.0.0.1:{port}"), options(AUTOPILOT))
            .await
            .unwrap(),
    );
    let (_rx, _task) = pump(Arc::clone(&server));
    eventually("client connects", || client.is_connected()).await;
    eventually("server accepts", || server.is_connected()).await;
    server.send(&heartbeat(8)).await.unwrap();
    let (msg, timer_fired) = timeout(WAIT, spinning).await.unwrap().unwrap();
    assert_eq!(custom_mode(&msg), Some(8));
    assert!(timer_fired > 50, "the timer fired only {timer_fired} times");
}

#[tokio::test]
async fn tcp_server_serves_the_next_client_after_one_leaves() {
    let server = Arc::new(
        Link::open("tcpin:127.0.0.1:0", options(AUTOPILOT))
            .await
            .unwrap(),
    );
    let addr = server.local_addr().unwrap();
    let (mut server_rx, _task) = pump(Arc::clone(&server));

    for round in 0..3u32 {
        let client = Link::connect(&format!("tcpout:{addr}"), DAEMON)
            .await
            .unwrap();
        client.send(&heartbeat(round)).await.unwrap();
        assert_eq!(
            custom_mode(&next_message(&mut server_rx).await.message),
            Some(round)
        );
        drop(client);
        eventually("server sees the client leave", || {
            server.stats().drops == u64::from(round) + 1
        })
        .await;
    }
    assert_eq!(server.stats().connects, 3);
}

#[tokio::test]
async fn a_closed_link_without_reconnection_stays_closed() {
    let server = Arc::new(
        Link::open("tcpin:127.0.0.1:0", options(AUTOPILOT))
            .await
            .unwrap(),
    );
    let addr = server.local_addr().unwrap();
    let accept = {
        let server = Arc::clone(&server);
        tokio::spawn(async move { server.recv().await.map(|_| ()) })
    };
    let no_retry = LinkOptions {
        reconnect: None,
        ..LinkOptions::new(DAEMON)
    };
    let client = Link::connect_with(&format!("tcpout:{addr}"), no_retry)
        .await
        .unwrap();
    client.send(&heartbeat(1)).await.unwrap();
    timeout(WAIT, accept).await.unwrap().unwrap().unwrap();
    server.disconnect();
    assert!(matches!(next(&client).await, Err(LinkError::Closed)));
    assert!(matches!(next(&client).await, Err(LinkError::Closed)));
    assert!(!client.is_connected());

    // Opened without connecting and without reconnection, the first recv
    // tries once and says why it failed.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let no_retry = LinkOptions {
        reconnect: None,
        ..LinkOptions::new(DAEMON)
    };
    let lazy = Link::open(&format!("tcpout:127.0.0.1:{port}"), no_retry)
        .await
        .unwrap();
    assert!(matches!(next(&lazy).await, Err(LinkError::Connect { .. })));
}

#[tokio::test]
async fn connect_errors_name_the_url() {
    // A port that was free a moment ago: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("tcpout:127.0.0.1:{port}");
    let err = Link::connect(&url, DAEMON).await.unwrap_err();
    assert!(matches!(err, LinkError::Connect { .. }), "{err}");
    assert!(err.to_string().contains(&url));
    // The same port bound twice for udpin.
    let (_first, addr) = udpin().await;
    let err = Link::connect(&format!("udpin:{addr}"), DAEMON)
        .await
        .unwrap_err();
    assert!(matches!(err, LinkError::Connect { .. }), "{err}");
    // Serial strings are accepted (opened lazily); a missing device is a
    // connect error when opened now.
    let err = Link::connect("serial:/dev/intentcas-no-such-port:57600", DAEMON)
        .await
        .unwrap_err();
    assert!(matches!(err, LinkError::Connect { .. }), "{err}");
}

fn signing(key: u8, require: bool) -> Option<Signing> {
    Some(Signing {
        key: [key; 32],
        link_id: 0,
        require,
    })
}

async fn sender(addr: SocketAddr, identity: Identity, signing: Option<Signing>) -> Link {
    let options = LinkOptions {
        signing,
        ..LinkOptions::new(identity)
    };
    Link::connect_with(&format!("udpout:{addr}"), options)
        .await
        .unwrap()
}

// Deprecated in favour of COMMAND_LONG / MAV_CMD_DO_SET_MODE, but ArduPilot
// still obeys it, so it is the injection to refuse.
#[allow(deprecated)]
fn set_mode() -> MavMessage {
    MavMessage::SET_MODE(intentcas::link::dialect::SET_MODE_DATA {
        custom_mode: 4,
        target_system: 1,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    })
}

fn rejected(r: Result<Received, LinkError>) -> Rejection {
    match r {
        Err(LinkError::Rejected { reason, .. }) => reason,
        Err(e) => panic!("expected a rejection, got error {e}"),
        Ok(r) => panic!("expected a rejection, got {:?}", r.message),
    }
}

#[tokio::test]
async fn signed_frames_pass_and_unsigned_or_forged_ones_are_refused() {
    let options = LinkOptions {
        signing: signing(0x5A, true),
        ..daemon_options()
    };
    let daemon = Link::connect_with("udpin:127.0.0.1:0", options)
        .await
        .unwrap();
    let addr = daemon.local_addr().unwrap();
    let autopilot = sender(addr, AUTOPILOT, signing(0x5A, false)).await;
    let intruder = sender(addr, Identity::default(), None).await;
    let forger = sender(addr, AUTOPILOT, signing(0x77, false)).await;

    autopilot.send(&heartbeat(1)).await.unwrap();
    let got = next(&daemon).await.unwrap();
    assert!(got.signed);
    assert_eq!(got.frame[2] & frame::IFLAG_SIGNED, frame::IFLAG_SIGNED);
    assert_eq!(custom_mode(&got.message), Some(1));
    let recorded = got.frame.clone();

    // An unsigned SET_MODE injection, a forged own-position source, a replay.
    intruder.send(&set_mode()).await.unwrap();
    assert_eq!(rejected(next(&daemon).await), Rejection::Unsigned);
    forger.send(&heartbeat(2)).await.unwrap();
    assert_eq!(rejected(next(&daemon).await), Rejection::BadSignature);
    intruder.send_frame_bytes(&recorded).await.unwrap();
    assert_eq!(rejected(next(&daemon).await), Rejection::BadSignature);
    let v1 = frame::encode(MavlinkVersion::V1, header(AUTOPILOT, 0), &set_mode()).unwrap();
    intruder.send_frame_bytes(&v1).await.unwrap();
    assert_eq!(rejected(next(&daemon).await), Rejection::Unsigned);

    // The refused senders did not take the daemon's replies over.
    let autopilot_port = autopilot.local_addr().unwrap().port();
    assert_eq!(daemon.peer().map(|p| p.port()), Some(autopilot_port));
    autopilot.send(&heartbeat(3)).await.unwrap();
    assert_eq!(custom_mode(&next(&daemon).await.unwrap().message), Some(3));
    let stats = daemon.stats();
    assert_eq!(stats.rejected_unsigned, 2);
    assert_eq!(stats.rejected_bad_signature, 2);
    // The signature is checked first: a forgery under the autopilot's ids
    // from elsewhere counts as badly signed, not as a wrong endpoint.
    assert_eq!(stats.rejected_wrong_endpoint, 0);
    assert_eq!(stats.frames_in, 2);

    // What the daemon sends is signed, and verifies under the shared key.
    daemon.send(&heartbeat(9)).await.unwrap();
    let reply = next(&autopilot).await.unwrap();
    assert!(reply.signed);
    assert_eq!(custom_mode(&reply.message), Some(9));
}

#[tokio::test]
async fn with_a_key_but_not_required_unsigned_passes_and_forged_does_not() {
    let options = LinkOptions {
        signing: signing(0x11, false),
        ..daemon_options()
    };
    let daemon = Link::connect_with("udpin:127.0.0.1:0", options)
        .await
        .unwrap();
    let addr = daemon.local_addr().unwrap();
    let plain = sender(addr, AUTOPILOT, None).await;
    let forger = sender(addr, AUTOPILOT, signing(0x22, false)).await;
    plain.send(&heartbeat(1)).await.unwrap();
    assert!(!next(&daemon).await.unwrap().signed);
    forger.send(&heartbeat(2)).await.unwrap();
    assert_eq!(rejected(next(&daemon).await), Rejection::BadSignature);
    // Without a key, signed frames are taken as they come (nothing to check with).
    let (open, open_addr) = udpin().await;
    let signed = sender(open_addr, AUTOPILOT, signing(0x22, false)).await;
    signed.send(&heartbeat(3)).await.unwrap();
    let got = next(&open).await.unwrap();
    assert!(got.signed);
    assert_eq!(custom_mode(&got.message), Some(3));
}

#[tokio::test]
async fn signed_frames_also_pass_over_tcp() {
    let key = signing(0x42, true);
    let server_options = LinkOptions {
        signing: key.clone(),
        ..options(AUTOPILOT)
    };
    let server = Arc::new(
        Link::open("tcpin:127.0.0.1:0", server_options)
            .await
            .unwrap(),
    );
    let addr = server.local_addr().unwrap();
    let (mut server_rx, _task) = pump(Arc::clone(&server));
    let client = Link::connect_with(
        &format!("tcpout:{addr}"),
        LinkOptions {
            signing: key,
            ..LinkOptions::new(DAEMON)
        },
    )
    .await
    .unwrap();
    client.send(&heartbeat(1)).await.unwrap();
    let got = next_message(&mut server_rx).await;
    assert!(got.signed);
    assert_eq!(custom_mode(&got.message), Some(1));
}

#[tokio::test]
async fn the_tap_records_both_directions_in_a_readable_tlog() {
    let (daemon, addr) = udpin().await;
    let sim = Link::connect(&format!("udpout:{addr}"), AUTOPILOT)
        .await
        .unwrap();
    let dir = std::env::temp_dir().join(format!("intentcas-tap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tap.tlog");
    let file = Arc::new(Mutex::new(TlogWriter::create(&path).unwrap()));
    let mut clock = 1_700_000_000_000_000u64;
    let ticks = Arc::new(Mutex::new(0u64));
    {
        let ticks = Arc::clone(&ticks);
        daemon.attach_tlog_with_clock(Arc::clone(&file), move || {
            let mut t = ticks.lock().unwrap();
            *t += 1;
            1_700_000_000_000_000 + *t * 1000
        });
    }
    sim.send(&heartbeat(1)).await.unwrap();
    next_good(&daemon).await;
    daemon.send(&heartbeat(2)).await.unwrap();
    sim.send(&heartbeat(3)).await.unwrap();
    next_good(&daemon).await;
    let detached = daemon.detach_tlog().unwrap();
    detached.lock().unwrap().flush().unwrap();

    let (entries, stats) = TlogReader::open(&path).unwrap().read_all();
    assert_eq!(stats.frames_read, 3, "{stats:?}");
    let modes: Vec<_> = entries.iter().map(|e| custom_mode(&e.message)).collect();
    assert_eq!(modes, [Some(1), Some(2), Some(3)]);
    let senders: Vec<_> = entries.iter().map(|e| e.header.component_id).collect();
    assert_eq!(senders, [1, 191, 1]);
    for entry in &entries {
        clock += 1000;
        assert_eq!(entry.timestamp_us, clock);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test]
async fn a_file_link_reads_frames_and_then_closes() {
    let dir = std::env::temp_dir().join(format!("intentcas-file-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("in.tlog");
    let mut writer = TlogWriter::create(&path).unwrap();
    for mode in 0..5u8 {
        let version = if mode % 2 == 0 {
            MavlinkVersion::V1
        } else {
            MavlinkVersion::V2
        };
        writer
            .write_message(
                1_700_000_000_000_000,
                version,
                header(AUTOPILOT, mode),
                &heartbeat(u32::from(mode)),
            )
            .unwrap();
    }
    writer.flush().unwrap();
    drop(writer);
    let link = Link::open(
        &format!("file:{}", path.display()),
        LinkOptions::new(DAEMON),
    )
    .await
    .unwrap();
    assert!(link.is_connected());
    assert!(matches!(
        link.send(&heartbeat(0)).await,
        Err(LinkError::NoPeer)
    ));
    let mut modes = Vec::new();
    let mut versions = Vec::new();
    for _ in 0..5 {
        let got = next_good(&link).await;
        modes.push(custom_mode(&got.message).unwrap());
        versions.push(got.version);
    }
    assert_eq!(modes, [0, 1, 2, 3, 4]);
    assert_eq!(versions[0], MavlinkVersion::V1);
    assert_eq!(versions[1], MavlinkVersion::V2);
    // The end of the file closes the link for good: a file is not reopened.
    assert!(matches!(next(&link).await, Err(LinkError::Closed)));
    assert!(matches!(next(&link).await, Err(LinkError::Closed)));
    std::fs::remove_dir_all(&dir).ok();
}

/// Why `udpin` is not the crate's own: this pins down what `mavlink` 0.21.0's
/// async UDP server does, so that a crate upgrade that changes it shows up
/// here (and `src/link` can then drop its own UDP transport).
#[tokio::test]
async fn the_crates_own_udpin_stalls_on_a_cut_off_frame_and_replies_to_anyone() {
    use mavlink::{AsyncConnectable, AsyncMavConnection, UdpConfig, UdpMode};
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = socket.local_addr().unwrap();
    let crate_udpin = UdpConfig::from_socket(socket, UdpMode::Udpin)
        .unwrap()
        .connect_async::<MavMessage>()
        .await
        .unwrap();
    let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let stranger = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let good = frame::encode(MavlinkVersion::V2, header(AUTOPILOT, 0), &heartbeat(1)).unwrap();

    // Before anyone spoke, a send goes nowhere and reports 0 bytes, not an error.
    let sent = crate_udpin
        .send(&header(DAEMON, 0), &heartbeat(0))
        .await
        .unwrap();
    assert_eq!(sent, 0);

    autopilot.send_to(&good, addr).await.unwrap();
    let (h, _) = timeout(WAIT, crate_udpin.recv()).await.unwrap().unwrap();
    assert_eq!(h.component_id, AUTOPILOT.component_id);

    // A stranger's garbage datagram ending in a frame start with a 255-byte
    // payload, then a good frame from the autopilot: the crate waits for the
    // cut-off frame to fill up and does not deliver the good one.
    let cliffhanger = [0x00, frame::MAGIC_V2, 0xFF, 0, 0];
    stranger.send_to(&cliffhanger, addr).await.unwrap();
    autopilot.send_to(&good, addr).await.unwrap();
    let stalled = timeout(Duration::from_millis(300), crate_udpin.recv()).await;
    assert!(stalled.is_err(), "the crate delivered the frame after all");

    // One more byte of garbage from the stranger, read while still waiting,
    // moves the crate's replies to the stranger.
    stranger.send_to(&[0x42], addr).await.unwrap();
    let still = timeout(Duration::from_millis(300), crate_udpin.recv()).await;
    assert!(still.is_err(), "the crate delivered the frame after all");
    crate_udpin
        .send(&header(DAEMON, 1), &heartbeat(2))
        .await
        .unwrap();
    let mut buf = [0u8; 300];
    let (n, _) = timeout(WAIT, stranger.recv_from(&mut buf))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(buf[0], frame::MAGIC_V2);
    assert!(n > 0);

    // Our link, given the same sequence, delivers at once and keeps replying
    // to the autopilot.
    let (ours, ours_addr) = udpin().await;
    autopilot.send_to(&good, ours_addr).await.unwrap();
    next_good(&ours).await;
    stranger.send_to(&cliffhanger, ours_addr).await.unwrap();
    autopilot.send_to(&good, ours_addr).await.unwrap();
    let got = timeout(Duration::from_millis(300), ours.recv()).await;
    assert!(got.is_ok(), "our link stalled");
    assert_eq!(
        ours.peer().map(|p| p.port()),
        Some(autopilot.local_addr().unwrap().port())
    );
}
