//! The own aircraft in the world model: the vehicle clock, the local
//! origin, own position and heading, the autopilot's heartbeat, MAVLink
//! traffic systems' heartbeats, and progress along the own mission.
//!
//! Units: vehicle ms, local NED metres, radians.

use tracing::{info, warn};

use crate::geo::{Geodetic, LocalFrame};
use crate::link::dialect::{GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA};
use crate::model::{Point, Vector};

use super::autopilot::{AutopilotStatus, TrafficSystem, is_aircraft, status_of};
use super::clock::{ClockVerdict, Clocked};
use super::plausibility::{REJECT_LOG_INTERVAL_MS, Rejection, heading_cdeg, latitude, longitude};
use super::traffic::JUMP_SLACK_M;
use super::{
    ATTITUDE_MAX_AGE_MS, Applied, CLOCK_RESET_BACKWARDS_MS, HDG_UNKNOWN, HeadingSource,
    MAX_TRAFFIC_SYSTEMS, MIN_COURSE_SPEED_MPS, OwnState, World,
};

impl World {
    /// Judges the time of a message on the autopilot's clock (see
    /// [`super::clock`]): a jump not yet confirmed is refused, and so is a
    /// late datagram.
    pub(super) fn judge_clock(&mut self, t: u64, kind: Clocked) -> Result<ClockVerdict, Rejection> {
        match self.clock.judge(t, kind) {
            ClockVerdict::Jump => Err(Rejection::ClockJump),
            ClockVerdict::Late => Err(Rejection::OutOfOrder),
            verdict => Ok(verdict),
        }
    }

    /// Moves the vehicle clock for a message taken at `t`; a confirmed
    /// reboot starts the world over.
    pub(super) fn commit_clock(&mut self, t: u64, verdict: ClockVerdict, applied: &mut Applied) {
        if !self.clock.commit(t, verdict) {
            return;
        }
        applied.vehicle_time = Some(t);
        match verdict {
            ClockVerdict::Rebooted { from_ms } => {
                warn!(
                    "world: the vehicle clock went back from {from_ms} ms to {t} ms and the next message agrees: the autopilot rebooted; starting over"
                );
                self.counters.clock_resets += 1;
                // A rebooted autopilot numbers its frames from 0 again.
                self.autopilot_seq = None;
                self.traffic.clear();
                self.own = None;
                self.own_jumps.clear();
                self.attitude = None;
                self.progress = None;
                for s in self.systems.values_mut() {
                    s.status.heard_ms = t;
                }
                if let Some(a) = &mut self.autopilot {
                    a.heard_ms = t;
                }
                self.autopilot_pending = None;
                applied.clock_reset = true;
            }
            ClockVerdict::Resumed { from_ms } => {
                self.counters.clock_resumes += 1;
                info!(
                    "world: the vehicle clock jumped from {from_ms} ms to {t} ms and the next message agrees: the autopilot was silent for {:.1} s",
                    t.saturating_sub(from_ms) as f64 / 1000.0
                );
            }
            _ => {}
        }
    }

    pub(super) fn set_origin(
        &mut self,
        lat_e7: i32,
        lon_e7: i32,
        alt_m: f64,
    ) -> Result<(), Rejection> {
        let lat = latitude(lat_e7)?;
        let lon = longitude(lon_e7)?;
        if lat_e7 == 0 && lon_e7 == 0 {
            return Err(Rejection::NoFix);
        }
        if !alt_m.is_finite() {
            return Err(Rejection::NonFinite);
        }
        let frame =
            LocalFrame::new(Geodetic::new(lat, lon, alt_m)).map_err(|_| Rejection::Latitude)?;
        info!("world: local origin at {lat:.7}, {lon:.7}, {alt_m:.1} m");
        self.origin = Some(frame);
        Ok(())
    }

