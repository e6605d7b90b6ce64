//! Write → read → replay without Zenoh: every byte comes back, a cut file reads up to its last
//! whole chunk, damaged and foreign files are refused with the byte offset.

use crate::{McapSink, Recording, ReplaySim};
use bridge::wire::*;
use sim::{EpisodeConfig, Simulator};
use std::borrow::Cow;

fn info() -> SimInfo {
    let cam = |name: &str, y: f32| CameraInfo {
        name: name.into(),
        pose: Pose {
            position: [1.0, y, 1.4],
            ..Pose::default()
        },
        hfov_deg: 65.0,
        label_correction: vec![-y * 0.1],
    };
    SimInfo {
        version: SCHEMA_VERSION,
        sim_id: "g-0".into(),
        family: Family::Ground,
        simulator: "test".into(),
        cameras: vec![cam("left", 0.25), cam("center", 0.0), cam("right", -0.25)],
        image: ImageSpec {
            width: 8,
            height: 4,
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
            action_deadline_ms: 1000,
            takeover_s: 6.0,
            themes: vec!["rural".into(), "urban".into()],
        },
    }
}

/// Pseudo-random but reproducible image bytes of `(episode, step, camera)`.
fn image(ep: u64, step: u64, cam: usize) -> Vec<u8> {
    (0..8 * 4 * 3)
        .map(|i| ((i as u64 * 31 + ep * 7 + step * 13 + cam as u64 * 101) % 251) as u8)
        .collect()
}

/// Writes `episodes` episodes of `steps + 1` bundles each (route = 10 + episode, rural) and an
/// action per step; the last episode renders the center camera only.
fn write(path: &std::path::Path, episodes: u64, steps: u64) {
    let mut sink = McapSink::create(path).unwrap();
    sink.sim_info(&info(), 1).unwrap();
    for ep in 0..episodes {
        for step in 0..=steps {
            let only_center = ep + 1 == episodes && episodes > 1;
            let imgs: Vec<Vec<u8>> = (0..3)
                .map(|c| {
                    if only_center && c != 1 {
                        Vec::new()
                    } else {
                        image(ep, step, c)
                    }
                })
                .collect();
            let b = FrameBundle {
                version: SCHEMA_VERSION,
                sim_id: Cow::Borrowed("g-0"),
                episode: ep,
                step,
                sim_time: step as f64 * 0.1,
                image: info().image,
                images: imgs.iter().map(|v| serde_bytes::Bytes::new(v)).collect(),
                expert_action: vec![0.01 * step as f32 - 0.3],
                applied_action: if step == 0 { vec![] } else { vec![0.5] },
                driver: Driver::Expert,
                state: VehicleState {
                    position: [step as f32, ep as f32, 0.0],
                    cross_track_error: 0.001 * step as f32,
                    ..VehicleState::default()
                },
                done: step == steps,
                route: Some(RouteTag {
                    seed: 10 + ep,
                    theme: "rural".into(),
                }),
            };
            sink.bundle(&b, 1_000 + step).unwrap();
            if step < steps {
                let a = Action {
                    version: SCHEMA_VERSION,
                    sim_id: "g-0".into(),
                    episode: ep,
                    step,
                    values: vec![0.25],
                };
                sink.action(&a, 1_001 + step).unwrap();
            }
        }
    }
    let stats = sink.finish().unwrap();
    assert_eq!(stats.episodes, episodes);
}

