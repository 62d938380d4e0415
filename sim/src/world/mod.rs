//! Procedural, seeded off-road worlds.
//!
//! A world is named `<ecoregion>:<seed>` ([`WorldId`]) and is a pure function of that id: the
//! terrain, trails and objects derive from hashes of (seed, coordinates), so two [`World`]s with
//! the same id are identical bit for bit, whatever order tiles are generated in and whatever
//! threads cast rays. The world is generated lazily in 64 m tiles held in a bounded cache
//! (least recently used tiles are dropped and regenerated on demand), so memory does not grow
//! with the length of a drive.
//!
//! Each tile holds a 0.5 m height grid (triangulated: every cell is split along its
//! (0,0)–(1,1) diagonal, so the ground is exactly piecewise planar), a tall-grass height grid, a
//! ground-class grid, a max-height pyramid (4 m blocks, 16 m super-blocks, the tile) for
//! empty-space skipping and the objects overlapping it binned on the 4 m blocks (objects across a
//! tile border are stored in every tile they touch).
//!
//! Ground truth ([`World::true_ground_height`], [`World::true_class`], [`World::truth_map`])
//! uses the same triangulated heights the rays see and the shared risk definition
//! [`gridmap::risk`], so X-Racer's perception error can be told apart from its risk model.

mod eco;
mod noise;
mod render;
mod route;
mod terrain;
mod tile;
mod trace;
mod truth;

use std::collections::{HashMap, HashSet};
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, RwLock};

use nalgebra::{Point3, Vector3};

pub use eco::Ecoregion;
pub use render::render_top_down;
pub use route::RouteKind;
pub use tile::{CELL as HEIGHT_GRID_SPACING, TILE_SIZE};
pub use trace::MAX_RAY_LENGTH;
pub use truth::class_obstacle_probabilities;

use crate::scene::{Material, Ray, Scene, SemanticClass};
use noise::value;
use terrain::Terrain;
use tile::{Kind, Object, Tile};

/// Errors from naming, querying and rendering worlds.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The id has no `:` between ecoregion and seed.
    #[error("bad world id `{0}`: expected `<ecoregion>:<seed>`, e.g. `oak-savanna:42`")]
    BadId(String),
    /// The ecoregion part names no ecoregion.
    #[error("unknown ecoregion `{name}`; valid ecoregions are {valid}")]
    UnknownEcoregion {
        /// The name given.
        name: String,
        /// The valid names, comma-separated.
        valid: String,
    },
    /// The seed part is not an unsigned 64-bit integer.
    #[error("bad seed `{seed}` in world id: {reason}")]
    BadSeed {
        /// The seed text given.
        seed: String,
        /// Why it does not parse.
        reason: String,
    },
    /// A route request that cannot be planned.
    #[error("cannot plan route: {0}")]
    Route(String),
    /// An invalid argument (size, resolution, length).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Building the truth map failed.
    #[error(transparent)]
    Grid(#[from] gridmap::GridError),
    /// The risk computation failed.
    #[error(transparent)]
    Risk(#[from] gridmap::risk::RiskError),
    /// Writing an image failed.
    #[error("cannot write image {path}: {reason}")]
    Image {
        /// Destination.
        path: String,
        /// Cause.
        reason: String,
    },
}

/// The name of a world: ecoregion plus seed, written `<ecoregion>:<seed>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WorldId {
    /// The ecoregion the world is drawn from.
    pub ecoregion: Ecoregion,
    /// The seed.
    pub seed: u64,
}

impl WorldId {
    /// A world id from its parts.
    pub fn new(ecoregion: Ecoregion, seed: u64) -> Self {
        Self { ecoregion, seed }
    }
}

impl std::fmt::Display for WorldId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.ecoregion.name(), self.seed)
    }
}

impl FromStr for WorldId {
    type Err = WorldError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (eco, seed) = s
            .trim()
            .split_once(':')
            .ok_or_else(|| WorldError::BadId(s.to_string()))?;
        let ecoregion =
            Ecoregion::from_name(eco.trim()).ok_or_else(|| WorldError::UnknownEcoregion {
                name: eco.to_string(),
                valid: Ecoregion::ALL
                    .iter()
                    .map(|e| e.name())
                    .collect::<Vec<_>>()
                    .join(", "),
            })?;
        let seed = seed
            .trim()
            .parse::<u64>()
            .map_err(|e| WorldError::BadSeed {
                seed: seed.to_string(),
                reason: format!("{e}; a seed is an integer from 0 to {}", u64::MAX),
            })?;
        Ok(Self { ecoregion, seed })
    }
}

