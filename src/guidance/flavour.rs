//! Autopilot flavours: their mode numbers, and the MAVLink messages that
//! change modes, resume missions and carry the plan to each of them.
//!
//! | flavour | mission mode | guided mode | how the plan is sent |
//! | --- | --- | --- | --- |
//! | `ardupilot-copter` | AUTO (`custom_mode` 3) | GUIDED (4) | `SET_POSITION_TARGET_LOCAL_NED`, velocity + yaw rate (type mask `0x05C7`) |
//! | `ardupilot-plane` | AUTO (10) | GUIDED (15) | `COMMAND_INT` `MAV_CMD_GUIDED_CHANGE_HEADING` (course over ground) + `MAV_CMD_GUIDED_CHANGE_SPEED` (airspeed) |
//! | `px4` | AUTO MISSION (main 4, sub 4) | OFFBOARD (main 6) | as ArduCopter, streaming before the switch |
//!
//! Mode changes are `COMMAND_LONG` `MAV_CMD_DO_SET_MODE` (`param1` =
//! `MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`; ArduPilot: `param2` = the custom
//! mode; PX4: `param2` = main mode, `param3` = sub mode): both firmwares
//! take it and answer with `COMMAND_ACK`, unlike the deprecated `SET_MODE`.
//! The mission resumes with `MAV_CMD_DO_SET_MISSION_CURRENT` (`param1` = the
//! item) before the switch back.
//!
//! ArduPlane takes no velocity setpoints in GUIDED. Its "slew" commands
//! `MAV_CMD_GUIDED_CHANGE_HEADING` and `MAV_CMD_GUIDED_CHANGE_SPEED` are
//! honoured only as `COMMAND_INT` (sent as `COMMAND_LONG` they are
//! acknowledged but ignored by the versions that have them) and only while in
//! GUIDED; the speed is an airspeed (the only type ArduPlane accepts), so in
//! wind the plan's ground speed is flown as airspeed: a limitation.
//!
//! Units: setpoints in m/s and rad/s in the local NED frame; commands in
//! the units MAVLink defines for them (degrees for the plane heading).

use crate::config::{Autopilot, FailureAction};
use crate::link::MavMessage;
use crate::link::dialect::{
    COMMAND_INT_DATA, COMMAND_LONG_DATA, MavCmd, MavFrame, MavModeFlag, PositionTargetTypemask,
    SET_POSITION_TARGET_LOCAL_NED_DATA,
};

/// ArduCopter AUTO.
pub const COPTER_AUTO: u32 = 3;
/// ArduCopter GUIDED.
pub const COPTER_GUIDED: u32 = 4;
/// ArduPlane AUTO.
pub const PLANE_AUTO: u32 = 10;
/// ArduPlane GUIDED.
pub const PLANE_GUIDED: u32 = 15;
/// PX4 main mode AUTO.
pub const PX4_MAIN_AUTO: u8 = 4;
/// PX4 AUTO sub mode MISSION.
pub const PX4_SUB_MISSION: u8 = 4;
/// PX4 main mode OFFBOARD.
pub const PX4_MAIN_OFFBOARD: u8 = 6;
/// Use `vx, vy, vz` and `yaw_rate`; ignore position, acceleration and yaw
/// (ArduCopter's reference mask for velocity + yaw-rate control).
pub const SETPOINT_TYPE_MASK: u16 = 0x05C7;
/// `HEADING_TYPE_COURSE_OVER_GROUND` of `MAV_CMD_GUIDED_CHANGE_HEADING`.
const HEADING_TYPE_COURSE_OVER_GROUND: f32 = 0.0;
/// `SPEED_TYPE_AIRSPEED` of `MAV_CMD_GUIDED_CHANGE_SPEED`.
const SPEED_TYPE_AIRSPEED: f32 = 0.0;

/// A flight mode as far as collision avoidance cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    /// Flying the mission by itself (AUTO, AUTO MISSION).
    Mission,
    /// Following our setpoints (GUIDED, OFFBOARD).
    Guided,
    /// Anything else (a pilot's mode, a failsafe, ...), with its `custom_mode`.
    Other(u32),
}

/// PX4's `custom_mode` for a main and sub mode.
pub const fn px4_custom_mode(main: u8, sub: u8) -> u32 {
    ((main as u32) << 16) | ((sub as u32) << 24)
}

/// The mode a heartbeat's `custom_mode` means for `flavour`.
pub fn mode_of(flavour: Autopilot, custom_mode: u32) -> FlightMode {
    match flavour {
        Autopilot::ArdupilotCopter => match custom_mode {
            COPTER_AUTO => FlightMode::Mission,
            COPTER_GUIDED => FlightMode::Guided,
            m => FlightMode::Other(m),
        },
        Autopilot::ArdupilotPlane => match custom_mode {
            PLANE_AUTO => FlightMode::Mission,
            PLANE_GUIDED => FlightMode::Guided,
            m => FlightMode::Other(m),
        },
        Autopilot::Px4 => {
            let main = ((custom_mode >> 16) & 0xFF) as u8;
            let sub = ((custom_mode >> 24) & 0xFF) as u8;
            match (main, sub) {
                (PX4_MAIN_AUTO, PX4_SUB_MISSION) => FlightMode::Mission,
                (PX4_MAIN_OFFBOARD, _) => FlightMode::Guided,
                _ => FlightMode::Other(custom_mode),
            }
        }
    }
}

