//! The on-disk shard: up to a few dozen consecutive samples of one drive in one safetensors file,
//! named by the SHA-256 of its bytes (format in `hindsight/DATASET.md`).
//!
//! safetensors because the training job reads it straight into libtorch tensors (`tch` loads the
//! format natively), it is a plain documented container (8-byte header length, JSON header,
//! raw little-endian data), and it cannot execute code on load, unlike pickles.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use gridmap::{GridGeometry, GridMap, LayerKind, MapFrame, PlanarPose};
use nalgebra::Matrix4;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use super::{DatasetError, FORMAT, sha256_hex};

/// The map layers of every sample, in storage order. `hindsight/*` are the labels (paper
/// Algorithm 1), `xracer/*` X-Racer's online maps at the sample time (the baseline), `prior/elevation`
/// the previous elevation estimate moved to the sample pose and normalised (paper Section
/// III-D), `truth/*` the simulator's truth where the drive has it (NaN otherwise).
pub const MAP_LAYERS: [&str; 9] = [
    "hindsight/elevation",
    "hindsight/traversability",
    "hindsight/reliability",
    "xracer/elevation",
    "xracer/traversability",
    "xracer/reliability",
    "prior/elevation",
    "truth/elevation",
    "truth/traversability",
];

/// One camera's part of a sample.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSample {
    /// The JPEG as recorded.
    pub jpeg: Vec<u8>,
    /// Row-major 3x3 intrinsic matrix K.
    pub intrinsics: [f32; 9],
    /// Image width and height, pixels.
    pub size: [u32; 2],
    /// The camera optical frame in the sample frame (row-major 4x4), at the image's time.
    pub camera_to_sample: [f32; 16],
}

/// One training sample.
#[derive(Debug, Clone)]
pub struct SampleData {
    /// Sample time (the camera frame's), ns since the Unix epoch.
    pub stamp_ns: u64,
    /// The sample frame: the gravity-aligned base frame at the sample time, in `odom`.
    pub pose: PlanarPose,
    /// Robot-centric maps with [`MAP_LAYERS`], centred on `pose`.
    pub maps: GridMap,
    /// The merged, filtered, motion-compensated LiDAR points in the sample frame: x, y, z
    /// (metres), intensity.
    pub points: Vec<[f32; 4]>,
    /// One entry per camera, in the shard's camera order.
    pub cameras: Vec<CameraSample>,
    /// Whether `truth/*` hold the simulator's truth.
    pub has_truth: bool,
    /// Whether the label's window was cut by the start or end of the drive.
    pub truncated_window: bool,
}

impl SampleData {
    /// The maps as the evaluation reads them: `truth/*` removed when the sample has no truth,
    /// `prior/elevation` removed (it is an input, not a map source).
    pub fn evaluation_maps(&self) -> GridMap {
        let mut m = self.maps.clone();
        let _ = m.remove_layer("prior/elevation");
        if !self.has_truth {
            let _ = m.remove_layer("truth/elevation");
            let _ = m.remove_layer("truth/traversability");
        }
        m
    }
}

/// What the JSON header's metadata says about a shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardHeader {
    /// [`FORMAT`].
    pub format: String,
    /// Samples held.
    pub samples: usize,
    /// Map layer names, in the order of the `maps` tensor's second axis.
    pub layers: Vec<String>,
    /// Camera names, in the order of the per-camera axes.
    pub cameras: Vec<String>,
    /// Map rows.
    pub rows: usize,
    /// Map columns.
    pub cols: usize,
    /// Map cell size, metres.
    pub resolution_m: f64,
}

/// Where a written shard went.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// SHA-256 of the file; the file is `shards/<hash>.safetensors`.
    pub hash: String,
    /// Samples held.
    pub samples: usize,
    /// File size, bytes.
    pub bytes: u64,
    /// Whether an identical shard already existed (shared, not written again).
    #[serde(skip)]
    pub reused: bool,
}

fn le_bytes<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    v.iter().flat_map(|x| f(*x)).collect()
}

/// The path of a shard in a dataset store.
pub fn shard_path(root: &Path, hash: &str) -> PathBuf {
    root.join("shards").join(format!("{hash}.safetensors"))
}

