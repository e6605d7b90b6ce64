//! Writes the bridge's traffic into an MCAP file (see [`crate::format`]).

use crate::format::{self, ActionMsg, ImageMsg, StepMsg};
use crate::RecordError;
use bridge::wire::{Action, FrameBundle, SimInfo};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

fn to_json<T: serde::Serialize>(v: &T) -> Result<Vec<u8>, RecordError> {
    serde_json::to_vec(v).map_err(|e| RecordError::Json(e.to_string()))
}

/// Counts of what a sink wrote.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SinkStats {
    pub sims: usize,
    pub bundles: u64,
    pub images: u64,
    pub actions: u64,
    pub episodes: u64,
}

/// An MCAP file being written. Every chunk is whole on disk once [`McapSink::flush`] returns
/// (called at each episode's end and by the recorder at least once a second), so a recorder
/// that is killed leaves a file readable up to its last flush.
pub struct McapSink {
    w: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    infos: BTreeMap<String, SimInfo>,
    seq: u32,
    stats: SinkStats,
    /// Every message also goes live, when a view is attached.
    live: Option<crate::LiveView>,
}

impl McapSink {
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let err = |e: mcap::McapError| RecordError::Write(path.to_path_buf(), e.to_string());
        let file = File::create(path).map_err(|e| RecordError::Io(path.to_path_buf(), e))?;
        let w = mcap::WriteOptions::new()
            .profile(format::PROFILE)
            .library(concat!("equibridge ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(format::CHUNK_BYTES))
            .create(BufWriter::new(file))
            .map_err(err)?;
        Ok(McapSink {
            w,
            path: path.to_path_buf(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            infos: BTreeMap::new(),
            seq: 0,
            stats: SinkStats::default(),
            live: None,
        })
    }

    /// Also sends every message to `live` as it is written.
    pub fn with_live(mut self, live: crate::LiveView) -> Self {
        self.live = Some(live);
        self
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn stats(&self) -> SinkStats {
        self.stats
    }

    /// Whether `b` fits its simulator's recorded description (known, same rig and image
    /// size); a recorder fetches the description again when it does not.
    pub fn fits(&self, b: &FrameBundle<'_>) -> bool {
        self.infos
            .get(b.sim_id.as_ref())
            .is_some_and(|i| i.cameras.len() == b.images.len() && i.image == b.image)
    }

    fn err(&self, e: mcap::McapError) -> RecordError {
        RecordError::Write(self.path.clone(), e.to_string())
    }

    fn channel(&mut self, topic: &str, schema: &'static str) -> Result<u16, RecordError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let sid = match self.schemas.get(schema) {
            Some(&s) => s,
            None => {
                let s = self
                    .w
                    .add_schema(schema, "jsonschema", format::schema_json(schema).as_bytes())
                    .map_err(|e| self.err(e))?;
                self.schemas.insert(schema, s);
                s
            }
        };
        let id = self
            .w
            .add_channel(sid, topic, "json", &BTreeMap::new())
            .map_err(|e| self.err(e))?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    fn put(
        &mut self,
        topic: &str,
        schema: &'static str,
        log_ns: u64,
        sim_ns: u64,
        json: &[u8],
    ) -> Result<(), RecordError> {
        if let Some(l) = self.live.as_mut() {
            l.put(topic, schema, log_ns, json);
        }
        let channel_id = self.channel(topic, schema)?;
        self.seq = self.seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time: log_ns,
            publish_time: sim_ns,
        };
        self.w
            .write_to_known_channel(&header, json)
            .map_err(|e| self.err(e))
    }

    /// Records a simulator's description (once per simulator; a changed one is recorded
    /// again).
    pub fn sim_info(&mut self, info: &SimInfo, log_ns: u64) -> Result<(), RecordError> {
        if self.infos.get(&info.sim_id) == Some(info) {
            return Ok(());
        }
        let json = to_json(info)?;
        self.put(
            &format::info_topic(&info.sim_id),
            "equibridge.SimInfo",
            log_ns,
            0,
            &json,
        )?;
        let meta = mcap::records::Metadata {
            name: format!("sim/{}", info.sim_id),
            metadata: BTreeMap::from([(
                "sim_info".to_string(),
                String::from_utf8_lossy(&json).into_owned(),
            )]),
        };
        self.w.write_metadata(&meta).map_err(|e| self.err(e))?;
        if self
            .infos
            .insert(info.sim_id.clone(), info.clone())
            .is_none()
        {
            self.stats.sims += 1;
        }
        Ok(())
    }

    /// Records a bundle: its step message and one image message per camera it carried. The
    /// simulator's description must be recorded first (its camera names label the channels).
    pub fn bundle(&mut self, b: &FrameBundle<'_>, log_ns: u64) -> Result<(), RecordError> {
        let info = self
            .infos
            .get(b.sim_id.as_ref())
            .ok_or_else(|| RecordError::UnknownSim(b.sim_id.to_string()))?;
        let names: Vec<String> = info.cameras.iter().map(|c| c.name.clone()).collect();
        if names.len() != b.images.len() {
            return Err(RecordError::Shape(format!(
                "{}: {} images for a rig of {} cameras",
                b.sim_id,
                b.images.len(),
                names.len()
            )));
        }
        let sim_ns = (b.sim_time.max(0.0) * 1e9) as u64;
        let mut carried = Vec::new();
        for (name, img) in names.iter().zip(&b.images) {
            if img.is_empty() {
                continue;
            }
            let msg = ImageMsg::new(name, &b.image, b.sim_time, img);
            let json = to_json(&msg)?;
            let schema = format::image_schema_name(b.image.encoding);
            self.put(
                &format::camera_topic(&b.sim_id, name),
                schema,
                log_ns,
                sim_ns,
                &json,
            )?;
            self.stats.images += 1;
            carried.push(name.clone());
        }
        let step = StepMsg {
            sim_id: b.sim_id.to_string(),
            episode: b.episode,
            step: b.step,
            sim_time: b.sim_time,
            image: b.image,
            expert_action: b.expert_action.clone(),
            applied_action: b.applied_action.clone(),
            driver: b.driver,
            state: b.state,
            done: b.done,
            route: b.route.clone(),
            cameras: carried,
            reference: b.state.reference_point(),
        };
        let json = to_json(&step)?;
        self.put(
            &format::step_topic(&b.sim_id),
            "equibridge.Step",
            log_ns,
            sim_ns,
            &json,
        )?;
        self.stats.bundles += 1;
        if b.done {
            self.stats.episodes += 1;
            self.flush()?;
        }
        Ok(())
    }

    pub fn action(&mut self, a: &Action, log_ns: u64) -> Result<(), RecordError> {
        let msg = ActionMsg {
            sim_id: a.sim_id.clone(),
            episode: a.episode,
            step: a.step,
            values: a.values.clone(),
        };
        let json = to_json(&msg)?;
        self.put(
            &format::action_topic(&a.sim_id),
            "equibridge.Action",
            log_ns,
            0,
            &json,
        )?;
        self.stats.actions += 1;
        Ok(())
    }

    /// Closes the current chunk and writes it out.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.w.flush().map_err(|e| self.err(e))
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<SinkStats, RecordError> {
        self.w.finish().map_err(|e| self.err(e))?;
        if let Some(l) = self.live.take() {
            l.stop();
        }
        Ok(self.stats)
    }
}
