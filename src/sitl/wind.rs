//! Wind: a steady part plus seeded gusts, acting alike on the own aircraft
//! and on the traffic (each flies through the air mass, so its ground
//! velocity is its air velocity plus the wind where it is).
//!
//! The gusts are a first-order Gauss-Markov process per axis (the
//! low-order form of the Dryden model MIL-F-8785C gives for horizontal
//! turbulence): `g' = -g / tau + sigma sqrt(2 / tau) n(t)`, sampled once per
//! simulator tick with the exact discretisation
//! `g[k+1] = a g[k] + sigma sqrt(1 - a^2) n[k]`, `a = exp(-dt / tau)`, so
//! that its standard deviation is `sigma` at any tick. One field for the
//! whole encounter: the air mass is uniform in space (the encounters span a
//! few kilometres, less than the gusts' correlation length `V tau`).
//!
//! Determinism: the gusts come from their own `ChaCha8Rng`, seeded from the
//! run's seed, and are a function of the tick index only, so a seed gives
//! the same wind at any speed-up and whatever the daemon does.
//!
//! Units: m/s in the local NED frame (north, east); the direction a wind
//! blows *from*, as METARs and ArduPilot's `SIM_WIND_DIR` give it, in
//! degrees clockwise from north.

use normal::standard_normal;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::model::Vector;

/// Default gust correlation time, s (the Dryden model's `L / V` for a
/// low-altitude length scale of about 200 m at 15-20 m/s).
pub const DEFAULT_GUST_TAU_S: f64 = 10.0;

/// The wind of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindSpec {
    /// Steady wind speed, m/s (>= 0).
    pub speed_mps: f64,
    /// Direction it blows from, degrees clockwise from north.
    pub from_deg: f64,
    /// Standard deviation of the gusts per horizontal axis, m/s (>= 0).
    #[serde(default)]
    pub gust_mps: f64,
    /// Gust correlation time, s (> 0).
    #[serde(default = "default_tau")]
    pub gust_tau_s: f64,
}

fn default_tau() -> f64 {
    DEFAULT_GUST_TAU_S
}

impl WindSpec {
    /// No wind.
    pub const CALM: WindSpec = WindSpec {
        speed_mps: 0.0,
        from_deg: 0.0,
        gust_mps: 0.0,
        gust_tau_s: DEFAULT_GUST_TAU_S,
    };

    /// Whether there is any wind at all.
    pub fn is_calm(&self) -> bool {
        self.speed_mps == 0.0 && self.gust_mps == 0.0
    }

    /// Checks the numbers: the option's name and what is wrong.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !nonneg(self.speed_mps) {
            return Err((
                "wind.speed_mps",
                format!("{} is not a speed >= 0", self.speed_mps),
            ));
        }
        if !self.from_deg.is_finite() {
            return Err((
                "wind.from_deg",
                format!("{} is not a direction", self.from_deg),
            ));
        }
        if !nonneg(self.gust_mps) {
            return Err((
                "wind.gust_mps",
                format!("{} is not a speed >= 0", self.gust_mps),
            ));
        }
        if !(self.gust_tau_s.is_finite() && self.gust_tau_s > 0.0) {
            return Err((
                "wind.gust_tau_s",
                format!("{} is not a time > 0", self.gust_tau_s),
            ));
        }
        Ok(())
    }

    /// The steady part as a velocity (where the air goes), m/s north, east.
    pub fn steady(&self) -> Vector {
        // Blowing from `from_deg` means moving towards `from_deg + 180`.
        let to = (self.from_deg + 180.0).to_radians();
        Vector::new(self.speed_mps * to.cos(), self.speed_mps * to.sin())
    }
}

impl Default for WindSpec {
    fn default() -> Self {
        Self::CALM
    }
}

impl std::str::FromStr for WindSpec {
    type Err = String;

    /// `SPEED@FROM` or `SPEED@FROM+GUST` (m/s, degrees, m/s), e.g. `5@270`
    /// or `5@270+1.5`; `0` or `calm` for none.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s == "calm" || s == "0" {
            return Ok(Self::CALM);
        }
        let bad = || format!("{s:?} is not SPEED@FROM[+GUST] (m/s, degrees, m/s), e.g. 5@270+1.5");
        let (speed, rest) = s.split_once('@').ok_or_else(bad)?;
        let (from, gust) = match rest.split_once('+') {
            Some((from, gust)) => (from, Some(gust)),
            None => (rest, None),
        };
        let num = |t: &str| t.trim().parse::<f64>().map_err(|_| bad());
        let spec = WindSpec {
            speed_mps: num(speed)?,
            from_deg: num(from)?,
            gust_mps: gust.map(num).transpose()?.unwrap_or(0.0),
            gust_tau_s: DEFAULT_GUST_TAU_S,
        };
        spec.check()
            .map_err(|(name, why)| format!("{name}: {why}"))?;
        Ok(spec)
    }
}

