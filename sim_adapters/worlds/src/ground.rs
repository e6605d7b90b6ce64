//! `GroundSim`: a kinematic-bicycle car in the right lane of a procedural closed-loop road, with
//! three forward cameras and a lane-centre tracking expert.

use crate::render::{render_rig, render_rig_some, Camera, Scene, VehiclePose};
use crate::rig::default_rig;
use crate::scenery::{ground_scene, Theme};
use crate::track::{wrap_angle, Projection, RoadTrack, LANE_WIDTH};
use crate::vehicle::{build_cameras, gaussian, track_curvature, Tracker};
use bridge::wire::{ActionSpec, CameraInfo, Family, ImageEncoding, ImageSpec, Pose, VehicleState};
use glam::Vec2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sim::{EpisodeConfig, LabelSource, RigConfig, SimError, Simulator};

/// Default forward speed, m/s.
pub const DEFAULT_SPEED: f32 = 8.0;
/// Seconds per step.
pub const DT: f32 = 0.1;
/// Curvature at full steering (1/m): a 5 m turning radius, like a small car.
pub const MAX_CURVATURE: f32 = 0.2;
/// Camera height above the road, metres.
pub const CAMERA_HEIGHT: f32 = 1.4;
/// Downward pitch of every camera, radians (6°).
pub const CAMERA_PITCH: f32 = 0.105;
pub const HFOV_DEG: f32 = 65.0;
/// The paper's label correction of the left camera (the right one gets the opposite).
pub const PAPER_SIDE_CORRECTION: f32 = 0.05;

/// The car's lane keeper: critically damped at ω = 1.8 rad/s, so its steering changes by
/// ω²/(v²·MAX_CURVATURE) = 0.253 of the range per metre of lateral offset at 8 m/s and by
/// 2.25 per radian of heading error. At ω = 0.9 (until 2026-12-21, the flyer's tracker) it
/// answered an offset almost only through the heading (0.063 per metre), a 0.25 m side camera
/// was declared 0.0158, and the policy that learned that weak answer from the real side
/// cameras was the worst ground row of the standard preset (all-cameras 0.27 m, center 0.21);
/// at ω = 1.8 it is 0.11 against 0.16, and the expert's own error under the preset's pushes
/// fell from 0.14 to 0.045 m (README, the standard preset).
pub const TRACKER: Tracker = Tracker {
    omega: 1.8,
    heading_rate: 3.6,
};

/// The expert's steering law: normalised steering (+ = right) for a vehicle `lateral` m right of
/// the lane centre, `heading_error` rad off the lane's heading, where the lane curves by
/// `kref` 1/m.
pub fn steering_law(speed: f32, lateral: f32, heading_error: f32, kref: f32) -> f32 {
    (-track_curvature(TRACKER, speed, lateral, heading_error, kref) / MAX_CURVATURE)
        .clamp(-1.0, 1.0)
}

/// Label correction of a camera `y` m left of the vehicle's axis (see [`LabelSource`]).
pub fn side_correction(y: f32, labels: LabelSource) -> f32 {
    match labels {
        LabelSource::Paper => PAPER_SIDE_CORRECTION * y.signum() * f32::from(y != 0.0),
        // A vehicle standing at that camera is `y` m left of the lane centre: lateral −y.
        LabelSource::Expert => {
            steering_law(DEFAULT_SPEED, -y, 0.0, 0.0) - steering_law(DEFAULT_SPEED, 0.0, 0.0, 0.0)
        }
    }
}

const THEMES: [&str; 2] = ["rural", "urban"];

/// Cameras of the ground rig, in wire order: left, center, right.
pub fn ground_cameras(rig: &RigConfig) -> Vec<CameraInfo> {
    let d = rig.camera_offset;
    [("left", d), ("center", 0.0), ("right", -d)]
        .iter()
        .map(|&(name, y)| (name, y, side_correction(y, rig.labels)))
        .map(|(name, y, corr)| CameraInfo {
            name: name.into(),
            pose: Pose {
                position: [1.2, y, CAMERA_HEIGHT],
                yaw: 0.0,
                pitch: CAMERA_PITCH,
                roll: 0.0,
            },
            hfov_deg: HFOV_DEG,
            label_correction: vec![corr],
        })
        .collect()
}

