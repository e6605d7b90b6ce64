//! Themes: turn a route and a seed into a [`Scene`] (ground paint, objects, sky).
//!
//! Objects are placed by rejection sampling against the road raster, so nothing stands on the
//! road, its shoulders or sidewalks, whatever the shape of the loop.

use crate::render::{Atmosphere, GroundStyle, Material, Prim, RoadRaster, Scene, HILL_BINS};
use crate::track::{Path2, RoadTrack, Trail3, GATE_HALF_OPENING, ROAD_HALF_WIDTH};
use glam::{Vec2, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::TAU;

/// Visual theme of a built-in simulator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Theme {
    Rural,
    Urban,
    Park,
    City,
}

impl Theme {
    pub fn as_str(self) -> &'static str {
        match self {
            Theme::Rural => "rural",
            Theme::Urban => "urban",
            Theme::Park => "park",
            Theme::City => "city",
        }
    }

    pub fn parse(s: &str) -> Option<Theme> {
        match s {
            "rural" => Some(Theme::Rural),
            "urban" => Some(Theme::Urban),
            "park" => Some(Theme::Park),
            "city" => Some(Theme::City),
            _ => None,
        }
    }
}

/// Band of the road raster: wider than anything painted beside a road (city sidewalks end at 9 m).
const RASTER_BAND: f32 = 16.0;

fn hill_table(rng: &mut ChaCha8Rng) -> Vec<f32> {
    let waves: Vec<(f32, f32, f32)> = [2.0f32, 3.0, 5.0, 8.0, 13.0, 21.0]
        .iter()
        .map(|&k| {
            (
                k,
                rng.gen_range(0.4..1.0) * 0.03 / k.sqrt(),
                rng.gen_range(0.0..TAU),
            )
        })
        .collect();
    (0..HILL_BINS)
        .map(|i| {
            let az = -std::f32::consts::PI + TAU * (i as f32 + 0.5) / HILL_BINS as f32;
            let e = 0.035
                + waves
                    .iter()
                    .map(|&(k, a, p)| a * (k * az + p).sin())
                    .sum::<f32>();
            e.max(0.006)
        })
        .collect()
}

fn jitter(rng: &mut ChaCha8Rng, c: Vec3, amount: f32) -> Vec3 {
    c * (1.0 + rng.gen_range(-amount..amount))
}

/// Raster offset at a point, |d| (large far from the path).
fn offset_at(raster: &RoadRaster, p: Vec2) -> f32 {
    raster.sample(p.x, p.y).0.abs()
}

fn bbox(path: &Path2, margin: f32) -> (Vec2, Vec2) {
    let (mut lo, mut hi) = (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN));
    for p in path.points() {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    (lo - Vec2::splat(margin), hi + Vec2::splat(margin))
}

fn push_tree(prims: &mut Vec<Prim>, rng: &mut ChaCha8Rng, p: Vec2, scale: f32) {
    let bark = jitter(rng, Vec3::new(0.36, 0.25, 0.16), 0.15);
    if rng.gen_bool(0.6) {
        let trunk_h = rng.gen_range(2.0..3.5) * scale;
        let r = rng.gen_range(1.8..3.0) * scale;
        prims.push(Prim::cylinder(
            p,
            0.25 * scale,
            0.0,
            trunk_h + 0.5 * r,
            bark,
        ));
        let leaf = jitter(rng, Vec3::new(0.20, 0.42, 0.14), 0.2);
        prims.push(Prim::sphere(p.extend(trunk_h + 0.7 * r), r, leaf));
    } else {
        let h = rng.gen_range(5.0..9.0) * scale;
        let r = rng.gen_range(1.4..2.4) * scale;
        prims.push(Prim::cylinder(p, 0.2 * scale, 0.0, 1.5 * scale, bark));
        let leaf = jitter(rng, Vec3::new(0.12, 0.32, 0.16), 0.2);
        prims.push(Prim::cone(p, r, 1.2 * scale, 1.2 * scale + h, leaf));
    }
}

/// Trees scattered over the region around `path`, keeping `clear` metres from its axis.
fn scatter_trees(
    prims: &mut Vec<Prim>,
    rng: &mut ChaCha8Rng,
    raster: &RoadRaster,
    path: &Path2,
    area_per_tree: f32,
    clear: f32,
    avoid: &[(Vec2, f32)],
) {
    let (lo, hi) = bbox(path, 70.0);
    let n = ((hi - lo).x * (hi - lo).y / area_per_tree) as usize;
    for _ in 0..n {
        let p = Vec2::new(rng.gen_range(lo.x..hi.x), rng.gen_range(lo.y..hi.y));
        if offset_at(raster, p) < clear || avoid.iter().any(|(c, r)| p.distance(*c) < r + 3.0) {
            continue;
        }
        let scale = rng.gen_range(0.8..1.3);
        push_tree(prims, rng, p, scale);
    }
}