#[test]
fn every_byte_comes_back_and_the_replay_serves_it() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("r.mcap");
    write(&path, 3, 20);
    let rec = Recording::open(&path).unwrap();
    assert_eq!(rec.truncated_at, None);
    assert_eq!(rec.sims.get("g-0"), Some(&info()));
    assert_eq!(rec.episodes.len(), 3);
    for (ep, e) in rec.episodes.iter().enumerate() {
        assert!(e.is_whole());
        assert_eq!(e.steps.len(), 21);
        for (step, s) in e.steps.iter().enumerate() {
            for cam in 0..3 {
                let want = if ep == 2 && cam != 1 {
                    Vec::new()
                } else {
                    image(ep as u64, step as u64, cam)
                };
                assert_eq!(s.images[cam], want, "episode {ep} step {step} camera {cam}");
            }
            assert_eq!(s.step.expert_action, vec![0.01 * step as f32 - 0.3]);
            assert_eq!(s.action, (step < 20).then(|| vec![0.25]));
        }
    }
    assert_eq!(rec.episodes[2].cameras(), vec!["center".to_string()]);

    let mut sim = ReplaySim::new(&rec, None).unwrap();
    assert_eq!(sim.rig().camera_offset, 0.25);
    let cfg = |seed| EpisodeConfig {
        seed,
        theme: "rural".into(),
        speed: 8.0,
        noise_seed: 0,
    };
    assert!(sim.reset(&cfg(99)).is_err(), "a route never recorded");
    sim.reset(&cfg(11)).unwrap();
    let mut out = vec![Vec::new(); 3];
    let mut n = 0;
    loop {
        sim.render(&mut out);
        assert_eq!(out[0], image(1, n, 0));
        assert_eq!(sim.expert_action(), vec![0.01 * n as f32 - 0.3]);
        assert_eq!(sim.state().position[0], n as f32);
        if sim.finished() {
            break;
        }
        // Open loop: whatever the action, the recorded next step.
        sim.step(&[-1.0]).unwrap();
        n += 1;
    }
    assert_eq!(n, 20);
    assert!(sim.step(&[0.0]).is_err(), "nothing after the last step");
}

#[test]
fn a_cut_file_reads_up_to_its_last_whole_chunk() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("r.mcap");
    // Each episode ends a chunk (the sink flushes at `done`).
    write(&path, 4, 20);
    let bytes = std::fs::read(&path).unwrap();
    let whole = Recording::open(&path).unwrap();
    let mut seen_partial = false;
    for cut in [bytes.len() * 3 / 4, bytes.len() / 2, bytes.len() / 4] {
        let p = tmp.path().join(format!("cut-{cut}.mcap"));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let rec = Recording::open(&p).unwrap();
        let at = rec.truncated_at.expect("a cut is reported");
        assert!(at as usize <= cut);
        let kept: Vec<_> = rec.episodes.iter().filter(|e| e.is_whole()).collect();
        assert!(kept.len() < 4);
        for e in &kept {
            let same = whole
                .episodes
                .iter()
                .find(|w| w.episode == e.episode)
                .unwrap();
            assert_eq!(*e, same, "a kept episode is kept whole and unchanged");
        }
        seen_partial |= !kept.is_empty();
    }
    assert!(seen_partial, "some cut kept a whole episode");
}

#[test]
fn damaged_and_foreign_files_are_refused_with_the_offset() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("r.mcap");
    write(&path, 2, 5);
    let bytes = std::fs::read(&path).unwrap();
    let msg = |b: &[u8]| -> String {
        let p = tmp.path().join("x.mcap");
        std::fs::write(&p, b).unwrap();
        let e = Recording::open(&p).unwrap_err().to_string();
        assert!(e.contains("x.mcap"), "{e}");
        e
    };
    assert!(msg(b"PK\x03\x04 a zip").contains("at byte 0"));
    assert!(msg(b"").contains("at byte 0"));
    let mut other = bytes.clone();
    let at = other.windows(10).position(|w| w == b"equibridge").unwrap();
    other[at..at + 10].copy_from_slice(b"ros2xxxxxx");
    let e = msg(&other);
    assert!(
        e.contains("at byte 8") && e.contains("not an equibridge recording"),
        "{e}"
    );
    // A chunk whose compressed bytes are garbage: the offset is the chunk's.
    let mut bad = bytes.clone();
    let chunk = (8..bad.len()).find(|&i| bad[i] == 0x06).unwrap();
    for b in bad.iter_mut().skip(chunk + 60).take(40) {
        *b ^= 0x5a;
    }
    let e = msg(&bad);
    assert!(e.contains("at byte "), "{e}");
}

