//! `intentcas-sitl`: the MAVLink simulator (autopilot and traffic) as a
//! program. A thin front end over [`intentcas::sitl`]: it parses arguments,
//! logs to stderr, runs until the mission is complete, the encounter's
//! duration has passed, or SIGINT / SIGTERM, then prints the report (with
//! `--json`, one JSON object on stdout and nothing else there).
//!
//! ```text
//! intentcas-sitl --scenario paper-crossing --connect udpout:127.0.0.1:14550 --speedup 10
//! intentcas-sitl --scenario paper-crossing --connect udpout:127.0.0.1:14550 --loss 0.3 --reorder 0.1
//! intentcas-sitl --scenario config/scenarios/faults/pursuer.toml --connect udpout:127.0.0.1:14550 \
//!     --pursue traffic-1@20+40
//! intentcas-sitl --scenario paper-crossing --connect udpout:127.0.0.1:14550 \
//!     --ground-station 40:mode=auto --ground-station 60:reposition=400,100
//! ```
//!
//! `--ground-station T:ACTION` (repeatable) is a pilot at a ground station
//! (system 255, component 190) acting at simulated second T: `mode=M`,
//! `fly-to=X,Y` (a position target) or `reposition=X,Y` (local metres north,
//! east), see [`intentcas::sitl::ground_station`]. `--px4-offboard-loss`
//! is PX4's `COM_OBL_RC_ACT`, Position mode by default as on PX4.
//!
//! The lossy link (`--loss`, `--duplicate`, `--reorder`, `--link-latency-ms`)
//! and the traffic faults (`--turn-rate-factor`, `--pursue`, `--divert`,
//! `--generate-traffic`) are those of [`intentcas::sitl::lossy`] and
//! [`intentcas::sitl::faults`].

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use intentcas::config::{Autopilot, parse_signing_key};
use intentcas::frontend::{self, LogColour};
use intentcas::link::Signing;
use intentcas::model::Point;
use intentcas::sitl::{
    self, FlightMode, GroundStation, GroundStationAction, LinkFaults, SitlOptions,
    TrafficBehaviour, TrafficFault, TrafficGenerator,
};

/// MAVLink simulator for intentcas: an autopilot for the own aircraft and
/// the traffic of an encounter, over a real MAVLink link.
#[derive(Debug, Parser)]
#[command(name = "intentcas-sitl", version, about, long_about = None)]
struct Args {
    /// Encounter file (TOML), or the name of a built-in encounter.
    #[arg(long, value_name = "FILE")]
    scenario: String,
    /// Connection string, e.g. `udpout:127.0.0.1:14550` or `udpin:0.0.0.0:14551`.
    #[arg(long, value_name = "URL")]
    connect: String,
    /// Autopilot to speak as: ardupilot-copter, ardupilot-plane or px4.
    #[arg(long, default_value = "ardupilot-copter")]
    autopilot: Autopilot,
    /// Simulated seconds per wall second, or `max` (as fast as possible; still lockstepped).
    #[arg(long, default_value = "1", value_name = "K|max", value_parser = parse_speedup, allow_hyphen_values = true)]
    speedup: Speedup,
    /// Seed of the traffic's disturbance and of the ADS-B effects.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write every frame sent and received to this tlog.
    #[arg(long, value_name = "FILE")]
    tlog: Option<PathBuf>,
    /// Print the report as one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Modelled command latency, ms (rounded to the 100 ms tick).
    #[arg(long, default_value_t = sitl::DEFAULT_LATENCY.as_millis() as u64, value_name = "L")]
    latency_ms: u64,
    /// Wall-time wait for the daemon's CAS_TICK at each control step, s.
    #[arg(
        long,
        default_value_t = sitl::DEFAULT_LOCKSTEP_GRACE.as_secs_f64(),
        value_name = "G",
        allow_hyphen_values = true
    )]
    lockstep_grace_s: f64,
    /// Hold the clock at 0 until the daemon's heartbeat is heard, at most this long (s).
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    wait_daemon_s: Option<f64>,
    /// Fly the encounter's whole duration instead of stopping 5 s after the mission.
    #[arg(long)]
    full_duration: bool,
    /// Probability that an ADS-B report is lost.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "P",
        allow_hyphen_values = true
    )]
    adsb_loss: f64,
    /// Standard deviation of the ADS-B position noise per axis, m.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "M",
        allow_hyphen_values = true
    )]
    adsb_noise_m: f64,
    /// Delay of ADS-B reports, ms of simulated time.
    #[arg(long, default_value_t = 0, value_name = "MS")]
    adsb_latency_ms: u64,
    /// PX4: COM_OBL_RC_ACT, the mode COM_OF_LOSS_T after OFFBOARD setpoints
    /// stop: posctl (0, the default), hold (5), rtl (3), or mission (not a
    /// PX4 choice: the kinder behaviour, for comparison).
    #[arg(long, default_value = "posctl", value_parser = parse_mode)]
    px4_offboard_loss: FlightMode,
    /// A ground station's command at simulated second T: T:mode=M,
    /// T:fly-to=X,Y or T:reposition=X,Y (repeatable).
    #[arg(long, value_name = "T:ACTION", value_parser = parse_ground_station, allow_hyphen_values = true)]
    ground_station: Vec<GroundStationAction>,
    /// Sign with the 32-byte key in this file (64 hex digits).
    #[arg(long, value_name = "FILE")]
    signing_key_file: Option<PathBuf>,
    /// With a key: refuse unsigned frames.
    #[arg(long)]
    require_signing: bool,
    /// Probability that a datagram is lost, both directions (below 1).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "P",
        allow_hyphen_values = true
    )]
    loss: f64,
    /// Probability that a datagram arrives twice, both directions.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "P",
        allow_hyphen_values = true
    )]
    duplicate: f64,
    /// Probability that a datagram is held back 100-300 ms (reordered), both directions.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "P",
        allow_hyphen_values = true
    )]
    reorder: f64,
    /// One-way link latency, ms of simulated time (rounded to the 100 ms tick).
    #[arg(long, default_value_t = 0, value_name = "L")]
    link_latency_ms: u64,
    /// An intruder's true turn-rate limit is F times what it declares (ID=F; repeatable).
    #[arg(long, value_name = "ID=F")]
    turn_rate_factor: Vec<String>,
    /// An intruder turns at its maximum rate toward the own aircraft from FROM s for FOR s (ID@FROM+FOR).
    #[arg(long, value_name = "ID@FROM+FOR")]
    pursue: Vec<String>,
    /// An intruder leaves its declared route at FROM s for the point X,Y (ID@FROM:X,Y).
    #[arg(long, value_name = "ID@FROM:X,Y")]
    divert: Vec<String>,
    /// Add a random crossing intruder every S s of simulated time (retired when far away).
    #[arg(long, value_name = "S")]
    generate_traffic: Option<f64>,
    /// After the last waypoint fly the mission again from the first (never completes).
    #[arg(long)]
    loop_mission: bool,
    /// Wind on the own aircraft and the traffic: `SPEED@FROM[+GUST]` (m/s,
    /// degrees it blows from, gust standard deviation m/s), e.g. `5@270+1.5`.
    #[arg(long, default_value = "calm", value_name = "SPEED@FROM[+GUST]")]
    wind: sitl::wind::WindSpec,
    /// How the traffic flies its route: `paper` (open loop, the paper's) or
    /// `autopilot` (path following that corrects drift and wind).
    #[arg(long, default_value = "paper")]
    traffic_model: sitl::TrafficModel,
}

