//! Command implementations of the `intentcas` binary: argument types, reading
//! inputs, calling the library, writing JSON, CSV and SVG. Errors are
//! `anyhow` with context here, at the binary's edge, and print as one line.

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use intentcas::config::{Config, ControllerConfig, Variant};
use intentcas::dubins::{DubinsPath, turn_rate_schedule};
use intentcas::encounter::Encounter;
use intentcas::frontend::{self, Signal, load_encounter};
use intentcas::model::{Point, State};
use intentcas::report::{self, SimulateOutput};
use intentcas::sim::{self, SimOptions};
use serde_json::json;
use std::path::{Path, PathBuf};

/// `intentcas dubins`.
#[derive(Debug, Args)]
pub struct DubinsArgs {
    /// Start pose `X,Y,HDG_DEG` (north m, east m, heading deg clockwise from north).
    #[arg(long, allow_hyphen_values = true)]
    from: String,
    /// Goal `X,Y,HDG_DEG`, or `X,Y` for the point-target variant (free heading).
    #[arg(long, allow_hyphen_values = true)]
    to: String,
    /// Minimum turn radius, m.
    #[arg(long, allow_hyphen_values = true)]
    radius: String,
    /// Speed, m/s: also print the per-step turn-rate schedule.
    #[arg(long, allow_hyphen_values = true)]
    speed: Option<String>,
    /// Sample time of the schedule, s.
    #[arg(long, default_value = "1.0", allow_hyphen_values = true)]
    sample_time: String,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn parse_number(what: &str, s: &str) -> Result<f64> {
    let v: f64 = s
        .trim()
        .parse()
        .with_context(|| format!("{what}: '{s}' is not a number"))?;
    if !v.is_finite() {
        bail!("{what}: '{s}' is not a finite number");
    }
    Ok(v)
}

/// `X,Y[,HDG_DEG]` with the heading optional when `allow_point`.
fn parse_pose(what: &str, s: &str, allow_point: bool) -> Result<(Point, Option<f64>)> {
    let parts: Vec<&str> = s.split(',').collect();
    let usage = if allow_point {
        "X,Y[,HDG_DEG]"
    } else {
        "X,Y,HDG_DEG"
    };
    if parts.len() != 3 && !(allow_point && parts.len() == 2) {
        bail!("{what}: '{s}' is not {usage}");
    }
    let x = parse_number(&format!("{what} x"), parts[0])?;
    let y = parse_number(&format!("{what} y"), parts[1])?;
    let h = match parts.get(2) {
        Some(h) => Some(parse_number(&format!("{what} heading"), h)?.to_radians()),
        None => None,
    };
    Ok((Point::new(x, y), h))
}

/// `intentcas dubins`.
pub fn dubins(a: &DubinsArgs) -> Result<()> {
    let (p0, h0) = parse_pose("--from", &a.from, false)?;
    let (p1, h1) = parse_pose("--to", &a.to, true)?;
    let radius = parse_number("--radius", &a.radius)?;
    if radius <= 0.0 {
        bail!("--radius must be > 0 (got {radius})");
    }
    let from = State::new(p0.x, p0.y, h0.unwrap_or(0.0));
    let path = match h1 {
        Some(h) => DubinsPath::shortest(from, State::new(p1.x, p1.y, h), radius),
        None => DubinsPath::to_point(from, p1, radius),
    }
    .context("dubins")?;
    let segments: Vec<_> = path
        .segments()
        .iter()
        .map(|s| json!({"kind": s.kind.to_string(), "length_m": s.length}))
        .collect();
    let mut out = json!({
        "word": path.word().name(),
        "length_m": path.length(),
        "segments": segments,
    });
    let mut rates = Vec::new();
    if let Some(speed) = &a.speed {
        let v = parse_number("--speed", speed)?;
        if v <= 0.0 {
            bail!("--speed must be > 0 (got {v})");
        }
        let dt = parse_number("--sample-time", &a.sample_time)?;
        if dt <= 0.0 {
            bail!("--sample-time must be > 0 (got {dt})");
        }
        let steps = (path.length() / (v * dt)).ceil() as usize + 1;
        if steps > 10_000_000 {
            bail!("the schedule would have {steps} steps: use a larger --sample-time");
        }
        turn_rate_schedule(&[path], v, dt, steps, &mut rates).context("schedule")?;
        out["turn_rates_radps"] = json!(rates);
    }
    if a.json {
        println!("{out}");
    } else {
        let end = path.end();
        println!(
            "{} {:.3} m: {}",
            path.word().name(),
            path.length(),
            path.segments()
                .iter()
                .map(|s| format!("{} {:.3} m", s.kind, s.length))
                .collect::<Vec<_>>()
                .join(", ")
        );
        println!(
            "ends at x {:.3} y {:.3} heading {:.3} deg",
            end.x,
            end.y,
            intentcas::model::wrap_heading(end.heading).to_degrees()
        );
        if !rates.is_empty() {
            println!(
                "turn rates (rad/s): {}",
                rates
                    .iter()
                    .map(|r| format!("{r:.4}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
    }
    Ok(())
}

/// `intentcas simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Encounter file, or the name of a built-in one (e.g. `paper-crossing`).
    scenario: String,
    /// Controller: tree, classic, no-intent, perpendicular or none (the
    /// daemon switched off).
    #[arg(long, default_value = "tree")]
    variant: String,
    /// Number of Monte Carlo runs (seeds S, S+1, ...).
    #[arg(long, default_value_t = 1)]
    runs: u64,
    /// First seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Scale on the encounter's disturbance (0 flies the nominal run).
    #[arg(long, default_value_t = 1.0)]
    disturbance_scale: f64,
    /// Daemon configuration whose [controller] the encounter's settings override.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write SVG plots and a CSV of every step into this directory.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Write every MPC problem of the first run as `intentcas solve` JSON
    /// files into this directory (for replaying solves and solver
    /// comparisons). These runs fly the paper's own loop (`src/sim.rs`),
    /// whose controller state the dump needs, not the daemon.
    #[arg(long)]
    dump_problems: Option<PathBuf>,
    /// Autopilot the simulator flies as: copter (ArduCopter), plane
    /// (ArduPlane) or px4.
    #[arg(long, default_value = "copter")]
    autopilot: intentcas::config::Autopilot,
    /// How the traffic flies its route: paper (open loop, the paper's) or
    /// autopilot (path following that corrects drift and wind).
    #[arg(long, default_value = "paper")]
    traffic_model: intentcas::sitl::TrafficModel,
    /// Wind on the own aircraft and the traffic: `SPEED@FROM[+GUST]` (m/s,
    /// degrees it blows from, gust standard deviation m/s).
    #[arg(long, default_value = "calm", value_name = "SPEED@FROM[+GUST]")]
    wind: intentcas::sitl::wind::WindSpec,
    /// When the daemon takes control: on-conflict (the daemon's) or
    /// always-on (the paper's controller, flown every step).
    #[arg(long, default_value = "on-conflict")]
    policy: intentcas::config::Policy,
}

/// The daemon configuration in `path`, or the built-in defaults without one.
fn load_config(path: Option<&Path>) -> Result<Config> {
    match path {
        Some(p) => Config::load(p).map_err(|e| anyhow::anyhow!("{e}")),
        None => Ok(Config::default()),
    }
}

/// `intentcas simulate`.
pub fn simulate(a: &SimulateArgs) -> Result<()> {
    let variant: Variant = a
        .variant
        .parse()
        .map_err(|e| anyhow::anyhow!("--variant: {e}"))?;
    if a.runs == 0 {
        bail!("--runs must be >= 1");
    }
    if !a.disturbance_scale.is_finite() || a.disturbance_scale < 0.0 {
        bail!("--disturbance-scale must be >= 0");
    }
    let encounter = load_encounter(&a.scenario)?;
    let config = load_config(a.config.as_deref())?;
    let base = config.controller.clone();
    let progress = report::progress_bar(a.runs, "simulate");
    let mut runs = Vec::with_capacity(a.runs as usize);
    for i in 0..a.runs {
        let seed = a.seed.wrapping_add(i);
        let r = match &a.dump_problems {
            Some(dir) => {
                let opts = SimOptions {
                    variant,
                    seed,
                    disturbance_scale: a.disturbance_scale,
                    snapshot_times: Vec::new(),
                    ..SimOptions::default()
                };
                if i == 0 {
                    run_dumping(&encounter, &base, &opts, dir)?
                } else {
                    sim::run(&encounter, &base, &opts).context("simulate")?
                }
            }
            None => {
                let spec = intentcas::sitl::flight::RunSpec {
                    variant,
                    seed,
                    autopilot: a.autopilot,
                    traffic_model: a.traffic_model,
                    wind: a.wind,
                    policy: a.policy,
                    disturbance_scale: a.disturbance_scale,
                };
                let flight =
                    intentcas::sitl::flight::fly_in_process(spec.options(&encounter, &config))
                        .map_err(|e| anyhow::anyhow!("simulate: {e}"))?;
                flight.run_result(&encounter)
            }
        };
        runs.push(r);
        progress.inc(1);
    }
    progress.finish_and_clear();
    let output = SimulateOutput::new(&encounter, variant, &runs);
    if let Some(dir) = &a.out {
        report::write_simulation(dir, &encounter, variant, &runs)
            .with_context(|| format!("writing {}", dir.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&output)?);
    } else {
        print!("{}", output.table());
    }
    Ok(())
}

/// One run that writes every MPC problem it solves into `dir`.
fn run_dumping(
    encounter: &Encounter,
    base: &ControllerConfig,
    opts: &SimOptions,
    dir: &Path,
) -> Result<sim::RunResult> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let config = encounter
        .controller_config(base)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let limits = encounter.ownship.limits();
    let mut s = sim::Simulation::new(encounter, base, opts).context("simulate")?;
    loop {
        if let Some(c) = s.controller() {
            let warm = c
                .mpc()
                .previous_plan()
                .map(|p| p.shifted(s.own(), config.sample_time_s));
            let problem = intentcas::problem::ProblemFile::from_situation(
                s.own(),
                s.target(),
                &limits,
                &config,
                opts.variant,
                &s.observations(),
                warm.as_ref(),
            );
            let path = dir.join(format!("problem-t{:05.0}.json", s.time()));
            std::fs::write(&path, serde_json::to_string_pretty(&problem)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if !s.advance() {
            break;
        }
    }
    Ok(s.finish())
}

/// `intentcas solve`.
pub fn solve(problem: &Path, scenarios: bool) -> Result<()> {
    let text = std::fs::read_to_string(problem)
        .with_context(|| format!("reading {}", problem.display()))?;
    let p = intentcas::problem::ProblemFile::from_json(&text)
        .map_err(|e| anyhow::anyhow!("{}: {e}", problem.display()))?;
    let out = p
        .solve(scenarios)
        .map_err(|e| anyhow::anyhow!("{}: {e}", problem.display()))?;
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}

/// `intentcas figures`.
#[derive(Debug, Args)]
pub struct FiguresArgs {
    /// Output directory.
    #[arg(long, default_value = "figures")]
    out: PathBuf,
    /// Monte Carlo runs for figures (e)-(g).
    #[arg(long, default_value_t = 20)]
    runs: u64,
    /// First seed of the Monte Carlo runs.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

/// `intentcas figures`.
pub fn figures(a: &FiguresArgs) -> Result<()> {
    let crossing = load_encounter("paper-crossing")?;
    let intent = load_encounter("intent-matters")?;
    let written = intentcas::figures::paper_figures(&a.out, &crossing, &intent, a.runs, a.seed)
        .with_context(|| format!("writing figures to {}", a.out.display()))?;
    for f in written {
        println!("{}", f.display());
    }
    Ok(())
}

/// `intentcas evaluate`.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvaluateArgs {
    #[command(subcommand)]
    merge: Option<EvaluateCommand>,
    /// A directory of encounter files, or `DIR/PATTERN*.toml`.
    encounters: Option<String>,
    /// Variants to fly, comma-separated.
    #[arg(long, default_value = "tree,classic,no-intent,none,perpendicular")]
    variants: String,
    /// Worker threads (default: one per core).
    #[arg(long, default_value_t = 0)]
    jobs: usize,
    /// Run share K of N (for job arrays): `--shard 2/8`.
    #[arg(long)]
    shard: Option<String>,
    /// Daemon configuration whose [controller] the encounters' settings override.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write evaluation.json, rows.csv and report.md with SVG plots here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Autopilot every variant is flown by: copter (ArduCopter), plane
    /// (ArduPlane) or px4.
    #[arg(long, default_value = "copter")]
    autopilot: intentcas::config::Autopilot,
    /// How the traffic flies: autopilot (path following that corrects
    /// drift and wind) or paper (the paper's open loop).
    #[arg(long, default_value = "autopilot")]
    traffic_model: intentcas::sitl::TrafficModel,
    /// Wind on the own aircraft and the traffic: `SPEED@FROM[+GUST]`.
    #[arg(long, default_value = "calm", value_name = "SPEED@FROM[+GUST]")]
    wind: intentcas::sitl::wind::WindSpec,
}

/// `intentcas evaluate merge`.
#[derive(Debug, clap::Subcommand)]
pub enum EvaluateCommand {
    /// Join shards' evaluation.json files into one report.
    Merge {
        /// The shards' evaluation.json files.
        #[arg(required = true)]
        parts: Vec<PathBuf>,
        /// Write the merged report here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// `intentcas evaluate`.
pub fn evaluate(a: &EvaluateArgs) -> Result<()> {
    use intentcas::evaluate as ev;
    if let Some(EvaluateCommand::Merge { parts, out, json }) = &a.merge {
        let mut all = Vec::with_capacity(parts.len());
        for p in parts {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let e: ev::Evaluation = serde_json::from_str(&text)
                .with_context(|| format!("{} is not an evaluation.json", p.display()))?;
            all.push(e);
        }
        let merged = ev::merge(all)?;
        if let Some(dir) = out {
            ev::write_report(dir, &merged, None, &Config::default())?;
        }
        if *json {
            println!("{}", serde_json::to_string(&merged.summary())?);
        } else {
            print!("{}", merged.table());
        }
        return Ok(());
    }
    let Some(spec) = &a.encounters else {
        bail!("give a directory of encounters (or `evaluate merge FILES...`)");
    };
    let variants: Vec<Variant> = a
        .variants
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<Variant>()
                .map_err(|e| anyhow::anyhow!("--variants: {e}"))
        })
        .collect::<Result<_>>()?;
    if variants.is_empty() {
        bail!("--variants is empty");
    }
    let shard = a.shard.as_deref().map(ev::parse_shard).transpose()?;
    let files = ev::encounter_files(spec)?;
    let config = load_config(a.config.as_deref())?;
    let opts = ev::EvaluateOptions {
        variants,
        jobs: a.jobs,
        shard,
        config: config.clone(),
        autopilot: a.autopilot,
        traffic_model: a.traffic_model,
        wind: a.wind,
    };
    let bar = report::progress_bar(2, "evaluate");
    let e = ev::evaluate(&files, &opts, &bar)?;
    bar.finish_and_clear();
    if let Some(dir) = &a.out {
        let enc_dir = files.first().and_then(|f| f.parent());
        ev::write_report(dir, &e, enc_dir, &config)?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&e.summary())?);
    } else {
        print!("{}", e.table());
    }
    Ok(())
}
/// `intentcas run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Daemon configuration (TOML); the built-in defaults without it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// MAVLink connection string, overriding `link.connect`
    /// (udpin:ADDR:PORT, udpout:ADDR:PORT, tcpout:ADDR:PORT, serial:DEV:BAUD, ...).
    #[arg(long)]
    connect: Option<String>,
    /// At exit, print the daemon's report as one JSON object on stdout.
    #[arg(long)]
    json_status: bool,
}

/// `intentcas run`: the daemon until SIGINT or SIGTERM.
pub fn run(a: &RunArgs) -> Result<()> {
    let mut config = load_config(a.config.as_deref())?;
    if let Some(url) = &a.connect {
        intentcas::config::check_connect(url).map_err(|e| anyhow::anyhow!("--connect: {e}"))?;
        config.link.connect = url.clone();
    }
    config.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    let shutdown = async {
        match frontend::shutdown_signal().await {
            Signal::Interrupt => tracing::info!("SIGINT: shutting down"),
            Signal::Terminate => tracing::info!("SIGTERM: shutting down"),
        }
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let report = runtime
        .block_on(intentcas::daemon::run(config, shutdown))
        .context("daemon")?;
    if a.json_status {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

/// `intentcas encounters ...`.
#[derive(Debug, Subcommand)]
pub enum EncountersCommand {
    /// Write N random encounter files DIR/enc-00001.toml ... (see the README
    /// for the distributions).
    Generate(GenerateArgs),
    /// Convert MIT LL em-pairing .txt and NASA DAIDALUS .daa files to
    /// encounter files DIR/NAME.toml.
    Import(ImportArgs),
}

/// `intentcas encounters generate`.
#[derive(Debug, Args)]
pub struct GenerateArgs {
    /// Number of encounters.
    #[arg(long)]
    count: u64,
    /// Seed: encounter i depends only on (seed, i).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Index of the first encounter (to regenerate part of a set).
    #[arg(long, default_value_t = 1)]
    first: u64,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Distributions file (TOML); keys left out take the defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Intruders per encounter, MIN..MAX (uniform) or N; overrides the file.
    #[arg(long)]
    intruders: Option<String>,
}

/// `intentcas encounters import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The files to convert (.txt em-pairing, .daa DAIDALUS).
    #[arg(required = true)]
    sources: Vec<PathBuf>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

/// `MIN..MAX` or `N`.
fn parse_count_range(what: &str, s: &str) -> Result<[usize; 2]> {
    let number = |t: &str| {
        t.trim()
            .parse::<usize>()
            .with_context(|| format!("{what}: '{s}' is not N or MIN..MAX"))
    };
    match s.split_once("..") {
        Some((a, b)) => Ok([number(a)?, number(b.trim_start_matches('='))?]),
        None => {
            let n = number(s)?;
            Ok([n, n])
        }
    }
}

/// `intentcas encounters ...`.
pub fn encounters(command: &EncountersCommand) -> Result<()> {
    match command {
        EncountersCommand::Generate(a) => {
            use intentcas::generate::{Distributions, write_set};
            let mut d = match &a.config {
                Some(p) => Distributions::load(p).map_err(|e| anyhow::anyhow!("{e}"))?,
                None => Distributions::default(),
            };
            if let Some(range) = &a.intruders {
                d.intruders = parse_count_range("--intruders", range)?;
                d.validate()
                    .map_err(|e| anyhow::anyhow!("--intruders: {e}"))?;
            }
            let written = write_set(&d, a.seed, a.first, a.count, &a.out)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            println!(
                "wrote {} encounters (seed {}, {} to {}) to {}",
                written.len(),
                a.seed,
                intentcas::generate::file_name(a.first),
                intentcas::generate::file_name(a.first + a.count.saturating_sub(1)),
                a.out.display()
            );
        }
        EncountersCommand::Import(a) => {
            let written = intentcas::import::import_to_dir(&a.sources, &a.out)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            for path in written {
                println!("{}", path.display());
            }
        }
    }
    Ok(())
}

/// `intentcas demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Where to write report.json, the plots and the tlog.
    #[arg(long, default_value = "demo-out")]
    out: PathBuf,
    /// Encounter file or built-in name.
    #[arg(long, default_value = "paper-crossing")]
    scenario: String,
    /// Autopilot the simulator plays: ardupilot-copter, ardupilot-plane or px4.
    #[arg(long, default_value = "ardupilot-copter")]
    autopilot: String,
    /// Simulator speed-up over real time, or `max`.
    #[arg(long, default_value = "10")]
    speedup: String,
    /// Seed of the traffic's disturbance.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Daemon configuration (its link section is replaced by the loopback link).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print report.json on stdout instead of the table.
    #[arg(long)]
    json: bool,
}

/// `intentcas demo`.
pub fn demo(a: &DemoArgs) -> Result<()> {
    let autopilot: intentcas::config::Autopilot = a
        .autopilot
        .parse()
        .map_err(|e| anyhow::anyhow!("--autopilot: {e}"))?;
    let speedup = intentcas::frontend::parse_speedup(&a.speedup)
        .map_err(|e| anyhow::anyhow!("--speedup: {e}"))?;
    let encounter = load_encounter(&a.scenario)?;
    let config = load_config(a.config.as_deref())?;
    let opts = intentcas::demo::DemoOptions {
        encounter,
        autopilot,
        speedup,
        seed: a.seed,
        out: a.out.clone(),
        config,
    };
    let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
    let report = rt.block_on(intentcas::demo::run(opts))?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

/// `intentcas replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recorded log (.tlog: MAVProxy, QGroundControl, Mission Planner,
    /// intentcas-sitl).
    file: PathBuf,
    /// Daemon configuration to replay with; the built-in defaults without it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write report.json, CSVs (own, tracks, conflicts, setpoints) and SVG
    /// plots (map, separation) into this directory.
    #[arg(long, conflicts_with = "to")]
    out: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Instead of analysing, play the recorded frames onto this MAVLink link
    /// (udpout:HOST:PORT, udpin:ADDR:PORT, tcpin:ADDR:PORT, tcpout:HOST:PORT,
    /// serial:DEV:BAUD).
    #[arg(long)]
    to: Option<String>,
    /// With --to: K times the recorded rate; 0 or `max` as fast as possible.
    #[arg(long, requires = "to", default_value = "1")]
    rate: String,
}

/// `intentcas replay`.
pub fn replay(a: &ReplayArgs) -> Result<()> {
    use intentcas::replay;
    let file = &a.file;
    let size = std::fs::metadata(file)
        .with_context(|| format!("{}", file.display()))?
        .len();
    if let Some(url) = &a.to {
        let rate: replay::Rate = a.rate.parse().map_err(|e| anyhow::anyhow!("--rate: {e}"))?;
        intentcas::config::check_connect(url).map_err(|e| anyhow::anyhow!("--to: {e}"))?;
        let reader = intentcas::tlog::TlogReader::open(file).map_err(|e| anyhow::anyhow!("{e}"))?;
        let options = replay::PlayOptions {
            rate,
            ..replay::PlayOptions::default()
        };
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("starting the async runtime")?;
        if url.starts_with("udpin:") || url.starts_with("tcpin:") {
            eprintln!(
                "intentcas replay: waiting for a peer on {url} (up to {} s)",
                options.connect_timeout.as_secs()
            );
        }
        let progress = report::progress_bar(size, "replay");
        let played = runtime
            .block_on(replay::play(reader, url, &options, &progress))
            .with_context(|| format!("playing {} onto {url}", file.display()))?;
        progress.finish_and_clear();
        if a.json {
            println!("{}", serde_json::to_string(&played)?);
        } else {
            println!("{}", played.summary());
        }
        return Ok(());
    }
    let config = load_config(a.config.as_deref())?;
    let progress = report::progress_bar(size, "replay");
    let result = replay::analyse_file(file, &replay::ReplayOptions::new(config), &progress)
        .with_context(|| format!("replaying {}", file.display()))?;
    progress.finish_and_clear();
    if let Some(dir) = &a.out {
        replay::write_outputs(dir, &result)
            .with_context(|| format!("writing {}", dir.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        print!("{}", result.table());
        if let Some(dir) = &a.out {
            println!("  {:<13} {}", "written", dir.display());
        }
    }
    Ok(())
}
