//! The mission-download client: the MAVLink mission protocol, read side, as
//! a pure state machine the caller drives with messages and a clock.
//!
//! ```text
//!  us                                  vehicle (target system/component)
//!  MISSION_REQUEST_LIST  ───────────►
//!                        ◄───────────  MISSION_COUNT (n)
//!  MISSION_REQUEST_INT 0 ───────────►                 (legacy: MISSION_REQUEST)
//!                        ◄───────────  MISSION_ITEM_INT 0   (legacy: MISSION_ITEM)
//!  ...                                 ...
//!  MISSION_ACK (accepted)───────────►  after item n - 1
//! ```
//!
//! Every request is sent again after [`MissionSettings::timeout_ms`] without
//! the reply it waits for, up to [`MissionSettings::retries`] times; then the
//! download fails, and it starts over by itself after
//! [`MissionSettings::retry_after_failure_ms`]. An item request that stays
//! unanswered for [`LEGACY_AFTER_TRIES`] tries, or that the vehicle refuses
//! with `MAV_MISSION_UNSUPPORTED`, is sent as the legacy `MISSION_REQUEST`
//! from then on; `MISSION_ITEM` (float) is accepted as well as
//! `MISSION_ITEM_INT` at any time.
//!
//! Once a mission is held, the client watches for it to change and downloads
//! it again: `MISSION_CURRENT` with a different `mission_id`, a `total` that
//! matches neither convention (with or without the home item), a `seq` past
//! the end, a `mission_state` of "no mission" while we hold one (or the
//! reverse); an unsolicited `MISSION_COUNT` with a different count;
//! `MISSION_ITEM_REACHED` past the end; or someone else uploading to the
//! vehicle (a `MISSION_COUNT` or `MISSION_ITEM_INT` addressed to it): then
//! after the upload has been quiet for [`UPLOAD_SETTLE_MS`]. A signal that
//! fires again right after a download brought the same mission back is a
//! reporting convention we do not share, not a change: it is logged once and
//! ignored from then on, so the client never loops.
//!
//! ArduPilot stores the home position as item 0 (the first waypoint is seq
//! 1); PX4 does not. [`MissionClient::set_home_item`] says which (the caller
//! knows from the heartbeat's autopilot type), and [`Mission::home`] holds
//! item 0 apart from the waypoints.
//!
//! Units: times are milliseconds of whatever monotonic clock the caller
//! passes (the daemon passes the vehicle clock, so downloads behave the same
//! at any simulator speed-up); positions are degrees and metres as the items
//! carry them.
//!
//! A client may be capped ([`MissionClient::set_max_items`]): a vehicle that
//! says it has more items is asked for the first ones only and the download
//! is ended with `MAV_MISSION_OPERATION_CANCELLED` (the mission's
//! [`Mission::count`] still says how many there are). The client keeps no
//! copy of what it downloaded, only its length and a digest to tell it
//! again: the mission is the caller's.
//!
//! Limitations: the mission type is `MAV_MISSION_TYPE_MISSION` only (no
//! fences or rally points); one download at a time per vehicle; partial
//! downloads (`MISSION_REQUEST_PARTIAL_LIST`) are not used, so a capped
//! download holds the first items, not those around the active one.

// The legacy MISSION_REQUEST / MISSION_ITEM fallbacks are deprecated in
// MAVLink, and supporting autopilots that still need them is their purpose.
#![allow(deprecated)]

use std::collections::BTreeMap;

use tracing::{debug, info, warn};

use super::dialect::{
    MISSION_ACK_DATA, MISSION_REQUEST_DATA, MISSION_REQUEST_INT_DATA, MISSION_REQUEST_LIST_DATA,
    MavCmd, MavFrame, MavMissionResult, MavMissionType, MissionState,
};
use super::{Identity, MavHeader, MavMessage};

/// Item requests sent as `MISSION_REQUEST_INT` before trying the legacy
/// `MISSION_REQUEST` (an autopilot that ignores the former stays silent).
pub const LEGACY_AFTER_TRIES: u32 = 2;
/// Quiet time after someone else's upload traffic before downloading again, ms.
pub const UPLOAD_SETTLE_MS: u64 = 2_000;
/// `MISSION_CURRENT.total` when the vehicle does not say.
const TOTAL_UNKNOWN: u16 = u16::MAX;

