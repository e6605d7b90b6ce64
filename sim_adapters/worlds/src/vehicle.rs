//! What both built-in vehicles share: cameras built from the rig, seeded noise, the path
//! tracker their experts steer with.

use crate::render::Camera;
use crate::track::wrap_angle;
use bridge::wire::CameraInfo;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use sim::RigConfig;

pub(crate) fn build_cameras(infos: &[CameraInfo], rig: &RigConfig) -> Vec<Camera> {
    infos
        .iter()
        .map(|c| Camera::new(c.pose, c.hfov_deg, rig.width, rig.height))
        .collect()
}

/// Standard normal sample (Box–Muller), from our own seeded generator.
pub(crate) fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
    let u2: f32 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Heading-loop path tracker shared by both families: curvature command (1/m, + = left) that
/// steers the heading error towards `atan(k_e·e)` on top of the path's own curvature. Linearised,
/// the lateral error obeys e'' + 2ζω e' + ω² e = 0 with ω ≈ 0.9 rad/s, ζ ≈ 1.1 at any speed; the
/// atan keeps the approach angle bounded when the vehicle is far off.
pub(crate) fn track_curvature(
    speed: f32,
    lateral: f32,
    heading_error: f32,
    path_curvature: f32,
) -> f32 {
    let v = speed.max(0.5);
    let k_psi = 2.0 / v;
    let omega = 0.9f32;
    let k_e = omega * omega / (v * v * k_psi);
    let desired = (k_e * lateral).atan();
    path_curvature + k_psi * (desired - wrap_angle(heading_error))
}
