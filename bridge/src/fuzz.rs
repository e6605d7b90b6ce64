//! Mutation fuzzing of the wire decoders, and the malformed corpus every implementation is
//! checked against.
//!
//! [`Mutator`] turns valid messages into hostile ones (bit flips, CBOR headers claiming huge
//! lengths, non-finite floats, deep nesting, splices of two messages, truncations); a
//! [`Campaign`] feeds each one to every decoder a node runs and checks what a decoder accepts:
//! it must re-encode to the same message, hold only finite numbers, and (for bundles) carry
//! images of the declared size. A panic is caught and kept as a reproducer. `equibridge fuzz`
//! drives campaigns of any length; the tests run a bounded one.
//!
//! [`corpus`] is the hand-written side: one case per way a message can be wrong, with the
//! reject kind the protocol requires. It is stored as data files in `bridge/corpus/` (the
//! Python suite reads the same files), and a test keeps the files and this list identical.

use crate::codec::{self, Limits, RejectKind, WireError};
use crate::wire::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::borrow::Cow;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// The simulator description the seeds and the frame checks use: 3 cameras of 4×2 RGB8, one
/// steering action in [-1, 1].
pub fn sample_info() -> SimInfo {
    SimInfo {
        version: SCHEMA_VERSION,
        sim_id: "g0".into(),
        family: Family::Ground,
        simulator: "test".into(),
        cameras: ["left", "center", "right"]
            .iter()
            .zip([0.25f32, 0.0, -0.25])
            .zip([0.05f32, 0.0, -0.05])
            .map(|((n, y), c)| CameraInfo {
                name: n.to_string(),
                pose: Pose {
                    position: [0.0, y, 1.4],
                    yaw: 0.0,
                    pitch: 0.1,
                    roll: 0.0,
                },
                hfov_deg: 60.0,
                label_correction: vec![c],
            })
            .collect(),
        image: ImageSpec {
            width: 4,
            height: 2,
            encoding: ImageEncoding::Rgb8,
        },
        actions: vec![ActionSpec {
            name: "steering".into(),
            unit: "normalized".into(),
            min: -1.0,
            max: 1.0,
        }],
        episode: EpisodeInfo {
            dt: 0.1,
            max_steps: 100,
            lockstep: true,
            action_deadline_ms: 200,
            takeover_s: 6.0,
            themes: vec!["rural".into(), "urban".into()],
        },
    }
}

const IMAGE: [u8; 24] = [7; 24];

fn sample_bundle() -> FrameBundle<'static> {
    FrameBundle {
        version: SCHEMA_VERSION,
        sim_id: Cow::Borrowed("g0"),
        episode: 3,
        step: 7,
        sim_time: 0.7,
        image: ImageSpec {
            width: 4,
            height: 2,
            encoding: ImageEncoding::Rgb8,
        },
        images: vec![serde_bytes::Bytes::new(&IMAGE); 3],
        expert_action: vec![0.1],
        applied_action: vec![0.2],
        driver: Driver::Policy,
        state: VehicleState {
            position: [1.0, 2.0, 0.0],
            speed: 8.0,
            progress: 0.25,
            ..Default::default()
        },
        done: false,
        route: None,
    }
}

fn sample_action() -> Action {
    Action {
        version: SCHEMA_VERSION,
        sim_id: "g0".into(),
        episode: 3,
        step: 7,
        values: vec![0.25],
    }
}

fn sample_reset() -> ControlRequest {
    ControlRequest {
        version: SCHEMA_VERSION,
        command: ControlCommand::Reset(ResetRequest {
            seed: 11,
            theme: Some("rural".into()),
            driver: Some(DriverMode::Mixed { beta: 0.5 }),
            speed: Some(8.0),
            max_steps: Some(300),
            noise_seed: None,
            cameras: Some(vec!["center".into()]),
        }),
    }
}

/// Valid messages a simulator described by `info` decodes (an action, a reset, a stop, a
/// parameter set): the starting points for fuzzing that simulator.
pub fn seeds_for(info: &SimInfo) -> Vec<Vec<u8>> {
    let mid = info.actions.iter().map(|a| 0.5 * (a.min + a.max)).collect();
    let reset = ControlRequest {
        version: SCHEMA_VERSION,
        command: ControlCommand::Reset(ResetRequest {
            seed: 11,
            theme: info.episode.themes.first().cloned(),
            driver: Some(DriverMode::Mixed { beta: 0.5 }),
            speed: None,
            max_steps: Some(300),
            noise_seed: None,
            cameras: info.cameras.first().map(|c| vec![c.name.clone()]),
        }),
    };
    vec![
        codec::encode(&Action {
            version: SCHEMA_VERSION,
            sim_id: info.sim_id.clone(),
            episode: 3,
            step: 7,
            values: mid,
        }),
        codec::encode(&reset),
        codec::encode(&ControlRequest {
            version: SCHEMA_VERSION,
            command: ControlCommand::Stop,
        }),
        codec::encode(&ParamRequest {
            version: SCHEMA_VERSION,
            value: Some(ParamValue::Float(4.5)),
        }),
    ]
}

