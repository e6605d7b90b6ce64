//! The road raster: signed lateral offset and arclength around a path, for O(1) ground shading.

use super::FAR_OFFSET;
use crate::track::Path2;
use glam::Vec2;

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
        self.locate(x, y)
            .map_or((FAR_OFFSET, 0.0), |s| (s.offset(), s.arclength()))
    }

    /// The raster cell and weights at a ground point inside the raster, from which the offset
    /// and, only where a texture needs it, the arclength are interpolated.
    #[inline]
    pub(super) fn locate(&self, x: f32, y: f32) -> Option<Spot<'_>> {
        let fx = (x - self.x0) * self.inv_res;
        let fy = (y - self.y0) * self.inv_res;
        if !(fx >= 0.0 && fy >= 0.0 && fx < (self.nx - 1) as f32 && fy < (self.ny - 1) as f32) {
            return None;
        }
        let ix = fx as usize;
        let iy = fy as usize;
        Some(Spot {
            raster: self,
            i: iy * self.nx + ix,
            tx: fx - ix as f32,
            ty: fy - iy as f32,
        })
    }
}

/// A ground point located in a [`RoadRaster`].
#[derive(Clone, Copy)]
pub(super) struct Spot<'a> {
    raster: &'a RoadRaster,
    i: usize,
    tx: f32,
    ty: f32,
}

impl Spot<'_> {
    /// Signed lateral offset, bilinear.
    #[inline]
    pub(super) fn offset(&self) -> f32 {
        let r = self.raster;
        let (i, tx, ty) = (self.i, self.tx, self.ty);
        let (a, b) = (r.data[i][0], r.data[i + 1][0]);
        let (c, d) = (r.data[i + r.nx][0], r.data[i + r.nx + 1][0]);
        (a * (1.0 - tx) + b * tx) * (1.0 - ty) + (c * (1.0 - tx) + d * tx) * ty
    }

    /// Arclength, bilinear in differences: it jumps by the loop length where the loop closes.
    #[inline]
    pub(super) fn arclength(&self) -> f32 {
        let r = self.raster;
        let (i, tx, ty) = (self.i, self.tx, self.ty);
        let a = r.data[i][1];
        let half = 0.5 * r.length;
        let rel = |v: f32| {
            let dd = v - a;
            if dd > half {
                dd - r.length
            } else if dd < -half {
                dd + r.length
            } else {
                dd
            }
        };
        let (b, c, d) = (
            r.data[i + 1][1],
            r.data[i + r.nx][1],
            r.data[i + r.nx + 1][1],
        );
        a + (rel(b) * tx) * (1.0 - ty) + (rel(c) * (1.0 - tx) + rel(d) * tx) * ty
    }
}
