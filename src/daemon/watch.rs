//! Whether the autopilot is there, and whether the setpoint stream we owe it
//! goes on: the rules the daemon (on wall time) and the replay (on log time)
//! both apply.
//!
//! [`StreamWatch`]: while guidance owes the autopilot setpoints, a stream
//! that has stopped for `failsafe_after` (for any reason: the link, the
//! position, the clock, the solver) calls for the failsafe; while the
//! failsafe is on, its mode command is due again every [`FAILSAFE_RETRY_S`]
//! until the heartbeat shows the autopilot out of the guided mode.
//!
//! The link is lost when, having heard both once, either the autopilot's
//! heartbeat or its position has been silent for the timeout; it is back when
//! both are recent again. A loss while heartbeats still come is the autopilot
//! without a position (GPS fix or EKF lost), not a broken link, and is
//! counted apart.
//!
//! Units: seconds on whatever clock the caller keeps, as `f64`.

use std::time::Duration;

/// What changed at an [`LinkWatch::update`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkChange {
    /// Lost; `heartbeat_heard`: heartbeats still come, only positions stopped.
    Lost {
        /// The autopilot is heard, its positions are not.
        heartbeat_heard: bool,
    },
    /// Heartbeats and positions are both recent again.
    Restored,
}

/// When the autopilot's heartbeat and position were last heard.
#[derive(Debug, Clone)]
pub struct LinkWatch {
    timeout_s: f64,
    heartbeat_s: Option<f64>,
    position_s: Option<f64>,
    lost: bool,
    losses: u64,
    position_losses: u64,
}

impl LinkWatch {
    /// A watch with `timeout` of silence for a loss.
    pub fn new(timeout: Duration) -> Self {
        Self {
            timeout_s: timeout.as_secs_f64(),
            heartbeat_s: None,
            position_s: None,
            lost: false,
            losses: 0,
            position_losses: 0,
        }
    }

    /// The autopilot's heartbeat and/or own position arrived at `now_s`.
    pub fn heard(&mut self, now_s: f64, heartbeat: bool, position: bool) {
        if heartbeat {
            self.heartbeat_s = Some(now_s);
        }
        if position {
            self.position_s = Some(now_s);
        }
    }

    /// Applies the rule at `now_s`.
    pub fn update(&mut self, now_s: f64) -> Option<LinkChange> {
        let recent = |t: Option<f64>| t.is_some_and(|t| now_s - t < self.timeout_s);
        let ever = self.heartbeat_s.is_some() && self.position_s.is_some();
        let alive = recent(self.heartbeat_s) && recent(self.position_s);
        if ever && !alive && !self.lost {
            let heartbeat_heard = recent(self.heartbeat_s);
            self.lost = true;
            self.losses += 1;
            self.position_losses += u64::from(heartbeat_heard);
            Some(LinkChange::Lost { heartbeat_heard })
        } else if self.lost && alive {
            self.lost = false;
            Some(LinkChange::Restored)
        } else {
            None
        }
    }

    /// Whether the autopilot's heartbeat and its position were heard within
    /// the last `window_s` before `now_s`, in that order.
    pub fn heard_within(&self, now_s: f64, window_s: f64) -> (bool, bool) {
        let within = |t: Option<f64>| t.is_some_and(|t| now_s - t <= window_s);
        (within(self.heartbeat_s), within(self.position_s))
    }

    /// Lost now.
    pub fn is_lost(&self) -> bool {
        self.lost
    }

    /// A heartbeat has been heard at all.
    pub fn heartbeat_ever(&self) -> bool {
        self.heartbeat_s.is_some()
    }

    /// A position has been heard at all.
    pub fn position_ever(&self) -> bool {
        self.position_s.is_some()
    }

    /// Losses so far.
    pub fn losses(&self) -> u64 {
        self.losses
    }

    /// Of those, losses while heartbeats still came.
    pub fn position_losses(&self) -> u64 {
        self.position_losses
    }
}

/// Interval between the failsafe's mode commands while the heartbeat still
/// shows the guided mode, s.
pub const FAILSAFE_RETRY_S: f64 = 1.0;

/// What a [`StreamWatch::update`] calls for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StreamAction {
    /// The stream has been quiet this long, s: hand the aircraft to the failsafe.
    Failsafe {
        /// Seconds since the last setpoint (or since setpoints were owed).
        quiet_s: f64,
    },
    /// The failsafe's mode command is due again.
    Retry,
}

/// Watches the setpoint stream guidance owes the autopilot.
#[derive(Debug, Clone)]
pub struct StreamWatch {
    failsafe_after_s: f64,
    owed_since: Option<f64>,
    last_setpoint_s: Option<f64>,
    last_retry_s: Option<f64>,
    longest_gap_s: f64,
}

