//! Ecoregions and the statistics each one draws its worlds from.

/// A family of procedural worlds with its own relief, vegetation and trail statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Ecoregion {
    /// Rolling hills, dry grass, scattered oaks and dirt roads (like the paper's Paso Robles).
    OakSavanna,
    /// Washes, ditches, drop-offs and cliffs, rocks, cacti and sparse scrub.
    DesertCanyon,
    /// Dense trunks, canopy to drive under, fallen logs and narrow trails.
    PineForest,
}

impl Ecoregion {
    /// Every ecoregion, in listing order.
    pub const ALL: [Ecoregion; 3] = [
        Ecoregion::OakSavanna,
        Ecoregion::DesertCanyon,
        Ecoregion::PineForest,
    ];

    /// The name used in world ids, e.g. `oak-savanna`.
    pub fn name(self) -> &'static str {
        match self {
            Ecoregion::OakSavanna => "oak-savanna",
            Ecoregion::DesertCanyon => "desert-canyon",
            Ecoregion::PineForest => "pine-forest",
        }
    }

    /// One-line description for listings.
    pub fn description(self) -> &'static str {
        match self {
            Ecoregion::OakSavanna => {
                "rolling hills, dry grass and tall-grass patches, scattered oaks, dirt roads"
            }
            Ecoregion::DesertCanyon => {
                "washes, ditches, cliffs and drop-offs, rocks, cacti, sparse scrub, sandy tracks"
            }
            Ecoregion::PineForest => {
                "steeper hills, dense pine trunks under a high canopy, fallen logs, narrow trails"
            }
        }
    }

    /// The ecoregion of a name, if any.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.name() == name)
    }

    pub(crate) fn params(self) -> &'static EcoParams {
        match self {
            Ecoregion::OakSavanna => &OAK,
            Ecoregion::DesertCanyon => &DESERT,
            Ecoregion::PineForest => &PINE,
        }
    }
}

impl std::fmt::Display for Ecoregion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// (min, max) of a uniformly drawn quantity.
pub(crate) type Range = (f64, f64);

/// The statistics of one ecoregion. Densities are per hectare; lengths in metres.
#[derive(Debug)]
pub(crate) struct EcoParams {
    /// Amplitude and wavelength of the smooth large-scale relief that roads follow.
    pub base_amp: f64,
    pub base_wavelength: f64,
    /// Amplitude and wavelength of medium relief (removed on roads).
    pub detail_amp: f64,
    pub detail_wavelength: f64,
    /// Amplitude of 3 m-wavelength surface roughness.
    pub micro_amp: f64,
    /// Ditches (negative obstacles): depth, width, noise wavelength, share of the area masked in.
    pub ditch_depth: f64,
    pub ditch_width: f64,
    pub ditch_wavelength: f64,
    pub ditch_cover: f64,
    /// Washes: wide flat-bottomed channels.
    pub wash_depth: f64,
    pub wash_width: f64,
    /// Terraces: step height of the cliff bands (0 = none) and share of the area terraced.
    pub terrace_step: f64,
    pub terrace_cover: f64,
    /// Trail lattice spacing, half-width of the driveable surface, share of north-south links.
    pub trail_spacing: f64,
    pub trail_half_width: f64,
    pub trail_link_p: f64,
    /// Trees.
    pub trees_per_ha: f64,
    pub tree_clumping: f64,
    pub trunk_radius: Range,
    pub canopy_base: Range,
    pub canopy_radius: Range,
    /// Pines get a second, smaller canopy sphere on top.
    pub conical: bool,
    pub rocks_per_ha: f64,
    pub rock_radius: Range,
    pub cacti_per_ha: f64,
    pub cactus_height: Range,
    pub bushes_per_ha: f64,
    pub bush_radius: Range,
    pub logs_per_ha: f64,
    pub log_length: Range,
    /// Share of the area covered by tall grass, and its height.
    pub tall_grass_cover: f64,
    pub tall_grass_height: Range,
    /// Share of the ground drawn as short grass.
    pub short_grass_cover: f64,
    /// Linear albedos.
    pub ground_rgb: [f32; 3],
    pub grass_rgb: [f32; 3],
    pub trail_rgb: [f32; 3],
    pub cliff_rgb: [f32; 3],
    pub tall_grass_rgb: [f32; 3],
    pub bush_rgb: [f32; 3],
    pub canopy_rgb: [f32; 3],
    pub trunk_rgb: [f32; 3],
    pub rock_rgb: [f32; 3],
    /// Sun elevation above the horizon, degrees.
    pub sun_elevation_deg: f64,
}

