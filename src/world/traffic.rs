//! Traffic tracks: one [`Track`] per aircraft, fused from every report that
//! describes it.
//!
//! Three kinds of report feed the table, each with its own key:
//!
//! | report | key | fields used |
//! | --- | --- | --- |
//! | `ADSB_VEHICLE` | ICAO address | lat/lon, altitude, heading, horizontal speed, callsign, as its `flags` say are valid; `tslc` ages the report |
//! | `UTM_GLOBAL_POSITION` | `uas_id` (and the ICAO address it carries) | lat/lon, altitude, vx/vy, next waypoint, as its `flags` say |
//! | `GLOBAL_POSITION_INT` from another MAVLink system | its system id | lat/lon, altitude, vx/vy, heading |
//!
//! A report whose key is already on a track updates that track. Otherwise it
//! joins a track that has no key of its kind and is *co-located* (within
//! [`FUSION_DISTANCE_M`] once the track is dead-reckoned to the report's time)
//! and *co-moving* (velocities within [`FUSION_SPEED_MPS`] when both are
//! known); only when there is none does it open a new track. After a track
//! gains a key, any other track it now matches is merged into it, so one
//! aircraft heard on ADS-B, UTM and as a MAVLink system is one track.
//!
//! The ICAO address in a `uas_id`: the contract with the simulator puts it in
//! the first 3 bytes, big-endian, the rest zero. Right-aligned (the last 3
//! bytes, as an 18-byte big-endian number would hold it) is accepted too. A
//! little-endian u32 in the first bytes cannot be told apart from the first
//! form and is not accepted; PX4 fills `uas_id` with its board id, which
//! matches neither and fuses by position.
//!
//! Units: positions in the local NED plane (m), velocities m/s north/east,
//! altitudes m, times vehicle ms.
//!
//! Limitations: fusion is nearest-candidate, not a statistical association;
//! two aircraft flying in formation closer than the fusion gates become one
//! track (which is then avoided as one). Reports are not time-aligned beyond
//! `tslc` and dead reckoning at constant velocity.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use crate::model::{Point, Vector};

use super::plausibility::Rejection;

/// Reports this close (after dead reckoning) may be one aircraft, m.
pub const FUSION_DISTANCE_M: f64 = 50.0;
/// Reports whose velocities differ by less than this may be one aircraft, m/s.
pub const FUSION_SPEED_MPS: f64 = 3.0;
/// Noise allowed on top of the speed ceiling before a position counts as a
/// jump, m (ADS-B positions are good to tens of metres; fused sources differ
/// in latency).
pub const JUMP_SLACK_M: f64 = 150.0;
/// Consecutive jumps that agree with one another after which the new
/// position is believed: the track itself was wrong.
pub const JUMP_STRIKES: u32 = 3;
/// Most tracks held at once; beyond it the furthest one makes room.
pub const MAX_TRACKS: usize = 1024;
/// A course is derived from two positions at least this far apart, m.
const MIN_COURSE_BASELINE_M: f64 = 5.0;

/// Positions refused in a row as jumps, counted as strikes against what is
/// held only while they agree with one another: each within reach (the
/// speed ceiling times the time between them, plus [`JUMP_SLACK_M`]) of the
/// one before, flown on at its velocity. A series of [`JUMP_STRIKES`] says
/// the held position is the wrong one; positions scattered about (forged
/// ones, noise) start the series over and never get there.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct JumpSeries {
    last: Option<(Point, Option<Vector>, u64)>,
    strikes: u32,
}

impl JumpSeries {
    /// Forget the series (a position was taken).
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    /// Refused positions in the series so far.
    pub fn strikes(&self) -> u32 {
        self.strikes
    }

