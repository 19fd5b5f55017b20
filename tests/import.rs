//! The importers against the reference data in `../shared/reference-data/encounters/`
//! (read in place, never copied; each test skips with a message when the
//! folder is absent): our CPA of the raw data matches the figures shipped
//! beside it, the em-pairing track angle convention holds, and every imported
//! file loads as an encounter.

use intentcas::encounter::{Encounter, IntentKind};
use intentcas::import::cpa::{LinearCpa, daidalus_relative, hmd_within, sampled_cpa};
use intentcas::import::table::{StateRow, parse_state_table};
use intentcas::import::{MIN_TURN_RATE_DPS, Recording, Source, import_file, import_to_dir};
use std::path::{Path, PathBuf};

#[path = "support/shared.rs"]
mod shared;

const FT: f64 = 0.3048;
const NMI: f64 = 1852.0;

/// The data folder `sub`, or `None` (with a message) when it is absent.
fn data(sub: &str) -> Option<PathBuf> {
    shared::path(&format!("reference-data/encounters/{sub}"))
}

fn files(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_str().is_some_and(|s| s.ends_with(ext)))
        .collect();
    v.sort();
    v
}

/// A CSV as rows of trimmed fields, and a column finder on its header.
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let split = |l: &str| {
        l.split(',')
            .map(|f| f.trim().to_owned())
            .collect::<Vec<_>>()
    };
    let header = split(lines.next().unwrap());
    (header, lines.map(split).collect())
}

fn column(header: &[String], name: &str) -> usize {
    header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
}

#[test]
fn em_pairing_cpa_matches_the_shipped_figures() {
    let Some(dir) = data("mitll-em-pairing") else {
        return;
    };
    let (header, rows) = csv(&dir.join("cpa_computed_from_txt.csv"));
    let [file, samples, t_cpa, hmd, vmd] =
        ["file", "samples", "hcpa_time_s", "hmd_ft", "vmd_at_hcpa_ft"].map(|n| column(&header, n));
    assert_eq!(rows.len(), 5);
    for row in rows {
        let rec = Recording::read(&dir.join(&row[file])).unwrap();
        assert_eq!(rec.tracks.len(), 2);
        assert_eq!(rec.tracks[0].name, "OWNSHIP");
        assert_eq!(
            rec.tracks[0].samples.len(),
            row[samples].parse::<usize>().unwrap()
        );
        let c = sampled_cpa(&rec.tracks[0], &rec.tracks[1]).unwrap();
        let num = |i: usize| row[i].parse::<f64>().unwrap();
        // The reference is printed to 0.001 ft and 0.1 s.
        assert!((c.time_s - num(t_cpa)).abs() < 1e-6, "{}: {c:?}", row[file]);
        assert!(
            (c.hmd_m / FT - num(hmd)).abs() <= 5e-4 + 1e-9,
            "{}: {c:?}",
            row[file]
        );
        assert!(
            (c.vmd_m / FT - num(vmd)).abs() <= 5e-4 + 1e-9,
            "{}: {c:?}",
            row[file]
        );
    }
}