/// Valid messages of every type a node decodes: the starting points of mutation.
pub fn seeds() -> Vec<Vec<u8>> {
    let mut v = vec![
        codec::encode(&sample_bundle()),
        codec::encode(&sample_info()),
        codec::encode(&ControlReply {
            version: SCHEMA_VERSION,
            episode: 4,
        }),
        codec::encode(&sample_reset()),
    ];
    v.extend(seeds_for(&sample_info()));
    v
}

/// CBOR initial bytes that change what follows: 8-byte lengths, indefinite containers,
/// floats, simple values, tags, break.
const INTERESTING: [u8; 16] = [
    0x00, 0x18, 0x1b, 0x3b, 0x5b, 0x7b, 0x9b, 0xbb, 0x5f, 0x9f, 0xbf, 0xc6, 0xf6, 0xf7, 0xfb, 0xff,
];

/// Float bit patterns that break numeric code.
const NASTY_F32: [f32; 7] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    3e38,
    -3e38,
    1e-45,
    -0.0,
];

/// Seeded, so a campaign (and any reproducer it reports) is the same on every run.
pub struct Mutator {
    rng: StdRng,
}

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Mutator {
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// One to four stacked mutations of `input`; `other` is spliced in by one of them.
    pub fn mutate(&mut self, input: &[u8], other: &[u8]) -> Vec<u8> {
        let mut out = input.to_vec();
        for _ in 0..self.rng.gen_range(1..=4) {
            self.once(&mut out, other);
        }
        out
    }

    fn pos(&mut self, v: &[u8]) -> usize {
        if v.is_empty() {
            0
        } else {
            self.rng.gen_range(0..v.len())
        }
    }

    fn once(&mut self, v: &mut Vec<u8>, other: &[u8]) {
        let r = &mut self.rng;
        match r.gen_range(0..11) {
            0 if !v.is_empty() => {
                let i = self.pos(v);
                v[i] ^= 1 << self.rng.gen_range(0..8);
            }
            1 if !v.is_empty() => {
                let i = self.pos(v);
                v[i] = INTERESTING[self.rng.gen_range(0..INTERESTING.len())];
            }
            2 if !v.is_empty() => {
                let i = self.pos(v);
                v[i] = self.rng.gen();
            }
            3 => {
                let i = self.pos(v);
                let n = self.rng.gen_range(1..=8);
                let bytes: Vec<u8> = (0..n).map(|_| self.rng.gen()).collect();
                v.splice(i..i, bytes);
            }
            4 if !v.is_empty() => {
                let i = self.pos(v);
                let n = self.rng.gen_range(1..=16).min(v.len() - i);
                v.drain(i..i + n);
            }
            5 if !v.is_empty() => {
                let i = self.pos(v);
                v.truncate(i);
            }
            6 if !v.is_empty() => {
                let i = self.pos(v);
                let n = self.rng.gen_range(1..=32).min(v.len() - i);
                let chunk = v[i..i + n].to_vec();
                v.splice(i..i, chunk);
            }
            7 if !other.is_empty() => {
                // The head of this message, the tail of another: fields of the wrong type.
                let i = self.pos(v);
                let j = self.rng.gen_range(0..other.len());
                v.truncate(i);
                v.extend_from_slice(&other[j..]);
            }
            8 => {
                // A float (half, single or double) replaced by a nasty one of its width.
                let floats: Vec<usize> = v
                    .iter()
                    .enumerate()
                    .filter(|(i, b)| {
                        let w = match **b {
                            0xf9 => 2,
                            0xfa => 4,
                            0xfb => 8,
                            _ => return false,
                        };
                        i + w < v.len()
                    })
                    .map(|(i, _)| i)
                    .collect();
                if let Some(&i) = floats.get(self.rng.gen_range(0..floats.len().max(1))) {
                    let f = NASTY_F32[self.rng.gen_range(0..NASTY_F32.len())];
                    match v[i] {
                        // Half floats: NaN, +inf, -inf, the largest finite, -0.
                        0xf9 => {
                            let h = [0x7e00u16, 0x7c00, 0xfc00, 0x7bff, 0x8000]
                                [self.rng.gen_range(0..5)];
                            v[i + 1..i + 3].copy_from_slice(&h.to_be_bytes());
                        }
                        0xfa => v[i + 1..i + 5].copy_from_slice(&f.to_be_bytes()),
                        _ => {
                            // Doubles also get values no f32 can hold.
                            let d = [f as f64, 1e39, -1e300, f64::MIN_POSITIVE]
                                [self.rng.gen_range(0..4)];
                            v[i + 1..i + 9].copy_from_slice(&d.to_be_bytes());
                        }
                    }
                }
            }
            9 => {
                // A header claiming a length far beyond the message: allocation bombs.
                let i = self.pos(v);
                let major = [0x5b, 0x7b, 0x9b, 0xbb][self.rng.gen_range(0..4)];
                let len: u64 = [u64::MAX, 1 << 32, 1 << 40, 30_000_000][self.rng.gen_range(0..4)];
                let mut h = vec![major];
                h.extend_from_slice(&len.to_be_bytes());
                v.splice(i..i, h);
            }
            10 => {
                // Nesting: arrays of one element, deeper than any decoder's recursion limit.
                let i = self.pos(v);
                let depth = [64, 127, 129, 4096][self.rng.gen_range(0..4)];
                v.splice(i..i, std::iter::repeat_n(0x81, depth));
            }
            _ => {}
        }
    }
}

