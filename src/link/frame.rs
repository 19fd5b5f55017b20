//! Raw MAVLink frames: header layout, checksum, encode and decode.
//!
//! The `mavlink` crate's readers find frames in a byte stream but skip
//! everything they cannot use without saying so. The tlog reader and the
//! link's raw-frame checks need to know *why* a candidate was refused (a bad
//! checksum, a message id the dialect does not know, a frame cut short), so
//! this module parses the two header layouts itself and asks the dialect only
//! for what it alone knows: each message's `CRC_EXTRA` byte and the payload
//! decoder.
//!
//! Layouts (all multi-byte fields little-endian):
//!
//! | version | bytes |
//! | --- | --- |
//! | MAVLink 1 | `0xFE` len seq sys comp msgid(1) payload(len) crc(2) |
//! | MAVLink 2 | `0xFD` len incompat compat seq sys comp msgid(3) payload(len) crc(2) [signature(13) when `incompat & 0x01`] |
//!
//! The checksum is CRC-16/MCRF4XX over everything after the magic byte up to
//! the checksum, followed by the message's `CRC_EXTRA`. MAVLink 2 senders cut
//! trailing zero bytes off the payload; [`decode`] pads them back.
//!
//! Known limitations: only the signing incompatibility flag is understood. The
//! crate's own 32-bit system id extension (`incompat & 0x02`) is not part of
//! the MAVLink standard, pymavlink refuses it, and so do we.

use std::ops::Range;

use mavlink::error::ParserError;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, Message, calculate_crc};
use thiserror::Error;

use super::{MavHeader, MavMessage, MavlinkVersion};

/// First byte of a MAVLink 1 frame.
pub const MAGIC_V1: u8 = 0xFE;
/// First byte of a MAVLink 2 frame.
pub const MAGIC_V2: u8 = 0xFD;
/// MAVLink 1 header length, magic byte included.
pub const V1_HEADER_LEN: usize = 6;
/// MAVLink 2 header length, magic byte included.
pub const V2_HEADER_LEN: usize = 10;
/// Checksum length.
pub const CHECKSUM_LEN: usize = 2;
/// MAVLink 2 signature length (link id, 48-bit timestamp, 48-bit signature).
pub const SIGNATURE_LEN: usize = 13;
/// MAVLink 2 incompatibility flag: the frame carries a signature.
pub const IFLAG_SIGNED: u8 = 0x01;

/// Where the parts of one frame lie, read from its header alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLayout {
    /// Wire version, from the magic byte.
    pub version: MavlinkVersion,
    /// Total frame length in bytes, signature included.
    pub len: usize,
    /// Payload length in bytes as sent (MAVLink 2 payloads may be truncated).
    pub payload_len: usize,
    /// Message id (8 bits in MAVLink 1, 24 bits in MAVLink 2).
    pub message_id: u32,
    /// Sender and sequence number.
    pub header: MavHeader,
    /// The MAVLink 2 signature flag is set.
    pub signed: bool,
}

impl FrameLayout {
    /// Byte range of the payload within the frame.
    pub fn payload_range(&self) -> Range<usize> {
        let start = self.header_len();
        start..start + self.payload_len
    }

    /// Offset of the checksum within the frame.
    pub fn checksum_offset(&self) -> usize {
        self.header_len() + self.payload_len
    }

    fn header_len(&self) -> usize {
        match self.version {
            MavlinkVersion::V1 => V1_HEADER_LEN,
            MavlinkVersion::V2 => V2_HEADER_LEN,
        }
    }
}

/// What the bytes at the start of a buffer are, judged by the header alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scan {
    /// A complete frame by its header (its checksum is not checked yet).
    Frame(FrameLayout),
    /// A plausible frame start, but the buffer ends first.
    Incomplete {
        /// Frame length the header announces, when enough of it was there to say.
        needed: Option<usize>,
    },
    /// No magic byte, or a MAVLink 2 incompatibility flag we do not understand.
    NotAFrame,
}