    /// One more position refused as a jump, at `time_ms` with `velocity`;
    /// true when it makes [`JUMP_STRIKES`] that agree (the series then
    /// starts over).
    pub fn strike(
        &mut self,
        position: Point,
        velocity: Option<Vector>,
        time_ms: u64,
        ceiling: f64,
    ) -> bool {
        let agrees = self.last.is_some_and(|(p, v, t)| {
            let dt = (time_ms as f64 - t as f64) / 1000.0;
            let expected = v.map_or(p, |v| p + v * dt);
            (position - expected).norm() <= ceiling * dt.abs() + JUMP_SLACK_M
        });
        self.strikes = if agrees { self.strikes + 1 } else { 1 };
        if self.strikes >= JUMP_STRIKES {
            self.clear();
            return true;
        }
        self.last = Some((position, velocity, time_ms));
        false
    }
}

/// A track's identity in the table (stable for the track's life).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
pub struct TrackId(pub u64);

/// What an altitude is measured against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum AltitudeDatum {
    /// Above mean sea level from GNSS, comparable with the own `GLOBAL_POSITION_INT.alt`.
    Msl,
    /// Barometric altitude referred to QNH: differs from geometric altitude
    /// with the weather and the temperature.
    Pressure,
    /// Above the WGS-84 ellipsoid (`UTM_GLOBAL_POSITION.alt`): differs from
    /// MSL by the geoid undulation.
    Ellipsoid,
}

/// An altitude report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Altitude {
    /// Metres above the datum.
    pub m: f64,
    /// The datum.
    pub datum: AltitudeDatum,
    /// When it was reported, vehicle ms.
    pub time_ms: u64,
}

/// Which kind of report a track has heard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// `ADSB_VEHICLE`.
    Adsb,
    /// `UTM_GLOBAL_POSITION`.
    Utm,
    /// `GLOBAL_POSITION_INT` of another MAVLink system.
    Mavlink,
}

/// The keys one report or track carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Keys {
    /// 24-bit ICAO address.
    pub icao: Option<u32>,
    /// `UTM_GLOBAL_POSITION.uas_id`.
    pub uas_id: Option<[u8; 18]>,
    /// MAVLink system id of the aircraft itself.
    pub system_id: Option<u8>,
}

impl Keys {
    /// No key of `other`'s kinds conflicts with ours (a track may absorb a
    /// report or track that does not name another aircraft).
    fn compatible(&self, other: &Keys) -> bool {
        fn ok<T: PartialEq>(a: Option<T>, b: Option<T>) -> bool {
            a.is_none() || b.is_none() || a == b
        }
        ok(self.icao, other.icao)
            && ok(self.uas_id, other.uas_id)
            && ok(self.system_id, other.system_id)
    }
}

/// One report, decoded and checked, in the local frame. It borrows the
/// callsign from the message so that a track pays for a copy only when the
/// callsign changes.
#[derive(Debug, Clone, PartialEq)]
pub struct Report<'a> {
    /// Its keys.
    pub keys: Keys,
    /// What sent it.
    pub source: Source,
    /// Position, local NED plane.
    pub position: Point,
    /// When the position was true, vehicle ms.
    pub time_ms: u64,
    /// Horizontal speed, m/s, when valid.
    pub speed: Option<f64>,
    /// Course over ground, rad clockwise from north, when valid.
    pub course: Option<f64>,
    /// Altitude, when valid.
    pub altitude: Option<Altitude>,
    /// The next waypoint it flies to (UTM intent), local plane.
    pub next_waypoint: Option<Point>,
    /// Callsign, when valid.
    pub callsign: Option<&'a str>,
}

/// One aircraft.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Identity in the table.
    pub id: TrackId,
    /// The keys heard for it.
    pub keys: Keys,
    /// Last position, local plane.
    pub position: Point,
    /// When that position was true, vehicle ms.
    pub time_ms: u64,
    /// Horizontal speed, m/s, when known.
    pub speed: Option<f64>,
    /// Course, rad clockwise from north, when known.
    pub course: Option<f64>,
    /// The altitude with the tightest datum heard recently.
    pub altitude: Option<Altitude>,
    /// Next waypoint from UTM, with the time it was last reported.
    pub next_waypoint: Option<(Point, u64)>,
    /// Callsign.
    pub callsign: Option<String>,
    /// Reports absorbed.
    pub reports: u64,
    jumps: JumpSeries,
    /// The last report taken from each source, to tell repeats and
    /// reordered reports from news.
    last: [Option<LastReport>; 3],
}

