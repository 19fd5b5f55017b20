//! The daemon's configuration: one TOML file (`config/intentcas.toml`).
//!
//! Five sections, every key optional with the paper's value (or, where the
//! paper says nothing, a documented choice) as its default:
//!
//! | section | type | what |
//! | --- | --- | --- |
//! | `[controller]` | [`ControllerConfig`] | MPC: sample time, horizons, branches, weights, rho, SCP settings, variant |
//! | `[ownship]` | [`OwnshipConfig`] | the own aircraft's speed and turn-rate limits |
//! | `[traffic]` | [`TrafficConfig`] | what is assumed of traffic and which tracks are kept |
//! | `[link]` | [`LinkConfig`] | the MAVLink connection, ids, autopilot flavour, signing |
//! | `[guidance]` | [`GuidanceConfig`] | when to engage and hand back, setpoint rate |
//!
//! Units: keys name their unit (`_s`, `_m`, `_mps`, `_dps`, `_hz`, `_ms`);
//! degrees appear only in the file, the accessors give SI units and radians.
//!
//! Errors are [`ConfigError`]s of one line that name the file, the line and
//! column where the text says them, and the key (`controller.horizon`,
//! `intruder[1].speed_mps`). The same type and the same TOML reader serve the
//! encounter files in [`crate::encounter`]: both are the project's TOML files
//! and fail the same ways.
//!
//! Limitations: a key's value is checked on its own and against the keys it
//! constrains (horizons, speed bounds), not against the aircraft it will fly;
//! nothing stops a configuration that is valid but unwise (a 1000 m rho).

use crate::model::{INTRUDER_LIMITS, Limits, OWNSHIP_LIMITS};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::net::SocketAddr;
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;
use thiserror::Error;

/// Default sample time `t_e`, s (paper).
pub const DEFAULT_SAMPLE_TIME_S: f64 = 1.0;
/// Default prediction horizon `N`, steps (paper).
pub const DEFAULT_HORIZON: usize = 30;
/// Default robust horizon `N_r`, steps (paper).
pub const DEFAULT_ROBUST_HORIZON: usize = 3;
/// Default branches per robust step `m` (paper: `{u_min, nominal, u_max}`).
pub const DEFAULT_BRANCHES: usize = 3;
/// Default stage weight `Q` on the (x, y, heading) error.
pub const DEFAULT_Q_DIAG: [f64; 3] = [1e-3, 1e-3, 0.0];
/// Default terminal weight `Q_f` on the (x, y, heading) error.
pub const DEFAULT_QF_DIAG: [f64; 3] = [1e-2, 1e-2, 0.0];
/// Default weight `R` on turn-rate changes `(u_k - u_{k-1})^2`.
pub const DEFAULT_R: f64 = 100.0;
/// Default minimum horizontal separation `rho`, m.
pub const DEFAULT_RHO_M: f64 = 150.0;
/// Default wall-clock budget of one MPC solve, ms.
pub const DEFAULT_SOLVE_BUDGET_MS: u64 = 250;
/// Default cap on sequential-convex-programming iterations per solve.
pub const DEFAULT_MAX_SCP_ITERATIONS: usize = 15;
/// Default extra margin on the linearised separation half-planes beyond rho, m.
pub const DEFAULT_SEPARATION_MARGIN_M: f64 = 0.5;
/// Default: also try a cold start round the other side of each intruder.
pub const DEFAULT_TRY_BOTH_SIDES: bool = true;
/// Default SCP trust region on speed, m/s.
pub const DEFAULT_TRUST_REGION_SPEED_MPS: f64 = 1.5;
/// Default SCP trust region on turn rate, deg/s.
pub const DEFAULT_TRUST_REGION_TURN_RATE_DPS: f64 = 3.0;
/// Default exact-penalty weight on separation slack.
pub const DEFAULT_PENALTY_WEIGHT: f64 = 1e3;
/// Most scenarios `branches^robust_horizon` the controller accepts (`3^6`).
pub const MAX_SCENARIOS: usize = 729;

/// Default own speed range `[min, max]`, m/s (paper).
pub const DEFAULT_OWNSHIP_SPEED_MPS: [f64; 2] =
    [OWNSHIP_LIMITS.speed_min, OWNSHIP_LIMITS.speed_max];
/// Default own turn-rate bound, deg/s (paper: 0.1 rad/s).
pub const DEFAULT_OWNSHIP_TURN_RATE_MAX_DPS: f64 = OWNSHIP_LIMITS.turn_rate_max.to_degrees();

/// Default speed assumed for traffic whose report carries none, m/s (paper).
pub const DEFAULT_ASSUMED_SPEED_MPS: f64 = INTRUDER_LIMITS.speed_max;
/// Default turn-rate bound assumed for traffic, deg/s (paper: 0.07 rad/s).
pub const DEFAULT_ASSUMED_TURN_RATE_MAX_DPS: f64 = INTRUDER_LIMITS.turn_rate_max.to_degrees();
/// Default vertical band: traffic further above or below is ignored, m.
pub const DEFAULT_VERTICAL_BAND_M: f64 = 300.0;
/// Default age after which a track without reports is dropped, s.
pub const DEFAULT_TRACK_TIMEOUT_S: f64 = 10.0;
/// Default number of nearest tracks that enter the MPC.
pub const DEFAULT_MAX_THREATS: usize = 5;
/// Default speed above which a traffic report is implausible, m/s.
pub const DEFAULT_SPEED_CEILING_MPS: f64 = 150.0;
/// Default bound of the turn-rate disturbance on traffic, deg/s (paper).
pub const DEFAULT_DISTURBANCE_DPS: f64 = 0.5;
/// Default cap on the mission items downloaded from one traffic system:
/// more than either autopilot stores on a typical board (ArduPilot about 700
/// without SD-card mission storage, PX4 500: dataman `NUM_MISSIONS_SUPPORTED`
/// on NuttX), so a real mission is whole and a forged `MISSION_COUNT` of
/// 65 535 costs 1000 items.
pub const DEFAULT_MAX_MISSION_ITEMS: usize = 1_000;
/// Default cap on the mission items of all traffic systems together: eight
/// whole missions at the per-system cap, about half a megabyte.
pub const DEFAULT_MAX_MISSION_ITEMS_TOTAL: usize = 8_000;

/// Default MAVLink connection string.
pub const DEFAULT_CONNECT: &str = "udpin:0.0.0.0:14550";
/// Default own MAVLink system id (companions share the autopilot's).
pub const DEFAULT_SYSTEM_ID: u8 = 1;
/// Default own MAVLink component id (`MAV_COMP_ID_ONBOARD_COMPUTER`).
pub const DEFAULT_COMPONENT_ID: u8 = 191;
/// Default autopilot system id.
pub const DEFAULT_AUTOPILOT_SYSTEM_ID: u8 = 1;
/// Default autopilot component id (`MAV_COMP_ID_AUTOPILOT1`).
pub const DEFAULT_AUTOPILOT_COMPONENT_ID: u8 = 1;
/// Default own heartbeat rate, Hz (MAVLink's convention).
pub const DEFAULT_HEARTBEAT_HZ: f64 = 1.0;
/// Default time to wait for a mission-protocol reply before retrying, s.
pub const DEFAULT_MISSION_TIMEOUT_S: f64 = 1.5;
/// Default retries of one mission-protocol request.
pub const DEFAULT_MISSION_RETRIES: u32 = 5;
/// Name of the signing timestamp file in the state directory, the default
/// of `link.signing_timestamp_file`.
pub const DEFAULT_SIGNING_TIMESTAMP_FILE: &str = "signing-timestamp";
/// Connection-string schemes the `mavlink` crate opens.
pub const CONNECTION_SCHEMES: [&str; 7] = [
    "udpin:",
    "udpout:",
    "udpbcast:",
    "tcpin:",
    "tcpout:",
    "serial:",
    "file:",
];

