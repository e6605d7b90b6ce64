//! The bridge benchmark: how much the protocol costs on top of Zenoh itself.
//!
//! In one run, between two sessions on loopback: (a) raw puts of an opaque 118,800-byte
//! payload (a 3-camera 66×200 RGB bundle), (a') the same with the subscriber making the
//! payload contiguous, (b) `FrameBundle` encode → publish → receive → validated borrowed decode
//! of the same images; msgs/s, MB/s and the ratio b/a; and the frame → action round trip.
//! It prints figures and asserts nothing about time.

use crate::codec::{self, Limits};
use crate::error::BridgeError;
use crate::keys::{KeySpace, NodeId, SimKey};
use crate::pubsub::{self, Stream};
use crate::session::{free_tcp_port, ZenohArgs};
use crate::wire::*;
use std::borrow::Cow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Session;

/// What to run.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    /// Messages per throughput run.
    pub messages: u64,
    /// Round trips for the latency run.
    pub round_trips: usize,
    /// Image size per camera (height, width) and camera count.
    pub height: u32,
    pub width: u32,
    pub cameras: usize,
    /// Let Zenoh move large payloads through shared memory (both sessions are on one host).
    pub shared_memory: bool,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig {
            messages: 5000,
            round_trips: 2000,
            height: 66,
            width: 200,
            cameras: 3,
            shared_memory: false,
        }
    }
}

/// One throughput row.
#[derive(Clone, Debug)]
pub struct Throughput {
    pub name: &'static str,
    pub payload_bytes: usize,
    pub received: u64,
    pub msgs_per_s: f64,
    pub mb_per_s: f64,
}

/// Everything the benchmark measured.
#[derive(Clone, Debug)]
pub struct BenchReport {
    pub transport: &'static str,
    pub raw: Throughput,
    pub raw_contiguous: Throughput,
    pub bundle: Throughput,
    pub rtt_p50_ms: f64,
    pub rtt_p99_ms: f64,
}

impl BenchReport {
    /// The target ratio: FrameBundle throughput over raw opaque puts.
    pub fn ratio(&self) -> f64 {
        self.bundle.msgs_per_s / self.raw.msgs_per_s
    }
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bridge benchmark, two sessions on loopback, transport: {}",
            self.transport
        )?;
        writeln!(f, "| run | payload B | received | msgs/s | MB/s |")?;
        writeln!(f, "|---|---|---|---|---|")?;
        for t in [&self.raw, &self.raw_contiguous, &self.bundle] {
            writeln!(
                f,
                "| {} | {} | {} | {:.0} | {:.0} |",
                t.name, t.payload_bytes, t.received, t.msgs_per_s, t.mb_per_s
            )?;
        }
        writeln!(
            f,
            "ratio b/a (FrameBundle vs raw put): {:.2}; vs raw with contiguous copy: {:.2}",
            self.ratio(),
            self.bundle.msgs_per_s / self.raw_contiguous.msgs_per_s
        )?;
        write!(
            f,
            "round trip frame bundle -> action: p50 {:.3} ms, p99 {:.3} ms",
            self.rtt_p50_ms, self.rtt_p99_ms
        )
    }
}

async fn open_pair(prefix: &str, shm: bool) -> Result<(Session, Session), BridgeError> {
    let port = free_tcp_port().map_err(|e| BridgeError::Config(e.to_string()))?;
    let shm_cfg = format!("transport/shared_memory/enabled:{shm}");
    let mut a = ZenohArgs::loopback(prefix, Some(port), &[]);
    a.cfg.push(shm_cfg.clone());
    let mut b = ZenohArgs::loopback(prefix, None, &[port]);
    b.cfg.push(shm_cfg);
    Ok((a.open().await?, b.open().await?))
}

