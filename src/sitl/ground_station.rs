//! A scripted ground station: at given simulated times it does what a pilot
//! at QGroundControl or Mission Planner does in the middle of an encounter,
//! so that tests can check the daemon notices someone else commanding the
//! autopilot.
//!
//! It speaks as system 255, component 190 (`MAV_COMP_ID_MISSIONPLANNER`,
//! [`GROUND_STATION`]) and can:
//! - change the mode ([`GroundStationCommand::SetMode`]): `COMMAND_LONG`
//!   `MAV_CMD_DO_SET_MODE`, as both ground stations send it;
//! - send a position target ([`GroundStationCommand::FlyTo`]):
//!   `SET_POSITION_TARGET_GLOBAL_INT`, position only, as Mission Planner's
//!   "Fly To Here" does for a copter in GUIDED;
//! - reposition ([`GroundStationCommand::Reposition`]): `COMMAND_INT`
//!   `MAV_CMD_DO_REPOSITION` with `MAV_DO_REPOSITION_FLAGS_CHANGE_MODE`, as
//!   QGroundControl's "Go to location" does.
//!
//! Each message acts on the simulated autopilot at its scheduled instant
//! (rounded to a tick), after that instant's telemetry, exactly as the same
//! message from the wire would; and it is also sent on the link, from
//! 255/190, because a MAVLink router forwards a ground station's traffic to
//! every endpoint: the daemon sees what was commanded. The autopilot's
//! `COMMAND_ACK` goes to 255/190. The ground station is beside the
//! autopilot: the lossy link ([`super::lossy`]) applies to the copy the
//! daemon gets, not to the command. While a script is given, frames from
//! 255/190 coming back on the link are taken for its own echo and ignored.
//!
//! Times are simulated seconds from the start; points are the encounter's
//! local NED frame, metres (sent as WGS-84 at the origin's altitude).

use std::time::Duration;

use super::modes::FlightMode;
use crate::config::Autopilot;
use crate::model::Point;

/// The ground station's (system, component): 255 and `MAV_COMP_ID_MISSIONPLANNER`.
pub const GROUND_STATION: (u8, u8) = (255, 190);

/// What the ground station does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GroundStationCommand {
    /// Change to this mode (`MAV_CMD_DO_SET_MODE`).
    SetMode(FlightMode),
    /// Fly to this point and hold there (`SET_POSITION_TARGET_GLOBAL_INT`).
    /// ArduCopter takes it in GUIDED only, PX4 in OFFBOARD only (where one
    /// message does not keep the offboard stream alive), ArduPlane only for
    /// its altitude: elsewhere it changes nothing.
    FlyTo(Point),
    /// Go to this point, changing mode if needed (`MAV_CMD_DO_REPOSITION`):
    /// ArduPilot to GUIDED, PX4 to Hold (AUTO LOITER).
    Reposition(Point),
}

/// One scheduled command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundStationAction {
    /// When, simulated time from the start.
    pub at: Duration,
    /// What.
    pub command: GroundStationCommand,
}

/// The ground station's script: its commands, in any order (they act in
/// time order, equal times in the order given).
///
/// ```
/// use intentcas::model::Point;
/// use intentcas::sitl::{FlightMode, GroundStation};
/// let gcs = GroundStation::new()
///     .set_mode(30.0, FlightMode::Auto)
///     .reposition(60.0, Point::new(400.0, 100.0));
/// assert_eq!(gcs.actions.len(), 2);
/// ```
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GroundStation {
    /// The commands.
    pub actions: Vec<GroundStationAction>,
}

impl GroundStation {
    /// No commands: the ground station only watches.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `command` at `at_s` simulated seconds.
    pub fn at(mut self, at_s: f64, command: GroundStationCommand) -> Self {
        self.actions.push(GroundStationAction {
            at: seconds(at_s),
            command,
        });
        self
    }

    /// Changes the mode at `at_s`.
    pub fn set_mode(self, at_s: f64, mode: FlightMode) -> Self {
        self.at(at_s, GroundStationCommand::SetMode(mode))
    }

    /// Sends a position target at `at_s`.
    pub fn fly_to(self, at_s: f64, to: Point) -> Self {
        self.at(at_s, GroundStationCommand::FlyTo(to))
    }

    /// Repositions at `at_s`.
    pub fn reposition(self, at_s: f64, to: Point) -> Self {
        self.at(at_s, GroundStationCommand::Reposition(to))
    }

    /// Whether there is nothing to do.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Every point finite and every mode one `autopilot` has.
    pub(crate) fn check(&self, autopilot: Autopilot) -> Result<(), (&'static str, String)> {
        for a in &self.actions {
            match a.command {
                GroundStationCommand::SetMode(mode) => {
                    if super::modes::custom_mode(autopilot, mode).is_none() {
                        return Err((
                            "ground_station",
                            format!("{autopilot} has no mode {mode:?}"),
                        ));
                    }
                }
                GroundStationCommand::FlyTo(p) | GroundStationCommand::Reposition(p) => {
                    if !(p.x.is_finite() && p.y.is_finite()) {
                        return Err(("ground_station", format!("{p:?} is not a finite point")));
                    }
                }
            }
        }
        Ok(())
    }