/// Default distance beyond rho at which a scenario counts as a conflict, m.
pub const DEFAULT_CONFLICT_MARGIN_M: f64 = 50.0;
/// Default control steps clear of conflict before handing back to the mission.
pub const DEFAULT_CLEAR_STEPS: usize = 5;
/// Default setpoint stream rate, Hz.
pub const DEFAULT_SETPOINT_RATE_HZ: f64 = 10.0;
/// Slowest setpoint stream accepted, Hz: PX4 leaves OFFBOARD below 2 Hz, and
/// 5 Hz leaves room for lost packets.
pub const MIN_SETPOINT_RATE_HZ: f64 = 5.0;
/// Default `guidance.failsafe_after_s`: how long the setpoint stream may
/// stop while we hold control before the aircraft is handed to the failsafe.
/// Two seconds, so that with the autopilot's mode-change latency (a heartbeat
/// or two at 1 Hz) the aircraft is never left in GUIDED / OFFBOARD without
/// setpoints for more than [`MAX_UNATTENDED_S`]; under ArduCopter's
/// `GUID_TIMEOUT` (3 s), after which it stops and hovers in GUIDED.
pub const DEFAULT_FAILSAFE_AFTER_S: f64 = 2.0;
/// The longest the daemon may leave the aircraft in GUIDED / OFFBOARD without
/// setpoints, s: `guidance.failsafe_after_s` is refused above this less the
/// time a mode change takes to show.
pub const MAX_UNATTENDED_S: f64 = 5.0;
/// Time a commanded mode change takes to show in two heartbeats at 1 Hz, s.
pub const MODE_CHANGE_SHOWS_S: f64 = 2.0;

/// An unusable configuration or encounter file, as one line of text.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Read {
        /// The file.
        file: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The text is not TOML or does not fit the schema: a syntax error, an
    /// unknown or missing key, a value of the wrong type.
    #[error("{location}: {message}")]
    Parse {
        /// `file:line:column`.
        location: String,
        /// The key, when the error is about one.
        key: Option<String>,
        /// What is wrong, naming the key.
        message: String,
    },
    /// A value parsed but cannot be used.
    #[error("{}{message}", file_prefix(.file))]
    Invalid {
        /// The file, when known.
        file: Option<String>,
        /// The key, e.g. `controller.horizon`.
        key: String,
        /// What is wrong, naming the key.
        message: String,
    },
}

fn file_prefix(file: &Option<String>) -> String {
    file.as_ref().map(|f| format!("{f}: ")).unwrap_or_default()
}

impl ConfigError {
    /// The key the error is about, when there is one.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Read { .. } => None,
            ConfigError::Parse { key, .. } => key.as_deref(),
            ConfigError::Invalid { key, .. } => Some(key),
        }
    }

    /// The same error, said of `file` (a validation error carries no file of
    /// its own; an error that names a file already keeps it).
    pub fn in_file(self, file: &str) -> Self {
        match self {
            ConfigError::Invalid {
                file: None,
                key,
                message,
            } => ConfigError::Invalid {
                file: Some(file.to_owned()),
                key,
                message,
            },
            other => other,
        }
    }

    /// A validation error about `key`.
    pub(crate) fn invalid(key: impl Into<String>, message: impl fmt::Display) -> Self {
        ConfigError::Invalid {
            file: None,
            key: key.into(),
            message: one_line(&message.to_string()),
        }
    }
}

/// Collapse every run of whitespace (newlines included) into one space.
fn one_line(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Parse `text` as a `T`, with errors of one line naming `file`, the line and
/// column, and the key.
pub(crate) fn parse_toml<T: DeserializeOwned>(text: &str, file: &str) -> Result<T, ConfigError> {
    let de = toml::Deserializer::parse(text).map_err(|e| {
        let mut message = one_line(e.message());
        // The parser says "duplicate key" without saying which: quote the text.
        let quoted = e.span().and_then(|span| text.get(span));
        if let Some(quoted) = quoted.filter(|q| !q.is_empty() && q.len() <= 40 && !q.contains('\n'))
        {
            message = format!("{message} (at `{quoted}`)");
        }
        ConfigError::Parse {
            location: location(text, file, e.span()),
            key: None,
            message,
        }
    })?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let (key, message) = schema_message(None, &path, inner.message());
        ConfigError::Parse {
            location: location(text, file, inner.span()),
            key: Some(key),
            message,
        }
    })
}

/// The file's name for errors and its text.
pub(crate) fn read_file(path: &Path) -> Result<(String, String), ConfigError> {
    let file = path.display().to_string();
    match std::fs::read_to_string(path) {
        Ok(text) => Ok((file, text)),
        Err(source) => Err(ConfigError::Read { file, source }),
    }
}

/// `file:line:column` of a byte offset, or just `file` without one.
fn location(text: &str, file: &str, span: Option<std::ops::Range<usize>>) -> String {
    let Some(start) = span.map(|s| s.start.min(text.len())) else {
        return file.to_owned();
    };
    let before = text.get(..start).unwrap_or(text);
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    format!("{file}:{line}:{column}")
}

/// The full key and a one-line message for a serde error at `path`, e.g.
/// (`ownship.mission`, "missing required key ownship.mission").
fn schema_message(prefix: Option<&str>, path: &str, message: &str) -> (String, String) {
    let join = |a: &str, b: &str| match (a.is_empty() || a == ".", b.is_empty()) {
        (true, _) => b.to_owned(),
        (false, true) => a.to_owned(),
        (false, false) => format!("{a}.{b}"),
    };
    let path = join(prefix.unwrap_or(""), path);
    let message = one_line(message);
    let missing = message
        .strip_prefix("missing field `")
        .and_then(|rest| rest.strip_suffix('`'));
    if let Some(field) = missing {
        let key = join(&path, field);
        let text = format!("missing required key {key}");
        return (key, text);
    }
    let unknown = message
        .strip_prefix("unknown field `")
        .and_then(|rest| rest.split_once(", expected "));
    if let Some((_, expected)) = unknown {
        let text = format!("unknown key {path} (expected {expected})");
        return (path, text);
    }
    let key = if path.is_empty() {
        "(top level)".to_owned()
    } else {
        path
    };
    let text = format!("{key}: {message}");
    (key, text)
}

/// Require a finite number.
pub(crate) fn check_finite(key: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            key,
            format!("{key} must be a finite number (got {value})"),
        ))
    }
}

/// Require a finite number `> 0`.
pub(crate) fn check_positive(key: &str, value: f64) -> Result<(), ConfigError> {
    check_finite(key, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            key,
            format!("{key} must be > 0 (got {value})"),
        ))
    }
}

/// Require a finite number `>= 0`.
pub(crate) fn check_non_negative(key: &str, value: f64) -> Result<(), ConfigError> {
    check_finite(key, value)?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            key,
            format!("{key} must be >= 0 (got {value})"),
        ))
    }
}

/// Require a speed range `[min, max]` with `0 < min <= max`.
pub(crate) fn check_speed_range(key: &str, range: [f64; 2]) -> Result<(), ConfigError> {
    let [min, max] = range;
    check_finite(key, min)?;
    check_finite(key, max)?;
    if min > max {
        return Err(ConfigError::invalid(
            key,
            format!("{key} min > max ({min} > {max})"),
        ));
    }
    if min <= 0.0 {
        return Err(ConfigError::invalid(
            key,
            format!("{key} min must be > 0 (got {min}): the model flies forward and cannot stop"),
        ));
    }
    Ok(())
}

/// A name that matches none of an enum's spellings.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown {kind} `{name}` (expected one of: {expected})")]
pub struct UnknownNameError {
    /// What was being named (`variant`, `autopilot`).
    pub kind: &'static str,
    /// The name given.
    pub name: String,
    /// The accepted names, comma-separated.
    pub expected: String,
}

pub(crate) fn parse_name<T: Copy>(
    kind: &'static str,
    name: &str,
    all: &[T],
    spell: fn(T) -> &'static str,
) -> Result<T, UnknownNameError> {
    all.iter()
        .copied()
        .find(|&v| spell(v) == name)
        .ok_or_else(|| UnknownNameError {
            kind,
            name: name.to_owned(),
            expected: all.iter().map(|&v| spell(v)).collect::<Vec<_>>().join(", "),
        })
}

/// Which controller flies: the variants the paper compares.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, Serialize, Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Scenario tree over the intruder's intent (`M = m^N_r`): the paper's method.
    #[default]
    Tree,
    /// Nominal intent only (`M = 1`).
    Classic,
    /// Straight-line prediction of every intruder, ignoring shared intent.
    NoIntent,
    /// No avoidance: fly the nominal path.
    None,
    /// Baseline in the manner of ArduPilot's ADS-B avoidance: fly perpendicular
    /// to the threat's velocity while it is a high threat, then resume.
    Perpendicular,
}

