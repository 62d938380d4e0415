//! Streaming hindsight label generation (paper Section III-C, Algorithm 1).
//!
//! Maps are pushed in time order as X-Racer makes them; sample requests (time and gravity-aligned
//! base pose) are registered in time order; a sample's label is made as soon as the first map
//! after its window arrives. Maps are pre-fused once into 1 s blocks and 10 s superblocks on the
//! drive's common lattice, so a label costs a few block folds over the sample's footprint plus one
//! rotation into the robot-centric frame, never a resampling of hundreds of maps. See the crate's
//! README for the design and its memory bound.

use std::collections::{BTreeMap, VecDeque};

use gridmap::pose::wrap_angle;
use gridmap::{GridError, GridGeometry, GridMap, Interpolation, LayerKind, MapFrame, PlanarPose};
use serde::Serialize;

use crate::cut;
use crate::lattice::{CellRect, Lattice};
use crate::patch::{
    FusedPatch, FusionRules, MapView, Piece, TRANSIENT_FREE_AFTER, TRANSIENT_FREE_BEFORE,
    TransientRules,
};

/// Name of the elevation layer, in X-Racer's maps and in the labels (a height layer).
pub const ELEVATION: &str = "elevation";
/// Name of the reliability layer, in [0, 1].
pub const RELIABILITY: &str = "reliability";
/// Name of the traversability (risk) layer: 0 safe .. 1 untraversable.
pub const TRAVERSABILITY: &str = "traversability";

const NS_PER_S: f64 = 1e9;

/// Errors of the hindsight fusion: bad configuration and rejected inputs.
#[derive(Debug, thiserror::Error)]
pub enum HindsightError {
    /// A configuration value is out of range.
    #[error("invalid hindsight configuration: {0}")]
    Config(String),
    /// A map lacks one of the layers Algorithm 1 fuses.
    #[error("map has no `{layer}` layer (layers: {available}); map rejected")]
    MissingLayer {
        /// The missing layer.
        layer: &'static str,
        /// The map's layers, comma-separated.
        available: String,
    },
    /// A map is robot-centric; X-Racer's maps are yaw-fixed.
    #[error("map is not yaw-fixed; hindsight fuses X-Racer's yaw-fixed maps only; map rejected")]
    NotYawFixed,
    /// A map's cell size differs from the drive's lattice.
    #[error(
        "map resolution {got_m} m differs from the drive's lattice ({expected_m} m); map rejected"
    )]
    ResolutionMismatch {
        /// The lattice's resolution.
        expected_m: f64,
        /// The map's resolution.
        got_m: f64,
    },
    /// A map's cells are not aligned with the drive's lattice.
    #[error(
        "map is off the drive's lattice by ({:.4}, {:.4}) cells; fusing it would need interpolation; map rejected",
        offset_cells.0,
        offset_cells.1
    )]
    OffLattice {
        /// Fractional cell offset of the map's corner from the lattice.
        offset_cells: (f64, f64),
    },
    /// A pose with a non-finite component.
    #[error("{what} pose {pose:?} has a non-finite component")]
    InvalidPose {
        /// Whose pose.
        what: &'static str,
        /// The pose.
        pose: PlanarPose,
    },
    /// A map that is not strictly after the previous one.
    #[error(
        "map at {stamp_ns} ns is not after the previous map at {last_ns} ns (time jump backwards or duplicate); map rejected"
    )]
    MapOutOfOrder {
        /// The map's stamp.
        stamp_ns: u64,
        /// The previous map's stamp.
        last_ns: u64,
    },
    /// A vehicle pose outside its own map: the map and the pose disagree about the frame.
    #[error("vehicle at ({x:.2}, {y:.2}) lies outside its own map; map rejected")]
    VehicleOutsideMap {
        /// Vehicle x, odometry frame.
        x: f64,
        /// Vehicle y, odometry frame.
        y: f64,
    },
    /// A sample request earlier than the previous one.
    #[error("sample request at {stamp_ns} ns is before the previous request at {last_ns} ns")]
    RequestOutOfOrder {
        /// The request's stamp.
        stamp_ns: u64,
        /// The previous request's stamp.
        last_ns: u64,
    },
    /// A sample requested after maps beyond its window were already fused.
    #[error(
        "sample at {stamp_ns} ns requested too late: its window ends at {window_end_ns} ns but maps up to {latest_map_ns} ns were already fused; request samples before pushing maps past their window"
    )]
    RequestTooLate {
        /// The request's stamp.
        stamp_ns: u64,
        /// End of its window.
        window_end_ns: u64,
        /// The newest fused map.
        latest_map_ns: u64,
    },
    /// An input after [`HindsightFusion::finish`].
    #[error("the fusion was finished; start a new one for another drive")]
    Finished,
    /// A grid geometry or layer error.
    #[error(transparent)]
    Grid(#[from] GridError),
}

impl HindsightError {
    /// A short stable name of the error kind, for counters.
    pub fn kind(&self) -> &'static str {
        match self {
            HindsightError::Config(_) => "config",
            HindsightError::MissingLayer { .. } => "missing_layer",
            HindsightError::NotYawFixed => "not_yaw_fixed",
            HindsightError::ResolutionMismatch { .. } => "resolution_mismatch",
            HindsightError::OffLattice { .. } => "off_lattice",
            HindsightError::InvalidPose { .. } => "invalid_pose",
            HindsightError::MapOutOfOrder { .. } => "map_out_of_order",
            HindsightError::VehicleOutsideMap { .. } => "vehicle_outside_map",
            HindsightError::RequestOutOfOrder { .. } => "request_out_of_order",
            HindsightError::RequestTooLate { .. } => "request_too_late",
            HindsightError::Finished => "finished",
            HindsightError::Grid(_) => "grid",
        }
    }
}

/// Settings of the label generation; [`HindsightConfig::paper`] is the default.
#[derive(Debug, Clone, PartialEq)]
pub struct HindsightConfig {
    /// Span of the window before the sample, ns (paper: a 60 s window; centred here).
    pub past_ns: u64,
    /// Span of the window after the sample, ns.
    pub future_ns: u64,
    /// A traversability measurement counts where its reliability is at least this (the paper's
    /// "confidence threshold", value not given there).
    pub confidence_threshold: f32,
    /// An elevation counts where its reliability is at least this; `None` (the paper): every
    /// known elevation counts.
    pub elevation_min_reliability: Option<f32>,
    /// Rows of the robot-centric label map.
    pub output_rows: usize,
    /// Columns of the robot-centric label map.
    pub output_cols: usize,
    /// Cell size of the robot-centric label map, metres.
    pub output_resolution_m: f64,
    /// How the fused yaw-fixed grid is cut into the rotated label map.
    pub interpolation: Interpolation,
    /// Length of a pre-fused block, ns; the window's start is snapped to the nearest block
    /// boundary (its end is exact).
    pub block_ns: u64,
    /// Blocks per superblock (1: no superblocks).
    pub superblock_blocks: u64,
    /// A silence in the map stream longer than this is a gap; samples whose window holds a
    /// longer silence are skipped.
    pub max_gap_ns: u64,
    /// Fastest plausible vehicle speed, m/s; a faster apparent move between maps is a pose jump.
    pub max_speed_mps: f64,
    /// Fastest plausible yaw rate, rad/s.
    pub max_yaw_rate_rps: f64,
    /// Position slack of the pose-jump test, metres.
    pub pose_jump_slack_m: f64,
    /// Heading slack of the pose-jump test, radians.
    pub pose_jump_slack_rad: f64,
    /// Largest distance between a sample's pose and the maps' vehicle pose at its time before the
    /// sample is skipped (`None`: not checked).
    pub max_sample_pose_offset_m: Option<f64>,
    /// Largest heading difference for the same check, radians.
    pub max_sample_yaw_offset_rad: f64,
    /// Whether windows cut by the start or end of the drive still give (flagged) labels.
    pub allow_truncated_windows: bool,
    /// The transient-obstacle filter (off by default, as the paper): a cell whose label would be
    /// an obstacle but that was seen free both before and after its first obstacle measurement
    /// in the window is labelled with its latest free measurement instead. Moving obstacles
    /// (the paper's Section IV-E failure case: a following vehicle) otherwise leave ghosts.
    pub transient_filter: bool,
    /// A reliable traversability below this is "free" for the filter.
    pub transient_free_max: f32,
    /// A reliable traversability at least this is an "obstacle" for the filter, and a label at
    /// least this is what it may replace (default: gridmap's fatal risk value, 0.7).
    pub transient_obstacle_min: f32,
}

impl Default for HindsightConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl HindsightConfig {
    /// The paper's setting: 60 s window, 100 m x 100 m labels at 0.2 m.
    pub fn paper() -> Self {
        Self {
            past_ns: 30_000_000_000,
            future_ns: 30_000_000_000,
            confidence_threshold: 0.5,
            elevation_min_reliability: None,
            output_rows: 500,
            output_cols: 500,
            output_resolution_m: 0.2,
            interpolation: Interpolation::Nearest,
            block_ns: 1_000_000_000,
            superblock_blocks: 10,
            max_gap_ns: 1_000_000_000,
            max_speed_mps: 40.0,
            max_yaw_rate_rps: 3.0,
            pose_jump_slack_m: 0.5,
            pose_jump_slack_rad: 0.2,
            max_sample_pose_offset_m: Some(1.0),
            max_sample_yaw_offset_rad: 0.2,
            allow_truncated_windows: true,
            transient_filter: false,
            transient_free_max: 0.3,
            transient_obstacle_min: gridmap::risk::RiskConfig::default().fatal_risk as f32,
        }
    }

