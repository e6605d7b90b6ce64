//! Experiment configuration: TOML presets (`configs/*.toml`) with `--set key=value` overrides.
//! Every field has a default, so a preset only says what differs.

use crate::error::{LearnerError, Result};
use crate::model::device::DeviceChoice;
use crate::model::losses::LossWeights;
use crate::model::ModelConfig;
use crate::rollout::disturbance::Disturbance;
use crate::train::setups::Setup;
use crate::train::{JitterTarget, MapFitConfig, TrainConfig};
use bridge::wire::Family;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Themes of one family: the representation of the out-of-distribution rows is trained in
/// `representation`, every policy is trained and tested in `policy`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FamilyThemes {
    pub representation: String,
    pub policy: String,
}

/// A setting with one value per vehicle family (`[themes]`, a per-family
/// `representation.map_space`).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(default, deny_unknown_fields)]
pub struct PerFamily<T> {
    pub ground: T,
    pub flying: T,
}

impl<T> PerFamily<T> {
    pub fn of(&self, f: Family) -> &T {
        match f {
            Family::Ground => &self.ground,
            Family::Flying => &self.flying,
        }
    }
}

/// Where each family's representation and policies are trained.
pub type ThemesConfig = PerFamily<FamilyThemes>;

impl Default for ThemesConfig {
    fn default() -> Self {
        PerFamily {
            ground: FamilyThemes {
                representation: "rural".into(),
                policy: "urban".into(),
            },
            // The paper's directions (§IV): ground maps trained on a highway among green
            // hills and tested in a town; flying maps trained in a dense urban area and tested
            // in a park with a single paved path.
            flying: FamilyThemes {
                representation: "city".into(),
                policy: "park".into(),
            },
        }
    }
}

/// Episodes on a set of route seeds.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RoutesConfig {
    pub routes: Vec<u64>,
    /// Steps per episode.
    pub steps: u32,
}

impl Default for RoutesConfig {
    fn default() -> Self {
        RoutesConfig {
            routes: vec![1, 2, 3, 4],
            steps: 400,
        }
    }
}

/// The held-out evaluation: routes, their length, and the pushes every setup meets on them.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    pub routes: Vec<u64>,
    /// Steps per episode.
    pub steps: u32,
    /// Not in the paper: seeded pushes on the policy's actions (off by default), so that the
    /// evaluation tests recovery; see [`Disturbance`].
    pub disturbance: Disturbance,
    /// Also evaluate the simulators' own expert on the held-out routes, under the same pushes:
    /// the row every policy imitates, so the tables show how far each is from it.
    pub expert_row: bool,
    /// Also record the expert on the held-out routes with every camera (never trained on), and
    /// measure each policy on those frames open loop (`OpenLoop`): its error against the
    /// expert and the correction it learned for each camera's displacement.
    pub open_loop: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            routes: vec![101, 102],
            steps: 400,
            disturbance: Disturbance::default(),
            expert_row: true,
            open_loop: true,
        }
    }
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DaggerConfig {
    /// DAgger iterations after iteration 0 (expert data only).
    pub iterations: u32,
    /// β of iteration i is `beta^i`: the probability that the expert's action is applied.
    pub beta: f32,
    pub routes: Vec<u64>,
    pub steps: u32,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        DaggerConfig {
            iterations: 2,
            beta: 0.5,
            routes: vec![1, 2],
            steps: 400,
        }
    }
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RepresentationSection {
    pub train: TrainConfig,
    pub loss: LossWeights,
    /// The second stage that fits the maps out of the center camera to the frozen encoder.
    pub map_fit: MapFitConfig,
    /// How the maps fitted in the representation's theme are applied to the policy theme's
    /// embeddings.
    pub align: MapAlignment,
    /// Where the equivariant setup's maps act: on the embeddings (the paper) or on the
    /// encoder's feature maps (fitted with `map_fit`'s settings); for every family or per
    /// family.
    pub map_space: MapSpaces,
    /// Not in the paper: with `map_space = "features"`, how many of the encoder's convolutions
    /// come before the feature maps' maps (1 to their number; `None`, the default: all, the
    /// last feature maps). An earlier layer has more rows, so a sideways move of the camera
    /// can move the near ground further than the horizon.
    pub warp_layer: Option<usize>,
    /// Not in the paper: with `map_space = "features"`, what the feature maps' maps may move:
    /// `"rows"` (the default: each row's columns, sideways moves) or `"positions"` (every
    /// position from every other, so a camera moved up or down too).
    pub warp_form: WarpForm,
    /// Not in the paper: the shifts of the carried maps (learned and translation, and the
    /// feature maps with `map_space = "features"`) kept in the principal subspace that holds
    /// this share of the policy theme's center-camera embedding variance (`None`, the default:
    /// not projected). Needs `align`.
    pub subspace: Option<f64>,
    /// Not in the paper: strength of a colour jitter on the representation's training samples,
    /// the same for every camera of a sample (`train::colour_jitter`; 0, the default: none).
    pub colour_jitter: f32,
    /// With the colour jitter, what the decoder draws: `"jittered"` (the default) or
    /// `"original"`, the images as recorded (`train::JitterTarget`; not in the paper).
    pub jitter_target: JitterTarget,
    /// Weight of L_rc on the policy theme's center-camera images, added to the loss of a
    /// representation trained in another theme (0, the default: the paper, which trains it on
    /// its own theme alone). Only the center camera: the policy theme's side cameras stay
    /// unseen, as the out-of-distribution rows assume.
    pub policy_theme_rc: f64,
}

