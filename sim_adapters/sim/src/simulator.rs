//! The `Simulator` trait: everything the adapter loop needs from a simulator, and nothing of Zenoh.

pub use bridge::wire::LabelSource;
use bridge::wire::{ActionSpec, CameraInfo, Family, ImageSpec, VehicleState};

/// Why a simulator refused a request.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    #[error("unknown theme {0:?} (expected one of {1:?})")]
    UnknownTheme(String, Vec<String>),
    #[error("invalid setting {name}: {reason}")]
    InvalidSetting { name: String, reason: String },
    /// The simulator could not advance; the adapter ends the episode.
    #[error("step failed: {0}")]
    StepFailed(String),
}

/// Settings of one episode, already validated against the simulator's ranges by the caller
/// where it can (speed > 0), and by the simulator for what only it knows (themes).
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeConfig {
    /// Route seed: the same seed gives the same road or trail.
    pub seed: u64,
    pub theme: String,
    /// Forward speed, m/s.
    pub speed: f32,
    /// Seed for the expert's optional noise.
    pub noise_seed: u64,
}

/// Rig and image settings a simulator can be rebuilt with (live parameters apply at the next
/// reset).
#[derive(Clone, Debug, PartialEq)]
pub struct RigConfig {
    /// Lateral offset of the side cameras, metres.
    pub camera_offset: f32,
    pub width: u32,
    pub height: u32,
    /// Where each camera's label correction in `SimInfo` comes from.
    pub labels: LabelSource,
}

impl RigConfig {
    /// Checks a rig before a simulator rebuilds its cameras from it.
    pub fn validate(&self) -> Result<(), SimError> {
        let rig = self;
        let bad = |name: &str, reason: String| SimError::InvalidSetting {
            name: name.into(),
            reason,
        };
        if !(rig.camera_offset.is_finite() && (0.0..=3.0).contains(&rig.camera_offset)) {
            return Err(bad(
                "camera_offset",
                format!("{} is not within [0, 3] m", rig.camera_offset),
            ));
        }
        if !(8..=4096).contains(&rig.width) {
            return Err(bad(
                "width",
                format!("{} is not within [8, 4096]", rig.width),
            ));
        }
        if !(8..=4096).contains(&rig.height) {
            return Err(bad(
                "height",
                format!("{} is not within [8, 4096]", rig.height),
            ));
        }
        Ok(())
    }
}

/// A simulator served by the adapter loop. Implementations are deterministic for a given
/// `EpisodeConfig` and action sequence.
pub trait Simulator: Send {
    fn family(&self) -> Family;
    /// Implementation name for `SimInfo.simulator`, e.g. `builtin-ground`.
    fn name(&self) -> &'static str;
    fn themes(&self) -> Vec<String>;
    fn cameras(&self) -> Vec<CameraInfo>;
    fn image_spec(&self) -> ImageSpec;
    fn actions(&self) -> Vec<ActionSpec>;
    /// Simulated seconds per step.
    fn dt(&self) -> f32;
    /// Change rig or image size; takes effect for the next rendered frame.
    fn configure_rig(&mut self, rig: &RigConfig) -> Result<(), SimError>;
    /// Start a new episode on the route given by `cfg.seed`, at the route's start.
    fn reset(&mut self, cfg: &EpisodeConfig) -> Result<(), SimError>;
    /// Advance one `dt` applying `action` (already clamped to the action ranges). An error
    /// ends the episode (its last frame says `done`); the simulator must accept a reset next.
    fn step(&mut self, action: &[f32]) -> Result<(), SimError>;
    /// Render every camera as raw RGB8 into `out` (one buffer per camera, resized as needed).
    fn render(&self, out: &mut [Vec<u8>]);
    /// Render only the cameras where `wanted` is true (the others' buffers are left as they
    /// are). Simulators that cannot choose render them all.
    fn render_some(&self, out: &mut [Vec<u8>], wanted: &[bool]) {
        let _ = wanted;
        self.render(out);
    }
    /// The expert's action for the current state.
    fn expert_action(&mut self) -> Vec<f32>;
    /// Current state with signed cross-track error and route progress.
    fn state(&self) -> VehicleState;
    /// Whether the vehicle is off course right now (ground: out of its lane; flying: more than
    /// 2.5 m from the reference). The adapter loop turns this into interventions.
    fn off_course(&self) -> bool;
    /// Whether the route is complete.
    fn finished(&self) -> bool;
}
