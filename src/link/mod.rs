//! The MAVLink link: one connection to the autopilot (or a router, or the
//! simulator), the messages on it, and who may speak on it.
//!
//! [`Link`] opens any connection string the `mavlink` crate takes, sends our
//! messages as MAVLink 2 under our [`Identity`] with one sequence number per
//! link, accepts MAVLink 1 and 2 in, optionally signs what it sends and
//! refuses unsigned or wrongly signed input ([`Signing`]), reconnects TCP and
//! serial links that drop, and can copy every frame it sends or receives into
//! a `.tlog` ([`crate::tlog`]). [`frame`] is the raw frame layer it shares
//! with the tlog reader. The dialect is `ardupilotmega`, a superset of
//! `common`, so real ArduPilot traffic and logs decode; it is re-exported
//! here as [`dialect`] so the rest of the crate names one message set.
//!
//! | connection string | what it opens | replies go to | reconnects |
//! | --- | --- | --- | --- |
//! | `udpin:ADDR:PORT` | a UDP socket bound to ADDR:PORT (port 0: any free port, see [`Link::local_addr`]) | the autopilot's endpoint ([`Link::autopilot_endpoint`]): configured, or learned from the first HEARTBEAT with the autopilot's ids; [`LinkError::NoPeer`] until then. Without an [`AutopilotPeer`] (tools, simulators): the sender of the last accepted frame | no need |
//! | `udpout:ADDR:PORT` | a UDP socket on a free local port | ADDR:PORT (the autopilot's endpoint) | no need |
//! | `udpbcast:ADDR:PORT` | as `udpout`, allowed to send to a broadcast address | ADDR:PORT | no need |
//! | `tcpin:ADDR:PORT` | a TCP listener; serves one client at a time | the client | waits for the next client |
//! | `tcpout:ADDR:PORT` | a TCP connection to a server | the server | yes, with backoff |
//! | `serial:DEVICE:BAUD` | a serial port, 8N1, no flow control | the port | yes, with backoff |
//! | `file:PATH` | reads raw frames from a file (tlog timestamps are skipped as garbage); sends nothing | nowhere ([`LinkError::NoPeer`]) | no |
//!
//! These are the strings of MAVProxy, pymavlink and mavlink-router users
//! (`udpin:0.0.0.0:14550` for a simulator's `udpout`, `tcpout:127.0.0.1:5760`
//! for ArduPilot SITL, `serial:/dev/ttyAMA0:921600` on a companion computer).
//! UDP links also send everything to their extra outputs
//! ([`LinkOptions::outputs`], `link.outputs`), e.g. a ground station.
//!
//! ## One trusted autopilot endpoint
//!
//! A UDP socket hears anyone who can reach it. With an [`AutopilotPeer`]
//! (the daemon's [`LinkOptions::from_config`]), a frame whose header carries
//! the autopilot's system and component ids is accepted only from the
//! autopilot's endpoint; from any other it is refused as
//! [`Rejection::WrongEndpoint`] and counted
//! ([`LinkStats::rejected_wrong_endpoint`]). So a third party cannot take our
//! setpoints over with its heartbeats, nor feed us the own aircraft's
//! position, attitude or mission under the autopilot's ids. Frames with
//! other ids (a ground station, an ADS-B receiver) are accepted from anyone:
//! what to make of them is the daemon's business. The endpoint is pinned
//! after the signing check, so with signing required only a key holder can
//! pin it. After link loss the daemon calls [`Link::forget_autopilot_endpoint`]
//! so that a rebooted autopilot on a new port is learned again.
//!
//! ## Why UDP is ours and the rest is the crate's
//!
//! TCP, serial and file links are the crate's async connections. UDP is our
//! own small transport on a tokio socket because of what the crate's async
//! `udpin` does (checked in `mavlink-core` 0.21.0, `connection/udp/async.rs`):
//! it treats datagrams as one byte stream and it takes the reply address from
//! *every* datagram it receives. So (a) one garbage datagram that ends in
//! `0xFD 0xFF` makes it wait for 267 bytes of later traffic before it delivers
//! anything again — seconds on a quiet link, indefinitely under a stream of
//! such datagrams — and (b) any datagram at all, garbage or unsigned, from
//! anyone, redirects our setpoints to its sender; until the first datagram
//! arrives it drops what we send and reports success. Ours parses each
//! datagram on its own (MAVLink over UDP never splits a frame), in time
//! linear in its length ([`frame::split_datagram_counted`]), sends only to
//! the autopilot's endpoint (and the extra outputs), and says
//! [`LinkError::NoPeer`] instead of dropping silently.
//!
//! ## Errors and what to do with them
//!
//! [`LinkError::is_transient`] sorts them: a bad frame ([`LinkError::Parse`]),
//! a refused one ([`LinkError::Rejected`]), nobody to send to yet
//! ([`LinkError::NoPeer`]) or a passing I/O error ([`LinkError::Io`]) leave the
//! link up: log and go on. [`LinkError::Closed`] means the connection is gone;
//! with reconnection on (the default), the next [`Link::recv`] opens a new one,
//! retrying with [`Backoff`] until it succeeds or is cancelled.
//!
//! ## Known limitations
//!
//! - On `udpin` without a configured `link.autopilot_endpoint`, whoever sends
//!   the first heartbeat with the autopilot's ids (or the first after
//!   [`Link::forget_autopilot_endpoint`]) is taken as the autopilot. Without
//!   signing, a third party that beats the autopilot to it (at start-up or
//!   after a link loss) wins; configure the endpoint or require signing
//!   where that matters. Behind mavlink-router every frame comes from the
//!   router's one endpoint, so the pin cannot tell the senders behind it
//!   apart.
//! - Extra outputs only send: nothing is read from them but what arrives on
//!   the link's own socket. They are for UDP links only.
//! - `tcpin` serves one client at a time (the crate accepts one stream); a
//!   second client waits in the listen backlog until the first one leaves.
//! - The crate's serial reader retries every read error but end-of-file by
//!   itself, so an adapter that fails with errors rather than EOF is never
//!   reported closed: watch the autopilot's heartbeat and call
//!   [`Link::disconnect`] to force a new connection.
//! - [`Link::send`] on TCP and serial is not cancel-safe: a send cancelled
//!   half-way leaves half a frame on the wire (the receiver skips it). UDP sends
//!   and every [`Link::recv`] are cancel-safe.
//! - The crate's generated decoders refuse enum values their definitions lack,
//!   where pymavlink takes any number: e.g. ArduPilot's `COMMAND_ACK` for
//!   `MAV_CMD` 519 and 520, since dropped from `common.xml`. Such a frame comes
//!   out as [`LinkError::Parse`] (and is in the tlog all the same).
//! - No MAVLink 2 32-bit system ids (a crate extension, not standard MAVLink):
//!   such frames are refused.
//! - Signature timestamps follow the system clock and never go back across
//!   restarts ([`signing`]: kept in a file); a receiver whose timestamp is
//!   more than a minute ahead of ours still refuses our first signed frames
//!   as stale.