/// Box-shaped buildings in rows along both sides of `path`, their fronts `front` metres from
/// its axis, rejected where any corner would come closer than `front - 0.5`.
#[allow(clippy::too_many_arguments)]
fn building_rows(
    prims: &mut Vec<Prim>,
    rng: &mut ChaCha8Rng,
    raster: &RoadRaster,
    path: &Path2,
    front: f32,
    heights: (f32, f32),
    rows: usize,
    palette: &[Vec3],
) {
    let l = path.length();
    for side in [-1.0f32, 1.0] {
        for row in 0..rows {
            let mut s = rng.gen_range(0.0..10.0);
            while s < l - 10.0 {
                let width = rng.gen_range(9.0..18.0);
                let depth = rng.gen_range(9.0..16.0);
                let gap = rng.gen_range(2.0..7.0);
                let sc = s + 0.5 * width;
                let p = path.point_at(sc);
                let h = path.heading_at(sc);
                // side +1 = left of travel.
                let left = Vec2::new(-h.sin(), h.cos()) * side;
                let setback = front + rng.gen_range(0.5..3.0) + row as f32 * 20.0;
                let c = p + left * (setback + 0.5 * depth);
                let height = rng.gen_range(heights.0..heights.1) * (1.0 + 0.4 * row as f32);
                let along = Vec2::new(h.cos(), h.sin());
                let ok = [
                    (-1.0f32, -1.0f32),
                    (-1.0, 1.0),
                    (1.0, -1.0),
                    (1.0, 1.0),
                    (0.0, 0.0),
                ]
                .iter()
                .all(|&(a, b)| {
                    let q = c + along * (a * 0.5 * width) + left * (b * 0.5 * depth);
                    offset_at(raster, q) > front - 0.5
                });
                if ok {
                    let base = palette[rng.gen_range(0..palette.len())];
                    let colour = jitter(rng, base, 0.08);
                    prims.push(Prim::boxed(
                        c.extend(0.5 * height),
                        Vec3::new(0.5 * width, 0.5 * depth, 0.5 * height),
                        h,
                        colour,
                        Material::Building,
                    ));
                }
                s += width + gap;
            }
        }
    }
}

/// Street lights on both sides of `path` every `spacing` metres at `offset` from its axis.
fn street_lights(prims: &mut Vec<Prim>, path: &Path2, offset: f32, spacing: f32, height: f32) {
    let grey = Vec3::new(0.35, 0.36, 0.38);
    let n = (path.length() / spacing) as usize;
    for i in 0..n {
        for side in [-1.0f32, 1.0] {
            let s = (i as f32 + if side > 0.0 { 0.0 } else { 0.5 }) * spacing;
            let p = path.point_at(s);
            let h = path.heading_at(s);
            let left = Vec2::new(-h.sin(), h.cos()) * side;
            let base = p + left * offset;
            prims.push(Prim::cylinder(base, 0.12, 0.0, height, grey));
            let arm = base - left * 0.9;
            prims.push(Prim::boxed(
                arm.extend(height - 0.1),
                Vec3::new(0.08, 0.9, 0.08),
                h,
                grey,
                Material::Plain,
            ));
        }
    }
}

const BUILDING_PALETTE: [Vec3; 6] = [
    Vec3::new(0.72, 0.66, 0.56),
    Vec3::new(0.62, 0.34, 0.26),
    Vec3::new(0.70, 0.70, 0.72),
    Vec3::new(0.55, 0.58, 0.62),
    Vec3::new(0.80, 0.76, 0.64),
    Vec3::new(0.46, 0.40, 0.36),
];

/// Trees in pits on the sidewalk, between the street lights, on either side.
fn sidewalk_trees(prims: &mut Vec<Prim>, rng: &mut ChaCha8Rng, path: &Path2) {
    let n = (path.length() / 30.0) as usize;
    for i in 0..n {
        if rng.gen_bool(0.6) {
            let s = i as f32 * 30.0 + 15.0;
            let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            let h = path.heading_at(s);
            let p =
                path.point_at(s) + Vec2::new(-h.sin(), h.cos()) * side * (ROAD_HALF_WIDTH + 2.0);
            let leaf = jitter(rng, Vec3::new(0.22, 0.42, 0.16), 0.15);
            prims.push(Prim::cylinder(
                p,
                0.18,
                0.0,
                3.0,
                Vec3::new(0.33, 0.24, 0.16),
            ));
            prims.push(Prim::sphere(p.extend(4.2), 1.7, leaf));
        }
    }
}

