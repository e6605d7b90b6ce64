//! The on-disk, crash-safe, memory-mapped dataset of multi-camera samples.
//!
//! A dataset is a directory:
//!
//! ```text
//! dataset.json          DatasetSpec: cameras, image size (the model's), action count
//! sims.json             every registered simulator's SimInfo (label corrections live here)
//! chunks/chunk-00000000.eqc, chunk-00000001.eqc, ...
//! ```
//!
//! Samples are [`Dataset::append`]ed to an in-memory buffer and made durable by
//! [`Dataset::commit`], which writes the buffer as one new chunk file (to a `.tmp` name, `fsync`,
//! rename, `fsync` of the directory) and only then counts its samples in [`Dataset::len`]. Nothing
//! is ever rewritten in place, so a crash loses at most the uncommitted buffer.
//!
//! Chunk layout (little-endian), fixed-size records so that sample `k` is at a computable offset
//! and batches are assembled straight from the memory map (no decoding per epoch, and a dataset
//! larger than RAM still trains: the OS pages chunks in and out):
//!
//! ```text
//! header (64 bytes): magic "EQBCHUNK", format u32 = 1, n_samples u32, n_cams u32, height u32,
//!                    width u32, n_actions u32, meta_len u32, payload_crc32 u32, header_crc32 u32
//!                    (CRC of the 44 bytes before it), zero padding
//! records:           n_samples × (n_cams·H·W·3 image bytes, camera-major, HWC; n_actions f32)
//! metadata:          meta_len bytes of JSON, one SampleMeta per record
//! ```
//!
//! `payload_crc32` covers records and metadata. On open, a chunk whose length, header or CRC is
//! wrong (a torn write, a truncated or corrupted file) is skipped with a `tracing::warn!`; every
//! other chunk still loads. Leftover `.tmp` files (a crash during commit) are removed.

use crate::error::{IoContext, LearnerError, Result};
use bridge::codec::WireError;
use bridge::wire::{Driver, FrameBundle, ImageEncoding, SimInfo};
use memmap2::Mmap;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

const MAGIC: &[u8; 8] = b"EQBCHUNK";
const FORMAT: u32 = 1;
const HEADER_LEN: usize = 64;
const SPEC_FILE: &str = "dataset.json";
const SIMS_FILE: &str = "sims.json";
const CHUNK_DIR: &str = "chunks";

/// Shape of every sample of a dataset (one dataset per vehicle family).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct DatasetSpec {
    /// Camera names in storage order (the simulators' `SimInfo.cameras` order).
    pub camera_names: Vec<String>,
    /// Stored image size (the model's input size; simulator images are resized on append).
    pub height: u32,
    pub width: u32,
    pub n_actions: u32,
    /// Family name, informational (`ground`, `flying`).
    #[serde(default)]
    pub family: Option<String>,
}

impl DatasetSpec {
    /// A spec for the cameras and actions of `info` at the model's image size.
    pub fn from_sim_info(info: &SimInfo, height: u32, width: u32) -> Self {
        Self {
            camera_names: info.cameras.iter().map(|c| c.name.clone()).collect(),
            height,
            width,
            n_actions: info.actions.len() as u32,
            family: Some(info.family.to_string()),
        }
    }
    pub fn n_cams(&self) -> usize {
        self.camera_names.len()
    }
    /// Bytes of one camera image.
    pub fn image_len(&self) -> usize {
        self.height as usize * self.width as usize * 3
    }
    fn record_len(&self) -> usize {
        self.n_cams() * self.image_len() + self.n_actions as usize * 4
    }
    /// Index of a camera by name.
    pub fn camera_index(&self, name: &str) -> Option<usize> {
        self.camera_names.iter().position(|c| c == name)
    }
}

/// Per-sample metadata, stored with each chunk.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SampleMeta {
    pub sim_id: String,
    pub episode: u64,
    pub step: u64,
    /// Signed cross-track error, m.
    pub cross_track_error: f32,
    /// Who drove the step (expert, policy, fallback, takeover).
    pub driver: Driver,
    /// The expert was intervening.
    pub intervening: bool,
    /// DAgger iteration that collected the sample (0 = expert demonstrations).
    pub dagger_iteration: u32,
    pub theme: String,
    /// Route seed of the episode (0 in datasets written before it was recorded).
    #[serde(default)]
    pub route: u64,
    /// Key of the learner's job (one episode) that collected the sample, written with the
    /// episode's chunk: the chunk *is* the record that the job is done, so a learner killed
    /// between the commit and its `state.json` never collects the episode twice.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub job: String,
}

impl SampleMeta {
    /// Where the sample's episode sorts in a dataset: by what a run decides (DAgger iteration,
    /// theme, route), never by which simulator the scheduler gave it to.
    pub fn episode_order(&self) -> (u32, &str, u64) {
        (self.dagger_iteration, self.theme.as_str(), self.route)
    }
}

/// One multi-camera sample to append.
#[derive(Clone, Debug)]
pub struct Sample {
    /// `n_cams × H × W × 3` bytes, camera-major, each camera RGB8 HWC at the dataset's size.
    pub images: Vec<u8>,
    /// The expert's action (label of the center camera; side labels add `label_correction`).
    pub expert_action: Vec<f32>,
    pub meta: SampleMeta,
}

