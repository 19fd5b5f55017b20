//! The MAVLink simulator: an autopilot for the own aircraft plus the traffic
//! of an encounter, on a real MAVLink link, so that the daemon is tested
//! exactly as it would fly. `intentcas-sitl` is a thin binary over this
//! module; `intentcas demo` and the integration tests run it in-process.
//!
//! ```text
//!  encounter ─► traffic (Dubins routes + seeded disturbance + wind) ─► ADSB_VEHICLE, UTM_GLOBAL_POSITION,
//!          │                                                    route intruders' HEARTBEAT/position/mission
//!          └► autopilot (firmware dynamics + wind; AUTO/GUIDED/…) ─► HEARTBEAT, GLOBAL_POSITION_INT,
//!                  ▲                                                ATTITUDE, MISSION_CURRENT, mission server
//!                  └── setpoints, mode and mission commands, CAS_TICK ◄── daemon
//! ```
//!
//! The traffic flies its routes by [`SitlOptions::traffic_model`]: the
//! paper's open loop (default; bit for bit `intentcas simulate`'s in calm
//! air, drift never corrected) or an autopilot's L1 path following
//! (ArduPlane's law and defaults, `pathfollow`) that flies out the
//! disturbance's drift and the wind ([`SitlOptions::wind`]), within its
//! true turn-rate limit.
//!
//! The wire behaviour is `notes/contract.md` (system 1 / component 1, ADS-B
//! as component 156, route intruders as systems 101 up); module by module:
//! `autopilot` (the own aircraft's modes), `airframe` (its dynamics per
//! flavour), `guidance` (its path following), `mission` (the mission
//! protocol server), `traffic` (the intruders), `pathfollow` (their L1
//! path following), [`wind`], [`modes`] (mode numbers per flavour),
//! [`ground_station`] (a scripted pilot),
//! `clock` (simulated time, pacing, lockstep), `wire` (speaking as several
//! components on one link), [`report`].
//!
//! Units and frames: inside, SI units in the encounter's local NED frame
//! around its `origin`; on the wire, WGS-84 through [`crate::geo::LocalFrame`]
//! (degE7, mm, cm/s, cdeg). Everything is flat at the origin's altitude.
//!
//! Time: the simulator's own clock, in whole milliseconds from 0, advanced
//! in [`TICK_MS`] physics ticks; it is the `time_boot_ms` of every message and
//! the tlog's timestamps (offset to the Unix time at start). Wall time only
//! paces it (`speedup`) and bounds lockstep waits. With a given seed and a
//! deterministic daemon, a run is identical at any speed-up: see `clock` for
//! the lockstep, and note that setpoints and commands take effect at their
//! stamp (or, without one, the control boundary they were sent in) plus the
//! latency, never at their arrival. Telemetry of an instant is sent traffic
//! first and `GLOBAL_POSITION_INT` last, so a daemon triggered by that
//! position already holds everything else of the instant.
//!
//! Where the daemon's safety depends on it, the autopilot does what the real
//! ones do (see `autopilot` and `airframe` for the sources), and it is
//! never quicker than they are:
//! - ArduCopter follows a velocity setpoint's vector through its input
//!   shaping, accelerating at most at `WPNAV_ACCEL` (2.5 m/s²) with the
//!   acceleration changing at most at `PSC_JERK_XY` (5 m/s³); its yaw rate
//!   within `ATC_SLEW_YAW`, reached at `ATC_ACCEL_Y_MAX`. PX4 OFFBOARD
//!   velocity goes unshaped to its velocity loop (`MPC_XY_VEL_P_ACC` 1.8,
//!   within `MPC_TILTMAX_AIR` 45°, as PX4 does; `MPC_ACC_HOR` shapes only
//!   its own trajectories). ArduPlane banks with `RLL2SRV_TCONST` (0.5 s)
//!   up to `ROLL_LIMIT_DEG` (45°), turning at `g tan(bank) / V`, and TECS
//!   slews its airspeed.
//! - Wind ([`SitlOptions::wind`]): a plane flies through the air mass
//!   (heading and track differ; its legs and loiters are flown over the
//!   ground); a multicopter's loops regulate ground velocity, the wind a
//!   disturbance they reject with their lag. `GLOBAL_POSITION_INT` carries
//!   the ground velocity, `ATTITUDE.yaw` and `hdg` the heading.
//! - ArduCopter GUIDED holds the last velocity for `GUID_TIMEOUT` (3 s,
//!   [`GUID_TIMEOUT_MS`]) after the last setpoint, then brakes and hovers,
//!   still in GUIDED: it never goes back to AUTO by itself.
//! - PX4 enters OFFBOARD only with 2 setpoints within the last second (a
//!   refused switch is acknowledged `TEMPORARILY_REJECTED`, as PX4 does) and
//!   `COM_OF_LOSS_T` (1 s, [`COM_OF_LOSS_T_MS`]) after the last one takes
//!   `COM_OBL_RC_ACT`, by default Position mode ([`COM_OBL_RC_ACT_DEFAULT`]),
//!   in which a multicopter without sticks holds position;
//!   [`SitlOptions::px4_offboard_loss_mode`] chooses another.
//! - ArduPlane GUIDED loiters about the guided point (where it entered, or a
//!   reposition's) and flies a `MAV_CMD_GUIDED_CHANGE_HEADING` heading until
//!   the mode changes, with no timeout; it takes no velocity setpoints (they
//!   are counted as rejected).
//! - A ground station ([`SitlOptions::ground_station`], [`GroundStation`])
//!   can change the mode and send its own guided target at scheduled
//!   instants, as system 255 / component 190; a router's forwarding is
//!   modelled: the daemon gets a copy of each of its messages. The latest
//!   command wins, from whoever it comes.
//!
//! Differences from real autopilots (beyond the kinematic model):
//! - A multicopter's hold is a stop and a hover (it brakes through the same
//!   shaping, at `WPNAV_ACCEL` / `MPC_ACC_HOR`); a plane's holds are circles. RTL and the end of the
//!   mission circle for every flavour (a real copter would land or hover).
//! - GUIDED streams `POSITION_TARGET_GLOBAL_INT` (a position target) or
//!   `POSITION_TARGET_LOCAL_NED` (a velocity) at 1 Hz on a multicopter;
//!   their type masks are the simulator's, not each firmware's.
//! - A legacy `MISSION_REQUEST` is answered with `MISSION_ITEM_INT` (the
//!   contract, and MAVLink's current rule), where older autopilots send
//!   `MISSION_ITEM`.
//! - Waypoints count as reached only in AUTO (as on the real ones).
//! - Arming, take-off, landing, parameter and mission writes are refused and
//!   counted ([`SitlReport::refused_commands`]): the daemon must never send them.
//! - No `SYS_STATUS`, battery, GPS, EKF or RC messages; no stream-rate
//!   requests honoured (the rates are fixed).
//!
//! - Also answered: `HOME_POSITION` requests (home is the start), for
//!   ArduPlane in GUIDED `MAV_CMD_GUIDED_CHANGE_HEADING` / `_SPEED`, and
//!   `MAV_CMD_DO_REPOSITION` (as `COMMAND_INT`). Anything else is
//!   acknowledged `UNSUPPORTED` and counted.
//!
//! The report records who made each mode change ([`ModeChangeBy`]), the
//! mode the run ended in ([`SitlReport::final_mode`]) and the longest time
//! in GUIDED / OFFBOARD without a setpoint
//! ([`SitlReport::longest_guided_without_setpoints_ms`]).
//!
//! Wiring: the daemon usually listens (`udpin:`) and the simulator sends
//! (`udpout:`); the other way round works too ([`Sitl::local_addr`] tells the
//! port a `udpin:...:0` got). A run free-runs until it hears a heartbeat from
//! component 191, then lockstep starts at the next control boundary; with
//! [`SitlOptions::wait_for_daemon`] the clock is held at 0 until then, so
//! that the whole run is lockstepped.
//!
//! ```no_run
//! # async fn example() -> Result<(), intentcas::sitl::SitlError> {
//! use intentcas::encounter::Encounter;
//! use intentcas::sitl::{SitlOptions, run_sitl};
//! let text = intentcas::scenarios::builtin("paper-crossing").unwrap_or_default();
//! let encounter = Encounter::from_toml_str(text, "paper-crossing")?;
//! let options = SitlOptions {
//!     speedup: None,
//!     ..SitlOptions::new(encounter, "udpout:127.0.0.1:14550")
//! };
//! let report = run_sitl(options, tokio::signal::ctrl_c()).await?;
//! print!("{}", report.summary());
//! # Ok(()) }
//! ```
//!
//! Faults, all seeded and reproducible per seed ([`SitlOptions::link`],
//! [`SitlOptions::traffic_faults`], [`SitlOptions::traffic_generator`]):
//! - [`lossy`]: datagram loss, duplication, reordering and latency in both
//!   directions. Fates are keyed by what a datagram carries, delays are
//!   simulated time, and a lost `CAS_TICK` or position costs a repeat of the
//!   held instant's position rather than the grace. Over a lossy link the
//!   clock is also held at 0 until the daemon has downloaded every mission,
//!   the faults start once its first step is done, keep-alive setpoints
//!   count at the next control boundary, and a setpoint steers for two
//!   control periods after the stream was last heard; `GUID_TIMEOUT` and
//!   `COM_OF_LOSS_T` are counted one control period later for the same
//!   reason (else a lost step setpoint would trip PX4's failsafe, where the
//!   real one hears the keep-alives in time).
//! - [`faults`]: intruders that turn harder than they declare, pursue the own
//!   aircraft, or leave their declared route, while still announcing it; and
//!   random crossing traffic arriving and leaving. With
//!   [`SitlOptions::loop_mission`] the own mission never ends.
//!
//! The report judges separation against rho ([`SitlReport::losses_of_separation`],
//! [`SitlReport::time_within_rho_s`]) and counts setpoints outside the own
//! limits ([`SitlReport::setpoints_out_of_limits`]).
//!
//! Known limitations: determinism assumes that the daemon's step at `T` uses
//! only what the simulator sent up to `T`, that it sends everything
//! belonging to a step (and the setpoints it streams between steps) before
//! the next step's `CAS_TICK`, and that the link keeps the order of datagrams
//! (loopback does: the lossy link's reordering is the simulator's own); a
//! mission download still running when a decision depends on it depends on
//! wall time (over a lossy link: a download after the start, e.g. of a
//! generated intruder's route). With PX4, determinism also needs a
//! control period no longer than `COM_OF_LOSS_T`. A stalled daemon costs a
//! grace of wall time per control step. ADS-B effects apply to
//! `ADSB_VEHICLE` only (UTM reports are exact); all traffic is flat.

