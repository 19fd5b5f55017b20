//! [`Link`]: opening, sending, receiving, signing, reconnecting, tapping.
//!
//! A link owns at most one live connection at a time, held in a slot that a
//! drop empties and a reconnection fills. Receiving never holds our own state
//! across an await point (UDP keeps a queue of frames parsed from the last
//! datagram under an async lock; the crate's stream readers keep partial
//! frames in their own buffers), which is what makes [`Link::recv`]
//! cancel-safe.
//!
//! Who may speak for the autopilot on UDP, and where our frames go, is
//! [`AutopilotPeer`]'s business: see the [module documentation](crate::link).

use std::collections::VecDeque;
use std::future::Future;
use std::io;
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicU8, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use mavlink::{
    AsyncConnectable, AsyncConnection, AsyncMavConnection, ConnectionAddress, MAVLinkMessageRaw,
    MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, TcpConfig,
    error::{MessageReadError, MessageWriteError},
};
use tokio::net::UdpSocket;
use tracing::{debug, info, warn};

use super::frame::{self, FrameLayout, Scan};
use super::memory::MemorySocket;
use super::signing::{Signer, SigningClock, SystemSigningClock, TimestampStore, Verdict};
use super::{
    Backoff, DEFAULT_SIGNING_LINK_ID, Identity, LinkError, MavHeader, MavMessage, MavlinkVersion,
    Rejection, Signing,
};
use crate::config::{
    Config, ConfigError, DEFAULT_AUTOPILOT_COMPONENT_ID, DEFAULT_AUTOPILOT_SYSTEM_ID,
};
use crate::tlog::{TlogWriter, unix_time_us};

/// A tlog shared between a link and whoever flushes or closes it.
pub type SharedTlog = Arc<Mutex<TlogWriter>>;

/// The autopilot a UDP link serves: the one endpoint allowed to use its
/// ids, and where our frames go.
///
/// On `udpin` the endpoint is the configured one, or else the sender of the
/// first HEARTBEAT carrying these ids (after the signing check), until
/// [`Link::forget_autopilot_endpoint`]; on `udpout` and `udpbcast` it is
/// the destination. Frames claiming these ids from anywhere else are
/// refused ([`Rejection::WrongEndpoint`]). TCP, serial and file links have
/// one endpoint, so there is nothing to pin.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AutopilotPeer {
    /// The autopilot's system id.
    pub system_id: u8,
    /// The autopilot's component id.
    pub component_id: u8,
    /// Its endpoint, fixed (`udpin` only; `link.autopilot_endpoint`); `None`:
    /// learned from its first heartbeat.
    pub endpoint: Option<SocketAddr>,
}

impl Default for AutopilotPeer {
    fn default() -> Self {
        Self {
            system_id: DEFAULT_AUTOPILOT_SYSTEM_ID,
            component_id: DEFAULT_AUTOPILOT_COMPONENT_ID,
            endpoint: None,
        }
    }
}

impl AutopilotPeer {
    fn is_claimed_by(&self, header: &MavHeader) -> bool {
        header.system_id == u32::from(self.system_id) && header.component_id == self.component_id
    }
}

/// How a link is set up beyond its connection string.
#[derive(Clone)]
pub struct LinkOptions {
    /// Sender ids of everything we send.
    pub identity: Identity,
    /// MAVLink 2 signing; `None` sends unsigned and accepts everything.
    pub signing: Option<Signing>,
    /// Reopen dropped TCP and serial connections; `None`: a drop is final.
    pub reconnect: Option<Backoff>,
    /// The autopilot whose endpoint a UDP link pins. `None` (for tools and
    /// simulators that answer whoever talks to them, e.g. log replay):
    /// `udpin` replies to the sender of the last accepted frame and trusts
    /// any sender with any ids.
    pub autopilot: Option<AutopilotPeer>,
    /// Further UDP destinations of everything we send (UDP links only), e.g.
    /// a ground station. They get our frames even before the autopilot's
    /// endpoint is known.
    pub outputs: Vec<SocketAddr>,
    /// Where the outgoing signing timestamp is kept across restarts (see
    /// [`crate::link::signing`]); `None`: from the clock alone.
    pub signing_timestamp_file: Option<PathBuf>,
    /// The wall clock the signing timestamps follow.
    pub signing_clock: Arc<dyn SigningClock>,
}

impl std::fmt::Debug for LinkOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinkOptions")
            .field("identity", &self.identity)
            .field("signing", &self.signing)
            .field("reconnect", &self.reconnect)
            .field("autopilot", &self.autopilot)
            .field("outputs", &self.outputs)
            .field("signing_timestamp_file", &self.signing_timestamp_file)
            .finish_non_exhaustive()
    }
}

impl LinkOptions {
    /// Options for `identity`, unsigned, reconnecting with the default
    /// backoff, with no autopilot to pin (see [`LinkOptions::autopilot`]).
    pub fn new(identity: Identity) -> Self {
        Self {
            identity,
            signing: None,
            reconnect: Some(Backoff::default()),
            autopilot: None,
            outputs: Vec::new(),
            signing_timestamp_file: None,
            signing_clock: Arc::new(SystemSigningClock),
        }
    }

