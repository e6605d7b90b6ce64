//! The names of the units of work, in one place: `state.json` records finished units under
//! them, and episode jobs (whose keys the dataset's chunks carry) are named after them, so a
//! resumed learner finds what an earlier invocation did. Changing a format orphans old runs.

use bridge::wire::Family;

/// One setup of one seed of one family: `{family}/{setup}/s{seed}`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UnitKey {
    pub family: Family,
    pub setup: String,
    pub seed: u64,
}

impl UnitKey {
    pub fn new(family: Family, setup: &str, seed: u64) -> Self {
        UnitKey {
            family,
            setup: setup.to_string(),
            seed,
        }
    }

    /// The evaluation row of DAgger iteration `it`.
    pub fn row(&self, it: u32) -> String {
        format!("{self}/it{it}")
    }

    /// The DAgger rollout of iteration `it`.
    pub fn dagger(&self, it: u32) -> String {
        format!("{self}/dagger{it}")
    }

    /// The directory under the run's `models/` where the unit's last policy is saved (for
    /// `equibridge drive`; no dots).
    pub fn policy_dir(&self) -> String {
        format!("policy-{}-{}-s{}", self.family, self.setup, self.seed).replace('.', "_")
    }

    /// The dataset the unit's DAgger rollouts go to (a directory name: no dots).
    pub fn dagger_dataset(&self) -> String {
        format!("{}-dagger-{}-s{}", self.family, self.setup, self.seed).replace('.', "_")
    }
}

impl std::fmt::Display for UnitKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}/s{}", self.family, self.setup, self.seed)
    }
}

/// The expert dataset of `family` in `theme` (a directory under the run's `data/`).
pub fn dataset_name(family: Family, theme: &str) -> String {
    format!("{family}-{theme}")
}

/// Expert frames of `family` in `theme` on the held-out routes, every camera: never trained on,
/// only measured on (open loop).
pub fn heldout_dataset_name(family: Family, theme: &str) -> String {
    format!("{family}-{theme}-heldout")
}

/// The name of the row where the simulators' own expert drives the held-out routes.
pub const EXPERT_ROW: &str = "expert";

/// The expert collection of dataset `name`, route by route: `collect/{name}/route-{seed}`.
pub fn collect_prefix(dataset: &str) -> String {
    format!("collect/{dataset}/route-")
}

/// The evaluation episodes of row `row_key`: `{row_key}/eval-{seed}`.
pub fn eval_prefix(row_key: &str) -> String {
    format!("{row_key}/eval-")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs on disk hold these strings: they must not change.
    #[test]
    fn keys_keep_the_formats_runs_were_recorded_with() {
        let u = UnitKey::new(Family::Ground, "noise-0.1", 3);
        assert_eq!(u.row(0), "ground/noise-0.1/s3/it0");
        assert_eq!(u.dagger(2), "ground/noise-0.1/s3/dagger2");
        assert_eq!(u.dagger_dataset(), "ground-dagger-noise-0_1-s3");
        assert_eq!(u.policy_dir(), "policy-ground-noise-0_1-s3");
        assert_eq!(
            collect_prefix("ground-rural"),
            "collect/ground-rural/route-"
        );
        assert_eq!(
            eval_prefix("ground/center/s0/it1"),
            "ground/center/s0/it1/eval-"
        );
    }
}