impl Variant {
    /// Every variant: the paper's three, no avoidance, and the baseline.
    pub const ALL: [Variant; 5] = [
        Variant::Tree,
        Variant::Classic,
        Variant::NoIntent,
        Variant::None,
        Variant::Perpendicular,
    ];

    /// True for the variants that solve the MPC.
    pub const fn uses_mpc(self) -> bool {
        matches!(self, Variant::Tree | Variant::Classic | Variant::NoIntent)
    }

    /// The name used in files and on the command line.
    pub const fn as_str(self) -> &'static str {
        match self {
            Variant::Tree => "tree",
            Variant::Classic => "classic",
            Variant::NoIntent => "no-intent",
            Variant::None => "none",
            Variant::Perpendicular => "perpendicular",
        }
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Variant {
    type Err = UnknownNameError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        parse_name("variant", s, &Variant::ALL, Variant::as_str)
    }
}

/// The MPC and its solver (`[controller]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    /// Sample time `t_e`, s.
    pub sample_time_s: f64,
    /// Prediction horizon `N`, steps.
    pub horizon: usize,
    /// Robust horizon `N_r`, steps over which the intruder's inputs branch.
    pub robust_horizon: usize,
    /// Branches per robust step `m`.
    pub branches: usize,
    /// Stage weight `Q` on the (x, y, heading) error.
    pub q_diag: [f64; 3],
    /// Terminal weight `Q_f` on the (x, y, heading) error.
    pub qf_diag: [f64; 3],
    /// Weight `R` on `(u_k - u_{k-1})^2`.
    pub r: f64,
    /// Minimum horizontal separation `rho`, m.
    pub rho_m: f64,
    /// Which controller flies.
    pub variant: Variant,
    /// Wall-clock budget of one solve, ms.
    pub solve_budget_ms: u64,
    /// Cap on SCP iterations per solve.
    pub max_scp_iterations: usize,
    /// Extra margin on the linearised half-planes beyond rho, m.
    pub separation_margin_m: f64,
    /// Also try a cold start round the other side of each intruder.
    pub try_both_sides: bool,
    /// SCP trust region on speed, m/s.
    pub trust_region_speed_mps: f64,
    /// SCP trust region on turn rate, deg/s.
    pub trust_region_turn_rate_dps: f64,
    /// Exact-penalty weight on separation slack.
    pub penalty_weight: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            sample_time_s: DEFAULT_SAMPLE_TIME_S,
            horizon: DEFAULT_HORIZON,
            robust_horizon: DEFAULT_ROBUST_HORIZON,
            branches: DEFAULT_BRANCHES,
            q_diag: DEFAULT_Q_DIAG,
            qf_diag: DEFAULT_QF_DIAG,
            r: DEFAULT_R,
            rho_m: DEFAULT_RHO_M,
            variant: Variant::default(),
            solve_budget_ms: DEFAULT_SOLVE_BUDGET_MS,
            max_scp_iterations: DEFAULT_MAX_SCP_ITERATIONS,
            separation_margin_m: DEFAULT_SEPARATION_MARGIN_M,
            try_both_sides: DEFAULT_TRY_BOTH_SIDES,
            trust_region_speed_mps: DEFAULT_TRUST_REGION_SPEED_MPS,
            trust_region_turn_rate_dps: DEFAULT_TRUST_REGION_TURN_RATE_DPS,
            penalty_weight: DEFAULT_PENALTY_WEIGHT,
        }
    }
}

impl ControllerConfig {
    /// Check every value; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_positive("controller.sample_time_s", self.sample_time_s)?;
        if self.horizon == 0 {
            return Err(ConfigError::invalid(
                "controller.horizon",
                "controller.horizon must be >= 1",
            ));
        }
        if self.horizon < self.robust_horizon {
            return Err(ConfigError::invalid(
                "controller.horizon",
                format!(
                    "controller.horizon must be >= controller.robust_horizon ({} < {})",
                    self.horizon, self.robust_horizon
                ),
            ));
        }
        // Symmetric branch sets keep the nominal input as a branch; two
        // branches are the two extremes alone.
        if self.branches == 0 || (self.branches > 2 && self.branches % 2 == 0) {
            return Err(ConfigError::invalid(
                "controller.branches",
                format!(
                    "controller.branches must be 1, 2 or odd (3, 5, ...) (got {})",
                    self.branches
                ),
            ));
        }
        if self.scenario_count().is_none_or(|m| m > MAX_SCENARIOS) {
            return Err(ConfigError::invalid(
                "controller.robust_horizon",
                format!(
                    "controller.robust_horizon too large: branches^robust_horizon = {}^{} exceeds {MAX_SCENARIOS} scenarios",
                    self.branches, self.robust_horizon
                ),
            ));
        }
        for (i, &q) in self.q_diag.iter().enumerate() {
            check_non_negative(&format!("controller.q_diag[{i}]"), q)?;
        }
        for (i, &q) in self.qf_diag.iter().enumerate() {
            check_non_negative(&format!("controller.qf_diag[{i}]"), q)?;
        }
        check_non_negative("controller.r", self.r)?;
        check_positive("controller.rho_m", self.rho_m)?;
        if self.solve_budget_ms == 0 {
            return Err(ConfigError::invalid(
                "controller.solve_budget_ms",
                "controller.solve_budget_ms must be > 0",
            ));
        }
        if self.max_scp_iterations == 0 {
            return Err(ConfigError::invalid(
                "controller.max_scp_iterations",
                "controller.max_scp_iterations must be >= 1",
            ));
        }
        check_non_negative("controller.separation_margin_m", self.separation_margin_m)?;
        check_positive(
            "controller.trust_region_speed_mps",
            self.trust_region_speed_mps,
        )?;
        check_positive(
            "controller.trust_region_turn_rate_dps",
            self.trust_region_turn_rate_dps,
        )?;
        check_positive("controller.penalty_weight", self.penalty_weight)?;
        Ok(())
    }

    /// `branches^robust_horizon`, the scenario count `M` of the tree (`None`
    /// on overflow).
    pub fn scenario_count(&self) -> Option<usize> {
        u32::try_from(self.robust_horizon)
            .ok()
            .and_then(|n| self.branches.checked_pow(n))
    }

    /// The SCP trust region on turn rate, rad/s.
    pub fn trust_region_turn_rate(&self) -> f64 {
        self.trust_region_turn_rate_dps.to_radians()
    }

    /// The wall-clock budget of one solve.
    pub fn solve_budget(&self) -> Duration {
        Duration::from_millis(self.solve_budget_ms)
    }

    /// These settings with the keys of `table` (a possibly partial
    /// `[controller]` table, as an encounter file carries) laid over them,
    /// then validated. Unknown keys and wrong types are refused.
    pub fn with_overrides(&self, table: &toml::Table) -> Result<ControllerConfig, ConfigError> {
        let mut merged = toml::Table::try_from(self)
            .map_err(|e| ConfigError::invalid("controller", format!("controller: {e}")))?;
        merged.extend(table.iter().map(|(k, v)| (k.clone(), v.clone())));
        let overlaid: ControllerConfig = serde_path_to_error::deserialize(merged).map_err(|e| {
            let path = e.path().to_string();
            let (key, message) =
                schema_message(Some("controller"), &path, e.into_inner().message());
            ConfigError::Invalid {
                file: None,
                key,
                message,
            }
        })?;
        overlaid.validate()?;
        Ok(overlaid)
    }
}

/// The own aircraft's limits (`[ownship]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OwnshipConfig {
    /// Allowed linear speed `[min, max]`, m/s.
    pub speed_mps: [f64; 2],
    /// Turn-rate bound `|u| <=`, deg/s.
    pub turn_rate_max_dps: f64,
}

impl Default for OwnshipConfig {
    fn default() -> Self {
        Self {
            speed_mps: DEFAULT_OWNSHIP_SPEED_MPS,
            turn_rate_max_dps: DEFAULT_OWNSHIP_TURN_RATE_MAX_DPS,
        }
    }
}

impl OwnshipConfig {
    /// Check every value; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_speed_range("ownship.speed_mps", self.speed_mps)?;
        check_positive("ownship.turn_rate_max_dps", self.turn_rate_max_dps)
    }

    /// The limits in SI units (rad/s).
    pub fn limits(&self) -> Limits {
        Limits {
            speed_min: self.speed_mps[0],
            speed_max: self.speed_mps[1],
            turn_rate_max: self.turn_rate_max_dps.to_radians(),
        }
    }
}