/// What one message did, decoder by decoder.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Stats {
    pub messages: u64,
    /// Per decoder: how many inputs it accepted.
    pub accepted: Vec<(&'static str, u64)>,
    /// Rejects per kind, over every decoder.
    pub rejected: Vec<(&'static str, u64)>,
    /// Inputs that made a decoder panic or break an invariant (kept as reproducers).
    pub failures: Vec<Failure>,
}

/// A reproducer: the decoder, what went wrong, the input.
#[derive(Clone, Debug, Serialize)]
pub struct Failure {
    pub decoder: &'static str,
    pub what: String,
    #[serde(with = "serde_bytes")]
    pub input: Vec<u8>,
}

/// The decoders a node runs on bytes from the network, in one place so the fuzzer, the
/// corpus test and the command line agree on them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Decoder {
    /// A simulator's `…/action` subscriber.
    Action,
    /// A learner's bundle check against the sender's `SimInfo` ([`sample_info`]).
    FrameBundle,
    /// A simulator's `…/control` queryable.
    Control,
    /// A learner's `…/info` fetch.
    SimInfo,
    /// A node's `…/params/…` queryable.
    ParamRequest,
}

impl Decoder {
    pub const ALL: [Decoder; 5] = [
        Decoder::Action,
        Decoder::FrameBundle,
        Decoder::Control,
        Decoder::SimInfo,
        Decoder::ParamRequest,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Decoder::Action => "action",
            Decoder::FrameBundle => "frame_bundle",
            Decoder::Control => "control",
            Decoder::SimInfo => "sim_info",
            Decoder::ParamRequest => "param_request",
        }
    }

    /// Decodes `bytes` as this decoder's node does, then checks what it accepted. `Err(Ok(k))`
    /// is a reject of kind `k`; `Err(Err(why))` an accepted message that breaks an invariant.
    pub fn check(self, bytes: &[u8], info: &SimInfo) -> Result<(), Result<RejectKind, String>> {
        let lim = Limits::default();
        let rej = |e: WireError| Ok(e.kind());
        match self {
            Decoder::Action => {
                let a =
                    codec::decode_action(bytes, Some(&info.sim_id), Some(info.actions.len()), &lim)
                        .map_err(rej)?;
                if !a.values.iter().all(|v| v.is_finite()) {
                    return Err(Err("accepted a non-finite action".into()));
                }
                roundtrip(&a, |b| codec::decode_action(b, None, None, &lim))
            }
            Decoder::FrameBundle => {
                let b = codec::decode_frame_bundle_for(bytes, info, &lim).map_err(rej)?;
                let want = info.image.rgb8_len();
                if b.images.len() != info.cameras.len()
                    || b.images.iter().any(|i| !i.is_empty() && i.len() != want)
                {
                    return Err(Err("accepted images of the wrong size".into()));
                }
                if b.expert_action.len() != info.actions.len()
                    || !b
                        .expert_action
                        .iter()
                        .all(|v| v.is_finite() && v.abs() <= 1.0 + 1e-5)
                {
                    return Err(Err("accepted an expert action outside its range".into()));
                }
                // Borrowed from its buffer, a bundle cannot go through `roundtrip`'s signature.
                let again = codec::encode(&b);
                match codec::decode_frame_bundle(&again, None, None, &lim) {
                    Ok(back) if back == b => Ok(()),
                    Ok(back) => Err(Err(format!(
                        "re-encoded bundle decodes differently: {back:?}"
                    ))),
                    Err(e) => Err(Err(format!("re-encoded bundle is rejected: {e}"))),
                }
            }
            Decoder::Control => {
                let r = codec::decode_control_request(bytes, &lim).map_err(rej)?;
                if let ControlCommand::Reset(reset) = &r.command {
                    if reset
                        .cameras
                        .as_ref()
                        .is_some_and(|c| c.len() > MAX_CAMERA_NAMES)
                    {
                        return Err(Err("accepted too many camera names".into()));
                    }
                    if reset.max_steps.is_some_and(|m| m > MAX_EPISODE_STEPS) {
                        return Err(Err("accepted max_steps over the cap".into()));
                    }
                }
                roundtrip(&r, |b| codec::decode_control_request(b, &lim))
            }
            Decoder::SimInfo => {
                let i = codec::decode_sim_info(bytes, None, &lim).map_err(rej)?;
                roundtrip(&i, |b| codec::decode_sim_info(b, None, &lim))
            }
            Decoder::ParamRequest => {
                let p: ParamRequest = codec::decode_plain(bytes, &lim).map_err(rej)?;
                roundtrip(&p, |b| codec::decode_plain(b, &lim))
            }
        }
    }
}