/// Serialises `samples` (all on one grid, with the same cameras) into shard bytes.
pub fn encode(samples: &[SampleData], cameras: &[String]) -> Result<Vec<u8>, DatasetError> {
    let bad = |r: String| DatasetError::Config(format!("cannot encode shard: {r}"));
    let Some(first) = samples.first() else {
        return Err(bad("no samples".into()));
    };
    let g = *first.maps.geometry();
    let (k, c, l) = (samples.len(), cameras.len(), MAP_LAYERS.len());
    let mut stamps = Vec::with_capacity(k);
    let mut poses = Vec::with_capacity(k * 4);
    let mut maps = Vec::with_capacity(k * l * g.len());
    let mut points = Vec::new();
    let mut point_offsets = vec![0i64];
    let mut jpeg = Vec::new();
    let mut jpeg_offsets = vec![0i64];
    let mut intrinsics = Vec::with_capacity(k * c * 9);
    let mut extrinsics = Vec::with_capacity(k * c * 16);
    let mut sizes = Vec::with_capacity(k * c * 2);
    let mut flags = Vec::with_capacity(k * 2);
    for s in samples {
        let sg = s.maps.geometry();
        if (sg.rows(), sg.cols(), sg.resolution()) != (g.rows(), g.cols(), g.resolution()) {
            return Err(bad("samples on different grids".into()));
        }
        if s.cameras.len() != c {
            return Err(bad(format!(
                "sample at {} has {} cameras, expected {c}",
                s.stamp_ns,
                s.cameras.len()
            )));
        }
        stamps.push(i64::try_from(s.stamp_ns).map_err(|_| bad("stamp beyond 2262".into()))?);
        poses.extend([s.pose.x, s.pose.y, s.pose.z, s.pose.yaw]);
        for name in MAP_LAYERS {
            let layer = s
                .maps
                .layer(name)
                .map_err(|e| bad(format!("sample at {}: {e}", s.stamp_ns)))?;
            maps.extend_from_slice(layer);
        }
        for p in &s.points {
            points.extend_from_slice(p);
        }
        point_offsets.push((points.len() / 4) as i64);
        for cam in &s.cameras {
            jpeg.extend_from_slice(&cam.jpeg);
            jpeg_offsets.push(jpeg.len() as i64);
            intrinsics.extend_from_slice(&cam.intrinsics);
            extrinsics.extend_from_slice(&cam.camera_to_sample);
            sizes.extend(cam.size.map(|v| v as i32));
        }
        flags.extend([u8::from(s.has_truth), u8::from(s.truncated_window)]);
    }
    let header = ShardHeader {
        format: FORMAT.into(),
        samples: k,
        layers: MAP_LAYERS.iter().map(|s| s.to_string()).collect(),
        cameras: cameras.to_vec(),
        rows: g.rows(),
        cols: g.cols(),
        resolution_m: g.resolution(),
    };
    let n_points = points.len() / 4;
    let buffers: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        (
            "stamp_ns",
            Dtype::I64,
            vec![k],
            le_bytes(&stamps, i64::to_le_bytes),
        ),
        (
            "pose",
            Dtype::F64,
            vec![k, 4],
            le_bytes(&poses, f64::to_le_bytes),
        ),
        (
            "maps",
            Dtype::F32,
            vec![k, l, g.rows(), g.cols()],
            le_bytes(&maps, f32::to_le_bytes),
        ),
        (
            "points",
            Dtype::F32,
            vec![n_points, 4],
            le_bytes(&points, f32::to_le_bytes),
        ),
        (
            "points_offsets",
            Dtype::I64,
            vec![k + 1],
            le_bytes(&point_offsets, i64::to_le_bytes),
        ),
        ("jpeg", Dtype::U8, vec![jpeg.len()], jpeg),
        (
            "jpeg_offsets",
            Dtype::I64,
            vec![k * c + 1],
            le_bytes(&jpeg_offsets, i64::to_le_bytes),
        ),
        (
            "camera_intrinsics",
            Dtype::F32,
            vec![k, c, 3, 3],
            le_bytes(&intrinsics, f32::to_le_bytes),
        ),
        (
            "camera_to_sample",
            Dtype::F32,
            vec![k, c, 4, 4],
            le_bytes(&extrinsics, f32::to_le_bytes),
        ),
        (
            "image_size",
            Dtype::I32,
            vec![k, c, 2],
            le_bytes(&sizes, i32::to_le_bytes),
        ),
        ("flags", Dtype::U8, vec![k, 2], flags),
    ];
    let mut views = Vec::with_capacity(buffers.len());
    for (name, dtype, shape, data) in &buffers {
        let view = TensorView::new(*dtype, shape.clone(), data)
            .map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
        views.push((*name, view));
    }
    // One metadata key only: the header's map is a HashMap, and a single entry keeps the bytes
    // (and so the content hash) deterministic.
    let json = serde_json::to_string(&header).map_err(|e| bad(e.to_string()))?;
    let meta = HashMap::from([("rr-dataset".to_string(), json)]);
    safetensors::tensor::serialize(views, Some(meta)).map_err(|e| bad(e.to_string()))
}

