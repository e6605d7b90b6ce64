//! PNG contact sheets of a whole camera rig, for eyeballing scenes and parallax.
//!
//! Cameras are laid out side by side in the rig's wire order (ground: left, center, right;
//! flying: left, center, right, top, bottom) under a strip with each camera's initial.

use crate::flying::FlyingSim;
use crate::ground::GroundSim;
use bridge::wire::Family;
use sim::{EpisodeConfig, RigConfig, SimError, Simulator};
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("writing the PNG: {0}")]
    Image(#[from] image::ImageError),
}

/// 5×7 glyphs of the camera initials, one row per byte (low 5 bits, MSB = left).
fn glyph(c: char) -> [u8; 7] {
    match c {
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1f],
        'C' => [0x0e, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0e],
        'R' => [0x1e, 0x11, 0x11, 0x1e, 0x14, 0x12, 0x11],
        'T' => [0x1f, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'B' => [0x1e, 0x11, 0x11, 0x1e, 0x11, 0x11, 0x1e],
        _ => [0; 7],
    }
}

/// Compose camera images (RGB8, `w`×`h`) side by side, scaled by `scale`, with a label strip.
pub fn compose_rig(
    images: &[Vec<u8>],
    names: &[String],
    w: u32,
    h: u32,
    scale: u32,
) -> image::RgbImage {
    let scale = scale.max(1);
    let gap = 4 * scale;
    let strip = 11 * scale;
    let n = images.len() as u32;
    let total_w = n * w * scale + n.saturating_sub(1) * gap;
    let mut img = image::RgbImage::from_pixel(total_w, h * scale + strip, image::Rgb([24, 24, 24]));
    for (k, (buf, name)) in images.iter().zip(names).enumerate() {
        let x0 = k as u32 * (w * scale + gap);
        for y in 0..h * scale {
            for x in 0..w * scale {
                let i = (((y / scale) * w + x / scale) * 3) as usize;
                if let Some(px) = buf.get(i..i + 3) {
                    img.put_pixel(x0 + x, strip + y, image::Rgb([px[0], px[1], px[2]]));
                }
            }
        }
        let g = glyph(name.chars().next().unwrap_or(' ').to_ascii_uppercase());
        let gx = x0 + (w * scale) / 2 - 3 * scale;
        for (row, bits) in g.iter().enumerate() {
            for col in 0..5u32 {
                if bits & (0x10 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            img.put_pixel(
                                gx + col * scale + dx,
                                2 * scale + row as u32 * scale + dy,
                                image::Rgb([230, 230, 230]),
                            );
                        }
                    }
                }
            }
        }
    }
    img
}

/// Render the rig of `family` at `progress` ∈ [0, 1] along route `seed` in `theme`, and write it
/// as one PNG.
pub fn write_rig_snapshot(
    path: &Path,
    family: Family,
    theme: &str,
    seed: u64,
    progress: f32,
    rig: &RigConfig,
    scale: u32,
) -> Result<(), SnapshotError> {
    rig_snapshot(family, theme, seed, progress, rig, scale)?.save(path)?;
    Ok(())
}