/// `[augment]`: the rows the setups add for the other cameras.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentSection {
    /// Not in the paper: each other camera's row also comes part of the way there, for each
    /// fraction α (in (0, 1)), its label moved by α of the camera's correction
    /// (`train::setups::SetupConfig::shift_fractions`; empty, the default: the paper's rows
    /// alone). Every setup with such rows gets them, the baselines and all-cameras included.
    pub shift_fractions: Vec<f32>,
    /// A diagnostic, not the method: the cameras whose `equivariant` rows are their recorded
    /// embeddings instead of the maps' predictions
    /// (`train::setups::SetupConfig::recorded_cameras`; empty, the default). Every family run
    /// must have them; the report says so above its tables.
    pub recorded_cameras: Vec<String>,
    /// With `recorded_cameras`: `"whole"` (the default: the recorded embedding), `"length"` (the
    /// predicted shift's direction at the recorded shift's length) or `"direction"` (the recorded
    /// direction at the predicted length), to split a map's cost between the two.
    pub recorded_part: RecordedPart,
}

impl AugmentSection {
    fn validate(&self) -> Result<()> {
        if let Some(a) = self
            .shift_fractions
            .iter()
            .find(|a| !(**a > 0.0 && **a < 1.0))
        {
            return Err(LearnerError::Config(format!(
                "augment.shift_fractions holds {a}: each must lie in (0, 1) (the whole way is \
                 the setup's own row)"
            )));
        }
        if self.recorded_part != RecordedPart::Whole && self.recorded_cameras.is_empty() {
            return Err(LearnerError::Config(
                "augment.recorded_part needs augment.recorded_cameras (the cameras it applies to)"
                    .into(),
            ));
        }
        Ok(())
    }
}

pub use crate::model::warp::WarpForm;
pub use crate::train::setups::{MapAlignment, MapSpace, RecordedPart};

/// `representation.map_space`: one space for every family (`"embedding"`, `"features"`) or one
/// per family (`{ ground = "features", flying = "embedding" }`, each `"embedding"` unless set).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(untagged)]
pub enum MapSpaces {
    Every(MapSpace),
    PerFamily(PerFamily<MapSpace>),
}

impl Default for PerFamily<MapSpace> {
    fn default() -> Self {
        PerFamily {
            ground: MapSpace::default(),
            flying: MapSpace::default(),
        }
    }
}

impl Default for MapSpaces {
    fn default() -> Self {
        Self::Every(MapSpace::Embedding)
    }
}

impl From<MapSpace> for MapSpaces {
    fn from(s: MapSpace) -> Self {
        Self::Every(s)
    }
}

impl MapSpaces {
    /// Where `family`'s equivariant maps act.
    pub fn of(&self, family: Family) -> MapSpace {
        match self {
            Self::Every(s) => *s,
            Self::PerFamily(p) => *p.of(family),
        }
    }
}

