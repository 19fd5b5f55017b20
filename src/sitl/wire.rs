//! Putting the simulator's messages on the link: one socket, many senders.
//!
//! The simulator speaks as several MAVLink components at once: the own
//! autopilot (system 1, component 1) through the link's own identity, the
//! ADS-B receiver (system 1, component 156) and each intruder that is a
//! MAVLink system (its own system id, component 1). All go out through the
//! one [`Link`] (and so into its tlog), because a `udpin` peer answers the
//! address it last heard from and several sockets would fight over it. The
//! other identities' frames are built here, each with its own sequence
//! number as MAVLink wants, and signed with the link's key when there is one.
//!
//! Sending never fails the run: a `udpin` link that has not heard anyone yet
//! has nowhere to send ([`LinkError::NoPeer`]), which is counted; other
//! errors are logged once and counted.
//!
//! With a lossy link ([`super::lossy`]) the downlink's faults apply here:
//! each message is lost, sent, sent twice or held back until its simulated
//! send time has come, and [`Outbox::flush_due`] sends what has.
//!
//! Also here: the few conversions every telemetry message needs (degE7,
//! centidegrees, cm/s).

use std::collections::HashMap;
use std::sync::Arc;

use mavlink::{MAVLinkV2MessageRaw, SigningConfig, SigningData};
use tracing::{debug, warn};

use crate::geo::LocalFrame;
use crate::link::dialect::{
    ATTITUDE_DATA, COMMAND_INT_DATA, COMMAND_LONG_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA,
    MISSION_CURRENT_DATA, MavAutopilot, MavCmd, MavFrame, MavModeFlag, MavState, MavType,
    MissionState, POSITION_TARGET_GLOBAL_INT_DATA, POSITION_TARGET_LOCAL_NED_DATA,
    PositionTargetTypemask, SET_POSITION_TARGET_GLOBAL_INT_DATA,
};
use crate::link::{Link, LinkError, MavHeader, MavMessage, Signing};
use crate::model::{Point, Vector};
use crate::model::{State, wrap_angle, wrap_heading};

use super::clock::take_due;
use super::lossy::LinkModel;
use super::mission::deg_e7;

/// Who sends a message: (system id, component id).
pub(crate) type Sender = (u8, u8);

/// The link plus what it takes to speak as other components on it.
pub(crate) struct Outbox {
    link: Arc<Link>,
    own: Sender,
    signer: Option<SigningData>,
    sequences: HashMap<Sender, u8>,
    /// Sends that found no peer yet (`udpin` before the first datagram).
    pub no_peer: u64,
    /// Sends that failed otherwise.
    pub failed: u64,
    /// The downlink's faults, once [`Outbox::start_faults`] has been called.
    down: Option<LinkModel>,
    faults_on: bool,
    /// Simulated time of what is sent now, ms.
    now_ms: u64,
    /// Held back by the link: (due, order, sender, message).
    held: Vec<(u64, u64, Sender, MavMessage)>,
    held_order: u64,
}

impl Outbox {
    pub fn new(link: Arc<Link>, signing: Option<&Signing>) -> Self {
        let identity = link.identity();
        Self {
            own: (identity.system_id, identity.component_id),
            link,
            // Signing timestamps are per (link id, system, component) stream,
            // so a second signer for the other components is sound.
            signer: signing.map(|s| {
                SigningData::from_config(SigningConfig::new(s.key, s.link_id, true, !s.require))
            }),
            sequences: HashMap::new(),
            no_peer: 0,
            failed: 0,
            down: None,
            faults_on: false,
            now_ms: 0,
            held: Vec::new(),
            held_order: 0,
        }
    }

    /// Puts a lossy downlink behind the outbox (off until [`Outbox::start_faults`]).
    pub fn with_faults(mut self, down: Option<LinkModel>) -> Self {
        self.down = down;
        self
    }

    /// From now on the downlink's faults apply (the flight has started).
    pub fn start_faults(&mut self) {
        self.faults_on = self.down.is_some();
    }