/// What is kept of a track's last report from one source.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LastReport {
    time_ms: u64,
    position: Point,
    speed: Option<f64>,
    course: Option<f64>,
}

impl LastReport {
    fn of(report: &Report<'_>) -> Self {
        Self {
            time_ms: report.time_ms,
            position: report.position,
            speed: report.speed,
            course: report.course,
        }
    }

    fn newer(a: Option<Self>, b: Option<Self>) -> Option<Self> {
        match (a, b) {
            (Some(a), Some(b)) => Some(if b.time_ms >= a.time_ms { b } else { a }),
            (a, b) => a.or(b),
        }
    }
}

impl Track {
    /// The velocity (north, east), m/s, when both speed and course are known.
    pub fn velocity(&self) -> Option<Vector> {
        velocity(self.speed, self.course)
    }

    /// The position dead-reckoned to `time_ms` (constant velocity; a track
    /// without a velocity stays where it was heard).
    pub fn position_at(&self, time_ms: u64) -> Point {
        let dt = (time_ms as f64 - self.time_ms as f64) / 1000.0;
        match self.velocity() {
            Some(v) => self.position + v * dt,
            None => self.position,
        }
    }
}

fn source_index(source: Source) -> usize {
    match source {
        Source::Adsb => 0,
        Source::Utm => 1,
        Source::Mavlink => 2,
    }
}

/// How tight an altitude datum is: a smaller margin wins.
pub fn datum_margin(datum: AltitudeDatum, pressure_margin_m: f64, geoid_margin_m: f64) -> f64 {
    match datum {
        AltitudeDatum::Msl => 0.0,
        AltitudeDatum::Pressure => pressure_margin_m,
        AltitudeDatum::Ellipsoid => geoid_margin_m,
    }
}

/// The track table with its key indices.
#[derive(Debug, Clone, Default)]
pub struct Traffic {
    tracks: BTreeMap<TrackId, Track>,
    by_icao: HashMap<u32, TrackId>,
    by_uas: HashMap<[u8; 18], TrackId>,
    by_system: HashMap<u8, TrackId>,
    /// Tracks without an ICAO address: the only fusion candidates of an
    /// ADS-B report, kept apart so that a flood of ADS-B costs no scan.
    without_icao: BTreeSet<TrackId>,
    next_id: u64,
}

/// Where the own aircraft is, for capacity decisions.
#[derive(Debug, Clone, Copy)]
pub struct OwnFix {
    /// Own position, local plane.
    pub position: Point,
}

impl Traffic {
    /// An empty table.
    pub fn new() -> Self {
        Self::default()
    }