    /// The daemon's options from its configuration: our ids, the autopilot
    /// (`link.autopilot_system_id`, `link.autopilot_component_id`,
    /// `link.autopilot_endpoint`), `link.outputs`, signing (key from
    /// `link.signing_key` or `link.signing_key_file`, link id
    /// [`DEFAULT_SIGNING_LINK_ID`]) with its timestamp in
    /// `link.signing_timestamp_file` or the state directory, reconnection
    /// with the default backoff.
    pub fn from_config(config: &Config) -> Result<Self, ConfigError> {
        let link = &config.link;
        let mut options = Self::new(Identity {
            system_id: link.system_id,
            component_id: link.component_id,
        });
        options.autopilot = Some(AutopilotPeer {
            system_id: link.autopilot_system_id,
            component_id: link.autopilot_component_id,
            endpoint: link.autopilot_endpoint()?,
        });
        options.outputs = link.outputs()?;
        options.signing = link.signing_key_bytes()?.map(|key| Signing {
            key,
            link_id: DEFAULT_SIGNING_LINK_ID,
            require: link.require_signing,
        });
        if options.signing.is_some() {
            let state_dir = config.daemon.state_dir();
            options.signing_timestamp_file = link.signing_timestamp_file(state_dir.as_deref());
            if options.signing_timestamp_file.is_none() {
                warn!(
                    "link: no state directory and no link.signing_timestamp_file: the signing \
                     timestamp is not kept across restarts"
                );
            }
        }
        Ok(options)
    }

    /// `self` serving `autopilot`.
    pub fn with_autopilot(mut self, autopilot: AutopilotPeer) -> Self {
        self.autopilot = Some(autopilot);
        self
    }
}

impl Default for LinkOptions {
    fn default() -> Self {
        Self::new(Identity::default())
    }
}

/// One message received, with the frame it came in.
#[derive(Debug, Clone)]
pub struct Received {
    /// Sender and sequence number.
    pub header: MavHeader,
    /// The decoded message.
    pub message: MavMessage,
    /// Wire version of the frame.
    pub version: MavlinkVersion,
    /// The frame carried a MAVLink 2 signature (verified when the link has a key).
    pub signed: bool,
    /// The raw frame, magic byte to signature.
    pub frame: Vec<u8>,
    /// Source address (UDP only).
    pub from: Option<SocketAddr>,
}

/// Counters of a link since it was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkStats {
    /// Frames accepted and decoded.
    pub frames_in: u64,
    /// Frames sent.
    pub frames_out: u64,
    /// Frames with a valid checksum that could not be decoded.
    pub parse_errors: u64,
    /// Frames refused because signing is required and they were unsigned.
    pub rejected_unsigned: u64,
    /// Frames refused for a bad, replayed or stale signature.
    pub rejected_bad_signature: u64,
    /// Frames refused for claiming the autopilot's ids from an endpoint
    /// other than the autopilot's (or, on `udpin`, before its first heartbeat).
    pub rejected_wrong_endpoint: u64,
    /// Sends to an extra output that failed.
    pub output_errors: u64,
    /// Bytes in UDP datagrams that held no valid frame (garbage, unknown ids,
    /// bad checksums, frames cut short).
    pub discarded_bytes: u64,
    /// Times the connection dropped.
    pub drops: u64,
    /// Connections opened (TCP clients accepted, TCP, serial and file
    /// connections opened or reopened), the first one included; 0 for UDP.
    pub connects: u64,
    /// Reconnection attempts that failed (a `tcpout` peer not listening, a
    /// serial port or file not there), each retried after the backoff.
    pub connect_failures: u64,
    /// Frames that could not be written to the attached tlog.
    pub tlog_errors: u64,
}

#[derive(Default)]
struct Counters {
    frames_in: AtomicU64,
    frames_out: AtomicU64,
    parse_errors: AtomicU64,
    rejected_unsigned: AtomicU64,
    rejected_bad_signature: AtomicU64,
    rejected_wrong_endpoint: AtomicU64,
    output_errors: AtomicU64,
    discarded_bytes: AtomicU64,
    drops: AtomicU64,
    connects: AtomicU64,
    connect_failures: AtomicU64,
    tlog_errors: AtomicU64,
}

fn bump(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

/// Where a link connects to, kept so that it can connect again.
enum Endpoint {
    Udp(UdpEndpoint),
    /// A listener we bound, so that the port is known (port 0 works) and
    /// stays ours across clients.
    TcpIn(std::net::TcpListener),
    /// Anything else the crate opens by itself: `tcpout`, `serial`, `file`.
    Crate(Arc<ConnectionAddress>, Kind),
}

/// A connection attempt that owns what it needs, so that it can outlive the
/// `recv` call that started it.
type ConnectAttempt = Pin<Box<dyn Future<Output = io::Result<AsyncConnection<MavMessage>>> + Send>>;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Kind {
    Tcp,
    Serial,
    File,
}

struct UdpEndpoint {
    socket: Datagrams,
    /// Fixed destination (`udpout`, `udpbcast`); `None` for `udpin`.
    destination: Option<SocketAddr>,
}

/// A live connection.
enum Conn {
    Udp(UdpConn),
    Crate(AsyncConnection<MavMessage>),
}

/// A datagram socket: a real UDP one, or one end of an in-process channel
/// ([`super::memory`]), which behaves as UDP to everything above it.
#[derive(Clone)]
enum Datagrams {
    Udp(Arc<UdpSocket>),
    Memory(Arc<MemorySocket>),
}

impl Datagrams {
    async fn send_to(&self, bytes: &[u8], to: SocketAddr) -> io::Result<usize> {
        match self {
            Datagrams::Udp(s) => s.send_to(bytes, to).await,
            Datagrams::Memory(s) => s.send_to(bytes, to),
        }
    }

    async fn recv_from(&self, buf: &mut [u8]) -> io::Result<(usize, SocketAddr)> {
        match self {
            Datagrams::Udp(s) => s.recv_from(buf).await,
            Datagrams::Memory(s) => s.recv_from(buf).await,
        }
    }

    fn local_addr(&self) -> io::Result<SocketAddr> {
        match self {
            Datagrams::Udp(s) => s.local_addr(),
            Datagrams::Memory(s) => Ok(s.local_addr()),
        }
    }
}

struct UdpConn {
    socket: Datagrams,
    /// Where our frames go, and with an autopilot the one endpoint that may
    /// use its ids.
    peer: Mutex<Option<SocketAddr>>,
    rule: PeerRule,
    rx: tokio::sync::Mutex<UdpRx>,
}

/// How a UDP link's peer is set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PeerRule {
    /// `udpout`/`udpbcast` destination, or a configured autopilot endpoint.
    Fixed,
    /// `udpin` with an autopilot: the sender of its first heartbeat.
    AutopilotHeartbeat,
    /// `udpin` without an autopilot: the sender of the last accepted frame.
    LastSender,
}

