//! What a recording holds: its channels, their schemas and messages.
//!
//! One MCAP file, profile `equibridge`, JSON messages with JSON schemas so that Foxglove (and
//! any MCAP tool) reads every channel without our code:
//!
//! | topic | schema | one message per |
//! |---|---|---|
//! | `/{sim}/info` | `equibridge.SimInfo` | simulator (also a metadata record `sim/{sim}`) |
//! | `/{sim}/step` | `equibridge.Step` | bundle: everything but the images |
//! | `/{sim}/camera/{camera}` | `foxglove.RawImage` (rgb8) or `foxglove.CompressedImage` (png, jpeg) | bundle and rendered camera |
//! | `/{sim}/action` | `equibridge.Action` | action the learner sent |
//!
//! Log times are the recorder's wall clock (ns since the Unix epoch); publish times are the
//! simulated time of the step (ns since the episode's reset).

use base64::Engine;
use bridge::wire::{Driver, ImageEncoding, ImageSpec, RouteTag, VehicleState};
use serde::{Deserialize, Serialize};

pub use mcap::MAGIC;

/// The MCAP profile of equibridge recordings.
pub const PROFILE: &str = "equibridge";
/// Chunks are cut at about this many uncompressed bytes: what a crash can lose at most.
pub const CHUNK_BYTES: u64 = 1 << 20;

pub fn info_topic(sim: &str) -> String {
    format!("/{sim}/info")
}
pub fn step_topic(sim: &str) -> String {
    format!("/{sim}/step")
}
pub fn camera_topic(sim: &str, camera: &str) -> String {
    format!("/{sim}/camera/{camera}")
}
pub fn action_topic(sim: &str) -> String {
    format!("/{sim}/action")
}

/// What a topic of a recording is, parsed back from its name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Topic {
    Info(String),
    Step(String),
    Camera(String, String),
    Action(String),
}

impl Topic {
    pub fn parse(topic: &str) -> Option<Topic> {
        let rest = topic.strip_prefix('/')?;
        let (sim, what) = rest.split_once('/')?;
        let sim = sim.to_string();
        match what {
            "info" => Some(Topic::Info(sim)),
            "step" => Some(Topic::Step(sim)),
            "action" => Some(Topic::Action(sim)),
            _ => what
                .strip_prefix("camera/")
                .map(|c| Topic::Camera(sim, c.to_string())),
        }
    }
}

/// `equibridge.Step`: a frame bundle without its images.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct StepMsg {
    pub sim_id: String,
    pub episode: u64,
    pub step: u64,
    pub sim_time: f64,
    pub image: ImageSpec,
    pub expert_action: Vec<f32>,
    pub applied_action: Vec<f32>,
    pub driver: Driver,
    pub state: VehicleState,
    pub done: bool,
    #[serde(default)]
    pub route: Option<RouteTag>,
    /// Cameras whose image this bundle carried (an episode may render only some).
    pub cameras: Vec<String>,
    /// The reference path's point beside the vehicle (x, y), [`VehicleState::reference_point`]:
    /// what a trajectory is drawn against.
    #[serde(default)]
    pub reference: [f32; 2],
}

/// `equibridge.Action`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ActionMsg {
    pub sim_id: String,
    pub episode: u64,
    pub step: u64,
    pub values: Vec<f32>,
}

/// Foxglove's `Time`.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
pub struct Timestamp {
    pub sec: u32,
    pub nsec: u32,
}

impl Timestamp {
    pub fn from_secs(t: f64) -> Self {
        let t = t.max(0.0);
        Timestamp {
            sec: t.floor() as u32,
            nsec: ((t - t.floor()) * 1e9) as u32,
        }
    }
}

/// `foxglove.RawImage` and `foxglove.CompressedImage` in their JSON form (the bytes base64).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ImageMsg {
    pub timestamp: Timestamp,
    pub frame_id: String,
    /// RawImage only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<u32>,
    /// RawImage: `rgb8`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoding: Option<String>,
    /// RawImage: bytes per row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<u32>,
    /// CompressedImage: `png` or `jpeg`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub format: Option<String>,
    pub data: String,
}

impl ImageMsg {
    /// The message for one camera's bytes as the bundle carried them.
    pub fn new(camera: &str, spec: &ImageSpec, sim_time: f64, bytes: &[u8]) -> Self {
        let data = base64::engine::general_purpose::STANDARD.encode(bytes);
        let timestamp = Timestamp::from_secs(sim_time);
        let frame_id = camera.to_string();
        match spec.encoding {
            ImageEncoding::Rgb8 => ImageMsg {
                timestamp,
                frame_id,
                width: Some(spec.width),
                height: Some(spec.height),
                encoding: Some("rgb8".into()),
                step: Some(spec.width * 3),
                format: None,
                data,
            },
            ImageEncoding::Png | ImageEncoding::Jpeg => ImageMsg {
                timestamp,
                frame_id,
                width: None,
                height: None,
                encoding: None,
                step: None,
                format: Some(
                    if spec.encoding == ImageEncoding::Png {
                        "png"
                    } else {
                        "jpeg"
                    }
                    .into(),
                ),
                data,
            },
        }
    }