/// One mission item as downloaded.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionItem {
    /// Sequence number on the vehicle.
    pub seq: u16,
    /// The command.
    pub command: MavCmd,
    /// The coordinate frame of `lat_deg`, `lon_deg`, `alt_m`.
    pub frame: MavFrame,
    /// Latitude (or local x for local frames), degrees.
    pub lat_deg: f64,
    /// Longitude (or local y), degrees.
    pub lon_deg: f64,
    /// Altitude in the item's frame, metres.
    pub alt_m: f64,
    /// `param1..param4` as sent.
    pub params: [f32; 4],
    /// The vehicle flagged it as the current item.
    pub current: bool,
    /// Continue to the next item when this one completes.
    pub autocontinue: bool,
}

impl MissionItem {
    /// Latitude and longitude in degrees when this is a navigation command
    /// with a usable global position; `None` for commands that do not move
    /// the aircraft, local frames, `0, 0` ("here", as takeoff and land use
    /// it) and values out of range.
    pub fn global_position(&self) -> Option<(f64, f64)> {
        if !is_positional(self.command) || !is_global(self.frame) {
            return None;
        }
        let (lat, lon) = (self.lat_deg, self.lon_deg);
        let usable = lat.is_finite()
            && lon.is_finite()
            && lat.abs() <= 90.0
            && lon.abs() <= 180.0
            && !(lat == 0.0 && lon == 0.0);
        usable.then_some((lat, lon))
    }
}

/// The mission item a `MISSION_ITEM_INT` or `MISSION_ITEM` of the mission
/// (not fence or rally) list carries, with the (system, component) it is
/// addressed to.
fn item_of(message: &MavMessage) -> Option<((u8, u8), MissionItem)> {
    // The two messages have the same fields; only x/y differ in encoding.
    macro_rules! item {
        ($d:expr, $degrees:expr) => {
            (
                ($d.target_system, $d.target_component),
                MissionItem {
                    seq: $d.seq,
                    command: $d.command,
                    frame: $d.frame,
                    lat_deg: $degrees($d.x),
                    lon_deg: $degrees($d.y),
                    alt_m: f64::from($d.z),
                    params: [$d.param1, $d.param2, $d.param3, $d.param4],
                    current: $d.current != 0,
                    autocontinue: $d.autocontinue != 0,
                },
            )
        };
    }
    let mission = MavMissionType::MAV_MISSION_TYPE_MISSION;
    match message {
        MavMessage::MISSION_ITEM_INT(d) if d.mission_type == mission => {
            Some(item!(d, |e7: i32| f64::from(e7) * 1e-7))
        }
        MavMessage::MISSION_ITEM(d) if d.mission_type == mission => Some(item!(d, f64::from)),
        _ => None,
    }
}

/// `header` is from `system` / `component` (0: any component).
fn from_vehicle(header: &MavHeader, system: u8, component: u8) -> bool {
    header.system_id == u32::from(system) && (component == 0 || header.component_id == component)
}

/// Navigation commands whose x/y are where the aircraft goes.
fn is_positional(command: MavCmd) -> bool {
    use MavCmd::*;
    matches!(
        command,
        MAV_CMD_NAV_WAYPOINT
            | MAV_CMD_NAV_SPLINE_WAYPOINT
            | MAV_CMD_NAV_LOITER_UNLIM
            | MAV_CMD_NAV_LOITER_TURNS
            | MAV_CMD_NAV_LOITER_TIME
            | MAV_CMD_NAV_LOITER_TO_ALT
            | MAV_CMD_NAV_LAND
            | MAV_CMD_NAV_TAKEOFF
            | MAV_CMD_NAV_VTOL_TAKEOFF
            | MAV_CMD_NAV_VTOL_LAND
    )
}

fn is_global(frame: MavFrame) -> bool {
    use MavFrame::*;
    matches!(
        frame,
        MAV_FRAME_GLOBAL
            | MAV_FRAME_GLOBAL_INT
            | MAV_FRAME_GLOBAL_RELATIVE_ALT
            | MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            | MAV_FRAME_GLOBAL_TERRAIN_ALT
            | MAV_FRAME_GLOBAL_TERRAIN_ALT_INT
    )
}