/// The wind over a run, one value per simulator tick.
#[derive(Debug, Clone)]
pub struct WindField {
    steady: Vector,
    sigma: f64,
    a: f64,
    gust: Vector,
    rng: ChaCha8Rng,
    tick_ms: u64,
    /// The tick `gust` belongs to.
    at_tick: u64,
}

/// Decorrelates the wind's stream from the traffic's and the ADS-B
/// effects', which are seeded from the same run seed.
const WIND_STREAM: u64 = 0x5749_4E44; // "WIND"

impl WindField {
    /// The field of `spec` for a run seeded `seed`, sampled every `tick_ms`.
    pub fn new(spec: WindSpec, seed: u64, tick_ms: u64) -> Self {
        let dt = tick_ms as f64 / 1000.0;
        let a = (-dt / spec.gust_tau_s).exp();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ WIND_STREAM.rotate_left(32));
        // Start in the stationary distribution, not at zero gust.
        let gust =
            Vector::new(standard_normal(&mut rng), standard_normal(&mut rng)) * spec.gust_mps;
        Self {
            steady: spec.steady(),
            sigma: spec.gust_mps,
            a,
            gust,
            rng,
            tick_ms: tick_ms.max(1),
            at_tick: 0,
        }
    }

    /// The wind at simulated time `t_ms` (north, east), m/s. Times must not
    /// go backwards between calls (the process is advanced, not replayed).
    pub fn at(&mut self, t_ms: u64) -> Vector {
        let tick = t_ms / self.tick_ms;
        if self.sigma > 0.0 {
            let k = (1.0 - self.a * self.a).sqrt() * self.sigma;
            while self.at_tick < tick {
                let n = Vector::new(
                    standard_normal(&mut self.rng),
                    standard_normal(&mut self.rng),
                );
                self.gust = self.gust * self.a + n * k;
                self.at_tick += 1;
            }
        }
        self.steady + self.gust
    }
}

/// A standard normal sample without a further crate: `rand` 0.10 dropped
/// its normal distribution into `rand_distr`, and two Box-Muller lines do
/// not justify another dependency.
mod normal {
    use rand::RngExt;

    pub fn standard_normal(rng: &mut impl RngExt) -> f64 {
        // 1 - u in (0, 1]: ln never sees 0.
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_westerly_blows_towards_the_east() {
        let w: WindSpec = "5@270".parse().unwrap();
        let v = w.steady();
        assert!(v.x.abs() < 1e-9 && (v.y - 5.0).abs() < 1e-9, "{v:?}");
        let n: WindSpec = "3@0".parse().unwrap();
        assert!((n.steady().x + 3.0).abs() < 1e-9);
    }

    #[test]
    fn bad_wind_strings_are_refused_with_the_form() {
        for s in ["5", "x@1", "5@x", "-1@0", "5@0+-1", "5@0+nan"] {
            let e = s.parse::<WindSpec>().unwrap_err();
            assert!(e.contains("SPEED@FROM") || e.contains("wind."), "{s}: {e}");
        }
        assert!("calm".parse::<WindSpec>().unwrap().is_calm());
    }

    #[test]
    fn gusts_have_the_stated_spread_and_are_seeded() {
        let spec: WindSpec = "0@0+2".parse().unwrap();
        let mut f = WindField::new(spec, 7, 100);
        let mut g = WindField::new(spec, 7, 100);
        let mut h = WindField::new(spec, 8, 100);
        let n = 200_000u64;
        let (mut s2, mut differs) = (0.0, false);
        for k in 0..n {
            let v = f.at(k * 100);
            assert_eq!(v, g.at(k * 100));
            differs |= v != h.at(k * 100);
            s2 += v.x * v.x;
        }
        let sd = (s2 / n as f64).sqrt();
        // 200 000 ticks of a 100-tick correlation: ~2000 independent samples.
        assert!((sd - 2.0).abs() < 0.2, "gust sd {sd}");
        assert!(differs);
    }

    #[test]
    fn calm_is_zero_everywhere() {
        let mut f = WindField::new(WindSpec::CALM, 1, 100);
        assert_eq!(f.at(0), Vector::zeros());
        assert_eq!(f.at(1_000_000), Vector::zeros());
    }
}
