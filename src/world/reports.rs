//! Traffic reports into the world model: `ADSB_VEHICLE`,
//! `UTM_GLOBAL_POSITION` and other systems' `GLOBAL_POSITION_INT`, decoded
//! with their flags and units, checked, and handed to the track table.
//!
//! Units: MAVLink's on the way in (degE7, mm, cm/s, cdeg, s), SI out.

use crate::link::dialect::{
    ADSB_VEHICLE_DATA, AdsbAltitudeType, AdsbFlags, GLOBAL_POSITION_INT_DATA,
    UTM_GLOBAL_POSITION_DATA, UtmDataAvailFlags,
};
use crate::model::{Point, Vector};

use super::plausibility::{Rejection, heading_cdeg, latitude, longitude};
use super::traffic::{self, Altitude, AltitudeDatum, Keys, OwnFix, Report, Source, TrackId};
use super::{Applied, HDG_UNKNOWN, MIN_COURSE_SPEED_MPS, World};

impl World {
    pub(super) fn own_fix(&self) -> Option<OwnFix> {
        self.own.as_ref().map(|o| OwnFix {
            position: o.position,
        })
    }

    pub(super) fn ingest(&mut self, report: Report<'_>) -> Result<TrackId, Rejection> {
        let own = self.own_fix();
        let id = self
            .traffic
            .ingest(report, self.settings.traffic.speed_ceiling_mps, own)?;
        self.counters.traffic_reports += 1;
        Ok(id)
    }

    pub(super) fn local(&self, lat_e7: i32, lon_e7: i32) -> Result<Point, Rejection> {
        let lat = latitude(lat_e7)?;
        let lon = longitude(lon_e7)?;
        if lat_e7 == 0 && lon_e7 == 0 {
            return Err(Rejection::NoPosition);
        }
        let frame = self.origin.as_ref().ok_or(Rejection::NoOrigin)?;
        frame.to_local(lat, lon).map_err(|_| Rejection::Latitude)
    }

    pub(super) fn check_speed(&self, speed: f64) -> Result<f64, Rejection> {
        if speed > self.settings.traffic.speed_ceiling_mps {
            Err(Rejection::Speed)
        } else {
            Ok(speed)
        }
    }

    pub(super) fn adsb(
        &mut self,
        d: &ADSB_VEHICLE_DATA,
        now_ms: u64,
    ) -> Result<Option<TrackId>, Rejection> {
        // The field is 32 bits wide but an ICAO address has 24: a sender
        // that sets only the high bits names no aircraft either.
        let icao = d.ICAO_address & 0x00FF_FFFF;
        if icao == 0 {
            return Err(Rejection::IcaoZero);
        }
        let own = self.settings.traffic.own_icao;
        if own == Some(d.ICAO_address) || own == Some(icao) {
            self.counters.own_echoes += 1;
            return Ok(None);
        }
        let flags = d.flags;
        if !flags.contains(AdsbFlags::ADSB_FLAGS_VALID_COORDS) {
            return Err(Rejection::NoPosition);
        }
        let position = self.local(d.lat, d.lon)?;
        if f64::from(d.tslc) > self.settings.traffic.track_timeout_s {
            return Err(Rejection::Stale);
        }
        let time_ms = now_ms.saturating_sub(u64::from(d.tslc) * 1000);
        let speed = if flags.contains(AdsbFlags::ADSB_FLAGS_VALID_VELOCITY) {
            Some(self.check_speed(f64::from(d.hor_velocity) / 100.0)?)
        } else {
            None
        };
        let course = if flags.contains(AdsbFlags::ADSB_FLAGS_VALID_HEADING) {
            Some(heading_cdeg(d.heading)?)
        } else {
            None
        };
        let altitude = flags
            .contains(AdsbFlags::ADSB_FLAGS_VALID_ALTITUDE)
            .then(|| Altitude {
                m: f64::from(d.altitude) / 1000.0,
                datum: match d.altitude_type {
                    AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC => AltitudeDatum::Msl,
                    AdsbAltitudeType::ADSB_ALTITUDE_TYPE_PRESSURE_QNH => AltitudeDatum::Pressure,
                },
                time_ms,
            });
        let callsign = flags
            .contains(AdsbFlags::ADSB_FLAGS_VALID_CALLSIGN)
            .then(|| d.callsign.to_str().ok().map(str::trim))
            .flatten()
            .filter(|s| !s.is_empty());
        self.ingest(Report {
            keys: Keys {
                icao: Some(icao),
                ..Keys::default()
            },
            source: Source::Adsb,
            position,
            time_ms,
            speed,
            course,
            altitude,
            next_waypoint: None,
            callsign,
        })
        .map(Some)
    }

