//! Prediction sets: a model's maps over one split of one snapshot, stored so that the
//! evaluation (which depends on neither libtorch nor the network) can score a model as one more
//! map source. `rr-train predict` writes them; `rr-eval --predictions` and `--model` read them.
//!
//! One safetensors file: `stamp_ns` I64 [K], `elevation` and `traversability` F32 [K, H, W],
//! and one metadata key `rr-predictions` holding JSON `{format, model_sha256, snapshot, split,
//! rows, cols}`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

/// The format tag.
pub const PREDICTIONS_FORMAT: &str = "rr-predictions/1";
const META_KEY: &str = "rr-predictions";

/// Why a prediction set could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum PredictionSetError {
    /// Reading or writing failed.
    #[error("prediction set {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a valid prediction set.
    #[error("prediction set {path}: {problem}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
}

/// A tensor to write: its shape and little-endian values.
#[derive(Debug, Clone, PartialEq)]
pub enum RawTensor {
    /// 64-bit integers.
    I64 {
        /// Shape.
        shape: Vec<usize>,
        /// Values, row-major.
        data: Vec<i64>,
    },
    /// 32-bit floats.
    F32 {
        /// Shape.
        shape: Vec<usize>,
        /// Values, row-major.
        data: Vec<f32>,
    },
}

/// What a prediction set says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictionMeta {
    /// [`PREDICTIONS_FORMAT`].
    pub format: String,
    /// SHA-256 of the model's weights.
    pub model_sha256: String,
    /// The snapshot the samples come from.
    pub snapshot: String,
    /// The split.
    pub split: String,
    /// Grid rows.
    pub rows: usize,
    /// Grid columns.
    pub cols: usize,
}

/// Writes a prediction set (temporary name, then rename).
pub fn write_prediction_set(
    path: &Path,
    meta: &serde_json::Value,
    tensors: &[(String, RawTensor)],
) -> Result<(), PredictionSetError> {
    let format = |problem: String| PredictionSetError::Format {
        path: path.to_path_buf(),
        problem,
    };
    let buffers: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, t)| match t {
            RawTensor::I64 { shape, data } => (
                name.clone(),
                Dtype::I64,
                shape.clone(),
                data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            RawTensor::F32 { shape, data } => (
                name.clone(),
                Dtype::F32,
                shape.clone(),
                data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
        })
        .collect();
    let mut views = Vec::with_capacity(buffers.len());
    for (name, dtype, shape, data) in &buffers {
        let view = TensorView::new(*dtype, shape.clone(), data)
            .map_err(|e| format(format!("tensor `{name}`: {e}")))?;
        views.push((name.as_str(), view));
    }
    let meta = HashMap::from([(META_KEY.to_string(), meta.to_string())]);
    let bytes =
        safetensors::tensor::serialize(views, Some(meta)).map_err(|e| format(e.to_string()))?;
    let io = |source| PredictionSetError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)?;
    Ok(())
}

/// File name of a model's cached prediction set for one split of one snapshot,
/// `<weights sha[..16]>-<manifest sha[..8]>-<snapshot[..16]>-<split>.safetensors`:
/// `rr-eval --model` and the hub's gate keep their sets under one directory
/// (`<dataset root>/predictions/`) by this name, so a set made by one is found by the other.
/// The manifest's hash ([`manifest_sha256`]) is part of the name because the manifest's config
/// (the median window, the heads in use) shapes the maps as much as the weights do: an artifact
/// whose manifest changed with the same weights must not be scored on the old maps.
pub fn cache_file_name(
    weights_sha256: &str,
    manifest_sha256: &str,
    snapshot_id: &str,
    split: &str,
) -> String {
    let head = |s: &str, n: usize| s.chars().take(n).collect::<String>();
    format!(
        "{}-{}-{}-{split}.safetensors",
        head(weights_sha256, 16),
        head(manifest_sha256, 8),
        head(snapshot_id, 16)
    )
}

/// SHA-256 of an artifact manifest's bytes as stored, lowercase hex (the second part of
/// [`cache_file_name`]).
pub fn manifest_sha256(manifest_bytes: &[u8]) -> String {
    crate::dataset::sha256_hex(manifest_bytes)
}

/// A prediction set read back.
#[derive(Debug, Clone)]
pub struct PredictionSet {
    meta: PredictionMeta,
    index: HashMap<u64, usize>,
    elevation: Vec<f32>,
    traversability: Vec<f32>,
}