impl StreamWatch {
    /// A watch that calls for the failsafe after `failsafe_after` of silence.
    pub fn new(failsafe_after: Duration) -> Self {
        Self {
            failsafe_after_s: failsafe_after.as_secs_f64(),
            owed_since: None,
            last_setpoint_s: None,
            last_retry_s: None,
            longest_gap_s: 0.0,
        }
    }

    /// A setpoint (or plane command) went out at `now_s`.
    pub fn sent(&mut self, now_s: f64) {
        if let Some(last) = self.last_setpoint_s.or(self.owed_since) {
            self.longest_gap_s = self.longest_gap_s.max(now_s - last);
        }
        self.last_setpoint_s = Some(now_s);
    }

    /// Applies the rule at `now_s`: `owed` while guidance owes setpoints,
    /// `failsafe_on` while it waits for the failsafe mode to show.
    pub fn update(&mut self, now_s: f64, owed: bool, failsafe_on: bool) -> Option<StreamAction> {
        if failsafe_on {
            self.owed_since = None;
            self.last_setpoint_s = None;
            let due = self
                .last_retry_s
                .is_none_or(|t| now_s - t >= FAILSAFE_RETRY_S);
            if due {
                // The first command went out with the failsafe itself.
                let first = self.last_retry_s.is_none();
                self.last_retry_s = Some(now_s);
                return (!first).then_some(StreamAction::Retry);
            }
            return None;
        }
        self.last_retry_s = None;
        if !owed {
            self.owed_since = None;
            self.last_setpoint_s = None;
            return None;
        }
        let since = *self.owed_since.get_or_insert(now_s);
        let last = self.last_setpoint_s.map_or(since, |t| t.max(since));
        let quiet_s = now_s - last;
        (quiet_s >= self.failsafe_after_s).then_some(StreamAction::Failsafe { quiet_s })
    }

    /// The longest silence of the stream while setpoints were owed, s.
    pub fn longest_gap_s(&self) -> f64 {
        self.longest_gap_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quiet_stream_calls_for_the_failsafe_then_retries_each_second() {
        let mut w = StreamWatch::new(Duration::from_secs(2));
        assert_eq!(w.update(0.0, false, false), None);
        // Owed from 10 s; setpoints until 11 s.
        assert_eq!(w.update(10.0, true, false), None);
        w.sent(10.1);
        w.sent(11.0);
        assert_eq!(w.update(12.9, true, false), None);
        assert_eq!(
            w.update(13.0, true, false),
            Some(StreamAction::Failsafe { quiet_s: 2.0 })
        );
        // The failsafe is on: its first command went with it.
        assert_eq!(w.update(13.0, false, true), None);
        assert_eq!(w.update(13.5, false, true), None);
        assert_eq!(w.update(14.0, false, true), Some(StreamAction::Retry));
        assert_eq!(w.update(14.5, false, true), None);
        assert_eq!(w.update(15.1, false, true), Some(StreamAction::Retry));
        // Over: nothing owed, nothing called for.
        assert_eq!(w.update(20.0, false, false), None);
        // Owed again with no setpoint at all: counted from when it was owed.
        assert_eq!(w.update(30.0, true, false), None);
        assert!(matches!(
            w.update(32.0, true, false),
            Some(StreamAction::Failsafe { .. })
        ));
        assert!((w.longest_gap_s() - 0.9).abs() < 1e-9);
    }

    #[test]
    fn lost_when_either_goes_quiet_back_when_both_return() {
        let mut w = LinkWatch::new(Duration::from_secs(3));
        // Nothing heard yet: never lost.
        assert_eq!(w.update(100.0), None);
        w.heard(0.0, true, true);
        assert_eq!(w.update(2.9), None);
        // Positions stop, heartbeats go on.
        w.heard(2.5, true, false);
        assert_eq!(
            w.update(3.1),
            Some(LinkChange::Lost {
                heartbeat_heard: true
            })
        );
        assert_eq!(w.update(3.2), None, "said once");
        w.heard(4.0, false, true);
        assert_eq!(w.update(4.0), Some(LinkChange::Restored));
        // Everything stops.
        assert_eq!(
            w.update(10.0),
            Some(LinkChange::Lost {
                heartbeat_heard: false
            })
        );
        assert_eq!((w.losses(), w.position_losses()), (2, 1));
        w.heard(11.0, true, false);
        assert_eq!(w.heard_within(12.0, 2.0), (true, false));
        assert_eq!(w.heard_within(14.0, 2.0), (false, false));
        assert!(w.is_lost());
    }
}
