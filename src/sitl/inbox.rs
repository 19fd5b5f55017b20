//! What the simulator does with each message it receives.
//!
//! Nothing here trusts the sender: a message addressed elsewhere is ignored,
//! a setpoint in another frame or with another type mask, or with a
//! non-finite value, is counted and not flown, an unknown mode or command is
//! refused with a `COMMAND_ACK`, and forbidden commands (arming, take-off,
//! landing, parameter writes) are refused, logged and counted. Nothing
//! panics on any input.
//!
//! Who sent a mode command is recorded with the change ([`ModeChangeBy`]).
//! ArduPlane takes no velocity setpoints: they are counted as rejected. A
//! position target (`SET_POSITION_TARGET_GLOBAL_INT` with a position) and
//! `MAV_CMD_DO_REPOSITION` (as `COMMAND_INT`, whose coordinates are exact)
//! are taken from anyone, as from the scripted ground station.
//!
//! Setpoints and commands are not applied here but queued for their
//! simulated time (see [`super::engine`]); mission requests, home-position
//! requests and refusals are answered at once, since nothing in the
//! simulation depends on when. A setpoint asking for more than the own
//! limits is flown clamped, as an autopilot would, and counted. Over a lossy
//! link a setpoint or command acts later by the hold-back its copy got, and
//! a keep-alive setpoint is held until the next control boundary
//! ([`super::lossy`]).

// SET_MODE, MISSION_SET_CURRENT and MAV_CMD_GET_HOME_POSITION are
// superseded in the MAVLink XML but are what ArduPilot takes and what the
// contract allows the daemon to send.
#![allow(deprecated)]

use mavlink::Message;
use tracing::{debug, info, warn};

