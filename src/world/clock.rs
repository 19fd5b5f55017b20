//! The autopilot's clock (`time_boot_ms` of its `GLOBAL_POSITION_INT` and
//! `ATTITUDE`) as the world model believes it, and what one message's time
//! may do to it.
//!
//! The clock moves only in small steps on one message: from `now`, a time
//! within [`CLOCK_RESET_BACKWARDS_MS`] behind (a reordered message: it moves
//! nothing) to [`MAX_CLOCK_STEP_MS`] ahead is on the clock. Anything else is
//! a *jump*, refused and held as a candidate; the jump is believed only when
//! the next autopilot message off the clock is on the candidate's (newer
//! than it by at most [`MAX_CLOCK_STEP_MS`], or another message of the same
//! instant: the autopilots send `ATTITUDE` and `GLOBAL_POSITION_INT` of one
//! loop with one `time_boot_ms`): then a jump back is a reboot and a jump
//! forward the end of a long silence. A message on the old clock in between
//! drops the candidate; a repeat of the candidate (a duplicated datagram)
//! confirms nothing. So no single message, however far off, resets or moves
//! the clock, and a reboot or a radio outage costs one message.
//!
//! A time between [`CLOCK_RESET_BACKWARDS_MS`] and [`LATE_DATAGRAM_MAX_MS`]
//! behind is *late*: a radio that retried, a router's queue (a real
//! telemetry log has bursts of three such in a row, 1.4 s to 0.9 s behind).
//! It is refused and never a reboot candidate, however many agree.
//!
//! Why [`MAX_CLOCK_STEP_MS`] is 2 s: what one forged message a little ahead
//! of the clock can do is bounded by it. Everything stamped on the believed
//! clock (the own position, traffic reports) waits for the genuine clock to
//! catch up with it, so the step one message may make must be short; and it
//! must stay below [`LATE_DATAGRAM_MAX_MS`], so that genuine messages behind
//! such a step are late, never a reboot. It must still pass the gaps of a
//! live link without a refusal: the autopilot streams its position at a few
//! Hz (the daemon steps once a second on it); a 1 Hz stream with jitter, or
//! one lost message of a 2 Hz one, is within 2 s. A longer gap (seen in a
//! real log: 3.1 s) costs the first message after it.
//!
//! Units: vehicle milliseconds.
//!
//! Limitations: the first time heard is believed (there is nothing to
//! compare it with); a forged first message is undone by the genuine clock
//! two messages later, as a reboot. An autopilot that reboots less than
//! [`LATE_DATAGRAM_MAX_MS`] after its last boot cannot be told from late
//! datagrams: the world waits for its new clock to reach the old one
//! (at most that long) and goes on without a reset.

/// A message up to this far behind the clock is reordered, not news, ms.
pub const CLOCK_RESET_BACKWARDS_MS: u64 = 1_000;
/// A message further behind than [`CLOCK_RESET_BACKWARDS_MS`], but at most
/// this, is late: refused, and never taken for a reboot, ms.
pub const LATE_DATAGRAM_MAX_MS: u64 = 10_000;
/// Longest step forward one message may move the clock; further is a jump
/// that the next message must confirm (see the [module documentation](self)
/// for the value), ms.
pub const MAX_CLOCK_STEP_MS: u64 = 2_000;

/// Which of the autopilot's clocked messages a time comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clocked {
    /// `GLOBAL_POSITION_INT`.
    Position,
    /// `ATTITUDE`.
    Attitude,
}

/// What one autopilot message's time is to the clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockVerdict {
    /// The first time heard: it starts the clock.
    Start,
    /// On the clock (possibly a little behind it).
    Normal,
    /// A jump back confirmed by this second message: the autopilot
    /// rebooted. The clock was at `from_ms`.
    Rebooted {
        /// The clock before the reboot, ms.
        from_ms: u64,
    },
    /// A jump forward confirmed by this second message: the clock resumes
    /// after a silence. The clock was at `from_ms`.
    Resumed {
        /// The clock before the silence, ms.
        from_ms: u64,
    },
    /// Behind the clock by more than [`CLOCK_RESET_BACKWARDS_MS`], at most
    /// [`LATE_DATAGRAM_MAX_MS`]: refuse as out of order.
    Late,
    /// A jump not (yet) confirmed: refuse.
    Jump,
}

