//! Wire messages: one type per key, CBOR-encoded, each carrying a schema version.
//!
//! Every message is decoded through [`crate::codec`], which checks size, version, shapes,
//! finiteness and ids before anything reaches application code. Field meanings, units and sign
//! conventions are documented in `bridge/PROTOCOL.md`; keep the two in step.

use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// Schema version written into, and required of, every message.
pub const SCHEMA_VERSION: u16 = 1;

/// Vehicle family: decides the camera rig and the action space.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// Ground vehicle: cameras left, center, right; one action, steering in [-1, 1], + = right.
    Ground,
    /// Flying vehicle: cameras left, center, right, top, bottom; actions δyaw (rad, clockwise +)
    /// and δz (m, downward +).
    Flying,
}

impl Family {
    pub fn as_str(self) -> &'static str {
        match self {
            Family::Ground => "ground",
            Family::Flying => "flying",
        }
    }
}

impl std::fmt::Display for Family {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where a simulator's label corrections come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelSource {
    /// The simulator's own expert: its action for a vehicle standing where that camera is (on
    /// a straight stretch, heading along the path, at the family's default speed), less its
    /// action on the path. Consistent with the rig's offsets and with what the expert does.
    #[default]
    Expert,
    /// The paper's constants, fitted to its own vehicles and rigs: ground steering ±0.05;
    /// flying δyaw ±0.03 rad, δz ±0.5 m.
    Paper,
}

impl LabelSource {
    pub fn as_str(self) -> &'static str {
        match self {
            LabelSource::Expert => "expert",
            LabelSource::Paper => "paper",
        }
    }
}

impl std::str::FromStr for LabelSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "expert" => Ok(LabelSource::Expert),
            "paper" => Ok(LabelSource::Paper),
            o => Err(format!(
                "unknown label source {o:?} (expected expert or paper)"
            )),
        }
    }
}

impl std::str::FromStr for Family {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "ground" => Ok(Family::Ground),
            "flying" => Ok(Family::Flying),
            other => Err(format!(
                "unknown family {other:?} (expected ground or flying)"
            )),
        }
    }
}

/// Rigid pose relative to the vehicle body frame (x forward, y left, z up; metres), with
/// intrinsic yaw (about z, + = left), pitch (about y, + = nose down) and roll (about x) in radians.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
pub struct Pose {
    pub position: [f32; 3],
    pub yaw: f32,
    pub pitch: f32,
    pub roll: f32,
}

/// How the bytes of one camera image are encoded.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncoding {
    /// Raw 8-bit RGB, row-major, height × width × 3 bytes, top row first.
    #[default]
    Rgb8,
    Png,
    Jpeg,
}

/// Size and encoding shared by every camera of a simulator.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageSpec {
    pub width: u32,
    pub height: u32,
    pub encoding: ImageEncoding,
}

impl ImageSpec {
    /// Bytes of one raw RGB8 image of this size.
    pub fn rgb8_len(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
}

/// One camera of a rig.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct CameraInfo {
    /// `left`, `center`, `right`, `top` or `bottom` for the built-in families.
    pub name: String,
    pub pose: Pose,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f32,
    /// Added to the expert's action to label this camera's image (one entry per action).
    pub label_correction: Vec<f32>,
}

/// One action dimension.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ActionSpec {
    pub name: String,
    pub unit: String,
    pub min: f32,
    pub max: f32,
}

/// Episode-level settings a simulator runs with.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EpisodeInfo {
    /// Simulated seconds per step.
    pub dt: f32,
    /// Steps after which an episode ends by itself.
    pub max_steps: u32,
    /// Whether the simulator waits for the action of each step.
    pub lockstep: bool,
    /// Wall-clock deadline for an action in lockstep mode, milliseconds.
    pub action_deadline_ms: u32,
    /// Simulated seconds the expert drives after an intervention.
    pub takeover_s: f32,
    /// Themes accepted by `reset`.
    pub themes: Vec<String>,
}

/// `…/sim/{id}/info`: a simulator's self-description.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SimInfo {
    pub version: u16,
    pub sim_id: String,
    pub family: Family,
    /// Implementation name, e.g. `builtin-ground`, `mujoco-car`.
    pub simulator: String,
    pub cameras: Vec<CameraInfo>,
    pub image: ImageSpec,
    pub actions: Vec<ActionSpec>,
    pub episode: EpisodeInfo,
}