/// Publishes `n` payloads made by `make` as fast as Zenoh accepts them (BLOCK, so nothing is
/// lost and the figure is the sustained rate), timing until the subscriber saw them all.
async fn throughput(
    name: &'static str,
    tx: &Session,
    rx: &Session,
    key: &str,
    n: u64,
    on_sample: impl Fn(&zenoh::sample::Sample) -> bool + Send + Sync + 'static,
    make: impl Fn(u64) -> Vec<u8>,
) -> Result<Throughput, BridgeError> {
    let got = Arc::new(AtomicU64::new(0));
    let bad = Arc::new(AtomicU64::new(0));
    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<Instant>();
    let done_tx = std::sync::Mutex::new(Some(done_tx));
    let (g, b) = (got.clone(), bad.clone());
    let _sub = rx
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            if !on_sample(&s) {
                b.fetch_add(1, Ordering::Relaxed);
            }
            if g.fetch_add(1, Ordering::Relaxed) + 1 == n {
                if let Some(t) = done_tx.lock().ok().and_then(|mut d| d.take()) {
                    let _ = t.send(Instant::now());
                }
            }
        })
        .await
        .map_err(BridgeError::zenoh)?;
    let publisher = tx
        .declare_publisher(key.to_string())
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(BridgeError::zenoh)?;
    pubsub::wait_matching(&publisher, Duration::from_secs(5)).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    let size = make(0).len();
    let t0 = Instant::now();
    for i in 0..n {
        publisher.put(make(i)).await.map_err(BridgeError::zenoh)?;
    }
    let end = tokio::time::timeout(Duration::from_secs(60), done_rx)
        .await
        .ok()
        .and_then(|r| r.ok())
        .unwrap_or_else(Instant::now);
    let secs = end.duration_since(t0).as_secs_f64().max(1e-9);
    let received = got.load(Ordering::Relaxed);
    if bad.load(Ordering::Relaxed) > 0 {
        return Err(BridgeError::Config(format!(
            "{name}: {} payloads failed to decode",
            bad.load(Ordering::Relaxed)
        )));
    }
    Ok(Throughput {
        name,
        payload_bytes: size,
        received,
        msgs_per_s: received as f64 / secs,
        mb_per_s: received as f64 * size as f64 / secs / 1e6,
    })
}

fn bundle<'a>(images: &'a [Vec<u8>], spec: ImageSpec, step: u64) -> FrameBundle<'a> {
    FrameBundle {
        version: SCHEMA_VERSION,
        sim_id: Cow::Borrowed("bench"),
        episode: 1,
        step,
        sim_time: step as f64 * 0.1,
        image: spec,
        images: images.iter().map(|v| serde_bytes::Bytes::new(v)).collect(),
        expert_action: vec![0.1],
        applied_action: vec![0.1],
        driver: Driver::Policy,
        state: VehicleState::default(),
        done: false,
        route: None,
    }
}

