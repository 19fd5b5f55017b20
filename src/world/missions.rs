//! The missions of MAVLink traffic systems, downloaded within bounds: one
//! [`MissionClient`] per system the world follows (at most
//! [`MAX_TRAFFIC_SYSTEMS`]), each mission handed to the world with
//! [`World::set_system_mission`].
//!
//! Bounds (`[traffic]`): a system's mission is downloaded up to
//! `max_mission_items` items (its first ones; [`MissionClient::set_max_items`]),
//! and all of them together hold at most `max_mission_items_total`. A
//! download reserves its items when the vehicle says how many it has, so
//! downloads in progress count; when the reservation would go beyond the
//! total, the mission completed longest ago gives way (the world drops it,
//! and that system is predicted without its route until its mission
//! changes); when even that does not make room (the rest is downloads in
//! progress), the download takes what is left, or, with nothing left, gives
//! up and tries again later. Without the bounds 32 systems claiming 65 535
//! items each held some 230 MB.
//!
//! Units: vehicle milliseconds for the clients' timeouts.
//!
//! Limitations: the world holds the missions, this type only counts them:
//! a mission given to the world by another way is not counted.

use std::collections::BTreeMap;
use std::net::SocketAddr;

use serde::Serialize;
use tracing::info;

use crate::config::{Config, TrafficConfig};
use crate::link::dialect::MavAutopilot;
use crate::link::mission::{Mission, MissionClient, MissionSettings};
use crate::link::{MavHeader, MavMessage};

use super::{MAX_TRAFFIC_SYSTEMS, World};

/// How many traffic mission items are held.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MissionLimits {
    /// Most items downloaded from one system (home included).
    pub per_system: u16,
    /// Most items of all systems together, downloads in progress included.
    pub total: usize,
}

impl MissionLimits {
    /// The limits of `[traffic]`.
    pub fn from_config(traffic: &TrafficConfig) -> Self {
        Self {
            per_system: u16::try_from(traffic.max_mission_items).unwrap_or(u16::MAX),
            total: traffic.max_mission_items_total,
        }
    }
}

/// Counters of the traffic missions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TrafficMissionStats {
    /// Downloads completed.
    pub completed: u64,
    /// Of those, missions longer than the bound held in part.
    pub partial: u64,
    /// Missions dropped to make room for another download.
    pub evicted: u64,
    /// Downloads given up for want of room.
    pub abandoned: u64,
    /// Mission messages of a followed system from a sender not in
    /// `traffic.sources`, ignored.
    pub refused: u64,
    /// Most items held at once (see [`TrafficMissions::items_held`]).
    pub max_items_held: usize,
}

#[derive(Debug, Clone)]
struct Entry {
    client: MissionClient,
    /// Items reserved by the download in progress.
    reserved: usize,
    /// Items of the completed mission the world holds.
    held: usize,
    /// When it completed, in completion order (the oldest gives way first).
    completed: u64,
}

/// The traffic systems' mission clients within their bounds: see the
/// [module documentation](self).
#[derive(Debug, Clone)]
pub struct TrafficMissions {
    settings: MissionSettings,
    limits: MissionLimits,
    entries: BTreeMap<u8, Entry>,
    completions: u64,
    stats: TrafficMissionStats,
}

impl TrafficMissions {
    /// No system followed yet.
    pub fn new(settings: MissionSettings, limits: MissionLimits) -> Self {
        Self {
            settings,
            limits,
            entries: BTreeMap::new(),
            completions: 0,
            stats: TrafficMissionStats::default(),
        }
    }

    /// For `config`'s `[link]` (ids, timeouts) and `[traffic]` (bounds).
    pub fn from_config(config: &Config) -> Self {
        Self::new(
            MissionSettings::from_config(&config.link),
            MissionLimits::from_config(&config.traffic),
        )
    }

    /// The bounds.
    pub fn limits(&self) -> MissionLimits {
        self.limits
    }

    /// Systems followed.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when no system is followed.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The client of `system`.
    pub fn client(&self, system: u8) -> Option<&MissionClient> {
        self.entries.get(&system).map(|e| &e.client)
    }

    /// Items held: completed missions in the world plus the reservations of
    /// downloads in progress. Never more than [`MissionLimits::total`].
    pub fn items_held(&self) -> usize {
        self.entries.values().map(|e| e.held + e.reserved).sum()
    }

    /// Items received so far by downloads in progress (within their
    /// reservations).
    pub fn items_pending(&self) -> usize {
        self.entries
            .values()
            .map(|e| e.client.items_pending())
            .sum()
    }

    /// Completed missions held.
    pub fn missions_held(&self) -> usize {
        self.entries.values().filter(|e| e.held > 0).count()
    }

    /// Counters.
    pub fn stats(&self) -> TrafficMissionStats {
        self.stats
    }