    /// The paper's window with labels matching X-Racer's cpu preset (128 x 128 at 0.4 m).
    pub fn cpu() -> Self {
        Self {
            output_rows: 128,
            output_cols: 128,
            output_resolution_m: 0.4,
            ..Self::paper()
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), HindsightError> {
        let bad = |m: String| Err(HindsightError::Config(m));
        if self.block_ns == 0 {
            return bad("block_ns must be positive".into());
        }
        if self.superblock_blocks == 0 {
            return bad("superblock_blocks must be at least 1".into());
        }
        if self.max_gap_ns == 0 {
            return bad("max_gap_ns must be positive".into());
        }
        if !self.confidence_threshold.is_finite() {
            return bad(format!(
                "confidence_threshold {} must be finite",
                self.confidence_threshold
            ));
        }
        if self
            .elevation_min_reliability
            .is_some_and(|g| !g.is_finite())
        {
            return bad("elevation_min_reliability must be finite".into());
        }
        // Checked even with the filter off, so that turning it on cannot meet a bad value.
        let (free, obstacle) = (self.transient_free_max, self.transient_obstacle_min);
        if !(free.is_finite() && obstacle.is_finite() && 0.0 < free && free <= obstacle) {
            return bad(format!(
                "transient_free_max {free} and transient_obstacle_min {obstacle} must be finite with 0 < free_max <= obstacle_min (a measurement cannot be free and an obstacle)"
            ));
        }
        for (name, v) in [
            ("max_speed_mps", self.max_speed_mps),
            ("max_yaw_rate_rps", self.max_yaw_rate_rps),
            ("pose_jump_slack_m", self.pose_jump_slack_m),
            ("pose_jump_slack_rad", self.pose_jump_slack_rad),
            ("max_sample_yaw_offset_rad", self.max_sample_yaw_offset_rad),
            (
                "max_sample_pose_offset_m",
                self.max_sample_pose_offset_m.unwrap_or(1.0),
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} = {v} must be finite and positive"));
            }
        }
        self.output_geometry(PlanarPose::default())?;
        Ok(())
    }

    /// The window `[start, end]` (ns, inclusive) of a sample at `stamp_ns`: the end is exact,
    /// the start is `stamp − past` snapped to the nearest block boundary (at most half a block
    /// off), because keeping every single map of the past at full resolution to cut the window
    /// exactly there would cost about a gigabyte at the paper's grid.
    pub fn window(&self, stamp_ns: u64) -> (u64, u64) {
        let raw = stamp_ns.saturating_sub(self.past_ns);
        let start = raw.saturating_add(self.block_ns / 2) / self.block_ns * self.block_ns;
        (start.min(stamp_ns), stamp_ns.saturating_add(self.future_ns))
    }

    fn rules(&self) -> FusionRules {
        FusionRules {
            traversability_min_reliability: self.confidence_threshold,
            elevation_min_reliability: self.elevation_min_reliability,
            transient: self.transient_filter.then_some(TransientRules {
                free_max: self.transient_free_max,
                obstacle_min: self.transient_obstacle_min,
            }),
        }
    }

    /// The robot-centric label grid at a sample pose.
    pub fn output_geometry(&self, pose: PlanarPose) -> Result<GridGeometry, HindsightError> {
        Ok(GridGeometry::new(
            self.output_rows,
            self.output_cols,
            self.output_resolution_m,
            pose,
            MapFrame::RobotCentric,
        )?)
    }

    /// The yaw-fixed lattice square the labels are fused on before being cut: the label map's
    /// half-diagonal (its extent rotated by any yaw, i.e. sqrt(2) times a square map's half
    /// side) plus two cells, so that no rotation leaves an unlabelled corner and bilinear cutting
    /// still has its neighbours. This fixes the limitation of paper Section IV-E (ground truth on
    /// a fixed heading).
    pub fn footprint(&self, lattice: &Lattice, pose: PlanarPose) -> CellRect {
        let res = lattice.resolution();
        let half_diag = 0.5
            * (self.output_rows as f64 * self.output_resolution_m)
                .hypot(self.output_cols as f64 * self.output_resolution_m);
        let h = (half_diag / res).ceil() as i64 + 2;
        let (ci, cj) = lattice.cell_of(pose.x, pose.y);
        CellRect {
            col0: ci - h,
            row0: cj - h,
            cols: (2 * h + 1) as usize,
            rows: (2 * h + 1) as usize,
        }
    }
}

/// A sample to label: its time and the gravity-aligned base pose (odometry frame) at that time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleRequest {
    /// Sample time, ns since the Unix epoch.
    pub stamp_ns: u64,
    /// Gravity-aligned base frame at the sample time (position, height and yaw).
    pub pose: PlanarPose,
}

/// A hindsight label: the fused maps cut into the sample's robot-centric frame.
#[derive(Debug, Clone)]
pub struct HindsightLabel {
    /// Sample time.
    pub stamp_ns: u64,
    /// The sample's reference frame.
    pub pose: PlanarPose,
    /// Robot-centric layers `elevation` (height relative to the sample frame's origin; NaN = no
    /// label), `reliability` (0 = none) and `traversability` (0 where no reliable measurement).
    pub map: GridMap,
    /// Window start (block-snapped), ns.
    pub window_start_ns: u64,
    /// Window end, ns.
    pub window_end_ns: u64,
    /// Stamp of the earliest fused map.
    pub first_map_ns: u64,
    /// Stamp of the latest fused map.
    pub last_map_ns: u64,
    /// Number of maps fused.
    pub maps_fused: usize,
    /// The window reaches before the drive's first map.
    pub truncated_past: bool,
    /// The window reaches after the drive's last map.
    pub truncated_future: bool,
    /// Footprint cells the transient-obstacle filter relabelled (0 with the filter off).
    pub transient_cells: usize,
}

/// Why a sample got no label.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum SkipReason {
    /// No map lies in the window.
    NoMaps,
    /// The map stream was silent inside the window for longer than `max_gap_ns`.
    StreamGap {
        /// Last map before the silence.
        from_ns: u64,
        /// First map after it.
        to_ns: u64,
    },
    /// The vehicle pose jumped between two maps (odometry reset or corrupt pose) and the window
    /// spans the jump.
    PoseJump {
        /// Map before the jump.
        from_ns: u64,
        /// Map after the jump.
        to_ns: u64,
        /// Position jump, metres.
        jump_m: f64,
        /// Heading jump, radians.
        yaw_jump_rad: f64,
    },
    /// The window is cut by the drive's start or end and truncated windows are not allowed.
    TruncatedWindow {
        /// Cut at the start.
        past: bool,
        /// Cut at the end.
        future: bool,
    },
    /// The requested pose is far from the maps' vehicle pose at that time.
    SamplePoseMismatch {
        /// Position difference, metres.
        offset_m: f64,
        /// Heading difference, radians.
        yaw_offset_rad: f64,
    },
}

impl SkipReason {
    /// A short stable name, for counters.
    pub fn kind(&self) -> &'static str {
        match self {
            SkipReason::NoMaps => "no_maps",
            SkipReason::StreamGap { .. } => "stream_gap",
            SkipReason::PoseJump { .. } => "pose_jump",
            SkipReason::TruncatedWindow { .. } => "truncated_window",
            SkipReason::SamplePoseMismatch { .. } => "sample_pose_mismatch",
        }
    }
}

/// The result for one requested sample.
#[derive(Debug, Clone)]
pub enum LabelOutcome {
    /// The label.
    Labelled(Box<HindsightLabel>),
    /// No label, and why.
    Skipped {
        /// The sample's time.
        stamp_ns: u64,
        /// Why it was skipped.
        reason: SkipReason,
    },
}

impl LabelOutcome {
    /// The sample's time.
    pub fn stamp_ns(&self) -> u64 {
        match self {
            LabelOutcome::Labelled(l) => l.stamp_ns,
            LabelOutcome::Skipped { stamp_ns, .. } => *stamp_ns,
        }
    }
}

/// Counters of a fusion run, for logs and reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FusionStats {
    /// Maps fused.
    pub maps_fused: u64,
    /// Maps rejected, by error kind.
    pub maps_rejected: BTreeMap<&'static str, u64>,
    /// Silences longer than `max_gap_ns` seen in the stream.
    pub stream_gaps: u64,
    /// Pose jumps seen in the stream.
    pub pose_jumps: u64,
    /// Labels made.
    pub labels: u64,
    /// Of those, labels with a truncated window.
    pub truncated_labels: u64,
    /// Samples skipped, by reason kind.
    pub samples_skipped: BTreeMap<&'static str, u64>,
    /// Footprint cells the transient-obstacle filter relabelled, summed over the labels.
    pub transient_cells: u64,
    /// Bytes held by pre-fused blocks now.
    pub live_bytes: usize,
    /// Most bytes ever held by pre-fused blocks.
    pub peak_live_bytes: usize,
    /// Blocks and superblocks held now.
    pub live_blocks: usize,
}

#[derive(Debug, Clone, Copy)]
enum BreakKind {
    Gap,
    PoseJump { jump_m: f64, yaw_jump_rad: f64 },
}

/// A discontinuity between two consecutive maps.
#[derive(Debug, Clone, Copy)]
struct StreamBreak {
    after_ns: u64,
    before_ns: u64,
    kind: BreakKind,
}

/// Streaming hindsight label generation for one drive (paper Algorithm 1).
#[derive(Debug)]
pub struct HindsightFusion {
    config: HindsightConfig,
    rules: FusionRules,
    lattice: Option<Lattice>,
    pending: VecDeque<SampleRequest>,
    last_request_ns: Option<u64>,
    first_map_ns: Option<u64>,
    last_map: Option<(u64, PlanarPose)>,
    open_block: Option<(u64, FusedPatch)>,
    blocks: BTreeMap<u64, FusedPatch>,
    open_superblock: Option<(u64, FusedPatch)>,
    superblocks: BTreeMap<u64, FusedPatch>,
    breaks: VecDeque<StreamBreak>,
    poses: VecDeque<(u64, PlanarPose)>,
    ready: VecDeque<LabelOutcome>,
    stats: FusionStats,
    scratch: FusedPatch,
    finished: bool,
}

