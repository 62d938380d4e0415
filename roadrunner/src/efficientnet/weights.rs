//! The project's trunk weight format and its loader.
//!
//! A float32 safetensors file with the variable names of [`super::EfficientNet`]
//! (`stem.conv.weight`, `blocks.N.expand.bn.running_var`, `blocks.N.se.reduce.bias`,
//! `head.conv.weight`, `classifier.weight`, ...) and `__metadata__` holding `format` =
//! [`WEIGHTS_FORMAT`] and `arch` = `lite0` | `b0`. `scripts/convert-efficientnet-weights` writes it
//! from the pinned Lite0 package at set-up; [`super::ImageTrunk::save`] writes it from Rust.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, View};
use tch::{Device, Kind, Tensor, nn};

use super::{EfficientNet, ImageTrunk, Variant};

/// The format tag in the metadata; `scripts/convert-efficientnet-weights` writes the same.
pub const WEIGHTS_FORMAT: &str = "rr-efficientnet/1";

/// Environment variable that overrides [`default_weights_path`].
const WEIGHTS_ENV: &str = "RR_EFFICIENTNET_WEIGHTS";

/// Where set-up puts the converted Lite0 weights: `$RR_EFFICIENTNET_WEIGHTS` when set, else
/// `.venv/rr-weights/efficientnet-lite0.safetensors` in the workspace this crate was built in.
pub fn default_weights_path() -> PathBuf {
    match std::env::var_os(WEIGHTS_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(".venv/rr-weights/efficientnet-lite0.safetensors"),
    }
}

/// Why a weight file could not be loaded or written.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The file could not be read or written.
    #[error(
        "trunk weights {path}: {source}; run scripts/setup-python (or make setup) to create the converted weights"
    )]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a safetensors file in the project format.
    #[error("trunk weights {path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, and what to do.
        reason: String,
    },
    /// The file is another variant than the caller asked for.
    #[error("trunk weights {path}: file holds EfficientNet-{found} but {expected} was asked for")]
    Variant {
        /// The file.
        path: PathBuf,
        /// The variant asked for.
        expected: &'static str,
        /// The variant in the file.
        found: &'static str,
    },
    /// A tensor the network needs is not in the file.
    #[error(
        "trunk weights {path}: tensor {key} is missing (an EfficientNet-{variant} needs it); the file is incomplete or of another layout"
    )]
    Missing {
        /// The file.
        path: PathBuf,
        /// The missing variable name.
        key: String,
        /// The variant being loaded.
        variant: &'static str,
    },
    /// A tensor has another shape or type than the network's variable.
    #[error("trunk weights {path}: tensor {key} is {found}, the network expects F32 {expected:?}")]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The variable name.
        key: String,
        /// The network's shape.
        expected: Vec<i64>,
        /// The file's dtype and shape.
        found: String,
    },
    /// The file holds a tensor the network does not know (a sign of a layout mix-up).
    #[error(
        "trunk weights {path}: unexpected tensor {key}, not a variable of EfficientNet-{variant}"
    )]
    Unexpected {
        /// The file.
        path: PathBuf,
        /// The unknown name.
        key: String,
        /// The variant being loaded.
        variant: &'static str,
    },
    /// libtorch failed while copying a tensor.
    #[error("trunk weights {path}: libtorch failed on {key}: {source}")]
    Torch {
        /// The file.
        path: PathBuf,
        /// The variable name.
        key: String,
        /// The libtorch error.
        source: tch::TchError,
    },
}