mod airframe;
mod autopilot;
mod clock;
mod engine;
pub mod faults;
pub mod flight;
pub mod ground_station;
mod guidance;
mod inbox;
pub mod lossy;
mod mission;
pub mod modes;
pub mod outage;
mod pathfollow;
pub mod report;
mod traffic;
pub mod wind;
mod wire;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use thiserror::Error;

pub use self::airframe::{
    ARDUCOPTER_ANGLE_MAX_DEG, ARDUCOPTER_ATC_ACCEL_Y_MAX_DEGSS, ARDUCOPTER_ATC_SLEW_YAW_DEGS,
    ARDUCOPTER_PSC_JERK_XY_MPS3, ARDUCOPTER_WPNAV_ACCEL_MPS2, ARDUCOPTER_WPNAV_JERK_MPS3,
    ARDUPLANE_RLL2SRV_TCONST_S, ARDUPLANE_ROLL_LIMIT_DEG, ARDUPLANE_TECS_CLMB_MAX_MPS,
    ARDUPLANE_TECS_SINK_MIN_MPS, ARDUPLANE_TECS_TIME_CONST_S, COPTER_DRAG_PER_S,
    PX4_MPC_ACC_HOR_MPS2, PX4_MPC_JERK_AUTO_MPS3, PX4_MPC_TILTMAX_AIR_DEG, PX4_MPC_XY_VEL_P_ACC,
};
pub use self::autopilot::{
    COM_OBL_RC_ACT_DEFAULT, COM_OF_LOSS_T_MS, GUID_TIMEOUT_MS, PX4_OFFBOARD_MIN_SETPOINTS,
    com_obl_rc_act,
};
pub use self::clock::TICK_MS;
pub use self::faults::{TrafficBehaviour, TrafficFault, TrafficGenerator};
pub use self::ground_station::{
    GROUND_STATION, GroundStation, GroundStationAction, GroundStationCommand,
};
pub use self::lossy::{LinkFaults, LinkReport};
pub use self::modes::FlightMode;
pub use self::outage::{Outage, OutageKind};
pub use self::report::{
    Engagement, IntruderReport, ModeChange, ModeChangeBy, Sample, SitlReport, StopReason,
};
pub use self::traffic::{ADSB_COMPONENT_ID, REPORT_PERIOD_MS};

