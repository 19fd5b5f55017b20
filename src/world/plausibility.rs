//! Why a report was refused, how often, and a log line that does not flood.
//!
//! Every report the world model refuses is counted under one [`Rejection`]
//! and logged, at most once per [`REJECT_LOG_INTERVAL_MS`] of vehicle time
//! per reason, with the number refused since the last line: a receiver that
//! sends garbage at 10 Hz costs one warning every ten seconds, not ten a
//! second.
//!
//! What is checked, by message (each refusal names its reason):
//!
//! | message | refused for |
//! | --- | --- |
//! | own `GLOBAL_POSITION_INT` | lat/lon out of range or `0, 0`, speed above the ceiling, a jump, the same or an older `time_boot_ms`, a late one, a clock jump not yet confirmed (see [`super::clock`]); an `hdg` above 35999 other than `UINT16_MAX` costs the heading only |
//! | own `ATTITUDE` | a NaN, infinite or out-of-range yaw; a late `time_boot_ms` or a clock jump (as above) |
//! | `ADSB_VEHICLE` | a sender not in `traffic.sources`, ICAO 0 (in its 24 bits), no valid position, lat/lon out of range, `tslc` beyond the track timeout, speed above the ceiling, heading above 359.99 deg, a jump, a repeat or an older report of its track |
//! | `UTM_GLOBAL_POSITION` | a sender not in `traffic.sources` (the autopilot's own broadcast excepted), no position, lat/lon out of range, speed above the ceiling, a jump, a repeat or an older report; a bad next waypoint costs the intent only |
//! | another system's `GLOBAL_POSITION_INT` | a sender not in `traffic.sources`, lat/lon, speed, `hdg` as above, a jump, a repeat or an older report |
//! | another system's `HEARTBEAT`, `MISSION_CURRENT` | a sender not in `traffic.sources`; a new aircraft when [`MAX_TRAFFIC_SYSTEMS`](super::MAX_TRAFFIC_SYSTEMS) are followed |
//!
//! Units: vehicle-clock milliseconds for the rate limit.

use std::fmt;

use serde::Serialize;
use tracing::warn;

/// Shortest gap between two log lines about one reason, vehicle ms.
pub const REJECT_LOG_INTERVAL_MS: u64 = 10_000;

/// Why a report was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Rejection {
    /// A NaN or infinite field.
    NonFinite,
    /// Latitude outside +-90 degrees.
    Latitude,
    /// Longitude outside +-180 degrees.
    Longitude,
    /// An ADS-B report whose 24-bit ICAO address is 0 (the field is 32 bits;
    /// the bits above 24 are not part of the address).
    IcaoZero,
    /// A speed above `traffic.speed_ceiling_mps`.
    Speed,
    /// A heading outside [0, 360) degrees (ADS-B `heading` or
    /// `GLOBAL_POSITION_INT.hdg` above 35999 cdeg, other than the latter's
    /// `UINT16_MAX` for "unknown"), or an `ATTITUDE.yaw` beyond [`MAX_YAW_RAD`].
    Heading,
    /// A position further from the last one (dead-reckoned to the report's
    /// time) than the speed ceiling allows: the report is refused and the
    /// track (or own state) kept, unless [`JUMP_STRIKES`](super::traffic::JUMP_STRIKES)
    /// reports in a row are refused so: then the old position was the wrong
    /// one (an EKF reset, a track started from a bad report) and the new one
    /// is believed.
    Jump,
    /// A report older than `traffic.track_timeout_s` when it arrived.
    Stale,
    /// A report that says none of its position fields are valid.
    NoPosition,
    /// Own position without a GNSS fix (`lat = lon = 0`).
    NoFix,
    /// Traffic heard before the local frame exists (no own position yet).
    NoOrigin,
    /// A report older than the last one of its kind: an own position with
    /// an earlier `time_boot_ms` (up to
    /// [`CLOCK_RESET_BACKWARDS_MS`](super::CLOCK_RESET_BACKWARDS_MS) behind
    /// the last one), an own position or attitude late by up to
    /// [`LATE_DATAGRAM_MAX_MS`](super::LATE_DATAGRAM_MAX_MS) on the clock,
    /// or a traffic report older than the last one its track had from the
    /// same source (a reordered datagram, an ADS-B report whose `tslc` says
    /// it is staler than what we hold).
    OutOfOrder,
    /// The track table is full and the report is further than every track,
    /// or a new MAVLink traffic system when
    /// [`MAX_TRAFFIC_SYSTEMS`](super::MAX_TRAFFIC_SYSTEMS) are followed.
    Capacity,
    /// The same report again: an own position with the last one's
    /// `time_boot_ms`, or a traffic report identical to the last one its
    /// track had from the same source at the same time (a duplicated
    /// datagram, a router loop).
    Duplicate,
    /// An own position or attitude whose `time_boot_ms` jumps: more than
    /// [`LATE_DATAGRAM_MAX_MS`](super::LATE_DATAGRAM_MAX_MS) behind the
    /// vehicle clock or more than
    /// [`MAX_CLOCK_STEP_MS`](super::MAX_CLOCK_STEP_MS) ahead of it, not (yet)
    /// confirmed by the next message (see [`super::clock`]). The world keeps
    /// its clock.
    ClockJump,
    /// A traffic message from a sender whose system id and endpoint are not
    /// in `traffic.sources`.
    Source,
}