/// An accepted message must survive encode → decode unchanged: otherwise two nodes would
/// disagree on what was said.
fn roundtrip<T: Serialize + PartialEq + std::fmt::Debug>(
    msg: &T,
    decode: impl FnOnce(&[u8]) -> Result<T, WireError>,
) -> Result<(), Result<RejectKind, String>> {
    let bytes = codec::encode(msg);
    match decode(&bytes) {
        Ok(back) if back == *msg => Ok(()),
        Ok(back) => Err(Err(format!(
            "re-encoded message decodes differently: {back:?}"
        ))),
        Err(e) => Err(Err(format!("re-encoded message is rejected: {e}"))),
    }
}

/// A running campaign: mutates the seeds, feeds every decoder, counts.
pub struct Campaign {
    mutator: Mutator,
    seeds: Vec<Vec<u8>>,
    info: SimInfo,
    accepted: [u64; Decoder::ALL.len()],
    rejected: [u64; RejectKind::ALL.len()],
    messages: u64,
    failures: Vec<Failure>,
}

/// Reproducers kept per campaign; the rest are only counted in `messages`.
const MAX_FAILURES: usize = 32;

impl Campaign {
    /// A campaign over [`seeds`], judged against [`sample_info`].
    pub fn new(seed: u64) -> Self {
        Self::with_seeds(seed, seeds(), sample_info())
    }

    /// A campaign over `seeds`, bundles judged against `info`.
    pub fn with_seeds(seed: u64, seeds: Vec<Vec<u8>>, info: SimInfo) -> Self {
        assert!(!seeds.is_empty(), "a campaign needs at least one seed");
        Campaign {
            mutator: Mutator::new(seed),
            seeds,
            info,
            accepted: [0; Decoder::ALL.len()],
            rejected: [0; RejectKind::ALL.len()],
            messages: 0,
            failures: Vec::new(),
        }
    }

    /// A number from the campaign's generator (for choosing where a message goes).
    pub fn pick(&mut self, n: usize) -> usize {
        self.mutator.rng.gen_range(0..n.max(1))
    }

    /// The next hostile message (also usable on a real Zenoh key).
    pub fn next_message(&mut self) -> Vec<u8> {
        let n = self.seeds.len();
        let a = self.mutator.rng.gen_range(0..n);
        let b = self.mutator.rng.gen_range(0..n);
        let (a, b) = (self.seeds[a].clone(), &self.seeds[b]);
        self.mutator.mutate(&a, b)
    }

    /// Feeds `bytes` to every decoder, catching panics.
    pub fn feed(&mut self, bytes: &[u8]) {
        self.messages += 1;
        for (k, d) in Decoder::ALL.iter().enumerate() {
            let what = match catch_unwind(AssertUnwindSafe(|| d.check(bytes, &self.info))) {
                Ok(Ok(())) => {
                    self.accepted[k] += 1;
                    continue;
                }
                Ok(Err(Ok(kind))) => {
                    self.rejected[kind as usize] += 1;
                    continue;
                }
                Ok(Err(Err(why))) => why,
                Err(p) => format!(
                    "panic: {}",
                    p.downcast_ref::<String>()
                        .map(String::as_str)
                        .or(p.downcast_ref::<&str>().copied())
                        .unwrap_or("?")
                ),
            };
            if self.failures.len() < MAX_FAILURES {
                self.failures.push(Failure {
                    decoder: d.as_str(),
                    what,
                    input: bytes.to_vec(),
                });
            }
        }
    }

    /// Runs `count` mutated messages.
    pub fn run(&mut self, count: u64) {
        for _ in 0..count {
            let m = self.next_message();
            self.feed(&m);
        }
    }