impl Sample {
    /// Builds a sample from a received frame bundle whose images `rgb` has decoded (see
    /// [`decode_rgb8`]), resizing every camera image to the dataset's size.
    pub fn from_bundle(
        bundle: &FrameBundle<'_>,
        rgb: &[Cow<'_, [u8]>],
        spec: &DatasetSpec,
        dagger_iteration: u32,
        theme: &str,
        route: u64,
    ) -> Result<Self> {
        if rgb.len() != spec.n_cams() {
            return Err(LearnerError::Shape(format!(
                "bundle has {} images, dataset expects {}",
                rgb.len(),
                spec.n_cams()
            )));
        }
        if let Some(k) = rgb.iter().position(|i| i.is_empty()) {
            return Err(LearnerError::Shape(format!(
                "camera {k} was not rendered in this episode; a dataset needs every camera"
            )));
        }
        let (w, h) = (bundle.image.width as usize, bundle.image.height as usize);
        let mut images = Vec::with_capacity(spec.n_cams() * spec.image_len());
        for img in rgb {
            let resized = resize_rgb8(img, w, h, spec.width as usize, spec.height as usize)?;
            images.extend_from_slice(&resized);
        }
        Ok(Self {
            images,
            expert_action: bundle.expert_action.clone(),
            meta: SampleMeta {
                sim_id: bundle.sim_id.to_string(),
                episode: bundle.episode,
                step: bundle.step,
                cross_track_error: bundle.state.cross_track_error,
                driver: bundle.driver,
                intervening: bundle.state.intervening,
                dagger_iteration,
                theme: theme.to_string(),
                route,
                job: String::new(),
            },
        })
    }
}

/// The RGB8 pixels (HWC, at the bundle's declared size) of every camera of a decoded bundle:
/// raw RGB8 is borrowed, PNG and JPEG are decoded; a camera the episode left out stays empty.
/// An image that does not decode, or decodes to another size, makes the whole bundle bad:
/// the decoder is told the declared size up front, so a forged header cannot make it
/// allocate more than one declared image.
pub fn decode_rgb8<'a>(
    bundle: &FrameBundle<'a>,
) -> std::result::Result<Vec<Cow<'a, [u8]>>, WireError> {
    let spec = bundle.image;
    let (w, h) = (spec.width, spec.height);
    bundle
        .images
        .iter()
        .enumerate()
        .map(|(i, img)| {
            let img: &'a [u8] = img;
            if img.is_empty() || spec.encoding == ImageEncoding::Rgb8 {
                return Ok(Cow::Borrowed(img));
            }
            let format = match spec.encoding {
                ImageEncoding::Png => image::ImageFormat::Png,
                _ => image::ImageFormat::Jpeg,
            };
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(w);
            limits.max_image_height = Some(h);
            limits.max_alloc = Some(4 * spec.rgb8_len() as u64 + (1 << 16));
            let mut reader = image::ImageReader::with_format(std::io::Cursor::new(img), format);
            reader.limits(limits);
            let decoded = reader
                .decode()
                .map_err(|e| {
                    WireError::BadShape(format!("image {i} is not a valid {format:?}: {e}"))
                })?
                .to_rgb8();
            if decoded.width() != w || decoded.height() != h {
                return Err(WireError::BadShape(format!(
                    "image {i} decodes to {}x{}, the bundle declares {w}x{h}",
                    decoded.width(),
                    decoded.height()
                )));
            }
            Ok(Cow::Owned(decoded.into_raw()))
        })
        .collect()
}

/// Bilinear resize of an RGB8 HWC image (pixel-center aligned, like OpenCV's `INTER_LINEAR`);
/// a same-size call is a copy. Downscaling by more than 2× averages 2×2 neighbourhoods first
/// only implicitly through the bilinear taps; it is meant for modest ratios (e.g. 200 → 96).
pub fn resize_rgb8(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Result<Vec<u8>> {
    if src.len() != sw * sh * 3 {
        return Err(LearnerError::Shape(format!(
            "image has {} bytes, expected {sw}x{sh}x3 = {}",
            src.len(),
            sw * sh * 3
        )));
    }
    if sw == 0 || sh == 0 || dw == 0 || dh == 0 {
        return Err(LearnerError::Shape("zero-sized image".into()));
    }
    if sw == dw && sh == dh {
        return Ok(src.to_vec());
    }
    // Horizontal taps, computed once per column.
    let sx = sw as f32 / dw as f32;
    let cols: Vec<(usize, usize, f32)> = (0..dw)
        .map(|x| {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (sw - 1) as f32);
            let x0 = fx.floor() as usize;
            (x0, (x0 + 1).min(sw - 1), fx - x0 as f32)
        })
        .collect();
    let sy = sh as f32 / dh as f32;
    let mut out = vec![0u8; dw * dh * 3];
    for (y, row) in out.chunks_exact_mut(dw * 3).enumerate() {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (sh - 1) as f32);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(sh - 1);
        let wy = fy - y0 as f32;
        let r0 = &src[y0 * sw * 3..(y0 + 1) * sw * 3];
        let r1 = &src[y1 * sw * 3..(y1 + 1) * sw * 3];
        for (x, &(x0, x1, wx)) in cols.iter().enumerate() {
            for c in 0..3 {
                let a = r0[x0 * 3 + c] as f32 * (1.0 - wx) + r0[x1 * 3 + c] as f32 * wx;
                let b = r1[x0 * 3 + c] as f32 * (1.0 - wx) + r1[x1 * 3 + c] as f32 * wx;
                row[x * 3 + c] = (a * (1.0 - wy) + b * wy + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
    Ok(out)
}

struct Chunk {
    path: PathBuf,
    map: Mmap,
    n: usize,
    metas: Vec<SampleMeta>,
}

/// What [`Dataset::verify`] found.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct VerifyReport {
    pub chunks: usize,
    pub samples: usize,
    /// One line per problem; empty when the dataset is clean.
    pub problems: Vec<String>,
}

/// An open dataset directory. Reads are served from memory-mapped chunks.
pub struct Dataset {
    dir: PathBuf,
    spec: DatasetSpec,
    sims: BTreeMap<String, SimInfo>,
    chunks: Vec<Chunk>,
    /// Global index of each chunk's first sample.
    starts: Vec<usize>,
    len: usize,
    next_chunk: u64,
    pending: Vec<Sample>,
    /// Chunks that failed their checks on open (path, reason): skipped, reported by `verify`.
    skipped: Vec<(PathBuf, String)>,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("dir", &self.dir)
            .field("len", &self.len)
            .field("chunks", &self.chunks.len())
            .field("pending", &self.pending.len())
            .finish()
    }
}

fn fsync_dir(dir: &Path) -> Result<()> {
    File::open(dir).and_then(|f| f.sync_all()).at(dir)
}

/// Writes `bytes` to `path` atomically and durably (tmp file, fsync, rename, fsync dir).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    {
        let mut f = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .at(&tmp)?;
        f.write_all(bytes).at(&tmp)?;
        f.sync_all().at(&tmp)?;
    }
    fs::rename(&tmp, path).at(path)?;
    fsync_dir(dir)
}

