//! Seeded procedural routes: closed-loop two-lane roads for the ground vehicle and 3-D trails with
//! gates for the flying vehicle, both as arclength-parameterised closed polylines with fast
//! nearest-point queries.
//!
//! Loops are "star-shaped" curves r(θ) = R0·(1 + Σ a_k cos(kθ + φ_k)): a curve with r > 0 that is
//! a single-valued function of θ can never cross itself, so only the minimum curvature radius and
//! the clearance between distant parts of the loop have to be checked (and amplitudes shrunk
//! until they pass).

use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::{PI, TAU};

/// Lane width of the built-in roads, metres.
pub const LANE_WIDTH: f32 = 3.5;
/// Half the width of the two-lane road, metres.
pub const ROAD_HALF_WIDTH: f32 = LANE_WIDTH;

/// Wrap an angle into [-π, π).
pub fn wrap_angle(a: f32) -> f32 {
    let mut x = (a + PI) % TAU;
    if x < 0.0 {
        x += TAU;
    }
    x - PI
}

/// Nearest point of a path to a query point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Segment index (segment i runs from vertex i to vertex i+1, wrapping).
    pub segment: usize,
    /// Arclength of the nearest point, in [0, length).
    pub s: f32,
    /// Signed distance, + = query point right of the direction of travel.
    pub lateral: f32,
    pub point: Vec2,
    /// Direction of travel at the nearest point, radians from +x, + = counter-clockwise.
    pub heading: f32,
}

/// A closed 2-D polyline parameterised by arclength.
#[derive(Clone, Debug)]
pub struct Path2 {
    pts: Vec<Vec2>,
    /// Arclength at each vertex; `cum[n] == length`.
    cum: Vec<f32>,
    /// Heading of each segment.
    seg_heading: Vec<f32>,
    /// Smoothed signed curvature at each vertex (1/m, + = turning left).
    curvature: Vec<f32>,
    length: f32,
}

impl Path2 {
    /// Build from at least 3 distinct vertices; the last vertex connects back to the first.
    pub fn new(pts: Vec<Vec2>) -> Self {
        let n = pts.len();
        assert!(n >= 3, "a closed path needs at least 3 vertices");
        let mut cum = Vec::with_capacity(n + 1);
        let mut seg_heading = Vec::with_capacity(n);
        let mut acc = 0.0f32;
        for i in 0..n {
            cum.push(acc);
            let d = pts[(i + 1) % n] - pts[i];
            seg_heading.push(d.y.atan2(d.x));
            acc += d.length();
        }
        cum.push(acc);
        let mut raw = vec![0.0f32; n];
        for (i, k) in raw.iter_mut().enumerate() {
            let prev = (i + n - 1) % n;
            let l_prev = cum[prev + 1] - cum[prev];
            let l_next = cum[i + 1] - cum[i];
            let l = 0.5 * (l_prev + l_next);
            *k = wrap_angle(seg_heading[i] - seg_heading[prev]) / l.max(1e-3);
        }
        // A 5-tap moving average: the expert uses curvature as feedforward, and raw finite
        // differences of a 1 m polyline are noisy enough to make the steering jitter.
        let curvature = (0..n)
            .map(|i| (0..5).map(|k| raw[(i + n + k - 2) % n]).sum::<f32>() / 5.0)
            .collect();
        Path2 {
            pts,
            cum,
            seg_heading,
            curvature,
            length: acc,
        }
    }

    pub fn length(&self) -> f32 {
        self.length
    }

    pub fn points(&self) -> &[Vec2] {
        &self.pts
    }