/// [`write_rig_snapshot`]'s picture, in memory.
pub fn rig_snapshot(
    family: Family,
    theme: &str,
    seed: u64,
    progress: f32,
    rig: &RigConfig,
    scale: u32,
) -> Result<image::RgbImage, SnapshotError> {
    let speed = crate::rig::default_speed(family);
    let cfg = EpisodeConfig {
        seed,
        theme: theme.into(),
        speed,
        noise_seed: seed,
    };
    let mut sim: Box<dyn Simulator> = match family {
        Family::Ground => {
            let mut s = GroundSim::new(rig.clone());
            s.reset(&cfg)?;
            s.place_on_route(progress, 0.0);
            Box::new(s)
        }
        Family::Flying => {
            let mut s = FlyingSim::new(rig.clone());
            s.reset(&cfg)?;
            s.place_on_route(progress, 0.0, 0.0);
            Box::new(s)
        }
    };
    sim.configure_rig(rig)?;
    let names: Vec<String> = sim.cameras().into_iter().map(|c| c.name).collect();
    let mut out = vec![Vec::new(); names.len()];
    sim.render(&mut out);
    let spec = sim.image_spec();
    Ok(compose_rig(&out, &names, spec.width, spec.height, scale))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::default_rig;

    /// Regenerates the pictures in the repository's `docs/`: `cargo test --release --workspace
    /// --lib write_docs_snapshots -- --ignored` (the workspace's features, so nothing rebuilds).
    #[test]
    #[ignore]
    fn write_docs_snapshots() {
        // This crate lives in `sim_adapters/worlds`; `docs/` is at the repository's root.
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs");
        std::fs::create_dir_all(&docs).expect("docs folder");
        for (family, theme, seed, progress) in [
            (Family::Ground, "rural", 1u64, 0.1f32),
            (Family::Ground, "urban", 1, 0.1),
            (Family::Flying, "park", 1, 0.05),
            (Family::Flying, "city", 1, 0.05),
        ] {
            let file = docs.join(format!("{family}-{theme}.png"));
            write_rig_snapshot(
                &file,
                family,
                theme,
                seed,
                progress,
                &default_rig(family),
                2,
            )
            .expect("snapshot");
        }
    }

    /// Frames rendered now against frames stored in `sim_adapters/worlds/golden/` (re-bless with
    /// `EQUIBRIDGE_BLESS=1` after a deliberate change of the scenes): a renderer made faster
    /// must draw the same pictures. The docs' four views plus one more route per family, far
    /// along it. Tolerance: mean difference under 0.5 of a level, 99.5 % of the channel values
    /// within 8 levels (exact ties between primitives may resolve another way).
    #[test]
    fn frames_match_the_stored_ones() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("golden");
        let bless = std::env::var("EQUIBRIDGE_BLESS").is_ok_and(|v| v == "1");
        let mut failures = Vec::new();
        for (family, theme, seed, progress) in [
            (Family::Ground, "rural", 1u64, 0.1f32),
            (Family::Ground, "urban", 1, 0.1),
            (Family::Flying, "park", 1, 0.05),
            (Family::Flying, "city", 1, 0.05),
            (Family::Ground, "rural", 23, 0.6),
            (Family::Flying, "park", 23, 0.6),
        ] {
            let file = dir.join(format!("{family}-{theme}-{seed}.png"));
            let now = rig_snapshot(family, theme, seed, progress, &default_rig(family), 1)
                .expect("snapshot");
            if bless {
                std::fs::create_dir_all(&dir).expect("golden folder");
                now.save(&file).expect("write golden frame");
                continue;
            }
            let stored = image::open(&file)
                .unwrap_or_else(|e| {
                    panic!("{}: {e} (bless with EQUIBRIDGE_BLESS=1)", file.display())
                })
                .to_rgb8();
            assert_eq!(stored.dimensions(), now.dimensions(), "{}", file.display());
            let diffs: Vec<u32> = stored
                .as_raw()
                .iter()
                .zip(now.as_raw())
                .map(|(&a, &b)| (a as i32 - b as i32).unsigned_abs())
                .collect();
            let mean = diffs.iter().sum::<u32>() as f64 / diffs.len() as f64;
            let far = diffs.iter().filter(|&&d| d > 8).count() as f64 / diffs.len() as f64;
            if mean >= 0.5 || far > 0.005 {
                failures.push(format!(
                    "{}: mean difference {mean:.3}, {:.2} % beyond 8 levels",
                    file.display(),
                    far * 100.0
                ));
            }
        }
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    }

    #[test]
    fn compose_has_expected_size() {
        let imgs = vec![vec![128u8; 20 * 10 * 3]; 3];
        let names = vec!["left".to_string(), "center".into(), "right".into()];
        let img = compose_rig(&imgs, &names, 20, 10, 1);
        assert_eq!(img.dimensions(), (3 * 20 + 2 * 4, 10 + 11));
    }
}
