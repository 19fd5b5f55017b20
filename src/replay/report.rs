//! The report of [`analyse`](super::analyse): what the replayed daemon
//! would have done and what the log shows, as `replay --json` prints it,
//! with the one-line verdict, the notes for a reader and the text table.
//!
//! Units: seconds of log time (tlog timestamps from the first record) unless
//! a name says vehicle time; metres; m/s; degrees where a name says so.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::config::{Autopilot, Config};
use crate::daemon::{DaemonReport, LINK_LOSS_TIMEOUT};
use crate::geo::LocalFrame;
use crate::link::dialect::{MavAutopilot, MavType};
use crate::sim::Percentiles;
use crate::tlog::TlogStats;

use super::tracks::{OwnSample, TrackReport};

/// What the reader met, as the report names it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct FrameCounts {
    /// Messages decoded (and fed to the pipeline).
    pub read: u64,
    /// Of those, MAVLink 1 frames.
    pub mavlink1: u64,
    /// Of those, MAVLink 2 frames.
    pub mavlink2: u64,
    /// Of those, signed MAVLink 2 frames (signatures not checked: a log has no key).
    pub signed: u64,
    /// Frames skipped for a wrong checksum.
    pub bad_crc: u64,
    /// Frames skipped for a message id the dialect does not know.
    pub unknown_id: u64,
    /// Frames with a valid checksum whose payload the dialect refuses.
    pub undecodable: u64,
    /// Bytes between records that belong to no frame (resynchronised).
    pub skipped_bytes: u64,
    /// Bytes of a final record cut short.
    pub truncated_tail: u64,
}

impl From<TlogStats> for FrameCounts {
    fn from(s: TlogStats) -> Self {
        Self {
            read: s.frames_read,
            mavlink1: s.mavlink1,
            mavlink2: s.mavlink2,
            signed: s.signed,
            bad_crc: s.bad_crc,
            unknown_id: s.unknown_id,
            undecodable: s.undecodable,
            skipped_bytes: s.skipped_bytes,
            truncated_tail: s.truncated_tail,
        }
    }
}

/// One sender in the log.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SenderReport {
    /// Frames from it.
    pub frames: u64,
    /// Its `HEARTBEAT.autopilot`, when it sent one (e.g. `MAV_AUTOPILOT_ARDUPILOTMEGA`).
    pub autopilot: Option<String>,
    /// Its `HEARTBEAT.type` (e.g. `MAV_TYPE_QUADROTOR`).
    pub vehicle_type: Option<String>,
    /// `GLOBAL_POSITION_INT` messages.
    pub positions: u64,
    /// Of those, with a position fix.
    pub fixes: u64,
    #[serde(skip)]
    pub(super) heartbeat: Option<(MavAutopilot, MavType)>,
}

/// How the own autopilot was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OwnChoice {
    /// The configured ids send positions in the log.
    Configured,
    /// The configured ids send none; another autopilot in the log does.
    Detected,
    /// No sender has a position fix: the configured ids, with nothing to go on.
    NotFound,
}

/// The own aircraft.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OwnReport {
    /// Its system id.
    pub system_id: u8,
    /// Its component id.
    pub component_id: u8,
    /// How it was chosen.
    pub chosen: OwnChoice,
    /// Its `HEARTBEAT.autopilot`.
    pub autopilot: Option<String>,
    /// Its `HEARTBEAT.type`.
    pub vehicle_type: Option<String>,
    /// The flavour its heartbeat identifies (`None`: none the daemon commands,
    /// e.g. a submarine or a rover).
    pub flavour_detected: Option<Autopilot>,
    /// The flavour the pipeline used (the detected one, else the configured one).
    pub flavour_used: Autopilot,
    /// `GLOBAL_POSITION_INT` messages from it.
    pub positions: u64,
    /// Of those, with a fix (the own track).
    pub fixes: usize,
    /// First fix: latitude, longitude (degrees), altitude (m above MSL).
    pub first_fix: Option<[f64; 3]>,
    /// Horizontal distance flown along the fixes, m.
    pub distance_flown_m: f64,
    /// Highest ground speed reported, m/s.
    pub max_speed_mps: f64,
    /// Items of the own mission the replayed daemon downloaded (home excluded).
    pub mission_items: usize,
}

