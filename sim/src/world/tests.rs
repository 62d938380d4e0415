use super::tile::{Kind, TILE_SIZE};
use super::*;
use gridmap::{GridGeometry, MapFrame, PlanarPose};
use nalgebra::{Point2, Point3, Vector3};

fn world(s: &str) -> World {
    World::new(s.parse().unwrap())
}

/// A deterministic spray of rays around a point: a LiDAR-like fan plus steep ones.
fn fan(center: Point2<f64>, z: f64) -> Vec<Ray> {
    let mut rays = Vec::new();
    for a in 0..90 {
        let az = a as f64 * 4f64.to_radians();
        for el in [-30.0f64, -12.0, -5.0, -2.0, 0.0, 3.0, 15.0] {
            let el = el.to_radians();
            rays.push(Ray::new(
                Point3::new(center.x, center.y, z),
                Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
            ));
        }
    }
    rays
}

#[test]
fn world_ids_parse_and_fail_clearly() {
    let id: WorldId = "oak-savanna:42".parse().unwrap();
    assert_eq!(id, WorldId::new(Ecoregion::OakSavanna, 42));
    assert_eq!(id.to_string(), "oak-savanna:42");
    for e in Ecoregion::ALL {
        let id = WorldId::new(e, u64::MAX);
        assert_eq!(id.to_string().parse::<WorldId>().unwrap(), id);
        assert!(!e.description().is_empty());
    }
    let err = "tundra:1".parse::<WorldId>().unwrap_err();
    assert!(matches!(err, WorldError::UnknownEcoregion { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("oak-savanna, desert-canyon, pine-forest"),
        "{msg}"
    );
    assert!(matches!(
        "pine-forest:abc".parse::<WorldId>(),
        Err(WorldError::BadSeed { .. })
    ));
    assert!(matches!(
        "pine-forest:-3".parse::<WorldId>(),
        Err(WorldError::BadSeed { .. })
    ));
    assert!(matches!(
        "pine-forest".parse::<WorldId>(),
        Err(WorldError::BadId(_))
    ));
}

#[test]
fn same_id_same_world_different_seed_different_world() {
    let a = world("oak-savanna:11");
    // A tiny cache and reverse query order: tiles are generated, evicted and regenerated in
    // another order, and the results must still match bit for bit.
    let b = World::with_cache_capacity("oak-savanna:11".parse().unwrap(), 4);
    let c = world("oak-savanna:12");
    let pts: Vec<Point2<f64>> = (0..400)
        .map(|i| Point2::new(i as f64 * 1.37 - 150.0, (i * 7 % 400) as f64 * 0.91 - 120.0))
        .collect();
    let ha: Vec<f64> = pts.iter().map(|p| a.true_ground_height(p.x, p.y)).collect();
    let hb: Vec<f64> = pts
        .iter()
        .rev()
        .map(|p| b.true_ground_height(p.x, p.y))
        .collect();
    let hb: Vec<f64> = hb.into_iter().rev().collect();
    assert_eq!(ha, hb);
    let ca: Vec<_> = pts.iter().map(|p| a.true_class(p.x, p.y)).collect();
    let cb: Vec<_> = pts.iter().map(|p| b.true_class(p.x, p.y)).collect();
    assert_eq!(ca, cb);
    let hc: Vec<f64> = pts.iter().map(|p| c.true_ground_height(p.x, p.y)).collect();
    assert!(
        ha.iter()
            .zip(&hc)
            .filter(|(x, y)| (*x - *y).abs() > 0.01)
            .count()
            > 300
    );
    let z = a.true_ground_height(5.0, 5.0) + 2.0;
    let rays = fan(Point2::new(5.0, 5.0), z);
    let ra: Vec<_> = rays.iter().map(|r| a.cast(r, 1e-3, 150.0)).collect();
    let rb: Vec<_> = rays.iter().rev().map(|r| b.cast(r, 1e-3, 150.0)).collect();
    let rb: Vec<_> = rb.into_iter().rev().collect();
    assert_eq!(ra, rb);
    assert!(ra.iter().filter(|h| h.is_some()).count() > rays.len() / 2);
}

#[test]
fn heights_continuous_across_tile_borders_and_objects_shared() {
    let w = world("desert-canyon:3");
    let eps = 1e-9;
    for k in 0..256 {
        let y = k as f64 * 0.25 + 0.1;
        for x in [TILE_SIZE, 0.0, -TILE_SIZE] {
            let (l, r) = (
                w.true_ground_height(x - eps, y),
                w.true_ground_height(x + eps, y),
            );
            assert!((l - r).abs() < 1e-6, "x {x} y {y}: {l} vs {r}");
            let (d, u) = (
                w.true_ground_height(y, x - eps),
                w.true_ground_height(y, x + eps),
            );
            assert!((d - u).abs() < 1e-6);
        }
    }
    // Every object overlapping the border of tiles (0,0) and (1,0) is held by both.
    let (t0, t1) = (w.tile(0, 0), w.tile(1, 0));
    let crossing: Vec<_> = t0
        .objects
        .iter()
        .filter(|o| o.min[0] < TILE_SIZE && o.max[0] > TILE_SIZE)
        .collect();
    assert!(!crossing.is_empty());
    for o in &crossing {
        assert!(
            t1.objects
                .iter()
                .any(|p| p.min == o.min && p.max == o.max && p.kind == o.kind)
        );
        // And rays from either side hit it at the same distance as seen from its own tile.
        let cx = 0.5 * (o.min[0] + o.max[0]);
        let cy = 0.5 * (o.min[1] + o.max[1]);
        let z = o.top - 0.05;
        let r = Ray::new(Point3::new(cx, cy, z + 30.0), -Vector3::z());
        let hit = w.cast(&r, 0.0, 100.0).unwrap();
        assert!(hit.point.z > o.top - 0.2, "{:?} {hit:?}", o.kind);
    }
}

fn object_counts(w: &World) -> [usize; 6] {
    let mut n = [0usize; 6];
    for ty in 0..3 {
        for tx in 0..3 {
            for o in super::tile::generate_objects(&w.terrain, tx, ty) {
                n[o.kind as usize] += 1;
            }
        }
    }
    n
}

#[test]
fn ecoregions_have_distinct_statistics() {
    let oak = object_counts(&world("oak-savanna:5"));
    let desert = object_counts(&world("desert-canyon:5"));
    let pine = object_counts(&world("pine-forest:5"));
    let (trunk, rock, cactus, log) = (
        Kind::Trunk as usize,
        Kind::Rock as usize,
        Kind::Cactus as usize,
        Kind::Log as usize,
    );
    assert!(pine[trunk] > 3 * oak[trunk], "{pine:?} {oak:?}");
    assert!(oak[trunk] > desert[trunk], "{oak:?} {desert:?}");
    assert!(desert[rock] > 3 * oak[rock] && desert[rock] > 3 * pine[rock]);
    assert!(desert[cactus] > 10 && oak[cactus] == 0 && pine[cactus] == 0);
    assert!(pine[log] > oak[log] && desert[log] == 0);
    // Tall grass covers much more of the savanna than of the desert.
    let cover = |w: &World| {
        let mut n = 0;
        for i in 0..200 {
            for j in 0..200 {
                n += usize::from(w.tall_grass_height(i as f64 * 1.9, j as f64 * 1.9) > 0.3);
            }
        }
        n as f64 / 40_000.0
    };
    let (co, cd) = (
        cover(&world("oak-savanna:5")),
        cover(&world("desert-canyon:5")),
    );
    assert!(co > 0.1 && cd < 0.08 && co > 3.0 * cd, "{co} {cd}");
}

#[test]
fn downward_rays_hit_the_heightfield() {
    let w = world("oak-savanna:21");
    let mut checked = 0;
    for i in 0..2000 {
        let (x, y) = (
            i as f64 * 0.613 - 300.0,
            (i * 37 % 2000) as f64 * 0.29 - 250.0,
        );
        let r = Ray::new(Point3::new(x, y, 80.0), -Vector3::z());
        let Some(hit) = w.cast(&r, 0.0, 500.0) else {
            panic!("downward ray at ({x}, {y}) missed");
        };
        if matches!(
            hit.material.class,
            SemanticClass::Ground | SemanticClass::Grass | SemanticClass::Trail
        ) {
            assert!((hit.point.z - w.true_ground_height(x, y)).abs() < 0.01);
            assert!(hit.normal.z > 0.0 && (hit.normal.norm() - 1.0).abs() < 1e-9);
            checked += 1;
        }
    }
    assert!(checked > 800, "{checked}");
    // Oblique ground hits lie on the heightfield too.
    let p = Point2::new(40.0, -20.0);
    let mut oblique = 0;
    for r in fan(p, w.true_ground_height(p.x, p.y) + 2.0) {
        if let Some(h) = w.cast(&r, 1e-3, 200.0)
            && matches!(
                h.material.class,
                SemanticClass::Ground | SemanticClass::Grass | SemanticClass::Trail
            )
        {
            assert!((h.point.z - w.true_ground_height(h.point.x, h.point.y)).abs() < 0.01);
            oblique += 1;
        }
    }
    assert!(oblique > 50);
}

#[test]
fn upward_rays_see_the_sky() {
    let w = world("desert-canyon:2");
    let z = w.true_ground_height(0.0, 0.0) + 2.0;
    let up = Ray::new(Point3::new(0.5, 0.5, z), Vector3::new(0.3, 0.1, 1.0));
    // Unless it starts under a canopy, a steep upward ray leaves the world.
    if w.true_class(0.5, 0.5) != SemanticClass::TreeTrunk {
        assert!(w.cast(&up, 0.0, 1e9).is_none());
    }
    let above = Ray::new(
        Point3::new(0.0, 0.0, w.height_bounds().1 + 1.0),
        Vector3::x(),
    );
    assert!(w.cast(&above, 0.0, f64::INFINITY).is_none());
    let s = w.sky_radiance(&Vector3::z());
    assert!(s[2] > s[0]);
    assert!((w.sun_direction().norm() - 1.0).abs() < 1e-9 && w.sun_direction().z > 0.5);
}

#[test]
fn tall_grass_hides_the_ground() {
    let w = world("oak-savanna:8");
    // A spot deep in a tall-grass patch.
    let mut spot = None;
    'search: for i in 0..400 {
        for j in 0..400 {
            let (x, y) = (i as f64 * 0.5, j as f64 * 0.5);
            if w.tall_grass_height(x, y) > 0.5 && w.true_class(x, y) == SemanticClass::TallGrass {
                spot = Some((x, y));
                break 'search;
            }
        }
    }
    let (x, y) = spot.expect("no tall grass found");
    let ground = w.true_ground_height(x, y);
    let (mut grass, mut total) = (0, 0);
    for k in 0..200 {
        let (dx, dy) = ((k % 20) as f64 * 0.01, (k / 20) as f64 * 0.01);
        // 30° below the horizon from 2 m above the grass, ending at the spot.
        let dir = Vector3::new(30f64.to_radians().cos(), 0.0, -30f64.to_radians().sin());
        let target = Point3::new(x + dx, y + dy, ground);
        let r = Ray::new(target - dir * 6.0, dir);
        if let Some(h) = w.cast(&r, 0.0, 20.0) {
            total += 1;
            if h.material.class == SemanticClass::TallGrass {
                grass += 1;
                assert!(h.point.z > w.true_ground_height(h.point.x, h.point.y) + 0.05);
            }
        }
    }
    assert!(total > 150 && grass > total / 2, "{grass}/{total}");
}

#[test]
fn trunks_below_and_canopy_above_clearance() {
    let w = world("oak-savanna:4");
    let tile = w.tile(0, 0);
    let trunk = tile
        .objects
        .iter()
        .find(|o| {
            o.kind == Kind::Trunk
                && o.min[0] > 4.0
                && o.max[0] < 60.0
                && o.min[1] > 4.0
                && o.max[1] < 60.0
        })
        .copied()
        .or_else(|| {
            (1..6)
                .flat_map(|t| w.tile(t, 0).objects.clone())
                .find(|o| o.kind == Kind::Trunk)
        })
        .expect("no tree");
    let (cx, cy) = (
        0.5 * (trunk.min[0] + trunk.max[0]),
        0.5 * (trunk.min[1] + trunk.max[1]),
    );
    let g = trunk.ground_z;
    // 1 m above the ground, aimed at the trunk from 3 m away.
    let low = Ray::new(Point3::new(cx - 3.0, cy, g + 1.0), Vector3::x());
    let hit = w.cast(&low, 0.0, 10.0).unwrap();
    assert_eq!(hit.material.class, SemanticClass::TreeTrunk);
    // Into the canopy from above the clearance.
    let high = Ray::new(Point3::new(cx - 12.0, cy, g + 4.5), Vector3::x());
    let hit = w.cast(&high, 0.0, 20.0).unwrap();
    assert_eq!(hit.material.class, SemanticClass::Canopy, "{hit:?}");
    assert!(hit.point.z - g > 2.5);
    // Top-down truth: the trunk is a hard obstacle, the ground under the canopy is not canopy.
    assert_eq!(w.true_class(cx, cy), SemanticClass::TreeTrunk);
    let under = w.true_class(cx + 2.0, cy);
    assert!(
        under != SemanticClass::Canopy && under != SemanticClass::TreeTrunk,
        "{under:?}"
    );
}

#[test]
fn cache_stays_bounded_on_a_5km_drive() {
    let w = World::with_cache_capacity("pine-forest:9".parse().unwrap(), 40);
    let mut max_tiles = 0;
    for step in 0..100 {
        let x = step as f64 * 50.0;
        let z = w.true_ground_height(x, 0.0) + 2.0;
        for r in fan(Point2::new(x, 0.0), z).iter().step_by(5) {
            std::hint::black_box(w.cast(r, 1e-3, 150.0));
        }
        max_tiles = max_tiles.max(w.cache_stats().tiles);
    }
    let s = w.cache_stats();
    assert!(max_tiles <= 40, "{max_tiles}");
    assert!(s.generated > 60, "{s:?}");
    assert!(s.bytes < 40 * 600_000, "{s:?}");
}

#[test]
fn truth_map_layers() {
    let w = world("pine-forest:1");
    let c = Point2::new(30.0, 30.0);
    let z0 = w.true_ground_height(c.x, c.y);
    let g = GridGeometry::square(
        40.0,
        0.2,
        PlanarPose::new(c.x, c.y, z0, 0.0),
        MapFrame::YawFixed,
    )
    .unwrap();
    let m = w.truth_map(&g).unwrap();
    let elev = m.layer("elevation").unwrap();
    let class = m.layer("class").unwrap();
    let risk = m.layer("risk").unwrap();
    let (r, col) = (g.rows() / 2, g.cols() / 2);
    let p = g.cell_center_world(r, col);
    let i = g.index(r, col);
    assert!((f64::from(elev[i]) + z0 - w.true_ground_height(p.x, p.y)).abs() < 1e-4);
    assert_eq!(m.layer_info("elevation").unwrap().kind(), LayerKind::Height);
    assert!(risk.iter().all(|v| (0.0..=1.0).contains(v)));
    // Trunk cells are hazards; open ground mostly safe.
    let trunk = SemanticClass::TreeTrunk as u8 as f32;
    let trunk_risk: Vec<f32> = (0..g.len())
        .filter(|&i| class[i] == trunk)
        .map(|i| risk[i])
        .collect();
    assert!(!trunk_risk.is_empty());
    assert!(trunk_risk.iter().all(|&r| r > 0.7), "{trunk_risk:?}");
    let safe = risk.iter().filter(|&&r| r < 0.3).count() as f64 / risk.len() as f64;
    assert!(safe > 0.5, "{safe}");
}

use gridmap::LayerKind;

#[test]
fn trail_routes_follow_trails() {
    let w = world("oak-savanna:6");
    let a = w
        .route(RouteKind::Trail, Point2::new(10.0, 10.0), 0.3, 1500.0)
        .unwrap();
    let b = w
        .route(RouteKind::Trail, Point2::new(10.0, 10.0), 0.3, 1500.0)
        .unwrap();
    assert_eq!(a, b);
    let len: f64 = a.windows(2).map(|p| (p[1] - p[0]).norm()).sum();
    assert!((len - 1500.0).abs() < 1e-6, "{len}");
    assert!(a.windows(2).all(|p| (p[1] - p[0]).norm() <= 2.0 + 1e-9));
    let on_trail = a
        .iter()
        .filter(|p| w.true_class(p.x, p.y) == SemanticClass::Trail)
        .count();
    assert!(
        on_trail as f64 > 0.97 * a.len() as f64,
        "{on_trail}/{}",
        a.len()
    );
}

#[test]
fn cross_country_routes_avoid_hard_obstacles() {
    let w = world("pine-forest:2");
    let start = Point2::new(20.0, 20.0);
    let a = w.route(RouteKind::CrossCountry, start, 0.0, 250.0).unwrap();
    assert_eq!(
        a,
        w.route(RouteKind::CrossCountry, start, 0.0, 250.0).unwrap()
    );
    assert_eq!(a[0], start);
    let len: f64 = a.windows(2).map(|p| (p[1] - p[0]).norm()).sum();
    assert!((len - 250.0).abs() < 1e-6);
    // Along the route (after leaving the start), nothing hard within 0.5 m.
    for p in a.iter().skip(10) {
        for (dx, dy) in [(0.0, 0.0), (0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5)] {
            let c = w.true_class(p.x + dx, p.y + dy);
            let (hard, _) = class_obstacle_probabilities(c);
            assert!(hard < 0.5, "{c:?} at {p:?}");
        }
    }
    let end = a[a.len() - 1];
    assert!(end.x - start.x > 100.0, "{end:?}");
}

#[test]
fn top_down_png() {
    let w = world("desert-canyon:4");
    let route = w
        .route(RouteKind::Trail, Point2::new(0.0, 0.0), 0.0, 200.0)
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("top.png");
    render_top_down(&w, route[0], 120.0, 0.5, &route, &path).unwrap();
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
    let reader = dec.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (240, 240));
    assert!(render_top_down(&w, route[0], -1.0, 0.5, &route, &path).is_err());
}

