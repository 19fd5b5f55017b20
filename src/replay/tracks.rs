//! What actually happened in a log, from the reports themselves: the own
//! track, every traffic track, and the true separation between them.
//!
//! This is independent of the world model on purpose: the pipeline sees
//! traffic as the daemon would (fused, dead-reckoned, filtered by the
//! vertical band and staleness), while a reader of a log also wants the plain
//! truth of the recording, to judge what the daemon did against it.
//!
//! - Own positions: `GLOBAL_POSITION_INT` from the own autopilot (system and
//!   component), with a fix (not 0, 0) and latitude and longitude in range.
//! - Traffic reports: `ADSB_VEHICLE` (keyed by ICAO address, stamped with
//!   the record's time less `tslc`), `UTM_GLOBAL_POSITION` (keyed by the
//!   ICAO address its `uas_id` carries, else by its sender's system id, else
//!   by the `uas_id`; the own autopilot's own broadcast is skipped) and
//!   `GLOBAL_POSITION_INT` of other MAVLink systems whose heartbeat says they
//!   fly. A system that sends UTM reports naming an ICAO address is that
//!   aircraft: its reports join the ICAO track, so one aircraft heard three
//!   ways is one track.
//! - Closest approach of each track ([`TrackReport::min_separation_m`]):
//!   both aircraft placed at the same instant, interpolated between their
//!   reports or extrapolated with a report's velocity for at most
//!   [`MAX_EXTRAPOLATION_S`], the least horizontal distance found exactly
//!   between reports, not at report instants only ([`super::cpa`]). Each
//!   report's own row ([`TrafficSample`]) has the own aircraft placed the
//!   same way at the report's time.
//! - Clock epochs: when the log's clock steps back by more than
//!   [`CLOCK_STEP_BACK_S`] (a ground station's clock set, logs joined), what
//!   follows is a new epoch: positions of different epochs are never
//!   interpolated between or compared, so a reset cannot pair a report with
//!   an own position from another stretch of the log. Smaller steps back
//!   are taken as the jitter of reception times and sorted out.
//!
//! Units: seconds of log time (tlog timestamps from the first record),
//! local NED metres around the origin given to [`Collector::finish`],
//! degrees for latitude and longitude, metres above the reported datum for
//! altitudes.
//!
//! Limitations: times are reception times at the recorder, not measurement
//! times (the reports carry none the own position could be matched to):
//! they jitter by a few tenths of a second, which at the speeds of traffic
//! is metres; a clock that steps back by less than [`CLOCK_STEP_BACK_S`]
//! muddles the positions around the step (the steps are counted by the
//! caller). Vertical differences mix datums (ADS-B
//! pressure altitude, UTM ellipsoid height, MSL) and are given for
//! information only; the separation is horizontal, as in the daemon's model.

use std::collections::{BTreeMap, BTreeSet};

use serde::Serialize;

use super::cpa::{self, Track, closest_approach};
use crate::geo::{Geodetic, LocalFrame};
use crate::link::dialect::{AdsbFlags, UtmDataAvailFlags};
use crate::link::{MavHeader, MavMessage};
use crate::model::{Point, Vector};
use crate::world::is_aircraft;
use crate::world::plausibility::{latitude, longitude};
use crate::world::traffic::icao_from_uas_id;

pub use super::cpa::{MAX_EXTRAPOLATION_S, MAX_INTERPOLATION_GAP_S};

/// A step back of the log's clock by more than this starts a new clock
/// epoch, s (see the [module documentation](self)).
pub const CLOCK_STEP_BACK_S: f64 = 1.0;

/// Where a traffic report came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReportSource {
    /// `ADSB_VEHICLE`.
    Adsb,
    /// `UTM_GLOBAL_POSITION`.
    Utm,
    /// `GLOBAL_POSITION_INT` of another MAVLink system.
    Mavlink,
}

impl ReportSource {
    /// The name used in CSV files.
    pub fn as_str(self) -> &'static str {
        match self {
            ReportSource::Adsb => "adsb",
            ReportSource::Utm => "utm",
            ReportSource::Mavlink => "mavlink",
        }
    }
}

