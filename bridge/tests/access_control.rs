//! The shipped `configs/zenoh/secure-router.json5` and `secure-client.json5`, as they are
//! (over TCP instead of TLS, and with this test's prefix, which the router applies to the
//! rules): every legitimate flow passes on both of its halves, a simulator can neither drive
//! another simulator nor set its parameters, and a tool reads parameters but cannot set them.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use bridge::params::{self, ParamStore};
use bridge::pubsub::{self, Stream};
use bridge::query::{query_one, reply_ok};
use bridge::session::free_tcp_port;
use bridge::wire::*;
use bridge::{codec, KeySpace, NodeId, SimKey, ZenohArgs};
use std::path::PathBuf;
use std::time::Duration;
use zenoh::Session;

fn zenoh_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh")
}

async fn router(prefix: &str, port: u16) -> Session {
    ZenohArgs {
        config: Some(zenoh_dir().join("secure-router.json5")),
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        no_multicast_scouting: true,
        prefix: prefix.into(),
        mode: None,
        ..Default::default()
    }
    .open()
    .await
    .expect("the secure router starts")
}

async fn client(prefix: &str, port: u16, user: &str) -> Session {
    ZenohArgs {
        config: Some(zenoh_dir().join("secure-client.json5")),
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        listen: vec![],
        cfg: vec![format!("transport/auth/usrpwd/user:\"{user}\"")],
        prefix: prefix.into(),
        mode: None,
        ..Default::default()
    }
    .open()
    .await
    .unwrap_or_else(|e| panic!("{user} connects: {e}"))
}

fn action(sim: &str, step: u64) -> Vec<u8> {
    codec::encode(&Action {
        version: SCHEMA_VERSION,
        sim_id: sim.into(),
        episode: 1,
        step,
        values: vec![0.5],
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn secure_configs_let_every_flow_through_and_block_the_rest() {
    let prefix = format!("acl-{}/v1", std::process::id());
    let ks = KeySpace::new(&prefix).unwrap();
    let port = free_tcp_port().unwrap();
    let _router = router(&prefix, port).await;
    let sim = client(&prefix, port, "sim").await;
    let learner = client(&prefix, port, "learner").await;
    let rogue = client(&prefix, port, "sim").await;
    let tool = client(&prefix, port, "tool").await;
    let g0 = NodeId::new("g0").unwrap();

    // Simulator g0: frames out, actions in, a control queryable, one parameter.
    let frames_pub = pubsub::publisher(&sim, ks.sim(&g0, SimKey::Frames), Stream::Frames)
        .await
        .unwrap();
    let mut actions = pubsub::subscribe_bounded(&sim, ks.sim(&g0, SimKey::Action), 64)
        .await
        .unwrap();
    let control = sim
        .declare_queryable(ks.sim(&g0, SimKey::Control))
        .await
        .unwrap();
    let control_key = ks.sim(&g0, SimKey::Control);
    let _control_task = tokio::spawn(async move {
        while let Ok(q) = control.recv_async().await {
            let reply = ControlReply {
                version: SCHEMA_VERSION,
                episode: 1,
            };
            reply_ok(&q, &control_key, codec::encode(&reply)).await;
        }
    });
    let store = ParamStore::new();
    store
        .register_float("speed", 8.0, 0.1, 60.0, "m/s")
        .unwrap();
    let _params = params::serve(&sim, &ks, &g0, store.clone()).await.unwrap();

    // The learner: frames in, actions out.
    let mut frames = pubsub::subscribe_bounded(&learner, ks.all_sims(SimKey::Frames), 64)
        .await
        .unwrap();
    let actions_pub = pubsub::publisher(&learner, ks.sim(&g0, SimKey::Action), Stream::Actions)
        .await
        .unwrap();
    let rogue_pub = pubsub::publisher(&rogue, ks.sim(&g0, SimKey::Action), Stream::Actions)
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let t = Duration::from_secs(3);

    // A frame reaches the learner (put in from a sim, put out to a learner).
    frames_pub.put(b"frame".to_vec()).await.unwrap();
    let got = tokio::time::timeout(t, frames.rx.recv())
        .await
        .expect("the frame passes the router")
        .unwrap();
    assert_eq!(&*got.bytes(), b"frame");

    // The rogue simulator's action on g0's key is dropped; the learner's arrives, alone.
    rogue_pub.put(action("g0", 99)).await.unwrap();
    actions_pub.put(action("g0", 1)).await.unwrap();
    let a = tokio::time::timeout(t, actions.rx.recv())
        .await
        .expect("the learner's action passes the router")
        .unwrap();
    let a = codec::decode_action(&a.bytes(), Some("g0"), Some(1), &Default::default()).unwrap();
    assert_eq!(a.step, 1, "the rogue's action came through");
    assert!(
        tokio::time::timeout(Duration::from_millis(700), actions.rx.recv())
            .await
            .is_err(),
        "a second action (the rogue's) reached the simulator"
    );

    // The learner queries and sets; the rogue's set never reaches the simulator.
    let req = ControlRequest {
        version: SCHEMA_VERSION,
        command: ControlCommand::Stop,
    };
    query_one(
        &learner,
        &ks.sim(&g0, SimKey::Control),
        Some(codec::encode(&req)),
        t,
    )
    .await
    .expect("the learner's control query is answered");
    params::set(&learner, &ks, &g0, "speed", ParamValue::Float(12.0), t)
        .await
        .expect("the learner's parameter set is applied");
    assert_eq!(store.get_f64("speed"), Some(12.0));
    let refused = params::set(&rogue, &ks, &g0, "speed", ParamValue::Float(50.0), t).await;
    assert!(refused.is_err(), "a simulator set another's parameter");
    let refused = query_one(
        &rogue,
        &ks.sim(&g0, SimKey::Control),
        Some(codec::encode(&req)),
        t,
    )
    .await;
    assert!(refused.is_err(), "a simulator controlled another");
    // Tools read parameters, but may not set them unless the config grants it.
    let read = params::get(&tool, &ks.param(&g0, "speed").unwrap(), t)
        .await
        .expect("a tool reads a parameter");
    assert_eq!(read[0].value, ParamValue::Float(12.0));
    let refused = params::set(&tool, &ks, &g0, "speed", ParamValue::Float(40.0), t).await;
    assert!(refused.is_err(), "a tool set a parameter");
    assert_eq!(store.get_f64("speed"), Some(12.0));
}