/// What is assumed of traffic and which tracks are kept (`[traffic]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrafficConfig {
    /// Speed assumed when a report carries none, m/s.
    pub assumed_speed_mps: f64,
    /// Turn-rate bound assumed for every intruder, deg/s.
    pub assumed_turn_rate_max_dps: f64,
    /// Traffic further above or below the own aircraft is ignored, m.
    pub vertical_band_m: f64,
    /// A track without reports for this long is dropped, s.
    pub track_timeout_s: f64,
    /// How many of the nearest tracks enter the MPC.
    pub max_threats: usize,
    /// Reports faster than this are implausible and dropped, m/s.
    pub speed_ceiling_mps: f64,
    /// Bound of the turn-rate disturbance on traffic, deg/s.
    pub disturbance_dps: f64,
    /// The own transponder's 24-bit ICAO address: ADS-B reports carrying it
    /// are the own aircraft heard through its own receiver, not traffic (as
    /// ArduPilot's `ADSB_ICAO_ID`). Unset: no report is taken for our own.
    pub own_icao: Option<u32>,
    /// Who may be traffic: a traffic message is taken only from a sender
    /// whose system id or endpoint is listed. Empty: anyone.
    pub sources: Vec<TrafficSource>,
    /// Most mission items downloaded from one traffic system: a longer
    /// mission is downloaded up to this many (its first items).
    pub max_mission_items: usize,
    /// Most mission items of all traffic systems together, downloads in
    /// progress included: beyond it the mission completed longest ago
    /// gives way.
    pub max_mission_items_total: usize,
}

/// One entry of `traffic.sources`: a MAVLink system id (a TOML integer) or
/// a UDP endpoint (a string `"IP:PORT"`, the sender's address as the link
/// sees it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(
    untagged,
    expecting = "a system id (an integer from 1 to 255) or an endpoint (a string \"IP:PORT\")"
)]
pub enum TrafficSource {
    /// Every sender with this MAVLink system id, wherever it is.
    System(u8),
    /// Every sender at this address and port, whatever ids it claims.
    Endpoint(SocketAddr),
}

impl TrafficSource {
    /// Whether a message from `system_id` that arrived from `from` (`None`:
    /// not known, as in a replay or on a serial link) is this source's.
    pub fn matches(&self, system_id: u32, from: Option<SocketAddr>) -> bool {
        match *self {
            TrafficSource::System(id) => u32::from(id) == system_id,
            // A dual-stack socket reports IPv4 senders as IPv4-mapped IPv6.
            TrafficSource::Endpoint(addr) => from.is_some_and(|f| {
                f.port() == addr.port() && f.ip().to_canonical() == addr.ip().to_canonical()
            }),
        }
    }
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            assumed_speed_mps: DEFAULT_ASSUMED_SPEED_MPS,
            assumed_turn_rate_max_dps: DEFAULT_ASSUMED_TURN_RATE_MAX_DPS,
            vertical_band_m: DEFAULT_VERTICAL_BAND_M,
            track_timeout_s: DEFAULT_TRACK_TIMEOUT_S,
            max_threats: DEFAULT_MAX_THREATS,
            speed_ceiling_mps: DEFAULT_SPEED_CEILING_MPS,
            disturbance_dps: DEFAULT_DISTURBANCE_DPS,
            own_icao: None,
            sources: Vec::new(),
            max_mission_items: DEFAULT_MAX_MISSION_ITEMS,
            max_mission_items_total: DEFAULT_MAX_MISSION_ITEMS_TOTAL,
        }
    }
}

impl TrafficConfig {
    /// Check every value; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_positive("traffic.assumed_speed_mps", self.assumed_speed_mps)?;
        check_positive(
            "traffic.assumed_turn_rate_max_dps",
            self.assumed_turn_rate_max_dps,
        )?;
        check_positive("traffic.vertical_band_m", self.vertical_band_m)?;
        check_positive("traffic.track_timeout_s", self.track_timeout_s)?;
        if self.max_threats == 0 {
            return Err(ConfigError::invalid(
                "traffic.max_threats",
                "traffic.max_threats must be >= 1",
            ));
        }
        check_positive("traffic.speed_ceiling_mps", self.speed_ceiling_mps)?;
        if self.speed_ceiling_mps < self.assumed_speed_mps {
            return Err(ConfigError::invalid(
                "traffic.speed_ceiling_mps",
                format!(
                    "traffic.speed_ceiling_mps must be >= traffic.assumed_speed_mps ({} < {})",
                    self.speed_ceiling_mps, self.assumed_speed_mps
                ),
            ));
        }
        if let Some(icao) = self.own_icao
            && !(1..=0xFF_FFFF).contains(&icao)
        {
            return Err(ConfigError::invalid(
                "traffic.own_icao",
                format!(
                    "traffic.own_icao must be a 24-bit address from 0x000001 to 0xFFFFFF (got {icao:#x})"
                ),
            ));
        }
        for source in &self.sources {
            match source {
                TrafficSource::System(0) => {
                    return Err(ConfigError::invalid(
                        "traffic.sources",
                        "traffic.sources: system id 0 is no MAVLink system (1 to 255)",
                    ));
                }
                TrafficSource::Endpoint(addr) if addr.port() == 0 => {
                    return Err(ConfigError::invalid(
                        "traffic.sources",
                        format!("traffic.sources: endpoint {addr} has port 0, which no sender has"),
                    ));
                }
                _ => {}
            }
        }
        if self.max_mission_items == 0 {
            return Err(ConfigError::invalid(
                "traffic.max_mission_items",
                "traffic.max_mission_items must be >= 1",
            ));
        }
        if self.max_mission_items_total < self.max_mission_items {
            return Err(ConfigError::invalid(
                "traffic.max_mission_items_total",
                format!(
                    "traffic.max_mission_items_total must be >= traffic.max_mission_items ({} < {})",
                    self.max_mission_items_total, self.max_mission_items
                ),
            ));
        }
        check_non_negative("traffic.disturbance_dps", self.disturbance_dps)
    }

    /// Whether a traffic message from `system_id` that arrived from `from`
    /// may be taken (see [`TrafficConfig::sources`]).
    pub fn accepts(&self, system_id: u32, from: Option<SocketAddr>) -> bool {
        self.sources.is_empty() || self.sources.iter().any(|s| s.matches(system_id, from))
    }

    /// The limits assumed for an intruder of unknown speed (rad/s inside).
    pub fn assumed_limits(&self) -> Limits {
        Limits {
            speed_min: self.assumed_speed_mps,
            speed_max: self.assumed_speed_mps,
            turn_rate_max: self.assumed_turn_rate_max_dps.to_radians(),
        }
    }

    /// The turn-rate disturbance bound, rad/s.
    pub fn disturbance(&self) -> f64 {
        self.disturbance_dps.to_radians()
    }

    /// The track timeout.
    pub fn track_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.track_timeout_s)
    }
}

/// Which autopilot is on the other end, for its mode names and numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Autopilot {
    /// ArduPilot ArduCopter (GUIDED / AUTO).
    #[default]
    ArdupilotCopter,
    /// ArduPilot ArduPlane (GUIDED / AUTO).
    ArdupilotPlane,
    /// PX4 (OFFBOARD / MISSION).
    Px4,
}

impl Autopilot {
    /// Every autopilot.
    pub const ALL: [Autopilot; 3] = [
        Autopilot::ArdupilotCopter,
        Autopilot::ArdupilotPlane,
        Autopilot::Px4,
    ];

    /// The name used in files and on the command line.
    pub const fn as_str(self) -> &'static str {
        match self {
            Autopilot::ArdupilotCopter => "ardupilot-copter",
            Autopilot::ArdupilotPlane => "ardupilot-plane",
            Autopilot::Px4 => "px4",
        }
    }
}

impl fmt::Display for Autopilot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Autopilot {
    type Err = UnknownNameError;

    /// Also `copter` and `plane`, the short names `evaluate --autopilot`
    /// takes.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "copter" => Ok(Autopilot::ArdupilotCopter),
            "plane" => Ok(Autopilot::ArdupilotPlane),
            _ => parse_name("autopilot", s, &Autopilot::ALL, Autopilot::as_str),
        }
    }
}

