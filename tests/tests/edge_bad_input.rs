//! Bad input to a running agent, as separate processes: the test plays a vehicle's sensor
//! drivers over Zenoh (a simulated drive, in real time) and, along the way, sends malformed
//! protobuf, a point cloud larger than the configured limit, an image that is not a JPEG and a
//! message without a schema, and makes the spool directory unusable for a while. Each bad
//! message must be a counted rejection with its reason, the spool failure must be loud and
//! recorded as a gap, and the maps must keep coming throughout.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gridmap::recording::RecordingReader;
use prost::Message;
use rr_proto::foxglove;
use rr_proto::roadrunner::v1::{SegmentManifest, VehicleStatus};
use rr_tests::workspace_binary;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

const VEHICLE: &str = "veh-b";

fn put(session: &zenoh::Session, topic: &str, encoding: &str, data: Vec<u8>) {
    session
        .put(
            format!("fleet/{VEHICLE}/sensors/{}", topic.trim_start_matches('/')),
            data,
        )
        .encoding(encoding)
        .congestion_control(CongestionControl::Block)
        .wait()
        .unwrap();
}

#[test]
fn bad_sensor_messages_and_an_unusable_spool_are_counted_and_the_maps_keep_coming() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("drive.mcap");
    rr_tests::record_small_drive(&drive, 31, 8.0).unwrap();
    let (session, endpoint) = rr_tests::listening_session();

    // What the agent publishes, with the time it arrived.
    let maps: Arc<Mutex<Vec<Instant>>> = Arc::default();
    let m = maps.clone();
    let _maps_sub = session
        .declare_subscriber(format!("fleet/{VEHICLE}/xracer/map"))
        .callback(move |_| m.lock().unwrap().push(Instant::now()))
        .wait()
        .unwrap();
    let (_status_sub, statuses) =
        rr_tests::collect::<VehicleStatus>(&session, &format!("fleet/{VEHICLE}/status"));

    let spool = dir.path().join("spool");
    let cfg = dir.path().join("edge.toml");
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"{VEHICLE}\"\n[zenoh]\nconnect = [\"{endpoint}\"]\n\
             [sensors]\nsource = \"zenoh\"\nmax_message_bytes = 2097152\n\
             [spool]\ndir = \"{}\"\nquota_gib = 1.0\nsegment_mib = 64.0\nsegment_seconds = 1.0\n\
             flush_seconds = 0.25\n[model]\nslot_dir = \"{}\"\n",
            spool.display(),
            dir.path().join("models").display()
        ),
    )
    .unwrap();
    let agent = Command::new(workspace_binary("rr-edge"))
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--drive-id", "bad"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until the agent is online (its liveliness token) and give its subscription a moment.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let replies = session
            .liveliness()
            .get(format!("fleet/{VEHICLE}/alive"))
            .wait()
            .unwrap();
        if replies
            .recv_timeout(Duration::from_secs(1))
            .ok()
            .flatten()
            .is_some()
        {
            break;
        }
        assert!(Instant::now() < deadline, "the agent never came online");
    }
    std::thread::sleep(Duration::from_millis(500));

    let reader = RecordingReader::open(&drive).unwrap();
    let msgs: Vec<_> = reader.messages().map(Result::unwrap).collect();
    let lidar = msgs
        .iter()
        .find(|m| m.topic.starts_with("/lidar/"))
        .unwrap()
        .topic
        .to_string();
    let t0 = msgs[0].log_time_ns;
    let start = Instant::now();
    let at = |s: f64| Duration::from_secs_f64(s);
    let (mut bad_sent, mut swapped, mut restored) = (false, None, None);
    let segments = spool.join("segments");
    let away = spool.join("segments.away");
    for m in &msgs {
        let due = Duration::from_nanos(m.log_time_ns - t0);
        if let Some(wait) = due.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
        put(
            &session,
            &m.topic,
            &format!("application/protobuf;{}", m.schema_name),
            m.data.clone(),
        );
        let now = start.elapsed();
        if !bad_sent && now >= at(1.5) {
            bad_sent = true;
            // Not a point cloud at all.
            put(
                &session,
                &lidar,
                "application/protobuf;foxglove.PointCloud",
                vec![0xff; 64],
            );
            // A well-formed cloud of 3 MB, over the 2 MiB limit.
            let huge = foxglove::PointCloud {
                frame_id: "lidar_front".into(),
                point_stride: 16,
                data: vec![0; 3_000_000 / 16 * 16],
                ..Default::default()
            };
            put(
                &session,
                &lidar,
                "application/protobuf;foxglove.PointCloud",
                huge.encode_to_vec(),
            );
            // An image message whose data is not a JPEG.
            let image = foxglove::CompressedImage {
                frame_id: "camera_front".into(),
                data: b"this is not a jpeg".to_vec(),
                format: "jpeg".into(),
                ..Default::default()
            };
            put(
                &session,
                "/camera/camera_front/image",
                "application/protobuf;foxglove.CompressedImage",
                image.encode_to_vec(),
            );
            // No schema in the encoding.
            put(&session, "/odom", "application/json", b"{}".to_vec());
        }
        if swapped.is_none() && now >= at(3.0) {
            // The spool's directory becomes unusable (as root, permissions would not stop the
            // agent, so the directory is replaced by a file).
            std::fs::rename(&segments, &away).unwrap();
            std::fs::write(&segments, b"not a directory").unwrap();
            swapped = Some(Instant::now());
        }
        if restored.is_none() && now >= at(5.5) {
            std::fs::remove_file(&segments).unwrap();
            std::fs::rename(&away, &segments).unwrap();
            restored = Some(Instant::now());
        }
    }
    std::thread::sleep(Duration::from_millis(1500));
    rr_tests::signal(&agent, "-TERM");
    let out = agent.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "rr-edge: {stdout}\n{stderr}");

    // Each bad message is counted under its reason.
    let count = |reason: &str| -> u64 {
        stdout
            .lines()
            .find_map(|l| l.strip_prefix(&format!("rejected: {reason}: ")))
            .map_or(0, |n| n.trim().parse().unwrap())
    };
    assert_eq!(count("malformed"), 2, "{stdout}");
    assert_eq!(count("oversize"), 1, "{stdout}");
    assert_eq!(count("no_schema"), 1, "{stdout}");
    assert!(stderr.contains("is not a decodable JPEG"), "{stderr}");
    assert!(stderr.contains("SPOOL WRITE FAILED"), "{stderr}");
    let write_errors: u64 = stdout
        .lines()
        .find_map(|l| {
            l.strip_prefix("spool: ")?
                .split(", ")
                .find_map(|p| p.strip_suffix(" write errors")?.parse().ok())
        })
        .unwrap();
    assert!(write_errors >= 1, "{stdout}");

    // The maps kept coming while the spool was unusable (10 Hz for 2.5 s).
    let (swapped, restored) = (swapped.unwrap(), restored.unwrap());
    let during = maps
        .lock()
        .unwrap()
        .iter()
        .filter(|t| **t > swapped && **t < restored)
        .count();
    assert!(during >= 10, "{during} maps while the spool was unusable");
    // The status said so.
    let warned = statuses.lock().unwrap().iter().any(|s| {
        s.warnings
            .iter()
            .any(|w| w.starts_with("spool write errors"))
    });
    assert!(warned, "no status warned of the spool");

    // The loss is on record: a later segment's manifest carries the gap with its reason, and
    // the segment that was open when the directory went away is salvaged on the next open.
    let listing = Command::new(workspace_binary("rr-edge"))
        .args(["spool", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(listing.status.success());
    let mut gaps = Vec::new();
    for e in std::fs::read_dir(&segments).unwrap() {
        let p = e.unwrap().path();
        if p.to_string_lossy().ends_with(".manifest.pb") {
            let m = SegmentManifest::decode(std::fs::read(&p).unwrap().as_slice()).unwrap();
            gaps.extend(m.gaps);
        }
    }
    let failed: Vec<_> = gaps
        .iter()
        .filter(|g| g.reason.contains("spool write failed"))
        .collect();
    assert!(!failed.is_empty(), "gaps: {gaps:?}");
    assert!(failed.iter().map(|g| g.dropped_messages).sum::<u64>() >= 1);
}
