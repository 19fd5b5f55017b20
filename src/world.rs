//! The world model: what the daemon knows of the own aircraft, its mission
//! and the traffic around it, built from MAVLink messages alone.
//!
//! [`World::apply`] takes one received message with the vehicle time at
//! which it arrived and updates the model; it does no I/O and reads no clock,
//! so the same bytes always give the same world (fuzzing, replay and the
//! tests drive it directly). [`World::snapshot`] gives what a control step
//! needs: the own [`State`], the route ahead (the active mission item first,
//! each heading toward the next one), the nearest intruders as
//! [`Observation`](crate::control::Observation)s with their intent, and the autopilot's mode.
//!
//! Who is believed for what:
//! - own state (`GLOBAL_POSITION_INT`, `ATTITUDE`, `HEARTBEAT`,
//!   `HOME_POSITION`, `MISSION_CURRENT`) only from the configured autopilot
//!   system *and* component id; anything else claiming to be the own
//!   aircraft is traffic or ignored;
//! - traffic from `ADSB_VEHICLE` (ADS-B receivers are components of the own
//!   system), `UTM_GLOBAL_POSITION` (except the autopilot's own broadcast of
//!   itself, which PX4 sends) and `GLOBAL_POSITION_INT` of other MAVLink
//!   systems whose heartbeat says they are aircraft, from any sender or, when
//!   `traffic.sources` lists some, from those only ([`World::apply_from`]
//!   knows the sender's endpoint); [`traffic`] fuses them into one track per
//!   aircraft;
//! - intent: a MAVLink traffic system's mission (downloaded by
//!   [`TrafficMissions`], bounded per system and in all, and given with
//!   [`World::set_system_mission`]) is [`Intent::Route`](crate::prediction::Intent::Route); the
//!   `next_lat/lon` of `UTM_GLOBAL_POSITION` is [`Intent::Next`](crate::prediction::Intent::Next); otherwise
//!   [`Intent::None`](crate::prediction::Intent::None) (a straight line).
//!
//! What no single message can do: reset or move the vehicle clock by more
//! than [`MAX_CLOCK_STEP_MS`] ([`clock`]: a jump is believed when the next
//! message agrees), move the own position further than the speed ceiling
//! allows in the time the clock says has passed (a position that does is
//! believed only after a series of them agree), or change the autopilot's
//! mode or armed state as the world shows it (two heartbeats in a row must
//! agree): so no one message stands the daemon down or keeps it from
//! engaging. The price: a pilot's mode change is seen one heartbeat (1 s at
//! the autopilots' 1 Hz) after the first heartbeat that shows it, and the
//! first message after a reboot or a silence of more than
//! [`MAX_CLOCK_STEP_MS`] is refused.
//!
//! Units and frames: the local NED plane of [`crate::geo::LocalFrame`] around
//! the first own position heard (or `HOME_POSITION` when it comes first; the
//! origin never moves afterwards, since every plan lives in it); SI inside;
//! vehicle-clock milliseconds (`time_boot_ms`) for every time.
//!
//! Altitudes and the vertical band: the own altitude is
//! `GLOBAL_POSITION_INT.alt` (above MSL). ADS-B geometric altitude is
//! compared with it directly. ADS-B *pressure* altitude (QNH) is not
//! geometric: it differs with the weather and the air temperature by tens of
//! metres, so instead of converting it with numbers we do not have, the band
//! is widened by [`PRESSURE_ALTITUDE_MARGIN_M`] for it. `UTM_GLOBAL_POSITION`
//! altitude is above the WGS-84 ellipsoid, which differs from MSL by the
//! geoid undulation (within about +-107 m on Earth): widened by
//! [`GEOID_MARGIN_M`]. Traffic with no valid altitude is kept (it may be at
//! ours). A track is ignored when even the widened band excludes it.
//!
//! Limitations: a traffic report carries no vehicle timestamp, so it is
//! stamped with the arrival time given to `apply` (less ADS-B's `tslc`);
//! positions are dead-reckoned at constant velocity to the snapshot time.
//! An intruder whose course is unknown is assumed to fly straight at the own
//! aircraft (the worst case for a straight-line prediction).

