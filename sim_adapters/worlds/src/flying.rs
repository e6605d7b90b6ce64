//! `FlyingSim`: a vehicle at constant forward speed steered by per-step yaw and altitude changes
//! along a 3-D trail with gates, with five cameras and a trail-tracking expert.

use crate::render::{render_rig, render_rig_some, Camera, Scene, VehiclePose};
use crate::rig::default_rig;
use crate::scenery::{flying_scene, Theme};
use crate::track::{wrap_angle, Projection, Trail3};
use crate::vehicle::{build_cameras, gaussian, track_curvature, Tracker};
use bridge::wire::{ActionSpec, CameraInfo, Family, ImageEncoding, ImageSpec, Pose, VehicleState};
use glam::{Vec2, Vec3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sim::{EpisodeConfig, LabelSource, RigConfig, SimError, Simulator};

/// Default forward speed, m/s.
pub const DEFAULT_SPEED: f32 = 10.0;
/// Seconds per step.
pub const DT: f32 = 0.1;
/// Largest |δyaw| per step, radians (1 rad/s).
pub const MAX_DYAW: f32 = 0.1;
/// Largest |δz| per step, metres (10 m/s vertical).
pub const MAX_DZ: f32 = 1.0;
/// Vertical offset of the top and bottom cameras, metres.
pub const VERTICAL_OFFSET: f32 = 0.5;
/// Downward pitch of every camera, radians (5°).
pub const CAMERA_PITCH: f32 = 0.087;
pub const HFOV_DEG: f32 = 70.0;
/// Distance to the reference beyond which the vehicle is off course, metres.
pub const OFF_COURSE_DISTANCE: f32 = 2.5;

const THEMES: [&str; 2] = ["park", "city"];

/// The flyer's lateral tracker: critically damped at ω = 1.8 rad/s like the car's
/// (`ground::TRACKER`), so a 0.5 m side camera is declared 0.0162 rad of yaw per step. At
/// ω = 0.9 (until 2026-12-21) it was 0.0040, a quarter of what the same reasoning gave the car.
pub const TRACKER: Tracker = Tracker {
    omega: 1.8,
    heading_rate: 3.6,
};

/// The expert's yaw law: δyaw per step (rad, clockwise +) for a vehicle `lateral` m right of
/// the trail, `heading_error` rad off its heading, where it curves by `kref` 1/m.
pub fn yaw_law(speed: f32, lateral: f32, heading_error: f32, kref: f32) -> f32 {
    let kappa = track_curvature(TRACKER, speed, lateral, heading_error, kref);
    (-kappa * speed * DT).clamp(-MAX_DYAW, MAX_DYAW)
}

/// The expert's altitude law: δz per step (m, downward +) for a vehicle `above` m over the
/// trail, which climbs by `climb` m over the coming step.
pub fn climb_law(above: f32, climb: f32) -> f32 {
    (0.5 * above - climb).clamp(-MAX_DZ, MAX_DZ)
}

/// Label correction ⟨δyaw, δz⟩ of a camera at body offset `(y left, z up)` (see
/// [`LabelSource`]).
pub fn camera_correction(y: f32, z: f32, labels: LabelSource) -> [f32; 2] {
    let sign = |v: f32| v.signum() * f32::from(v != 0.0);
    match labels {
        LabelSource::Paper => [0.03 * sign(y), 0.5 * sign(z)],
        // A vehicle standing at that camera: `y` m left of the trail (lateral −y), `z` m above.
        LabelSource::Expert => [
            yaw_law(DEFAULT_SPEED, -y, 0.0, 0.0) - yaw_law(DEFAULT_SPEED, 0.0, 0.0, 0.0),
            climb_law(z, 0.0) - climb_law(0.0, 0.0),
        ],
    }
}

/// Cameras of the flying rig, in wire order: left, center, right, top, bottom.
pub fn flying_cameras(rig: &RigConfig) -> Vec<CameraInfo> {
    let d = rig.camera_offset;
    let v = VERTICAL_OFFSET;
    [
        ("left", [0.0, d, 0.0]),
        ("center", [0.0, 0.0, 0.0]),
        ("right", [0.0, -d, 0.0]),
        ("top", [0.0, 0.0, v]),
        ("bottom", [0.0, 0.0, -v]),
    ]
    .iter()
    .map(|&(name, position)| {
        (
            name,
            position,
            camera_correction(position[1], position[2], rig.labels),
        )
    })
    .map(|(name, position, corr)| CameraInfo {
        name: name.into(),
        pose: Pose {
            position,
            yaw: 0.0,
            pitch: CAMERA_PITCH,
            roll: 0.0,
        },
        hfov_deg: HFOV_DEG,
        label_correction: corr.to_vec(),
    })
    .collect()
}

/// The built-in flying simulator.
pub struct FlyingSim {
    rig: RigConfig,
    infos: Vec<CameraInfo>,
    cams: Vec<Camera>,
    cfg: EpisodeConfig,
    theme: Theme,
    trail: Trail3,
    scene: Scene,
    pos: Vec3,
    yaw: f32,
    proj: Projection,
    last_s: f32,
    travelled: f32,
    rng: ChaCha8Rng,
    /// Standard deviation of the noise added to the expert's actions, as a fraction of each
    /// action's range (0 = none).
    pub expert_noise: f32,
}

impl FlyingSim {
    /// A simulator on trail 0, theme park. An invalid `rig` falls back to [`default_rig`].
    pub fn new(rig: RigConfig) -> Self {
        let rig = if rig.validate().is_ok() {
            rig
        } else {
            default_rig(Family::Flying)
        };
        let infos = flying_cameras(&rig);
        let cams = build_cameras(&infos, &rig);
        let cfg = EpisodeConfig {
            seed: 0,
            theme: "park".into(),
            speed: DEFAULT_SPEED,
            noise_seed: 0,
        };
        let trail = Trail3::generate(cfg.seed);
        let scene = flying_scene(&trail, Theme::Park, cfg.seed);
        let proj = trail.path.project(trail.path.point_at(0.0));
        let mut sim = FlyingSim {
            rig,
            infos,
            cams,
            cfg,
            theme: Theme::Park,
            trail,
            scene,
            pos: Vec3::ZERO,
            yaw: 0.0,
            proj,
            last_s: 0.0,
            travelled: 0.0,
            rng: ChaCha8Rng::seed_from_u64(0),
            expert_noise: 0.0,
        };
        sim.place_on_route(0.0, 0.0, 0.0);
        sim
    }

    pub fn trail(&self) -> &Trail3 {
        &self.trail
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
            position: self.pos,
            yaw: self.yaw,
        }
    }

    /// Put the vehicle at `progress` ∈ [0, 1] of the trail, `lateral` metres right of it and `up`
    /// metres above it, heading along it; progress counting restarts from there.
    pub fn place_on_route(&mut self, progress: f32, lateral: f32, up: f32) {
        let p = &self.trail.path;
        let s = progress.clamp(0.0, 1.0) * p.length();
        let h = p.heading_at(s);
        let xy = p.point_at(s) + Vec2::new(h.sin(), -h.cos()) * lateral;
        self.pos = xy.extend(self.trail.z_at(s) + up);
        self.yaw = h;
        self.proj = p.project(xy);
        self.last_s = self.proj.s;
        self.travelled = progress.clamp(0.0, 1.0) * p.length();
    }

    /// Height above the reference altitude at the nearest trail point, metres.
    pub fn vertical_error(&self) -> f32 {
        self.pos.z - self.trail.z_at(self.proj.s)
    }

    /// 3-D distance to the reference trail (horizontal nearest point, vertical difference there).
    pub fn distance_3d(&self) -> f32 {
        self.proj.lateral.hypot(self.vertical_error())
    }

    /// The noiseless expert: ⟨δyaw clockwise +, δz downward +⟩.
    pub fn expert_command(&self) -> [f32; 2] {
        let p = &self.trail.path;
        let v = self.cfg.speed;
        let kref = p.curvature_at(self.proj.s + 0.5 * v * DT);
        let dyaw_cw = yaw_law(v, self.proj.lateral, self.yaw - self.proj.heading, kref);
        // Follow the profile one step ahead and close half the remaining altitude error per step.
        let z_now = self.trail.z_at(self.proj.s);
        let z_next = self.trail.z_at(self.proj.s + v * DT);
        [dyaw_cw, climb_law(self.pos.z - z_now, z_next - z_now)]
    }
}

