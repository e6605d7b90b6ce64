//! Deterministic software ray caster for the built-in simulators.
//!
//! One primary ray per pixel, no recursion: a ground plane (z = 0) with procedural textures looked
//! up through a precomputed road raster (O(1) per pixel), primitives (boxes rotated about z,
//! vertical cylinders and cones, spheres) found through a uniform 2-D grid walked with a DDA that
//! stops at the ground hit or the fog distance, Lambert shading, distance fog, a sky gradient and
//! distant hills as an azimuth → elevation table.
//!
//! Everything is f32 and every pixel depends only on the scene and its own ray, so a frame is
//! byte-identical whatever the number of threads or the order rows are rendered in.

use crate::track::{Path2, ROAD_HALF_WIDTH};
use bridge::wire::Pose;
use glam::{Vec2, Vec3};
use rayon::prelude::*;
use std::f32::consts::{FRAC_PI_2, PI, TAU};

/// Lateral offset reported for points outside the road raster's band.
pub const FAR_OFFSET: f32 = 1.0e4;
const EPS: f32 = 1e-3;

/// Signed lateral offset to a path (+ = right of travel) and arclength along it, sampled on a grid
/// of nodes within a band around the path and interpolated bilinearly: the offset is nearly linear
/// in space near the path, so 1 m nodes give centimetre-accurate lane markings.
#[derive(Clone, Debug)]
pub struct RoadRaster {
    x0: f32,
    y0: f32,
    inv_res: f32,
    nx: usize,
    ny: usize,
    data: Vec<[f32; 2]>,
    length: f32,
}

impl RoadRaster {
    pub fn build(path: &Path2, band: f32, res: f32) -> Self {
        let pts = path.points();
        let (mut lo, mut hi) = (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN));
        for p in pts {
            lo = lo.min(*p);
            hi = hi.max(*p);
        }
        let margin = band + 2.0 * res;
        lo -= Vec2::splat(margin);
        hi += Vec2::splat(margin);
        let nx = ((hi.x - lo.x) / res).ceil() as usize + 1;
        let ny = ((hi.y - lo.y) / res).ceil() as usize + 1;
        let mut data = vec![[FAR_OFFSET, 0.0]; nx * ny];
        let n = pts.len();
        let mut s_acc = 0.0f32;
        for i in 0..n {
            let a = pts[i];
            let b = pts[(i + 1) % n];
            let ab = b - a;
            let len = ab.length().max(1e-6);
            let t = ab / len;
            let bmin = a.min(b) - Vec2::splat(band);
            let bmax = a.max(b) + Vec2::splat(band);
            let i0 = (((bmin.x - lo.x) / res).floor().max(0.0)) as usize;
            let i1 = ((((bmax.x - lo.x) / res).ceil()) as usize).min(nx - 1);
            let j0 = (((bmin.y - lo.y) / res).floor().max(0.0)) as usize;
            let j1 = ((((bmax.y - lo.y) / res).ceil()) as usize).min(ny - 1);
            for j in j0..=j1 {
                for ii in i0..=i1 {
                    let p = Vec2::new(lo.x + ii as f32 * res, lo.y + j as f32 * res);
                    let v = p - a;
                    let u = v.dot(t).clamp(0.0, len);
                    let dist = (v - t * u).length();
                    if dist > band {
                        continue;
                    }
                    let d = if v.perp_dot(t) < 0.0 { -dist } else { dist };
                    let cell = &mut data[j * nx + ii];
                    if dist < cell[0].abs() {
                        *cell = [d, s_acc + u];
                    }
                }
            }
            s_acc += len;
        }
        RoadRaster {
            x0: lo.x,
            y0: lo.y,
            inv_res: 1.0 / res,
            nx,
            ny,
            data,
            length: path.length(),
        }
    }

    /// (signed lateral offset, arclength) at a ground point; the offset is [`FAR_OFFSET`] (or
    /// at least several metres beyond the band) far from the path.
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> (f32, f32) {
        let fx = (x - self.x0) * self.inv_res;
        let fy = (y - self.y0) * self.inv_res;
        if !(fx >= 0.0 && fy >= 0.0 && fx < (self.nx - 1) as f32 && fy < (self.ny - 1) as f32) {
            return (FAR_OFFSET, 0.0);
        }
        let ix = fx as usize;
        let iy = fy as usize;
        let tx = fx - ix as f32;
        let ty = fy - iy as f32;
        let i = iy * self.nx + ix;
        let a = self.data[i];
        let b = self.data[i + 1];
        let c = self.data[i + self.nx];
        let d = self.data[i + self.nx + 1];
        let off =
            (a[0] * (1.0 - tx) + b[0] * tx) * (1.0 - ty) + (c[0] * (1.0 - tx) + d[0] * tx) * ty;
        // Arclength jumps by the loop length where the loop closes: interpolate differences.
        let half = 0.5 * self.length;
        let rel = |v: f32| {
            let dd = v - a[1];
            if dd > half {
                dd - self.length
            } else if dd < -half {
                dd + self.length
            } else {
                dd
            }
        };
        let s =
            a[1] + (rel(b[1]) * tx) * (1.0 - ty) + (rel(c[1]) * (1.0 - tx) + rel(d[1]) * tx) * ty;
        (off, s)
    }
}

/// Surface look of a primitive beyond its base colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Material {
    Plain,
    /// Leaves: per-blob brightness noise.
    Foliage,
    /// Walls with a grid of windows (boxes only).
    Building,
}

