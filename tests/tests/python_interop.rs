//! Interoperability with the reference MCAP stack: a recording written by
//! `gridmap::recording::RecordingWriter` is decoded by the `mcap` Python package with
//! `mcap-protobuf-support` (from the schemas stored in the file) and every field must come back as
//! written.

use std::path::{Path, PathBuf};
use std::process::Command;

use gridmap::recording::{RecordingWriter, WriterOptions};
use rr_proto::foxglove::packed_element_field::NumericType;
use rr_proto::foxglove::{
    Grid, PackedElementField, PointCloud, Pose, Quaternion, Vector2, Vector3,
};
use rr_proto::roadrunner::v1::{
    LayerEncoding, LayerKind, MapFrameKind, MapLayer, MapSet, MapSource, ModelSource, PlanarPose,
    map_source,
};
use rr_proto::timestamp_from_nanos;
use serde_json::Value;

const T0: u64 = 1_765_000_000_123_456_789;
const GRID_ROWS: usize = 3;
const GRID_COLS: usize = 4;
/// 2^53 + 1: a JSON double cannot hold it, so it proves 64-bit integers survive exactly.
const MAP_SEQUENCE: u64 = 9_007_199_254_740_993;

fn venv_python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")
}

fn elevation(row: usize, col: usize) -> f32 {
    row as f32 * 10.0 + col as f32 + 0.5
}

fn traversability(row: usize, col: usize) -> f32 {
    (row * GRID_COLS + col) as f32 / 16.0
}

fn float_field(name: &str, offset: u32) -> PackedElementField {
    PackedElementField {
        name: name.into(),
        offset,
        r#type: NumericType::Float32 as i32,
    }
}

fn pose() -> Pose {
    Pose {
        position: Some(Vector3 {
            x: 1.5,
            y: -2.25,
            z: 0.125,
        }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.5,
            w: 0.75,
        }),
    }
}

fn grid() -> Grid {
    let mut data = Vec::new();
    for row in 0..GRID_ROWS {
        for col in 0..GRID_COLS {
            data.extend_from_slice(&elevation(row, col).to_le_bytes());
            data.extend_from_slice(&traversability(row, col).to_le_bytes());
        }
    }
    Grid {
        timestamp: Some(timestamp_from_nanos(T0)),
        frame_id: "odom".into(),
        pose: Some(pose()),
        column_count: GRID_COLS as u32,
        cell_size: Some(Vector2 { x: 0.2, y: 0.25 }),
        row_stride: (GRID_COLS * 8) as u32,
        cell_stride: 8,
        fields: vec![
            float_field("elevation", 0),
            float_field("traversability", 4),
        ],
        data,
    }
}

fn points() -> Vec<[f32; 4]> {
    vec![
        [1.0, 2.0, 3.0, 10.0],
        [-1.5, 0.25, 0.0, 20.0],
        [100.125, -50.5, 2.75, 255.0],
        [0.0, 0.0, -0.5, 0.0],
        [3.5, 3.5, 3.5, 1.0],
    ]
}

fn point_cloud() -> PointCloud {
    PointCloud {
        timestamp: Some(timestamp_from_nanos(T0 + 1)),
        frame_id: "lidar".into(),
        pose: Some(pose()),
        point_stride: 16,
        fields: vec![
            float_field("x", 0),
            float_field("y", 4),
            float_field("z", 8),
            float_field("intensity", 12),
        ],
        data: points()
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    }
}