    pub(super) fn utm(
        &mut self,
        d: &UTM_GLOBAL_POSITION_DATA,
        from_autopilot: bool,
        other_system: Option<u8>,
        now_ms: u64,
        applied: &mut Applied,
    ) -> Result<Option<TrackId>, Rejection> {
        let flags = d.flags;
        if !flags.contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE) {
            return Err(Rejection::NoPosition);
        }
        let position = self.local(d.lat, d.lon)?;
        if from_autopilot {
            // PX4 broadcasts the own aircraft's UTM position: that is us.
            let own_here = self
                .own
                .as_ref()
                .is_none_or(|o| (o.position - position).norm() < traffic::FUSION_DISTANCE_M);
            if own_here {
                self.counters.own_echoes += 1;
                return Ok(None);
            }
        }
        let (speed, course) =
            if flags.contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE) {
                let v = Vector::new(f64::from(d.vx), f64::from(d.vy)) / 100.0;
                let speed = self.check_speed(v.norm())?;
                (
                    Some(speed),
                    (speed >= MIN_COURSE_SPEED_MPS).then(|| v.y.atan2(v.x)),
                )
            } else {
                (None, None)
            };
        let altitude = flags
            .contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE)
            .then(|| Altitude {
                m: f64::from(d.alt) / 1000.0,
                datum: AltitudeDatum::Ellipsoid,
                time_ms: now_ms,
            });
        let next_waypoint =
            if flags.contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_NEXT_WAYPOINT_AVAILABLE) {
                match self.local(d.next_lat, d.next_lon) {
                    Ok(p) => Some(p),
                    Err(Rejection::NoPosition) => None,
                    Err(r) => {
                        // A bad intent does not spoil a good position.
                        let at = self.clock.now().unwrap_or(now_ms);
                        self.reject_field(r, "UTM_GLOBAL_POSITION next waypoint", at, applied);
                        None
                    }
                }
            } else {
                None
            };
        let uas_id = flags
            .contains(UtmDataAvailFlags::UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE)
            .then_some(d.uas_id)
            .filter(|id| id.iter().any(|&b| b != 0));
        let keys = Keys {
            icao: uas_id.as_ref().and_then(traffic::icao_from_uas_id),
            uas_id,
            system_id: other_system,
        };
        self.ingest(Report {
            keys,
            source: Source::Utm,
            position,
            time_ms: now_ms,
            speed,
            course,
            altitude,
            next_waypoint,
            callsign: None,
        })
        .map(Some)
    }

    pub(super) fn system_position(
        &mut self,
        system: u8,
        d: &GLOBAL_POSITION_INT_DATA,
        now_ms: u64,
    ) -> Result<Option<TrackId>, Rejection> {
        if !self.systems.contains_key(&system) {
            // Only systems whose heartbeat says they fly are traffic.
            return Ok(None);
        }
        let position = self.local(d.lat, d.lon)?;
        let v = Vector::new(f64::from(d.vx), f64::from(d.vy)) / 100.0;
        let speed = self.check_speed(v.norm())?;
        // Checked even when the velocity gives the course: a sender that
        // gets one field wrong is not believed on the others.
        let hdg = match d.hdg {
            HDG_UNKNOWN => None,
            h => Some(heading_cdeg(h)?),
        };
        let course = if speed >= MIN_COURSE_SPEED_MPS {
            Some(v.y.atan2(v.x))
        } else {
            hdg
        };
        self.ingest(Report {
            keys: Keys {
                system_id: Some(system),
                ..Keys::default()
            },
            source: Source::Mavlink,
            position,
            time_ms: now_ms,
            speed: Some(speed),
            course,
            altitude: Some(Altitude {
                m: f64::from(d.alt) / 1000.0,
                datum: AltitudeDatum::Msl,
                time_ms: now_ms,
            }),
            next_waypoint: None,
            callsign: None,
        })
        .map(Some)
    }
}