    /// The commands in the order they act, each at its tick (ms).
    pub(crate) fn schedule(&self) -> Vec<(u64, GroundStationCommand)> {
        let mut s: Vec<(u64, GroundStationCommand)> = self
            .actions
            .iter()
            .map(|a| (super::clock::to_ticks(a.at), a.command))
            .collect();
        // Stable: equal times keep the order given.
        s.sort_by_key(|(t, _)| *t);
        s
    }
}

fn seconds(s: f64) -> Duration {
    // Negative, NaN or huge: the start or the far future, never a panic.
    Duration::try_from_secs_f64(s.max(0.0)).unwrap_or(Duration::MAX)
}

/// Parses one action as `intentcas-sitl --ground-station` takes it:
/// `T:mode=M` (M one of auto/mission, guided/offboard, loiter/hold, rtl,
/// posctl), `T:fly-to=X,Y` or `T:reposition=X,Y`; T in simulated seconds,
/// X, Y metres north and east of the origin.
pub fn parse_action(text: &str) -> Result<GroundStationAction, String> {
    let bad = || format!("'{text}' is not T:mode=M, T:fly-to=X,Y or T:reposition=X,Y");
    let (at, what) = text.split_once(':').ok_or_else(bad)?;
    let at: f64 = at.trim().parse().map_err(|_| bad())?;
    if !(at.is_finite() && at >= 0.0) {
        return Err(format!(
            "'{text}': the time must be a number of seconds >= 0"
        ));
    }
    let (verb, arg) = what.split_once('=').ok_or_else(bad)?;
    let point = |arg: &str| -> Result<Point, String> {
        let (x, y) = arg.split_once(',').ok_or_else(bad)?;
        let n = |v: &str| v.trim().parse::<f64>().ok().filter(|v| v.is_finite());
        match (n(x), n(y)) {
            (Some(x), Some(y)) => Ok(Point::new(x, y)),
            _ => Err(bad()),
        }
    };
    let command = match verb.trim() {
        "mode" => GroundStationCommand::SetMode(parse_mode(arg.trim())?),
        "fly-to" => GroundStationCommand::FlyTo(point(arg)?),
        "reposition" => GroundStationCommand::Reposition(point(arg)?),
        _ => return Err(bad()),
    };
    Ok(GroundStationAction {
        at: seconds(at),
        command,
    })
}

/// A mode by the names ground stations use (any flavour's).
pub fn parse_mode(name: &str) -> Result<FlightMode, String> {
    match name.to_ascii_lowercase().as_str() {
        "auto" | "mission" => Ok(FlightMode::Auto),
        "guided" | "offboard" => Ok(FlightMode::Guided),
        "loiter" | "hold" => Ok(FlightMode::Loiter),
        "rtl" | "return" => Ok(FlightMode::Rtl),
        "posctl" | "position" => Ok(FlightMode::PositionHold),
        "land" => Ok(FlightMode::Land),
        _ => Err(format!(
            "'{name}' is not one of auto, guided, loiter, rtl, posctl, land"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_parse_and_bad_ones_are_refused() {
        let a = parse_action("12.5:mode=auto").unwrap();
        assert_eq!(a.at, Duration::from_millis(12_500));
        assert_eq!(a.command, GroundStationCommand::SetMode(FlightMode::Auto));
        assert_eq!(
            parse_action("40:fly-to=300,-20").unwrap().command,
            GroundStationCommand::FlyTo(Point::new(300.0, -20.0))
        );
        assert_eq!(
            parse_action("40:reposition= 1 , 2").unwrap().command,
            GroundStationCommand::Reposition(Point::new(1.0, 2.0))
        );
        for bad in [
            "",
            "mode=auto",
            "x:mode=auto",
            "-1:mode=auto",
            "NaN:mode=auto",
            "3:mode=acro",
            "3:fly-to=1",
            "3:fly-to=1,inf",
            "3:land=1,2",
        ] {
            assert!(parse_action(bad).is_err(), "{bad:?} parsed");
        }
    }

    #[test]
    fn the_schedule_is_in_time_order_and_modes_are_checked_per_flavour() {
        let gcs = GroundStation::new()
            .fly_to(20.0, Point::new(1.0, 1.0))
            .set_mode(10.04, FlightMode::Auto)
            .set_mode(20.0, FlightMode::Guided);
        let s = gcs.schedule();
        assert_eq!(
            s.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
            [10_000, 20_000, 20_000]
        );
        assert_eq!(s[1].1, GroundStationCommand::FlyTo(Point::new(1.0, 1.0)));
        assert!(gcs.check(Autopilot::ArdupilotCopter).is_ok());
        let posctl = GroundStation::new().set_mode(1.0, FlightMode::PositionHold);
        assert!(posctl.check(Autopilot::ArdupilotCopter).is_err());
        assert!(posctl.check(Autopilot::Px4).is_ok());
        let nan = GroundStation::new().reposition(1.0, Point::new(f64::NAN, 0.0));
        assert!(nan.check(Autopilot::Px4).is_err());
    }
}
