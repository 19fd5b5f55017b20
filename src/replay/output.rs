//! `replay --out DIR`: the report as files a reader opens; the list is in
//! [`write_outputs`].

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::plot::{Colour, Figure, HLine, Series, Style};

use super::{ReplayError, ReplayReport};

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReplayError + '_ {
    move |source| ReplayError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn cell(v: Option<f64>, decimals: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.decimals$}"),
        _ => String::new(),
    }
}

fn write_csv(
    path: &Path,
    header: &str,
    rows: impl Iterator<Item = String>,
) -> Result<(), ReplayError> {
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let mut w = std::io::BufWriter::new(file);
    writeln!(w, "{header}").map_err(io_err(path))?;
    for row in rows {
        writeln!(w, "{row}").map_err(io_err(path))?;
    }
    w.flush().map_err(io_err(path))
}

/// Writes these files into `dir` (created if needed); returns their paths.
///
/// | file | what |
/// | --- | --- |
/// | `report.json` | the object `replay --json` prints |
/// | `own.csv` | every own fix: log time, vehicle time, lat/lon/alt, local north/east, speed |
/// | `tracks.csv` | every traffic report with the own position at its time and the separation |
/// | `conflicts.csv` | every control step of every conflict: distance now, predicted minimum and when |
/// | `setpoints.csv` | every setpoint the daemon would have sent |
/// | `map.svg` | own track (stretches under the daemon's control marked) and traffic tracks on a north-east map |
/// | `separation.svg` | each track's separation over log time, with `rho` and the conflict threshold |
///
/// Units as in the column names: `_s` seconds of log time (`vehicle_` ones
/// of vehicle time), `_m` metres, `_mps` m/s, `_deg` degrees, `_radps` rad/s;
/// an empty cell is a value not known.
pub fn write_outputs(dir: &Path, report: &ReplayReport) -> Result<Vec<PathBuf>, ReplayError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let mut files = Vec::new();

    let p = dir.join("report.json");
    std::fs::write(&p, serde_json::to_string_pretty(report)?).map_err(io_err(&p))?;
    files.push(p);

    let p = dir.join("own.csv");
    write_csv(
        &p,
        "time_s,vehicle_time_ms,lat_deg,lon_deg,alt_m,x_m,y_m,speed_mps",
        report.own_track.iter().map(|o| {
            format!(
                "{:.3},{},{:.7},{:.7},{:.3},{:.3},{:.3},{:.3}",
                o.time_s,
                o.vehicle_time_ms,
                o.lat_deg,
                o.lon_deg,
                o.alt_m,
                o.x_m,
                o.y_m,
                o.speed_mps
            )
        }),
    )?;
    files.push(p);

    let p = dir.join("tracks.csv");
    write_csv(
        &p,
        "track,time_s,source,lat_deg,lon_deg,alt_m,x_m,y_m,own_x_m,own_y_m,separation_m,vertical_m",
        report.tracks.iter().flat_map(|t| {
            let label = t.label();
            t.samples.iter().map(move |s| {
                format!(
                    "{label},{:.3},{},{:.7},{:.7},{},{:.3},{:.3},{},{},{},{}",
                    s.time_s,
                    s.source.as_str(),
                    s.lat_deg,
                    s.lon_deg,
                    cell(s.alt_m, 3),
                    s.x_m,
                    s.y_m,
                    cell(s.own.map(|o| o.0), 3),
                    cell(s.own.map(|o| o.1), 3),
                    cell(s.separation_m, 3),
                    cell(s.vertical_m, 3)
                )
            })
        }),
    )?;
    files.push(p);

    let p = dir.join("conflicts.csv");
    write_csv(
        &p,
        "conflict,intruder,time_s,vehicle_time_s,distance_m,predicted_min_separation_m,predicted_in_s",
        report.conflict_steps.iter().map(|s| {
            let who = report
                .conflicts
                .get(s.conflict)
                .map_or_else(String::new, |c| match (&c.icao_hex, c.system_id) {
                    (Some(h), _) => format!("ICAO {h}"),
                    (None, Some(sys)) => format!("system {sys}"),
                    (None, None) => format!("track {}", c.track),
                });
            format!(
                "{},{who},{:.3},{:.3},{:.3},{:.3},{:.1}",
                s.conflict,
                s.time_s,
                s.vehicle_time_s,
                s.distance_m,
                s.predicted_min_separation_m,
                s.predicted_in_s
            )
        }),
    )?;
    files.push(p);

    let p = dir.join("setpoints.csv");
    write_csv(
        &p,
        "time_s,vehicle_time_ms,kind,vx_mps,vy_mps,yaw_rate_radps,speed_mps,course_deg",
        report.setpoint_list.iter().map(|s| {
            let kind = match s.kind {
                super::SetpointKind::Velocity => "velocity",
                super::SetpointKind::SpeedHeading => "speed-heading",
            };
            format!(
                "{:.3},{},{kind},{},{},{},{},{}",
                s.time_s,
                s.vehicle_time_ms,
                cell(s.vx_mps, 4),
                cell(s.vy_mps, 4),
                cell(s.yaw_rate_radps, 5),
                cell(s.speed_mps, 4),
                cell(s.course_deg, 2)
            )
        }),
    )?;
    files.push(p);

    let p = dir.join("map.svg");
    map_figure(report).save_svg(&p)?;
    files.push(p);
    let p = dir.join("separation.svg");
    separation_figure(report).save_svg(&p)?;
    files.push(p);
    Ok(files)
}