    /// Every track, in id order.
    pub fn tracks(&self) -> impl Iterator<Item = &Track> + '_ {
        self.tracks.values()
    }

    /// The number of tracks.
    pub fn len(&self) -> usize {
        self.tracks.len()
    }

    /// True without tracks.
    pub fn is_empty(&self) -> bool {
        self.tracks.is_empty()
    }

    /// One track.
    pub fn get(&self, id: TrackId) -> Option<&Track> {
        self.tracks.get(&id)
    }

    /// The track of an ICAO address.
    pub fn by_icao(&self, icao: u32) -> Option<&Track> {
        self.by_icao.get(&icao).and_then(|id| self.tracks.get(id))
    }

    /// Forget every track.
    pub fn clear(&mut self) {
        *self = Self {
            next_id: self.next_id,
            ..Self::default()
        };
    }

    /// Drops tracks whose last report is older than `timeout_ms` at `now_ms`.
    pub fn expire(&mut self, now_ms: u64, timeout_ms: u64) -> usize {
        let old: Vec<TrackId> = self
            .tracks
            .values()
            .filter(|t| now_ms.saturating_sub(t.time_ms) > timeout_ms)
            .map(|t| t.id)
            .collect();
        for id in &old {
            self.remove(*id);
        }
        old.len()
    }

    /// Takes in one checked report: updates its track, fuses it into a
    /// matching one or opens a new one. `speed_ceiling` bounds how far a
    /// track may move between reports; `own` decides who makes room when the
    /// table is full.
    pub fn ingest(
        &mut self,
        report: Report<'_>,
        speed_ceiling: f64,
        own: Option<OwnFix>,
    ) -> Result<TrackId, Rejection> {
        let keyed = self.lookup(&report.keys);
        let id = match keyed {
            Some(id) => {
                self.check_order(id, &report)?;
                self.check_jump(id, &report, speed_ceiling)?;
                id
            }
            None => match self.colocated(&report) {
                Some(id) => id,
                None => self.open(&report, own)?,
            },
        };
        self.update(id, report);
        self.merge_matches(id);
        Ok(id)
    }

    fn lookup(&self, keys: &Keys) -> Option<TrackId> {
        keys.icao
            .and_then(|k| self.by_icao.get(&k))
            .or_else(|| keys.uas_id.and_then(|k| self.by_uas.get(&k)))
            .or_else(|| keys.system_id.and_then(|k| self.by_system.get(&k)))
            .copied()
    }

    /// Refuses a report older than the last one its track took from the same
    /// source, or identical to it. Reports carry no time of their own but
    /// their arrival (less ADS-B's `tslc`), so two reports of one source
    /// may share a time when they arrive between two vehicle-clock ticks:
    /// those that differ are news, taken in arrival order; only a repeat
    /// of everything is a duplicate.
    fn check_order(&self, id: TrackId, report: &Report<'_>) -> Result<(), Rejection> {
        let Some(last) = self
            .tracks
            .get(&id)
            .and_then(|t| t.last[source_index(report.source)])
        else {
            return Ok(());
        };
        if report.time_ms < last.time_ms {
            Err(Rejection::OutOfOrder)
        } else if report.time_ms == last.time_ms && LastReport::of(report) == last {
            Err(Rejection::Duplicate)
        } else {
            Ok(())
        }
    }

    fn check_jump(
        &mut self,
        id: TrackId,
        report: &Report<'_>,
        ceiling: f64,
    ) -> Result<(), Rejection> {
        let Some(track) = self.tracks.get_mut(&id) else {
            return Ok(());
        };
        let dt = (report.time_ms as f64 - track.time_ms as f64).abs() / 1000.0;
        let moved = (report.position - track.position_at(report.time_ms)).norm();
        if moved <= ceiling * dt + JUMP_SLACK_M {
            track.jumps.clear();
            return Ok(());
        }
        let v = velocity(report.speed, report.course);
        if track
            .jumps
            .strike(report.position, v, report.time_ms, ceiling)
        {
            // Several reports agree and the track does not: the track was
            // the bad one. Start it again from the report.
            track.speed = None;
            track.course = None;
            return Ok(());
        }
        Err(Rejection::Jump)
    }

    /// The nearest track that may be the same aircraft as `report`.
    fn colocated(&self, report: &Report<'_>) -> Option<TrackId> {
        let report_velocity = velocity(report.speed, report.course);
        self.candidates(report.keys)
            .filter_map(|t| {
                fusion_distance(t, report.position, report.time_ms, report_velocity)
                    .map(|d| (d, t.id))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .map(|(_, id)| id)
    }

    /// The tracks that may fuse with something keyed `keys`: those whose
    /// keys do not conflict. Something with an ICAO address can only fuse
    /// with tracks without one, so only those are scanned.
    fn candidates(&self, keys: Keys) -> Box<dyn Iterator<Item = &Track> + '_> {
        let all: Box<dyn Iterator<Item = &Track>> = if keys.icao.is_some() {
            Box::new(
                self.without_icao
                    .iter()
                    .filter_map(|id| self.tracks.get(id)),
            )
        } else {
            Box::new(self.tracks.values())
        };
        Box::new(all.filter(move |t| t.keys.compatible(&keys)))
    }

    fn open(&mut self, report: &Report<'_>, own: Option<OwnFix>) -> Result<TrackId, Rejection> {
        if self.tracks.len() >= MAX_TRACKS {
            let distance = |p: Point| own.map_or(0.0, |o| (p - o.position).norm());
            let furthest = self
                .tracks
                .values()
                .map(|t| (distance(t.position), t.time_ms, t.id))
                .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)));
            match furthest {
                Some((d, _, id)) if own.is_none() || d > distance(report.position) => {
                    self.remove(id);
                }
                _ => return Err(Rejection::Capacity),
            }
        }
        let id = TrackId(self.next_id);
        self.next_id += 1;
        self.tracks.insert(
            id,
            Track {
                id,
                keys: Keys::default(),
                position: report.position,
                time_ms: report.time_ms,
                speed: None,
                course: None,
                altitude: None,
                next_waypoint: None,
                callsign: None,
                reports: 0,
                jumps: JumpSeries::default(),
                last: [None; 3],
            },
        );
        self.without_icao.insert(id);
        Ok(id)
    }

    fn update(&mut self, id: TrackId, report: Report<'_>) {
        let Some(track) = self.tracks.get_mut(&id) else {
            return;
        };
        let last = LastReport::of(&report);
        let newer = report.time_ms >= track.time_ms || track.reports == 0;
        if newer {
            let baseline = report.position - track.position;
            let derived_course = (track.reports > 0 && baseline.norm() >= MIN_COURSE_BASELINE_M)
                .then(|| baseline.y.atan2(baseline.x));
            track.course = report.course.or(derived_course).or(track.course);
            if report.speed.is_some() {
                track.speed = report.speed;
            }
            track.position = report.position;
            track.time_ms = report.time_ms;
        }
        if let Some(alt) = report.altitude {
            let replace = match track.altitude {
                None => true,
                Some(old) => {
                    rank(alt.datum) <= rank(old.datum) || alt.time_ms > old.time_ms + 3_000
                }
            };
            if replace {
                track.altitude = Some(alt);
            }
        }
        if let Some(wp) = report.next_waypoint {
            track.next_waypoint = Some((wp, report.time_ms));
        }
        if let Some(callsign) = report.callsign
            && track.callsign.as_deref() != Some(callsign)
        {
            track.callsign = Some(callsign.to_owned());
        }
        track.reports += 1;
        let source = source_index(report.source);
        track.last[source] = LastReport::newer(track.last[source], Some(last));
        let keys = report.keys;
        self.attach(id, &keys);
    }

    /// Gives the track `keys` it lacks and indexes them.
    fn attach(&mut self, id: TrackId, keys: &Keys) {
        let Some(track) = self.tracks.get_mut(&id) else {
            return;
        };
        if let (None, Some(k)) = (track.keys.icao, keys.icao) {
            track.keys.icao = Some(k);
            self.by_icao.insert(k, id);
            self.without_icao.remove(&id);
        }
        if let (None, Some(k)) = (track.keys.uas_id, keys.uas_id) {
            track.keys.uas_id = Some(k);
            self.by_uas.insert(k, id);
        }
        if let (None, Some(k)) = (track.keys.system_id, keys.system_id) {
            track.keys.system_id = Some(k);
            self.by_system.insert(k, id);
        }
    }

    /// Merges into `id` every other track that is the same aircraft by
    /// position and motion, so that no aircraft keeps two tracks.
    fn merge_matches(&mut self, id: TrackId) {
        let Some(track) = self.tracks.get(&id) else {
            return;
        };
        let keys = track.keys;
        if keys.icao.is_some() && keys.uas_id.is_some() && keys.system_id.is_some() {
            return;
        }
        let (position, time_ms, velocity) = (track.position, track.time_ms, track.velocity());
        let others: Vec<TrackId> = self
            .candidates(keys)
            .filter(|t| t.id != id)
            .filter(|t| fusion_distance(t, position, time_ms, velocity).is_some())
            .map(|t| t.id)
            .collect();
        for other in others {
            self.merge(id, other);
        }
    }

    fn merge(&mut self, into: TrackId, from: TrackId) {
        let Some(old) = self.remove(from) else { return };
        let Some(track) = self.tracks.get(&into) else {
            return;
        };
        if !track.keys.compatible(&old.keys) {
            // Another merge in this round gave `into` a conflicting key.
            self.reinsert(old);
            return;
        }
        let keys = old.keys;
        if let Some(track) = self.tracks.get_mut(&into) {
            if old.time_ms > track.time_ms {
                track.position = old.position;
                track.time_ms = old.time_ms;
            }
            track.speed = track.speed.or(old.speed);
            track.course = track.course.or(old.course);
            track.altitude = match (track.altitude, old.altitude) {
                (Some(a), Some(b)) if rank(b.datum) < rank(a.datum) => Some(b),
                (a, b) => a.or(b),
            };
            track.next_waypoint = match (track.next_waypoint, old.next_waypoint) {
                (Some(a), Some(b)) if b.1 > a.1 => Some(b),
                (a, b) => a.or(b),
            };
            track.callsign = track.callsign.take().or(old.callsign);
            track.reports += old.reports;
            for (l, o) in track.last.iter_mut().zip(old.last) {
                *l = LastReport::newer(*l, o);
            }
        }
        self.attach(into, &keys);
    }

    fn reinsert(&mut self, track: Track) {
        let id = track.id;
        let keys = track.keys;
        let mut bare = track;
        bare.keys = Keys::default();
        self.tracks.insert(id, bare);
        self.without_icao.insert(id);
        self.attach(id, &keys);
    }

    fn remove(&mut self, id: TrackId) -> Option<Track> {
        let track = self.tracks.remove(&id)?;
        if let Some(k) = track.keys.icao {
            self.by_icao.remove(&k);
        }
        if let Some(k) = track.keys.uas_id {
            self.by_uas.remove(&k);
        }
        if let Some(k) = track.keys.system_id {
            self.by_system.remove(&k);
        }
        self.without_icao.remove(&id);
        Some(track)
    }
}