/// The built-in ground simulator.
pub struct GroundSim {
    rig: RigConfig,
    infos: Vec<CameraInfo>,
    cams: Vec<Camera>,
    cfg: EpisodeConfig,
    theme: Theme,
    track: RoadTrack,
    scene: Scene,
    pos: Vec2,
    yaw: f32,
    proj: Projection,
    last_s: f32,
    travelled: f32,
    rng: ChaCha8Rng,
    /// Standard deviation of the noise added to the expert's steering (0 = none).
    pub expert_noise: f32,
}

impl GroundSim {
    /// A simulator on route 0, theme rural. An invalid `rig` falls back to [`default_rig`].
    pub fn new(rig: RigConfig) -> Self {
        let rig = if rig.validate().is_ok() {
            rig
        } else {
            default_rig(Family::Ground)
        };
        let infos = ground_cameras(&rig);
        let cams = build_cameras(&infos, &rig);
        let cfg = EpisodeConfig {
            seed: 0,
            theme: "rural".into(),
            speed: DEFAULT_SPEED,
            noise_seed: 0,
        };
        let track = RoadTrack::generate(cfg.seed);
        let scene = ground_scene(&track, Theme::Rural, cfg.seed);
        let proj = track.reference.project(track.reference.point_at(0.0));
        let mut sim = GroundSim {
            rig,
            infos,
            cams,
            cfg,
            theme: Theme::Rural,
            track,
            scene,
            pos: Vec2::ZERO,
            yaw: 0.0,
            proj,
            last_s: 0.0,
            travelled: 0.0,
            rng: ChaCha8Rng::seed_from_u64(0),
            expert_noise: 0.0,
        };
        sim.place_on_route(0.0, 0.0);
        sim
    }

    pub fn track(&self) -> &RoadTrack {
        &self.track
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Rendering cameras (same order as [`Simulator::cameras`]).
    pub fn render_cameras(&self) -> &[Camera] {
        &self.cams
    }

    pub fn vehicle_pose(&self) -> VehiclePose {
        VehiclePose {
            position: self.pos.extend(0.0),
            yaw: self.yaw,
        }
    }

    /// Put the car at `progress` ∈ [0, 1] of the lap, `lateral` metres right of the lane centre,
    /// heading along the lane; progress counting restarts from there.
    pub fn place_on_route(&mut self, progress: f32, lateral: f32) {
        let r = &self.track.reference;
        let s = progress.clamp(0.0, 1.0) * r.length();
        let h = r.heading_at(s);
        self.pos = r.point_at(s) + Vec2::new(h.sin(), -h.cos()) * lateral;
        self.yaw = h;
        self.proj = r.project(self.pos);
        self.last_s = self.proj.s;
        self.travelled = progress.clamp(0.0, 1.0) * r.length();
    }

    fn update_projection(&mut self) {
        let r = &self.track.reference;
        self.proj = r.project_near(self.pos, self.proj.segment, 24);
        self.travelled += r.ds(self.last_s, self.proj.s);
        self.last_s = self.proj.s;
    }

    /// The noiseless expert: heading-loop tracking of the right-lane centre.
    pub fn expert_steering(&self) -> f32 {
        let r = &self.track.reference;
        let v = self.cfg.speed;
        // Feedforward half a step ahead: the command acts over the whole coming step.
        let kref = r.curvature_at(self.proj.s + 0.5 * v * DT);
        steering_law(v, self.proj.lateral, self.yaw - self.proj.heading, kref)
    }
}

impl Simulator for GroundSim {
    fn family(&self) -> Family {
        Family::Ground
    }

    fn name(&self) -> &'static str {
        "builtin-ground"
    }

