//! Real segments and free ports for the hub's integration tests.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use gridmap::recording::{RecordingWriter, WriterOptions};
use rr_proto::foxglove::CompressedImage;
use rr_proto::roadrunner::v1::SegmentManifest;
use sha2::{Digest, Sha256};

/// Log time of the first message of every segment, ns since the Unix epoch.
pub const T0: u64 = 1_700_000_000_000_000_000;
const MS: u64 = 1_000_000;

/// A localhost TCP port nobody listens on (bound, read, released).
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// Incompressible bytes, so a segment's size follows its payload.
pub fn noise(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(6_364_136_223_846_793_005) | 1;
    (0..n)
        .map(|_| {
            x = x
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (x >> 56) as u8
        })
        .collect()
}

/// sha256 of `bytes`, lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A real segment `<vehicle>-d1-<seq>` of `images` incompressible 100 kB images 100 ms apart
/// (written by gridmap's recording writer, as the spool writes them) and its manifest.
pub fn make_segment(
    dir: &Path,
    vehicle: &str,
    seq: u64,
    images: u64,
) -> (SegmentManifest, PathBuf) {
    let id = format!("{vehicle}-d1-{seq:08}");
    let path = dir.join(format!("{id}.mcap"));
    let mut w = RecordingWriter::create(&path, WriterOptions::default()).unwrap();
    for i in 0..images {
        let t = T0 + (seq * 1000 + i * 100) * MS;
        let image = CompressedImage {
            timestamp: Some(rr_proto::timestamp_from_nanos(t)),
            frame_id: "cam".into(),
            data: noise(100_000, seq * 1000 + i),
            format: "jpeg".into(),
        };
        w.write("/camera/front/image", t, &image).unwrap();
    }
    let summary = w.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let range = summary.time_range.unwrap();
    let m = SegmentManifest {
        vehicle_id: vehicle.into(),
        segment_id: id,
        sequence: seq,
        start_time: Some(rr_proto::timestamp_from_nanos(range.start_ns)),
        end_time: Some(rr_proto::timestamp_from_nanos(range.end_ns)),
        distance_m: 10.0 * seq as f64,
        size_bytes: bytes.len() as u64,
        sha256: sha256_hex(&bytes),
        drive_id: "d1".into(),
        ..SegmentManifest::default()
    };
    (m, path)
}