impl HindsightFusion {
    /// A fusion for one drive.
    pub fn new(config: HindsightConfig) -> Result<Self, HindsightError> {
        config.validate()?;
        let scratch = FusedPatch::empty_with(FusedPatch::default().rect, config.transient_filter);
        Ok(Self {
            rules: config.rules(),
            config,
            lattice: None,
            pending: VecDeque::new(),
            last_request_ns: None,
            first_map_ns: None,
            last_map: None,
            open_block: None,
            blocks: BTreeMap::new(),
            open_superblock: None,
            superblocks: BTreeMap::new(),
            breaks: VecDeque::new(),
            poses: VecDeque::new(),
            ready: VecDeque::new(),
            stats: FusionStats::default(),
            scratch,
            finished: false,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &HindsightConfig {
        &self.config
    }

    /// Counters so far.
    pub fn stats(&self) -> &FusionStats {
        &self.stats
    }

    /// Registers a sample to label. Requests come in time order and before any map after the
    /// sample's window end is pushed.
    pub fn request(&mut self, sample: SampleRequest) -> Result<(), HindsightError> {
        if self.finished {
            return Err(HindsightError::Finished);
        }
        let p = sample.pose;
        if ![p.x, p.y, p.z, p.yaw].iter().all(|v| v.is_finite()) {
            return Err(HindsightError::InvalidPose {
                what: "sample",
                pose: p,
            });
        }
        if let Some(last) = self.last_request_ns
            && sample.stamp_ns < last
        {
            return Err(HindsightError::RequestOutOfOrder {
                stamp_ns: sample.stamp_ns,
                last_ns: last,
            });
        }
        let (_, end) = self.config.window(sample.stamp_ns);
        if let Some((latest, _)) = self.last_map
            && latest > end
        {
            return Err(HindsightError::RequestTooLate {
                stamp_ns: sample.stamp_ns,
                window_end_ns: end,
                latest_map_ns: latest,
            });
        }
        self.last_request_ns = Some(sample.stamp_ns);
        self.pending.push_back(sample);
        Ok(())
    }

    /// Fuses the next X-Racer map (yaw-fixed, with `elevation`, `reliability` and
    /// `traversability`) made at the vehicle pose `vehicle`. Labels of the samples whose window
    /// this map closes are made first; returns how many labels are ready. A rejected map leaves
    /// the state unchanged and is counted in [`FusionStats::maps_rejected`].
    pub fn push_map(
        &mut self,
        map: &GridMap,
        vehicle: PlanarPose,
    ) -> Result<usize, HindsightError> {
        let result = self.push_map_inner(map, vehicle);
        if let Err(e) = &result {
            *self.stats.maps_rejected.entry(e.kind()).or_default() += 1;
        }
        result
    }

    fn push_map_inner(
        &mut self,
        map: &GridMap,
        vehicle: PlanarPose,
    ) -> Result<usize, HindsightError> {
        if self.finished {
            return Err(HindsightError::Finished);
        }
        let stamp = map.timestamp_ns();
        if let Some((last, _)) = self.last_map
            && stamp <= last
        {
            return Err(HindsightError::MapOutOfOrder {
                stamp_ns: stamp,
                last_ns: last,
            });
        }
        let v = vehicle;
        if ![v.x, v.y, v.z, v.yaw].iter().all(|x| x.is_finite()) {
            return Err(HindsightError::InvalidPose {
                what: "vehicle",
                pose: v,
            });
        }
        let lattice = match self.lattice {
            Some(l) => l,
            None => Lattice::of(map.geometry())?,
        };
        let rect = lattice.place(map.geometry())?;
        let view = map_view(map, rect)?;
        let (vc, vr) = lattice.cell_of(v.x, v.y);
        let vehicle_cell = CellRect {
            col0: vc,
            row0: vr,
            cols: 1,
            rows: 1,
        };
        if !rect.contains(&vehicle_cell) {
            return Err(HindsightError::VehicleOutsideMap { x: v.x, y: v.y });
        }
        // Accepted from here on.
        self.lattice = Some(lattice);
        if let Some((last, last_pose)) = self.last_map {
            self.detect_break(last, last_pose, stamp, vehicle);
        }
        // The samples this map closes see exactly the maps before it.
        while let Some(front) = self.pending.front().copied() {
            if self.config.window(front.stamp_ns).1 >= stamp {
                break;
            }
            self.pending.pop_front();
            let mut scratch = std::mem::take(&mut self.scratch);
            let outcome = self.label(front, false, &mut scratch);
            self.scratch = scratch;
            self.record(outcome?);
        }
        let block = stamp / self.config.block_ns;
        if self.open_block.as_ref().is_some_and(|(b, _)| *b != block) {
            self.close_open_block();
        }
        let fb = self.config.superblock_blocks;
        if fb > 1
            && self
                .open_superblock
                .as_ref()
                .is_some_and(|(k, _)| *k != block / fb)
        {
            self.close_open_superblock();
        }
        let margin = growth_margin(&rect);
        let (_, patch) = self.open_block.get_or_insert_with(|| {
            let keep = self.rules.transient.is_some();
            (block, FusedPatch::empty_with(rect.expanded(margin), keep))
        });
        patch.ensure_covers(&rect, margin);
        patch.accumulate_map(view, self.rules);
        self.first_map_ns.get_or_insert(stamp);
        self.last_map = Some((stamp, vehicle));
        self.poses.push_back((stamp, vehicle));
        self.stats.maps_fused += 1;
        self.prune();
        Ok(self.ready.len())
    }

    /// Ends the drive: labels every pending sample with the maps there are (their windows are
    /// flagged as truncated at the end). Returns how many labels are ready.
    pub fn finish(&mut self) -> Result<usize, HindsightError> {
        if !self.finished {
            self.finished = true;
            while let Some(front) = self.pending.pop_front() {
                let mut scratch = std::mem::take(&mut self.scratch);
                let outcome = self.label(front, true, &mut scratch);
                self.scratch = scratch;
                self.record(outcome?);
            }
        }
        Ok(self.ready.len())
    }

    /// The next ready outcome, in request order.
    pub fn pop(&mut self) -> Option<LabelOutcome> {
        self.ready.pop_front()
    }

    /// The maps' vehicle pose at `stamp_ns`, interpolated between the two maps around it
    /// (`None` outside the retained history or across a gap).
    pub fn vehicle_pose_at(&self, stamp_ns: u64) -> Option<PlanarPose> {
        let i = self.poses.partition_point(|(s, _)| *s < stamp_ns);
        let (t1, p1) = *self.poses.get(i)?;
        if t1 == stamp_ns {
            return Some(p1);
        }
        let (t0, p0) = *self.poses.get(i.checked_sub(1)?)?;
        if t1 - t0 > self.config.max_gap_ns {
            return None;
        }
        let a = (stamp_ns - t0) as f64 / (t1 - t0) as f64;
        Some(PlanarPose::new(
            p0.x + a * (p1.x - p0.x),
            p0.y + a * (p1.y - p0.y),
            p0.z + a * (p1.z - p0.z),
            wrap_angle(p0.yaw + a * wrap_angle(p1.yaw - p0.yaw)),
        ))
    }

    fn detect_break(&mut self, last: u64, last_pose: PlanarPose, stamp: u64, pose: PlanarPose) {
        let c = &self.config;
        let dt_ns = stamp - last;
        let dt = dt_ns as f64 / NS_PER_S;
        if dt_ns > c.max_gap_ns {
            self.stats.stream_gaps += 1;
            tracing::warn!(
                from_ns = last,
                to_ns = stamp,
                "gap in the X-Racer map stream"
            );
            self.breaks.push_back(StreamBreak {
                after_ns: last,
                before_ns: stamp,
                kind: BreakKind::Gap,
            });
        }
        let jump_m = (pose.x - last_pose.x).hypot(pose.y - last_pose.y);
        let yaw_jump_rad = wrap_angle(pose.yaw - last_pose.yaw).abs();
        if jump_m > c.max_speed_mps * dt + c.pose_jump_slack_m
            || yaw_jump_rad > c.max_yaw_rate_rps * dt + c.pose_jump_slack_rad
        {
            self.stats.pose_jumps += 1;
            tracing::warn!(
                from_ns = last,
                to_ns = stamp,
                jump_m,
                yaw_jump_rad,
                "vehicle pose jump between X-Racer maps"
            );
            self.breaks.push_back(StreamBreak {
                after_ns: last,
                before_ns: stamp,
                kind: BreakKind::PoseJump {
                    jump_m,
                    yaw_jump_rad,
                },
            });
        }
    }

    fn record(&mut self, outcome: LabelOutcome) {
        match &outcome {
            LabelOutcome::Labelled(l) => {
                self.stats.labels += 1;
                self.stats.transient_cells += l.transient_cells as u64;
                if l.truncated_past || l.truncated_future {
                    self.stats.truncated_labels += 1;
                }
            }
            LabelOutcome::Skipped { stamp_ns, reason } => {
                tracing::debug!(stamp_ns, ?reason, "sample skipped");
                *self.stats.samples_skipped.entry(reason.kind()).or_default() += 1;
            }
        }
        self.ready.push_back(outcome);
    }

    /// The label of one sample from the blocks held now; `finishing`: no more maps will come.
    /// `scratch` is the footprint accumulator, reused so that labels do not churn the heap.
    fn label(
        &self,
        sample: SampleRequest,
        finishing: bool,
        scratch: &mut FusedPatch,
    ) -> Result<LabelOutcome, HindsightError> {
        let c = &self.config;
        let t = sample.stamp_ns;
        let (start, end) = c.window(t);
        let skip = |reason| {
            Ok(LabelOutcome::Skipped {
                stamp_ns: t,
                reason,
            })
        };
        for b in &self.breaks {
            match b.kind {
                BreakKind::Gap => {
                    let silent = b.before_ns.min(end).saturating_sub(b.after_ns.max(start));
                    if silent > c.max_gap_ns {
                        return skip(SkipReason::StreamGap {
                            from_ns: b.after_ns,
                            to_ns: b.before_ns,
                        });
                    }
                }
                BreakKind::PoseJump {
                    jump_m,
                    yaw_jump_rad,
                } => {
                    let spans = start <= b.after_ns && b.before_ns <= end;
                    if spans || (b.after_ns < t && t < b.before_ns) {
                        return skip(SkipReason::PoseJump {
                            from_ns: b.after_ns,
                            to_ns: b.before_ns,
                            jump_m,
                            yaw_jump_rad,
                        });
                    }
                }
            }
        }
        let (Some(lattice), Some(first), Some((last, _))) =
            (self.lattice, self.first_map_ns, self.last_map)
        else {
            return skip(SkipReason::NoMaps);
        };
        let truncated_past = first > start.saturating_add(c.max_gap_ns);
        let truncated_future = finishing && last.saturating_add(c.max_gap_ns) < end;
        if (truncated_past || truncated_future) && !c.allow_truncated_windows {
            return skip(SkipReason::TruncatedWindow {
                past: truncated_past,
                future: truncated_future,
            });
        }
        if let (Some(tol), Some(vp)) = (c.max_sample_pose_offset_m, self.vehicle_pose_at(t)) {
            let offset_m = (vp.x - sample.pose.x).hypot(vp.y - sample.pose.y);
            let yaw_offset_rad = wrap_angle(vp.yaw - sample.pose.yaw).abs();
            if offset_m > tol || yaw_offset_rad > c.max_sample_yaw_offset_rad {
                return skip(SkipReason::SamplePoseMismatch {
                    offset_m,
                    yaw_offset_rad,
                });
            }
        }
        let footprint = c.footprint(&lattice, sample.pose);
        let pieces = self.window_pieces(start, &footprint);
        if pieces.is_empty() {
            return skip(SkipReason::NoMaps);
        }
        let fused = fuse_and_cut(c, &lattice, footprint, &pieces, sample, scratch)?;
        Ok(LabelOutcome::Labelled(Box::new(HindsightLabel {
            window_start_ns: start,
            window_end_ns: end,
            truncated_past,
            truncated_future,
            ..fused
        })))
    }

    /// The pre-fused pieces covering every map from `start` on, in time order: the blocks up to
    /// the first superblock boundary, whole superblocks (the open one included), then the open
    /// block. Pieces that miss the footprint are left out.
    fn window_pieces(&self, start: u64, footprint: &CellRect) -> Vec<Piece<'_>> {
        let first_block = start / self.config.block_ns;
        let fb = self.config.superblock_blocks;
        let touches = |p: &FusedPatch| {
            p.data_rect
                .is_some_and(|d| d.intersect(footprint).is_some())
        };
        let mut pieces = Vec::new();
        let mut next = first_block;
        for (&b, patch) in self.blocks.range(first_block..) {
            if b < next {
                continue;
            }
            if fb > 1 && (b / fb) * fb >= first_block {
                let k = b / fb;
                let sb = self.superblocks.get(&k).or(self
                    .open_superblock
                    .as_ref()
                    .filter(|(ok, _)| *ok == k)
                    .map(|(_, p)| p));
                if let Some(sb) = sb {
                    if touches(sb) {
                        pieces.push(Piece::Patch(sb));
                    }
                    next = (k + 1) * fb;
                    continue;
                }
            }
            if touches(patch) {
                pieces.push(Piece::Patch(patch));
            }
            next = b + 1;
        }
        if let Some((b, patch)) = &self.open_block
            && *b >= first_block
            && touches(patch)
        {
            pieces.push(Piece::Patch(patch));
        }
        pieces
    }

    fn close_open_block(&mut self) {
        let Some((b, mut patch)) = self.open_block.take() else {
            return;
        };
        patch.crop_to_data();
        let fb = self.config.superblock_blocks;
        if fb > 1 {
            let k = b / fb;
            if self
                .open_superblock
                .as_ref()
                .is_some_and(|(ok, _)| *ok != k)
            {
                self.close_open_superblock();
            }
            let margin = growth_margin(&patch.rect);
            let keep = patch.keeps_transient;
            let (_, sb) = self.open_superblock.get_or_insert_with(|| {
                (k, FusedPatch::empty_with(patch.rect.expanded(margin), keep))
            });
            sb.ensure_covers(&patch.rect, margin);
            sb.accumulate(&[Piece::Patch(&patch)]);
        }
        self.blocks.insert(b, patch);
    }

    fn close_open_superblock(&mut self) {
        if let Some((k, mut patch)) = self.open_superblock.take() {
            patch.crop_to_data();
            self.superblocks.insert(k, patch);
        }
    }

    /// Drops what no current or future sample's window can need: everything before the window
    /// start of the earliest sample still possible (pending, or requestable: not before the last
    /// request nor `future` before the newest map).
    fn prune(&mut self) {
        let c = &self.config;
        let earliest = match self.pending.front() {
            Some(s) => s.stamp_ns,
            None => {
                let latest = self.last_map.map_or(0, |(s, _)| s);
                latest
                    .saturating_sub(c.future_ns)
                    .max(self.last_request_ns.unwrap_or(0))
            }
        };
        let (start, _) = c.window(earliest);
        let first_block = start / c.block_ns;
        self.blocks = self.blocks.split_off(&first_block);
        let fb = c.superblock_blocks;
        self.superblocks = self.superblocks.split_off(&first_block.div_ceil(fb));
        while self.poses.len() >= 2 && self.poses[1].0 <= start {
            self.poses.pop_front();
        }
        while self.breaks.front().is_some_and(|b| b.before_ns < start) {
            self.breaks.pop_front();
        }
        let patches = self
            .blocks
            .values()
            .chain(self.superblocks.values())
            .chain(self.open_block.as_ref().map(|(_, p)| p))
            .chain(self.open_superblock.as_ref().map(|(_, p)| p));
        let (mut bytes, mut count) = (0, 0);
        for p in patches {
            bytes += p.bytes();
            count += 1;
        }
        self.stats.live_bytes = bytes;
        self.stats.live_blocks = count;
        self.stats.peak_live_bytes = self.stats.peak_live_bytes.max(bytes);
    }
}

/// Spare cells a growing patch reserves: about an eighth of a map, so that a vehicle driving
/// at speed reallocates its open block a few times a second at most.
fn growth_margin(rect: &CellRect) -> usize {
    (rect.cols.max(rect.rows) / 8).max(16)
}

/// The three fused layers of a map, placed at `rect`.
fn map_view(map: &GridMap, rect: CellRect) -> Result<MapView<'_>, HindsightError> {
    let layer = |name: &'static str| {
        map.layer(name).map_err(|_| HindsightError::MissingLayer {
            layer: name,
            available: map.layer_names().collect::<Vec<_>>().join(", "),
        })
    };
    Ok(MapView {
        rect,
        elevation: layer(ELEVATION)?,
        reliability: layer(RELIABILITY)?,
        traversability: layer(TRAVERSABILITY)?,
        // Height layers are relative to the map frame's origin (gridmap's convention); fusing
        // in odometry heights keeps maps made at different origin heights comparable.
        dz: map.geometry().center().z as f32,
        stamp_ns: map.timestamp_ns(),
    })
}

