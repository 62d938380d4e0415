//! The RoadRunner Fleet model registry (issue 8): immutable, content-addressed, signed model
//! versions with lineage, status, per-group aliases and an append-only audit log, on `sled`.