    fn themes(&self) -> Vec<String> {
        THEMES.iter().map(|s| s.to_string()).collect()
    }

    fn cameras(&self) -> Vec<CameraInfo> {
        self.infos.clone()
    }

    fn image_spec(&self) -> ImageSpec {
        ImageSpec {
            width: self.rig.width,
            height: self.rig.height,
            encoding: ImageEncoding::Rgb8,
        }
    }

    fn actions(&self) -> Vec<ActionSpec> {
        vec![ActionSpec {
            name: "steering".into(),
            unit: "normalized".into(),
            min: -1.0,
            max: 1.0,
        }]
    }

    fn dt(&self) -> f32 {
        DT
    }

    fn configure_rig(&mut self, rig: &RigConfig) -> Result<(), SimError> {
        rig.validate()?;
        self.rig = rig.clone();
        self.infos = ground_cameras(rig);
        self.cams = build_cameras(&self.infos, rig);
        Ok(())
    }

    fn reset(&mut self, cfg: &EpisodeConfig) -> Result<(), SimError> {
        let theme = match Theme::parse(&cfg.theme) {
            Some(t @ (Theme::Rural | Theme::Urban)) => t,
            _ => return Err(SimError::UnknownTheme(cfg.theme.clone(), self.themes())),
        };
        if !(cfg.speed.is_finite() && cfg.speed > 0.0 && cfg.speed <= 30.0) {
            return Err(SimError::InvalidSetting {
                name: "speed".into(),
                reason: format!("{} m/s is not within (0, 30]", cfg.speed),
            });
        }
        if cfg.seed != self.cfg.seed || theme != self.theme {
            if cfg.seed != self.cfg.seed {
                self.track = RoadTrack::generate(cfg.seed);
            }
            self.scene = ground_scene(&self.track, theme, cfg.seed);
        }
        self.theme = theme;
        self.cfg = cfg.clone();
        self.rng = ChaCha8Rng::seed_from_u64(cfg.noise_seed);
        self.place_on_route(0.0, 0.0);
        Ok(())
    }

    fn step(&mut self, action: &[f32]) -> Result<(), SimError> {
        let steer = action
            .first()
            .copied()
            .filter(|a| a.is_finite())
            .unwrap_or(0.0)
            .clamp(-1.0, 1.0);
        let kappa = -steer * MAX_CURVATURE;
        let v = self.cfg.speed;
        // Midpoint heading: exact enough for arcs at this step length and keeps it explicit.
        let dyaw = v * kappa * DT;
        let mid = self.yaw + 0.5 * dyaw;
        self.pos += Vec2::new(mid.cos(), mid.sin()) * (v * DT);
        self.yaw = wrap_angle(self.yaw + dyaw);
        self.update_projection();
        Ok(())
    }

    fn render(&self, out: &mut [Vec<u8>]) {
        render_rig(&self.scene, &self.cams, &self.vehicle_pose(), out);
    }

    fn render_some(&self, out: &mut [Vec<u8>], wanted: &[bool]) {
        render_rig_some(&self.scene, &self.cams, &self.vehicle_pose(), out, wanted);
    }

    fn expert_action(&mut self) -> Vec<f32> {
        let mut s = self.expert_steering();
        if self.expert_noise > 0.0 {
            s = (s + self.expert_noise * gaussian(&mut self.rng)).clamp(-1.0, 1.0);
        }
        vec![s]
    }

    fn state(&self) -> VehicleState {
        VehicleState {
            position: [self.pos.x, self.pos.y, 0.0],
            yaw: self.yaw,
            speed: self.cfg.speed,
            cross_track_error: self.proj.lateral,
            vertical_error: 0.0,
            progress: (self.travelled / self.track.reference.length()).clamp(0.0, 1.0),
            intervening: false,
            interventions: 0,
        }
    }

    fn off_course(&self) -> bool {
        self.proj.lateral.abs() > 0.5 * LANE_WIDTH
    }

