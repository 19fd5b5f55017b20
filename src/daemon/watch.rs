//! Whether the autopilot is there: the one rule the daemon (on wall time)
//! and the replay (on log time) both apply.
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

#[cfg(test)]
mod tests {
    use super::*;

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
        assert!(w.is_lost());
    }
}