/// ArduCopter's modes by name (`Copter::Mode::Number`, ArduCopter/mode.h).
const COPTER_MODES: &[(&str, u32)] = &[
    ("STABILIZE", 0),
    ("ACRO", 1),
    ("ALT_HOLD", 2),
    ("AUTO", COPTER_AUTO),
    ("GUIDED", COPTER_GUIDED),
    ("LOITER", 5),
    ("RTL", 6),
    ("CIRCLE", 7),
    ("LAND", 9),
    ("DRIFT", 11),
    ("SPORT", 13),
    ("POSHOLD", 16),
    ("BRAKE", 17),
    ("SMART_RTL", 21),
];
/// ArduPlane's modes by name (`Mode::Number`, ArduPlane/mode.h).
const PLANE_MODES: &[(&str, u32)] = &[
    ("MANUAL", 0),
    ("CIRCLE", 1),
    ("STABILIZE", 2),
    ("FBWA", 5),
    ("FBWB", 6),
    ("CRUISE", 7),
    ("AUTO", PLANE_AUTO),
    ("RTL", 11),
    ("LOITER", 12),
    ("GUIDED", PLANE_GUIDED),
    ("QLOITER", 19),
    ("QLAND", 20),
];
/// PX4's modes by name (`px4_custom_mode.h`: main mode, AUTO sub mode).
const PX4_MODES: &[(&str, u32)] = &[
    ("MANUAL", px4_custom_mode(1, 0)),
    ("ALTCTL", px4_custom_mode(2, 0)),
    ("POSCTL", px4_custom_mode(3, 0)),
    ("TAKEOFF", px4_custom_mode(PX4_MAIN_AUTO, 2)),
    ("HOLD", px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)),
    ("MISSION", px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_MISSION)),
    ("RTL", px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_RTL)),
    ("LAND", px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LAND)),
    ("OFFBOARD", px4_custom_mode(PX4_MAIN_OFFBOARD, 0)),
];
/// PX4 AUTO sub mode LOITER (HOLD).
pub const PX4_SUB_LOITER: u8 = 3;
/// PX4 AUTO sub mode RTL.
pub const PX4_SUB_RTL: u8 = 5;
/// PX4 AUTO sub mode LAND.
pub const PX4_SUB_LAND: u8 = 6;

fn mode_table(flavour: Autopilot) -> &'static [(&'static str, u32)] {
    match flavour {
        Autopilot::ArdupilotCopter => COPTER_MODES,
        Autopilot::ArdupilotPlane => PLANE_MODES,
        Autopilot::Px4 => PX4_MODES,
    }
}

/// The `custom_mode` of a mode named as in `guidance.engage_from`:
/// [`crate::config::MISSION_MODE_NAME`] or the flavour's own name of it
/// (case-insensitive); `None` when the flavour has no such mode.
pub fn mode_by_name(flavour: Autopilot, name: &str) -> Option<u32> {
    if name.eq_ignore_ascii_case(crate::config::MISSION_MODE_NAME) {
        return mode_table(flavour)
            .iter()
            .map(|(_, m)| *m)
            .find(|m| mode_of(flavour, *m) == FlightMode::Mission);
    }
    let name = if flavour == Autopilot::Px4 && name.eq_ignore_ascii_case("LOITER") {
        "HOLD"
    } else {
        name
    };
    mode_table(flavour)
        .iter()
        .find(|(n, _)| n.eq_ignore_ascii_case(name))
        .map(|(_, m)| *m)
}

/// The mode names `flavour` knows, for error messages.
pub fn mode_names(flavour: Autopilot) -> Vec<&'static str> {
    std::iter::once(crate::config::MISSION_MODE_NAME)
        .chain(mode_table(flavour).iter().map(|(n, _)| *n))
        .collect()
}

/// The `custom_mode` the failsafe `action` asks of `flavour`; `None` when it
/// has none (ArduPlane cannot land where it is).
pub fn failsafe_mode(flavour: Autopilot, action: FailureAction) -> Option<u32> {
    let name = match (flavour, action) {
        (_, FailureAction::Resume) => crate::config::MISSION_MODE_NAME,
        (Autopilot::Px4, FailureAction::Loiter) => "HOLD",
        (_, FailureAction::Loiter) => "LOITER",
        (_, FailureAction::Rtl) => "RTL",
        (Autopilot::ArdupilotPlane, FailureAction::Land) => return None,
        (_, FailureAction::Land) => "LAND",
    };
    mode_by_name(flavour, name)
}