    /// The image's bytes, as the bundle carried them.
    pub fn bytes(&self) -> Result<Vec<u8>, base64::DecodeError> {
        base64::engine::general_purpose::STANDARD.decode(&self.data)
    }
}

/// The schema name of a camera channel for images encoded as `encoding`.
pub fn image_schema_name(encoding: ImageEncoding) -> &'static str {
    match encoding {
        ImageEncoding::Rgb8 => "foxglove.RawImage",
        ImageEncoding::Png | ImageEncoding::Jpeg => "foxglove.CompressedImage",
    }
}

const TIME: &str = r#"{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}}"#;

/// The JSON schema of a schema name this crate writes.
pub fn schema_json(name: &str) -> String {
    match name {
        "foxglove.RawImage" => format!(
            r#"{{"title":"foxglove.RawImage","type":"object","properties":{{"timestamp":{TIME},"frame_id":{{"type":"string"}},"width":{{"type":"integer"}},"height":{{"type":"integer"}},"encoding":{{"type":"string"}},"step":{{"type":"integer"}},"data":{{"type":"string","contentEncoding":"base64"}}}}}}"#
        ),
        "foxglove.CompressedImage" => format!(
            r#"{{"title":"foxglove.CompressedImage","type":"object","properties":{{"timestamp":{TIME},"frame_id":{{"type":"string"}},"format":{{"type":"string"}},"data":{{"type":"string","contentEncoding":"base64"}}}}}}"#
        ),
        "equibridge.Step" => r#"{"title":"equibridge.Step","description":"A FrameBundle (bridge/PROTOCOL.md) without its images","type":"object","properties":{"sim_id":{"type":"string"},"episode":{"type":"integer"},"step":{"type":"integer"},"sim_time":{"type":"number"},"image":{"type":"object"},"expert_action":{"type":"array","items":{"type":"number"}},"applied_action":{"type":"array","items":{"type":"number"}},"driver":{"type":"string"},"state":{"type":"object","properties":{"position":{"type":"array","items":{"type":"number"}},"yaw":{"type":"number"},"speed":{"type":"number"},"cross_track_error":{"type":"number"},"vertical_error":{"type":"number"},"progress":{"type":"number"},"intervening":{"type":"boolean"},"interventions":{"type":"integer"}}},"done":{"type":"boolean"},"route":{"type":["object","null"],"properties":{"seed":{"type":"integer"},"theme":{"type":"string"}}},"cameras":{"type":"array","items":{"type":"string"}},"reference":{"type":"array","items":{"type":"number"}}}}"#.into(),
        "equibridge.Action" => r#"{"title":"equibridge.Action","type":"object","properties":{"sim_id":{"type":"string"},"episode":{"type":"integer"},"step":{"type":"integer"},"values":{"type":"array","items":{"type":"number"}}}}"#.into(),
        "equibridge.SimInfo" => r#"{"title":"equibridge.SimInfo","description":"A SimInfo (bridge/PROTOCOL.md)","type":"object"}"#.into(),
        _ => r#"{"type":"object"}"#.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_parse_back() {
        for t in [
            Topic::Info("g-0".into()),
            Topic::Step("g-0".into()),
            Topic::Action("g-0".into()),
            Topic::Camera("g-0".into(), "left".into()),
        ] {
            let name = match &t {
                Topic::Info(s) => info_topic(s),
                Topic::Step(s) => step_topic(s),
                Topic::Action(s) => action_topic(s),
                Topic::Camera(s, c) => camera_topic(s, c),
            };
            assert_eq!(Topic::parse(&name), Some(t));
        }
        assert_eq!(Topic::parse("/g-0/other"), None);
        assert_eq!(Topic::parse("no-slash"), None);
    }

    #[test]
    fn schemas_are_json_and_images_round_trip() {
        for n in [
            "foxglove.RawImage",
            "foxglove.CompressedImage",
            "equibridge.Step",
            "equibridge.Action",
            "equibridge.SimInfo",
        ] {
            let v: serde_json::Value = serde_json::from_str(&schema_json(n)).expect(n);
            assert_eq!(v["title"], n);
        }
        let spec = ImageSpec {
            width: 2,
            height: 1,
            encoding: ImageEncoding::Rgb8,
        };
        let m = ImageMsg::new("center", &spec, 1.25, &[1, 2, 3, 250, 251, 252]);
        assert_eq!(m.step, Some(6));
        assert_eq!(
            m.timestamp,
            Timestamp {
                sec: 1,
                nsec: 250_000_000
            }
        );
        let back: ImageMsg = serde_json::from_slice(&serde_json::to_vec(&m).unwrap()).unwrap();
        assert_eq!(back.bytes().unwrap(), vec![1, 2, 3, 250, 251, 252]);
    }
}
