//! Cross-check against the Monte-Carlo vectors of Andrew Walker's
//! Dubins-Curves (shared reference data, not part of this crate).
//!
//! Each row gives start `(0, 0, q0)`, goal `(q1_x, 0, q1)`, `rho = 1`, a word,
//! whether it is infeasible, its three segment parameters (arc angles in
//! radians, straight length in radii) and the total length. The reference
//! counts counter-clockwise as positive, so its `L` is our `R`.

use std::f64::consts::TAU;

use intentcas::dubins::{DubinsPath, Word};
use intentcas::model::State;

#[path = "support/shared.rs"]
mod shared;

/// The reference's word in our naming: letters swapped.
fn our_word(theirs: &str) -> Word {
    match theirs {
        "LSL" => Word::RSR,
        "LSR" => Word::RSL,
        "RSL" => Word::LSR,
        "RSR" => Word::LSL,
        "RLR" => Word::LRL,
        "LRL" => Word::RLR,
        other => panic!("unknown word {other} in reference data"),
    }
}

/// Distance between two arc angles, where 0 and 2 pi are the same turn.
fn arc_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(TAU);
    d.min(TAU - d)
}

#[test]
fn walker_montecarlo_vectors() {
    let Some(data) = shared::path("reference-data/dubins/andrewwalker_montecarlo_vectors.csv")
    else {
        return;
    };
    let text = std::fs::read_to_string(&data).unwrap_or_else(|e| panic!("{}: {e}", data.display()));
    let mut lines = text.lines();
    let header = lines.next().expect("empty reference file");
    assert_eq!(
        header.trim(),
        "word,q0_theta_rad,q1_theta_rad,q1_x,expect_error,p1,p2,p3,length"
    );
    let mut checked = 0;
    let mut worst: f64 = 0.0;
    for (i, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        assert_eq!(cols.len(), 9, "row {}: {line}", i + 2);
        let num = |k: usize| -> f64 {
            cols[k]
                .parse()
                .unwrap_or_else(|e| panic!("row {}: column {k}: {e}", i + 2))
        };
        let word = our_word(cols[0]);
        let (q0, q1, x1) = (num(1), num(2), num(3));
        let infeasible = num(4) != 0.0;
        let expect = [num(5), num(6), num(7)];
        let length = num(8);

        let from = State::new(0.0, 0.0, q0);
        let to = State::new(x1, 0.0, q1);
        let got = DubinsPath::with_word(from, to, 1.0, word).expect("valid input");
        let ctx = format!("row {} ({} = our {word}): {line}", i + 2, cols[0]);
        match got {
            None => assert!(infeasible, "{ctx}: we found no path"),
            Some(p) => {
                assert!(!infeasible, "{ctx}: we found {:?}", p.segments());
                assert_eq!(p.segments().len(), 3, "{ctx}");
                for (k, (seg, want)) in p.segments().iter().zip(expect).enumerate() {
                    let err = if k == 1 {
                        (seg.length - want).abs()
                    } else {
                        arc_diff(seg.length, want)
                    };
                    worst = worst.max(err);
                    assert!(
                        err < 1e-6,
                        "{ctx}: p{} = {} (want {want})",
                        k + 1,
                        seg.length
                    );
                }
                let err = (p.length() - length).abs();
                worst = worst.max(err);
                assert!(err < 1e-6, "{ctx}: length {} (want {length})", p.length());
            }
        }
        checked += 1;
    }
    assert_eq!(checked, 216, "expected 216 reference vectors");
    println!("checked {checked} reference vectors, worst deviation {worst:.3e}");
}