#[derive(Debug, Clone, Copy)]
struct Speedup(Option<f64>);

fn parse_speedup(s: &str) -> Result<Speedup, String> {
    intentcas::frontend::parse_speedup(s).map(Speedup)
}

/// `--px4-offboard-loss`: a mode name or a `COM_OBL_RC_ACT` value the
/// simulator has.
fn parse_mode(s: &str) -> Result<FlightMode, String> {
    if let Ok(value) = s.parse::<i32>() {
        return sitl::com_obl_rc_act(value).ok_or_else(|| {
            format!("COM_OBL_RC_ACT {value} is not simulated (0 posctl, 3 rtl, 5 hold)")
        });
    }
    match s {
        "mission" | "auto" => Ok(FlightMode::Auto),
        "loiter" | "hold" => Ok(FlightMode::Loiter),
        "rtl" => Ok(FlightMode::Rtl),
        "posctl" => Ok(FlightMode::PositionHold),
        _ => Err(format!(
            "'{s}' is not one of posctl, hold, rtl, mission (or 0, 3, 5)"
        )),
    }
}

fn parse_ground_station(s: &str) -> Result<GroundStationAction, String> {
    sitl::ground_station::parse_action(s)
}

fn main() -> ExitCode {
    let args = match Args::try_parse() {
        Ok(a) => a,
        Err(e) if !e.use_stderr() => {
            // --help and --version.
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            // clap's message up to its usage block, folded onto one line.
            let text = e.render().to_string();
            let message = text.split("\n\n").next().unwrap_or("bad arguments");
            let line = message.split_whitespace().collect::<Vec<_>>().join(" ");
            eprintln!("intentcas-sitl: {}", line.trim_start_matches("error: "));
            return ExitCode::from(2);
        }
    };
    // Info by default: a simulator run is watched.
    frontend::init_logging("info", LogColour::WhenTerminal);
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("intentcas-sitl: error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, leaving out a cause whose text the
/// message before it already carries (the library's errors often do).
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !line.contains(&text) {
            if !line.is_empty() {
                line.push_str(": ");
            }
            line.push_str(&text);
        }
    }
    line.replace('\n', " ")
}