/// One own fix.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OwnSample {
    /// Log time, s.
    pub time_s: f64,
    /// `time_boot_ms`.
    pub vehicle_time_ms: u64,
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude above MSL, m.
    pub alt_m: f64,
    /// North in the local plane, m.
    pub x_m: f64,
    /// East in the local plane, m.
    pub y_m: f64,
    /// Ground speed, m/s.
    pub speed_mps: f64,
    /// Reported velocity north, m/s.
    pub vn_mps: f64,
    /// Reported velocity east, m/s.
    pub ve_mps: f64,
    /// Clock epoch: how many times the log's clock had stepped back.
    pub epoch: u32,
}

/// One traffic report with the own aircraft at its time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrafficSample {
    /// Log time of the position, s (an ADS-B report's record time less `tslc`).
    pub time_s: f64,
    /// Which message.
    pub source: ReportSource,
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude as reported (datum depends on the source), m.
    pub alt_m: Option<f64>,
    /// North in the local plane, m.
    pub x_m: f64,
    /// East in the local plane, m.
    pub y_m: f64,
    /// The own position at that time (north, east), m, when known.
    pub own: Option<(f64, f64)>,
    /// Horizontal distance to the own aircraft, m, when known.
    pub separation_m: Option<f64>,
    /// Its altitude minus the own one, m, when both are known (mixed datums).
    pub vertical_m: Option<f64>,
}

/// Reports per source.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SourceCounts {
    /// `ADSB_VEHICLE` reports.
    pub adsb: u64,
    /// `UTM_GLOBAL_POSITION` reports.
    pub utm: u64,
    /// `GLOBAL_POSITION_INT` of the aircraft itself.
    pub mavlink: u64,
}

/// One aircraft in the log and how close it came.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackReport {
    /// 24-bit ICAO address, when any report named one.
    pub icao: Option<u32>,
    /// The same, as the six hex digits people write.
    pub icao_hex: Option<String>,
    /// MAVLink system id, when the aircraft is (or speaks as) one.
    pub system_id: Option<u8>,
    /// `uas_id` in hex, for a UTM track with neither of the above.
    pub uas_id: Option<String>,
    /// ADS-B callsign, when sent.
    pub callsign: Option<String>,
    /// Reports of every source.
    pub reports: u64,
    /// Reports per source.
    pub by_source: SourceCounts,
    /// First report, log s.
    pub first_s: f64,
    /// Last report, log s.
    pub last_s: f64,
    /// Closest approach: the smallest horizontal distance to the own
    /// aircraft with both placed at the same instant, between reports too, m
    /// (`None` when there is no instant at which both can be placed).
    pub min_separation_m: Option<f64>,
    /// When, log s.
    pub time_of_min_s: Option<f64>,
    /// Its altitude minus ours then, m (mixed datums: for information).
    pub vertical_at_min_m: Option<f64>,
    /// How far past its last report either aircraft was extrapolated at
    /// the closest approach, s (0 when both were between reports).
    pub extrapolated_at_min_s: Option<f64>,
    /// The smallest separation at the instants of its reports only, m (as
    /// in the per-report rows of `tracks.csv`; at or above
    /// `min_separation_m`).
    pub min_separation_at_reports_m: Option<f64>,
    /// Every report, in time order (CSV and plots, not JSON).
    #[serde(skip)]
    pub samples: Vec<TrafficSample>,
}