/// A conflict: consecutive control steps at which one intruder came within
/// the conflict threshold of the own nominal path in some scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ConflictReport {
    /// ICAO address of the intruder, when known.
    pub icao: Option<u32>,
    /// The same in hex.
    pub icao_hex: Option<String>,
    /// MAVLink system id of the intruder, when it is one.
    pub system_id: Option<u8>,
    /// The world model's track id.
    pub track: u64,
    /// First step in conflict, log s.
    pub time_s: f64,
    /// Last step in conflict, log s.
    pub end_s: f64,
    /// Vehicle time of the first step, s.
    pub vehicle_time_s: f64,
    /// Steps in conflict.
    pub steps: u64,
    /// Smallest predicted distance of any scenario to the own nominal path
    /// over the conflict, m.
    pub predicted_min_separation_m: f64,
    /// When that closest approach was predicted to happen, log s.
    pub predicted_time_of_min_s: f64,
    /// Distance to the intruder when the conflict was first seen, m.
    pub distance_at_start_m: f64,
}

/// One step of one conflict (the conflicts CSV).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ConflictStep {
    /// Index into [`ReplayReport::conflicts`].
    pub conflict: usize,
    /// Log time of the step, s.
    pub time_s: f64,
    /// Vehicle time of the step, s.
    pub vehicle_time_s: f64,
    /// Distance to the intruder now, m.
    pub distance_m: f64,
    /// Predicted smallest distance to the nominal path, m.
    pub predicted_min_separation_m: f64,
    /// In how long, s.
    pub predicted_in_s: f64,
}

/// One interval under the replayed daemon's control.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EngagementReport {
    /// When it took control, log s.
    pub start_s: f64,
    /// When it handed back (or stood down), log s; `None` if it still held
    /// control at the end of the log.
    pub end_s: Option<f64>,
    /// The same in vehicle time, s.
    pub vehicle_start_s: f64,
    /// The same in vehicle time, s.
    pub vehicle_end_s: Option<f64>,
}

/// What a setpoint commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SetpointKind {
    /// `SET_POSITION_TARGET_LOCAL_NED`, velocity and yaw rate (ArduCopter, PX4).
    Velocity,
    /// `MAV_CMD_GUIDED_CHANGE_SPEED` and `_HEADING` (ArduPlane).
    SpeedHeading,
}

/// One setpoint the replayed daemon would have sent.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Setpoint {
    /// Log time, s.
    pub time_s: f64,
    /// The vehicle time it is for, ms.
    pub vehicle_time_ms: u64,
    /// What it commands.
    pub kind: SetpointKind,
    /// North velocity, m/s.
    pub vx_mps: Option<f64>,
    /// East velocity, m/s.
    pub vy_mps: Option<f64>,
    /// Yaw rate, rad/s.
    pub yaw_rate_radps: Option<f64>,
    /// Ground speed (velocity) or airspeed (plane), m/s.
    pub speed_mps: Option<f64>,
    /// Course, degrees clockwise from north.
    pub course_deg: Option<f64>,
}

/// The setpoints in short.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct SetpointSummary {
    /// Setpoints (a plane's speed + heading pair counts once).
    pub count: usize,
    /// First, log s.
    pub first_s: Option<f64>,
    /// Last, log s.
    pub last_s: Option<f64>,
}

/// The vehicle clock seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct VehicleClock {
    /// First vehicle time heard, s.
    pub first_s: Option<f64>,
    /// Last, s.
    pub last_s: Option<f64>,
    /// Times it went back (autopilot reboots).
    pub resets: u64,
}

