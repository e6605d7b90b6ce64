//! Encoding and the one validating decode entry point per message.
//!
//! Decoding checks, in this order: size cap, CBOR well-formedness, schema version, the id in
//! the message against the id in the key, non-finite numbers, and image byte lengths against
//! the declared shape. Each failure has its own [`WireError`] variant so that nodes can count
//! rejects per kind.

use crate::wire::*;
use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// Default cap on any decoded message, bytes.
pub const DEFAULT_MAX_MESSAGE: usize = 32 * 1024 * 1024;

/// Why a message was rejected.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("message of {size} bytes is over the {cap}-byte cap")]
    Oversized { size: usize, cap: usize },
    #[error("malformed CBOR: {0}")]
    Malformed(String),
    #[error("unknown schema version {found} (this node speaks {SCHEMA_VERSION})")]
    UnknownVersion { found: u16 },
    #[error("message names {found:?} but arrived on the key of {expected:?}")]
    IdMismatch { expected: String, found: String },
    #[error("non-finite number in {0}")]
    NonFinite(&'static str),
    #[error("bad shape: {0}")]
    BadShape(String),
    /// Well-formed, but not what the sender's own `SimInfo` declares (image size or
    /// encoding, action ranges, progress).
    #[error("does not match the simulator's SimInfo: {0}")]
    Mismatch(String),
}

impl WireError {
    /// Short stable name of the reject class, for counters and logs.
    pub fn kind(&self) -> RejectKind {
        match self {
            WireError::Oversized { .. } => RejectKind::Oversized,
            WireError::Malformed(_) => RejectKind::Malformed,
            WireError::UnknownVersion { .. } => RejectKind::UnknownVersion,
            WireError::IdMismatch { .. } => RejectKind::IdMismatch,
            WireError::NonFinite(_) => RejectKind::NonFinite,
            WireError::BadShape(_) => RejectKind::BadShape,
            WireError::Mismatch(_) => RejectKind::Mismatch,
        }
    }
}

/// Reject classes, one counter each.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RejectKind {
    Oversized,
    Malformed,
    UnknownVersion,
    IdMismatch,
    NonFinite,
    BadShape,
    Mismatch,
}

impl RejectKind {
    pub const ALL: [RejectKind; 7] = [
        RejectKind::Oversized,
        RejectKind::Malformed,
        RejectKind::UnknownVersion,
        RejectKind::IdMismatch,
        RejectKind::NonFinite,
        RejectKind::BadShape,
        RejectKind::Mismatch,
    ];
    pub fn as_str(self) -> &'static str {
        match self {
            RejectKind::Oversized => "oversized",
            RejectKind::Malformed => "malformed",
            RejectKind::UnknownVersion => "unknown_version",
            RejectKind::IdMismatch => "id_mismatch",
            RejectKind::NonFinite => "non_finite",
            RejectKind::BadShape => "bad_shape",
            RejectKind::Mismatch => "mismatch",
        }
    }
}

/// Limits a decoder enforces.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    pub max_message: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message: DEFAULT_MAX_MESSAGE,
        }
    }
}

/// Encodes any message. Infallible for our types: serde_cbor only fails on writer errors, and
/// a `Vec` writer has none.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut buf = Vec::new();
    encode_into(msg, &mut buf);
    buf
}

/// Encodes into a reused buffer (cleared first), so hot paths allocate nothing per message.
pub fn encode_into<T: Serialize>(msg: &T, buf: &mut Vec<u8>) {
    buf.clear();
    // Writing to a Vec cannot fail and our types have only string map keys.
    serde_cbor::to_writer(&mut *buf, msg).expect("CBOR encoding into a Vec is infallible");
}

/// Exact encoded size of a frame bundle's images plus a small margin for the rest, so the
/// publisher can reserve once.
pub fn frame_capacity_hint(bundle: &FrameBundle<'_>) -> usize {
    bundle.images.iter().map(|i| i.len() + 9).sum::<usize>() + 512
}

#[derive(Deserialize)]
struct VersionProbe {
    version: u16,
}