/// Geometric primitive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// Box rotated by `yaw` about the vertical axis through `centre`; `half` in its own frame.
    Box {
        centre: Vec3,
        half: Vec3,
        cos: f32,
        sin: f32,
    },
    /// Vertical cylinder from z0 to z1.
    Cylinder {
        centre: Vec2,
        radius: f32,
        z0: f32,
        z1: f32,
    },
    Sphere {
        centre: Vec3,
        radius: f32,
    },
    /// Vertical cone, base radius at z0, apex at z1.
    Cone {
        centre: Vec2,
        radius: f32,
        z0: f32,
        z1: f32,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prim {
    pub shape: Shape,
    pub colour: Vec3,
    pub material: Material,
}

impl Prim {
    pub fn boxed(centre: Vec3, half: Vec3, yaw: f32, colour: Vec3, material: Material) -> Self {
        let (sin, cos) = yaw.sin_cos();
        Prim {
            shape: Shape::Box {
                centre,
                half,
                cos,
                sin,
            },
            colour,
            material,
        }
    }

    pub fn cylinder(centre: Vec2, radius: f32, z0: f32, z1: f32, colour: Vec3) -> Self {
        Prim {
            shape: Shape::Cylinder {
                centre,
                radius,
                z0,
                z1,
            },
            colour,
            material: Material::Plain,
        }
    }

    pub fn sphere(centre: Vec3, radius: f32, colour: Vec3) -> Self {
        Prim {
            shape: Shape::Sphere { centre, radius },
            colour,
            material: Material::Foliage,
        }
    }

    pub fn cone(centre: Vec2, radius: f32, z0: f32, z1: f32, colour: Vec3) -> Self {
        Prim {
            shape: Shape::Cone {
                centre,
                radius,
                z0,
                z1,
            },
            colour,
            material: Material::Foliage,
        }
    }

    /// Lowest point.
    fn bottom(&self) -> f32 {
        match self.shape {
            Shape::Box { centre, half, .. } => centre.z - half.z,
            Shape::Cylinder { z0, .. } | Shape::Cone { z0, .. } => z0,
            Shape::Sphere { centre, radius } => centre.z - radius,
        }
    }

    /// Horizontal bounds and top.
    fn bounds(&self) -> (Vec2, Vec2, f32) {
        match self.shape {
            Shape::Box {
                centre,
                half,
                cos,
                sin,
            } => {
                let ex = (half.x * cos).abs() + (half.y * sin).abs();
                let ey = (half.x * sin).abs() + (half.y * cos).abs();
                let e = Vec2::new(ex, ey);
                (
                    centre.truncate() - e,
                    centre.truncate() + e,
                    centre.z + half.z,
                )
            }
            Shape::Cylinder {
                centre, radius, z1, ..
            }
            | Shape::Cone {
                centre, radius, z1, ..
            } => (
                centre - Vec2::splat(radius),
                centre + Vec2::splat(radius),
                z1,
            ),
            Shape::Sphere { centre, radius } => (
                centre.truncate() - Vec2::splat(radius),
                centre.truncate() + Vec2::splat(radius),
                centre.z + radius,
            ),
        }
    }

    /// Nearest hit with EPS < t < t_max: distance and outward unit normal.
    #[inline]
    fn intersect(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, Vec3)> {
        match self.shape {
            Shape::Box {
                centre,
                half,
                cos,
                sin,
            } => hit_box(o, d, t_max, centre, half, (cos, sin)),
            Shape::Cylinder {
                centre,
                radius,
                z0,
                z1,
            } => hit_cylinder(o, d, t_max, centre, radius, (z0, z1)),
            Shape::Sphere { centre, radius } => hit_sphere(o, d, t_max, centre, radius),
            Shape::Cone {
                centre,
                radius,
                z0,
                z1,
            } => hit_cone(o, d, t_max, centre, radius, (z0, z1)),
        }
    }
}

/// A box turned by (cos, sin) about the vertical: slabs in its own frame.
#[inline(always)]
fn hit_box(
    o: Vec3,
    d: Vec3,
    t_max: f32,
    centre: Vec3,
    half: Vec3,
    (cos, sin): (f32, f32),
) -> Option<(f32, Vec3)> {
    let p = o - centre;
    let lo = Vec3::new(cos * p.x + sin * p.y, -sin * p.x + cos * p.y, p.z);
    let ld = Vec3::new(cos * d.x + sin * d.y, -sin * d.x + cos * d.y, d.z);
    let inv = ld.recip();
    let t1 = (-half - lo) * inv;
    let t2 = (half - lo) * inv;
    let tmin = t1.min(t2);
    let tmax = t1.max(t2);
    let t_near = tmin.max_element();
    let t_far = tmax.min_element();
    if t_near > t_far || t_near <= EPS || t_near >= t_max {
        return None;
    }
    let ln = if t_near == tmin.x {
        Vec3::new(-ld.x.signum(), 0.0, 0.0)
    } else if t_near == tmin.y {
        Vec3::new(0.0, -ld.y.signum(), 0.0)
    } else {
        Vec3::new(0.0, 0.0, -ld.z.signum())
    };
    Some((
        t_near,
        Vec3::new(cos * ln.x - sin * ln.y, sin * ln.x + cos * ln.y, ln.z),
    ))
}

/// An upright cylinder's side and its top cap (seen from above).
#[inline(always)]
fn hit_cylinder(
    o: Vec3,
    d: Vec3,
    t_max: f32,
    centre: Vec2,
    radius: f32,
    (z0, z1): (f32, f32),
) -> Option<(f32, Vec3)> {
    let p = o.truncate() - centre;
    let dd = d.truncate();
    let a = dd.length_squared();
    let mut best: Option<(f32, Vec3)> = None;
    if a > 1e-12 {
        let b = p.dot(dd);
        let c = p.length_squared() - radius * radius;
        let disc = b * b - a * c;
        if disc < 0.0 {
            return None;
        }
        let t = (-b - disc.sqrt()) / a;
        if t > EPS && t < t_max {
            let z = o.z + t * d.z;
            if z >= z0 && z <= z1 {
                let n = (p + dd * t) / radius;
                best = Some((t, n.extend(0.0)));
            }
        }
    }
    if best.is_none() && d.z < 0.0 && o.z > z1 {
        let t = (z1 - o.z) / d.z;
        if t > EPS && t < t_max && (p + dd * t).length_squared() <= radius * radius {
            best = Some((t, Vec3::Z));
        }
    }
    best
}

#[inline(always)]
fn hit_sphere(o: Vec3, d: Vec3, t_max: f32, centre: Vec3, radius: f32) -> Option<(f32, Vec3)> {
    let p = o - centre;
    let b = p.dot(d);
    let c = p.length_squared() - radius * radius;
    let disc = b * b - c;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    if t > EPS && t < t_max {
        Some((t, (p + d * t) / radius))
    } else {
        None
    }
}

/// An upright cone (apex at z1) and its base disc (seen from below).
#[inline(always)]
fn hit_cone(
    o: Vec3,
    d: Vec3,
    t_max: f32,
    centre: Vec2,
    radius: f32,
    (z0, z1): (f32, f32),
) -> Option<(f32, Vec3)> {
    let h = z1 - z0;
    let k2 = (radius / h) * (radius / h);
    let p = o.truncate() - centre;
    let dd = d.truncate();
    let top = z1 - o.z;
    let a = dd.length_squared() - k2 * d.z * d.z;
    let b = p.dot(dd) + k2 * top * d.z;
    let c = p.length_squared() - k2 * top * top;
    let mut best: Option<(f32, Vec3)> = None;
    if a.abs() > 1e-9 {
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            let (r1, r2) = ((-b - sq) / a, (-b + sq) / a);
            let (r1, r2) = if r1 < r2 { (r1, r2) } else { (r2, r1) };
            for t in [r1, r2] {
                if t > EPS && t < t_max {
                    let below = top - t * d.z;
                    if (0.0..=h).contains(&below) {
                        let q = p + dd * t;
                        let n = Vec3::new(q.x, q.y, k2 * below).normalize_or_zero();
                        best = Some((t, n));
                        break;
                    }
                }
            }
        }
    }
    if d.z > 0.0 && o.z < z0 {
        let t = (z0 - o.z) / d.z;
        if t > EPS
            && t < best.map_or(t_max, |b| b.0)
            && (p + dd * t).length_squared() <= radius * radius
        {
            best = Some((t, -Vec3::Z));
        }
    }
    best
}