    fn finished(&self) -> bool {
        self.travelled >= self.track.reference.length()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(seed: u64, theme: &str) -> EpisodeConfig {
        EpisodeConfig {
            seed,
            theme: theme.into(),
            speed: DEFAULT_SPEED,
            noise_seed: 1,
        }
    }

    #[test]
    fn expert_completes_laps() {
        let mut sim = GroundSim::new(default_rig(Family::Ground));
        for seed in [1u64, 2, 3, 4] {
            for theme in THEMES {
                sim.reset(&cfg(seed, theme)).expect("valid config");
                let (mut n, mut sum, mut off) = (0usize, 0.0f32, 0usize);
                while !sim.finished() && n < 5000 {
                    let a = sim.expert_action();
                    sim.step(&a).unwrap();
                    n += 1;
                    sum += sim.state().cross_track_error.abs();
                    off += sim.off_course() as usize;
                }
                assert!(sim.finished(), "seed {seed}: lap not finished in {n} steps");
                assert_eq!(off, 0, "seed {seed}");
                let mean = sum / n as f32;
                assert!(mean < 0.3, "seed {seed} {theme}: mean |cte| {mean}");
            }
        }
    }

    #[test]
    fn expert_recovers_after_push_off() {
        let mut sim = GroundSim::new(default_rig(Family::Ground));
        sim.reset(&cfg(5, "rural")).expect("valid config");
        for _ in 0..30 {
            sim.step(&[0.0]).unwrap();
        }
        let mut pushed = 0;
        while !sim.off_course() && pushed < 50 {
            sim.step(&[1.0]).unwrap();
            pushed += 1;
        }
        assert!(sim.off_course(), "steering right never left the lane");
        let mut back = None;
        for k in 0..60 {
            let a = sim.expert_action();
            sim.step(&a).unwrap();
            if back.is_none() && sim.state().cross_track_error.abs() < 0.5 {
                back = Some(k);
            }
        }
        assert!(
            back.is_some(),
            "not back in lane within 6 s: cte {}",
            sim.state().cross_track_error
        );
        assert!(!sim.off_course());
    }

    #[test]
    fn cross_track_sign_and_labels() {
        let mut sim = GroundSim::new(default_rig(Family::Ground));
        sim.place_on_route(0.3, 1.0);
        assert!((sim.state().cross_track_error - 1.0).abs() < 0.02);
        // Right of the lane: the expert steers left.
        assert!(sim.expert_action()[0] < 0.0);
        let cams = sim.cameras();
        assert_eq!(
            cams.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(),
            ["left", "center", "right"]
        );
        assert!(cams[0].pose.position[1] > 0.0);
        // The left camera's label steers right, the right one's left, the center's not at all.
        assert!(cams[0].label_correction[0] > 0.0);
        assert_eq!(cams[1].label_correction, vec![0.0]);
        assert_eq!(cams[2].label_correction, vec![-cams[0].label_correction[0]]);
        let paper = GroundSim::new(RigConfig {
            labels: LabelSource::Paper,
            ..default_rig(Family::Ground)
        });
        let corr: Vec<f32> = paper
            .cameras()
            .iter()
            .map(|c| c.label_correction[0])
            .collect();
        assert_eq!(corr, [0.05, 0.0, -0.05]);
    }

    /// Each camera's expert label is what the expert does with the vehicle standing where that
    /// camera is, less what it does on the lane centre: placed there on a real route, the
    /// expert's action changes by exactly the declared correction.
    #[test]
    fn expert_labels_are_the_experts_response_at_each_camera() {
        for offset in [0.25f32, 0.5, 1.0] {
            let mut sim = GroundSim::new(RigConfig {
                camera_offset: offset,
                ..default_rig(Family::Ground)
            });
            for progress in [0.1f32, 0.45, 0.8] {
                sim.place_on_route(progress, 0.0);
                let on_path = sim.expert_action()[0];
                for c in sim.cameras() {
                    sim.place_on_route(progress, -c.pose.position[1]);
                    let there = sim.expert_action()[0];
                    assert!(
                        (there - on_path - c.label_correction[0]).abs() < 1e-3,
                        "{} at {offset} m: expert {} vs label {}",
                        c.name,
                        there - on_path,
                        c.label_correction[0]
                    );
                }
            }
        }
    }

    #[test]
    fn rendering_is_deterministic() {
        let run = || {
            let mut sim = GroundSim::new(default_rig(Family::Ground));
            sim.reset(&cfg(7, "urban")).expect("valid config");
            for k in 0..20 {
                sim.step(&[0.1 * (k as f32).sin()]).unwrap();
            }
            let mut out = vec![Vec::new(); 3];
            sim.render(&mut out);
            (out, sim.state())
        };
        let (a, sa) = run();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("pool");
        let (b, sb) = pool.install(run);
        assert_eq!(sa, sb);
        assert_eq!(a, b);
        assert_eq!(a[0].len(), 66 * 200 * 3);
        assert_ne!(a[0], a[1], "left and center cameras must differ");
    }

    /// Mean column of bright (marking) pixels of `row` within `lo..hi`.
    fn marking_column(img: &[u8], row: usize, width: usize, lo: usize, hi: usize) -> f32 {
        let mut sum = 0.0;
        let mut n = 0.0;
        for c in lo..hi.min(width) {
            let i = (row * width + c) * 3;
            if img[i] > 200 && img[i + 1] > 200 && img[i + 2] > 190 {
                sum += c as f32;
                n += 1.0;
            }
        }
        if n > 0.0 {
            sum / n
        } else {
            f32::NAN
        }
    }

    #[test]
    fn left_camera_sees_road_shifted_right() {
        let mut sim = GroundSim::new(RigConfig {
            camera_offset: 0.5,
            width: 200,
            height: 66,
            labels: LabelSource::Expert,
        });
        sim.reset(&cfg(2, "rural")).expect("valid config");
        // On a straight-ish stretch with the car in the lane, the nearest centre-line dash.
        let mut best = (f32::MAX, 0.0);
        for k in 0..200 {
            let p = k as f32 / 200.0;
            let kappa = sim
                .track
                .reference
                .curvature_at(p * sim.track.reference.length())
                .abs();
            if kappa < best.0 {
                best = (kappa, p);
            }
        }
        let info = sim.cameras();
        let mut out = vec![Vec::new(); 3];
        // Try a few positions until a dash is under the bottom rows of the image.
        for k in 0..12 {
            sim.place_on_route(best.1 + k as f32 * 0.004, 0.0);
            sim.render(&mut out);
            // Project a point on the road axis 8 m ahead to pick the row.
            let vp = sim.vehicle_pose();
            let ahead = sim
                .track
                .centre
                .project(sim.pos + Vec2::new(vp.yaw.cos(), vp.yaw.sin()) * 8.0)
                .point;
            let (_, row) = sim.cams[1].project(&vp, ahead.extend(0.0)).expect("ahead");
            let row = row as usize;
            let w = 200;
            let (pc, _) = sim.cams[1].project(&vp, ahead.extend(0.0)).expect("ahead");
            // A window around the centre line that excludes both edge lines.
            let (lo, hi) = ((pc as usize).saturating_sub(30), pc as usize + 30);
            let l = marking_column(&out[0], row, w, lo, hi);
            let c = marking_column(&out[1], row, w, lo, hi);
            let r = marking_column(&out[2], row, w, lo, hi);
            if l.is_finite() && c.is_finite() && r.is_finite() {
                assert!(
                    l > c + 1.0 && c > r + 1.0,
                    "columns left {l}, center {c}, right {r}"
                );
                // And the projection agrees with the pixels.
                let (pc, _) = sim.cams[0].project(&vp, ahead.extend(0.0)).expect("ahead");
                assert!((pc - l).abs() < 15.0, "projected {pc} vs seen {l}");
                assert_eq!(info.len(), 3);
                return;
            }
        }
        panic!("no centre-line dash found");
    }
}