struct UdpRx {
    buf: Vec<u8>,
    /// Frames from the last datagram not handed out yet.
    pending: VecDeque<(Vec<u8>, FrameLayout, SocketAddr)>,
}

/// HEARTBEAT's message id.
const HEARTBEAT_ID: u32 = 0;

/// The largest UDP payload there is; a datagram is read whole or not at all.
const MAX_DATAGRAM: usize = 65_536;

/// A raw frame on its way in, before signing policy and decoding.
struct Incoming {
    bytes: Vec<u8>,
    layout: FrameLayout,
    from: Option<SocketAddr>,
}

/// A MAVLink connection: see the [module documentation](crate::link).
pub struct Link {
    url: String,
    endpoint: Endpoint,
    identity: Identity,
    signer: Option<Signer>,
    autopilot: Option<AutopilotPeer>,
    outputs: Vec<SocketAddr>,
    reconnect: Option<Backoff>,
    slot: Mutex<Option<Arc<Conn>>>,
    /// The reconnection attempt in progress, if any; its lock makes
    /// concurrent receivers reconnect once.
    reopening: tokio::sync::Mutex<Option<ConnectAttempt>>,
    failures: AtomicU32,
    /// Held while a frame is numbered and written, so that sequence numbers
    /// go out in order.
    send_order: tokio::sync::Mutex<()>,
    sequence: AtomicU8,
    counters: Counters,
    tap: Mutex<Option<Tap>>,
}

type Clock = Arc<dyn Fn() -> u64 + Send + Sync>;

struct Tap {
    tlog: SharedTlog,
    clock: Clock,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("url", &self.url)
            .field("identity", &self.identity)
            .field("signing", &self.signer.is_some())
            .field("connected", &self.is_connected())
            .finish()
    }
}

/// Locks a std mutex, taking the data even if a panicking thread poisoned it:
/// every value kept under these locks is valid at any point.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn is_closed(e: &io::Error) -> bool {
    use io::ErrorKind::*;
    matches!(
        e.kind(),
        UnexpectedEof | ConnectionReset | ConnectionAborted | BrokenPipe | NotConnected
    )
}

impl Link {
    /// Opens `url` as `identity` with the default options (unsigned,
    /// reconnecting), and connects now.
    ///
    /// `tcpin:` waits here for the first client; use [`Link::open`] to bind
    /// without waiting.
    pub async fn connect(url: &str, identity: Identity) -> Result<Link, LinkError> {
        Self::connect_with(url, LinkOptions::new(identity)).await
    }

    /// Opens `url` with `options` and connects now; a failure is an error.
    pub async fn connect_with(url: &str, options: LinkOptions) -> Result<Link, LinkError> {
        let link = Self::open(url, options).await?;
        if !link.is_connected() {
            let conn = link.endpoint_connect().await?;
            bump(&link.counters.connects);
            *lock(&link.slot) = Some(conn);
        }
        Ok(link)
    }

    /// Opens `url` with `options` without waiting for a peer.
    ///
    /// UDP sockets and `tcpin` listeners are bound and files opened here, so
    /// a bad address, a port in use or a missing file is an error now; TCP
    /// clients and serial ports are opened by the first [`Link::recv`], which
    /// retries with the backoff (a daemon may start before its autopilot; with
    /// [`LinkOptions::reconnect`] `None` it tries once).
    pub async fn open(url: &str, options: LinkOptions) -> Result<Link, LinkError> {
        let endpoint = Endpoint::parse(url).await?;
        let link = Self::on_endpoint(url, endpoint, options)?;
        if let Endpoint::Crate(_, Kind::File) = link.endpoint {
            // A file is opened once: it is not reopened after its end.
            let conn = link.endpoint_connect().await?;
            bump(&link.counters.connects);
            *lock(&link.slot) = Some(conn);
        }
        Ok(link)
    }

    /// Two links joined by an in-process datagram channel, as if `a` sent
    /// with `udpout` to `b` and back (each end's peer is fixed to the other):
    /// real frames, encoded, signed and decoded as on UDP, without a socket.
    /// `simulate` and `evaluate` fly the simulator and the daemon on one.
    pub fn memory_pair(a: LinkOptions, b: LinkOptions) -> Result<(Link, Link), LinkError> {
        let (sa, sb) = MemorySocket::pair();
        let end = |socket: MemorySocket, options: LinkOptions| {
            let url = format!("memory:{}", socket.local_addr().port());
            let destination = Some(socket.remote_addr());
            let endpoint = Endpoint::Udp(UdpEndpoint {
                socket: Datagrams::Memory(Arc::new(socket)),
                destination,
            });
            Self::on_endpoint(&url, endpoint, options)
        };
        Ok((end(sa, a)?, end(sb, b)?))
    }