    pub fn stats(&self) -> Stats {
        Stats {
            messages: self.messages,
            accepted: Decoder::ALL
                .iter()
                .zip(self.accepted)
                .map(|(d, n)| (d.as_str(), n))
                .collect(),
            rejected: RejectKind::ALL
                .iter()
                .zip(self.rejected)
                .map(|(k, n)| (k.as_str(), n))
                .collect(),
            failures: self.failures.clone(),
        }
    }
}

/// One hand-written malformed (or tricky but valid) message and what the protocol says a
/// node does with it.
#[derive(Clone, Debug, Serialize, serde::Deserialize, PartialEq)]
pub struct CorpusCase {
    pub name: String,
    pub decoder: Decoder,
    /// The reject kind, or `"ok"` for a message that must be accepted.
    pub expect: String,
    pub why: String,
    /// The stored file is padded with zero bytes to this length before use (the oversized
    /// case, which would be 32 MiB on disk otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pad_to: Option<usize>,
}

impl CorpusCase {
    /// The message as sent: the stored bytes, padded if the case says so.
    pub fn message(&self, stored: &[u8]) -> Vec<u8> {
        let mut v = stored.to_vec();
        if let Some(n) = self.pad_to {
            v.resize(n.max(v.len()), 0);
        }
        v
    }
}

/// CBOR of an arbitrary value, for cases no typed message can express.
fn value(v: serde_cbor::Value) -> Vec<u8> {
    codec::encode(&v)
}

fn map(pairs: Vec<(&str, serde_cbor::Value)>) -> serde_cbor::Value {
    serde_cbor::Value::Map(
        pairs
            .into_iter()
            .map(|(k, v)| (serde_cbor::Value::Text(k.into()), v))
            .collect(),
    )
}

/// A message as a generic CBOR map, edited by `f`, encoded again.
fn edited<T: Serialize>(msg: &T, f: impl FnOnce(&mut Vec<(String, serde_cbor::Value)>)) -> Vec<u8> {
    let v = serde_cbor::value::to_value(msg).expect("our messages are CBOR maps");
    let serde_cbor::Value::Map(m) = v else {
        unreachable!("every wire message serialises as a map")
    };
    let mut pairs: Vec<(String, serde_cbor::Value)> = m
        .into_iter()
        .map(|(k, v)| match k {
            serde_cbor::Value::Text(t) => (t, v),
            _ => unreachable!("wire messages have text keys"),
        })
        .collect();
    f(&mut pairs);
    value(serde_cbor::Value::Map(
        pairs
            .into_iter()
            .map(|(k, v)| (serde_cbor::Value::Text(k), v))
            .collect(),
    ))
}

fn set(pairs: &mut [(String, serde_cbor::Value)], key: &str, v: serde_cbor::Value) {
    for (k, x) in pairs.iter_mut() {
        if k == key {
            *x = v;
            return;
        }
    }
    unreachable!("no field {key}")
}