impl ClockVerdict {
    /// Whether the message may be used.
    pub fn accepted(self) -> bool {
        !matches!(self, ClockVerdict::Late | ClockVerdict::Jump)
    }
}

/// The believed vehicle clock: see the [module documentation](self).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VehicleClock {
    now: Option<u64>,
    candidate: Option<(u64, Clocked)>,
}

impl VehicleClock {
    /// The believed time, once one has been heard, ms.
    pub fn now(&self) -> Option<u64> {
        self.now
    }

    /// The time of the last jump refused and not yet confirmed or dropped.
    pub fn candidate(&self) -> Option<u64> {
        self.candidate.map(|(t, _)| t)
    }

    /// Judges the time `t` of an autopilot message of kind `kind`. The
    /// candidate is kept or dropped here; the clock itself moves only with
    /// [`VehicleClock::commit`], when the caller takes the message.
    pub fn judge(&mut self, t: u64, kind: Clocked) -> ClockVerdict {
        let Some(now) = self.now else {
            return ClockVerdict::Start;
        };
        if t + CLOCK_RESET_BACKWARDS_MS >= now && t <= now + MAX_CLOCK_STEP_MS {
            // The old clock lives: whatever jumped before was wrong.
            self.candidate = None;
            return ClockVerdict::Normal;
        }
        if let Some((c, c_kind)) = self.candidate
            && (t > c || (t == c && kind != c_kind))
            && t - c <= MAX_CLOCK_STEP_MS
        {
            self.candidate = None;
            return if c < now {
                ClockVerdict::Rebooted { from_ms: now }
            } else {
                ClockVerdict::Resumed { from_ms: now }
            };
        }
        if t < now && now - t <= LATE_DATAGRAM_MAX_MS {
            return ClockVerdict::Late;
        }
        self.candidate = Some((t, kind));
        ClockVerdict::Jump
    }

