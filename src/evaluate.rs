//! Safety evaluation at scale: every encounter of a set flown closed loop with
//! every variant, in parallel, and the field's metrics per variant.
//!
//! Metrics (per variant, over the encounters):
//! - loss of separation (LoS): the minimum horizontal separation fell below
//!   `rho`;
//! - near mid-air collision (NMAC): the minimum horizontal separation fell below
//!   500 ft (152.4 m) — horizontal only, our encounters are planar;
//! - risk ratio: P(NMAC | variant) / P(NMAC | none), the measure ACAS X and
//!   DAIDALUS are judged by (undefined when `none` has no NMAC);
//! - alert rate: encounters in which the variant engaged (the MPC variants: a
//!   predicted scenario came within `rho + margin` of the nominal path, which is
//!   when the daemon takes control; `perpendicular`: it avoided at least once);
//!   unnecessary alerts: engaged where `none` kept `rho`;
//! - path-length and time overhead against the nominal mission (the mission's
//!   Dubins paths at top speed), over the runs that reached it;
//! - solve-time percentiles, fallback and slack counts.
//!
//! Determinism: each encounter's seed is a hash of its file name, so a result
//! does not depend on the order, the number of jobs or the shard it ran in;
//! shards merge into the report of a single run (all but the wall times, which
//! are measurements).

use crate::config::{Config, ControllerConfig, Variant};
use crate::encounter::Encounter;
use crate::sim::{self, Percentiles, RunResult, SimOptions};
use crate::sitl::flight::{FlightError, RunSpec, fly_in_process};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// 500 ft, the horizontal NMAC radius, m.
pub const NMAC_M: f64 = 152.4;

/// Errors of an evaluation.
#[derive(Debug, Error)]
pub enum EvaluateError {
    /// An encounter file could not be read.
    #[error(transparent)]
    Encounter(#[from] crate::config::ConfigError),
    /// A flight could not be flown.
    #[error("{file}: {source}")]
    Flight {
        /// The encounter.
        file: String,
        /// Why.
        source: FlightError,
    },
    /// A shard specification is not `K/N` with `1 <= K <= N`.
    #[error("--shard must be K/N with 1 <= K <= N (got '{0}')")]
    Shard(String),
    /// No encounter file matched.
    #[error("no encounter files in {0}")]
    Empty(String),
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
    /// Shards to merge were made with different settings.
    #[error("cannot merge: {0}")]
    Mismatch(String),
}

/// One encounter flown with one variant.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Row {
    /// Encounter file name.
    pub encounter: String,
    /// Variant.
    pub variant: Variant,
    /// Seed used.
    pub seed: u64,
    /// Number of intruders.
    pub intruders: usize,
    /// Minimum separation, m.
    pub min_separation_m: f64,
    /// `rho`, m.
    pub rho_m: f64,
    /// Reached the last waypoint.
    pub reached: bool,
    /// Time to the last waypoint, s.
    pub time_to_target_s: Option<f64>,
    /// Distance flown, m.
    pub path_length_m: f64,
    /// Nominal mission length, m.
    pub nominal_length_m: f64,
    /// Nominal mission time at top speed, s.
    pub nominal_time_s: f64,
    /// Engaged at least once.
    pub alerted: bool,
    /// Fallback steps.
    pub fallbacks: usize,
    /// Slack steps.
    pub slack_steps: usize,
    /// Every solve time, ms (kept so that shards merge exactly).
    pub solve_ms: Vec<f64>,
    /// Time under guided control, s.
    #[serde(default)]
    pub guided_s: f64,
    /// Stretches under guided control.
    #[serde(default)]
    pub engagements: usize,
    /// Engagements the daemon ended by handing back.
    #[serde(default)]
    pub hand_backs: u64,
    /// Times the daemon handed the aircraft to its failsafe.
    #[serde(default)]
    pub failsafes: u64,
    /// Times it stood down for someone else's command.
    #[serde(default)]
    pub stand_downs: u64,
    /// The autopilot's mode at the end of the run.
    #[serde(default)]
    pub final_mode: String,
    /// Solves longer than the time budget (run to the end in-process).
    #[serde(default)]
    pub over_budget: usize,
}

impl Row {
    fn los(&self) -> bool {
        self.min_separation_m < self.rho_m
    }

    fn nmac(&self) -> bool {
        self.min_separation_m < NMAC_M
    }
}

