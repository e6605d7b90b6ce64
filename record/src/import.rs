//! A folder of synchronised multi-camera images and an action CSV, the shape a robot's logs
//! usually have, written as a recording (then served by [`crate::ReplaySim`] like any other).
//!
//! Layout: one sub-folder per camera (`DIR/left/`, `DIR/center/`, …) whose images (PNG or
//! JPEG), sorted by file name, are the steps; `DIR/actions.csv` with a header and one row per
//! step: an optional `episode` column (integer; rows of an episode are consecutive), then one
//! column per action (the demonstrator's action, used as the expert's label). Every camera
//! folder must hold exactly as many images as the CSV has rows.

use crate::writer::McapSink;
use crate::RecordError;
use bridge::wire::*;
use std::borrow::Cow;
use std::path::{Path, PathBuf};

/// How to describe the imported rig and actions.
#[derive(Clone, Debug)]
pub struct ImportSpec {
    pub sim_id: String,
    pub family: Family,
    pub theme: String,
    /// Seconds per step.
    pub dt: f32,
    /// Per camera (sub-folder name): lateral offset (m, + = left) and vertical offset (m).
    pub cameras: Vec<(String, f32, f32)>,
    /// Per camera: its label correction, one value per action (0 when absent).
    pub corrections: Vec<(String, Vec<f32>)>,
    /// Per action column: its range (default [-1, 1]).
    pub ranges: Vec<(String, f32, f32)>,
    pub hfov_deg: f32,
}

/// What [`import`] wrote.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Imported {
    pub episodes: u64,
    pub steps: u64,
}

fn bad(path: &Path, what: impl Into<String>) -> RecordError {
    RecordError::Read {
        path: path.to_path_buf(),
        offset: 0,
        what: what.into(),
    }
}

/// The images of camera folder `dir`, sorted by name.
fn images_of(dir: &Path) -> Result<Vec<PathBuf>, RecordError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| RecordError::Io(dir.to_path_buf(), e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    v.sort();
    Ok(v)
}

/// The CSV: action names, and per row its episode and action values.
type Table = (Vec<String>, Vec<(u64, Vec<f32>)>);

fn read_csv(path: &Path) -> Result<Table, RecordError> {
    let text = std::fs::read_to_string(path).map_err(|e| RecordError::Io(path.to_path_buf(), e))?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header: Vec<String> = lines
        .next()
        .ok_or_else(|| bad(path, "empty CSV"))?
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    let has_episode = header.first().is_some_and(|h| h == "episode");
    let names: Vec<String> = header
        .iter()
        .skip(usize::from(has_episode))
        .cloned()
        .collect();
    if names.is_empty() {
        return Err(bad(path, "no action column"));
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != header.len() {
            return Err(bad(
                path,
                format!(
                    "row {}: {} cells, the header has {}",
                    i + 1,
                    cells.len(),
                    header.len()
                ),
            ));
        }
        let num = |c: &str| -> Result<f32, RecordError> {
            c.parse::<f32>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(path, format!("row {}: {c:?} is not a finite number", i + 1)))
        };
        let episode = if has_episode {
            cells[0].parse::<u64>().map_err(|_| {
                bad(
                    path,
                    format!("row {}: episode {:?} is not an integer", i + 1, cells[0]),
                )
            })?
        } else {
            0
        };
        let values = cells[usize::from(has_episode)..]
            .iter()
            .map(|c| num(c))
            .collect::<Result<Vec<f32>, _>>()?;
        rows.push((episode, values));
    }
    Ok((names, rows))
}