mod connection;
pub mod frame;
mod memory;
pub mod mission;
pub mod signing;

pub use connection::{AutopilotPeer, Link, LinkOptions, LinkStats, Received, SharedTlog};
pub use mavlink::dialects::ardupilotmega as dialect;
pub use mavlink::{MavHeader, MavlinkVersion};

/// The MAVLink messages the link speaks: the `ardupilotmega` dialect.
pub use dialect::MavMessage;

use std::time::Duration;

use thiserror::Error;

use crate::config::{DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID};

/// First wait before retrying a dropped TCP or serial connection.
pub const DEFAULT_BACKOFF_INITIAL: Duration = Duration::from_millis(250);
/// Longest wait between reconnection attempts.
pub const DEFAULT_BACKOFF_MAX: Duration = Duration::from_secs(5);
/// The signing link id of the daemon's one link (MAVLink's per-channel id).
pub const DEFAULT_SIGNING_LINK_ID: u8 = 0;

/// Who we are on the link: the sender ids of everything we send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Identity {
    /// Our system id (companion computers share the autopilot's).
    pub system_id: u8,
    /// Our component id (191 = `MAV_COMP_ID_ONBOARD_COMPUTER`).
    pub component_id: u8,
}

impl Default for Identity {
    fn default() -> Self {
        Self {
            system_id: DEFAULT_SYSTEM_ID,
            component_id: DEFAULT_COMPONENT_ID,
        }
    }
}

