//! The paper's simulation figures, regenerated from our own runs: the
//! daemon with the paper's always-on policy (`guidance.policy =
//! "always-on"`), flown in-process by the simulator's ArduCopter through the
//! paper's open-loop traffic ([`crate::sitl::flight`]):
//!
//! - (a) own trajectories for `none`, `classic` and `tree` with the intruder,
//!   its Dubins path and the target area (paper-crossing, nominal run);
//! - (b) their distances to the intruder over time with the `rho` line;
//! - (c) the plan and every predicted scenario at t = 35 s and t = 57 s for
//!   `tree` (top) and `classic` (bottom);
//! - (d) the own path with and without intent (intent-matters);
//! - (e) Monte Carlo: own and intruder trajectories of N seeded runs of
//!   `tree`, the nominal run in black;
//! - (f) their distances over time;
//! - (g) the own inputs `v`, `u` of those runs with their bounds.

use crate::config::{Config, Policy, Variant};
use crate::encounter::Encounter;
use crate::model::State;
use crate::plot::{Circle, Colour, Figure, Series, Style, save_panels_svg};
use crate::report::{ReportError, input_figures, north_east, separation_figure, trajectory_figure};
use crate::sim::RunResult;
use crate::sitl::flight::{FlightError, RunSpec, fly_in_process};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// The instants of figure (c), s.
pub const SNAPSHOT_TIMES: [f64; 2] = [35.0, 57.0];