    /// The link on an endpoint already made; a UDP-like one is connected.
    fn on_endpoint(url: &str, endpoint: Endpoint, options: LinkOptions) -> Result<Link, LinkError> {
        if !options.outputs.is_empty() && !matches!(endpoint, Endpoint::Udp(_)) {
            return Err(LinkError::Url {
                url: url.to_owned(),
                reason: "extra outputs need a UDP link".into(),
            });
        }
        let signer = match &options.signing {
            Some(signing) => Some(
                Signer::open(
                    signing,
                    Arc::clone(&options.signing_clock),
                    options
                        .signing_timestamp_file
                        .clone()
                        .map(TimestampStore::new),
                )
                .map_err(|e| LinkError::SigningTimestamp {
                    path: e.path,
                    source: e.source,
                })?,
            ),
            None => None,
        };
        let link = Link {
            url: url.to_owned(),
            endpoint,
            identity: options.identity,
            signer,
            autopilot: options.autopilot,
            outputs: options.outputs,
            reconnect: options.reconnect,
            slot: Mutex::new(None),
            reopening: tokio::sync::Mutex::new(None),
            failures: AtomicU32::new(0),
            send_order: tokio::sync::Mutex::new(()),
            sequence: AtomicU8::new(0),
            counters: Counters::default(),
            tap: Mutex::new(None),
        };
        if let Endpoint::Udp(udp) = &link.endpoint {
            // A UDP "connection" is just the socket: there is nothing to wait for.
            let configured = link.autopilot.and_then(|a| a.endpoint);
            let (peer, rule) = match (udp.destination, configured, link.autopilot) {
                (Some(destination), _, _) => (Some(destination), PeerRule::Fixed),
                (None, Some(endpoint), _) => (Some(endpoint), PeerRule::Fixed),
                (None, None, Some(_)) => (None, PeerRule::AutopilotHeartbeat),
                (None, None, None) => (None, PeerRule::LastSender),
            };
            let conn = Conn::Udp(UdpConn {
                socket: udp.socket.clone(),
                peer: Mutex::new(peer),
                rule,
                rx: tokio::sync::Mutex::new(UdpRx {
                    buf: vec![0; MAX_DATAGRAM],
                    pending: VecDeque::new(),
                }),
            });
            *lock(&link.slot) = Some(Arc::new(conn));
        }
        Ok(link)
    }

    /// The connection string this link was opened with.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Our sender ids.
    pub fn identity(&self) -> Identity {
        self.identity
    }

