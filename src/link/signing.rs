//! MAVLink 2 message signing: our signer and verifier, with the outgoing
//! timestamp kept across restarts as the MAVLink signing guide asks.
//!
//! Timestamps are in the protocol's unit, 10 µs since 2015-01-01 00:00 UTC
//! ([`SIGNING_EPOCH_UNIX_S`]), 48 bits on the wire. Our outgoing timestamp is
//! the larger of the last one used plus one and the wall clock
//! ([`SigningClock`], injected so that tests can set it back), and a valid
//! signed frame with a later timestamp moves it forward (the guide's rules).
//!
//! Why not the crate's `SigningData`: in `mavlink-core` 0.21.0 its state is
//! private and starts at zero, so it cannot be given a restored timestamp,
//! and it reads `SystemTime` itself. We sign with the crate's
//! `MAVLinkV2MessageRaw::calculate_signature` (SHA-256 of key, frame, link id
//! and timestamp, first 6 bytes) and keep the state here.
//!
//! Persistence ([`TimestampStore`]): the timestamp is stored when the link
//! opens and again whenever the one about to be used is a
//! [`PERSIST_INTERVAL`] (one minute) past the stored one, so no timestamp
//! ever used is more than a minute ahead of the file. On start the link goes
//! on from the stored value plus that minute, or from the clock if that is
//! later: never back, even after a crash, on a companion computer that boots
//! with its clock in the past. The file is written whole and renamed into
//! place, so a power cut leaves the old value or the new one.
//!
//! Known limitations: the file is written on the sending path, once a
//! minute (a few hundred bytes of I/O, not on a timer). A failing write is
//! logged and sending goes on (a daemon that stops commanding because its
//! disk is full is worse than one that might reuse a timestamp after its
//! next restart). Incoming timestamps are checked per (link id, system,
//! component) stream in memory only; a new stream more than a minute behind
//! our timestamp is refused as stale (the crate's and the C library's rule).

use std::collections::HashMap;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{SystemTime, UNIX_EPOCH};

use mavlink::MAVLinkV2MessageRaw;
use mavlink::consts::v2::{SIGNATURE_TIMESTAMP_SIZE, SIGNATURE_VALUE_SIZE};
use tracing::{info, warn};

use super::Signing;

/// The signing epoch, 2015-01-01 00:00:00 UTC, in seconds since the Unix epoch.
pub const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;
/// Signing timestamp units per second (one unit is 10 µs).
pub const UNITS_PER_SECOND: u64 = 100_000;
/// How far the outgoing timestamp may run ahead of the stored one before it
/// is stored again, and the margin added to a restored one: one minute, the
/// MAVLink signing guide's "at least once a minute".
pub const PERSIST_INTERVAL: u64 = 60 * UNITS_PER_SECOND;
/// A new incoming stream whose first timestamp is further behind ours is
/// refused as stale: one minute.
pub const NEW_STREAM_WINDOW: u64 = 60 * UNITS_PER_SECOND;
/// Timestamps are 48 bits on the wire.
const TIMESTAMP_MASK: u64 = (1 << 48) - 1;

/// The wall clock as signing timestamps; injected so that tests can set it
/// back (as a companion computer without a real-time clock boots).
pub trait SigningClock: Send + Sync {
    /// Now, in 10 µs units since 2015-01-01 00:00 UTC (0 before then).
    fn now(&self) -> u64;
}

/// [`SigningClock`] on the system clock.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemSigningClock;

impl SigningClock for SystemSigningClock {
    fn now(&self) -> u64 {
        let since_unix = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        signing_timestamp(since_unix.as_micros())
    }
}

/// The signing timestamp of a time given in µs since the Unix epoch.
pub fn signing_timestamp(unix_us: u128) -> u64 {
    let since_2015 = unix_us.saturating_sub(u128::from(SIGNING_EPOCH_UNIX_S) * 1_000_000);
    u64::try_from(since_2015 / 10).unwrap_or(u64::MAX)
}

/// The signing timestamp of a signed MAVLink 2 frame (its 48-bit field), or
/// `None` for anything else.
pub fn frame_timestamp(frame: &[u8]) -> Option<u64> {
    if frame.first() != Some(&super::frame::MAGIC_V2)
        || frame.get(2)? & super::frame::IFLAG_SIGNED == 0
    {
        return None;
    }
    let start = frame.len().checked_sub(super::frame::SIGNATURE_LEN)? + 1;
    let bytes = frame.get(start..start + SIGNATURE_TIMESTAMP_SIZE)?;
    let mut le = [0u8; 8];
    le[..SIGNATURE_TIMESTAMP_SIZE].copy_from_slice(bytes);
    Some(u64::from_le_bytes(le))
}