impl SimInfo {
    /// Index of a camera by name.
    pub fn camera_index(&self, name: &str) -> Option<usize> {
        self.cameras.iter().position(|c| c.name == name)
    }
}

/// Vehicle state in the world frame (x east, y north, z up; metres; yaw from +x, + = left).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
pub struct VehicleState {
    pub position: [f32; 3],
    pub yaw: f32,
    pub speed: f32,
    /// Signed distance to the reference path, metres, + = vehicle right of the path.
    pub cross_track_error: f32,
    /// Signed height above the reference path, metres, + = above; 0 for ground vehicles.
    /// Absent in bundles of older adapters, hence the default.
    #[serde(default)]
    pub vertical_error: f32,
    /// Fraction of the route completed, in [0, 1].
    pub progress: f32,
    /// The expert is driving because of an intervention.
    pub intervening: bool,
    /// Interventions so far in this episode.
    pub interventions: u32,
}

impl VehicleState {
    /// The reference path's point beside the vehicle (x, y): it lies `cross_track_error` to
    /// the vehicle's left (cte > 0: the vehicle is right of the path).
    pub fn reference_point(&self) -> [f32; 2] {
        let (sy, cy) = self.yaw.sin_cos();
        [
            self.position[0] - sy * self.cross_track_error,
            self.position[1] + cy * self.cross_track_error,
        ]
    }
}

/// Who drove the step a bundle reports.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Driver {
    Expert,
    Policy,
    /// The expert, because the policy's action missed its deadline.
    Fallback,
    /// The expert, during an intervention's takeover.
    Takeover,
}

/// `…/sim/{id}/frames`: one simulator step. Images borrow from the received buffer.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct FrameBundle<'a> {
    pub version: u16,
    #[serde(borrow)]
    pub sim_id: Cow<'a, str>,
    pub episode: u64,
    pub step: u64,
    /// Simulated seconds since the episode started.
    pub sim_time: f64,
    pub image: ImageSpec,
    /// One image per camera, in `SimInfo.cameras` order.
    #[serde(borrow)]
    pub images: Vec<&'a serde_bytes::Bytes>,
    /// The expert's action for the state the images show.
    pub expert_action: Vec<f32>,
    /// The action applied to reach this state (empty at step 0).
    pub applied_action: Vec<f32>,
    /// Who chose `applied_action`.
    pub driver: Driver,
    pub state: VehicleState,
    /// Last bundle of the episode.
    pub done: bool,
    /// The reset this episode answers. Optional (older adapters leave it out): observers such
    /// as a recorder never see the reset query and need it to tell episodes apart.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub route: Option<RouteTag>,
}

/// Which route (seed) and theme an episode runs, as its reset asked.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RouteTag {
    pub seed: u64,
    pub theme: String,
}

/// `…/sim/{id}/action`: the action for step `step` of `episode`. In lockstep mode the simulator
/// waits for it whatever its driver mode; empty `values` means "apply your expert's action",
/// which is how a learner paces an expert-driven episode without losing frames.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Action {
    pub version: u16,
    pub sim_id: String,
    pub episode: u64,
    pub step: u64,
    pub values: Vec<f32>,
}

/// Who drives an episode.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum DriverMode {
    Expert,
    Policy,
    /// Each step the expert's action is applied with probability `beta`, else the policy's.
    Mixed {
        beta: f32,
    },
}

/// Arguments of a reset: everything optional falls back to the simulator's current setting.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
pub struct ResetRequest {
    pub seed: u64,
    #[serde(default)]
    pub theme: Option<String>,
    #[serde(default)]
    pub driver: Option<DriverMode>,
    /// Forward speed, m/s.
    #[serde(default)]
    pub speed: Option<f32>,
    #[serde(default)]
    pub max_steps: Option<u32>,
    /// Seed for expert noise and mixed-mode coin flips (defaults to `seed`).
    #[serde(default)]
    pub noise_seed: Option<u64>,
    /// Cameras to render in this episode, by name; the others' images are empty in its
    /// bundles. Every camera when absent. A learner that drives from one camera asks for that
    /// one and the simulator renders 3–5× less; a simulator may ignore it and send them all.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "bounded_names"
    )]
    pub cameras: Option<Vec<String>>,
}

