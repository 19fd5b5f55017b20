//! What a control step sees of the world: the own state, the route ahead,
//! and the nearest intruders in the vertical band as observations with
//! their intent, dead-reckoned to the step's time.
//!
//! Units: local NED metres, radians, m/s; vehicle ms.

use crate::config::Autopilot;
use crate::control::Observation;
use crate::geo::LocalFrame;
use crate::link::dialect::MissionState;
use crate::link::mission::{Mission, MissionItem};
use crate::model::{Point, State, bearing};
use crate::prediction::Intent;

use super::autopilot::AutopilotStatus;
use super::traffic::{self, TrackId};
use super::{MIN_OBSERVED_SPEED_MPS, OwnState, World};

/// What the daemon knows of one intruder that enters the MPC.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ThreatInfo {
    /// Its track.
    pub track: TrackId,
    /// ICAO address, when heard.
    pub icao: Option<u32>,
    /// MAVLink system id, when it is one.
    pub system_id: Option<u8>,
    /// Horizontal distance now, m.
    pub distance_m: f64,
    /// Its altitude minus ours, m, when known (in its own datum).
    pub vertical_m: Option<f64>,
}

/// What one control step sees.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    /// Vehicle time of the snapshot, ms.
    pub time_ms: u64,
    /// Own state.
    pub own: State,
    /// Own ground speed, m/s.
    pub own_speed: f64,
    /// Own altitude above MSL, m.
    pub own_alt_m: f64,
    /// The route ahead: the active mission item first, each heading toward
    /// the next (the last one: away from the one before). Empty without a
    /// mission.
    pub route: Vec<State>,
    /// Sequence number of the active mission item (the resume point).
    pub active_seq: Option<u16>,
    /// The active item as the autopilot last reported it (`MISSION_CURRENT`),
    /// without the progress we track while in control.
    pub reported_seq: Option<u16>,
    /// The mission says it is complete.
    pub mission_complete: bool,
    /// The nearest intruders in the vertical band, nearest first, at most
    /// `traffic.max_threats`.
    pub observations: Vec<Observation>,
    /// Who each observation is, in the same order.
    pub threats: Vec<ThreatInfo>,
    /// The autopilot's last heartbeat.
    pub autopilot: Option<AutopilotStatus>,
    /// The flavour in effect: the one the heartbeat identifies, else the configured one.
    pub flavour: Autopilot,
}

impl Snapshot {
    /// The MPC's target: the active mission item.
    pub fn target(&self) -> Option<State> {
        self.route.first().copied()
    }
}

impl World {
    /// What a control step at vehicle time `now_ms` sees; `None` until an
    /// own position has been heard.
    pub fn snapshot(&self, now_ms: u64) -> Option<Snapshot> {
        let own = self.own.as_ref()?;
        let frame = self.origin.as_ref()?;
        let active_seq = self.active_seq();
        let (route, mission_complete) = match (&self.mission, active_seq) {
            (Some(m), Some(seq)) => {
                let complete = self
                    .mission_current
                    .is_some_and(|(_, s)| s == MissionState::MISSION_STATE_COMPLETE);
                let mut route = route_from(m, seq, frame, Some(own.position));
                if route.is_empty() {
                    // Past the last item: the last one stays the target.
                    if let Some(last) = m.items.iter().rev().find(|i| i.global_position().is_some())
                    {
                        route = route_from(m, last.seq, frame, Some(own.position));
                    }
                }
                (route, complete || m.waypoints_from(seq).next().is_none())
            }
            _ => (Vec::new(), false),
        };
        let (observations, threats) = self.threats(own, frame, now_ms);
        Some(Snapshot {
            time_ms: now_ms,
            own: own.state(),
            own_speed: own.speed,
            own_alt_m: own.alt_m,
            route,
            active_seq,
            reported_seq: self.reported_seq(),
            mission_complete,
            observations,
            threats,
            autopilot: self.autopilot,
            flavour: self.flavour(),
        })
    }