impl TrackReport {
    /// "ICAO 4CA1D2", "system 101" or "UAS 0a0b..", for tables and legends.
    pub fn label(&self) -> String {
        match (&self.icao_hex, self.system_id, &self.uas_id) {
            (Some(hex), _, _) => format!("ICAO {hex}"),
            (None, Some(s), _) => format!("system {s}"),
            (None, None, Some(u)) => format!("UAS {u}"),
            (None, None, None) => "unknown".to_owned(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Key {
    Icao(u32),
    System(u8),
    Uas([u8; 18]),
}

#[derive(Debug, Clone)]
struct RawReport {
    key: Key,
    epoch: u32,
    time_s: f64,
    /// Ground velocity (north, east), m/s, when reported.
    velocity: Option<Vector>,
    source: ReportSource,
    lat_deg: f64,
    lon_deg: f64,
    alt_m: Option<f64>,
    callsign: Option<String>,
}

/// Collects own fixes and traffic reports while a log is read.
#[derive(Debug, Clone)]
pub struct Collector {
    own_system: u32,
    own_component: u8,
    identity: (u32, u8),
    own: Vec<OwnSample>,
    reports: Vec<RawReport>,
    aircraft_systems: BTreeSet<u8>,
    not_aircraft: BTreeSet<u8>,
    aliases: BTreeMap<u8, u32>,
    refused: u64,
    epoch: u32,
    last_time_s: Option<f64>,
}

/// What the [`Collector`] found.
#[derive(Debug, Clone, Default)]
pub struct Collected {
    /// Own fixes, in time order.
    pub own: Vec<OwnSample>,
    /// Traffic tracks, closest first (tracks without a separation last).
    pub tracks: Vec<TrackReport>,
    /// The local frame everything is in.
    pub origin: Option<LocalFrame>,
    /// Traffic reports without a usable position (no fix, out of range, ICAO 0).
    pub refused_reports: u64,
    /// `GLOBAL_POSITION_INT` of systems that never said they fly: not traffic.
    pub ignored_positions: u64,
}

/// Degrees of a MAVLink position that is a fix: in range and not 0/0.
pub(super) fn position(lat_e7: i32, lon_e7: i32) -> Option<(f64, f64)> {
    if lat_e7 == 0 && lon_e7 == 0 {
        return None;
    }
    Some((latitude(lat_e7).ok()?, longitude(lon_e7).ok()?))
}

impl Collector {
    /// A collector for the own autopilot `system/component`; frames from
    /// `identity` (the daemon's own ids) are never traffic.
    pub fn new(own_system: u8, own_component: u8, identity: (u8, u8)) -> Self {
        Self {
            own_system: u32::from(own_system),
            own_component,
            identity: (u32::from(identity.0), identity.1),
            own: Vec::new(),
            reports: Vec::new(),
            aircraft_systems: BTreeSet::new(),
            not_aircraft: BTreeSet::new(),
            aliases: BTreeMap::new(),
            refused: 0,
            epoch: 0,
            last_time_s: None,
        }
    }

    /// True once any traffic report has been seen.
    pub fn has_traffic(&self) -> bool {
        !self.reports.is_empty()
    }

    /// Takes one message recorded at log time `time_s`.
    pub fn observe(&mut self, time_s: f64, header: &MavHeader, message: &MavMessage) {
        if self
            .last_time_s
            .is_some_and(|last| time_s < last - CLOCK_STEP_BACK_S)
        {
            self.epoch += 1;
        }
        self.last_time_s = Some(time_s);
        let epoch = self.epoch;
        if (header.system_id, header.component_id) == self.identity {
            return;
        }
        let from_own = header.system_id == self.own_system;
        let from_autopilot = from_own && header.component_id == self.own_component;
        // A MAVLink system other than ours may be traffic.
        let other = u8::try_from(header.system_id)
            .ok()
            .filter(|&s| !from_own && s != 0);
        match message {
            MavMessage::GLOBAL_POSITION_INT(d) if from_autopilot => {
                if let Some((lat_deg, lon_deg)) = position(d.lat, d.lon) {
                    self.own.push(OwnSample {
                        time_s,
                        vehicle_time_ms: u64::from(d.time_boot_ms),
                        lat_deg,
                        lon_deg,
                        alt_m: f64::from(d.alt) / 1000.0,
                        // Placed in the local plane by `finish`.
                        x_m: 0.0,
                        y_m: 0.0,
                        speed_mps: f64::from(d.vx).hypot(f64::from(d.vy)) / 100.0,
                        vn_mps: f64::from(d.vx) / 100.0,
                        ve_mps: f64::from(d.vy) / 100.0,
                        epoch,
                    });
                }
            }
            MavMessage::GLOBAL_POSITION_INT(d) => {
                let Some(system) = other else { return };
                match position(d.lat, d.lon) {
                    Some((lat_deg, lon_deg)) => self.reports.push(RawReport {
                        key: Key::System(system),
                        epoch,
                        time_s,
                        velocity: Some(Vector::new(f64::from(d.vx), f64::from(d.vy)) / 100.0),
                        source: ReportSource::Mavlink,
                        lat_deg,
                        lon_deg,
                        alt_m: Some(f64::from(d.alt) / 1000.0),
                        callsign: None,
                    }),
                    None => self.refused += 1,
                }
            }
            MavMessage::HEARTBEAT(d) => {
                if let Some(system) = other {
                    if is_aircraft(d.mavtype) {
                        self.aircraft_systems.insert(system);
                    } else {
                        self.not_aircraft.insert(system);
                    }
                }
            }
            MavMessage::ADSB_VEHICLE(d) => {
                let icao = d.ICAO_address & 0x00FF_FFFF;
                let pos = position(d.lat, d.lon)
                    .filter(|_| d.flags.contains(AdsbFlags::ADSB_FLAGS_VALID_COORDS));
                let (Some((lat_deg, lon_deg)), true) = (pos, icao != 0) else {
                    self.refused += 1;
                    return;
                };
                let callsign = d
                    .flags
                    .contains(AdsbFlags::ADSB_FLAGS_VALID_CALLSIGN)
                    .then(|| d.callsign.to_str().ok().map(|s| s.trim().to_owned()))
                    .flatten()
                    .filter(|s| !s.is_empty());
                let velocity = d
                    .flags
                    .contains(
                        AdsbFlags::ADSB_FLAGS_VALID_VELOCITY | AdsbFlags::ADSB_FLAGS_VALID_HEADING,
                    )
                    .then(|| {
                        let course = (f64::from(d.heading) / 100.0).to_radians();
                        Vector::new(course.cos(), course.sin()) * f64::from(d.hor_velocity) / 100.0
                    });
                self.reports.push(RawReport {
                    key: Key::Icao(icao),
                    epoch,
                    time_s: time_s - f64::from(d.tslc),
                    velocity,
                    source: ReportSource::Adsb,
                    lat_deg,
                    lon_deg,
                    alt_m: d
                        .flags
                        .contains(AdsbFlags::ADSB_FLAGS_VALID_ALTITUDE)
                        .then(|| f64::from(d.altitude) / 1000.0),
                    callsign,
                });
            }
            MavMessage::UTM_GLOBAL_POSITION(d) => {
                if from_autopilot {
                    // PX4 broadcasts the own aircraft this way: that is us.
                    return;
                }
                let flags = d.flags;
                let pos = position(d.lat, d.lon).filter(|_| {
                    flags.contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE)
                });
                let Some((lat_deg, lon_deg)) = pos else {
                    self.refused += 1;
                    return;
                };
                let uas_id = flags
                    .contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE)
                    .then_some(d.uas_id)
                    .filter(|id| id.iter().any(|&b| b != 0));
                let icao = uas_id.as_ref().and_then(icao_from_uas_id);
                if let (Some(system), Some(icao)) = (other, icao) {
                    self.aliases.insert(system, icao);
                }
                let key = match (icao, other, uas_id) {
                    (Some(i), _, _) => Key::Icao(i),
                    (None, Some(s), _) => Key::System(s),
                    (None, None, Some(u)) => Key::Uas(u),
                    (None, None, None) => {
                        self.refused += 1;
                        return;
                    }
                };
                let velocity = flags
                    .contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE)
                    .then(|| Vector::new(f64::from(d.vx), f64::from(d.vy)) / 100.0);
                self.reports.push(RawReport {
                    key,
                    epoch,
                    time_s,
                    velocity,
                    source: ReportSource::Utm,
                    lat_deg,
                    lon_deg,
                    alt_m: flags
                        .contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE)
                        .then(|| f64::from(d.alt) / 1000.0),
                    callsign: None,
                });
            }
            _ => {}
        }
    }