    pub fn len(&self) -> usize {
        self.pts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// Arclength at vertex `i`.
    pub fn s_at_vertex(&self, i: usize) -> f32 {
        self.cum[i % self.pts.len()]
    }

    fn wrap_s(&self, s: f32) -> f32 {
        let mut x = s % self.length;
        if x < 0.0 {
            x += self.length;
        }
        x
    }

    /// Segment containing arclength `s` (wrapped) and the fraction along it.
    fn locate(&self, s: f32) -> (usize, f32) {
        let s = self.wrap_s(s);
        let n = self.pts.len();
        let i = self.cum[..n].partition_point(|&c| c <= s).saturating_sub(1);
        let seg_len = self.cum[i + 1] - self.cum[i];
        (i, ((s - self.cum[i]) / seg_len.max(1e-6)).clamp(0.0, 1.0))
    }

    pub fn point_at(&self, s: f32) -> Vec2 {
        let (i, f) = self.locate(s);
        let n = self.pts.len();
        self.pts[i].lerp(self.pts[(i + 1) % n], f)
    }

    pub fn heading_at(&self, s: f32) -> f32 {
        self.seg_heading[self.locate(s).0]
    }

    pub fn curvature_at(&self, s: f32) -> f32 {
        let (i, f) = self.locate(s);
        let n = self.pts.len();
        self.curvature[i] * (1.0 - f) + self.curvature[(i + 1) % n] * f
    }

    /// Largest |curvature| along the path.
    pub fn max_abs_curvature(&self) -> f32 {
        self.curvature.iter().fold(0.0f32, |m, k| m.max(k.abs()))
    }

    fn project_segment(&self, i: usize, p: Vec2) -> (f32, Projection) {
        let n = self.pts.len();
        let a = self.pts[i];
        let b = self.pts[(i + 1) % n];
        let ab = b - a;
        let len2 = ab.length_squared().max(1e-12);
        let u = ((p - a).dot(ab) / len2).clamp(0.0, 1.0);
        let q = a + ab * u;
        let seg_len = self.cum[i + 1] - self.cum[i];
        let t = ab / len2.sqrt();
        let lateral_sign = (p - a).perp_dot(t); // > 0 when p is right of a→b
        let dist = (p - q).length();
        let lateral = if lateral_sign < 0.0 { -dist } else { dist };
        let mut s = self.cum[i] + u * seg_len;
        if s >= self.length {
            s -= self.length;
        }
        (
            dist * dist,
            Projection {
                segment: i,
                s,
                lateral,
                point: q,
                heading: self.seg_heading[i],
            },
        )
    }

    /// Nearest point over the whole path: O(n), for set-up work.
    pub fn project(&self, p: Vec2) -> Projection {
        let mut best = self.project_segment(0, p);
        for i in 1..self.pts.len() {
            let c = self.project_segment(i, p);
            if c.0 < best.0 {
                best = c;
            }
        }
        best.1
    }

    /// Nearest point among the segments within `window` of segment `hint`: O(window), for
    /// per-step tracking where the vehicle moves at most a few segments per step.
    pub fn project_near(&self, p: Vec2, hint: usize, window: usize) -> Projection {
        let n = self.pts.len();
        if 2 * window + 1 >= n {
            return self.project(p);
        }
        let start = hint % n + n - window;
        let mut best = self.project_segment(start % n, p);
        for k in 1..=2 * window {
            let c = self.project_segment((start + k) % n, p);
            if c.0 < best.0 {
                best = c;
            }
        }
        best.1
    }

    /// Signed arclength difference `b - a` taken the short way round the loop.
    pub fn ds(&self, a: f32, b: f32) -> f32 {
        let mut d = b - a;
        let half = 0.5 * self.length;
        if d > half {
            d -= self.length;
        } else if d < -half {
            d += self.length;
        }
        d
    }

    /// The path shifted sideways by `offset` metres (+ = right of the direction of travel).
    pub fn offset(&self, offset: f32) -> Path2 {
        let n = self.pts.len();
        let pts = (0..n)
            .map(|i| {
                let h0 = self.seg_heading[(i + n - 1) % n];
                let h1 = self.seg_heading[i];
                let h = h0 + 0.5 * wrap_angle(h1 - h0);
                let right = Vec2::new(h.sin(), -h.cos());
                self.pts[i] + right * offset
            })
            .collect();
        Path2::new(pts)
    }
}

/// Parameters of a random star-shaped loop.
struct LoopSpec {
    radius: (f32, f32),
    /// Relative amplitude budget of the harmonics.
    wobble: f32,
    min_radius: f32,
    /// Minimum distance between parts of the loop that are far apart along it.
    clearance: f32,
    spacing: f32,
}

/// Generate a closed loop, counter-clockwise, starting at θ = 0, resampled at about `spacing`.
fn star_loop(rng: &mut ChaCha8Rng, spec: &LoopSpec) -> Vec<Vec2> {
    let r0 = rng.gen_range(spec.radius.0..spec.radius.1);
    let harmonics: Vec<(f32, f32, f32)> = (2..=5)
        .map(|k| {
            let k = k as f32;
            let a = rng.gen_range(0.0..spec.wobble) / k.powf(0.8);
            (k, a, rng.gen_range(0.0..TAU))
        })
        .collect();
    let mut scale = 1.0f32;
    const M: usize = 4096;
    loop {
        let eval = |th: f32| -> (f32, f32, f32) {
            let (mut r, mut dr, mut ddr) = (1.0f32, 0.0f32, 0.0f32);
            for &(k, a, ph) in &harmonics {
                let a = a * scale;
                let (s, c) = (k * th + ph).sin_cos();
                r += a * c;
                dr -= a * k * s;
                ddr -= a * k * k * c;
            }
            (r0 * r, r0 * dr, r0 * ddr)
        };
        let mut dense = Vec::with_capacity(M);
        let mut ok = true;
        for j in 0..M {
            let th = TAU * j as f32 / M as f32;
            let (r, dr, ddr) = eval(th);
            if r < 0.3 * r0 {
                ok = false;
            }
            let k = (r * r + 2.0 * dr * dr - r * ddr) / (r * r + dr * dr).powf(1.5);
            if k.abs() * spec.min_radius > 1.0 {
                ok = false;
            }
            dense.push(Vec2::new(r * th.cos(), r * th.sin()));
        }
        if ok {
            ok = clearance_ok(&dense, spec.clearance);
        }
        if ok || scale < 1e-3 {
            return resample(&dense, spec.spacing);
        }
        scale *= 0.8;
    }
}

/// Whether parts of the loop more than `π·clearance` apart along it stay `clearance` apart.
fn clearance_ok(dense: &[Vec2], clearance: f32) -> bool {
    let step = (dense.len() / 256).max(1);
    let sub: Vec<Vec2> = dense.iter().step_by(step).copied().collect();
    let mut cum = vec![0.0f32; sub.len()];
    for i in 1..sub.len() {
        cum[i] = cum[i - 1] + (sub[i] - sub[i - 1]).length();
    }
    let total = cum[sub.len() - 1] + (sub[0] - sub[sub.len() - 1]).length();
    let min_sep = PI * clearance;
    for i in 0..sub.len() {
        for j in i + 1..sub.len() {
            let along = (cum[j] - cum[i]).min(total - (cum[j] - cum[i]));
            if along > min_sep && sub[i].distance(sub[j]) < clearance {
                return false;
            }
        }
    }
    true
}

/// Resample a dense closed polyline at (nearly) uniform arclength spacing.
fn resample(dense: &[Vec2], spacing: f32) -> Vec<Vec2> {
    let n = dense.len();
    let mut cum = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    for i in 0..n {
        cum.push(acc);
        acc += (dense[(i + 1) % n] - dense[i]).length();
    }
    cum.push(acc);
    let m = ((acc / spacing).round() as usize).max(8);
    let ds = acc / m as f32;
    let mut out = Vec::with_capacity(m);
    let mut i = 0;
    for j in 0..m {
        let s = j as f32 * ds;
        while cum[i + 1] < s {
            i += 1;
        }
        let f = (s - cum[i]) / (cum[i + 1] - cum[i]).max(1e-9);
        out.push(dense[i].lerp(dense[(i + 1) % n], f));
    }
    out
}

/// A closed two-lane road; vehicles drive counter-clockwise in the right lane.
#[derive(Clone, Debug)]
pub struct RoadTrack {
    /// Road axis (between the two lanes).
    pub centre: Path2,
    /// Centre of the right lane: the reference the cross-track error is measured against.
    pub reference: Path2,
    pub lane_width: f32,
}

impl RoadTrack {
    /// The road of `seed`: radius 60–150 m, curvature radius ≥ 25 m on the axis.
    pub fn generate(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0052_4f41_4421);
        let spec = LoopSpec {
            radius: (60.0, 150.0),
            wobble: 0.35,
            min_radius: 25.0,
            clearance: 45.0,
            spacing: 1.0,
        };
        let centre = Path2::new(star_loop(&mut rng, &spec));
        let reference = centre.offset(0.5 * LANE_WIDTH);
        RoadTrack {
            centre,
            reference,
            lane_width: LANE_WIDTH,
        }
    }
}

