//! The primitives a scene is built of (boxes turned about the vertical, upright cylinders and
//! cones, spheres) and their ray intersections.

use super::EPS;
use glam::{Vec2, Vec3, Vec3A};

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
    pub(super) fn bottom(&self) -> f32 {
        match self.shape {
            Shape::Box { centre, half, .. } => centre.z - half.z,
            Shape::Cylinder { z0, .. } | Shape::Cone { z0, .. } => z0,
            Shape::Sphere { centre, radius } => centre.z - radius,
        }
    }

    /// Horizontal bounds and top.
    pub(super) fn bounds(&self) -> (Vec2, Vec2, f32) {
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

    /// Nearest hit with EPS < t < t_max: distance and outward unit normal (frames use
    /// [`Self::intersect_from`]; the tests' brute force uses this).
    #[cfg(test)]
    pub(super) fn intersect(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, Vec3)> {
        self.intersect_from(&self.prepare(o), o, d, t_max)
    }

    /// What every ray from `o` needs and that does not depend on its direction: a frame's rays
    /// share their origin, so this is computed once per frame and primitive in view.
    #[inline]
    pub(super) fn prepare(&self, o: Vec3) -> Prepared {
        match self.shape {
            Shape::Box {
                centre,
                half,
                cos,
                sin,
            } => {
                let p = o - centre;
                let lo = Vec3::new(cos * p.x + sin * p.y, -sin * p.x + cos * p.y, p.z);
                Prepared::Box {
                    near: -half - lo,
                    far: half - lo,
                }
            }
            Shape::Cylinder { centre, radius, .. } => {
                let p = o.truncate() - centre;
                Prepared::Cylinder {
                    p,
                    c: p.length_squared() - radius * radius,
                }
            }
            Shape::Sphere { centre, radius } => {
                let p = o - centre;
                Prepared::Sphere {
                    p,
                    c: p.length_squared() - radius * radius,
                }
            }
            Shape::Cone {
                centre,
                radius,
                z0,
                z1,
            } => {
                let h = z1 - z0;
                let k2 = (radius / h) * (radius / h);
                let p = o.truncate() - centre;
                let top = z1 - o.z;
                Prepared::Cone {
                    p,
                    top,
                    k2,
                    c: p.length_squared() - k2 * top * top,
                }
            }
        }
    }

    /// [`Self::intersect`] with the ray's origin already [`Self::prepare`]d.
    #[inline(always)]
    pub(super) fn intersect_from(
        &self,
        prep: &Prepared,
        o: Vec3,
        d: Vec3,
        t_max: f32,
    ) -> Option<(f32, Vec3)> {
        match (*prep, self.shape) {
            (Prepared::Box { near, far }, Shape::Box { cos, sin, .. }) => {
                hit_box(d, t_max, (near, far), (cos, sin))
            }
            (Prepared::Cylinder { p, c }, Shape::Cylinder { radius, z0, z1, .. }) => {
                hit_cylinder(o, d, t_max, (p, c), radius, (z0, z1))
            }
            (Prepared::Sphere { p, c }, Shape::Sphere { radius, .. }) => {
                hit_sphere(d, t_max, (p, c), radius)
            }
            (Prepared::Cone { p, top, k2, c }, Shape::Cone { radius, z0, z1, .. }) => {
                hit_cone(o, d, t_max, (p, top, k2, c), radius, z1 - z0, z0)
            }
            // Prepared for another primitive: cannot happen, every preparation is made from
            // the primitive it is used with; answering "no hit" keeps a frame drawable.
            _ => None,
        }
    }
}

/// A primitive's direction-independent intersection terms for one ray origin.
#[derive(Clone, Copy, Debug)]
pub(super) enum Prepared {
    /// Slab distances in the box's own frame: −half − origin and half − origin.
    Box { near: Vec3, far: Vec3 },
    /// Horizontal offset from the axis and its squared length minus the squared radius.
    Cylinder { p: Vec2, c: f32 },
    /// Offset from the centre and its squared length minus the squared radius.
    Sphere { p: Vec3, c: f32 },
    /// Horizontal offset, height below the apex, squared slope and the quadric's constant.
    Cone { p: Vec2, top: f32, k2: f32, c: f32 },
}

impl Default for Prepared {
    fn default() -> Self {
        Prepared::Sphere {
            p: Vec3::ZERO,
            c: 0.0,
        }
    }
}

/// A box turned by (cos, sin) about the vertical: slabs in its own frame.
#[inline(always)]
fn hit_box(
    d: Vec3,
    t_max: f32,
    (near, far): (Vec3, Vec3),
    (cos, sin): (f32, f32),
) -> Option<(f32, Vec3)> {
    // In SIMD lanes (Vec3A): one division and one min / max for all three slabs.
    let ld = Vec3A::new(cos * d.x + sin * d.y, -sin * d.x + cos * d.y, d.z);
    let inv = ld.recip();
    let t1 = Vec3A::from(near) * inv;
    let t2 = Vec3A::from(far) * inv;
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
    (p, c): (Vec2, f32),
    radius: f32,
    (z0, z1): (f32, f32),
) -> Option<(f32, Vec3)> {
    let dd = d.truncate();
    let a = dd.length_squared();
    let mut best: Option<(f32, Vec3)> = None;
    if a > 1e-12 {
        let b = p.dot(dd);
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
fn hit_sphere(d: Vec3, t_max: f32, (p, c): (Vec3, f32), radius: f32) -> Option<(f32, Vec3)> {
    let b = p.dot(d);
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

/// An upright cone (apex `h` above its base at z0) and its base disc (seen from below).
#[inline(always)]
fn hit_cone(
    o: Vec3,
    d: Vec3,
    t_max: f32,
    (p, top, k2, c): (Vec2, f32, f32, f32),
    radius: f32,
    h: f32,
    z0: f32,
) -> Option<(f32, Vec3)> {
    let dd = d.truncate();
    let a = dd.length_squared() - k2 * d.z * d.z;
    let b = p.dot(dd) + k2 * top * d.z;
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