use crate::config::Autopilot;
use crate::encounter::Encounter;
use crate::link::Signing;

/// The simulated autopilot's MAVLink system id (the contract's).
pub const AUTOPILOT_SYSTEM_ID: u8 = crate::config::DEFAULT_AUTOPILOT_SYSTEM_ID;
/// The simulated autopilot's component id (`MAV_COMP_ID_AUTOPILOT1`).
pub const AUTOPILOT_COMPONENT_ID: u8 = crate::config::DEFAULT_AUTOPILOT_COMPONENT_ID;
/// The daemon's component id (`MAV_COMP_ID_ONBOARD_COMPUTER`): a heartbeat
/// from it starts the lockstep.
pub const DAEMON_COMPONENT_ID: u8 = crate::config::DEFAULT_COMPONENT_ID;
/// Default modelled command latency `L`: one physics tick.
pub const DEFAULT_LATENCY: Duration = Duration::from_millis(TICK_MS);
/// Default wall-time wait for the daemon's `CAS_TICK` before a lockstep miss.
pub const DEFAULT_LOCKSTEP_GRACE: Duration = Duration::from_secs(2);
/// Default simulated time flown after the mission completes.
pub const DEFAULT_MISSION_TAIL: Duration = Duration::from_secs(5);

/// How to run the simulator.
#[derive(Debug, Clone)]
pub struct SitlOptions {
    /// What to fly.
    pub encounter: Encounter,
    /// Connection string of the link (usually `udpout:` to the daemon's `udpin:`).
    pub connect_url: String,
    /// Which autopilot to speak as.
    pub autopilot: Autopilot,
    /// Simulated seconds per wall second; `None` (or 0) as fast as possible.
    pub speedup: Option<f64>,
    /// Seed of the traffic's disturbance and of the ADS-B effects.
    pub seed: u64,
    /// Write every frame sent and received to this tlog.
    pub tlog: Option<PathBuf>,
    /// Modelled command latency `L`, rounded to a tick; below the control period.
    pub latency: Duration,
    /// Wall-time wait for a lockstepped daemon's `CAS_TICK`.
    pub lockstep_grace: Duration,
    /// MAVLink 2 signing of everything sent and checked on what arrives.
    pub signing: Option<Signing>,
    /// Hold the clock at 0, heartbeating, until the daemon is heard (at most
    /// this long in wall time): runs then start in lockstep from the first
    /// instant, which determinism across speed-ups needs. `None`: free-run
    /// from the start.
    pub wait_for_daemon: Option<Duration>,
    /// Simulated time flown after the mission completes; `None`: fly to the
    /// encounter's `duration_s`.
    pub mission_tail: Option<Duration>,
    /// Probability that an ADS-B report is lost, `[0, 1]`.
    pub adsb_loss: f64,
    /// Standard deviation of the ADS-B position noise per axis, m.
    pub adsb_noise_m: f64,
    /// Delay of ADS-B reports (simulated time), rounded to a tick.
    pub adsb_latency: Duration,
    /// Where PX4 goes `COM_OF_LOSS_T` after OFFBOARD setpoints stop: its
    /// `COM_OBL_RC_ACT` ([`COM_OBL_RC_ACT_DEFAULT`], Position mode, unless
    /// chosen otherwise; [`com_obl_rc_act`] maps the parameter's values).
    pub px4_offboard_loss_mode: FlightMode,
    /// A pilot at a ground station changing modes and sending guided
    /// targets at scheduled instants ([`GroundStation`]); empty: none.
    pub ground_station: GroundStation,
    /// Datagram loss, duplication, reordering and latency on the link, both
    /// directions ([`lossy`]). With [`SitlOptions::wait_for_daemon`] they
    /// start once the daemon's first control step is done, else at once.
    pub link: LinkFaults,
    /// Intruders flying otherwise than they declare ([`faults`]).
    pub traffic_faults: Vec<TrafficFault>,
    /// Random crossing traffic arriving and leaving ([`faults`]).
    pub traffic_generator: Option<TrafficGenerator>,
    /// After the last waypoint, fly the mission again from the first (as a
    /// `DO_JUMP` back to the start would): the mission never completes.
    pub loop_mission: bool,
    /// Keep every tick's [`Sample`] in [`SitlReport::trajectory`] (off for
    /// long runs: an hour is 36 000 samples).
    pub record_trajectory: bool,
    /// Link and position outages at scheduled times ([`outage`]); empty: none.
    pub outages: Vec<Outage>,
    /// Simulated second at which the autopilot reboots: `time_boot_ms`
    /// restarts from 0, the mode stays ([`outage`]); `None`: never.
    pub reboot_at_s: Option<f64>,
    /// The wind, on the own aircraft and the traffic alike ([`wind`]).
    pub wind: wind::WindSpec,
    /// How the traffic flies its route ([`TrafficModel`]).
    pub traffic_model: TrafficModel,
}

