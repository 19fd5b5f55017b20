//! The daemon's MAVLink parameters: what a ground station (QGroundControl,
//! Mission Planner, MAVProxy) sees of our component, and the one switch it
//! may turn.
//!
//! [`ParamServer`] is a pure, synchronous server of the parameter protocol
//! (<https://mavlink.io/en/services/parameter.html>) for our component: it
//! takes received messages and returns what to send; nothing here reads a
//! clock or touches a socket.
//!
//! | name | meaning | access |
//! | --- | --- | --- |
//! | `CAS_ENABLE` | 1: may take control; 0: disabled (never engages, hands back if it holds control) | settable, 0 or 1 |
//! | `CAS_RHO_M` | separation radius rho (`controller.rho_m`), m | read-only |
//! | `CAS_FAILSAFE` | what the daemon asks for when it fails while holding control (`guidance.on_failure`, by index: 0 resume, 1 loiter, 2 rtl, 3 land) | read-only |
//! | `CAS_CLEAR_STEPS` | control steps clear of conflict before handing back (`guidance.clear_steps`) | read-only |
//! | `CAS_MARGIN_M` | conflict margin beyond rho (`guidance.conflict_margin_m`), m | read-only |
//!
//! The protocol, as the MAVLink documentation gives it:
//!
//! - `PARAM_REQUEST_LIST` to our system (or 0) and our component (or 0,
//!   `MAV_COMP_ID_ALL`, which is what QGroundControl sends): one
//!   `PARAM_VALUE` per parameter, each with its `param_index` and the
//!   `param_count`.
//! - `PARAM_REQUEST_READ`: by `param_index`, or by `param_id` when the index
//!   is -1 (the id is then ignored otherwise): that `PARAM_VALUE`.
//! - `PARAM_SET` of `CAS_ENABLE` to 0 or 1: applied, answered with the new
//!   value. A refused set (a read-only parameter, a value out of range or not
//!   a number) is answered with the current, unchanged value, so the ground
//!   station sees the write fail, and logged as a warning. A `PARAM_SET` or
//!   `PARAM_REQUEST_READ` of a name or index we do not have is not answered
//!   (the documented behaviour: there is no value to answer with, and
//!   `PARAM_ERROR` is still work in progress in `common.xml`); a set
//!   addressed to us by component is logged as a warning, one broadcast to
//!   every component is likely another component's and only logged at debug.
//!   A repeated `PARAM_SET` (the ground station missed our answer) is
//!   answered again and changes nothing.
//! - Messages for another system or component are ignored, as are frames
//!   from our own identity (reflected by a router).
//!
//! Every value is `MAV_PARAM_TYPE_REAL32`, the integers too. A float means
//! the same under both encodings a ground station may assume for a vehicle
//! (`MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST`, ArduPilot's, and
//! `..._BYTEWISE`, PX4's), and QGroundControl picks the encoding from the
//! autopilot's firmware, not per component: an integer type would read
//! wrongly on one of the two. Mission Planner shows every value as a float
//! anyway. The type in a `PARAM_SET` is not checked; its value is read as a
//! float. A bytewise-encoded integer 1 is then a tiny denormal and refused,
//! so no encoding can switch the daemon off or on by mistake.
//!
//! Limitations: nothing is stored here. `CAS_ENABLE` lasts as long as the
//! daemon unless its owner persists it and restores it with
//! [`ParamServer::set_enabled`]; a restore sends nothing by itself (see
//! [`ParamServer::param_value`]). Who may set `CAS_ENABLE` is whoever the link
//! accepts frames from: use MAVLink signing (`link.signing_key`) on a link
//! others can reach. No `PARAM_EXT_*`, no transactions, no parameter hash.

use tracing::{debug, info, warn};

use crate::config::Config;
use crate::link::dialect::{
    MavParamType, PARAM_REQUEST_READ_DATA, PARAM_SET_DATA, PARAM_VALUE_DATA,
};
use crate::link::{Identity, MavHeader, MavMessage};