/// The MAVLink connection (`[link]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkConfig {
    /// Connection string as the `mavlink` crate takes it.
    pub connect: String,
    /// Our own system id.
    pub system_id: u8,
    /// Our own component id.
    pub component_id: u8,
    /// The autopilot's system id.
    pub autopilot_system_id: u8,
    /// The autopilot's component id.
    pub autopilot_component_id: u8,
    /// Which autopilot flies.
    pub autopilot: Autopilot,
    /// Own heartbeat rate, Hz.
    pub heartbeat_hz: f64,
    /// Wait for a mission-protocol reply before retrying, s.
    pub mission_timeout_s: f64,
    /// Retries of one mission-protocol request.
    pub mission_retries: u32,
    /// The autopilot's UDP endpoint (`IP:PORT`, `udpin` only); unset: learned
    /// from the autopilot's first heartbeat.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub autopilot_endpoint: Option<String>,
    /// Further destinations of everything we send (`IP:PORT`, UDP links
    /// only), e.g. a ground station.
    pub outputs: Vec<String>,
    /// MAVLink 2 signing key: 32 bytes as 64 hex characters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub signing_key: Option<String>,
    /// A file holding the signing key as 64 hex characters (surrounding
    /// whitespace ignored), readable by its owner only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub signing_key_file: Option<std::path::PathBuf>,
    /// Where the outgoing signing timestamp is kept across restarts; unset:
    /// [`DEFAULT_SIGNING_TIMESTAMP_FILE`] in the state directory.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub signing_timestamp_file: Option<std::path::PathBuf>,
    /// Drop unsigned frames.
    pub require_signing: bool,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            connect: DEFAULT_CONNECT.to_owned(),
            system_id: DEFAULT_SYSTEM_ID,
            component_id: DEFAULT_COMPONENT_ID,
            autopilot_system_id: DEFAULT_AUTOPILOT_SYSTEM_ID,
            autopilot_component_id: DEFAULT_AUTOPILOT_COMPONENT_ID,
            autopilot: Autopilot::default(),
            heartbeat_hz: DEFAULT_HEARTBEAT_HZ,
            mission_timeout_s: DEFAULT_MISSION_TIMEOUT_S,
            mission_retries: DEFAULT_MISSION_RETRIES,
            autopilot_endpoint: None,
            outputs: Vec::new(),
            signing_key: None,
            signing_key_file: None,
            signing_timestamp_file: None,
            require_signing: false,
        }
    }
}

impl LinkConfig {
    /// Check every value; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_connect(&self.connect)?;
        for (key, id) in [
            ("link.system_id", self.system_id),
            ("link.component_id", self.component_id),
            ("link.autopilot_system_id", self.autopilot_system_id),
            ("link.autopilot_component_id", self.autopilot_component_id),
        ] {
            // 0 is MAVLink's broadcast address, never a sender's own.
            if id == 0 {
                return Err(ConfigError::invalid(
                    key,
                    format!("{key} must be within 1..=255 (got 0)"),
                ));
            }
        }
        check_positive("link.heartbeat_hz", self.heartbeat_hz)?;
        check_positive("link.mission_timeout_s", self.mission_timeout_s)?;
        self.autopilot_endpoint()?;
        self.outputs()?;
        self.signing_key_bytes()?;
        if self.require_signing && self.signing_key.is_none() && self.signing_key_file.is_none() {
            return Err(ConfigError::invalid(
                "link.require_signing",
                "link.require_signing = true needs link.signing_key or link.signing_key_file",
            ));
        }
        Ok(())
    }

    /// The configured autopilot endpoint, `None` when it is to be learned.
    pub fn autopilot_endpoint(&self) -> Result<Option<std::net::SocketAddr>, ConfigError> {
        let key = "link.autopilot_endpoint";
        let Some(text) = &self.autopilot_endpoint else {
            return Ok(None);
        };
        if !self.connect.starts_with("udpin:") {
            return Err(ConfigError::invalid(
                key,
                format!(
                    "{key} applies to udpin links only (link.connect is `{}`: a udpout \
                     link's autopilot is its destination, other links have one endpoint)",
                    self.connect
                ),
            ));
        }
        parse_endpoint(key, text).map(Some)
    }

    /// The extra outputs.
    pub fn outputs(&self) -> Result<Vec<std::net::SocketAddr>, ConfigError> {
        if !self.outputs.is_empty() && !self.connect.starts_with("udp") {
            return Err(ConfigError::invalid(
                "link.outputs",
                format!(
                    "link.outputs needs a udpin, udpout or udpbcast link (link.connect is `{}`)",
                    self.connect
                ),
            ));
        }
        self.outputs
            .iter()
            .enumerate()
            .map(|(i, text)| parse_endpoint(&format!("link.outputs[{i}]"), text))
            .collect()
    }

    /// The signing key as bytes, from `link.signing_key` or
    /// `link.signing_key_file`, or `None` without one.
    ///
    /// The key file must hold the 64 hex characters (whitespace around them
    /// is ignored) and must not be readable by group or others.
    pub fn signing_key_bytes(&self) -> Result<Option<[u8; 32]>, ConfigError> {
        match (&self.signing_key, &self.signing_key_file) {
            (Some(_), Some(_)) => Err(ConfigError::invalid(
                "link.signing_key_file",
                "link.signing_key and link.signing_key_file are both set: give one",
            )),
            (Some(hex), None) => parse_signing_key(hex).map(Some).map_err(|_| {
                ConfigError::invalid(
                    "link.signing_key",
                    format!(
                        "link.signing_key must be exactly 64 hex characters (got {} characters)",
                        hex.chars().count()
                    ),
                )
            }),
            (None, Some(path)) => read_signing_key_file(path).map(Some),
            (None, None) => Ok(None),
        }
    }

    /// The signing timestamp file in force: `link.signing_timestamp_file`,
    /// else [`DEFAULT_SIGNING_TIMESTAMP_FILE`] in `state_dir`; `None` without
    /// either.
    pub fn signing_timestamp_file(&self, state_dir: Option<&Path>) -> Option<std::path::PathBuf> {
        self.signing_timestamp_file
            .clone()
            .or_else(|| state_dir.map(|d| d.join(DEFAULT_SIGNING_TIMESTAMP_FILE)))
    }

    /// The heartbeat period.
    pub fn heartbeat_period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.heartbeat_hz)
    }

    /// The mission-protocol timeout.
    pub fn mission_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.mission_timeout_s)
    }
}

/// An `IP:PORT` endpoint.
fn parse_endpoint(key: &str, text: &str) -> Result<std::net::SocketAddr, ConfigError> {
    text.parse().map_err(|_| {
        ConfigError::invalid(
            key,
            format!("{key} `{text}` must be IP:PORT (e.g. 192.168.1.10:14550, no host names)"),
        )
    })
}

/// Reads a signing key file, refusing one that others may read.
fn read_signing_key_file(path: &Path) -> Result<[u8; 32], ConfigError> {
    let key = "link.signing_key_file";
    let shown = path.display();
    let meta = std::fs::metadata(path)
        .map_err(|e| ConfigError::invalid(key, format!("{key} {shown}: cannot read: {e}")))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(ConfigError::invalid(
                key,
                format!(
                    "{key} {shown} is readable by group or others (mode {mode:04o}): \
                     chmod 600 it, owned by the daemon's user"
                ),
            ));
        }
    }
    #[cfg(not(unix))]
    let _ = meta;
    let text = std::fs::read_to_string(path)
        .map_err(|e| ConfigError::invalid(key, format!("{key} {shown}: cannot read: {e}")))?;
    parse_signing_key(text.trim()).map_err(|_| {
        ConfigError::invalid(
            key,
            format!("{key} {shown} must hold exactly 64 hex characters"),
        )
    })
}

/// A MAVLink signing key that is not exactly 64 hex digits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("a signing key must be exactly 64 hex digits")]
pub struct BadSigningKey;

/// A 32-byte MAVLink signing key from its 64 hex digits, either case, with
/// nothing around them (no sign, no `0x`, no whitespace).
pub fn parse_signing_key(hex: &str) -> Result<[u8; 32], BadSigningKey> {
    let digits = hex.as_bytes();
    if digits.len() != 64 {
        return Err(BadSigningKey);
    }
    // Digit by digit: `u8::from_str_radix` on a pair would take a leading `+`.
    let nibble = |d: u8| char::from(d).to_digit(16).ok_or(BadSigningKey);
    let mut key = [0u8; 32];
    for (byte, pair) in key.iter_mut().zip(digits.chunks_exact(2)) {
        *byte = ((nibble(pair[0])? << 4) | nibble(pair[1])?) as u8;
    }
    Ok(key)
}