impl PredictionSet {
    /// Reads and checks a prediction set.
    pub fn open(path: &Path) -> Result<Self, PredictionSetError> {
        let bytes = std::fs::read(path).map_err(|source| PredictionSetError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let bad = |problem: String| PredictionSetError::Format {
            path: path.to_path_buf(),
            problem,
        };
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let (_, header) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .ok_or_else(|| {
                bad(format!(
                    "no `{META_KEY}` metadata; write it with rr-train predict"
                ))
            })?;
        let meta: PredictionMeta =
            serde_json::from_str(json).map_err(|e| bad(format!("bad metadata: {e}")))?;
        if meta.format != PREDICTIONS_FORMAT {
            return Err(bad(format!(
                "format `{}`, this build reads `{PREDICTIONS_FORMAT}`",
                meta.format
            )));
        }
        let get = |name: &str, dtype: Dtype| {
            let t = st
                .tensor(name)
                .map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
            if t.dtype() != dtype {
                return Err(bad(format!(
                    "tensor `{name}` is {:?}, not {dtype:?}",
                    t.dtype()
                )));
            }
            Ok((t.shape().to_vec(), t.data().to_vec()))
        };
        let (sshape, sdata) = get("stamp_ns", Dtype::I64)?;
        let k = sshape.first().copied().unwrap_or(0);
        let stamps: Vec<i64> = sdata
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        let floats = |name: &str| -> Result<Vec<f32>, PredictionSetError> {
            let (shape, data) = get(name, Dtype::F32)?;
            if shape != [k, meta.rows, meta.cols] {
                return Err(bad(format!(
                    "tensor `{name}` has shape {shape:?}, expected [{k}, {}, {}]",
                    meta.rows, meta.cols
                )));
            }
            Ok(data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let elevation = floats("elevation")?;
        let traversability = floats("traversability")?;
        let index = stamps
            .iter()
            .enumerate()
            .map(|(i, &s)| (s as u64, i))
            .collect();
        Ok(PredictionSet {
            meta,
            index,
            elevation,
            traversability,
        })
    }

    /// The metadata.
    pub fn meta(&self) -> &PredictionMeta {
        &self.meta
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The elevation and traversability maps predicted for the sample at `stamp_ns`.
    pub fn maps(&self, stamp_ns: u64) -> Option<(&[f32], &[f32])> {
        let i = *self.index.get(&stamp_ns)?;
        let n = self.meta.rows * self.meta.cols;
        Some((
            self.elevation.get(i * n..(i + 1) * n)?,
            self.traversability.get(i * n..(i + 1) * n)?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_names_take_sixteen_digits_of_each_hash() {
        let sha = "0123456789abcdef0123456789abcdef";
        let snap = "fedcba9876543210fedcba9876543210";
        let manifest = manifest_sha256(b"{}");
        assert_eq!(
            manifest,
            "44136fa355b3678a1146ad16f7e8649e94fb4fc21fe77e8310c060f61caaff8a"
        );
        assert_eq!(
            cache_file_name(sha, &manifest, snap, "test"),
            "0123456789abcdef-44136fa3-fedcba9876543210-test.safetensors"
        );
        // Short ids are used whole rather than panicking on the slice.
        assert_eq!(
            cache_file_name("ab", "ef", "cd", "val"),
            "ab-ef-cd-val.safetensors"
        );
    }

    #[test]
    fn a_changed_manifest_names_another_set() {
        let sha = "0123456789abcdef0123456789abcdef";
        let a = manifest_sha256(br#"{"config":{"median_window":5}}"#);
        let b = manifest_sha256(br#"{"config":{"median_window":3}}"#);
        assert_ne!(
            cache_file_name(sha, &a, "snap", "test"),
            cache_file_name(sha, &b, "snap", "test")
        );
    }

    #[test]
    fn round_trip_and_refusals() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        let meta = serde_json::json!({
            "format": PREDICTIONS_FORMAT, "model_sha256": "ab", "snapshot": "cd",
            "split": "test", "rows": 2, "cols": 3,
        });
        let t = vec![
            (
                "stamp_ns".to_string(),
                RawTensor::I64 {
                    shape: vec![2],
                    data: vec![10, 20],
                },
            ),
            (
                "elevation".to_string(),
                RawTensor::F32 {
                    shape: vec![2, 2, 3],
                    data: (0..12).map(|v| v as f32).collect(),
                },
            ),
            (
                "traversability".to_string(),
                RawTensor::F32 {
                    shape: vec![2, 2, 3],
                    data: vec![0.5; 12],
                },
            ),
        ];
        write_prediction_set(&path, &meta, &t).unwrap();
        let set = PredictionSet::open(&path).unwrap();
        assert_eq!(set.len(), 2);
        assert_eq!(set.meta().split, "test");
        let (e, tr) = set.maps(20).unwrap();
        assert_eq!(e, &[6.0, 7.0, 8.0, 9.0, 10.0, 11.0]);
        assert_eq!(tr.len(), 6);
        assert!(set.maps(15).is_none());
        // A wrong shape is refused with the tensor's name.
        let mut t2 = t.clone();
        t2[1].1 = RawTensor::F32 {
            shape: vec![2, 3, 2],
            data: vec![0.0; 12],
        };
        write_prediction_set(&path, &meta, &t2).unwrap();
        let err = PredictionSet::open(&path).unwrap_err().to_string();
        assert!(err.contains("elevation"), "{err}");
        std::fs::write(&path, b"junk").unwrap();
        assert!(PredictionSet::open(&path).is_err());
    }
}