#[test]
fn a_folder_of_camera_images_and_a_csv_imports_as_a_replayable_recording() {
    use crate::{import, ImportSpec};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("robot");
    let cams = ["left", "center", "right"];
    for (c, cam) in cams.iter().enumerate() {
        std::fs::create_dir_all(dir.join(cam)).unwrap();
        for k in 0..5u64 {
            let img = image::RgbImage::from_raw(8, 4, image(0, k, c)).unwrap();
            img.save(dir.join(cam).join(format!("{k:06}.png"))).unwrap();
        }
    }
    std::fs::write(
        dir.join("actions.csv"),
        "episode,steering\n0,0.10\n0,0.20\n0,0.30\n1,-0.10\n1,-0.20\n",
    )
    .unwrap();
    let spec = ImportSpec {
        sim_id: "husky".into(),
        family: Family::Ground,
        theme: "real".into(),
        dt: 0.1,
        cameras: vec![
            ("left".into(), 0.25, 0.0),
            ("center".into(), 0.0, 0.0),
            ("right".into(), -0.25, 0.0),
        ],
        corrections: vec![("left".into(), vec![0.05]), ("right".into(), vec![-0.05])],
        ranges: vec![],
        hfov_deg: 70.0,
    };
    let out = tmp.path().join("robot.mcap");
    let done = import(&dir, &spec, &out).unwrap();
    assert_eq!((done.episodes, done.steps), (2, 5));
    let rec = Recording::open(&out).unwrap();
    let info = &rec.sims["husky"];
    assert_eq!(info.cameras[0].label_correction, vec![0.05]);
    assert_eq!((info.image.width, info.image.height), (8, 4));
    let eps: Vec<_> = rec.whole_episodes("husky").collect();
    assert_eq!(eps.len(), 2);
    assert_eq!(eps[1].steps.len(), 2);
    assert_eq!(eps[1].steps[1].step.expert_action, vec![-0.2]);
    // Step 1 of episode 1 is the CSV's fifth row: the fifth image of each camera.
    for c in 0..3 {
        assert_eq!(eps[1].steps[1].images[c], image(0, 4, c));
    }
    let mut sim = ReplaySim::new(&rec, None).unwrap();
    sim.reset(&EpisodeConfig {
        seed: 1,
        theme: "real".into(),
        speed: 1.0,
        noise_seed: 0,
    })
    .unwrap();
    assert_eq!(sim.expert_action(), vec![-0.1]);
    // A CSV that does not match the images is refused, naming the folder.
    std::fs::write(dir.join("actions.csv"), "steering\n0.1\n0.2\n").unwrap();
    let e = import(&dir, &spec, &out).unwrap_err().to_string();
    assert!(
        e.contains("left") && e.contains("5 images for 2 CSV rows"),
        "{e}"
    );
}

#[test]
fn an_episode_is_drawn_from_the_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("r.mcap");
    write(&path, 2, 9);
    let rec = Recording::open(&path).unwrap();
    let png = tmp.path().join("e.png");
    crate::draw::draw_episode(&rec.episodes[0], 8, 4, ImageEncoding::Rgb8, &png).unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    // 3 cameras at 2× with 4-pixel gutters, then the trajectory panel.
    assert_eq!(img.width(), 3 * 16 + 4 * 4 + 320 + 8);
    // Row 0 is step 0; camera 1's first pixel, scaled 2×, sits at (4 + 16 + 4, 4).
    let want = image(0, 0, 1);
    assert_eq!(img.get_pixel(24, 4).0, [want[0], want[1], want[2]]);
    assert_eq!(img.get_pixel(25, 5).0, [want[0], want[1], want[2]]);
    // The last row is the last step.
    let last = image(0, 9, 0);
    assert_eq!(
        img.get_pixel(4, 4 + 3 * (8 + 4)).0,
        [last[0], last[1], last[2]]
    );
}