/// Metrics of one variant.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct VariantMetrics {
    /// Encounters flown.
    pub encounters: usize,
    /// Losses of separation.
    pub los: usize,
    /// LoS rate.
    pub los_rate: f64,
    /// NMACs.
    pub nmac: usize,
    /// NMAC rate.
    pub nmac_rate: f64,
    /// P(NMAC | variant) / P(NMAC | none), when defined.
    pub risk_ratio: Option<f64>,
    /// Rate of encounters with an alert.
    pub alert_rate: f64,
    /// Rate of encounters with an alert where `none` kept rho.
    pub unnecessary_alert_rate: f64,
    /// Rate of encounters that reached the last waypoint.
    pub reached_rate: f64,
    /// Mean relative path-length overhead over the reached runs.
    pub path_overhead_mean: Option<f64>,
    /// Mean relative time overhead over the reached runs.
    pub time_overhead_mean: Option<f64>,
    /// Smallest separation, m.
    pub min_separation_m: f64,
    /// Solve-time percentiles, ms.
    pub solve_ms: Percentiles,
    /// Fallback steps.
    pub fallbacks: usize,
    /// Slack steps.
    pub slack_steps: usize,
    /// Mean time under guided control per encounter, s.
    #[serde(default)]
    pub guided_s_mean: f64,
    /// Mean engagements per encounter.
    #[serde(default)]
    pub engagements_mean: f64,
    /// Hand-backs over all encounters.
    #[serde(default)]
    pub hand_backs: u64,
    /// Failsafes over all encounters.
    #[serde(default)]
    pub failsafes: u64,
    /// Stand-downs over all encounters.
    #[serde(default)]
    pub stand_downs: u64,
    /// Encounters that ended with the autopilot still in GUIDED / OFFBOARD.
    #[serde(default)]
    pub ended_guided: usize,
    /// Solves longer than the time budget.
    #[serde(default)]
    pub over_budget: usize,
}

/// A whole evaluation (or one shard of it).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Evaluation {
    /// Encounters evaluated.
    pub encounters: usize,
    /// Wall time, s (the longest shard after a merge).
    pub elapsed_s: f64,
    /// Encounters per second (all variants of an encounter count once).
    pub encounters_per_s: f64,
    /// Which shard this is (`K/N`), `None` for a whole run or a merge.
    pub shard: Option<String>,
    /// The autopilot every variant was flown by.
    #[serde(default)]
    pub autopilot: crate::config::Autopilot,
    /// How the traffic flew.
    #[serde(default)]
    pub traffic_model: crate::sitl::TrafficModel,
    /// The wind.
    #[serde(default)]
    pub wind: crate::sitl::wind::WindSpec,
    /// Metrics per variant.
    pub variants: BTreeMap<Variant, VariantMetrics>,
    /// Every encounter and variant.
    pub rows: Vec<Row>,
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvaluateOptions {
    /// Variants to fly.
    pub variants: Vec<Variant>,
    /// Worker threads (0: one per core).
    pub jobs: usize,
    /// `(K, N)`: this machine runs share K of N.
    pub shard: Option<(usize, usize)>,
    /// The daemon's configuration; the encounters' own `[controller]`
    /// tables override its controller settings.
    pub config: Config,
    /// The autopilot every variant is flown by.
    pub autopilot: crate::config::Autopilot,
    /// How the traffic flies.
    pub traffic_model: crate::sitl::TrafficModel,
    /// The wind.
    pub wind: crate::sitl::wind::WindSpec,
}

impl EvaluateOptions {
    /// The spec of one run.
    fn spec(&self, variant: Variant, seed: u64) -> RunSpec {
        RunSpec {
            autopilot: self.autopilot,
            traffic_model: self.traffic_model,
            wind: self.wind,
            ..RunSpec::new(variant, seed)
        }
    }
}

/// Parse `K/N`.
pub fn parse_shard(s: &str) -> Result<(usize, usize), EvaluateError> {
    let bad = || EvaluateError::Shard(s.to_owned());
    let (k, n) = s.split_once('/').ok_or_else(bad)?;
    let k: usize = k.trim().parse().map_err(|_| bad())?;
    let n: usize = n.trim().parse().map_err(|_| bad())?;
    if k == 0 || n == 0 || k > n {
        return Err(bad());
    }
    Ok((k, n))
}