    pub(super) fn own_position(
        &mut self,
        d: &GLOBAL_POSITION_INT_DATA,
        applied: &mut Applied,
    ) -> Result<(), Rejection> {
        let t = u64::from(d.time_boot_ms);
        let last = self.own.as_ref().map(|o| o.time_ms);
        if let Some(last) = last {
            if t == last {
                return Err(Rejection::Duplicate);
            }
            if t < last && t + CLOCK_RESET_BACKWARDS_MS >= last {
                return Err(Rejection::OutOfOrder);
            }
        }
        let lat = latitude(d.lat)?;
        let lon = longitude(d.lon)?;
        if d.lat == 0 && d.lon == 0 {
            return Err(Rejection::NoFix);
        }
        let velocity = Vector::new(f64::from(d.vx), f64::from(d.vy)) / 100.0;
        let speed = velocity.norm();
        if speed > self.settings.traffic.speed_ceiling_mps {
            return Err(Rejection::Speed);
        }
        let verdict = self.judge_clock(t, Clocked::Position)?;
        let confirmed_jump = matches!(
            verdict,
            ClockVerdict::Rebooted { .. } | ClockVerdict::Resumed { .. }
        );
        if confirmed_jump {
            // Two messages agree on the new clock: it holds whatever this
            // position turns out to be (a reboot forgets the old one).
            self.commit_clock(t, verdict, applied);
        }
        let alt_m = f64::from(d.alt) / 1000.0;
        let checked = match &self.origin {
            Some(frame) => {
                let position = frame.to_local(lat, lon).map_err(|_| Rejection::Latitude)?;
                self.check_own_jump(t, position, velocity)?;
                Some(position)
            }
            None => None,
        };
        if !confirmed_jump {
            self.commit_clock(t, verdict, applied);
        }
        let position = match checked {
            Some(position) => position,
            None => {
                self.set_origin(d.lat, d.lon, alt_m)?;
                let frame = self.origin.as_ref().ok_or(Rejection::NoOrigin)?;
                frame.to_local(lat, lon).map_err(|_| Rejection::Latitude)?
            }
        };
        let reported = match d.hdg {
            HDG_UNKNOWN => None,
            h => match heading_cdeg(h) {
                Ok(h) => Some(h),
                Err(r) => {
                    self.reject_field(r, "GLOBAL_POSITION_INT.hdg of the autopilot", t, applied);
                    None
                }
            },
        };
        let attitude = self
            .attitude
            .filter(|&(_, at)| t.abs_diff(at) <= ATTITUDE_MAX_AGE_MS)
            .map(|(yaw, _)| yaw);
        let previous = self.own.as_ref().map(|o| o.heading);
        // The controller's model moves the aircraft along its heading, so
        // what it needs is the course over ground: in wind a plane's nose
        // (`hdg`, as ArduPlane reports it) points off its track by the crab
        // angle. Moving, the velocity gives the course; hovering, the nose.
        let (heading, heading_source) = if speed >= MIN_COURSE_SPEED_MPS {
            (velocity.y.atan2(velocity.x), HeadingSource::Velocity)
        } else if let Some(h) = reported {
            (h, HeadingSource::Reported)
        } else if let Some(yaw) = attitude {
            (yaw, HeadingSource::Attitude)
        } else if let Some(h) = previous {
            (h, HeadingSource::Previous)
        } else {
            (0.0, HeadingSource::Unknown)
        };
        self.own = Some(OwnState {
            time_ms: t,
            lat_deg: lat,
            lon_deg: lon,
            alt_m,
            relative_alt_m: f64::from(d.relative_alt) / 1000.0,
            position,
            velocity,
            speed,
            heading,
            heading_source,
        });
        self.counters.own_positions += 1;
        applied.own_position = Some(t);
        self.update_progress(position);
        let timeout = self.settings.timeout_ms();
        self.counters.expired_tracks += self.traffic.expire(t, timeout) as u64;
        self.systems
            .retain(|_, s| t.saturating_sub(s.status.heard_ms) <= timeout);
        Ok(())
    }

    /// Refuses an own position further from the last one (dead-reckoned)
    /// than the speed ceiling allows in the time the autopilot's clock says
    /// has passed. That time is bounded: one message moves the clock by at
    /// most [`MAX_CLOCK_STEP_MS`](super::MAX_CLOCK_STEP_MS), so one message
    /// moves the own position by at most the ceiling times that plus
    /// [`JUMP_SLACK_M`]. After [`JUMP_STRIKES`](super::traffic::JUMP_STRIKES)
    /// refusals in a row that agree with one another (each where the one
    /// before, flown on, would be) the autopilot has really moved its
    /// estimate (an EKF reset after a GNSS glitch) and we follow it, as it
    /// does; refusals scattered about are no such series.
    fn check_own_jump(
        &mut self,
        t: u64,
        position: Point,
        velocity: Vector,
    ) -> Result<(), Rejection> {
        let Some(own) = &self.own else {
            return Ok(());
        };
        let ceiling = self.settings.traffic.speed_ceiling_mps;
        let dt = t.saturating_sub(own.time_ms) as f64 / 1000.0;
        let expected = own.position + own.velocity * dt;
        let moved = (position - expected).norm();
        if moved <= ceiling * dt + JUMP_SLACK_M {
            self.own_jumps.clear();
            return Ok(());
        }
        if self.own_jumps.strike(position, Some(velocity), t, ceiling) {
            warn!(
                "world: the autopilot's position moved {moved:.0} m in {dt:.1} s and stays there: following it"
            );
            return Ok(());
        }
        Err(Rejection::Jump)
    }