    /// Starts following `system`/`component`, a traffic system the world has
    /// just registered (`Applied::new_traffic_system`): returns the request
    /// to send. A system already followed, or one beyond
    /// [`MAX_TRAFFIC_SYSTEMS`], gets nothing.
    pub fn add(
        &mut self,
        world: &World,
        system: u8,
        component: u8,
        now_ms: u64,
    ) -> Vec<MavMessage> {
        if self.entries.contains_key(&system) || self.entries.len() >= MAX_TRAFFIC_SYSTEMS {
            return Vec::new();
        }
        let home = world
            .systems()
            .get(&system)
            .is_some_and(|s| s.status.autopilot == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
        let mut client = MissionClient::new(system, component, self.settings);
        client.set_home_item(home);
        client.set_max_items(self.limits.per_system);
        let send = client.start(now_ms);
        self.entries.insert(
            system,
            Entry {
                client,
                reserved: 0,
                held: 0,
                completed: 0,
            },
        );
        send
    }

    /// A mission-protocol message (from anyone: only a followed system's,
    /// from a sender `traffic.sources` accepts, is read). A completed
    /// download goes to `world`; a new one makes room first. Returns what
    /// to send.
    pub fn on_message(
        &mut self,
        world: &mut World,
        header: &MavHeader,
        message: &MavMessage,
        from: Option<SocketAddr>,
        now_ms: u64,
    ) -> Vec<MavMessage> {
        let Ok(system) = u8::try_from(header.system_id) else {
            return Vec::new();
        };
        let Some(entry) = self.entries.get_mut(&system) else {
            return Vec::new();
        };
        if !world.accepts_traffic_from(system, from) {
            self.stats.refused += 1;
            return Vec::new();
        }
        let out = entry.client.on_message(header, message, now_ms);
        let mut send = out.send;
        if let Some(mission) = out.completed {
            self.complete(world, system, mission);
        }
        send.extend(self.reserve(world, system, now_ms));
        self.stats.max_items_held = self.stats.max_items_held.max(self.items_held());
        send
    }

    /// Advances every client's clock (retries, restarts). Returns what to
    /// send.
    pub fn on_timeout(&mut self, now_ms: u64) -> Vec<MavMessage> {
        let mut send = Vec::new();
        for entry in self.entries.values_mut() {
            send.extend(entry.client.on_timeout(now_ms));
            // A timeout only ends downloads (or restarts them from the
            // list): a reservation never grows here.
            let target = entry.client.download_target().map_or(0, usize::from);
            entry.reserved = entry.reserved.min(target);
        }
        send
    }

    /// Stops following the systems the world no longer follows (their
    /// missions went with them).
    pub fn retain_followed(&mut self, world: &World) {
        let systems = world.systems();
        self.entries.retain(|s, _| systems.contains_key(s));
    }

    /// The own autopilot rebooted: the clients' timers were on the old
    /// clock. Every download starts again now; the missions held stay in
    /// the world (and counted) until their new copies replace them.
    pub fn on_clock_reset(&mut self, now_ms: u64) -> Vec<MavMessage> {
        let mut send = Vec::new();
        for entry in self.entries.values_mut() {
            entry.reserved = 0;
            entry.client.reset();
            send.extend(entry.client.start(now_ms));
        }
        send
    }

    fn complete(&mut self, world: &mut World, system: u8, mission: Mission) {
        let Some(entry) = self.entries.get_mut(&system) else {
            return;
        };
        self.stats.completed += 1;
        if mission.is_partial() {
            self.stats.partial += 1;
        }
        self.completions += 1;
        entry.reserved = 0;
        entry.held = mission.len();
        entry.completed = self.completions;
        world.set_system_mission(system, mission);
    }

    /// Matches `system`'s reservation to its client's download: a new
    /// download reserves its items, making room as the module documentation
    /// says.
    fn reserve(&mut self, world: &mut World, system: u8, now_ms: u64) -> Vec<MavMessage> {
        let Some(entry) = self.entries.get_mut(&system) else {
            return Vec::new();
        };
        let target = entry.client.download_target().map_or(0, usize::from);
        if target <= entry.reserved {
            entry.reserved = target;
            return Vec::new();
        }
        entry.reserved = 0;
        let room = self.make_room(world, target);
        let Some(entry) = self.entries.get_mut(&system) else {
            return Vec::new();
        };
        if room == 0 {
            self.stats.abandoned += 1;
            return entry.client.abandon(now_ms);
        }
        if room < target {
            entry
                .client
                .limit_download(u16::try_from(room).unwrap_or(u16::MAX));
        }
        entry.reserved = entry.client.download_target().map_or(0, usize::from);
        Vec::new()
    }

    /// Frees up to `need` items, the oldest completed missions giving way;
    /// returns the room there is (at most `need`).
    fn make_room(&mut self, world: &mut World, need: usize) -> usize {
        loop {
            let free = self.limits.total.saturating_sub(self.items_held());
            if free >= need {
                return need;
            }
            let oldest = self
                .entries
                .iter()
                .filter(|(_, e)| e.held > 0)
                .min_by_key(|(s, e)| (e.completed, **s))
                .map(|(s, _)| *s);
            let Some(oldest) = oldest else {
                return free;
            };
            if let Some(e) = self.entries.get_mut(&oldest) {
                info!(
                    system = oldest,
                    "mission: dropping the mission of traffic system {oldest} ({} items) to make room (traffic.max_mission_items_total = {})",
                    e.held,
                    self.limits.total
                );
                e.held = 0;
            }
            world.clear_system_mission(oldest);
            self.stats.evicted += 1;
        }
    }
}