/// The malformed corpus: `(case, bytes)`, one case per rule of PROTOCOL.md a message can break.
// One case after another, each a few lines: split by message, the corpus would only be
// harder to read against `corpus/manifest.json`.
#[allow(clippy::too_many_lines)]
pub fn corpus() -> Vec<(CorpusCase, Vec<u8>)> {
    use serde_cbor::Value as V;
    let f = |x: f64| V::Float(x);
    let action = sample_action();
    let bundle = sample_bundle();
    let reset = sample_reset();
    let deep = |depth: usize| {
        // {..., "version": 1, "x_extension": [[[...0...]]]} nested `depth` deep in an unknown
        // field (the map is written in key order, so it comes last).
        let mut bytes = edited(&action, |p| p.push(("x_extension".into(), V::Integer(0))));
        let last = bytes.pop();
        debug_assert_eq!(last, Some(0));
        bytes.extend(std::iter::repeat_n(0x81, depth));
        bytes.push(0);
        bytes
    };
    let mut names = Vec::new();
    for k in 0..=MAX_CAMERA_NAMES {
        names.push(V::Text(format!("c{k}")));
    }
    let reset_with = |key: &str, v: V| {
        let mut r = match &reset.command {
            ControlCommand::Reset(r) => serde_cbor::value::to_value(r).expect("a reset is a map"),
            ControlCommand::Stop => unreachable!(),
        };
        if let V::Map(m) = &mut r {
            m.insert(V::Text(key.into()), v);
        }
        value(map(vec![
            ("version", V::Integer(SCHEMA_VERSION as i128)),
            ("command", map(vec![("reset", r)])),
        ]))
    };
    let cases: Vec<(&str, Decoder, &str, &str, Vec<u8>)> = vec![
        (
            "action-valid",
            Decoder::Action,
            "ok",
            "a valid action",
            codec::encode(&action),
        ),
        (
            "action-ack",
            Decoder::Action,
            "ok",
            "empty values: apply your expert",
            codec::encode(&Action {
                values: vec![],
                ..action.clone()
            }),
        ),
        (
            "action-unknown-field",
            Decoder::Action,
            "ok",
            "unknown keys are ignored",
            edited(&action, |p| {
                p.push(("comment".into(), V::Text("hi".into())))
            }),
        ),
        (
            "action-deep-unknown-field",
            Decoder::Action,
            "ok",
            "nesting of 100 levels inside an unknown key is within the 128-level limit",
            deep(100),
        ),
        (
            "action-deeper-than-limit",
            Decoder::Action,
            "malformed",
            "nesting deeper than 128 levels anywhere, unknown keys included, is malformed",
            deep(200),
        ),
        (
            "garbage",
            Decoder::Action,
            "malformed",
            "not CBOR",
            b"\x00\x01garbage\xff".to_vec(),
        ),
        (
            "empty",
            Decoder::Action,
            "malformed",
            "zero bytes",
            Vec::new(),
        ),
        (
            "not-a-map",
            Decoder::Action,
            "malformed",
            "a CBOR array, not a map",
            value(V::Array(vec![V::Integer(1), V::Integer(2)])),
        ),
        (
            "truncated",
            Decoder::Action,
            "malformed",
            "the last byte cut off",
            {
                let mut b = codec::encode(&action);
                b.pop();
                b
            },
        ),
        (
            "trailing-bytes",
            Decoder::Action,
            "malformed",
            "a second item after the message",
            {
                let mut b = codec::encode(&action);
                b.push(0);
                b
            },
        ),
        (
            "missing-field",
            Decoder::Action,
            "malformed",
            "no step",
            edited(&action, |p| p.retain(|(k, _)| k != "step")),
        ),
        (
            "mistyped-values",
            Decoder::Action,
            "malformed",
            "values is text",
            edited(&action, |p| set(p, "values", V::Text("left".into()))),
        ),
        (
            "negative-step",
            Decoder::Action,
            "malformed",
            "steps are unsigned",
            edited(&action, |p| set(p, "step", V::Integer(-1))),
        ),
        (
            "float-step",
            Decoder::Action,
            "malformed",
            "steps are integers",
            edited(&action, |p| set(p, "step", f(1.5))),
        ),
        (
            "version-2",
            Decoder::Action,
            "unknown_version",
            "a newer schema",
            edited(&action, |p| set(p, "version", V::Integer(2))),
        ),
        (
            "version-text",
            Decoder::Action,
            "malformed",
            "version must be an integer",
            edited(&action, |p| set(p, "version", V::Text("1".into()))),
        ),
        (
            "other-sim",
            Decoder::Action,
            "id_mismatch",
            "names another simulator than the key",
            codec::encode(&Action {
                sim_id: "someone-else".into(),
                ..action.clone()
            }),
        ),
        (
            "nan",
            Decoder::Action,
            "non_finite",
            "NaN action",
            edited(&action, |p| set(p, "values", V::Array(vec![f(f64::NAN)]))),
        ),
        (
            "infinity",
            Decoder::Action,
            "non_finite",
            "infinite action",
            edited(&action, |p| {
                set(p, "values", V::Array(vec![f(f64::NEG_INFINITY)]))
            }),
        ),
        (
            "f32-overflow",
            Decoder::Action,
            "non_finite",
            "1e39 does not fit a 32-bit float",
            edited(&action, |p| set(p, "values", V::Array(vec![f(1e39)]))),
        ),
        (
            "too-many-values",
            Decoder::Action,
            "bad_shape",
            "3 values for 1 declared action",
            codec::encode(&Action {
                values: vec![0.1; 3],
                ..action.clone()
            }),
        ),
        (
            "huge-array-header",
            Decoder::Action,
            "malformed",
            "an array header claiming 2^32 elements in a 60-byte message",
            {
                let mut b = edited(&action, |p| set(p, "values", V::Array(vec![])));
                let at = b.iter().rposition(|x| *x == 0x80).expect("an empty array");
                b.splice(at..=at, [0x9a, 0xff, 0xff, 0xff, 0xff]);
                b
            },
        ),
        (
            "huge-text-header",
            Decoder::Action,
            "malformed",
            "a text header claiming 2^60 bytes",
            {
                let mut b = codec::encode(&action);
                // "g0" is 0x62 'g' '0': its header replaced by an 8-byte length.
                let at = b
                    .windows(3)
                    .position(|w| w == [0x62, b'g', b'0'])
                    .expect("the id");
                b.splice(at..=at, [0x7b, 0x10, 0, 0, 0, 0, 0, 0, 0]);
                b
            },
        ),
        (
            "oversized",
            Decoder::Action,
            "oversized",
            "over the 32 MiB cap",
            vec![0xa0],
        ),
        (
            "bundle-valid",
            Decoder::FrameBundle,
            "ok",
            "a valid bundle",
            codec::encode(&bundle),
        ),
        (
            "bundle-short-image",
            Decoder::FrameBundle,
            "bad_shape",
            "23 bytes for a 4x2 RGB8 image",
            {
                let short = [7u8; 23];
                let mut b = bundle.clone();
                b.images[1] = serde_bytes::Bytes::new(&short);
                codec::encode(&b)
            },
        ),
        (
            "bundle-other-size",
            Decoder::FrameBundle,
            "mismatch",
            "1x1 images where SimInfo declares 4x2",
            {
                let tiny = [7u8; 3];
                let b = FrameBundle {
                    image: ImageSpec {
                        width: 1,
                        height: 1,
                        encoding: ImageEncoding::Rgb8,
                    },
                    images: vec![serde_bytes::Bytes::new(&tiny); 3],
                    ..bundle.clone()
                };
                codec::encode(&b)
            },
        ),
        (
            "bundle-zero-width",
            Decoder::FrameBundle,
            "bad_shape",
            "width 0",
            codec::encode(&FrameBundle {
                image: ImageSpec {
                    width: 0,
                    ..bundle.image
                },
                ..bundle.clone()
            }),
        ),
        (
            "bundle-two-cameras",
            Decoder::FrameBundle,
            "bad_shape",
            "2 images for 3 cameras",
            codec::encode(&FrameBundle {
                images: bundle.images[..2].to_vec(),
                ..bundle.clone()
            }),
        ),
        (
            "bundle-no-image",
            Decoder::FrameBundle,
            "bad_shape",
            "every image empty",
            codec::encode(&FrameBundle {
                images: vec![serde_bytes::Bytes::new(&[]); 3],
                ..bundle.clone()
            }),
        ),
        (
            "bundle-expert-out-of-range",
            Decoder::FrameBundle,
            "mismatch",
            "expert steering 3e38 for a range of [-1, 1]",
            codec::encode(&FrameBundle {
                expert_action: vec![3e38],
                ..bundle.clone()
            }),
        ),
        (
            "bundle-expert-length",
            Decoder::FrameBundle,
            "bad_shape",
            "2 expert values for 1 action",
            codec::encode(&FrameBundle {
                expert_action: vec![0.1, 0.2],
                ..bundle.clone()
            }),
        ),
        (
            "bundle-progress",
            Decoder::FrameBundle,
            "mismatch",
            "progress 7 outside [0, 1]",
            codec::encode(&FrameBundle {
                state: VehicleState {
                    progress: 7.0,
                    ..bundle.state
                },
                ..bundle.clone()
            }),
        ),
        (
            "bundle-nan-state",
            Decoder::FrameBundle,
            "non_finite",
            "NaN speed",
            codec::encode(&FrameBundle {
                state: VehicleState {
                    speed: f32::NAN,
                    ..bundle.state
                },
                ..bundle.clone()
            }),
        ),
        (
            "bundle-png-declared",
            Decoder::FrameBundle,
            "mismatch",
            "PNG where SimInfo declares RGB8",
            codec::encode(&FrameBundle {
                image: ImageSpec {
                    encoding: ImageEncoding::Png,
                    ..bundle.image
                },
                ..bundle.clone()
            }),
        ),
        (
            "control-valid",
            Decoder::Control,
            "ok",
            "a valid reset",
            codec::encode(&reset),
        ),
        (
            "control-unknown-command",
            Decoder::Control,
            "malformed",
            "command \"fly\"",
            value(map(vec![
                ("version", V::Integer(SCHEMA_VERSION as i128)),
                ("command", V::Text("fly".into())),
            ])),
        ),
        (
            "control-nan-speed",
            Decoder::Control,
            "non_finite",
            "reset speed NaN",
            reset_with("speed", f(f64::NAN)),
        ),
        (
            "control-too-many-cameras",
            Decoder::Control,
            "malformed",
            "65 camera names (the cap is 64)",
            reset_with("cameras", V::Array(names)),
        ),
        (
            "control-max-steps-over-cap",
            Decoder::Control,
            "bad_shape",
            "max_steps 10,000,001 (the cap is 10,000,000)",
            reset_with("max_steps", V::Integer(MAX_EPISODE_STEPS as i128 + 1)),
        ),
        (
            "control-seed-text",
            Decoder::Control,
            "malformed",
            "seed is text",
            reset_with("seed", V::Text("abc".into())),
        ),
        (
            "info-no-cameras",
            Decoder::SimInfo,
            "bad_shape",
            "a simulator without cameras",
            codec::encode(&SimInfo {
                cameras: vec![],
                ..sample_info()
            }),
        ),
        (
            "info-zero-dt",
            Decoder::SimInfo,
            "bad_shape",
            "episode.dt 0",
            {
                let mut i = sample_info();
                i.episode.dt = 0.0;
                codec::encode(&i)
            },
        ),
        (
            "param-nan",
            Decoder::ParamRequest,
            "non_finite",
            "setting a float parameter to NaN",
            codec::encode(&ParamRequest {
                version: SCHEMA_VERSION,
                value: Some(ParamValue::Float(f64::NAN)),
            }),
        ),
    ];
    cases
        .into_iter()
        .map(|(name, decoder, expect, why, bytes)| {
            let pad_to = (name == "oversized").then_some(codec::DEFAULT_MAX_MESSAGE + 1);
            (
                CorpusCase {
                    name: name.into(),
                    decoder,
                    expect: expect.into(),
                    why: why.into(),
                    pad_to,
                },
                bytes,
            )
        })
        .collect()
}