/// Reads the frame header at the start of `bytes`.
pub fn scan(bytes: &[u8]) -> Scan {
    let Some(&magic) = bytes.first() else {
        return Scan::Incomplete { needed: None };
    };
    let (version, header_len) = match magic {
        MAGIC_V1 => (MavlinkVersion::V1, V1_HEADER_LEN),
        MAGIC_V2 => (MavlinkVersion::V2, V2_HEADER_LEN),
        _ => return Scan::NotAFrame,
    };
    if version == MavlinkVersion::V2 {
        match bytes.get(2) {
            Some(flags) if flags & !IFLAG_SIGNED != 0 => return Scan::NotAFrame,
            Some(_) => {}
            None => return Scan::Incomplete { needed: None },
        }
    }
    if bytes.len() < header_len {
        return Scan::Incomplete { needed: None };
    }
    let payload_len = usize::from(bytes[1]);
    let layout = match version {
        MavlinkVersion::V1 => FrameLayout {
            version,
            len: V1_HEADER_LEN + payload_len + CHECKSUM_LEN,
            payload_len,
            message_id: u32::from(bytes[5]),
            header: MavHeader {
                sequence: bytes[2],
                system_id: u32::from(bytes[3]),
                component_id: bytes[4],
            },
            signed: false,
        },
        MavlinkVersion::V2 => {
            let signed = bytes[2] & IFLAG_SIGNED != 0;
            FrameLayout {
                version,
                len: V2_HEADER_LEN
                    + payload_len
                    + CHECKSUM_LEN
                    + if signed { SIGNATURE_LEN } else { 0 },
                payload_len,
                message_id: u32::from_le_bytes([bytes[7], bytes[8], bytes[9], 0]),
                header: MavHeader {
                    sequence: bytes[4],
                    system_id: u32::from(bytes[5]),
                    component_id: bytes[6],
                },
                signed,
            }
        }
    };
    if bytes.len() < layout.len {
        return Scan::Incomplete {
            needed: Some(layout.len),
        };
    }
    Scan::Frame(layout)
}

/// The verdict on a complete frame's checksum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Checksum {
    /// The checksum matches the dialect's definition of the message.
    Valid,
    /// The dialect knows the message id but the checksum does not match: a
    /// corrupted frame, or a sender built from a different definition.
    Bad,
    /// The dialect does not know the message id, so its `CRC_EXTRA` and
    /// hence the checksum cannot be checked.
    UnknownId,
}

/// Checks the checksum of the frame `layout` describes; `bytes` starts at its magic byte.
///
/// `bytes` must hold at least `layout.len` bytes, as [`scan`] guarantees.
pub fn check(bytes: &[u8], layout: &FrameLayout) -> Checksum {
    let Some(extra) = extra_crc(layout.message_id) else {
        return Checksum::UnknownId;
    };
    let at = layout.checksum_offset();
    let (Some(body), Some(sent)) = (bytes.get(1..at), bytes.get(at..at + CHECKSUM_LEN)) else {
        return Checksum::Bad;
    };
    if calculate_crc(body, extra) == u16::from_le_bytes([sent[0], sent[1]]) {
        Checksum::Valid
    } else {
        Checksum::Bad
    }
}

/// The dialect's `CRC_EXTRA` for a message id, or `None` when it does not know the id.
pub fn extra_crc(message_id: u32) -> Option<u8> {
    // The generated `extra_crc` answers 0 for unknown ids, which is also a
    // legal CRC_EXTRA, so ask whether the id exists first.
    is_known(message_id).then(|| MavMessage::extra_crc(message_id))
}

/// Whether the dialect (ardupilotmega, which includes common) defines this message id.
pub fn is_known(message_id: u32) -> bool {
    MavMessage::default_message_from_id(message_id).is_some()
}

/// Decodes the payload of a checked frame.
///
/// Errors when the id is unknown or a field holds a value outside its enum
/// (the generated code refuses those; pymavlink does not).
pub fn decode(bytes: &[u8], layout: &FrameLayout) -> Result<MavMessage, ParserError> {
    let payload = bytes
        .get(layout.payload_range())
        .ok_or(ParserError::InvalidPayloadSize {
            id: layout.message_id,
            maximum: bytes.len(),
            actual: layout.payload_len,
        })?;
    MavMessage::parse(layout.version, layout.message_id, payload)
}

/// A message that cannot be put in a frame of the requested version.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EncodeError {
    /// MAVLink 1 carries 8-bit message ids only.
    #[error("message {name} (id {id}) has no MAVLink 1 form: ids above 255 need MAVLink 2")]
    IdTooLargeForV1 {
        /// Message name.
        name: &'static str,
        /// Message id.
        id: u32,
    },
    /// Standard MAVLink has 8-bit system ids.
    #[error("system id {0} is outside 0..=255")]
    SystemIdTooLarge(u32),
}