/// Writes shard bytes into the store under their hash (temporary name, then rename); an
/// existing shard with that hash is shared, not rewritten.
pub fn store(root: &Path, bytes: &[u8], samples: usize) -> Result<ShardInfo, DatasetError> {
    let hash = sha256_hex(bytes);
    let path = shard_path(root, &hash);
    let info = ShardInfo {
        hash: hash.clone(),
        samples,
        bytes: bytes.len() as u64,
        reused: path.is_file(),
    };
    if info.reused {
        return Ok(info);
    }
    super::write_durably(&path, bytes, false)?;
    Ok(info)
}

/// A shard read back (and checked against its hash).
pub struct Shard {
    path: PathBuf,
    bytes: Vec<u8>,
    header: ShardHeader,
}

impl Shard {
    /// Reads `shards/<hash>.safetensors` and checks its content against the hash.
    pub fn open(root: &Path, hash: &str) -> Result<Self, DatasetError> {
        let path = shard_path(root, hash);
        let bytes = std::fs::read(&path).map_err(DatasetError::io(&path))?;
        let actual = sha256_hex(&bytes);
        if actual != hash {
            return Err(DatasetError::format(
                &path,
                format!("content hash is {actual}: the shard is damaged; rebuild the snapshot"),
            ));
        }
        Self::from_bytes(path, bytes)
    }