/// What `decoder` makes of `bytes`: `"ok"` or the reject kind's name (`"invariant: …"` for an
/// accepted message that breaks an invariant).
pub fn verdict(decoder: Decoder, bytes: &[u8]) -> String {
    match decoder.check(bytes, &sample_info()) {
        Ok(()) => "ok".into(),
        Err(Ok(k)) => k.as_str().into(),
        Err(Err(why)) => format!("invariant: {why}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn corpus_dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("corpus")
    }

    #[test]
    fn seeds_are_accepted_by_their_decoder() {
        let seeds = seeds();
        let ok = |d: Decoder, i: usize| d.check(&seeds[i], &sample_info()).is_ok();
        assert!(ok(Decoder::FrameBundle, 0));
        assert!(ok(Decoder::SimInfo, 1));
        assert!(ok(Decoder::Control, 3));
        assert!(ok(Decoder::Action, 4));
        assert!(ok(Decoder::Control, 5) && ok(Decoder::Control, 6));
        assert!(ok(Decoder::ParamRequest, 7));
    }

    #[test]
    fn every_corpus_case_gets_its_verdict() {
        for (case, bytes) in corpus() {
            let got = verdict(case.decoder, &case.message(&bytes));
            assert_eq!(got, case.expect, "{}: {}", case.name, case.why);
        }
    }

    /// The files in `bridge/corpus/` are what [`corpus`] says (the Python suite reads them).
    /// `EQUIBRIDGE_BLESS=1 cargo test -p equibridge-bridge corpus` rewrites them.
    #[test]
    fn corpus_files_are_current() {
        let dir = corpus_dir();
        let cases = corpus();
        if std::env::var_os("EQUIBRIDGE_BLESS").is_some() {
            std::fs::create_dir_all(&dir).unwrap();
            for (case, bytes) in &cases {
                std::fs::write(dir.join(format!("{}.cbor", case.name)), bytes).unwrap();
            }
            let manifest: Vec<&CorpusCase> = cases.iter().map(|(c, _)| c).collect();
            let text = serde_json::to_string_pretty(&manifest).unwrap();
            std::fs::write(dir.join("manifest.json"), text + "\n").unwrap();
        }
        let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
        let manifest: Vec<CorpusCase> = serde_json::from_str(&text).unwrap();
        assert_eq!(manifest.len(), cases.len(), "run with EQUIBRIDGE_BLESS=1");
        for ((want, bytes), got) in cases.iter().zip(&manifest) {
            assert_eq!(want, got, "run with EQUIBRIDGE_BLESS=1");
            let stored = std::fs::read(dir.join(format!("{}.cbor", got.name))).unwrap();
            assert_eq!(&stored, bytes, "{}: run with EQUIBRIDGE_BLESS=1", got.name);
            assert_eq!(
                verdict(got.decoder, &got.message(&stored)),
                got.expect,
                "{}",
                got.name
            );
        }
    }

    /// A bounded campaign: no decoder panics, and nothing accepted breaks an invariant.
    #[test]
    fn a_mutation_campaign_finds_no_failure() {
        let mut c = Campaign::new(7);
        c.run(100_000);
        let s = c.stats();
        assert!(
            s.failures.is_empty(),
            "{:#?}",
            &s.failures[..s.failures.len().min(3)]
        );
        // The campaign reaches every reject kind but the size cap and accepts some mutants,
        // or it is not exploring.
        for (kind, n) in &s.rejected {
            assert!(*kind == "oversized" || *n > 0, "no {kind} reject: {s:?}");
        }
        assert!(s.accepted.iter().all(|(_, n)| *n > 0), "{:?}", s.accepted);
    }

    #[test]
    fn campaigns_are_reproducible() {
        let mut a = Campaign::new(3);
        let mut b = Campaign::new(3);
        for _ in 0..100 {
            assert_eq!(a.next_message(), b.next_message());
        }
    }
}
