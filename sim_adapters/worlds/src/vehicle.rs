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

/// Gains of the heading-loop path tracker, per vehicle. Linearised, the lateral error obeys
/// e'' + h·e' + ω²·e = 0 at any speed, with h the heading rate: the tracker's bandwidth ω
/// (rad/s) sets how hard the expert answers a lateral offset, and so the label correction a
/// side camera is declared.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tracker {
    /// Bandwidth of the lateral loop, rad/s.
    pub omega: f32,
    /// Rate at which the heading error decays, 1/s (2ζω).
    pub heading_rate: f32,
}

/// Heading-loop path tracker shared by both families: curvature command (1/m, + = left) that
/// steers the heading error towards `atan(k_e·e)` on top of the path's own curvature; the atan
/// keeps the approach angle bounded when the vehicle is far off.
pub(crate) fn track_curvature(
    tracker: Tracker,
    speed: f32,
    lateral: f32,
    heading_error: f32,
    path_curvature: f32,
) -> f32 {
    let v = speed.max(0.5);
    let k_psi = tracker.heading_rate / v;
    let omega = tracker.omega;
    let k_e = omega * omega / (v * v * k_psi);
    let desired = (k_e * lateral).atan();
    path_curvature + k_psi * (desired - wrap_angle(heading_error))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lateral error after an offset of 1 m on a straight path, heading aligned, every
    /// `dt` for `secs`.
    fn settle(tracker: Tracker, speed: f32, secs: f32) -> Vec<f32> {
        let dt = 0.01;
        let (mut e, mut psi) = (1.0f32, 0.0f32);
        (0..(secs / dt) as usize)
            .map(|_| {
                // `lateral` is positive right of the path, the curvature positive left.
                let kappa = track_curvature(tracker, speed, e, psi, 0.0);
                psi += speed * kappa * dt;
                e -= speed * psi.sin() * dt;
                e
            })
            .collect()
    }

    /// Both experts return to the path without overshoot at their bandwidth, at any speed.
    #[test]
    fn trackers_settle_without_overshoot_at_their_bandwidth() {
        for speed in [4.0f32, 8.0, 12.0] {
            for (tracker, omega) in [
                (crate::ground::TRACKER, 1.8f32),
                (crate::flying::TRACKER, 1.8),
            ] {
                let e = settle(tracker, speed, 10.0);
                let min = e.iter().copied().fold(f32::INFINITY, f32::min);
                assert!(min > -0.03, "overshoot {min} at {speed} m/s, ω {omega}");
                // Critically damped, (1 + ωt)·e^(−ωt) is 0.05 at ωt = 4.74; overdamped is slower.
                let at = |t: f32| e[(t / 0.01) as usize];
                assert!(
                    at(4.74 / omega) < 0.12,
                    "{} at ωt = 4.74, ω {omega}",
                    at(4.74 / omega)
                );
                assert!(
                    at(1.0 / omega) > 0.5,
                    "{} at ωt = 1, ω {omega}",
                    at(1.0 / omega)
                );
            }
        }
    }
}
