//! Privileged ground truth: top-down classes and the truth map (elevation, class, risk).

use gridmap::risk::{self, RiskConfig};
use gridmap::{GridGeometry, GridMap, LayerKind};

use super::tile::{Tile, column_priority};
use super::{World, WorldError};
use crate::scene::SemanticClass;

/// Tall grass this high or more counts as tall grass in the top-down truth, metres.
const TALL_GRASS_TRUTH_M: f64 = 0.3;

/// Hard- and soft-obstacle probabilities `(hard, soft)` of a semantic class, as the truth map
/// feeds them to [`gridmap::risk`]; X-Racer should map its semantic labels the same way.
pub fn class_obstacle_probabilities(class: SemanticClass) -> (f32, f32) {
    match class {
        SemanticClass::TreeTrunk
        | SemanticClass::Rock
        | SemanticClass::Cactus
        | SemanticClass::Log
        | SemanticClass::Cliff
        | SemanticClass::Vehicle => (1.0, 0.0),
        SemanticClass::Bush => (0.0, 1.0),
        // Tall grass is driven through, but hides what is underneath.
        SemanticClass::TallGrass => (0.0, 0.2),
        _ => (0.0, 0.0),
    }
}

/// Top-down truth class at a point of a tile (see [`World::true_class`]).
pub(crate) fn class_in_tile(tile: &Tile, x: f64, y: f64) -> SemanticClass {
    let ground = tile.ground(x, y);
    let mut best: Option<SemanticClass> = None;
    for o in tile.objects_near(x, y) {
        if x < o.min[0] || x > o.max[0] || y < o.min[1] || y > o.max[1] {
            continue;
        }
        if let Some(c) = o.column_class(x, y, ground)
            && best.is_none_or(|b| column_priority(c) > column_priority(b))
        {
            best = Some(c);
        }
    }
    if let Some(c) = best {
        return c;
    }
    if tile.grass(x, y) >= TALL_GRASS_TRUTH_M {
        return SemanticClass::TallGrass;
    }
    SemanticClass::from_label(tile.ground_class(x, y)).unwrap_or(SemanticClass::Ground)
}

impl World {
    /// The truth map on `geometry` with the default [`RiskConfig`]: layers `elevation`
    /// (ground height relative to `geometry.center().z`, [`LayerKind::Height`]), `class` (the
    /// [`World::true_class`] label as f32), `risk` (the CVaR wheel risk of [`gridmap::risk`] from
    /// the true elevation and the class-derived obstacle probabilities) and `hazard` (1 where the
    /// risk reaches the fatal threshold, else 0).
    pub fn truth_map(&self, geometry: &GridGeometry) -> Result<GridMap, WorldError> {
        self.truth_map_with(geometry, &RiskConfig::default())
    }

    /// [`World::truth_map`] with an explicit risk configuration.
    pub fn truth_map_with(
        &self,
        geometry: &GridGeometry,
        cfg: &RiskConfig,
    ) -> Result<GridMap, WorldError> {
        let (elev, class) = self.sample_truth(geometry);
        let z0 = geometry.center().z;
        let n = geometry.len();
        let mut hard = vec![0f32; n];
        let mut soft = vec![0f32; n];
        for (i, &c) in class.iter().enumerate() {
            let c = SemanticClass::from_label(c).unwrap_or(SemanticClass::Ground);
            (hard[i], soft[i]) = class_obstacle_probabilities(c);
        }
        let elevation: Vec<f32> = elev.iter().map(|&h| (h - z0) as f32).collect();
        let layers = risk::compute(
            &elevation,
            geometry.rows(),
            geometry.cols(),
            geometry.resolution(),
            Some(&hard),
            Some(&soft),
            cfg,
        )?;
        let hazard: Vec<f32> = layers
            .hazard_mask(cfg.fatal_risk)
            .into_iter()
            .map(|h| if h { 1.0 } else { 0.0 })
            .collect();
        let mut map = GridMap::new(*geometry, 0);
        map.add_layer_data("elevation", LayerKind::Height, elevation)?;
        map.add_layer_data(
            "class",
            LayerKind::Scalar,
            class.iter().map(|&c| f32::from(c)).collect(),
        )?;
        map.add_layer_data("risk", LayerKind::Scalar, layers.wheel)?;
        map.add_layer_data("hazard", LayerKind::Scalar, hazard)?;
        Ok(map)
    }

    /// Absolute ground heights and class labels at the cell centres of a grid.
    pub(crate) fn sample_truth(&self, geometry: &GridGeometry) -> (Vec<f64>, Vec<u8>) {
        let n = geometry.len();
        let mut elev = vec![0f64; n];
        let mut class = vec![0u8; n];
        let mut cached: Option<((i32, i32), std::sync::Arc<Tile>)> = None;
        for r in 0..geometry.rows() {
            for c in 0..geometry.cols() {
                let p = geometry.cell_center_world(r, c);
                let key = Tile::key_of(p.x, p.y);
                let tile = match &cached {
                    Some((k, t)) if *k == key => t.clone(),
                    _ => {
                        let t = self.tile(key.0, key.1);
                        cached = Some((key, t.clone()));
                        t
                    }
                };
                let i = geometry.index(r, c);
                elev[i] = tile.ground(p.x, p.y);
                class[i] = class_in_tile(&tile, p.x, p.y) as u8;
            }
        }
        (elev, class)
    }
}
