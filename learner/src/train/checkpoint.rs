//! Crash-safe training checkpoints: weights (VarStore), Adam state and the loop counters, so a
//! restarted run resumes exactly where it stopped.
//!
//! Layout of a checkpoint directory:
//!
//! ```text
//! step-00000120/weights.ot   VarStore::save
//! step-00000120/adam.ot      Adam moments and step
//! step-00000120/state.json   CheckpointState (written last: its presence marks completeness)
//! LATEST                     name of the newest complete checkpoint (atomic rename)
//! ```
//!
//! A checkpoint is written into `tmp-…/`, fsync'd, renamed into place, then `LATEST` is replaced
//! atomically. Loading trusts `LATEST` if it points to a complete checkpoint, else takes the
//! newest complete `step-*` directory. Older checkpoints beyond `keep` are removed.

use crate::data::dataset::write_atomic;
use crate::error::{IoContext, Result};
use crate::model::losses::LossValues;
use crate::train::optim::Adam;
use serde::{Deserialize, Serialize};
use std::fs;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;

/// Losses of one finished epoch.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EpochLog {
    pub epoch: usize,
    /// Mean training losses over the epoch's batches (as trained, i.e. before each step).
    pub train: LossValues,
    /// Mean validation losses after the epoch (None without a validation split).
    pub val: Option<LossValues>,
    pub seconds: f64,
    /// Each weighted term's gradient on the encoder at the epoch's start (representation
    /// training; absent for policies and for an epoch resumed mid-way).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_shares: Option<crate::train::diagnostics::GradientShares>,
}

/// Loop counters and history saved with a checkpoint.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct CheckpointState {
    /// `representation` or `policy`.
    pub kind: String,
    /// Optimisation steps completed.
    pub step: u64,
    /// Epoch in progress (or the next one when `batch_in_epoch == 0`).
    pub epoch: usize,
    /// Batches of `epoch` already done.
    pub batch_in_epoch: usize,
    /// Shuffling seed (the per-epoch order is a pure function of seed and epoch).
    pub seed: u64,
    /// Training-set size the order was drawn for; a different size cannot resume exactly.
    pub n_train: usize,
    /// Sums of the current epoch's partial training losses and their batch count.
    pub epoch_sum: LossValues,
    pub epoch_batches: usize,
    pub history: Vec<EpochLog>,
    /// Total loss of every step so far, as the f32 the loss tensor held (f32 survives the JSON
    /// round trip exactly, so resumed histories compare bit for bit).
    pub step_losses: Vec<f32>,
    /// Wall-clock seconds spent training so far.
    pub elapsed_s: f64,
    /// The training configuration, for the record.
    pub config: serde_json::Value,
}

const LATEST: &str = "LATEST";

/// Writes a checkpoint and prunes older ones, keeping `keep` (≥ 1). Returns its directory.
pub fn save(
    dir: &Path,
    vs: &VarStore,
    adam: &Adam,
    state: &CheckpointState,
    keep: usize,
) -> Result<PathBuf> {
    fs::create_dir_all(dir).at(dir)?;
    let name = format!("step-{:08}", state.step);
    let tmp = dir.join(format!("tmp-{name}"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).at(&tmp)?;
    }
    fs::create_dir_all(&tmp).at(&tmp)?;
    vs.save(tmp.join("weights.ot"))?;
    adam.save(&tmp.join("adam.ot"))?;
    for f in ["weights.ot", "adam.ot"] {
        let p = tmp.join(f);
        fs::File::open(&p).and_then(|f| f.sync_all()).at(&p)?;
    }
    write_atomic(&tmp.join("state.json"), &serde_json::to_vec_pretty(state)?)?;
    let fin = dir.join(&name);
    if fin.exists() {
        fs::remove_dir_all(&fin).at(&fin)?;
    }
    fs::rename(&tmp, &fin).at(&fin)?;
    write_atomic(&dir.join(LATEST), name.as_bytes())?;
    // Prune.
    let mut all = complete_checkpoints(dir)?;
    all.sort();
    let keep = keep.max(1);
    if all.len() > keep {
        for (_, p) in &all[..all.len() - keep] {
            if let Err(e) = fs::remove_dir_all(p) {
                tracing::warn!("could not remove old checkpoint {}: {e}", p.display());
            }
        }
    }
    Ok(fin)
}