/// How the embedded simulators are started (ignored with `--external`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SimsConfig {
    /// Simulators per family.
    pub per_family: usize,
    /// Lateral offset of the side cameras, m (default: the family's).
    pub camera_offset: Option<f32>,
    /// Label corrections the embedded simulators declare: `expert` (each simulator's expert
    /// response to a camera's displacement) or `paper` (the paper's constants).
    pub labels: bridge::wire::LabelSource,
    pub deadline_ms: u64,
    /// How long to wait for simulators to appear, s.
    pub discovery_timeout_s: f64,
    /// A simulator running an episode that sends no frame for this long is quarantined, s.
    pub stall_timeout_s: f64,
    /// Consecutive failed episodes (a bundle that contradicts the simulator's `SimInfo` or its
    /// episode) or unanswered resets after which a simulator is quarantined.
    pub max_strikes: u32,
    /// Config themes mapped onto a simulator's own theme names (`urban = "day"`), used for
    /// simulators that do not know the config's theme.
    pub theme_map: std::collections::BTreeMap<String, String>,
    /// The cameras, in order, that each family's datasets record; simulators with another rig
    /// are not used.
    pub cameras: FamilyCameras,
}

/// Camera names of each family's rig.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FamilyCameras {
    pub ground: Vec<String>,
    pub flying: Vec<String>,
}

impl Default for FamilyCameras {
    /// The built-in simulators' rigs, which the Python adapters share.
    fn default() -> Self {
        let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect();
        FamilyCameras {
            ground: names(&["left", "center", "right"]),
            flying: names(&["left", "center", "right", "top", "bottom"]),
        }
    }
}

impl FamilyCameras {
    pub fn of(&self, f: Family) -> &[String] {
        match f {
            Family::Ground => &self.ground,
            Family::Flying => &self.flying,
        }
    }
}

impl Default for SimsConfig {
    fn default() -> Self {
        SimsConfig {
            per_family: 2,
            camera_offset: None,
            labels: bridge::wire::LabelSource::Expert,
            deadline_ms: 5000,
            discovery_timeout_s: 30.0,
            stall_timeout_s: 20.0,
            max_strikes: 3,
            theme_map: Default::default(),
            cameras: FamilyCameras::default(),
        }
    }
}

/// A whole experiment.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ExperimentConfig {
    pub name: String,
    /// Where runs go; the run directory is `{runs_dir}/{name}`.
    pub runs_dir: String,
    pub families: Vec<Family>,
    /// Repetitions: each seed trains its own policies (and representations unless
    /// `share_representation`) and is evaluated separately; the report gives mean ± 95% CI.
    pub seeds: Vec<u64>,
    /// One representation per family and theme for all seeds (cheaper; the quick preset).
    pub share_representation: bool,
    /// Setups, by name: center, equivariant, all-cameras, noise-σ, random-map, translation-map.
    pub setups: Vec<Setup>,
    /// Add the row "equivariant (in-dist)": maps trained in the policy's own theme.
    pub in_distribution_row: bool,
    pub model: ModelConfig,
    pub representation: RepresentationSection,
    pub policy: TrainConfig,
    /// How the setups' rows for the other cameras are laid out for the policy.
    pub augment: AugmentSection,
    pub collect: RoutesConfig,
    pub eval: EvalConfig,
    pub dagger: DaggerConfig,
    pub themes: ThemesConfig,
    pub sims: SimsConfig,
    /// cpu, cuda, cuda:N or auto.
    pub device: DeviceChoice,
    /// torch intra-op threads for training (0: libtorch's default).
    pub threads: i32,
    /// torch intra-op threads while simulators run (0: same as training).
    pub rollout_threads: i32,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            name: "experiment".into(),
            runs_dir: "runs".into(),
            families: vec![Family::Ground, Family::Flying],
            seeds: vec![0, 1, 2],
            share_representation: false,
            setups: vec![
                Setup::Center,
                Setup::Equivariant,
                Setup::AllCameras,
                Setup::Noise(0.05),
                Setup::RandomMap,
                Setup::TranslationMap,
            ],
            in_distribution_row: true,
            model: ModelConfig::default(),
            representation: RepresentationSection::default(),
            policy: TrainConfig::default(),
            augment: AugmentSection::default(),
            collect: RoutesConfig::default(),
            eval: EvalConfig::default(),
            dagger: DaggerConfig::default(),
            themes: ThemesConfig::default(),
            sims: SimsConfig::default(),
            device: DeviceChoice::Auto,
            threads: 0,
            rollout_threads: 1,
        }
    }
}

/// Sets `path` (dotted) in a TOML tree to `value` (parsed as TOML, else taken as a string).
fn set_path(root: &mut toml::Value, path: &str, value: &str) -> Result<()> {
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut cur = root;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, p) in parts.iter().enumerate() {
        let table = cur.as_table_mut().ok_or_else(|| {
            LearnerError::Config(format!(
                "--set {path}: {} is not a table",
                parts[..i].join(".")
            ))
        })?;
        if i + 1 == parts.len() {
            table.insert(p.to_string(), parsed);
            return Ok(());
        }
        cur = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    }
    Err(LearnerError::Config(format!("--set {path}: empty key")))
}