fn map_set() -> MapSet {
    let layer = |name: &str, values: &[f32], kind: LayerKind| MapLayer {
        name: name.into(),
        encoding: LayerEncoding::Float32 as i32,
        scale: 1.0,
        offset: 0.0,
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        kind: kind as i32,
    };
    MapSet {
        timestamp: Some(timestamp_from_nanos(T0 + 2)),
        frame_id: "odom".into(),
        vehicle_id: "rr-07".into(),
        frame_kind: MapFrameKind::RobotCentric as i32,
        center: Some(PlanarPose {
            x: 12.5,
            y: -3.25,
            z: 0.5,
            yaw: 0.75,
        }),
        resolution: 0.2,
        rows: 2,
        cols: 3,
        layers: vec![
            // NaN (unknown cell) travels as raw bytes.
            layer(
                "elevation",
                &[0.5, 1.0, f32::NAN, -0.25, 2.0, 0.0],
                LayerKind::Height,
            ),
            layer(
                "traversability",
                &[0.0, 0.25, 0.5, 0.75, 1.0, 0.125],
                LayerKind::Scalar,
            ),
        ],
        source: Some(MapSource {
            kind: Some(map_source::Kind::Roadrunner(ModelSource {
                model_version: "roadrunner-v7".into(),
                artifact_sha256: "0123456789abcdef".repeat(4),
                shadow: true,
            })),
        }),
        sequence: MAP_SEQUENCE,
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn array(v: &Value) -> &Vec<Value> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array, got {v}"))
}

fn num(v: &Value) -> f64 {
    v.as_f64()
        .unwrap_or_else(|| panic!("expected a number, got {v}"))
}

fn uint(v: &Value) -> u64 {
    v.as_u64()
        .unwrap_or_else(|| panic!("expected an unsigned integer, got {v}"))
}

fn text(v: &Value) -> &str {
    v.as_str()
        .unwrap_or_else(|| panic!("expected a string, got {v}"))
}

fn assert_timestamp(v: &Value, nanos: u64) {
    let ts = timestamp_from_nanos(nanos);
    assert_eq!(v["seconds"].as_i64(), Some(ts.seconds), "{v}");
    assert_eq!(v["nanos"].as_i64(), Some(i64::from(ts.nanos)), "{v}");
}

fn assert_pose(v: &Value) {
    let position: Vec<f64> = array(&v["position"]).iter().map(num).collect();
    let orientation: Vec<f64> = array(&v["orientation"]).iter().map(num).collect();
    assert_eq!(position, [1.5, -2.25, 0.125]);
    assert_eq!(orientation, [0.0, 0.0, 0.5, 0.75]);
}

fn assert_float_fields(v: &Value, expected: &[(&str, u64)]) {
    let fields = array(v);
    assert_eq!(fields.len(), expected.len(), "{v}");
    for (f, (name, offset)) in fields.iter().zip(expected) {
        assert_eq!(text(&f["name"]), *name);
        assert_eq!(uint(&f["offset"]), *offset);
        assert_eq!(uint(&f["type"]), NumericType::Float32 as u64);
    }
}

fn read_with_python(file: &Path) -> Value {
    let python = venv_python();
    assert!(
        python.exists(),
        "{} does not exist: the Python interoperability test needs the project's virtualenv \
         with mcap and mcap-protobuf-support; run `make test` (it creates .venv) and retry",
        python.display()
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_mcap.py");
    let output = Command::new(&python)
        .arg(&script)
        .arg(file)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python.display()));
    assert!(
        output.status.success(),
        "{} {} failed ({}):\n{}",
        python.display(),
        script.display(),
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "read_mcap.py printed invalid JSON ({e}):\n{}",
            String::from_utf8_lossy(&output.stdout)
        )
    })
}

