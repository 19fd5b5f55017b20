//! Shared by the tests that talk to the daemon over real UDP (strangers,
//! signing, parameters, authority, link trust, the mission bound): a daemon
//! in-process on a free loopback UDP port ([`Daemon`]), its configuration,
//! and frames to send it on a raw socket. A whole flight of the daemon
//! against the simulator is `intentcas::sitl::flight` (in-process on a
//! paused clock, or on loopback UDP), not a harness of the tests.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};

use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use intentcas::config::{Autopilot, Config};
use intentcas::daemon::{self, DaemonReport, RunOptions};
use intentcas::encounter::Encounter;
use intentcas::link::Link;
use intentcas::scenarios;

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