mod autopilot;
pub mod clock;
pub mod missions;
mod own;
pub mod plausibility;
mod reports;
mod snapshot;
#[cfg(test)]
mod tests;
pub mod traffic;

use std::collections::BTreeMap;
use std::net::SocketAddr;

use crate::config::{Autopilot, Config, TrafficConfig};
use crate::geo::LocalFrame;
use crate::link::dialect::MissionState;
use crate::link::mission::Mission;
use crate::link::{Identity, MavHeader, MavMessage};
use crate::model::{Point, State, Vector};

pub use autopilot::{AutopilotStatus, TrafficSystem, detect_flavour, is_aircraft};
pub use clock::{CLOCK_RESET_BACKWARDS_MS, LATE_DATAGRAM_MAX_MS, MAX_CLOCK_STEP_MS};
pub use missions::{MissionLimits, TrafficMissionStats, TrafficMissions};
pub use snapshot::{Snapshot, ThreatInfo, route_from};

use clock::VehicleClock;
use plausibility::{RejectCounts, RejectLog, Rejection};
use traffic::{JumpSeries, TrackId, Traffic};

/// Below this speed the velocity says nothing about the course, m/s.
pub const MIN_COURSE_SPEED_MPS: f64 = 1.0;
/// An `ATTITUDE` yaw older than this is no heading fallback, ms.
pub const ATTITUDE_MAX_AGE_MS: u64 = 1_000;
/// Vertical band widening for ADS-B pressure (QNH) altitudes, m.
pub const PRESSURE_ALTITUDE_MARGIN_M: f64 = 100.0;
/// Vertical band widening for WGS-84 ellipsoidal altitudes (geoid undulation), m.
pub const GEOID_MARGIN_M: f64 = 110.0;
/// Intruders are predicted at no less than this speed (the predictor needs a
/// positive one; a hovering aircraft becomes a slow one), m/s.
pub const MIN_OBSERVED_SPEED_MPS: f64 = 0.5;
/// Most MAVLink traffic systems followed at once (a heartbeat of another
/// is refused as [`Rejection::Capacity`] until one falls silent for
/// `traffic.track_timeout_s`).
pub const MAX_TRAFFIC_SYSTEMS: usize = 32;
/// The own aircraft has reached a mission item within this distance, m.
pub const ARRIVAL_RADIUS_M: f64 = crate::sim::ARRIVAL_RADIUS_M;
/// `GLOBAL_POSITION_INT.hdg` when the heading is unknown.
const HDG_UNKNOWN: u16 = u16::MAX;

/// What the world model needs from the configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldSettings {
    /// Our own ids: frames from them are echoes, never input.
    pub identity: Identity,
    /// The autopilot's system id.
    pub autopilot_system_id: u8,
    /// The autopilot's component id.
    pub autopilot_component_id: u8,
    /// The configured autopilot flavour (until a heartbeat says otherwise).
    pub autopilot: Autopilot,
    /// `[traffic]`.
    pub traffic: TrafficConfig,
    /// See [`PRESSURE_ALTITUDE_MARGIN_M`].
    pub pressure_altitude_margin_m: f64,
    /// See [`GEOID_MARGIN_M`].
    pub geoid_margin_m: f64,
    /// See [`ARRIVAL_RADIUS_M`].
    pub arrival_radius_m: f64,
}

impl WorldSettings {
    /// The settings of `config`, named constants for what it has no key for.
    pub fn from_config(config: &Config) -> Self {
        Self {
            identity: Identity {
                system_id: config.link.system_id,
                component_id: config.link.component_id,
            },
            autopilot_system_id: config.link.autopilot_system_id,
            autopilot_component_id: config.link.autopilot_component_id,
            autopilot: config.link.autopilot,
            traffic: config.traffic.clone(),
            pressure_altitude_margin_m: PRESSURE_ALTITUDE_MARGIN_M,
            geoid_margin_m: GEOID_MARGIN_M,
            arrival_radius_m: ARRIVAL_RADIUS_M,
        }
    }