/// Serializes `message` into one unsigned frame of `version`.
///
/// MAVLink 2 payloads come out zero-truncated as the protocol asks; MAVLink 1
/// payloads carry the base fields only (no extensions).
pub fn encode(
    version: MavlinkVersion,
    header: MavHeader,
    message: &MavMessage,
) -> Result<Vec<u8>, EncodeError> {
    if header.system_id > u32::from(u8::MAX) {
        return Err(EncodeError::SystemIdTooLarge(header.system_id));
    }
    match version {
        MavlinkVersion::V1 => {
            let id = message.message_id();
            if id > u32::from(u8::MAX) {
                return Err(EncodeError::IdTooLargeForV1 {
                    name: message.message_name(),
                    id,
                });
            }
            let mut raw = MAVLinkV1MessageRaw::new();
            raw.serialize_message(header, message);
            Ok(raw.raw_bytes().to_vec())
        }
        MavlinkVersion::V2 => {
            let mut raw = MAVLinkV2MessageRaw::new();
            raw.serialize_message(header, message);
            Ok(raw.raw_bytes().to_vec())
        }
    }
}

/// Hands every frame with a valid checksum in `datagram` to `frame_found`
/// (its bytes, magic byte to signature, and layout) and returns how many
/// bytes were not part of one: garbage, frames cut short, unknown ids, bad
/// checksums.
///
/// This is what the link does with each UDP datagram, and what the fuzz
/// target and the robustness tests drive. See [`split_datagram_counted`] for
/// why its cost is linear in the datagram's length.
pub fn split_datagram(datagram: &[u8], frame_found: impl FnMut(&[u8], FrameLayout)) -> usize {
    split_datagram_counted(datagram, frame_found).discarded
}

/// What splitting one datagram found and what it cost.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Split {
    /// Bytes that were not part of a valid frame.
    pub discarded: usize,
    /// Frames handed out.
    pub frames: usize,
    /// Candidates whose checksum was computed.
    pub checksums: usize,
    /// Bytes run through the checksum, over all candidates.
    pub checksum_bytes: usize,
    /// The checksum budget ran out and the rest of the datagram was
    /// discarded unread.
    pub budget_exhausted: bool,
}

/// Checksum work allowed per datagram, as a multiple of its length (plus one
/// largest frame). Valid frames cost their own length once; only garbage
/// made to look like frame after frame comes near this.
pub const CHECKSUM_BUDGET_FACTOR: usize = 4;

/// [`split_datagram`], saying how much checksum work it did.
///
/// A candidate that fails is skipped one byte at a time, because a real
/// frame may start inside it (a length byte that happens to be `0xFD`). So
/// that this stays linear in the datagram's length, a candidate's checksum
/// (up to 280 bytes of CRC) is computed only when its header is plausible
/// ([`plausible`]: a known message id, and for MAVLink 1 the id's payload
/// length); 60 KB of `0xFE` then costs no checksum at all. Garbage built to
/// pass that test at many offsets is bounded by a budget of
/// [`CHECKSUM_BUDGET_FACTOR`] times the datagram's length: past it the rest
/// of the datagram is discarded. A datagram comes from one sender, so that
/// sender's own garbage is all the budget can cost.
pub fn split_datagram_counted(
    datagram: &[u8],
    mut frame_found: impl FnMut(&[u8], FrameLayout),
) -> Split {
    let mut split = Split::default();
    let budget = CHECKSUM_BUDGET_FACTOR
        .saturating_mul(datagram.len())
        .saturating_add(mavlink::consts::MAX_FRAME_SIZE);
    let mut at = 0;
    while let Some(rest) = datagram.get(at..).filter(|r| !r.is_empty()) {
        if let Scan::Frame(layout) = scan(rest)
            && plausible(&layout)
        {
            if split.checksum_bytes >= budget {
                split.budget_exhausted = true;
                split.discarded += rest.len();
                break;
            }
            split.checksums += 1;
            split.checksum_bytes += layout.checksum_offset();
            if check(rest, &layout) == Checksum::Valid
                && let Some(bytes) = rest.get(..layout.len)
            {
                frame_found(bytes, layout);
                split.frames += 1;
                at += layout.len;
                continue;
            }
        }
        at += 1;
        split.discarded += 1;
    }
    split
}

/// Whether a header is worth checking: the dialect knows the message id and,
/// for MAVLink 1, the payload length is the message's (MAVLink 1 carries the
/// base fields only, never truncated, never extended).
///
/// MAVLink 2 lengths are not held to the id: senders cut trailing zeros off
/// (down to one byte), and a sender built from a newer definition may send
/// extension fields this dialect lacks, which the decoder ignores.
pub fn plausible(layout: &FrameLayout) -> bool {
    let Some(bounds) = payload_bounds(layout.message_id) else {
        return false;
    };
    match layout.version {
        MavlinkVersion::V1 => layout.payload_len == usize::from(bounds.v1_len),
        MavlinkVersion::V2 => layout.payload_len >= 1,
    }
}