#[test]
fn python_mcap_reads_every_field_the_rust_writer_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("interop.mcap");
    let mut writer = RecordingWriter::create(&file, WriterOptions::default()).unwrap();
    writer.write("/map/grid", T0, &grid()).unwrap();
    writer
        .write("/lidar/points", T0 + 10, &point_cloud())
        .unwrap();
    writer.write("/map/set", T0 + 20, &map_set()).unwrap();
    let summary = writer.finish().unwrap();
    assert_eq!(summary.message_count, 3);

    let out = read_with_python(&file);

    let s = &out["summary"];
    assert_eq!(uint(&s["message_count"]), 3);
    assert_eq!(uint(&s["chunk_count"]), summary.chunk_count);
    assert_eq!(uint(&s["start"]), T0);
    assert_eq!(uint(&s["end"]), T0 + 20);
    let channels: Vec<(&str, &str, &str, &str)> = array(&s["channels"])
        .iter()
        .map(|c| {
            (
                text(&c["topic"]),
                text(&c["schema"]),
                text(&c["message_encoding"]),
                text(&c["schema_encoding"]),
            )
        })
        .collect();
    assert_eq!(
        channels,
        [
            (
                "/lidar/points",
                "foxglove.PointCloud",
                "protobuf",
                "protobuf"
            ),
            ("/map/grid", "foxglove.Grid", "protobuf", "protobuf"),
            ("/map/set", "roadrunner.v1.MapSet", "protobuf", "protobuf"),
        ]
    );
    assert!(text(&out["header"]["library"]).starts_with("rr-gridmap/"));

    let messages = array(&out["messages"]);
    assert_eq!(messages.len(), 3, "{out}");
    let meta: Vec<(&str, &str, u64, u64, u64)> = messages
        .iter()
        .map(|m| {
            (
                text(&m["topic"]),
                text(&m["schema"]),
                uint(&m["log_time"]),
                uint(&m["publish_time"]),
                uint(&m["sequence"]),
            )
        })
        .collect();
    assert_eq!(
        meta,
        [
            ("/map/grid", "foxglove.Grid", T0, T0, 0),
            ("/lidar/points", "foxglove.PointCloud", T0 + 10, T0 + 10, 0),
            ("/map/set", "roadrunner.v1.MapSet", T0 + 20, T0 + 20, 0),
        ]
    );

    // foxglove.Grid
    let g = &messages[0]["decoded"];
    let expected = grid();
    assert_timestamp(&g["timestamp"], T0);
    assert_eq!(text(&g["frame_id"]), "odom");
    assert_pose(&g["pose"]);
    assert_eq!(uint(&g["column_count"]), GRID_COLS as u64);
    let cell_size: Vec<f64> = array(&g["cell_size"]).iter().map(num).collect();
    assert_eq!(cell_size, [0.2, 0.25]);
    assert_eq!(uint(&g["row_stride"]), 32);
    assert_eq!(uint(&g["cell_stride"]), 8);
    assert_float_fields(&g["fields"], &[("elevation", 0), ("traversability", 4)]);
    assert_eq!(text(&g["data_hex"]), hex(&expected.data));
    assert_eq!(uint(&g["rows"]), GRID_ROWS as u64);
    let rows = array(&g["cells"]);
    assert_eq!(rows.len(), GRID_ROWS);
    for (r, row) in rows.iter().enumerate() {
        let cells = array(row);
        assert_eq!(cells.len(), GRID_COLS);
        for (c, cell) in cells.iter().enumerate() {
            assert_eq!(
                num(&cell["elevation"]),
                f64::from(elevation(r, c)),
                "({r},{c})"
            );
            assert_eq!(
                num(&cell["traversability"]),
                f64::from(traversability(r, c)),
                "({r},{c})"
            );
        }
    }

    // foxglove.PointCloud
    let p = &messages[1]["decoded"];
    assert_timestamp(&p["timestamp"], T0 + 1);
    assert_eq!(text(&p["frame_id"]), "lidar");
    assert_pose(&p["pose"]);
    assert_eq!(uint(&p["point_stride"]), 16);
    assert_float_fields(
        &p["fields"],
        &[("x", 0), ("y", 4), ("z", 8), ("intensity", 12)],
    );
    assert_eq!(uint(&p["point_count"]), points().len() as u64);
    let got = array(&p["points"]);
    for (point, want) in got.iter().zip(points()) {
        let xyzi = [
            num(&point["x"]),
            num(&point["y"]),
            num(&point["z"]),
            num(&point["intensity"]),
        ];
        assert_eq!(xyzi, want.map(f64::from));
    }

    // roadrunner.v1.MapSet
    let m = &messages[2]["decoded"];
    let expected = map_set();
    assert_timestamp(&m["timestamp"], T0 + 2);
    assert_eq!(text(&m["frame_id"]), "odom");
    assert_eq!(text(&m["vehicle_id"]), "rr-07");
    assert_eq!(uint(&m["frame_kind"]), MapFrameKind::RobotCentric as u64);
    assert_eq!(m["has_center"], Value::Bool(true));
    assert_eq!(num(&m["center"]["x"]), 12.5);
    assert_eq!(num(&m["center"]["y"]), -3.25);
    assert_eq!(num(&m["center"]["z"]), 0.5);
    assert_eq!(num(&m["center"]["yaw"]), 0.75);
    assert_eq!(num(&m["resolution"]), 0.2);
    assert_eq!(uint(&m["rows"]), 2);
    assert_eq!(uint(&m["cols"]), 3);
    let layers = array(&m["layers"]);
    assert_eq!(layers.len(), expected.layers.len());
    for (got, want) in layers.iter().zip(&expected.layers) {
        assert_eq!(text(&got["name"]), want.name);
        assert_eq!(uint(&got["encoding"]), want.encoding as u64);
        assert_eq!(num(&got["scale"]), f64::from(want.scale));
        assert_eq!(num(&got["offset"]), f64::from(want.offset));
        assert_eq!(text(&got["data_hex"]), hex(&want.data));
        assert_eq!(uint(&got["kind"]), want.kind as u64);
    }
    let source = &m["source"];
    assert_eq!(text(&source["kind"]), "roadrunner");
    assert_eq!(text(&source["model_version"]), "roadrunner-v7");
    assert_eq!(
        text(&source["artifact_sha256"]),
        "0123456789abcdef".repeat(4)
    );
    assert_eq!(source["shadow"], Value::Bool(true));
    assert_eq!(uint(&m["sequence"]), MAP_SEQUENCE);
}