    /// The local address of a UDP socket or `tcpin` listener (the port chosen
    /// when the string said port 0); `None` for other links.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.endpoint {
            Endpoint::Udp(udp) => udp.socket.local_addr().ok(),
            Endpoint::TcpIn(listener) => listener.local_addr().ok(),
            Endpoint::Crate(..) => None,
        }
    }

    /// Where a UDP link sends (besides its extra outputs): the destination
    /// of `udpout`; on `udpin` the autopilot's endpoint (configured, or
    /// learned from its first heartbeat), or without an autopilot the
    /// sender of the last accepted frame. `None` for other links, and on
    /// `udpin` before it is known.
    pub fn peer(&self) -> Option<SocketAddr> {
        match self.current().as_deref() {
            Some(Conn::Udp(udp)) => *lock(&udp.peer),
            _ => None,
        }
    }

    /// The autopilot's endpoint on a UDP link with an [`AutopilotPeer`]: the
    /// only source accepted for its ids, and where our frames go. `None`
    /// before it is known, without an autopilot, and on links with one
    /// endpoint (TCP, serial, file).
    pub fn autopilot_endpoint(&self) -> Option<SocketAddr> {
        self.autopilot.and(self.peer())
    }

    /// Forgets a learned autopilot endpoint, so that the next heartbeat with
    /// the autopilot's ids pins it again; returns the one forgotten.
    ///
    /// The daemon calls this when the link is lost: a rebooted SITL comes
    /// back on a new port. Sends say [`LinkError::NoPeer`] until then. A
    /// fixed endpoint (configured, or `udpout`'s destination) is kept.
    pub fn forget_autopilot_endpoint(&self) -> Option<SocketAddr> {
        let conn = self.current()?;
        let Conn::Udp(udp) = conn.as_ref() else {
            return None;
        };
        if udp.rule != PeerRule::AutopilotHeartbeat {
            return None;
        }
        let forgotten = lock(&udp.peer).take();
        if let Some(endpoint) = forgotten {
            info!(url = %self.url, %endpoint, "link: autopilot endpoint forgotten; the next autopilot heartbeat pins it again");
        }
        forgotten
    }

    /// The timestamp the next signed frame will carry at least (10 µs units
    /// since 2015-01-01); `None` without signing.
    pub fn signing_timestamp(&self) -> Option<u64> {
        self.signer.as_ref().map(Signer::next_timestamp)
    }

    /// Stores the signing timestamp now (e.g. at shutdown). Not needed for
    /// correctness (see [`crate::link::signing`]); without signing or a
    /// timestamp file it does nothing.
    pub fn save_signing_timestamp(&self) -> io::Result<()> {
        self.signer.as_ref().map_or(Ok(()), Signer::save)
    }

    /// Whether a connection is open now (UDP links always are).
    pub fn is_connected(&self) -> bool {
        lock(&self.slot).is_some()
    }

    /// Counters since the link was opened.
    pub fn stats(&self) -> LinkStats {
        let c = &self.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LinkStats {
            frames_in: get(&c.frames_in),
            frames_out: get(&c.frames_out),
            parse_errors: get(&c.parse_errors),
            rejected_unsigned: get(&c.rejected_unsigned),
            rejected_bad_signature: get(&c.rejected_bad_signature),
            rejected_wrong_endpoint: get(&c.rejected_wrong_endpoint),
            output_errors: get(&c.output_errors),
            discarded_bytes: get(&c.discarded_bytes),
            drops: get(&c.drops),
            connects: get(&c.connects),
            connect_failures: get(&c.connect_failures),
            tlog_errors: get(&c.tlog_errors),
        }
    }

    /// Copies every frame sent and received from now on into `tlog`, stamped
    /// with the system clock. Received frames are copied before the signing
    /// check, so refused frames are on record too.
    pub fn attach_tlog(&self, tlog: SharedTlog) {
        self.attach_tlog_with_clock(tlog, unix_time_us);
    }

    /// As [`Link::attach_tlog`], stamping records with `clock` (µs since the
    /// Unix epoch), e.g. a simulator's clock.
    pub fn attach_tlog_with_clock(
        &self,
        tlog: SharedTlog,
        clock: impl Fn() -> u64 + Send + Sync + 'static,
    ) {
        *lock(&self.tap) = Some(Tap {
            tlog,
            clock: Arc::new(clock),
        });
    }

    /// Stops copying frames to the tlog and returns it.
    pub fn detach_tlog(&self) -> Option<SharedTlog> {
        lock(&self.tap).take().map(|tap| tap.tlog)
    }

    /// Drops the current connection (not for UDP, which has none to drop). With
    /// reconnection on, the next [`Link::recv`] opens a new one: for a serial
    /// link that went silent without an error.
    pub fn disconnect(&self) {
        if matches!(self.endpoint, Endpoint::Udp(_)) {
            return;
        }
        if lock(&self.slot).take().is_some() {
            bump(&self.counters.drops);
            info!(url = %self.url, "link: connection dropped on request");
        }
    }

    /// Sends `message` as one MAVLink 2 frame from our identity, signed when
    /// the link has a key.
    ///
    /// Does not reconnect: a closed link says [`LinkError::Closed`] at once (the
    /// receiving side reconnects), so a setpoint stream never stalls on a dead
    /// link.
    pub async fn send(&self, message: &MavMessage) -> Result<(), LinkError> {
        let conn = self.current().ok_or(LinkError::Closed)?;
        // Check before numbering: a frame that goes nowhere must not leave a
        // gap in the sequence the peer uses to count losses.
        self.can_send(&conn)?;
        let _order = self.send_order.lock().await;
        let header = MavHeader {
            system_id: u32::from(self.identity.system_id),
            component_id: self.identity.component_id,
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        match &self.signer {
            Some(signer) => {
                raw.serialize_message_for_signing(header, message);
                signer.sign(&mut raw);
            }
            None => raw.serialize_message(header, message),
        }
        self.write(&conn, MAVLinkMessageRaw::V2(raw)).await
    }

    /// Sends one frame exactly as given (sender ids, sequence number, version
    /// and signature untouched), e.g. to play a recorded log onto a link.
    pub async fn send_frame_bytes(&self, bytes: &[u8]) -> Result<(), LinkError> {
        let not_a_frame = LinkError::NotAFrame { len: bytes.len() };
        let layout = match frame::scan(bytes) {
            Scan::Frame(layout) if layout.len == bytes.len() => layout,
            _ => return Err(not_a_frame),
        };
        let raw = match layout.version {
            MavlinkVersion::V1 => {
                let mut buf = [0u8; mavlink::consts::v1::FRAME_SIZE];
                buf.get_mut(..bytes.len())
                    .ok_or(not_a_frame)?
                    .copy_from_slice(bytes);
                MAVLinkMessageRaw::V1(MAVLinkV1MessageRaw::from_bytes_unparsed(buf))
            }
            MavlinkVersion::V2 => {
                let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
                buf.get_mut(..bytes.len())
                    .ok_or(not_a_frame)?
                    .copy_from_slice(bytes);
                MAVLinkMessageRaw::V2(MAVLinkV2MessageRaw::from_bytes_unparsed(buf))
            }
        };
        let conn = self.current().ok_or(LinkError::Closed)?;
        let _order = self.send_order.lock().await;
        self.write(&conn, raw).await
    }

    /// Receives the next message. Cancel-safe: see [`Link::recv_frame`].
    pub async fn recv(&self) -> Result<(MavHeader, MavMessage), LinkError> {
        let received = self.recv_frame().await?;
        Ok((received.header, received.message))
    }

    /// Receives the next message with its raw frame.
    ///
    /// Cancel-safe: dropping the future (e.g. in `tokio::select!` against a
    /// shutdown signal or a timer) loses no frame. On a closed link with
    /// reconnection on, this first reconnects, retrying with the backoff.
    /// Bad input comes back as a transient error ([`LinkError::is_transient`]);
    /// call again to go on.
    pub async fn recv_frame(&self) -> Result<Received, LinkError> {
        let conn = self.connection().await?;
        let incoming = match conn.as_ref() {
            Conn::Udp(udp) => self.recv_udp(udp).await?,
            Conn::Crate(c) => match c.recv_raw().await {
                Ok(raw) => {
                    let bytes = raw_bytes(&raw).to_vec();
                    match frame::scan(&bytes) {
                        Scan::Frame(layout) => Incoming {
                            bytes,
                            layout,
                            from: None,
                        },
                        // The crate also accepts its non-standard 32-bit
                        // system id frames; we do not.
                        _ => {
                            bump(&self.counters.parse_errors);
                            return Err(LinkError::Parse {
                                system_id: raw.system_id(),
                                component_id: raw.component_id(),
                                message_id: raw.message_id(),
                                reason: "MAVLink 2 frame with unsupported incompatibility flags"
                                    .into(),
                            });
                        }
                    }
                }
                Err(MessageReadError::Io(e)) if is_closed(&e) => {
                    self.drop_conn(&conn, &e);
                    return Err(LinkError::Closed);
                }
                Err(MessageReadError::Io(e)) => return Err(LinkError::Io(e)),
                Err(MessageReadError::Parse(e)) => {
                    // recv_raw does not decode, so this is not expected; keep going.
                    bump(&self.counters.parse_errors);
                    return Err(LinkError::Parse {
                        system_id: 0,
                        component_id: 0,
                        message_id: 0,
                        reason: e.to_string(),
                    });
                }
            },
        };
        self.accept(&conn, incoming)
    }

    /// Signing policy, tap and decoding of one frame.
    fn accept(&self, conn: &Conn, incoming: Incoming) -> Result<Received, LinkError> {
        let Incoming {
            bytes,
            layout,
            from,
        } = incoming;
        self.tap(&bytes);
        let refuse = |reason, counter: &AtomicU64| -> Result<Received, LinkError> {
            bump(counter);
            Err(LinkError::Rejected {
                system_id: layout.header.system_id,
                component_id: layout.header.component_id,
                message_id: layout.message_id,
                reason,
            })
        };
        if let Some(signer) = &self.signer {
            match signer.verify(&bytes, layout.signed) {
                Verdict::Valid | Verdict::UnsignedAccepted => {}
                Verdict::UnsignedRefused => {
                    return refuse(Rejection::Unsigned, &self.counters.rejected_unsigned);
                }
                Verdict::Bad => {
                    return refuse(
                        Rejection::BadSignature,
                        &self.counters.rejected_bad_signature,
                    );
                }
            }
        }
        let udp = match (conn, from) {
            (Conn::Udp(udp), Some(from)) => Some((udp, from)),
            _ => None,
        };
        let claims_autopilot = self.autopilot.filter(|a| a.is_claimed_by(&layout.header));
        if let (Some((udp, from)), Some(_)) = (udp, claims_autopilot) {
            let peer = *lock(&udp.peer);
            // Before its first heartbeat only a heartbeat may speak for it.
            let allowed = match peer {
                Some(peer) => peer == from,
                None => layout.message_id == HEARTBEAT_ID,
            };
            if !allowed {
                let n = self
                    .counters
                    .rejected_wrong_endpoint
                    .fetch_add(1, Ordering::Relaxed)
                    + 1;
                // Rate-limited: the 1st, 2nd, 4th, 8th... refusal.
                if n.is_power_of_two() {
                    warn!(
                        url = %self.url,
                        %from,
                        autopilot_endpoint = ?peer,
                        message_id = layout.message_id,
                        refused = n,
                        "link: refused a frame claiming the autopilot's ids from another endpoint"
                    );
                }
                return Err(LinkError::Rejected {
                    system_id: layout.header.system_id,
                    component_id: layout.header.component_id,
                    message_id: layout.message_id,
                    reason: Rejection::WrongEndpoint,
                });
            }
        }
        let message = match frame::decode(&bytes, &layout) {
            Ok(message) => message,
            Err(e) => {
                bump(&self.counters.parse_errors);
                return Err(LinkError::Parse {
                    system_id: layout.header.system_id,
                    component_id: layout.header.component_id,
                    message_id: layout.message_id,
                    reason: e.to_string(),
                });
            }
        };
        if let Some((udp, from)) = udp {
            let learn = match udp.rule {
                PeerRule::Fixed => false,
                PeerRule::LastSender => true,
                PeerRule::AutopilotHeartbeat => {
                    claims_autopilot.is_some() && matches!(message, MavMessage::HEARTBEAT(_))
                }
            };
            if learn {
                let mut peer = lock(&udp.peer);
                if *peer != Some(from) {
                    if udp.rule == PeerRule::AutopilotHeartbeat {
                        info!(url = %self.url, %from, "link: autopilot endpoint learned from its heartbeat");
                    } else {
                        info!(url = %self.url, %from, "link: replying to new peer");
                    }
                    *peer = Some(from);
                }
            }
        }
        bump(&self.counters.frames_in);
        Ok(Received {
            header: layout.header,
            message,
            version: layout.version,
            signed: layout.signed,
            frame: bytes,
            from,
        })
    }

    /// The next frame from a UDP socket, reading datagrams as needed.
    async fn recv_udp(&self, udp: &UdpConn) -> Result<Incoming, LinkError> {
        let mut rx = udp.rx.lock().await;
        loop {
            if let Some((bytes, layout, from)) = rx.pending.pop_front() {
                return Ok(Incoming {
                    bytes,
                    layout,
                    from: Some(from),
                });
            }
            let UdpRx { buf, pending } = &mut *rx;
            let (n, from) = udp.socket.recv_from(buf).await.map_err(LinkError::Io)?;
            let datagram = buf.get(..n).unwrap_or(&[]);
            let discarded = frame::split_datagram(datagram, |bytes, layout| {
                pending.push_back((bytes.to_vec(), layout, from));
            });
            if discarded > 0 {
                self.counters
                    .discarded_bytes
                    .fetch_add(discarded as u64, Ordering::Relaxed);
                debug!(url = %self.url, %from, discarded, "link: discarded bytes in datagram");
            }
        }
    }

    fn can_send(&self, conn: &Conn) -> Result<(), LinkError> {
        let nowhere = match conn {
            Conn::Udp(udp) => lock(&udp.peer).is_none() && self.outputs.is_empty(),
            Conn::Crate(_) => matches!(self.endpoint, Endpoint::Crate(_, Kind::File)),
        };
        if nowhere {
            Err(LinkError::NoPeer)
        } else {
            Ok(())
        }
    }

    async fn write(&self, conn: &Arc<Conn>, raw: MAVLinkMessageRaw) -> Result<(), LinkError> {
        let bytes = raw_bytes(&raw);
        match conn.as_ref() {
            Conn::Udp(udp) => {
                let peer = *lock(&udp.peer);
                let to_peer = match peer {
                    Some(peer) => Some(udp.socket.send_to(bytes, peer).await),
                    None => None,
                };
                let mut to_outputs = false;
                for output in self.outputs.iter().filter(|o| Some(**o) != peer) {
                    match udp.socket.send_to(bytes, *output).await {
                        Ok(_) => to_outputs = true,
                        Err(e) => {
                            // A ground station that is away must not fail
                            // the autopilot's setpoints: count it and go on.
                            let n = self.counters.output_errors.fetch_add(1, Ordering::Relaxed) + 1;
                            if n.is_power_of_two() {
                                warn!(url = %self.url, %output, error = %e, failed = n, "link: cannot send to extra output");
                            }
                        }
                    }
                }
                match to_peer {
                    Some(Ok(_)) => {}
                    Some(Err(e)) => return Err(LinkError::Io(e)),
                    None => {
                        if to_outputs {
                            bump(&self.counters.frames_out);
                            self.tap(bytes);
                        }
                        return Err(LinkError::NoPeer);
                    }
                }
            }
            Conn::Crate(c) => match c.send_raw(&raw).await {
                Ok(0) => return Err(LinkError::NoPeer),
                Ok(_) => {}
                Err(MessageWriteError::Io(e)) if is_closed(&e) => {
                    self.drop_conn(conn, &e);
                    return Err(LinkError::Closed);
                }
                Err(MessageWriteError::Io(e)) => return Err(LinkError::Io(e)),
                Err(e) => return Err(LinkError::Io(io::Error::other(e.to_string()))),
            },
        }
        bump(&self.counters.frames_out);
        self.tap(bytes);
        Ok(())
    }

    fn tap(&self, bytes: &[u8]) {
        let tap = lock(&self.tap);
        let Some(tap) = tap.as_ref() else {
            return;
        };
        let stamp = (tap.clock)();
        if let Err(e) = lock(&tap.tlog).write_frame(stamp, bytes) {
            // A full disk must not take the link down: count it and go on.
            if self.counters.tlog_errors.fetch_add(1, Ordering::Relaxed) == 0 {
                warn!(url = %self.url, error = %e, "link: cannot write tlog");
            }
        }
    }

    fn current(&self) -> Option<Arc<Conn>> {
        lock(&self.slot).clone()
    }

    /// Empties the slot if it still holds `conn` (a concurrent reconnection
    /// may already have replaced it).
    fn drop_conn(&self, conn: &Arc<Conn>, why: &io::Error) {
        let mut slot = lock(&self.slot);
        if slot.as_ref().is_some_and(|c| Arc::ptr_eq(c, conn)) {
            *slot = None;
            bump(&self.counters.drops);
            warn!(url = %self.url, error = %why, "link: connection lost");
        }
    }

    /// The live connection, reopening a dropped one when reconnection is on.
    ///
    /// The attempt in progress (its backoff wait included) is kept in the
    /// link, not in this future: a caller whose `recv` is cancelled every
    /// 100 ms by a setpoint timer still reconnects, because the next call
    /// resumes the same wait and the same connect instead of starting over.
    async fn connection(&self) -> Result<Arc<Conn>, LinkError> {
        if let Some(conn) = self.current() {
            return Ok(conn);
        }
        let Some(backoff) = self.reconnect.filter(|_| self.endpoint.reconnects()) else {
            if self.counters.connects.load(Ordering::Relaxed) > 0 {
                return Err(LinkError::Closed);
            }
            // Opened with `open` and never connected: one attempt, whose
            // failure is the caller's error.
            let conn = self.endpoint_connect().await?;
            bump(&self.counters.connects);
            *lock(&self.slot) = Some(Arc::clone(&conn));
            return Ok(conn);
        };
        let mut attempt = self.reopening.lock().await;
        loop {
            if let Some(conn) = self.current() {
                return Ok(conn);
            }
            let failures = self.failures.load(Ordering::Relaxed);
            let pending =
                attempt.get_or_insert_with(|| self.endpoint.connect(backoff.delay(failures)));
            let result = pending.as_mut().await;
            *attempt = None;
            match result {
                Ok(conn) => {
                    self.failures.store(0, Ordering::Relaxed);
                    bump(&self.counters.connects);
                    info!(url = %self.url, "link: connected");
                    let conn = Arc::new(Conn::Crate(conn));
                    *lock(&self.slot) = Some(Arc::clone(&conn));
                    return Ok(conn);
                }
                Err(e) => {
                    bump(&self.counters.connect_failures);
                    let failures = self.failures.fetch_add(1, Ordering::Relaxed) + 1;
                    warn!(
                        url = %self.url,
                        error = %e,
                        attempt = failures,
                        retry_in_ms = backoff.delay(failures).as_millis() as u64,
                        "link: reconnect failed"
                    );
                }
            }
        }
    }

    /// One connection attempt now, for [`Link::connect_with`].
    async fn endpoint_connect(&self) -> Result<Arc<Conn>, LinkError> {
        if let Endpoint::Udp(_) = self.endpoint {
            // open() made the UDP connection and nothing drops it.
            return self.current().ok_or(LinkError::Closed);
        }
        let conn = self
            .endpoint
            .connect(Duration::ZERO)
            .await
            .map_err(|source| LinkError::Connect {
                url: self.url.clone(),
                source,
            })?;
        Ok(Arc::new(Conn::Crate(conn)))
    }
}