/// How the simulated traffic flies its declared route.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrafficModel {
    /// The paper's: the Dubins turn-rate schedule from its start, open
    /// loop, plus the seeded disturbance; drift is never corrected.
    #[default]
    Paper,
    /// An autopilot's path following (ArduPlane's L1 law, `NAVL1_PERIOD`
    /// 17 s and `NAVL1_DAMPING` 0.75, with a curvature feed-forward) along
    /// the route's nominal Dubins path: the disturbance's drift and the
    /// wind are flown out, turns within the true turn-rate limit.
    Autopilot,
}

impl std::fmt::Display for TrafficModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            TrafficModel::Paper => "paper",
            TrafficModel::Autopilot => "autopilot",
        })
    }
}

impl std::str::FromStr for TrafficModel {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "paper" => Ok(TrafficModel::Paper),
            "autopilot" => Ok(TrafficModel::Autopilot),
            other => Err(format!(
                "unknown traffic model {other:?} (expected paper or autopilot)"
            )),
        }
    }
}

impl SitlOptions {
    /// `encounter` on `connect_url` as ArduCopter, in real time, seed 1, with
    /// the contract's latency and grace, clean ADS-B, a clean link, the
    /// traffic as declared, PX4's default offboard-loss action, no ground
    /// station, and no tlog.
    pub fn new(encounter: Encounter, connect_url: impl Into<String>) -> Self {
        Self {
            encounter,
            connect_url: connect_url.into(),
            autopilot: Autopilot::default(),
            speedup: Some(1.0),
            seed: 1,
            tlog: None,
            latency: DEFAULT_LATENCY,
            lockstep_grace: DEFAULT_LOCKSTEP_GRACE,
            signing: None,
            wait_for_daemon: None,
            mission_tail: Some(DEFAULT_MISSION_TAIL),
            adsb_loss: 0.0,
            adsb_noise_m: 0.0,
            adsb_latency: Duration::ZERO,
            px4_offboard_loss_mode: COM_OBL_RC_ACT_DEFAULT,
            ground_station: GroundStation::new(),
            link: LinkFaults::CLEAN,
            traffic_faults: Vec::new(),
            traffic_generator: None,
            loop_mission: false,
            record_trajectory: true,
            outages: Vec::new(),
            reboot_at_s: None,
            wind: wind::WindSpec::CALM,
            traffic_model: TrafficModel::Paper,
        }
    }
}