    fn timeout_ms(&self) -> u64 {
        (self.traffic.track_timeout_s * 1000.0) as u64
    }
}

/// Where the own heading came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum HeadingSource {
    /// `GLOBAL_POSITION_INT.hdg`, the nose (below the course speed).
    Reported,
    /// The direction of the velocity: the course over ground, preferred
    /// whenever the aircraft moves (a crabbing plane's nose is not).
    Velocity,
    /// `ATTITUDE.yaw`.
    Attitude,
    /// The last heading known.
    Previous,
    /// Nothing: north.
    Unknown,
}

/// The own aircraft.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnState {
    /// `time_boot_ms` of the position.
    pub time_ms: u64,
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude above MSL, m.
    pub alt_m: f64,
    /// Altitude above home, m.
    pub relative_alt_m: f64,
    /// Position in the local plane.
    pub position: Point,
    /// Ground velocity (north, east), m/s.
    pub velocity: Vector,
    /// Ground speed, m/s.
    pub speed: f64,
    /// Heading, rad clockwise from north.
    pub heading: f64,
    /// Where the heading came from.
    pub heading_source: HeadingSource,
}

impl OwnState {
    /// The unicycle state.
    pub fn state(&self) -> State {
        State::new(self.position.x, self.position.y, self.heading)
    }
}

/// What one [`World::apply`] changed, for the caller's bookkeeping.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Applied {
    /// The vehicle clock advanced to this time, ms.
    pub vehicle_time: Option<u64>,
    /// A new own position at this `time_boot_ms`.
    pub own_position: Option<u64>,
    /// The vehicle clock went backwards, confirmed by a second message: the
    /// autopilot rebooted.
    pub clock_reset: bool,
    /// A heartbeat from the autopilot.
    pub autopilot_heartbeat: bool,
    /// A MAVLink traffic system heard for the first time: (system, component).
    pub new_traffic_system: Option<(u8, u8)>,
    /// The report was refused.
    pub rejected: Option<Rejection>,
    /// Fields refused while the rest of the message was used (an own
    /// heading out of range, a UTM next waypoint off the map): each is
    /// counted in [`World::rejected`] too, so the counts there are
    /// `rejected` plus these over every message.
    pub ignored_fields: Vec<Rejection>,
    /// The traffic track this report updated or opened.
    pub track: Option<TrackId>,
}

/// Counters of the world model.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct WorldCounters {
    /// Messages applied.
    pub messages: u64,
    /// Own positions accepted.
    pub own_positions: u64,
    /// Traffic reports accepted.
    pub traffic_reports: u64,
    /// Own-state messages from senders that are not the configured autopilot.
    pub foreign_own_state: u64,
    /// Reports of the own transponder or the own UTM broadcast, skipped.
    pub own_echoes: u64,
    /// Vehicle clock resets (autopilot reboots).
    pub clock_resets: u64,
    /// Confirmed forward jumps of the vehicle clock (the autopilot silent
    /// for longer than [`MAX_CLOCK_STEP_MS`]).
    pub clock_resumes: u64,
    /// Changes of the autopilot's mode, armed state or type taken (each
    /// shown by two heartbeats in a row).
    pub autopilot_changes: u64,
    /// Autopilot heartbeats that showed a change no next heartbeat
    /// confirmed, ignored.
    pub lone_heartbeats: u64,
    /// Autopilot heartbeats older than a frame already heard (by sequence
    /// number: reordered or duplicated), whose mode was not believed.
    pub stale_heartbeats: u64,
    /// Tracks dropped for age.
    pub expired_tracks: u64,
    /// Most tracks held at once.
    pub max_tracks: usize,
    /// Configured flavour contradicted by the heartbeat (times noticed).
    pub flavour_mismatches: u64,
}