/// Writes the folder `dir` as the recording `out`.
pub fn import(dir: &Path, spec: &ImportSpec, out: &Path) -> Result<Imported, RecordError> {
    let (names, rows) = read_csv(&dir.join("actions.csv"))?;
    let mut frames = Vec::new();
    for (cam, _, _) in &spec.cameras {
        let imgs = images_of(&dir.join(cam))?;
        if imgs.len() != rows.len() {
            return Err(bad(
                &dir.join(cam),
                format!("{} images for {} CSV rows", imgs.len(), rows.len()),
            ));
        }
        frames.push(imgs);
    }
    let first = frames
        .first()
        .and_then(|f| f.first())
        .ok_or_else(|| bad(dir, "no camera or no image"))?;
    let size = image::image_dimensions(first).map_err(|e| bad(first, e.to_string()))?;
    let info = describe(dir, spec, &names, size, rows.len())?;
    check_episodes(&dir.join("actions.csv"), &rows)?;
    let mut sink = McapSink::create(out)?;
    sink.sim_info(&info, 0)?;
    let (mut step, mut episodes) = (0u64, 0u64);
    for (k, (episode, values)) in rows.iter().enumerate() {
        let last = !matches!(rows.get(k + 1), Some((e, _)) if e == episode);
        let mut imgs = Vec::with_capacity(frames.len());
        for f in &frames {
            let img = image::open(&f[k])
                .map_err(|e| bad(&f[k], e.to_string()))?
                .to_rgb8();
            if img.dimensions() != size {
                return Err(bad(
                    &f[k],
                    format!("{:?}, the first image is {size:?}", img.dimensions()),
                ));
            }
            imgs.push(img.into_raw());
        }
        let sim_time = step as f64 * spec.dt as f64;
        let b = FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: Cow::Borrowed(&spec.sim_id),
            episode: *episode,
            step,
            sim_time,
            image: info.image,
            images: imgs.iter().map(|v| serde_bytes::Bytes::new(v)).collect(),
            expert_action: values.clone(),
            applied_action: if step == 0 {
                Vec::new()
            } else {
                rows[k - 1].1.clone()
            },
            driver: Driver::Expert,
            state: VehicleState::default(),
            done: last,
            route: Some(RouteTag {
                seed: *episode,
                theme: spec.theme.clone(),
            }),
        };
        sink.bundle(&b, (sim_time * 1e9) as u64)?;
        step += 1;
        if last {
            episodes += 1;
            step = 0;
        }
    }
    sink.finish()?;
    Ok(Imported {
        episodes,
        steps: rows.len() as u64,
    })
}

/// The imported rig's description: cameras from `spec`, actions from the CSV's columns.
fn describe(
    dir: &Path,
    spec: &ImportSpec,
    names: &[String],
    size: (u32, u32),
    steps: usize,
) -> Result<SimInfo, RecordError> {
    let actions: Vec<ActionSpec> = names
        .iter()
        .map(|n| {
            let (min, max) = spec
                .ranges
                .iter()
                .find(|r| &r.0 == n)
                .map_or((-1.0, 1.0), |r| (r.1, r.2));
            ActionSpec {
                name: n.clone(),
                unit: String::new(),
                min,
                max,
            }
        })
        .collect();
    let cameras: Vec<CameraInfo> = spec
        .cameras
        .iter()
        .map(|(name, y, z)| CameraInfo {
            name: name.clone(),
            pose: Pose {
                position: [0.0, *y, *z],
                ..Pose::default()
            },
            hfov_deg: spec.hfov_deg,
            label_correction: spec
                .corrections
                .iter()
                .find(|c| &c.0 == name)
                .map_or_else(|| vec![0.0; names.len()], |c| c.1.clone()),
        })
        .collect();
    if let Some(c) = cameras
        .iter()
        .find(|c| c.label_correction.len() != names.len())
    {
        return Err(bad(
            dir,
            format!(
                "camera {}: {} corrections for {} actions",
                c.name,
                c.label_correction.len(),
                names.len()
            ),
        ));
    }
    let info = SimInfo {
        version: SCHEMA_VERSION,
        sim_id: spec.sim_id.clone(),
        family: spec.family,
        simulator: "import".into(),
        cameras,
        image: ImageSpec {
            width: size.0,
            height: size.1,
            encoding: ImageEncoding::Rgb8,
        },
        actions,
        episode: EpisodeInfo {
            dt: spec.dt,
            max_steps: steps as u32,
            lockstep: true,
            action_deadline_ms: 1000,
            takeover_s: 0.0,
            themes: vec![spec.theme.clone()],
        },
    };
    Ok(info)
}

/// Rows of one episode must be consecutive: an episode number may not come back.
fn check_episodes(csv: &Path, rows: &[(u64, Vec<f32>)]) -> Result<(), RecordError> {
    let mut seen = std::collections::BTreeSet::new();
    for (k, (e, _)) in rows.iter().enumerate() {
        if (k == 0 || rows[k - 1].0 != *e) && !seen.insert(*e) {
            return Err(bad(
                csv,
                format!("row {}: episode {e} again after other episodes (rows of an episode are consecutive)", k + 1),
            ));
        }
    }
    Ok(())
}
