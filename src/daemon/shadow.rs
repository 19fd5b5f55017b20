//! A hint for an unset `traffic.own_icao`: an ADS-B track that flies with the
//! own aircraft, step after step, is most likely our own transponder heard by
//! our own receiver.
//!
//! The daemon does not drop such a track on its own: a real aircraft in
//! formation is traffic too, and guessing wrong would hide it. It says once,
//! naming the address, what to set; and the report lists the addresses.

use std::collections::{BTreeMap, BTreeSet};

use crate::model::wrap_angle;
use crate::world::Snapshot;

/// Closer than this, horizontally, m.
pub const SHADOW_DISTANCE_M: f64 = 50.0;
/// And within this vertically when both altitudes are known, m.
pub const SHADOW_VERTICAL_M: f64 = 50.0;
/// Ground speeds within this of each other, m/s.
pub const SHADOW_SPEED_MPS: f64 = 2.0;
/// Courses within this of each other when moving, rad (20 deg).
pub const SHADOW_COURSE_RAD: f64 = 0.35;
/// Below this speed a course means nothing and only position counts, m/s.
pub const SHADOW_SLOW_MPS: f64 = 2.0;
/// For this many control steps in a row.
pub const SHADOW_STEPS: u32 = 10;
/// At most this many addresses are remembered as suspects.
pub const MAX_SUSPECTS: usize = 16;

/// Counts, per ICAO address, the steps in a row it has flown with us.
#[derive(Debug, Default, Clone)]
pub struct ShadowWatch {
    streaks: BTreeMap<u32, u32>,
    suspects: BTreeSet<u32>,
}

impl ShadowWatch {
    /// One control step's view; returns an address that has just become a
    /// suspect.
    pub fn observe(&mut self, snapshot: &Snapshot) -> Option<u32> {
        let mut fresh = None;
        let mut seen = BTreeSet::new();
        for (threat, obs) in snapshot.threats.iter().zip(&snapshot.observations) {
            let Some(icao) = threat.icao else { continue };
            let close = threat.distance_m < SHADOW_DISTANCE_M
                && threat
                    .vertical_m
                    .is_none_or(|v| v.abs() < SHADOW_VERTICAL_M);
            let slow = obs.speed < SHADOW_SLOW_MPS && snapshot.own_speed < SHADOW_SLOW_MPS;
            let same_motion = (obs.speed - snapshot.own_speed).abs() < SHADOW_SPEED_MPS
                && (slow
                    || wrap_angle(obs.state.heading - snapshot.own.heading).abs()
                        < SHADOW_COURSE_RAD);
            if !(close && same_motion) {
                continue;
            }
            seen.insert(icao);
            let streak = self.streaks.entry(icao).or_insert(0);
            *streak = streak.saturating_add(1);
            if *streak == SHADOW_STEPS
                && self.suspects.len() < MAX_SUSPECTS
                && self.suspects.insert(icao)
            {
                fresh = fresh.or(Some(icao));
            }
        }
        // A streak is steps in a row.
        self.streaks.retain(|icao, _| seen.contains(icao));
        fresh
    }

    /// The addresses suspected so far.
    pub fn suspects(&self) -> Vec<u32> {
        self.suspects.iter().copied().collect()
    }
}