/// MAVLink 2 message signing on a link.
///
/// With a key, everything we send is signed and every signed frame received
/// must carry a valid signature under that key with a timestamp newer than the
/// last one seen from its (link id, system, component) stream; anything else
/// is refused as [`Rejection::BadSignature`] (wrong key, forged, replayed or
/// stale). Unsigned frames (and all MAVLink 1 frames, which cannot be signed)
/// are accepted unless [`Signing::require`] is set.
#[derive(Clone, PartialEq, Eq)]
pub struct Signing {
    /// The 32-byte secret key shared with the autopilot.
    pub key: [u8; 32],
    /// Our link id, written into each signature (MAVLink's per-channel id).
    pub link_id: u8,
    /// Refuse unsigned frames ([`Rejection::Unsigned`]).
    pub require: bool,
}

impl std::fmt::Debug for Signing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the key: logs and error reports are not secret.
        f.debug_struct("Signing")
            .field("key", &"<redacted>")
            .field("link_id", &self.link_id)
            .field("require", &self.require)
            .finish()
    }
}

/// How long to wait between attempts to reopen a dropped TCP or serial link.
///
/// The first attempt after a drop is immediate; each failure doubles the wait,
/// from `initial` up to `max`. Attempts go on until one succeeds or the
/// receiving future is dropped: a companion computer must outlast a rebooting
/// autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    /// Wait after the first failed attempt.
    pub initial: Duration,
    /// Longest wait.
    pub max: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            initial: DEFAULT_BACKOFF_INITIAL,
            max: DEFAULT_BACKOFF_MAX,
        }
    }
}

impl Backoff {
    /// The wait before the next attempt after `failures` failed ones in a row.
    pub fn delay(&self, failures: u32) -> Duration {
        if failures == 0 {
            return Duration::ZERO;
        }
        let factor = 1u32.checked_shl(failures - 1).unwrap_or(u32::MAX);
        self.initial.saturating_mul(factor).min(self.max)
    }
}

/// Why a well-formed frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Signing is required and the frame is unsigned (or MAVLink 1).
    Unsigned,
    /// The signature does not verify under our key, or its timestamp is not
    /// newer than the last one of its stream (a replay).
    BadSignature,
    /// The frame claims the autopilot's ids but comes from another UDP
    /// endpoint than the autopilot's (or, on `udpin`, is not a heartbeat and
    /// comes before the autopilot's first one).
    WrongEndpoint,
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Rejection::Unsigned => "unsigned, and signing is required",
            Rejection::BadSignature => "bad, replayed or stale signature",
            Rejection::WrongEndpoint => {
                "claims the autopilot's ids from an endpoint other than the autopilot's"
            }
        })
    }
}