fn check_prelude(bytes: &[u8], limits: &Limits) -> Result<(), WireError> {
    if bytes.len() > limits.max_message {
        return Err(WireError::Oversized {
            size: bytes.len(),
            cap: limits.max_message,
        });
    }
    // Check the version before the full decode, so a newer schema is reported as such rather
    // than as whatever field mismatch it happens to cause.
    let probe: VersionProbe =
        serde_cbor::from_slice(bytes).map_err(|e| WireError::Malformed(e.to_string()))?;
    if probe.version != SCHEMA_VERSION {
        return Err(WireError::UnknownVersion {
            found: probe.version,
        });
    }
    Ok(())
}

fn decode_versioned<'a, T: Deserialize<'a>>(
    bytes: &'a [u8],
    limits: &Limits,
) -> Result<T, WireError> {
    check_prelude(bytes, limits)?;
    serde_cbor::from_slice(bytes).map_err(|e| WireError::Malformed(with_path::<T>(bytes, e)))
}

/// The decode error with the path of the offending field (`command.reset.seed: invalid type
/// …`), found by decoding once more with path tracking: only failed messages pay for it.
fn with_path<'a, T: Deserialize<'a>>(bytes: &'a [u8], e: serde_cbor::Error) -> String {
    let mut de = serde_cbor::Deserializer::from_slice(bytes);
    match serde_path_to_error::deserialize::<_, T>(&mut de) {
        Err(pe) if pe.path().iter().next().is_some() => format!("{}: {e}", pe.path()),
        _ => e.to_string(),
    }
}

fn check_id(expected: Option<&str>, found: &str) -> Result<(), WireError> {
    match expected {
        Some(e) if e != found => Err(WireError::IdMismatch {
            expected: e.to_string(),
            found: found.to_string(),
        }),
        _ => Ok(()),
    }
}

fn check_finite(values: &[f32], what: &'static str) -> Result<(), WireError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(WireError::NonFinite(what))
    }
}

fn check_image_spec(spec: &ImageSpec) -> Result<(), WireError> {
    if spec.width == 0 || spec.height == 0 || spec.width > 8192 || spec.height > 8192 {
        return Err(WireError::BadShape(format!(
            "image size {}x{} outside 1..=8192",
            spec.width, spec.height
        )));
    }
    Ok(())
}

/// Decodes a frame bundle, borrowing its images from `bytes`. `expected_sim` is the id from
/// the key the bundle arrived on; `cameras`, when known from `SimInfo`, is the rig size.
pub fn decode_frame_bundle<'a>(
    bytes: &'a [u8],
    expected_sim: Option<&str>,
    cameras: Option<usize>,
    limits: &Limits,
) -> Result<FrameBundle<'a>, WireError> {
    let b: FrameBundle<'a> = decode_versioned(bytes, limits)?;
    check_id(expected_sim, &b.sim_id)?;
    check_finite(&b.expert_action, "expert_action")?;
    check_finite(&b.applied_action, "applied_action")?;
    let s = &b.state;
    let state_vals = [
        s.position[0],
        s.position[1],
        s.position[2],
        s.yaw,
        s.speed,
        s.cross_track_error,
        s.vertical_error,
        s.progress,
    ];
    check_finite(&state_vals, "state")?;
    if !b.sim_time.is_finite() {
        return Err(WireError::NonFinite("sim_time"));
    }
    check_image_spec(&b.image)?;
    if let Some(n) = cameras {
        if b.images.len() != n {
            return Err(WireError::BadShape(format!(
                "{} images for a rig of {n} cameras",
                b.images.len()
            )));
        }
    }
    if b.images.is_empty() {
        return Err(WireError::BadShape("no images".into()));
    }
    if b.images.iter().all(|i| i.is_empty()) {
        return Err(WireError::BadShape("every image is empty".into()));
    }
    if b.image.encoding == ImageEncoding::Rgb8 {
        let want = b.image.rgb8_len();
        // Empty: a camera the episode did not ask to render (ResetRequest::cameras).
        if let Some((i, img)) = b
            .images
            .iter()
            .enumerate()
            .find(|(_, i)| !i.is_empty() && i.len() != want)
        {
            return Err(WireError::BadShape(format!(
                "image {i} has {} bytes, {}x{} RGB8 needs {want}",
                img.len(),
                b.image.width,
                b.image.height
            )));
        }
    }
    Ok(b)
}

