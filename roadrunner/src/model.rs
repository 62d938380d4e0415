//! The whole RoadRunner network (paper Section III-D, Fig. 4): frozen image trunk → lift →
//! splat, PointPillars over the merged scan, both concatenated with the normalised prior
//! elevation (paper: 328 + 96 + 1 = 425 channels), then two residual decoders: elevation as a
//! residual to the prior, traversability in [0, 1].

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::bev_pool::BevPoolPlan;
use crate::config::{ConfigError, MedianTarget, ModelConfig};
use crate::decoder::{ResidualDecoder, median_filter, prior_skip_features};
use crate::efficientnet::{ImageTrunk, TrunkError, TrunkFeatures, WeightsError};
use crate::frame::{Frame, ImageError, image_tensor};
use crate::frustum::CameraGeometry;
use crate::lift::{CameraEncoder, LiftError, frame_plan};
use crate::pointpillars::{PillarsError, PointPillars};

/// Why the network could not be built or run.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The trunk refused its input.
    #[error(transparent)]
    Trunk(#[from] TrunkError),
    /// The trunk weights could not be loaded.
    #[error(transparent)]
    TrunkWeights(#[from] WeightsError),
    /// The lift failed.
    #[error(transparent)]
    Lift(#[from] LiftError),
    /// The LiDAR encoder failed.
    #[error(transparent)]
    Pillars(#[from] PillarsError),
    /// An image could not be converted.
    #[error(transparent)]
    Image(#[from] ImageError),
    /// A frame does not fit the model.
    #[error("frame {stamp_ns}: {problem}")]
    Frame {
        /// The frame's time stamp.
        stamp_ns: u64,
        /// What is wrong and what to do.
        problem: String,
    },
    /// An input tensor has the wrong shape.
    #[error("network input: {0}")]
    Input(String),
    /// A weights file does not match the network.
    #[error("weights {path}: {problem}")]
    Weights {
        /// The file.
        path: String,
        /// What does not match.
        problem: String,
    },
    /// libtorch reported an error.
    #[error("network: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// The image side of a batch: images, or trunk features computed earlier (the training job
/// caches them, since the frozen trunk gives the same features every epoch).
#[derive(Debug)]
pub enum ImageInput {
    /// Normalised images (B·cameras) x 3 x H x W, camera order of the config.
    Images(Tensor),
    /// The trunk's endpoints for those images.
    Features(TrunkFeatures),
}

/// A batch of network input.
#[derive(Debug)]
pub struct NetInput {
    /// Batch size B.
    pub batch: i64,
    /// Images or trunk features (unused by the "LiDAR only" ablation).
    pub images: Option<ImageInput>,
    /// Per sample, the splat plan of its cameras' frusta.
    pub plans: Vec<BevPoolPlan>,
    /// Per sample, the merged scan N_i x 4.
    pub points: Vec<Tensor>,
    /// Normalised prior elevation B x 1 x H x W.
    pub prior: Tensor,
}

/// The network's maps, B x 1 x H x W each.
#[derive(Debug)]
pub struct NetOutput {
    /// Elevation, metres (base frame).
    pub elevation: Tensor,
    /// Traversability risk in [0, 1] (0 safe, 1 untraversable).
    pub traversability: Tensor,
}

/// Wall time per stage of one forward, milliseconds.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageTimes {
    /// Image preparation and splat plans (frame → tensors).
    pub prepare_ms: f64,
    /// EfficientNet trunk.
    pub trunk_ms: f64,
    /// Up block, depth head and outer product.
    pub lift_ms: f64,
    /// BEV pooling.
    pub splat_ms: f64,
    /// PointPillars.
    pub lidar_ms: f64,
    /// Both decoders.
    pub decoders_ms: f64,
    /// Median filter.
    pub median_ms: f64,
}

impl StageTimes {
    /// Sum of the stages.
    pub fn total_ms(&self) -> f64 {
        self.prepare_ms
            + self.trunk_ms
            + self.lift_ms
            + self.splat_ms
            + self.lidar_ms
            + self.decoders_ms
            + self.median_ms
    }
}

/// Per-frame facts the caller must know about (a missing camera).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameFlags {
    /// Cameras of the model that had no image in this frame.
    pub missing_cameras: Vec<String>,
}

/// The last splat plan and the calibration it was built for.
#[derive(Debug, Default)]
pub struct PlanCache {
    entry: Option<(Vec<u64>, BevPoolPlan)>,
    /// Plans built (cache misses) so far.
    pub built: u64,
}

impl PlanCache {
    /// The exact bits of every camera's calibration (and which cameras have an image).
    fn key(geoms: &[Option<CameraGeometry>]) -> Vec<u64> {
        let mut k = Vec::with_capacity(geoms.len() * 22);
        for g in geoms {
            match g {
                None => k.push(u64::MAX),
                Some(g) => {
                    k.push(0);
                    k.extend(g.intrinsics.iter().flatten().map(|v| v.to_bits()));
                    k.extend(g.rotation.iter().flatten().map(|v| v.to_bits()));
                    k.extend(g.translation.iter().map(|v| v.to_bits()));
                }
            }
        }
        k
    }

    fn get(&self, key: &[u64]) -> Option<BevPoolPlan> {
        match &self.entry {
            Some((k, plan)) if k.as_slice() == key => Some(plan.shallow_clone()),
            _ => None,
        }
    }

    fn put(&mut self, key: Vec<u64>, plan: BevPoolPlan) {
        self.entry = Some((key, plan));
    }
}

/// Initial traversability logit: sigmoid(−3) ≈ 0.05, about the mean wheel risk of the labels.
const TRAVERSABILITY_BIAS: f64 = -3.0;

enum Decoders {
    Separate {
        elevation: Box<ResidualDecoder>,
        traversability: Box<ResidualDecoder>,
    },
    Common(Box<ResidualDecoder>),
}

/// The RoadRunner network: a trainable [`nn::VarStore`] and the [`ImageTrunk`] with its own.
pub struct RoadRunnerNet {
    cfg: ModelConfig,
    vs: nn::VarStore,
    trunk: ImageTrunk,
    camera: Option<CameraEncoder>,
    lidar: Option<PointPillars>,
    decoders: Decoders,
    frustum: Tensor,
}

impl std::fmt::Debug for RoadRunnerNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RoadRunnerNet")
            .field("preset", &self.cfg.preset)
            .field("device", &self.vs.device())
            .finish_non_exhaustive()
    }
}

/// Learnable parameters per component, as the paper reports them (Section III-E).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ParameterCounts {
    /// The image trunk (stem + blocks; the part the network runs).
    pub trunk: i64,
    /// Lift-Splat-Shoot: up block and depth head.
    pub lift_splat: i64,
    /// PointPillars.
    pub pointpillars: i64,
    /// Both decoders (or the common one).
    pub decoders: i64,
}