/// Counters of the tile cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheStats {
    /// Tiles held now.
    pub tiles: usize,
    /// Most tiles ever held at once.
    pub capacity: usize,
    /// Approximate heap bytes of the held tiles.
    pub bytes: usize,
    /// Tiles generated since the world was created (regenerations included).
    pub generated: u64,
}

/// A one-multiply hasher for tile keys: the cache is looked up several times per ray, and
/// SipHash's DoS resistance buys nothing for keys the process makes itself.
#[derive(Default, Clone, Copy)]
struct KeyHash(u64);

impl std::hash::Hasher for KeyHash {
    fn finish(&self) -> u64 {
        self.0
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ u64::from(b)).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        }
    }

    fn write_i32(&mut self, v: i32) {
        self.0 = (self.0.rotate_left(32) ^ u64::from(v as u32)).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

type KeyHasher = std::hash::BuildHasherDefault<KeyHash>;

struct CacheEntry {
    tile: Arc<Tile>,
    stamp: AtomicU64,
}

/// Bounded tile cache: readers share a read lock and mark entries with the current epoch; an
/// insert beyond capacity drops the entry with the oldest mark (ties by tile key).
struct TileCache {
    map: RwLock<HashMap<(i32, i32), CacheEntry, KeyHasher>>,
    /// Tiles being generated now. Both casting threads tend to reach a new tile together; the
    /// later one waits on `generated_cv` instead of generating the same tile a second time.
    pending: Mutex<HashSet<(i32, i32), KeyHasher>>,
    generated_cv: Condvar,
    epoch: AtomicU64,
    generated: AtomicU64,
    capacity: usize,
}

/// Default number of cached tiles: a 200 m ray range needs about 50 tiles around the vehicle.
pub const DEFAULT_CACHE_TILES: usize = 160;

/// Source of [`World::uid`].
static NEXT_WORLD_UID: AtomicU64 = AtomicU64::new(1);

/// Tiles each thread keeps at hand, in front of the shared cache.
const LOCAL_TILES: usize = 8;

/// A thread's most recently used tiles. Casting threads cross a few tiles per ray; going to the
/// shared cache for each crossing (a read lock, a hash lookup and an `Arc` clone, all on cache
/// lines the other cores write too) cost a fifth of the simulator's time.
pub(crate) struct LocalTiles {
    entries: Vec<LocalTile>,
    clock: u64,
    /// Index of the entry returned last: consecutive lookups mostly ask for the same tile.
    last: usize,
}

/// One entry of [`LocalTiles`].
struct LocalTile {
    world: u64,
    key: (i32, i32),
    tile: Arc<Tile>,
    /// Shared-cache epoch when this tile was last touched there.
    epoch: u64,
    /// Local clock at the last use.
    used: u64,
}

thread_local! {
    static LOCAL: std::cell::RefCell<LocalTiles> = const {
        std::cell::RefCell::new(LocalTiles { entries: Vec::new(), clock: 0, last: 0 })
    };
}

impl LocalTiles {
    /// The tile `key` of `world`, from this thread's entries or else the shared cache.
    #[inline]
    pub(crate) fn get(&mut self, world: &World, key: (i32, i32)) -> &Tile {
        // Inline fast path for a tile held here with nothing to report to the shared cache: the
        // call and the bookkeeping of the general path cost more than the lookup itself.
        let epoch = world.cache.epoch.load(Ordering::Relaxed);
        let is = |e: &LocalTile| e.key == key && e.world == world.uid;
        let found = match self.entries.get(self.last) {
            Some(e) if is(e) => Some(self.last),
            _ => self.entries.iter().position(is),
        };
        if let Some(i) = found
            && self.entries[i].epoch == epoch
        {
            self.clock += 1;
            let clock = self.clock;
            self.last = i;
            let e = &mut self.entries[i];
            e.used = clock;
            return &e.tile;
        }
        self.get_slow(world, key)
    }

    /// [`Self::get`] for a tile not held here, or held since before the shared cache changed.
    #[inline(never)]
    fn get_slow(&mut self, world: &World, key: (i32, i32)) -> &Tile {
        self.clock += 1;
        let clock = self.clock;
        let epoch = world.cache.epoch.load(Ordering::Relaxed);
        let is = |e: &LocalTile| e.key == key && e.world == world.uid;
        let found = match self.entries.get(self.last) {
            Some(e) if is(e) => Some(self.last),
            _ => self.entries.iter().position(is),
        };
        let i = match found {
            Some(i) => {
                let e = &mut self.entries[i];
                if e.epoch != epoch {
                    // Keep the shared cache's recency right for tiles used only from here.
                    world.touch(key);
                    e.epoch = epoch;
                }
                e.used = clock;
                i
            }
            None => {
                let entry = LocalTile {
                    world: world.uid,
                    key,
                    tile: world.tile(key.0, key.1),
                    epoch,
                    used: clock,
                };
                if self.entries.len() < LOCAL_TILES {
                    self.entries.push(entry);
                    self.entries.len() - 1
                } else {
                    let (i, _) = self
                        .entries
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, e)| e.used)
                        .unwrap_or((0, &self.entries[0]));
                    self.entries[i] = entry;
                    i
                }
            }
        };
        self.last = i;
        &self.entries[i].tile
    }
}

