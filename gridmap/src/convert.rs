//! Conversions between [`GridMap`] and the wire messages: the Foxglove-compatible
//! `foxglove.Grid` (for visualisation and interoperability) and the project's
//! `roadrunner.v1.MapSet` (typed layers with optional compact quantised encodings).

use rr_proto::foxglove::packed_element_field::NumericType;
use rr_proto::foxglove::{Grid, PackedElementField, Pose, Quaternion, Vector2, Vector3};
use rr_proto::roadrunner::v1 as pb;
use rr_proto::{timestamp_from_nanos, timestamp_to_nanos};

use crate::grid::{GridError, GridGeometry, GridMap, LayerKind, MapFrame};
use crate::pose::PlanarPose;

const GRID: &str = "foxglove.Grid";
const MAP_SET: &str = "roadrunner.v1.MapSet";

fn bad(message: &'static str, reason: impl Into<String>) -> GridError {
    GridError::BadMessage {
        message,
        reason: reason.into(),
    }
}

/// The naming convention `foxglove.Grid` relies on, since the message carries no layer kinds:
/// layers whose name starts with `elevation` are heights.
pub fn kind_from_layer_name(name: &str) -> LayerKind {
    if name.starts_with("elevation") {
        LayerKind::Height
    } else {
        LayerKind::Scalar
    }
}

fn numeric_size(t: NumericType) -> Option<usize> {
    Some(match t {
        NumericType::Uint8 | NumericType::Int8 => 1,
        NumericType::Uint16 | NumericType::Int16 => 2,
        NumericType::Uint32 | NumericType::Int32 | NumericType::Float32 => 4,
        NumericType::Float64 => 8,
        NumericType::Unknown => return None,
    })
}

fn read_numeric(t: NumericType, b: &[u8]) -> f32 {
    let arr = |n: usize| -> [u8; 8] {
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(&b[..n]);
        a
    };
    match t {
        NumericType::Uint8 => b[0] as f32,
        NumericType::Int8 => b[0] as i8 as f32,
        NumericType::Uint16 => u16::from_le_bytes([b[0], b[1]]) as f32,
        NumericType::Int16 => i16::from_le_bytes([b[0], b[1]]) as f32,
        NumericType::Uint32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        NumericType::Int32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        NumericType::Float32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        NumericType::Float64 => f64::from_le_bytes(arr(8)) as f32,
        NumericType::Unknown => f32::NAN,
    }
}

fn planar_to_pose(p: PlanarPose) -> Pose {
    let (s, c) = (0.5 * p.yaw).sin_cos();
    Pose {
        position: Some(Vector3 {
            x: p.x,
            y: p.y,
            z: p.z,
        }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        }),
    }
}

/// The largest roll or pitch (radians) accepted for a grid pose: BEV grids lie in the
/// gravity-aligned plane, so a tilted grid cannot be represented without resampling in 3D.
const MAX_TILT: f64 = 1e-6;

fn pose_to_planar(pose: Option<&Pose>, message: &'static str) -> Result<PlanarPose, GridError> {
    let Some(pose) = pose else {
        return Ok(PlanarPose::default());
    };
    let pos = pose.position.unwrap_or_default();
    if ![pos.x, pos.y, pos.z].iter().all(|v| v.is_finite()) {
        return Err(bad(message, "pose position has a non-finite component"));
    }
    let q = pose.orientation.unwrap_or(Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    });
    let quat = nalgebra::Quaternion::new(q.w, q.x, q.y, q.z);
    let norm = quat.norm();
    if !norm.is_finite() || norm < 1e-12 {
        return Err(bad(
            message,
            format!(
                "pose orientation ({}, {}, {}, {}) is not a rotation; send a unit quaternion",
                q.x, q.y, q.z, q.w
            ),
        ));
    }
    let rot = nalgebra::UnitQuaternion::from_quaternion(quat);
    let (roll, pitch, yaw) = rot.euler_angles();
    if roll.abs() > MAX_TILT || pitch.abs() > MAX_TILT {
        return Err(bad(
            message,
            format!(
                "grid pose is tilted (roll {roll:.3e}, pitch {pitch:.3e} rad); only gravity-aligned \
                 grids (rotation about z) are supported"
            ),
        ));
    }
    Ok(PlanarPose::new(pos.x, pos.y, pos.z, yaw))
}