#[test]
#[ignore = "writes pictures to RR_TOPDOWN_DIR for people to look at"]
fn write_top_down_pictures() {
    let Some(dir) = std::env::var_os("RR_TOPDOWN_DIR") else {
        return;
    };
    for eco in Ecoregion::ALL {
        let w = World::new(WorldId::new(eco, 7));
        let (p, yaw) = w.nearest_trail_point(Point2::new(0.0, 0.0), 0.0);
        let trail = w.route(RouteKind::Trail, p, yaw, 600.0).unwrap();
        let cc = w
            .route(RouteKind::CrossCountry, p, yaw + 1.2, 150.0)
            .unwrap();
        let path = std::path::Path::new(&dir).join(format!("{eco}.png"));
        let mut both = trail.clone();
        both.extend(cc.iter().rev());
        render_top_down(&w, p, 256.0, 0.5, &both, &path).unwrap();
    }
}

#[test]
fn occlusion_agrees_with_closest_hit() {
    // Shadow rays use the any-hit path; it must answer exactly as `cast(..).is_some()`,
    // including for rays that end inside the range of a hit and for short ranges.
    for id in ["oak-savanna:7", "pine-forest:3", "desert-canyon:1"] {
        let w = world(id);
        let z = w.true_ground_height(10.0, 20.0);
        let (mut hits, mut total) = (0, 0);
        for (k, r) in fan(Point2::new(10.0, 20.0), z + 1.5).iter().enumerate() {
            for t_max in [3.0, 40.0, 150.0] {
                let closest = w.cast(r, 1e-4, t_max).is_some();
                assert_eq!(
                    w.occluded(r, 1e-4, t_max),
                    closest,
                    "{id} ray {k} to {t_max} m"
                );
                hits += usize::from(closest);
                total += 1;
            }
        }
        assert!(hits > 0 && hits < total, "{id}: {hits} of {total}");
    }
}

#[test]
fn concurrent_first_use_generates_each_tile_once() {
    let w = world("oak-savanna:5");
    std::thread::scope(|s| {
        for _ in 0..4 {
            s.spawn(|| w.prefetch(Point2::new(0.0, 0.0), 100.0));
        }
    });
    let s = w.cache_stats();
    assert_eq!(s.generated as usize, s.tiles, "{s:?}");
}