impl ParameterCounts {
    /// All components.
    pub fn total(&self) -> i64 {
        self.trunk + self.lift_splat + self.pointpillars + self.decoders
    }
}

/// Held while a network is built: initialisation draws from libtorch's one process-wide
/// generator, so a seeded build must not interleave with another thread's build (parallel tests
/// gave two jobs of the same seed different initial weights).
static BUILD: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn build_lock() -> std::sync::MutexGuard<'static, ()> {
    // A panic in another build leaves nothing half-done that this one reads.
    BUILD
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl RoadRunnerNet {
    /// Builds the network on `device`; the trunk loads `trunk_weights` (project format) or is
    /// random when `None` (tests, parameter counts). The trunk is frozen unless the config's
    /// ablation says otherwise.
    pub fn new(
        cfg: &ModelConfig,
        trunk_weights: Option<&Path>,
        device: Device,
    ) -> Result<Self, ModelError> {
        let _build = build_lock();
        Self::build(cfg, trunk_weights, device)
    }

    /// [`RoadRunnerNet::new`] with libtorch's generator seeded with `seed` first: the same seed
    /// gives the same initial weights whatever other threads of the process build meanwhile.
    pub fn new_seeded(
        cfg: &ModelConfig,
        trunk_weights: Option<&Path>,
        device: Device,
        seed: i64,
    ) -> Result<Self, ModelError> {
        let _build = build_lock();
        tch::manual_seed(seed);
        Self::build(cfg, trunk_weights, device)
    }

    fn build(
        cfg: &ModelConfig,
        trunk_weights: Option<&Path>,
        device: Device,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        let variant = cfg.trunk_variant()?;
        let mut trunk = match trunk_weights {
            Some(p) => ImageTrunk::load(p, Some(variant), false, device)?,
            None => ImageTrunk::new(variant, false, device),
        };
        trunk.set_frozen(cfg.ablation.frozen_trunk);
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let fr = cfg.frustum();
        let camera = cfg.ablation.camera.then(|| {
            CameraEncoder::new(
                &(&root / "camera"),
                cfg.lss_up_channels,
                fr.depth_bins(),
                cfg.image_channels,
            )
        });
        let lidar = cfg
            .ablation
            .lidar
            .then(|| PointPillars::new(&(&root / "lidar"), &cfg.pillars, cfg.grid()));
        let cin = cfg.fused_channels();
        let decoders = if cfg.ablation.common_decoder {
            let mut d = ResidualDecoder::new(&(&root / "decoder"), cin, &cfg.decoder, 2);
            d.zero_output(0);
            d.set_output_bias(1, TRAVERSABILITY_BIAS);
            Decoders::Common(Box::new(d))
        } else {
            let mut elevation =
                ResidualDecoder::new(&(&root / "elevation_decoder"), cin, &cfg.decoder, 1);
            elevation.zero_output(0);
            Decoders::Separate {
                elevation: Box::new(elevation),
                traversability: Box::new({
                    let mut d = ResidualDecoder::new(
                        &(&root / "traversability_decoder"),
                        cin,
                        &cfg.decoder,
                        1,
                    );
                    d.set_output_bias(0, TRAVERSABILITY_BIAS);
                    d
                }),
            }
        };
        let frustum = fr.frustum().map_err(LiftError::from)?;
        Ok(RoadRunnerNet {
            cfg: cfg.clone(),
            vs,
            trunk,
            camera,
            lidar,
            decoders,
            frustum,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The device.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// The trainable variables (everything but a frozen trunk).
    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// The image trunk.
    pub fn trunk(&self) -> &ImageTrunk {
        &self.trunk
    }

    /// Learnable parameters per component.
    pub fn parameter_counts(&self) -> ParameterCounts {
        let mut by: BTreeMap<&str, i64> = BTreeMap::new();
        for (name, t) in self.vs.variables() {
            if name.ends_with(".running_mean") || name.ends_with(".running_var") {
                continue;
            }
            let head = name.split('.').next().unwrap_or("");
            let key = match head {
                "camera" => "camera",
                "lidar" => "lidar",
                _ => "decoders",
            };
            *by.entry(key).or_default() += t.numel() as i64;
        }
        ParameterCounts {
            trunk: self.trunk.parameter_count(),
            lift_splat: by.get("camera").copied().unwrap_or(0),
            pointpillars: by.get("lidar").copied().unwrap_or(0),
            decoders: by.get("decoders").copied().unwrap_or(0),
        }
    }

    /// Every variable to save, trunk variables prefixed `trunk.`, sorted by name.
    pub fn named_variables(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        v.extend(
            self.trunk
                .var_store()
                .variables()
                .into_iter()
                .map(|(k, t)| (format!("trunk.{k}"), t)),
        );
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Copies `tensors` into the network's variables: every variable must be present with its
    /// exact shape and no unknown tensor may be left over.
    pub fn load_variables(
        &mut self,
        tensors: Vec<(String, Tensor)>,
        source: &str,
    ) -> Result<(), ModelError> {
        let err = |problem: String| ModelError::Weights {
            path: source.to_string(),
            problem,
        };
        let mut given: BTreeMap<String, Tensor> = tensors.into_iter().collect();
        let mut targets = self.vs.variables();
        targets.extend(
            self.trunk
                .var_store()
                .variables()
                .into_iter()
                .map(|(k, t)| (format!("trunk.{k}"), t)),
        );
        for (name, mut var) in targets {
            let src = given
                .remove(&name)
                .ok_or_else(|| err(format!("tensor {name} is missing")))?;
            if src.size() != var.size() {
                return Err(err(format!(
                    "tensor {name} has shape {:?}, the network needs {:?}",
                    src.size(),
                    var.size()
                )));
            }
            if src.kind() != Kind::Float {
                return Err(err(format!(
                    "tensor {name} is {:?}, not float32",
                    src.kind()
                )));
            }
            tch::no_grad(|| var.f_copy_(&src.f_to_device(var.device())?))?;
        }
        if let Some(name) = given.keys().next() {
            return Err(err(format!(
                "unknown tensor {name} (and {} more): the file is for another configuration",
                given.len() - 1
            )));
        }
        Ok(())
    }

    /// The trunk's endpoints for normalised images (B·cameras) x 3 x H x W.
    pub fn trunk_features(&self, images: &Tensor) -> Result<TrunkFeatures, ModelError> {
        Ok(self.trunk.forward(images)?)
    }

    /// Turns frames into a batch, checking each against the model: known cameras only, images
    /// of the model's size, a prior of the grid's size. A camera without an image is flagged and
    /// contributes nothing; its image slot is zero.
    pub fn prepare(&self, frames: &[Frame]) -> Result<(NetInput, Vec<FrameFlags>), ModelError> {
        self.prepare_cached(frames, &mut PlanCache::default())
    }

    /// [`Self::prepare`], reusing the splat plan of `cache` when a frame's calibration is
    /// bit-for-bit the one the plan was built for (a vehicle whose base frame is its body frame
    /// sees one calibration for the whole drive: BEVFusion's precomputation).
    pub fn prepare_cached(
        &self,
        frames: &[Frame],
        cache: &mut PlanCache,
    ) -> Result<(NetInput, Vec<FrameFlags>), ModelError> {
        let cfg = &self.cfg;
        let device = self.device();
        if frames.is_empty() {
            return Err(ModelError::Input("no frames".into()));
        }
        let (h, w) = (cfg.image_height, cfg.image_width);
        let cells = (cfg.grid_rows * cfg.grid_cols) as usize;
        let mut images = Vec::new();
        let mut plans = Vec::new();
        let mut points = Vec::new();
        let mut priors = Vec::new();
        let mut flags = Vec::new();
        for f in frames {
            let bad = |problem: String| ModelError::Frame {
                stamp_ns: f.stamp_ns,
                problem,
            };
            for c in &f.cameras {
                if !cfg.cameras.contains(&c.name) {
                    return Err(bad(format!(
                        "camera {:?} is not one of the model's cameras {:?}; check the sensor layout",
                        c.name, cfg.cameras
                    )));
                }
            }
            let mut geoms = Vec::with_capacity(cfg.cameras.len());
            let mut flag = FrameFlags::default();
            for name in &cfg.cameras {
                let cams: Vec<_> = f.cameras.iter().filter(|c| &c.name == name).collect();
                if cams.len() > 1 {
                    return Err(bad(format!("camera {name} appears {} times", cams.len())));
                }
                let image = cams.first().and_then(|c| c.image.as_ref().map(|i| (c, i)));
                match image {
                    Some((c, img)) => {
                        if img.width as i64 != w || img.height as i64 != h {
                            return Err(bad(format!(
                                "camera {name}: image is {} x {}, the model takes {w} x {h}; resize it (and scale its intrinsics) or use a model of that size",
                                img.width, img.height
                            )));
                        }
                        if !c.intrinsics.iter().flatten().all(|v| v.is_finite())
                            || !c.camera_to_base.iter().flatten().all(|v| v.is_finite())
                        {
                            return Err(bad(format!("camera {name}: calibration is not finite")));
                        }
                        // The LiDAR-only ablation never reads the images.
                        if cfg.ablation.camera {
                            images.push(image_tensor(img)?);
                        }
                        let m = &c.camera_to_base;
                        geoms.push(Some(CameraGeometry {
                            intrinsics: c.intrinsics,
                            rotation: [
                                [m[0][0], m[0][1], m[0][2]],
                                [m[1][0], m[1][1], m[1][2]],
                                [m[2][0], m[2][1], m[2][2]],
                            ],
                            translation: [m[0][3], m[1][3], m[2][3]],
                        }));
                    }
                    None => {
                        flag.missing_cameras.push(name.clone());
                        if cfg.ablation.camera {
                            images.push(Tensor::f_zeros([3, h, w], (Kind::Float, Device::Cpu))?);
                        }
                        geoms.push(None);
                    }
                }
            }
            if flag.missing_cameras.len() == cfg.cameras.len() && !cfg.ablation.lidar {
                return Err(bad(
                    "no camera image and the model has no LiDAR branch; nothing to predict from"
                        .into(),
                ));
            }
            let plan = if cfg.ablation.camera {
                let key = PlanCache::key(&geoms);
                match cache.get(&key) {
                    Some(plan) => plan,
                    None => {
                        let plan = frame_plan(&self.frustum, &geoms, &cfg.grid())?
                            .to_device(device)
                            .map_err(LiftError::from)?;
                        cache.put(key, plan.shallow_clone());
                        cache.built += 1;
                        plan
                    }
                }
            } else {
                BevPoolPlan::from_ranks(
                    &Tensor::f_zeros([0], (Kind::Int64, Device::Cpu))?,
                    cfg.grid_rows,
                    cfg.grid_cols,
                )
                .map_err(LiftError::from)?
            };
            plans.push(plan);
            let flat: Vec<f32> = f.points.iter().flatten().copied().collect();
            points.push(
                Tensor::f_from_slice(&flat)?
                    .f_view([f.points.len() as i64, 4])?
                    .f_to_device(device)?,
            );
            let prior = match &f.prior_elevation {
                Some(p) if p.len() == cells => {
                    Tensor::f_from_slice(&dense_prior(p, cfg.grid_rows, cfg.grid_cols))?
                }
                Some(p) => {
                    return Err(bad(format!(
                        "prior elevation has {} cells, the model's grid {} x {} has {cells}",
                        p.len(),
                        cfg.grid_rows,
                        cfg.grid_cols
                    )));
                }
                None => Tensor::f_zeros([cells as i64], (Kind::Float, Device::Cpu))?,
            };
            priors.push(prior.f_view([1, cfg.grid_rows, cfg.grid_cols])?);
            flags.push(flag);
        }
        let batch = frames.len() as i64;
        let images = if cfg.ablation.camera {
            Some(ImageInput::Images(
                Tensor::f_stack(&images, 0)?.f_to_device(device)?,
            ))
        } else {
            None
        };
        let prior = Tensor::f_stack(&priors, 0)?.f_to_device(device)?;
        Ok((
            NetInput {
                batch,
                images,
                plans,
                points,
                prior,
            },
            flags,
        ))
    }

    /// The forward pass without the median filter (training and [`Self::predict`] use it);
    /// stage times are measured, with a CUDA synchronisation per stage when on a GPU.
    pub fn forward_t(
        &self,
        input: &NetInput,
        train: bool,
    ) -> Result<(NetOutput, StageTimes), ModelError> {
        let cfg = &self.cfg;
        let b = input.batch;
        let (rows, cols) = (cfg.grid_rows, cfg.grid_cols);
        let mut times = StageTimes::default();
        let sync = |device: Device| {
            if let Device::Cuda(i) = device {
                tch::Cuda::synchronize(i as i64);
            }
        };
        let device = self.device();
        let prior_size = input.prior.size();
        if prior_size != [b, 1, rows, cols] {
            return Err(ModelError::Input(format!(
                "prior is {prior_size:?}, expected [{b}, 1, {rows}, {cols}]"
            )));
        }
        if input.plans.len() as i64 != b || input.points.len() as i64 != b {
            return Err(ModelError::Input(format!(
                "{} plans and {} point clouds for a batch of {b}",
                input.plans.len(),
                input.points.len()
            )));
        }
        let mut parts: Vec<Tensor> = Vec::with_capacity(3);
        if let Some(camera) = &self.camera {
            let t0 = Instant::now();
            let computed;
            let feats = match &input.images {
                Some(ImageInput::Images(img)) => {
                    computed = self.trunk.forward(img)?;
                    &computed
                }
                Some(ImageInput::Features(f)) => f,
                None => {
                    return Err(ModelError::Input(
                        "the camera branch needs images or trunk features".into(),
                    ));
                }
            };
            sync(device);
            times.trunk_ms = ms(t0);
            let t0 = Instant::now();
            let lifted = camera.lift(&feats.reduction_4, &feats.reduction_5, b, train)?;
            sync(device);
            times.lift_ms = ms(t0);
            let t0 = Instant::now();
            let mut pooled = Vec::with_capacity(b as usize);
            for (i, plan) in input.plans.iter().enumerate() {
                let f = lifted.features.f_narrow(0, i as i64, 1)?;
                pooled.push(plan.pool(&f).map_err(LiftError::from)?);
            }
            parts.push(Tensor::f_cat(&pooled, 0)?);
            sync(device);
            times.splat_ms = ms(t0);
        }
        if let Some(lidar) = &self.lidar {
            let t0 = Instant::now();
            parts.push(lidar.forward_t(&input.points, train)?);
            sync(device);
            times.lidar_ms = ms(t0);
        }
        parts.push(input.prior.shallow_clone());
        let t0 = Instant::now();
        let fused = Tensor::f_cat(&parts, 1)?;
        let skip = if cfg.decoder.prior_skip {
            Some(prior_skip_features(&input.prior, cfg.elevation_scale)?)
        } else {
            None
        };
        let skip = skip.as_ref();
        let (residual, trav_logit) = match &self.decoders {
            Decoders::Separate {
                elevation,
                traversability,
            } => (
                elevation.forward_t(&fused, skip, train)?,
                traversability.forward_t(&fused, skip, train)?,
            ),
            Decoders::Common(d) => {
                let y = d.forward_t(&fused, skip, train)?;
                (y.f_narrow(1, 0, 1)?, y.f_narrow(1, 1, 1)?)
            }
        };
        // The elevation head predicts a residual to the motion-compensated prior (Section
        // III-D). The prior enters normalised (clip(scale · e, −1, 1)); the residual is in
        // metres, so a unit output is a metre rather than 20.
        let elevation = &input.prior / cfg.elevation_scale + residual;
        let traversability = trav_logit.f_sigmoid()?;
        sync(device);
        times.decoders_ms = ms(t0);
        Ok((
            NetOutput {
                elevation,
                traversability,
            },
            times,
        ))
    }

    /// Inference: forward in eval mode without autograd, then the median filter (Section
    /// III-D) on the outputs the config names.
    pub fn predict(&self, input: &NetInput) -> Result<(NetOutput, StageTimes), ModelError> {
        tch::no_grad(|| {
            let (out, mut times) = self.forward_t(input, false)?;
            let t0 = Instant::now();
            let out = self.smooth(out)?;
            if let Device::Cuda(i) = self.device() {
                tch::Cuda::synchronize(i as i64);
            }
            times.median_ms = ms(t0);
            Ok((out, times))
        })
    }

    /// Applies the configured median filter.
    pub fn smooth(&self, out: NetOutput) -> Result<NetOutput, ModelError> {
        let k = self.cfg.median_window;
        let (e, t) = match self.cfg.median {
            MedianTarget::None => (false, false),
            MedianTarget::Elevation => (true, false),
            MedianTarget::Traversability => (false, true),
            MedianTarget::Both => (true, true),
        };
        Ok(NetOutput {
            elevation: if e {
                median_filter(&out.elevation, k)?
            } else {
                out.elevation
            },
            traversability: if t {
                median_filter(&out.traversability, k)?
            } else {
                out.traversability
            },
        })
    }
}

fn ms(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

/// The network's prior input from a normalised prior elevation with unknown (non-finite)
/// cells: the paper supplies the nearest-neighbour interpolated elevation (Section III-D,
/// "Multi-Modal Fusion"), so each unknown cell takes its nearest known cell's value, clipped to
/// [−1, 1]. A prior with no known cell is all 0, the normalised "no information" value.
pub fn dense_prior(prior: &[f32], rows: i64, cols: i64) -> Vec<f32> {
    let mut dense: Vec<f32> = prior
        .iter()
        .map(|v| {
            if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                f32::NAN
            }
        })
        .collect();
    // A dense prior (the edge's own previous prediction) needs no distance transform.
    if !dense.iter().any(|v| v.is_nan()) {
        return dense;
    }
    gridmap::filter::inpaint_nearest(&mut dense, rows as usize, cols as usize, None);
    for v in &mut dense {
        if v.is_nan() {
            *v = 0.0;
        }
    }
    dense
}
