//! `replay --to URL`: a recorded flight played onto a MAVLink link.
//!
//! Every frame the reader yields is sent as recorded (sender ids, sequence
//! numbers, version and signature untouched, [`Link::send_frame_bytes`]), at
//! [`Rate`] times the pace of the tlog timestamps, so a ground station or a
//! running daemon (`intentcas run --connect udpin:...`) sees the flight as it
//! was, the way `mavlogdump`/MAVProxy and mavlink-router users replay.
//!
//! Before the first frame the link must have somewhere to send: `udpout:`
//! and `udpbcast:` at once; `udpin:` once a peer has sent us a frame (a
//! ground station's heartbeat); `tcpin:` once a client connected; `tcpout:`
//! and `serial:` once connected. [`PlayOptions::connect_timeout`] bounds the
//! wait. Whatever comes back on the link is read and counted (a daemon's
//! setpoints, a ground station's heartbeats) so that it never backs up.
//!
//! Timing: frame `i` goes out at `start + (t_i - t_0) / K` of wall time. A
//! timestamp earlier than the one before it, or a gap longer than
//! [`PlayOptions::max_gap`] of log time (a ground station's clock being set),
//! restarts the pacing at that frame rather than stalling or bursting.
//!
//! Limitations: frames the reader skips (bad checksum, unknown id, and
//! undecodable ones with a valid checksum) are not sent; a `file:` URL sends
//! nothing and is refused.

use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use indicatif::ProgressBar;
use serde::Serialize;
use tokio::time::Instant;

use crate::link::{Link, LinkOptions};
use crate::tlog::TlogReader;

use super::{FrameCounts, ReplayError};

/// Default wait for the link to have a peer, wall time.
pub const DEFAULT_CONNECT_TIMEOUT: Duration = Duration::from_secs(30);
/// Default longest gap of log time played as a gap.
pub const DEFAULT_MAX_GAP: Duration = Duration::from_secs(60);

/// How fast to play.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    /// As fast as the link takes the frames.
    Max,
    /// `K` times the recorded rate (`K > 0`).
    Times(f64),
}

impl FromStr for Rate {
    type Err = String;

    /// `max` or `0`: as fast as possible; a positive number `K`: K times the
    /// recorded rate.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(crate::frontend::parse_speedup(s)?.map_or(Rate::Max, Rate::Times))
    }
}

impl Serialize for Rate {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Rate::Max => s.serialize_str("max"),
            Rate::Times(k) => s.serialize_f64(*k),
        }
    }
}

/// How to play.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    /// Pace.
    pub rate: Rate,
    /// Longest wait for the link to have somewhere to send.
    pub connect_timeout: Duration,
    /// Longer gaps of log time are not waited out.
    pub max_gap: Duration,
    /// Link options (ids are irrelevant: recorded frames keep theirs).
    pub link: LinkOptions,
}

impl Default for PlayOptions {
    fn default() -> Self {
        Self {
            rate: Rate::Times(1.0),
            connect_timeout: DEFAULT_CONNECT_TIMEOUT,
            max_gap: DEFAULT_MAX_GAP,
            link: LinkOptions::default(),
        }
    }
}

/// What a play did.
#[derive(Debug, Clone, Serialize)]
pub struct PlayReport {
    /// The link.
    pub url: String,
    /// The pace.
    pub rate: Rate,
    /// Frames sent.
    pub frames_sent: u64,
    /// Frames the link refused to send.
    pub send_errors: u64,
    /// The first send error, if any.
    pub first_error: Option<String>,
    /// Frames received on the link meanwhile.
    pub frames_received: u64,
    /// Log time covered, s.
    pub log_duration_s: f64,
    /// Wall time from the first frame to the last, s.
    pub wall_s: f64,
    /// Waiting for the link before the first frame, s.
    pub waited_s: f64,
    /// Times the pacing restarted (timestamps back, or a gap over `max_gap`).
    pub pacing_restarts: u64,
    /// What the reader read and skipped.
    pub frames: FrameCounts,
}

impl PlayReport {
    /// One line for people.
    pub fn summary(&self) -> String {
        let rate = match self.rate {
            Rate::Max => "as fast as possible".to_owned(),
            Rate::Times(k) => format!("at {k}x"),
        };
        let mut s = format!(
            "played {} frames ({:.1} s of log) onto {} {rate} in {:.2} s",
            self.frames_sent, self.log_duration_s, self.url, self.wall_s
        );
        if self.send_errors > 0 {
            s.push_str(&format!(
                "; {} not sent ({})",
                self.send_errors,
                self.first_error.as_deref().unwrap_or("?")
            ));
        }
        if self.frames_received > 0 {
            s.push_str(&format!("; {} frames came back", self.frames_received));
        }
        s
    }
}