use super::DAEMON_COMPONENT_ID;
use super::autopilot::{AckTo, Command, Setpoint};
use super::engine::{Engine, PendingItem, is_cas_tick};
use super::ground_station::GROUND_STATION;
use super::mission::{deg_e7, is_mission_protocol};
use super::modes;
use super::report::ModeChangeBy;
use super::wire::REPOSITION_CHANGE_MODE;
use crate::config::Autopilot as Flavour;
use crate::link::dialect::{
    COMMAND_INT_DATA, HOME_POSITION_DATA, MavCmd, MavFrame, MavModeFlag, MavResult,
    PositionTargetTypemask, SET_POSITION_TARGET_GLOBAL_INT_DATA,
    SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use crate::link::{MavMessage, Received};

/// `HOME_POSITION`'s message id, for `MAV_CMD_REQUEST_MESSAGE`.
const HOME_POSITION_ID: f32 = 242.0;

/// Commands the daemon must never send.
const FORBIDDEN: &[MavCmd] = &[
    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
    MavCmd::MAV_CMD_NAV_TAKEOFF,
    MavCmd::MAV_CMD_NAV_TAKEOFF_LOCAL,
    MavCmd::MAV_CMD_NAV_VTOL_TAKEOFF,
    MavCmd::MAV_CMD_NAV_LAND,
    MavCmd::MAV_CMD_NAV_LAND_LOCAL,
    MavCmd::MAV_CMD_NAV_VTOL_LAND,
    MavCmd::MAV_CMD_DO_SET_PARAMETER,
    MavCmd::MAV_CMD_PREFLIGHT_STORAGE,
    MavCmd::MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
    MavCmd::MAV_CMD_PREFLIGHT_CALIBRATION,
];

/// The setpoint the contract describes: velocity and yaw rate used, position ignored.
fn usable_mask(mask: PositionTargetTypemask) -> bool {
    use PositionTargetTypemask as M;
    let position_ignored = mask.contains(
        M::POSITION_TARGET_TYPEMASK_X_IGNORE
            | M::POSITION_TARGET_TYPEMASK_Y_IGNORE
            | M::POSITION_TARGET_TYPEMASK_Z_IGNORE,
    );
    let velocity_used = !mask
        .intersects(M::POSITION_TARGET_TYPEMASK_VX_IGNORE | M::POSITION_TARGET_TYPEMASK_VY_IGNORE);
    let yaw_rate_used = !mask.contains(M::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE);
    position_ignored && velocity_used && yaw_rate_used
}

/// A position target: the horizontal position used (whatever else is).
fn position_used(mask: PositionTargetTypemask) -> bool {
    use PositionTargetTypemask as M;
    !mask.intersects(M::POSITION_TARGET_TYPEMASK_X_IGNORE | M::POSITION_TARGET_TYPEMASK_Y_IGNORE)
}

/// The frames a global position can be given in.
fn is_global(frame: MavFrame) -> bool {
    use MavFrame as F;
    matches!(
        frame,
        F::MAV_FRAME_GLOBAL
            | F::MAV_FRAME_GLOBAL_INT
            | F::MAV_FRAME_GLOBAL_RELATIVE_ALT
            | F::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            | F::MAV_FRAME_GLOBAL_TERRAIN_ALT
            | F::MAV_FRAME_GLOBAL_TERRAIN_ALT_INT
    )
}

impl Engine {
    /// Whether a message with this target system is for the own autopilot.
    fn for_us(&self, target_system: u8) -> bool {
        target_system == 0 || target_system == self.own().0
    }

    /// Whether a message with this target is for the own autopilot's
    /// component (not, say, for the companion computer on the same system).
    fn for_autopilot(&self, target_system: u8, target_component: u8) -> bool {
        self.for_us(target_system) && (target_component == 0 || target_component == self.own().1)
    }

    /// From a command's stamp to when it acts: the latency, plus the
    /// hold-back the lossy link gave this copy.
    fn command_delay_ms(&self) -> u64 {
        self.lockstep.latency_ms() + self.incoming_extra_ms
    }

    /// Simulated time a message that arrives now belongs to, capped at what
    /// has been sent: nobody can answer an instant they have not heard of.
    fn stamp(&self, claimed: Option<u32>) -> u64 {
        let sent = self.sent.unwrap_or(0);
        match claimed {
            // Claimed in the vehicle clock, which restarts at a reboot.
            Some(ms) => (u64::from(ms) + self.outages.boot_ms(sent)).min(sent),
            None => self.lockstep.boundary_at(sent),
        }
    }

    pub(super) async fn on_frame(&mut self, r: Received) {
        let Ok(system) = u8::try_from(r.header.system_id) else {
            return;
        };
        let component = r.header.component_id;
        if self.is_our_own(system, component) {
            // Our own frames, looped back by a broadcast or a router.
            return;
        }
        match &r.message {
            MavMessage::HEARTBEAT(_) if component == DAEMON_COMPONENT_ID => {
                if !self.lockstep.daemon_seen() {
                    info!(
                        system,
                        "sitl: daemon heard; lockstep from its first control boundary"
                    );
                }
                self.lockstep.heard_daemon(self.sent);
            }
            MavMessage::NAMED_VALUE_FLOAT(m) if is_cas_tick(&r.message) => {
                let boot = self.outages.boot_ms(self.sent.unwrap_or(0));
                self.lockstep.tick(u64::from(m.time_boot_ms) + boot);
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(m)
                if self.for_autopilot(m.target_system, m.target_component) =>
            {
                self.on_setpoint(m);
            }
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(m)
                if self.for_autopilot(m.target_system, m.target_component) =>
            {
                self.on_position_target(m);
            }
            MavMessage::SET_MODE(m) if self.for_us(m.target_system) => {
                if m.base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                {
                    let at = self.stamp(None) + self.command_delay_ms();
                    let cmd = Command::SetMode {
                        custom: m.custom_mode,
                        ack: None,
                        by: ModeChangeBy::of_sender(system, component),
                    };
                    self.enqueue(at, PendingItem::Command(cmd));
                } else {
                    warn!(
                        system,
                        component, "sitl: SET_MODE without a custom mode ignored"
                    );
                    self.tally.unsupported_commands += 1;
                }
            }
            MavMessage::COMMAND_LONG(m)
                if self.for_autopilot(m.target_system, m.target_component) =>
            {
                let params = [
                    m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7,
                ];
                self.on_command(m.command, params, system, component).await;
            }
            MavMessage::COMMAND_INT(m)
                if self.for_autopilot(m.target_system, m.target_component)
                    && m.command == MavCmd::MAV_CMD_DO_REPOSITION =>
            {
                self.on_reposition(m, system, component).await;
            }
            MavMessage::COMMAND_INT(m)
                if self.for_autopilot(m.target_system, m.target_component) =>
            {
                let params = [
                    m.param1, m.param2, m.param3, m.param4, m.x as f32, m.y as f32, m.z,
                ];
                self.on_command(m.command, params, system, component).await;
            }
            MavMessage::MISSION_SET_CURRENT(m)
                if self.for_autopilot(m.target_system, m.target_component) =>
            {
                let at = self.stamp(None) + self.command_delay_ms();
                let cmd = Command::SetMissionCurrent {
                    seq: m.seq,
                    ack: None,
                };
                self.enqueue(at, PendingItem::Command(cmd));
            }
            MavMessage::COLLISION(m) => {
                self.tally.collision_reports += 1;
                debug!(
                    id = m.id,
                    threat = ?m.threat_level,
                    horizontal_m = m.horizontal_minimum_delta,
                    in_s = m.time_to_minimum_delta,
                    "sitl: COLLISION"
                );
            }
            MavMessage::PARAM_SET(_) | MavMessage::PARAM_EXT_SET(_) => {
                warn!(system, component, "sitl: refused a parameter write");
                self.tally.refused_commands += 1;
            }
            m if is_mission_protocol(m) => self.on_mission(m, system, component).await,
            _ => {}
        }
    }

    fn is_our_own(&self, system: u8, component: u8) -> bool {
        let own = self.own();
        (system == own.0 && (component == own.1 || component == super::ADSB_COMPONENT_ID))
            || (self.has_ground_station() && (system, component) == GROUND_STATION)
            || self
                .traffic
                .intruders
                .iter()
                .any(|i| i.system_id == system && component == 1)
    }

    fn on_setpoint(&mut self, m: &SET_POSITION_TARGET_LOCAL_NED_DATA) {
        self.tally.setpoints_received += 1;
        if self.flavour == Flavour::ArdupilotPlane {
            self.tally.setpoints_rejected += 1;
            if self.tally.setpoints_rejected == 1 {
                warn!(
                    "sitl: ArduPlane takes no velocity setpoints (use MAV_CMD_GUIDED_CHANGE_HEADING \
                     / _SPEED); not flown (further ones counted quietly)"
                );
            }
            return;
        }
        let finite = m.vx.is_finite() && m.vy.is_finite() && m.yaw_rate.is_finite();
        if m.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED
            || !usable_mask(m.type_mask)
            || !finite
        {
            self.tally.setpoints_rejected += 1;
            if self.tally.setpoints_rejected == 1 {
                warn!(
                    frame = ?m.coordinate_frame,
                    type_mask = format_args!("{:#06x}", m.type_mask.bits()),
                    "sitl: setpoint not flown: the simulator takes MAV_FRAME_LOCAL_NED velocity + \
                     yaw rate (type mask 0x05C7) with finite values (further ones counted quietly)"
                );
            }
            return;
        }
        let (speed, yaw_rate) = (
            f64::from(m.vx).hypot(f64::from(m.vy)),
            f64::from(m.yaw_rate),
        );
        // The direction of the velocity is flown too (a copter's controller
        // follows the vector); a nil one has none.
        let course = (speed > 1e-6).then(|| f64::from(m.vy).atan2(f64::from(m.vx)));
        if !self.autopilot.within_limits(speed, yaw_rate) {
            // Flown clamped, as an autopilot would; counted, because the
            // daemon promises to stay within the limits.
            self.tally.setpoints_out_of_limits += 1;
            if self.tally.setpoints_out_of_limits == 1 {
                warn!(
                    speed,
                    yaw_rate,
                    "sitl: setpoint outside the own limits (flown clamped; further ones counted quietly)"
                );
            }
        }
        let stamp_ms = self.stamp(Some(m.time_boot_ms));
        let sp = Setpoint {
            stamp_ms,
            effective_ms: stamp_ms + self.command_delay_ms(),
            speed,
            course,
            yaw_rate,
            keepalive: self.lockstep.daemon_seen()
                && !self
                    .lockstep
                    .on_boundary(u64::from(m.time_boot_ms) + self.outages.boot_ms(stamp_ms)),
        };
        if sp.keepalive && self.faults_on() {
            // Over a lossy link a keep-alive may be all that arrives of a
            // stream, and when it arrives is wall time: it counts at the next
            // control boundary that is sure to have it (see `lossy`).
            self.hold_keepalive(sp);
            return;
        }
        self.enqueue(sp.effective_ms, PendingItem::Setpoint(sp));
    }

    /// A position target, for a copter's "fly to here".
    fn on_position_target(&mut self, m: &SET_POSITION_TARGET_GLOBAL_INT_DATA) {
        if !(is_global(m.coordinate_frame) && position_used(m.type_mask)) {
            debug!(
                frame = ?m.coordinate_frame,
                type_mask = format_args!("{:#06x}", m.type_mask.bits()),
                "sitl: SET_POSITION_TARGET_GLOBAL_INT without a global position ignored"
            );
            return;
        }
        let Ok(target) = self
            .frame
            .to_local(f64::from(m.lat_int) / 1e7, f64::from(m.lon_int) / 1e7)
        else {
            debug!("sitl: position target off the Earth ignored");
            return;
        };
        let at = self.stamp(Some(m.time_boot_ms)) + self.command_delay_ms();
        self.enqueue(at, PendingItem::Command(Command::PositionTarget { target }));
    }

    /// `MAV_CMD_DO_REPOSITION` as `COMMAND_INT`.
    async fn on_reposition(&mut self, m: &COMMAND_INT_DATA, system: u8, component: u8) {
        let command = m.command;
        let target = is_global(m.frame)
            .then(|| {
                self.frame
                    .to_local(f64::from(m.x) / 1e7, f64::from(m.y) / 1e7)
                    .ok()
            })
            .flatten();
        let Some(target) = target else {
            // What ArduPilot answers a location it cannot use.
            self.send_ack(command, MavResult::MAV_RESULT_DENIED, system, component)
                .await;
            return;
        };
        let flags = if m.param2.is_finite() && m.param2 >= 0.0 {
            m.param2 as u32
        } else {
            0
        };
        let at = self.stamp(None) + self.command_delay_ms();
        let cmd = Command::Reposition {
            target,
            change_mode: flags & REPOSITION_CHANGE_MODE != 0,
            ack: AckTo {
                command,
                system,
                component,
            },
            by: ModeChangeBy::of_sender(system, component),
        };
        self.enqueue(at, PendingItem::Command(cmd));
    }

    async fn on_command(&mut self, command: MavCmd, p: [f32; 7], system: u8, component: u8) {
        let ack = AckTo {
            command,
            system,
            component,
        };
        let at = self.stamp(None) + self.command_delay_ms();
        let whole = |v: f32| {
            (v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v <= 65_535.0).then_some(v as u16)
        };
        match command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let custom_flag = p[0].is_finite() && (p[0] as u32) & 1 == 1;
                match modes::custom_from_command(self.flavour, p[1], p[2]).filter(|_| custom_flag) {
                    Some(custom) => {
                        let cmd = Command::SetMode {
                            custom,
                            ack: Some(ack),
                            by: ModeChangeBy::of_sender(system, component),
                        };
                        self.enqueue(at, PendingItem::Command(cmd));
                    }
                    None => {
                        warn!(
                            param1 = p[0],
                            param2 = p[1],
                            param3 = p[2],
                            "sitl: refused DO_SET_MODE"
                        );
                        self.send_ack(command, MavResult::MAV_RESULT_DENIED, system, component)
                            .await;
                    }
                }
            }
            MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT => match whole(p[0]) {
                Some(seq) => {
                    let cmd = Command::SetMissionCurrent {
                        seq,
                        ack: Some(ack),
                    };
                    self.enqueue(at, PendingItem::Command(cmd));
                }
                None => {
                    self.send_ack(command, MavResult::MAV_RESULT_DENIED, system, component)
                        .await;
                }
            },
            MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING => {
                // HEADING_TYPE_COURSE_OVER_GROUND 0 and _HEADING 1 set the
                // heading, _DEFAULT 4 clears it; ArduPlane refuses other
                // types and headings outside [0, 360).
                let heading = match p[0] {
                    4.0 => Some(None),
                    t if (t == 0.0 || t == 1.0) && (0.0..360.0).contains(&p[1]) => {
                        Some(Some(f64::from(p[1]).to_radians()))
                    }
                    _ => None,
                };
                match heading {
                    Some(heading) => {
                        // param3: the turn's acceleration limit, which
                        // ArduPlane turns into its bank limit.
                        let cmd = Command::ChangeHeading {
                            heading,
                            over_ground: p[0] == 0.0,
                            accel: f64::from(p[2]),
                            ack,
                        };
                        self.enqueue(at, PendingItem::Command(cmd));
                    }
                    None => {
                        self.send_ack(command, MavResult::MAV_RESULT_DENIED, system, component)
                            .await;
                    }
                }
            }
            MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED if p[1].is_finite() => {
                let cmd = Command::ChangeSpeed {
                    speed: f64::from(p[1]),
                    ack,
                };
                self.enqueue(at, PendingItem::Command(cmd));
            }
            MavCmd::MAV_CMD_GET_HOME_POSITION => self.send_home(ack).await,
            MavCmd::MAV_CMD_REQUEST_MESSAGE if p[0] == HOME_POSITION_ID => {
                self.send_home(ack).await
            }
            c if FORBIDDEN.contains(&c) => {
                warn!(command = ?c, system, component, "sitl: refused a forbidden command");
                self.tally.refused_commands += 1;
                self.send_ack(command, MavResult::MAV_RESULT_DENIED, system, component)
                    .await;
            }
            c => {
                debug!(command = ?c, "sitl: unsupported command");
                self.tally.unsupported_commands += 1;
                self.send_ack(
                    command,
                    MavResult::MAV_RESULT_UNSUPPORTED,
                    system,
                    component,
                )
                .await;
            }
        }
    }

    /// Home is the own aircraft's start, at the origin's altitude.
    async fn send_home(&mut self, ack: AckTo) {
        self.send_ack(
            ack.command,
            MavResult::MAV_RESULT_ACCEPTED,
            ack.system,
            ack.component,
        )
        .await;
        let start = self.options_start();
        let Ok(g) = self.frame.from_local(start.position()) else {
            return;
        };
        let m = MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: deg_e7(g.lat_deg),
            longitude: deg_e7(g.lon_deg),
            altitude: (g.alt_m * 1000.0).round() as i32,
            x: start.x as f32,
            y: start.y as f32,
            z: 0.0,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
            time_usec: 0,
        });
        let own = self.own();
        self.out.send(own, &m).await;
    }

    async fn on_mission(&mut self, m: &MavMessage, system: u8, component: u8) {
        let target = m.target_system_id().unwrap_or(0);
        // Mission planners address the autopilot, all components, or the
        // mission-planner component (190).
        if !matches!(m.target_component_id(), None | Some(0 | 1 | 190)) {
            return;
        }
        let now = self.sent.unwrap_or(0);
        let (outcome, from) = if self.for_us(target) {
            let o = self
                .own_mission
                .handle(m, system, component, self.autopilot.active_seq());
            (o, self.own())
        } else if let Some((index, i)) = self
            .traffic
            .intruders
            .iter()
            .enumerate()
            .find(|(_, i)| i.system_id == target)
        {
            let Some(server) = &i.server else {
                return;
            };
            let from = (i.system_id, 1);
            (
                server.handle(m, system, component, self.traffic.active_seq(index, now)),
                from,
            )
        } else {
            return;
        };
        if outcome.download_done {
            self.tally.mission_downloads += 1;
        }
        if outcome.refused_write {
            self.tally.refused_commands += 1;
        }
        for reply in outcome.replies {
            self.out.send(from, &reply).await;
        }
    }
}