impl Rejection {
    /// Every reason, in the order of [`RejectCounts`].
    pub const ALL: [Rejection; 16] = [
        Rejection::NonFinite,
        Rejection::Latitude,
        Rejection::Longitude,
        Rejection::IcaoZero,
        Rejection::Speed,
        Rejection::Heading,
        Rejection::Jump,
        Rejection::Stale,
        Rejection::NoPosition,
        Rejection::NoFix,
        Rejection::NoOrigin,
        Rejection::OutOfOrder,
        Rejection::Capacity,
        Rejection::Duplicate,
        Rejection::ClockJump,
        Rejection::Source,
    ];

    /// A short name for logs.
    pub const fn as_str(self) -> &'static str {
        match self {
            Rejection::NonFinite => "non-finite field",
            Rejection::Latitude => "latitude out of range",
            Rejection::Longitude => "longitude out of range",
            Rejection::IcaoZero => "ICAO address 0",
            Rejection::Speed => "speed above the ceiling",
            Rejection::Heading => "heading out of range",
            Rejection::Jump => "position jump faster than the speed ceiling",
            Rejection::Stale => "report older than the track timeout",
            Rejection::NoPosition => "no valid position",
            Rejection::NoFix => "no GNSS fix",
            Rejection::NoOrigin => "no local origin yet",
            Rejection::OutOfOrder => "older than the last one",
            Rejection::Capacity => "track table full",
            Rejection::Duplicate => "a repeat of the last report",
            Rejection::ClockJump => "vehicle clock jump not confirmed",
            Rejection::Source => "sender not in traffic.sources",
        }
    }

    fn index(self) -> usize {
        Rejection::ALL
            .iter()
            .position(|&r| r == self)
            .unwrap_or_default()
    }
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Refused reports by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct RejectCounts {
    /// [`Rejection::NonFinite`].
    pub non_finite: u64,
    /// [`Rejection::Latitude`].
    pub latitude: u64,
    /// [`Rejection::Longitude`].
    pub longitude: u64,
    /// [`Rejection::IcaoZero`].
    pub icao_zero: u64,
    /// [`Rejection::Speed`].
    pub speed: u64,
    /// [`Rejection::Heading`].
    pub heading: u64,
    /// [`Rejection::Jump`].
    pub jump: u64,
    /// [`Rejection::Stale`].
    pub stale: u64,
    /// [`Rejection::NoPosition`].
    pub no_position: u64,
    /// [`Rejection::NoFix`].
    pub no_fix: u64,
    /// [`Rejection::NoOrigin`].
    pub no_origin: u64,
    /// [`Rejection::OutOfOrder`].
    pub out_of_order: u64,
    /// [`Rejection::Capacity`].
    pub capacity: u64,
    /// [`Rejection::Duplicate`].
    pub duplicate: u64,
    /// [`Rejection::ClockJump`].
    pub clock_jump: u64,
    /// [`Rejection::Source`].
    pub source: u64,
}

impl RejectCounts {
    /// The count of one reason.
    pub fn get(&self, reason: Rejection) -> u64 {
        match reason {
            Rejection::NonFinite => self.non_finite,
            Rejection::Latitude => self.latitude,
            Rejection::Longitude => self.longitude,
            Rejection::IcaoZero => self.icao_zero,
            Rejection::Speed => self.speed,
            Rejection::Heading => self.heading,
            Rejection::Jump => self.jump,
            Rejection::Stale => self.stale,
            Rejection::NoPosition => self.no_position,
            Rejection::NoFix => self.no_fix,
            Rejection::NoOrigin => self.no_origin,
            Rejection::OutOfOrder => self.out_of_order,
            Rejection::Capacity => self.capacity,
            Rejection::Duplicate => self.duplicate,
            Rejection::ClockJump => self.clock_jump,
            Rejection::Source => self.source,
        }
    }