fn u32_at(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes([b[off], b[off + 1], b[off + 2], b[off + 3]])
}

impl Dataset {
    /// Creates a new dataset at `dir`, or opens the existing one if its spec equals `spec`.
    /// Whether `dir` holds a dataset.
    pub fn exists(dir: impl AsRef<Path>) -> bool {
        dir.as_ref().join(SPEC_FILE).exists()
    }

    pub fn open_or_create(dir: impl AsRef<Path>, spec: &DatasetSpec) -> Result<Self> {
        let dir = dir.as_ref();
        if dir.join(SPEC_FILE).exists() {
            let ds = Self::open(dir)?;
            if &ds.spec != spec {
                return Err(LearnerError::Config(format!(
                    "dataset at {} has spec {:?}, requested {:?}",
                    dir.display(),
                    ds.spec,
                    spec
                )));
            }
            return Ok(ds);
        }
        if spec.n_cams() == 0 || spec.height == 0 || spec.width == 0 {
            return Err(LearnerError::Config(
                "dataset needs cameras and a size".into(),
            ));
        }
        fs::create_dir_all(dir.join(CHUNK_DIR)).at(dir)?;
        write_atomic(&dir.join(SIMS_FILE), b"[]")?;
        write_atomic(&dir.join(SPEC_FILE), &serde_json::to_vec_pretty(spec)?)?;
        Self::open(dir)
    }