    /// What the downlink did so far.
    pub fn link_report(&self) -> Option<super::lossy::DirectionReport> {
        self.down.as_ref().map(|m| m.report)
    }

    /// Sets the simulated time of what is sent from now on and sends every
    /// held-back frame due by then, in the order they fell due.
    pub async fn flush_due(&mut self, now_ms: u64) {
        self.now_ms = now_ms;
        let due = take_due(&mut self.held, |h| h.0 <= now_ms, |h| (h.0, h.1));
        for (_, _, from, message) in due {
            self.transmit(from, &message).await;
        }
    }

    pub fn link(&self) -> &Arc<Link> {
        &self.link
    }

    /// Sends `message` as `from` (through the lossy link, if any).
    pub async fn send(&mut self, from: Sender, message: &MavMessage) {
        let Some(model) = self.down.as_mut().filter(|_| self.faults_on) else {
            return self.transmit(from, message).await;
        };
        let latency = model.latency_ms();
        for extra in model.fate(from, message, self.now_ms) {
            let delay = latency + extra;
            if delay == 0 {
                self.transmit(from, message).await;
            } else {
                self.held_order += 1;
                self.held
                    .push((self.now_ms + delay, self.held_order, from, message.clone()));
            }
        }
    }

    /// Sends `message` again at once, lost or not as the link decides but
    /// never delayed: a repeat while the simulated clock is held, which no
    /// delay could ever release.
    pub async fn repeat(&mut self, from: Sender, message: &MavMessage) {
        let now = self.now_ms;
        let arrives = match self.down.as_mut().filter(|_| self.faults_on) {
            Some(model) => model.repeat_arrives(from, message, now),
            None => true,
        };
        if arrives {
            self.transmit(from, message).await;
        }
    }

    /// Puts `message` on the wire as `from`.
    async fn transmit(&mut self, from: Sender, message: &MavMessage) {
        let result = if from == self.own {
            self.link.send(message).await
        } else {
            let seq = self.sequences.entry(from).or_insert(0);
            let header = MavHeader {
                system_id: u32::from(from.0),
                component_id: from.1,
                sequence: *seq,
            };
            *seq = seq.wrapping_add(1);
            let mut raw = MAVLinkV2MessageRaw::new();
            match &self.signer {
                Some(signer) => {
                    raw.serialize_message_for_signing(header, message);
                    signer.sign_message(&mut raw);
                }
                None => raw.serialize_message(header, message),
            }
            self.link.send_frame_bytes(raw.raw_bytes()).await
        };
        match result {
            Ok(()) => {}
            Err(LinkError::NoPeer) => {
                self.no_peer += 1;
                if self.no_peer == 1 {
                    debug!("sitl: nobody to send to yet (udpin waits for a first datagram)");
                }
            }
            Err(e) => {
                self.failed += 1;
                if self.failed == 1 {
                    warn!(error = %e, "sitl: send failed (counting further failures quietly)");
                }
            }
        }
    }

    /// Sends every message of `batch`, in order.
    pub async fn send_all(&mut self, batch: Vec<(Sender, MavMessage)>) {
        for (from, message) in batch {
            self.send(from, &message).await;
        }
    }
}

/// A heading as MAVLink's centidegrees in `0..36000`.
pub(crate) fn cdeg(heading: f64) -> u16 {
    let c = (wrap_heading(heading).to_degrees() * 100.0).round();
    if (0.0..36_000.0).contains(&c) {
        c as u16
    } else {
        0
    }
}