/// Collision avoidance may take control (1) or is disabled (0).
pub const CAS_ENABLE: &str = "CAS_ENABLE";
/// The separation radius rho, m.
pub const CAS_RHO_M: &str = "CAS_RHO_M";
/// The failure action, by its index in `guidance.on_failure`'s list.
pub const CAS_FAILSAFE: &str = "CAS_FAILSAFE";
/// Control steps clear of conflict before handing back.
pub const CAS_CLEAR_STEPS: &str = "CAS_CLEAR_STEPS";
/// The conflict margin beyond rho, m.
pub const CAS_MARGIN_M: &str = "CAS_MARGIN_M";

/// `PARAM_REQUEST_READ.param_index` meaning "by name".
const READ_BY_NAME: i16 = -1;

/// One of our parameters, in the order of their `param_index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Param {
    /// [`CAS_ENABLE`].
    Enable,
    /// [`CAS_RHO_M`].
    RhoM,
    /// [`CAS_FAILSAFE`].
    Failsafe,
    /// [`CAS_CLEAR_STEPS`].
    ClearSteps,
    /// [`CAS_MARGIN_M`].
    MarginM,
}

impl Param {
    /// Every parameter, by index.
    pub const ALL: [Param; 5] = [
        Param::Enable,
        Param::RhoM,
        Param::Failsafe,
        Param::ClearSteps,
        Param::MarginM,
    ];

    /// The `param_id`.
    pub const fn name(self) -> &'static str {
        match self {
            Param::Enable => CAS_ENABLE,
            Param::RhoM => CAS_RHO_M,
            Param::Failsafe => CAS_FAILSAFE,
            Param::ClearSteps => CAS_CLEAR_STEPS,
            Param::MarginM => CAS_MARGIN_M,
        }
    }

    /// True when a ground station may set it.
    pub const fn settable(self) -> bool {
        matches!(self, Param::Enable)
    }

    /// The `param_index`.
    pub fn index(self) -> u16 {
        // ALL lists every variant, so the search always succeeds.
        Self::ALL.iter().position(|&p| p == self).unwrap_or(0) as u16
    }

    /// The parameter at `param_index`, if there is one.
    pub fn from_index(index: i16) -> Option<Param> {
        usize::try_from(index)
            .ok()
            .and_then(|i| Self::ALL.get(i).copied())
    }

    /// The parameter named by a `param_id` field: the bytes up to the first
    /// NUL, or all 16 when there is none (the field is NUL-terminated only
    /// when shorter). Case matters, as in ArduPilot and PX4.
    pub fn from_id(id: &[u8]) -> Option<Param> {
        let len = id.iter().position(|&b| b == 0).unwrap_or(id.len());
        let name = &id[..len];
        Self::ALL
            .iter()
            .copied()
            .find(|p| p.name().as_bytes() == name)
    }
}

/// The values served, with the one that may change.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamValues {
    /// `CAS_ENABLE`.
    pub enabled: bool,
    /// `CAS_RHO_M`, m.
    pub rho_m: f64,
    /// `CAS_FAILSAFE`.
    pub failsafe_index: u8,
    /// `CAS_CLEAR_STEPS`.
    pub clear_steps: usize,
    /// `CAS_MARGIN_M`, m.
    pub conflict_margin_m: f64,
}

impl ParamValues {
    /// The values of `config`, enabled, with the failure action given by its
    /// index (0 resume, 1 loiter, 2 rtl, 3 land).
    pub fn from_config(config: &Config, failsafe_index: u8) -> Self {
        Self {
            enabled: true,
            rho_m: config.controller.rho_m,
            failsafe_index,
            clear_steps: config.guidance.clear_steps,
            conflict_margin_m: config.guidance.conflict_margin_m,
        }
    }
}

/// What one received message produced.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParamOutcome {
    /// Messages to send now, in order (`PARAM_VALUE`s).
    pub send: Vec<MavMessage>,
    /// `CAS_ENABLE` changed to this.
    pub enable_changed: Option<bool>,
}