/// The encounter files of a directory or a glob-like `DIR/*.toml` pattern
/// (only `*` in the file name is supported), sorted by name.
pub fn encounter_files(spec: &str) -> Result<Vec<PathBuf>, EvaluateError> {
    let path = Path::new(spec);
    let (dir, pattern) = if path.is_dir() {
        (path.to_path_buf(), "*.toml".to_owned())
    } else {
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("*.toml");
        (dir.to_path_buf(), name.to_owned())
    };
    let rd = std::fs::read_dir(&dir).map_err(|e| EvaluateError::Io {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| glob_match(&pattern, n))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(EvaluateError::Empty(spec.to_owned()));
    }
    Ok(files)
}

/// `*` matches any run of characters; everything else matches itself.
fn glob_match(pattern: &str, name: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == name;
    }
    let mut rest = name;
    for (i, part) in parts.iter().enumerate() {
        if i == 0 {
            match rest.strip_prefix(part) {
                Some(r) => rest = r,
                None => return false,
            }
        } else if i == parts.len() - 1 {
            return rest.ends_with(part);
        } else {
            match rest.find(part) {
                Some(at) => rest = &rest[at + part.len()..],
                None => return false,
            }
        }
    }
    true
}

/// The seed of an encounter: FNV-1a of its file name.
pub fn seed_of(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn row_of(
    name: &str,
    enc: &Encounter,
    variant: Variant,
    seed: u64,
    r: &RunResult,
    nominal_length: f64,
) -> Row {
    let limits = enc.ownship.limits();
    // The alert is what the operator sees: the daemon took control.
    let alerted = !r.engagements.is_empty();
    Row {
        encounter: name.to_owned(),
        variant,
        seed,
        intruders: enc.intruders.len(),
        min_separation_m: r.min_separation_m,
        rho_m: enc.rho_m,
        reached: r.reached_target,
        time_to_target_s: r.time_to_target_s,
        path_length_m: r.path_length_m,
        nominal_length_m: nominal_length,
        nominal_time_s: nominal_length / limits.speed_max,
        alerted,
        fallbacks: r.fallbacks,
        slack_steps: r.slack_steps,
        solve_ms: r
            .steps
            .iter()
            .filter_map(|s| s.solve.as_ref().map(|x| (x.wall_ms * 1e3).round() / 1e3))
            .collect(),
        guided_s: r.guided_s,
        engagements: r.engagements.len(),
        hand_backs: r.hand_backs,
        failsafes: r.failsafes,
        stand_downs: r.stand_downs,
        final_mode: r.final_mode.clone(),
        over_budget: r.over_budget,
    }
}

/// Length of the mission flown as Dubins paths from the start, with the
/// same arrival rule as every run (the `none` variant without traffic).
fn nominal_length(enc: &Encounter) -> f64 {
    let mut clear = enc.clone();
    clear.intruders.clear();
    let so = SimOptions {
        variant: Variant::None,
        ..SimOptions::default()
    };
    sim::run(&clear, &ControllerConfig::default(), &so).map_or(0.0, |r| r.path_length_m)
}

/// Fly every encounter of `files` (this shard's share) with every variant.
pub fn evaluate(
    files: &[PathBuf],
    opts: &EvaluateOptions,
    progress: &indicatif::ProgressBar,
) -> Result<Evaluation, EvaluateError> {
    let started = std::time::Instant::now();
    let mine: Vec<&PathBuf> = files
        .iter()
        .enumerate()
        .filter(|(i, _)| opts.shard.is_none_or(|(k, n)| i % n == k - 1))
        .map(|(_, f)| f)
        .collect();
    let encounters: Vec<(String, Encounter)> = mine
        .iter()
        .map(|f| {
            let name = f
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or_default()
                .to_owned();
            Encounter::load(f).map(|e| (name, e))
        })
        .collect::<Result<_, _>>()?;
    let jobs: Vec<(usize, Variant)> = (0..encounters.len())
        .flat_map(|i| opts.variants.iter().map(move |&v| (i, v)))
        .collect();
    progress.set_length(jobs.len() as u64);
    let run = || -> Result<Vec<Row>, EvaluateError> {
        // One nominal mission per encounter, shared by all its variants.
        let nominal: Vec<f64> = encounters
            .par_iter()
            .map(|(_, enc)| nominal_length(enc))
            .collect();
        jobs.par_iter()
            .map(|&(i, variant)| {
                let (name, enc) = &encounters[i];
                let seed = seed_of(name);
                let flight = fly_in_process(opts.spec(variant, seed).options(enc, &opts.config))
                    .map_err(|source| EvaluateError::Flight {
                        file: name.clone(),
                        source,
                    })?;
                let r = flight.run_result(enc);
                progress.inc(1);
                Ok(row_of(name, enc, variant, seed, &r, nominal[i]))
            })
            .collect()
    };
    let rows = if opts.jobs > 0 {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(opts.jobs)
            .build()
            .map_err(|e| EvaluateError::Io {
                path: "thread pool".into(),
                message: e.to_string(),
            })?;
        pool.install(run)?
    } else {
        run()?
    };
    let elapsed = started.elapsed().as_secs_f64();
    let mut e = summarize(rows, elapsed);
    e.shard = opts.shard.map(|(k, n)| format!("{k}/{n}"));
    e.autopilot = opts.autopilot;
    e.traffic_model = opts.traffic_model;
    e.wind = opts.wind;
    Ok(e)
}

/// Metrics from rows (sorted for a canonical order).
pub fn summarize(mut rows: Vec<Row>, elapsed_s: f64) -> Evaluation {
    rows.sort_by(|a, b| {
        (a.encounter.as_str(), a.variant.as_str()).cmp(&(b.encounter.as_str(), b.variant.as_str()))
    });
    let mut by_variant: BTreeMap<Variant, Vec<&Row>> = BTreeMap::new();
    for r in &rows {
        by_variant.entry(r.variant).or_default().push(r);
    }
    // `none`'s outcome per encounter, for risk ratios and unnecessary alerts.
    let none_kept: BTreeMap<&str, bool> = rows
        .iter()
        .filter(|r| r.variant == Variant::None)
        .map(|r| (r.encounter.as_str(), !r.los()))
        .collect();
    let none_nmac_rate = by_variant
        .get(&Variant::None)
        .map(|v| v.iter().filter(|r| r.nmac()).count() as f64 / v.len().max(1) as f64);
    let encounters = rows
        .iter()
        .map(|r| r.encounter.as_str())
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    let variants = by_variant
        .iter()
        .map(|(&v, rs)| {
            let n = rs.len().max(1) as f64;
            let los = rs.iter().filter(|r| r.los()).count();
            let nmac = rs.iter().filter(|r| r.nmac()).count();
            let nmac_rate = nmac as f64 / n;
            let reached: Vec<&&Row> = rs.iter().filter(|r| r.reached).collect();
            let mean =
                |xs: Vec<f64>| (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64);
            let solve: Vec<f64> = rs.iter().flat_map(|r| r.solve_ms.iter().copied()).collect();
            (
                v,
                VariantMetrics {
                    encounters: rs.len(),
                    los,
                    los_rate: los as f64 / n,
                    nmac,
                    nmac_rate,
                    risk_ratio: none_nmac_rate.filter(|&p| p > 0.0).map(|p| nmac_rate / p),
                    alert_rate: rs.iter().filter(|r| r.alerted).count() as f64 / n,
                    unnecessary_alert_rate: rs
                        .iter()
                        .filter(|r| r.alerted && none_kept.get(r.encounter.as_str()) == Some(&true))
                        .count() as f64
                        / n,
                    reached_rate: reached.len() as f64 / n,
                    path_overhead_mean: mean(
                        reached
                            .iter()
                            .filter(|r| r.nominal_length_m > 0.0)
                            .map(|r| r.path_length_m / r.nominal_length_m - 1.0)
                            .collect(),
                    ),
                    time_overhead_mean: mean(
                        reached
                            .iter()
                            .filter_map(|r| r.time_to_target_s.map(|t| t / r.nominal_time_s - 1.0))
                            .collect(),
                    ),
                    min_separation_m: rs
                        .iter()
                        .map(|r| r.min_separation_m)
                        .fold(f64::INFINITY, f64::min),
                    solve_ms: Percentiles::of(&solve),
                    fallbacks: rs.iter().map(|r| r.fallbacks).sum(),
                    slack_steps: rs.iter().map(|r| r.slack_steps).sum(),
                    guided_s_mean: rs.iter().map(|r| r.guided_s).sum::<f64>() / n,
                    engagements_mean: rs.iter().map(|r| r.engagements as f64).sum::<f64>() / n,
                    hand_backs: rs.iter().map(|r| r.hand_backs).sum(),
                    failsafes: rs.iter().map(|r| r.failsafes).sum(),
                    stand_downs: rs.iter().map(|r| r.stand_downs).sum(),
                    ended_guided: rs
                        .iter()
                        .filter(|r| r.final_mode == "GUIDED" || r.final_mode == "OFFBOARD")
                        .count(),
                    over_budget: rs.iter().map(|r| r.over_budget).sum(),
                },
            )
        })
        .collect();
    Evaluation {
        encounters,
        elapsed_s,
        encounters_per_s: if elapsed_s > 0.0 {
            encounters as f64 / elapsed_s
        } else {
            0.0
        },
        shard: None,
        autopilot: crate::config::Autopilot::default(),
        traffic_model: crate::sitl::TrafficModel::default(),
        wind: crate::sitl::wind::WindSpec::CALM,
        variants,
        rows,
    }
}

/// Join shards into the evaluation a single run would have given (the
/// elapsed time is the longest shard's: they ran side by side).
pub fn merge(parts: Vec<Evaluation>) -> Result<Evaluation, EvaluateError> {
    let elapsed = parts.iter().map(|p| p.elapsed_s).fold(0.0, f64::max);
    let world = |p: &Evaluation| (p.autopilot, p.traffic_model, p.wind);
    if let Some(first) = parts.first()
        && let Some(other) = parts.iter().find(|p| world(p) != world(first))
    {
        return Err(EvaluateError::Mismatch(format!(
            "shards flown in different worlds: {:?} and {:?}",
            world(first),
            world(other)
        )));
    }
    let first_world = parts.first().map(world);
    let mut seen = std::collections::BTreeSet::new();
    let mut rows = Vec::new();
    for p in parts {
        for r in p.rows {
            if !seen.insert((r.encounter.clone(), r.variant)) {
                return Err(EvaluateError::Mismatch(format!(
                    "{} with {} appears in two shards",
                    r.encounter, r.variant
                )));
            }
            rows.push(r);
        }
    }
    let mut e = summarize(rows, elapsed);
    if let Some((autopilot, traffic_model, wind)) = first_world {
        e.autopilot = autopilot;
        e.traffic_model = traffic_model;
        e.wind = wind;
    }
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_and_globs() {
        assert_eq!(parse_shard("2/5").unwrap(), (2, 5));
        assert!(
            parse_shard("0/5").is_err() && parse_shard("6/5").is_err() && parse_shard("x").is_err()
        );
        assert!(glob_match("enc-*.toml", "enc-00001.toml"));
        assert!(!glob_match("enc-*.toml", "other.toml"));
        assert!(glob_match("*", "anything"));
        assert_ne!(seed_of("a.toml"), seed_of("b.toml"));
    }
}

/// The evaluation without its rows: what `evaluate --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Summary<'a> {
    /// Encounters evaluated.
    pub encounters: usize,
    /// Wall time, s.
    pub elapsed_s: f64,
    /// Encounters per second.
    pub encounters_per_s: f64,
    /// Shard, if one.
    pub shard: &'a Option<String>,
    /// The autopilot every variant was flown by.
    pub autopilot: crate::config::Autopilot,
    /// How the traffic flew.
    pub traffic_model: crate::sitl::TrafficModel,
    /// The wind.
    pub wind: crate::sitl::wind::WindSpec,
    /// Metrics per variant.
    pub variants: &'a BTreeMap<Variant, VariantMetrics>,
}