/// The tlog timestamps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Timestamps {
    /// First record, s since the Unix epoch.
    pub start_unix_s: Option<f64>,
    /// Last record, s since the Unix epoch.
    pub end_unix_s: Option<f64>,
    /// Times a record is stamped earlier than the one before it.
    pub backwards: u64,
    /// Gaps of more than [`LINK_LOSS_TIMEOUT`] between records.
    pub gaps: u64,
    /// The longest gap, s.
    pub longest_gap_s: f64,
}

/// Everything a replay found: see the [`replay` module](super).
///
/// Serialises to the object `replay --json` prints and `report.json` holds;
/// the per-sample detail (the `#[serde(skip)]` fields) goes into the CSV
/// files and plots.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// The file, when read from one.
    pub file: Option<String>,
    /// Last record's timestamp minus the first's, s.
    pub duration_s: f64,
    /// The tlog timestamps.
    pub timestamps: Timestamps,
    /// The vehicle clock.
    pub vehicle_time: VehicleClock,
    /// What the reader read and skipped.
    pub frames: FrameCounts,
    /// Messages read, by type.
    pub messages: BTreeMap<String, u64>,
    /// Senders, `"system/component"`.
    pub senders: BTreeMap<String, SenderReport>,
    /// The own aircraft.
    pub own: OwnReport,
    /// Whether the log holds any traffic report.
    pub traffic: bool,
    /// One line: "nothing to avoid", or what there was.
    pub verdict: String,
    /// `rho`, m.
    pub rho_m: f64,
    /// `rho` plus the conflict margin, m.
    pub conflict_threshold_m: f64,
    /// Traffic tracks, closest first, with their closest approach (both
    /// aircraft placed at the same instant: see [`super::cpa`]).
    pub tracks: Vec<TrackReport>,
    /// Traffic reports without a usable position.
    pub refused_reports: u64,
    /// Conflicts the daemon would have seen.
    pub conflicts: Vec<ConflictReport>,
    /// Intervals the daemon would have held control.
    pub engagements: Vec<EngagementReport>,
    /// Setpoints it would have sent.
    pub setpoints: SetpointSummary,
    /// Every message it would have sent, by type.
    pub would_send: BTreeMap<String, u64>,
    /// Frames in the log from the daemon's own ids (a daemon was running
    /// when it was recorded), by type: compare with `would_send`.
    pub recorded_daemon: BTreeMap<String, u64>,
    /// Control steps run.
    pub control_steps: u64,
    /// MPC solves.
    pub solves: u64,
    /// MPC solve wall time, ms.
    pub solve_ms: Percentiles,
    /// Times the link would have counted as lost (log time).
    pub link_losses: u64,
    /// Of those, times the autopilot's heartbeats still came but its
    /// positions did not.
    pub position_losses: u64,
    /// Wall time of the replay, s.
    pub replay_wall_s: f64,
    /// Findings worth a reader's attention, one line each.
    pub notes: Vec<String>,
    /// The pipeline's own report (as `intentcas run --json-status`; its
    /// latency and link figures are zero: there is no link).
    pub daemon: DaemonReport,
    /// The own fixes.
    #[serde(skip)]
    pub own_track: Vec<OwnSample>,
    /// Every setpoint.
    #[serde(skip)]
    pub setpoint_list: Vec<Setpoint>,
    /// Every step of every conflict.
    #[serde(skip)]
    pub conflict_steps: Vec<ConflictStep>,
    /// The local frame of the positions.
    #[serde(skip)]
    pub origin: Option<LocalFrame>,
}

pub(super) fn verdict(r: &ReplayReport) -> String {
    if !r.traffic {
        return "nothing to avoid: the log holds no traffic (no ADSB_VEHICLE, \
                UTM_GLOBAL_POSITION or position of another aircraft)"
            .to_owned();
    }
    let closest = r
        .tracks
        .iter()
        .find_map(|t| t.min_separation_m.map(|d| (t, d)))
        .map_or_else(
            || "no report at a time with an own position".to_owned(),
            |(t, d)| {
                format!(
                    "closest {} at {d:.1} m at {:.1} s{}",
                    t.label(),
                    t.time_of_min_s.unwrap_or(f64::NAN),
                    if d < r.rho_m { " (inside rho)" } else { "" }
                )
            },
        );
    let tracks = format!("{} traffic track(s), {closest}", r.tracks.len());
    if r.conflicts.is_empty() {
        format!("{tracks}; no conflict: the daemon would not have acted")
    } else {
        format!(
            "{tracks}; {} conflict(s), {} engagement(s)",
            r.conflicts.len(),
            r.engagements.len()
        )
    }
}