/// How a request was addressed to us.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Addressed {
    /// To our component.
    Us,
    /// To every component (0).
    All,
}

/// The parameter server: see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct ParamServer {
    identity: Identity,
    values: ParamValues,
}

impl ParamServer {
    /// A server for our component `identity` serving `values`.
    pub fn new(identity: Identity, values: ParamValues) -> Self {
        Self { identity, values }
    }

    /// `CAS_ENABLE`: collision avoidance may take control.
    pub fn enabled(&self) -> bool {
        self.values.enabled
    }

    /// Sets `CAS_ENABLE` without a request (a persisted value restored).
    pub fn set_enabled(&mut self, enabled: bool) {
        self.values.enabled = enabled;
    }

    /// The values served.
    pub fn values(&self) -> &ParamValues {
        &self.values
    }

    /// The value of `param` as sent.
    pub fn value(&self, param: Param) -> f32 {
        let v = &self.values;
        match param {
            Param::Enable => {
                if v.enabled {
                    1.0
                } else {
                    0.0
                }
            }
            Param::RhoM => v.rho_m as f32,
            Param::Failsafe => f32::from(v.failsafe_index),
            Param::ClearSteps => v.clear_steps as f32,
            Param::MarginM => v.conflict_margin_m as f32,
        }
    }

    /// The `PARAM_VALUE` of `param` (to announce a change made with
    /// [`ParamServer::set_enabled`], as the protocol asks of any change).
    pub fn param_value(&self, param: Param) -> MavMessage {
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: self.value(param),
            param_count: Param::ALL.len() as u16,
            param_index: param.index(),
            param_id: param.name().into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        })
    }

    /// Takes in one received message; anything but a parameter request for
    /// us gives nothing.
    pub fn on_message(&mut self, header: &MavHeader, message: &MavMessage) -> ParamOutcome {
        let mut out = ParamOutcome::default();
        if header.system_id == u32::from(self.identity.system_id)
            && header.component_id == self.identity.component_id
        {
            return out;
        }
        let (system, component) = match message {
            MavMessage::PARAM_REQUEST_LIST(r) => (r.target_system, r.target_component),
            MavMessage::PARAM_REQUEST_READ(r) => (r.target_system, r.target_component),
            MavMessage::PARAM_SET(s) => (s.target_system, s.target_component),
            _ => return out,
        };
        let Some(addressed) = self.addressed(system, component) else {
            return out;
        };
        match message {
            MavMessage::PARAM_REQUEST_LIST(_) => {
                out.send = Param::ALL.iter().map(|&p| self.param_value(p)).collect();
            }
            MavMessage::PARAM_REQUEST_READ(r) => self.read(header, r, addressed, &mut out),
            MavMessage::PARAM_SET(s) => self.set(header, s, addressed, &mut out),
            _ => {}
        }
        out
    }

    fn addressed(&self, system: u8, component: u8) -> Option<Addressed> {
        if system != 0 && system != self.identity.system_id {
            return None;
        }
        match component {
            0 => Some(Addressed::All),
            c if c == self.identity.component_id => Some(Addressed::Us),
            _ => None,
        }
    }

    fn read(
        &self,
        header: &MavHeader,
        r: &PARAM_REQUEST_READ_DATA,
        addressed: Addressed,
        out: &mut ParamOutcome,
    ) {
        let param = if r.param_index == READ_BY_NAME {
            Param::from_id(&r.param_id[..])
        } else {
            Param::from_index(r.param_index)
        };
        match param {
            Some(p) => out.send.push(self.param_value(p)),
            None if addressed == Addressed::Us => debug!(
                "params: {}/{} asked for {} (index {}), which we do not have",
                header.system_id,
                header.component_id,
                id_text(&r.param_id[..]),
                r.param_index
            ),
            None => {}
        }
    }

    fn set(
        &mut self,
        header: &MavHeader,
        s: &PARAM_SET_DATA,
        addressed: Addressed,
        out: &mut ParamOutcome,
    ) {
        let from = format!("{}/{}", header.system_id, header.component_id);
        let Some(param) = Param::from_id(&s.param_id[..]) else {
            let name = id_text(&s.param_id[..]);
            if addressed == Addressed::Us {
                warn!("params: {from} set {name}, which we do not have; not answered");
            } else {
                debug!("params: {from} set {name} on every component; not one of ours");
            }
            return;
        };
        let v = s.param_value;
        if !param.settable() {
            warn!(
                "params: {from} set {} to {v}: it is read-only (from the configuration); it stays {}",
                param.name(),
                self.value(param)
            );
        } else if v == 0.0 || v == 1.0 {
            let enabled = v == 1.0;
            if enabled != self.values.enabled {
                self.values.enabled = enabled;
                out.enable_changed = Some(enabled);
                if enabled {
                    info!("params: {from} set {CAS_ENABLE} = 1: collision avoidance enabled");
                } else {
                    warn!(
                        "params: {from} set {CAS_ENABLE} = 0: collision avoidance disabled, it will not take control"
                    );
                }
            }
        } else {
            warn!(
                "params: {from} set {} to {v}: only 0 or 1 is valid; it stays {}",
                param.name(),
                self.value(param)
            );
        }
        out.send.push(self.param_value(param));
    }
}

