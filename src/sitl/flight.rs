//! One flight of the daemon that ships against the simulator: the driver
//! every closed loop uses (`simulate`, `evaluate`, `demo`, the tests).
//!
//! The daemon is [`crate::daemon::run_on_link_with`], its whole shell and
//! [`crate::daemon::Pipeline`]: world, guidance, controller, link watch,
//! keep-alive, failsafes. The simulator is [`super::Sitl`]. They differ from
//! `intentcas run` against `intentcas-sitl` only in their I/O:
//!
//! - [`Transport::InProcess`]: the two links are joined by an in-process
//!   datagram channel ([`Link::memory_pair`]): every message is a real
//!   MAVLink 2 frame through the same encode, framing and decode as on UDP,
//!   with no socket. Both run on one current-thread tokio runtime whose clock
//!   is paused ([`tokio::time::pause`]): it jumps to the next timer whenever
//!   both sides are idle, so the simulator flies "in real time" on a virtual
//!   clock, as fast as the machine allows, and every timer of the daemon
//!   (heartbeat, link watch, keep-alive, the stream watch's failsafe) keeps
//!   its real meaning in vehicle time. A solve runs on a blocking thread,
//!   during which tokio does not advance the paused clock: a step takes no
//!   virtual time, as in the lockstep contract. A run is a function of the
//!   encounter, the settings and the seed.
//! - [`Transport::Loopback`]: real UDP on 127.0.0.1 at the chosen speed-up
//!   on the wall clock, what `intentcas demo` shows a new user.
//!
//! Each flight's daemon keeps no state file ([`RunOptions::stateless`]):
//! every run is a fresh aircraft, and many run at once.
//!
//! What comes back is both sides' reports and, from a
//! [`crate::daemon::StepObserver`], every control step's plan report and
//! conflict assessment.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use thiserror::Error;

use super::{Sitl, SitlError, SitlOptions, SitlReport};
use crate::config::{Autopilot, Config, ConfigError};
use crate::daemon::{self, DaemonError, DaemonReport, RunOptions, StepObserver};
use crate::daemon::{StepRequest, StepResult};
use crate::encounter::Encounter;
use crate::link::{Link, LinkError};
use crate::mpc::SolveReport;

/// How the simulator and the daemon are joined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// An in-process channel on a paused clock: deterministic, as fast as
    /// the machine allows.
    InProcess,
    /// Real UDP on loopback, on the wall clock at the simulator's speed-up.
    Loopback,
}