/// The file that keeps the outgoing timestamp: one decimal number and a
/// newline.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TimestampStore {
    path: PathBuf,
}

impl TimestampStore {
    /// A store at `path` (nothing is read or written yet).
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self { path: path.into() }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The stored timestamp; `None` when there is no file yet. A file that
    /// holds anything but a number is an error: starting from the clock
    /// instead could reuse timestamps.
    pub fn load(&self) -> io::Result<Option<u64>> {
        let text = match std::fs::read_to_string(&self.path) {
            Ok(text) => text,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e),
        };
        text.trim().parse().map(Some).map_err(|_| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                "not a signing timestamp (remove the file only if no signed frame \
                 was sent under this key since it was written)",
            )
        })
    }

    /// Stores `timestamp`: written to a temporary file beside it, synced,
    /// and renamed over the old one. Creates the directory if need be.
    pub fn save(&self, timestamp: u64) -> io::Result<()> {
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let mut tmp = self.path.clone().into_os_string();
        tmp.push(".tmp");
        let tmp = PathBuf::from(tmp);
        {
            let mut file = std::fs::File::create(&tmp)?;
            writeln!(file, "{timestamp}")?;
            file.sync_all()?;
        }
        std::fs::rename(&tmp, &self.path)
    }
}

/// Why opening a signer failed: the timestamp file could not be read or
/// written.
#[derive(Debug)]
pub struct StoreError {
    /// The file.
    pub path: PathBuf,
    /// What the system said.
    pub source: io::Error,
}

/// The verdict on a received frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Signed, and the signature verifies with a fresh timestamp.
    Valid,
    /// Unsigned, and unsigned frames are accepted.
    UnsignedAccepted,
    /// Unsigned, and signing is required.
    UnsignedRefused,
    /// Signed, but forged, under another key, replayed or stale.
    Bad,
}

struct State {
    /// The next outgoing timestamp at least.
    next: u64,
    /// The last value stored; `None` without a store.
    stored: Option<u64>,
    /// Last timestamp seen per (link id, system, component) stream.
    streams: HashMap<(u8, u8, u8), u64>,
    /// The last store failed (logged once until it works again).
    store_failing: bool,
}

/// Signs what a link sends and checks what it receives, under one key.
pub struct Signer {
    key: [u8; 32],
    link_id: u8,
    require: bool,
    clock: Arc<dyn SigningClock>,
    store: Option<TimestampStore>,
    state: Mutex<State>,
}

impl std::fmt::Debug for Signer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Signer")
            .field("key", &"<redacted>")
            .field("link_id", &self.link_id)
            .field("require", &self.require)
            .field("store", &self.store)
            .finish_non_exhaustive()
    }
}

