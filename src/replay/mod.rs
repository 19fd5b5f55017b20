//! `intentcas replay`: a recorded `.tlog` as the daemon's link.
//!
//! Two jobs, as `intentcas replay FILE.tlog` and `... --to URL`:
//!
//! - [`analyse`]: runs the daemon's own [`Pipeline`] (world model, mission
//!   client, prediction, MPC, guidance) over the log and reports what the
//!   daemon would have done: each conflict, each engagement, every setpoint
//!   and command it would have sent; beside it, what actually happened: the
//!   own track and, for each traffic track in the log, the closest approach
//!   from the reports themselves, with both aircraft placed at the same
//!   instant ([`tracks`], [`cpa`]). Only the source
//!   and the sink differ from the daemon: messages come from the file, what
//!   the pipeline sends is recorded, and each control step is solved to
//!   completion before the next message is fed, so a replay is
//!   deterministic and runs as fast as the machine allows. [`write_outputs`]
//!   writes the report as JSON, CSV and SVG.
//! - [`play()`]: sends the recorded frames, untouched, onto a MAVLink link at a
//!   multiple of their recorded rate, as MAVProxy and mavlink-router users
//!   replay a flight into a ground station or a running daemon.
//!
//! Clocks: the pipeline runs on the vehicle clock of the messages
//! (`time_boot_ms`), exactly as the daemon does. The tlog timestamps stand
//! in for the daemon's wall clock: the link-loss watch (no autopilot
//! heartbeat or position for [`LINK_LOSS_TIMEOUT`]) runs on them, and every
//! time in the report is in seconds of *log time*, from the first record's
//! timestamp, with the vehicle time beside it where there is one.
//!
//! Who the own aircraft is: the configured autopilot (`link.autopilot_system_id`
//! / `_component_id`) when it sends positions in the log; otherwise (with
//! [`ReplayOptions::detect_autopilot`]) the sender whose heartbeat says it
//! is an autopilot and that sends the most position fixes, and the daemon
//! takes that system id as its own (a companion computer shares it). The
//! report says which ([`OwnChoice`]).
//!
//! Units: seconds and metres in the report; positions in the local NED plane
//! of the world model (around the first own fix), degrees for latitude and
//! longitude; solve times are wall milliseconds on this machine.
//!
//! Limitations:
//! - Open loop: the recorded aircraft flew what it flew; the daemon's
//!   setpoints are recorded, not flown, so after an engagement the replayed
//!   daemon judges a world its own commands did not shape (unless the log was
//!   recorded with this daemon in the loop, as the simulator's are).
//! - The own mission is known only when the log holds a whole download of
//!   it: by a daemon with our ids, or by a ground station (the pipeline
//!   overhears the autopilot's replies). A download that never completed
//!   gives nothing: the conflict test then uses the straight-on nominal path
//!   and guidance does not engage ("no mission to resume").
//! - The daemon's wall-clock keep-alive setpoints are not reproduced.
//! - The whole file is read into memory ([`crate::tlog::TlogReader::open`]).

pub mod cpa;
mod output;
pub mod play;
mod report;
pub mod tracks;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::Instant;

use indicatif::ProgressBar;
use mavlink::Message;
use thiserror::Error;

use crate::config::{Config, ConfigError};
use crate::control::{ControlError, Controller};
use crate::daemon::LINK_LOSS_TIMEOUT;
use crate::daemon::pipeline::{Pipeline, StepRequest, StepResult, controller_for, run_step};
use crate::daemon::watch::{LinkChange, LinkWatch};
use crate::guidance::Phase;
use crate::link::dialect::{MavAutopilot, MavCmd, MavType};
use crate::link::{LinkError, MavHeader, MavMessage};
use crate::plot::PlotError;
use crate::tlog::{TlogEntry, TlogError, TlogReader, TlogStats};
use crate::world::traffic::TrackId;

