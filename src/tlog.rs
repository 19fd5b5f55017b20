//! `.tlog` files: the telemetry log format of MAVProxy, QGroundControl and
//! Mission Planner, read and written.
//!
//! A tlog is a plain sequence of records, each an 8-byte big-endian count of
//! microseconds since the Unix epoch followed by one raw MAVLink 1 or 2 frame,
//! with nothing before, between or after. [`TlogWriter`] writes exactly that,
//! so its files open in pymavlink's `mavlogdump.py` and in MAVProxy.
//! [`TlogReader`] reads real-world files, which are not always that clean:
//!
//! | what the file holds | what the reader does | counted in [`TlogStats`] |
//! | --- | --- | --- |
//! | a record whose frame checks out | yields it | `frames_read`, `mavlink1` / `mavlink2` |
//! | a frame with a wrong checksum, in step with its neighbours | skips the frame | `bad_crc` |
//! | a frame whose message id the dialect does not know, in step | skips it | `unknown_id` |
//! | a frame that checks out but whose payload the dialect refuses (an enum value it lacks) | skips it | `undecodable` |
//! | bytes that belong to no record | resynchronises on the next checked frame | `skipped_bytes` |
//! | a last record cut short | stops | `truncated_tail` (its bytes) |
//!
//! "In step" means the next record starts right after the frame (its
//! timestamp is followed by a magic byte, or the file ends there): only then is
//! a frame that cannot be checked trusted to be a frame rather than garbage
//! that happens to contain `0xFE` or `0xFD`. After garbage, the reader locks
//! on again only at a frame whose checksum is valid, and takes the 8 bytes in
//! front of it as its timestamp.
//!
//! Units: timestamps in microseconds since 1970-01-01T00:00:00Z, as written.
//! The dialect is ardupilotmega (which includes common), as in
//! [`crate::link`].
//!
//! Known limitations:
//! - [`TlogReader::open`] reads the whole file into memory (an hour of a busy
//!   link is tens of megabytes).
//! - Garbage inserted between a record's timestamp and its frame makes the
//!   reader take the last 8 garbage bytes as the timestamp; timestamps are not
//!   checked for plausibility or order, because real logs jump (a ground
//!   station's clock being set) and the caller decides what a jump means.
//! - A frame with a bad checksum or an unknown id that directly follows
//!   garbage is counted as skipped bytes, not as `bad_crc` / `unknown_id`:
//!   nothing anchors it.
//! - A record cut short in mid-file whose announced end happens to look in
//!   step, and that runs into a record which is itself damaged, is counted as
//!   one `bad_crc` (an intact record it runs into is found and kept).
//! - Signatures of signed MAVLink 2 frames are not verified (a log has no key);
//!   they are counted in `signed`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use mavlink::Message;
use thiserror::Error;

use crate::link::frame::{self, Checksum, Scan};
use crate::link::{MavHeader, MavMessage, MavlinkVersion};

/// Length of a record's timestamp.
pub const TIMESTAMP_LEN: usize = 8;

/// A tlog that cannot be opened, read or written.
#[derive(Debug, Error)]
pub enum TlogError {
    /// The file could not be opened, read, written or flushed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// Writing to a sink that is not a named file failed.
    #[error("writing tlog: {0}")]
    Write(#[source] std::io::Error),
    /// A message that has no frame in the requested MAVLink version.
    #[error("cannot write message: {0}")]
    Encode(#[from] frame::EncodeError),
    /// The bytes given to [`TlogWriter::write_frame`] are not one whole frame.
    #[error("not one complete MAVLink frame ({len} bytes): {reason}")]
    NotAFrame {
        /// Length of what was given.
        len: usize,
        /// What is wrong with it.
        reason: &'static str,
    },
}

/// Microseconds since the Unix epoch now, the tlog's clock.
///
/// A system clock set before 1970 gives 0 rather than an error: a tlog record
/// is still worth writing with a wrong time.
pub fn unix_time_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// Appends records to a tlog.
///
/// Buffered: call [`TlogWriter::flush`] before the file is read by someone
/// else (dropping the writer flushes too, but silently ignores errors).
#[derive(Debug)]
pub struct TlogWriter<W: Write = BufWriter<File>> {
    out: W,
    path: Option<PathBuf>,
    frames: u64,
}

impl TlogWriter<BufWriter<File>> {
    /// Creates (or truncates) the file at `path`.
    pub fn create(path: impl AsRef<Path>) -> Result<Self, TlogError> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| TlogError::Io {
            path: path.clone(),
            source,
        })?;
        Ok(Self {
            out: BufWriter::new(file),
            path: Some(path),
            frames: 0,
        })
    }
}

