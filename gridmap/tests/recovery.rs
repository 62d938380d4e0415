//! Crash recovery: a recording cut at any byte gives back exactly the messages of the chunks that
//! were complete before the cut, plus a report for the rest, and never panics.

use std::fs;
use std::path::Path;

use gridmap::recording::{
    ChunkInfo, RecordingError, RecordingReader, RecordingWriter, StopReason, WriterOptions,
};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rr_proto::foxglove::{Pose, Quaternion, Vector3};
use rr_proto::roadrunner::v1::{
    LayerEncoding, LayerKind, MapFrameKind, MapLayer, MapSet, Odometry, PlanarPose,
};
use rr_proto::timestamp_from_nanos;

const T0: u64 = 1_765_000_000_000_000_000;

/// One message as written: topic, log time and encoded bytes.
struct Written {
    topic: &'static str,
    log_time_ns: u64,
    data: Vec<u8>,
}

fn odometry(rng: &mut ChaCha8Rng, t: u64) -> Odometry {
    Odometry {
        timestamp: Some(timestamp_from_nanos(t)),
        frame_id: "odom".into(),
        child_frame_id: "base".into(),
        pose: Some(Pose {
            position: Some(Vector3 {
                x: rng.random_range(-100.0..100.0),
                y: rng.random_range(-100.0..100.0),
                z: rng.random_range(-1.0..1.0),
            }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }),
        }),
        linear_velocity: Some(Vector3 {
            x: rng.random_range(0.0..8.0),
            y: 0.0,
            z: 0.0,
        }),
        angular_velocity: None,
        distance_travelled_m: rng.random_range(0.0..1e4),
        pose_covariance: Vec::new(),
    }
}

fn map_set(rng: &mut ChaCha8Rng, t: u64, seq: u64) -> MapSet {
    let cells = rng.random_range(16..160usize);
    let data: Vec<u8> = (0..cells)
        .flat_map(|_| rng.random_range(0.0f32..1.0).to_le_bytes())
        .collect();
    MapSet {
        timestamp: Some(timestamp_from_nanos(t)),
        frame_id: "odom".into(),
        vehicle_id: "rr-03".into(),
        frame_kind: MapFrameKind::YawFixed as i32,
        center: Some(PlanarPose {
            x: 1.0,
            y: 2.0,
            z: 0.0,
            yaw: 0.0,
        }),
        resolution: 0.2,
        rows: 1,
        cols: cells as u32,
        layers: vec![MapLayer {
            name: "traversability".into(),
            encoding: LayerEncoding::Float32 as i32,
            scale: 1.0,
            offset: 0.0,
            data,
            kind: LayerKind::Scalar as i32,
        }],
        source: None,
        sequence: seq,
    }
}

/// Writes 240 messages (odometry and map sets of varying size) in chunks of about 2 KiB.
fn write_recording(path: &Path) -> Result<Vec<Written>, RecordingError> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let options = WriterOptions {
        chunk_size: 2048,
        ..WriterOptions::default()
    };
    let mut writer = RecordingWriter::create(path, options)?;
    let mut written = Vec::new();
    for i in 0..240u64 {
        let t = T0 + i * 10_000_000;
        let (topic, data) = if i % 3 == 2 {
            let msg = map_set(&mut rng, t, i);
            writer.write("/map", t, &msg)?;
            ("/map", msg.encode_to_vec())
        } else {
            let msg = odometry(&mut rng, t);
            writer.write("/odom", t, &msg)?;
            ("/odom", msg.encode_to_vec())
        };
        written.push(Written {
            topic,
            log_time_ns: t,
            data,
        });
    }
    writer.finish()?;
    Ok(written)
}