/// Refuse a connection string the `mavlink` crate would not open.
pub fn check_connect(connect: &str) -> Result<(), ConfigError> {
    let key = "link.connect";
    match CONNECTION_SCHEMES
        .iter()
        .find_map(|s| connect.strip_prefix(s))
    {
        Some(rest) if !rest.is_empty() => Ok(()),
        Some(_) => Err(ConfigError::invalid(
            key,
            format!("{key} `{connect}` lacks an address after the scheme"),
        )),
        None => Err(ConfigError::invalid(
            key,
            format!(
                "{key} `{connect}` must start with one of {}",
                CONNECTION_SCHEMES.join(" ")
            ),
        )),
    }
}

/// What the daemon hands the aircraft to when it cannot go on guiding it
/// (`guidance.on_failure`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FailureAction {
    /// Resume the mission where the autopilot's mission now stands (AUTO,
    /// PX4 MISSION).
    #[default]
    Resume,
    /// Hold where it is: ArduCopter LOITER, ArduPlane LOITER (a circle),
    /// PX4 HOLD (AUTO.LOITER).
    Loiter,
    /// Return to launch (RTL, PX4 AUTO.RTL).
    Rtl,
    /// Land where it is (ArduCopter LAND, PX4 AUTO.LAND; not ArduPlane).
    Land,
}

impl FailureAction {
    /// Every action, in the order of the `CAS_FAILSAFE` parameter's values.
    pub const ALL: [FailureAction; 4] = [
        FailureAction::Resume,
        FailureAction::Loiter,
        FailureAction::Rtl,
        FailureAction::Land,
    ];

    /// The name used in files.
    pub const fn as_str(self) -> &'static str {
        match self {
            FailureAction::Resume => "resume",
            FailureAction::Loiter => "loiter",
            FailureAction::Rtl => "rtl",
            FailureAction::Land => "land",
        }
    }

    /// Its index in [`FailureAction::ALL`] (the `CAS_FAILSAFE` value).
    pub fn index(self) -> u8 {
        FailureAction::ALL
            .iter()
            .position(|a| *a == self)
            .map_or(0, |i| i as u8)
    }
}

