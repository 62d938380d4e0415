//! Checks of a vehicle's [`SegmentManifest`] before the hub acts on it: its ids become file
//! names and key chunks, its hash names a blob, its size bounds a transfer, so nothing in it is
//! trusted unchecked.

use edge::keys::valid_id;
use rr_proto::roadrunner::v1::SegmentManifest;

/// Largest segment the hub accepts by default: 8 GiB, far above the spool's 256 MiB segments,
/// low enough that a corrupt size field cannot make the hub fill its disk.
pub const DEFAULT_MAX_SEGMENT_BYTES: u64 = 8 << 30;

/// Why a manifest is unusable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ManifestError {
    /// The manifest names another vehicle than the one whose key space served it.
    #[error(
        "manifest of segment `{segment_id}` names vehicle `{found}` but was served under \
         fleet/{expected}/; check the vehicle's [vehicle] id against its Zenoh credentials"
    )]
    VehicleMismatch {
        /// The vehicle of the key.
        expected: String,
        /// The vehicle in the manifest.
        found: String,
        /// The segment.
        segment_id: String,
    },
    /// The segment id cannot be a file name and key chunk.
    #[error("segment id `{0}` is not 1-64 characters of [A-Za-z0-9_-]")]
    SegmentId(String),
    /// The hash is not lowercase hex sha256.
    #[error("segment `{segment_id}`: sha256 `{found}` is not 64 lowercase hex digits")]
    Sha256 {
        /// The segment.
        segment_id: String,
        /// The field's content.
        found: String,
    },
    /// A finalised segment has at least an MCAP header and footer.
    #[error("segment `{0}` has size_bytes = 0; a finalised segment is never empty")]
    Empty(String),
    /// The size is above the hub's limit.
    #[error(
        "segment `{segment_id}` claims {size} bytes, above the hub's limit of {max} bytes; \
         raise the ingest's max_segment_bytes if that is real"
    )]
    TooLarge {
        /// The segment.
        segment_id: String,
        /// Its claimed size.
        size: u64,
        /// The limit.
        max: u64,
    },
}

/// Whether `s` is a sha256 digest as the fleet writes it: 64 lowercase hex digits.
pub fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

/// Checks `m`, served under `fleet/<vehicle>/`, against the protocol and the `max_bytes` limit.
pub fn validate(m: &SegmentManifest, vehicle: &str, max_bytes: u64) -> Result<(), ManifestError> {
    if !valid_id(&m.segment_id) {
        return Err(ManifestError::SegmentId(m.segment_id.clone()));
    }
    if m.vehicle_id != vehicle {
        return Err(ManifestError::VehicleMismatch {
            expected: vehicle.to_string(),
            found: m.vehicle_id.clone(),
            segment_id: m.segment_id.clone(),
        });
    }
    if !is_sha256_hex(&m.sha256) {
        return Err(ManifestError::Sha256 {
            segment_id: m.segment_id.clone(),
            found: m.sha256.clone(),
        });
    }
    if m.size_bytes == 0 {
        return Err(ManifestError::Empty(m.segment_id.clone()));
    }
    if m.size_bytes > max_bytes {
        return Err(ManifestError::TooLarge {
            segment_id: m.segment_id.clone(),
            size: m.size_bytes,
            max: max_bytes,
        });
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn good() -> SegmentManifest {
        SegmentManifest {
            vehicle_id: "veh-1".into(),
            segment_id: "veh-1-d1-00000003".into(),
            size_bytes: 1234,
            sha256: "ab".repeat(32),
            ..SegmentManifest::default()
        }
    }

    #[test]
    fn each_field_is_checked_and_named() {
        assert_eq!(validate(&good(), "veh-1", 2000), Ok(()));
        let e = validate(&good(), "veh-2", 2000).unwrap_err();
        assert!(matches!(e, ManifestError::VehicleMismatch { .. }), "{e}");
        assert!(e.to_string().contains("veh-2") && e.to_string().contains("veh-1"));
        let m = SegmentManifest {
            segment_id: "../../etc".into(),
            ..good()
        };
        assert_eq!(
            validate(&m, "veh-1", 2000),
            Err(ManifestError::SegmentId("../../etc".into()))
        );
        for bad in [
            "AB".repeat(32),
            "ab".repeat(31),
            format!("{}g", "a".repeat(63)),
        ] {
            let m = SegmentManifest {
                sha256: bad.clone(),
                ..good()
            };
            assert!(
                matches!(
                    validate(&m, "veh-1", 2000),
                    Err(ManifestError::Sha256 { .. })
                ),
                "{bad}"
            );
        }
        let empty = SegmentManifest {
            size_bytes: 0,
            ..good()
        };
        assert!(matches!(
            validate(&empty, "veh-1", 2000),
            Err(ManifestError::Empty(_))
        ));
        let e = validate(&good(), "veh-1", 1233).unwrap_err().to_string();
        assert!(e.contains("1234") && e.contains("1233"), "{e}");
        assert!(validate(&good(), "veh-1", 1234).is_ok());
    }
}