fn raw_bytes(raw: &MAVLinkMessageRaw) -> &[u8] {
    match raw {
        MAVLinkMessageRaw::V1(m) => m.raw_bytes(),
        MAVLinkMessageRaw::V2(m) => m.raw_bytes(),
    }
}

impl Endpoint {
    /// Waits `wait`, then opens a connection (for `tcpin`, accepts the next client).
    fn connect(&self, wait: Duration) -> ConnectAttempt {
        enum Target {
            Listener(io::Result<std::net::TcpListener>),
            Address(Arc<ConnectionAddress>),
            None,
        }
        let target = match self {
            // The crate consumes the listener it is given; give it a
            // duplicate so that ours keeps the port for the next client.
            Endpoint::TcpIn(listener) => Target::Listener(listener.try_clone()),
            Endpoint::Crate(address, _) => Target::Address(Arc::clone(address)),
            Endpoint::Udp(_) => Target::None,
        };
        Box::pin(async move {
            if !wait.is_zero() {
                tokio::time::sleep(wait).await;
            }
            let mut conn = match target {
                Target::Listener(listener) => {
                    TcpConfig::from_listener(listener?)?
                        .connect_async::<MavMessage>()
                        .await?
                }
                Target::Address(address) => address.connect_async::<MavMessage>().await?,
                Target::None => {
                    return Err(io::Error::other("UDP links have no connection to open"));
                }
            };
            // The crate reads only its own sending version by default.
            conn.set_allow_recv_any_version(true);
            Ok(conn)
        })
    }