/// A procedural world: terrain, trails, vegetation and rocks, lazily generated and cached.
pub struct World {
    id: WorldId,
    /// Process-unique number telling this world's entries apart in the per-thread tile caches.
    uid: u64,
    pub(crate) terrain: Terrain,
    cache: TileCache,
    pub(crate) z_bounds: (f64, f64),
    sun: Vector3<f64>,
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World")
            .field("id", &self.id.to_string())
            .field("cache", &self.cache_stats())
            .finish()
    }
}

impl World {
    /// The world named `id`, with the default tile cache.
    pub fn new(id: WorldId) -> Self {
        Self::with_cache_capacity(id, DEFAULT_CACHE_TILES)
    }

    /// The world named `id`, keeping at most `tiles` tiles (at least 4) in memory.
    pub fn with_cache_capacity(id: WorldId, tiles: usize) -> Self {
        let terrain = Terrain::new(id.ecoregion, id.seed);
        let (lo, hi) = terrain.height_bounds();
        let p = terrain.p;
        let tree_top = p.canopy_base.1 + p.canopy_radius.1 * 2.6;
        let above = tree_top
            .max(p.cactus_height.1)
            .max(p.tall_grass_height.1)
            .max(p.rock_radius.1 * 2.0)
            .max(p.bush_radius.1 * 2.0);
        let az = noise::unit(noise::hash(terrain.seed, &[999])) * std::f64::consts::TAU;
        let el = p.sun_elevation_deg.to_radians();
        let sun = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        Self {
            id,
            uid: NEXT_WORLD_UID.fetch_add(1, Ordering::Relaxed),
            terrain,
            cache: TileCache {
                map: RwLock::new(HashMap::default()),
                pending: Mutex::new(HashSet::default()),
                generated_cv: Condvar::new(),
                epoch: AtomicU64::new(1),
                generated: AtomicU64::new(0),
                capacity: tiles.max(4),
            },
            z_bounds: (lo - 1.0, hi + above + 1.0),
            sun,
        }
    }

    /// This world's id.
    pub fn id(&self) -> WorldId {
        self.id
    }

    /// Bounds `(min, max)` on the height of anything in the world, metres.
    pub fn height_bounds(&self) -> (f64, f64) {
        self.z_bounds
    }

    /// Tile-cache counters.
    pub fn cache_stats(&self) -> CacheStats {
        let map = self
            .cache
            .map
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        CacheStats {
            tiles: map.len(),
            capacity: self.cache.capacity,
            bytes: map.values().map(|e| e.tile.heap_bytes()).sum(),
            generated: self.cache.generated.load(Ordering::Relaxed),
        }
    }

    /// The tile `key` if it is in the shared cache, marked as used now.
    fn cached(&self, key: (i32, i32)) -> Option<Arc<Tile>> {
        let map = self
            .cache
            .map
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let e = map.get(&key)?;
        let now = self.cache.epoch.load(Ordering::Relaxed);
        if e.stamp.load(Ordering::Relaxed) != now {
            e.stamp.store(now, Ordering::Relaxed);
        }
        Some(e.tile.clone())
    }