impl<W: Write> TlogWriter<W> {
    /// Writes records to any byte sink (a `Vec<u8>` in tests).
    pub fn new(out: W) -> Self {
        Self {
            out,
            path: None,
            frames: 0,
        }
    }

    /// Appends one record: `timestamp_us` (µs since the Unix epoch) and one raw frame.
    ///
    /// The frame must be exactly one complete MAVLink 1 or 2 frame, magic byte
    /// first; anything else would make the rest of the file unreadable to
    /// pymavlink, so it is refused and nothing is written. The checksum is not
    /// checked: a log records what was on the wire.
    pub fn write_frame(&mut self, timestamp_us: u64, frame_bytes: &[u8]) -> Result<(), TlogError> {
        let refuse = |reason| TlogError::NotAFrame {
            len: frame_bytes.len(),
            reason,
        };
        match frame::scan(frame_bytes) {
            Scan::Frame(layout) if layout.len == frame_bytes.len() => {}
            Scan::Frame(_) => return Err(refuse("bytes after the frame")),
            Scan::Incomplete { .. } => return Err(refuse("cut short")),
            Scan::NotAFrame => return Err(refuse("no MAVLink magic byte or unknown flags")),
        }
        self.out
            .write_all(&timestamp_us.to_be_bytes())
            .and_then(|()| self.out.write_all(frame_bytes))
            .map_err(|e| self.io_error(e))?;
        self.frames += 1;
        Ok(())
    }

    /// Serializes `message` as one unsigned frame of `version` and appends it.
    pub fn write_message(
        &mut self,
        timestamp_us: u64,
        version: MavlinkVersion,
        header: MavHeader,
        message: &MavMessage,
    ) -> Result<(), TlogError> {
        let bytes = frame::encode(version, header, message)?;
        self.write_frame(timestamp_us, &bytes)
    }

    /// Pushes buffered records to the sink.
    pub fn flush(&mut self) -> Result<(), TlogError> {
        self.out.flush().map_err(|e| self.io_error(e))
    }

    /// Records written so far.
    pub fn frames_written(&self) -> u64 {
        self.frames
    }

    /// The file path, for writers made by [`TlogWriter::create`].
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// Flushes and returns the sink.
    pub fn into_inner(mut self) -> Result<W, TlogError> {
        self.flush()?;
        Ok(self.out)
    }

    fn io_error(&self, source: std::io::Error) -> TlogError {
        match &self.path {
            Some(path) => TlogError::Io {
                path: path.clone(),
                source,
            },
            None => TlogError::Write(source),
        }
    }
}

/// One message read from a tlog.
#[derive(Debug, Clone, PartialEq)]
pub struct TlogEntry {
    /// The record's timestamp, µs since the Unix epoch.
    pub timestamp_us: u64,
    /// Wire version of the frame.
    pub version: MavlinkVersion,
    /// Sender and sequence number.
    pub header: MavHeader,
    /// The decoded message.
    pub message: MavMessage,
    /// The frame carried a (not verified) MAVLink 2 signature.
    pub signed: bool,
    /// Where the raw frame lies in the reader's buffer: see [`TlogReader::frame_bytes`].
    pub frame: Range<usize>,
}