pub(super) fn load(
    path: &Path,
    expect: Option<Variant>,
    include_head: bool,
    device: Device,
) -> Result<ImageTrunk, WeightsError> {
    let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
        path: path.into(),
        source,
    })?;
    let format_err = |reason: String| WeightsError::Format {
        path: path.into(),
        reason,
    };
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| format_err(format!("not a safetensors file ({e})")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    match meta.get("format").map(String::as_str) {
        Some(WEIGHTS_FORMAT) => {}
        other => {
            return Err(format_err(format!(
                "format tag {other:?}, expected {WEIGHTS_FORMAT:?}; convert the checkpoint with \
                 scripts/convert-efficientnet-weights (scripts/setup-python does it for Lite0)"
            )));
        }
    }
    let arch = meta.get("arch").map(String::as_str).unwrap_or("");
    let variant = Variant::from_name(arch).ok_or_else(|| {
        format_err(format!(
            "metadata arch {arch:?}, expected \"lite0\" or \"b0\""
        ))
    })?;
    if let Some(want) = expect
        && want != variant
    {
        return Err(WeightsError::Variant {
            path: path.into(),
            expected: want.name(),
            found: variant.name(),
        });
    }
    let file = SafeTensors::deserialize(&bytes)
        .map_err(|e| format_err(format!("unreadable safetensors data ({e})")))?;

    let mut vs = nn::VarStore::new(device);
    let net = EfficientNet::new(&vs.root(), variant, include_head);
    let vars = vs.variables();

    // Head and classifier tensors are fine in a file for a trunk built without them; anything
    // else unknown means the file is not what its metadata says.
    let known: HashSet<&str> = vars.keys().map(String::as_str).collect();
    let mut names = file.names();
    names.sort_unstable();
    for name in names {
        let headless_extra =
            !include_head && (name.starts_with("head.") || name.starts_with("classifier."));
        if !known.contains(name) && !headless_extra {
            return Err(WeightsError::Unexpected {
                path: path.into(),
                key: name.to_string(),
                variant: variant.name(),
            });
        }
    }

    let mut keys: Vec<&String> = vars.keys().collect();
    keys.sort_unstable();
    for key in keys {
        let var = &vars[key];
        let view = file.tensor(key).map_err(|_| WeightsError::Missing {
            path: path.into(),
            key: key.clone(),
            variant: variant.name(),
        })?;
        let expected = var.size();
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        if view.dtype() != Dtype::F32 || shape != expected {
            return Err(WeightsError::Mismatch {
                path: path.into(),
                key: key.clone(),
                expected,
                found: format!("{:?} {:?}", view.dtype(), shape),
            });
        }
        let torch_err = |source| WeightsError::Torch {
            path: path.into(),
            key: key.clone(),
            source,
        };
        let src = Tensor::f_from_data_size(view.data(), &shape, Kind::Float).map_err(torch_err)?;
        tch::no_grad(|| {
            let mut dst = var.shallow_clone();
            dst.f_copy_(&src)
        })
        .map_err(torch_err)?;
    }
    vs.freeze();
    Ok(ImageTrunk {
        vs,
        net,
        frozen: true,
    })
}

/// A float32 tensor's little-endian bytes, as safetensors' serializer wants them.
struct F32View {
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl View for F32View {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

pub(super) fn save(vs: &nn::VarStore, variant: Variant, path: &Path) -> Result<(), WeightsError> {
    let mut views = Vec::new();
    for (name, t) in vs.variables() {
        let torch_err = |source| WeightsError::Torch {
            path: path.into(),
            key: name.clone(),
            source,
        };
        let flat = t
            .f_to_kind(Kind::Float)
            .and_then(|t| t.f_to_device(Device::Cpu))
            .and_then(|t| t.f_contiguous())
            .and_then(|t| t.f_view([-1]))
            .map_err(torch_err)?;
        let values = Vec::<f32>::try_from(&flat).map_err(torch_err)?;
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let shape = t.size().iter().map(|&d| d as usize).collect();
        views.push((name, F32View { shape, bytes }));
    }
    let meta = HashMap::from([
        ("format".to_string(), WEIGHTS_FORMAT.to_string()),
        ("arch".to_string(), variant.name().to_string()),
    ]);
    // Written under a temporary name and renamed, so a crash never leaves a half file behind.
    let tmp = path.with_extension("safetensors.tmp");
    safetensors::tensor::serialize_to_file(views, Some(meta), &tmp).map_err(|e| {
        WeightsError::Format {
            path: path.into(),
            reason: format!("cannot write ({e})"),
        }
    })?;
    std::fs::rename(&tmp, path).map_err(|source| WeightsError::Io {
        path: path.into(),
        source,
    })
}
