//! Simulators that misbehave on purpose, over a real Zenoh session, for the fault tests: each
//! speaks the protocol well enough to be discovered and given episodes, then breaks one rule.

use bridge::codec;
use bridge::discovery;
use bridge::pubsub::{self, Stream};
use bridge::query::reply_ok;
use bridge::wire::*;
use bridge::{KeySpace, NodeId, Role, SimKey};
use std::borrow::Cow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Session;

/// The rule a rogue breaks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// Declares PNG images and sends bytes that are not PNG.
    PngGarbage,
    /// An expert action of 3e38 for a steering range of [-1, 1].
    ExtremeExpert,
    /// Two expert values for its one declared action.
    ExpertLength,
    /// `done` at step 5 of a longer episode, the route barely started.
    ForgedDone,
    /// 1×1 images while its `SimInfo` declares the rig's size.
    TinyImage,
    /// Valid bundles, but a rig of two cameras.
    WrongRig,
    /// Never answers a reset.
    SilentControl,
    /// A valid simulator whose only theme is `day` (as highway-env's): it can run no episode
    /// of a rural/urban run.
    OtherThemes,
    /// Every bundle run through the fuzzer's mutator (`bridge::fuzz`) before it is sent.
    Mutant,
    /// Bundles of 48 MiB, over the protocol's 32 MiB cap (Zenoh drops them on arrival).
    Oversized,
}

/// A ground simulator description like the built-in one's (3 cameras, one steering action).
pub fn ground_info(id: &str, fault: Fault, width: u32, height: u32) -> SimInfo {
    let mut cams: Vec<(&str, f32, f32)> = vec![
        ("left", 0.25, 0.0633),
        ("center", 0.0, 0.0),
        ("right", -0.25, -0.0633),
    ];
    if fault == Fault::WrongRig {
        cams.remove(0);
    }
    SimInfo {
        version: SCHEMA_VERSION,
        sim_id: id.into(),
        family: Family::Ground,
        simulator: format!("rogue-{fault:?}"),
        cameras: cams
            .into_iter()
            .map(|(name, y, c)| CameraInfo {
                name: name.into(),
                pose: Pose {
                    position: [1.2, y, 1.4],
                    yaw: 0.0,
                    pitch: 0.105,
                    roll: 0.0,
                },
                hfov_deg: 65.0,
                label_correction: vec![c],
            })
            .collect(),
        image: ImageSpec {
            width,
            height,
            encoding: if fault == Fault::PngGarbage {
                ImageEncoding::Png
            } else {
                ImageEncoding::Rgb8
            },
        },
        actions: vec![ActionSpec {
            name: "steering".into(),
            unit: "normalized".into(),
            min: -1.0,
            max: 1.0,
        }],
        episode: EpisodeInfo {
            dt: 0.1,
            max_steps: 1000,
            lockstep: false,
            action_deadline_ms: 200,
            takeover_s: 6.0,
            themes: if fault == Fault::OtherThemes {
                vec!["day".into()]
            } else {
                vec!["rural".into(), "urban".into()]
            },
        },
    }
}

/// A running rogue; it stops when dropped (its tasks end with the session's declarations).
pub struct Rogue {
    tasks: Vec<tokio::task::JoinHandle<()>>,
    _actions: pubsub::BoundedSubscriber,
    _token: zenoh::liveliness::LivelinessToken,
    /// Resets it received.
    pub resets: Arc<AtomicU64>,
    /// Its own Zenoh session, as a simulator process has: on a session shared with other
    /// rogues the 48 MiB bundles filled the transmit queue their droppable frames went
    /// through, and a rogue's whole short episode could be dropped there (CI on 2026-12-22:
    /// the forged-done rogue was quarantined as unresponsive instead of invalid). Declared
    /// last, so it closes after everything declared on it.
    _session: Session,
}