fn complete_checkpoints(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    let rd = match fs::read_dir(dir) {
        Ok(r) => r,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(e).at(dir),
    };
    for e in rd {
        let p = e.at(dir)?.path();
        let Some(n) = p
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_prefix("step-"))
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        if p.join("state.json").is_file() {
            out.push((n, p));
        }
    }
    Ok(out)
}

fn read_state(p: &Path) -> Result<CheckpointState> {
    let f = p.join("state.json");
    Ok(serde_json::from_slice(&fs::read(&f).at(&f)?)?)
}

/// The newest complete checkpoint in `dir`, if any.
pub fn latest(dir: &Path) -> Result<Option<(PathBuf, CheckpointState)>> {
    if let Ok(name) = fs::read_to_string(dir.join(LATEST)) {
        let p = dir.join(name.trim());
        if let Ok(s) = read_state(&p) {
            return Ok(Some((p, s)));
        }
        tracing::warn!(
            "LATEST points to an unreadable checkpoint; scanning {}",
            dir.display()
        );
    }
    let mut all = complete_checkpoints(dir)?;
    all.sort();
    while let Some((_, p)) = all.pop() {
        match read_state(&p) {
            Ok(s) => return Ok(Some((p, s))),
            Err(e) => tracing::warn!("skipping checkpoint {}: {e}", p.display()),
        }
    }
    Ok(None)
}

/// Loads weights and Adam state of checkpoint `path` into `vs` and `adam`.
pub fn restore(path: &Path, vs: &mut VarStore, adam: &mut Adam) -> Result<()> {
    vs.load(path.join("weights.ot"))?;
    adam.load(&path.join("adam.ot"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::optim::AdamConfig;

    fn state(step: u64) -> CheckpointState {
        CheckpointState {
            kind: "policy".into(),
            step,
            epoch: 0,
            batch_in_epoch: step as usize,
            seed: 0,
            n_train: 10,
            epoch_sum: LossValues::default(),
            epoch_batches: 0,
            history: Vec::new(),
            step_losses: Vec::new(),
            elapsed_s: 0.0,
            config: serde_json::Value::Null,
        }
    }

    #[test]
    fn an_incomplete_latest_falls_back_to_the_newest_complete_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let vs = VarStore::new(tch::Device::Cpu);
        let _w = vs.root().zeros("w", &[2]);
        let adam = Adam::new(&vs, AdamConfig::default());
        for step in [10, 20, 30] {
            save(dir.path(), &vs, &adam, &state(step), 5).unwrap();
        }
        assert_eq!(latest(dir.path()).unwrap().unwrap().1.step, 30);
        // A crash between writing the weights and the state of step 30 leaves it incomplete,
        // and LATEST may still name it.
        fs::remove_file(dir.path().join("step-00000030/state.json")).unwrap();
        let (path, st) = latest(dir.path()).unwrap().unwrap();
        assert_eq!(st.step, 20);
        assert!(path.ends_with("step-00000020"));
        // A LATEST naming nothing at all, and a corrupt state file, are skipped too.
        fs::write(dir.path().join(LATEST), "step-99999999").unwrap();
        fs::write(dir.path().join("step-00000020/state.json"), b"{ torn").unwrap();
        assert_eq!(latest(dir.path()).unwrap().unwrap().1.step, 10);
    }

    #[test]
    fn old_checkpoints_beyond_keep_are_pruned() {
        let dir = tempfile::tempdir().unwrap();
        let vs = VarStore::new(tch::Device::Cpu);
        let _w = vs.root().zeros("w", &[2]);
        let adam = Adam::new(&vs, AdamConfig::default());
        for step in 1..=4 {
            save(dir.path(), &vs, &adam, &state(step), 2).unwrap();
        }
        let mut left: Vec<u64> = complete_checkpoints(dir.path())
            .unwrap()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        left.sort_unstable();
        assert_eq!(left, vec![3, 4]);
    }
}