    /// Parses shard bytes (no hash check).
    pub fn from_bytes(path: PathBuf, bytes: Vec<u8>) -> Result<Self, DatasetError> {
        let (_, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| DatasetError::format(&path, format!("not a safetensors file: {e}")))?;
        let json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("rr-dataset"))
            .ok_or_else(|| DatasetError::format(&path, "no rr-dataset header"))?;
        let header: ShardHeader = serde_json::from_str(json)
            .map_err(|e| DatasetError::format(&path, format!("bad rr-dataset header: {e}")))?;
        if header.format != FORMAT {
            return Err(DatasetError::format(
                &path,
                format!("format `{}`, this build reads `{FORMAT}`", header.format),
            ));
        }
        Ok(Self {
            path,
            bytes,
            header,
        })
    }

    /// The header.
    pub fn header(&self) -> &ShardHeader {
        &self.header
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.header.samples
    }

    /// Whether the shard holds no sample.
    pub fn is_empty(&self) -> bool {
        self.header.samples == 0
    }

    fn tensor(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Result<&[u8], DatasetError> {
        let st = SafeTensors::deserialize(&self.bytes)
            .map_err(|e| DatasetError::format(&self.path, e.to_string()))?;
        let t = st
            .tensor(name)
            .map_err(|e| DatasetError::format(&self.path, format!("tensor `{name}`: {e}")))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(DatasetError::format(
                &self.path,
                format!(
                    "tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?}",
                    t.dtype(),
                    t.shape()
                ),
            ));
        }
        Ok(t.data())
    }

    /// Decodes sample `i`.
    pub fn sample(&self, i: usize) -> Result<SampleData, DatasetError> {
        let h = &self.header;
        let (k, c, l) = (h.samples, h.cameras.len(), h.layers.len());
        if i >= k {
            return Err(DatasetError::format(
                &self.path,
                format!("sample {i} asked, shard holds {k}"),
            ));
        }
        let f32s = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|x| f32::from_le_bytes([x[0], x[1], x[2], x[3]]))
                .collect()
        };
        let i64s = |b: &[u8]| -> Vec<i64> {
            b.chunks_exact(8)
                .map(|x| i64::from_le_bytes([x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]]))
                .collect()
        };
        let stamps = i64s(self.tensor("stamp_ns", Dtype::I64, &[k])?);
        let pose_b = self.tensor("pose", Dtype::F64, &[k, 4])?;
        let pose: Vec<f64> = pose_b[i * 32..(i + 1) * 32]
            .chunks_exact(8)
            .map(|x| f64::from_le_bytes([x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]]))
            .collect();
        let pose = PlanarPose::new(pose[0], pose[1], pose[2], pose[3]);
        let cells = h.rows * h.cols;
        let maps_b = self.tensor("maps", Dtype::F32, &[k, l, h.rows, h.cols])?;
        let geometry =
            GridGeometry::new(h.rows, h.cols, h.resolution_m, pose, MapFrame::RobotCentric)
                .map_err(|e| DatasetError::format(&self.path, e.to_string()))?;
        let stamp = u64::try_from(stamps[i])
            .map_err(|_| DatasetError::format(&self.path, "negative stamp"))?;
        let mut maps = GridMap::new(geometry, stamp);
        for (j, name) in h.layers.iter().enumerate() {
            let off = (i * l + j) * cells * 4;
            let kind = if name.ends_with("/elevation") && name != "prior/elevation" {
                LayerKind::Height
            } else {
                LayerKind::Scalar
            };
            maps.add_layer_data(name, kind, f32s(&maps_b[off..off + cells * 4]))
                .map_err(|e| DatasetError::format(&self.path, e.to_string()))?;
        }
        let offsets = i64s(self.tensor("points_offsets", Dtype::I64, &[k + 1])?);
        let n_points = usize::try_from(offsets[k]).unwrap_or(0);
        let points_b = self.tensor("points", Dtype::F32, &[n_points, 4])?;
        let (p0, p1) = (offsets[i] as usize, offsets[i + 1] as usize);
        if p0 > p1 || p1 > n_points {
            return Err(DatasetError::format(&self.path, "bad points_offsets"));
        }
        let points = f32s(&points_b[p0 * 16..p1 * 16])
            .chunks_exact(4)
            .map(|p| [p[0], p[1], p[2], p[3]])
            .collect();
        let jo = i64s(self.tensor("jpeg_offsets", Dtype::I64, &[k * c + 1])?);
        let n_jpeg = usize::try_from(jo[k * c]).unwrap_or(0);
        let jpeg = self.tensor("jpeg", Dtype::U8, &[n_jpeg])?;
        let intr = f32s(self.tensor("camera_intrinsics", Dtype::F32, &[k, c, 3, 3])?);
        let extr = f32s(self.tensor("camera_to_sample", Dtype::F32, &[k, c, 4, 4])?);
        let sizes_b = self.tensor("image_size", Dtype::I32, &[k, c, 2])?;
        let sizes: Vec<u32> = sizes_b
            .chunks_exact(4)
            .map(|x| i32::from_le_bytes([x[0], x[1], x[2], x[3]]).max(0) as u32)
            .collect();
        let mut cameras = Vec::with_capacity(c);
        for cam in 0..c {
            let q = i * c + cam;
            let (a, b) = (jo[q] as usize, jo[q + 1] as usize);
            if a > b || b > n_jpeg {
                return Err(DatasetError::format(&self.path, "bad jpeg_offsets"));
            }
            let mut intrinsics = [0f32; 9];
            intrinsics.copy_from_slice(&intr[q * 9..q * 9 + 9]);
            let mut camera_to_sample = [0f32; 16];
            camera_to_sample.copy_from_slice(&extr[q * 16..q * 16 + 16]);
            cameras.push(CameraSample {
                jpeg: jpeg[a..b].to_vec(),
                intrinsics,
                size: [sizes[q * 2], sizes[q * 2 + 1]],
                camera_to_sample,
            });
        }
        let flags = self.tensor("flags", Dtype::U8, &[k, 2])?;
        Ok(SampleData {
            stamp_ns: stamp,
            pose,
            maps,
            points,
            cameras,
            has_truth: flags[i * 2] != 0,
            truncated_window: flags[i * 2 + 1] != 0,
        })
    }
}