/// Plays every frame of `reader` onto `url`: see the [module documentation](self).
pub async fn play(
    reader: TlogReader,
    url: &str,
    options: &PlayOptions,
    progress: &ProgressBar,
) -> Result<PlayReport, ReplayError> {
    if url.starts_with("file:") {
        return Err(ReplayError::Play(format!(
            "{url}: a file link sends nothing; give udpout:, udpin:, tcpin:, tcpout: or serial:"
        )));
    }
    let link = Arc::new(Link::open(url, options.link.clone()).await?);
    // The link counts what it receives (`frames_in`); the drain only keeps
    // it from backing up.
    let drain = {
        let link = Arc::clone(&link);
        tokio::spawn(async move {
            loop {
                match link.recv_frame().await {
                    Ok(_) => {}
                    Err(e) if e.is_transient() => {}
                    // Closed: reconnection is in the next recv; do not spin.
                    Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
                }
            }
        })
    };
    let result = play_on(&link, reader, options, progress).await;
    drain.abort();
    result
}

/// Waits until a frame sent on `link` goes somewhere.
async fn ready(link: &Link, timeout: Duration) -> Result<(), ReplayError> {
    let deadline = Instant::now() + timeout;
    let udpin = link.url().starts_with("udpin:");
    loop {
        let ok = if udpin {
            link.peer().is_some()
        } else {
            link.is_connected()
        };
        if ok {
            return Ok(());
        }
        if Instant::now() >= deadline {
            let what = if udpin {
                "no peer sent a frame to it"
            } else {
                "it did not connect"
            };
            return Err(ReplayError::Play(format!(
                "{}: {what} within {} s",
                link.url(),
                timeout.as_secs()
            )));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn play_on(
    link: &Link,
    mut reader: TlogReader,
    options: &PlayOptions,
    progress: &ProgressBar,
) -> Result<PlayReport, ReplayError> {
    let waiting = Instant::now();
    if link.url().starts_with("udpin:") || link.url().starts_with("tcpin:") {
        tracing::info!("replay: waiting for a peer on {}", link.url());
    }
    ready(link, options.connect_timeout).await?;
    let waited_s = waiting.elapsed().as_secs_f64();
    let started = Instant::now();
    let mut anchor: Option<(u64, Instant)> = None;
    let mut previous: Option<u64> = None;
    let (mut first_ts, mut last_ts) = (None, 0u64);
    let mut report = PlayReport {
        url: link.url().to_owned(),
        rate: options.rate,
        frames_sent: 0,
        send_errors: 0,
        first_error: None,
        frames_received: 0,
        log_duration_s: 0.0,
        wall_s: 0.0,
        waited_s,
        pacing_restarts: 0,
        frames: FrameCounts::default(),
    };
    let max_gap_us = u64::try_from(options.max_gap.as_micros()).unwrap_or(u64::MAX);
    while let Some(entry) = reader.next() {
        let ts = entry.timestamp_us;
        first_ts.get_or_insert(ts);
        last_ts = ts;
        if let Rate::Times(k) = options.rate {
            let restart = previous.is_some_and(|p| ts < p || ts - p > max_gap_us);
            // A deadline beyond what a clock can hold (a tiny rate on a
            // long log) restarts the pacing instead of overflowing.
            let deadline = anchor.filter(|_| !restart).and_then(|(t0, at)| {
                Duration::try_from_secs_f64((ts - t0) as f64 * 1e-6 / k)
                    .ok()
                    .and_then(|ahead| at.checked_add(ahead))
            });
            match deadline {
                Some(deadline) => tokio::time::sleep_until(deadline).await,
                None => {
                    if restart {
                        report.pacing_restarts += 1;
                        tracing::warn!(
                            "replay: the log's timestamps jump at frame {}; pacing starts over there",
                            report.frames_sent + report.send_errors
                        );
                    }
                    anchor = Some((ts, Instant::now()));
                }
            }
        }
        previous = Some(ts);
        match link.send_frame_bytes(reader.frame_bytes(&entry)).await {
            Ok(()) => report.frames_sent += 1,
            Err(e) => {
                report.send_errors += 1;
                if report.first_error.is_none() {
                    tracing::warn!("replay: a frame was not sent: {e}");
                    report.first_error = Some(e.to_string());
                }
            }
        }
        if (report.frames_sent + report.send_errors) % 256 == 0 {
            progress.set_position(entry.frame.end as u64);
        }
    }
    report.wall_s = started.elapsed().as_secs_f64();
    report.log_duration_s = first_ts.map_or(0.0, |f| super::log_seconds(last_ts, f));
    report.frames = (*reader.stats()).into();
    // What a peer sent back just before the end is worth counting.
    tokio::time::sleep(Duration::from_millis(50)).await;
    report.frames_received = link.stats().frames_in;
    Ok(report)
}