/// Heights that split the primitives into "reachable" levels for empty-space skipping: a ray
/// above `SKIP_LEVELS[l]` can ignore every cell whose contents end below it (level 0 = empty).
const SKIP_LEVELS: [f32; 4] = [0.0, 4.0, 9.0, 14.0];

/// The nearest hit of a ray walking the grid so far.
struct Nearest {
    /// Its distance (the walk's far limit until something is hit).
    best: f32,
    hit: Option<(Vec3, u32)>,
    /// The last few primitives tested: big buildings span many cells.
    mailbox: [u32; 4],
    mb: usize,
}

/// Uniform 2-D grid of primitive indices (compressed rows).
#[derive(Clone, Debug, Default)]
struct Grid {
    x0: f32,
    y0: f32,
    cs: f32,
    inv_cs: f32,
    nx: i32,
    ny: i32,
    zmax: f32,
    start: Vec<u32>,
    items: Vec<u32>,
    /// Highest point of anything in each cell: a ray passing above it skips the cell's tests.
    top: Vec<f32>,
    /// Per level, Chebyshev distance (in cells, capped) from each cell to the nearest cell with
    /// something taller than the level: a ray above the level can jump `skip - 1` cells
    /// horizontally without missing anything. Lets rays cross fields, forests and low streets
    /// in a few steps.
    skip: [Vec<u8>; SKIP_LEVELS.len()],
    /// Bounding circle and top of each primitive (cx, cy, r, ztop), tested before the exact
    /// intersection because most candidates are misses.
    bound: Vec<[f32; 4]>,
    /// Bottom of each primitive; each cell lists its items lowest first, so a ray that stays
    /// below an item along the whole cell stops reading the cell there. In flight the trail runs
    /// through the cells every forward ray walks, at the camera's height, while most rays
    /// descend to the ground beneath it: 44 candidates per ray read before, in both themes.
    bottom: Vec<f32>,
}