    /// The cached tile `(tx, ty)`, generated on a miss.
    pub(crate) fn tile(&self, tx: i32, ty: i32) -> Arc<Tile> {
        let key = (tx, ty);
        if let Some(tile) = self.cached(key) {
            return tile;
        }
        // Claim the key, or wait for the thread generating it. The claim is checked against
        // the map again under the `pending` lock, since the generator inserts before releasing.
        {
            let mut pending = self
                .cache
                .pending
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            loop {
                if let Some(tile) = self.cached(key) {
                    return tile;
                }
                if pending.insert(key) {
                    break;
                }
                pending = self
                    .cache
                    .generated_cv
                    .wait(pending)
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
            }
        }
        // Releases the claim (and wakes the waiters) even if generation panics.
        struct Claim<'a>(&'a TileCache, (i32, i32));
        impl Drop for Claim<'_> {
            fn drop(&mut self) {
                self.0
                    .pending
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .remove(&self.1);
                self.0.generated_cv.notify_all();
            }
        }
        let _claim = Claim(&self.cache, key);
        // Generate outside the map's lock, so other threads keep casting into cached tiles.
        let tile = Arc::new(Tile::generate(&self.terrain, tx, ty));
        self.cache.generated.fetch_add(1, Ordering::Relaxed);
        let mut map = self
            .cache
            .map
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(e) = map.get(&key) {
            return e.tile.clone();
        }
        while map.len() >= self.cache.capacity {
            let victim = map
                .iter()
                .map(|(k, e)| (e.stamp.load(Ordering::Relaxed), *k))
                .min();
            match victim {
                Some((_, k)) => {
                    map.remove(&k);
                }
                None => break,
            }
        }
        let now = self.cache.epoch.fetch_add(1, Ordering::Relaxed) + 1;
        map.insert(
            key,
            CacheEntry {
                tile: tile.clone(),
                stamp: AtomicU64::new(now),
            },
        );
        tile
    }

    /// Marks tile `key` as used now in the shared cache, if it is there.
    fn touch(&self, key: (i32, i32)) {
        let map = self
            .cache
            .map
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(e) = map.get(&key) {
            e.stamp
                .store(self.cache.epoch.load(Ordering::Relaxed), Ordering::Relaxed);
        }
    }

    /// The tile containing `(x, y)`.
    pub(crate) fn tile_at(&self, x: f64, y: f64) -> Arc<Tile> {
        let (tx, ty) = Tile::key_of(x, y);
        self.tile(tx, ty)
    }

    /// Generates (or touches) every tile within `radius_m` of `center`, e.g. before a drive
    /// starts; returns the number of tiles visited. Tiles beyond the cache capacity are dropped
    /// again, least recently used first.
    pub fn prefetch(&self, center: nalgebra::Point2<f64>, radius_m: f64) -> usize {
        let r = radius_m.clamp(0.0, MAX_RAY_LENGTH);
        let (t0x, t0y) = Tile::key_of(center.x - r, center.y - r);
        let (t1x, t1y) = Tile::key_of(center.x + r, center.y + r);
        let mut n = 0;
        for ty in t0y..=t1y {
            for tx in t0x..=t1x {
                self.tile(tx, ty);
                n += 1;
            }
        }
        n
    }

    /// Height of the ground surface (under vegetation, without objects) at `(x, y)`, metres.
    pub fn true_ground_height(&self, x: f64, y: f64) -> f64 {
        self.tile_at(x, y).ground(x, y)
    }

    /// Height of tall grass above the ground at `(x, y)` (0 where there is none), metres.
    pub fn tall_grass_height(&self, x: f64, y: f64) -> f64 {
        self.tile_at(x, y).grass(x, y)
    }

    /// Top-down semantic class at `(x, y)` of the tallest thing that matters for driving: hard
    /// obstacles (trunks and the tree below 2.5 m, cacti, logs, rocks), then bushes, then tall
    /// grass, then the ground's own class (trail, cliff, grass, ground). Canopy above 2.5 m is
    /// ignored, since the vehicle drives underneath.
    pub fn true_class(&self, x: f64, y: f64) -> SemanticClass {
        let tile = self.tile_at(x, y);
        truth::class_in_tile(&tile, x, y)
    }

    fn palette(&self, class: SemanticClass) -> ([f32; 3], f32, f32) {
        let p = self.terrain.p;
        // (albedo, reflectivity, texture amplitude)
        match class {
            SemanticClass::Trail => (p.trail_rgb, 0.35, 0.25),
            SemanticClass::Grass => (p.grass_rgb, 0.25, 0.4),
            SemanticClass::TallGrass => (p.tall_grass_rgb, 0.2, 0.45),
            SemanticClass::Cliff => (p.cliff_rgb, 0.4, 0.5),
            SemanticClass::Bush => (p.bush_rgb, 0.2, 0.5),
            SemanticClass::Rock => (p.rock_rgb, 0.45, 0.35),
            SemanticClass::TreeTrunk => (p.trunk_rgb, 0.25, 0.4),
            SemanticClass::Canopy => (p.canopy_rgb, 0.15, 0.5),
            SemanticClass::Cactus => ([0.16, 0.26, 0.12], 0.3, 0.3),
            SemanticClass::Log => (p.trunk_rgb, 0.3, 0.4),
            _ => (p.ground_rgb, 0.3, 0.35),
        }
    }

    /// Procedural colour texture in [-1, 1] at a point (two octaves of value noise).
    fn texture(&self, a: f64, b: f64) -> f32 {
        let s = self.terrain.seed;
        0.6 * value(s ^ 0x51, a * 1.4, b * 1.4) + 0.4 * value(s ^ 0x52, a * 6.0, b * 6.0)
    }

    pub(crate) fn ground_material(&self, class: SemanticClass, p: &Point3<f64>) -> Material {
        let (rgb, reflectivity, amp) = self.palette(class);
        let tex = if class == SemanticClass::Cliff {
            // Strata: bands along height.
            0.7 * value(self.terrain.seed ^ 0x53, p.z * 2.5, (p.x + p.y) * 0.05)
                + 0.3 * self.texture(p.x, p.y)
        } else {
            self.texture(p.x, p.y)
        };
        textured(class, rgb, reflectivity, amp, tex)
    }

    fn object_material(&self, o: &Object, p: &Point3<f64>) -> Material {
        let class = o.class_at(p.z);
        let (base, reflectivity, amp) = self.palette(class);
        let rgb = if class == SemanticClass::TreeTrunk && o.kind == Kind::Canopy {
            // Low branches of a canopy keep the leaf colour.
            o.albedo
        } else if class == SemanticClass::Canopy && o.kind == Kind::Trunk {
            base
        } else {
            o.albedo
        };
        let tex = self.texture(p.x + 0.7 * p.z, p.y - 0.7 * p.z);
        textured(class, rgb, reflectivity, amp, tex)
    }
}

