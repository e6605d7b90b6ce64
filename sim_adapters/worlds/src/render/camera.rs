//! Pinhole cameras on the vehicle and the rig renderer (rows in parallel on the rayon pool).

use super::bins::FrameBins;
use super::Scene;
use bridge::wire::Pose;
use glam::{Mat3, Vec3};
use rayon::prelude::*;

/// Rotation of a camera relative to the body: intrinsic yaw, then pitch (+ = nose down), then
/// roll, as glam matrices applied one axis at a time (not multiplied into one), so every ray
/// direction is exactly what the per-axis formulas gave and frames stay byte-identical.
struct PoseRotation {
    roll: Mat3,
    pitch: Mat3,
    yaw: Mat3,
}

impl PoseRotation {
    fn new(pose: &Pose) -> Self {
        PoseRotation {
            roll: Mat3::from_rotation_x(pose.roll),
            pitch: Mat3::from_rotation_y(pose.pitch),
            yaw: Mat3::from_rotation_z(pose.yaw),
        }
    }

    /// Camera frame → body frame.
    fn apply(&self, v: Vec3) -> Vec3 {
        self.yaw * (self.pitch * (self.roll * v))
    }

    /// Body frame → camera frame.
    fn invert(&self, v: Vec3) -> Vec3 {
        self.roll.transpose() * (self.pitch.transpose() * (self.yaw.transpose() * v))
    }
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
    pub(super) dirs: Vec<Vec3>,
    pub(super) tan_h: f32,
    pub(super) tan_v: f32,
}

impl Camera {
    pub fn new(pose: Pose, hfov_deg: f32, width: u32, height: u32) -> Self {
        let tan_h = (0.5 * hfov_deg.to_radians()).tan();
        // Square pixels.
        let tan_v = tan_h * height as f32 / width as f32;
        let rot = PoseRotation::new(&pose);
        let mut dirs = Vec::with_capacity(width as usize * height as usize);
        for r in 0..height {
            let v = (1.0 - 2.0 * (r as f32 + 0.5) / height as f32) * tan_v;
            for c in 0..width {
                let u = (2.0 * (c as f32 + 0.5) / width as f32 - 1.0) * tan_h;
                // Camera frame: x forward, y left, z up; image right = -y.
                dirs.push(rot.apply(Vec3::new(1.0, -u, v).normalize()));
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

    pub(super) fn origin(&self, vp: &VehiclePose) -> Vec3 {
        let p = Vec3::from(self.pose.position);
        let (s, c) = vp.yaw.sin_cos();
        vp.position + Vec3::new(c * p.x - s * p.y, s * p.x + c * p.y, p.z)
    }

    /// World direction → this camera's frame (x forward, y left, z up) on a vehicle turned by
    /// `yaw`, as one matrix: for binning, which allows for rounding, not for the rays.
    pub(super) fn world_to_camera(&self, yaw: f32) -> Mat3 {
        let r = PoseRotation::new(&self.pose);
        r.roll.transpose() * r.pitch.transpose() * r.yaw.transpose() * Mat3::from_rotation_z(-yaw)
    }

    /// Pixel coordinates (column, row; pixel centres at +0.5) where a world point appears, or
    /// `None` behind the camera.
    pub fn project(&self, vp: &VehiclePose, world: Vec3) -> Option<(f32, f32)> {
        let rel = world - self.origin(vp);
        let (s, c) = vp.yaw.sin_cos();
        let body = Vec3::new(c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z);
        let cam = PoseRotation::new(&self.pose).invert(body);
        if cam.x <= 1e-6 {
            return None;
        }
        let u = -cam.y / cam.x;
        let v = cam.z / cam.x;
        let col = (u / self.tan_h + 1.0) * 0.5 * self.width as f32;
        let row = (1.0 - v / self.tan_v) * 0.5 * self.height as f32;
        Some((col, row))
    }

    /// The frame's screen-space bins of `scene`'s primitives.
    pub(super) fn bins(&self, scene: &Scene, vp: &VehiclePose) -> FrameBins {
        FrameBins::build(
            &scene.prims,
            &scene.boxes,
            self,
            self.origin(vp),
            vp.yaw,
            scene.prim_reach(),
        )
    }

    /// Render rows `row0..` into `chunk` (whole rows of RGB8).
    fn render_rows(
        &self,
        scene: &Scene,
        vp: &VehiclePose,
        bins: &FrameBins,
        row0: usize,
        chunk: &mut [u8],
    ) {
        let o = self.origin(vp);
        let (s, c) = vp.yaw.sin_cos();
        let w = self.width as usize;
        let first = row0 * w;
        for (i, px) in chunk.chunks_exact_mut(3).enumerate() {
            let b = self.dirs[first + i];
            let d = Vec3::new(c * b.x - s * b.y, s * b.x + c * b.y, b.z);
            let (row, column) = (row0 + i / w, i % w);
            let col =
                scene.trace(o, d, bins.tile(column, row), (column, row)) * 255.0 + Vec3::splat(0.5);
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
            let bins = cam.bins(scene, vp);
            buf.par_chunks_mut(row_bytes * ROWS_PER_TASK)
                .enumerate()
                .for_each(|(k, chunk)| {
                    cam.render_rows(scene, vp, &bins, k * ROWS_PER_TASK, chunk);
                });
        });
}
