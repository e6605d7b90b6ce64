//! Screen-space bins of one camera frame: which primitives can cover which pixels, nearest first.
//!
//! A scene has a few hundred to a few thousand primitives and a frame 13,200 rays, so it pays to
//! work per primitive once per frame rather than per ray: each primitive's bounding box is
//! culled against the fog distance and the view, projected to a pixel rectangle, and listed in
//! every tile of the image that rectangle touches, ordered by its nearest possible distance. A
//! ray then reads only its tile's list and stops at the first entry that starts beyond its best
//! hit. This replaced a 2-D grid walked per ray (a flying ray took 12.5 grid steps and a few tens
//! of candidate tests, now a few candidates), and it finds exactly the nearest hit a brute-force
//! test of every primitive would.

use super::camera::Camera;
use super::prims::{Prepared, Prim, Shape};
use glam::{Mat3, Vec3};

/// Tile size in pixels: a list read by 32 rays, small enough that a primitive's rectangle fills
/// most of the tiles it is listed in.
const TILE_W: usize = 8;
const TILE_H: usize = 4;

/// Camera-frame depth below which a box corner counts as behind the camera: a hit needs
/// t > [`super::EPS`], and every ray of a camera with under 120° of field has a forward
/// component above one half, so nothing this close can be hit.
const NEAR: f32 = 0.5 * super::EPS;

/// Slack, in pixels, around each projected rectangle: the ray directions and this projection
/// are computed along different float paths.
const SLACK: f32 = 0.25;

/// A primitive's bounds, precomputed per scene: its axis-aligned box, for the distance, and the
/// tightest box around it, for the projection (a building turned 30° fills a third less of the
/// screen than its axis-aligned box).
#[derive(Clone, Copy, Debug)]
pub(super) struct Aabb {
    pub(super) lo: Vec3,
    pub(super) hi: Vec3,
    /// One corner of the tight box and its three edges from there.
    corner: Vec3,
    edges: [Vec3; 3],
}

impl Aabb {
    pub(super) fn of(prim: &Prim) -> Self {
        let (a, b, top) = prim.bounds();
        let (lo, hi) = (a.extend(prim.bottom()), b.extend(top));
        let (corner, edges) = match prim.shape {
            Shape::Box {
                centre,
                half,
                cos,
                sin,
            } => {
                let turn = |x: f32, y: f32| Vec3::new(cos * x - sin * y, sin * x + cos * y, 0.0);
                (
                    centre + turn(-half.x, -half.y) - Vec3::Z * half.z,
                    [
                        turn(2.0 * half.x, 0.0),
                        turn(0.0, 2.0 * half.y),
                        Vec3::Z * (2.0 * half.z),
                    ],
                )
            }
            _ => {
                let e = hi - lo;
                (lo, [Vec3::X * e.x, Vec3::Y * e.y, Vec3::Z * e.z])
            }
        };
        Aabb {
            lo,
            hi,
            corner,
            edges,
        }
    }

    /// Distance from `p` to the nearest point of the box (0 inside): no ray from `p` reaches
    /// anything inside it sooner.
    #[inline]
    fn distance(&self, p: Vec3) -> f32 {
        let d = (self.lo - p).max(p - self.hi).max(Vec3::ZERO);
        d.length()
    }
}

/// One primitive as a tile lists it.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Candidate {
    /// No hit on it is nearer than this.
    pub(super) t_near: f32,
    /// Inclusive pixel rectangle its projection can cover (a rig is at most 4,096 pixels a side,
    /// `RigConfig::validate`).
    pub(super) c0: u16,
    pub(super) c1: u16,
    pub(super) r0: u16,
    pub(super) r1: u16,
    /// Index into the scene's primitives.
    pub(super) k: u32,
    /// Its intersection terms for this frame's ray origin.
    pub(super) prep: Prepared,
}

/// The tiles of one frame.
#[derive(Clone, Debug, Default)]
pub(super) struct FrameBins {
    tiles_x: usize,
    /// Tile `i`'s candidates are `items[start[i]..start[i + 1]]`, nearest first.
    start: Vec<u32>,
    items: Vec<Candidate>,
    /// Primitives in view, for statistics.
    pub(super) visible: usize,
}