/// A Foxglove WebSocket client (as the app is) connects to the live view, sees the channels
/// advertised, subscribes to the steps and receives them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_view_advertises_the_channels_and_streams_them() {
    use futures::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::{client::IntoClientRequest, http::HeaderValue, Message};
    let live = crate::LiveView::start("127.0.0.1", 0).await.unwrap();
    let port = live.port();
    let mut req = format!("ws://127.0.0.1:{port}/")
        .into_client_request()
        .unwrap();
    req.headers_mut().insert(
        "sec-websocket-protocol",
        HeaderValue::from_static("foxglove.sdk.v1"),
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();

    let tmp = tempfile::tempdir().unwrap();
    let mut sink = McapSink::create(&tmp.path().join("r.mcap"))
        .unwrap()
        .with_live(live);
    sink.sim_info(&info(), 1).unwrap();
    let bundle = |step: u64, imgs: &[Vec<u8>]| -> Vec<u8> {
        let b = FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: Cow::Borrowed("g-0"),
            episode: 0,
            step,
            sim_time: step as f64 * 0.1,
            image: info().image,
            images: imgs.iter().map(|v| serde_bytes::Bytes::new(v)).collect(),
            expert_action: vec![0.125],
            applied_action: vec![],
            driver: Driver::Expert,
            state: VehicleState::default(),
            done: false,
            route: None,
        };
        bridge::codec::encode(&b)
    };
    let imgs: Vec<Vec<u8>> = (0..3).map(|c| image(0, 0, c)).collect();
    let put = |sink: &mut McapSink, step: u64| {
        let bytes = bundle(step, &imgs);
        let b =
            bridge::codec::decode_frame_bundle(&bytes, None, None, &Default::default()).unwrap();
        sink.bundle(&b, 5 + step).unwrap();
    };
    put(&mut sink, 0);

    // Advertisements of every topic, whatever order they come in.
    let mut topics: std::collections::BTreeMap<String, u64> = Default::default();
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(10);
    while ![
        "/g-0/info",
        "/g-0/step",
        "/g-0/camera/left",
        "/g-0/camera/center",
        "/g-0/camera/right",
    ]
    .iter()
    .all(|t| topics.contains_key(*t))
    {
        let msg = tokio::time::timeout_at(deadline, ws.next())
            .await
            .expect("advertisements")
            .unwrap()
            .unwrap();
        if let Message::Text(t) = msg {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            if v["op"] == "advertise" {
                for c in v["channels"].as_array().unwrap() {
                    assert_eq!(c["encoding"], "json");
                    assert_eq!(c["schemaEncoding"], "jsonschema");
                    topics.insert(
                        c["topic"].as_str().unwrap().to_string(),
                        c["id"].as_u64().unwrap(),
                    );
                }
            }
        }
    }
    let step_channel = topics["/g-0/step"];
    let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": step_channel}]});
    ws.send(Message::Text(sub.to_string().into()))
        .await
        .unwrap();
    // The subscription reaches the server asynchronously: keep sending steps until one arrives.
    let mut step = 1;
    let got = loop {
        put(&mut sink, step);
        step += 1;
        match tokio::time::timeout(std::time::Duration::from_millis(200), ws.next()).await {
            Ok(Some(Ok(Message::Binary(b)))) if b.first() == Some(&1) => break b,
            Ok(_) | Err(_) => assert!(step < 100, "no step message arrived"),
        }
    };
    // opcode 1, subscription id (u32 LE), log time (u64 LE), the JSON payload.
    assert_eq!(u32::from_le_bytes(got[1..5].try_into().unwrap()), 7);
    let payload: serde_json::Value = serde_json::from_slice(&got[13..]).unwrap();
    assert_eq!(payload["sim_id"], "g-0");
    assert_eq!(payload["expert_action"][0], 0.125);
    sink.finish().unwrap();
}

#[test]
fn replays_of_one_rig_serve_each_others_routes_and_no_other_rigs() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("r.mcap");
    write(&path, 2, 4);
    let mut rec = Recording::open(&path).unwrap();
    // A second simulator with the same rig that ran route 50, and one with another image size
    // that ran route 60.
    let mut mate = rec.episodes[0].clone();
    mate.sim_id = "g-1".into();
    mate.route = Some(RouteTag {
        seed: 50,
        theme: "rural".into(),
    });
    let mut other = rec.episodes[0].clone();
    other.sim_id = "h-0".into();
    other.route = Some(RouteTag {
        seed: 60,
        theme: "rural".into(),
    });
    rec.episodes.extend([mate, other]);
    rec.sims.insert(
        "g-1".into(),
        SimInfo {
            sim_id: "g-1".into(),
            ..info()
        },
    );
    let mut h = info();
    h.sim_id = "h-0".into();
    h.image.width = 16;
    rec.sims.insert("h-0".into(), h);
    let all = crate::ReplaySim::all(&rec, None).unwrap();
    let routes: Vec<(String, Vec<u64>)> = all
        .iter()
        .map(|s| {
            let mut r: Vec<u64> = s.routes().into_iter().map(|(seed, _)| seed).collect();
            r.dedup();
            (s.recorded_info().sim_id.clone(), r)
        })
        .collect();
    assert_eq!(
        routes,
        vec![
            ("g-0".to_string(), vec![10, 11, 50]),
            ("g-1".to_string(), vec![10, 11, 50]),
            ("h-0".to_string(), vec![60]),
        ]
    );
    assert!(crate::ReplaySim::all(&rec, Some("nobody")).is_err());
    assert_eq!(crate::ReplaySim::all(&rec, Some("h-0")).unwrap().len(), 1);
}
