//! Flight modes and how each autopilot flavour names and numbers them.
//!
//! The simulator has one set of behaviours ([`FlightMode`]); the flavour
//! ([`Autopilot`]) decides only what goes on the wire: the heartbeat's vehicle
//! and autopilot type, the `custom_mode` numbers (the contract's table), the
//! names used in reports and logs, and whether the mission starts with a home
//! item. Numbers outside the table are modes the simulator does not have and
//! are refused.
//!
//! | behaviour | ArduCopter | ArduPlane | PX4 (main, sub) |
//! | --- | --- | --- | --- |
//! | [`FlightMode::Auto`] | AUTO 3 | AUTO 10 | MISSION (4, 4) |
//! | [`FlightMode::Guided`] | GUIDED 4 | GUIDED 15 | OFFBOARD (6, 0) |
//! | [`FlightMode::Loiter`] | LOITER 5 | LOITER 12 | LOITER (4, 3) |
//! | [`FlightMode::Rtl`] | RTL 6 | RTL 11 | RTL (4, 5) |
//! | [`FlightMode::PositionHold`] | — | — | POSCTL (3, 0) |
//! | [`FlightMode::Land`] | LAND 9 | — | AUTO.LAND (4, 6) |
//!
//! PX4 packs its modes as `custom_mode = (main << 16) | (sub << 24)`.

use serde::{Deserialize, Serialize};

use crate::config::Autopilot;
use crate::link::dialect::{MavAutopilot, MavType};

/// What the simulated autopilot is doing, whatever the flavour calls it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FlightMode {
    /// Flies the mission by itself (ArduPilot AUTO, PX4 MISSION).
    Auto,
    /// Follows the companion computer's setpoints (ArduPilot GUIDED, PX4 OFFBOARD).
    Guided,
    /// Circles where it was when the mode was entered.
    Loiter,
    /// Flies back to its start (home) and circles there.
    Rtl,
    /// PX4 POSCTL with centred sticks: circles like [`FlightMode::Loiter`].
    PositionHold,
    /// Lands where it is: the simulator stops the aircraft and it stays
    /// (there is no altitude); a multicopter's only (ArduPlane has no LAND
    /// mode, only a landing sequence of its mission).
    Land,
}

/// PX4 main mode numbers (`PX4_CUSTOM_MAIN_MODE_*`).
mod px4 {
    pub const MAIN_POSCTL: u32 = 3;
    pub const MAIN_AUTO: u32 = 4;
    pub const MAIN_OFFBOARD: u32 = 6;
    pub const SUB_LOITER: u32 = 3;
    pub const SUB_MISSION: u32 = 4;
    pub const SUB_RTL: u32 = 5;
    pub const SUB_LAND: u32 = 6;

    pub const fn pack(main: u32, sub: u32) -> u32 {
        (main << 16) | (sub << 24)
    }
}

/// The `custom_mode` of `mode` for `autopilot`, or `None` when that flavour
/// has no such mode (only PX4 has POSCTL).
pub fn custom_mode(autopilot: Autopilot, mode: FlightMode) -> Option<u32> {
    use FlightMode::*;
    match autopilot {
        Autopilot::ArdupilotCopter => match mode {
            Auto => Some(3),
            Guided => Some(4),
            Loiter => Some(5),
            Rtl => Some(6),
            Land => Some(9),
            PositionHold => None,
        },
        Autopilot::ArdupilotPlane => match mode {
            Auto => Some(10),
            Guided => Some(15),
            Loiter => Some(12),
            Rtl => Some(11),
            PositionHold | Land => None,
        },
        Autopilot::Px4 => Some(match mode {
            Auto => px4::pack(px4::MAIN_AUTO, px4::SUB_MISSION),
            Guided => px4::pack(px4::MAIN_OFFBOARD, 0),
            Loiter => px4::pack(px4::MAIN_AUTO, px4::SUB_LOITER),
            Rtl => px4::pack(px4::MAIN_AUTO, px4::SUB_RTL),
            PositionHold => px4::pack(px4::MAIN_POSCTL, 0),
            Land => px4::pack(px4::MAIN_AUTO, px4::SUB_LAND),
        }),
    }
}

/// The mode a `custom_mode` number stands for, or `None` for a number the
/// simulator does not have.
pub fn mode_from_custom(autopilot: Autopilot, custom: u32) -> Option<FlightMode> {
    use FlightMode::*;
    if autopilot == Autopilot::Px4 {
        // PX4 ignores the low 16 bits; so do we. OFFBOARD and POSCTL have no
        // sub mode, so any sub byte selects them, as in PX4's commander.
        let main = (custom >> 16) & 0xFF;
        let sub = (custom >> 24) & 0xFF;
        return match (main, sub) {
            (px4::MAIN_OFFBOARD, _) => Some(Guided),
            (px4::MAIN_POSCTL, _) => Some(PositionHold),
            (px4::MAIN_AUTO, px4::SUB_MISSION) => Some(Auto),
            (px4::MAIN_AUTO, px4::SUB_LOITER) => Some(Loiter),
            (px4::MAIN_AUTO, px4::SUB_RTL) => Some(Rtl),
            (px4::MAIN_AUTO, px4::SUB_LAND) => Some(Land),
            _ => None,
        };
    }
    [Auto, Guided, Loiter, Rtl, Land]
        .into_iter()
        .find(|m| custom_mode(autopilot, *m) == Some(custom))
}