fn run(args: Args) -> Result<()> {
    let encounter = frontend::load_encounter(&args.scenario)?;
    if !(args.lockstep_grace_s.is_finite() && args.lockstep_grace_s > 0.0) {
        bail!("--lockstep-grace-s must be a positive number of seconds");
    }
    let wait_for_daemon = match args.wait_daemon_s {
        Some(s) if s.is_finite() && s >= 0.0 => Some(Duration::from_secs_f64(s)),
        Some(_) => bail!("--wait-daemon-s must be a number of seconds >= 0"),
        None => None,
    };
    let signing = match &args.signing_key_file {
        Some(path) => Some(Signing {
            key: read_key(path)?,
            link_id: 0,
            require: args.require_signing,
        }),
        None if args.require_signing => bail!("--require-signing needs --signing-key-file"),
        None => None,
    };
    let options = SitlOptions {
        autopilot: args.autopilot,
        speedup: args.speedup.0,
        seed: args.seed,
        tlog: args.tlog.clone(),
        latency: Duration::from_millis(args.latency_ms),
        lockstep_grace: Duration::from_secs_f64(args.lockstep_grace_s),
        signing,
        wait_for_daemon,
        mission_tail: (!args.full_duration).then_some(sitl::DEFAULT_MISSION_TAIL),
        adsb_loss: args.adsb_loss,
        adsb_noise_m: args.adsb_noise_m,
        adsb_latency: Duration::from_millis(args.adsb_latency_ms),
        px4_offboard_loss_mode: args.px4_offboard_loss,
        ground_station: GroundStation {
            actions: args.ground_station.clone(),
        },
        link: LinkFaults {
            loss: args.loss,
            duplicate: args.duplicate,
            reorder: args.reorder,
            latency: Duration::from_millis(args.link_latency_ms),
        },
        traffic_faults: traffic_faults(&args)?,
        traffic_generator: match args.generate_traffic {
            Some(s) if s.is_finite() && s > 0.0 => Some(TrafficGenerator {
                every: Duration::from_secs_f64(s),
                ..TrafficGenerator::default()
            }),
            Some(_) => bail!("--generate-traffic must be a positive number of seconds"),
            None => None,
        },
        loop_mission: args.loop_mission,
        wind: args.wind,
        traffic_model: args.traffic_model,
        // The binary reports no trajectory: do not keep one.
        record_trajectory: false,
        ..SitlOptions::new(encounter, args.connect.clone())
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let report = runtime.block_on(async {
        let sim = sitl::Sitl::bind(options).await?;
        sim.run(async {
            frontend::shutdown_signal().await;
            tracing::info!("signal received: stopping");
        })
        .await
    })?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&report).context("cannot encode the report")?
        );
    } else {
        print!("{}", report.summary());
    }
    Ok(())
}

/// The traffic faults of `--turn-rate-factor`, `--pursue` and `--divert`,
/// one per intruder named.
fn traffic_faults(args: &Args) -> Result<Vec<TrafficFault>> {
    let number = |flag: &str, text: &str| -> Result<f64> {
        text.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| anyhow::anyhow!("{flag}: '{text}' is not a number"))
    };
    let mut faults = Vec::new();
    for arg in &args.turn_rate_factor {
        let (id, f) = arg
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--turn-rate-factor: '{arg}' is not ID=F"))?;
        entry(&mut faults, id).turn_rate_factor = number("--turn-rate-factor", f)?;
    }
    let mut behaviours = Vec::new();
    for arg in &args.pursue {
        let (id, times) = arg
            .split_once('@')
            .ok_or_else(|| anyhow::anyhow!("--pursue: '{arg}' is not ID@FROM+FOR"))?;
        let (from, dur) = times
            .split_once('+')
            .ok_or_else(|| anyhow::anyhow!("--pursue: '{arg}' is not ID@FROM+FOR"))?;
        let b = TrafficBehaviour::Pursue {
            from_s: number("--pursue", from)?,
            for_s: number("--pursue", dur)?,
        };
        behaviours.push((id, b));
    }
    for arg in &args.divert {
        let bad = || anyhow::anyhow!("--divert: '{arg}' is not ID@FROM:X,Y");
        let (id, rest) = arg.split_once('@').ok_or_else(bad)?;
        let (from, point) = rest.split_once(':').ok_or_else(bad)?;
        let (x, y) = point.split_once(',').ok_or_else(bad)?;
        let b = TrafficBehaviour::Divert {
            from_s: number("--divert", from)?,
            to: Point::new(number("--divert", x)?, number("--divert", y)?),
        };
        behaviours.push((id, b));
    }
    // Given only once every argument has parsed, so that a malformed argument
    // is reported before an intruder named by two of them.
    for (id, b) in behaviours {
        let fault = entry(&mut faults, id);
        if fault.behaviour != TrafficBehaviour::Route {
            bail!("intruder {id}: give it one of --pursue and --divert");
        }
        fault.behaviour = b;
    }
    Ok(faults)
}

/// The fault of intruder `id`, added (flying its route) if not there yet.
fn entry<'a>(faults: &'a mut Vec<TrafficFault>, id: &str) -> &'a mut TrafficFault {
    let i = match faults.iter().position(|f| f.intruder == id) {
        Some(i) => i,
        None => {
            faults.push(TrafficFault::new(id, TrafficBehaviour::Route));
            faults.len() - 1
        }
    };
    &mut faults[i]
}

fn read_key(path: &Path) -> Result<[u8; 32]> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the signing key {}", path.display()))?;
    parse_signing_key(text.trim())
        .map_err(|_| anyhow::anyhow!("{}: the key must be 64 hex digits", path.display()))
}