impl Simulator for FlyingSim {
    fn family(&self) -> Family {
        Family::Flying
    }

    fn name(&self) -> &'static str {
        "builtin-flying"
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
        vec![
            ActionSpec {
                name: "dyaw".into(),
                unit: "rad".into(),
                min: -MAX_DYAW,
                max: MAX_DYAW,
            },
            ActionSpec {
                name: "dz".into(),
                unit: "m".into(),
                min: -MAX_DZ,
                max: MAX_DZ,
            },
        ]
    }

    fn dt(&self) -> f32 {
        DT
    }

    fn configure_rig(&mut self, rig: &RigConfig) -> Result<(), SimError> {
        rig.validate()?;
        self.rig = rig.clone();
        self.infos = flying_cameras(rig);
        self.cams = build_cameras(&self.infos, rig);
        Ok(())
    }

    fn reset(&mut self, cfg: &EpisodeConfig) -> Result<(), SimError> {
        let theme = match Theme::parse(&cfg.theme) {
            Some(t @ (Theme::Park | Theme::City)) => t,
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
                self.trail = Trail3::generate(cfg.seed);
            }
            self.scene = flying_scene(&self.trail, theme, cfg.seed);
        }
        self.theme = theme;
        self.cfg = cfg.clone();
        self.rng = ChaCha8Rng::seed_from_u64(cfg.noise_seed);
        self.place_on_route(0.0, 0.0, 0.0);
        Ok(())
    }

    fn step(&mut self, action: &[f32]) -> Result<(), SimError> {
        let get = |i: usize, lim: f32| {
            action
                .get(i)
                .copied()
                .filter(|a| a.is_finite())
                .unwrap_or(0.0)
                .clamp(-lim, lim)
        };
        let dyaw_cw = get(0, MAX_DYAW);
        let dz_down = get(1, MAX_DZ);
        tracing::trace!(
            lateral = self.proj.lateral,
            vertical = self.vertical_error(),
            dyaw_cw,
            dz_down,
            expert = ?self.expert_command(),
            "step"
        );
        self.yaw = wrap_angle(self.yaw - dyaw_cw);
        let v = self.cfg.speed;
        let xy = self.pos.truncate() + Vec2::new(self.yaw.cos(), self.yaw.sin()) * (v * DT);
        // Never below the ground: a real vehicle would have crashed, this one skims it.
        let z = (self.pos.z - dz_down).max(0.5);
        self.pos = xy.extend(z);
        let p = &self.trail.path;
        self.proj = p.project_near(xy, self.proj.segment, 24);
        self.travelled += p.ds(self.last_s, self.proj.s);
        self.last_s = self.proj.s;
        Ok(())
    }

    fn render(&self, out: &mut [Vec<u8>]) {
        render_rig(&self.scene, &self.cams, &self.vehicle_pose(), out);
    }

    fn render_some(&self, out: &mut [Vec<u8>], wanted: &[bool]) {
        render_rig_some(&self.scene, &self.cams, &self.vehicle_pose(), out, wanted);
    }

    fn expert_action(&mut self) -> Vec<f32> {
        let [mut a, mut b] = self.expert_command();
        if self.expert_noise > 0.0 {
            a = (a + self.expert_noise * MAX_DYAW * gaussian(&mut self.rng))
                .clamp(-MAX_DYAW, MAX_DYAW);
            b = (b + self.expert_noise * MAX_DZ * gaussian(&mut self.rng)).clamp(-MAX_DZ, MAX_DZ);
        }
        vec![a, b]
    }

    fn state(&self) -> VehicleState {
        VehicleState {
            position: self.pos.to_array(),
            yaw: self.yaw,
            speed: self.cfg.speed,
            cross_track_error: self.proj.lateral,
            vertical_error: self.vertical_error(),
            progress: (self.travelled / self.trail.path.length()).clamp(0.0, 1.0),
            intervening: false,
            interventions: 0,
        }
    }

    fn off_course(&self) -> bool {
        let off = self.distance_3d() > OFF_COURSE_DISTANCE;
        if off {
            tracing::debug!(
                lateral = self.proj.lateral,
                vertical = self.vertical_error(),
                heading_error = wrap_angle(self.yaw - self.proj.heading),
                "off course"
            );
        }
        off
    }

    fn finished(&self) -> bool {
        self.travelled >= self.trail.path.length()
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
            noise_seed: seed.wrapping_mul(7919).wrapping_add(17),
        }
    }

    #[test]
    fn expert_completes_trails() {
        let mut sim = FlyingSim::new(default_rig(Family::Flying));
        for seed in [1u64, 2, 3, 4] {
            for theme in THEMES {
                sim.reset(&cfg(seed, theme)).expect("valid config");
                let (mut n, mut sum, mut off) = (0usize, 0.0f32, 0usize);
                while !sim.finished() && n < 5000 {
                    let a = sim.expert_action();
                    sim.step(&a).unwrap();
                    n += 1;
                    sum += sim.distance_3d();
                    off += sim.off_course() as usize;
                }
                assert!(sim.finished(), "seed {seed}: not finished in {n} steps");
                assert_eq!(off, 0, "seed {seed}");
                let mean = sum / n as f32;
                assert!(mean < 1.0, "seed {seed} {theme}: mean distance {mean}");
            }
        }
    }

    #[test]
    fn small_rigs_render_whole_episodes_on_every_theme() {
        // The rig the quick preset uses; rendering must never stall on any route.
        let rig = RigConfig {
            camera_offset: 0.5,
            width: 96,
            height: 32,
            labels: LabelSource::Expert,
        };
        let mut out = vec![Vec::new(); 5];
        for seed in 1u64..=3 {
            // A fresh simulator per route, as a newly started process has.
            let mut sim = FlyingSim::new(rig.clone());
            for theme in ["park", "city", "park"] {
                sim.configure_rig(&rig).expect("valid rig");
                sim.reset(&cfg(seed, theme)).expect("valid config");
                // The adapter loop's order: expert action, render, step.
                let mut a = sim.expert_action();
                for _ in 0..250 {
                    sim.render(&mut out);
                    assert!(out.iter().all(|o| o.len() == 96 * 32 * 3));
                    sim.step(&a).unwrap();
                    a = sim.expert_action();
                }
            }
        }
    }

    #[test]
    fn expert_recovers_after_push_off() {
        let mut sim = FlyingSim::new(default_rig(Family::Flying));
        sim.reset(&cfg(6, "city")).expect("valid config");
        let mut pushed = 0;
        while !sim.off_course() && pushed < 50 {
            sim.step(&[MAX_DYAW, -0.3]).unwrap();
            pushed += 1;
        }
        assert!(sim.off_course());
        let mut back = false;
        for _ in 0..60 {
            let a = sim.expert_action();
            sim.step(&a).unwrap();
            back |= sim.distance_3d() < 1.0;
        }
        assert!(back, "not back within 6 s: {}", sim.distance_3d());
        assert!(!sim.off_course());
    }

    #[test]
    fn signs_and_labels() {
        let mut sim = FlyingSim::new(default_rig(Family::Flying));
        sim.place_on_route(0.2, 1.0, 1.0);
        assert!((sim.state().cross_track_error - 1.0).abs() < 0.02);
        assert!((sim.state().vertical_error - 1.0).abs() < 0.02);
        assert!((sim.distance_3d() - 2f32.sqrt()).abs() < 0.03);
        let [dyaw, dz] = sim.expert_command();
        // Right of and above the trail: turn left (counter-clockwise, δyaw < 0) and descend.
        assert!(dyaw < 0.0 && dz > 0.0, "{dyaw} {dz}");
        let names: Vec<_> = sim
            .cameras()
            .into_iter()
            .map(|c| (c.name, c.label_correction))
            .collect();
        // Left: turn right (clockwise +); top: descend (downward +); nothing else moves.
        assert!(names[0].1[0] > 0.0 && names[0].1[1] == 0.0, "{names:?}");
        assert_eq!(names[2].1, vec![-names[0].1[0], 0.0]);
        assert!(names[3].1[0] == 0.0 && names[3].1[1] > 0.0, "{names:?}");
        assert_eq!(names[4].1, vec![0.0, -names[3].1[1]]);
        let paper = FlyingSim::new(RigConfig {
            labels: LabelSource::Paper,
            ..default_rig(Family::Flying)
        });
        let corr: Vec<Vec<f32>> = paper
            .cameras()
            .into_iter()
            .map(|c| c.label_correction)
            .collect();
        assert_eq!(
            corr,
            [
                [0.03, 0.0],
                [0.0, 0.0],
                [-0.03, 0.0],
                [0.0, 0.5],
                [0.0, -0.5]
            ]
            .map(|c| c.to_vec())
        );
    }

    /// Each camera's expert label is the change of the expert's command with the vehicle
    /// standing where that camera is (beside or above the trail) on a real route.
    #[test]
    fn expert_labels_are_the_experts_response_at_each_camera() {
        let mut sim = FlyingSim::new(default_rig(Family::Flying));
        for progress in [0.15f32, 0.5, 0.85] {
            sim.place_on_route(progress, 0.0, 0.0);
            let on_path = sim.expert_command();
            for c in sim.cameras() {
                let [_, y, z] = c.pose.position;
                sim.place_on_route(progress, -y, z);
                let there = sim.expert_command();
                // The label is the response on a straight trail at zero heading error; on a
                // route the trail's curvature and the heading of the polyline segment the
                // displaced vehicle projects onto move it by a few percent.
                for k in 0..2 {
                    let tolerance = 1e-3 + 0.1 * c.label_correction[k].abs();
                    assert!(
                        (there[k] - on_path[k] - c.label_correction[k]).abs() < tolerance,
                        "{} action {k}: expert {} vs label {}",
                        c.name,
                        there[k] - on_path[k],
                        c.label_correction[k]
                    );
                }
            }
        }
        // About 1.9× below the paper's 0.03 rad for a 0.5 m offset: the paper's vehicle is not ours.
        let left = &sim.cameras()[0];
        assert!(
            (0.014..0.019).contains(&left.label_correction[0]),
            "{left:?}"
        );
    }

    #[test]
    fn rendering_is_deterministic() {
        let run = || {
            let mut sim = FlyingSim::new(default_rig(Family::Flying));
            sim.reset(&cfg(3, "city")).expect("valid config");
            for _ in 0..15 {
                let a = sim.expert_action();
                sim.step(&a).unwrap();
            }
            let mut out = vec![Vec::new(); 5];
            sim.render(&mut out);
            out
        };
        let a = run();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("pool");
        assert_eq!(a, pool.install(run));
        assert_ne!(a[3], a[4], "top and bottom cameras must differ");
    }
}