/// The world model: see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct World {
    settings: WorldSettings,
    origin: Option<LocalFrame>,
    own: Option<OwnState>,
    attitude: Option<(f64, u64)>,
    autopilot: Option<AutopilotStatus>,
    /// A heartbeat that differs from `autopilot`, waiting for the next to
    /// confirm it.
    autopilot_pending: Option<AutopilotStatus>,
    /// The newest frame sequence number heard from the autopilot.
    autopilot_seq: Option<u8>,
    lone_logged_ms: Option<u64>,
    clock: VehicleClock,
    mission: Option<Mission>,
    mission_current: Option<(u16, MissionState)>,
    progress: Option<u16>,
    tracking_progress: bool,
    traffic: Traffic,
    systems: BTreeMap<u8, TrafficSystem>,
    rejects: RejectLog,
    counters: WorldCounters,
    /// Own positions refused in a row as jumps.
    own_jumps: JumpSeries,
}

impl World {
    /// An empty world.
    pub fn new(settings: WorldSettings) -> Self {
        Self {
            settings,
            origin: None,
            own: None,
            attitude: None,
            autopilot: None,
            autopilot_pending: None,
            autopilot_seq: None,
            lone_logged_ms: None,
            clock: VehicleClock::default(),
            mission: None,
            mission_current: None,
            progress: None,
            tracking_progress: false,
            traffic: Traffic::new(),
            systems: BTreeMap::new(),
            rejects: RejectLog::default(),
            counters: WorldCounters::default(),
            own_jumps: JumpSeries::default(),
        }
    }

    /// The settings.
    pub fn settings(&self) -> &WorldSettings {
        &self.settings
    }

    /// The local frame, once an own position or home has been heard.
    pub fn origin(&self) -> Option<&LocalFrame> {
        self.origin.as_ref()
    }

    /// The own aircraft, once heard.
    pub fn own(&self) -> Option<&OwnState> {
        self.own.as_ref()
    }

    /// The autopilot as its heartbeats confirm it: the first heartbeat, then
    /// each change shown by two in a row.
    pub fn autopilot(&self) -> Option<&AutopilotStatus> {
        self.autopilot.as_ref()
    }

    /// A heartbeat that differs from [`World::autopilot`] and waits for the
    /// next one to confirm it (a mode change on its way, or a lone forgery).
    pub fn autopilot_pending(&self) -> Option<&AutopilotStatus> {
        self.autopilot_pending.as_ref()
    }

    /// The flavour in effect (see [`Snapshot::flavour`]).
    pub fn flavour(&self) -> Autopilot {
        self.autopilot
            .and_then(|a| a.detected())
            .unwrap_or(self.settings.autopilot)
    }

    /// The latest vehicle time heard from the autopilot, ms.
    pub fn vehicle_time_ms(&self) -> Option<u64> {
        self.clock.now()
    }

    /// Whether a traffic message from `system_id` that arrived from `from`
    /// (`None`: not known) may be taken: `traffic.sources` is empty or lists
    /// the system or the endpoint. The caller checks traffic systems'
    /// mission messages with it, as [`World::apply_from`] does the rest.
    pub fn accepts_traffic_from(&self, system_id: u8, from: Option<SocketAddr>) -> bool {
        self.settings.traffic.accepts(u32::from(system_id), from)
    }

    /// The own mission.
    pub fn mission(&self) -> Option<&Mission> {
        self.mission.as_ref()
    }