pub use output::write_outputs;
pub use play::{PlayOptions, PlayReport, Rate, play};
pub use report::{
    ConflictReport, ConflictStep, EngagementReport, FrameCounts, OwnChoice, OwnReport,
    ReplayReport, SenderReport, Setpoint, SetpointKind, SetpointSummary, Timestamps, VehicleClock,
};
pub use tracks::{OwnSample, ReportSource, SourceCounts, TrackReport, TrafficSample};

/// Why a replay could not run or be written.
#[derive(Debug, Error)]
pub enum ReplayError {
    /// The log could not be read.
    #[error(transparent)]
    Tlog(#[from] TlogError),
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The controller could not be built.
    #[error("controller: {0}")]
    Control(#[from] ControlError),
    /// Nothing in the file is a MAVLink frame.
    #[error("no MAVLink frame in its {bytes} bytes (is it a .tlog?)")]
    NoFrames {
        /// Size of what was read.
        bytes: u64,
    },
    /// The link of `--to` failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The link of `--to` is not usable for playing.
    #[error("{0}")]
    Play(String),
    /// An output file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// A plot could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// The report could not be serialised.
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// How to replay.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// The daemon's configuration (validated by [`analyse`]).
    pub config: Config,
    /// When the configured autopilot sends no position fix in the log, take
    /// the autopilot that sends the most (see the [module documentation](self)).
    pub detect_autopilot: bool,
}

impl ReplayOptions {
    /// `config`, detecting the autopilot.
    pub fn new(config: Config) -> Self {
        Self {
            config,
            detect_autopilot: true,
        }
    }
}

/// Replays the tlog at `path`: see [`analyse`].
pub fn analyse_file(
    path: impl AsRef<Path>,
    options: &ReplayOptions,
    progress: &ProgressBar,
) -> Result<ReplayReport, ReplayError> {
    let path = path.as_ref();
    let reader = TlogReader::open(path)?;
    let mut report = analyse(reader, options, progress)?;
    report.file = Some(path.display().to_string());
    Ok(report)
}

/// Runs the daemon's pipeline over every message of `reader` and reports
/// what it would have done and what happened. `progress` is advanced to the
/// byte offset read (give it the file's length, or a hidden bar).
pub fn analyse(
    reader: TlogReader,
    options: &ReplayOptions,
    progress: &ProgressBar,
) -> Result<ReplayReport, ReplayError> {
    let started = Instant::now();
    options.config.validate()?;
    let survey = Survey::of(reader.clone());
    if survey.stats.frames_read == 0 {
        return Err(ReplayError::NoFrames {
            bytes: reader.byte_len(),
        });
    }
    let (config, chosen) = own_config(options, &survey);
    let mut replay = Replay::new(&config)?;
    let mut reader = reader;
    for (n, entry) in reader.by_ref().enumerate() {
        replay.feed(&entry);
        if n % 4096 == 4095 {
            progress.set_position(entry.frame.end as u64);
        }
    }
    progress.set_position(progress.length().unwrap_or(0));
    let stats = *reader.stats();
    Ok(replay.finish(stats, survey, chosen, &config, started))
}

/// A first pass: who sends what.
struct Survey {
    senders: BTreeMap<(u32, u8), SenderReport>,
    stats: TlogStats,
}

impl Survey {
    fn of(reader: TlogReader) -> Self {
        let mut reader = reader;
        let mut senders: BTreeMap<(u32, u8), SenderReport> = BTreeMap::new();
        for e in reader.by_ref() {
            let s = senders
                .entry((e.header.system_id, e.header.component_id))
                .or_default();
            s.frames += 1;
            match &e.message {
                MavMessage::HEARTBEAT(h) => {
                    s.heartbeat = Some((h.autopilot, h.mavtype));
                    s.autopilot = Some(format!("{:?}", h.autopilot));
                    s.vehicle_type = Some(format!("{:?}", h.mavtype));
                }
                MavMessage::GLOBAL_POSITION_INT(p) => {
                    s.positions += 1;
                    if tracks::position(p.lat, p.lon).is_some() {
                        s.fixes += 1;
                    }
                }
                _ => {}
            }
        }
        Self {
            senders,
            stats: *reader.stats(),
        }
    }
}

/// The configuration with the own autopilot the log calls for.
fn own_config(options: &ReplayOptions, survey: &Survey) -> (Config, OwnChoice) {
    let mut config = options.config.clone();
    let link = &config.link;
    let configured = (
        u32::from(link.autopilot_system_id),
        link.autopilot_component_id,
    );
    let fixes = |id| survey.senders.get(&id).map_or(0, |s| s.fixes);
    if fixes(configured) > 0 {
        return (config, OwnChoice::Configured);
    }
    let autopilot = |s: &SenderReport| {
        s.heartbeat.is_some_and(|(a, t)| {
            a != MavAutopilot::MAV_AUTOPILOT_INVALID
                && !matches!(
                    t,
                    MavType::MAV_TYPE_GCS | MavType::MAV_TYPE_ONBOARD_CONTROLLER
                )
        })
    };
    let detected = survey
        .senders
        .iter()
        .filter(|(_, s)| s.fixes > 0 && autopilot(s))
        .filter_map(|(&(sys, comp), s)| u8::try_from(sys).ok().map(|sys| (sys, comp, s.fixes)))
        .max_by_key(|&(sys, comp, n)| (n, std::cmp::Reverse((sys, comp))));
    match detected {
        Some((sys, comp, _)) if options.detect_autopilot => {
            tracing::warn!(
                "replay: the configured autopilot {}/{} sends no position in the log; replaying {sys}/{comp} as the own aircraft",
                configured.0,
                configured.1
            );
            config.link.autopilot_system_id = sys;
            config.link.autopilot_component_id = comp;
            // A companion computer speaks as its autopilot's system.
            config.link.system_id = sys;
            (config, OwnChoice::Detected)
        }
        _ => (config, OwnChoice::NotFound),
    }
}

/// The replay in progress: the pipeline, its controller and the records.
struct Replay {
    pipeline: Pipeline,
    controller: Controller,
    collector: tracks::Collector,
    identity: (u32, u8),
    first_us: Option<u64>,
    last_us: u64,
    timestamps: Timestamps,
    now_s: f64,
    messages: BTreeMap<&'static str, u64>,
    recorded_daemon: BTreeMap<&'static str, u64>,
    would_send: BTreeMap<&'static str, u64>,
    setpoints: Vec<Setpoint>,
    conflicts: Vec<ConflictReport>,
    open_conflicts: BTreeMap<TrackId, usize>,
    conflict_steps: Vec<ConflictStep>,
    engagements: Vec<EngagementReport>,
    phase: Phase,
    /// The autopilot watched on log time, as the daemon watches it on its
    /// wall clock.
    watch: LinkWatch,
    vehicle: VehicleClock,
}

/// Log time of `ts` after `first`, s (negative when the clock went back).
fn log_seconds(ts: u64, first: u64) -> f64 {
    (i128::from(ts) - i128::from(first)) as f64 * 1e-6
}

impl Replay {
    fn new(config: &Config) -> Result<Self, ReplayError> {
        let controller = controller_for(config)?;
        let link = &config.link;
        Ok(Self {
            pipeline: Pipeline::new(config),
            controller,
            collector: tracks::Collector::new(
                link.autopilot_system_id,
                link.autopilot_component_id,
                (link.system_id, link.component_id),
            ),
            identity: (u32::from(link.system_id), link.component_id),
            first_us: None,
            last_us: 0,
            timestamps: Timestamps::default(),
            now_s: 0.0,
            messages: BTreeMap::new(),
            recorded_daemon: BTreeMap::new(),
            would_send: BTreeMap::new(),
            setpoints: Vec::new(),
            conflicts: Vec::new(),
            open_conflicts: BTreeMap::new(),
            conflict_steps: Vec::new(),
            engagements: Vec::new(),
            phase: Phase::Monitoring,
            watch: LinkWatch::new(LINK_LOSS_TIMEOUT),
            vehicle: VehicleClock::default(),
        })
    }

    fn feed(&mut self, entry: &TlogEntry) {
        let ts = entry.timestamp_us;
        let first = *self.first_us.get_or_insert(ts);
        if self.timestamps.start_unix_s.is_none() {
            self.timestamps.start_unix_s = Some(ts as f64 * 1e-6);
        } else if ts < self.last_us {
            self.timestamps.backwards += 1;
        } else {
            let gap = (ts - self.last_us) as f64 * 1e-6;
            if gap > LINK_LOSS_TIMEOUT.as_secs_f64() {
                self.timestamps.gaps += 1;
            }
            self.timestamps.longest_gap_s = self.timestamps.longest_gap_s.max(gap);
        }
        self.last_us = ts;
        self.now_s = log_seconds(ts, first);
        let name = entry.message.message_name();
        *self.messages.entry(name).or_insert(0) += 1;
        let header = &entry.header;
        if (header.system_id, header.component_id) == self.identity {
            *self.recorded_daemon.entry(name).or_insert(0) += 1;
        }
        self.collector.observe(self.now_s, header, &entry.message);
        self.watch_before();
        self.on_message(header, &entry.message);
    }

    fn watch_before(&mut self) {
        if let Some(LinkChange::Lost { heartbeat_heard }) = self.watch.update(self.now_s) {
            let what = if heartbeat_heard {
                "no position (heartbeats still came)"
            } else {
                "nothing"
            };
            tracing::info!(
                "replay: {what} from the autopilot for {} s at {:.1} s of the log: the daemon would count the link as lost",
                LINK_LOSS_TIMEOUT.as_secs(),
                self.now_s
            );
            self.pipeline.on_link_lost();
        }
    }

    fn on_message(&mut self, header: &MavHeader, message: &MavMessage) {
        let incoming = self.pipeline.on_message(header, message);
        self.watch.heard(
            self.now_s,
            incoming.autopilot_heartbeat,
            incoming.own_position,
        );
        if self.watch.update(self.now_s) == Some(LinkChange::Restored) {
            self.pipeline.on_link_restored();
        }
        if let Some(t) = self.pipeline.world().vehicle_time_ms() {
            let t = t as f64 / 1000.0;
            self.vehicle.first_s.get_or_insert(t);
            self.vehicle.last_s = Some(t);
        }
        if incoming.clock_reset {
            self.vehicle.resets += 1;
            self.controller.reset();
        }
        self.sink(&incoming.send);
        if let Some(request) = incoming.step {
            let result = run_step(
                &mut self.controller,
                &request,
                self.pipeline.guidance().settings(),
            );
            self.record_step(&request, &result);
            let sent = self.pipeline.on_step_result(&request, &result);
            self.sink(&sent);
        }
        self.record_engagements();
    }

    /// What the pipeline sends goes here instead of onto a link.
    fn sink(&mut self, messages: &[MavMessage]) {
        let vehicle_ms = self.pipeline.world().vehicle_time_ms().unwrap_or(0);
        for m in messages {
            *self.would_send.entry(m.message_name()).or_insert(0) += 1;
            match m {
                MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                    let (vx, vy) = (f64::from(d.vx), f64::from(d.vy));
                    self.setpoints.push(Setpoint {
                        time_s: self.now_s,
                        vehicle_time_ms: u64::from(d.time_boot_ms),
                        kind: SetpointKind::Velocity,
                        vx_mps: Some(vx),
                        vy_mps: Some(vy),
                        yaw_rate_radps: Some(f64::from(d.yaw_rate)),
                        speed_mps: Some(vx.hypot(vy)),
                        course_deg: Some(crate::model::wrap_heading(vy.atan2(vx)).to_degrees()),
                    });
                }
                MavMessage::COMMAND_INT(d) if d.command == MavCmd::MAV_CMD_GUIDED_CHANGE_SPEED => {
                    self.setpoints.push(Setpoint {
                        time_s: self.now_s,
                        vehicle_time_ms: vehicle_ms,
                        kind: SetpointKind::SpeedHeading,
                        vx_mps: None,
                        vy_mps: None,
                        yaw_rate_radps: None,
                        speed_mps: Some(f64::from(d.param2)),
                        course_deg: None,
                    });
                }
                MavMessage::COMMAND_INT(d)
                    if d.command == MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING =>
                {
                    // The heading goes with the speed sent just before it.
                    match self.setpoints.last_mut() {
                        Some(s)
                            if s.kind == SetpointKind::SpeedHeading && s.course_deg.is_none() =>
                        {
                            s.course_deg = Some(f64::from(d.param2));
                        }
                        _ => self.setpoints.push(Setpoint {
                            time_s: self.now_s,
                            vehicle_time_ms: vehicle_ms,
                            kind: SetpointKind::SpeedHeading,
                            vx_mps: None,
                            vy_mps: None,
                            yaw_rate_radps: None,
                            speed_mps: None,
                            course_deg: Some(f64::from(d.param2)),
                        }),
                    }
                }
                _ => {}
            }
        }
    }

    fn record_step(&mut self, request: &StepRequest, result: &StepResult) {
        let vehicle_time_s = request.t_ms as f64 / 1000.0;
        let mut seen = BTreeSet::new();
        for threat in result.assessment.conflicts() {
            let Some(info) = request.snapshot.threats.get(threat.index) else {
                continue;
            };
            seen.insert(info.track);
            let predicted = threat.min_distance_m;
            let open = self
                .open_conflicts
                .get(&info.track)
                .and_then(|&i| self.conflicts.get_mut(i).map(|c| (i, c)));
            let index = match open {
                Some((i, c)) => {
                    c.end_s = self.now_s;
                    c.steps += 1;
                    if predicted < c.predicted_min_separation_m {
                        c.predicted_min_separation_m = predicted;
                        c.predicted_time_of_min_s = self.now_s + threat.time_s;
                    }
                    i
                }
                None => {
                    self.conflicts.push(ConflictReport {
                        icao: info.icao,
                        icao_hex: info.icao.map(|i| format!("{i:06X}")),
                        system_id: info.system_id,
                        track: info.track.0,
                        time_s: self.now_s,
                        end_s: self.now_s,
                        vehicle_time_s,
                        steps: 1,
                        predicted_min_separation_m: predicted,
                        predicted_time_of_min_s: self.now_s + threat.time_s,
                        distance_at_start_m: info.distance_m,
                    });
                    let i = self.conflicts.len() - 1;
                    self.open_conflicts.insert(info.track, i);
                    i
                }
            };
            self.conflict_steps.push(ConflictStep {
                conflict: index,
                time_s: self.now_s,
                vehicle_time_s,
                distance_m: info.distance_m,
                predicted_min_separation_m: predicted,
                predicted_in_s: threat.time_s,
            });
        }
        self.open_conflicts.retain(|track, _| seen.contains(track));
    }

    /// Engagements are the pipeline's own record (so they mean what the
    /// daemon's report means), stamped here with log time; its record only
    /// changes when guidance changes phase, so that is when it is read.
    fn record_engagements(&mut self) {
        let phase = self.pipeline.guidance().phase();
        if phase == self.phase {
            return;
        }
        self.phase = phase;
        let recorded = self.pipeline.engagements();
        for (i, e) in recorded.iter().enumerate() {
            match self.engagements.get_mut(i) {
                Some(ours) => {
                    if ours.end_s.is_none() && e.end_s.is_some() {
                        ours.end_s = Some(self.now_s);
                        ours.vehicle_end_s = e.end_s;
                    }
                }
                None => self.engagements.push(EngagementReport {
                    start_s: self.now_s,
                    end_s: e.end_s.map(|_| self.now_s),
                    vehicle_start_s: e.start_s,
                    vehicle_end_s: e.end_s,
                }),
            }
        }
    }

    fn finish(
        self,
        stats: TlogStats,
        survey: Survey,
        chosen: OwnChoice,
        config: &Config,
        started: Instant,
    ) -> ReplayReport {
        let daemon = self.pipeline.report();
        let world = self.pipeline.world();
        let origin = world.origin().copied();
        let traffic = self.collector.has_traffic();
        let collected = self.collector.finish(origin);
        let link = &config.link;
        let own_id = (
            u32::from(link.autopilot_system_id),
            link.autopilot_component_id,
        );
        let sender = survey.senders.get(&own_id);
        let heartbeat = sender.and_then(|s| s.heartbeat);
        let own_track = collected.own;
        let distance_flown_m = own_track
            .windows(2)
            .map(|w| (w[1].x_m - w[0].x_m).hypot(w[1].y_m - w[0].y_m))
            .fold(0.0, |a, d| a + d);
        let own = OwnReport {
            system_id: link.autopilot_system_id,
            component_id: link.autopilot_component_id,
            chosen,
            autopilot: sender.and_then(|s| s.autopilot.clone()),
            vehicle_type: sender.and_then(|s| s.vehicle_type.clone()),
            flavour_detected: heartbeat.and_then(|(a, t)| crate::world::detect_flavour(a, t)),
            flavour_used: world.flavour(),
            positions: sender.map_or(0, |s| s.positions),
            fixes: own_track.len(),
            first_fix: own_track.first().map(|o| [o.lat_deg, o.lon_deg, o.alt_m]),
            distance_flown_m,
            max_speed_mps: own_track.iter().map(|o| o.speed_mps).fold(0.0, f64::max),
            mission_items: daemon.missions.own_items,
        };
        let first = self.first_us.unwrap_or(0);
        let mut timestamps = self.timestamps;
        timestamps.end_unix_s = self.first_us.map(|_| self.last_us as f64 * 1e-6);
        let setpoints = SetpointSummary {
            count: self.setpoints.len(),
            first_s: self.setpoints.first().map(|s| s.time_s),
            last_s: self.setpoints.last().map(|s| s.time_s),
        };
        let names = |m: BTreeMap<&'static str, u64>| -> BTreeMap<String, u64> {
            m.into_iter().map(|(k, v)| (k.to_owned(), v)).collect()
        };
        let senders = survey
            .senders
            .into_iter()
            .map(|((s, c), r)| (format!("{s}/{c}"), r))
            .collect();
        let mut report = ReplayReport {
            file: None,
            duration_s: log_seconds(self.last_us, first),
            timestamps,
            vehicle_time: self.vehicle,
            frames: stats.into(),
            messages: names(self.messages),
            senders,
            own,
            traffic,
            verdict: String::new(),
            rho_m: config.controller.rho_m,
            conflict_threshold_m: self.pipeline.guidance().settings().conflict_threshold_m(),
            tracks: collected.tracks,
            refused_reports: collected.refused_reports,
            conflicts: self.conflicts,
            engagements: self.engagements,
            setpoints,
            would_send: names(self.would_send),
            recorded_daemon: names(self.recorded_daemon),
            control_steps: daemon.control_steps,
            solves: daemon.solves,
            solve_ms: daemon.solve_ms,
            link_losses: self.watch.losses(),
            position_losses: self.watch.position_losses(),
            replay_wall_s: started.elapsed().as_secs_f64(),
            notes: Vec::new(),
            daemon,
            own_track,
            setpoint_list: self.setpoints,
            conflict_steps: self.conflict_steps,
            origin: collected.origin,
        };
        report.verdict = report::verdict(&report);
        report.notes = report::notes(&report, collected.ignored_positions, config);
        report
    }
}
