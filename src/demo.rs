//! `intentcas demo`: the simulator and the daemon together on loopback UDP,
//! exactly as they would fly, one encounter from start to end.
//!
//! The daemon binds `udpin:127.0.0.1:0` (a free port), the simulator sends to
//! it with `udpout:`, both speak real MAVLink 2 through [`crate::link`], and the
//! simulator holds its clock until it has heard the daemon, then runs
//! lockstepped at the chosen speed-up (so the result does not depend on the
//! speed-up). At the end the demo prints a summary and writes `report.json`,
//! SVG plots and the simulator's `.tlog` into the output directory.
//!
//! Units: SI; times in seconds of simulated (vehicle) time.

use crate::config::{Autopilot, Config};
use crate::daemon::DaemonReport;
use crate::encounter::Encounter;
use crate::model::State;
use crate::plot::{Colour, Figure, HLine, Series, Style};
use crate::sim::Percentiles;
use crate::sitl::SitlReport;
use crate::sitl::flight::{FlightOptions, Transport, fly};
use serde::Serialize;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Errors of the demo.
#[derive(Debug, Error)]
pub enum DemoError {
    /// The daemon failed.
    #[error("daemon: {0}")]
    Daemon(#[from] crate::daemon::DaemonError),
    /// The simulator failed.
    #[error("simulator: {0}")]
    Sitl(#[from] crate::sitl::SitlError),
    /// The link could not be opened.
    #[error("link: {0}")]
    Link(#[from] crate::link::LinkError),
    /// The encounter's settings are invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// Output could not be written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
    /// The daemon task died.
    #[error("daemon task: {0}")]
    Join(String),
    /// The flight could not be flown.
    #[error(transparent)]
    Flight(#[from] crate::sitl::flight::FlightError),
}

/// What to run.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The encounter.
    pub encounter: Encounter,
    /// Which autopilot the simulator plays.
    pub autopilot: Autopilot,
    /// Speed-up of the simulator (`None`: as fast as lockstep allows).
    pub speedup: Option<f64>,
    /// Seed of the traffic's disturbance.
    pub seed: u64,
    /// Where to write the report, plots and tlog.
    pub out: PathBuf,
    /// Base configuration of the daemon (its link section is replaced).
    pub config: Config,
}

/// `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    /// Encounter name.
    pub scenario: String,
    /// Autopilot the simulator played.
    pub autopilot: Autopilot,
    /// Speed-up used.
    pub speedup: Option<f64>,
    /// Seed.
    pub seed: u64,
    /// Smallest distance to any intruder, m.
    pub min_separation_m: Option<f64>,
    /// When, s.
    pub time_of_min_s: Option<f64>,
    /// Minimum allowed separation, m.
    pub rho_m: f64,
    /// Separation kept.
    pub separation_kept: bool,
    /// The own mission completed.
    pub mission_completed: bool,
    /// When, s.
    pub time_to_complete_s: Option<f64>,
    /// Simulated seconds under guided control.
    pub guided_s: f64,
    /// Intervals under guided control (the simulator's view), s.
    pub engagements: Vec<crate::sitl::Engagement>,
    /// MPC solve times, ms.
    pub solve_ms: Percentiles,
    /// From a position report arriving to the setpoint of its solve going
    /// out, ms.
    pub setpoint_latency_ms: Percentiles,
    /// Control steps the daemon ran.
    pub control_steps: u64,
    /// Setpoints the simulator received.
    pub setpoints_received: u64,
    /// COLLISION reports the simulator received.
    pub collision_reports: u64,
    /// Times the simulator waited past its grace for the daemon.
    pub lockstep_misses: u64,
    /// Commands the daemon must never send that reached the simulator.
    pub refused_commands: u64,
    /// Per intruder.
    pub per_intruder: Vec<crate::sitl::IntruderReport>,
    /// The simulator's tlog.
    pub tlog: Option<PathBuf>,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// The daemon's own report.
    pub daemon: DaemonReport,
}

impl DemoReport {
    /// The summary table printed at the end.
    pub fn table(&self) -> String {
        let f = |x: Option<f64>| x.map_or("-".to_owned(), |v| format!("{v:.1}"));
        let mut s = String::new();
        s.push_str(&format!(
            "intentcas demo: {} with {} (seed {}, speed-up {})\n",
            self.scenario,
            self.autopilot,
            self.seed,
            self.speedup.map_or("max".to_owned(), |k| format!("{k}x"))
        ));
        let rows = [
            (
                "min separation",
                format!(
                    "{} m at {} s (rho {:.0} m: {})",
                    f(self.min_separation_m),
                    f(self.time_of_min_s),
                    self.rho_m,
                    if self.separation_kept { "kept" } else { "LOST" }
                ),
            ),
            (
                "mission completed",
                match self.time_to_complete_s {
                    Some(t) if self.mission_completed => format!("yes, at {t:.0} s"),
                    _ => "no".to_owned(),
                },
            ),
            (
                "under guided control",
                format!(
                    "{:.0} s in {} engagement(s){}",
                    self.guided_s,
                    self.engagements.len(),
                    self.engagements
                        .iter()
                        .map(|e| format!(" [{:.0}-{:.0} s]", e.start_s, e.end_s))
                        .collect::<String>()
                ),
            ),
            (
                "solve time",
                format!(
                    "p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms over {} steps",
                    self.solve_ms.p50, self.solve_ms.p99, self.solve_ms.max, self.control_steps
                ),
            ),
            (
                "position -> setpoint",
                format!(
                    "p50 {:.2} ms, p99 {:.2} ms",
                    self.setpoint_latency_ms.p50, self.setpoint_latency_ms.p99
                ),
            ),
            (
                "link",
                format!(
                    "{} setpoints, {} COLLISION reports, {} lockstep misses",
                    self.setpoints_received, self.collision_reports, self.lockstep_misses
                ),
            ),
        ];
        for (k, v) in rows {
            s.push_str(&format!("  {k:<22} {v}\n"));
        }
        s.push_str(&format!("  {:<22} {}\n", "written", self.out_dir_hint()));
        s
    }

    fn out_dir_hint(&self) -> String {
        self.files
            .first()
            .and_then(|p| p.parent())
            .map_or("-".to_owned(), |d| d.display().to_string())
    }
}

fn io_err(p: &Path, e: impl std::fmt::Display) -> DemoError {
    DemoError::Io {
        path: p.display().to_string(),
        message: e.to_string(),
    }
}

/// Run the simulator and the daemon on loopback until the encounter ends
/// (or Ctrl-C): [`crate::sitl::flight::fly`] over real UDP.
pub async fn run(opts: DemoOptions) -> Result<DemoReport, DemoError> {
    std::fs::create_dir_all(&opts.out).map_err(|e| io_err(&opts.out, e))?;
    let tlog = opts.out.join("demo.tlog");
    let mut flight = FlightOptions::new(opts.encounter.clone());
    flight.transport = Transport::Loopback;
    flight.config = opts.config.clone();
    flight.sitl.autopilot = opts.autopilot;
    flight.sitl.speedup = opts.speedup;
    flight.sitl.seed = opts.seed;
    flight.sitl.tlog = Some(tlog.clone());
    let interrupted = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let flown = fly(flight, interrupted).await?;
    let (sitl_report, daemon_report) = (flown.sitl, flown.daemon);
    let mut report = combine(&opts, &sitl_report, daemon_report);
    report.files = write_outputs(&opts.out, &opts.encounter, &sitl_report, &report)?;
    let p = opts.out.join("report.json");
    let json = serde_json::to_string_pretty(&report).map_err(|e| io_err(&p, e))?;
    std::fs::write(&p, json).map_err(|e| io_err(&p, e))?;
    report.files.insert(0, p);
    report.files.push(tlog);
    Ok(report)
}

fn combine(opts: &DemoOptions, s: &SitlReport, d: DaemonReport) -> DemoReport {
    DemoReport {
        scenario: s.scenario.clone(),
        autopilot: s.autopilot,
        speedup: s.speedup,
        seed: s.seed,
        min_separation_m: s.min_separation_m,
        time_of_min_s: s.time_of_min_s,
        rho_m: s.rho_m,
        separation_kept: s.min_separation_m.is_none_or(|m| m >= s.rho_m),
        mission_completed: s.mission_completed,
        time_to_complete_s: s.time_to_complete_s,
        guided_s: s.guided_s,
        engagements: s.engagements.clone(),
        solve_ms: d.solve_ms,
        setpoint_latency_ms: d.setpoint_latency_ms,
        control_steps: d.control_steps,
        setpoints_received: s.setpoints_received,
        collision_reports: s.collision_reports,
        lockstep_misses: s.lockstep_misses,
        refused_commands: s.refused_commands,
        per_intruder: s.per_intruder.clone(),
        tlog: s.tlog.clone().or_else(|| Some(opts.out.join("demo.tlog"))),
        files: Vec::new(),
        daemon: d,
    }
}

fn write_outputs(
    dir: &Path,
    enc: &Encounter,
    s: &SitlReport,
    r: &DemoReport,
) -> Result<Vec<PathBuf>, DemoError> {
    let own: Vec<State> = s.trajectory.iter().map(|x| x.own).collect();
    let n = enc.intruders.len();
    let intruders: Vec<Vec<State>> = (0..n)
        .map(|j| {
            s.trajectory
                .iter()
                .filter_map(|x| x.intruders.get(j).copied())
                .collect()
        })
        .collect();
    let guided: Vec<(f64, f64)> = s
        .trajectory
        .iter()
        .filter(|x| x.mode == crate::sitl::FlightMode::Guided)
        .map(|x| (x.own.x, x.own.y))
        .collect();
    let mut map = crate::report::trajectory_figure(
        &format!("{} through simulator + daemon", enc.name),
        enc,
        &[],
        &[(
            "own (simulator)".to_owned(),
            own.clone(),
            Style::line(Colour::Blue),
        )],
        &intruders,
    );
    map.series.push(Series::north_east(
        Some("under guided control"),
        &guided,
        Style::markers(Colour::Orange),
    ));
    let mut sep = Figure::new(
        "distance to the closest intruder",
        "time [s]",
        "distance [m]",
    );
    sep.series.push(Series::new(
        Some("separation"),
        s.trajectory
            .iter()
            .map(|x| {
                let d = x
                    .intruders
                    .iter()
                    .map(|q| x.own.distance_to(q))
                    .fold(f64::INFINITY, f64::min);
                (x.t_s, d)
            })
            .collect(),
        Style::line(Colour::Blue),
    ));
    sep.hlines.push(HLine {
        y: r.rho_m,
        label: Some(format!("rho = {:.0} m", r.rho_m)),
        style: Style::dashed(Colour::Red),
    });
    let mut inputs = Figure::new(
        "own speed and turn rate",
        "time [s]",
        "v [m/s], 100 u [rad/s]",
    );
    inputs.series.push(Series::new(
        Some("speed"),
        s.trajectory.iter().map(|x| (x.t_s, x.speed)).collect(),
        Style::line(Colour::Blue),
    ));
    inputs.series.push(Series::new(
        Some("turn rate x 100"),
        s.trajectory
            .iter()
            .map(|x| (x.t_s, 100.0 * x.turn_rate))
            .collect(),
        Style::line(Colour::Orange),
    ));
    let mut files = Vec::new();
    for (name, f) in [
        ("trajectories.svg", map),
        ("separation.svg", sep),
        ("inputs.svg", inputs),
    ] {
        let p = dir.join(name);
        f.save_svg(&p).map_err(|e| io_err(&p, e))?;
        files.push(p);
    }
    Ok(files)
}