    pub(super) fn threats(
        &self,
        own: &OwnState,
        frame: &LocalFrame,
        now_ms: u64,
    ) -> (Vec<Observation>, Vec<ThreatInfo>) {
        let s = &self.settings;
        let timeout = s.timeout_ms();
        let mut near: Vec<(f64, &traffic::Track, Point)> = self
            .traffic
            .tracks()
            .filter(|t| now_ms.saturating_sub(t.time_ms) <= timeout)
            .filter(|t| match t.altitude {
                None => true,
                Some(a) => {
                    let margin = traffic::datum_margin(
                        a.datum,
                        s.pressure_altitude_margin_m,
                        s.geoid_margin_m,
                    );
                    (a.m - own.alt_m).abs() <= s.traffic.vertical_band_m + margin
                }
            })
            .map(|t| {
                let p = t.position_at(now_ms);
                ((p - own.position).norm(), t, p)
            })
            .collect();
        // Ids are unique, so this is a total order and partitioning before
        // sorting keeps exactly the tracks (and order) a full sort would.
        let nearer = |a: &(f64, &traffic::Track, Point), b: &(f64, &traffic::Track, Point)| {
            a.0.total_cmp(&b.0).then(a.1.id.cmp(&b.1.id))
        };
        let k = s.traffic.max_threats;
        if k < near.len() {
            near.select_nth_unstable_by(k, nearer);
            near.truncate(k);
        }
        near.sort_unstable_by(nearer);
        let turn_rate_max = s.traffic.assumed_turn_rate_max_dps.to_radians();
        let mut observations = Vec::with_capacity(near.len());
        let mut threats = Vec::with_capacity(near.len());
        for (distance, track, p) in near {
            let course = track.course.unwrap_or_else(|| bearing(p, own.position));
            let speed = track
                .speed
                .unwrap_or(s.traffic.assumed_speed_mps)
                .max(MIN_OBSERVED_SPEED_MPS);
            let state = State::new(p.x, p.y, course);
            observations.push(Observation {
                state,
                speed,
                turn_rate_max,
                intent: self.intent_of(track, frame, p, now_ms),
            });
            threats.push(ThreatInfo {
                track: track.id,
                icao: track.keys.icao,
                system_id: track.keys.system_id,
                distance_m: distance,
                vertical_m: track.altitude.map(|a| a.m - own.alt_m),
            });
        }
        (observations, threats)
    }

    pub(super) fn intent_of(
        &self,
        track: &traffic::Track,
        frame: &LocalFrame,
        at: Point,
        now_ms: u64,
    ) -> Intent {
        let route = track
            .keys
            .system_id
            .and_then(|s| self.systems.get(&s))
            .and_then(|sys| {
                let mission = sys.mission.as_ref()?;
                let seq = sys
                    .current_seq
                    .or_else(|| mission.items.first().map(|i| i.seq))?;
                let route = route_from(mission, seq, frame, Some(at));
                (!route.is_empty()).then_some(route)
            });
        if let Some(route) = route {
            return Intent::Route(route);
        }
        let timeout = self.settings.timeout_ms();
        match track.next_waypoint {
            Some((p, t)) if now_ms.saturating_sub(t) <= timeout => Intent::Next(p),
            _ => Intent::None,
        }
    }
}

/// The mission's positional items from `seq` on as states in `frame`, each
/// heading toward the next; the last one heading away from the one before it
/// (or, alone, away from `before`).
pub fn route_from(
    mission: &Mission,
    seq: u16,
    frame: &LocalFrame,
    before: Option<Point>,
) -> Vec<State> {
    let local = |i: &MissionItem| {
        i.global_position()
            .and_then(|(lat, lon)| frame.to_local(lat, lon).ok())
    };
    let previous = mission
        .items
        .iter()
        .rev()
        .filter(|i| i.seq < seq)
        .find_map(local)
        .or(before);
    let points: Vec<Point> = mission.waypoints_from(seq).filter_map(local).collect();
    let mut route = Vec::with_capacity(points.len());
    for (i, &p) in points.iter().enumerate() {
        let from = if i > 0 { Some(points[i - 1]) } else { previous };
        let heading = match points.get(i + 1) {
            Some(&next) if next != p => bearing(p, next),
            _ => match from {
                Some(prev) if prev != p => bearing(prev, p),
                _ => 0.0,
            },
        };
        route.push(State::new(p.x, p.y, heading));
    }
    route
}