/// A downloaded mission.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mission {
    /// Item 0 when the vehicle keeps its home position there (ArduPilot).
    pub home: Option<MissionItem>,
    /// Every other item, in sequence order (`items[i].seq` increases).
    pub items: Vec<MissionItem>,
    /// `MISSION_COUNT.count`: items on the vehicle, home included.
    pub count: u16,
    /// `MISSION_COUNT.opaque_id` (0 when the vehicle does not send one).
    pub opaque_id: u32,
}

impl Mission {
    /// The same items as `other`, whichever was flagged current when each
    /// was downloaded (that flag moves as the vehicle flies).
    pub fn same_items(&self, other: &Mission) -> bool {
        let key = |m: &Mission| {
            m.home
                .iter()
                .chain(&m.items)
                .map(|i| MissionItem {
                    current: false,
                    ..i.clone()
                })
                .collect::<Vec<_>>()
        };
        self.count == other.count && key(self) == key(other)
    }

    /// True without any item but home.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// The items with a usable global position from sequence number `seq`
    /// on (a `seq` on a command that does not move the aircraft starts at the
    /// next one that does).
    pub fn waypoints_from(&self, seq: u16) -> impl Iterator<Item = &MissionItem> + '_ {
        self.items
            .iter()
            .filter(move |i| i.seq >= seq && i.global_position().is_some())
    }

    /// Items held, home included.
    pub fn len(&self) -> usize {
        self.items.len() + usize::from(self.home.is_some())
    }

    /// Fewer items held than the vehicle has (a capped download).
    pub fn is_partial(&self) -> bool {
        self.len() < usize::from(self.count)
    }

    /// A digest of everything in the mission, to tell whether a download
    /// brought the same one back without keeping a copy.
    fn digest(&self) -> u64 {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        self.count.hash(&mut h);
        self.opaque_id.hash(&mut h);
        for (i, item) in self.home.iter().chain(&self.items).enumerate() {
            (i, item.seq, item.command as u32, item.frame as u32).hash(&mut h);
            for x in [item.lat_deg, item.lon_deg, item.alt_m] {
                x.to_bits().hash(&mut h);
            }
            for p in item.params {
                p.to_bits().hash(&mut h);
            }
            (item.current, item.autocontinue).hash(&mut h);
        }
        self.home.is_some().hash(&mut h);
        h.finish()
    }
}

/// What a client remembers of the mission it downloaded last.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeldMission {
    /// `MISSION_COUNT.count`: items on the vehicle, home included.
    pub count: u16,
    /// Items downloaded, home included (fewer than `count` when capped).
    pub items: usize,
    /// Item 0 was the vehicle's home.
    pub home: bool,
    digest: u64,
}

impl HeldMission {
    fn of(mission: &Mission) -> Self {
        Self {
            count: mission.count,
            items: mission.len(),
            home: mission.home.is_some(),
            digest: mission.digest(),
        }
    }
}

/// How the client talks to one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MissionSettings {
    /// Who we are: requests come from, and replies must be addressed to, us.
    pub identity: Identity,
    /// Wait for a reply before asking again, ms.
    pub timeout_ms: u64,
    /// Times one request is repeated before the download fails.
    pub retries: u32,
    /// Wait after a failed download before starting over, ms.
    pub retry_after_failure_ms: u64,
}

impl MissionSettings {
    /// The settings of `[link]` for our `identity`.
    pub fn from_config(link: &crate::config::LinkConfig) -> Self {
        let timeout_ms = (link.mission_timeout_s * 1000.0).round().max(1.0) as u64;
        Self {
            identity: Identity {
                system_id: link.system_id,
                component_id: link.component_id,
            },
            timeout_ms,
            retries: link.mission_retries,
            // Long enough not to flood a vehicle that has no mission service,
            // short enough to pick a late autopilot up within a few seconds.
            retry_after_failure_ms: 4 * timeout_ms,
        }
    }
}

/// Where a download stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Nothing asked yet.
    Idle,
    /// Waiting for `MISSION_COUNT`.
    Listing,
    /// Waiting for item `next` of `count`.
    Items {
        /// Items on the vehicle.
        count: u16,
        /// The item asked for.
        next: u16,
    },
    /// A mission is held and watched for changes.
    Done,
    /// The last download gave up; it starts over later.
    Failed,
}