impl Evaluation {
    /// The summary view.
    pub fn summary(&self) -> Summary<'_> {
        Summary {
            encounters: self.encounters,
            elapsed_s: self.elapsed_s,
            encounters_per_s: self.encounters_per_s,
            shard: &self.shard,
            autopilot: self.autopilot,
            traffic_model: self.traffic_model,
            wind: self.wind,
            variants: &self.variants,
        }
    }

    /// A Markdown table of the metrics.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{} encounters in {:.1} s ({:.2} encounters/s), flown by {} with {} traffic{}\n\n",
            self.encounters,
            self.elapsed_s,
            self.encounters_per_s,
            self.autopilot,
            self.traffic_model,
            if self.wind.is_calm() {
                String::new()
            } else {
                format!(
                    " in wind {:.1} m/s from {:.0} deg (gusts {:.1} m/s)",
                    self.wind.speed_mps, self.wind.from_deg, self.wind.gust_mps
                )
            }
        );
        s.push_str("| variant | LoS | LoS rate | NMAC rate | risk ratio | alert rate | unnecessary alerts | reached | path overhead | time overhead | min sep m | solve p50 / p99 / max ms | fallbacks | slack | guided s (mean) | engagements (mean) | hand-backs | failsafes | stand-downs | ended guided | over budget |\n");
        s.push_str(
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        let pct = |x: f64| format!("{:.1} %", 100.0 * x);
        let opt = |x: Option<f64>, f: &dyn Fn(f64) -> String| x.map_or("-".to_owned(), f);
        for (v, m) in &self.variants {
            s.push_str(&format!(
                "| {v} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.2} / {:.2} / {:.2} | {} | {} | {:.1} | {:.2} | {} | {} | {} | {} | {} |\n",
                m.los,
                pct(m.los_rate),
                pct(m.nmac_rate),
                opt(m.risk_ratio, &|x| format!("{x:.3}")),
                pct(m.alert_rate),
                pct(m.unnecessary_alert_rate),
                pct(m.reached_rate),
                opt(m.path_overhead_mean, &|x| pct(x)),
                opt(m.time_overhead_mean, &|x| pct(x)),
                m.min_separation_m,
                m.solve_ms.p50,
                m.solve_ms.p99,
                m.solve_ms.max,
                m.fallbacks,
                m.slack_steps,
                m.guided_s_mean,
                m.engagements_mean,
                m.hand_backs,
                m.failsafes,
                m.stand_downs,
                m.ended_guided,
                m.over_budget
            ));
        }
        s
    }
}

