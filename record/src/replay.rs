//! `equibridge replay`: a recording served as a simulator. Open loop: each reset picks the
//! recorded episode of that route and theme, every step shows the recorded images, expert
//! action and state whatever action comes back, so a learner collects from it exactly what it
//! collected from the live simulator.

use crate::reader::{RecordedEpisode, Recording};
use crate::RecordError;
use bridge::wire::{ActionSpec, CameraInfo, Family, ImageSpec, SimInfo, VehicleState};
use sim::{EpisodeConfig, LabelSource, RigConfig, SimError, Simulator};
use std::collections::BTreeMap;
use std::sync::Arc;

/// The episodes of one recorded simulator, by route and theme.
pub struct ReplaySim {
    info: SimInfo,
    /// (seed, theme) → episodes recorded for it, whole ones with the most cameras first.
    episodes: BTreeMap<(u64, String), Vec<Arc<RecordedEpisode>>>,
    current: Option<Arc<RecordedEpisode>>,
    cursor: usize,
}

/// Simulators whose episodes can stand for each other: same family, cameras (poses and label
/// corrections), images, actions and step length.
fn same_rig(a: &SimInfo, b: &SimInfo) -> bool {
    a.family == b.family
        && a.cameras == b.cameras
        && a.image == b.image
        && a.actions == b.actions
        && a.episode.dt == b.episode.dt
}

impl ReplaySim {
    /// One replay per simulator recorded in `rec` (only `sim` when given). Each serves the
    /// episodes of every recorded simulator with its rig, so a run that spread its routes over
    /// several simulators replays whole on as many replays; the episodes are shared, not copied.
    pub fn all(rec: &Recording, sim: Option<&str>) -> Result<Vec<Self>, RecordError> {
        if let Some(s) = sim {
            if !rec.sims.contains_key(s) {
                return Err(RecordError::Replay(format!(
                    "{} holds no simulator {s:?} (it holds {})",
                    rec.path.display(),
                    rec.sims.keys().cloned().collect::<Vec<_>>().join(", ")
                )));
            }
        }
        let shared: Vec<Arc<RecordedEpisode>> = rec
            .episodes
            .iter()
            .filter(|e| e.is_whole())
            .map(|e| Arc::new(e.clone()))
            .collect();
        let untagged = shared.iter().filter(|e| e.route.is_none()).count();
        if untagged > 0 {
            tracing::warn!(untagged, "episodes without a route tag (an adapter older than the tag) cannot be asked for by route and are not served");
        }
        let mut out = Vec::new();
        for (id, info) in rec
            .sims
            .iter()
            .filter(|(id, _)| sim.is_none_or(|s| s == *id))
        {
            let mut episodes: BTreeMap<(u64, String), Vec<Arc<RecordedEpisode>>> = BTreeMap::new();
            for e in &shared {
                let mate = rec.sims.get(&e.sim_id).is_some_and(|i| same_rig(i, info));
                if let (true, Some(r)) = (mate, &e.route) {
                    episodes
                        .entry((r.seed, r.theme.clone()))
                        .or_default()
                        .push(e.clone());
                }
            }
            for list in episodes.values_mut() {
                // Its own episodes first, then those with the most cameras; among equals the
                // first recorded wins (the sort is stable).
                list.sort_by_key(|e| (e.sim_id != *id, std::cmp::Reverse(e.cameras().len())));
            }
            if episodes.is_empty() {
                tracing::warn!(sim = id, "no whole episode with a route tag: not served");
                continue;
            }
            out.push(ReplaySim {
                info: info.clone(),
                episodes,
                current: None,
                cursor: 0,
            });
        }
        if out.is_empty() {
            return Err(RecordError::Replay(format!(
                "{} holds no whole episode with a route tag",
                rec.path.display()
            )));
        }
        Ok(out)
    }

