//! Outages and a reboot of the simulated autopilot, at scheduled simulated
//! times: what the daemon's failsafe must survive ([`super::SitlOptions::outages`],
//! [`super::SitlOptions::reboot_at_s`]).
//!
//! - [`OutageKind::Link`]: both directions silent. Nothing the simulator
//!   would send goes out (telemetry, acknowledgements, mission items) and
//!   every frame arriving is dropped unseen, as with a radio out of range.
//! - [`OutageKind::Position`]: heartbeats and everything else still flow,
//!   but no `GLOBAL_POSITION_INT` (a GPS or EKF failure the autopilot still
//!   reports about).
//! - A reboot at `reboot_at_s`: `time_boot_ms` restarts from 0 there and the
//!   autopilot comes back in the mode it was in (ArduPilot and PX4 keep no
//!   mode over a real reboot of a flying vehicle, which cannot happen: this
//!   models a watchdog reset or a replayed clock, which is what the daemon
//!   has to detect).
//!
//! Times are simulated seconds from the start, rounded to whole physics
//! ticks; an outage covers `[from_s, until_s)`. While any outage is on, and
//! after a reboot, the clock does not wait for the daemon's `CAS_TICK`
//! (it cannot step without positions, and its ticks after a reboot are of
//! the new clock): such runs are paced by wall time only and not
//! deterministic across speed-ups.

use super::clock::TICK_MS;

/// What is lost during an outage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutageKind {
    /// Everything, both directions.
    Link,
    /// The own `GLOBAL_POSITION_INT` only.
    Position,
}

/// One outage, simulated seconds from the start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outage {
    /// First instant without, s.
    pub from_s: f64,
    /// First instant with again, s.
    pub until_s: f64,
    /// What is lost.
    pub kind: OutageKind,
}

impl Outage {
    /// `kind` lost over `[from_s, until_s)`.
    pub fn new(kind: OutageKind, from_s: f64, until_s: f64) -> Self {
        Self {
            from_s,
            until_s,
            kind,
        }
    }

    /// Finite times, `0 <= from_s < until_s`.
    pub(crate) fn check(&self) -> Result<(), (&'static str, String)> {
        if !(self.from_s.is_finite()
            && self.until_s.is_finite()
            && self.from_s >= 0.0
            && self.from_s < self.until_s)
        {
            return Err((
                "outages",
                format!(
                    "[{}, {}) s is not a time span from 0 on",
                    self.from_s, self.until_s
                ),
            ));
        }
        Ok(())
    }

    fn covers(&self, t_ms: u64) -> bool {
        (to_ms(self.from_s)..to_ms(self.until_s)).contains(&t_ms)
    }
}

/// Seconds to ms, rounded to a whole tick.
fn to_ms(s: f64) -> u64 {
    let ms = (s.max(0.0) * 1000.0).round() as u64;
    (ms + TICK_MS / 2) / TICK_MS * TICK_MS
}

/// The schedule of a run: which outages are on at a given instant and where
/// the vehicle clock restarted.
#[derive(Debug, Clone, Default)]
pub(crate) struct Schedule {
    outages: Vec<Outage>,
    reboot_ms: Option<u64>,
}

impl Schedule {
    pub fn new(outages: &[Outage], reboot_at_s: Option<f64>) -> Self {
        Self {
            outages: outages.to_vec(),
            reboot_ms: reboot_at_s.map(to_ms),
        }
    }

    /// Checks every outage and the reboot time.
    pub fn check(
        outages: &[Outage],
        reboot_at_s: Option<f64>,
    ) -> Result<(), (&'static str, String)> {
        for o in outages {
            o.check()?;
        }
        if let Some(r) = reboot_at_s
            && !(r.is_finite() && r > 0.0)
        {
            return Err((
                "reboot_at_s",
                format!("{r} s is not a time after the start"),
            ));
        }
        Ok(())
    }

    fn on(&self, kind: OutageKind, t_ms: u64) -> bool {
        self.outages
            .iter()
            .any(|o| o.kind == kind && o.covers(t_ms))
    }

    /// Nothing goes out or comes in at `t_ms`.
    pub fn link_down(&self, t_ms: u64) -> bool {
        self.on(OutageKind::Link, t_ms)
    }

    /// No own position goes out at `t_ms` (nor anything during a link outage).
    pub fn position_lost(&self, t_ms: u64) -> bool {
        self.on(OutageKind::Position, t_ms) || self.link_down(t_ms)
    }

    /// Whether the lockstep is suspended at `t_ms`: an outage is on, or the
    /// vehicle clock has restarted.
    pub fn free_running(&self, t_ms: u64) -> bool {
        self.outages.iter().any(|o| o.covers(t_ms)) || self.reboot_ms.is_some_and(|r| t_ms >= r)
    }

    /// The simulated instant the vehicle clock counts from at `t_ms`: 0, or
    /// the reboot once it has happened.
    pub fn boot_ms(&self, t_ms: u64) -> u64 {
        self.reboot_ms.filter(|r| t_ms >= *r).unwrap_or(0)
    }

    /// `time_boot_ms` at simulated `t_ms`.
    pub fn vehicle_ms(&self, t_ms: u64) -> u64 {
        t_ms - self.boot_ms(t_ms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outages_cover_their_span_in_whole_ticks() {
        let s = Schedule::new(
            &[
                Outage::new(OutageKind::Link, 10.0, 12.04),
                Outage::new(OutageKind::Position, 20.0, 21.0),
            ],
            None,
        );
        assert!(!s.link_down(9_900));
        assert!(s.link_down(10_000));
        assert!(s.link_down(11_900));
        assert!(!s.link_down(12_000));
        assert!(s.position_lost(11_000), "a link outage loses positions too");
        assert!(!s.link_down(20_500));
        assert!(s.position_lost(20_500));
        assert!(!s.position_lost(21_000));
        assert!(s.free_running(20_000));
        assert!(!s.free_running(15_000));
    }

    #[test]
    fn a_reboot_restarts_the_vehicle_clock_for_good() {
        let s = Schedule::new(&[], Some(30.0));
        assert_eq!(s.vehicle_ms(29_900), 29_900);
        assert_eq!(s.vehicle_ms(30_000), 0);
        assert_eq!(s.vehicle_ms(45_000), 15_000);
        assert!(!s.free_running(29_900));
        assert!(s.free_running(30_000));
    }

    #[test]
    fn bad_spans_are_refused_by_name() {
        assert!(Schedule::check(&[Outage::new(OutageKind::Link, 5.0, 5.0)], None).is_err());
        assert!(Schedule::check(&[Outage::new(OutageKind::Link, f64::NAN, 5.0)], None).is_err());
        assert_eq!(
            Schedule::check(&[], Some(0.0)).map_err(|e| e.0),
            Err("reboot_at_s")
        );
        assert!(Schedule::check(&[Outage::new(OutageKind::Position, 1.0, 2.0)], Some(3.0)).is_ok());
    }
}