/// A speed component as cm/s, saturated to the field.
pub(crate) fn cm_s(v: f64) -> i16 {
    (v * 100.0)
        .round()
        .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

/// `GLOBAL_POSITION_INT` of an aircraft at `state` flying at `speed`, at the
/// frame origin's altitude (relative altitude 0).
pub(crate) fn global_position(
    frame: &LocalFrame,
    time_boot_ms: u64,
    state: &State,
    speed: f64,
) -> Option<MavMessage> {
    let velocity = Vector::new(speed * state.heading.cos(), speed * state.heading.sin());
    global_position_moving(frame, time_boot_ms, state, velocity)
}

/// `GLOBAL_POSITION_INT` of an aircraft at `state` (`hdg` its heading)
/// moving at `velocity` over the ground (m/s, north, east), which in wind
/// or a crab is not along the heading.
pub(crate) fn global_position_moving(
    frame: &LocalFrame,
    time_boot_ms: u64,
    state: &State,
    velocity: Vector,
) -> Option<MavMessage> {
    let g = frame.from_local(state.position()).ok()?;
    Some(MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: time_boot_ms as u32,
        lat: deg_e7(g.lat_deg),
        lon: deg_e7(g.lon_deg),
        alt: (frame.origin().alt_m * 1000.0).round() as i32,
        relative_alt: 0,
        vx: cm_s(velocity.x),
        vy: cm_s(velocity.y),
        vz: 0,
        hdg: cdeg(state.heading),
    }))
}

/// A flying, armed vehicle's heartbeat.
pub(crate) fn heartbeat(mavtype: MavType, autopilot: MavAutopilot, custom_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype,
        autopilot,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// `ATTITUDE` of an aircraft at `state` banked at `roll` (rad) and turning
/// at `turn_rate` (rad/s), level in pitch.
pub(crate) fn attitude(time_boot_ms: u64, state: &State, roll: f64, turn_rate: f64) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: time_boot_ms as u32,
        roll: roll as f32,
        pitch: 0.0,
        yaw: wrap_angle(state.heading) as f32,
        rollspeed: 0.0,
        pitchspeed: 0.0,
        yawspeed: turn_rate as f32,
    })
}

/// `MISSION_CURRENT` of a mission of `total` waypoints (home excluded, as
/// MAVLink counts them) with identity `mission_id`: active at `seq`, or
/// complete; `in_mission` when the vehicle is in its mission mode.
pub(crate) fn mission_current(
    seq: u16,
    total: usize,
    complete: bool,
    in_mission: bool,
    mission_id: u32,
) -> MavMessage {
    let state = if complete {
        MissionState::MISSION_STATE_COMPLETE
    } else if in_mission {
        MissionState::MISSION_STATE_ACTIVE
    } else {
        MissionState::MISSION_STATE_PAUSED
    };
    MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
        seq,
        total: u16::try_from(total).unwrap_or(u16::MAX),
        mission_state: state,
        // MAVLink: 1 = in mission mode, 2 = suspended (not in mission mode).
        mission_mode: if in_mission { 1 } else { 2 },
        mission_id,
        fence_id: 0,
        rally_points_id: 0,
    })
}

/// `POSITION_TARGET_*` type mask of a position target: position used,
/// velocity, acceleration, yaw and yaw rate ignored.
pub(crate) const POSITION_ONLY_MASK: u16 = 0x0DF8;
/// `POSITION_TARGET_*` type mask of velocity and yaw rate (the contract's).
pub(crate) const VELOCITY_YAW_RATE_MASK: u16 = 0x05C7;

/// `POSITION_TARGET_GLOBAL_INT` of a position target at the origin's
/// altitude (relative altitude 0).
pub(crate) fn position_target_global(
    frame: &LocalFrame,
    time_boot_ms: u64,
    target: Point,
) -> Option<MavMessage> {
    let g = frame.from_local(target).ok()?;
    Some(MavMessage::POSITION_TARGET_GLOBAL_INT(
        POSITION_TARGET_GLOBAL_INT_DATA {
            time_boot_ms: time_boot_ms as u32,
            lat_int: deg_e7(g.lat_deg),
            lon_int: deg_e7(g.lon_deg),
            type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_ONLY_MASK),
            coordinate_frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            ..POSITION_TARGET_GLOBAL_INT_DATA::default()
        },
    ))
}