#[test]
fn every_cut_keeps_exactly_the_complete_chunks() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("drive.mcap");
    let written = write_recording(&path).expect("write recording");
    let bytes = fs::read(&path).expect("read recording");
    let len = bytes.len();

    let intact = RecordingReader::open(&path).expect("open intact recording");
    let chunks: Vec<ChunkInfo> = intact.chunks().cloned().collect();
    assert!(chunks.len() >= 20, "only {} chunks", chunks.len());
    assert_eq!(intact.messages().count(), written.len());
    // Messages per chunk, from the chunk index's time span and what was written (log times
    // strictly increase, so the spans partition the messages).
    let per_chunk: Vec<usize> = chunks
        .iter()
        .map(|c| {
            written
                .iter()
                .filter(|w| (c.message_start_ns..=c.message_end_ns).contains(&w.log_time_ns))
                .count()
        })
        .collect();
    assert_eq!(per_chunk.iter().sum::<usize>(), written.len());

    let header_len = {
        let mut l = [0u8; 8];
        l.copy_from_slice(&bytes[9..17]);
        u64::from_le_bytes(l) as usize
    };
    let header_end = 8 + 9 + header_len;
    let first = &chunks[0];
    let last = &chunks[chunks.len() - 1];
    let footer_start = len - (1 + 8 + 20 + 8);
    let mut cuts = vec![
        0,
        1,
        4,
        7,
        8,
        9,
        header_end - 1,
        header_end,
        header_end + 1,
        first.offset as usize + 20,
        first.end_offset() as usize - 1,
        first.end_offset() as usize,
        (last.offset + last.length / 2) as usize,
        last.end_offset() as usize - 1,
        last.end_offset() as usize,
        footer_start - 1,
        footer_start,
        len - 1,
        len,
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    cuts.extend((0..200).map(|_| rng.random_range(0..=len)));

    let cut_path = dir.path().join("cut.mcap");
    for cut in cuts {
        fs::write(&cut_path, &bytes[..cut]).expect("write cut copy");
        let complete = chunks
            .iter()
            .take_while(|c| c.end_offset() as usize <= cut)
            .count();
        let expected: usize = per_chunk[..complete].iter().sum();

        let (reader, report) = RecordingReader::recover(&cut_path)
            .unwrap_or_else(|e| panic!("cut at {cut}: recover failed: {e}"));
        assert_eq!(
            report.chunks_recovered as usize, complete,
            "cut at {cut}: {report}"
        );
        assert_eq!(
            report.messages_recovered as usize, expected,
            "cut at {cut}: {report}"
        );
        assert_eq!(report.file_bytes as usize, cut);
        assert!(
            report.valid_data_end as usize <= cut,
            "cut at {cut}: {report}"
        );
        if complete > 0 {
            assert!(report.valid_data_end >= chunks[complete - 1].end_offset());
        }
        if report.stop == StopReason::DataEnd {
            assert_eq!(report.bytes_lost, 0, "cut at {cut}: {report}");
        } else {
            assert_eq!(
                report.bytes_lost as usize,
                cut - report.valid_data_end as usize,
                "cut at {cut}: {report}"
            );
        }
        assert!(report.damaged_chunks.is_empty(), "cut at {cut}: {report}");
        let text = report.to_string();
        assert!(
            text.contains("cut.mcap") && text.contains(&format!("{expected} messages")),
            "cut at {cut}: {text}"
        );

        let got: Vec<_> = reader
            .messages()
            .map(|m| m.unwrap_or_else(|e| panic!("cut at {cut}: {e}")))
            .collect();
        assert_eq!(got.len(), expected, "cut at {cut}");
        for (m, w) in got.iter().zip(&written) {
            assert_eq!(&*m.topic, w.topic, "cut at {cut}");
            assert_eq!(m.log_time_ns, w.log_time_ns, "cut at {cut}");
            assert_eq!(m.data, w.data, "cut at {cut}");
        }

        match RecordingReader::open(&cut_path) {
            Ok(_) => assert_eq!(cut, len, "open accepted a file cut at {cut}"),
            Err(RecordingError::NotMcap { .. }) => assert_eq!(cut, 0),
            Err(RecordingError::Truncated { .. }) => assert!(cut < len),
            Err(e) => panic!("cut at {cut}: unexpected open error {e}"),
        }
    }
}

#[test]
fn the_report_names_where_and_why_the_data_stops() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("drive.mcap");
    write_recording(&path).expect("write recording");
    let bytes = fs::read(&path).expect("read recording");
    let chunks: Vec<ChunkInfo> = RecordingReader::open(&path)
        .expect("open")
        .chunks()
        .cloned()
        .collect();
    let cut_path = dir.path().join("cut.mcap");

    let third = &chunks[2];
    let cut = (third.offset + 100) as usize;
    fs::write(&cut_path, &bytes[..cut]).expect("write");
    let (_, report) = RecordingReader::recover(&cut_path).expect("recover");
    assert_eq!(report.valid_data_end, third.offset);
    assert_eq!(report.bytes_lost, 100);
    match &report.stop {
        StopReason::TruncatedRecord {
            offset,
            length,
            available,
            ..
        } => {
            assert_eq!(*offset, third.offset);
            assert_eq!(*length, third.length - 9);
            assert_eq!(*available, 100 - 9);
        }
        other => panic!("unexpected stop {other:?}"),
    }
    let text = report.to_string();
    assert!(
        text.contains(&format!("chunk record at byte {}", third.offset)),
        "{text}"
    );

    fs::write(&cut_path, &bytes[..3]).expect("write");
    let (_, report) = RecordingReader::recover(&cut_path).expect("recover");
    assert_eq!(report.stop, StopReason::InsideMagic { bytes: 3 });
    assert!(report.to_string().contains("3 of the 8 magic bytes"));

    fs::write(&cut_path, &bytes[..third.end_offset() as usize]).expect("write");
    let (_, report) = RecordingReader::recover(&cut_path).expect("recover");
    assert_eq!(
        report.stop,
        StopReason::EndOfFile {
            offset: third.end_offset()
        }
    );
    assert_eq!(report.chunks_recovered, 3);
}