    /// The replay of `sim` in `rec` (the only simulator when `None`).
    pub fn new(rec: &Recording, sim: Option<&str>) -> Result<Self, RecordError> {
        let id = match sim {
            Some(s) => s.to_string(),
            None => match rec.sims.keys().collect::<Vec<_>>().as_slice() {
                [only] => only.to_string(),
                many => {
                    return Err(RecordError::Replay(format!(
                        "{} holds {} simulators ({}): choose one with --sim",
                        rec.path.display(),
                        many.len(),
                        many.iter()
                            .map(|s| s.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )))
                }
            },
        };
        let mut all = Self::all(rec, Some(&id))?;
        all.pop()
            .ok_or_else(|| RecordError::Replay(format!("{id}: nothing to serve")))
    }

    /// The recorded simulator's description.
    pub fn recorded_info(&self) -> &SimInfo {
        &self.info
    }

    /// The routes and themes it can serve.
    pub fn routes(&self) -> Vec<(u64, String)> {
        self.episodes.keys().cloned().collect()
    }

    /// The recorded rig, as the adapter's settings (it refuses any other).
    pub fn rig(&self) -> RigConfig {
        let offset = self
            .info
            .cameras
            .iter()
            .map(|c| c.pose.position[1].abs())
            .fold(0.0f32, f32::max);
        RigConfig {
            camera_offset: offset,
            width: self.info.image.width,
            height: self.info.image.height,
            labels: LabelSource::Expert,
        }
    }

    fn step_now(&self) -> Option<&crate::reader::RecordedStep> {
        self.current.as_ref().and_then(|e| e.steps.get(self.cursor))
    }
}

impl Simulator for ReplaySim {
    fn family(&self) -> Family {
        self.info.family
    }

    fn name(&self) -> &'static str {
        "replay"
    }

    fn themes(&self) -> Vec<String> {
        self.info.episode.themes.clone()
    }

    fn cameras(&self) -> Vec<CameraInfo> {
        self.info.cameras.clone()
    }

    fn image_spec(&self) -> ImageSpec {
        self.info.image
    }

    fn actions(&self) -> Vec<ActionSpec> {
        self.info.actions.clone()
    }

    fn dt(&self) -> f32 {
        self.info.episode.dt
    }

    fn configure_rig(&mut self, rig: &RigConfig) -> Result<(), SimError> {
        let have = self.rig();
        let same = (rig.camera_offset - have.camera_offset).abs() < 1e-6
            && rig.width == have.width
            && rig.height == have.height;
        if same {
            Ok(())
        } else {
            Err(SimError::InvalidSetting {
                name: "rig".into(),
                reason: format!(
                    "a replay serves the recorded rig (offset {} m, {}×{}), not offset {} m, {}×{}",
                    have.camera_offset,
                    have.width,
                    have.height,
                    rig.camera_offset,
                    rig.width,
                    rig.height
                ),
            })
        }
    }

    fn reset(&mut self, cfg: &EpisodeConfig) -> Result<(), SimError> {
        let found = self
            .episodes
            .get(&(cfg.seed, cfg.theme.clone()))
            .and_then(|l| l.first())
            .cloned();
        match found {
            Some(e) => {
                self.current = Some(e);
                self.cursor = 0;
                Ok(())
            }
            None => Err(SimError::InvalidSetting {
                name: "seed".into(),
                reason: format!(
                    "no recorded episode of route {} in theme {:?} (recorded: {})",
                    cfg.seed,
                    cfg.theme,
                    self.routes()
                        .iter()
                        .map(|(s, t)| format!("{s}/{t}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            }),
        }
    }

    fn step(&mut self, _action: &[f32]) -> Result<(), SimError> {
        let len = self.current.as_ref().map_or(0, |e| e.steps.len());
        if self.cursor + 1 >= len {
            return Err(SimError::StepFailed(format!(
                "the recorded episode has {len} steps; nothing after step {}",
                self.cursor
            )));
        }
        self.cursor += 1;
        Ok(())
    }

    fn render(&self, out: &mut [Vec<u8>]) {
        self.render_some(out, &vec![true; out.len()]);
    }

    fn render_some(&self, out: &mut [Vec<u8>], wanted: &[bool]) {
        let Some(s) = self.step_now() else { return };
        for ((o, img), &w) in out.iter_mut().zip(&s.images).zip(wanted) {
            if w {
                o.clear();
                o.extend_from_slice(img);
            }
        }
    }

    fn expert_action(&mut self) -> Vec<f32> {
        self.step_now()
            .map(|s| s.step.expert_action.clone())
            .unwrap_or_default()
    }

    fn state(&self) -> VehicleState {
        self.step_now().map(|s| s.step.state).unwrap_or_default()
    }

    fn off_course(&self) -> bool {
        false
    }

    fn finished(&self) -> bool {
        let len = self.current.as_ref().map_or(0, |e| e.steps.len());
        self.cursor + 1 >= len
    }
}