/// What a [`TlogReader`] has met so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct TlogStats {
    /// Messages decoded and yielded.
    pub frames_read: u64,
    /// Of those, MAVLink 1 frames.
    pub mavlink1: u64,
    /// Of those, MAVLink 2 frames.
    pub mavlink2: u64,
    /// Of those, frames carrying a MAVLink 2 signature.
    pub signed: u64,
    /// Frames of a known message whose checksum does not match.
    pub bad_crc: u64,
    /// Well-formed frames whose message id the dialect does not know.
    pub unknown_id: u64,
    /// Frames whose checksum is valid but whose payload the dialect refuses.
    pub undecodable: u64,
    /// Bytes that belong to no record (garbage between records).
    pub skipped_bytes: u64,
    /// Bytes of a final record cut short (0 when the file ends cleanly).
    pub truncated_tail: u64,
}

impl TlogStats {
    /// Frames that were recognised as frames but not yielded.
    pub fn frames_dropped(&self) -> u64 {
        self.bad_crc + self.unknown_id + self.undecodable
    }
}

/// Reads the records of a tlog held in memory, in file order.
///
/// An [`Iterator`] of [`TlogEntry`]; [`TlogReader::stats`] tells what was
/// skipped and why. Never panics on any input. Cloning shares the bytes, so
/// a clone for a second pass over a big file is cheap.
#[derive(Debug, Clone)]
pub struct TlogReader {
    // An `Arc` of the `Vec` itself, not `Arc<[u8]>`, so that taking the
    // file's bytes costs no copy either.
    data: Arc<Vec<u8>>,
    pos: usize,
    stats: TlogStats,
}

/// What one record position holds.
enum Record {
    /// A frame to yield (or to count as undecodable).
    Good(frame::FrameLayout),
    /// A whole frame that cannot be used, with the counter to bump.
    Dropped(frame::FrameLayout, Drop),
    /// A frame start whose announced length runs past the end of the data.
    Truncated,
    /// Nothing that could be a frame.
    Garbage,
}

#[derive(Clone, Copy)]
enum Drop {
    BadCrc,
    UnknownId,
}

