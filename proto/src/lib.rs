//! Protobuf schemas of RoadRunner Fleet.
//!
//! Two packages:
//! - [`foxglove`]: sensor and visualisation messages wire-compatible with the public Foxglove
//!   schemas (same package, message names and field numbers), so recordings open in Foxglove and
//!   any Foxglove-aware tool.
//! - [`roadrunner::v1`]: project messages (odometry, BEV map sets, spool segment manifests, model
//!   manifests, shadow reports, fleet status).
//!
//! [`FILE_DESCRIPTOR_SET`] holds every compiled file plus all transitive imports;
//! [`descriptor_set_for`] cuts the minimal self-contained set for one message type, which is what an
//! MCAP schema record needs.

use std::collections::{BTreeSet, HashMap};

use prost::Message;
use prost_types::{FileDescriptorProto, FileDescriptorSet};

/// Foxglove-compatible messages (package `foxglove`).
#[allow(missing_docs, clippy::all)]
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// Project messages.
pub mod roadrunner {
    /// Version 1 of the project messages (package `roadrunner.v1`).
    #[allow(missing_docs, clippy::all)]
    pub mod v1 {
        include!(concat!(env!("OUT_DIR"), "/roadrunner.v1.rs"));
    }
}

pub use prost;
pub use prost_types::Timestamp;

/// Serialized `google.protobuf.FileDescriptorSet` of every schema file and all transitive imports.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/file_descriptor_set.bin"));

/// Errors from descriptor lookups.
#[derive(Debug, thiserror::Error)]
pub enum ProtoError {
    /// The embedded descriptor set failed to decode (a build defect, not a user error).
    #[error("embedded FileDescriptorSet is corrupt: {0}")]
    CorruptDescriptorSet(#[from] prost::DecodeError),
    /// No compiled schema defines the requested message.
    #[error(
        "no schema defines message type `{0}`; known types are listed by rr_proto::message_names()"
    )]
    UnknownMessage(String),
    /// A file imports a dependency that is not in the set.
    #[error(
        "schema file `{file}` imports `{dependency}`, which is missing from the descriptor set"
    )]
    MissingDependency {
        /// The importing file.
        file: String,
        /// The missing import.
        dependency: String,
    },
}

fn decoded_set() -> Result<FileDescriptorSet, ProtoError> {
    Ok(FileDescriptorSet::decode(FILE_DESCRIPTOR_SET)?)
}

fn message_full_names(file: &FileDescriptorProto) -> Vec<String> {
    fn walk(prefix: &str, msgs: &[prost_types::DescriptorProto], out: &mut Vec<String>) {
        for m in msgs {
            let name = format!("{prefix}.{}", m.name());
            walk(&name, &m.nested_type, out);
            out.push(name);
        }
    }
    let mut out = Vec::new();
    walk(file.package(), &file.message_type, &mut out);
    out
}

/// Full names (`package.Message`) of every message in the compiled schemas, sorted.
pub fn message_names() -> Result<Vec<String>, ProtoError> {
    let set = decoded_set()?;
    let mut names: Vec<String> = set.file.iter().flat_map(message_full_names).collect();
    names.sort();
    Ok(names)
}

/// The minimal serialized `FileDescriptorSet` that defines `full_name` (e.g. `foxglove.Grid`):
/// its file plus every transitive import, each file once, dependencies first.
pub fn descriptor_set_for(full_name: &str) -> Result<Vec<u8>, ProtoError> {
    let set = decoded_set()?;
    let by_name: HashMap<&str, &FileDescriptorProto> =
        set.file.iter().map(|f| (f.name(), f)).collect();
    let root = set
        .file
        .iter()
        .find(|f| message_full_names(f).iter().any(|n| n == full_name))
        .ok_or_else(|| ProtoError::UnknownMessage(full_name.to_string()))?;

    // Depth-first post-order so that every file follows its imports.
    let mut ordered: Vec<FileDescriptorProto> = Vec::new();
    let mut seen: BTreeSet<String> = BTreeSet::new();
    let mut stack: Vec<(&FileDescriptorProto, usize)> = vec![(root, 0)];
    seen.insert(root.name().to_string());
    while let Some((file, next)) = stack.pop() {
        if let Some(dep) = file.dependency.get(next) {
            stack.push((file, next + 1));
            if seen.insert(dep.clone()) {
                let dep_file =
                    by_name
                        .get(dep.as_str())
                        .ok_or_else(|| ProtoError::MissingDependency {
                            file: file.name().to_string(),
                            dependency: dep.clone(),
                        })?;
                stack.push((dep_file, 0));
            }
        } else {
            ordered.push(file.clone());
        }
    }
    Ok(FileDescriptorSet { file: ordered }.encode_to_vec())
}

/// Converts nanoseconds since the Unix epoch into a protobuf timestamp.
pub fn timestamp_from_nanos(nanos: u64) -> Timestamp {
    Timestamp {
        seconds: (nanos / 1_000_000_000) as i64,
        nanos: (nanos % 1_000_000_000) as i32,
    }
}

