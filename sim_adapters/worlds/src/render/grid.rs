//! The uniform 2-D grid over the primitives, walked cell by cell (a DDA) with empty-space
//! skipping; each cell lists its primitives lowest first.

use super::prims::Prim;
use glam::{Vec2, Vec3};

/// Heights that split the primitives into "reachable" levels for empty-space skipping: a ray
/// above `SKIP_LEVELS[l]` can ignore every cell whose contents end below it (level 0 = empty).
pub(super) const SKIP_LEVELS: [f32; 4] = [0.0, 4.0, 9.0, 14.0];

/// The nearest hit of a ray walking the grid so far.
struct Nearest {
    /// Its distance (the walk's far limit until something is hit).
    best: f32,
    hit: Option<(Vec3, u32)>,
    /// The last few primitives tested: big buildings span many cells.
    mailbox: [u32; 4],
    mb: usize,
}

/// A primitive as a cell lists it: what the walk tests before the exact intersection, inline,
/// so a cell's candidates are read from one run of memory rather than through an index into
/// separate bound arrays (most candidates are rejected by these numbers alone).
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Entry {
    /// Centre of its horizontal bounding circle.
    cx: f32,
    cy: f32,
    /// The circle's radius and its square.
    r: f32,
    r2: f32,
    /// Lowest and highest point.
    bottom: f32,
    ztop: f32,
    /// Index into the scene's primitives.
    k: u32,
}

/// Uniform 2-D grid of primitive entries (compressed rows).
#[derive(Clone, Debug, Default)]
pub(super) struct Grid {
    pub(super) x0: f32,
    pub(super) y0: f32,
    pub(super) cs: f32,
    pub(super) inv_cs: f32,
    pub(super) nx: i32,
    pub(super) ny: i32,
    pub(super) zmax: f32,
    pub(super) start: Vec<u32>,
    /// Cell `c`'s entries are `items[start[c]..start[c + 1]]`, lowest first, so a ray that stays
    /// below an entry along the whole cell stops reading the cell there. In flight the trail runs
    /// through the cells every forward ray walks, at the camera's height, while most rays descend
    /// to the ground beneath it: 44 candidates per ray read before, in both themes.
    pub(super) items: Vec<Entry>,
    /// Highest point of anything in each cell: a ray passing above it skips the cell's tests.
    pub(super) top: Vec<f32>,
    /// Per level, Chebyshev distance (in cells, capped) from each cell to the nearest cell with
    /// something taller than the level: a ray above the level can jump `skip - 1` cells
    /// horizontally without missing anything. Lets rays cross fields, forests and low streets
    /// in a few steps.
    pub(super) skip: [Vec<u8>; SKIP_LEVELS.len()],
}

impl Grid {
    pub(super) fn build(prims: &[Prim], cs: f32) -> Self {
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
        let entries: Vec<Entry> = bounds
            .iter()
            .zip(prims)
            .enumerate()
            .map(|(k, ((a, b, z), prim))| {
                let c = (*a + *b) * 0.5;
                let r = (*b - *a).length() * 0.5;
                Entry {
                    cx: c.x,
                    cy: c.y,
                    r,
                    r2: r * r,
                    bottom: prim.bottom(),
                    ztop: *z,
                    k: k as u32,
                }
            })
            .collect();
        let mut items = vec![Entry::default(); start[ncell] as usize];
        for (e, (a, b, _)) in entries.iter().zip(&bounds) {
            let (i0, i1, j0, j1) = cell_range(*a, *b);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let c = (j * nx + i) as usize;
                    items[fill[c] as usize] = *e;
                    fill[c] += 1;
                }
            }
        }
        // Lowest first, so a walk stops reading a cell at the first entry above the ray (ties in
        // the order of the primitives, as before the entries were inline).
        for c in 0..ncell {
            items[start[c] as usize..start[c + 1] as usize]
                .sort_by(|p, q| p.bottom.total_cmp(&q.bottom).then(p.k.cmp(&q.k)));
        }
        Grid {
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
        }
    }

    /// Nearest primitive hit before `t_max`: (t, normal, primitive index).
    #[inline]
    pub(super) fn trace(
        &self,
        prims: &[Prim],
        o: Vec3,
        d: Vec3,
        t_max: f32,
    ) -> Option<(f32, Vec3, u32)> {
        self.walk(prims, o, d, t_max).0
    }

    /// Most iterations a walk can take: every iteration either moves one cell along x or y, or
    /// jumps strictly forward over at least one empty cell, or descends to a lower skip level;
    /// so a ray visits at most `nx + ny` cells twice over, plus the level changes.
    pub(super) fn walk_budget(&self) -> u32 {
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
        items: &[Entry],
        (z_low, z_high): (f32, f32),
        near: &mut Nearest,
    ) {
        let len2 = d.x * d.x + d.y * d.y;
        let lh = len2.sqrt();
        for e in items {
            if z_high < e.bottom {
                break;
            }
            let wx = e.cx - o.x;
            let wy = e.cy - o.y;
            let tca = wx * d.x + wy * d.y;
            // Scaled by |d_xy|² to avoid divisions.
            let miss = (wx * wx + wy * wy) * len2 - tca * tca > e.r2 * len2;
            let k = e.k;
            if miss
                || tca - e.r * lh > near.best * len2
                || z_low > e.ztop
                || near.mailbox.contains(&k)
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
    pub(super) fn walk(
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
