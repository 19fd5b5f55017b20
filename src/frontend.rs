//! What both binaries, `intentcas` and `intentcas-sitl`, share at their edge:
//! reading the encounter named on the command line, parsing a speed-up,
//! logging to stderr, and waiting for SIGINT / SIGTERM. Errors are `anyhow` here, as in the binaries,
//! because they end as one line on stderr rather than being matched on.

use std::io::IsTerminal;
use std::path::Path;

use anyhow::{Result, bail};

use crate::encounter::Encounter;
use crate::scenarios;

/// Read an encounter from a file, or else the built-in encounter of that name.
pub fn load_encounter(name: &str) -> Result<Encounter> {
    let path = Path::new(name);
    if path.exists() {
        return Encounter::load(path).map_err(|e| anyhow::anyhow!("{e}"));
    }
    match scenarios::builtin(name) {
        Some(text) => Encounter::from_toml_str(text, name).map_err(|e| anyhow::anyhow!("{e}")),
        None => bail!(
            "no encounter file '{name}' and no built-in encounter of that name (built in: {})",
            scenarios::names().join(", ")
        ),
    }
}

/// When log lines carry ANSI colour codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogColour {
    /// `tracing-subscriber`'s choice: colour unless `NO_COLOR` is set.
    Default,
    /// Only when stderr is a terminal.
    WhenTerminal,
}

/// Logs go to stderr (stdout is for reports and `--json`), filtered by
/// `RUST_LOG`, `default_level` and above otherwise, without targets.
pub fn init_logging(default_level: &str, colour: LogColour) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false);
    match colour {
        LogColour::Default => builder.init(),
        LogColour::WhenTerminal => builder.with_ansi(std::io::stderr().is_terminal()).init(),
    }
}

/// The signal that ended [`shutdown_signal`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// SIGINT (Ctrl-C).
    Interrupt,
    /// SIGTERM.
    Terminate,
}

/// Completes on SIGINT or SIGTERM, saying which. A signal that cannot be
/// watched is logged and never completes, rather than stopping the run at
/// once.
pub async fn shutdown_signal() -> Signal {
    let interrupt = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!("cannot watch SIGINT: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!("cannot watch SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => Signal::Interrupt,
        () = terminate => Signal::Terminate,
    }
}

/// A speed-up over real time as every command takes it (`demo --speedup`,
/// `intentcas-sitl --speedup`, `replay --rate`): a positive factor `K`, or
/// `max` (any case) or `0` for as fast as the run can go (`None`).
pub fn parse_speedup(s: &str) -> std::result::Result<Option<f64>, String> {
    let s = s.trim();
    if s.eq_ignore_ascii_case("max") {
        return Ok(None);
    }
    match s.parse::<f64>() {
        Ok(0.0) => Ok(None),
        Ok(k) if k.is_finite() && k > 0.0 => Ok(Some(k)),
        _ => Err(format!(
            "'{s}' is not a positive factor, 0 or 'max' (1 is real time)"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::parse_speedup;

    #[test]
    fn speedups() {
        assert_eq!(parse_speedup("max"), Ok(None));
        assert_eq!(parse_speedup(" MAX "), Ok(None));
        assert_eq!(parse_speedup("0"), Ok(None));
        assert_eq!(parse_speedup("2.5"), Ok(Some(2.5)));
        for bad in ["-1", "inf", "NaN", "fast", ""] {
            let e = parse_speedup(bad).unwrap_err();
            assert!(e.contains("positive factor"), "{bad}: {e}");
        }
    }
}