/// The checked timing of a run, ms of simulated time.
pub(crate) struct Timing {
    pub control_period_ms: u64,
    /// What the lockstep waits for and commands take effect after: the
    /// command latency plus the link's latency down and back up.
    pub latency_ms: u64,
    pub adsb_latency_ms: u64,
    pub duration_ms: u64,
    pub tail_ms: Option<u64>,
}

impl SitlOptions {
    /// Checks every option and the encounter; the timing in whole ticks.
    pub(crate) fn check(&self) -> Result<Timing, SitlError> {
        let bad = |name: &'static str, reason: String| SitlError::Option { name, reason };
        self.encounter.validate()?;
        let config = self
            .encounter
            .controller_config(&crate::config::ControllerConfig::default())?;
        let control_period_ms = (config.sample_time_s * 1000.0).round() as u64;
        if control_period_ms == 0 || control_period_ms % TICK_MS != 0 {
            return Err(bad(
                "controller.sample_time_s",
                format!(
                    "{} s is not a whole number of {TICK_MS} ms ticks",
                    config.sample_time_s
                ),
            ));
        }
        let command_ms = clock::to_ticks(self.latency);
        if command_ms >= control_period_ms {
            return Err(bad(
                "latency",
                format!(
                    "{command_ms} ms must be below the control period ({control_period_ms} ms)"
                ),
            ));
        }
        self.link
            .check()
            .map_err(|(name, reason)| bad(name, reason))?;
        let link_ms = clock::to_ticks(self.link.latency);
        let latency_ms = command_ms + 2 * link_ms;
        if latency_ms + self.link.max_hold_ms() >= control_period_ms {
            return Err(bad(
                "link.latency",
                format!(
                    "the command latency ({command_ms} ms), twice the link latency ({link_ms} ms) \
                     and the longest hold-back ({} ms) must add up to less than the control \
                     period ({control_period_ms} ms)",
                    self.link.max_hold_ms()
                ),
            ));
        }
        for f in &self.traffic_faults {
            f.check().map_err(|(name, reason)| bad(name, reason))?;
        }
        if let Some(g) = &self.traffic_generator {
            g.check().map_err(|(name, reason)| bad(name, reason))?;
        }
        self.ground_station
            .check(self.autopilot)
            .map_err(|(name, reason)| bad(name, reason))?;
        if self.autopilot == Autopilot::Px4
            && modes::custom_mode(Autopilot::Px4, self.px4_offboard_loss_mode).is_none()
        {
            return Err(bad("px4_offboard_loss_mode", "not a PX4 mode".into()));
        }
        outage::Schedule::check(&self.outages, self.reboot_at_s)
            .map_err(|(name, reason)| bad(name, reason))?;
        self.wind
            .check()
            .map_err(|(name, reason)| bad(name, reason))?;
        if self.lockstep_grace.is_zero() {
            return Err(bad("lockstep_grace", "must be positive".into()));
        }
        if let Some(k) = self.speedup
            && !(k.is_finite() && k >= 0.0)
        {
            return Err(bad("speedup", format!("{k} is not a finite factor >= 0")));
        }
        if !(0.0..=1.0).contains(&self.adsb_loss) {
            return Err(bad(
                "adsb_loss",
                format!("{} is not a probability", self.adsb_loss),
            ));
        }
        if !(self.adsb_noise_m.is_finite() && self.adsb_noise_m >= 0.0) {
            return Err(bad(
                "adsb_noise_m",
                format!("{} is not a distance >= 0", self.adsb_noise_m),
            ));
        }
        Ok(Timing {
            control_period_ms,
            latency_ms,
            adsb_latency_ms: clock::to_ticks(self.adsb_latency),
            duration_ms: (self.encounter.duration_s * 1000.0).ceil() as u64,
            tail_ms: self.mission_tail.map(clock::to_ticks),
        })
    }
}

