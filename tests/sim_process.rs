//! A built-in simulator in its own process, driven over real Zenoh: shapes, lockstep actions,
//! the deadline fallback, bad control arguments and malformed actions.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use bridge::codec::{self, Limits};
use bridge::pubsub::{self, Stream};
use bridge::query::query_one;
use bridge::wire::*;
use bridge::{BridgeError, KeySpace, NodeId, SimKey, ZenohArgs};
use equibridge_e2e::*;
use std::time::Duration;

async fn fetch_info(s: &zenoh::Session, ks: &KeySpace, id: &NodeId) -> SimInfo {
    for _ in 0..100 {
        if let Ok(b) = query_one(
            s,
            &ks.sim(id, SimKey::Info),
            None,
            Duration::from_millis(500),
        )
        .await
        {
            return codec::decode_sim_info(&b, Some(id.as_str()), &Limits::default()).unwrap();
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("simulator {id} never answered its info query");
}

async fn control(
    s: &zenoh::Session,
    ks: &KeySpace,
    id: &NodeId,
    cmd: ControlCommand,
) -> Result<ControlReply, BridgeError> {
    let req = ControlRequest {
        version: SCHEMA_VERSION,
        command: cmd,
    };
    let b = query_one(
        s,
        &ks.sim(id, SimKey::Control),
        Some(codec::encode(&req)),
        Duration::from_secs(5),
    )
    .await?;
    Ok(codec::decode_plain(&b, &Limits::default())?)
}

async fn next_frame(sub: &mut pubsub::BoundedSubscriber) -> Vec<u8> {
    let r = tokio::time::timeout(Duration::from_secs(10), sub.rx.recv())
        .await
        .expect("a frame within 10 s")
        .expect("subscription open");
    r.bytes().into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ground_sim_over_zenoh() {
    let prefix = prefix("simproc");
    let port = free_port();
    let mut flags = zenoh_flags(&prefix, Some(port), &[]);
    // Long enough that an answered step is never late on a loaded machine; the withheld step
    // below waits it out once.
    flags.extend(["--action-deadline-ms".into(), "2000".into()]);
    let mut sim = start_sims("ground", "g0", 1, &flags, None);
    let s = ZenohArgs::loopback(&prefix, None, &[port])
        .open()
        .await
        .unwrap();
    let ks = KeySpace::new(&prefix).unwrap();
    let id = NodeId::new("g0").unwrap();
    let info = fetch_info(&s, &ks, &id).await;
    assert_eq!(info.family, Family::Ground);
    let names: Vec<_> = info.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["left", "center", "right"]);
    // Derived from the expert: the left camera's label steers right, the right one's left.
    let left = info.cameras[0].label_correction[0];
    assert!(left > 0.0, "{left}");
    assert_eq!(info.cameras[2].label_correction, vec![-left]);
    assert_eq!((info.image.width, info.image.height), (96, 32));

    // Bad control arguments: each a clear error, and the simulator goes on.
    let bad = |theme: Option<&str>, speed: Option<f32>| {
        ControlCommand::Reset(ResetRequest {
            seed: 1,
            theme: theme.map(Into::into),
            speed,
            ..Default::default()
        })
    };
    let unknown_camera = ControlCommand::Reset(ResetRequest {
        seed: 1,
        cameras: Some(vec!["center".into(), "periscope".into()]),
        ..Default::default()
    });
    for (cmd, needle) in [
        (bad(Some("moon"), None), "theme"),
        (bad(None, Some(-1.0)), "speed"),
        (unknown_camera, "periscope"),
    ] {
        match control(&s, &ks, &id, cmd).await {
            Err(BridgeError::Remote { code, message, .. }) => {
                assert_eq!(code, "bad_request");
                assert!(message.contains(needle), "{message}");
            }
            other => panic!("expected a bad_request, got {other:?}"),
        }
    }
    let text_seed = serde_cbor::to_vec(
        &serde_json::json!({"version": 1, "command": {"reset": {"seed": "seven"}}}),
    )
    .unwrap();
    match query_one(
        &s,
        &ks.sim(&id, SimKey::Control),
        Some(text_seed),
        Duration::from_secs(5),
    )
    .await
    {
        Err(BridgeError::Remote { code, message, .. }) => {
            assert_eq!(code, "bad_request");
            assert!(message.contains("invalid type"), "{message}");
        }
        other => panic!("expected a bad_request, got {other:?}"),
    }

    let mut frames = pubsub::subscribe_bounded(&s, ks.sim(&id, SimKey::Frames), 16)
        .await
        .unwrap();
    let actions = pubsub::publisher(&s, ks.sim(&id, SimKey::Action), Stream::Actions)
        .await
        .unwrap();
    assert!(pubsub::wait_matching(&actions, Duration::from_secs(5)).await);
    let ep = control(
        &s,
        &ks,
        &id,
        ControlCommand::Reset(ResetRequest {
            seed: 3,
            theme: Some("urban".into()),
            driver: Some(DriverMode::Policy),
            max_steps: Some(50),
            ..Default::default()
        }),
    )
    .await
    .unwrap()
    .episode;
    let lim = Limits::default();
    let f0 = next_frame(&mut frames).await;
    let b0 = codec::decode_frame_bundle(&f0, Some("g0"), Some(3), &lim).unwrap();
    assert_eq!((b0.episode, b0.step), (ep, 0));
    assert!(b0.images.iter().all(|i| i.len() == 96 * 32 * 3));
    let act = |step: u64, values: Vec<f32>| {
        codec::encode(&Action {
            version: SCHEMA_VERSION,
            sim_id: "g0".into(),
            episode: ep,
            step,
            values,
        })
    };

    // A policy action is applied (clamped to the declared range).
    actions.put(act(0, vec![2.0])).await.unwrap();
    let b1 = next_frame(&mut frames).await;
    let b1 = codec::decode_frame_bundle(&b1, Some("g0"), Some(3), &lim).unwrap();
    assert_eq!(b1.step, 1);
    assert_eq!(b1.driver, Driver::Policy);
    assert_eq!(b1.applied_action, vec![1.0]);

    // A withheld action: the deadline passes and the expert drives that step.
    let b2 = next_frame(&mut frames).await;
    let b2 = codec::decode_frame_bundle(&b2, Some("g0"), Some(3), &lim).unwrap();
    assert_eq!((b2.step, b2.driver), (2, Driver::Fallback));

    // Malformed actions really sent as bytes: rejected, and the simulator goes on.
    for bytes in [
        b"\xff\xfe not cbor".to_vec(),
        act(2, vec![f32::NAN]),
        codec::encode(&Action {
            version: 9,
            sim_id: "g0".into(),
            episode: ep,
            step: 2,
            values: vec![0.1],
        }),
        codec::encode(&Action {
            version: SCHEMA_VERSION,
            sim_id: "other".into(),
            episode: ep,
            step: 2,
            values: vec![0.1],
        }),
        act(2, vec![0.1, 0.2, 0.3]),
    ] {
        actions.put(bytes).await.unwrap();
    }
    actions.put(act(2, vec![-0.25])).await.unwrap();
    let b3 = next_frame(&mut frames).await;
    let b3 = codec::decode_frame_bundle(&b3, Some("g0"), Some(3), &lim).unwrap();
    assert_eq!((b3.step, b3.driver), (3, Driver::Policy));
    assert_eq!(b3.applied_action, vec![-0.25]);
    assert_eq!(fetch_info(&s, &ks, &id).await.sim_id, "g0");
    assert!(
        sim.child.try_wait().unwrap().is_none(),
        "the simulator process died"
    );

    // Its rejects are visible? Through the log only; stop the episode cleanly.
    assert_eq!(
        control(&s, &ks, &id, ControlCommand::Stop)
            .await
            .unwrap()
            .episode,
        ep
    );

    // An episode that asks for the center camera only: the others come empty.
    let ep = control(
        &s,
        &ks,
        &id,
        ControlCommand::Reset(ResetRequest {
            seed: 3,
            driver: Some(DriverMode::Policy),
            max_steps: Some(5),
            cameras: Some(vec!["center".into()]),
            ..Default::default()
        }),
    )
    .await
    .unwrap()
    .episode;
    let lens: Vec<usize> = loop {
        let f = next_frame(&mut frames).await;
        let b = codec::decode_frame_bundle(&f, Some("g0"), Some(3), &lim).unwrap();
        if b.episode == ep {
            break b.images.iter().map(|i| i.len()).collect();
        }
    };
    assert_eq!(lens, [0, 96 * 32 * 3, 0]);
    control(&s, &ks, &id, ControlCommand::Stop).await.unwrap();
    sim.kill();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flying_expert_episode_runs_to_done() {
    flying_expert_episode(&bin()).await;
}

/// The simulator host's binary, built without libtorch, serves the same episode.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sim_host_binary_serves_an_episode() {
    flying_expert_episode(&sim_host_bin()).await;
}

async fn flying_expert_episode(program: &std::path::Path) {
    let prefix = prefix("flyproc");
    let port = free_port();
    let mut sim = start_sims_with(
        program,
        "flying",
        "f0",
        1,
        &zenoh_flags(&prefix, Some(port), &[]),
        None,
    );
    let s = ZenohArgs::loopback(&prefix, None, &[port])
        .open()
        .await
        .unwrap();
    let ks = KeySpace::new(&prefix).unwrap();
    let id = NodeId::new("f0").unwrap();
    let info = fetch_info(&s, &ks, &id).await;
    assert_eq!(info.cameras.len(), 5);
    assert_eq!(info.actions.len(), 2);
    let mut frames = pubsub::subscribe_bounded(&s, ks.sim(&id, SimKey::Frames), 16)
        .await
        .unwrap();
    let actions = pubsub::publisher(&s, ks.sim(&id, SimKey::Action), Stream::Actions)
        .await
        .unwrap();
    assert!(pubsub::wait_matching(&actions, Duration::from_secs(5)).await);
    let ep = control(
        &s,
        &ks,
        &id,
        ControlCommand::Reset(ResetRequest {
            seed: 2,
            theme: Some("city".into()),
            max_steps: Some(30),
            ..Default::default()
        }),
    )
    .await
    .unwrap()
    .episode;
    let steps = loop {
        let f = next_frame(&mut frames).await;
        let b = codec::decode_frame_bundle(&f, Some("f0"), Some(5), &Limits::default()).unwrap();
        assert_eq!(b.episode, ep);
        assert!(b.step == 0 || b.driver == Driver::Expert, "{:?}", b.driver);
        assert!(!b.state.intervening);
        if b.done {
            break b.step;
        }
        // An empty action acknowledges the step: the expert drives, nothing is lost.
        actions
            .put(codec::encode(&Action {
                version: SCHEMA_VERSION,
                sim_id: "f0".into(),
                episode: ep,
                step: b.step,
                values: vec![],
            }))
            .await
            .unwrap();
    };
    assert_eq!(steps, 30);
    sim.kill();
}
