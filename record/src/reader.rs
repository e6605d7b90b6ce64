//! Reads a recording back into episodes. A file cut short (a recorder killed, a disk full) is
//! read up to its last whole record and the cut is reported; a file that is not an equibridge
//! recording, or whose records are damaged, is refused with its path and the byte offset.

use crate::format::{self, ActionMsg, ImageMsg, StepMsg, Topic};
use crate::RecordError;
use bridge::wire::{RouteTag, SimInfo};
use mcap::records::Record;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// One recorded bundle with its images (empty for a camera the bundle did not carry), in the
/// simulator's camera order.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedStep {
    pub step: StepMsg,
    pub images: Vec<Vec<u8>>,
    /// The action the learner answered this step with, when one was recorded.
    pub action: Option<Vec<f32>>,
}

/// The steps of one episode of one simulator, in step order.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedEpisode {
    pub sim_id: String,
    pub episode: u64,
    pub route: Option<RouteTag>,
    pub steps: Vec<RecordedStep>,
}

impl RecordedEpisode {
    /// Ends with a `done` bundle and has every step from 0 on.
    pub fn is_whole(&self) -> bool {
        self.steps.last().is_some_and(|s| s.step.done)
            && self
                .steps
                .iter()
                .enumerate()
                .all(|(i, s)| s.step.step == i as u64)
    }

    /// Cameras every step carried.
    pub fn cameras(&self) -> Vec<String> {
        let Some(first) = self.steps.first() else {
            return Vec::new();
        };
        first
            .step
            .cameras
            .iter()
            .filter(|c| self.steps.iter().all(|s| s.step.cameras.contains(c)))
            .cloned()
            .collect()
    }
}

/// A recording, read whole.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    pub path: PathBuf,
    /// The last description of each simulator.
    pub sims: BTreeMap<String, SimInfo>,
    /// Every episode seen, by simulator then episode number.
    pub episodes: Vec<RecordedEpisode>,
    pub messages: u64,
    /// Where the file was cut short, if it was: everything before this offset was read.
    pub truncated_at: Option<u64>,
}

struct Channels {
    topics: HashMap<u16, Topic>,
}

#[derive(Default)]
struct Builder {
    sims: BTreeMap<String, SimInfo>,
    steps: BTreeMap<(String, u64, u64), StepMsg>,
    images: HashMap<(String, u64, u64, String), Vec<u8>>,
    actions: HashMap<(String, u64, u64), Vec<f32>>,
    messages: u64,
}

impl Builder {
    /// Images are matched to their step by the publish time each carries (the step's
    /// simulated time) and arrive just before their step message.
    fn message(
        &mut self,
        topic: &Topic,
        data: &[u8],
        pending_images: &mut HashMap<String, Vec<(String, Vec<u8>)>>,
    ) -> Result<(), String> {
        self.messages += 1;
        let json = |e: serde_json::Error| format!("{topic:?}: {e}");
        match topic {
            Topic::Info(_) => {
                let info: SimInfo = serde_json::from_slice(data).map_err(json)?;
                self.sims.insert(info.sim_id.clone(), info);
            }
            Topic::Camera(sim, cam) => {
                let img: ImageMsg = serde_json::from_slice(data).map_err(json)?;
                let bytes = img.bytes().map_err(|e| format!("{topic:?}: base64: {e}"))?;
                pending_images
                    .entry(sim.clone())
                    .or_default()
                    .push((cam.clone(), bytes));
            }
            Topic::Step(sim) => {
                let s: StepMsg = serde_json::from_slice(data).map_err(json)?;
                for (cam, bytes) in pending_images.remove(sim).unwrap_or_default() {
                    self.images
                        .insert((sim.clone(), s.episode, s.step, cam), bytes);
                }
                self.steps.insert((sim.clone(), s.episode, s.step), s);
            }
            Topic::Action(sim) => {
                let a: ActionMsg = serde_json::from_slice(data).map_err(json)?;
                self.actions
                    .insert((sim.clone(), a.episode, a.step), a.values);
            }
        }
        Ok(())
    }

    fn finish(mut self, path: &Path, truncated_at: Option<u64>) -> Recording {
        let mut episodes: Vec<RecordedEpisode> = Vec::new();
        for ((sim, ep, step), s) in std::mem::take(&mut self.steps) {
            let names: Vec<String> = self
                .sims
                .get(&sim)
                .map(|i| i.cameras.iter().map(|c| c.name.clone()).collect())
                .unwrap_or_default();
            let images = names
                .iter()
                .map(|n| {
                    self.images
                        .remove(&(sim.clone(), ep, step, n.clone()))
                        .unwrap_or_default()
                })
                .collect();
            let action = self.actions.remove(&(sim.clone(), ep, step));
            let rec = RecordedStep {
                step: s,
                images,
                action,
            };
            match episodes.last_mut() {
                Some(e) if e.sim_id == sim && e.episode == ep => e.steps.push(rec),
                _ => episodes.push(RecordedEpisode {
                    sim_id: sim.clone(),
                    episode: ep,
                    route: rec.step.route.clone(),
                    steps: vec![rec],
                }),
            }
        }
        Recording {
            path: path.to_path_buf(),
            sims: self.sims,
            episodes,
            messages: self.messages,
            truncated_at,
        }
    }
}