impl TlogReader {
    /// Reads the whole file at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, TlogError> {
        let path = path.as_ref();
        let data = std::fs::read(path).map_err(|source| TlogError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Self::from_bytes(data))
    }

    /// Reads records from bytes already in memory.
    pub fn from_bytes(data: Vec<u8>) -> Self {
        Self {
            data: Arc::new(data),
            pos: 0,
            stats: TlogStats::default(),
        }
    }

    /// Length of the whole input, bytes, however much has been read.
    pub fn byte_len(&self) -> u64 {
        self.data.len() as u64
    }

    /// What was read and skipped so far (complete once the iterator is exhausted).
    pub fn stats(&self) -> &TlogStats {
        &self.stats
    }

    /// The raw frame of an entry this reader yielded, e.g. to send it on as recorded.
    ///
    /// Empty when `entry` came from another reader whose buffer was longer.
    pub fn frame_bytes(&self, entry: &TlogEntry) -> &[u8] {
        self.data.get(entry.frame.clone()).unwrap_or(&[])
    }

    /// Reads every remaining entry, returning them with the final statistics.
    pub fn read_all(mut self) -> (Vec<TlogEntry>, TlogStats) {
        let entries = self.by_ref().collect();
        (entries, self.stats)
    }

    /// Classifies the frame whose magic byte is at `at`.
    fn record_at(&self, at: usize) -> Record {
        let Some(bytes) = self.data.get(at..) else {
            return Record::Garbage;
        };
        match frame::scan(bytes) {
            Scan::NotAFrame => Record::Garbage,
            Scan::Incomplete { .. } => Record::Truncated,
            Scan::Frame(layout) => match frame::check(bytes, &layout) {
                Checksum::Valid => Record::Good(layout),
                Checksum::Bad => Record::Dropped(layout, Drop::BadCrc),
                Checksum::UnknownId => Record::Dropped(layout, Drop::UnknownId),
            },
        }
    }

    /// Whether a record can start at `at`: the data ends there, or what follows
    /// is cut short, or there is a magic byte after the timestamp.
    fn in_step(&self, at: usize) -> bool {
        match self.data.get(at + TIMESTAMP_LEN) {
            None => true,
            Some(&b) => b == frame::MAGIC_V1 || b == frame::MAGIC_V2,
        }
    }

    /// Start of the next record after `from` whose frame checks out.
    fn resync(&self, from: usize) -> Option<usize> {
        self.resync_before(from, self.data.len())
    }

    /// [`Self::resync`] for a frame whose magic byte lies before `end`.
    fn resync_before(&self, from: usize, end: usize) -> Option<usize> {
        let end = end.min(self.data.len());
        let mut at = from + 1 + TIMESTAMP_LEN;
        while at < end {
            let rest = &self.data[at..end];
            let next = rest
                .iter()
                .position(|&b| b == frame::MAGIC_V1 || b == frame::MAGIC_V2)?;
            at += next;
            if let Record::Good(_) = self.record_at(at) {
                return Some(at - TIMESTAMP_LEN);
            }
            at += 1;
        }
        None
    }

    /// The timestamp of the record starting at `start`.
    fn timestamp(&self, start: usize) -> u64 {
        let mut ts = [0u8; TIMESTAMP_LEN];
        if let Some(bytes) = self.data.get(start..start + TIMESTAMP_LEN) {
            ts.copy_from_slice(bytes);
        }
        u64::from_be_bytes(ts)
    }

    /// Skips from `self.pos` to the next good record, or to the end.
    fn skip_garbage(&mut self, truncated_here: bool) {
        match self.resync(self.pos) {
            Some(next) => {
                self.stats.skipped_bytes += (next - self.pos) as u64;
                self.pos = next;
            }
            None => {
                let rest = (self.data.len() - self.pos) as u64;
                if truncated_here {
                    self.stats.truncated_tail += rest;
                } else {
                    self.stats.skipped_bytes += rest;
                }
                self.pos = self.data.len();
            }
        }
    }
}

impl Iterator for TlogReader {
    type Item = TlogEntry;

