//! Two real Zenoh sessions on loopback: frames, actions, deadlines, parameters, liveliness.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use bridge::codec::{self, Limits, RejectKind};
use bridge::discovery::{self, DiscoveryEvent};
use bridge::params::{self, ParamStore};
use bridge::pubsub::{self, Stream};
use bridge::query;
use bridge::rejects::Rejects;
use bridge::session::free_tcp_port;
use bridge::wire::*;
use bridge::{BridgeError, KeySpace, NodeId, Role, SimKey, ZenohArgs};
use std::borrow::Cow;
use std::time::Duration;
use zenoh::Session;

async fn pair(prefix: &str) -> (Session, Session, KeySpace) {
    let port = free_tcp_port().unwrap();
    let a = ZenohArgs::loopback(prefix, Some(port), &[])
        .open()
        .await
        .unwrap();
    let b = ZenohArgs::loopback(prefix, None, &[port])
        .open()
        .await
        .unwrap();
    (a, b, KeySpace::new(prefix).unwrap())
}

fn unique_prefix(name: &str) -> String {
    format!("test-{name}-{}/v1", std::process::id())
}

/// Polls `check` every 20 ms until it holds (a route forming, a declaration arriving), for up to
/// 10 s, instead of sleeping a fixed time that a loaded machine may not honour.
async fn poll_until<F, Fut>(what: &str, mut check: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let t0 = std::time::Instant::now();
    while !check().await {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "{what}: not within 10 s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_and_actions_cross_sessions() {
    let (sim, learner, ks) = pair(&unique_prefix("frames")).await;
    let id = NodeId::new("g0").unwrap();
    let mut frames = pubsub::subscribe_bounded(&learner, ks.all_sims(SimKey::Frames), 64)
        .await
        .unwrap();
    let mut actions = pubsub::subscribe_bounded(&sim, ks.sim(&id, SimKey::Action), 64)
        .await
        .unwrap();
    let fpub = pubsub::publisher(&sim, ks.sim(&id, SimKey::Frames), Stream::Frames)
        .await
        .unwrap();
    let apub = pubsub::publisher(&learner, ks.sim(&id, SimKey::Action), Stream::Actions)
        .await
        .unwrap();
    assert!(pubsub::wait_matching(&fpub, Duration::from_secs(5)).await);
    assert!(pubsub::wait_matching(&apub, Duration::from_secs(5)).await);

    let imgs: Vec<Vec<u8>> = (0..3u8).map(|c| vec![c; 66 * 200 * 3]).collect();
    let rejects = Rejects::default();
    for step in 0..10u64 {
        let b = FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: Cow::Borrowed("g0"),
            episode: 1,
            step,
            sim_time: step as f64 * 0.1,
            image: ImageSpec {
                width: 200,
                height: 66,
                encoding: ImageEncoding::Rgb8,
            },
            images: imgs.iter().map(|v| serde_bytes::Bytes::new(v)).collect(),
            expert_action: vec![0.1],
            applied_action: vec![],
            driver: Driver::Expert,
            state: VehicleState::default(),
            done: false,
            route: None,
        };
        fpub.put(codec::encode(&b)).await.unwrap();
        let r = tokio::time::timeout(Duration::from_secs(5), frames.rx.recv())
            .await
            .unwrap()
            .unwrap();
        let bytes = r.bytes();
        let Some(bridge::keys::ParsedKey::Sim(from, SimKey::Frames)) = ks.parse(&r.key) else {
            panic!("unexpected key {}", r.key)
        };
        let got =
            codec::decode_frame_bundle(&bytes, Some(from.as_str()), Some(3), &Limits::default())
                .unwrap();
        assert_eq!(got.step, step);
        assert_eq!(got.images[2][0], 2);
        let a = Action {
            version: SCHEMA_VERSION,
            sim_id: "g0".into(),
            episode: 1,
            step,
            values: vec![-0.5],
        };
        apub.put(codec::encode(&a)).await.unwrap();
        let r = tokio::time::timeout(Duration::from_secs(5), actions.rx.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(
            codec::decode_action(&r.bytes(), Some("g0"), Some(1), &Limits::default()).unwrap(),
            a
        );
    }

    // Bad bytes really sent over Zenoh are rejected and counted; the receiver goes on.
    let mut nan = Action {
        version: SCHEMA_VERSION,
        sim_id: "g0".into(),
        episode: 1,
        step: 11,
        values: vec![f32::NAN],
    };
    let bad_payloads = vec![
        b"\x00\x01garbage".to_vec(),
        codec::encode(&Action {
            version: 7,
            ..nan.clone()
        }),
        codec::encode(&nan),
        codec::encode(&Action {
            sim_id: "g9".into(),
            ..nan.clone()
        }),
    ];
    for p in bad_payloads {
        apub.put(p).await.unwrap();
        let r = tokio::time::timeout(Duration::from_secs(5), actions.rx.recv())
            .await
            .unwrap()
            .unwrap();
        let err =
            codec::decode_action(&r.bytes(), Some("g0"), Some(1), &Limits::default()).unwrap_err();
        rejects.record(&r.key, &err);
    }
    assert_eq!(rejects.count(RejectKind::Malformed), 1);
    assert_eq!(rejects.count(RejectKind::UnknownVersion), 1);
    assert_eq!(rejects.count(RejectKind::NonFinite), 1);
    assert_eq!(
        rejects.count(RejectKind::NonFinite) + rejects.count(RejectKind::IdMismatch),
        2
    );
    nan.values = vec![0.0];
    apub.put(codec::encode(&nan)).await.unwrap();
    let r = tokio::time::timeout(Duration::from_secs(5), actions.rx.recv())
        .await
        .unwrap()
        .unwrap();
    assert!(codec::decode_action(&r.bytes(), Some("g0"), Some(1), &Limits::default()).is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn query_deadline_passes_with_timeout_error() {
    let (a, b, ks) = pair(&unique_prefix("deadline")).await;
    let id = NodeId::new("slow").unwrap();
    let key = ks.sim(&id, SimKey::Control);
    let q = a.declare_queryable(key.clone()).await.unwrap();
    // Hold queries without answering them.
    let holder = tokio::spawn(async move {
        let mut held = Vec::new();
        while let Ok(query) = q.recv_async().await {
            held.push(query);
        }
    });
    // Declarations from one session reach the other in order: once a probe declared after the
    // held queryable answers, the held one is routed too.
    let probe_key = ks.sim(&NodeId::new("probe").unwrap(), SimKey::Info);
    let probe = a.declare_queryable(probe_key.clone()).await.unwrap();
    let answer = tokio::spawn(async move {
        while let Ok(q) = probe.recv_async().await {
            query::reply_ok(&q, q.key_expr().as_str(), vec![1]).await;
        }
    });
    poll_until("the probe answers", || async {
        query::query_one(&b, &probe_key, None, Duration::from_millis(200))
            .await
            .is_ok()
    })
    .await;
    answer.abort();
    let t0 = std::time::Instant::now();
    let err = query::query_one(&b, &key, None, Duration::from_millis(300))
        .await
        .unwrap_err();
    assert!(matches!(err, BridgeError::Timeout { .. }), "{err}");
    assert!(t0.elapsed() >= Duration::from_millis(250));
    // Nobody serving a key is a different, immediate error.
    let err = query::query_one(&b, &ks.sim(&id, SimKey::Info), None, Duration::from_secs(2))
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            BridgeError::NoReply { .. } | BridgeError::Timeout { .. }
        ),
        "{err}"
    );
    holder.abort();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn parameters_get_set_and_invalid_set() {
    let (owner, user, ks) = pair(&unique_prefix("params")).await;
    let node = NodeId::new("learner").unwrap();
    let store = ParamStore::new();
    store
        .register_float("lr", 1e-4, 0.0, 1.0, "learning rate")
        .unwrap();
    store
        .register_int("batch_size", 64, 1, 4096, "batch")
        .unwrap();
    store
        .register_str("theme", "rural", &["rural", "urban"], "theme")
        .unwrap();
    let mut changes = store.subscribe();
    let _server = params::serve(&owner, &ks, &node, store.clone())
        .await
        .unwrap();
    let t = Duration::from_secs(3);
    poll_until("the parameters are reachable", || async {
        params::get(&user, &ks.param_selector("learner").unwrap(), t)
            .await
            .is_ok_and(|r| r.len() == 3)
    })
    .await;

    let all = params::get(&user, &ks.param_selector("learner").unwrap(), t)
        .await
        .unwrap();
    let names: Vec<_> = all.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["batch_size", "lr", "theme"]);
    let lr = params::get(&user, &ks.param_selector("*/lr").unwrap(), t)
        .await
        .unwrap();
    assert_eq!(lr[0].value, ParamValue::Float(1e-4));

    let r = params::set(&user, &ks, &node, "lr", ParamValue::Float(3e-4), t)
        .await
        .unwrap();
    assert_eq!(r.value, ParamValue::Float(3e-4));
    assert_eq!(store.get_f64("lr"), Some(3e-4));
    let c = tokio::time::timeout(t, changes.recv())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(c.name, "lr");

    for (name, value, code) in [
        ("lr", ParamValue::Float(5.0), "out_of_range"),
        ("batch_size", ParamValue::Str("big".into()), "type_mismatch"),
        ("theme", ParamValue::Str("moon".into()), "out_of_range"),
        ("nope", ParamValue::Int(1), "unknown_param"),
    ] {
        match params::set(&user, &ks, &node, name, value, t).await {
            Err(BridgeError::Remote {
                code: c, message, ..
            }) => {
                assert_eq!(c, code, "{name}: {message}");
                assert!(message.contains(name), "{message}");
            }
            other => panic!("{name}: expected an error, got {other:?}"),
        }
    }
    assert_eq!(store.get_f64("lr"), Some(3e-4));
    // Malformed request bytes get a bad_request error, and the server goes on.
    let key = ks.param(&node, "lr").unwrap();
    let err = query::query_one(&user, &key, Some(b"\xffjunk".to_vec()), t)
        .await
        .unwrap_err();
    assert!(
        matches!(err, BridgeError::Remote { ref code, .. } if code == "bad_request"),
        "{err}"
    );
    assert_eq!(params::get(&user, &key, t).await.unwrap().len(), 1);
    // A value sent to the read key is refused: sets have their own key, for access control.
    let req = ParamRequest {
        version: SCHEMA_VERSION,
        value: Some(ParamValue::Float(0.5)),
    };
    let err = query::query_one(&user, &key, Some(codec::encode(&req)), t)
        .await
        .unwrap_err();
    assert!(
        matches!(err, BridgeError::Remote { ref code, ref message, .. } if code == "bad_request" && message.contains("/set")),
        "{err}"
    );
    assert_eq!(store.get_f64("lr"), Some(3e-4));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn liveliness_join_and_leave() {
    let port = free_tcp_port().unwrap();
    let prefix = unique_prefix("alive");
    let learner = ZenohArgs::loopback(&prefix, Some(port), &[])
        .open()
        .await
        .unwrap();
    let ks = KeySpace::new(&prefix).unwrap();
    let mut events = discovery::watch_sims(&learner, &ks, Duration::from_secs(2))
        .await
        .unwrap();

    let sim = ZenohArgs::loopback(&prefix, None, &[port])
        .open()
        .await
        .unwrap();
    let id = NodeId::new("g7").unwrap();
    let info_q = sim
        .declare_queryable(ks.sim(&id, SimKey::Info))
        .await
        .unwrap();
    let ks2 = ks.clone();
    tokio::spawn(async move {
        while let Ok(q) = info_q.recv_async().await {
            let info = SimInfo {
                sim_id: "g7".into(),
                ..bridge::fuzz::sample_info()
            };
            query::reply_ok(
                &q,
                &ks2.sim(&NodeId::new("g7").unwrap(), SimKey::Info),
                codec::encode(&info),
            )
            .await;
        }
    });
    let _token = discovery::announce(&sim, &ks, Role::Sim, &id)
        .await
        .unwrap();
    match tokio::time::timeout(Duration::from_secs(10), events.recv())
        .await
        .unwrap()
        .unwrap()
    {
        DiscoveryEvent::Joined(info) => assert_eq!(info.sim_id, "g7"),
        e => panic!("expected a join, got {e:?}"),
    }
    sim.close().await.unwrap();
    match tokio::time::timeout(Duration::from_secs(10), events.recv())
        .await
        .unwrap()
        .unwrap()
    {
        DiscoveryEvent::Left(left) => assert_eq!(left, id),
        e => panic!("expected a leave, got {e:?}"),
    }
}

/// A client started before its router keeps trying and joins once the router listens.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_started_before_its_router_joins_when_it_appears() {
    let prefix = unique_prefix("late-router");
    let port = free_tcp_port().unwrap();
    let mut client = ZenohArgs::loopback(&prefix, None, &[port]);
    client.mode = Some("client".into());
    let joining = tokio::spawn(async move { client.open().await });
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert!(
        !joining.is_finished(),
        "the client gave up before the router came"
    );
    let mut router = ZenohArgs::loopback(&prefix, Some(port), &[]);
    router.mode = Some("router".into());
    let _router = router.open().await.unwrap();
    let client = tokio::time::timeout(Duration::from_secs(15), joining)
        .await
        .expect("client joined in time")
        .unwrap()
        .expect("client session");
    drop(client);

    // A connect timeout the user chose is kept: 0 is Zenoh's own "try once".
    let mut impatient = ZenohArgs::loopback(&prefix, None, &[free_tcp_port().unwrap()]);
    impatient.mode = Some("client".into());
    impatient.cfg = vec!["connect/timeout_ms:0".into()];
    let t0 = std::time::Instant::now();
    assert!(impatient.open().await.is_err());
    assert!(t0.elapsed() < Duration::from_secs(5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queues_are_bounded_in_bytes_and_oversized_samples_never_queue() {
    let (a, b, ks) = pair(&unique_prefix("bytes")).await;
    let id = NodeId::new("g0").unwrap();
    let mut sub = pubsub::subscribe_bounded(&b, ks.sim(&id, SimKey::Frames), 1024)
        .await
        .unwrap();
    // A blocking publisher, so every sample reaches the subscriber and only it can drop.
    let p = pubsub::publisher(&a, ks.sim(&id, SimKey::Frames), Stream::Actions)
        .await
        .unwrap();
    assert!(pubsub::wait_matching(&p, Duration::from_secs(5)).await);
    let big = vec![7u8; 30 << 20];
    let fit = pubsub::QUEUE_BYTES / big.len();
    for _ in 0..=fit {
        p.put(big.clone()).await.unwrap();
    }
    p.put(vec![1u8; codec::DEFAULT_MAX_MESSAGE + 1000])
        .await
        .unwrap();
    p.put(vec![2u8; 10]).await.unwrap();
    let t0 = std::time::Instant::now();
    while sub.rx.len() < fit + 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "samples did not arrive"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The one big sample over the byte budget and the one over the message cap were dropped.
    assert_eq!(sub.dropped(), 2);
    let mut sizes = Vec::new();
    while let Ok(r) = sub.rx.try_recv() {
        sizes.push(r.payload.len());
    }
    assert_eq!(sizes.len(), fit + 1);
    assert!(sizes[..fit].iter().all(|&n| n == big.len()) && sizes[fit] == 10);
    // Consumed samples give their bytes back.
    p.put(big.clone()).await.unwrap();
    let r = tokio::time::timeout(Duration::from_secs(30), sub.rx.recv())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(r.payload.len(), big.len());
    assert_eq!(sub.dropped(), 2);
}