fn title(report: &ReplayReport, what: &str) -> String {
    let name = report
        .file
        .as_deref()
        .and_then(|f| Path::new(f).file_name())
        .map_or_else(|| "tlog".to_owned(), |n| n.to_string_lossy().into_owned());
    format!("{name}: {what}")
}

/// Own track, its stretches under control, and every traffic track.
fn map_figure(report: &ReplayReport) -> Figure {
    let mut f = Figure::north_east_map(&title(report, "own and traffic tracks"));
    let own: Vec<(f64, f64)> = report.own_track.iter().map(|o| (o.x_m, o.y_m)).collect();
    f.series.push(Series::north_east(
        Some("own"),
        &own,
        Style::line(Colour::Blue),
    ));
    if let Some(first) = own.first() {
        f.series.push(Series::north_east(
            Some("own start"),
            &[*first],
            Style::markers(Colour::Black),
        ));
    }
    let engaged: Vec<(f64, f64)> = report
        .own_track
        .iter()
        .filter(|o| {
            report
                .engagements
                .iter()
                .any(|e| o.time_s >= e.start_s && e.end_s.is_none_or(|end| o.time_s <= end))
        })
        .map(|o| (o.x_m, o.y_m))
        .collect();
    if !engaged.is_empty() {
        f.series.push(Series::north_east(
            Some("daemon in control"),
            &engaged,
            Style::markers(Colour::Orange),
        ));
    }
    for (i, t) in report.tracks.iter().enumerate() {
        let pts: Vec<(f64, f64)> = t.samples.iter().map(|s| (s.x_m, s.y_m)).collect();
        // Red for the closest; the palette after it, skipping the own blue.
        let colour = if i == 0 {
            Colour::Red
        } else {
            Colour::nth(i + 3)
        };
        f.series.push(Series::north_east(
            Some(&t.label()),
            &pts,
            Style::line(colour),
        ));
    }
    f
}

/// Separation of each track over log time, `rho` and the conflict threshold.
fn separation_figure(report: &ReplayReport) -> Figure {
    let mut f = Figure::new(
        &title(report, "separation from each track"),
        "log time [s]",
        "horizontal distance [m]",
    );
    for (i, t) in report.tracks.iter().enumerate() {
        let mut pts: Vec<(f64, f64)> = t
            .samples
            .iter()
            .filter_map(|s| s.separation_m.map(|d| (s.time_s, d)))
            .collect();
        // The closest approach mostly falls between reports: drawn in, so
        // the curve reaches the minimum its label gives.
        if let (Some(d), Some(at)) = (t.min_separation_m, t.time_of_min_s) {
            let i = pts.partition_point(|p| p.0 < at);
            pts.insert(i, (at, d));
        }
        let colour = if i == 0 {
            Colour::Blue
        } else {
            Colour::nth(i + 3)
        };
        let mut label = t.label();
        if let Some(d) = t.min_separation_m {
            let _ = write!(label, " (min {d:.0} m)");
        }
        f.series
            .push(Series::new(Some(&label), pts, Style::line(colour)));
    }
    f.hlines.push(HLine {
        y: report.rho_m,
        label: Some(format!("rho = {:.0} m", report.rho_m)),
        style: Style::dashed(Colour::Red),
    });
    f.hlines.push(HLine {
        y: report.conflict_threshold_m,
        label: Some(format!(
            "conflict threshold {:.0} m (on predictions)",
            report.conflict_threshold_m
        )),
        style: Style::dashed(Colour::Grey),
    });
    f
}