pub(super) fn notes(r: &ReplayReport, ignored_positions: u64, config: &Config) -> Vec<String> {
    let mut notes = Vec::new();
    let own = &r.own;
    let configured = format!(
        "{}/{}",
        config.link.autopilot_system_id, config.link.autopilot_component_id
    );
    match own.chosen {
        OwnChoice::Configured => {}
        OwnChoice::Detected => notes.push(format!(
            "the configured autopilot sends no position fix in the log: {}/{} (the autopilot with the most fixes) was replayed as the own aircraft",
            own.system_id, own.component_id
        )),
        OwnChoice::NotFound => notes.push(if own.positions > 0 {
            format!(
                "the own autopilot {configured} sends GLOBAL_POSITION_INT without a position fix (lat, lon 0): no own track, no control step"
            )
        } else {
            format!(
                "no sender has a position fix; the configured autopilot {configured} sends no GLOBAL_POSITION_INT: no own track, no control step"
            )
        }),
    }
    if own.flavour_detected.is_none() && own.autopilot.is_some() {
        notes.push(format!(
            "the own heartbeat ({}, {}) is no flavour the daemon commands: mode numbers of {} used",
            own.autopilot.as_deref().unwrap_or("-"),
            own.vehicle_type.as_deref().unwrap_or("-"),
            own.flavour_used
        ));
    }
    if !r.recorded_daemon.is_empty() {
        let frames: u64 = r.recorded_daemon.values().sum();
        notes.push(format!(
            "the log holds {frames} frames from the daemon's own ids {}/{}: a daemon was running when it was recorded (compare recorded_daemon with would_send); the replay ignores them as input",
            config.link.system_id, config.link.component_id
        ));
    }
    if r.vehicle_time.resets > 0 {
        notes.push(format!(
            "the vehicle clock went back {} time(s) (autopilot reboot): the control loop started over each time",
            r.vehicle_time.resets
        ));
    }
    if r.timestamps.backwards > 0 {
        notes.push(format!(
            "tlog timestamps go backwards {} time(s): log times and separations around those points are unreliable",
            r.timestamps.backwards
        ));
    }
    if r.link_losses > 0 {
        notes.push(format!(
            "{} gap(s) of {} s or more without the autopilot's heartbeat or position: the daemon would have stopped streaming",
            r.link_losses,
            LINK_LOSS_TIMEOUT.as_secs()
        ));
    }
    let f = &r.frames;
    if f.bad_crc + f.unknown_id + f.undecodable + f.skipped_bytes + f.truncated_tail > 0 {
        notes.push(format!(
            "skipped: {} frame(s) with a bad checksum, {} of unknown message ids, {} undecodable, {} garbage byte(s), a final record cut short by {} byte(s)",
            f.bad_crc, f.unknown_id, f.undecodable, f.skipped_bytes, f.truncated_tail
        ));
    }
    for t in &r.tracks {
        if let Some(s) = t.extrapolated_at_min_s.filter(|&s| s > 0.0) {
            notes.push(format!(
                "the closest approach of {} rests on a position extrapolated {s:.1} s past its last report with the velocity reported (an own fix or a traffic report; none followed within {:.0} s)",
                t.label(),
                super::cpa::MAX_INTERPOLATION_GAP_S
            ));
        }
    }
    if r.refused_reports > 0 {
        notes.push(format!(
            "{} traffic report(s) without a usable position (no fix, out of range, ICAO 0)",
            r.refused_reports
        ));
    }
    if ignored_positions > 0 {
        notes.push(format!(
            "{ignored_positions} GLOBAL_POSITION_INT from systems that never said they fly (ground stations, companions): not traffic"
        ));
    }
    if r.daemon.rejected_total > 0 {
        let reasons = serde_json::to_value(r.daemon.rejected)
            .ok()
            .and_then(|v| {
                v.as_object().map(|o| {
                    o.iter()
                        .filter(|(_, n)| n.as_u64().is_some_and(|n| n > 0))
                        .map(|(k, n)| format!("{k} {n}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                })
            })
            .unwrap_or_default();
        notes.push(format!(
            "the world model refused {} message(s), as the daemon would have: {reasons}",
            r.daemon.rejected_total
        ));
    }
    if r.traffic && own.mission_items == 0 {
        notes.push(
            "no own mission was downloaded (the log holds no mission replies addressed to the daemon): conflicts are judged against the straight-on path and guidance does not take control"
                .to_owned(),
        );
    }
    notes
}

impl ReplayReport {
    /// The summary printed without `--json`.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let f = &self.frames;
        let _ = writeln!(
            s,
            "intentcas replay: {} ({:.1} s of log, {} frames: {} MAVLink 1, {} MAVLink 2)",
            self.file.as_deref().unwrap_or("tlog"),
            self.duration_s,
            f.read,
            f.mavlink1,
            f.mavlink2
        );
        let own = &self.own;
        let mut rows: Vec<(&str, String)> = vec![
            (
                "own aircraft",
                format!(
                    "{}/{} {} {} (flown as {}), {} fixes, {:.0} m flown, max {:.1} m/s",
                    own.system_id,
                    own.component_id,
                    own.autopilot.as_deref().unwrap_or("(no heartbeat)"),
                    own.vehicle_type.as_deref().unwrap_or(""),
                    own.flavour_used,
                    own.fixes,
                    own.distance_flown_m,
                    own.max_speed_mps
                ),
            ),
            ("verdict", self.verdict.clone()),
        ];
        for t in &self.tracks {
            rows.push((
                "track",
                format!(
                    "{}{}: {} reports, min {} at {}",
                    t.label(),
                    t.callsign
                        .as_deref()
                        .map_or(String::new(), |c| format!(" \"{c}\"")),
                    t.reports,
                    t.min_separation_m
                        .map_or("-".to_owned(), |d| format!("{d:.1} m")),
                    t.time_of_min_s
                        .map_or("-".to_owned(), |t| format!("{t:.1} s"))
                ),
            ));
        }
        for c in &self.conflicts {
            rows.push((
                "conflict",
                format!(
                    "{} from {:.1} to {:.1} s: predicted min {:.1} m (threshold {:.0} m)",
                    c.icao_hex.as_deref().map_or_else(
                        || c.system_id
                            .map_or("?".to_owned(), |s| format!("system {s}")),
                        |h| format!("ICAO {h}")
                    ),
                    c.time_s,
                    c.end_s,
                    c.predicted_min_separation_m,
                    self.conflict_threshold_m
                ),
            ));
        }
        for e in &self.engagements {
            rows.push((
                "engagement",
                format!(
                    "{:.1} s to {}",
                    e.start_s,
                    e.end_s
                        .map_or("the end of the log".to_owned(), |t| format!("{t:.1} s"))
                ),
            ));
        }
        rows.push((
            "would send",
            format!(
                "{} setpoints, {} COLLISION, {} commands",
                self.setpoints.count,
                self.would_send.get("COLLISION").copied().unwrap_or(0),
                self.would_send.get("COMMAND_LONG").copied().unwrap_or(0)
            ),
        ));
        rows.push((
            "control",
            format!(
                "{} steps, {} solves, solve p50 {:.2} ms p99 {:.2} ms max {:.2} ms; replayed in {:.2} s",
                self.control_steps,
                self.solves,
                self.solve_ms.p50,
                self.solve_ms.p99,
                self.solve_ms.max,
                self.replay_wall_s
            ),
        ));
        for n in &self.notes {
            rows.push(("note", n.clone()));
        }
        for (k, v) in rows {
            let _ = writeln!(s, "  {k:<13} {v}");
        }
        s
    }
}