/// Why the simulator could not run.
#[derive(Debug, Error)]
pub enum SitlError {
    /// An option is out of range.
    #[error("bad simulator option {name}: {reason}")]
    Option {
        /// The option.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The encounter or its controller settings are invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// A position cannot be converted (an origin or point off the Earth).
    #[error("encounter geometry: {0}")]
    Geo(#[from] crate::geo::GeoError),
    /// An intruder's route has no path.
    #[error("intruder {id}: {source}")]
    Route {
        /// The intruder.
        id: String,
        /// What failed.
        source: crate::prediction::PredictionError,
    },
    /// The own mission has no path.
    #[error("own mission: {0}")]
    Mission(#[from] crate::dubins::DubinsError),
    /// The link cannot be opened.
    #[error(transparent)]
    Link(#[from] crate::link::LinkError),
    /// The tlog cannot be created.
    #[error(transparent)]
    Tlog(#[from] crate::tlog::TlogError),
}

/// A simulator with its link open, not yet running: lets a caller learn the
/// bound address (`udpin:127.0.0.1:0`) before the run starts.
pub struct Sitl {
    engine: engine::Engine,
}

impl std::fmt::Debug for Sitl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sitl")
            .field("local_addr", &self.local_addr())
            .finish_non_exhaustive()
    }
}

impl Sitl {
    /// Checks `options`, builds the models and opens the link and the tlog.
    pub async fn bind(options: SitlOptions) -> Result<Sitl, SitlError> {
        Ok(Sitl {
            engine: engine::Engine::new(options).await?,
        })
    }

    /// Checks `options` and builds the models on `link`, already open: the
    /// simulator's end of [`crate::link::Link::memory_pair`] for an
    /// in-process flight. The link's identity should be the autopilot's
    /// ([`AUTOPILOT_SYSTEM_ID`] / [`AUTOPILOT_COMPONENT_ID`]) and its signing
    /// `options.signing`.
    pub fn on_link(options: SitlOptions, link: crate::link::Link) -> Result<Sitl, SitlError> {
        Ok(Sitl {
            engine: engine::Engine::on_link(options, link)?,
        })
    }

    /// The link options the simulator speaks with: the autopilot's ids and
    /// `signing`.
    pub fn link_options(signing: Option<Signing>) -> crate::link::LinkOptions {
        crate::link::LinkOptions {
            signing,
            ..crate::link::LinkOptions::new(crate::link::Identity {
                system_id: AUTOPILOT_SYSTEM_ID,
                component_id: AUTOPILOT_COMPONENT_ID,
            })
        }
    }

    /// The local address of the link's socket (UDP, `tcpin`).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.engine.local_addr()
    }

    /// Runs until the mission is complete (plus the tail), the encounter's
    /// duration has passed, or `shutdown` completes; then closes the tlog and
    /// returns the report. Errors on the link during the run are logged and
    /// counted, never fatal.
    pub async fn run<F>(self, shutdown: F) -> Result<SitlReport, SitlError>
    where
        F: Future + Send,
    {
        Ok(self.engine.run(shutdown).await)
    }
}

/// [`Sitl::bind`] then [`Sitl::run`].
pub async fn run_sitl<F>(options: SitlOptions, shutdown: F) -> Result<SitlReport, SitlError>
where
    F: Future + Send,
{
    Sitl::bind(options).await?.run(shutdown).await
}
