//! Shared by the end-to-end, lossy-link, fault, authority, stranger, replay
//! and parameter tests: a daemon in-process on a free loopback UDP port
//! ([`Daemon`]) and the simulator sending to it ([`fly`]), both run to the
//! end.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use intentcas::config::{Autopilot, Config};
use intentcas::daemon::{self, DaemonReport, RunOptions};
use intentcas::encounter::Encounter;
use intentcas::link::Link;
use intentcas::scenarios;
use intentcas::sitl::{Sitl, SitlOptions, SitlReport};

/// A built-in encounter by name.
pub fn builtin(name: &str) -> Encounter {
    Encounter::from_toml_str(scenarios::builtin(name).expect("built in"), name).expect("parses")
}

/// The daemon's configuration for `enc`: its controller table and own
/// limits, listening on a free loopback port.
pub fn daemon_config(enc: &Encounter, autopilot: Autopilot) -> Config {
    let mut c = Config::default();
    c.controller = enc.controller_config(&c.controller).expect("controller");
    c.link.connect = "udpin:127.0.0.1:0".into();
    c.link.autopilot = autopilot;
    c.ownship.speed_mps = enc.ownship.speed_mps;
    c.ownship.turn_rate_max_dps = enc.ownship.turn_rate_max_dps;
    c.daemon.state_dir = Some(state_dir("daemon"));
    c
}

/// A fresh state directory for one daemon of this test process, so that
/// tests running side by side never read each other's `control.json`.
pub fn state_dir(name: &str) -> std::path::PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!(
        "intentcas-test-{name}-{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The daemon running in-process on its configured link until stopped.
pub struct Daemon {
    /// Where its link listens.
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<DaemonReport, daemon::DaemonError>>,
}

impl Daemon {
    /// `config`'s daemon (its own link options) with `run`, on a link bound
    /// before this returns, so a peer can be pointed at [`Daemon::addr`].
    pub async fn start(config: Config, run: RunOptions) -> Self {
        let link = Link::open(&config.link.connect, daemon::link_options(&config).unwrap())
            .await
            .unwrap();
        let addr = link.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(daemon::run_on_link_with(config, link, run, async move {
            let _ = stopped.await;
        }));
        Self {
            addr,
            stop: Some(stop),
            task,
        }
    }

    /// Its port on loopback.
    pub fn port(&self) -> u16 {
        self.addr.port()
    }

    /// The trigger of its shutdown, to pull from elsewhere (once).
    pub fn stopper(&mut self) -> Option<oneshot::Sender<()>> {
        self.stop.take()
    }

    /// True once it has returned.
    pub fn is_finished(&self) -> bool {
        self.task.is_finished()
    }

    /// Shuts it down (unless already triggered) and returns its report; it
    /// must end cleanly: no panic, no error.
    pub async fn stop(mut self) -> DaemonReport {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.task
            .await
            .expect("the daemon did not panic")
            .expect("the daemon ran")
    }
}

/// One flight: both reports and the wall time it took.
pub struct Flight {
    pub sitl: SitlReport,
    pub daemon: DaemonReport,
    pub wall: Duration,
}

/// The daemon (`config`, `run`) on a free port and a simulator of `enc`
/// sending to it (`sitl` sets its options beyond the encounter and the
/// address; the clock waits for the daemon), both to the end. The daemon's
/// task must end cleanly: no panic, no error.
pub async fn fly(
    enc: Encounter,
    config: Config,
    run: RunOptions,
    sitl: impl FnOnce(&mut SitlOptions),
) -> Flight {
    let autopilot = config.link.autopilot;
    let d = Daemon::start(config, run).await;
    let mut options = SitlOptions {
        autopilot,
        wait_for_daemon: Some(Duration::from_secs(10)),
        ..SitlOptions::new(enc, format!("udpout:127.0.0.1:{}", d.port()))
    };
    sitl(&mut options);
    let started = Instant::now();
    let s = Sitl::bind(options)
        .await
        .unwrap()
        .run(std::future::pending::<()>())
        .await
        .expect("the simulator ran");
    let wall = started.elapsed();
    let d = d.stop().await;
    Flight {
        sitl: s,
        daemon: d,
        wall,
    }
}

/// One MAVLink 2 frame of `message` from `ids` (system, component) with
/// `sequence`, for tests that speak on a raw socket.
pub fn encode(ids: (u8, u8), sequence: u8, message: &intentcas::link::MavMessage) -> Vec<u8> {
    let header = intentcas::link::MavHeader {
        system_id: u32::from(ids.0),
        component_id: ids.1,
        sequence,
    };
    intentcas::link::frame::encode(intentcas::link::MavlinkVersion::V2, header, message)
        .expect("encodes")
}