/// The em-pairing `trk` is radians clockwise from north, and a sample's
/// position is the previous one plus 0.1 s of the sample's own velocity.
#[test]
fn em_pairing_track_angle_is_clockwise_from_north() {
    let Some(dir) = data("mitll-em-pairing") else {
        return;
    };
    let mut worst_other = 0.0_f64;
    for path in files(&dir, ".txt") {
        let text = std::fs::read_to_string(&path).unwrap();
        let rows = parse_state_table(&text, &path.display().to_string()).unwrap();
        for name in ["OWNSHIP", "INTRUDER"] {
            let track: Vec<&StateRow> = rows.iter().filter(|r| r.name == name).collect();
            assert!(track.len() > 1000);
            for w in track.windows(2) {
                let (a, b) = (w[0], w[1]);
                let pos = |r: &StateRow| match r.position {
                    intentcas::import::table::Horizontal::Plane { east_m, north_m } => {
                        (east_m, north_m)
                    }
                    _ => panic!("plane data"),
                };
                let ((e0, n0), (e1, n1)) = (pos(a), pos(b));
                let dt = b.time_s - a.time_s;
                let (ve, vn) = ((e1 - e0) / dt, (n1 - n0) / dt);
                // Clockwise from north: east = gs sin(trk), north = gs cos(trk).
                let moved = ve.atan2(vn);
                let said = b.vel_east_mps.atan2(b.vel_north_mps);
                let err = (moved - said + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                // trk is printed to 0.01 rad (+-0.005); positions to 0.001 ft
                // over steps of >= 10 ft add under 1e-4 rad.
                assert!(
                    err.abs() < 0.0055,
                    "{} {name} t {}: {err} rad",
                    path.display(),
                    b.time_s
                );
                assert!(((ve.hypot(vn)) / b.ground_speed() - 1.0).abs() < 0.01);
                // The mathematician's angle (counter-clockwise from east) does not fit.
                let other = vn.atan2(ve) - said;
                worst_other = worst_other.max(other.sin().abs());
            }
        }
    }
    assert!(
        worst_other > 0.5,
        "the data cannot tell the conventions apart"
    );
}

/// DAIDALUS's projected HMD, TCPA and DCPA at every step of the gold files,
/// from the `.daa` state vectors by linear projection.
#[test]
fn daidalus_cpa_matches_the_gold_files() {
    let Some(dir) = data("daidalus") else { return };
    let golds = files(&dir, ".gold.csv");
    assert!(!golds.is_empty());
    for gold in golds {
        // `<scenario>_alerting_<configuration>.gold.csv`
        let stem = gold
            .file_name()
            .unwrap()
            .to_str()
            .unwrap()
            .trim_end_matches(".gold.csv");
        let (scenario, conf) = stem.split_once("_alerting_").unwrap();
        let conf_text = std::fs::read_to_string(dir.join(format!("{conf}.conf"))).unwrap();
        let lookahead_s: f64 = conf_text
            .lines()
            .find_map(|l| l.strip_prefix("lookahead_time = "))
            .and_then(|v| v.strip_suffix(" [s]"))
            .unwrap()
            .parse()
            .unwrap();
        let daa = dir.join(format!("{scenario}.daa"));
        let rows = parse_state_table(&std::fs::read_to_string(&daa).unwrap(), "daa").unwrap();
        let own = rows[0].name.clone();

        let (header, lines) = csv(&gold);
        let [time, traffic, hmd, tcpa, dcpa] = [
            "Time",
            "Traffic",
            "Projected HMD",
            "Projected TCPA",
            "Projected DCPA",
        ]
        .map(|n| column(&header, n));
        let units = &lines[0];
        assert_eq!(
            [&units[hmd], &units[tcpa], &units[dcpa]].map(String::as_str),
            ["[nmi]", "[s]", "[nmi]"]
        );
        let (mut worst_nmi, mut worst_s) = (0.0_f64, 0.0_f64);
        for line in &lines[1..] {
            let t: f64 = line[time].parse().unwrap();
            let at = |name: &str| {
                rows.iter()
                    .find(|r| r.name == name && (r.time_s - t).abs() < 1e-6)
                    .unwrap_or_else(|| panic!("{scenario}: no {name} row at {t} s"))
            };
            let (s, v) = daidalus_relative(at(&own), at(&line[traffic])).unwrap();
            let c = LinearCpa::of(s, v);
            let gold = |i: usize| line[i].parse::<f64>().unwrap();
            worst_nmi = worst_nmi
                .max((hmd_within(s, v, lookahead_s) / NMI - gold(hmd)).abs())
                .max((c.dcpa_m / NMI - gold(dcpa)).abs());
            worst_s = worst_s.max((c.tcpa_s - gold(tcpa)).abs());
        }
        eprintln!(
            "{stem}: {} steps, worst HMD/DCPA {worst_nmi:.2e} nmi, TCPA {worst_s:.2e} s",
            lines.len() - 1
        );
        // The gold files print 6 decimals (rounding error up to 5e-7) of
        // figures DAIDALUS computes in doubles from the same inputs by the
        // same formulas; we allow twice the print resolution. (Our own
        // WGS-84 frame would differ by about 0.2 % of the range here: the
        // projection, not the CPA, is what has to match.)
        assert!(worst_nmi < 1e-6, "{stem}: {worst_nmi} nmi");
        assert!(worst_s < 1e-6, "{stem}: {worst_s} s");
    }
}

#[test]
fn every_import_loads_as_an_encounter() {
    let (Some(mitll), Some(daidalus)) = (data("mitll-em-pairing"), data("daidalus")) else {
        return;
    };
    let mut sources = files(&mitll, ".txt");
    sources.extend(files(&daidalus, ".daa"));
    assert_eq!(sources.len(), 10);
    let out = std::env::temp_dir().join(format!("intentcas-import-{}", std::process::id()));
    let written = import_to_dir(&sources, &out).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(written.len(), sources.len());
    for (source, path) in sources.iter().zip(&written) {
        let loaded = Encounter::load(path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(loaded, import_file(source).unwrap());
        assert_eq!(loaded.rho_m, 150.0);
        assert!(!loaded.intruders.is_empty());
        assert!(loaded.ownship.turn_rate_max_dps >= MIN_TURN_RATE_DPS);
        for i in &loaded.intruders {
            assert_eq!(i.intent, IntentKind::None);
            assert_eq!(i.disturbance_dps, 0.0);
            assert_eq!(i.route.len(), 1);
            assert!(i.turn_rate_max_dps >= MIN_TURN_RATE_DPS);
        }
        let start = loaded.ownship.start;
        assert_eq!((start.x, start.y), (0.0, 0.0));
        assert_eq!(loaded.ownship.mission.len(), 1);
    }
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn em_pairing_import_keeps_the_recorded_motion() {
    let Some(dir) = data("mitll-em-pairing") else {
        return;
    };
    let rec = Recording::read(&dir.join("2.txt")).unwrap();
    assert_eq!(rec.source, Source::EmPairing);
    let e = rec.to_encounter().unwrap();
    assert_eq!(e.name, "mitll-2");
    let own = &rec.tracks[0];
    let last = own.samples.last().unwrap();
    let wp = e.ownship.mission[0];
    assert!((wp.x - last.position.x).abs() < 0.01 && (wp.y - last.position.y).abs() < 0.01);
    // The own aircraft turns at about 0.07-0.08 rad/s in its 1 Hz track
    // updates; the 0.1 s samples alone would suggest ten times that.
    let rate = e.ownship.turn_rate_max_dps.to_radians();
    assert!((0.07..0.1).contains(&rate), "{rate} rad/s");
    assert!((e.ownship.speed_mps[1] - own.mean_ground_speed()).abs() < 1e-3);
    let intruder = &e.intruders[0];
    assert_eq!(intruder.id, "INTRUDER");
    assert!((intruder.speed_mps - rec.tracks[1].mean_ground_speed()).abs() < 1e-3);
    assert!((e.duration_s - (179.9 + 60.0)).abs() < 1e-9);
}

#[test]
fn daidalus_import_uses_the_shared_span_and_lat_lon_frame() {
    let Some(dir) = data("daidalus") else { return };
    // H1_SUM has 28 ownship rows before the intruder appears at 27 s.
    let rec = Recording::read(&dir.join("H1_SUM.daa")).unwrap();
    assert_eq!(rec.tracks[0].samples[0].time_s, 27.0);
    let origin = rec.origin.unwrap();
    let e = rec.to_encounter().unwrap();
    assert_eq!(e.origin, origin);
    assert_eq!(e.intruders[0].id, "Intruder_1");
    // Head-on, the intruder starts about 38.6 nmi north (gold: 38.617385 nmi).
    let s = e.intruders[0].start;
    assert!((s.x.hypot(s.y) / NMI - 38.6).abs() < 0.1, "{s:?}");
    assert!(s.x > 0.0 && (e.intruders[0].start.heading_deg - 180.0).abs() < 1.0);
}

#[test]
fn bad_files_are_refused_in_one_line() {
    let text = "NAME lat lon alt trk gs vs time\n[none] [deg] [deg] [ft] [deg] [knot] [fpm] [s]\n\
                Ownship 40.0 -74.0 1000 0 100 0 0\nOwnship 40.1 -74.0 1000 0 100 0 0\n";
    let e = Recording::parse(text, "x.daa", "x", Source::Daidalus).unwrap_err();
    assert!(
        e.to_string().starts_with("x.daa:4: Ownship at time 0"),
        "{e}"
    );
    let one_row = text.replace("0\nOwnship 40.1 -74.0 1000 0 100 0 0", "0");
    let e = Recording::parse(&one_row, "x.daa", "x", Source::Daidalus).unwrap_err();
    assert!(e.to_string().contains("fewer than 2 samples"), "{e}");
    let e = import_file(Path::new("nowhere/thing.csv")).unwrap_err();
    assert!(e.to_string().contains("unknown kind of file"), "{e}");
}