fn rank(datum: AltitudeDatum) -> u8 {
    match datum {
        AltitudeDatum::Msl => 0,
        AltitudeDatum::Pressure => 1,
        AltitudeDatum::Ellipsoid => 2,
    }
}

fn velocity(speed: Option<f64>, course: Option<f64>) -> Option<Vector> {
    match (speed, course) {
        (Some(v), Some(c)) => Some(Vector::new(c.cos(), c.sin()) * v),
        _ => None,
    }
}

/// How far `track`, dead-reckoned to `time_ms`, is from `position` when it
/// may be the same aircraft: co-located within [`FUSION_DISTANCE_M`] and,
/// when both velocities are known, co-moving within [`FUSION_SPEED_MPS`].
fn fusion_distance(
    track: &Track,
    position: Point,
    time_ms: u64,
    velocity: Option<Vector>,
) -> Option<f64> {
    let d = (track.position_at(time_ms) - position).norm();
    let moving_together = match (track.velocity(), velocity) {
        (Some(a), Some(b)) => (a - b).norm() < FUSION_SPEED_MPS,
        _ => true,
    };
    (d < FUSION_DISTANCE_M && moving_together).then_some(d)
}

/// The ICAO address carried in a `uas_id`: the first 3 bytes big-endian with
/// the rest zero, or the last 3 bytes with the rest zero (see the module
/// documentation). `None` for anything else and for address 0.
pub fn icao_from_uas_id(uas_id: &[u8; 18]) -> Option<u32> {
    let be = |b: &[u8]| b.iter().fold(0u32, |a, &x| (a << 8) | u32::from(x));
    let (head, tail) = uas_id.split_at(3);
    if tail.iter().all(|&b| b == 0) && head.iter().any(|&b| b != 0) {
        return Some(be(head));
    }
    let (body, last) = uas_id.split_at(15);
    if body.iter().all(|&b| b == 0) && last.iter().any(|&b| b != 0) {
        return Some(be(last));
    }
    None
}