    /// Whether a dropped connection may be reopened: not a file, which would
    /// be read again from its start.
    fn reconnects(&self) -> bool {
        !matches!(self, Endpoint::Crate(_, Kind::File))
    }

    async fn parse(url: &str) -> Result<Endpoint, LinkError> {
        let bad = |reason: &str| LinkError::Url {
            url: url.to_owned(),
            reason: reason.to_owned(),
        };
        let connect_error = |source| LinkError::Connect {
            url: url.to_owned(),
            source,
        };
        let (scheme, rest) = url.split_once(':').ok_or_else(|| bad("no scheme"))?;
        let socket_addr = || -> Result<SocketAddr, LinkError> {
            rest.to_socket_addrs()
                .map_err(|e| bad(&format!("address {rest:?}: {e}")))?
                .next()
                .ok_or_else(|| bad(&format!("address {rest:?} resolves to nothing")))
        };
        match scheme {
            "udpin" => {
                let socket = UdpSocket::bind(socket_addr()?)
                    .await
                    .map_err(connect_error)?;
                Ok(Endpoint::Udp(UdpEndpoint {
                    socket: Datagrams::Udp(Arc::new(socket)),
                    destination: None,
                }))
            }
            "udpout" | "udpbcast" => {
                let destination = socket_addr()?;
                let any: SocketAddr = if destination.is_ipv4() {
                    (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                let socket = UdpSocket::bind(any).await.map_err(connect_error)?;
                if scheme == "udpbcast" {
                    socket.set_broadcast(true).map_err(connect_error)?;
                }
                Ok(Endpoint::Udp(UdpEndpoint {
                    socket: Datagrams::Udp(Arc::new(socket)),
                    destination: Some(destination),
                }))
            }
            "tcpin" => {
                let listener =
                    std::net::TcpListener::bind(socket_addr()?).map_err(connect_error)?;
                Ok(Endpoint::TcpIn(listener))
            }
            "tcpout" | "serial" | "file" => {
                if scheme == "tcpout" {
                    // Resolve now so that a typo is an error at start-up, not a
                    // reconnect loop.
                    socket_addr()?;
                }
                let address =
                    ConnectionAddress::parse_address(url).map_err(|e| bad(&e.to_string()))?;
                let kind = match scheme {
                    "tcpout" => Kind::Tcp,
                    "serial" => Kind::Serial,
                    _ => Kind::File,
                };
                Ok(Endpoint::Crate(Arc::new(address), kind))
            }
            _ => Err(bad(&format!("unknown scheme {scheme:?}"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::dialect::HEARTBEAT_DATA;

    fn heartbeat_frame(seq: u8) -> Vec<u8> {
        frame::encode(
            MavlinkVersion::V2,
            MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: seq,
            },
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        )
        .unwrap()
    }

    #[test]
    fn datagrams_split_into_frames_around_garbage() {
        let mut datagram = vec![0x00, 0xFD, 0xFF, 0x00];
        datagram.extend(heartbeat_frame(1));
        datagram.extend([0xFE, 0x05]);
        datagram.extend(heartbeat_frame(2));
        datagram.extend([0xFD, 0xFF]);
        let mut seqs = Vec::new();
        let discarded =
            frame::split_datagram(&datagram, |_, layout| seqs.push(layout.header.sequence));
        assert_eq!(seqs, [1, 2]);
        assert_eq!(discarded, 8);
    }

    #[tokio::test]
    async fn bad_urls_are_errors_naming_the_string() {
        for url in [
            "",
            "udpin",
            "carrier-pigeon:1",
            "udpout:nowhere",
            "serial:/dev/x",
        ] {
            let err = Link::open(url, LinkOptions::default()).await.unwrap_err();
            assert!(matches!(err, LinkError::Url { .. }), "{url}: {err}");
            assert!(err.to_string().contains(url), "{err}");
        }
    }

    #[tokio::test]
    async fn kind_is_recorded_for_crate_endpoints() {
        let link = Link::open("serial:/dev/does-not-exist:57600", LinkOptions::default())
            .await
            .unwrap();
        assert!(matches!(link.endpoint, Endpoint::Crate(_, Kind::Serial)));
        assert!(!link.is_connected());
    }
}