/// Decodes a bundle from the simulator that `info` describes and checks it against that
/// description: everything [`decode_frame_bundle`] checks, plus the image size and encoding,
/// one expert action per declared action and within its range, an applied action of the
/// declared length (or none), and progress within [0, 1]. This is what a learner stores, so
/// a simulator that contradicts its own `SimInfo` can never put data into a dataset.
pub fn decode_frame_bundle_for<'a>(
    bytes: &'a [u8],
    info: &SimInfo,
    limits: &Limits,
) -> Result<FrameBundle<'a>, WireError> {
    let b = decode_frame_bundle(bytes, Some(&info.sim_id), Some(info.cameras.len()), limits)?;
    if b.image != info.image {
        return Err(WireError::Mismatch(format!(
            "images are {}x{} {:?}, SimInfo declares {}x{} {:?}",
            b.image.width,
            b.image.height,
            b.image.encoding,
            info.image.width,
            info.image.height,
            info.image.encoding
        )));
    }
    let n = info.actions.len();
    if b.expert_action.len() != n {
        return Err(WireError::BadShape(format!(
            "{} expert action values for {n} declared actions",
            b.expert_action.len()
        )));
    }
    if !b.applied_action.is_empty() && b.applied_action.len() != n {
        return Err(WireError::BadShape(format!(
            "{} applied action values for {n} declared actions",
            b.applied_action.len()
        )));
    }
    for (v, spec) in b.expert_action.iter().zip(&info.actions) {
        // Adapters clamp their expert to the declared range; the slack only absorbs rounding.
        let slack = 1e-6 * (spec.max - spec.min).abs().max(1.0);
        if *v < spec.min - slack || *v > spec.max + slack {
            return Err(WireError::Mismatch(format!(
                "expert {} = {v} outside its declared range [{}, {}]",
                spec.name, spec.min, spec.max
            )));
        }
    }
    if !(-1e-3..=1.0 + 1e-3).contains(&b.state.progress) {
        return Err(WireError::Mismatch(format!(
            "progress {} outside [0, 1]",
            b.state.progress
        )));
    }
    Ok(b)
}

/// Decodes an action for simulator `expected_sim` with `n_actions` dimensions (when known);
/// an empty `values` list is accepted as an acknowledgement.
pub fn decode_action(
    bytes: &[u8],
    expected_sim: Option<&str>,
    n_actions: Option<usize>,
    limits: &Limits,
) -> Result<Action, WireError> {
    let a: Action = decode_versioned(bytes, limits)?;
    check_id(expected_sim, &a.sim_id)?;
    check_finite(&a.values, "values")?;
    if let Some(n) = n_actions {
        // An empty action is an acknowledgement: "apply your expert's action".
        if !a.values.is_empty() && a.values.len() != n {
            return Err(WireError::BadShape(format!(
                "{} action values, expected {n}",
                a.values.len()
            )));
        }
    }
    Ok(a)
}

/// Decodes a simulator description fetched from `…/sim/{expected_sim}/info`.
pub fn decode_sim_info(
    bytes: &[u8],
    expected_sim: Option<&str>,
    limits: &Limits,
) -> Result<SimInfo, WireError> {
    let info: SimInfo = decode_versioned(bytes, limits)?;
    check_id(expected_sim, &info.sim_id)?;
    check_image_spec(&info.image)?;
    if info.cameras.is_empty() || info.actions.is_empty() {
        return Err(WireError::BadShape("no cameras or no actions".into()));
    }
    for c in &info.cameras {
        if c.label_correction.len() != info.actions.len() {
            return Err(WireError::BadShape(format!(
                "camera {:?} has {} label corrections for {} actions",
                c.name,
                c.label_correction.len(),
                info.actions.len()
            )));
        }
        check_finite(&c.label_correction, "label_correction")?;
        check_finite(&c.pose.position, "camera pose")?;
        check_finite(
            &[c.pose.yaw, c.pose.pitch, c.pose.roll, c.hfov_deg],
            "camera pose",
        )?;
    }
    for a in &info.actions {
        check_finite(&[a.min, a.max], "action range")?;
        if a.min > a.max {
            return Err(WireError::BadShape(format!(
                "action {:?} has min {} above max {}",
                a.name, a.min, a.max
            )));
        }
    }
    check_finite(&[info.episode.takeover_s], "episode.takeover_s")?;
    if !(info.episode.dt.is_finite() && info.episode.dt > 0.0) {
        return Err(WireError::BadShape("episode.dt must be positive".into()));
    }
    Ok(info)
}