/// The name of a mode for logs.
pub fn mode_name(flavour: Autopilot, mode: FlightMode) -> String {
    match (flavour, mode) {
        (Autopilot::Px4, FlightMode::Mission) => "AUTO MISSION".to_owned(),
        (Autopilot::Px4, FlightMode::Guided) => "OFFBOARD".to_owned(),
        (_, FlightMode::Mission) => "AUTO".to_owned(),
        (_, FlightMode::Guided) => "GUIDED".to_owned(),
        (f, FlightMode::Other(m)) => match mode_table(f).iter().find(|(_, c)| *c == m) {
            Some((name, _)) => (*name).to_owned(),
            None if f == Autopilot::Px4 => {
                format!("main {} sub {}", (m >> 16) & 0xFF, (m >> 24) & 0xFF)
            }
            None => format!("mode {m}"),
        },
    }
}

/// Who a command is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Target {
    /// System id.
    pub system: u8,
    /// Component id.
    pub component: u8,
}

fn command_long(target: Target, command: MavCmd, params: [f32; 7]) -> MavMessage {
    let [param1, param2, param3, param4, param5, param6, param7] = params;
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1,
        param2,
        param3,
        param4,
        param5,
        param6,
        param7,
        command,
        target_system: target.system,
        target_component: target.component,
        confirmation: 0,
    })
}

/// `MAV_CMD_DO_SET_MODE` to `mode` of `flavour` (an [`FlightMode::Other`]
/// by its `custom_mode`: the failsafe's LOITER, RTL or LAND).
pub fn set_mode(flavour: Autopilot, mode: FlightMode, target: Target) -> Option<MavMessage> {
    let custom = f32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits());
    let (param2, param3) = match (flavour, mode) {
        (Autopilot::Px4, FlightMode::Other(m)) => {
            (((m >> 16) & 0xFF) as f32, ((m >> 24) & 0xFF) as f32)
        }
        (_, FlightMode::Other(m)) => (m as f32, 0.0),
        (Autopilot::ArdupilotCopter, FlightMode::Mission) => (COPTER_AUTO as f32, 0.0),
        (Autopilot::ArdupilotCopter, FlightMode::Guided) => (COPTER_GUIDED as f32, 0.0),
        (Autopilot::ArdupilotPlane, FlightMode::Mission) => (PLANE_AUTO as f32, 0.0),
        (Autopilot::ArdupilotPlane, FlightMode::Guided) => (PLANE_GUIDED as f32, 0.0),
        (Autopilot::Px4, FlightMode::Mission) => {
            (f32::from(PX4_MAIN_AUTO), f32::from(PX4_SUB_MISSION))
        }
        (Autopilot::Px4, FlightMode::Guided) => (f32::from(PX4_MAIN_OFFBOARD), 0.0),
    };
    Some(command_long(
        target,
        MavCmd::MAV_CMD_DO_SET_MODE,
        [custom, param2, param3, 0.0, 0.0, 0.0, 0.0],
    ))
}

/// `MAV_CMD_DO_SET_MISSION_CURRENT` at item `seq` (the mission is not reset).
pub fn set_mission_current(seq: u16, target: Target) -> MavMessage {
    command_long(
        target,
        MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT,
        [f32::from(seq), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// A velocity + yaw-rate setpoint stamped `time_boot_ms`.
pub fn setpoint(time_boot_ms: u32, vx: f32, vy: f32, yaw_rate: f32, target: Target) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        vx,
        vy,
        vz: 0.0,
        afx: 0.0,
        afy: 0.0,
        afz: 0.0,
        yaw: 0.0,
        yaw_rate,
        type_mask: PositionTargetTypemask::from_bits_retain(SETPOINT_TYPE_MASK),
        target_system: target.system,
        target_component: target.component,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
    })
}

fn command_int(target: Target, command: MavCmd, params: [f32; 4]) -> MavMessage {
    let [param1, param2, param3, param4] = params;
    MavMessage::COMMAND_INT(COMMAND_INT_DATA {
        param1,
        param2,
        param3,
        param4,
        x: 0,
        y: 0,
        z: 0.0,
        command,
        target_system: target.system,
        target_component: target.component,
        frame: MavFrame::MAV_FRAME_GLOBAL,
        current: 0,
        autocontinue: 0,
    })
}

/// ArduPlane: fly course `heading_rad` (clockwise from north), turning with
/// at most `accel_mps2` of centripetal acceleration.
pub fn plane_heading(heading_rad: f64, accel_mps2: f64, target: Target) -> MavMessage {
    // ArduPlane refuses headings outside [0, 360).
    let deg = crate::model::wrap_heading(heading_rad).to_degrees();
    let deg = if deg.is_finite() && deg < 360.0 {
        deg
    } else {
        0.0
    };
    let accel = if accel_mps2.is_finite() {
        accel_mps2.max(0.0)
    } else {
        0.0
    };
    command_int(
        target,
        MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
        [
            HEADING_TYPE_COURSE_OVER_GROUND,
            deg as f32,
            accel as f32,
            0.0,
        ],
    )
}

/// ArduPlane: fly at airspeed `speed_mps` (changed at once).
pub fn plane_speed(speed_mps: f64, target: Target) -> MavMessage {
    command_int(
        target,
        MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED,
        [SPEED_TYPE_AIRSPEED, speed_mps as f32, 0.0, 0.0],
    )
}
