//! What the daemon keeps across its own restarts: whether it held control.
//!
//! A daemon that crashes (or is SIGKILLed) while it holds control leaves the
//! aircraft in GUIDED / OFFBOARD with no one streaming: ArduCopter stops and
//! hovers there after `GUID_TIMEOUT`, in the path of the traffic it was
//! avoiding. So while it holds control the daemon keeps a small file,
//! `control.json` in the state directory (`[daemon] state_dir`), that says so;
//! a daemon that starts and finds it knows it must look at the autopilot's
//! first heartbeat and hand it to the failsafe if it is still in the guided
//! mode. The file is written atomically (a temporary file renamed over it)
//! and removed when control is given back.
//!
//! Limitations: one daemon per state directory. A file that cannot be
//! written is logged once and the daemon flies on without it.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tracing::{info, warn};

/// File name of the control state in the state directory.
pub const CONTROL_FILE: &str = "control.json";

/// What the file says.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControlState {
    /// We held (or were taking, or giving back) control.
    pub held_control: bool,
    /// The autopilot it was about, so another vehicle's file is not acted on.
    pub autopilot_system_id: u8,
    /// Its component.
    pub autopilot_component_id: u8,
    /// Wall time of the write, seconds since the Unix epoch (for people).
    pub written_unix_s: u64,
}

/// The control state file of one daemon.
#[derive(Debug)]
pub struct StateFile {
    path: PathBuf,
    autopilot: (u8, u8),
    written: Option<bool>,
    failed: bool,
}

impl StateFile {
    /// The file in `dir` for the autopilot `system`/`component`. The
    /// directory is created when missing.
    pub fn new(dir: &Path, system: u8, component: u8) -> Self {
        if let Err(e) = fs::create_dir_all(dir) {
            warn!(dir = %dir.display(), "state: cannot create the state directory: {e}");
        }
        Self {
            path: dir.join(CONTROL_FILE),
            autopilot: (system, component),
            written: None,
            failed: false,
        }
    }

    /// Where it is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// True when a previous run left word that it held control of this
    /// autopilot. A missing, unreadable or foreign file says no (and is
    /// logged when it is not missing).
    pub fn held_before(&self) -> bool {
        let text = match fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return false,
            Err(e) => {
                warn!(path = %self.path.display(), "state: cannot read the control state: {e}");
                return false;
            }
        };
        match serde_json::from_str::<ControlState>(&text) {
            Ok(s) => {
                s.held_control
                    && (s.autopilot_system_id, s.autopilot_component_id) == self.autopilot
            }
            Err(e) => {
                warn!(path = %self.path.display(), "state: the control state is not valid ({e}); ignoring it");
                false
            }
        }
    }

    /// Records whether we hold control now (written only when it changes).
    pub fn record(&mut self, held: bool) {
        if self.written == Some(held) {
            return;
        }
        let result = if held {
            self.write_held()
        } else {
            match fs::remove_file(&self.path) {
                Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
                _ => Ok(()),
            }
        };
        match result {
            Ok(()) => {
                self.written = Some(held);
                self.failed = false;
            }
            Err(e) => {
                if !self.failed {
                    warn!(path = %self.path.display(), "state: cannot record the control state ({e}); a restart will not know we held control");
                }
                self.failed = true;
            }
        }
    }

    fn write_held(&self) -> io::Result<()> {
        let state = ControlState {
            held_control: true,
            autopilot_system_id: self.autopilot.0,
            autopilot_component_id: self.autopilot.1,
            written_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
        };
        let text = serde_json::to_string(&state).map_err(io::Error::other)?;
        let tmp = self.path.with_extension("json.tmp");
        fs::write(&tmp, text)?;
        fs::rename(&tmp, &self.path)?;
        info!(path = %self.path.display(), "state: recorded that we hold control");
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("intentcas-state-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn held_control_survives_a_restart_and_is_cleared_on_release() {
        let d = dir("survives");
        let mut f = StateFile::new(&d, 1, 1);
        assert!(!f.held_before());
        f.record(true);
        assert!(StateFile::new(&d, 1, 1).held_before(), "a restart sees it");
        assert!(
            !StateFile::new(&d, 2, 1).held_before(),
            "another autopilot's word is not ours"
        );
        f.record(false);
        assert!(!StateFile::new(&d, 1, 1).held_before());
        let _ = fs::remove_dir_all(&d);
    }

    #[test]
    fn a_damaged_file_says_no() {
        let d = dir("damaged");
        let f = StateFile::new(&d, 1, 1);
        fs::write(f.path(), "{\"held_control\": tr").unwrap();
        assert!(!f.held_before());
        let _ = fs::remove_dir_all(&d);
    }
}