    /// Own track and traffic tracks in `origin` (else around the first own
    /// fix, else the first report), with their separations.
    pub fn finish(mut self, origin: Option<LocalFrame>) -> Collected {
        let first = self
            .own
            .first()
            .map(|o| (o.lat_deg, o.lon_deg, o.alt_m))
            .or_else(|| {
                self.reports
                    .first()
                    .map(|r| (r.lat_deg, r.lon_deg, r.alt_m.unwrap_or(0.0)))
            });
        let origin = origin.or_else(|| {
            first.and_then(|(lat, lon, alt)| LocalFrame::new(Geodetic::new(lat, lon, alt)).ok())
        });
        let Some(frame) = origin else {
            return Collected {
                refused_reports: self.refused,
                ..Collected::default()
            };
        };
        let local = |lat: f64, lon: f64| frame.to_local(lat, lon).ok().map(|p| (p.x, p.y));
        self.own
            .sort_by(|a, b| a.epoch.cmp(&b.epoch).then(a.time_s.total_cmp(&b.time_s)));
        self.own.retain_mut(|o| match local(o.lat_deg, o.lon_deg) {
            Some((x, y)) => {
                o.x_m = x;
                o.y_m = y;
                true
            }
            None => false,
        });
        let own_track = Track::new(self.own.iter().map(|o| cpa::Report {
            epoch: o.epoch,
            time_s: o.time_s,
            position: Point::new(o.x_m, o.y_m),
            velocity: Some(Vector::new(o.vn_mps, o.ve_mps)),
            alt_m: Some(o.alt_m),
        }));
        // In time order within each epoch, so are the samples of each track.
        self.reports
            .sort_by(|a, b| a.epoch.cmp(&b.epoch).then(a.time_s.total_cmp(&b.time_s)));
        let mut ignored_positions = 0;
        let mut by_key: BTreeMap<Key, TrackReport> = BTreeMap::new();
        let mut placed: BTreeMap<Key, Vec<cpa::Report>> = BTreeMap::new();
        for r in std::mem::take(&mut self.reports) {
            let key = match r.key {
                Key::System(s) => match self.aliases.get(&s) {
                    Some(&icao) => Key::Icao(icao),
                    None if r.source == ReportSource::Mavlink
                        && !self.aircraft_systems.contains(&s) =>
                    {
                        // A ground station or a companion computer
                        // reporting its position is not traffic.
                        ignored_positions += 1;
                        continue;
                    }
                    None => Key::System(s),
                },
                k => k,
            };
            let Some((x_m, y_m)) = local(r.lat_deg, r.lon_deg) else {
                self.refused += 1;
                continue;
            };
            let own = own_track.at(r.epoch, r.time_s);
            let separation_m = own.map(|o| (o.position.x - x_m).hypot(o.position.y - y_m));
            let vertical_m = own.and_then(|o| Some(r.alt_m? - o.alt_m?));
            placed.entry(key).or_default().push(cpa::Report {
                epoch: r.epoch,
                time_s: r.time_s,
                position: Point::new(x_m, y_m),
                velocity: r.velocity,
                alt_m: r.alt_m,
            });
            let track = by_key
                .entry(key)
                .or_insert_with(|| new_track(key, r.time_s));
            track.reports += 1;
            match r.source {
                ReportSource::Adsb => track.by_source.adsb += 1,
                ReportSource::Utm => track.by_source.utm += 1,
                ReportSource::Mavlink => track.by_source.mavlink += 1,
            }
            if track.callsign.is_none() {
                track.callsign = r.callsign;
            }
            track.first_s = track.first_s.min(r.time_s);
            track.last_s = track.last_s.max(r.time_s);
            if let Some(d) = separation_m {
                if track.min_separation_at_reports_m.is_none_or(|m| d < m) {
                    track.min_separation_at_reports_m = Some(d);
                }
            }
            track.samples.push(TrafficSample {
                time_s: r.time_s,
                source: r.source,
                lat_deg: r.lat_deg,
                lon_deg: r.lon_deg,
                alt_m: r.alt_m,
                x_m,
                y_m,
                own: own.map(|o| (o.position.x, o.position.y)),
                separation_m,
                vertical_m,
            });
        }
        for (key, reports) in placed {
            let Some(track) = by_key.get_mut(&key) else {
                continue;
            };
            if let Some(a) = closest_approach(&own_track, &Track::new(reports)) {
                track.min_separation_m = Some(a.distance_m);
                track.time_of_min_s = Some(a.time_s);
                track.vertical_at_min_m = a.b.alt_m.zip(a.a.alt_m).map(|(b, o)| b - o);
                track.extrapolated_at_min_s = Some(a.a.extrapolated_s.max(a.b.extrapolated_s));
            }
        }
        for (&system, &icao) in &self.aliases {
            if let Some(t) = by_key.get_mut(&Key::Icao(icao)) {
                t.system_id = Some(system);
            }
        }
        let mut tracks: Vec<TrackReport> = by_key.into_values().collect();
        tracks.sort_by(|a, b| {
            let d = |t: &TrackReport| t.min_separation_m.unwrap_or(f64::INFINITY);
            d(a).total_cmp(&d(b)).then(a.first_s.total_cmp(&b.first_s))
        });
        Collected {
            own: self.own,
            tracks,
            origin: Some(frame),
            refused_reports: self.refused,
            ignored_positions,
        }
    }
}