    fn next(&mut self) -> Option<TlogEntry> {
        while self.pos < self.data.len() {
            let start = self.pos;
            let magic_at = start + TIMESTAMP_LEN;
            if magic_at >= self.data.len() {
                // Not even a timestamp and a magic byte left.
                self.stats.truncated_tail += (self.data.len() - start) as u64;
                self.pos = self.data.len();
                break;
            }
            match self.record_at(magic_at) {
                Record::Good(layout) => {
                    let range = magic_at..magic_at + layout.len;
                    self.pos = range.end;
                    let bytes = &self.data[range.clone()];
                    match frame::decode(bytes, &layout) {
                        Ok(message) => {
                            self.stats.frames_read += 1;
                            match layout.version {
                                MavlinkVersion::V1 => self.stats.mavlink1 += 1,
                                MavlinkVersion::V2 => self.stats.mavlink2 += 1,
                            }
                            if layout.signed {
                                self.stats.signed += 1;
                            }
                            debug_assert_eq!(message.message_id(), layout.message_id);
                            return Some(TlogEntry {
                                timestamp_us: self.timestamp(start),
                                version: layout.version,
                                header: layout.header,
                                message,
                                signed: layout.signed,
                                frame: range,
                            });
                        }
                        Err(_) => self.stats.undecodable += 1,
                    }
                }
                // A frame that fails its check but is followed in step is
                // taken as a damaged frame, unless a frame that checks out
                // starts inside it: then it was a record cut short running
                // into that one, which is kept.
                Record::Dropped(layout, why)
                    if self.in_step(magic_at + layout.len)
                        && self.resync_before(start, magic_at + layout.len).is_none() =>
                {
                    self.pos = magic_at + layout.len;
                    match why {
                        Drop::BadCrc => self.stats.bad_crc += 1,
                        Drop::UnknownId => self.stats.unknown_id += 1,
                    }
                }
                Record::Dropped(..) | Record::Garbage => self.skip_garbage(false),
                Record::Truncated => self.skip_garbage(true),
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_and_tiny_inputs_yield_nothing_and_do_not_panic() {
        for len in 0..40 {
            let data: Vec<u8> = (0..len).map(|i| (i * 37 % 256) as u8).collect();
            let (entries, stats) = TlogReader::from_bytes(data).read_all();
            assert!(entries.is_empty());
            assert_eq!(stats.skipped_bytes + stats.truncated_tail, len as u64);
        }
    }

    /// A real record of each version cut at every length, alone, after
    /// garbage that holds false magic bytes, and before a whole record:
    /// the cut record is never yielded, every byte is accounted for, and
    /// the whole record after it is still found.
    #[test]
    fn cut_records_are_accounted_for_and_do_not_hide_the_next() {
        use crate::link::dialect::GLOBAL_POSITION_INT_DATA;

        const T: u64 = 1_700_000_000_000_000;
        let message = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: 123_456,
            lat: 473_977_420,
            lon: 85_455_940,
            alt: 488_000,
            relative_alt: 30_000,
            vx: 1_500,
            vy: -200,
            vz: 10,
            hdg: 35_000,
        });
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 42,
        };
        // Position 8 is no magic byte, so the reader resynchronises and
        // meets the false magic bytes after it.
        let false_magic: &[u8] = &[
            b'n', b'o', b'i', b's', b'e', 0, 0, 0, 0, 0xFD, 5, 0, 0, 0xFE, 3,
        ];
        for version in [MavlinkVersion::V1, MavlinkVersion::V2] {
            let mut record = T.to_be_bytes().to_vec();
            record.extend_from_slice(&frame::encode(version, header, &message).unwrap());
            let whole = record.len();
            for garbage in [&b""[..], b"noise", false_magic] {
                for follow in [false, true] {
                    for cut in 0..=whole {
                        let mut data = garbage.to_vec();
                        data.extend_from_slice(&record[..cut]);
                        if follow {
                            data.extend_from_slice(&record);
                        }
                        let len = data.len() as u64;
                        let (entries, stats) = TlogReader::from_bytes(data).read_all();
                        let case = format!(
                            "{version:?}, {} bytes of garbage, cut at {cut} of {whole}, followed: {follow}",
                            garbage.len()
                        );
                        let expected = usize::from(cut == whole) + usize::from(follow);
                        // Even where a cut record's announced end lands, by
                        // chance, in step inside the record after it, that
                        // record is found.
                        assert_eq!(stats.frames_dropped(), 0, "{case}: {stats:?}");
                        assert_eq!(entries.len(), expected, "{case}: {stats:?}");
                        for e in &entries {
                            assert_eq!(
                                (e.timestamp_us, e.version, &e.message),
                                (T, version, &message),
                                "{case}"
                            );
                        }
                        assert_eq!(stats.frames_read, entries.len() as u64, "{case}");
                        let read = (whole * entries.len()) as u64;
                        assert_eq!(
                            stats.skipped_bytes + stats.truncated_tail + read,
                            len,
                            "{case}: {stats:?}"
                        );
                        if garbage.is_empty() && !follow && cut < whole {
                            assert_eq!(stats.truncated_tail, cut as u64, "{case}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn writer_refuses_what_is_not_one_frame() {
        let mut w = TlogWriter::new(Vec::new());
        assert!(w.write_frame(1, &[]).is_err());
        assert!(w.write_frame(1, &[0xFD, 9, 0]).is_err());
        assert!(w.write_frame(1, b"hello").is_err());
        assert_eq!(w.frames_written(), 0);
        assert!(w.into_inner().unwrap().is_empty());
    }
}
