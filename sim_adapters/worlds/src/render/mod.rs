//! Deterministic software ray caster for the built-in simulators.
//!
//! One primary ray per pixel, no recursion: a ground plane (z = 0) with procedural textures looked
//! up through a precomputed road raster (O(1) per pixel), primitives (boxes rotated about z,
//! vertical cylinders and cones, spheres) binned per frame into screen tiles nearest first and
//! tested up to the ground hit or the fog distance, Lambert shading, distance fog, a sky gradient
//! and distant hills as an azimuth → elevation table.
//!
//! Everything is f32 and every pixel depends only on the scene and its own ray, so a frame is
//! byte-identical whatever the number of threads or the order rows are rendered in.

mod bins;
mod camera;
mod prims;
mod raster;

pub use camera::{render_rig, render_rig_some, Camera, VehiclePose};
pub use prims::{Material, Prim, Shape};
pub use raster::RoadRaster;

use crate::track::ROAD_HALF_WIDTH;
use bins::{Aabb, Candidate};
use glam::{Vec2, Vec3};
use std::f32::consts::{FRAC_PI_2, PI, TAU};

/// Lateral offset reported for points outside the road raster's band.
pub const FAR_OFFSET: f32 = 1.0e4;
const EPS: f32 = 1e-3;

/// How the ground plane is painted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GroundStyle {
    /// Two-lane road with gravel shoulders through grass.
    Rural,
    /// Two-lane road with kerbs, sidewalks and paved lots.
    Urban,
    /// Grass with a dirt path under the trail and ponds.
    Park,
    /// A wide street under the trail, sidewalks and concrete plazas.
    City,
}

/// Sky, fog and light.
#[derive(Clone, Debug)]
pub struct Atmosphere {
    pub zenith: Vec3,
    pub horizon: Vec3,
    /// Distance at which everything has faded into the horizon colour.
    pub fog_far: f32,
    /// Unit vector towards the sun.
    pub sun: Vec3,
    /// Elevation (as the z of a unit direction) of the distant hills by azimuth, if any.
    pub hills: Option<Vec<f32>>,
    pub hill_colour: Vec3,
}

/// Everything a camera can see.
#[derive(Clone, Debug)]
pub struct Scene {
    pub style: GroundStyle,
    pub raster: Option<RoadRaster>,
    pub prims: Vec<Prim>,
    pub ponds: Vec<(Vec2, f32)>,
    pub atmosphere: Atmosphere,
    /// Each primitive's bounding box, for the frames' bins.
    boxes: Vec<Aabb>,
    inv_fog: f32,
}