impl Drop for Rogue {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

/// One bundle of step `step` that breaks `fault` where it should.
fn bundle_bytes(info: &SimInfo, fault: Fault, episode: u64, step: u64, done: bool) -> Vec<u8> {
    let n = info.cameras.len();
    let (w, h) = match fault {
        Fault::TinyImage => (1, 1),
        _ => (info.image.width, info.image.height),
    };
    let img: Vec<u8> = match fault {
        Fault::PngGarbage => vec![0x89, b'P', b'N', b'G', 0, 1, 2, 3, 4, 5],
        _ => (0..(w * h * 3) as usize)
            .map(|k| ((k as u64 * 31 + step * 7) % 251) as u8)
            .collect(),
    };
    let b = FrameBundle {
        version: SCHEMA_VERSION,
        sim_id: Cow::Borrowed(&info.sim_id),
        episode,
        step,
        sim_time: step as f64 * 0.1,
        image: ImageSpec {
            width: w,
            height: h,
            encoding: info.image.encoding,
        },
        images: vec![serde_bytes::Bytes::new(&img); n],
        expert_action: match fault {
            Fault::ExtremeExpert => vec![3e38],
            Fault::ExpertLength => vec![0.1, 0.2],
            _ => vec![0.05],
        },
        applied_action: if step == 0 { vec![] } else { vec![0.05] },
        driver: Driver::Expert,
        state: VehicleState {
            position: [step as f32, 0.0, 0.0],
            speed: 8.0,
            progress: (step as f32 / 1000.0).min(1.0),
            ..Default::default()
        },
        done,
        route: None,
    };
    codec::encode(&b)
}

/// Starts a rogue simulator `id` on a session of its own opened with `zenoh`: info and
/// control queryables, a frame publisher, then its liveliness token, as a real simulator
/// declares them.
pub async fn start(zenoh: &bridge::ZenohArgs, ks: &KeySpace, id: &str, fault: Fault) -> Rogue {
    let own = zenoh.open().await.unwrap();
    let session = &own;
    let node = NodeId::new(id).unwrap();
    let info = ground_info(id, fault, 96, 32);
    let info_q = session
        .declare_queryable(ks.sim(&node, SimKey::Info))
        .await
        .unwrap();
    let control_q = session
        .declare_queryable(ks.sim(&node, SimKey::Control))
        .await
        .unwrap();
    let frames = pubsub::publisher(session, ks.sim(&node, SimKey::Frames), Stream::Frames)
        .await
        .unwrap();
    // Declared as the protocol asks (the learner waits for it before a first reset); the
    // actions themselves are ignored: each rogue breaks one rule, not this one.
    let actions = pubsub::subscribe_bounded(session, ks.sim(&node, SimKey::Action), 64)
        .await
        .unwrap();
    let resets = Arc::new(AtomicU64::new(0));
    let mut tasks = Vec::new();
    let info_key = ks.sim(&node, SimKey::Info);
    let i2 = info.clone();
    tasks.push(tokio::spawn(async move {
        while let Ok(q) = info_q.recv_async().await {
            reply_ok(&q, &info_key, codec::encode(&i2)).await;
        }
    }));
    let control_key = ks.sim(&node, SimKey::Control);
    let r2 = resets.clone();
    let running: Arc<Mutex<Option<tokio::task::JoinHandle<()>>>> = Arc::default();
    let frames = Arc::new(frames);
    tasks.push(tokio::spawn(async move {
        // Held, unanswered, by the silent rogue: the learner's deadline must expire.
        let mut held = Vec::new();
        while let Ok(q) = control_q.recv_async().await {
            let episode = r2.fetch_add(1, Ordering::SeqCst) + 1;
            if fault == Fault::SilentControl {
                held.push(q);
                continue;
            }
            let Some(bytes) = q.payload().map(|p| p.to_bytes().into_owned()) else {
                continue;
            };
            let Ok(req) = codec::decode_control_request(&bytes, &Default::default()) else {
                continue;
            };
            let ControlCommand::Reset(reset) = req.command else {
                continue;
            };
            let reply = ControlReply {
                version: SCHEMA_VERSION,
                episode,
            };
            reply_ok(&q, &control_key, codec::encode(&reply)).await;
            let max = reset.max_steps.unwrap_or(100) as u64;
            let (info, frames) = (info.clone(), frames.clone());
            // A reset replaces the running episode, as in a real simulator.
            let task = tokio::spawn(async move {
                if fault == Fault::Oversized {
                    for _ in 0..8 {
                        let _ = frames.put(vec![0xa0; 48 << 20]).await;
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                    return;
                }
                // Seeded per episode, so the mutants are the same on every run.
                let mut mutator = bridge::fuzz::Mutator::new(episode);
                for step in 0..=max {
                    let done = step == max || (fault == Fault::ForgedDone && step == 5);
                    let mut b = bundle_bytes(&info, fault, episode, step, done);
                    if fault == Fault::Mutant {
                        b = mutator.mutate(&b, &[]);
                    }
                    let _ = frames.put(b).await;
                    if done {
                        break;
                    }
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
            });
            if let Some(old) = running.lock().unwrap().replace(task) {
                old.abort();
            }
        }
    }));
    let token = discovery::announce(session, ks, Role::Sim, &node)
        .await
        .unwrap();
    Rogue {
        tasks,
        _actions: actions,
        _token: token,
        resets,
        _session: own,
    }
}

/// Liveliness tokens of simulators that do not exist (no info queryable behind them).
pub async fn bogus_tokens(
    session: &Session,
    ks: &KeySpace,
    n: usize,
) -> Vec<zenoh::liveliness::LivelinessToken> {
    let mut v = Vec::new();
    for k in 0..n {
        let id = NodeId::new(format!("bogus-{k}")).unwrap();
        v.push(
            discovery::announce(session, ks, Role::Sim, &id)
                .await
                .unwrap(),
        );
    }
    v
}

/// Forges bundles on simulator `victim`'s own frame key. Made before the victim starts, so
/// that its subscription sees the first episode; each `far_step` or `flood` is then one task
/// of its own (a forger that shares a task with another is starved while that one works, and
/// its forgeries arrive after their episode ended, where a learner ignores them unseen).
pub struct Forger {
    victim: String,
    sub: pubsub::BoundedSubscriber,
    publisher: zenoh::pubsub::Publisher<'static>,
}

impl Forger {
    pub async fn new(session: &Session, ks: &KeySpace, victim: &str) -> Self {
        let node = NodeId::new(victim).unwrap();
        let sub = pubsub::subscribe_bounded(session, ks.sim(&node, SimKey::Frames), 64)
            .await
            .unwrap();
        let publisher = pubsub::publisher(session, ks.sim(&node, SimKey::Frames), Stream::Frames)
            .await
            .unwrap();
        Self {
            victim: victim.to_string(),
            sub,
            publisher,
        }
    }

    /// After each of the victim's mid-episode frames (step 3 or later, not the last), publishes
    /// that frame again with each step `steps` gives, one at a time (encoded as it goes, so the
    /// first forgery follows the real frame at once), until `steps` says it is done (the
    /// second value).
    async fn forge(mut self, mut steps: impl FnMut() -> (Vec<u64>, bool)) {
        while let Some(r) = self.sub.rx.recv().await {
            let bytes = r.bytes();
            let Ok(b) =
                codec::decode_frame_bundle(&bytes, Some(&self.victim), None, &Default::default())
            else {
                continue;
            };
            if b.step < 3 || b.done {
                continue;
            }
            let (forged, more) = steps();
            for step in forged {
                let _ = self
                    .publisher
                    .put(codec::encode(&FrameBundle { step, ..b.clone() }))
                    .await;
            }
            if !more {
                return;
            }
        }
    }

    /// Bundles of the victim's running episode with step 2^63: one after each of its next 20
    /// mid-episode frames, so that some reach the learner while that episode still runs
    /// (frames are droppable, episodes end).
    pub async fn far_step(self) {
        let mut sent = 0;
        self.forge(|| {
            sent += 1;
            (vec![1 << 63], sent < 20)
        })
        .await
    }

    /// Once the victim sends a mid-episode frame, `n` copies of it whose steps rise from 2^32
    /// (beyond any episode's end): a learner must reject them all and hold none of them.
    pub async fn flood(self, n: u64) {
        self.forge(|| (((1 << 32)..(1 << 32) + n).collect(), false))
            .await
    }
}