impl Grid {
    fn build(prims: &[Prim], cs: f32) -> Self {
        if prims.is_empty() {
            return Grid::default();
        }
        let (mut lo, mut hi, mut zmax) = (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN), 0.0f32);
        let bounds: Vec<_> = prims.iter().map(Prim::bounds).collect();
        for (a, b, z) in &bounds {
            lo = lo.min(*a);
            hi = hi.max(*b);
            zmax = zmax.max(*z);
        }
        let nx = (((hi.x - lo.x) / cs).ceil() as i32).max(1);
        let ny = (((hi.y - lo.y) / cs).ceil() as i32).max(1);
        let cell_range = |a: Vec2, b: Vec2| {
            let i0 = (((a.x - lo.x) / cs).floor() as i32).clamp(0, nx - 1);
            let i1 = (((b.x - lo.x) / cs).floor() as i32).clamp(0, nx - 1);
            let j0 = (((a.y - lo.y) / cs).floor() as i32).clamp(0, ny - 1);
            let j1 = (((b.y - lo.y) / cs).floor() as i32).clamp(0, ny - 1);
            (i0, i1, j0, j1)
        };
        let ncell = (nx * ny) as usize;
        let mut count = vec![0u32; ncell + 1];
        let mut top = vec![f32::MIN; ncell];
        for (a, b, z) in &bounds {
            let (i0, i1, j0, j1) = cell_range(*a, *b);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    count[(j * nx + i) as usize + 1] += 1;
                    let t = &mut top[(j * nx + i) as usize];
                    *t = t.max(*z);
                }
            }
        }
        let skip = SKIP_LEVELS.map(|level| {
            let occupied: Vec<bool> = (0..ncell)
                .map(|c| count[c + 1] > 0 && top[c] > level)
                .collect();
            chebyshev_skip(&occupied, nx as usize, ny as usize)
        });
        for c in 1..=ncell {
            count[c] += count[c - 1];
        }
        let start = count.clone();
        let mut fill = count;
        let mut items = vec![0u32; start[ncell] as usize];
        for (k, (a, b, _)) in bounds.iter().enumerate() {
            let (i0, i1, j0, j1) = cell_range(*a, *b);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let c = (j * nx + i) as usize;
                    items[fill[c] as usize] = k as u32;
                    fill[c] += 1;
                }
            }
        }
        // Lowest first, so a walk stops reading a cell at the first item above the ray.
        let bottoms: Vec<f32> = prims.iter().map(Prim::bottom).collect();
        for c in 0..ncell {
            items[start[c] as usize..start[c + 1] as usize]
                .sort_by(|&p, &q| bottoms[p as usize].total_cmp(&bottoms[q as usize]));
        }
        let bound = bounds
            .iter()
            .map(|(a, b, z)| {
                let c = (*a + *b) * 0.5;
                [c.x, c.y, (*b - *a).length() * 0.5, *z]
            })
            .collect();
        Grid {
            bottom: bottoms,
            x0: lo.x,
            y0: lo.y,
            cs,
            inv_cs: 1.0 / cs,
            nx,
            ny,
            zmax,
            start,
            items,
            top,
            skip,
            bound,
        }
    }

    /// Nearest primitive hit before `t_max`: (t, normal, primitive index).
    #[inline]
    fn trace(&self, prims: &[Prim], o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, Vec3, u32)> {
        self.walk(prims, o, d, t_max).0
    }

    /// Most iterations a walk can take: every iteration either moves one cell along x or y, or
    /// jumps strictly forward over at least one empty cell, or descends to a lower skip level;
    /// so a ray visits at most `nx + ny` cells twice over, plus the level changes.
    fn walk_budget(&self) -> u32 {
        2 * (self.nx + self.ny) as u32 + 2 * SKIP_LEVELS.len() as u32 + 8
    }

    /// The part of the ray within the grid's columns and below its highest top, as
    /// parameters (t0, t1) with t0 < t1; `None` when it misses (or the pose is NaN).
    #[inline(always)]
    fn clip(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, f32)> {
        if self.nx == 0 {
            return None;
        }
        let x1 = self.x0 + self.nx as f32 * self.cs;
        let y1 = self.y0 + self.ny as f32 * self.cs;
        let mut t0 = 0.0f32;
        let mut t1 = t_max;
        // Cameras are nearly always inside the grid: the slabs are only needed from outside.
        if !(o.x >= self.x0 && o.x <= x1 && o.y >= self.y0 && o.y <= y1) {
            for (oo, dd, a, b) in [(o.x, d.x, self.x0, x1), (o.y, d.y, self.y0, y1)] {
                if dd.abs() < 1e-12 {
                    if oo < a || oo > b {
                        return None;
                    }
                } else {
                    let inv = 1.0 / dd;
                    let ta = (a - oo) * inv;
                    let tb = (b - oo) * inv;
                    t0 = t0.max(ta.min(tb));
                    t1 = t1.min(ta.max(tb));
                }
            }
        }
        if d.z > 0.0 {
            t1 = t1.min((self.zmax - o.z) / d.z);
        } else if o.z > self.zmax {
            if d.z >= 0.0 {
                return None;
            }
            t0 = t0.max((self.zmax - o.z) / d.z);
        }
        // Also rejects NaN bounds (a NaN pose), which compare as neither less nor greater.
        if t0.partial_cmp(&t1) != Some(std::cmp::Ordering::Less) {
            return None;
        }
        Some((t0, t1))
    }

    /// Tests a cell's primitives (lowest first) against the ray, keeping the nearest hit in
    /// `near`: stops at the first primitive that starts above the ray's highest point in the
    /// cell, and skips those whose bounding circle it misses, enters beyond the best hit, or
    /// passes over, and those just tested in a neighbouring cell.
    #[inline(always)]
    fn test_cell(
        &self,
        prims: &[Prim],
        (o, d): (Vec3, Vec3),
        items: &[u32],
        (z_low, z_high): (f32, f32),
        near: &mut Nearest,
    ) {
        let len2 = d.x * d.x + d.y * d.y;
        let lh = len2.sqrt();
        for &k in items {
            if z_high < self.bottom[k as usize] {
                break;
            }
            let [cx, cy, r, ztop] = self.bound[k as usize];
            let wx = cx - o.x;
            let wy = cy - o.y;
            let tca = wx * d.x + wy * d.y;
            // Scaled by |d_xy|² to avoid divisions.
            let miss = (wx * wx + wy * wy) * len2 - tca * tca > r * r * len2;
            if miss || tca - r * lh > near.best * len2 || z_low > ztop || near.mailbox.contains(&k)
            {
                continue;
            }
            near.mailbox[near.mb & 3] = k;
            near.mb += 1;
            if let Some((t, n)) = prims[k as usize].intersect(o, d, near.best) {
                near.best = t;
                near.hit = Some((n, k));
            }
        }
    }

    /// [`Self::trace`] and the number of loop iterations it took (never above
    /// [`Self::walk_budget`]; tests check that the budget is never what stopped a walk).
    fn walk(
        &self,
        prims: &[Prim],
        o: Vec3,
        d: Vec3,
        t_max: f32,
    ) -> (Option<(f32, Vec3, u32)>, u32) {
        let Some((t0, t1)) = self.clip(o, d, t_max) else {
            return (None, 0);
        };
        let p = o + d * t0;
        let mut ix = (((p.x - self.x0) * self.inv_cs) as i32).clamp(0, self.nx - 1);
        let mut iy = (((p.y - self.y0) * self.inv_cs) as i32).clamp(0, self.ny - 1);
        let inv_dx = if d.x != 0.0 { 1.0 / d.x } else { f32::INFINITY };
        let inv_dy = if d.y != 0.0 { 1.0 / d.y } else { f32::INFINITY };
        let (step_x, tdx) = (if d.x > 0.0 { 1 } else { -1 }, self.cs * inv_dx.abs());
        let (step_y, tdy) = (if d.y > 0.0 { 1 } else { -1 }, self.cs * inv_dy.abs());
        let next_x_of = |ix: i32| self.boundary(o.x, d.x, inv_dx, self.x0, ix);
        let next_y_of = |iy: i32| self.boundary(o.y, d.y, inv_dy, self.y0, iy);
        let mut next_x = next_x_of(ix);
        let mut next_y = next_y_of(iy);
        let len2 = d.x * d.x + d.y * d.y;
        let lh = len2.sqrt();
        let mut near = Nearest {
            best: t1,
            hit: None,
            mailbox: [u32::MAX; 4],
            mb: 0,
        };
        let mut t_in = t0;
        let budget = self.walk_budget();
        let mut steps = 0u32;
        while steps < budget {
            steps += 1;
            let c = (iy * self.nx + ix) as usize;
            let exit = next_x.min(next_y);
            let z_in = o.z + d.z * t_in;
            let level = SKIP_LEVELS.iter().rposition(|&l| z_in > l).unwrap_or(0);
            let k = self.skip[level][c];
            if k >= 2 && lh > 1e-6 {
                let mut t = t_in + ((k - 1) as f32 - 0.01) * self.cs / lh;
                if d.z < 0.0 && level > 0 {
                    t = t.min((SKIP_LEVELS[level] - o.z) / d.z);
                }
                // A jump must move forward. Clamped to the level's crossing, `t` can equal
                // `t_in` when the walk already stands there (z rounds to just above the level);
                // if the cell found at that point also ends before it (p rounds into the cell
                // behind a boundary), jumping would land on the same `t` and cell forever — the
                // flying hang. Then the cell is tested and stepped through instead.
                if t > exit && t > t_in {
                    if t >= near.best {
                        break;
                    }
                    let p = o + d * t;
                    ix = ((p.x - self.x0) * self.inv_cs).floor() as i32;
                    iy = ((p.y - self.y0) * self.inv_cs).floor() as i32;
                    if ix < 0 || iy < 0 || ix >= self.nx || iy >= self.ny {
                        break; // jumped out of the grid: nothing left to hit
                    }
                    next_x = next_x_of(ix);
                    next_y = next_y_of(iy);
                    t_in = t;
                    continue;
                }
            }
            let (a, b) = (self.start[c] as usize, self.start[c + 1] as usize);
            let z_out = o.z + d.z * exit.min(near.best);
            let (z_low, z_high) = if d.z > 0.0 {
                (z_in, z_out)
            } else {
                (z_out, z_in)
            };
            if a != b && z_low <= self.top[c] {
                self.test_cell(prims, (o, d), &self.items[a..b], (z_low, z_high), &mut near);
            }
            if exit >= near.best {
                break;
            }
            t_in = exit;
            if next_x < next_y {
                ix += step_x;
                if ix < 0 || ix >= self.nx {
                    break;
                }
                next_x += tdx;
            } else {
                iy += step_y;
                if iy < 0 || iy >= self.ny {
                    break;
                }
                next_y += tdy;
            }
        }
        (near.hit.map(|(n, k)| (near.best, n, k)), steps)
    }

    /// Ray parameter of the next cell boundary along one axis from cell `i`.
    #[inline]
    fn boundary(&self, o: f32, d: f32, inv_d: f32, x0: f32, i: i32) -> f32 {
        if d > 0.0 {
            (x0 + (i + 1) as f32 * self.cs - o) * inv_d
        } else if d < 0.0 {
            (x0 + i as f32 * self.cs - o) * inv_d
        } else {
            f32::INFINITY
        }
    }
}