#[inline]
fn hash2(ix: i32, iy: i32, seed: u32) -> f32 {
    let mut h = (ix as u32).wrapping_mul(0x8da6_b343)
        ^ (iy as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// floor without a libm call (x86-64 without SSE4.1 has no rounding instruction); valid for
/// |x| < 2³¹, far beyond any scene.
#[inline]
fn ifloor(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x {
        i - 1
    } else {
        i
    }
}

#[inline]
fn ffloor(x: f32) -> f32 {
    ifloor(x) as f32
}

#[inline]
fn fract(x: f32) -> f32 {
    x - ffloor(x)
}

/// atan2 to about 2e-4 rad (hill bins are 3e-3 rad wide), cheaper than libm's.
#[inline]
fn fast_atan2(y: f32, x: f32) -> f32 {
    let ax = x.abs();
    let ay = y.abs();
    let mx = ax.max(ay);
    if mx == 0.0 {
        return 0.0;
    }
    let a = ax.min(ay) / mx;
    let s = a * a;
    let mut r = ((-0.046_496_475 * s + 0.159_314_22) * s - 0.327_622_76) * s * a + a;
    if ay > ax {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        -r
    } else {
        r
    }
}

/// Number of azimuth bins of a hill table.
pub const HILL_BINS: usize = 2048;

const WHITE: Vec3 = Vec3::new(0.88, 0.88, 0.84);

impl Scene {
    pub fn new(
        style: GroundStyle,
        raster: Option<RoadRaster>,
        prims: Vec<Prim>,
        ponds: Vec<(Vec2, f32)>,
        atmosphere: Atmosphere,
    ) -> Self {
        let boxes = prims.iter().map(Aabb::of).collect();
        let inv_fog = 1.0 / atmosphere.fog_far;
        Scene {
            style,
            raster,
            prims,
            ponds,
            atmosphere,
            boxes,
            inv_fog,
        }
    }

    /// How far primitives are looked for: those beyond 85 % of the fog distance are over 94 %
    /// fog, invisible in 8-bit colour next to the fogged ground.
    #[inline]
    fn prim_reach(&self) -> f32 {
        0.85 * self.atmosphere.fog_far
    }

    /// Colour of the ground at (x, y) seen from distance `t`.
    #[inline]
    fn ground(&self, x: f32, y: f32, t: f32) -> Vec3 {
        let spot = self.raster.as_ref().and_then(|r| r.locate(x, y));
        let ad = spot.map_or(FAR_OFFSET, |p| p.offset()).abs();
        // The arclength and the coarse patches only where a texture uses them: most ground
        // pixels need neither.
        let s = || spot.map_or(0.0, |p| p.arclength());
        let patch = || hash2(ifloor(x * 0.2), ifloor(y * 0.2), 11) - 0.5;
        // Fine texture fades with distance: it would only alias into flicker far away.
        let fine_amp = (1.0 - t * (1.0 / 40.0)).max(0.0);
        let fine = (hash2(ifloor(x * 2.0), ifloor(y * 2.0), 7) - 0.5) * fine_amp;
        let grass = |shade: f32| {
            let patch = patch();
            Vec3::new(0.30 + 0.06 * patch, 0.48 + 0.07 * patch, 0.18) * (1.0 + 0.18 * fine + shade)
        };
        let asphalt =
            |base: f32| Vec3::splat(base * (1.0 + 0.12 * fine)) * Vec3::new(1.0, 1.0, 1.06);
        let lanes = |half: f32, base: f32| {
            let centre_dash = ad < 0.08 && fract(s() * (1.0 / 9.0)) < 0.34;
            let edge = ad > half - 0.35 && ad < half - 0.2;
            if centre_dash || edge {
                WHITE
            } else {
                asphalt(base)
            }
        };
        match self.style {
            GroundStyle::Rural => {
                if ad < ROAD_HALF_WIDTH {
                    lanes(ROAD_HALF_WIDTH, 0.34)
                } else if ad < ROAD_HALF_WIDTH + 0.8 {
                    Vec3::new(0.55, 0.50, 0.40) * (1.0 + 0.2 * fine)
                } else {
                    grass(0.0)
                }
            }
            GroundStyle::Urban => {
                if ad < ROAD_HALF_WIDTH {
                    lanes(ROAD_HALF_WIDTH, 0.27)
                } else if ad < ROAD_HALF_WIDTH + 0.25 {
                    Vec3::splat(0.78)
                } else if ad < ROAD_HALF_WIDTH + 3.0 {
                    let joint = fract(s() * (1.0 / 1.5)) < 0.06 || fract(ad * (1.0 / 1.5)) < 0.06;
                    Vec3::new(0.63, 0.61, 0.58) * if joint { 0.8 } else { 1.0 + 0.1 * fine }
                } else {
                    Vec3::new(0.45, 0.45, 0.46) * (1.0 + 0.25 * patch() + 0.1 * fine)
                }
            }
            GroundStyle::Park => {
                for &(c, r) in &self.ponds {
                    if (Vec2::new(x, y) - c).length_squared() < r * r {
                        return Vec3::new(0.20, 0.34, 0.52) * (1.0 + 0.05 * fine);
                    }
                }
                if ad < 1.3 {
                    Vec3::new(0.56, 0.45, 0.30) * (1.0 + 0.2 * fine)
                } else {
                    grass(0.0)
                }
            }
            GroundStyle::City => {
                const HALF: f32 = 6.0;
                if ad < HALF {
                    lanes(HALF, 0.28)
                } else if ad < HALF + 3.0 {
                    Vec3::new(0.63, 0.61, 0.58) * (1.0 + 0.1 * fine)
                } else {
                    let joint = fract(x * 0.25) < 0.03 || fract(y * 0.25) < 0.03;
                    Vec3::new(0.52, 0.51, 0.49) * if joint { 0.82 } else { 1.0 + 0.15 * patch() }
                }
            }
        }
    }

    #[inline]
    fn sky(&self, d: Vec3) -> Vec3 {
        let a = &self.atmosphere;
        if let Some(h) = &a.hills {
            if d.z < 0.12 {
                let az = fast_atan2(d.y, d.x);
                let idx = (((az + PI) * (HILL_BINS as f32 / TAU)) as usize).min(HILL_BINS - 1);
                let e = h[idx];
                if d.z < e {
                    // Lower on the hill = further into the haze.
                    let k = 0.25 + 0.45 * (1.0 - d.z.max(0.0) / e);
                    return a.hill_colour.lerp(a.horizon, k);
                }
            }
        }
        let k = (d.z * 2.5).clamp(0.0, 1.0).sqrt();
        a.horizon.lerp(a.zenith, k)
    }

    #[inline]
    fn shade_prim(&self, k: u32, p: Vec3, n: Vec3) -> Vec3 {
        let prim = &self.prims[k as usize];
        let lam = 0.5 + 0.55 * n.dot(self.atmosphere.sun).max(0.0);
        let base = match prim.material {
            Material::Plain => prim.colour,
            Material::Foliage => {
                let h = hash2(
                    ifloor(p.x * 1.5),
                    ifloor(p.y * 1.5),
                    ifloor(p.z * 1.5) as u32,
                );
                prim.colour * (0.82 + 0.36 * h)
            }
            Material::Building => match prim.shape {
                Shape::Box {
                    centre,
                    half,
                    cos,
                    sin,
                } if n.z.abs() < 0.5 => {
                    let q = p - centre;
                    let along = if (n.x * cos + n.y * sin).abs() > 0.5 {
                        -sin * q.x + cos * q.y
                    } else {
                        cos * q.x + sin * q.y
                    };
                    let z = p.z;
                    let top = centre.z + half.z;
                    let win = z > 1.5
                        && z < top - 0.8
                        && fract(z * (1.0 / 3.2)) > 0.35
                        && fract(z * (1.0 / 3.2)) < 0.8
                        && fract((along + 50.0) * (1.0 / 2.6)) > 0.25
                        && fract((along + 50.0) * (1.0 / 2.6)) < 0.75;
                    if win {
                        Vec3::new(0.22, 0.27, 0.36)
                    } else {
                        prim.colour
                    }
                }
                _ => prim.colour * 0.8,
            },
        };
        base * lam
    }

    #[inline]
    fn fog(&self, c: Vec3, t: f32) -> Vec3 {
        let x = (t * self.inv_fog).min(1.0);
        let f = x * x * (3.0 - 2.0 * x);
        c.lerp(self.atmosphere.horizon, f)
    }

    /// Where the ray `o + t·d` meets the ground, and how far primitives are looked for.
    #[inline]
    fn ground_and_limit(&self, o: Vec3, d: Vec3) -> (f32, f32) {
        let t_ground = if d.z < -1e-6 {
            -o.z / d.z
        } else {
            f32::INFINITY
        };
        (t_ground, t_ground.min(self.prim_reach()))
    }

    /// Nearest primitive hit before `t_max` among a tile's candidates (nearest first) for the
    /// ray through pixel (`col`, `row`): (t, normal, primitive index).
    #[inline]
    fn nearest(
        &self,
        o: Vec3,
        d: Vec3,
        cands: &[Candidate],
        (col, row): (usize, usize),
        t_max: f32,
    ) -> Option<(f32, Vec3, u32)> {
        let (col, row) = (col as u16, row as u16);
        let mut best = t_max;
        let mut hit = None;
        for c in cands {
            if c.t_near >= best {
                break;
            }
            if col < c.c0 || col > c.c1 || row < c.r0 || row > c.r1 {
                continue;
            }
            if let Some((t, n)) = self.prims[c.k as usize].intersect_from(&c.prep, o, d, best) {
                best = t;
                hit = Some((n, c.k));
            }
        }
        hit.map(|(n, k)| (best, n, k))
    }

    /// Colour seen along the unit ray `o + t·d` through pixel `px`, given its tile's candidates.
    #[inline]
    fn trace(&self, o: Vec3, d: Vec3, cands: &[Candidate], px: (usize, usize)) -> Vec3 {
        let far = self.atmosphere.fog_far;
        let (t_ground, t_lim) = self.ground_and_limit(o, d);
        if let Some((t, n, k)) = self.nearest(o, d, cands, px, t_lim) {
            let p = o + d * t;
            self.fog(self.shade_prim(k, p, n), t)
        } else if t_ground < far {
            let p = o + d * t_ground;
            self.fog(self.ground(p.x, p.y, t_ground), t_ground)
        } else if d.z < 0.0 {
            self.atmosphere.horizon
        } else {
            self.sky(d)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridge::wire::Pose;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn plain_scene(prims: Vec<Prim>) -> Scene {
        Scene::new(
            GroundStyle::Rural,
            None,
            prims,
            Vec::new(),
            Atmosphere {
                zenith: Vec3::new(0.3, 0.5, 0.9),
                horizon: Vec3::new(0.8, 0.85, 0.9),
                fog_far: 500.0,
                sun: Vec3::new(0.3, 0.2, 0.9).normalize(),
                hills: None,
                hill_colour: Vec3::ZERO,
            },
        )
    }

    #[test]
    fn projection_matches_ray_directions() {
        let pose = Pose {
            position: [1.0, 0.25, 1.4],
            yaw: 0.1,
            pitch: 0.1,
            roll: 0.0,
        };
        let cam = Camera::new(pose, 65.0, 200, 66);
        let vp = VehiclePose {
            position: Vec3::new(10.0, -5.0, 0.0),
            yaw: 0.7,
        };
        let o = cam.origin(&vp);
        let (s, c) = vp.yaw.sin_cos();
        for &(r, col) in &[(0usize, 0usize), (33, 100), (65, 199), (10, 150)] {
            let b = cam.dirs[r * 200 + col];
            let d = Vec3::new(c * b.x - s * b.y, s * b.x + c * b.y, b.z);
            let (pc, pr) = cam.project(&vp, o + d * 17.0).expect("in front");
            assert!((pc - (col as f32 + 0.5)).abs() < 1e-3, "{pc} vs {col}");
            assert!((pr - (r as f32 + 0.5)).abs() < 1e-3, "{pr} vs {r}");
        }
        // A point straight ahead of an unpitched camera lands in the image centre.
        let cam0 = Camera::new(
            Pose {
                position: [0.0, 0.0, 2.0],
                ..Pose::default()
            },
            60.0,
            200,
            66,
        );
        let vp0 = VehiclePose {
            position: Vec3::ZERO,
            yaw: 0.0,
        };
        let (pc, pr) = cam0
            .project(&vp0, Vec3::new(20.0, 0.0, 2.0))
            .expect("in front");
        assert!((pc - 100.0).abs() < 1e-3 && (pr - 33.0).abs() < 1e-3);
        // 30° left (half the hfov) is the left image border.
        let p = Vec3::new(20.0, 20.0 * (30f32).to_radians().tan(), 2.0);
        let (pc, _) = cam0.project(&vp0, p).expect("in front");
        assert!(pc.abs() < 1e-2, "{pc}");
    }

    #[test]
    fn a_box_renders_where_it_projects() {
        let centre = Vec3::new(30.0, -4.0, 3.0);
        let red = Vec3::new(0.9, 0.0, 0.0);
        let scene = plain_scene(vec![Prim::boxed(
            centre,
            Vec3::splat(0.6),
            0.3,
            red,
            Material::Plain,
        )]);
        let cam = Camera::new(
            Pose {
                position: [0.0, 0.0, 1.5],
                pitch: -0.02,
                ..Pose::default()
            },
            60.0,
            200,
            66,
        );
        let vp = VehiclePose {
            position: Vec3::ZERO,
            yaw: 0.0,
        };
        let mut out = vec![Vec::new()];
        render_rig(&scene, std::slice::from_ref(&cam), &vp, &mut out);
        let (c, r) = cam.project(&vp, centre).expect("in front");
        let i = (r as usize * 200 + c as usize) * 3;
        let px = &out[0][i..i + 3];
        assert!(px[0] > 100 && px[1] < 40 && px[2] < 40, "{px:?}");
    }

    /// Nearest hit among every primitive: what the bins must reproduce.
    fn brute_force(scene: &Scene, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        scene
            .prims
            .iter()
            .filter_map(|p| p.intersect(o, d, t_max).map(|h| h.0))
            .fold(None, |m: Option<f32>, t| Some(m.map_or(t, |m| m.min(t))))
    }

    /// Every pixel of `cam` at `vp`: the binned nearest hit equals the brute-force one.
    fn check_frame(name: &str, scene: &Scene, cam: &Camera, vp: &VehiclePose) -> usize {
        let bins = cam.bins(scene, vp);
        let o = cam.origin(vp);
        let (s, c) = vp.yaw.sin_cos();
        let w = cam.width as usize;
        let mut hits = 0;
        for (i, b) in cam.dirs.iter().enumerate() {
            let d = Vec3::new(c * b.x - s * b.y, s * b.x + c * b.y, b.z);
            let (_, t_lim) = scene.ground_and_limit(o, d);
            let px = (i % w, i / w);
            let binned = scene
                .nearest(o, d, bins.tile(px.0, px.1), px, t_lim)
                .map(|h| h.0);
            match (binned, brute_force(scene, o, d, t_lim)) {
                (Some(g), Some(b)) => {
                    assert!(
                        (g - b).abs() < 1e-3,
                        "{name} {vp:?} pixel {px:?}: {g} vs {b}"
                    );
                    hits += 1;
                }
                (None, None) => {}
                other => panic!("{name} {vp:?} {:?} pixel {px:?}: {other:?}", cam.pose),
            }
        }
        hits
    }

    /// Cameras as a rig may mount them: level, pitched either way, rolled, turned sideways.
    fn test_cameras(width: u32, height: u32) -> Vec<Camera> {
        [
            (0.0, 0.02, 0.0, 60.0),
            (0.4, -0.3, 0.0, 65.0),
            (-1.2, 0.5, 0.2, 90.0),
            (0.1, 1.3, -0.1, 60.0),
            (2.8, -1.0, 0.4, 75.0),
        ]
        .iter()
        .map(|&(yaw, pitch, roll, hfov)| {
            Camera::new(
                Pose {
                    position: [0.5, -0.25, 1.2],
                    yaw,
                    pitch,
                    roll,
                },
                hfov,
                width,
                height,
            )
        })
        .collect()
    }

    #[test]
    fn bins_find_the_nearest_hit_in_a_dense_scene() {
        let mut prims = Vec::new();
        for i in 0..40 {
            let x = (i % 8) as f32 * 9.0 - 30.0;
            let y = (i / 8) as f32 * 11.0 - 20.0;
            prims.push(match i % 4 {
                0 => Prim::boxed(
                    Vec3::new(x, y, 3.0),
                    Vec3::new(2.0, 3.0, 3.0),
                    0.4,
                    Vec3::ONE,
                    Material::Building,
                ),
                1 => Prim::cylinder(Vec2::new(x, y), 0.5, 0.0, 6.0, Vec3::ONE),
                2 => Prim::sphere(Vec3::new(x, y, 4.0), 2.0, Vec3::ONE),
                _ => Prim::cone(Vec2::new(x, y), 2.0, 1.0, 8.0, Vec3::ONE),
            });
        }
        prims.push(Prim::boxed(
            Vec3::new(120.0, 40.0, 15.0),
            Vec3::new(4.0, 4.0, 15.0),
            0.0,
            Vec3::ONE,
            Material::Building,
        ));
        let scene = plain_scene(prims);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut hits = 0;
        // Full-size frames (tiles at the image edges are partial at 66 rows) and an odd size.
        for (w, h) in [(200, 66), (37, 13)] {
            for cam in test_cameras(w, h) {
                for k in 0..6 {
                    let vp = VehiclePose {
                        // The last pose stands inside the first box: near-plane clipping.
                        position: if k == 5 {
                            Vec3::new(-30.5, -20.0, 1.0)
                        } else {
                            Vec3::new(
                                rng.gen_range(-45.0f32..45.0),
                                rng.gen_range(-35.0f32..35.0),
                                rng.gen_range(-0.5f32..25.0),
                            )
                        },
                        yaw: rng.gen_range(-3.2f32..3.2),
                    };
                    hits += check_frame("dense", &scene, &cam, &vp);
                }
            }
        }
        assert!(hits > 20_000, "only {hits} hits: the check saw little");
    }

    /// The real flying and ground scenes, every theme.
    fn built_in_scenes() -> Vec<(&'static str, Scene)> {
        use crate::scenery::{flying_scene, ground_scene, Theme};
        use crate::track::{RoadTrack, Trail3};
        let mut v = Vec::new();
        for seed in [1u64, 6] {
            let trail = Trail3::generate(seed);
            v.push(("park", flying_scene(&trail, Theme::Park, seed)));
            v.push(("city", flying_scene(&trail, Theme::City, seed)));
            let road = RoadTrack::generate(seed);
            v.push(("rural", ground_scene(&road, Theme::Rural, seed)));
            v.push(("urban", ground_scene(&road, Theme::Urban, seed)));
        }
        v
    }

    /// Lowest and highest corner of everything in a scene.
    fn extent(scene: &Scene) -> (Vec3, Vec3) {
        scene.boxes.iter().fold(
            (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)),
            |(lo, hi), b| (lo.min(b.lo), hi.max(b.hi)),
        )
    }

    #[test]
    fn bins_find_the_nearest_hit_in_the_built_in_scenes() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (name, scene) in built_in_scenes() {
            let (lo, hi) = extent(&scene);
            let mut hits = 0;
            for cam in test_cameras(48, 16) {
                for _ in 0..4 {
                    let vp = VehiclePose {
                        position: Vec3::new(
                            rng.gen_range(lo.x..hi.x),
                            rng.gen_range(lo.y..hi.y),
                            rng.gen_range(0.3f32..30.0),
                        ),
                        yaw: rng.gen_range(-3.2f32..3.2),
                    };
                    hits += check_frame(name, &scene, &cam, &vp);
                }
            }
            assert!(hits > 200, "{name}: only {hits} hits");
        }
    }

    /// Where a frame spends its time in the simulators' own views: `cargo test --release -p
    /// equibridge-worlds ray_statistics -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn ray_statistics() {
        use sim::{EpisodeConfig, Simulator};
        for (family, theme) in [
            (bridge::wire::Family::Ground, "rural"),
            (bridge::wire::Family::Ground, "urban"),
            (bridge::wire::Family::Flying, "park"),
            (bridge::wire::Family::Flying, "city"),
        ] {
            let rig = crate::default_rig(family);
            // Forty expert steps into route 1, where the docs' snapshots also look.
            let drive = |sim: &mut dyn Simulator| {
                let cfg = EpisodeConfig {
                    seed: 1,
                    theme: theme.into(),
                    speed: 8.0,
                    noise_seed: 1,
                };
                sim.reset(&cfg).expect("a built-in theme");
                for _ in 0..40 {
                    let a = sim.expert_action();
                    sim.step(&a).unwrap();
                }
            };
            let (scene, cams, pose): (Scene, Vec<Camera>, VehiclePose) = match family {
                bridge::wire::Family::Flying => {
                    let mut f = crate::FlyingSim::new(rig);
                    drive(&mut f);
                    (
                        f.scene().clone(),
                        f.render_cameras().to_vec(),
                        f.vehicle_pose(),
                    )
                }
                _ => {
                    let mut g = crate::GroundSim::new(rig);
                    drive(&mut g);
                    (
                        g.scene().clone(),
                        g.render_cameras().to_vec(),
                        g.vehicle_pose(),
                    )
                }
            };
            let cam = &cams[0];
            let bins = cam.bins(&scene, &pose);
            let o = cam.origin(&pose);
            let (s, c) = pose.yaw.sin_cos();
            let w = cam.width as usize;
            let (mut read, mut tested, mut rays, mut hits) = (0u64, 0u64, 0u64, 0u64);
            for (i, b) in cam.dirs.iter().enumerate() {
                let d = Vec3::new(c * b.x - s * b.y, s * b.x + c * b.y, b.z);
                let (_, t_lim) = scene.ground_and_limit(o, d);
                let (col, row) = (i % w, i / w);
                let mut best = t_lim;
                for e in bins.tile(col, row) {
                    read += 1;
                    if e.t_near >= best {
                        break;
                    }
                    let (cc, rr) = (col as u16, row as u16);
                    if cc < e.c0 || cc > e.c1 || rr < e.r0 || rr > e.r1 {
                        continue;
                    }
                    tested += 1;
                    if let Some((t, _)) = scene.prims[e.k as usize].intersect(o, d, best) {
                        best = t;
                    }
                }
                rays += 1;
                hits += (best < t_lim) as u64;
            }
            println!(
                "{theme}: {} prims, {} in view; per ray: {:.1} candidates read, {:.1} tested; {:.0}% hit a prim",
                scene.prims.len(),
                bins.visible,
                read as f64 / rays as f64,
                tested as f64 / rays as f64,
                100.0 * hits as f64 / rays as f64,
            );
        }
    }

    /// Any pose a policy can reach — far off the trail, outside the scene, under the ground, at
    /// absurd heights, NaN or infinite — renders a whole frame.
    #[test]
    fn random_and_absurd_poses_render() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let cam = Camera::new(
            Pose {
                position: [0.0, 0.0, 0.0],
                yaw: 0.0,
                pitch: 0.05,
                roll: 0.0,
            },
            60.0,
            40,
            14,
        );
        for (name, scene) in built_in_scenes() {
            let (lo, hi) = extent(&scene);
            let size = hi - lo;
            let mut poses: Vec<VehiclePose> = (0..150)
                .map(|_| VehiclePose {
                    position: Vec3::new(
                        lo.x + rng.gen_range(-0.5f32..1.5) * size.x,
                        lo.y + rng.gen_range(-0.5f32..1.5) * size.y,
                        rng.gen_range(-10.0f32..80.0),
                    ),
                    yaw: rng.gen_range(-10.0f32..10.0),
                })
                .collect();
            let mid = Vec3::new(lo.x + 0.5 * size.x, lo.y + 0.5 * size.y, 3.0);
            for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e9, -1e9, 1e30] {
                for axis in 0..3 {
                    let mut p = mid;
                    p[axis] = v;
                    poses.push(VehiclePose {
                        position: p,
                        yaw: 0.3,
                    });
                }
                poses.push(VehiclePose {
                    position: mid,
                    yaw: v,
                });
            }
            for vp in &poses {
                let mut out = vec![Vec::new()];
                render_rig(&scene, std::slice::from_ref(&cam), vp, &mut out);
                assert_eq!(out[0].len(), 40 * 14 * 3, "{name} {vp:?}");
            }
        }
    }

    #[test]
    fn fast_atan2_is_accurate() {
        for k in 0..1000 {
            let a = -3.1 + k as f32 * 0.0062;
            let (y, x) = a.sin_cos();
            assert!((fast_atan2(y, x) - y.atan2(x)).abs() < 3e-4);
        }
    }
}