    fn get_mut(&mut self, reason: Rejection) -> &mut u64 {
        match reason {
            Rejection::NonFinite => &mut self.non_finite,
            Rejection::Latitude => &mut self.latitude,
            Rejection::Longitude => &mut self.longitude,
            Rejection::IcaoZero => &mut self.icao_zero,
            Rejection::Speed => &mut self.speed,
            Rejection::Heading => &mut self.heading,
            Rejection::Jump => &mut self.jump,
            Rejection::Stale => &mut self.stale,
            Rejection::NoPosition => &mut self.no_position,
            Rejection::NoFix => &mut self.no_fix,
            Rejection::NoOrigin => &mut self.no_origin,
            Rejection::OutOfOrder => &mut self.out_of_order,
            Rejection::Capacity => &mut self.capacity,
            Rejection::Duplicate => &mut self.duplicate,
            Rejection::ClockJump => &mut self.clock_jump,
            Rejection::Source => &mut self.source,
        }
    }

    /// Every refusal.
    pub fn total(&self) -> u64 {
        Rejection::ALL.iter().map(|&r| self.get(r)).sum()
    }
}

/// Counts refusals and writes rate-limited log lines.
#[derive(Debug, Clone, Default)]
pub struct RejectLog {
    counts: RejectCounts,
    last_logged: [Option<u64>; Rejection::ALL.len()],
    unlogged: [u64; Rejection::ALL.len()],
}

impl RejectLog {
    /// Counts one refusal of `what` for `reason` at vehicle time `now_ms`.
    /// `what` is only formatted when a line is due, so callers can pass
    /// `format_args!` without paying for refusals that are not logged.
    pub fn reject(&mut self, reason: Rejection, what: impl fmt::Display, now_ms: u64) {
        *self.counts.get_mut(reason) += 1;
        let i = reason.index();
        self.unlogged[i] += 1;
        let due =
            self.last_logged[i].is_none_or(|t| now_ms < t || now_ms - t >= REJECT_LOG_INTERVAL_MS);
        if due {
            // Traffic heard before the first own position is routine at
            // start-up, not a fault worth a warning.
            if reason == Rejection::NoOrigin {
                tracing::debug!("world: refused {what}: {reason}");
            } else {
                warn!(
                    "world: refused {what}: {reason} ({} refused for this reason since the last report, {} in all)",
                    self.unlogged[i],
                    self.counts.get(reason)
                );
            }
            self.last_logged[i] = Some(now_ms);
            self.unlogged[i] = 0;
        }
    }

    /// The counts so far.
    pub fn counts(&self) -> RejectCounts {
        self.counts
    }
}

/// Degrees from a MAVLink `degE7` latitude, or the reason it is unusable.
pub fn latitude(deg_e7: i32) -> Result<f64, Rejection> {
    let deg = f64::from(deg_e7) * 1e-7;
    if deg.abs() > 90.0 {
        Err(Rejection::Latitude)
    } else {
        Ok(deg)
    }
}

/// Degrees from a MAVLink `degE7` longitude, or the reason it is unusable.
pub fn longitude(deg_e7: i32) -> Result<f64, Rejection> {
    let deg = f64::from(deg_e7) * 1e-7;
    if deg.abs() > 180.0 {
        Err(Rejection::Longitude)
    } else {
        Ok(deg)
    }
}

/// A heading in radians from centidegrees, refusing values of 360 degrees
/// and more (`UINT16_MAX`, "unknown" in `GLOBAL_POSITION_INT.hdg`, is the
/// caller's to handle before this).
pub fn heading_cdeg(cdeg: u16) -> Result<f64, Rejection> {
    if cdeg >= 36_000 {
        Err(Rejection::Heading)
    } else {
        Ok((f64::from(cdeg) / 100.0).to_radians())
    }
}

/// Largest `ATTITUDE.yaw` magnitude taken, rad: MAVLink says `-pi..pi`, some
/// senders use `0..2pi`; anything beyond both is a broken sender.
pub const MAX_YAW_RAD: f64 = 2.0 * std::f64::consts::PI;

/// A yaw in radians from `ATTITUDE.yaw`, or why it is unusable.
pub fn yaw(rad: f32) -> Result<f64, Rejection> {
    let yaw = f64::from(rad);
    if !yaw.is_finite() {
        Err(Rejection::NonFinite)
    } else if yaw.abs() > MAX_YAW_RAD {
        Err(Rejection::Heading)
    } else {
        Ok(yaw)
    }
}