/// What [`MissionClient::on_message`] produced.
#[derive(Debug, Default)]
pub struct MissionOutput {
    /// Messages to send to the vehicle, in order.
    pub send: Vec<MavMessage>,
    /// A download that has just completed.
    pub completed: Option<Mission>,
}

/// Counters of one client.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct MissionStats {
    /// Downloads completed.
    pub downloads: u64,
    /// Downloads that gave up.
    pub failures: u64,
    /// Requests sent again after a timeout.
    pub retries: u64,
    /// Downloads started because the mission changed.
    pub changes: u64,
}

/// Which change signal fired, so that one that contradicts a fresh download
/// can be distrusted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Signal {
    MissionId,
    Total,
    SeqPastEnd,
    State,
    Count,
    Reached,
    Upload,
}

/// The mission-download state machine for one vehicle: see the [module
/// documentation](self).
#[derive(Debug, Clone)]
pub struct MissionClient {
    target_system: u8,
    target_component: u8,
    settings: MissionSettings,
    home_item: bool,
    phase: Phase,
    /// When the request in flight was sent, and how often it was repeated.
    sent_ms: u64,
    tries: u32,
    legacy: bool,
    failed_at: u64,
    opaque_id: u32,
    items: Vec<MissionItem>,
    home: Option<MissionItem>,
    held: Option<HeldMission>,
    /// `MISSION_CURRENT.mission_id` first seen with the held mission.
    baseline_id: Option<u32>,
    /// The signal that started the download in progress.
    trigger: Option<Signal>,
    distrusted: Vec<Signal>,
    restart_at: Option<u64>,
    stats: MissionStats,
    /// Most items downloaded from a longer mission.
    max_items: u16,
    /// Items the download in progress fetches (at most `max_items`).
    fetch: u16,
}

impl MissionClient {
    /// A client for the vehicle at `target_system`/`target_component`.
    pub fn new(target_system: u8, target_component: u8, settings: MissionSettings) -> Self {
        Self {
            target_system,
            target_component,
            settings,
            home_item: false,
            phase: Phase::Idle,
            sent_ms: 0,
            tries: 0,
            legacy: false,
            failed_at: 0,
            opaque_id: 0,
            items: Vec::new(),
            home: None,
            held: None,
            baseline_id: None,
            trigger: None,
            distrusted: Vec::new(),
            restart_at: None,
            stats: MissionStats::default(),
            max_items: u16::MAX,
            fetch: 0,
        }
    }

    /// Downloads at most `max_items` items (home included) of a longer
    /// mission: its first ones. Applies to the next `MISSION_COUNT`.
    pub fn set_max_items(&mut self, max_items: u16) {
        self.max_items = max_items.max(1);
    }

    /// The items the download in progress fetches, once the vehicle has
    /// said how many it has.
    pub fn download_target(&self) -> Option<u16> {
        matches!(self.phase, Phase::Items { .. }).then_some(self.fetch)
    }

    /// Fetches at most `items` in the download in progress (the caller's
    /// room for it); with no room at all, see [`MissionClient::abandon`].
    pub fn limit_download(&mut self, items: u16) {
        if let Phase::Items { next, .. } = self.phase {
            self.fetch = self.fetch.min(items).max(next.saturating_add(1));
        }
    }

    /// Gives the download in progress up (no room for it): it starts over
    /// after [`MissionSettings::retry_after_failure_ms`].
    pub fn abandon(&mut self, now_ms: u64) -> Vec<MavMessage> {
        if !matches!(self.phase, Phase::Listing | Phase::Items { .. }) {
            return Vec::new();
        }
        let cancel = matches!(self.phase, Phase::Items { .. })
            .then(|| self.ack(MavMissionResult::MAV_MISSION_OPERATION_CANCELLED));
        self.fail(now_ms, "no room for it");
        cancel.into_iter().collect()
    }

    /// Items received by the download in progress, home included.
    pub fn items_pending(&self) -> usize {
        self.items.len() + usize::from(self.home.is_some())
    }