/// `custom_mode` from `MAV_CMD_DO_SET_MODE`'s param2 (and for PX4 param3,
/// the sub mode). `None` when the parameters are not whole numbers in range.
pub fn custom_from_command(autopilot: Autopilot, param2: f32, param3: f32) -> Option<u32> {
    let whole = |p: f32| -> Option<u32> {
        (p.is_finite() && p >= 0.0 && p.fract() == 0.0 && p <= u32::MAX as f32).then_some(p as u32)
    };
    match autopilot {
        Autopilot::Px4 => {
            let main = whole(param2).filter(|m| *m <= 0xFF)?;
            // PX4 tools send NaN or 0 for "no sub mode".
            let sub = if param3.is_nan() {
                0
            } else {
                whole(param3).filter(|s| *s <= 0xFF)?
            };
            Some(px4::pack(main, sub))
        }
        _ => whole(param2),
    }
}

/// The name of `mode` as the flavour's ground stations show it.
pub fn mode_name(autopilot: Autopilot, mode: FlightMode) -> &'static str {
    use FlightMode::*;
    match (autopilot, mode) {
        (Autopilot::Px4, Auto) => "MISSION",
        (Autopilot::Px4, Guided) => "OFFBOARD",
        (Autopilot::Px4, PositionHold) => "POSCTL",
        (_, Auto) => "AUTO",
        (_, Guided) => "GUIDED",
        (_, Loiter) => "LOITER",
        (_, Rtl) => "RTL",
        (_, PositionHold) => "POSCTL",
        (_, Land) => "LAND",
    }
}

/// The heartbeat's vehicle type: a fixed wing for ArduPlane, a quadrotor
/// otherwise (PX4 is simulated as a multicopter).
pub fn vehicle_type(autopilot: Autopilot) -> MavType {
    match autopilot {
        Autopilot::ArdupilotPlane => MavType::MAV_TYPE_FIXED_WING,
        _ => MavType::MAV_TYPE_QUADROTOR,
    }
}

/// The heartbeat's autopilot type.
pub fn autopilot_type(autopilot: Autopilot) -> MavAutopilot {
    match autopilot {
        Autopilot::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
        _ => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
    }
}

/// Whether the mission starts with the home position as item 0 (ArduPilot).
pub fn has_home_item(autopilot: Autopilot) -> bool {
    autopilot != Autopilot::Px4
}

/// The mission sequence number of waypoint `index` (0-based, home excluded).
pub fn waypoint_seq(autopilot: Autopilot, index: usize) -> u16 {
    let seq = index + usize::from(has_home_item(autopilot));
    u16::try_from(seq).unwrap_or(u16::MAX)
}

/// The waypoint index of mission sequence number `seq`, or `None` for the
/// home item or a number past `waypoints`.
pub fn waypoint_index(autopilot: Autopilot, seq: u16, waypoints: usize) -> Option<usize> {
    let index = usize::from(seq).checked_sub(usize::from(has_home_item(autopilot)))?;
    (index < waypoints).then_some(index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_mode_number_round_trips() {
        for ap in Autopilot::ALL {
            for mode in [
                FlightMode::Auto,
                FlightMode::Guided,
                FlightMode::Loiter,
                FlightMode::Rtl,
                FlightMode::PositionHold,
                FlightMode::Land,
            ] {
                if let Some(c) = custom_mode(ap, mode) {
                    assert_eq!(mode_from_custom(ap, c), Some(mode), "{ap} {mode:?}");
                }
            }
        }
        assert_eq!(mode_from_custom(Autopilot::ArdupilotCopter, 99), None);
        assert_eq!(mode_from_custom(Autopilot::Px4, px4::pack(4, 9)), None);
    }

    #[test]
    fn contract_numbers() {
        use FlightMode::*;
        assert_eq!(custom_mode(Autopilot::ArdupilotCopter, Guided), Some(4));
        assert_eq!(custom_mode(Autopilot::ArdupilotPlane, Auto), Some(10));
        assert_eq!(custom_mode(Autopilot::Px4, Auto), Some(0x0404_0000));
        assert_eq!(custom_mode(Autopilot::Px4, Guided), Some(0x0006_0000));
        assert_eq!(
            custom_from_command(Autopilot::Px4, 4.0, 4.0),
            custom_mode(Autopilot::Px4, Auto)
        );
        assert_eq!(
            custom_from_command(Autopilot::ArdupilotCopter, 4.5, 0.0),
            None
        );
        assert_eq!(custom_mode(Autopilot::ArdupilotCopter, Land), Some(9));
        assert_eq!(custom_mode(Autopilot::Px4, Land), Some(0x0604_0000));
        assert_eq!(custom_mode(Autopilot::ArdupilotPlane, Land), None);
        assert_eq!(waypoint_seq(Autopilot::ArdupilotCopter, 0), 1);
        assert_eq!(waypoint_index(Autopilot::ArdupilotCopter, 0, 3), None);
        assert_eq!(waypoint_index(Autopilot::Px4, 2, 3), Some(2));
        assert_eq!(waypoint_index(Autopilot::Px4, 3, 3), None);
    }
}