fn lock(m: &Mutex<State>) -> MutexGuard<'_, State> {
    // Every State is valid at any point: take it even if poisoned.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Signer {
    /// A signer for `signing`, its timestamp restored from `store` (plus
    /// [`PERSIST_INTERVAL`]) or taken from `clock`, whichever is later, and
    /// stored at once. Without a store the timestamp starts at the clock.
    pub fn open(
        signing: &Signing,
        clock: Arc<dyn SigningClock>,
        store: Option<TimestampStore>,
    ) -> Result<Signer, StoreError> {
        let now = clock.now();
        let (next, stored) = match &store {
            Some(store) => {
                let failed = |source| StoreError {
                    path: store.path().to_owned(),
                    source,
                };
                let restored = store.load().map_err(failed)?;
                let next = restored.map_or(now, |t| now.max(t.saturating_add(PERSIST_INTERVAL)));
                // Stored before the first use: a daemon that crashes before
                // its first minute is out must not restart from the same value.
                store.save(next).map_err(failed)?;
                info!(
                    file = %store.path().display(),
                    restored = ?restored,
                    timestamp = next,
                    ahead_of_clock_s = next.saturating_sub(now) / UNITS_PER_SECOND,
                    "link: signing timestamp restored"
                );
                (next, Some(next))
            }
            None => (now, None),
        };
        Ok(Signer {
            key: signing.key,
            link_id: signing.link_id,
            require: signing.require,
            clock,
            store,
            state: Mutex::new(State {
                next,
                stored,
                streams: HashMap::new(),
                store_failing: false,
            }),
        })
    }

    /// Whether unsigned frames are refused.
    pub fn require(&self) -> bool {
        self.require
    }

    /// The timestamp the next signed frame will carry at least.
    pub fn next_timestamp(&self) -> u64 {
        lock(&self.state).next.max(self.clock.now())
    }

    /// Signs `raw`, which must have been serialized for signing
    /// (`serialize_message_for_signing`: the signed flag set, room for the
    /// signature).
    pub fn sign(&self, raw: &mut MAVLinkV2MessageRaw) {
        let timestamp = self.take_timestamp();
        raw.signature_timestamp_bytes_mut()
            .copy_from_slice(&timestamp.to_le_bytes()[..SIGNATURE_TIMESTAMP_SIZE]);
        *raw.signature_link_id_mut() = self.link_id;
        let mut signature = [0u8; SIGNATURE_VALUE_SIZE];
        raw.calculate_signature(&self.key, &mut signature);
        raw.signature_value_mut().copy_from_slice(&signature);
    }

    /// The timestamp for the next frame, stored first when it has run a
    /// [`PERSIST_INTERVAL`] past the stored one.
    fn take_timestamp(&self) -> u64 {
        let mut state = lock(&self.state);
        let timestamp = state.next.max(self.clock.now()) & TIMESTAMP_MASK;
        state.next = timestamp + 1;
        if let (Some(store), Some(stored)) = (&self.store, state.stored)
            && timestamp >= stored.saturating_add(PERSIST_INTERVAL)
        {
            match store.save(timestamp) {
                Ok(()) => {
                    state.stored = Some(timestamp);
                    if state.store_failing {
                        state.store_failing = false;
                        info!(file = %store.path().display(), "link: signing timestamp stored again");
                    }
                }
                Err(e) => {
                    if !state.store_failing {
                        state.store_failing = true;
                        warn!(
                            file = %store.path().display(),
                            error = %e,
                            "link: cannot store the signing timestamp; signing goes on, \
                             but a restart may reuse timestamps"
                        );
                    }
                }
            }
        }
        timestamp
    }

    /// Stores the current timestamp now (e.g. at shutdown). Not needed for
    /// correctness: the next start adds [`PERSIST_INTERVAL`] to what is
    /// stored either way.
    pub fn save(&self) -> io::Result<()> {
        let Some(store) = &self.store else {
            return Ok(());
        };
        let mut state = lock(&self.state);
        let timestamp = state.next.max(self.clock.now());
        if state.stored.is_some_and(|s| s >= timestamp) {
            return Ok(());
        }
        store.save(timestamp)?;
        state.stored = Some(timestamp);
        Ok(())
    }

    /// Checks one received frame (magic byte to signature) whose header says
    /// it is signed or not (`signed`).
    pub fn verify(&self, frame: &[u8], signed: bool) -> Verdict {
        if !signed {
            return if self.require {
                Verdict::UnsignedRefused
            } else {
                Verdict::UnsignedAccepted
            };
        }
        let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        let Some(dst) = buf.get_mut(..frame.len()) else {
            return Verdict::Bad;
        };
        dst.copy_from_slice(frame);
        let raw = MAVLinkV2MessageRaw::from_bytes_unparsed(buf);
        let timestamp = raw.signature_timestamp();
        let Ok(system) = u8::try_from(raw.system_id()) else {
            return Verdict::Bad;
        };
        let stream = (raw.signature_link_id(), system, raw.component_id());
        let mut state = lock(&self.state);
        let ours = state.next.max(self.clock.now());
        let fresh = match state.streams.get(&stream) {
            Some(&last) => timestamp > last,
            None => timestamp.saturating_add(NEW_STREAM_WINDOW) >= ours,
        };
        if !fresh {
            return Verdict::Bad;
        }
        let mut expected = [0u8; SIGNATURE_VALUE_SIZE];
        raw.calculate_signature(&self.key, &mut expected);
        // Compared without an early exit, so that timing says nothing of
        // how much of a forgery was right.
        let differ = expected
            .iter()
            .zip(raw.signature_value())
            .fold(0u8, |acc, (a, b)| acc | (a ^ b));
        if differ != 0 {
            return Verdict::Bad;
        }
        state.streams.insert(stream, timestamp);
        // The guide: a valid frame with a later timestamp moves ours on.
        if timestamp >= state.next {
            state.next = timestamp + 1;
        }
        Verdict::Valid
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::{MavHeader, MavMessage, dialect::HEARTBEAT_DATA};
    use std::sync::atomic::{AtomicU64, Ordering};

    #[derive(Default)]
    struct Clock(AtomicU64);

    impl SigningClock for Clock {
        fn now(&self) -> u64 {
            self.0.load(Ordering::Relaxed)
        }
    }

    fn signing() -> Signing {
        Signing {
            key: [7; 32],
            link_id: 2,
            require: true,
        }
    }

    fn signed_frame(signer: &Signer, sequence: u8) -> Vec<u8> {
        let mut raw = MAVLinkV2MessageRaw::new();
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence,
        };
        raw.serialize_message_for_signing(
            header,
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        );
        signer.sign(&mut raw);
        raw.raw_bytes().to_vec()
    }

    fn temp_store(name: &str) -> TimestampStore {
        let dir =
            std::env::temp_dir().join(format!("intentcas-signing-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        TimestampStore::new(dir.join("sub").join("signing-timestamp"))
    }

    #[test]
    fn the_unix_epoch_maps_to_the_2015_epoch() {
        assert_eq!(signing_timestamp(0), 0);
        let us = u128::from(SIGNING_EPOCH_UNIX_S) * 1_000_000;
        assert_eq!(signing_timestamp(us), 0);
        assert_eq!(signing_timestamp(us + 1_000_000), UNITS_PER_SECOND);
    }

    #[test]
    fn timestamps_rise_by_one_per_frame_on_a_stopped_clock_and_verify() {
        let clock = Arc::new(Clock(AtomicU64::new(5_000)));
        let signer = Signer::open(&signing(), clock.clone(), None).unwrap();
        let a = signed_frame(&signer, 0);
        let b = signed_frame(&signer, 1);
        assert_eq!(frame_timestamp(&a), Some(5_000));
        assert_eq!(frame_timestamp(&b), Some(5_001));
        let receiver = Signer::open(&signing(), clock, None).unwrap();
        assert_eq!(receiver.verify(&a, true), Verdict::Valid);
        assert_eq!(receiver.verify(&b, true), Verdict::Valid);
        // A replay, a forgery, and unsigned frames under `require`.
        assert_eq!(receiver.verify(&b, true), Verdict::Bad);
        let mut forged = signed_frame(&signer, 2);
        let last = forged.len() - 1;
        forged[last] ^= 1;
        assert_eq!(receiver.verify(&forged, true), Verdict::Bad);
        assert_eq!(receiver.verify(&a, false), Verdict::UnsignedRefused);
    }

    #[test]
    fn a_new_stream_a_minute_behind_is_stale_and_a_later_one_moves_ours_on() {
        let clock = Arc::new(Clock(AtomicU64::new(10 * PERSIST_INTERVAL)));
        let receiver = Signer::open(&signing(), clock.clone(), None).unwrap();
        clock.0.store(8 * PERSIST_INTERVAL, Ordering::Relaxed);
        let behind = signed_frame(&Signer::open(&signing(), clock.clone(), None).unwrap(), 0);
        clock.0.store(20 * PERSIST_INTERVAL, Ordering::Relaxed);
        let ahead = signed_frame(&Signer::open(&signing(), clock.clone(), None).unwrap(), 0);
        clock.0.store(10 * PERSIST_INTERVAL, Ordering::Relaxed);
        assert_eq!(receiver.verify(&behind, true), Verdict::Bad);
        assert_eq!(receiver.verify(&ahead, true), Verdict::Valid);
        assert!(receiver.next_timestamp() > 20 * PERSIST_INTERVAL);
    }

    #[test]
    fn the_store_is_written_at_open_and_once_a_minute_and_never_goes_back() {
        let store = temp_store("minute");
        let t0 = 100_000 * PERSIST_INTERVAL;
        let clock = Arc::new(Clock(AtomicU64::new(t0)));
        let signer = Signer::open(&signing(), clock.clone(), Some(store.clone())).unwrap();
        assert_eq!(store.load().unwrap(), Some(t0));
        let mut last = 0;
        // Ten minutes of frames every 10 s of clock.
        for k in 0..60u64 {
            clock
                .0
                .store(t0 + k * 10 * UNITS_PER_SECOND, Ordering::Relaxed);
            last = frame_timestamp(&signed_frame(&signer, k as u8)).unwrap();
            let stored = store.load().unwrap().unwrap();
            assert!(
                last < stored + PERSIST_INTERVAL,
                "frame {k}: {last} vs {stored}"
            );
        }
        drop(signer);
        // The clock goes back a day, as on a companion computer without RTC.
        clock
            .0
            .store(t0 - 1_440 * PERSIST_INTERVAL, Ordering::Relaxed);
        let again = Signer::open(&signing(), clock, Some(store.clone())).unwrap();
        let first = frame_timestamp(&signed_frame(&again, 0)).unwrap();
        assert!(first > last, "{first} <= {last}");
        let _ = std::fs::remove_dir_all(store.path().parent().unwrap().parent().unwrap());
    }

    #[test]
    fn a_corrupt_store_is_an_error_naming_the_file() {
        let store = temp_store("corrupt");
        store.save(1).unwrap();
        std::fs::write(store.path(), "yesterday\n").unwrap();
        let clock: Arc<dyn SigningClock> = Arc::new(Clock::default());
        let err = Signer::open(&signing(), clock, Some(store.clone())).unwrap_err();
        assert_eq!(err.path, store.path());
        assert_eq!(err.source.kind(), io::ErrorKind::InvalidData);
        let _ = std::fs::remove_dir_all(store.path().parent().unwrap().parent().unwrap());
    }
}