    /// Whether the vehicle keeps home as item 0 (ArduPilot). Applies to the
    /// next download.
    pub fn set_home_item(&mut self, home_item: bool) {
        self.home_item = home_item;
    }

    /// The vehicle this client downloads from.
    pub fn target(&self) -> (u8, u8) {
        (self.target_system, self.target_component)
    }

    /// Where the download stands.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// What the last complete download held (the mission itself went to
    /// the caller).
    pub fn held(&self) -> Option<HeldMission> {
        self.held
    }

    /// Counters.
    pub fn stats(&self) -> MissionStats {
        self.stats
    }

    /// Starts a download now (again, if one is in progress or done). Returns
    /// the request to send.
    pub fn start(&mut self, now_ms: u64) -> Vec<MavMessage> {
        self.trigger = None;
        self.begin(now_ms)
    }

    fn begin(&mut self, now_ms: u64) -> Vec<MavMessage> {
        self.phase = Phase::Listing;
        self.items.clear();
        self.home = None;
        self.tries = 0;
        self.sent_ms = now_ms;
        self.restart_at = None;
        debug!(
            system = self.target_system,
            "mission: requesting the list from {}/{}", self.target_system, self.target_component
        );
        vec![self.request_list()]
    }

    /// Forget everything (the vehicle rebooted): back to [`Phase::Idle`].
    pub fn reset(&mut self) {
        let settings = self.settings;
        let (s, c, home) = (self.target_system, self.target_component, self.home_item);
        let (stats, max_items) = (self.stats, self.max_items);
        *self = Self::new(s, c, settings);
        self.home_item = home;
        self.stats = stats;
        self.max_items = max_items;
    }

    /// The earliest time at which [`MissionClient::on_timeout`] has work.
    pub fn deadline(&self) -> Option<u64> {
        match self.phase {
            Phase::Listing | Phase::Items { .. } => Some(self.sent_ms + self.settings.timeout_ms),
            Phase::Failed => Some(self.failed_at + self.settings.retry_after_failure_ms),
            Phase::Done | Phase::Idle => self.restart_at,
        }
    }

    /// Advances the clock: repeats a request that timed out, gives up after
    /// the retries, starts over after a failure or a change. Returns what to
    /// send.
    pub fn on_timeout(&mut self, now_ms: u64) -> Vec<MavMessage> {
        if self.deadline().is_none_or(|at| now_ms < at) {
            return Vec::new();
        }
        match self.phase {
            Phase::Listing | Phase::Items { .. } => {
                if self.tries >= self.settings.retries {
                    self.fail(now_ms, "no reply");
                    return Vec::new();
                }
                self.tries += 1;
                self.stats.retries += 1;
                self.sent_ms = now_ms;
                let message = match self.phase {
                    Phase::Items { next, .. } => {
                        if self.tries >= LEGACY_AFTER_TRIES && !self.legacy {
                            info!(
                                system = self.target_system,
                                "mission: no reply to MISSION_REQUEST_INT, trying the legacy MISSION_REQUEST"
                            );
                            self.legacy = true;
                        }
                        self.request_item(next)
                    }
                    _ => self.request_list(),
                };
                debug!(
                    system = self.target_system,
                    try_ = self.tries,
                    "mission: request timed out, asking again"
                );
                vec![message]
            }
            Phase::Failed | Phase::Done | Phase::Idle => self.begin(now_ms),
        }
    }

    fn fail(&mut self, now_ms: u64, why: &str) {
        warn!(
            system = self.target_system,
            "mission: download from {}/{} failed ({why}); trying again in {} ms",
            self.target_system,
            self.target_component,
            self.settings.retry_after_failure_ms
        );
        self.stats.failures += 1;
        self.phase = Phase::Failed;
        self.failed_at = now_ms;
        self.items.clear();
        self.home = None;
    }

    fn is_from_target(&self, header: &MavHeader) -> bool {
        from_vehicle(header, self.target_system, self.target_component)
    }

    fn addressed_to_us(&self, system: u8, component: u8) -> bool {
        let me = self.settings.identity;
        (system == 0 || system == me.system_id) && (component == 0 || component == me.component_id)
    }