static OAK: EcoParams = EcoParams {
    base_amp: 10.0,
    base_wavelength: 320.0,
    detail_amp: 2.5,
    detail_wavelength: 70.0,
    micro_amp: 0.04,
    ditch_depth: 0.8,
    ditch_width: 1.6,
    ditch_wavelength: 120.0,
    ditch_cover: 0.25,
    wash_depth: 0.0,
    wash_width: 0.0,
    terrace_step: 0.0,
    terrace_cover: 0.0,
    trail_spacing: 180.0,
    trail_half_width: 2.2,
    trail_link_p: 0.55,
    trees_per_ha: 7.0,
    tree_clumping: 0.6,
    trunk_radius: (0.25, 0.55),
    canopy_base: (2.6, 3.4),
    canopy_radius: (3.0, 5.5),
    conical: false,
    rocks_per_ha: 4.0,
    rock_radius: (0.25, 0.8),
    cacti_per_ha: 0.0,
    cactus_height: (0.0, 0.0),
    bushes_per_ha: 10.0,
    bush_radius: (0.5, 1.2),
    logs_per_ha: 0.6,
    log_length: (3.0, 6.0),
    tall_grass_cover: 0.22,
    tall_grass_height: (0.6, 1.0),
    short_grass_cover: 0.75,
    ground_rgb: [0.36, 0.27, 0.17],
    grass_rgb: [0.55, 0.46, 0.25],
    trail_rgb: [0.50, 0.40, 0.28],
    cliff_rgb: [0.42, 0.35, 0.27],
    tall_grass_rgb: [0.62, 0.52, 0.28],
    bush_rgb: [0.16, 0.22, 0.08],
    canopy_rgb: [0.12, 0.20, 0.07],
    trunk_rgb: [0.20, 0.15, 0.11],
    rock_rgb: [0.45, 0.43, 0.40],
    sun_elevation_deg: 48.0,
};

static DESERT: EcoParams = EcoParams {
    base_amp: 12.0,
    base_wavelength: 400.0,
    detail_amp: 1.5,
    detail_wavelength: 60.0,
    micro_amp: 0.05,
    ditch_depth: 0.9,
    ditch_width: 1.8,
    ditch_wavelength: 90.0,
    ditch_cover: 0.45,
    wash_depth: 1.6,
    wash_width: 9.0,
    terrace_step: 4.0,
    terrace_cover: 0.45,
    trail_spacing: 220.0,
    trail_half_width: 2.0,
    trail_link_p: 0.45,
    trees_per_ha: 0.3,
    tree_clumping: 0.2,
    trunk_radius: (0.2, 0.35),
    canopy_base: (2.5, 3.0),
    canopy_radius: (1.5, 2.5),
    conical: false,
    rocks_per_ha: 45.0,
    rock_radius: (0.2, 1.2),
    cacti_per_ha: 14.0,
    cactus_height: (1.2, 4.0),
    bushes_per_ha: 25.0,
    bush_radius: (0.3, 0.8),
    logs_per_ha: 0.0,
    log_length: (0.0, 0.0),
    tall_grass_cover: 0.03,
    tall_grass_height: (0.4, 0.7),
    short_grass_cover: 0.1,
    ground_rgb: [0.62, 0.45, 0.30],
    grass_rgb: [0.60, 0.52, 0.33],
    trail_rgb: [0.70, 0.58, 0.42],
    cliff_rgb: [0.55, 0.32, 0.20],
    tall_grass_rgb: [0.63, 0.55, 0.34],
    bush_rgb: [0.30, 0.32, 0.18],
    canopy_rgb: [0.25, 0.30, 0.14],
    trunk_rgb: [0.28, 0.22, 0.16],
    rock_rgb: [0.50, 0.38, 0.30],
    sun_elevation_deg: 58.0,
};

static PINE: EcoParams = EcoParams {
    base_amp: 16.0,
    base_wavelength: 300.0,
    detail_amp: 3.5,
    detail_wavelength: 60.0,
    micro_amp: 0.06,
    ditch_depth: 0.7,
    ditch_width: 1.4,
    ditch_wavelength: 110.0,
    ditch_cover: 0.2,
    wash_depth: 0.0,
    wash_width: 0.0,
    terrace_step: 0.0,
    terrace_cover: 0.0,
    trail_spacing: 150.0,
    trail_half_width: 1.6,
    trail_link_p: 0.6,
    trees_per_ha: 140.0,
    tree_clumping: 0.3,
    trunk_radius: (0.18, 0.45),
    canopy_base: (4.5, 9.0),
    canopy_radius: (2.0, 3.5),
    conical: true,
    rocks_per_ha: 6.0,
    rock_radius: (0.25, 0.9),
    cacti_per_ha: 0.0,
    cactus_height: (0.0, 0.0),
    bushes_per_ha: 30.0,
    bush_radius: (0.4, 1.0),
    logs_per_ha: 12.0,
    log_length: (3.0, 8.0),
    tall_grass_cover: 0.08,
    tall_grass_height: (0.5, 0.9),
    short_grass_cover: 0.35,
    ground_rgb: [0.22, 0.17, 0.11],
    grass_rgb: [0.20, 0.28, 0.10],
    trail_rgb: [0.35, 0.28, 0.20],
    cliff_rgb: [0.30, 0.28, 0.25],
    tall_grass_rgb: [0.24, 0.34, 0.12],
    bush_rgb: [0.10, 0.20, 0.06],
    canopy_rgb: [0.05, 0.14, 0.05],
    trunk_rgb: [0.22, 0.14, 0.09],
    rock_rgb: [0.40, 0.40, 0.38],
    sun_elevation_deg: 40.0,
};
