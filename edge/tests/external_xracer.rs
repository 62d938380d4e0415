//! `[xracer] source = "external"`: the agent runs no X-Racer of its own; the maps of an X-Racer
//! running elsewhere arrive on `/xracer/map` and are republished on the vehicle's X-Racer keys
//! and spooled as they came. The input here is a segment an agent with its own X-Racer spooled,
//! so the maps to expect are known exactly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use gridmap::recording::{ReadFilter, RecordingReader};
use prost::Message;
use rr_proto::roadrunner::v1::MapSet;

fn config(dir: &Path, name: &str, extra: &str, connect: &str) -> PathBuf {
    let cfg = dir.join(format!("{name}.toml"));
    std::fs::write(
        &cfg,
        format!(
            "[vehicle]\nid = \"veh-x\"\n[zenoh]\nconnect = [{connect}]\n\
             [spool]\ndir = \"{}\"\nquota_gib = 1.0\nsegment_mib = 256.0\nsegment_seconds = 60.0\n\
             [model]\nslot_dir = \"{}\"\n{extra}",
            dir.join(format!("spool-{name}")).display(),
            dir.join("models").display()
        ),
    )
    .unwrap();
    cfg
}

fn segment(spool: &Path) -> PathBuf {
    std::fs::read_dir(spool.join("segments"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .unwrap()
}

fn xracer_maps(path: &Path) -> Vec<Vec<u8>> {
    RecordingReader::open(path)
        .unwrap()
        .read(&ReadFilter::new().topic("/xracer/map"))
        .map(|m| m.unwrap().data)
        .collect()
}

fn run(cfg: &Path, replay: &Path, speed: &str) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_rr-edge"))
        .args(["run", "--config"])
        .arg(cfg)
        .arg("--replay")
        .arg(replay)
        .args(["--speed", speed, "--drive-id", "x1"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

#[test]
fn an_external_x_racer_is_republished_and_spooled_as_it_came() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("drive.mcap");
    rr_tests::record_small_drive(&drive, 41, 3.0).unwrap();

    // An agent with its own X-Racer makes the input: sensors and X-Racer's maps in one file.
    let own = config(dir.path(), "own", "", "");
    run(&own, &drive, "max");
    let input = segment(&dir.path().join("spool-own"));
    let expected = xracer_maps(&input);
    assert!(expected.len() >= 10, "{} maps", expected.len());

    let (session, endpoint) = rr_tests::listening_session();
    let (_sub, got) = rr_tests::collect::<MapSet>(&session, "fleet/veh-x/xracer/map");

    let external = config(
        dir.path(),
        "ext",
        "[xracer]\nsource = \"external\"\n",
        &format!("\"{endpoint}\""),
    );
    let text = run(&external, &input, "realtime");
    // No X-Racer of its own ran: the maps it counts are exactly the external ones.
    assert!(
        text.contains(&format!("{} X-Racer maps", expected.len())),
        "{text}"
    );
    assert!(text.contains("rejected: none"), "{text}");
    // Spooled as they came, byte for byte (once: not also as maps of its own).
    assert_eq!(
        xracer_maps(&segment(&dir.path().join("spool-ext"))),
        expected
    );

    // Republished: each received map is the compact form of one external map.
    std::thread::sleep(Duration::from_millis(500));
    let got = got.lock().unwrap();
    assert!(!got.is_empty(), "nothing on fleet/veh-x/xracer/map");
    let originals: Vec<MapSet> = expected
        .iter()
        .map(|b| MapSet::decode(b.as_slice()).unwrap())
        .collect();
    for m in got.iter() {
        let o = originals
            .iter()
            .find(|o| o.sequence == m.sequence)
            .expect("a republished map matches an external one");
        assert_eq!(m.timestamp, o.timestamp);
        let names: Vec<&str> = m.layers.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(names, ["elevation", "traversability"]);
        for l in &m.layers {
            let ol = o.layers.iter().find(|x| x.name == l.name).unwrap();
            assert_eq!(l, ol);
        }
    }
}