/// Whether `message` is a parameter request (for [`ParamServer::on_message`]).
pub fn is_param_message(message: &MavMessage) -> bool {
    matches!(
        message,
        MavMessage::PARAM_REQUEST_LIST(_)
            | MavMessage::PARAM_REQUEST_READ(_)
            | MavMessage::PARAM_SET(_)
    )
}

/// A `param_id` for a log line: up to the first NUL, non-ASCII escaped.
fn id_text(id: &[u8]) -> String {
    let len = id.iter().position(|&b| b == 0).unwrap_or(id.len());
    id[..len].escape_ascii().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::dialect::PARAM_REQUEST_LIST_DATA;

    const ME: Identity = Identity {
        system_id: 1,
        component_id: 191,
    };

    fn gcs() -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        }
    }

    fn server() -> ParamServer {
        let mut config = Config::default();
        config.controller.rho_m = 75.0;
        config.guidance.clear_steps = 4;
        config.guidance.conflict_margin_m = 12.5;
        ParamServer::new(ME, ParamValues::from_config(&config, 2))
    }

    fn list(system: u8, component: u8) -> MavMessage {
        MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: system,
            target_component: component,
        })
    }

    fn read_name(name: &str) -> MavMessage {
        MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 1,
            target_component: 191,
            param_id: name.into(),
        })
    }

    fn read_index(index: i16, name: &str) -> MavMessage {
        MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: index,
            target_system: 1,
            target_component: 191,
            param_id: name.into(),
        })
    }

    fn set_to(component: u8, name: &str, value: f32) -> MavMessage {
        MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: 1,
            target_component: component,
            param_id: name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        })
    }

    fn set(name: &str, value: f32) -> MavMessage {
        set_to(191, name, value)
    }

    /// The (name, value, index, count, type) of each `PARAM_VALUE`.
    fn values(out: &ParamOutcome) -> Vec<(String, f32, u16, u16, MavParamType)> {
        out.send
            .iter()
            .map(|m| match m {
                MavMessage::PARAM_VALUE(v) => (
                    v.param_id.to_str().unwrap().to_owned(),
                    v.param_value,
                    v.param_index,
                    v.param_count,
                    v.param_type,
                ),
                other => panic!("not a PARAM_VALUE: {other:?}"),
            })
            .collect()
    }

    fn one(out: &ParamOutcome) -> (String, f32) {
        let v = values(out);
        assert_eq!(v.len(), 1, "{v:?}");
        (v[0].0.clone(), v[0].1)
    }

    #[test]
    fn the_list_has_every_parameter_with_its_index_and_the_count() {
        let mut s = server();
        for component in [191, 0] {
            let out = s.on_message(&gcs(), &list(1, component));
            assert_eq!(out.enable_changed, None);
            let v = values(&out);
            let expected = [
                (CAS_ENABLE, 1.0),
                (CAS_RHO_M, 75.0),
                (CAS_FAILSAFE, 2.0),
                (CAS_CLEAR_STEPS, 4.0),
                (CAS_MARGIN_M, 12.5),
            ];
            assert_eq!(v.len(), expected.len());
            for (i, ((name, value), got)) in expected.iter().zip(&v).enumerate() {
                assert_eq!(got.0, *name);
                assert_eq!(got.1, *value, "{name}");
                assert_eq!(got.2, i as u16, "{name}");
                assert_eq!(got.3, 5, "{name}");
                assert_eq!(got.4, MavParamType::MAV_PARAM_TYPE_REAL32);
            }
        }
        // Broadcast to every system too.
        assert_eq!(s.on_message(&gcs(), &list(0, 0)).send.len(), 5);
    }

    #[test]
    fn names_fit_the_field_and_are_sent_nul_padded() {
        for p in Param::ALL {
            assert!(p.name().len() <= 16, "{}", p.name());
            let MavMessage::PARAM_VALUE(v) = server().param_value(p) else {
                unreachable!()
            };
            let raw: &[u8; 16] = &v.param_id;
            assert_eq!(&raw[..p.name().len()], p.name().as_bytes());
            assert!(raw[p.name().len()..].iter().all(|&b| b == 0));
        }
    }

    #[test]
    fn a_name_of_sixteen_characters_has_no_nul() {
        // The field is NUL-terminated only when shorter: a full-length id
        // that starts like ours is another name.
        let mut id = [b'X'; 16];
        id[..CAS_ENABLE.len()].copy_from_slice(CAS_ENABLE.as_bytes());
        assert_eq!(Param::from_id(&id), None);
        let mut id = [0u8; 16];
        id[..CAS_ENABLE.len()].copy_from_slice(CAS_ENABLE.as_bytes());
        assert_eq!(Param::from_id(&id), Some(Param::Enable));
        assert_eq!(Param::from_id(b"cas_enable"), None);
    }

    #[test]
    fn reads_by_name_and_by_index() {
        let mut s = server();
        assert_eq!(
            one(&s.on_message(&gcs(), &read_name(CAS_RHO_M))),
            (CAS_RHO_M.into(), 75.0)
        );
        // By index the name is ignored, even when it names another one.
        assert_eq!(
            one(&s.on_message(&gcs(), &read_index(3, CAS_RHO_M))),
            (CAS_CLEAR_STEPS.into(), 4.0)
        );
        assert_eq!(
            one(&s.on_message(&gcs(), &read_index(0, ""))),
            (CAS_ENABLE.into(), 1.0)
        );
        // Nothing to answer with: no answer.
        assert!(s.on_message(&gcs(), &read_index(5, "")).send.is_empty());
        assert!(s.on_message(&gcs(), &read_index(-2, "")).send.is_empty());
        assert!(
            s.on_message(&gcs(), &read_name("WPNAV_SPEED"))
                .send
                .is_empty()
        );
    }

    #[test]
    fn cas_enable_goes_to_zero_and_back() {
        let mut s = server();
        assert!(s.enabled());
        let out = s.on_message(&gcs(), &set(CAS_ENABLE, 0.0));
        assert_eq!(out.enable_changed, Some(false));
        assert_eq!(one(&out), (CAS_ENABLE.into(), 0.0));
        assert!(!s.enabled());
        assert_eq!(
            one(&s.on_message(&gcs(), &read_name(CAS_ENABLE))),
            (CAS_ENABLE.into(), 0.0)
        );
        // A repeated set (our answer was lost) is answered and changes nothing.
        let again = s.on_message(&gcs(), &set(CAS_ENABLE, 0.0));
        assert_eq!(again.enable_changed, None);
        assert_eq!(one(&again), (CAS_ENABLE.into(), 0.0));
        let out = s.on_message(&gcs(), &set(CAS_ENABLE, 1.0));
        assert_eq!(out.enable_changed, Some(true));
        assert_eq!(one(&out), (CAS_ENABLE.into(), 1.0));
        assert!(s.enabled());
        // To every component works as well (our names are ours alone).
        let out = s.on_message(&gcs(), &set_to(0, CAS_ENABLE, 0.0));
        assert_eq!(out.enable_changed, Some(false));
    }

    #[test]
    fn read_only_parameters_are_answered_unchanged() {
        let mut s = server();
        for (name, value) in [
            (CAS_RHO_M, 75.0),
            (CAS_FAILSAFE, 2.0),
            (CAS_CLEAR_STEPS, 4.0),
            (CAS_MARGIN_M, 12.5),
        ] {
            let out = s.on_message(&gcs(), &set(name, 1.0));
            assert_eq!(out.enable_changed, None);
            assert_eq!(one(&out), (name.into(), value));
        }
        assert_eq!(s.values(), server().values());
    }

    #[test]
    fn an_unknown_name_is_not_answered_and_changes_nothing() {
        let mut s = server();
        for component in [191, 0] {
            let out = s.on_message(&gcs(), &set_to(component, "WPNAV_SPEED", 0.0));
            assert_eq!(out, ParamOutcome::default());
        }
        assert!(s.enabled());
    }

    #[test]
    fn invalid_values_of_cas_enable_are_refused() {
        let bytewise_one = f32::from_bits(1);
        for v in [0.5, f32::NAN, f32::INFINITY, -1.0, 2.0, bytewise_one] {
            let mut s = server();
            s.set_enabled(false);
            let out = s.on_message(&gcs(), &set(CAS_ENABLE, v));
            assert_eq!(out.enable_changed, None, "{v}");
            assert_eq!(one(&out), (CAS_ENABLE.into(), 0.0), "{v}");
            assert!(!s.enabled());
        }
        // An integer type with a C-cast value (ArduPilot's encoding) is taken.
        let mut s = server();
        let MavMessage::PARAM_SET(mut d) = set(CAS_ENABLE, 0.0) else {
            unreachable!()
        };
        d.param_type = MavParamType::MAV_PARAM_TYPE_INT8;
        let out = s.on_message(&gcs(), &MavMessage::PARAM_SET(d));
        assert_eq!(out.enable_changed, Some(false));
    }

    #[test]
    fn messages_for_others_are_ignored() {
        let mut s = server();
        let others = [
            list(1, 1),
            list(2, 191),
            list(2, 0),
            set_to(1, CAS_ENABLE, 0.0),
            MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_value: 0.0,
                target_system: 2,
                target_component: 191,
                param_id: CAS_ENABLE.into(),
                param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
            }),
            MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: 0,
                target_system: 1,
                target_component: 1,
                param_id: "".into(),
            }),
            // The autopilot's own values are not requests.
            server().param_value(Param::Enable),
        ];
        for m in &others {
            assert_eq!(s.on_message(&gcs(), m), ParamOutcome::default(), "{m:?}");
        }
        assert!(s.enabled());
        // Our own frames, reflected back, are not requests either.
        let me = MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: 0,
        };
        assert!(s.on_message(&me, &set(CAS_ENABLE, 0.0)).send.is_empty());
        assert!(s.enabled());
    }

    #[test]
    fn param_messages_are_the_requests() {
        assert!(is_param_message(&list(1, 0)));
        assert!(is_param_message(&read_name(CAS_ENABLE)));
        assert!(is_param_message(&set(CAS_ENABLE, 1.0)));
        assert!(!is_param_message(&server().param_value(Param::Enable)));
    }

    #[test]
    fn a_restored_value_is_served() {
        let mut s = server();
        s.set_enabled(false);
        assert_eq!(
            one(&s.on_message(&gcs(), &read_name(CAS_ENABLE))),
            (CAS_ENABLE.into(), 0.0)
        );
    }
}