impl FrameBins {
    /// Bins for `cam` with its origin at `o` and its rays turned by the vehicle's `yaw`,
    /// keeping only primitives nearer than `t_cap` (no ray looks further).
    pub(super) fn build(
        prims: &[Prim],
        boxes: &[Aabb],
        cam: &Camera,
        o: Vec3,
        yaw: f32,
        t_cap: f32,
    ) -> Self {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let tiles_x = w.div_ceil(TILE_W);
        let tiles_y = h.div_ceil(TILE_H);
        let mut bins = FrameBins {
            tiles_x,
            start: vec![0; tiles_x * tiles_y + 1],
            items: Vec::new(),
            visible: 0,
        };
        // A NaN or infinite pose sees no primitive (its rays shade as NaN, i.e. black, anyway).
        if !o.is_finite() || !yaw.is_finite() || w == 0 || h == 0 {
            return bins;
        }
        // World → camera frame (x forward, y left, z up): undo the yaw, then the mount.
        let to_cam = cam.world_to_camera(yaw);
        let (sx, sy) = (0.5 * w as f32 / cam.tan_h, 0.5 * h as f32 / cam.tan_v);
        let (cx, cy) = (0.5 * w as f32, 0.5 * h as f32);
        let mut visible: Vec<Candidate> = Vec::new();
        for (k, b) in boxes.iter().enumerate() {
            let t_near = b.distance(o);
            if t_near >= t_cap {
                continue;
            }
            let Some((c0, c1, r0, r1)) = project_box(b, o, &to_cam, (sx, sy), (cx, cy)) else {
                continue;
            };
            if c1 < 0.0 || r1 < 0.0 || c0 > w as f32 || r0 > h as f32 {
                continue;
            }
            // Pixel c is hit through its centre c + 0.5.
            let lo_px = |v: f32| (v - 0.5 - SLACK).ceil().max(0.0);
            let hi_px = |v: f32, n: usize| (v - 0.5 + SLACK).floor().min((n - 1) as f32);
            let (pc0, pc1) = (lo_px(c0), hi_px(c1, w));
            let (pr0, pr1) = (lo_px(r0), hi_px(r1, h));
            if pc0 > pc1 || pr0 > pr1 {
                continue;
            }
            visible.push(Candidate {
                t_near,
                c0: pc0 as u16,
                c1: pc1 as u16,
                r0: pr0 as u16,
                r1: pr1 as u16,
                k: k as u32,
                prep: prims[k].prepare(o),
            });
        }
        // Nearest first; ties in primitive order, so frames do not depend on the sort.
        visible.sort_unstable_by(|a, b| a.t_near.total_cmp(&b.t_near).then(a.k.cmp(&b.k)));
        bins.visible = visible.len();
        let tile_range = |c: &Candidate| {
            (
                c.c0 as usize / TILE_W,
                c.c1 as usize / TILE_W,
                c.r0 as usize / TILE_H,
                c.r1 as usize / TILE_H,
            )
        };
        for c in &visible {
            let (tx0, tx1, ty0, ty1) = tile_range(c);
            for ty in ty0..=ty1 {
                for tx in tx0..=tx1 {
                    bins.start[ty * tiles_x + tx + 1] += 1;
                }
            }
        }
        for i in 1..bins.start.len() {
            bins.start[i] += bins.start[i - 1];
        }
        let total = bins.start[bins.start.len() - 1] as usize;
        let mut fill: Vec<u32> = bins.start[..bins.start.len() - 1].to_vec();
        bins.items = vec![Candidate::default(); total];
        for c in &visible {
            let (tx0, tx1, ty0, ty1) = tile_range(c);
            for ty in ty0..=ty1 {
                for tx in tx0..=tx1 {
                    let f = &mut fill[ty * tiles_x + tx];
                    bins.items[*f as usize] = *c;
                    *f += 1;
                }
            }
        }
        bins
    }

    /// The candidates of the tile holding pixel (`col`, `row`).
    #[inline]
    pub(super) fn tile(&self, col: usize, row: usize) -> &[Candidate] {
        let i = (row / TILE_H) * self.tiles_x + col / TILE_W;
        &self.items[self.start[i] as usize..self.start[i + 1] as usize]
    }
}

/// Pixel-coordinate bounds (column min, max, row min, max) of a tight box's projection, or `None`
/// when it lies wholly behind the camera. The part of the box behind the near plane is cut off:
/// its bound is that of the corners in front and of the points where its edges cross the plane.
#[inline]
fn project_box(
    b: &Aabb,
    o: Vec3,
    to_cam: &Mat3,
    (sx, sy): (f32, f32),
    (cx, cy): (f32, f32),
) -> Option<(f32, f32, f32, f32)> {
    let base = *to_cam * (b.corner - o);
    let axes = b.edges.map(|e| *to_cam * e);
    let corner = |i: usize| {
        let mut p = base;
        for (bit, a) in axes.iter().enumerate() {
            if i & (1 << bit) != 0 {
                p += *a;
            }
        }
        p
    };
    let corners: [Vec3; 8] = std::array::from_fn(corner);
    let (mut c0, mut c1, mut r0, mut r1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
    let mut add = |p: Vec3| {
        let inv = 1.0 / p.x;
        let c = cx - p.y * inv * sx;
        let r = cy - p.z * inv * sy;
        c0 = c0.min(c);
        c1 = c1.max(c);
        r0 = r0.min(r);
        r1 = r1.max(r);
    };
    let mut any = false;
    for (i, p) in corners.iter().enumerate() {
        if p.x >= NEAR {
            add(*p);
            any = true;
        }
        // Each edge once: from a corner to the one that differs in a bit it lacks.
        for bit in 0..3 {
            if i & (1 << bit) == 0 {
                let q = corners[i | (1 << bit)];
                if (p.x >= NEAR) != (q.x >= NEAR) {
                    let s = (NEAR - p.x) / (q.x - p.x);
                    add(*p + (q - *p) * s);
                }
            }
        }
    }
    any.then_some((c0, c1, r0, r1))
}