    /// The traffic tracks.
    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }

    /// MAVLink traffic systems heard.
    pub fn systems(&self) -> &BTreeMap<u8, TrafficSystem> {
        &self.systems
    }

    /// Refused reports by reason.
    pub fn rejected(&self) -> RejectCounts {
        self.rejects.counts()
    }

    /// Counters.
    pub fn counters(&self) -> WorldCounters {
        self.counters
    }

    /// Sets the own mission (from the mission client). Progress kept by
    /// [`World::set_tracking_progress`] starts over.
    pub fn set_own_mission(&mut self, mission: Mission) {
        self.mission = Some(mission);
        self.progress = None;
    }

    /// Sets the mission of MAVLink traffic system `system_id` (one the world
    /// follows; for others it is dropped). [`TrafficMissions`] keeps these
    /// within `traffic.max_mission_items*`.
    pub fn set_system_mission(&mut self, system_id: u8, mission: Mission) {
        if let Some(s) = self.systems.get_mut(&system_id) {
            s.mission = Some(mission);
        }
    }

    /// Drops the mission of traffic system `system_id`; returns it.
    pub fn clear_system_mission(&mut self, system_id: u8) -> Option<Mission> {
        self.systems.get_mut(&system_id)?.mission.take()
    }

    /// Mission items (home included) held for traffic systems.
    pub fn system_mission_items(&self) -> usize {
        self.systems
            .values()
            .filter_map(|s| s.mission.as_ref())
            .map(Mission::len)
            .sum()
    }

    /// While the daemon flies the aircraft the autopilot does not advance
    /// its mission: with `true` the world moves the active item on itself
    /// when the own aircraft comes within [`WorldSettings::arrival_radius_m`]
    /// of it; with `false` the autopilot's `MISSION_CURRENT` is the truth.
    pub fn set_tracking_progress(&mut self, tracking: bool) {
        self.tracking_progress = tracking;
        if !tracking {
            self.progress = None;
        }
    }

    /// Applies one message received at vehicle time `now_ms` (the caller's
    /// latest vehicle time: traffic reports carry none of their own), from
    /// an endpoint not known: [`World::apply_from`] with `None`.
    pub fn apply(&mut self, header: &MavHeader, message: &MavMessage, now_ms: u64) -> Applied {
        self.apply_from(header, message, now_ms, None)
    }

    /// Applies one message as [`World::apply`], received from `from` (the
    /// link's sender address; `None` when not known, as in a replay or on a
    /// serial link, where only `traffic.sources` system ids can match).
    pub fn apply_from(
        &mut self,
        header: &MavHeader,
        message: &MavMessage,
        now_ms: u64,
        from: Option<SocketAddr>,
    ) -> Applied {
        self.counters.messages += 1;
        let mut applied = Applied::default();
        let me = self.settings.identity;
        let sender = header.system_id;
        let ap_system = u32::from(self.settings.autopilot_system_id);
        if sender == u32::from(me.system_id) && header.component_id == me.component_id {
            // Our own frames reflected by a router are never input.
            return applied;
        }
        let from_autopilot =
            sender == ap_system && header.component_id == self.settings.autopilot_component_id;
        // Another MAVLink system (not a component of ours) may be traffic.
        let other_system = u8::try_from(sender)
            .ok()
            .filter(|&s| u32::from(s) != ap_system && s != me.system_id && s != 0);
        let source_ok = self.settings.traffic.accepts(sender, from);
        // A heartbeat carries no time: the frame's sequence number tells a
        // late (reordered) or duplicated one from a new one, which matters
        // because two heartbeats in a row change the mode we believe.
        // A repeat of the newest number (a duplicated datagram) is not told
        // apart: it may confirm a change one heartbeat early.
        let stale_heartbeat = from_autopilot && {
            let seq = header.sequence;
            let stale = self
                .autopilot_seq
                .is_some_and(|last| seq.wrapping_sub(last) >= 128);
            if !stale {
                self.autopilot_seq = Some(seq);
            }
            stale && matches!(message, MavMessage::HEARTBEAT(_))
        };
        let result = match message {
            MavMessage::GLOBAL_POSITION_INT(d) if from_autopilot => {
                self.own_position(d, &mut applied)
            }
            MavMessage::GLOBAL_POSITION_INT(_) if other_system.is_some() && !source_ok => {
                Err(Rejection::Source)
            }
            MavMessage::GLOBAL_POSITION_INT(d) => match other_system {
                Some(s) => self
                    .system_position(s, d, now_ms)
                    .map(|track| applied.track = track),
                None => {
                    self.counters.foreign_own_state += 1;
                    Ok(())
                }
            },
            MavMessage::ATTITUDE(d) if from_autopilot => {
                let t = u64::from(d.time_boot_ms);
                plausibility::yaw(d.yaw).and_then(|yaw| {
                    let verdict = self.judge_clock(t, clock::Clocked::Attitude)?;
                    self.commit_clock(t, verdict, &mut applied);
                    self.attitude = Some((yaw, t));
                    Ok(())
                })
            }
            MavMessage::HEARTBEAT(d) if from_autopilot => {
                // Still a sign of life; only its mode is not believed.
                if stale_heartbeat {
                    self.counters.stale_heartbeats += 1;
                } else {
                    self.autopilot_heartbeat(d, now_ms);
                }
                applied.autopilot_heartbeat = true;
                Ok(())
            }
            MavMessage::HEARTBEAT(d) => match other_system {
                Some(_) if is_aircraft(d.mavtype) && !source_ok => Err(Rejection::Source),
                Some(s) => self
                    .system_heartbeat(s, header.component_id, d, now_ms)
                    .map(|new| applied.new_traffic_system = new),
                None => Ok(()),
            },
            MavMessage::HOME_POSITION(d) if from_autopilot => {
                if self.origin.is_none() {
                    self.set_origin(d.latitude, d.longitude, f64::from(d.altitude) / 1000.0)
                } else {
                    Ok(())
                }
            }
            MavMessage::MISSION_CURRENT(d) if from_autopilot => {
                self.mission_current = Some((d.seq, d.mission_state));
                Ok(())
            }
            MavMessage::MISSION_CURRENT(d) => {
                match other_system.and_then(|s| self.systems.get_mut(&s)) {
                    Some(_) if !source_ok => Err(Rejection::Source),
                    Some(sys) => {
                        sys.current_seq = Some(d.seq);
                        Ok(())
                    }
                    None => Ok(()),
                }
            }
            #[allow(deprecated)] // MISSION_ITEM: the legacy form is still spoken
            MavMessage::MISSION_COUNT(_)
            | MavMessage::MISSION_ITEM_INT(_)
            | MavMessage::MISSION_ITEM(_)
                if !source_ok && other_system.is_some_and(|s| self.systems.contains_key(&s)) =>
            {
                // A followed system's mission from a sender it is not:
                // [`TrafficMissions`] ignores it too.
                Err(Rejection::Source)
            }
            MavMessage::ADSB_VEHICLE(_) | MavMessage::UTM_GLOBAL_POSITION(_)
                if !source_ok && !from_autopilot =>
            {
                Err(Rejection::Source)
            }
            MavMessage::ADSB_VEHICLE(d) => self.adsb(d, now_ms).map(|track| applied.track = track),
            MavMessage::UTM_GLOBAL_POSITION(d) => self
                .utm(d, from_autopilot, other_system, now_ms, &mut applied)
                .map(|track| applied.track = track),
            MavMessage::ATTITUDE(_) | MavMessage::HOME_POSITION(_) => {
                self.counters.foreign_own_state += 1;
                Ok(())
            }
            _ => Ok(()),
        };
        if let Err(reason) = result {
            let what = message_name(message);
            let at = self.clock.now().unwrap_or(now_ms);
            self.rejects.reject(
                reason,
                format_args!("{what} from {sender}/{}", header.component_id),
                at,
            );
            applied.rejected = Some(reason);
        }
        self.counters.max_tracks = self.counters.max_tracks.max(self.traffic.len());
        applied
    }
}

impl World {
    /// Counts and logs one field refused while the rest of its message is
    /// used.
    fn reject_field(&mut self, reason: Rejection, what: &str, at_ms: u64, applied: &mut Applied) {
        self.rejects.reject(reason, what, at_ms);
        applied.ignored_fields.push(reason);
    }
}

fn message_name(message: &MavMessage) -> &'static str {
    use mavlink::Message;
    message.message_name()
}