/// Row-major 4x4 of an isometry, as stored.
pub fn matrix_f32(m: &Matrix4<f64>) -> [f32; 16] {
    let mut out = [0f32; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)] as f32;
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn sample(stamp_ns: u64, fill: f32, n_points: usize, has_truth: bool) -> SampleData {
        let pose = PlanarPose::new(stamp_ns as f64 * 1e-9, 2.0, 0.5, 0.3);
        let g = GridGeometry::new(4, 6, 0.5, pose, MapFrame::RobotCentric).unwrap();
        let mut maps = GridMap::new(g, stamp_ns);
        for (j, name) in MAP_LAYERS.iter().enumerate() {
            let data = (0..24).map(|c| fill + j as f32 + c as f32 * 0.01).collect();
            maps.add_layer_data(name, LayerKind::Scalar, data).unwrap();
        }
        SampleData {
            stamp_ns,
            pose,
            maps,
            points: (0..n_points).map(|p| [p as f32, 1.0, 2.0, 30.0]).collect(),
            cameras: (0..2)
                .map(|c| CameraSample {
                    jpeg: vec![c as u8; 10 + c + n_points],
                    intrinsics: [100.0, 0.0, 32.0, 0.0, 100.0, 24.0, 0.0, 0.0, 1.0],
                    size: [64, 48],
                    camera_to_sample: matrix_f32(&Matrix4::identity()),
                })
                .collect(),
            has_truth,
            truncated_window: !has_truth,
        }
    }

    #[test]
    fn shards_round_trip_every_field_and_are_deterministic() {
        let cams = vec!["cam_a".to_string(), "cam_b".to_string()];
        let samples = vec![
            sample(1_000_000_000, 0.0, 3, true),
            sample(2_000_000_000, 5.0, 0, false),
        ];
        let bytes = encode(&samples, &cams).unwrap();
        assert_eq!(bytes, encode(&samples, &cams).unwrap());
        let dir = tempfile::tempdir().unwrap();
        let info = store(dir.path(), &bytes, 2).unwrap();
        assert!(!info.reused);
        assert!(store(dir.path(), &bytes, 2).unwrap().reused);
        let shard = Shard::open(dir.path(), &info.hash).unwrap();
        assert_eq!(shard.len(), 2);
        assert_eq!(shard.header().cameras, cams);
        for (i, s) in samples.iter().enumerate() {
            let r = shard.sample(i).unwrap();
            assert_eq!(r.stamp_ns, s.stamp_ns);
            assert_eq!(r.pose, s.pose);
            assert_eq!(r.points, s.points);
            assert_eq!(r.cameras, s.cameras);
            assert_eq!(r.has_truth, s.has_truth);
            assert_eq!(r.truncated_window, s.truncated_window);
            for name in MAP_LAYERS {
                assert_eq!(r.maps.layer(name).unwrap(), s.maps.layer(name).unwrap());
            }
        }
        assert!(shard.sample(2).is_err());
        let eval = shard.sample(1).unwrap().evaluation_maps();
        assert!(!eval.has_layer("truth/elevation") && !eval.has_layer("prior/elevation"));
        assert!(eval.has_layer("hindsight/elevation"));
    }

    #[test]
    fn a_damaged_shard_is_refused_with_its_hash() {
        let cams = vec!["cam_a".to_string(), "cam_b".to_string()];
        let bytes = encode(&[sample(1, 0.0, 2, true)], &cams).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let info = store(dir.path(), &bytes, 1).unwrap();
        let path = shard_path(dir.path(), &info.hash);
        let mut b = std::fs::read(&path).unwrap();
        let n = b.len();
        b[n - 1] ^= 0xff;
        std::fs::write(&path, b).unwrap();
        let err = Shard::open(dir.path(), &info.hash)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("damaged"), "{err}");
        let err = Shard::from_bytes("x".into(), b"garbage".to_vec())
            .err()
            .unwrap();
        assert!(err.to_string().contains("not a safetensors file"), "{err}");
    }
}
