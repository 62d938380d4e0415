//! The fleet's Zenoh key space (documented in `edge/README.md`, "Key space").
//!
//! Every key a vehicle publishes starts with `fleet/<vehicle>/`, so access control can give each
//! vehicle exactly its own subtree, and a subscriber picks one vehicle or all (`fleet/*/...`).

/// Root of every fleet key.
pub const ROOT: &str = "fleet";

/// Whether `id` can be a key chunk and a file name: 1-64 characters of `[A-Za-z0-9_-]` (no
/// `/`, `*`, `$` or `?`, which mean something in key expressions).
pub fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// The keys of one vehicle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VehicleKeys {
    vehicle: String,
}

impl VehicleKeys {
    /// Keys of `vehicle` (checked with [`valid_id`] by the configuration).
    pub fn new(vehicle: &str) -> Self {
        Self {
            vehicle: vehicle.to_string(),
        }
    }

    fn key(&self, rest: &str) -> String {
        format!("{ROOT}/{}/{rest}", self.vehicle)
    }

    /// RoadRunner's production map, compact `roadrunner.v1.MapSet`.
    pub fn roadrunner_map(&self) -> String {
        self.key("roadrunner/map")
    }

    /// RoadRunner's production map as `foxglove.Grid`.
    pub fn roadrunner_grid(&self) -> String {
        self.key("roadrunner/grid")
    }

    /// X-Racer's map, compact `roadrunner.v1.MapSet`.
    pub fn xracer_map(&self) -> String {
        self.key("xracer/map")
    }

    /// X-Racer's map as `foxglove.Grid`.
    pub fn xracer_grid(&self) -> String {
        self.key("xracer/grid")
    }

    /// `roadrunner.v1.VehicleStatus`, once a second.
    pub fn status(&self) -> String {
        self.key("status")
    }

    /// The liveliness token: present while the agent runs.
    pub fn alive(&self) -> String {
        self.key("alive")
    }

    /// A sensor topic (`/lidar/front/points` -> `fleet/<v>/sensors/lidar/front/points`).
    pub fn sensor(&self, topic: &str) -> String {
        self.key(&format!("sensors/{}", topic.trim_start_matches('/')))
    }

    /// Every sensor topic of the vehicle.
    pub fn sensors_all(&self) -> String {
        self.key("sensors/**")
    }

    /// The spool's index of unacknowledged segments (queryable, `roadrunner.v1.SegmentIndex`).
    pub fn spool_index(&self) -> String {
        self.key("spool/index")
    }

    /// The bytes of one spool segment (queryable, parameters `offset` and `length`).
    pub fn spool_segment(&self, segment_id: &str) -> String {
        self.key(&format!("spool/segment/{segment_id}"))
    }

    /// The hub's acknowledgement of one segment (queryable, `roadrunner.v1.SegmentAck`).
    pub fn spool_ack(&self, segment_id: &str) -> String {
        self.key(&format!("spool/ack/{segment_id}"))
    }

    /// The agent's shadow-mode reports (`roadrunner.v1.ShadowReport`, one per report window).
    pub fn shadow_report(&self) -> String {
        self.key("shadow/report")
    }

    /// The recording topic of a sensor key, the inverse of [`Self::sensor`].
    pub fn topic_of_sensor_key(&self, key: &str) -> Option<String> {
        let prefix = self.key("sensors/");
        key.strip_prefix(&prefix).map(|rest| format!("/{rest}"))
    }
}

/// Bytes per upload chunk the hub asks for: 1 MiB, well above Zenoh's 64 KiB fragment size
/// (so per-query overhead is small) and small enough that a lost link costs one chunk.
pub const UPLOAD_CHUNK_BYTES: u64 = 1 << 20;

/// The most bytes a vehicle serves in one chunk reply.
pub const MAX_UPLOAD_CHUNK_BYTES: u64 = 4 << 20;

/// The vehicle id in a key `fleet/<vehicle>/...`.
pub fn vehicle_of_key(key: &str) -> Option<&str> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let id = rest.split('/').next()?;
    valid_id(id).then_some(id)
}

/// Root of the hub's model assignments: `hub/assignments/<group>` carries the group's signed
/// [`model_registry::ModelAssignment`] (put when it changes and periodically, and a queryable
/// for agents that start later). Only the hub may write under `hub/` (access control in
/// `deploy/`); the signature makes a forged one useless even on an open transport.
pub const ASSIGNMENTS_ROOT: &str = "hub/assignments";

/// The key of one group's assignment.
pub fn assignment_key(group: &str) -> String {
    format!("{ASSIGNMENTS_ROOT}/{group}")
}

/// Every vehicle's shadow reports, for the hub's rollout controller.
pub fn all_shadow_reports() -> String {
    format!("{ROOT}/*/shadow/report")
}

/// Liveliness tokens of every vehicle, for the hub and `rr-fleet status`.
pub fn all_alive() -> String {
    format!("{ROOT}/*/alive")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_per_vehicle_and_sensor_topics_round_trip() {
        let k = VehicleKeys::new("veh-1");
        assert_eq!(k.roadrunner_map(), "fleet/veh-1/roadrunner/map");
        assert_eq!(k.xracer_grid(), "fleet/veh-1/xracer/grid");
        assert_eq!(k.alive(), "fleet/veh-1/alive");
        let key = k.sensor("/lidar/front/points");
        assert_eq!(key, "fleet/veh-1/sensors/lidar/front/points");
        assert_eq!(
            k.topic_of_sensor_key(&key).as_deref(),
            Some("/lidar/front/points")
        );
        assert_eq!(k.topic_of_sensor_key("fleet/veh-2/sensors/odom"), None);
        assert_eq!(k.spool_segment("s-1"), "fleet/veh-1/spool/segment/s-1");
        assert_eq!(vehicle_of_key("fleet/veh-1/alive"), Some("veh-1"));
        assert_eq!(k.shadow_report(), "fleet/veh-1/shadow/report");
        assert_eq!(assignment_key("canary"), "hub/assignments/canary");
        assert_eq!(vehicle_of_key("fleet/a*b/alive"), None);
        assert!(valid_id("veh_2-A"));
        for bad in ["", "a/b", "a*", "$x", &"x".repeat(65)] {
            assert!(!valid_id(bad), "{bad}");
        }
    }
}