    /// Opens an existing dataset, verifying every chunk (bad ones are skipped with a warning).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let spec_path = dir.join(SPEC_FILE);
        let spec: DatasetSpec = serde_json::from_slice(&fs::read(&spec_path).at(&spec_path)?)?;
        let sims_path = dir.join(SIMS_FILE);
        let sims: Vec<SimInfo> = match fs::read(&sims_path) {
            Ok(b) => serde_json::from_slice(&b)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(e).at(&sims_path),
        };
        let cdir = dir.join(CHUNK_DIR);
        fs::create_dir_all(&cdir).at(&cdir)?;
        let mut names: Vec<(u64, PathBuf)> = Vec::new();
        for entry in fs::read_dir(&cdir).at(&cdir)? {
            let path = entry.at(&cdir)?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if name.ends_with(".tmp") {
                tracing::warn!("removing unfinished chunk {}", path.display());
                let _ = fs::remove_file(&path);
                continue;
            }
            if let Some(num) = name
                .strip_prefix("chunk-")
                .and_then(|s| s.strip_suffix(".eqc"))
                .and_then(|s| s.parse::<u64>().ok())
            {
                names.push((num, path));
            }
        }
        names.sort();
        let next_chunk = names.last().map_or(0, |(n, _)| n + 1);
        let mut ds = Self {
            dir,
            spec,
            sims: sims.into_iter().map(|s| (s.sim_id.clone(), s)).collect(),
            chunks: Vec::new(),
            starts: Vec::new(),
            len: 0,
            next_chunk,
            pending: Vec::new(),
            skipped: Vec::new(),
        };
        for (_, path) in names {
            match ds.load_chunk(&path) {
                Ok(c) => ds.push_chunk(c),
                Err(e) => {
                    tracing::warn!("skipping chunk {}: {e}", path.display());
                    ds.skipped.push((path, e.to_string()));
                }
            }
        }
        Ok(ds)
    }

    /// Chunks are kept in a canonical order, by what their first sample is (DAgger iteration,
    /// theme, route, step), not by when they arrived: several simulators finish episodes in
    /// whatever order the scheduler gives, and training must not depend on it. Ties keep the
    /// arrival order. A learner that writes one episode per chunk thus gets the same sample
    /// indices from the same episodes in every run.
    fn push_chunk(&mut self, c: Chunk) {
        fn key(c: &Chunk) -> Option<((u32, &str, u64), u64)> {
            c.metas.first().map(|m| (m.episode_order(), m.step))
        }
        let k = key(&c);
        let at = self.chunks.partition_point(|o| key(o) <= k);
        self.chunks.insert(at, c);
        // Offsets before the insertion point are unchanged.
        self.starts.truncate(at);
        let mut start = match at {
            0 => 0,
            _ => self.starts[at - 1] + self.chunks[at - 1].n,
        };
        for c in &self.chunks[at..] {
            self.starts.push(start);
            start += c.n;
        }
        self.len = start;
    }

    fn load_chunk(&self, path: &Path) -> Result<Chunk> {
        let corrupt = |reason: String| LearnerError::Corrupt {
            path: path.to_path_buf(),
            reason,
        };
        let file = File::open(path).at(path)?;
        // SAFETY: chunk files are immutable once renamed into place (never rewritten), so the
        // mapping cannot change under us while it is alive.
        let map = unsafe { Mmap::map(&file) }.at(path)?;
        if map.len() < HEADER_LEN {
            return Err(corrupt(format!(
                "{} bytes, shorter than the header",
                map.len()
            )));
        }
        if &map[..8] != MAGIC {
            return Err(corrupt("bad magic".into()));
        }
        if u32_at(&map, 44) != crc32fast::hash(&map[..44]) {
            return Err(corrupt("header CRC mismatch".into()));
        }
        let format = u32_at(&map, 8);
        if format != FORMAT {
            return Err(corrupt(format!("unknown chunk format {format}")));
        }
        let n = u32_at(&map, 12) as usize;
        let shape = [
            u32_at(&map, 16),
            u32_at(&map, 20),
            u32_at(&map, 24),
            u32_at(&map, 28),
        ];
        let want = [
            self.spec.n_cams() as u32,
            self.spec.height,
            self.spec.width,
            self.spec.n_actions,
        ];
        if shape != want {
            return Err(corrupt(format!("chunk shape {shape:?}, dataset {want:?}")));
        }
        let meta_len = u32_at(&map, 32) as usize;
        let rec_end = HEADER_LEN + n * self.spec.record_len();
        let expected = rec_end + meta_len;
        if map.len() != expected {
            return Err(corrupt(format!(
                "{} bytes, expected {expected} (torn write?)",
                map.len()
            )));
        }
        if crc32fast::hash(&map[HEADER_LEN..]) != u32_at(&map, 36) {
            return Err(corrupt("payload CRC mismatch".into()));
        }
        let metas: Vec<SampleMeta> = serde_json::from_slice(&map[rec_end..])
            .map_err(|e| corrupt(format!("metadata: {e}")))?;
        if metas.len() != n {
            return Err(corrupt(format!(
                "{} metadata entries for {n} samples",
                metas.len()
            )));
        }
        #[cfg(unix)]
        {
            // Training reads records in random order.
            let _ = map.advise(memmap2::Advice::Random);
        }
        Ok(Chunk {
            path: path.to_path_buf(),
            map,
            n,
            metas,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }
    /// Durable (committed) samples.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Appended but not yet committed samples.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }
    /// Number of chunk files loaded.
    pub fn chunk_count(&self) -> usize {
        self.chunks.len()
    }
    /// Paths of the loaded chunk files, in order.
    pub fn chunk_paths(&self) -> Vec<&Path> {
        self.chunks.iter().map(|c| c.path.as_path()).collect()
    }

    /// Records (durably) a simulator's description; its cameras and actions must match the spec.
    /// Must be called before appending samples of that simulator.
    pub fn register_sim(&mut self, info: &SimInfo) -> Result<()> {
        let names: Vec<&str> = info.cameras.iter().map(|c| c.name.as_str()).collect();
        if names
            != self
                .spec
                .camera_names
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>()
        {
            return Err(LearnerError::Config(format!(
                "sim {} cameras {names:?} do not match dataset cameras {:?}",
                info.sim_id, self.spec.camera_names
            )));
        }
        if info.actions.len() != self.spec.n_actions as usize
            || info
                .cameras
                .iter()
                .any(|c| c.label_correction.len() != self.spec.n_actions as usize)
        {
            return Err(LearnerError::Config(format!(
                "sim {}: actions / label corrections must have {} entries",
                info.sim_id, self.spec.n_actions
            )));
        }
        if self.sims.get(&info.sim_id) == Some(info) {
            return Ok(());
        }
        if self.sims.contains_key(&info.sim_id) {
            tracing::warn!(
                "sim {} re-registered with a different description",
                info.sim_id
            );
        }
        self.sims.insert(info.sim_id.clone(), info.clone());
        let all: Vec<&SimInfo> = self.sims.values().collect();
        write_atomic(&self.dir.join(SIMS_FILE), &serde_json::to_vec_pretty(&all)?)
    }

    /// Registered simulators.
    pub fn sims(&self) -> impl Iterator<Item = &SimInfo> {
        self.sims.values()
    }
    /// The `(min, max)` of each action over the simulators registered here (the widest, when
    /// simulators of one family declare different limits).
    pub fn action_ranges(&self) -> Result<Vec<(f32, f32)>> {
        let n = self.spec.n_actions as usize;
        let mut r: Option<Vec<(f32, f32)>> = None;
        for info in self.sims.values() {
            if info.actions.len() != n {
                return Err(LearnerError::Shape(format!(
                    "simulator {} declares {} actions, the dataset {n}",
                    info.sim_id,
                    info.actions.len()
                )));
            }
            let this = info.actions.iter().map(|a| (a.min, a.max));
            r = Some(match r {
                None => this.collect(),
                Some(v) => v
                    .into_iter()
                    .zip(this)
                    .map(|((a, b), (c, d))| (a.min(c), b.max(d)))
                    .collect(),
            });
        }
        r.ok_or_else(|| LearnerError::NotFound(format!("a simulator in {}", self.dir.display())))
    }

    pub fn sim_info(&self, sim_id: &str) -> Option<&SimInfo> {
        self.sims.get(sim_id)
    }

    /// Buffers a sample (validated: sizes, finite action, registered sim). Not durable until
    /// [`Self::commit`].
    pub fn append(&mut self, sample: Sample) -> Result<()> {
        let want = self.spec.n_cams() * self.spec.image_len();
        if sample.images.len() != want {
            return Err(LearnerError::Shape(format!(
                "sample has {} image bytes, expected {want}",
                sample.images.len()
            )));
        }
        if sample.expert_action.len() != self.spec.n_actions as usize {
            return Err(LearnerError::Shape(format!(
                "action has {} values, expected {}",
                sample.expert_action.len(),
                self.spec.n_actions
            )));
        }
        if sample.expert_action.iter().any(|a| !a.is_finite()) {
            return Err(LearnerError::Shape("non-finite action".into()));
        }
        if !self.sims.contains_key(&sample.meta.sim_id) {
            return Err(LearnerError::NotFound(format!(
                "sim {} is not registered with the dataset",
                sample.meta.sim_id
            )));
        }
        self.pending.push(sample);
        Ok(())
    }

    /// Writes the buffered samples as one chunk, durably, then counts them. Returns the durable
    /// sample count. A no-op when nothing is pending.
    pub fn commit(&mut self) -> Result<usize> {
        if self.pending.is_empty() {
            return Ok(self.len);
        }
        let n = self.pending.len();
        let metas: Vec<&SampleMeta> = self.pending.iter().map(|s| &s.meta).collect();
        let meta = serde_json::to_vec(&metas)?;
        let mut buf = Vec::with_capacity(HEADER_LEN + n * self.spec.record_len() + meta.len());
        buf.extend_from_slice(MAGIC);
        for v in [
            FORMAT,
            n as u32,
            self.spec.n_cams() as u32,
            self.spec.height,
            self.spec.width,
            self.spec.n_actions,
            meta.len() as u32,
            0, // payload CRC, filled below
        ] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        buf.extend_from_slice(&[0u8; 4]); // header CRC
        buf.resize(HEADER_LEN, 0);
        for s in &self.pending {
            buf.extend_from_slice(&s.images);
            for a in &s.expert_action {
                buf.extend_from_slice(&a.to_le_bytes());
            }
        }
        buf.extend_from_slice(&meta);
        let pcrc = crc32fast::hash(&buf[HEADER_LEN..]);
        buf[36..40].copy_from_slice(&pcrc.to_le_bytes());
        let hcrc = crc32fast::hash(&buf[..44]);
        buf[44..48].copy_from_slice(&hcrc.to_le_bytes());

        let path = self
            .dir
            .join(CHUNK_DIR)
            .join(format!("chunk-{:08}.eqc", self.next_chunk));
        write_atomic(&path, &buf)?;
        self.next_chunk += 1;
        let chunk = self.load_chunk(&path)?;
        self.push_chunk(chunk);
        self.pending.clear();
        Ok(self.len)
    }

    fn locate(&self, i: usize) -> (&Chunk, usize) {
        assert!(i < self.len, "sample {i} out of range (len {})", self.len);
        let c = self.starts.partition_point(|&s| s <= i) - 1;
        (&self.chunks[c], i - self.starts[c])
    }

    fn record(&self, i: usize) -> &[u8] {
        let (c, k) = self.locate(i);
        let rl = self.spec.record_len();
        &c.map[HEADER_LEN + k * rl..HEADER_LEN + (k + 1) * rl]
    }

    /// RGB8 HWC bytes of camera `cam` of sample `i`. Panics if out of range.
    pub fn image(&self, i: usize, cam: usize) -> &[u8] {
        let il = self.spec.image_len();
        &self.record(i)[cam * il..(cam + 1) * il]
    }

    /// The expert action of sample `i`.
    pub fn action(&self, i: usize) -> Vec<f32> {
        let off = self.spec.n_cams() * self.spec.image_len();
        self.record(i)[off..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }

    /// Checks what opening does not: every chunk holds one whole episode of one simulator with
    /// consecutive steps, no episode or job is stored twice, every action is finite, and every
    /// sample's simulator is registered with a rig matching the spec. Chunks skipped on open
    /// (CRC, length, shape) are reported too.
    pub fn verify(&self) -> VerifyReport {
        let mut problems: Vec<String> = self
            .skipped
            .iter()
            .map(|(p, e)| format!("{}: skipped on open: {e}", p.display()))
            .collect();
        let mut episodes: BTreeMap<(&str, u64), &Path> = BTreeMap::new();
        let mut jobs: BTreeMap<&str, &Path> = BTreeMap::new();
        for (c, &start) in self.chunks.iter().zip(&self.starts) {
            let name = c.path.display();
            let Some(first) = c.metas.first() else {
                problems.push(format!("{name}: empty chunk"));
                continue;
            };
            for (k, m) in c.metas.iter().enumerate() {
                if (m.sim_id.as_str(), m.episode) != (first.sim_id.as_str(), first.episode) {
                    problems.push(format!("{name}: sample {k} is from another episode"));
                    break;
                }
                if m.step != first.step + k as u64 {
                    problems.push(format!(
                        "{name}: step {} where {} was due (a gap)",
                        m.step,
                        first.step + k as u64
                    ));
                    break;
                }
            }
            if let Some(other) = episodes.insert((first.sim_id.as_str(), first.episode), &c.path) {
                problems.push(format!(
                    "{name}: episode {} of {} is also in {}",
                    first.episode,
                    first.sim_id,
                    other.display()
                ));
            }
            if !first.job.is_empty() {
                if let Some(other) = jobs.insert(first.job.as_str(), &c.path) {
                    problems.push(format!(
                        "{name}: job {} is also in {}",
                        first.job,
                        other.display()
                    ));
                }
            }
            if !self.sims.contains_key(&first.sim_id) {
                problems.push(format!(
                    "{name}: simulator {} is not registered",
                    first.sim_id
                ));
            }
            if (0..c.n).any(|k| self.action(start + k).iter().any(|a| !a.is_finite())) {
                problems.push(format!("{name}: non-finite expert action"));
            }
        }
        for info in self.sims.values() {
            if info.cameras.len() != self.spec.n_cams()
                || info
                    .cameras
                    .iter()
                    .any(|c| c.label_correction.len() != self.spec.n_actions as usize)
            {
                problems.push(format!(
                    "simulator {}: its rig does not match the dataset's",
                    info.sim_id
                ));
            }
        }
        VerifyReport {
            chunks: self.chunks.len(),
            samples: self.len,
            problems,
        }
    }

    /// Job keys of every committed sample (see [`SampleMeta::job`]).
    pub fn job_keys(&self) -> std::collections::BTreeSet<&str> {
        self.metas()
            .map(|m| m.job.as_str())
            .filter(|k| !k.is_empty())
            .collect()
    }

    pub fn meta(&self, i: usize) -> &SampleMeta {
        let (c, k) = self.locate(i);
        &c.metas[k]
    }

    /// Every sample's metadata, in index order.
    pub fn metas(&self) -> impl Iterator<Item = &SampleMeta> {
        self.chunks.iter().flat_map(|c| c.metas.iter())
    }

    /// The label correction of camera `cam` for sample `i`, from its simulator's stored SimInfo.
    pub fn label_correction(&self, i: usize, cam: usize) -> Result<&[f32]> {
        let sim = &self.meta(i).sim_id;
        let info = self
            .sims
            .get(sim)
            .ok_or_else(|| LearnerError::NotFound(format!("SimInfo of {sim}")))?;
        Ok(&info.cameras[cam].label_correction)
    }

    /// `[B, cams.len(), 3, H, W]` float images in `[0, 1]` on `device`, gathered from the maps.
    pub fn batch_images(&self, indices: &[usize], cams: &[usize], device: Device) -> Tensor {
        let il = self.spec.image_len();
        let mut buf = Vec::with_capacity(indices.len() * cams.len() * il);
        for &i in indices {
            let rec = self.record(i);
            for &c in cams {
                buf.extend_from_slice(&rec[c * il..(c + 1) * il]);
            }
        }
        let t = Tensor::from_slice(&buf).view([
            indices.len() as i64,
            cams.len() as i64,
            self.spec.height as i64,
            self.spec.width as i64,
            3,
        ]);
        crate::model::u8_hwc_to_float(&t, device)
    }

    /// `[B, n_actions]` expert actions.
    pub fn batch_actions(&self, indices: &[usize], device: Device) -> Tensor {
        let mut v = Vec::with_capacity(indices.len() * self.spec.n_actions as usize);
        for &i in indices {
            v.extend(self.action(i));
        }
        Tensor::from_slice(&v)
            .view([indices.len() as i64, self.spec.n_actions as i64])
            .to_kind(Kind::Float)
            .to_device(device)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use bridge::wire::{ActionSpec, CameraInfo, EpisodeInfo, Family, ImageSpec, Pose};

    /// DAgger's labels: whatever drove a step (the policy, a takeover), the sample keeps the
    /// expert's action for the state the images show, never the applied one.
    #[test]
    fn a_policy_driven_step_is_labelled_with_the_experts_action() {
        use bridge::wire::{Driver, FrameBundle, ImageEncoding, VehicleState, SCHEMA_VERSION};
        let spec = DatasetSpec {
            camera_names: vec!["center".into()],
            height: 2,
            width: 2,
            n_actions: 1,
            family: Some("ground".into()),
        };
        let img = vec![7u8; 2 * 2 * 3];
        let bundle = FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: "s".into(),
            episode: 3,
            step: 5,
            sim_time: 0.25,
            image: ImageSpec {
                width: 2,
                height: 2,
                encoding: ImageEncoding::Rgb8,
            },
            images: vec![serde_bytes::Bytes::new(&img)],
            expert_action: vec![0.1],
            applied_action: vec![0.9],
            driver: Driver::Policy,
            state: VehicleState {
                position: [0.0; 3],
                yaw: 0.0,
                speed: 5.0,
                cross_track_error: 0.4,
                vertical_error: 0.0,
                progress: 0.1,
                intervening: false,
                interventions: 0,
            },
            done: false,
            route: None,
        };
        let rgb = vec![std::borrow::Cow::Borrowed(img.as_slice())];
        let s = Sample::from_bundle(&bundle, &rgb, &spec, 2, "urban", 7).unwrap();
        assert_eq!(s.expert_action, vec![0.1]);
        assert_eq!(s.meta.driver, Driver::Policy);
        assert_eq!((s.meta.dagger_iteration, s.meta.route), (2, 7));
    }

    pub fn sim_info(sim_id: &str, names: &[&str], corr: &[f32]) -> SimInfo {
        SimInfo {
            version: bridge::wire::SCHEMA_VERSION,
            sim_id: sim_id.into(),
            family: Family::Ground,
            simulator: "test".into(),
            cameras: names
                .iter()
                .zip(corr)
                .map(|(n, c)| CameraInfo {
                    name: n.to_string(),
                    pose: Pose::default(),
                    hfov_deg: 60.0,
                    label_correction: vec![*c],
                })
                .collect(),
            image: ImageSpec {
                width: 16,
                height: 8,
                encoding: ImageEncoding::Rgb8,
            },
            actions: vec![ActionSpec {
                name: "steer".into(),
                unit: "".into(),
                min: -1.0,
                max: 1.0,
            }],
            episode: EpisodeInfo {
                dt: 0.1,
                max_steps: 100,
                lockstep: true,
                action_deadline_ms: 100,
                takeover_s: 6.0,
                themes: vec!["rural".into()],
            },
        }
    }

    pub fn meta(sim: &str, step: u64) -> SampleMeta {
        SampleMeta {
            sim_id: sim.into(),
            episode: 0,
            step,
            cross_track_error: 0.1,
            driver: Driver::Expert,
            intervening: false,
            dagger_iteration: 0,
            theme: "rural".into(),
            route: 0,
            job: String::new(),
        }
    }

    fn spec() -> DatasetSpec {
        DatasetSpec {
            camera_names: vec!["left".into(), "center".into(), "right".into()],
            height: 4,
            width: 6,
            n_actions: 1,
            family: Some("ground".into()),
        }
    }

    fn sample(k: u8) -> Sample {
        Sample {
            images: (0..3 * 4 * 6 * 3)
                .map(|x| (x as u8).wrapping_add(k))
                .collect(),
            expert_action: vec![k as f32 / 10.0],
            meta: meta("s0", k as u64),
        }
    }

    #[test]
    fn episodes_are_indexed_in_canonical_order_whatever_order_they_arrive_in() {
        let dir = tempfile::tempdir().unwrap();
        let mut ds = dataset_with_s0(dir.path());
        // Episodes of routes 7, 3 and 5 finish in that order, each committed as it ends.
        for route in [7u64, 3, 5] {
            for step in 0..2u8 {
                let mut s = sample(route as u8 * 10 + step);
                s.meta.step = step as u64;
                s.meta.route = route;
                ds.append(s).unwrap();
            }
            ds.commit().unwrap();
        }
        let order =
            |ds: &Dataset| -> Vec<(u64, u64)> { ds.metas().map(|m| (m.route, m.step)).collect() };
        let want = vec![(3, 0), (3, 1), (5, 0), (5, 1), (7, 0), (7, 1)];
        assert_eq!(order(&ds), want);
        assert_eq!(ds.action(2), vec![5.0]);
        let reopened = Dataset::open(dir.path()).unwrap();
        assert_eq!(order(&reopened), want);
        assert_eq!(reopened.action(5), vec![7.1]);
    }

    /// A new dataset of [`spec`] at `dir` with simulator s0 registered.
    fn dataset_with_s0(dir: &Path) -> Dataset {
        let mut ds = Dataset::open_or_create(dir, &spec()).unwrap();
        ds.register_sim(&sim_info(
            "s0",
            &["left", "center", "right"],
            &[0.05, 0.0, -0.05],
        ))
        .unwrap();
        ds
    }

    /// One committed episode of `steps` on simulator s0, `episode`, with job key `job`.
    fn commit_episode(ds: &mut Dataset, episode: u64, steps: &[u64], job: &str) {
        for &step in steps {
            let mut s = sample(step as u8);
            s.meta.step = step;
            s.meta.episode = episode;
            s.meta.job = job.into();
            ds.append(s).unwrap();
        }
        ds.commit().unwrap();
    }

    #[test]
    fn verify_finds_duplicates_gaps_bad_values_and_torn_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let mut ds = dataset_with_s0(dir.path());
        commit_episode(&mut ds, 0, &[0, 1, 2], "collect/a/route-1");
        commit_episode(&mut ds, 1, &[0, 1, 2], "collect/a/route-2");
        let clean = ds.verify();
        assert_eq!((clean.chunks, clean.samples), (2, 6));
        assert!(clean.problems.is_empty(), "{:?}", clean.problems);
        // The same job again (a resume that collected it twice), a step gap, the same episode
        // of the same simulator twice. (Non-finite actions are refused by `append` already.)
        commit_episode(&mut ds, 2, &[0, 1], "collect/a/route-1");
        commit_episode(&mut ds, 3, &[0, 2], "collect/a/route-3");
        commit_episode(&mut ds, 3, &[5], "collect/a/route-4");
        let r = ds.verify();
        let has = |what: &str| r.problems.iter().any(|p| p.contains(what));
        assert!(has("job collect/a/route-1 is also in"), "{:?}", r.problems);
        assert!(has("step 2 where 1 was due"), "{:?}", r.problems);
        assert!(has("episode 3 of s0 is also in"), "{:?}", r.problems);
        assert_eq!(r.problems.len(), 3, "{:?}", r.problems);
        // A torn chunk is skipped on open, and verify says so.
        let path = ds.chunk_paths()[0].to_path_buf();
        let len = std::fs::metadata(&path).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(len - 5)
            .unwrap();
        let r = Dataset::open(dir.path()).unwrap().verify();
        assert!(
            r.problems.iter().any(|p| p.contains("skipped on open")),
            "{:?}",
            r.problems
        );
    }

    #[test]
    fn append_commit_reopen_and_truncated_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let mut ds = Dataset::open_or_create(dir.path(), &spec()).unwrap();
        assert!(ds.append(sample(0)).is_err(), "unregistered sim");
        ds.register_sim(&sim_info(
            "s0",
            &["left", "center", "right"],
            &[0.05, 0.0, -0.05],
        ))
        .unwrap();
        for k in 0..3 {
            ds.append(sample(k)).unwrap();
        }
        assert_eq!(ds.len(), 0);
        assert_eq!(ds.commit().unwrap(), 3);
        for k in 3..5 {
            ds.append(sample(k)).unwrap();
        }
        assert_eq!(ds.commit().unwrap(), 5);
        for k in 5..9 {
            ds.append(sample(k)).unwrap();
        }
        assert_eq!(ds.commit().unwrap(), 9);
        ds.append(sample(42)).unwrap(); // never committed: lost on "crash"
        assert_eq!(ds.image(4, 1), &sample(4).images[72..144]);
        assert_eq!(ds.action(7), vec![0.7]);
        assert_eq!(ds.meta(8).step, 8);
        assert_eq!(ds.label_correction(2, 0).unwrap(), &[0.05]);
        let last = ds.chunk_paths()[2].to_path_buf();
        drop(ds);

        let ds = Dataset::open(dir.path()).unwrap();
        assert_eq!(ds.len(), 9);
        assert_eq!(ds.chunk_count(), 3);
        drop(ds);

        // Really truncate the last chunk's bytes: a torn write.
        let f = OpenOptions::new().write(true).open(&last).unwrap();
        let l = f.metadata().unwrap().len();
        f.set_len(l - 10).unwrap();
        drop(f);
        // And leave a stray tmp file, as a crash during commit would.
        fs::write(dir.path().join("chunks/chunk-00000009.eqc.tmp"), b"junk").unwrap();
        let mut ds = Dataset::open(dir.path()).unwrap();
        assert_eq!(ds.len(), 5);
        assert_eq!(ds.chunk_count(), 2);
        for k in 0..5 {
            assert_eq!(ds.action(k), vec![k as f32 / 10.0]);
        }
        // A later commit does not reuse the bad chunk's name.
        ds.append(sample(50)).unwrap();
        assert_eq!(ds.commit().unwrap(), 6);
        assert_eq!(Dataset::open(dir.path()).unwrap().len(), 6);

        // Corrupt a byte in the middle chunk: only that chunk is dropped.
        let mid = ds.chunk_paths()[1].to_path_buf();
        drop(ds);
        let mut bytes = fs::read(&mid).unwrap();
        bytes[HEADER_LEN + 3] ^= 0xff;
        fs::write(&mid, &bytes).unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        assert_eq!(ds.len(), 4);
        assert_eq!(ds.action(3), vec![5.0]);
    }

    #[test]
    fn batch_tensor_layout() {
        tch::set_num_threads(1);
        let dir = tempfile::tempdir().unwrap();
        let mut ds = dataset_with_s0(dir.path());
        for k in 0..4 {
            ds.append(sample(k)).unwrap();
        }
        ds.commit().unwrap();
        let t = ds.batch_images(&[2, 0], &[1, 2], Device::Cpu);
        assert_eq!(t.size(), vec![2, 2, 3, 4, 6]);
        // Pixel (y=1, x=2), channel 1 of camera 1 of sample 2.
        let img = ds.image(2, 1);
        let v = img[(6 + 2) * 3 + 1] as f64 / 255.0;
        assert!((t.double_value(&[0, 0, 1, 1, 2]) - v).abs() < 1e-6);
        assert_eq!(ds.batch_actions(&[3, 1], Device::Cpu).size(), vec![2, 1]);
        // Spec mismatch is refused.
        let mut other = spec();
        other.width = 8;
        assert!(Dataset::open_or_create(dir.path(), &other).is_err());
    }

    #[test]
    fn resize_behaviour() {
        let src: Vec<u8> = (0..4 * 2 * 3).map(|x| x as u8 * 10).collect();
        assert_eq!(resize_rgb8(&src, 4, 2, 4, 2).unwrap(), src);
        let up = resize_rgb8(&src, 4, 2, 8, 4).unwrap();
        assert_eq!(up.len(), 8 * 4 * 3);
        let flat = vec![77u8; 200 * 66 * 3];
        assert!(resize_rgb8(&flat, 200, 66, 96, 32)
            .unwrap()
            .iter()
            .all(|&v| v == 77));
        assert!(resize_rgb8(&src, 5, 2, 4, 2).is_err());
    }
}