/// Decodes a control request.
pub fn decode_control_request(bytes: &[u8], limits: &Limits) -> Result<ControlRequest, WireError> {
    let r: ControlRequest = decode_versioned(bytes, limits)?;
    if let ControlCommand::Reset(reset) = &r.command {
        if let Some(v) = reset.speed {
            check_finite(&[v], "speed")?;
        }
        if let Some(DriverMode::Mixed { beta }) = reset.driver {
            check_finite(&[beta], "beta")?;
        }
        if let Some(m) = reset.max_steps.filter(|m| *m > MAX_EPISODE_STEPS) {
            return Err(WireError::BadShape(format!(
                "reset.max_steps {m} over the cap of {MAX_EPISODE_STEPS}"
            )));
        }
    }
    Ok(r)
}

/// Decodes the messages that need no cross-checks (`ControlReply`, `ParamRequest`,
/// `ParamReply`, `ErrorReply`, `SimStats`).
pub fn decode_plain<T: DeserializeOwned + Plain>(
    bytes: &[u8],
    limits: &Limits,
) -> Result<T, WireError> {
    let v: T = decode_versioned(bytes, limits)?;
    v.check()?;
    Ok(v)
}

/// Messages decoded by [`decode_plain`].
pub trait Plain {
    fn check(&self) -> Result<(), WireError> {
        Ok(())
    }
}
impl Plain for ControlReply {}
impl Plain for ErrorReply {}
impl Plain for ParamRequest {
    fn check(&self) -> Result<(), WireError> {
        match &self.value {
            Some(ParamValue::Float(x)) if !x.is_finite() => Err(WireError::NonFinite("value")),
            _ => Ok(()),
        }
    }
}
impl Plain for ParamReply {}
impl Plain for SimStats {}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::borrow::Cow;

    use crate::fuzz::sample_info;

    fn bundle<'a>(imgs: &'a [Vec<u8>], w: u32, h: u32) -> FrameBundle<'a> {
        FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: Cow::Borrowed("g0"),
            episode: 3,
            step: 7,
            sim_time: 0.7,
            image: ImageSpec {
                width: w,
                height: h,
                encoding: ImageEncoding::Rgb8,
            },
            images: imgs.iter().map(|v| serde_bytes::Bytes::new(v)).collect(),
            expert_action: vec![0.1],
            applied_action: vec![0.2],
            driver: Driver::Policy,
            state: VehicleState::default(),
            done: false,
            route: None,
        }
    }

    #[test]
    fn type_errors_name_the_field() {
        let (_, bytes) = crate::fuzz::corpus()
            .into_iter()
            .find(|(c, _)| c.name == "control-seed-text")
            .unwrap();
        let e = decode_control_request(&bytes, &Limits::default()).unwrap_err();
        assert!(e.to_string().contains("command.reset.seed"), "{e}");
    }

    #[test]
    fn frame_bundle_borrows_images() {
        let imgs = vec![vec![7u8; 24]; 3];
        let bytes = encode(&bundle(&imgs, 4, 2));
        let b = decode_frame_bundle(&bytes, Some("g0"), Some(3), &Limits::default()).unwrap();
        let range = bytes.as_ptr_range();
        for img in &b.images {
            assert!(range.contains(&img.as_ptr()), "image was copied");
        }
        assert!(matches!(b.sim_id, Cow::Borrowed(_)));
        assert_eq!(b.images[2].len(), 24);
    }

    #[test]
    fn cameras_left_unrendered_are_empty_but_not_all_of_them() {
        let lim = Limits::default();
        let some = vec![Vec::new(), vec![0u8; 24], Vec::new()];
        let bytes = encode(&bundle(&some, 4, 2));
        let b = decode_frame_bundle(&bytes, None, Some(3), &lim).unwrap();
        assert!(b.images[0].is_empty() && b.images[1].len() == 24);
        let none = vec![Vec::new(); 3];
        assert_eq!(
            decode_frame_bundle(&encode(&bundle(&none, 4, 2)), None, Some(3), &lim)
                .unwrap_err()
                .kind(),
            RejectKind::BadShape
        );
    }

    #[test]
    fn bundles_of_adapters_without_vertical_error_still_decode() {
        use serde_cbor::Value;
        let imgs = vec![vec![7u8; 24]; 3];
        let mut v: Value = serde_cbor::from_slice(&encode(&bundle(&imgs, 4, 2))).unwrap();
        let Value::Map(top) = &mut v else {
            panic!("a bundle is a map")
        };
        let Some(Value::Map(state)) = top.get_mut(&Value::Text("state".into())) else {
            panic!("a bundle has a state map")
        };
        assert!(state
            .remove(&Value::Text("vertical_error".into()))
            .is_some());
        let old = serde_cbor::to_vec(&v).unwrap();
        let b = decode_frame_bundle(&old, Some("g0"), Some(3), &Limits::default()).unwrap();
        assert_eq!(b.state.vertical_error, 0.0);
    }

    #[test]
    fn images_are_cbor_byte_strings() {
        let imgs = vec![vec![1u8, 2, 3]];
        let bytes = encode(&bundle(&imgs, 1, 1));
        // Major type 2 (byte string) of length 3, then the bytes: 0x43 01 02 03.
        assert!(bytes.windows(4).any(|w| w == [0x43, 1, 2, 3]));
    }

    #[test]
    fn each_malformed_class_has_its_own_error() {
        let lim = Limits::default();
        let imgs = vec![vec![0u8; 24]; 3];
        let good = encode(&bundle(&imgs, 4, 2));

        assert_eq!(
            decode_frame_bundle(&good, None, None, &Limits { max_message: 10 })
                .unwrap_err()
                .kind(),
            RejectKind::Oversized
        );
        assert_eq!(
            decode_frame_bundle(&good[..good.len() - 5], None, None, &lim)
                .unwrap_err()
                .kind(),
            RejectKind::Malformed
        );
        assert_eq!(
            decode_frame_bundle(b"\xff\x00garbage", None, None, &lim)
                .unwrap_err()
                .kind(),
            RejectKind::Malformed
        );
        let mut b = bundle(&imgs, 4, 2);
        b.version = 99;
        assert_eq!(
            decode_frame_bundle(&encode(&b), None, None, &lim).unwrap_err(),
            WireError::UnknownVersion { found: 99 }
        );
        assert_eq!(
            decode_frame_bundle(&good, Some("other"), None, &lim)
                .unwrap_err()
                .kind(),
            RejectKind::IdMismatch
        );
        let mut b = bundle(&imgs, 4, 2);
        b.expert_action = vec![f32::NAN];
        assert_eq!(
            decode_frame_bundle(&encode(&b), None, None, &lim).unwrap_err(),
            WireError::NonFinite("expert_action")
        );
        let b = bundle(&imgs, 5, 2);
        assert_eq!(
            decode_frame_bundle(&encode(&b), None, None, &lim)
                .unwrap_err()
                .kind(),
            RejectKind::BadShape
        );
        assert_eq!(
            decode_frame_bundle(&good, None, Some(5), &lim)
                .unwrap_err()
                .kind(),
            RejectKind::BadShape
        );
    }

    #[test]
    fn action_checks() {
        let lim = Limits::default();
        let a = Action {
            version: SCHEMA_VERSION,
            sim_id: "g0".into(),
            episode: 1,
            step: 2,
            values: vec![0.5],
        };
        assert_eq!(
            decode_action(&encode(&a), Some("g0"), Some(1), &lim).unwrap(),
            a
        );
        let mut bad = a.clone();
        bad.values = vec![f32::INFINITY];
        assert_eq!(
            decode_action(&encode(&bad), None, None, &lim).unwrap_err(),
            WireError::NonFinite("values")
        );
        assert_eq!(
            decode_action(&encode(&a), Some("g0"), Some(2), &lim)
                .unwrap_err()
                .kind(),
            RejectKind::BadShape
        );
        // A CBOR map missing required fields is malformed, not a panic.
        let partial = serde_cbor::to_vec(&serde_cbor::Value::Map(
            [(
                serde_cbor::Value::Text("version".into()),
                serde_cbor::Value::Integer(1),
            )]
            .into_iter()
            .collect(),
        ))
        .unwrap();
        assert_eq!(
            decode_action(&partial, None, None, &lim)
                .unwrap_err()
                .kind(),
            RejectKind::Malformed
        );
    }

    #[test]
    fn sim_info_checks() {
        let lim = Limits::default();
        let info = sample_info();
        assert_eq!(
            decode_sim_info(&encode(&info), Some("g0"), &lim).unwrap(),
            info
        );
        let mut bad = info.clone();
        bad.cameras[0].label_correction = vec![];
        assert_eq!(
            decode_sim_info(&encode(&bad), None, &lim)
                .unwrap_err()
                .kind(),
            RejectKind::BadShape
        );
    }

    #[test]
    fn control_seed_of_wrong_type_is_malformed() {
        let lim = Limits::default();
        let ok = ControlRequest {
            version: SCHEMA_VERSION,
            command: ControlCommand::Reset(ResetRequest {
                seed: 4,
                theme: Some("urban".into()),
                driver: Some(DriverMode::Mixed { beta: 0.5 }),
                ..Default::default()
            }),
        };
        assert_eq!(decode_control_request(&encode(&ok), &lim).unwrap(), ok);
        let text = r#"{"version":1,"command":{"reset":{"seed":"seven"}}}"#;
        let v: serde_json::Value = serde_json::from_str(text).unwrap();
        let err = decode_control_request(&serde_cbor::to_vec(&v).unwrap(), &lim).unwrap_err();
        assert_eq!(err.kind(), RejectKind::Malformed);
        assert!(err.to_string().contains("seed") || err.to_string().contains("string"));
    }

    #[test]
    fn a_reset_naming_millions_of_cameras_is_refused_without_allocating_them() {
        let lim = Limits::default();
        let reset = |n: usize| ControlRequest {
            version: SCHEMA_VERSION,
            command: ControlCommand::Reset(ResetRequest {
                seed: 1,
                cameras: Some(vec![String::new(); n]),
                ..Default::default()
            }),
        };
        let ok = reset(MAX_CAMERA_NAMES);
        assert_eq!(decode_control_request(&encode(&ok), &lim).unwrap(), ok);
        // 3 M one-byte names: 3 MB of CBOR that would become 72 MB of `String`s.
        let err = decode_control_request(&encode(&reset(3_000_000)), &lim).unwrap_err();
        assert_eq!(err.kind(), RejectKind::Malformed);
        assert!(err.to_string().contains("more than 64 names"), "{err}");
    }

    #[test]
    fn param_values_are_bare_cbor() {
        assert_eq!(encode(&ParamValue::Bool(true)), vec![0xf5]);
        assert_eq!(encode(&ParamValue::Int(3)), vec![0x03]);
        let v: ParamValue = serde_cbor::from_slice(&encode(&ParamValue::Float(0.5))).unwrap();
        assert_eq!(v, ParamValue::Float(0.5));
        let v: ParamValue = serde_cbor::from_slice(&encode(&ParamValue::Int(-4))).unwrap();
        assert_eq!(v, ParamValue::Int(-4));
    }

    fn arb_state() -> impl Strategy<Value = VehicleState> {
        (
            prop::array::uniform3(-1e4f32..1e4),
            -4f32..4.0,
            0f32..40.0,
            (-10f32..10.0, -10f32..10.0),
            0f32..1.0,
            any::<bool>(),
            0u32..100,
        )
            .prop_map(
                |(position, yaw, speed, (cte, vertical), progress, intervening, n)| VehicleState {
                    position,
                    yaw,
                    speed,
                    cross_track_error: cte,
                    vertical_error: vertical,
                    progress,
                    intervening,
                    interventions: n,
                },
            )
    }

    proptest! {
        #[test]
        fn frame_bundle_round_trips(
            w in 1u32..16, h in 1u32..8, n in 1usize..6, seed in any::<u8>(),
            episode in any::<u64>(), step in any::<u64>(), t in 0f64..1e6,
            act in prop::collection::vec(-1f32..1.0, 1..3), state in arb_state(), done in any::<bool>()
        ) {
            let imgs: Vec<Vec<u8>> = (0..n)
                .map(|c| (0..(w * h * 3) as usize).map(|i| (i as u8).wrapping_mul(seed).wrapping_add(c as u8)).collect())
                .collect();
            let mut b = bundle(&imgs, w, h);
            b.episode = episode; b.step = step; b.sim_time = t;
            b.expert_action = act.clone(); b.applied_action = act; b.state = state; b.done = done;
            let bytes = encode(&b);
            let back = decode_frame_bundle(&bytes, Some("g0"), Some(n), &Limits::default()).unwrap();
            prop_assert_eq!(back, b);
        }

        #[test]
        fn action_round_trips(ep in any::<u64>(), step in any::<u64>(), v in prop::collection::vec(-1e3f32..1e3, 1..4)) {
            let a = Action { version: SCHEMA_VERSION, sim_id: "s-1".into(), episode: ep, step, values: v };
            prop_assert_eq!(decode_action(&encode(&a), Some("s-1"), None, &Limits::default()).unwrap(), a);
        }

        #[test]
        fn param_messages_round_trip(x in -1e6f64..1e6, i in any::<i64>(), s in "[a-z]{0,12}", b in any::<bool>()) {
            for value in [ParamValue::Float(x), ParamValue::Int(i), ParamValue::Str(s.clone()), ParamValue::Bool(b)] {
                let req = ParamRequest { version: SCHEMA_VERSION, value: Some(value.clone()) };
                let back: ParamRequest = decode_plain(&encode(&req), &Limits::default()).unwrap();
                // Integral floats may come back as floats; compare as the same variant family.
                prop_assert_eq!(back, req);
                let rep = ParamReply { version: SCHEMA_VERSION, node: "n".into(), name: "lr".into(), value,
                    kind: ParamKind::Float { min: -1.0, max: 1.0 }, description: "d".into() };
                let back: ParamReply = decode_plain(&encode(&rep), &Limits::default()).unwrap();
                prop_assert_eq!(back, rep);
            }
        }

        #[test]
        fn control_round_trips(seed in any::<u64>(), beta in 0f32..1.0, speed in prop::option::of(0.1f32..30.0), stop in any::<bool>()) {
            let command = if stop { ControlCommand::Stop } else {
                ControlCommand::Reset(ResetRequest { seed, theme: Some("rural".into()), driver: Some(DriverMode::Mixed { beta }), speed, max_steps: Some(10), noise_seed: None, cameras: speed.map(|_| vec!["center".into()]) })
            };
            let r = ControlRequest { version: SCHEMA_VERSION, command };
            prop_assert_eq!(decode_control_request(&encode(&r), &Limits::default()).unwrap(), r);
            let rep = ControlReply { version: SCHEMA_VERSION, episode: seed };
            prop_assert_eq!(decode_plain::<ControlReply>(&encode(&rep), &Limits::default()).unwrap(), rep);
        }

        #[test]
        fn sim_info_round_trips(dt in 0.01f32..1.0, steps in 1u32..100000, w in 1u32..512) {
            let mut info = sample_info();
            info.episode.dt = dt; info.episode.max_steps = steps; info.image.width = w;
            prop_assert_eq!(decode_sim_info(&encode(&info), Some("g0"), &Limits::default()).unwrap(), info);
        }

        #[test]
        fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
            let lim = Limits::default();
            let _ = decode_frame_bundle(&bytes, None, None, &lim);
            let _ = decode_action(&bytes, None, None, &lim);
            let _ = decode_sim_info(&bytes, None, &lim);
            let _ = decode_control_request(&bytes, &lim);
            let _ = decode_plain::<ParamRequest>(&bytes, &lim);
        }
    }
}