/// Post-and-rail fences along some stretches: strong lateral cues near the road.
fn fences(prims: &mut Vec<Prim>, rng: &mut ChaCha8Rng, path: &Path2) {
    let post = Vec3::new(0.45, 0.36, 0.26);
    let l = path.length();
    let mut s = 0.0;
    while s < l - 4.0 {
        let run = rng.gen_range(40.0..120.0);
        let fenced = rng.gen_bool(0.5);
        let side = if rng.gen_bool(0.5) { 1.0f32 } else { -1.0 };
        let end = (s + run).min(l - 4.0);
        if fenced {
            let mut q = s;
            while q < end {
                let h = path.heading_at(q);
                let left = Vec2::new(-h.sin(), h.cos()) * side;
                let p = path.point_at(q) + left * (ROAD_HALF_WIDTH + 2.5);
                prims.push(Prim::cylinder(p, 0.08, 0.0, 1.1, post));
                let mid = path.point_at(q + 2.0) + left * (ROAD_HALF_WIDTH + 2.5);
                let hm = path.heading_at(q + 2.0);
                prims.push(Prim::boxed(
                    mid.extend(0.85),
                    Vec3::new(2.0, 0.04, 0.06),
                    hm,
                    post,
                    Material::Plain,
                ));
                q += 4.0;
            }
        }
        s = end + rng.gen_range(10.0..40.0);
    }
}

/// Scene of a ground-vehicle road in `theme` (rural or urban).
pub fn ground_scene(track: &RoadTrack, theme: Theme, seed: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5343_454e_4547);
    let raster = RoadRaster::build(&track.centre, RASTER_BAND, 1.0);
    let mut prims = Vec::new();
    let path = &track.centre;
    match theme {
        Theme::Urban => {
            let front = ROAD_HALF_WIDTH + 3.0;
            building_rows(
                &mut prims,
                &mut rng,
                &raster,
                path,
                front + 0.5,
                (6.0, 24.0),
                2,
                &BUILDING_PALETTE,
            );
            street_lights(&mut prims, path, ROAD_HALF_WIDTH + 0.6, 30.0, 6.5);
            sidewalk_trees(&mut prims, &mut rng, path);
            let atmosphere = Atmosphere {
                zenith: Vec3::new(0.42, 0.55, 0.75),
                horizon: Vec3::new(0.78, 0.78, 0.78),
                fog_far: 150.0,
                sun: Vec3::new(0.5, 0.35, 0.8).normalize(),
                hills: None,
                hill_colour: Vec3::ZERO,
            };
            Scene::new(
                GroundStyle::Urban,
                Some(raster),
                prims,
                Vec::new(),
                atmosphere,
            )
        }
        _ => {
            scatter_trees(
                &mut prims,
                &mut rng,
                &raster,
                path,
                160.0,
                ROAD_HALF_WIDTH + 4.5,
                &[],
            );
            fences(&mut prims, &mut rng, path);
            let atmosphere = Atmosphere {
                zenith: Vec3::new(0.30, 0.50, 0.85),
                horizon: Vec3::new(0.75, 0.82, 0.90),
                fog_far: 160.0,
                sun: Vec3::new(0.4, 0.3, 0.85).normalize(),
                hills: Some(hill_table(&mut rng)),
                hill_colour: Vec3::new(0.30, 0.42, 0.30),
            };
            Scene::new(
                GroundStyle::Rural,
                Some(raster),
                prims,
                Vec::new(),
                atmosphere,
            )
        }
    }
}

/// Gate frames (four bars) with two support posts to the ground.
fn push_gates(prims: &mut Vec<Prim>, trail: &Trail3) {
    let frame = Vec3::new(0.95, 0.35, 0.08);
    let post = Vec3::new(0.40, 0.40, 0.42);
    let w = GATE_HALF_OPENING;
    let bar = 0.25;
    for g in &trail.gates {
        let (s, c) = g.heading.sin_cos();
        let left = Vec2::new(-s, c);
        let base = g.centre.truncate();
        let z = g.centre.z;
        // Bars: local x along the trail, y across it.
        prims.push(Prim::boxed(
            (base).extend(z + w + bar),
            Vec3::new(bar, w + 2.0 * bar, bar),
            g.heading,
            frame,
            Material::Plain,
        ));
        prims.push(Prim::boxed(
            (base).extend(z - w - bar),
            Vec3::new(bar, w + 2.0 * bar, bar),
            g.heading,
            frame,
            Material::Plain,
        ));
        for side in [-1.0f32, 1.0] {
            let p = base + left * side * (w + bar);
            prims.push(Prim::boxed(
                p.extend(z),
                Vec3::new(bar, bar, w),
                g.heading,
                frame,
                Material::Plain,
            ));
            prims.push(Prim::cylinder(p, 0.12, 0.0, z - w - 2.0 * bar, post));
        }
    }
}