/// `POSITION_TARGET_LOCAL_NED` of a velocity `speed` along `heading` and a
/// yaw rate.
pub(crate) fn position_target_local(
    time_boot_ms: u64,
    heading: f64,
    speed: f64,
    yaw_rate: f64,
) -> MavMessage {
    MavMessage::POSITION_TARGET_LOCAL_NED(POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: time_boot_ms as u32,
        vx: (speed * heading.cos()) as f32,
        vy: (speed * heading.sin()) as f32,
        yaw_rate: yaw_rate as f32,
        type_mask: PositionTargetTypemask::from_bits_truncate(VELOCITY_YAW_RATE_MASK),
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..POSITION_TARGET_LOCAL_NED_DATA::default()
    })
}

/// A ground station's "fly to here": `SET_POSITION_TARGET_GLOBAL_INT`,
/// position only, at the origin's altitude, to `target` (system, component).
pub(crate) fn set_position_target_global(
    frame: &LocalFrame,
    time_boot_ms: u64,
    to: Point,
    target: Sender,
) -> Option<MavMessage> {
    let g = frame.from_local(to).ok()?;
    Some(MavMessage::SET_POSITION_TARGET_GLOBAL_INT(
        SET_POSITION_TARGET_GLOBAL_INT_DATA {
            time_boot_ms: time_boot_ms as u32,
            lat_int: deg_e7(g.lat_deg),
            lon_int: deg_e7(g.lon_deg),
            type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_ONLY_MASK),
            target_system: target.0,
            target_component: target.1,
            coordinate_frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            ..SET_POSITION_TARGET_GLOBAL_INT_DATA::default()
        },
    ))
}

/// `COMMAND_LONG` `MAV_CMD_DO_SET_MODE` of `custom_mode` as the flavour
/// takes it (PX4: main and sub mode in param2 and param3).
pub(crate) fn set_mode_command(px4: bool, custom_mode: u32, target: Sender) -> MavMessage {
    let (p2, p3) = if px4 {
        (
            ((custom_mode >> 16) & 0xFF) as f32,
            (custom_mode >> 24) as f32,
        )
    } else {
        (custom_mode as f32, 0.0)
    };
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        param1: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32,
        param2: p2,
        param3: p3,
        target_system: target.0,
        target_component: target.1,
        ..COMMAND_LONG_DATA::default()
    })
}

/// `COMMAND_INT` `MAV_CMD_DO_REPOSITION` to `to` with
/// `MAV_DO_REPOSITION_FLAGS_CHANGE_MODE`, default speed and radius, yaw
/// unchanged, at the origin's altitude.
pub(crate) fn reposition_command(
    frame: &LocalFrame,
    to: Point,
    target: Sender,
) -> Option<MavMessage> {
    let g = frame.from_local(to).ok()?;
    Some(MavMessage::COMMAND_INT(COMMAND_INT_DATA {
        command: MavCmd::MAV_CMD_DO_REPOSITION,
        param1: -1.0,
        param2: REPOSITION_CHANGE_MODE as f32,
        param3: 0.0,
        param4: f32::NAN,
        x: deg_e7(g.lat_deg),
        y: deg_e7(g.lon_deg),
        z: 0.0,
        frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
        target_system: target.0,
        target_component: target.1,
        current: 0,
        autocontinue: 0,
    }))
}

/// `MAV_DO_REPOSITION_FLAGS_CHANGE_MODE`.
pub(crate) const REPOSITION_CHANGE_MODE: u32 = 1;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units() {
        assert_eq!(cdeg(0.0), 0);
        assert_eq!(cdeg(-std::f64::consts::FRAC_PI_2), 27_000);
        assert_eq!(cdeg(std::f64::consts::TAU - 1e-9), 0);
        assert_eq!(cm_s(9.0), 900);
        assert_eq!(cm_s(1e9), i16::MAX);
    }
}