    /// Feeds one received message. Messages not from the target vehicle, or
    /// not addressed to us, are ignored, except those that show someone else
    /// uploading a mission to it.
    pub fn on_message(
        &mut self,
        header: &MavHeader,
        message: &MavMessage,
        now_ms: u64,
    ) -> MissionOutput {
        let mut out = MissionOutput::default();
        if !self.is_from_target(header) {
            self.watch_uploads(header, message, now_ms);
            return out;
        }
        match message {
            MavMessage::MISSION_COUNT(d) => {
                if !self.addressed_to_us(d.target_system, d.target_component)
                    || d.mission_type != MavMissionType::MAV_MISSION_TYPE_MISSION
                {
                    return out;
                }
                self.on_count(d.count, d.opaque_id, now_ms, &mut out);
            }
            MavMessage::MISSION_ITEM_INT(_) | MavMessage::MISSION_ITEM(_) => {
                if let Some((to, item)) = item_of(message)
                    && self.addressed_to_us(to.0, to.1)
                {
                    self.on_item(item, now_ms, &mut out);
                }
            }
            MavMessage::MISSION_ACK(d) => {
                if !self.addressed_to_us(d.target_system, d.target_component) {
                    // The vehicle acknowledging someone else's upload: the
                    // mission on board has just changed.
                    if matches!(self.phase, Phase::Done) {
                        self.changed(Signal::Upload, now_ms, 0);
                    }
                    return out;
                }
                self.on_ack(d.mavtype, now_ms);
            }
            MavMessage::MISSION_CURRENT(d) => self.on_current(d, now_ms),
            MavMessage::MISSION_ITEM_REACHED(d) => {
                if let Some(m) = &self.held {
                    if m.count > 0 && d.seq >= m.count {
                        self.changed(Signal::Reached, now_ms, 0);
                    }
                }
            }
            _ => {}
        }
        out
    }

    fn on_count(&mut self, count: u16, opaque_id: u32, now_ms: u64, out: &mut MissionOutput) {
        match self.phase {
            Phase::Listing => {}
            Phase::Items { count: c, .. } if c == count => return,
            Phase::Items { .. } => {
                info!(
                    system = self.target_system,
                    "mission: count changed during the download, starting over"
                );
            }
            Phase::Done => {
                let held = self.held.map(|m| m.count);
                if held == Some(count) || self.distrusted.contains(&Signal::Count) {
                    return;
                }
                // An unsolicited count is as good as the reply to a list
                // request: go straight on to the items.
                info!(
                    system = self.target_system,
                    "mission: the vehicle now has {count} items; downloading them"
                );
                self.stats.changes += 1;
                self.trigger = Some(Signal::Count);
                self.restart_at = None;
            }
            Phase::Idle | Phase::Failed => return,
        }
        self.opaque_id = opaque_id;
        self.items.clear();
        self.home = None;
        self.tries = 0;
        self.sent_ms = now_ms;
        if count == 0 {
            out.send
                .push(self.ack(MavMissionResult::MAV_MISSION_ACCEPTED));
            self.finish(0, out);
            return;
        }
        self.fetch = count.min(self.max_items);
        if self.fetch < count {
            info!(
                system = self.target_system,
                "mission: the vehicle has {count} items; downloading the first {}", self.fetch
            );
        }
        self.phase = Phase::Items { count, next: 0 };
        out.send.push(self.request_item(0));
    }

    fn on_item(&mut self, item: MissionItem, now_ms: u64, out: &mut MissionOutput) {
        let Phase::Items { count, next } = self.phase else {
            return;
        };
        if item.seq != next {
            // A duplicate or an answer to an older request: the timeout asks
            // for the one we want again.
            return;
        }
        if item.seq == 0 && self.home_item {
            self.home = Some(item);
        } else {
            self.items.push(item);
        }
        self.tries = 0;
        self.sent_ms = now_ms;
        let next = next + 1;
        if next >= count {
            out.send
                .push(self.ack(MavMissionResult::MAV_MISSION_ACCEPTED));
            self.finish(count, out);
        } else if next >= self.fetch {
            // Capped: end the vehicle's transfer as MAVLink says a
            // cancelled download ends.
            out.send
                .push(self.ack(MavMissionResult::MAV_MISSION_OPERATION_CANCELLED));
            self.finish(count, out);
        } else {
            self.phase = Phase::Items { count, next };
            out.send.push(self.request_item(next));
        }
    }