/// Errors making the figures.
#[derive(Debug, Error)]
pub enum FigureError {
    /// A flight failed.
    #[error(transparent)]
    Flight(#[from] FlightError),
    /// A file could not be written.
    #[error(transparent)]
    Report(#[from] ReportError),
    /// A plot failed.
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
}

/// One run of the paper's controller: the daemon with the always-on
/// policy, on ArduCopter, through the paper's open-loop traffic in calm
/// air (the figures are the paper's, so is its world).
fn paper_run(
    enc: &Encounter,
    variant: Variant,
    seed: u64,
    disturbance_scale: f64,
    snapshots: bool,
) -> Result<RunResult, FlightError> {
    let spec = RunSpec {
        policy: Policy::AlwaysOn,
        disturbance_scale,
        ..RunSpec::new(variant, seed)
    };
    let mut options = spec.options(enc, &Config::default());
    if snapshots {
        options.snapshot_times = SNAPSHOT_TIMES.to_vec();
    }
    Ok(fly_in_process(options)?.run_result(enc))
}

fn nominal(enc: &Encounter, variant: Variant, snapshots: bool) -> Result<RunResult, FlightError> {
    paper_run(enc, variant, 0, 0.0, snapshots)
}

/// Figure (c): one panel per snapshot.
fn snapshot_panel(enc: &Encounter, r: &RunResult, label: &str, t: f64) -> Figure {
    let mut f = Figure::north_east_map(&format!("{label} at t = {t:.0} s"));
    if let Some(snap) = r.snapshots.iter().find(|s| (s.t - t).abs() < 0.5) {
        for (i, scenarios) in snap.scenarios.iter().enumerate() {
            for (j, sc) in scenarios.iter().enumerate() {
                let lbl = (i == 0 && j == 0).then_some("predicted scenarios");
                f.series.push(Series::north_east(
                    lbl,
                    &north_east(sc),
                    Style::line(Colour::Black),
                ));
            }
        }
        f.series.push(Series::north_east(
            Some("own plan"),
            &north_east(&snap.plan),
            Style::line(Colour::Blue),
        ));
        if let Some(p) = snap.plan.first() {
            f.circles.push(Circle::north_east(
                Some("rho around own"),
                (p.x, p.y),
                enc.rho_m,
                Colour::Blue,
                false,
            ));
        }
    }
    let flown: Vec<State> = r.steps.iter().filter(|s| s.t <= t).map(|s| s.own).collect();
    f.series.push(Series::north_east(
        Some("own flown"),
        &north_east(&flown),
        Style::dashed(Colour::Blue),
    ));
    for (j, _) in enc.intruders.iter().enumerate() {
        let flown: Vec<State> = r
            .steps
            .iter()
            .filter(|s| s.t <= t)
            .filter_map(|s| s.intruders.get(j).copied())
            .collect();
        f.series.push(Series::north_east(
            (j == 0).then_some("intruder flown"),
            &north_east(&flown),
            Style::dashed(Colour::Red),
        ));
    }
    f
}

/// Make every figure in `dir`; returns the files written.
pub fn paper_figures(
    dir: &Path,
    crossing: &Encounter,
    intent_matters: &Encounter,
    runs: u64,
    first_seed: u64,
) -> Result<Vec<PathBuf>, FigureError> {
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let mut written = Vec::new();
    let none = nominal(crossing, Variant::None, false)?;
    let classic = nominal(crossing, Variant::Classic, true)?;
    let tree = nominal(crossing, Variant::Tree, true)?;

    // (a)
    let own = vec![
        (
            "nominal (none)".to_owned(),
            none.own_track(),
            Style::line(Colour::Green),
        ),
        (
            "classic MPC".to_owned(),
            classic.own_track(),
            Style::line(Colour::Black),
        ),
        (
            "scenario-tree MPC".to_owned(),
            tree.own_track(),
            Style::line(Colour::Blue),
        ),
    ];
    let fa = trajectory_figure(
        "(a) own trajectories, paper-crossing",
        crossing,
        &tree.intruder_nominal,
        &own,
        &[tree.intruder_track(0)],
    );
    let p = dir.join("fig-a-trajectories.svg");
    fa.save_svg(&p)?;
    written.push(p);

    // (b)
    let fb = separation_figure(
        "(b) distance to the intruder",
        crossing.rho_m,
        &[
            (
                "nominal (none)".to_owned(),
                &none,
                Style::line(Colour::Green),
            ),
            (
                "classic MPC".to_owned(),
                &classic,
                Style::line(Colour::Black),
            ),
            (
                "scenario-tree MPC".to_owned(),
                &tree,
                Style::line(Colour::Blue),
            ),
        ],
    );
    let p = dir.join("fig-b-distance.svg");
    fb.save_svg(&p)?;
    written.push(p);

    // (c)
    let mut panels = Vec::new();
    for (r, label) in [(&tree, "scenario tree"), (&classic, "classic")] {
        for t in SNAPSHOT_TIMES {
            panels.push(snapshot_panel(crossing, r, label, t));
        }
    }
    let p = dir.join("fig-c-scenarios.svg");
    save_panels_svg(&p, &panels, 2)?;
    written.push(p);

    // (d)
    let with = nominal(intent_matters, Variant::Tree, false)?;
    let without = nominal(intent_matters, Variant::NoIntent, false)?;
    let own = vec![
        (
            format!("with intent ({:.0} m)", with.path_length_m),
            with.own_track(),
            Style::line(Colour::Blue),
        ),
        (
            format!("without intent ({:.0} m)", without.path_length_m),
            without.own_track(),
            Style::line(Colour::Green),
        ),
    ];
    let fd = trajectory_figure(
        "(d) with and without intent, intent-matters",
        intent_matters,
        &with.intruder_nominal,
        &own,
        &[with.intruder_track(0)],
    );
    let p = dir.join("fig-d-intent.svg");
    fd.save_svg(&p)?;
    written.push(p);

    // (e)-(g): Monte Carlo.
    let mut mc = Vec::new();
    for i in 0..runs {
        mc.push(paper_run(
            crossing,
            Variant::Tree,
            first_seed.wrapping_add(i),
            1.0,
            false,
        )?);
    }
    let mut fe = Figure::north_east_map(&format!("(e) {runs} Monte Carlo runs, scenario-tree MPC"));
    for (i, r) in mc.iter().enumerate() {
        fe.series.push(Series::north_east(
            (i == 0).then_some("intruder"),
            &north_east(&r.intruder_track(0)),
            Style::line(Colour::Red),
        ));
        fe.series.push(Series::north_east(
            (i == 0).then_some("own"),
            &north_east(&r.own_track()),
            Style::line(Colour::Blue),
        ));
    }
    fe.series.push(Series::north_east(
        Some("nominal intruder"),
        &north_east(&tree.intruder_track(0)),
        Style::line(Colour::Black),
    ));
    fe.series.push(Series::north_east(
        Some("nominal own"),
        &north_east(&tree.own_track()),
        Style::line(Colour::Black),
    ));
    let p = dir.join("fig-e-montecarlo.svg");
    fe.save_svg(&p)?;
    written.push(p);

    let mut labelled: Vec<(String, &RunResult, Style)> = mc
        .iter()
        .map(|r| (format!("seed {}", r.seed), r, Style::line(Colour::Blue)))
        .collect();
    labelled.push(("nominal".to_owned(), &tree, Style::line(Colour::Black)));
    let mut ff = separation_figure(
        "(f) distance over time, Monte Carlo",
        crossing.rho_m,
        &labelled,
    );
    // One legend entry for the runs is enough.
    for s in ff
        .series
        .iter_mut()
        .skip(1)
        .take(mc.len().saturating_sub(1))
    {
        s.label = None;
    }
    let p = dir.join("fig-f-montecarlo-distance.svg");
    ff.save_svg(&p)?;
    written.push(p);

    let (mut fv, mut fu) = input_figures(crossing, &labelled);
    for f in [&mut fv, &mut fu] {
        for s in f.series.iter_mut().skip(1).take(mc.len().saturating_sub(1)) {
            s.label = None;
        }
    }
    fv.title = "(g) linear velocity".into();
    fu.title = "(g) angular velocity".into();
    let p = dir.join("fig-g-inputs.svg");
    save_panels_svg(&p, &[fv, fu], 1)?;
    written.push(p);
    Ok(written)
}