/// Longest episode a reset may ask for, steps (also the `max_steps` parameter's bound): a
/// learner keeps at most one episode per simulator in memory.
pub const MAX_EPISODE_STEPS: u32 = 10_000_000;

/// Most camera names a reset may list. Each name costs a `String` (24 bytes) for one CBOR
/// byte, so an unbounded list would let a 30 MiB request allocate 700 MiB; the decoder stops
/// at the bound instead.
pub const MAX_CAMERA_NAMES: usize = 64;

fn bounded_names<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Vec<String>>, D::Error> {
    struct Names;
    impl<'de> serde::de::Visitor<'de> for Names {
        type Value = Option<Vec<String>>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            write!(
                f,
                "null or a list of at most {MAX_CAMERA_NAMES} camera names"
            )
        }
        fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_some<D2: serde::Deserializer<'de>>(self, d: D2) -> Result<Self::Value, D2::Error> {
            d.deserialize_seq(self)
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(
            self,
            mut seq: A,
        ) -> Result<Self::Value, A::Error> {
            let mut out = Vec::new();
            while let Some(name) = seq.next_element::<String>()? {
                if out.len() == MAX_CAMERA_NAMES {
                    return Err(serde::de::Error::custom(format!(
                        "cameras: more than {MAX_CAMERA_NAMES} names"
                    )));
                }
                out.push(name);
            }
            Ok(Some(out))
        }
    }
    d.deserialize_option(Names)
}

/// What a control query asks for.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum ControlCommand {
    /// Start a new episode; the simulator publishes its step-0 bundle after replying.
    Reset(ResetRequest),
    /// End the current episode.
    Stop,
}

/// `…/sim/{id}/control` query payload.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ControlRequest {
    pub version: u16,
    pub command: ControlCommand,
}

/// `…/sim/{id}/control` reply payload.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ControlReply {
    pub version: u16,
    /// The episode started (reset) or stopped.
    pub episode: u64,
}

/// `…/sim/{id}/stats` reply: what the simulator counted since it started, so a late or
/// rejected action is visible from outside (a learner, a test, `equibridge sim-stats`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SimStats {
    pub version: u16,
    pub sim_id: String,
    /// Bundles published.
    pub frames: u64,
    /// Episodes started.
    pub episodes: u64,
    /// Lockstep steps whose action missed the deadline (the expert drove them).
    pub late_actions: u64,
    /// Valid actions for another episode or step, ignored.
    pub stale_actions: u64,
    /// Rejected messages by kind (`malformed`, `non_finite`, …); kinds with none are absent.
    pub rejects: std::collections::BTreeMap<String, u64>,
}

/// A typed parameter value. Encoded as the bare CBOR value (bool, integer, float or text).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(untagged)]
pub enum ParamValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamValue::Bool(b) => write!(f, "{b}"),
            ParamValue::Int(i) => write!(f, "{i}"),
            ParamValue::Float(x) => write!(f, "{x}"),
            ParamValue::Str(s) => write!(f, "{s:?}"),
        }
    }
}

/// Type and admissible values of a parameter.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum ParamKind {
    Float { min: f64, max: f64 },
    Int { min: i64, max: i64 },
    Bool,
    Str { choices: Vec<String> },
}

/// `…/params/{node}/{name}` query payload; a query without payload (or with `value` absent) reads.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ParamRequest {
    pub version: u16,
    #[serde(default)]
    pub value: Option<ParamValue>,
}

/// `…/params/{node}/{name}` reply payload: the parameter's value after the query.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ParamReply {
    pub version: u16,
    pub node: String,
    pub name: String,
    pub value: ParamValue,
    pub kind: ParamKind,
    pub description: String,
}

/// Payload of every error reply (`reply_err`) on a queryable.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ErrorReply {
    pub version: u16,
    /// Machine-readable class, e.g. `bad_request`, `out_of_range`, `unknown_param`.
    pub code: String,
    pub message: String,
}