impl fmt::Display for FailureAction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Engagement and setpoints (`[guidance]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuidanceConfig {
    /// A scenario within `rho + conflict_margin_m` of the nominal path is a conflict, m.
    pub conflict_margin_m: f64,
    /// Control steps clear of conflict before handing back to the mission.
    pub clear_steps: usize,
    /// Setpoint stream rate, Hz.
    pub setpoint_rate_hz: f64,
    /// The autopilot modes control may be taken from, by name: `"mission"`
    /// (the flavour's mission mode) or a mode of the flavour (`"LOITER"`,
    /// PX4 `"HOLD"`, ...). Never the guided mode: a ground station's GUIDED
    /// target is not ours to fly over.
    pub engage_from: Vec<String>,
    /// Where the aircraft goes when we cannot keep guiding it.
    pub on_failure: FailureAction,
    /// How long the setpoint stream may stop while we hold control before
    /// the aircraft is handed to `on_failure`, s.
    pub failsafe_after_s: f64,
    /// When control is taken: for a predicted conflict (`on-conflict`, the
    /// daemon's), or at every step the aircraft may be taken (`always-on`,
    /// the paper's controller, for its figures).
    pub policy: Policy,
    /// `CAS_ENABLE` at start: `false` watches and advises (`COLLISION`)
    /// but never takes control until a ground station enables it.
    pub enabled: bool,
}

/// When guidance takes control (`guidance.policy`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Policy {
    /// For a predicted conflict only; handed back once it has cleared.
    #[default]
    OnConflict,
    /// Always, from the first step it may engage to the end of the mission:
    /// the paper's controller, which plans and flies every step.
    AlwaysOn,
}

impl std::fmt::Display for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Policy::OnConflict => "on-conflict",
            Policy::AlwaysOn => "always-on",
        })
    }
}

impl std::str::FromStr for Policy {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "on-conflict" => Ok(Policy::OnConflict),
            "always-on" => Ok(Policy::AlwaysOn),
            other => Err(format!(
                "unknown policy {other:?} (expected on-conflict or always-on)"
            )),
        }
    }
}

impl Default for GuidanceConfig {
    fn default() -> Self {
        Self {
            conflict_margin_m: DEFAULT_CONFLICT_MARGIN_M,
            clear_steps: DEFAULT_CLEAR_STEPS,
            setpoint_rate_hz: DEFAULT_SETPOINT_RATE_HZ,
            engage_from: vec![MISSION_MODE_NAME.to_owned()],
            on_failure: FailureAction::default(),
            failsafe_after_s: DEFAULT_FAILSAFE_AFTER_S,
            policy: Policy::OnConflict,
            enabled: true,
        }
    }
}

/// The name in `guidance.engage_from` for the flavour's mission mode.
pub const MISSION_MODE_NAME: &str = "mission";

impl GuidanceConfig {
    /// Check every value; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_non_negative("guidance.conflict_margin_m", self.conflict_margin_m)?;
        if self.clear_steps == 0 {
            return Err(ConfigError::invalid(
                "guidance.clear_steps",
                "guidance.clear_steps must be >= 1",
            ));
        }
        check_finite("guidance.failsafe_after_s", self.failsafe_after_s)?;
        let most = MAX_UNATTENDED_S - MODE_CHANGE_SHOWS_S;
        if !(self.failsafe_after_s > 0.0 && self.failsafe_after_s <= most) {
            return Err(ConfigError::invalid(
                "guidance.failsafe_after_s",
                format!(
                    "guidance.failsafe_after_s must be in (0, {most}] (got {}): the aircraft must not be left in GUIDED / OFFBOARD without setpoints for more than {MAX_UNATTENDED_S} s",
                    self.failsafe_after_s
                ),
            ));
        }
        if self.engage_from.is_empty() {
            return Err(ConfigError::invalid(
                "guidance.engage_from",
                "guidance.engage_from must name at least one mode (e.g. [\"mission\"])",
            ));
        }
        check_finite("guidance.setpoint_rate_hz", self.setpoint_rate_hz)?;
        if self.setpoint_rate_hz < MIN_SETPOINT_RATE_HZ {
            return Err(ConfigError::invalid(
                "guidance.setpoint_rate_hz",
                format!(
                    "guidance.setpoint_rate_hz must be >= {MIN_SETPOINT_RATE_HZ} (got {}): autopilots drop slower setpoint streams",
                    self.setpoint_rate_hz
                ),
            ));
        }
        Ok(())
    }

    /// The setpoint period.
    pub fn setpoint_period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.setpoint_rate_hz)
    }
}

/// Where the daemon keeps what must outlive it (`[daemon]`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// Directory of the daemon's state files (whether it held control, the
    /// signing timestamp). Unset: systemd's `$STATE_DIRECTORY`, else
    /// `$XDG_STATE_HOME/intentcas`, else `~/.local/state/intentcas`.
    pub state_dir: Option<std::path::PathBuf>,
}

impl DaemonConfig {
    /// The state directory in force: the configured one, else the first of
    /// `$STATE_DIRECTORY` (systemd's `StateDirectory=`, first entry),
    /// `$XDG_STATE_HOME/intentcas` and `$HOME/.local/state/intentcas`; `None`
    /// when none can be had (the daemon then keeps no state, and says so).
    pub fn state_dir(&self) -> Option<std::path::PathBuf> {
        if let Some(d) = &self.state_dir {
            return Some(d.clone());
        }
        let env = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
        if let Some(d) = env("STATE_DIRECTORY") {
            // systemd separates several directories with ':'.
            let first = d
                .to_string_lossy()
                .split(':')
                .next()
                .unwrap_or("")
                .to_owned();
            if !first.is_empty() {
                return Some(first.into());
            }
        }
        if let Some(d) = env("XDG_STATE_HOME") {
            return Some(std::path::PathBuf::from(d).join("intentcas"));
        }
        env("HOME").map(|h| std::path::PathBuf::from(h).join(".local/state/intentcas"))
    }
}

/// The whole daemon configuration.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// `[controller]`.
    pub controller: ControllerConfig,
    /// `[ownship]`.
    pub ownship: OwnshipConfig,
    /// `[traffic]`.
    pub traffic: TrafficConfig,
    /// `[link]`.
    pub link: LinkConfig,
    /// `[guidance]`.
    pub guidance: GuidanceConfig,
    /// `[daemon]`.
    pub daemon: DaemonConfig,
}

impl Config {
    /// Read, parse and validate a configuration file.
    pub fn load(path: impl AsRef<Path>) -> Result<Config, ConfigError> {
        let (file, text) = read_file(path.as_ref())?;
        Self::parse(&text, &file)
    }

    /// Parse and validate configuration text.
    pub fn from_toml_str(text: &str) -> Result<Config, ConfigError> {
        Self::parse(text, "<config>")
    }

    fn parse(text: &str, file: &str) -> Result<Config, ConfigError> {
        let config: Config = parse_toml(text, file)?;
        config.validate().map_err(|e| e.in_file(file))?;
        Ok(config)
    }

    /// Check every value; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.controller.validate()?;
        self.ownship.validate()?;
        self.traffic.validate()?;
        self.link.validate()?;
        self.guidance.validate()?;
        self.validate_modes()
    }

    /// `guidance.engage_from` and `guidance.on_failure` against the
    /// configured flavour's modes.
    fn validate_modes(&self) -> Result<(), ConfigError> {
        use crate::guidance::flavour::{self, FlightMode};
        let autopilot = self.link.autopilot;
        for name in &self.guidance.engage_from {
            match flavour::mode_by_name(autopilot, name) {
                None => {
                    return Err(ConfigError::invalid(
                        "guidance.engage_from",
                        format!(
                            "guidance.engage_from: {autopilot} has no mode `{name}` (known: {})",
                            flavour::mode_names(autopilot).join(", ")
                        ),
                    ));
                }
                Some(m) if flavour::mode_of(autopilot, m) == FlightMode::Guided => {
                    return Err(ConfigError::invalid(
                        "guidance.engage_from",
                        format!(
                            "guidance.engage_from must not name the guided mode `{name}`: a ground station's guided target is never flown over"
                        ),
                    ));
                }
                Some(_) => {}
            }
        }
        if flavour::failsafe_mode(autopilot, self.guidance.on_failure).is_none() {
            return Err(ConfigError::invalid(
                "guidance.on_failure",
                format!(
                    "guidance.on_failure = \"{}\" is not available on {autopilot} (a fixed wing cannot land where it is): use resume, loiter or rtl",
                    self.guidance.on_failure
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> ConfigError {
        match Config::from_toml_str(text) {
            Ok(c) => panic!("accepted {text:?}: {c:?}"),
            Err(e) => e,
        }
    }

    #[test]
    fn defaults_are_the_papers() {
        let c = Config::default();
        c.validate().unwrap();
        assert_eq!(c.controller.sample_time_s, 1.0);
        assert_eq!(c.controller.horizon, 30);
        assert_eq!(c.controller.robust_horizon, 3);
        assert_eq!(c.controller.branches, 3);
        assert_eq!(c.controller.scenario_count(), Some(27));
        assert_eq!(c.controller.q_diag, [1e-3, 1e-3, 0.0]);
        assert_eq!(c.controller.qf_diag, [1e-2, 1e-2, 0.0]);
        assert_eq!(c.controller.r, 100.0);
        assert_eq!(c.controller.rho_m, 150.0);
        assert_eq!(c.controller.variant, Variant::Tree);
        let own = c.ownship.limits();
        assert_eq!((own.speed_min, own.speed_max), (6.0, 9.0));
        assert!((own.turn_rate_max - 0.1).abs() < 1e-15);
        assert!((c.ownship.turn_rate_max_dps - 5.7296).abs() < 1e-4);
        let intruder = c.traffic.assumed_limits();
        assert_eq!((intruder.speed_min, intruder.speed_max), (10.0, 10.0));
        assert!((intruder.turn_rate_max - 0.07).abs() < 1e-15);
        assert!((c.traffic.assumed_turn_rate_max_dps - 4.0107).abs() < 1e-4);
        assert!((c.traffic.disturbance() - 0.5_f64.to_radians()).abs() < 1e-15);
        assert_eq!(c.link.connect, "udpin:0.0.0.0:14550");
        assert_eq!((c.link.system_id, c.link.component_id), (1, 191));
        assert_eq!(Config::from_toml_str("").unwrap(), c);
    }

    #[test]
    fn variant_and_autopilot_names() {
        for v in Variant::ALL {
            assert_eq!(v.to_string().parse::<Variant>().unwrap(), v);
            let table: toml::Table = toml::from_str(&format!("variant = \"{v}\"")).unwrap();
            let c = ControllerConfig::default().with_overrides(&table).unwrap();
            assert_eq!(c.variant, v);
        }
        assert_eq!("no-intent".parse::<Variant>().unwrap(), Variant::NoIntent);
        let e = "NoIntent".parse::<Variant>().unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown variant `NoIntent` (expected one of: tree, classic, no-intent, none, perpendicular)"
        );
        for a in Autopilot::ALL {
            assert_eq!(a.to_string().parse::<Autopilot>().unwrap(), a);
        }
        let c = Config::from_toml_str("[link]\nautopilot = \"px4\"").unwrap();
        assert_eq!(c.link.autopilot, Autopilot::Px4);
    }

    #[test]
    fn validation_names_the_key() {
        let cases = [
            (
                "[controller]\nhorizon = 30\nrobust_horizon = 31",
                "controller.horizon",
                "controller.horizon must be >= controller.robust_horizon (30 < 31)",
            ),
            (
                "[ownship]\nspeed_mps = [9, 6]",
                "ownship.speed_mps",
                "ownship.speed_mps min > max (9 > 6)",
            ),
            (
                "[controller]\nsample_time_s = 0",
                "controller.sample_time_s",
                "controller.sample_time_s must be > 0 (got 0)",
            ),
            (
                "[controller]\nsample_time_s = nan",
                "controller.sample_time_s",
                "controller.sample_time_s must be a finite number (got NaN)",
            ),
            (
                "[controller]\nbranches = 4",
                "controller.branches",
                "must be 1, 2 or odd",
            ),
            (
                "[controller]\nbranches = 0",
                "controller.branches",
                "must be 1, 2 or odd",
            ),
            (
                "[controller]\nrobust_horizon = 7",
                "controller.robust_horizon",
                "3^7 exceeds 729",
            ),
            (
                "[controller]\nrho_m = -1",
                "controller.rho_m",
                "must be > 0",
            ),
            ("[controller]\nr = -1", "controller.r", "must be >= 0"),
            (
                "[controller]\nq_diag = [1, -1, 0]",
                "controller.q_diag[1]",
                "must be >= 0",
            ),
            (
                "[controller]\nqf_diag = [1, 1, inf]",
                "controller.qf_diag[2]",
                "finite",
            ),
            (
                "[controller]\npenalty_weight = 0",
                "controller.penalty_weight",
                "> 0",
            ),
            (
                "[ownship]\nturn_rate_max_dps = 0",
                "ownship.turn_rate_max_dps",
                "> 0",
            ),
            (
                "[ownship]\nspeed_mps = [0, 6]",
                "ownship.speed_mps",
                "min must be > 0",
            ),
            ("[traffic]\nmax_threats = 0", "traffic.max_threats", ">= 1"),
            (
                "[traffic]\nspeed_ceiling_mps = 5",
                "traffic.speed_ceiling_mps",
                "traffic.assumed_speed_mps",
            ),
            ("[traffic]\nsources = [0]", "traffic.sources", "system id 0"),
            (
                "[traffic]\nsources = [\"10.0.0.1:0\"]",
                "traffic.sources",
                "port 0",
            ),
            (
                "[traffic]\nmax_mission_items = 0",
                "traffic.max_mission_items",
                ">= 1",
            ),
            (
                "[traffic]\nmax_mission_items = 10\nmax_mission_items_total = 9",
                "traffic.max_mission_items_total",
                ">= traffic.max_mission_items",
            ),
            ("[link]\nsystem_id = 0", "link.system_id", "1..=255"),
            (
                "[link]\nautopilot_component_id = 0",
                "link.autopilot_component_id",
                "1..=255",
            ),
            (
                "[link]\nconnect = \"udp:1.2.3.4:5\"",
                "link.connect",
                "must start with",
            ),
            (
                "[link]\nconnect = \"udpin:\"",
                "link.connect",
                "lacks an address",
            ),
            (
                "[link]\nsigning_key = \"abcd\"",
                "link.signing_key",
                "exactly 64 hex",
            ),
            (
                "[link]\nrequire_signing = true",
                "link.require_signing",
                "needs link.signing_key",
            ),
            (
                "[link]\nconnect = \"udpout:10.0.0.1:14550\"\nautopilot_endpoint = \"10.0.0.1:14550\"",
                "link.autopilot_endpoint",
                "applies to udpin links only",
            ),
            (
                "[link]\nautopilot_endpoint = \"localhost:14550\"",
                "link.autopilot_endpoint",
                "must be IP:PORT",
            ),
            (
                "[link]\noutputs = [\"10.0.0.1:14550\", \"10.0.0.1\"]",
                "link.outputs[1]",
                "must be IP:PORT",
            ),
            (
                "[link]\nconnect = \"tcpout:10.0.0.1:5760\"\noutputs = [\"10.0.0.1:14550\"]",
                "link.outputs",
                "needs a udpin, udpout or udpbcast link",
            ),
            (
                "[link]\nsigning_key = \"00\"\nsigning_key_file = \"/k\"",
                "link.signing_key_file",
                "both set",
            ),
            (
                "[link]\nsigning_key_file = \"/nonexistent/intentcas.key\"",
                "link.signing_key_file",
                "/nonexistent/intentcas.key: cannot read",
            ),
            (
                "[guidance]\nsetpoint_rate_hz = 1",
                "guidance.setpoint_rate_hz",
                ">= 5",
            ),
            (
                "[guidance]\nclear_steps = 0",
                "guidance.clear_steps",
                ">= 1",
            ),
        ];
        for (text, key, needle) in cases {
            let e = err(text);
            let msg = e.to_string();
            assert_eq!(e.key(), Some(key), "{text:?}: {msg}");
            assert!(msg.contains(needle), "{text:?}: {msg}");
            assert!(msg.starts_with("<config>: "), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
        }
    }

    #[test]
    fn traffic_sources_are_system_ids_or_endpoints() {
        let c = Config::from_toml_str(
            "[traffic]\nsources = [7, \"192.168.1.20:14555\", \"[fe80::1]:14550\"]",
        )
        .unwrap();
        let lan: SocketAddr = "192.168.1.20:14555".parse().unwrap();
        assert_eq!(
            c.traffic.sources,
            [
                TrafficSource::System(7),
                TrafficSource::Endpoint(lan),
                TrafficSource::Endpoint("[fe80::1]:14550".parse().unwrap()),
            ]
        );
        let t = &c.traffic;
        assert!(t.accepts(7, None), "by system id, endpoint unknown");
        assert!(!t.accepts(8, None), "an endpoint entry needs the endpoint");
        assert!(t.accepts(8, Some(lan)), "by endpoint, whatever the id");
        let mapped: SocketAddr = "[::ffff:192.168.1.20]:14555".parse().unwrap();
        assert!(
            t.accepts(8, Some(mapped)),
            "IPv4-mapped from a dual-stack socket"
        );
        let other_port: SocketAddr = "192.168.1.20:14556".parse().unwrap();
        assert!(!t.accepts(8, Some(other_port)));
        assert!(TrafficConfig::default().accepts(200, None), "empty: anyone");
        let e = err("[traffic]\nsources = [7, \"somehost:14550\"]").to_string();
        assert!(e.contains("a system id") && e.contains("IP:PORT"), "{e}");
    }

    #[test]
    fn parse_errors_are_one_line_with_position_and_key() {
        let cases = [
            (
                "[controller]\nhorizon = 30.5",
                "<config>:2:11",
                "controller.horizon",
            ),
            (
                "[controller]\nhorizonn = 3",
                "<config>:2:1",
                "controller.horizonn",
            ),
            ("[controler]\nhorizon = 3", "<config>:1:2", "controler"),
            ("[link]\nsystem_id = 256", "<config>:2:13", "link.system_id"),
            (
                "[controller]\nvariant = \"best\"",
                "<config>:2:11",
                "controller.variant",
            ),
            (
                "[ownship]\nspeed_mps = [6]",
                "<config>:2:13",
                "ownship.speed_mps",
            ),
            (
                "[traffic]\nsources = [7, \"somehost:14550\"]",
                "<config>:2:11",
                "traffic.sources[1]",
            ),
            (
                "[traffic]\nsources = [256]",
                "<config>:2:11",
                "traffic.sources[0]",
            ),
        ];
        for (text, location, key) in cases {
            let e = err(text);
            let msg = e.to_string();
            assert_eq!(e.key(), Some(key), "{msg}");
            assert!(msg.starts_with(&format!("{location}: ")), "{msg}");
            assert!(msg.contains(key), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
        }
        // Syntax errors, which the toml crate prints over several lines.
        for (text, location, needle) in [
            (
                "[controller]\nhorizon = [1,\n",
                "<config>:2:14",
                "unclosed array",
            ),
            (
                "[link]\nheartbeat_hz = 1\nheartbeat_hz = 2",
                "<config>:3:1",
                "`heartbeat_hz`",
            ),
            ("[guidance\n", "<config>:1:", ""),
        ] {
            let msg = err(text).to_string();
            assert!(msg.starts_with(location) && msg.contains(needle), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
        }
    }

    #[test]
    fn overrides_overlay_and_validate() {
        let base = ControllerConfig::default();
        let table: toml::Table =
            toml::from_str("horizon = 12\nq_diag = [1, 2, 0]\nvariant = \"classic\"").unwrap();
        let c = base.with_overrides(&table).unwrap();
        assert_eq!(c.horizon, 12);
        assert_eq!(c.q_diag, [1.0, 2.0, 0.0]);
        assert_eq!(c.variant, Variant::Classic);
        assert_eq!(c.rho_m, base.rho_m);
        assert_eq!(base.with_overrides(&toml::Table::new()).unwrap(), base);

        for (text, key, needle) in [
            (
                "horizn = 3",
                "controller.horizn",
                "unknown key controller.horizn",
            ),
            ("horizon = \"30\"", "controller.horizon", "invalid type"),
            ("robust_horizon = 31", "controller.horizon", "(30 < 31)"),
            ("q_diag = [1, 2]", "controller.q_diag", "controller.q_diag"),
        ] {
            let table: toml::Table = toml::from_str(text).unwrap();
            let e = base.with_overrides(&table).unwrap_err();
            let msg = e.to_string();
            assert_eq!(e.key(), Some(key), "{msg}");
            assert!(msg.contains(needle), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
            assert!(e.in_file("x.toml").to_string().starts_with("x.toml: "));
        }
    }

    #[test]
    fn signing_key_bytes() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let link = LinkConfig {
            signing_key: Some(hex.to_owned()),
            require_signing: true,
            ..LinkConfig::default()
        };
        link.validate().unwrap();
        let key = link.signing_key_bytes().unwrap().unwrap();
        assert_eq!(key[0], 0x00);
        assert_eq!(key[1], 0x11);
        assert_eq!(key[31], 0xff);
        let bad = LinkConfig {
            signing_key: Some(format!("{}g", &hex[..63])),
            ..LinkConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().key(), Some("link.signing_key"));
        // Multi-byte characters must not slip through a byte-length check.
        let bad = LinkConfig {
            signing_key: Some("é".repeat(32)),
            ..LinkConfig::default()
        };
        assert!(bad.signing_key_bytes().is_err());
    }

    #[test]
    fn parse_signing_key_takes_hex_digits_only() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let key = parse_signing_key(hex).unwrap();
        assert_eq!((key[0], key[1], key[31]), (0x00, 0x11, 0xff));
        for bad in [
            "+f".repeat(32),
            "-f".repeat(32),
            format!(" {}", &hex[1..]),
            hex[..62].to_owned(),
            format!("{hex}00"),
            "é".repeat(32),
        ] {
            assert_eq!(parse_signing_key(&bad), Err(BadSigningKey), "{bad}");
        }
    }

    #[test]
    fn unreadable_file_is_one_line() {
        let e = Config::load("/nonexistent/intentcas.toml").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.starts_with("/nonexistent/intentcas.toml: cannot read: "),
            "{msg}"
        );
        assert!(!msg.contains('\n'));
    }
}