    /// Moves the clock for a taken message at `t` judged `verdict`; returns
    /// whether it moved (forward, or anywhere on a reboot).
    pub fn commit(&mut self, t: u64, verdict: ClockVerdict) -> bool {
        match verdict {
            ClockVerdict::Start | ClockVerdict::Rebooted { .. } | ClockVerdict::Resumed { .. } => {
                self.now = Some(t);
                true
            }
            ClockVerdict::Normal if self.now.is_none_or(|now| t > now) => {
                self.now = Some(t);
                true
            }
            ClockVerdict::Normal | ClockVerdict::Late | ClockVerdict::Jump => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use Clocked::{Attitude, Position};

    fn clock_at(t: u64) -> VehicleClock {
        let mut c = VehicleClock::default();
        let v = c.judge(t, Position);
        assert_eq!(v, ClockVerdict::Start);
        assert!(c.commit(t, v));
        c
    }

    /// Judges and, when taken, commits: what the world does.
    fn feed(c: &mut VehicleClock, t: u64) -> ClockVerdict {
        feed_kind(c, t, Position)
    }

    fn feed_kind(c: &mut VehicleClock, t: u64, kind: Clocked) -> ClockVerdict {
        let v = c.judge(t, kind);
        if v.accepted() {
            c.commit(t, v);
        }
        v
    }

    #[test]
    fn small_steps_move_it_and_reordered_times_do_not() {
        let mut c = clock_at(10_000);
        assert_eq!(feed(&mut c, 10_100), ClockVerdict::Normal);
        assert_eq!(feed(&mut c, 9_200), ClockVerdict::Normal);
        assert_eq!(c.now(), Some(10_100), "a reordered time moves nothing");
        assert_eq!(
            feed(&mut c, 10_100 + MAX_CLOCK_STEP_MS),
            ClockVerdict::Normal
        );
        assert_eq!(c.now(), Some(12_100));
    }

    #[test]
    fn a_lone_far_future_time_is_refused_and_the_next_genuine_one_drops_it() {
        let mut c = clock_at(10_000);
        assert_eq!(feed(&mut c, 0x7FFF_FFFF), ClockVerdict::Jump);
        assert_eq!(c.now(), Some(10_000));
        assert_eq!(c.candidate(), Some(0x7FFF_FFFF));
        assert_eq!(feed(&mut c, 10_100), ClockVerdict::Normal);
        assert_eq!(c.candidate(), None);
        // A duplicate of the forged datagram is no confirmation either.
        assert_eq!(feed(&mut c, 0x7FFF_FFFF), ClockVerdict::Jump);
        assert_eq!(feed(&mut c, 0x7FFF_FFFF), ClockVerdict::Jump);
        assert_eq!(c.now(), Some(10_100));
    }

    #[test]
    fn the_other_message_of_the_same_instant_confirms_a_jump() {
        let mut c = clock_at(300_000);
        // The first loop after a reboot: ATTITUDE, then GLOBAL_POSITION_INT,
        // with one time_boot_ms.
        assert_eq!(feed_kind(&mut c, 3_000, Attitude), ClockVerdict::Jump);
        assert_eq!(
            feed_kind(&mut c, 3_000, Position),
            ClockVerdict::Rebooted { from_ms: 300_000 }
        );
        assert_eq!(c.now(), Some(3_000));
    }

    #[test]
    fn a_jump_is_believed_on_the_second_message_that_agrees() {
        let mut c = clock_at(300_000);
        // A reboot: the clock restarts near zero.
        assert_eq!(feed(&mut c, 4_000), ClockVerdict::Jump);
        assert_eq!(
            feed(&mut c, 4_250),
            ClockVerdict::Rebooted { from_ms: 300_000 }
        );
        assert_eq!(c.now(), Some(4_250));
        // A 30 s radio outage.
        assert_eq!(feed(&mut c, 34_250), ClockVerdict::Jump);
        assert_eq!(
            feed(&mut c, 34_500),
            ClockVerdict::Resumed { from_ms: 4_250 }
        );
        assert_eq!(c.now(), Some(34_500));
        // Two messages that do not agree with each other confirm nothing.
        assert_eq!(feed(&mut c, 90_000), ClockVerdict::Jump);
        assert_eq!(feed(&mut c, 95_000), ClockVerdict::Jump);
        assert_eq!(feed(&mut c, 1_000), ClockVerdict::Jump);
        assert_eq!(c.now(), Some(34_500));
    }

    #[test]
    fn late_datagrams_are_never_a_reboot_however_many_agree() {
        let mut c = clock_at(611_941);
        // The burst of a real log (uavlogviewer_vtol_sitl.tlog).
        for t in [610_541, 610_781] {
            assert_eq!(feed(&mut c, t), ClockVerdict::Late);
        }
        assert_eq!(feed(&mut c, 611_021), ClockVerdict::Normal);
        assert_eq!(feed(&mut c, 612_042), ClockVerdict::Normal);
        assert_eq!(c.now(), Some(612_042));
    }

    #[test]
    fn one_message_a_little_ahead_cannot_make_the_genuine_clock_a_reboot() {
        let mut c = clock_at(100_000);
        // Forged, within one step: taken.
        assert_eq!(
            feed(&mut c, 100_000 + MAX_CLOCK_STEP_MS),
            ClockVerdict::Normal
        );
        // The genuine clock goes on behind it: late or reordered, never a
        // reboot candidate, and on the clock again once it catches up.
        for k in 1..=30 {
            let v = feed(&mut c, 100_000 + 100 * k);
            assert!(
                matches!(v, ClockVerdict::Late | ClockVerdict::Normal),
                "{k}: {v:?}"
            );
            assert_eq!(c.candidate(), None);
        }
        assert_eq!(c.now(), Some(103_000));
    }
}