fn corner_offset(g: &GridGeometry) -> PlanarPose {
    PlanarPose::new(
        -(g.cols() as f64) * 0.5 * g.resolution(),
        -(g.rows() as f64) * 0.5 * g.resolution(),
        0.0,
        0.0,
    )
}

impl GridMap {
    /// The map as a `foxglove.Grid` in frame `frame_id`: one FLOAT32 field per layer,
    /// interleaved per cell, `pose` at the grid's corner (cell (0, 0)) as Foxglove expects.
    pub fn to_grid(&self, frame_id: &str) -> Grid {
        let g = self.geometry();
        let n_layers = self.layers().len();
        let cell_stride = 4 * n_layers;
        let mut data = vec![0u8; cell_stride * g.len()];
        for (k, layer) in self.layers().iter().enumerate() {
            for (i, v) in layer.data().iter().enumerate() {
                let at = i * cell_stride + 4 * k;
                data[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
        let corner = g.center().compose(&corner_offset(g));
        Grid {
            timestamp: Some(timestamp_from_nanos(self.timestamp_ns())),
            frame_id: frame_id.to_string(),
            pose: Some(planar_to_pose(PlanarPose {
                yaw: g.center().yaw,
                ..corner
            })),
            column_count: g.cols() as u32,
            cell_size: Some(Vector2 {
                x: g.resolution(),
                y: g.resolution(),
            }),
            row_stride: (cell_stride * g.cols()) as u32,
            cell_stride: cell_stride as u32,
            fields: self
                .layers()
                .iter()
                .enumerate()
                .map(|(k, l)| PackedElementField {
                    name: l.name().to_string(),
                    offset: (4 * k) as u32,
                    r#type: NumericType::Float32 as i32,
                })
                .collect(),
            data,
        }
    }

    /// A map from a `foxglove.Grid`. Every numeric field becomes an `f32` layer (kinds from
    /// [`kind_from_layer_name`]). The grid must have square cells, a gravity-aligned pose, and data
    /// whose length is a whole number of rows; for [`MapFrame::YawFixed`] its yaw must be 0.
    pub fn from_grid(grid: &Grid, frame: MapFrame) -> Result<GridMap, GridError> {
        let cols = grid.column_count as usize;
        if cols == 0 {
            return Err(bad(GRID, "column_count is 0"));
        }
        let cell = grid
            .cell_size
            .ok_or_else(|| bad(GRID, "cell_size is missing"))?;
        if !(cell.x.is_finite() && cell.x > 0.0) || cell.x != cell.y {
            return Err(bad(
                GRID,
                format!(
                    "cell_size ({}, {}) must be finite, positive and square",
                    cell.x, cell.y
                ),
            ));
        }
        let (cell_stride, row_stride) = (grid.cell_stride as usize, grid.row_stride as usize);
        if cell_stride == 0 || row_stride < cell_stride * cols {
            return Err(bad(
                GRID,
                format!(
                    "row_stride {row_stride} is smaller than column_count {cols} x cell_stride \
                     {cell_stride}"
                ),
            ));
        }
        if grid.data.is_empty() || grid.data.len() % row_stride != 0 {
            return Err(bad(
                GRID,
                format!(
                    "data holds {} bytes, which is not a whole number of rows of {row_stride} bytes \
                     ({cols} columns x {cell_stride} bytes per cell)",
                    grid.data.len()
                ),
            ));
        }
        let rows = grid.data.len() / row_stride;
        let mut fields = Vec::with_capacity(grid.fields.len());
        for f in &grid.fields {
            let t = NumericType::try_from(f.r#type).unwrap_or(NumericType::Unknown);
            let size = numeric_size(t).ok_or_else(|| {
                bad(
                    GRID,
                    format!("field `{}` has unknown numeric type {}", f.name, f.r#type),
                )
            })?;
            if f.offset as usize + size > cell_stride {
                return Err(bad(
                    GRID,
                    format!(
                        "field `{}` at offset {} ({size} bytes) overruns cell_stride {cell_stride}",
                        f.name, f.offset
                    ),
                ));
            }
            fields.push((f, t));
        }
        let corner = pose_to_planar(grid.pose.as_ref(), GRID)?;
        if frame == MapFrame::YawFixed && corner.yaw.abs() > MAX_TILT {
            return Err(bad(
                GRID,
                format!(
                    "a yaw-fixed map must be axis-aligned, but the grid's yaw is {} rad",
                    corner.yaw
                ),
            ));
        }
        let proto_geometry = GridGeometry::new(
            rows,
            cols,
            cell.x,
            PlanarPose::new(0.0, 0.0, 0.0, 0.0),
            frame,
        )?;
        let center = corner.compose(&corner_offset(&proto_geometry).inverse());
        let geometry = proto_geometry.with_center(PlanarPose {
            yaw: corner.yaw,
            ..center
        })?;
        let timestamp = match &grid.timestamp {
            Some(ts) => timestamp_to_nanos(ts)
                .ok_or_else(|| bad(GRID, format!("timestamp {ts:?} is out of range")))?,
            None => 0,
        };
        let mut map = GridMap::new(geometry, timestamp);
        for (f, t) in fields {
            let off = f.offset as usize;
            let mut values = Vec::with_capacity(rows * cols);
            for r in 0..rows {
                let row = &grid.data[r * row_stride..];
                for c in 0..cols {
                    values.push(read_numeric(t, &row[c * cell_stride + off..]));
                }
            }
            map.add_layer_data(&f.name, kind_from_layer_name(&f.name), values)
                .map_err(|e| bad(GRID, e.to_string()))?;
        }
        Ok(map)
    }
}

/// How one layer is stored in a `roadrunner.v1.MapSet`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LayerEncoding {
    /// Lossless `f32`.
    Float32,
    /// `u8`: value = raw x scale + offset, raw 255 = unknown; values clamp to [offset, offset + 254 x scale].
    Uint8Scaled {
        /// Quantisation step.
        scale: f32,
        /// Value of raw 0.
        offset: f32,
    },
    /// `i16`: value = raw x scale + offset, raw -32768 = unknown.
    Int16Scaled {
        /// Quantisation step.
        scale: f32,
        /// Value of raw 0.
        offset: f32,
    },
}

impl LayerEncoding {
    /// The compact traversability encoding: [0, 1] in 254 steps as `u8`.
    pub const TRAVERSABILITY_U8: LayerEncoding = LayerEncoding::Uint8Scaled {
        scale: 1.0 / 254.0,
        offset: 0.0,
    };
    /// The compact elevation encoding: centimetres as `i16` (±327 m).
    pub const ELEVATION_CM_I16: LayerEncoding = LayerEncoding::Int16Scaled {
        scale: 0.01,
        offset: 0.0,
    };
}

const U8_UNKNOWN: u8 = u8::MAX;
const I16_UNKNOWN: i16 = i16::MIN;

fn encode_layer(data: &[f32], enc: LayerEncoding) -> (pb::LayerEncoding, f32, f32, Vec<u8>) {
    match enc {
        LayerEncoding::Float32 => (
            pb::LayerEncoding::Float32,
            1.0,
            0.0,
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        LayerEncoding::Uint8Scaled { scale, offset } => (
            pb::LayerEncoding::Uint8Scaled,
            scale,
            offset,
            data.iter()
                .map(|&v| {
                    if v.is_nan() {
                        U8_UNKNOWN
                    } else {
                        ((v - offset) / scale).round().clamp(0.0, 254.0) as u8
                    }
                })
                .collect(),
        ),
        LayerEncoding::Int16Scaled { scale, offset } => (
            pb::LayerEncoding::Int16Scaled,
            scale,
            offset,
            data.iter()
                .flat_map(|&v| {
                    let raw = if v.is_nan() {
                        I16_UNKNOWN
                    } else {
                        ((v - offset) / scale).round().clamp(-32767.0, 32767.0) as i16
                    };
                    raw.to_le_bytes()
                })
                .collect(),
        ),
    }
}

fn decode_layer(layer: &pb::MapLayer, cells: usize) -> Result<Vec<f32>, GridError> {
    let enc = pb::LayerEncoding::try_from(layer.encoding).map_err(|_| {
        bad(
            MAP_SET,
            format!(
                "layer `{}` has unknown encoding {}",
                layer.name, layer.encoding
            ),
        )
    })?;
    let elem = match enc {
        pb::LayerEncoding::Unspecified => {
            return Err(bad(
                MAP_SET,
                format!("layer `{}` has no encoding set", layer.name),
            ));
        }
        pb::LayerEncoding::Float32 => 4,
        pb::LayerEncoding::Uint8Scaled => 1,
        pb::LayerEncoding::Int16Scaled => 2,
    };
    if layer.data.len() != cells * elem {
        return Err(bad(
            MAP_SET,
            format!(
                "layer `{}` holds {} bytes but {cells} cells of {elem} bytes need {}",
                layer.name,
                layer.data.len(),
                cells * elem
            ),
        ));
    }
    if enc != pb::LayerEncoding::Float32 && !(layer.scale.is_finite() && layer.scale != 0.0) {
        return Err(bad(
            MAP_SET,
            format!("layer `{}` has invalid scale {}", layer.name, layer.scale),
        ));
    }
    let (s, o) = (layer.scale, layer.offset);
    Ok(match enc {
        pb::LayerEncoding::Float32 => layer
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        pb::LayerEncoding::Uint8Scaled => layer
            .data
            .iter()
            .map(|&r| {
                if r == U8_UNKNOWN {
                    f32::NAN
                } else {
                    r as f32 * s + o
                }
            })
            .collect(),
        _ => layer
            .data
            .chunks_exact(2)
            .map(|b| {
                let r = i16::from_le_bytes([b[0], b[1]]);
                if r == I16_UNKNOWN {
                    f32::NAN
                } else {
                    r as f32 * s + o
                }
            })
            .collect(),
    })
}

impl GridMap {
    /// The map as a `roadrunner.v1.MapSet`; `encoding` chooses each layer's storage by name.
    pub fn to_map_set(
        &self,
        frame_id: &str,
        vehicle_id: &str,
        source: pb::map_source::Kind,
        sequence: u64,
        encoding: impl Fn(&str) -> LayerEncoding,
    ) -> pb::MapSet {
        let g = self.geometry();
        let c = g.center();
        pb::MapSet {
            timestamp: Some(timestamp_from_nanos(self.timestamp_ns())),
            frame_id: frame_id.to_string(),
            vehicle_id: vehicle_id.to_string(),
            frame_kind: match g.frame() {
                MapFrame::YawFixed => pb::MapFrameKind::YawFixed,
                MapFrame::RobotCentric => pb::MapFrameKind::RobotCentric,
            } as i32,
            center: Some(pb::PlanarPose {
                x: c.x,
                y: c.y,
                z: c.z,
                yaw: c.yaw,
            }),
            resolution: g.resolution(),
            rows: g.rows() as u32,
            cols: g.cols() as u32,
            layers: self
                .layers()
                .iter()
                .map(|l| {
                    let (enc, scale, offset, data) = encode_layer(l.data(), encoding(l.name()));
                    pb::MapLayer {
                        name: l.name().to_string(),
                        encoding: enc as i32,
                        scale,
                        offset,
                        data,
                        kind: match l.kind() {
                            LayerKind::Scalar => pb::LayerKind::Scalar,
                            LayerKind::Height => pb::LayerKind::Height,
                        } as i32,
                    }
                })
                .collect(),
            source: Some(pb::MapSource { kind: Some(source) }),
            sequence,
        }
    }

    /// A map from a `roadrunner.v1.MapSet`, validating every size and encoding.
    pub fn from_map_set(msg: &pb::MapSet) -> Result<GridMap, GridError> {
        let frame = match pb::MapFrameKind::try_from(msg.frame_kind) {
            Ok(pb::MapFrameKind::YawFixed) => MapFrame::YawFixed,
            Ok(pb::MapFrameKind::RobotCentric) => MapFrame::RobotCentric,
            _ => {
                return Err(bad(
                    MAP_SET,
                    format!(
                        "frame_kind {} is not YAW_FIXED or ROBOT_CENTRIC",
                        msg.frame_kind
                    ),
                ));
            }
        };
        let c = msg.center.unwrap_or_default();
        let geometry = GridGeometry::new(
            msg.rows as usize,
            msg.cols as usize,
            msg.resolution,
            PlanarPose::new(c.x, c.y, c.z, c.yaw),
            frame,
        )
        .map_err(|e| bad(MAP_SET, e.to_string()))?;
        let timestamp = match &msg.timestamp {
            Some(ts) => timestamp_to_nanos(ts)
                .ok_or_else(|| bad(MAP_SET, format!("timestamp {ts:?} is out of range")))?,
            None => 0,
        };
        let mut map = GridMap::new(geometry, timestamp);
        for layer in &msg.layers {
            let values = decode_layer(layer, geometry.len())?;
            let kind = match pb::LayerKind::try_from(layer.kind) {
                Ok(pb::LayerKind::Height) => LayerKind::Height,
                _ => LayerKind::Scalar,
            };
            map.add_layer_data(&layer.name, kind, values)
                .map_err(|e| bad(MAP_SET, e.to_string()))?;
        }
        Ok(map)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_map(frame: MapFrame, yaw: f64) -> GridMap {
        let g =
            GridGeometry::new(7, 5, 0.2, PlanarPose::new(12.5, -7.25, 3.0, yaw), frame).unwrap();
        let mut m = GridMap::new(g, 1_700_000_000_123_456_789);
        let elev: Vec<f32> = (0..g.len()).map(|i| i as f32 * 0.37 - 4.0).collect();
        let mut trav: Vec<f32> = (0..g.len()).map(|i| (i % 11) as f32 / 10.0).collect();
        trav[3] = f32::NAN;
        trav[4] = f32::from_bits(0x7fc0_1234); // A NaN with a payload survives bit-exactly.
        m.add_layer_data("elevation", LayerKind::Height, elev)
            .unwrap();
        m.add_layer_data("traversability", LayerKind::Scalar, trav)
            .unwrap();
        m
    }

    fn bits(m: &GridMap) -> Vec<Vec<u32>> {
        m.layers()
            .iter()
            .map(|l| l.data().iter().map(|v| v.to_bits()).collect())
            .collect()
    }

    #[test]
    fn grid_round_trip_is_exact() {
        for (frame, yaw) in [(MapFrame::YawFixed, 0.0), (MapFrame::RobotCentric, 2.2)] {
            let m = sample_map(frame, yaw);
            let grid = m.to_grid("odom");
            assert_eq!(grid.column_count, 5);
            assert_eq!(grid.cell_stride, 8);
            assert_eq!(grid.row_stride, 40);
            assert_eq!(grid.data.len(), 7 * 40);
            // The wire message itself round-trips through protobuf encoding.
            let wire = prost::Message::encode_to_vec(&grid);
            let grid: Grid = prost::Message::decode(wire.as_slice()).unwrap();
            let back = GridMap::from_grid(&grid, frame).unwrap();
            assert_eq!(bits(&back), bits(&m));
            assert_eq!(back.timestamp_ns(), m.timestamp_ns());
            let (a, b) = (m.geometry(), back.geometry());
            assert_eq!(
                (a.rows(), a.cols(), a.resolution()),
                (b.rows(), b.cols(), b.resolution())
            );
            assert_eq!(b.frame(), frame);
            let (ca, cb) = (a.center(), b.center());
            for (x, y) in [(ca.x, cb.x), (ca.y, cb.y), (ca.z, cb.z), (ca.yaw, cb.yaw)] {
                assert!((x - y).abs() < 1e-9, "{ca:?} vs {cb:?}");
            }
            assert_eq!(
                back.layer_info("elevation").unwrap().kind(),
                LayerKind::Height
            );
            // Re-encoding the decoded map gives the same cell bytes.
            assert_eq!(back.to_grid("odom").data, grid.data);
        }
    }

    #[test]
    fn grid_corner_is_cell_zero() {
        let m = sample_map(MapFrame::YawFixed, 0.0);
        let grid = m.to_grid("odom");
        let pos = grid.pose.unwrap().position.unwrap();
        assert!((pos.x - (12.5 - 0.5)).abs() < 1e-12);
        assert!((pos.y - (-7.25 - 0.7)).abs() < 1e-12);
    }

    #[test]
    fn grid_with_wrong_data_length_is_rejected() {
        let mut grid = sample_map(MapFrame::YawFixed, 0.0).to_grid("odom");
        grid.data.pop();
        let err = GridMap::from_grid(&grid, MapFrame::YawFixed).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("279 bytes") && msg.contains("40 bytes"),
            "{msg}"
        );

        let mut grid = sample_map(MapFrame::YawFixed, 0.0).to_grid("odom");
        grid.row_stride = 8;
        assert!(GridMap::from_grid(&grid, MapFrame::YawFixed).is_err());
        let mut grid = sample_map(MapFrame::YawFixed, 0.0).to_grid("odom");
        grid.fields[1].offset = 6;
        let msg = GridMap::from_grid(&grid, MapFrame::YawFixed)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("overruns"), "{msg}");
        let mut grid = sample_map(MapFrame::YawFixed, 0.0).to_grid("odom");
        grid.fields[0].r#type = 99;
        assert!(GridMap::from_grid(&grid, MapFrame::YawFixed).is_err());
        let mut grid = sample_map(MapFrame::YawFixed, 0.0).to_grid("odom");
        grid.column_count = 0;
        assert!(GridMap::from_grid(&grid, MapFrame::YawFixed).is_err());
        let mut grid = sample_map(MapFrame::YawFixed, 0.0).to_grid("odom");
        grid.pose.as_mut().unwrap().orientation = Some(Quaternion::default());
        assert!(GridMap::from_grid(&grid, MapFrame::YawFixed).is_err());
        let grid = sample_map(MapFrame::RobotCentric, 0.5).to_grid("odom");
        assert!(GridMap::from_grid(&grid, MapFrame::YawFixed).is_err());
    }

    #[test]
    fn grid_with_integer_fields_decodes() {
        let grid = Grid {
            column_count: 2,
            cell_size: Some(Vector2 { x: 1.0, y: 1.0 }),
            cell_stride: 3,
            row_stride: 6,
            fields: vec![
                PackedElementField {
                    name: "a".into(),
                    offset: 0,
                    r#type: NumericType::Uint8 as i32,
                },
                PackedElementField {
                    name: "b".into(),
                    offset: 1,
                    r#type: NumericType::Int16 as i32,
                },
            ],
            data: vec![7, 0xff, 0xff, 200, 2, 0],
            ..Default::default()
        };
        let m = GridMap::from_grid(&grid, MapFrame::YawFixed).unwrap();
        assert_eq!(m.layer("a").unwrap(), &[7.0, 200.0]);
        assert_eq!(m.layer("b").unwrap(), &[-1.0, 2.0]);
    }

    #[test]
    fn map_set_round_trip() {
        let m = sample_map(MapFrame::RobotCentric, -1.0);
        let source = pb::map_source::Kind::Xracer(pb::XRacerSource {
            stack: "rr-xracer".into(),
            version: "1".into(),
        });
        let exact = m.to_map_set("odom", "v1", source.clone(), 3, |_| LayerEncoding::Float32);
        let back = GridMap::from_map_set(&exact).unwrap();
        assert_eq!(bits(&back), bits(&m));
        assert_eq!(back.geometry(), m.geometry());

        let compact = m.to_map_set("odom", "v1", source, 3, |name| match name {
            "traversability" => LayerEncoding::TRAVERSABILITY_U8,
            _ => LayerEncoding::ELEVATION_CM_I16,
        });
        assert_eq!(compact.layers[1].data.len(), m.geometry().len());
        let back = GridMap::from_map_set(&compact).unwrap();
        for (a, b) in m
            .layer("elevation")
            .unwrap()
            .iter()
            .zip(back.layer("elevation").unwrap())
        {
            assert!((a - b).abs() <= 0.005 + 1e-6, "{a} vs {b}");
        }
        for (a, b) in m
            .layer("traversability")
            .unwrap()
            .iter()
            .zip(back.layer("traversability").unwrap())
        {
            assert_eq!(a.is_nan(), b.is_nan());
            if !a.is_nan() {
                assert!((a - b).abs() <= 0.5 / 254.0 + 1e-6);
            }
        }
    }

    #[test]
    fn map_set_validation() {
        let m = sample_map(MapFrame::YawFixed, 0.0);
        let source = pb::map_source::Kind::SimTruth(pb::SimTruthSource {
            world: "x:1".into(),
        });
        let good = m.to_map_set("odom", "v1", source, 0, |_| LayerEncoding::Float32);
        let mut bad_len = good.clone();
        bad_len.layers[0].data.truncate(10);
        assert!(
            GridMap::from_map_set(&bad_len)
                .unwrap_err()
                .to_string()
                .contains("10 bytes")
        );
        let mut bad_kind = good.clone();
        bad_kind.frame_kind = 0;
        assert!(GridMap::from_map_set(&bad_kind).is_err());
        let mut bad_res = good.clone();
        bad_res.resolution = -1.0;
        assert!(GridMap::from_map_set(&bad_res).is_err());
        let mut dup = good;
        dup.layers.push(dup.layers[0].clone());
        assert!(
            GridMap::from_map_set(&dup)
                .unwrap_err()
                .to_string()
                .contains("already")
        );
    }
}