/// What can go wrong on a link.
#[derive(Debug, Error)]
pub enum LinkError {
    /// The connection string is not one the link opens.
    #[error(
        "bad connection string {url:?}: {reason} (expected udpin:, udpout:, udpbcast:, \
         tcpin:, tcpout: ADDR:PORT, serial:DEVICE:BAUD or file:PATH)"
    )]
    Url {
        /// The string given.
        url: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Opening the connection failed (bind, connect, open the port).
    #[error("{url}: cannot connect: {source}")]
    Connect {
        /// The connection string.
        url: String,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// An I/O error that leaves the link open (e.g. a UDP send to an
    /// unreachable network).
    #[error("link I/O error: {0}")]
    Io(#[source] std::io::Error),
    /// The connection is gone (TCP peer closed or reset, serial port gone, end
    /// of a file). With reconnection on, the next `recv` reconnects.
    #[error("link closed")]
    Closed,
    /// Nowhere to send: a `udpin` link whose autopilot endpoint is not known
    /// yet (no heartbeat from it; extra outputs still got the frame), or a
    /// `file:` link.
    #[error("nowhere to send yet: the autopilot's endpoint is not known")]
    NoPeer,
    /// A frame with a valid checksum that cannot be decoded (e.g. an enum field
    /// holding a value the dialect does not define). The link goes on.
    #[error("undecodable frame, message id {message_id} from {system_id}/{component_id}: {reason}")]
    Parse {
        /// Sender system id.
        system_id: u32,
        /// Sender component id.
        component_id: u8,
        /// Message id.
        message_id: u32,
        /// What the decoder said.
        reason: String,
    },
    /// A frame refused by the signing policy. The link goes on.
    #[error("refused message id {message_id} from {system_id}/{component_id}: {reason}")]
    Rejected {
        /// Sender system id.
        system_id: u32,
        /// Sender component id.
        component_id: u8,
        /// Message id.
        message_id: u32,
        /// Why.
        reason: Rejection,
    },
    /// The signing timestamp file cannot be read or written when the link
    /// opens.
    #[error("signing timestamp file {}: {source}", .path.display())]
    SigningTimestamp {
        /// The file.
        path: std::path::PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// Bytes given to [`Link::send_frame_bytes`] are not one complete frame.
    #[error("not one complete MAVLink frame ({len} bytes)")]
    NotAFrame {
        /// Length of what was given.
        len: usize,
    },
}

impl LinkError {
    /// Whether the link is still up after this error: log it and carry on.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            LinkError::Io(_)
                | LinkError::NoPeer
                | LinkError::Parse { .. }
                | LinkError::Rejected { .. }
                | LinkError::NotAFrame { .. }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dialect_has_every_message_the_daemon_uses() {
        use mavlink::Message;
        for name in [
            "HEARTBEAT",
            "GLOBAL_POSITION_INT",
            "ATTITUDE",
            "MISSION_COUNT",
            "MISSION_REQUEST_LIST",
            "MISSION_REQUEST_INT",
            "MISSION_REQUEST",
            "MISSION_ITEM_INT",
            "MISSION_ITEM",
            "MISSION_ACK",
            "MISSION_CURRENT",
            "MISSION_ITEM_REACHED",
            "MISSION_CLEAR_ALL",
            "MISSION_SET_CURRENT",
            "ADSB_VEHICLE",
            "UTM_GLOBAL_POSITION",
            "COLLISION",
            "SET_POSITION_TARGET_LOCAL_NED",
            "POSITION_TARGET_LOCAL_NED",
            "SET_MODE",
            "COMMAND_LONG",
            "COMMAND_ACK",
            "STATUSTEXT",
        ] {
            let id = MavMessage::message_id_from_name(name);
            assert!(id.is_some_and(frame::is_known), "{name} missing");
        }
    }

    #[test]
    fn backoff_doubles_up_to_its_cap() {
        let b = Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_millis(700),
        };
        let waits: Vec<u128> = (0..6).map(|n| b.delay(n).as_millis()).collect();
        assert_eq!(waits, [0, 100, 200, 400, 700, 700]);
        assert_eq!(b.delay(u32::MAX), b.max);
    }

    #[test]
    fn signing_debug_hides_the_key() {
        let s = Signing {
            key: [0xAB; 32],
            link_id: 3,
            require: true,
        };
        let text = format!("{s:?}");
        assert!(!text.contains("171") && !text.to_lowercase().contains("ab, "));
        assert!(text.contains("redacted"));
    }
}