fn new_track(key: Key, time_s: f64) -> TrackReport {
    let (icao, system_id, uas_id) = match key {
        Key::Icao(i) => (Some(i), None, None),
        Key::System(s) => (None, Some(s), None),
        Key::Uas(u) => (
            None,
            None,
            Some(u.iter().map(|b| format!("{b:02x}")).collect::<String>()),
        ),
    };
    TrackReport {
        icao,
        icao_hex: icao.map(|i| format!("{i:06X}")),
        system_id,
        uas_id,
        callsign: None,
        reports: 0,
        by_source: SourceCounts::default(),
        first_s: time_s,
        last_s: time_s,
        min_separation_m: None,
        time_of_min_s: None,
        vertical_at_min_m: None,
        extrapolated_at_min_s: None,
        min_separation_at_reports_m: None,
        samples: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::link::dialect::{ADSB_VEHICLE_DATA, GLOBAL_POSITION_INT_DATA};

    const ORIGIN: Geodetic = Geodetic::new(52.0, 5.0, 10.0);

    fn frame() -> LocalFrame {
        LocalFrame::new(ORIGIN).unwrap()
    }

    fn deg_e7(north: f64, east: f64) -> (i32, i32) {
        let g = frame().from_local(Point::new(north, east)).unwrap();
        (
            (g.lat_deg * 1e7).round() as i32,
            (g.lon_deg * 1e7).round() as i32,
        )
    }

    fn header(system_id: u32, component_id: u8) -> MavHeader {
        MavHeader {
            system_id,
            component_id,
            sequence: 0,
        }
    }

    /// An own fix at (north, east) moving at (vn, ve) m/s.
    fn own_fix(c: &mut Collector, t: f64, north: f64, east: f64, vn: f64, ve: f64) {
        let (lat, lon) = deg_e7(north, east);
        let m = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            lat,
            lon,
            alt: 10_000,
            vx: (vn * 100.0) as i16,
            vy: (ve * 100.0) as i16,
            ..Default::default()
        });
        c.observe(t, &header(1, 1), &m);
    }

    /// An ADS-B report without velocity (so it holds at its instant only).
    fn adsb(c: &mut Collector, t: f64, north: f64, east: f64) {
        let (lat, lon) = deg_e7(north, east);
        let m = MavMessage::ADSB_VEHICLE(ADSB_VEHICLE_DATA {
            ICAO_address: 0xABCDEF,
            lat,
            lon,
            flags: AdsbFlags::ADSB_FLAGS_VALID_COORDS,
            ..Default::default()
        });
        c.observe(t, &header(1, 156), &m);
    }

    fn collector() -> Collector {
        Collector::new(1, 1, (1, 191))
    }

    #[test]
    fn the_own_aircraft_is_placed_at_each_report_and_extrapolated_not_held() {
        let mut c = collector();
        // North at 10 m/s, fixes every second until 10 s; records in the
        // order of their times, as in a log.
        for k in 0..=10 {
            let t = f64::from(k);
            own_fix(&mut c, t, 10.0 * t, 0.0, 10.0, 0.0);
            if k == 4 {
                adsb(&mut c, 4.5, 45.0, 30.0);
            }
        }
        adsb(&mut c, 11.5, 115.0, 40.0);
        // Beyond the extrapolation of the own fixes, and too long after the
        // last report to be interpolated from it.
        adsb(&mut c, 11.5 + MAX_INTERPOLATION_GAP_S + 0.5, 140.0, 10.0);
        let got = c.finish(Some(frame()));
        let track = &got.tracks[0];
        let rows: Vec<Option<f64>> = track.samples.iter().map(|s| s.separation_m).collect();
        assert!((rows[0].unwrap() - 30.0).abs() < 0.05, "{rows:?}");
        // 1.5 s after the last fix: extrapolated to 115 m north, not held at 100.
        assert!((rows[1].unwrap() - 40.0).abs() < 0.05, "{rows:?}");
        assert_eq!(rows[2], None, "beyond the extrapolation limit");
        let min = track.min_separation_m.unwrap();
        assert!((min - 30.0).abs() < 0.05);
        assert!((track.time_of_min_s.unwrap() - 4.5).abs() < 1e-9);
        assert_eq!(track.extrapolated_at_min_s, Some(0.0));
        assert_eq!(track.min_separation_at_reports_m, rows[0]);
        assert!(track.min_separation_m <= track.min_separation_at_reports_m);
    }

    #[test]
    fn a_clock_stepping_back_does_not_pair_positions_across_the_step() {
        let mut c = collector();
        // Epoch 0: the own aircraft hovers at the origin from 100 to 110 s.
        for k in 100..=110 {
            own_fix(&mut c, f64::from(k), 0.0, 0.0, 0.0, 0.0);
            if k == 104 {
                adsb(&mut c, 104.5, 0.0, 60.0);
            }
        }
        // The clock steps back to 95 s: the own aircraft now hovers 1 km
        // north, over the same log times.
        for k in 95..=105 {
            own_fix(&mut c, f64::from(k), 1000.0, 0.0, 0.0, 0.0);
            if k == 100 {
                adsb(&mut c, 100.5, 1000.0, 40.0);
            }
        }
        let got = c.finish(Some(frame()));
        assert_eq!(got.own.len(), 22);
        assert!(
            got.own
                .windows(2)
                .all(|w| (w[0].epoch, w[0].time_s) <= (w[1].epoch, w[1].time_s))
        );
        assert_eq!(got.own.last().map(|o| o.epoch), Some(1));
        let track = &got.tracks[0];
        let rows: Vec<(f64, f64)> = track
            .samples
            .iter()
            .map(|s| (s.time_s, s.separation_m.unwrap()))
            .collect();
        assert_eq!(rows.len(), 2);
        // Each report against the own position of its own epoch.
        assert!(
            (rows[0].0 - 104.5).abs() < 1e-9 && (rows[0].1 - 60.0).abs() < 0.05,
            "{rows:?}"
        );
        assert!(
            (rows[1].0 - 100.5).abs() < 1e-9 && (rows[1].1 - 40.0).abs() < 0.05,
            "{rows:?}"
        );
        assert!((track.min_separation_m.unwrap() - 40.0).abs() < 0.05);
        assert_eq!(track.time_of_min_s, Some(100.5));
        // A small step back is jitter: same epoch.
        let mut c = collector();
        own_fix(&mut c, 10.0, 0.0, 0.0, 0.0, 0.0);
        own_fix(&mut c, 9.5, 0.0, 0.0, 0.0, 0.0);
        assert!(c.finish(Some(frame())).own.iter().all(|o| o.epoch == 0));
    }
}