/// Chebyshev distance transform of cell occupancy, capped at 255.
fn chebyshev_skip(occupied: &[bool], nx: usize, ny: usize) -> Vec<u8> {
    let mut dist: Vec<u16> = occupied
        .iter()
        .map(|&o| if o { 0 } else { u16::MAX })
        .collect();
    // Two chamfer passes with unit cost to all 8 neighbours give the exact Chebyshev distance.
    for j in 0..ny {
        for i in 0..nx {
            let mut v = dist[j * nx + i];
            if i > 0 {
                v = v.min(dist[j * nx + i - 1].saturating_add(1));
            }
            if j > 0 {
                for ii in i.saturating_sub(1)..(i + 2).min(nx) {
                    v = v.min(dist[(j - 1) * nx + ii].saturating_add(1));
                }
            }
            dist[j * nx + i] = v;
        }
    }
    for j in (0..ny).rev() {
        for i in (0..nx).rev() {
            let mut v = dist[j * nx + i];
            if i + 1 < nx {
                v = v.min(dist[j * nx + i + 1].saturating_add(1));
            }
            if j + 1 < ny {
                for ii in i.saturating_sub(1)..(i + 2).min(nx) {
                    v = v.min(dist[(j + 1) * nx + ii].saturating_add(1));
                }
            }
            dist[j * nx + i] = v;
        }
    }
    dist.into_iter().map(|d| d.min(255) as u8).collect()
}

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
    grid: Grid,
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
        cell_size: f32,
    ) -> Self {
        let grid = Grid::build(&prims, cell_size);
        let inv_fog = 1.0 / atmosphere.fog_far;
        Scene {
            style,
            raster,
            prims,
            ponds,
            atmosphere,
            grid,
            inv_fog,
        }
    }

    #[inline]
    fn road(&self, x: f32, y: f32) -> (f32, f32) {
        match &self.raster {
            Some(r) => r.sample(x, y),
            None => (FAR_OFFSET, 0.0),
        }
    }

    /// Colour of the ground at (x, y) seen from distance `t`.
    #[inline]
    fn ground(&self, x: f32, y: f32, t: f32) -> Vec3 {
        let (d, s) = self.road(x, y);
        let ad = d.abs();
        // Fine texture fades with distance: it would only alias into flicker far away.
        let fine_amp = (1.0 - t * (1.0 / 40.0)).max(0.0);
        let fine = (hash2(ifloor(x * 2.0), ifloor(y * 2.0), 7) - 0.5) * fine_amp;
        let patch = hash2(ifloor(x * 0.2), ifloor(y * 0.2), 11) - 0.5;
        let grass = |shade: f32| {
            Vec3::new(0.30 + 0.06 * patch, 0.48 + 0.07 * patch, 0.18) * (1.0 + 0.18 * fine + shade)
        };
        let asphalt =
            |base: f32| Vec3::splat(base * (1.0 + 0.12 * fine)) * Vec3::new(1.0, 1.0, 1.06);
        let lanes = |half: f32, base: f32| {
            let centre_dash = ad < 0.08 && fract(s * (1.0 / 9.0)) < 0.34;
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
                    let joint = fract(s * (1.0 / 1.5)) < 0.06 || fract(ad * (1.0 / 1.5)) < 0.06;
                    Vec3::new(0.63, 0.61, 0.58) * if joint { 0.8 } else { 1.0 + 0.1 * fine }
                } else {
                    Vec3::new(0.45, 0.45, 0.46) * (1.0 + 0.25 * patch + 0.1 * fine)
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
                    Vec3::new(0.52, 0.51, 0.49) * if joint { 0.82 } else { 1.0 + 0.15 * patch }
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
        // Objects beyond 85% of the fog distance are over 94% fog: not tracing them there saves
        // a sixth of the grid walk and is invisible in 8-bit colour next to the fogged ground.
        (t_ground, t_ground.min(0.85 * self.atmosphere.fog_far))
    }

    /// Colour seen along the unit ray `o + t·d`.
    #[inline]
    pub fn trace(&self, o: Vec3, d: Vec3) -> Vec3 {
        let far = self.atmosphere.fog_far;
        let (t_ground, t_lim) = self.ground_and_limit(o, d);
        if let Some((t, n, k)) = self.grid.trace(&self.prims, o, d, t_lim) {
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

/// Rotation of a camera relative to the body (intrinsic yaw, then pitch + = nose down, then roll).
fn rotate_pose(pose: &Pose, v: Vec3) -> Vec3 {
    let (sr, cr) = pose.roll.sin_cos();
    let v = Vec3::new(v.x, cr * v.y - sr * v.z, sr * v.y + cr * v.z);
    let (sp, cp) = pose.pitch.sin_cos();
    let v = Vec3::new(cp * v.x + sp * v.z, v.y, -sp * v.x + cp * v.z);
    let (sy, cy) = pose.yaw.sin_cos();
    Vec3::new(cy * v.x - sy * v.y, sy * v.x + cy * v.y, v.z)
}

fn unrotate_pose(pose: &Pose, v: Vec3) -> Vec3 {
    let (sy, cy) = pose.yaw.sin_cos();
    let v = Vec3::new(cy * v.x + sy * v.y, -sy * v.x + cy * v.y, v.z);
    let (sp, cp) = pose.pitch.sin_cos();
    let v = Vec3::new(cp * v.x - sp * v.z, v.y, sp * v.x + cp * v.z);
    let (sr, cr) = pose.roll.sin_cos();
    Vec3::new(v.x, cr * v.y + sr * v.z, -sr * v.y + cr * v.z)
}

/// Vehicle pose in the world: position and yaw (+ = counter-clockwise from +x).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehiclePose {
    pub position: Vec3,
    pub yaw: f32,
}

/// A pinhole camera with its per-pixel ray directions precomputed in the vehicle body frame, so a
/// frame costs one 2-D rotation per pixel for the vehicle's yaw.
#[derive(Clone, Debug)]
pub struct Camera {
    pub pose: Pose,
    pub hfov_deg: f32,
    pub width: u32,
    pub height: u32,
    dirs: Vec<Vec3>,
    tan_h: f32,
    tan_v: f32,
}

impl Camera {
    pub fn new(pose: Pose, hfov_deg: f32, width: u32, height: u32) -> Self {
        let tan_h = (0.5 * hfov_deg.to_radians()).tan();
        // Square pixels.
        let tan_v = tan_h * height as f32 / width as f32;
        let mut dirs = Vec::with_capacity(width as usize * height as usize);
        for r in 0..height {
            let v = (1.0 - 2.0 * (r as f32 + 0.5) / height as f32) * tan_v;
            for c in 0..width {
                let u = (2.0 * (c as f32 + 0.5) / width as f32 - 1.0) * tan_h;
                // Camera frame: x forward, y left, z up; image right = -y.
                dirs.push(rotate_pose(&pose, Vec3::new(1.0, -u, v).normalize()));
            }
        }
        Camera {
            pose,
            hfov_deg,
            width,
            height,
            dirs,
            tan_h,
            tan_v,
        }
    }

    fn origin(&self, vp: &VehiclePose) -> Vec3 {
        let p = Vec3::from(self.pose.position);
        let (s, c) = vp.yaw.sin_cos();
        vp.position + Vec3::new(c * p.x - s * p.y, s * p.x + c * p.y, p.z)
    }

    /// Pixel coordinates (column, row; pixel centres at +0.5) where a world point appears, or
    /// `None` behind the camera.
    pub fn project(&self, vp: &VehiclePose, world: Vec3) -> Option<(f32, f32)> {
        let rel = world - self.origin(vp);
        let (s, c) = vp.yaw.sin_cos();
        let body = Vec3::new(c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z);
        let cam = unrotate_pose(&self.pose, body);
        if cam.x <= 1e-6 {
            return None;
        }
        let u = -cam.y / cam.x;
        let v = cam.z / cam.x;
        let col = (u / self.tan_h + 1.0) * 0.5 * self.width as f32;
        let row = (1.0 - v / self.tan_v) * 0.5 * self.height as f32;
        Some((col, row))
    }

    /// Render rows `row0..` into `chunk` (whole rows of RGB8).
    fn render_rows(&self, scene: &Scene, vp: &VehiclePose, row0: usize, chunk: &mut [u8]) {
        let o = self.origin(vp);
        let (s, c) = vp.yaw.sin_cos();
        let w = self.width as usize;
        let first = row0 * w;
        for (i, px) in chunk.chunks_exact_mut(3).enumerate() {
            let b = self.dirs[first + i];
            let d = Vec3::new(c * b.x - s * b.y, s * b.x + c * b.y, b.z);
            let col = scene.trace(o, d) * 255.0 + Vec3::splat(0.5);
            let col = col.clamp(Vec3::ZERO, Vec3::splat(255.0));
            px[0] = col.x as u8;
            px[1] = col.y as u8;
            px[2] = col.z as u8;
        }
    }
}

/// Rows per parallel task: small enough to balance 3 or 5 cameras over any number of threads.
const ROWS_PER_TASK: usize = 8;

/// Render every camera of a rig into `out` (one RGB8 buffer per camera, resized only when the
/// size changes), in parallel on the current rayon pool.
pub fn render_rig(scene: &Scene, cams: &[Camera], vp: &VehiclePose, out: &mut [Vec<u8>]) {
    render_rig_some(scene, cams, vp, out, &[]);
}

/// [`render_rig`] for the cameras where `wanted` is true (every camera past its end), leaving
/// the other buffers untouched.
pub fn render_rig_some(
    scene: &Scene,
    cams: &[Camera],
    vp: &VehiclePose,
    out: &mut [Vec<u8>],
    wanted: &[bool],
) {
    let want = |k: usize| wanted.get(k).copied().unwrap_or(true);
    for (k, (buf, cam)) in out.iter_mut().zip(cams).enumerate() {
        let len = cam.width as usize * cam.height as usize * 3;
        if want(k) && buf.len() != len {
            buf.resize(len, 0);
        }
    }
    out.par_iter_mut()
        .zip(cams.par_iter())
        .enumerate()
        .filter(|(k, _)| want(*k))
        .for_each(|(_, (buf, cam))| {
            let row_bytes = cam.width as usize * 3;
            buf.par_chunks_mut(row_bytes * ROWS_PER_TASK)
                .enumerate()
                .for_each(|(k, chunk)| {
                    cam.render_rows(scene, vp, k * ROWS_PER_TASK, chunk);
                });
        });
}

#[cfg(test)]
mod tests {
    use super::*;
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
            8.0,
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

    #[test]
    fn grid_trace_equals_brute_force() {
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
        // Sparse low objects far out, so empty-space and above-the-treetops jumps happen.
        for i in 0..30 {
            let p = Vec2::new(60.0 + (i % 6) as f32 * 23.0, -60.0 + (i / 6) as f32 * 31.0);
            prims.push(Prim::cylinder(
                p,
                0.6,
                0.0,
                2.0 + (i % 5) as f32 * 3.0,
                Vec3::ONE,
            ));
        }
        prims.push(Prim::boxed(
            Vec3::new(120.0, 40.0, 15.0),
            Vec3::new(4.0, 4.0, 15.0),
            0.0,
            Vec3::ONE,
            Material::Building,
        ));
        let scene = plain_scene(prims.clone());
        for k in 0..2000 {
            let (o, d) = if k < 1000 {
                let a = k as f32 * 0.0031;
                (
                    Vec3::new(-45.0, -35.0, 2.0),
                    Vec3::new(a.cos(), a.sin() + 0.2, -0.02 + 0.0001 * k as f32),
                )
            } else {
                let a = (k - 1000) as f32 * 0.0017 - 0.9;
                (
                    Vec3::new(-40.0, 0.0, 22.0),
                    Vec3::new(a.cos(), a.sin(), -0.03 - 0.00012 * (k - 1000) as f32),
                )
            };
            let d = d.normalize();
            let grid = scene.grid.trace(&scene.prims, o, d, 200.0).map(|h| h.0);
            let brute = prims
                .iter()
                .filter_map(|p| p.intersect(o, d, 200.0).map(|h| h.0))
                .fold(None, |m: Option<f32>, t| Some(m.map_or(t, |m| m.min(t))));
            match (grid, brute) {
                (Some(g), Some(b)) => assert!((g - b).abs() < 1e-3, "ray {k}: {g} vs {b}"),
                (None, None) => {}
                other => panic!("ray {k}: {other:?}"),
            }
        }
    }

    /// Where the walk spends its time in the simulators' own frames: `cargo test --release -p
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
            let o = cam.origin(&pose);
            let (s, c) = pose.yaw.sin_cos();
            let (mut steps, mut rays, mut hits, mut sky) = (0u64, 0u64, 0u64, 0u64);
            for b in &cam.dirs {
                let d = Vec3::new(c * b.x - s * b.y, s * b.x + c * b.y, b.z);
                let (_, t_lim) = scene.ground_and_limit(o, d);
                let (h, n) = scene.grid.walk(&scene.prims, o, d, t_lim);
                steps += n as u64;
                rays += 1;
                hits += h.is_some() as u64;
                sky += (d.z >= 0.0) as u64;
            }
            println!(
                "{theme}: {} prims, grid {}x{} cells of {} m; per ray: {:.1} steps; {:.0}% hit a prim, {:.0}% look up",
                scene.prims.len(), scene.grid.nx, scene.grid.ny, scene.grid.cs,
                steps as f64 / rays as f64,
                100.0 * hits as f64 / rays as f64, 100.0 * sky as f64 / rays as f64
            );
        }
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

    /// Descending rays aimed at the points where a skip level's height meets a cell boundary:
    /// the walk jumps there (clamped to the level's crossing) and, when the point rounds into the
    /// cell behind the boundary, used to jump to the same parameter forever (the flying hang:
    /// every rayon thread spinning in the grid walk).
    #[test]
    fn walks_through_level_crossings_on_cell_boundaries_end() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (name, scene) in built_in_scenes() {
            let g = &scene.grid;
            let budget = g.walk_budget();
            let mut worst = 0;
            for _ in 0..40_000 {
                let level = SKIP_LEVELS[rng.gen_range(1..SKIP_LEVELS.len())];
                let along_x = rng.gen_bool(0.5);
                let i = rng.gen_range(1..g.nx.max(2)) as f32;
                let j = rng.gen_range(1..g.ny.max(2)) as f32;
                let (bx, by) = (g.x0 + i * g.cs, g.y0 + j * g.cs);
                let p = if along_x {
                    Vec3::new(bx, by + rng.gen::<f32>() * g.cs, level)
                } else {
                    Vec3::new(bx + rng.gen::<f32>() * g.cs, by, level)
                };
                let a = rng.gen::<f32>() * TAU;
                let dz = -rng.gen_range(0.005f32..0.4);
                let d = Vec3::new(a.cos(), a.sin(), dz).normalize();
                let o = p - d * rng.gen_range(5.0f32..120.0);
                let (_, steps) = g.walk(&scene.prims, o, d, 400.0);
                worst = worst.max(steps);
                assert!(
                    steps < budget,
                    "{name}: ray {o:?} {d:?} ran out of its budget"
                );
            }
            assert!(worst > 0, "{name}: no ray entered the grid");
        }
    }

    /// Any pose a policy can reach — far off the trail, outside the grid, under the ground, at
    /// absurd heights, NaN or infinite — renders in bounded time: no walk needs its budget.
    #[test]
    fn random_and_absurd_poses_render_in_bounded_time() {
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
            let g = &scene.grid;
            let (w, h) = (g.nx as f32 * g.cs, g.ny as f32 * g.cs);
            let mut poses: Vec<VehiclePose> = (0..150)
                .map(|_| VehiclePose {
                    position: Vec3::new(
                        g.x0 + rng.gen_range(-0.5f32..1.5) * w,
                        g.y0 + rng.gen_range(-0.5f32..1.5) * h,
                        rng.gen_range(-10.0f32..80.0),
                    ),
                    yaw: rng.gen_range(-10.0f32..10.0),
                })
                .collect();
            for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e9, -1e9, 1e30] {
                for axis in 0..3 {
                    let mut p = Vec3::new(g.x0 + 0.5 * w, g.y0 + 0.5 * h, 3.0);
                    p[axis] = v;
                    poses.push(VehiclePose {
                        position: p,
                        yaw: 0.3,
                    });
                }
                poses.push(VehiclePose {
                    position: Vec3::new(g.x0 + 0.5 * w, g.y0 + 0.5 * h, 3.0),
                    yaw: v,
                });
            }
            let budget = g.walk_budget();
            for vp in &poses {
                let o = cam.origin(vp);
                let (s, c) = vp.yaw.sin_cos();
                for b in &cam.dirs {
                    let d = Vec3::new(c * b.x - s * b.y, s * b.x + c * b.y, b.z);
                    let (_, steps) = g.walk(&scene.prims, o, d, 0.85 * scene.atmosphere.fog_far);
                    assert!(
                        steps < budget,
                        "{name}: pose {vp:?} ray {d:?} hit the budget"
                    );
                }
                // And the whole frame, shading included, comes back.
                let mut out = vec![Vec::new()];
                render_rig(&scene, std::slice::from_ref(&cam), vp, &mut out);
                assert_eq!(out[0].len(), 40 * 14 * 3);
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