impl Recording {
    pub fn open(path: &Path) -> Result<Recording, RecordError> {
        let file = std::fs::File::open(path).map_err(|e| RecordError::Io(path.to_path_buf(), e))?;
        // SAFETY: the map is read-only and lives only inside this call; a recording that
        // another process is still appending to only grows, which the walk treats as a cut.
        let map = unsafe { memmap2::Mmap::map(&file) }
            .map_err(|e| RecordError::Io(path.to_path_buf(), e))?;
        Self::from_bytes(path, &map)
    }

    /// Reads `buf`, the bytes of the file at `path` (named in errors).
    pub fn from_bytes(path: &Path, buf: &[u8]) -> Result<Recording, RecordError> {
        let bad = |offset: u64, what: String| RecordError::Read {
            path: path.to_path_buf(),
            offset,
            what,
        };
        if buf.len() < format::MAGIC.len() || &buf[..format::MAGIC.len()] != format::MAGIC {
            return Err(bad(
                0,
                "not an MCAP file (no MCAP magic at the start)".into(),
            ));
        }
        let mut chans = Channels {
            topics: HashMap::new(),
        };
        let mut b = Builder::default();
        let mut pending: HashMap<String, Vec<(String, Vec<u8>)>> = HashMap::new();
        let mut off = format::MAGIC.len();
        let mut saw_header = false;
        let mut truncated_at = None;
        let mut ended = false;
        while off < buf.len() {
            if buf.len() - off < 9 {
                truncated_at = Some(off as u64);
                break;
            }
            let op = buf[off];
            let mut len8 = [0u8; 8];
            len8.copy_from_slice(&buf[off + 1..off + 9]);
            let len = u64::from_le_bytes(len8);
            let start = off + 9;
            if len > (buf.len() - start) as u64 {
                truncated_at = Some(off as u64);
                break;
            }
            let body = &buf[start..start + len as usize];
            let rec = mcap::read::parse_record(op, body)
                .map_err(|e| bad(off as u64, format!("record 0x{op:02x}: {e}")))?;
            match rec {
                Record::Header(h) => {
                    if h.profile != format::PROFILE {
                        return Err(bad(
                            off as u64,
                            format!(
                                "an MCAP file, but not an equibridge recording (profile {:?}, expected {:?})",
                                h.profile,
                                format::PROFILE
                            ),
                        ));
                    }
                    saw_header = true;
                }
                Record::Chunk { header, data } => {
                    let reader = mcap::read::ChunkReader::new(header, &data)
                        .map_err(|e| bad(off as u64, format!("chunk: {e}")))?;
                    for r in reader {
                        let r = r.map_err(|e| bad(off as u64, format!("in chunk: {e}")))?;
                        take(r, &mut chans, &mut b, &mut pending)
                            .map_err(|w| bad(off as u64, w))?;
                    }
                }
                Record::DataEnd(_) | Record::Footer(_) => {
                    ended = true;
                    break;
                }
                other => {
                    take(other, &mut chans, &mut b, &mut pending).map_err(|w| bad(off as u64, w))?
                }
            }
            if !saw_header {
                return Err(bad(
                    off as u64,
                    "the first record is not an MCAP header".into(),
                ));
            }
            off = start + len as usize;
        }
        if !saw_header {
            return Err(bad(off as u64, "no MCAP header".into()));
        }
        if !ended {
            // Whole records up to the end, but no data-end record: cut at a record boundary.
            truncated_at.get_or_insert(buf.len() as u64);
        }
        Ok(b.finish(path, truncated_at))
    }

    /// The whole episodes of `sim`, in episode order.
    pub fn whole_episodes<'a>(&'a self, sim: &'a str) -> impl Iterator<Item = &'a RecordedEpisode> {
        self.episodes
            .iter()
            .filter(move |e| e.sim_id == sim && e.is_whole())
    }
}

fn take(
    r: Record<'_>,
    chans: &mut Channels,
    b: &mut Builder,
    pending: &mut HashMap<String, Vec<(String, Vec<u8>)>>,
) -> Result<(), String> {
    match r {
        Record::Channel(c) => {
            if let Some(t) = Topic::parse(&c.topic) {
                chans.topics.insert(c.id, t);
            }
        }
        Record::Message { header, data } => {
            let Some(topic) = chans.topics.get(&header.channel_id) else {
                // A channel of another tool: not ours to interpret.
                return Ok(());
            };
            b.message(topic, &data, pending)?;
        }
        _ => {}
    }
    Ok(())
}