/// Converts a protobuf timestamp into nanoseconds since the Unix epoch, or `None` when it is
/// before the epoch or out of range.
pub fn timestamp_to_nanos(ts: &Timestamp) -> Option<u64> {
    if ts.seconds < 0 || ts.nanos < 0 || ts.nanos >= 1_000_000_000 {
        return None;
    }
    (ts.seconds as u64)
        .checked_mul(1_000_000_000)?
        .checked_add(ts.nanos as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Name;

    #[test]
    fn grid_descriptor_set_is_minimal_and_ordered() {
        let bytes = descriptor_set_for("foxglove.Grid").unwrap();
        let set = FileDescriptorSet::decode(bytes.as_slice()).unwrap();
        let names: Vec<&str> = set.file.iter().map(|f| f.name()).collect();
        assert_eq!(names.last(), Some(&"foxglove/Grid.proto"));
        for needed in [
            "foxglove/PackedElementField.proto",
            "foxglove/Pose.proto",
            "foxglove/Vector3.proto",
            "foxglove/Quaternion.proto",
            "foxglove/Vector2.proto",
            "google/protobuf/timestamp.proto",
        ] {
            assert!(names.contains(&needed), "{needed} missing from {names:?}");
        }
        assert_eq!(names.len(), 7, "unexpected extra files: {names:?}");
        // Each file appears after all of its imports.
        for (i, f) in set.file.iter().enumerate() {
            for dep in &f.dependency {
                let j = names.iter().position(|n| n == dep).unwrap();
                assert!(j < i, "{} precedes its import {dep}", f.name());
            }
        }
    }

    #[test]
    fn foxglove_field_numbers_match_public_spec() {
        let set = decoded_set().unwrap();
        let field = |msg: &str, field: &str| -> (i32, i32) {
            let file = set
                .file
                .iter()
                .find(|f| message_full_names(f).iter().any(|n| n == msg))
                .unwrap();
            let short = msg.rsplit('.').next().unwrap();
            let m = file
                .message_type
                .iter()
                .find(|m| m.name() == short)
                .unwrap();
            let f = m.field.iter().find(|f| f.name() == field).unwrap();
            (f.number(), f.r#type() as i32)
        };
        use prost_types::field_descriptor_proto::Type;
        let fixed32 = Type::Fixed32 as i32;
        assert_eq!(field("foxglove.Grid", "column_count"), (4, fixed32));
        assert_eq!(field("foxglove.Grid", "row_stride"), (6, fixed32));
        assert_eq!(field("foxglove.Grid", "cell_stride"), (7, fixed32));
        assert_eq!(field("foxglove.Grid", "data").0, 9);
        assert_eq!(field("foxglove.PointCloud", "point_stride"), (4, fixed32));
        assert_eq!(field("foxglove.PointCloud", "data").0, 6);
        assert_eq!(field("foxglove.CompressedImage", "frame_id").0, 4);
        assert_eq!(field("foxglove.CompressedImage", "format").0, 3);
        assert_eq!(field("foxglove.RawImage", "frame_id").0, 7);
        assert_eq!(field("foxglove.CameraCalibration", "frame_id").0, 9);
        assert_eq!(field("foxglove.CameraCalibration", "K").0, 6);
        assert_eq!(field("foxglove.FrameTransform", "rotation").0, 5);
        assert_eq!(field("foxglove.PackedElementField", "offset"), (2, fixed32));
    }

    #[test]
    fn packed_element_numeric_types_match_public_spec() {
        use foxglove::packed_element_field::NumericType;
        assert_eq!(NumericType::Uint8 as i32, 1);
        assert_eq!(NumericType::Int16 as i32, 4);
        assert_eq!(NumericType::Float32 as i32, 7);
        assert_eq!(NumericType::Float64 as i32, 8);
    }

    #[test]
    fn every_message_type_has_a_descriptor_set() {
        let names = message_names().unwrap();
        assert!(names.contains(&foxglove::Grid::full_name()));
        assert!(names.contains(&roadrunner::v1::MapSet::full_name()));
        for n in names {
            descriptor_set_for(&n).unwrap();
        }
    }

    #[test]
    fn unknown_message_is_a_clear_error() {
        let err = descriptor_set_for("foxglove.Nope").unwrap_err();
        assert!(err.to_string().contains("foxglove.Nope"));
    }

    #[test]
    fn timestamps_round_trip() {
        for n in [
            0u64,
            1,
            999_999_999,
            1_000_000_000,
            1_765_000_000_123_456_789,
        ] {
            assert_eq!(timestamp_to_nanos(&timestamp_from_nanos(n)), Some(n));
        }
        assert_eq!(
            timestamp_to_nanos(&Timestamp {
                seconds: -1,
                nanos: 0
            }),
            None
        );
    }
}