/// Overlays `over` on `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(bv) => merge(bv, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, o) => *b = o,
    }
}

impl ExperimentConfig {
    /// Loads a preset over the defaults and applies `key=value` overrides, so that a single
    /// field of a table the preset does not mention (e.g. `themes.flying.representation`) can
    /// be set on its own.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self> {
        let mut tree = toml::Value::try_from(ExperimentConfig::default())
            .map_err(|e| LearnerError::Config(e.to_string()))?;
        if let Some(p) = path {
            let text = std::fs::read_to_string(p)
                .map_err(|e| LearnerError::Config(format!("{}: {e}", p.display())))?;
            let file = toml::from_str::<toml::Value>(&text)
                .map_err(|e| LearnerError::Config(format!("{}: {e}", p.display())))?;
            merge(&mut tree, file);
        }
        for o in overrides {
            let (k, v) = o
                .split_once('=')
                .ok_or_else(|| LearnerError::Config(format!("--set {o:?}: expected key=value")))?;
            set_path(&mut tree, k.trim(), v.trim())?;
        }
        let cfg: ExperimentConfig = tree
            .try_into()
            .map_err(|e: toml::de::Error| LearnerError::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        if self.families.is_empty() || self.seeds.is_empty() || self.setups.is_empty() {
            return Err(LearnerError::Config(
                "families, seeds and setups must not be empty".into(),
            ));
        }
        if self.collect.routes.is_empty() || self.eval.routes.is_empty() {
            return Err(LearnerError::Config(
                "collect.routes and eval.routes must not be empty".into(),
            ));
        }
        if let Some(r) = self
            .eval
            .routes
            .iter()
            .find(|r| self.collect.routes.contains(r) || self.dagger.routes.contains(r))
        {
            return Err(LearnerError::Config(format!(
                "eval route {r} is also a training route: held-out routes must be unseen"
            )));
        }
        self.eval
            .disturbance
            .validate("eval.disturbance")
            .map_err(LearnerError::Config)?;
        let w = self.representation.policy_theme_rc;
        if !(w.is_finite() && w >= 0.0) {
            return Err(LearnerError::Config(format!(
                "representation.policy_theme_rc = {w}: must be a finite weight >= 0"
            )));
        }
        self.augment.validate()?;
        if let Some(share) = self.representation.subspace {
            if !(share > 0.0 && share <= 1.0) {
                return Err(LearnerError::Config(format!(
                    "representation.subspace = {share}: must be a share of variance in (0, 1]"
                )));
            }
            if self.representation.align == MapAlignment::None {
                return Err(LearnerError::Config(
                    "representation.subspace projects the carried maps' shifts: it needs \
                     representation.align"
                        .into(),
                ));
            }
        }
        self.model.conv_prefix(self.representation.warp_layer)?;
        let jitter = self.representation.colour_jitter;
        if !(0.0..1.0).contains(&jitter) {
            return Err(LearnerError::Config(format!(
                "representation.colour_jitter = {jitter}: must be in [0, 1)"
            )));
        }
        if !(0.0..=1.0).contains(&self.dagger.beta) {
            return Err(LearnerError::Config("dagger.beta must be in [0, 1]".into()));
        }
        let sims = &self.sims;
        for (name, v) in [
            ("sims.discovery_timeout_s", sims.discovery_timeout_s),
            ("sims.stall_timeout_s", sims.stall_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 86_400.0) {
                return Err(LearnerError::Config(format!(
                    "{name} = {v}: must be within (0, 86400] s"
                )));
            }
        }
        if sims.max_strikes == 0 {
            return Err(LearnerError::Config(
                "sims.max_strikes must be at least 1".into(),
            ));
        }
        for f in &self.families {
            if !sims
                .cameras
                .of(*f)
                .iter()
                .any(|c| c == crate::rollout::simpool::POLICY_CAMERA)
            {
                return Err(LearnerError::Config(format!(
                    "sims.cameras.{f} must include {:?}, the camera policies drive from",
                    crate::rollout::simpool::POLICY_CAMERA
                )));
            }
        }
        self.model.validate()?;
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_apply_and_are_validated() {
        let c = ExperimentConfig::load(
            None,
            &[
                "dagger.iterations=1".into(),
                "name=x".into(),
                "seeds=[4, 5]".into(),
                "policy.adam.lr=0.001".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.dagger.iterations, 1);
        assert_eq!(c.name, "x");
        assert_eq!(c.seeds, vec![4, 5]);
        assert!((c.policy.adam.lr - 0.001).abs() < 1e-12);
        assert!(ExperimentConfig::load(None, &["eval.routes=[1]".into()]).is_err());
        assert!(ExperimentConfig::load(None, &["setups=[\"bogus\"]".into()]).is_err());
        assert!(ExperimentConfig::load(None, &["nonsense=1".into()]).is_err());
        let w = |v: &str| {
            ExperimentConfig::load(None, &[format!("representation.policy_theme_rc={v}")])
        };
        assert!(w("-0.5").is_err() && w("nan").is_err());
        assert_eq!(w("0.5").unwrap().representation.policy_theme_rc, 0.5);
        let parts =
            |v: &str| ExperimentConfig::load(None, &[format!("augment.shift_fractions={v}")]);
        assert!(parts("[0.5, 1.0]").is_err() && parts("[0]").is_err());
        assert_eq!(parts("[0.5]").unwrap().augment.shift_fractions, vec![0.5]);
        let part = ExperimentConfig::load(None, &["augment.recorded_part=\"length\"".into()]);
        assert!(part.is_err(), "a part of no camera");
        let rec = ExperimentConfig::load(None, &["augment.recorded_cameras=[\"top\"]".into()]);
        assert_eq!(
            rec.unwrap().augment.recorded_cameras,
            vec!["top".to_string()]
        );
        // A share of variance, and only with an alignment to carry the maps by.
        let sub = |v: &str, align: &str| {
            ExperimentConfig::load(
                None,
                &[
                    format!("representation.subspace={v}"),
                    format!("representation.align=\"{align}\""),
                ],
            )
        };
        assert!(sub("0", "center-moments").is_err() && sub("1.5", "center-moments").is_err());
        assert!(sub("0.95", "none").is_err());
        let ok = sub("0.95", "center-moments").unwrap();
        assert_eq!(ok.representation.subspace, Some(0.95));
        let jitter =
            |v: &str| ExperimentConfig::load(None, &[format!("representation.colour_jitter={v}")]);
        assert!(jitter("-0.1").is_err() && jitter("1.0").is_err() && jitter("nan").is_err());
        assert_eq!(jitter("0.2").unwrap().representation.colour_jitter, 0.2);
        let layer =
            |v: &str| ExperimentConfig::load(None, &[format!("representation.warp_layer={v}")]);
        let n = c.model.variant.conv_layers().len();
        assert!(layer("0").is_err() && layer(&(n + 1).to_string()).is_err());
        assert_eq!(layer("2").unwrap().representation.warp_layer, Some(2));
        let form =
            |v: &str| ExperimentConfig::load(None, &[format!("representation.warp_form={v}")]);
        assert_eq!(c.representation.warp_form, WarpForm::Rows);
        assert_eq!(
            form("\"positions\"").unwrap().representation.warp_form,
            WarpForm::Positions
        );
        assert!(form("\"columns\"").is_err());
        // One field of a table neither the defaults' file nor the preset spells out.
        let c2 =
            ExperimentConfig::load(None, &["themes.flying.representation=city".into()]).unwrap();
        assert_eq!(c2.themes.flying.representation, "city");
        assert_eq!(c2.themes.flying.policy, c.themes.flying.policy);
        // The defaults survive a round trip through TOML, so runs can record their config.
        let again: ExperimentConfig = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn the_map_space_is_set_for_every_family_or_per_family() {
        let space = |v: &str| {
            ExperimentConfig::load(None, &[format!("representation.map_space={v}")])
                .map(|c| c.representation.map_space)
        };
        let every = space("features").unwrap();
        assert_eq!(every.of(Family::Ground), MapSpace::Features);
        assert_eq!(every.of(Family::Flying), MapSpace::Features);
        let per = space("{ ground = \"features\" }").unwrap();
        assert_eq!(per.of(Family::Ground), MapSpace::Features);
        assert_eq!(per.of(Family::Flying), MapSpace::Embedding);
        assert!(space("\"sideways\"").is_err());
        assert!(space("{ ground = \"features\", boat = \"features\" }").is_err());
        // Recorded in a run's config.toml and read back the same.
        let c = ExperimentConfig::load(
            None,
            &["representation.map_space={ ground = \"features\" }".into()],
        )
        .unwrap();
        let again: ExperimentConfig = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(again, c);
    }
}