fn textured(
    class: SemanticClass,
    rgb: [f32; 3],
    reflectivity: f32,
    amp: f32,
    tex: f32,
) -> Material {
    let k = 1.0 + amp * tex;
    Material {
        class,
        albedo: [
            (rgb[0] * k).clamp(0.0, 1.0),
            (rgb[1] * k).clamp(0.0, 1.0),
            (rgb[2] * k).clamp(0.0, 1.0),
        ],
        reflectivity: (reflectivity * (1.0 + 0.3 * tex)).clamp(0.0, 1.0),
        texture: amp,
    }
}

/// Runs `f` with this thread's tile cache.
#[inline]
fn with_local<R>(f: impl FnOnce(&mut LocalTiles) -> R) -> R {
    LOCAL.with(|cell| match cell.try_borrow_mut() {
        Ok(mut local) => f(&mut local),
        // Only reachable if casting ever re-entered itself; a private cache keeps it correct.
        Err(_) => f(&mut LocalTiles {
            entries: Vec::new(),
            clock: 0,
            last: 0,
        }),
    })
}

impl Scene for World {
    fn cast(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<crate::scene::Hit> {
        with_local(|local| {
            let (t, n, s, key) = self.trace(local, ray, t_min, t_max)?;
            Some(self.shade(ray, t, n, s, local.get(self, key)))
        })
    }

    fn occluded(&self, ray: &Ray, t_min: f64, t_max: f64) -> bool {
        with_local(|local| self.trace_any(local, ray, t_min, t_max))
    }

    fn sun_direction(&self) -> Vector3<f64> {
        self.sun
    }

    fn sky_radiance(&self, dir: &Vector3<f64>) -> [f32; 3] {
        let d = dir.normalize();
        let up = d.z.max(0.0) as f32;
        let k = up.sqrt();
        let horizon = [0.78f32, 0.82, 0.88];
        let zenith = [0.22f32, 0.42, 0.85];
        let glow = (d.dot(&self.sun).max(0.0) as f32).powi(48) * 1.5;
        let below = if d.z < 0.0 { 0.6 } else { 1.0 };
        [
            (horizon[0] + (zenith[0] - horizon[0]) * k + glow) * below,
            (horizon[1] + (zenith[1] - horizon[1]) * k + glow * 0.95) * below,
            (horizon[2] + (zenith[2] - horizon[2]) * k + glow * 0.85) * below,
        ]
    }
}

#[cfg(test)]
mod tests;