    fn finish(&mut self, count: u16, out: &mut MissionOutput) {
        let mut items = std::mem::take(&mut self.items);
        items.shrink_to_fit();
        let mission = Mission {
            home: self.home.take(),
            items,
            count,
            opaque_id: self.opaque_id,
        };
        let held = HeldMission::of(&mission);
        if let Some(signal) = self.trigger.take() {
            if self.held == Some(held) && !self.distrusted.contains(&signal) {
                // The vehicle said "changed" and gave the same mission back.
                warn!(
                    system = self.target_system,
                    "mission: {signal:?} said the mission changed but it did not; ignoring that signal from now on"
                );
                self.distrusted.push(signal);
            }
        }
        info!(
            system = self.target_system,
            items = mission.items.len(),
            home = mission.home.is_some(),
            "mission: downloaded from {}/{}",
            self.target_system,
            self.target_component
        );
        self.stats.downloads += 1;
        self.phase = Phase::Done;
        self.baseline_id = None;
        self.held = Some(held);
        out.completed = Some(mission);
    }

    fn on_ack(&mut self, result: MavMissionResult, now_ms: u64) {
        if !matches!(self.phase, Phase::Listing | Phase::Items { .. }) {
            return;
        }
        match result {
            MavMissionResult::MAV_MISSION_ACCEPTED => {}
            MavMissionResult::MAV_MISSION_UNSUPPORTED if !self.legacy => {
                info!(
                    system = self.target_system,
                    "mission: MISSION_REQUEST_INT unsupported, using the legacy MISSION_REQUEST"
                );
                self.legacy = true;
                // Ask again at once in the legacy form.
                self.sent_ms = now_ms.saturating_sub(self.settings.timeout_ms);
            }
            other => self.fail(now_ms, &format!("vehicle answered {other:?}")),
        }
    }

    fn on_current(&mut self, d: &super::dialect::MISSION_CURRENT_DATA, now_ms: u64) {
        if !matches!(self.phase, Phase::Done) {
            return;
        }
        let Some(m) = self.held else { return };
        let home = u16::from(m.home);
        let waypoints = m.count.saturating_sub(home);
        if d.mission_id != 0 {
            match self.baseline_id {
                None => self.baseline_id = Some(d.mission_id),
                Some(id) if id != d.mission_id => {
                    return self.changed(Signal::MissionId, now_ms, 0);
                }
                Some(_) => {}
            }
        }
        // A sender without the MAVLink 2 extensions leaves total and state
        // at zero: that says nothing, not "no items".
        let total_given = d.total != TOTAL_UNKNOWN
            && !(d.total == 0 && d.mission_state == MissionState::MISSION_STATE_UNKNOWN);
        if total_given && d.total != m.count && d.total != waypoints {
            return self.changed(Signal::Total, now_ms, 0);
        }
        if m.count > 0 && d.seq >= m.count {
            return self.changed(Signal::SeqPastEnd, now_ms, 0);
        }
        let no_mission = d.mission_state == MissionState::MISSION_STATE_NO_MISSION;
        let has_state = d.mission_state != MissionState::MISSION_STATE_UNKNOWN;
        if has_state && no_mission != (waypoints == 0) {
            self.changed(Signal::State, now_ms, 0);
        }
    }

    /// Someone else's upload to the target: download again once it is quiet.
    fn watch_uploads(&mut self, header: &MavHeader, message: &MavMessage, now_ms: u64) {
        let me = self.settings.identity;
        if header.system_id == u32::from(me.system_id) && header.component_id == me.component_id {
            return;
        }
        // Companion computers share the autopilot's system id, so the
        // component tells an upload to the autopilot from one addressed to
        // us (which we do not serve) or to another component.
        let to_target = |system: u8, component: u8| {
            system == self.target_system
                && (component == 0
                    || self.target_component == 0
                    || component == self.target_component)
        };
        let to_target = match message {
            MavMessage::MISSION_COUNT(d) => {
                d.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION
                    && to_target(d.target_system, d.target_component)
            }
            MavMessage::MISSION_ITEM_INT(d) => {
                d.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION
                    && to_target(d.target_system, d.target_component)
            }
            MavMessage::MISSION_CLEAR_ALL(d) => to_target(d.target_system, d.target_component),
            _ => false,
        };
        if to_target && matches!(self.phase, Phase::Done) {
            self.changed(Signal::Upload, now_ms, UPLOAD_SETTLE_MS);
        }
    }