/// `evaluate --out DIR`: `evaluation.json` (mergeable), `rows.csv`, and
/// `report.md` with SVG plots: min-separation histograms and CDFs per variant,
/// path overhead against separation, and the worst encounters drawn.
pub fn write_report(
    dir: &Path,
    e: &Evaluation,
    encounter_dir: Option<&Path>,
    config: &Config,
) -> Result<Vec<PathBuf>, EvaluateError> {
    use crate::plot::{Colour, Figure, HLine, Series, Style};
    let io = |p: &Path, err: String| EvaluateError::Io {
        path: p.display().to_string(),
        message: err,
    };
    std::fs::create_dir_all(dir).map_err(|x| io(dir, x.to_string()))?;
    let mut written = Vec::new();
    let p = dir.join("evaluation.json");
    let json = serde_json::to_string(e).map_err(|x| io(&p, x.to_string()))?;
    std::fs::write(&p, json).map_err(|x| io(&p, x.to_string()))?;
    written.push(p);

    let p = dir.join("rows.csv");
    let mut csv = String::from(
        "encounter,variant,seed,intruders,min_separation_m,los,nmac,reached,time_to_target_s,path_length_m,nominal_length_m,alerted,fallbacks,slack_steps,solve_p50_ms,solve_p99_ms,solve_max_ms,guided_s,engagements,hand_backs,failsafes,stand_downs,final_mode\n",
    );
    for r in &e.rows {
        let pc = Percentiles::of(&r.solve_ms);
        csv.push_str(&format!(
            "{},{},{},{},{:.3},{},{},{},{},{:.1},{:.1},{},{},{},{:.3},{:.3},{:.3},{:.1},{},{},{},{},{}\n",
            r.encounter,
            r.variant,
            r.seed,
            r.intruders,
            r.min_separation_m,
            r.los(),
            r.nmac(),
            r.reached,
            r.time_to_target_s
                .map_or(String::new(), |t| format!("{t:.1}")),
            r.path_length_m,
            r.nominal_length_m,
            r.alerted,
            r.fallbacks,
            r.slack_steps,
            pc.p50,
            pc.p99,
            pc.max,
            r.guided_s,
            r.engagements,
            r.hand_backs,
            r.failsafes,
            r.stand_downs,
            r.final_mode
        ));
    }
    std::fs::write(&p, csv).map_err(|x| io(&p, x.to_string()))?;
    written.push(p);

    let rho = e.rows.first().map_or(150.0, |r| r.rho_m);
    // Histograms of the minimum separation, 25 m bins up to 1 km, as step lines.
    let mut hist = Figure::new(
        "minimum separation per encounter",
        "minimum separation [m]",
        "encounters",
    );
    let mut cdf = Figure::new(
        "minimum separation, cumulative",
        "minimum separation [m]",
        "fraction of encounters",
    );
    let mut scatter = Figure::new(
        "path overhead against separation",
        "minimum separation [m]",
        "path overhead [%]",
    );
    for (i, v) in e.variants.keys().enumerate() {
        let colour = Colour::nth(i);
        let seps: Vec<f64> = e
            .rows
            .iter()
            .filter(|r| r.variant == *v)
            .map(|r| r.min_separation_m.min(1000.0))
            .collect();
        let mut bins = vec![0usize; 41];
        for &s in &seps {
            bins[((s / 25.0) as usize).min(40)] += 1;
        }
        let mut pts = Vec::new();
        for (b, &c) in bins.iter().enumerate() {
            pts.push((b as f64 * 25.0, c as f64));
            pts.push(((b + 1) as f64 * 25.0, c as f64));
        }
        hist.series
            .push(Series::new(Some(v.as_str()), pts, Style::line(colour)));
        let mut sorted = seps.clone();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len().max(1) as f64;
        cdf.series.push(Series::new(
            Some(v.as_str()),
            sorted
                .iter()
                .enumerate()
                .map(|(j, &s)| (s, (j + 1) as f64 / n))
                .collect(),
            Style::line(colour),
        ));
        scatter.series.push(Series::new(
            Some(v.as_str()),
            e.rows
                .iter()
                .filter(|r| r.variant == *v && r.reached && r.nominal_length_m > 0.0)
                .map(|r| {
                    (
                        r.min_separation_m.min(1000.0),
                        100.0 * (r.path_length_m / r.nominal_length_m - 1.0),
                    )
                })
                .collect(),
            Style::markers(colour),
        ));
    }
    for f in [&mut hist, &mut cdf] {
        f.x_range = Some((0.0, 1025.0));
    }
    cdf.hlines.push(HLine {
        y: 0.0,
        label: None,
        style: Style::line(Colour::Grey),
    });
    let mut files = vec![
        ("hist.svg", hist),
        ("cdf.svg", cdf),
        ("overhead.svg", scatter),
    ];
    // The worst encounters of the first MPC variant, drawn again.
    let mut worst_md = String::new();
    if let Some(dir_in) = encounter_dir {
        let lead = e.variants.keys().find(|v| v.uses_mpc()).copied();
        if let Some(lead) = lead {
            let mut rows: Vec<&Row> = e.rows.iter().filter(|r| r.variant == lead).collect();
            rows.sort_by(|a, b| a.min_separation_m.total_cmp(&b.min_separation_m));
            for (i, r) in rows.iter().take(3).enumerate() {
                let path = dir_in.join(&r.encounter);
                let Ok(enc) = Encounter::load(&path) else {
                    continue;
                };
                let spec = RunSpec {
                    autopilot: e.autopilot,
                    traffic_model: e.traffic_model,
                    wind: e.wind,
                    ..RunSpec::new(lead, r.seed)
                };
                let Ok(flight) = fly_in_process(spec.options(&enc, config)) else {
                    continue;
                };
                let run = flight.run_result(&enc);
                let own = vec![(
                    format!("{lead} ({:.0} m)", run.min_separation_m),
                    run.own_track(),
                    Style::line(Colour::Blue),
                )];
                let f = crate::report::trajectory_figure(
                    &format!("worst {}: {}", i + 1, r.encounter),
                    &enc,
                    &run.intruder_nominal,
                    &own,
                    &run.intruder_tracks(),
                );
                let name: &'static str = ["worst-1.svg", "worst-2.svg", "worst-3.svg"][i];
                worst_md.push_str(&format!(
                    "![{}]({name})\n\n{}: {} with {lead}, minimum separation {:.1} m\n\n",
                    r.encounter,
                    i + 1,
                    r.encounter,
                    r.min_separation_m
                ));
                files.push((name, f));
            }
        }
    }
    for (name, f) in files {
        let p = dir.join(name);
        f.save_svg(&p).map_err(|x| io(&p, x.to_string()))?;
        written.push(p);
    }
    let md = format!(
        "# Evaluation\n\n{}\nrho = {rho:.0} m, NMAC = 500 ft horizontal. Per-encounter rows: [rows.csv](rows.csv); the whole result: [evaluation.json](evaluation.json).\n\n## Minimum separation\n\n![histogram](hist.svg)\n\n![CDF](cdf.svg)\n\n## Cost of avoiding\n\n![overhead](overhead.svg)\n\n## Worst encounters\n\n{worst_md}",
        e.table()
    );
    let p = dir.join("report.md");
    std::fs::write(&p, md).map_err(|x| io(&p, x.to_string()))?;
    written.push(p);
    Ok(written)
}