/// What the dialect says of one message id's payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct PayloadBounds {
    /// Payload length of the base fields (the MAVLink 1 form), bytes.
    v1_len: u8,
}

/// The payload bounds of every message the dialect defines, computed once
/// into a table indexed by message id (one load per candidate: the split
/// asks at every magic byte).
fn payload_bounds(message_id: u32) -> Option<PayloadBounds> {
    use std::sync::OnceLock;
    static TABLE: OnceLock<Vec<Option<PayloadBounds>>> = OnceLock::new();
    let table = TABLE.get_or_init(|| {
        // Every id the dialect defines is below 2^16 (the largest in
        // ardupilotmega is in the 50 000s); ids above are unknown.
        (0..=u32::from(u16::MAX))
            .map(|id| {
                let message = MavMessage::default_message_from_id(id)?;
                let mut buf = [0u8; u8::MAX as usize];
                let v1_len = message.ser(MavlinkVersion::V1, &mut buf);
                Some(PayloadBounds {
                    v1_len: u8::try_from(v1_len).unwrap_or(u8::MAX),
                })
            })
            .collect()
    });
    let index = usize::try_from(message_id).ok()?;
    table.get(index).copied().flatten()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::dialect::HEARTBEAT_DATA;

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())
    }

    fn header() -> MavHeader {
        MavHeader {
            system_id: 7,
            component_id: 8,
            sequence: 9,
        }
    }

    #[test]
    fn both_versions_round_trip() {
        for version in [MavlinkVersion::V1, MavlinkVersion::V2] {
            let bytes = encode(version, header(), &heartbeat()).unwrap();
            let Scan::Frame(layout) = scan(&bytes) else {
                panic!("not a frame: {bytes:?}");
            };
            assert_eq!(layout.version, version);
            assert_eq!(layout.len, bytes.len());
            assert_eq!(layout.header, header());
            assert_eq!(check(&bytes, &layout), Checksum::Valid);
            assert_eq!(decode(&bytes, &layout).unwrap(), heartbeat());
        }
    }

    #[test]
    fn a_flipped_bit_fails_the_checksum() {
        let mut bytes = encode(MavlinkVersion::V2, header(), &heartbeat()).unwrap();
        bytes[V2_HEADER_LEN] ^= 0x10;
        let Scan::Frame(layout) = scan(&bytes) else {
            panic!("not a frame");
        };
        assert_eq!(check(&bytes, &layout), Checksum::Bad);
    }

    #[test]
    fn short_input_is_incomplete_and_foreign_flags_are_refused() {
        let bytes = encode(MavlinkVersion::V2, header(), &heartbeat()).unwrap();
        assert_eq!(scan(&bytes[..1]), Scan::Incomplete { needed: None });
        assert_eq!(
            scan(&bytes[..bytes.len() - 1]),
            Scan::Incomplete {
                needed: Some(bytes.len())
            }
        );
        let mut sysid32 = bytes.clone();
        sysid32[2] = 0x02;
        assert_eq!(scan(&sysid32), Scan::NotAFrame);
        assert_eq!(scan(&[0x00, 0xFD]), Scan::NotAFrame);
    }

    #[test]
    fn unknown_ids_are_reported_as_such() {
        assert!(is_known(0));
        assert!(!is_known(0x00FF_FFFF));
        assert_eq!(extra_crc(0x00FF_FFFF), None);
    }

    #[test]
    fn every_known_message_decodes_any_payload_without_panicking() {
        // The generated decoders are the one place network bytes meet code we
        // did not write: feed each one every payload length with noise.
        let mut state = 0x9E37_79B9_u32;
        let mut noise = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state as u8
        };
        let mut known = 0;
        for id in 0..=u32::from(u16::MAX) {
            if !is_known(id) {
                continue;
            }
            known += 1;
            for len in 0..=255usize {
                let payload: Vec<u8> = (0..len).map(|_| noise()).collect();
                for version in [MavlinkVersion::V1, MavlinkVersion::V2] {
                    let _ = MavMessage::parse(version, id, &payload);
                }
            }
        }
        assert!(known > 300, "only {known} known ids");
    }

    #[test]
    fn sixty_kilobytes_of_0xfe_cost_no_checksum() {
        // Every byte is a MAVLink 1 frame start announcing 254 bytes of
        // message 254 (DEBUG, 9 bytes): the old split ran a checksum over
        // ~260 bytes at each of the 60 000 offsets.
        let datagram = vec![MAGIC_V1; 60_000];
        let split = split_datagram_counted(&datagram, |_, _| panic!("no frame here"));
        assert_eq!(split.checksums, 0);
        assert_eq!(split.discarded, 60_000);
        assert!(!split.budget_exhausted);
        // A real frame after it is still found.
        let mut datagram = datagram;
        datagram.extend(encode(MavlinkVersion::V1, header(), &heartbeat()).unwrap());
        let split = split_datagram_counted(&datagram, |_, layout| {
            assert_eq!(layout.header, header());
        });
        assert_eq!(
            (split.frames, split.checksums, split.discarded),
            (1, 1, 60_000)
        );
    }

    /// Garbage made to pass the header test at every tenth byte: MAVLink 2
    /// heartbeat headers announcing 255-byte payloads, checksums wrong.
    fn plausible_garbage(len: usize) -> Vec<u8> {
        let candidate = [MAGIC_V2, 0xFF, 0, 0, 0, 1, 1, 0, 0, 0];
        candidate.iter().copied().cycle().take(len).collect()
    }

    #[test]
    fn checksum_work_is_linear_in_the_datagram_even_for_plausible_garbage() {
        for len in [600, 6_000, 60_000] {
            let datagram = plausible_garbage(len);
            let split = split_datagram_counted(&datagram, |_, _| panic!("no frame here"));
            assert_eq!(split.discarded, len);
            assert!(split.checksums > 0);
            let bound = CHECKSUM_BUDGET_FACTOR * len + 2 * mavlink::consts::MAX_FRAME_SIZE;
            assert!(
                split.checksum_bytes <= bound,
                "{len} bytes: {} bytes of checksum > {bound}",
                split.checksum_bytes
            );
        }
        // Unbounded, a candidate every 10 bytes at ~265 bytes each would be
        // 26 times the datagram: the budget is what stopped it.
        assert!(split_datagram_counted(&plausible_garbage(60_000), |_, _| {}).budget_exhausted);
    }

    #[test]
    fn valid_frames_cost_their_own_length_once() {
        let one = encode(MavlinkVersion::V2, header(), &heartbeat()).unwrap();
        let datagram: Vec<u8> = one.iter().copied().cycle().take(one.len() * 100).collect();
        let split = split_datagram_counted(&datagram, |_, _| {});
        assert_eq!(
            (split.frames, split.checksums, split.discarded),
            (100, 100, 0)
        );
        assert!(split.checksum_bytes < datagram.len());
    }

    #[test]
    fn a_mavlink1_frame_of_the_wrong_length_for_its_id_is_not_a_candidate() {
        let mut bytes = encode(MavlinkVersion::V1, header(), &heartbeat()).unwrap();
        let Scan::Frame(layout) = scan(&bytes) else {
            panic!("not a frame");
        };
        assert!(plausible(&layout));
        // The same heartbeat announced one byte longer, checksum fixed up.
        bytes[1] += 1;
        bytes.insert(V1_HEADER_LEN + 9, 0);
        let crc = calculate_crc(&bytes[1..V1_HEADER_LEN + 10], extra_crc(0).unwrap());
        bytes.truncate(V1_HEADER_LEN + 10);
        bytes.extend(crc.to_le_bytes());
        let Scan::Frame(layout) = scan(&bytes) else {
            panic!("not a frame");
        };
        assert_eq!(check(&bytes, &layout), Checksum::Valid);
        assert!(!plausible(&layout));
        // Truncated MAVLink 2 payloads are plausible down to one byte.
        let zeros = MavMessage::ATTITUDE(crate::link::dialect::ATTITUDE_DATA::default());
        let v2 = encode(MavlinkVersion::V2, header(), &zeros).unwrap();
        let Scan::Frame(layout) = scan(&v2) else {
            panic!("not a frame");
        };
        assert_eq!(layout.payload_len, 1);
        assert!(plausible(&layout));
    }

    #[test]
    fn the_bounds_table_knows_exactly_the_dialects_ids() {
        for id in 0..=u32::from(u16::MAX) {
            assert_eq!(payload_bounds(id).is_some(), is_known(id), "id {id}");
        }
        for id in [0x1_0000, 0x12_3456, 0xFF_FFFF] {
            assert!(!is_known(id) && payload_bounds(id).is_none());
        }
        assert_eq!(payload_bounds(0).map(|b| b.v1_len), Some(9));
    }

    #[test]
    fn v1_refuses_wide_ids() {
        let msg = MavMessage::default_message_from_id(300).unwrap();
        assert!(matches!(
            encode(MavlinkVersion::V1, header(), &msg),
            Err(EncodeError::IdTooLargeForV1 { id: 300, .. })
        ));
    }
}
