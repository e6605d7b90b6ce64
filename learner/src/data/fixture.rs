//! Test fixture: synthetic multi-camera scenes in which the side cameras are horizontally shifted
//! crops of one wider rendered image (a lateral camera offset becomes a horizontal shift), so
//! equivariance is learnable; the action steers toward a vertical "road line".

use crate::data::dataset::tests::{meta, sim_info};
use crate::data::dataset::{Dataset, DatasetSpec, Sample};
use crate::model::ModelConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

pub const H: usize = 32;
pub const W: usize = 64;
/// Pixels between neighbouring cameras.
pub const SHIFT: usize = 8;

/// The small network used by tests.
pub fn test_model_cfg() -> ModelConfig {
    ModelConfig {
        image_height: Some(H as i64),
        image_width: Some(W as i64),
        embedding_dim: Some(32),
        map_hidden: Some(64),
        ..ModelConfig::quick()
    }
}

/// Renders one scene: returns (left, center, right images concatenated, action).
pub fn scene(rng: &mut ChaCha8Rng) -> (Vec<u8>, f32) {
    let ww = W + 2 * SHIFT;
    let mut img = vec![0u8; ww * H * 3];
    let horizon = rng.gen_range(10..16);
    let sky = [rng.gen_range(120..200u8), rng.gen_range(150..220), 230];
    let ground = [
        rng.gen_range(40..90u8),
        rng.gen_range(100..160),
        rng.gen_range(30..70),
    ];
    for y in 0..H {
        for x in 0..ww {
            let c = if y < horizon { sky } else { ground };
            img[(y * ww + x) * 3..(y * ww + x) * 3 + 3].copy_from_slice(&c);
        }
    }
    for _ in 0..rng.gen_range(3..6) {
        let x0 = rng.gen_range(0..ww - 6);
        let wd = rng.gen_range(3..10);
        let top = rng.gen_range(2..horizon);
        let col = [rng.gen::<u8>(), rng.gen::<u8>(), rng.gen::<u8>()];
        for y in top..horizon + 2 {
            for x in x0..(x0 + wd).min(ww) {
                img[(y * ww + x) * 3..(y * ww + x) * 3 + 3].copy_from_slice(&col);
            }
        }
    }
    let line = rng.gen_range(SHIFT + 8..ww - SHIFT - 8);
    for y in horizon..H {
        for x in line.saturating_sub(1)..=line + 1 {
            img[(y * ww + x) * 3..(y * ww + x) * 3 + 3].copy_from_slice(&[250, 250, 250]);
        }
    }
    let mut out = Vec::with_capacity(3 * H * W * 3);
    for cam in 0..3 {
        let off = cam * SHIFT;
        for y in 0..H {
            out.extend_from_slice(&img[(y * ww + off) * 3..(y * ww + off + W) * 3]);
        }
    }
    let center_x = line as f32 - SHIFT as f32 - W as f32 / 2.0;
    (out, (center_x / (W as f32 / 2.0)).clamp(-1.0, 1.0))
}

/// A dataset of `n` fixture samples in `dir` (3 cameras, left +0.05, center 0, right −0.05).
pub fn dataset(dir: &Path, n: usize, seed: u64) -> Dataset {
    dataset_with(dir, n, seed, |v| v)
}

/// Like [`dataset`], every pixel value passed through `pixel`: another "theme" of the same
/// scenes.
pub fn dataset_with(dir: &Path, n: usize, seed: u64, pixel: fn(u8) -> u8) -> Dataset {
    let spec = DatasetSpec {
        camera_names: vec!["left".into(), "center".into(), "right".into()],
        height: H as u32,
        width: W as u32,
        n_actions: 1,
        family: Some("ground".into()),
    };
    let mut ds = Dataset::open_or_create(dir, &spec).expect("create fixture dataset");
    ds.register_sim(&sim_info(
        "fx",
        &["left", "center", "right"],
        &[0.05, 0.0, -0.05],
    ))
    .expect("register");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for k in 0..n {
        let (mut images, a) = scene(&mut rng);
        images.iter_mut().for_each(|v| *v = pixel(*v));
        ds.append(Sample {
            images,
            expert_action: vec![a],
            meta: meta("fx", k as u64),
        })
        .expect("append");
        if k % 64 == 63 {
            ds.commit().expect("commit");
        }
    }
    ds.commit().expect("commit");
    ds
}

/// Serialises tests that draw from torch's global RNG (manual_seed, rand, weight init), so that
/// concurrently running tests cannot interleave draws.
pub fn torch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