/// Round trips of `n` bundles (after 50 to warm up): one goes out from `a`, `b` decodes it
/// and answers with an action; milliseconds each.
async fn round_trips(
    a: &zenoh::Session,
    b: &zenoh::Session,
    ks: &KeySpace,
    id: &NodeId,
    images: &[Vec<u8>],
    spec: ImageSpec,
    n: usize,
) -> Result<Vec<f64>, BridgeError> {
    // Round trip: a bundle goes out, the other side decodes it and answers with an action.
    let action_key = ks.sim(id, SimKey::Action);
    let frames_key = ks.sim(id, SimKey::Frames);
    let responder_pub = pubsub::publisher(b, action_key.clone(), Stream::Actions).await?;
    let mut frames_in = pubsub::subscribe_bounded(b, frames_key.clone(), 8).await?;
    let responder = tokio::spawn(async move {
        while let Some(r) = frames_in.rx.recv().await {
            let bytes = r.bytes();
            if let Ok(fb) =
                codec::decode_frame_bundle(&bytes, Some("bench"), None, &Limits::default())
            {
                let a = Action {
                    version: SCHEMA_VERSION,
                    sim_id: "bench".into(),
                    episode: fb.episode,
                    step: fb.step,
                    values: vec![0.0],
                };
                if responder_pub.put(codec::encode(&a)).await.is_err() {
                    break;
                }
            }
        }
    });
    let mut actions = pubsub::subscribe_bounded(a, action_key, 8).await?;
    let frames_pub = pubsub::publisher(a, frames_key, Stream::Frames).await?;
    pubsub::wait_matching(&frames_pub, Duration::from_secs(5)).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut rtts = Vec::with_capacity(n);
    for step in 0..(n.max(1) as u64 + 50) {
        let fb = bundle(images, spec, step);
        let t0 = Instant::now();
        frames_pub
            .put(codec::encode(&fb))
            .await
            .map_err(BridgeError::zenoh)?;
        loop {
            match tokio::time::timeout(Duration::from_secs(2), actions.rx.recv()).await {
                Ok(Some(r)) => {
                    let act = codec::decode_action(
                        &r.bytes(),
                        Some("bench"),
                        Some(1),
                        &Limits::default(),
                    )?;
                    if act.step == step {
                        break;
                    }
                }
                _ => {
                    return Err(BridgeError::Timeout {
                        key: "bench round trip".into(),
                        timeout_ms: 2000,
                    })
                }
            }
        }
        if step >= 50 {
            rtts.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    responder.abort();
    Ok(rtts)
}

/// Runs the whole benchmark.
pub async fn run(cfg: &BenchConfig) -> Result<BenchReport, BridgeError> {
    let prefix = format!("bench-{}/v1", std::process::id());
    let ks = KeySpace::new(&prefix)?;
    let (a, b) = open_pair(&prefix, cfg.shared_memory).await?;
    let id = NodeId::new("bench")?;
    let spec = ImageSpec {
        width: cfg.width,
        height: cfg.height,
        encoding: ImageEncoding::Rgb8,
    };
    let images: Vec<Vec<u8>> = (0..cfg.cameras)
        .map(|c| {
            (0..spec.rgb8_len())
                .map(|i| (i * 7 + c * 13) as u8)
                .collect()
        })
        .collect();
    let raw_len: usize = images.iter().map(|i| i.len()).sum();
    let raw_payload: Vec<u8> = images.concat();
    let n = cfg.messages;

    let raw = throughput(
        "(a) raw put, opaque payload",
        &a,
        &b,
        &format!("{prefix}/raw"),
        n,
        |s| !s.payload().is_empty(),
        |_| raw_payload.clone(),
    )
    .await?;
    let raw_contiguous = throughput(
        "(a') raw put, subscriber copies contiguous",
        &a,
        &b,
        &format!("{prefix}/rawc"),
        n,
        move |s| s.payload().to_bytes().len() == raw_len,
        |_| raw_payload.clone(),
    )
    .await?;
    let n_cams = cfg.cameras;
    let frames_key = ks.sim(&id, SimKey::Frames);
    let bundle_run = throughput(
        "(b) FrameBundle encode, publish, decode",
        &a,
        &b,
        &frames_key,
        n,
        move |s| {
            let bytes = s.payload().to_bytes();
            codec::decode_frame_bundle(&bytes, Some("bench"), Some(n_cams), &Limits::default())
                .is_ok()
        },
        |i| {
            let fb = bundle(&images, spec, i);
            let mut buf = Vec::with_capacity(codec::frame_capacity_hint(&fb));
            codec::encode_into(&fb, &mut buf);
            buf
        },
    )
    .await?;

    let mut rtts = round_trips(&a, &b, &ks, &id, &images, spec, cfg.round_trips).await?;
    rtts.sort_by(f64::total_cmp);
    let pct = |p: f64| rtts[((rtts.len() as f64 - 1.0) * p).round() as usize];
    let report = BenchReport {
        transport: if cfg.shared_memory {
            "shared memory"
        } else {
            "TCP"
        },
        raw,
        raw_contiguous,
        bundle: bundle_run,
        rtt_p50_ms: pct(0.5),
        rtt_p99_ms: pct(0.99),
    };
    let _ = a.close().await;
    let _ = b.close().await;
    Ok(report)
}