    /// A heartbeat of the autopilot. The first one is believed; after it a
    /// change of mode, armed state or type is believed only when the next
    /// heartbeat shows the same: a lone heartbeat that differs changes
    /// nothing (and is counted). At the autopilot's 1 Hz heartbeat (MAVLink's
    /// convention; ArduPilot and PX4 both) a pilot's mode change is seen one
    /// heartbeat later than before, 1 to 2 s after it; while a change waits
    /// for its confirmation, [`World::autopilot_pending`] shows it.
    pub(super) fn autopilot_heartbeat(&mut self, d: &HEARTBEAT_DATA, now_ms: u64) {
        let status = status_of(d, now_ms);
        let Some(confirmed) = self.autopilot else {
            self.take_autopilot(status);
            return;
        };
        if same_state(&confirmed, &status) {
            if let Some(lone) = self.autopilot_pending.take() {
                self.lone_heartbeat(&lone, now_ms);
            }
            self.autopilot = Some(status);
            return;
        }
        match self.autopilot_pending {
            Some(pending) if same_state(&pending, &status) => {
                info!(
                    "world: the autopilot's heartbeat shows custom_mode {} ({}) twice in a row (was {} ({})): taken",
                    status.custom_mode,
                    armed_name(status.armed),
                    confirmed.custom_mode,
                    armed_name(confirmed.armed)
                );
                self.autopilot_pending = None;
                self.counters.autopilot_changes += 1;
                self.take_autopilot(status);
            }
            Some(lone) => {
                self.lone_heartbeat(&lone, now_ms);
                self.autopilot_pending = Some(status);
            }
            None => self.autopilot_pending = Some(status),
        }
    }

    fn take_autopilot(&mut self, status: AutopilotStatus) {
        if let Some(detected) = status.detected() {
            let changed = self.autopilot.and_then(|a| a.detected()) != Some(detected);
            if changed && detected != self.settings.autopilot {
                self.counters.flavour_mismatches += 1;
                warn!(
                    "world: link.autopilot is {} but the autopilot's heartbeat says {detected}: using {detected} for mode numbers and missions",
                    self.settings.autopilot
                );
            }
        }
        self.autopilot = Some(status);
    }

    /// A heartbeat that no later one confirmed: counted, and logged at most
    /// once per [`REJECT_LOG_INTERVAL_MS`].
    fn lone_heartbeat(&mut self, lone: &AutopilotStatus, now_ms: u64) {
        self.counters.lone_heartbeats += 1;
        let due = self
            .lone_logged_ms
            .is_none_or(|t| now_ms < t || now_ms - t >= REJECT_LOG_INTERVAL_MS);
        if due {
            self.lone_logged_ms = Some(now_ms);
            warn!(
                "world: one autopilot heartbeat showed custom_mode {} ({}) and the next did not: ignored ({} such in all)",
                lone.custom_mode,
                armed_name(lone.armed),
                self.counters.lone_heartbeats
            );
        }
    }

    /// Registers a MAVLink traffic system; returns it when it is new. The
    /// table holds [`MAX_TRAFFIC_SYSTEMS`]: a new system beyond is refused
    /// until one of them falls silent.
    pub(super) fn system_heartbeat(
        &mut self,
        system: u8,
        component: u8,
        d: &HEARTBEAT_DATA,
        now_ms: u64,
    ) -> Result<Option<(u8, u8)>, Rejection> {
        if !is_aircraft(d.mavtype) {
            return Ok(None);
        }
        let status = status_of(d, now_ms);
        if let Some(s) = self.systems.get_mut(&system) {
            if s.component_id == component {
                s.status = status;
            }
            return Ok(None);
        }
        if self.systems.len() >= MAX_TRAFFIC_SYSTEMS {
            return Err(Rejection::Capacity);
        }
        info!(
            "world: traffic system {system}/{component} ({:?}) heard",
            d.mavtype
        );
        self.systems.insert(
            system,
            TrafficSystem {
                component_id: component,
                status,
                mission: None,
                current_seq: None,
            },
        );
        Ok(Some((system, component)))
    }

    /// The active own mission item: the autopilot's, or ours when we fly.
    pub fn active_seq(&self) -> Option<u16> {
        let mission = self.mission.as_ref()?;
        let reported = self.mission_current.map(|(seq, _)| seq);
        let first = mission.items.first().map(|i| i.seq);
        let seq = reported.or(first)?;
        Some(self.progress.map_or(seq, |p| p.max(seq)))
    }

    /// The active item as the autopilot last reported it (`MISSION_CURRENT`).
    pub fn reported_seq(&self) -> Option<u16> {
        self.mission_current.map(|(seq, _)| seq)
    }

    pub(super) fn update_progress(&mut self, position: Point) {
        if !self.tracking_progress {
            return;
        }
        let (Some(mission), Some(frame), Some(seq)) = (
            self.mission.as_ref(),
            self.origin.as_ref(),
            self.active_seq(),
        ) else {
            return;
        };
        let mut ahead = mission.waypoints_from(seq);
        let Some(active) = ahead.next() else { return };
        let Some((lat, lon)) = active.global_position() else {
            return;
        };
        let Ok(p) = frame.to_local(lat, lon) else {
            return;
        };
        if (p - position).norm() <= self.settings.arrival_radius_m {
            if let Some(next) = ahead.next() {
                info!(
                    "world: reached mission item {} while in control; next is {}",
                    active.seq, next.seq
                );
                self.progress = Some(next.seq);
            }
        }
    }
}

/// Two heartbeats show the same state: mode, armed, type and firmware.
fn same_state(a: &AutopilotStatus, b: &AutopilotStatus) -> bool {
    a.custom_mode == b.custom_mode
        && a.armed == b.armed
        && a.mavtype == b.mavtype
        && a.autopilot == b.autopilot
}

fn armed_name(armed: bool) -> &'static str {
    if armed { "armed" } else { "disarmed" }
}