    /// The mission changed (by `signal`): download it again after `delay_ms`.
    fn changed(&mut self, signal: Signal, now_ms: u64, delay_ms: u64) {
        if self.distrusted.contains(&signal) {
            return;
        }
        if self.restart_at.is_none() {
            info!(
                system = self.target_system,
                "mission: the mission on {}/{} changed ({signal:?}); downloading it again",
                self.target_system,
                self.target_component
            );
            self.stats.changes += 1;
        }
        self.trigger = Some(signal);
        self.restart_at = Some(now_ms + delay_ms);
    }

    fn request_list(&self) -> MavMessage {
        MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: self.target_system,
            target_component: self.target_component,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        })
    }

    fn request_item(&self, seq: u16) -> MavMessage {
        if self.legacy {
            MavMessage::MISSION_REQUEST(MISSION_REQUEST_DATA {
                seq,
                target_system: self.target_system,
                target_component: self.target_component,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            })
        } else {
            MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq,
                target_system: self.target_system,
                target_component: self.target_component,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            })
        }
    }

    fn ack(&self, result: MavMissionResult) -> MavMessage {
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: self.target_system,
            target_component: self.target_component,
            mavtype: result,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: self.opaque_id,
        })
    }
}

/// A mission overheard: the vehicle's replies while someone else (a ground
/// station) downloads its mission. Every item is kept by sequence number, in
/// either encoding, whatever order and repeats they come in; when all of
/// them have been heard the mission is complete. Replies addressed to us are
/// left to the [`MissionClient`].
#[derive(Debug, Clone)]
pub struct MissionListener {
    target_system: u8,
    target_component: u8,
    identity: Identity,
    home_item: bool,
    count: Option<(u16, u32)>,
    items: BTreeMap<u16, MissionItem>,
}

impl MissionListener {
    /// Listens to `target_system` / `target_component` (0: any component);
    /// `settings.identity` is who we are.
    pub fn new(target_system: u8, target_component: u8, settings: MissionSettings) -> Self {
        Self {
            target_system,
            target_component,
            identity: settings.identity,
            home_item: true,
            count: None,
            items: BTreeMap::new(),
        }
    }

    /// Whether item 0 is the vehicle's home (ArduPilot) rather than a
    /// waypoint (PX4), as [`MissionClient::set_home_item`].
    pub fn set_home_item(&mut self, home_item: bool) {
        self.home_item = home_item;
    }

    /// Feeds one received message; returns a mission once every item of
    /// the last `MISSION_COUNT` heard has been heard.
    pub fn on_message(&mut self, header: &MavHeader, message: &MavMessage) -> Option<Mission> {
        if !from_vehicle(header, self.target_system, self.target_component) {
            return None;
        }
        let me = self.identity;
        let to_us = |(s, c): (u8, u8)| s == me.system_id && c == me.component_id;
        match message {
            MavMessage::MISSION_COUNT(d)
                if d.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION
                    && !to_us((d.target_system, d.target_component)) =>
            {
                self.items.clear();
                self.count = Some((d.count, d.opaque_id));
                if d.count == 0 {
                    return self.complete();
                }
            }
            _ => {
                let (to, item) = item_of(message)?;
                let (count, _) = self.count?;
                if to_us(to) || item.seq >= count {
                    return None;
                }
                self.items.insert(item.seq, item);
                if self.items.len() == usize::from(count) {
                    return self.complete();
                }
            }
        }
        None
    }

    fn complete(&mut self) -> Option<Mission> {
        let (count, opaque_id) = self.count.take()?;
        let mut items: Vec<MissionItem> = std::mem::take(&mut self.items).into_values().collect();
        let home =
            (self.home_item && items.first().is_some_and(|i| i.seq == 0)).then(|| items.remove(0));
        Some(Mission {
            home,
            items,
            count,
            opaque_id,
        })
    }
}