/// A gate of a flying trail: a square frame the trail passes through.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gate {
    /// Centre of the opening, world frame.
    pub centre: glam::Vec3,
    /// Direction of the trail through the gate, radians.
    pub heading: f32,
    /// Arclength along the trail.
    pub s: f32,
}

/// Inner half-width and half-height of a gate opening, metres.
pub const GATE_HALF_OPENING: f32 = 3.0;

/// A closed 3-D trail: a horizontal loop with an altitude profile, and gates along it.
#[derive(Clone, Debug)]
pub struct Trail3 {
    pub path: Path2,
    /// Altitude at each vertex of `path`, metres above ground.
    alt: Vec<f32>,
    pub gates: Vec<Gate>,
}

impl Trail3 {
    /// Altitude band of the built-in trails.
    pub const MIN_ALT: f32 = 8.0;
    pub const MAX_ALT: f32 = 25.0;

    /// The trail of `seed`: radius 70–140 m, curvature radius ≥ 30 m, altitude 8–25 m, a gate
    /// about every 45 m.
    pub fn generate(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0054_5241_494c);
        let spec = LoopSpec {
            radius: (70.0, 140.0),
            wobble: 0.3,
            min_radius: 30.0,
            clearance: 50.0,
            spacing: 1.0,
        };
        let path = Path2::new(star_loop(&mut rng, &spec));
        let l = path.length();
        let mid = rng.gen_range(13.0..19.0);
        // Whole numbers of periods keep the profile continuous where the loop closes.
        let waves: Vec<(f32, f32, f32)> = (1..=3)
            .map(|k| {
                (
                    k as f32,
                    rng.gen_range(1.0..4.5) / k as f32,
                    rng.gen_range(0.0..TAU),
                )
            })
            .collect();
        let alt = (0..path.len())
            .map(|i| {
                let s = path.s_at_vertex(i);
                let z = mid
                    + waves
                        .iter()
                        .map(|&(k, a, ph)| a * (TAU * k * s / l + ph).sin())
                        .sum::<f32>();
                z.clamp(Self::MIN_ALT, Self::MAX_ALT)
            })
            .collect();
        let mut trail = Trail3 {
            path,
            alt,
            gates: Vec::new(),
        };
        let n_gates = (l / 45.0).floor().max(1.0) as usize;
        trail.gates = (0..n_gates)
            .map(|g| {
                let s = (g as f32 + 0.5) * l / n_gates as f32;
                let p = trail.path.point_at(s);
                Gate {
                    centre: p.extend(trail.z_at(s)),
                    heading: trail.path.heading_at(s),
                    s,
                }
            })
            .collect();
        trail
    }

    /// Reference altitude at arclength `s`.
    pub fn z_at(&self, s: f32) -> f32 {
        let (i, f) = self.path.locate(s);
        let n = self.alt.len();
        self.alt[i] * (1.0 - f) + self.alt[(i + 1) % n] * f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roads_are_valid_loops() {
        for seed in 0..8 {
            let t = RoadTrack::generate(seed);
            let l = t.centre.length();
            assert!(l > 300.0 && l < 1300.0, "seed {seed}: length {l}");
            // Curvature radius ≥ ~25 m (smoothed finite differences, so allow some slack).
            assert!(t.centre.max_abs_curvature() < 1.0 / 20.0, "seed {seed}");
            // The reference is the right lane: 1.75 m right of the axis everywhere.
            for i in (0..t.reference.len()).step_by(37) {
                let p = t.reference.points()[i];
                let pr = t.centre.project(p);
                assert!(
                    (pr.lateral - 1.75).abs() < 0.05,
                    "seed {seed}: {}",
                    pr.lateral
                );
            }
        }
    }

    #[test]
    fn projection_signs_and_local_search() {
        let t = RoadTrack::generate(3);
        let c = &t.centre;
        let s = 100.0;
        let p = c.point_at(s);
        let h = c.heading_at(s);
        let right = Vec2::new(h.sin(), -h.cos());
        let q = c.project(p + right * 2.0);
        assert!((q.lateral - 2.0).abs() < 0.05);
        assert!((q.s - s).abs() < 0.1);
        let near = c.project_near(p - right * 1.5, q.segment, 10);
        assert!((near.lateral + 1.5).abs() < 0.05);
        assert!((c.ds(c.length() - 1.0, 1.0) - 2.0).abs() < 1e-3);
    }

    #[test]
    fn trails_stay_in_altitude_band_with_gates() {
        for seed in 0..4 {
            let t = Trail3::generate(seed);
            assert!(t.gates.len() >= 8);
            for i in 0..t.path.len() {
                let z = t.z_at(t.path.s_at_vertex(i));
                assert!((Trail3::MIN_ALT..=Trail3::MAX_ALT).contains(&z));
            }
        }
    }
}