/// Length of one straight piece of the trail's rails, metres.
const RAIL_PIECE: f32 = 3.0;
/// Lateral and vertical offsets of the two rails from the trail, metres.
const RAIL_LATERAL: f32 = 1.5;
const RAIL_DROP: f32 = 0.6;
const RAIL_HALF_THICKNESS: f32 = 0.08;

/// Two thin rails flanking the trail just below it, like the edges of a road in the air.
/// Without them nothing near the vehicle shows where the trail runs (the gates are 45 m apart
/// and the ground path is beyond the lower image edge from altitude), so neither the expert's
/// action nor a 0.5 m offset of a camera shows in the images, and a flying policy has
/// nothing to learn from. (Beads every 4 m were tried first: too small at 96×32 for a policy
/// to tell the cameras apart.)
fn push_trail_rails(prims: &mut Vec<Prim>, trail: &Trail3) {
    let colour = Vec3::new(0.98, 0.86, 0.18);
    let half = Vec3::new(
        0.5 * RAIL_PIECE + RAIL_HALF_THICKNESS,
        RAIL_HALF_THICKNESS,
        RAIL_HALF_THICKNESS,
    );
    let n = (trail.path.length() / RAIL_PIECE).floor() as usize;
    for k in 0..n {
        let s = (k as f32 + 0.5) * RAIL_PIECE;
        let h = trail.path.heading_at(s);
        let left = Vec2::new(-h.sin(), h.cos());
        let c = trail.path.point_at(s);
        let z = trail.z_at(s) - RAIL_DROP;
        for side in [-1.0f32, 1.0] {
            prims.push(Prim::boxed(
                (c + left * side * RAIL_LATERAL).extend(z),
                half,
                h,
                colour,
                Material::Plain,
            ));
        }
    }
}

/// Scene of a flying trail in `theme` (park or city).
pub fn flying_scene(trail: &Trail3, theme: Theme, seed: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x464c_5953_4345);
    let path = &trail.path;
    let raster = RoadRaster::build(path, RASTER_BAND, 1.0);
    let mut prims = Vec::new();
    push_gates(&mut prims, trail);
    push_trail_rails(&mut prims, trail);
    match theme {
        Theme::City => {
            building_rows(
                &mut prims,
                &mut rng,
                &raster,
                path,
                10.0,
                (18.0, 45.0),
                2,
                &BUILDING_PALETTE,
            );
            street_lights(&mut prims, path, 6.6, 35.0, 7.0);
            let atmosphere = Atmosphere {
                zenith: Vec3::new(0.40, 0.54, 0.76),
                horizon: Vec3::new(0.80, 0.80, 0.80),
                fog_far: 200.0,
                sun: Vec3::new(0.5, 0.35, 0.8).normalize(),
                hills: None,
                hill_colour: Vec3::ZERO,
            };
            Scene::new(
                GroundStyle::City,
                Some(raster),
                prims,
                Vec::new(),
                atmosphere,
            )
        }
        _ => {
            let (lo, hi) = bbox(path, 40.0);
            let mut ponds = Vec::new();
            for _ in 0..40 {
                if ponds.len() >= 3 {
                    break;
                }
                let r = rng.gen_range(8.0..20.0);
                let c = Vec2::new(rng.gen_range(lo.x..hi.x), rng.gen_range(lo.y..hi.y));
                if offset_at(&raster, c) > r + 6.0
                    && ponds
                        .iter()
                        .all(|(q, rq): &(Vec2, f32)| q.distance(c) > r + rq + 5.0)
                {
                    // The raster only sees 16 m: also keep ponds off the trail beyond its band.
                    let pr = path.project(c);
                    if pr.lateral.abs() > r + 6.0 {
                        ponds.push((c, r));
                    }
                }
            }
            scatter_trees(&mut prims, &mut rng, &raster, path, 300.0, 8.0, &ponds);
            let atmosphere = Atmosphere {
                zenith: Vec3::new(0.28, 0.48, 0.86),
                horizon: Vec3::new(0.74, 0.82, 0.90),
                fog_far: 200.0,
                sun: Vec3::new(0.4, 0.3, 0.85).normalize(),
                hills: Some(hill_table(&mut rng)),
                hill_colour: Vec3::new(0.28, 0.40, 0.30),
            };
            Scene::new(GroundStyle::Park, Some(raster), prims, ponds, atmosphere)
        }
    }
}