/// Fuses time-ordered pieces over the sample's footprint and cuts the robot-centric label.
fn fuse_and_cut(
    config: &HindsightConfig,
    lattice: &Lattice,
    footprint: CellRect,
    pieces: &[Piece<'_>],
    sample: SampleRequest,
    acc: &mut FusedPatch,
) -> Result<HindsightLabel, HindsightError> {
    acc.reset(footprint);
    acc.accumulate(pieces);
    let (first_ns, last_ns, maps) = (acc.first_ns, acc.last_ns, acc.maps);
    // Algorithm 1's defaults: +inf elevation means no label (NaN, the project's unknown);
    // traversability without any reliable measurement is traversable (0).
    for e in &mut acc.elevation {
        if *e == f32::INFINITY {
            *e = f32::NAN;
        }
    }
    for t in &mut acc.traversability {
        if t.is_nan() {
            *t = 0.0;
        }
    }
    let transient_cells = if config.transient_filter {
        transient_relabel(config, acc)
    } else {
        0
    };
    let (elevation, reliability, traversability) =
        (&acc.elevation, &acc.reliability, &acc.traversability);
    // The fused grid's origin is at height 0 (odometry heights); cutting it into the sample
    // frame shifts the height layer by the sample's origin height (gridmap's convention).
    let src = lattice.geometry_of(&footprint)?;
    let dst = config.output_geometry(sample.pose)?;
    let map = match config.interpolation {
        Interpolation::Nearest => {
            let [e, r, t] = cut::cut_nearest(
                &src,
                [
                    (elevation, LayerKind::Height),
                    (reliability, LayerKind::Scalar),
                    (traversability, LayerKind::Scalar),
                ],
                &dst,
            );
            let mut map = GridMap::new(dst, sample.stamp_ns);
            map.add_layer_data(ELEVATION, LayerKind::Height, e)?;
            map.add_layer_data(RELIABILITY, LayerKind::Scalar, r)?;
            map.add_layer_data(TRAVERSABILITY, LayerKind::Scalar, t)?;
            map
        }
        Interpolation::Bilinear => {
            let mut fused = GridMap::new(src, sample.stamp_ns);
            fused.add_layer_data(ELEVATION, LayerKind::Height, elevation.clone())?;
            fused.add_layer_data(RELIABILITY, LayerKind::Scalar, reliability.clone())?;
            fused.add_layer_data(TRAVERSABILITY, LayerKind::Scalar, traversability.clone())?;
            fused.resample(&dst, Interpolation::Bilinear)
        }
    };
    Ok(HindsightLabel {
        stamp_ns: sample.stamp_ns,
        pose: sample.pose,
        map,
        window_start_ns: 0,
        window_end_ns: 0,
        first_map_ns: first_ns,
        last_map_ns: last_ns,
        maps_fused: maps,
        truncated_past: false,
        truncated_future: false,
        transient_cells,
    })
}

/// The transient-obstacle filter on a fused footprint; returns the cells relabelled.
///
/// With "latest wins", a label is an obstacle exactly when the cell's latest reliable
/// measurement is one, so no free measurement can follow the *last* obstacle: "seen free after
/// the obstacle" can only mean after the *first* obstacle measurement in the window. The rule
/// therefore reads: free → obstacle → free → … → obstacle (label) is a moving obstacle that
/// passed (a following vehicle, or X-Racer's decaying voxels trailing behind it, paper Section
/// IV-E) and gets the latest free measurement; a cell seen only as an obstacle, or free and then
/// an obstacle for good (something that arrived and stayed), keeps its obstacle label. Cells
/// never seen free before their first obstacle are also kept: a static hazard first seen from
/// afar as an obstacle and later mis-measured once as free must not vanish.
fn transient_relabel(config: &HindsightConfig, acc: &mut FusedPatch) -> usize {
    const BOTH: u8 = TRANSIENT_FREE_BEFORE | TRANSIENT_FREE_AFTER;
    let obstacle = config.transient_obstacle_min;
    let mut relabelled = 0;
    for ((t, &flags), &free) in acc
        .traversability
        .iter_mut()
        .zip(&acc.transient)
        .zip(&acc.latest_free)
    {
        // "Both" implies an obstacle was seen (the after bit needs one) and a free value exists.
        if *t >= obstacle && flags & BOTH == BOTH && !free.is_nan() {
            *t = free;
            relabelled += 1;
        }
    }
    relabelled
}

/// Reference implementation of Algorithm 1 for tests: fuses every map of the sample's window
/// one by one, in time order, straight into the footprint (O(maps x cells) per sample), then
/// cuts the label exactly as [`HindsightFusion`] does. `None` when no map lies in the window.
pub fn naive_label(
    config: &HindsightConfig,
    maps: &[&GridMap],
    sample: SampleRequest,
) -> Result<Option<HindsightLabel>, HindsightError> {
    config.validate()?;
    let (start, end) = config.window(sample.stamp_ns);
    let mut inside: Vec<&GridMap> = maps
        .iter()
        .copied()
        .filter(|m| (start..=end).contains(&m.timestamp_ns()))
        .collect();
    inside.sort_by_key(|m| m.timestamp_ns());
    let Some(first) = inside.first() else {
        return Ok(None);
    };
    let lattice = Lattice::of(first.geometry())?;
    let rules = config.rules();
    let mut pieces = Vec::with_capacity(inside.len());
    for m in &inside {
        let rect = lattice.place(m.geometry())?;
        pieces.push(Piece::Map(map_view(m, rect)?, rules));
    }
    let footprint = config.footprint(&lattice, sample.pose);
    let mut acc = FusedPatch::empty_with(footprint, config.transient_filter);
    let label = fuse_and_cut(config, &lattice, footprint, &pieces, sample, &mut acc)?;
    Ok(Some(HindsightLabel {
        window_start_ns: start,
        window_end_ns: end,
        ..label
    }))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const EPOCH_NS: u64 = 1_767_225_600_000_000_000;
    const MS: u64 = 1_000_000;
    const S: u64 = 1_000_000_000;

    /// A yaw-fixed `n x n` map centred on lattice corner `(vx, vy)` (X-Racer's placement) whose
    /// layers come from `f(lattice col, lattice row)`.
    fn lattice_map(
        stamp_ns: u64,
        (vx, vy): (i64, i64),
        n: usize,
        res: f64,
        z: f64,
        f: impl Fn(i64, i64) -> (f32, f32, f32),
    ) -> GridMap {
        let center = PlanarPose::new(vx as f64 * res, vy as f64 * res, z, 0.0);
        let g = GridGeometry::new(n, n, res, center, MapFrame::YawFixed).unwrap();
        let (mut e, mut r, mut t) = (vec![], vec![], vec![]);
        for row in 0..n {
            for col in 0..n {
                let (a, b, c) = f(
                    vx - (n / 2) as i64 + col as i64,
                    vy - (n / 2) as i64 + row as i64,
                );
                e.push(a);
                r.push(b);
                t.push(c);
            }
        }
        let mut m = GridMap::new(g, stamp_ns);
        m.add_layer_data(ELEVATION, LayerKind::Height, e).unwrap();
        m.add_layer_data(RELIABILITY, LayerKind::Scalar, r).unwrap();
        m.add_layer_data(TRAVERSABILITY, LayerKind::Scalar, t)
            .unwrap();
        m
    }

    fn hash(a: i64, b: i64, c: u64) -> u32 {
        let mut z = (a as u64)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add((b as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9))
            .wrapping_add(c.wrapping_mul(0x94D0_49BB_1331_11EB));
        z ^= z >> 31;
        z = z.wrapping_mul(0xD6E8_FEB8_6659_FD93);
        (z >> 32) as u32
    }

    fn small_config() -> HindsightConfig {
        HindsightConfig {
            past_ns: 5 * S,
            future_ns: 5 * S,
            output_rows: 4,
            output_cols: 4,
            output_resolution_m: 1.0,
            block_ns: S,
            superblock_blocks: 3,
            max_gap_ns: 2 * S,
            max_sample_pose_offset_m: None,
            ..HindsightConfig::paper()
        }
    }

    fn labels(f: &mut HindsightFusion) -> Vec<LabelOutcome> {
        std::iter::from_fn(|| f.pop()).collect()
    }

    fn labelled(o: &LabelOutcome) -> &HindsightLabel {
        match o {
            LabelOutcome::Labelled(l) => l,
            LabelOutcome::Skipped { stamp_ns, reason } => {
                panic!("sample {stamp_ns} skipped: {reason:?}")
            }
        }
    }

    fn bits(m: &GridMap, layer: &str) -> Vec<u32> {
        m.layer(layer)
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect()
    }

    #[test]
    fn fuses_by_the_stated_rules() {
        // Four 6x6 maps at 1 m, at different lattice centres, 0.1 s apart. Cell values are a
        // function of the lattice cell and the map's index, with unknowns and unreliable cells.
        let config = small_config();
        let centres = [(0, 0), (1, 0), (1, -1), (-1, 1)];
        let value = |k: usize, col: i64, row: i64| -> (f32, f32, f32) {
            let h = hash(col, row, k as u64);
            let e = if h % 7 == 0 {
                f32::NAN
            } else {
                (h % 100) as f32 * 0.1 - 3.0
            };
            let r = if h % 11 == 0 {
                f32::NAN
            } else {
                ((h >> 8) % 10) as f32 * 0.1
            };
            let t = if h % 5 == 0 {
                f32::NAN
            } else {
                ((h >> 16) % 10) as f32 * 0.1
            };
            (e, r, t)
        };
        let maps: Vec<GridMap> = centres
            .iter()
            .enumerate()
            .map(|(k, &c)| {
                lattice_map(
                    EPOCH_NS + k as u64 * 100 * MS,
                    c,
                    6,
                    1.0,
                    0.25,
                    |col, row| value(k, col, row),
                )
            })
            .collect();
        let mut fusion = HindsightFusion::new(config.clone()).unwrap();
        let sample = SampleRequest {
            stamp_ns: EPOCH_NS + 150 * MS,
            pose: PlanarPose::new(0.0, 0.0, 0.5, 0.0),
        };
        fusion.request(sample).unwrap();
        for (k, m) in maps.iter().enumerate() {
            let c = centres[k];
            let vehicle = PlanarPose::new(c.0 as f64, c.1 as f64, 0.5, 0.0);
            fusion.push_map(m, vehicle).unwrap();
        }
        fusion.finish().unwrap();
        let out = labels(&mut fusion);
        assert_eq!(out.len(), 1);
        let label = labelled(&out[0]);
        assert_eq!(label.maps_fused, 4);
        // The window (-5 s .. 5.15 s around the maps) reaches past both ends of this short drive.
        assert!(label.truncated_future && label.truncated_past);
        let g = label.map.geometry();
        assert_eq!(g.frame(), MapFrame::RobotCentric);
        // Yaw 0 at a lattice corner: output cell (r, c) is lattice cell (c - 2, r - 2).
        let (e, r, t) = (
            label.map.layer(ELEVATION).unwrap(),
            label.map.layer(RELIABILITY).unwrap(),
            label.map.layer(TRAVERSABILITY).unwrap(),
        );
        for row in 0..4 {
            for col in 0..4 {
                let (lc, lr) = (col as i64 - 2, row as i64 - 2);
                // The direct computation of Algorithm 1 for this cell.
                let (mut emin, mut rmax, mut tlast) = (f32::INFINITY, 0.0f32, 0.0f32);
                for (k, &(vx, vy)) in centres.iter().enumerate() {
                    if (lc - vx).abs() > 3 || lc - vx == 3 || (lr - vy).abs() > 3 || lr - vy == 3 {
                        continue; // Outside map k (cells vx-3 .. vx+2).
                    }
                    let (ek, rk, tk) = value(k, lc, lr);
                    if !ek.is_nan() {
                        emin = emin.min(ek + 0.25);
                    }
                    if !rk.is_nan() {
                        rmax = rmax.max(rk);
                    }
                    if !tk.is_nan() && rk >= config.confidence_threshold {
                        tlast = tk;
                    }
                }
                let i = row * 4 + col;
                if emin.is_infinite() {
                    assert!(e[i].is_nan(), "({row},{col})");
                } else {
                    // Odometry height minus the sample frame's origin height.
                    assert_eq!(e[i], emin - 0.5, "({row},{col})");
                }
                assert_eq!(r[i], rmax, "({row},{col})");
                assert_eq!(t[i], tlast, "({row},{col})");
            }
        }
    }

    #[test]
    fn hand_made_sequence_min_max_latest() {
        // One cell seen by three maps: elevation 2, 1, 3 -> 1; reliability .2, .9, .6 -> .9;
        // traversability .8 (rel .2, unreliable), .3 (rel .9), .7 (rel .6) -> the latest
        // reliable, .7. A second cell only ever seen unreliably keeps traversability 0.
        let config = small_config();
        let seq = [(2.0, 0.2, 0.8), (1.0, 0.9, 0.3), (3.0, 0.6, 0.7)];
        let mut fusion = HindsightFusion::new(config).unwrap();
        fusion
            .request(SampleRequest {
                stamp_ns: EPOCH_NS,
                pose: PlanarPose::new(0.0, 0.0, 0.0, 0.0),
            })
            .unwrap();
        for (k, &(e, r, t)) in seq.iter().enumerate() {
            // Maps at centres (0,0), (2,0), (0,2): cell (0,0) is in all three.
            let c = [(0, 0), (2, 0), (0, 2)][k];
            let m = lattice_map(
                EPOCH_NS + k as u64 * 100 * MS,
                c,
                6,
                1.0,
                0.0,
                |col, row| match (col, row) {
                    (0, 0) => (e, r, t),
                    (-1, 0) => (5.0, 0.1, 0.9),
                    _ => (f32::NAN, f32::NAN, f32::NAN),
                },
            );
            let v = PlanarPose::new(c.0 as f64, c.1 as f64, 0.0, 0.0);
            fusion.push_map(&m, v).unwrap();
        }
        fusion.finish().unwrap();
        let out = labels(&mut fusion);
        let label = labelled(&out[0]);
        // Lattice cell (0, 0) is output cell (2, 2); (-1, 0) is (2, 1).
        let at = |layer: &str, r: usize, c: usize| label.map.get(layer, r, c).unwrap();
        assert_eq!(at(ELEVATION, 2, 2), 1.0);
        assert_eq!(at(RELIABILITY, 2, 2), 0.9);
        assert_eq!(at(TRAVERSABILITY, 2, 2), 0.7);
        assert_eq!(at(ELEVATION, 2, 1), 5.0);
        assert_eq!(at(RELIABILITY, 2, 1), 0.1);
        assert_eq!(at(TRAVERSABILITY, 2, 1), 0.0);
        // Never observed: no elevation label, unreliable, traversable by default.
        assert!(at(ELEVATION, 0, 0).is_nan());
        assert_eq!(at(RELIABILITY, 0, 0), 0.0);
        assert_eq!(at(TRAVERSABILITY, 0, 0), 0.0);
    }

    /// The vehicle on a circle of radius 10 m at 2 m/s, maps every 0.1 s.
    fn circle_pose(t: f64) -> PlanarPose {
        let w = 0.2;
        let a = w * t;
        PlanarPose::new(
            10.0 * a.cos(),
            10.0 * a.sin(),
            0.3 * a.sin(),
            wrap_angle(a + std::f64::consts::FRAC_PI_2),
        )
    }

    fn circle_drive(seconds: f64, n: usize, res: f64) -> Vec<(GridMap, PlanarPose)> {
        let count = (seconds * 10.0) as usize;
        (0..count)
            .map(|k| {
                let t = k as f64 * 0.1;
                let p = circle_pose(t);
                let v = ((p.x / res).floor() as i64, (p.y / res).floor() as i64);
                let m = lattice_map(EPOCH_NS + k as u64 * 100 * MS, v, n, res, p.z, |c, r| {
                    let h = hash(c, r, k as u64);
                    let e = if h % 13 == 0 {
                        f32::NAN
                    } else {
                        (c as f32 * 0.05).sin() + (h % 64) as f32 * 0.01
                    };
                    let rel = if h % 17 == 0 {
                        f32::NAN
                    } else {
                        ((h >> 8) % 11) as f32 * 0.1
                    };
                    let tr = if h % 9 == 0 {
                        f32::NAN
                    } else {
                        ((h >> 20) % 101) as f32 * 0.01
                    };
                    (e, rel, tr)
                });
                (m, p)
            })
            .collect()
    }

    /// Runs the circle drive through the streaming fusion and checks every label against
    /// [`naive_label`] bit for bit; returns the cells the transient filter relabelled.
    fn streaming_matches_naive(config: HindsightConfig) -> u64 {
        let drive = circle_drive(30.0, 20, 0.5);
        let mut fusion = HindsightFusion::new(config.clone()).unwrap();
        let mut samples = Vec::new();
        let mut next_sample = 0.0;
        for (k, (m, p)) in drive.iter().enumerate() {
            let t = k as f64 * 0.1;
            // Samples every 0.3 s, off the lattice and off the map times.
            while next_sample <= t {
                let ts = next_sample + 0.05;
                let q = circle_pose(ts);
                let s = SampleRequest {
                    stamp_ns: EPOCH_NS + (ts * 1e9) as u64,
                    pose: PlanarPose::new(q.x + 0.13, q.y - 0.07, q.z, q.yaw + 0.05),
                };
                fusion.request(s).unwrap();
                samples.push(s);
                next_sample += 0.3;
            }
            fusion.push_map(m, *p).unwrap();
        }
        fusion.finish().unwrap();
        let out = labels(&mut fusion);
        assert_eq!(out.len(), samples.len());
        let all: Vec<&GridMap> = drive.iter().map(|(m, _)| m).collect();
        for (o, s) in out.iter().zip(&samples) {
            let l = labelled(o);
            let n = naive_label(&config, &all, *s).unwrap().unwrap();
            assert_eq!(l.maps_fused, n.maps_fused, "sample {}", s.stamp_ns);
            assert_eq!(
                (l.first_map_ns, l.last_map_ns),
                (n.first_map_ns, n.last_map_ns)
            );
            for layer in [ELEVATION, RELIABILITY, TRAVERSABILITY] {
                assert_eq!(
                    bits(&l.map, layer),
                    bits(&n.map, layer),
                    "{layer} at {}",
                    s.stamp_ns
                );
            }
            assert_eq!(l.transient_cells, n.transient_cells, "at {}", s.stamp_ns);
        }
        assert!(fusion.stats().labels as usize == samples.len());
        fusion.stats().transient_cells
    }

    #[test]
    fn blocks_match_naive_fusion_bit_for_bit() {
        let config = HindsightConfig {
            output_rows: 16,
            output_cols: 12,
            output_resolution_m: 0.5,
            ..small_config()
        };
        streaming_matches_naive(config.clone());
        // Without superblocks, with a reliability gate on elevation, bilinear cutting, a window
        // shorter than a superblock and an odd block length.
        streaming_matches_naive(HindsightConfig {
            superblock_blocks: 1,
            elevation_min_reliability: Some(0.3),
            interpolation: Interpolation::Bilinear,
            ..config.clone()
        });
        streaming_matches_naive(HindsightConfig {
            past_ns: 2 * S,
            future_ns: 1500 * MS,
            block_ns: 700 * MS,
            superblock_blocks: 4,
            output_resolution_m: 0.3,
            ..config
        });
    }

    #[test]
    fn transient_filter_matches_naive_across_blocks_and_superblocks() {
        // The circle drive's traversability is uniform in [0, 1] with reliabilities 0 .. 1, so
        // many cells go free -> obstacle -> free -> obstacle: the filter is exercised, and the
        // block and superblock folds of its summary must equal the map-by-map reference.
        let config = HindsightConfig {
            output_rows: 16,
            output_cols: 12,
            output_resolution_m: 0.5,
            transient_filter: true,
            ..small_config()
        };
        let relabelled = streaming_matches_naive(config.clone());
        assert!(relabelled > 1000, "{relabelled} cells relabelled");
        let relabelled = streaming_matches_naive(HindsightConfig {
            superblock_blocks: 1,
            interpolation: Interpolation::Bilinear,
            transient_free_max: 0.5,
            transient_obstacle_min: 0.5,
            ..config.clone()
        });
        assert!(relabelled > 1000, "{relabelled} cells relabelled");
        let relabelled = streaming_matches_naive(HindsightConfig {
            past_ns: 2 * S,
            future_ns: 1500 * MS,
            block_ns: 700 * MS,
            superblock_blocks: 4,
            output_resolution_m: 0.3,
            ..config
        });
        assert!(relabelled > 100, "{relabelled} cells relabelled");
    }

    /// One 6 x 6 map at 1 m around the origin whose cells `(col, 0)` for `col` in `-3 .. 3`
    /// take the `(reliability, traversability)` of `cells[col + 3]`; the rest is unknown.
    fn row_map(stamp_ns: u64, cells: [(f32, f32); 6]) -> GridMap {
        lattice_map(stamp_ns, (0, 0), 6, 1.0, 0.0, |col, row| {
            if row == 0 {
                let (r, t) = cells[(col + 3) as usize];
                (0.0, r, t)
            } else {
                (f32::NAN, f32::NAN, f32::NAN)
            }
        })
    }

    #[test]
    fn transient_filter_on_hand_made_sequences() {
        // Six cells, six maps 1.3 s apart (blocks 0, 1, 2, 3, 5, 6 of 1 s; superblocks 0, 0, 0,
        // 1, 1, 2 of 3 blocks: the block and superblock folds are exercised):
        //   0: free .1, obstacle .9, free .2, obstacle .9  -> ghost: .2 with the filter
        //   1: free .1, obstacle .9, free .2               -> latest wins already: .2
        //   2: obstacle .9 only                            -> stays .9
        //   3: free .1, obstacle .8, obstacle .9           -> never free after: stays .9
        //   4: obstacle .9, free .1, obstacle .9           -> never free before: stays .9
        //   5: free .1, obstacle .9, free .2 (unreliable), obstacle .9, medium .5 (reliable
        //      but not free), obstacle .95                 -> no reliable free after: stays .95
        const U: (f32, f32) = (f32::NAN, f32::NAN);
        let seq: [[(f32, f32); 6]; 6] = [
            [
                (0.9, 0.1),
                (0.9, 0.1),
                (0.9, 0.9),
                (0.9, 0.1),
                (0.9, 0.9),
                (0.9, 0.1),
            ],
            [
                (0.9, 0.9),
                (0.9, 0.9),
                U,
                (0.9, 0.8),
                (0.9, 0.1),
                (0.9, 0.9),
            ],
            [
                (0.9, 0.2),
                (0.9, 0.2),
                U,
                (0.9, 0.9),
                (0.9, 0.9),
                (0.2, 0.2),
            ],
            [(0.9, 0.9), U, U, U, U, (0.9, 0.9)],
            [U, U, U, U, U, (0.9, 0.5)],
            [U, U, U, U, U, (0.9, 0.95)],
        ];
        let maps: Vec<GridMap> = seq
            .iter()
            .enumerate()
            .map(|(k, cells)| row_map(EPOCH_NS + k as u64 * 1300 * MS, *cells))
            .collect();
        let sample = SampleRequest {
            stamp_ns: EPOCH_NS + 3 * S,
            pose: PlanarPose::new(0.0, 0.0, 0.0, 0.0),
        };
        let run = |filter: bool| {
            let config = HindsightConfig {
                output_rows: 6,
                output_cols: 6,
                transient_filter: filter,
                ..small_config()
            };
            let mut f = HindsightFusion::new(config.clone()).unwrap();
            f.request(sample).unwrap();
            for m in &maps {
                f.push_map(m, PlanarPose::new(0.0, 0.0, 0.0, 0.0)).unwrap();
            }
            f.finish().unwrap();
            let l = labelled(&labels(&mut f)[0]).clone();
            let all: Vec<&GridMap> = maps.iter().collect();
            let n = naive_label(&config, &all, sample).unwrap().unwrap();
            assert_eq!(bits(&l.map, TRAVERSABILITY), bits(&n.map, TRAVERSABILITY));
            assert_eq!(f.stats().transient_cells, l.transient_cells as u64);
            // Lattice cell (col, 0) is output cell (3, col + 3).
            let t: Vec<f32> = (0..6)
                .map(|c| l.map.get(TRAVERSABILITY, 3, c).unwrap())
                .collect();
            (t, l.transient_cells)
        };
        let (off, off_cells) = run(false);
        let (on, on_cells) = run(true);
        assert_eq!(off, vec![0.9, 0.2, 0.9, 0.9, 0.9, 0.95]);
        assert_eq!(on, vec![0.2, 0.2, 0.9, 0.9, 0.9, 0.95]);
        assert_eq!((off_cells, on_cells), (0, 1));
    }

    #[test]
    fn transient_filter_off_changes_nothing_and_on_keeps_static_scenes() {
        // A static scene (every map the same, obstacles included): the filter finds no moving
        // obstacle, so on and off give the same bits; off is the plain Algorithm 1 (the other
        // tests check it against the direct computation).
        let maps: Vec<GridMap> = (0..40u64)
            .map(|k| {
                lattice_map(EPOCH_NS + k * 100 * MS, (0, 0), 8, 1.0, 0.0, |c, r| {
                    let h = hash(c, r, 0);
                    (0.1, 0.9, (h % 10) as f32 * 0.1)
                })
            })
            .collect();
        let sample = SampleRequest {
            stamp_ns: EPOCH_NS + 2 * S,
            pose: PlanarPose::new(0.0, 0.0, 0.0, 0.0),
        };
        let mut out = Vec::new();
        for filter in [false, true] {
            let config = HindsightConfig {
                output_rows: 8,
                output_cols: 8,
                transient_filter: filter,
                ..small_config()
            };
            let mut f = HindsightFusion::new(config).unwrap();
            f.request(sample).unwrap();
            for m in &maps {
                f.push_map(m, PlanarPose::new(0.0, 0.0, 0.0, 0.0)).unwrap();
            }
            f.finish().unwrap();
            let l = labelled(&labels(&mut f)[0]).clone();
            assert_eq!(l.transient_cells, 0);
            out.push([ELEVATION, RELIABILITY, TRAVERSABILITY].map(|n| bits(&l.map, n)));
        }
        assert_eq!(out[0], out[1]);
        assert!(out[0][2].iter().any(|&b| f32::from_bits(b) >= 0.7));
    }

    #[test]
    fn sqrt2_expansion_leaves_no_unlabelled_corner() {
        let res = 0.5;
        let config = HindsightConfig {
            output_rows: 20,
            output_cols: 20,
            output_resolution_m: res,
            ..small_config()
        };
        // Fully known 40x40 maps (20 m) around a vehicle creeping along x.
        let mut maps = Vec::new();
        for k in 0..30u64 {
            let x = k as f64 * 0.05;
            let v = ((x / res).floor() as i64, 0);
            let m = lattice_map(EPOCH_NS + k * 100 * MS, v, 40, res, 0.0, |c, r| {
                (c as f32 * 0.01, 0.8, (r as f32 * 0.01).abs().min(1.0))
            });
            maps.push((m, PlanarPose::new(x, 0.0, 0.0, 0.0)));
        }
        let mut fusion = HindsightFusion::new(config.clone()).unwrap();
        let yaws: Vec<f64> = (0..72).map(|d| (d as f64 * 5.0).to_radians()).collect();
        for &yaw in &yaws {
            fusion
                .request(SampleRequest {
                    stamp_ns: EPOCH_NS + 1500 * MS,
                    pose: PlanarPose::new(0.77, 0.31, 0.0, wrap_angle(yaw)),
                })
                .unwrap();
        }
        for (m, p) in &maps {
            fusion.push_map(m, *p).unwrap();
        }
        fusion.finish().unwrap();
        let out = labels(&mut fusion);
        assert_eq!(out.len(), yaws.len());
        for o in &out {
            let l = labelled(o);
            for layer in [ELEVATION, RELIABILITY, TRAVERSABILITY] {
                let nan = l
                    .map
                    .layer(layer)
                    .unwrap()
                    .iter()
                    .filter(|v| v.is_nan())
                    .count();
                assert_eq!(nan, 0, "{layer} at yaw {:.1}°", l.pose.yaw.to_degrees());
            }
            assert!(l.map.layer(RELIABILITY).unwrap().iter().all(|&r| r == 0.8));
        }
        // The check would see the paper's limitation: a label fused on a grid of the label's
        // own size at a fixed heading loses its corners when cut at 45°.
        let fixed = config
            .output_geometry(PlanarPose::new(0.77, 0.31, 0.0, 0.0))
            .unwrap()
            .with_center(PlanarPose::new(0.77, 0.31, 0.0, 0.0))
            .unwrap();
        let fixed = GridGeometry::new(20, 20, res, fixed.center(), MapFrame::YawFixed).unwrap();
        let mut plain = GridMap::new(fixed, 0);
        plain
            .add_layer(RELIABILITY, LayerKind::Scalar, 0.8)
            .unwrap();
        let cut = plain.resample(
            &config
                .output_geometry(PlanarPose::new(
                    0.77,
                    0.31,
                    0.0,
                    std::f64::consts::FRAC_PI_4,
                ))
                .unwrap(),
            Interpolation::Nearest,
        );
        assert!(cut.layer(RELIABILITY).unwrap().iter().any(|v| v.is_nan()));
    }

    #[test]
    fn labels_are_robot_centric_at_the_sample_pose() {
        // A 1 m post at odometry (4.2, 7.3) with the vehicle at (1, 3) heading 60°: in the
        // label it must sit at the post's position in the vehicle frame.
        let res = 0.2;
        let config = HindsightConfig {
            output_rows: 60,
            output_cols: 60,
            output_resolution_m: res,
            ..small_config()
        };
        let post = (4.2f64, 7.3f64);
        let pose = PlanarPose::new(1.0, 3.0, 0.4, 60f64.to_radians());
        let m = lattice_map(EPOCH_NS, (5, 15), 80, res, 0.0, |c, r| {
            let (x, y) = ((c as f64 + 0.5) * res, (r as f64 + 0.5) * res);
            let on_post = (x - post.0).abs() < 0.3 && (y - post.1).abs() < 0.3;
            if on_post {
                (1.0, 1.0, 0.9)
            } else {
                (0.0, 1.0, 0.1)
            }
        });
        let mut f = HindsightFusion::new(config.clone()).unwrap();
        f.request(SampleRequest {
            stamp_ns: EPOCH_NS,
            pose,
        })
        .unwrap();
        f.push_map(&m, PlanarPose::new(1.0, 3.0, 0.0, 0.0)).unwrap();
        f.finish().unwrap();
        let out = labels(&mut f);
        let l = labelled(&out[0]);
        let local = pose.from_parent(nalgebra::Point2::new(post.0, post.1));
        let g = l.map.geometry();
        let (c, r) = g.local_to_cell_coords(local);
        let (r, c) = (r as usize, c as usize);
        assert_eq!(l.map.get(TRAVERSABILITY, r, c).unwrap(), 0.9);
        // Heights are relative to the sample frame's origin (0.4 m up).
        assert!((l.map.get(ELEVATION, r, c).unwrap() - 0.6).abs() < 1e-6);
        assert!((l.map.get(ELEVATION, 30, 30).unwrap() + 0.4).abs() < 1e-6);
        // The post lies 5.3 m ahead, 0.6 m right of the vehicle: near the label's +x edge row.
        assert!((local.x - 5.324).abs() < 1e-3 && (local.y + 0.621).abs() < 1e-3);
        assert!(c > 50 && (25..30).contains(&r), "({r}, {c})");
        let hazards = l
            .map
            .layer(TRAVERSABILITY)
            .unwrap()
            .iter()
            .filter(|&&t| t == 0.9)
            .count();
        assert!((4..=16).contains(&hazards), "{hazards} post cells");
    }

    #[test]
    fn config_checks_and_window_snapping() {
        let c = HindsightConfig::paper();
        c.validate().unwrap();
        HindsightConfig::cpu().validate().unwrap();
        // 100.4 s - 30 s = 70.4 s snaps to 70 s; 100.6 s to 71 s; the end is exact.
        assert_eq!(c.window(100_400 * MS), (70 * S, 130_400 * MS));
        assert_eq!(c.window(100_600 * MS).0, 71 * S);
        assert_eq!(c.window(10 * S).0, 0);
        for bad in [
            HindsightConfig {
                block_ns: 0,
                ..c.clone()
            },
            HindsightConfig {
                superblock_blocks: 0,
                ..c.clone()
            },
            HindsightConfig {
                confidence_threshold: f32::NAN,
                ..c.clone()
            },
            HindsightConfig {
                output_rows: 0,
                ..c.clone()
            },
            HindsightConfig {
                output_resolution_m: -0.2,
                ..c.clone()
            },
            HindsightConfig {
                max_speed_mps: 0.0,
                ..c.clone()
            },
            HindsightConfig {
                max_sample_pose_offset_m: Some(f64::NAN),
                ..c.clone()
            },
            HindsightConfig {
                transient_free_max: 0.8,
                ..c.clone()
            },
            HindsightConfig {
                transient_free_max: 0.0,
                ..c.clone()
            },
            HindsightConfig {
                transient_obstacle_min: f32::NAN,
                transient_filter: true,
                ..c.clone()
            },
        ] {
            assert!(HindsightFusion::new(bad).is_err());
        }
    }

    fn simple_map(stamp_ns: u64, vx: i64) -> GridMap {
        lattice_map(stamp_ns, (vx, 0), 6, 1.0, 0.0, |_, _| (1.0, 1.0, 0.5))
    }

    fn at_x(x: i64) -> PlanarPose {
        PlanarPose::new(x as f64 + 0.5, 0.5, 0.0, 0.0)
    }

    #[test]
    fn bad_maps_get_typed_errors_and_leave_the_state_alone() {
        let mut f = HindsightFusion::new(small_config()).unwrap();
        f.push_map(&simple_map(EPOCH_NS, 0), at_x(0)).unwrap();
        let e = f.push_map(&simple_map(EPOCH_NS, 0), at_x(0)).unwrap_err();
        assert!(matches!(e, HindsightError::MapOutOfOrder { .. }), "{e}");
        let e = f
            .push_map(&simple_map(EPOCH_NS - MS, 0), at_x(0))
            .unwrap_err();
        assert!(matches!(e, HindsightError::MapOutOfOrder { .. }), "{e}");
        // Another resolution.
        let m = lattice_map(EPOCH_NS + 100 * MS, (0, 0), 6, 0.5, 0.0, |_, _| {
            (1.0, 1.0, 0.5)
        });
        let e = f.push_map(&m, at_x(0)).unwrap_err();
        assert!(
            matches!(e, HindsightError::ResolutionMismatch { .. }),
            "{e}"
        );
        // Off the lattice by a quarter cell.
        let g = GridGeometry::new(
            6,
            6,
            1.0,
            PlanarPose::new(0.25, 0.0, 0.0, 0.0),
            MapFrame::YawFixed,
        )
        .unwrap();
        let mut m = GridMap::new(g, EPOCH_NS + 100 * MS);
        for name in [ELEVATION, RELIABILITY, TRAVERSABILITY] {
            m.add_layer(name, LayerKind::Scalar, 0.5).unwrap();
        }
        let e = f.push_map(&m, at_x(0)).unwrap_err();
        assert!(matches!(e, HindsightError::OffLattice { .. }), "{e}");
        // Robot-centric.
        let g = GridGeometry::new(
            6,
            6,
            1.0,
            PlanarPose::new(0.0, 0.0, 0.0, 0.4),
            MapFrame::RobotCentric,
        )
        .unwrap();
        let mut rc = GridMap::new(g, EPOCH_NS + 100 * MS);
        for name in [ELEVATION, RELIABILITY, TRAVERSABILITY] {
            rc.add_layer(name, LayerKind::Scalar, 0.5).unwrap();
        }
        let e = f.push_map(&rc, at_x(0)).unwrap_err();
        assert!(matches!(e, HindsightError::NotYawFixed), "{e}");
        // Missing layer.
        let mut m = simple_map(EPOCH_NS + 100 * MS, 0);
        m.remove_layer(RELIABILITY).unwrap();
        let e = f.push_map(&m, at_x(0)).unwrap_err();
        assert!(
            matches!(
                e,
                HindsightError::MissingLayer {
                    layer: "reliability",
                    ..
                }
            ),
            "{e}"
        );
        // Vehicle outside its map, non-finite vehicle pose.
        let e = f
            .push_map(&simple_map(EPOCH_NS + 100 * MS, 0), at_x(40))
            .unwrap_err();
        assert!(matches!(e, HindsightError::VehicleOutsideMap { .. }), "{e}");
        let e = f
            .push_map(
                &simple_map(EPOCH_NS + 100 * MS, 0),
                PlanarPose::new(f64::NAN, 0.0, 0.0, 0.0),
            )
            .unwrap_err();
        assert!(matches!(e, HindsightError::InvalidPose { .. }), "{e}");
        // The next good map is accepted: nothing above changed the state.
        f.push_map(&simple_map(EPOCH_NS + 100 * MS, 0), at_x(0))
            .unwrap();
        let s = f.stats();
        assert_eq!(s.maps_fused, 2);
        assert_eq!(s.maps_rejected.values().sum::<u64>(), 8);
        assert_eq!(s.maps_rejected["map_out_of_order"], 2);
        assert_eq!(s.maps_rejected["missing_layer"], 1);
    }

    #[test]
    fn bad_requests_get_typed_errors() {
        let mut f = HindsightFusion::new(small_config()).unwrap();
        let req = |t: u64| SampleRequest {
            stamp_ns: t,
            pose: at_x(0),
        };
        f.request(req(EPOCH_NS + S)).unwrap();
        let e = f.request(req(EPOCH_NS)).unwrap_err();
        assert!(matches!(e, HindsightError::RequestOutOfOrder { .. }), "{e}");
        let e = f
            .request(SampleRequest {
                stamp_ns: EPOCH_NS + 2 * S,
                pose: PlanarPose::new(0.0, f64::INFINITY, 0.0, 0.0),
            })
            .unwrap_err();
        assert!(matches!(e, HindsightError::InvalidPose { .. }), "{e}");
        for k in 0..80 {
            f.push_map(&simple_map(EPOCH_NS + k * 100 * MS, 0), at_x(0))
                .unwrap();
        }
        // Maps up to 7.9 s are in: a sample at 2 s (window end 7 s) is too late.
        let e = f.request(req(EPOCH_NS + 2 * S)).unwrap_err();
        assert!(matches!(e, HindsightError::RequestTooLate { .. }), "{e}");
        f.request(req(EPOCH_NS + 3 * S)).unwrap();
        f.finish().unwrap();
        assert!(matches!(
            f.request(req(EPOCH_NS + 9 * S)),
            Err(HindsightError::Finished)
        ));
        assert!(matches!(
            f.push_map(&simple_map(EPOCH_NS + 9 * S, 0), at_x(0)),
            Err(HindsightError::Finished)
        ));
        assert_eq!(labels(&mut f).len(), 2);
    }

    fn skip_reason(o: &LabelOutcome) -> &SkipReason {
        match o {
            LabelOutcome::Skipped { reason, .. } => reason,
            LabelOutcome::Labelled(l) => panic!("sample {} labelled", l.stamp_ns),
        }
    }

    #[test]
    fn gaps_and_pose_jumps_skip_the_samples_they_touch() {
        let mut f = HindsightFusion::new(small_config()).unwrap();
        let req = |t: u64, x: i64| SampleRequest {
            stamp_ns: t,
            pose: at_x(x),
        };
        // Maps 0 .. 10 s, silence until 14 s, maps 14 .. 30 s; at 22 s the pose jumps 30 m.
        let mut stamps: Vec<u64> = (0..100).map(|k| k * 100 * MS).collect();
        stamps.extend((140..300).map(|k| k * 100 * MS));
        // Samples: 3 s (window 0 .. 8 s: fine), 10 s (window holds the gap), 20 s (window
        // 15 .. 25 s holds the jump), 29 s (window 24 .. 34 s: after the jump, fine).
        for t in [3 * S, 10 * S, 20 * S, 29 * S] {
            let x = if t > 22 * S { 30 } else { 0 };
            f.request(req(EPOCH_NS + t, x)).unwrap();
        }
        for t in stamps {
            let x = if t > 22 * S { 30 } else { 0 };
            f.push_map(&simple_map(EPOCH_NS + t, x), at_x(x)).unwrap();
        }
        f.finish().unwrap();
        let out = labels(&mut f);
        assert_eq!(out.len(), 4);
        assert!(labelled(&out[0]).maps_fused > 0);
        assert!(matches!(skip_reason(&out[1]), SkipReason::StreamGap { .. }));
        assert!(
            matches!(skip_reason(&out[2]), SkipReason::PoseJump { jump_m, .. } if *jump_m > 29.0)
        );
        let last = labelled(&out[3]);
        assert!(last.truncated_future && !last.truncated_past);
        let s = f.stats();
        assert_eq!((s.stream_gaps, s.pose_jumps), (1, 1));
        assert_eq!(s.samples_skipped["stream_gap"], 1);
        assert_eq!(s.samples_skipped["pose_jump"], 1);
    }

    #[test]
    fn pose_mismatch_truncation_and_empty_windows_are_skipped() {
        let config = HindsightConfig {
            max_sample_pose_offset_m: Some(1.0),
            allow_truncated_windows: false,
            ..small_config()
        };
        let mut f = HindsightFusion::new(config).unwrap();
        let req = |t: u64, x: i64| SampleRequest {
            stamp_ns: t,
            pose: at_x(x),
        };
        f.request(req(EPOCH_NS + 2 * S, 0)).unwrap(); // Window reaches before the drive.
        f.request(req(EPOCH_NS + 8 * S, 0)).unwrap(); // Full window.
        f.request(req(EPOCH_NS + 9 * S, 3)).unwrap(); // 3 m from the maps' vehicle pose.
        f.request(req(EPOCH_NS + 18 * S, 0)).unwrap(); // Window reaches past the drive.
        for k in 0..200 {
            f.push_map(&simple_map(EPOCH_NS + k * 100 * MS, 0), at_x(0))
                .unwrap();
        }
        f.finish().unwrap();
        let out = labels(&mut f);
        assert!(matches!(
            skip_reason(&out[0]),
            SkipReason::TruncatedWindow {
                past: true,
                future: false
            }
        ));
        assert!(!labelled(&out[1]).truncated_past);
        assert!(matches!(
            skip_reason(&out[2]),
            SkipReason::SamplePoseMismatch { offset_m, .. } if (*offset_m - 3.0).abs() < 1e-9
        ));
        assert!(matches!(
            skip_reason(&out[3]),
            SkipReason::TruncatedWindow {
                past: false,
                future: true
            }
        ));
        // A drive without maps.
        let mut f = HindsightFusion::new(small_config()).unwrap();
        f.request(req(EPOCH_NS, 0)).unwrap();
        f.finish().unwrap();
        assert_eq!(*skip_reason(&labels(&mut f)[0]), SkipReason::NoMaps);
    }

    #[test]
    fn memory_stays_bounded_on_long_drives() {
        let config = HindsightConfig {
            output_rows: 8,
            output_cols: 8,
            output_resolution_m: 0.5,
            ..small_config()
        };
        let mut f = HindsightFusion::new(config).unwrap();
        let mut peak_after_warmup = Vec::new();
        for k in 0..3000u64 {
            let t = k as f64 * 0.1;
            let p = circle_pose(t);
            let v = ((p.x / 0.5).floor() as i64, (p.y / 0.5).floor() as i64);
            if k % 3 == 0 {
                f.request(SampleRequest {
                    stamp_ns: EPOCH_NS + k * 100 * MS,
                    pose: p,
                })
                .unwrap();
            }
            let m = lattice_map(EPOCH_NS + k * 100 * MS, v, 12, 0.5, 0.0, |_, _| {
                (0.0, 1.0, 0.1)
            });
            f.push_map(&m, p).unwrap();
            while f.pop().is_some() {}
            if k >= 200 && k % 100 == 0 {
                peak_after_warmup.push((f.stats().live_blocks, f.stats().live_bytes));
            }
        }
        // Window 10 s of 1 s blocks and 3 s superblocks: at most 12 blocks + 5 superblocks +
        // the two open ones, however long the drive.
        let max_blocks = peak_after_warmup.iter().map(|x| x.0).max().unwrap();
        assert!(max_blocks <= 19, "{max_blocks} blocks held");
        let bytes: Vec<usize> = peak_after_warmup.iter().map(|x| x.1).collect();
        let (lo, hi) = (bytes.iter().min().unwrap(), bytes.iter().max().unwrap());
        assert!(*hi < 2 * *lo, "held bytes vary {lo} .. {hi}");
        assert_eq!(f.stats().labels, 1000 - f.pending.len() as u64);
    }
}