/// Why a flight could not be flown.
#[derive(Debug, Error)]
pub enum FlightError {
    /// The daemon could not start or failed.
    #[error("daemon: {0}")]
    Daemon(#[from] DaemonError),
    /// The simulator could not start.
    #[error("simulator: {0}")]
    Sitl(#[from] SitlError),
    /// A link could not be opened.
    #[error("link: {0}")]
    Link(#[from] LinkError),
    /// The configuration is unusable for this encounter.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The runtime could not be built, or the daemon's task died.
    #[error("{0}")]
    Runtime(String),
}

/// What to fly.
#[derive(Debug, Clone)]
pub struct FlightOptions {
    /// The simulator: encounter, autopilot, seed, wind, traffic, faults.
    pub sitl: SitlOptions,
    /// The daemon's configuration; the encounter's controller settings and
    /// own limits are applied on top ([`daemon_config`]).
    pub config: Config,
    /// How they are joined.
    pub transport: Transport,
    /// How the daemon runs beyond its configuration.
    pub run: RunOptions,
}

impl FlightOptions {
    /// `encounter` on ArduCopter with the default daemon, in-process.
    pub fn new(encounter: Encounter) -> Self {
        let mut sitl = SitlOptions::new(encounter, "memory");
        sitl.speedup = Some(1.0);
        Self {
            sitl,
            config: Config::default(),
            transport: Transport::InProcess,
            run: RunOptions::default(),
        }
    }
}

/// One control step as the daemon completed it.
#[derive(Debug, Clone)]
pub struct StepLog {
    /// The step's boundary, vehicle ms.
    pub t_ms: u64,
    /// The plan's report, when the step planned.
    pub solve: Option<SolveReport>,
    /// The conflict assessment found a conflict.
    pub conflict: bool,
    /// The `perpendicular` baseline was avoiding.
    pub avoiding: bool,
}

/// Both sides of a flight.
#[derive(Debug, Clone)]
pub struct Flight {
    /// The simulator's report: the truth (separation, modes, the mission).
    pub sitl: SitlReport,
    /// The daemon's report.
    pub daemon: DaemonReport,
    /// Every control step the daemon completed, in order.
    pub steps: Vec<StepLog>,
}

#[derive(Default)]
struct Recorder {
    steps: Mutex<Vec<StepLog>>,
}

impl StepObserver for Recorder {
    fn on_step(&self, request: &StepRequest, result: &StepResult) {
        let log = StepLog {
            t_ms: request.t_ms,
            solve: result.decision.as_ref().map(|d| d.report.clone()),
            conflict: result.assessment.conflict(),
            avoiding: false,
        };
        self.steps
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .push(log);
    }
}

/// The daemon's configuration for flying `encounter` on `autopilot`: the
/// encounter's `[controller]` table and `rho_m` over `config`'s, and the
/// encounter's own limits (the daemon must know the aircraft it flies).
pub fn daemon_config(
    config: &Config,
    encounter: &Encounter,
    autopilot: Autopilot,
) -> Result<Config, ConfigError> {
    let mut c = config.clone();
    c.controller = encounter.controller_config(&config.controller)?;
    c.link.autopilot = autopilot;
    c.ownship.speed_mps = encounter.ownship.speed_mps;
    c.ownship.turn_rate_max_dps = encounter.ownship.turn_rate_max_dps;
    c.validate()?;
    Ok(c)
}

/// Flies `options` to the end of the encounter in the current runtime
/// (`Transport::InProcess` needs a paused clock for determinism: use
/// [`fly_in_process`]). `interrupt` stops the simulator early (the demo's
/// Ctrl-C).
pub async fn fly(
    options: FlightOptions,
    interrupt: impl Future<Output = ()> + Send,
) -> Result<Flight, FlightError> {
    let FlightOptions {
        mut sitl,
        config,
        transport,
        mut run,
    } = options;
    let config = daemon_config(&config, &sitl.encounter, sitl.autopilot)?;
    run.stateless = true;
    let recorder = Arc::new(Recorder::default());
    run.observer = Some(recorder.clone());
    // The simulator waits for the daemon's first heartbeat, so that the
    // whole run is lockstepped and the same at any speed-up.
    sitl.wait_for_daemon.get_or_insert(Duration::from_secs(10));
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let stop = async move {
        let _ = stop_rx.await;
    };
    let (sim, daemon) = match transport {
        Transport::InProcess => {
            let (sim_link, daemon_link) = Link::memory_pair(
                Sitl::link_options(sitl.signing.clone()),
                daemon::link_options(&config)?,
            )?;
            let sim = Sitl::on_link(sitl, sim_link)?;
            let daemon = tokio::spawn(daemon::run_on_link_with(config, daemon_link, run, stop));
            (sim, daemon)
        }
        Transport::Loopback => {
            let mut config = config;
            config.link.connect = "udpin:127.0.0.1:0".to_owned();
            let link = Link::open(&config.link.connect, daemon::link_options(&config)?).await?;
            let port = link
                .local_addr()
                .map(|a| a.port())
                .ok_or_else(|| FlightError::Runtime("the daemon's socket has no address".into()))?;
            sitl.connect_url = format!("udpout:127.0.0.1:{port}");
            let daemon = tokio::spawn(daemon::run_on_link_with(config, link, run, stop));
            (Sitl::bind(sitl).await?, daemon)
        }
    };
    let sitl_report = sim.run(interrupt).await;
    let _ = stop_tx.send(());
    let daemon_report = daemon
        .await
        .map_err(|e| FlightError::Runtime(format!("the daemon's task failed: {e}")))??;
    let sitl_report = sitl_report?;
    let steps = std::mem::take(
        &mut *recorder
            .steps
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner()),
    );
    Ok(Flight {
        sitl: sitl_report,
        daemon: daemon_report,
        steps,
    })
}

/// Flies `options` in-process on a paused clock of a runtime of its own
/// (call it from any thread, e.g. a rayon worker; not from inside a tokio
/// runtime).
pub fn fly_in_process(mut options: FlightOptions) -> Result<Flight, FlightError> {
    options.transport = Transport::InProcess;
    // Virtual real time: the paused clock makes it as fast as possible.
    options.sitl.speedup = Some(1.0);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()
        .map_err(|e| FlightError::Runtime(format!("cannot build a runtime: {e}")))?;
    runtime.block_on(fly(options, std::future::pending::<()>()))
}
