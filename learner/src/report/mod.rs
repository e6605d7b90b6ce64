//! The run's outputs: `results.json`, `report.md` with the paper-style tables, and PNG plots
//! (cross-track error vs DAgger iteration, driven vs reference trajectories, reconstructions).

pub mod statistics;

use crate::data::dataset::Dataset;
use crate::error::{IoContext, LearnerError, Result};
use crate::experiment::evaluation::{aggregate, Aggregate, EvalRow, OpenLoop, Results, SideAnswer};
use crate::experiment::keys::dataset_name;
use crate::experiment::{representation_name, representation_path, ExperimentConfig};
use crate::model::{losses, RepresentationModel};
use bridge::wire::Family;
use plotters::prelude::*;
use std::fmt::Write as _;
use std::path::Path;

fn plot_err(e: impl std::fmt::Display) -> LearnerError {
    LearnerError::Other(format!("plot: {e}"))
}

fn pm((m, h): (f64, f64), digits: usize) -> String {
    if h > 0.0 {
        format!("{m:.digits$} ± {h:.digits$}")
    } else {
        format!("{m:.digits$}")
    }
}

/// The whole run's report: per family the plots, the representation's diagnostics, the label
/// corrections the simulators declared and the reconstructions; `notes` under the header.
/// Writes `results.json`, `report.md` and the PNGs into `dir`; returns the markdown.
pub fn write_run_report(
    dir: &Path,
    results: &Results,
    notes: &[String],
    device: tch::Device,
) -> Result<String> {
    let cfg = &results.config;
    let mut family_notes = Vec::new();
    for &family in &cfg.families {
        let name = representation_name(family, &cfg.themes.of(family).representation, cfg.seeds[0]);
        if let Some(n) = diagnostics_note(dir, &name)? {
            family_notes.push((family, n));
        }
        let policy_data = dir
            .join("data")
            .join(dataset_name(family, &cfg.themes.of(family).policy));
        if let Some(n) = Dataset::open(&policy_data)
            .ok()
            .and_then(|d| labels_note(&d, "the policy's training data"))
        {
            family_notes.push((
                family,
                format!(
                    "{n} Embedded simulators were started with `sims.labels = \"{}\"`.",
                    cfg.sims.labels.as_str()
                ),
            ));
        }
        plot_cte(dir, results, family)?;
        plot_trajectories(dir, results, family)?;
        match reconstructions(dir, cfg, family, device) {
            Ok(Some(r)) => family_notes.push((
                family,
                format!(
                    "Reconstructions on `{}` images, the representation's own theme; columns: real left, decoded \
                     M_c→left(z_c), real center, decoded M_c→right(z_c), real right. On 64 samples spread over the \
                     whole dataset (training episodes included; the held-out figures are in the table above), \
                     error / spread (1: no better than the mean image): the decoder on the center images {:.2}, \
                     the side images decoded from the center's embedding through the maps {:.2}.",
                    cfg.themes.of(family).representation,
                    r.center,
                    r.sides
                ),
            )),
            Ok(None) => {}
            Err(e) => tracing::warn!(family = %family, "reconstruction plot skipped: {e:#}"),
        }
    }
    write_report(dir, results, notes, &family_notes)
}

/// The reconstruction plot of `family`'s first representation, on the data it was trained on
/// (where its maps and decoder can be judged); returns the errors of what it draws.
fn reconstructions(
    dir: &Path,
    cfg: &ExperimentConfig,
    family: Family,
    device: tch::Device,
) -> Result<Option<ReconstructionErrors>> {
    let th = cfg.themes.of(family);
    let data = Dataset::open(
        dir.join("data")
            .join(dataset_name(family, &th.representation)),
    )?;
    let mut model = RepresentationModel::new(&cfg.model, data.spec().n_cams(), device)?;
    model.load(&representation_path(
        dir,
        family,
        &th.representation,
        cfg.seeds[0],
    ))?;
    plot_reconstructions(dir, family, &model, &data, 4)
}

/// Writes `results.json` and `report.md`; returns the markdown. `notes` go under the header,
/// `family_notes` under their family's plots.
pub fn write_report(
    dir: &Path,
    results: &Results,
    notes: &[String],
    family_notes: &[(Family, String)],
) -> Result<String> {
    let stats = crate::report::statistics::compute(results, 2000, 0);
    let mut json = serde_json::to_value(results)?;
    if let Some(o) = json.as_object_mut() {
        o.insert("statistics".into(), serde_json::to_value(&stats)?);
    }
    std::fs::write(dir.join("results.json"), serde_json::to_vec_pretty(&json)?)
        .at(dir.join("results.json"))?;
    let mut md = String::new();
    header_section(&mut md, results, notes);
    for family in &results.config.families {
        let agg = aggregate(results, *family);
        if agg.is_empty() {
            continue;
        }
        family_tables(&mut md, results, &agg, *family);
        paired_section(&mut md, &stats, *family);
        dagger_table(&mut md, &agg);
        open_loop_section(&mut md, results, *family);
        let _ = writeln!(md, "\n![cross-track error vs DAgger iteration](cte_{family}.png)\n\n![trajectories](trajectory_{family}.png)\n\n![reconstructions](reconstructions_{family}.png)\n");
        for (_, n) in family_notes.iter().filter(|(f, _)| f == family) {
            let _ = writeln!(md, "{n}\n");
        }
    }
    run_sections(&mut md, results);
    std::fs::write(dir.join("report.md"), &md).at(dir.join("report.md"))?;
    Ok(md)
}

/// The run's header: model, seeds, DAgger, routes, what the numbers mean, and `notes`.
fn header_section(md: &mut String, results: &Results, notes: &[String]) {
    let c = &results.config;
    let _ = writeln!(md, "# equibridge run `{}`\n", results.name);
    let _ = writeln!(
        md,
        "Model `{}` at {}×{} (embedding {}), {} seed(s) {:?}{}, {} DAgger iteration(s) after iteration 0 (β_i = {}^i), \
         held-out routes {:?} ({} steps each). Values are mean ± 95% interval over seeds; cross-track error is the mean \
         distance to the reference path while the policy drives (lateral on the ground, 3-D in the air); interventions are summed over the held-out routes; \
         autonomy = (1 − Σ interventions · takeover_s / elapsed)·100, each simulator's own takeover_s.\n",
        c.model.variant,
        c.model.height(),
        c.model.width(),
        c.model.embedding(),
        c.seeds.len(),
        c.seeds,
        if c.share_representation { " (one representation shared by all seeds)" } else { "" },
        c.dagger.iterations,
        c.dagger.beta,
        c.eval.routes,
        c.eval.steps
    );
    let d = &c.eval.disturbance;
    if d.enabled() {
        let _ = writeln!(
            md,
            "Not in the paper: on the held-out routes the policy's actions were pushed once every {} s, at a seeded moment, \
             for {} s by ±{} of one action's half-range (`eval.disturbance`, seed {}); every setup met the same pushes on a \
             route, so that the evaluation tests recovery from off-path states and not only tracking.\n",
            d.interval_s, d.duration_s, d.magnitude, d.seed
        );
    }
    method_departures(md, c);
    for n in notes {
        let _ = writeln!(md, "{n}\n");
    }
}

/// The colour jitter's paragraph of [`method_departures`], when a jitter ran.
fn colour_jitter_departure(md: &mut String, c: &crate::experiment::config::ExperimentConfig) {
    let jitter = c.representation.colour_jitter;
    if jitter > 0.0 {
        let _ = writeln!(
            md,
            "Not in the paper: each representation training sample was re-coloured the same way in all its cameras \
             (per-channel gains (1 ± {jitter})(1 ± {jitter}) and an offset ± {}, drawn per sample and batch; \
             `representation.colour_jitter`), so that the maps learn a viewpoint change that does not depend on the \
             scene's colouring; validation samples were left as they are. {}\n",
            jitter / 2.0,
            match c.representation.jitter_target {
                crate::train::JitterTarget::Jittered => "The decoder drew the re-coloured images.",
                crate::train::JitterTarget::Original =>
                    "The decoder drew the images as recorded (`representation.jitter_target = \"original\"`): the \
                     encoder saw them re-coloured, and was asked to see through the colouring.",
            }
        );
    }
}

/// The paragraph on the feature-space maps, for the families whose equivariant rows used them;
/// whether there were any.
fn feature_maps_departure(
    md: &mut String,
    c: &crate::experiment::config::ExperimentConfig,
) -> bool {
    let featured: Vec<&str> = c
        .families
        .iter()
        .filter(|&&f| {
            c.representation.map_space.of(f) == crate::experiment::config::MapSpace::Features
        })
        .map(|f| f.as_str())
        .collect();
    if !featured.is_empty() {
        let layer = match c.representation.warp_layer {
            Some(k) => {
                format!("feature maps after its convolution {k} (`representation.warp_layer`)")
            }
            None => "last feature maps".to_string(),
        };
        let form = match c.representation.warp_form {
            crate::model::warp::WarpForm::Rows => {
                "per row of the feature maps one mixing of their columns"
            }
            crate::model::warp::WarpForm::Positions => {
                "one mixing of every position of the feature maps with every other, rows included \
                 (`representation.warp_form = \"positions\"`)"
            }
        };
        let _ = writeln!(
            md,
            "Not in the paper ({}): the equivariant rows predicted the other cameras' embeddings with maps on the encoder's \
             {layer} (`representation.map_space = \"features\"`): {form}, \
             the same for every channel, plus a constant per feature, fitted to the frozen encoder on the representation's own \
             data with `representation.map_fit`'s settings, and the rest of the encoder on the result. A sideways move \
             of the camera resamples the columns of translation-equivariant features whatever the scene, so these maps are \
             applied in the policy theme as fitted, with no alignment; the learned embedding maps below are measured, not used.\n",
            featured.join(", ")
        );
    }
    !featured.is_empty()
}

/// The paragraphs of [`method_departures`] on how the representation's training starts: λ2's
/// warm-up and the decoder's last layer, when either differs from the paper's.
fn start_departures(md: &mut String, c: &crate::experiment::config::ExperimentConfig) {
    let warmup = c.representation.loss.eq_warmup_epochs;
    if warmup > 0.0 {
        let _ = writeln!(
            md,
            "Not in the paper: λ2 (L_eq's weight) rose linearly from 0 over the first {warmup} epochs of the representation's \
             training (`representation.loss.eq_warmup_epochs`): at full weight from the start, L_eq took most of the \
             encoder's gradient in flight's first epochs while the reconstruction stayed at the mean image's error.\n"
        );
    }
    if c.model.decoder_mean_init && c.model.decoder_last_init != 0.0 {
        let _ = writeln!(
            md,
            "Not in the paper: the decoder's last layer started at {} times its initial draw instead of zero \
             (`model.decoder_last_init`).\n",
            c.model.decoder_last_init
        );
    }
}

/// The departures from the paper's method this run's configuration chose, one paragraph each.
fn method_departures(md: &mut String, c: &crate::experiment::config::ExperimentConfig) {
    if let Some(k) = c.representation.loss.eq_rc_pairs {
        let _ = writeln!(
            md,
            "Not in the paper: L_eq-rc was computed on {k} ordered camera pairs drawn anew for every batch, its sum scaled \
             up to all pairs (an unbiased estimate of the paper's sum over every pair; `representation.loss.eq_rc_pairs`), \
             because each pair costs a decoder pass.\n"
        );
    }
    start_departures(md, c);
    if c.model.decoder_output == crate::model::DecoderOutput::Linear {
        let _ = writeln!(
            md,
            "Not in the paper: the decoder's last layer had no sigmoid (`model.decoder_output = \"linear\"`), so that \
             saturated colours reach its weights with the same gradient as the others; its images were clamped to [0, 1] \
             only where shown.\n"
        );
    }
    let fit = &c.representation.map_fit;
    if fit.epochs > 0 {
        let _ = writeln!(
            md,
            "Not in the paper: after the joint representation training, the maps out of the center camera were fitted to \
             the frozen encoder for {} epochs (Adam lr {}, best validation epoch kept; `representation.map_fit`).\n",
            fit.epochs, fit.adam.lr
        );
    }
    let featured = feature_maps_departure(md, c);
    alignment_departure(md, c);
    colour_jitter_departure(md, c);
    if let Some(share) = c.representation.subspace {
        let _ = writeln!(
            md,
            "Not in the paper: the shifts the carried maps predict (learned and translation{}) were kept in the principal \
             subspace holding {:.0} % of the policy theme's center-camera embedding variance (`representation.subspace`). \
             Another camera's view is one the center camera could have had, so its embedding lies where center embeddings \
             vary; a predicted shift out of that subspace is the map's error, and one the policy head can learn its \
             correction from instead of the real shift. Only the center camera of the policy theme is used.\n",
            if featured {
                ", and the feature maps' predictions"
            } else {
                ""
            },
            share * 100.0
        );
    }
    let w = c.representation.policy_theme_rc;
    if w > 0.0 {
        let _ = writeln!(
            md,
            "Not in the paper: the representations trained out of distribution also reconstructed the policy theme's \
             center-camera images (L_rc alone, weighted {w}; `representation.policy_theme_rc`), so that their encoder had \
             seen the scenes the maps are carried into. The policy theme's side cameras were not used.\n"
        );
    }
    let recorded = &c.augment.recorded_cameras;
    if !recorded.is_empty() {
        let _ = writeln!(
            md,
            "**A diagnostic, not the method**: the `equivariant` rows of {} were {} in the policy theme, as \
             `all-cameras` has them, not the maps' predictions (`augment.recorded_cameras`, `augment.recorded_part = \
             \"{}\"`); the other cameras' rows were predicted. What this run's equivariant row gains over a run without \
             it is what that part of those cameras' maps costs.\n",
            recorded.join(", "),
            c.augment.recorded_part.describe(),
            c.augment.recorded_part.as_str()
        );
    }
    let parts = &c.augment.shift_fractions;
    if !parts.is_empty() {
        let list: Vec<String> = parts.iter().map(|a| a.to_string()).collect();
        let _ = writeln!(
            md,
            "Not in the paper: every row a setup adds for another camera also came part of the way there, at {} of the \
             shift from the center camera's embedding, its label moved by the same part of the camera's correction \
             (`augment.shift_fractions`; the baselines and all-cameras too).\n",
            list.join(", ")
        );
    }
}

/// How the report says the fitted maps were carried into the policy theme (`representation.align`).
fn alignment_departure(md: &mut String, c: &crate::experiment::config::ExperimentConfig) {
    match c.representation.align {
        crate::experiment::config::MapAlignment::None => {}
        crate::experiment::config::MapAlignment::CenterMoments => {
            let _ = writeln!(
                md,
                "Not in the paper: the maps fitted in the representation's theme (learned and translation) were applied to the \
                 policy theme's embeddings through its center camera's embedding moments (`representation.align = \"center-moments\"`): \
                 standardised with the policy theme's per-dimension mean and spread, placed at the representation theme's, mapped, \
                 and brought back. Only the center camera of the policy theme is used.\n"
            );
        }
        crate::experiment::config::MapAlignment::CenterCovariance => {
            let _ = writeln!(
                md,
                "Not in the paper: the maps fitted in the representation's theme (learned and translation) were applied to the \
                 policy theme's embeddings through its center camera's embedding covariance (`representation.align = \"center-covariance\"`, \
                 CORAL): whitened with the policy theme's mean and covariance, coloured with the representation theme's, mapped, \
                 and brought back (covariances shrunk by {} towards their mean eigenvalue). Only the center camera of the policy \
                 theme is used.\n",
                crate::model::COVARIANCE_SHRINKAGE
            );
        }
        crate::experiment::config::MapAlignment::CenterMean => {
            let _ = writeln!(
                md,
                "Not in the paper: the maps fitted in the representation's theme (learned and translation) were applied to the \
                 policy theme's embeddings moved by the difference of the two themes' center-camera means, and the shift they \
                 predict there was added as it is (`representation.align = \"center-mean\"`): the spreads are not used. Only \
                 the center camera of the policy theme is used.\n"
            );
        }
        crate::experiment::config::MapAlignment::CenterDirection => {
            let _ = writeln!(
                md,
                "Not in the paper: the maps fitted in the representation's theme (learned and translation) were applied to the \
                 policy theme's embeddings through its center camera's embedding moments, as `center-moments` does, and each \
                 carried shift was given the length of the shift the map predicts where the policy theme's embedding lies \
                 (`representation.align = \"center-direction\"`): the spreads' ratio measures how varied each theme's scenes \
                 are as much as how far its cameras stand apart. Only the center camera of the policy theme is used.\n"
            );
        }
        crate::experiment::config::MapAlignment::CenterMotion => {
            let _ = writeln!(
                md,
                "Not in the paper: the maps fitted in the representation's theme (learned and translation) were applied to the \
                 policy theme's embeddings placed at the representation theme's center-camera moments, and the shift they predict \
                 there was added with its length scaled by how far the center camera's embedding moves per step of motion in the \
                 policy theme against the representation theme (`representation.align = \"center-motion\"`). Only the center \
                 camera of the policy theme is used.\n"
            );
        }
    }
}

/// How the maps fitted in the representation's theme carry into the policy's: as fitted and
/// through each alignment, whichever the run's policies used.
fn map_transfer_lines(md: &mut String, results: &Results, family: Family) {
    let th = results.config.themes.of(family);
    // The first seed's representation, as in the diagnostics below; the others, when each
    // seed trained its own, in the per-draw table.
    let first = results.config.seeds.first().copied();
    let transfer: Vec<_> = results
        .map_transfer
        .iter()
        .filter(|m| m.family == family && (m.seed.is_none() || m.seed == first))
        .collect();
    if transfer.is_empty() {
        return;
    }
    let cell = |map: &str| -> String {
        let v: Vec<String> = transfer
            .iter()
            .filter(|m| m.map == map)
            .map(|m| {
                format!(
                    "{} {:.2} (cos {:.2}, length ×{:.2})",
                    m.camera, m.ratio, m.cos, m.length
                )
            })
            .collect();
        v.join(", ")
    };
    let _ = writeln!(
        md,
        "\nThe maps fitted in `{}`, on the embeddings of the policy's theme `{}` (shift ratio ‖M(Z_c) − Z_j‖² / ‖Z_c − Z_j‖²; \
         1: no better than predicting no change; cos: the mean cosine between the predicted and the real shift; \
         length: the predicted shift's mean length over the real one's): learned {}; translation {}.",
        th.representation,
        th.policy,
        cell("learned"),
        cell("translation")
    );
    use crate::experiment::config::{MapAlignment, MapSpace};
    let space = results.config.representation.map_space.of(family);
    if transfer.iter().any(|m| m.map == "warp") {
        let used = space == MapSpace::Features;
        let _ = writeln!(
            md,
            "On the feature maps (`representation.map_space = \"features\"`, applied as fitted; {} by this run's \
             policies): {}.",
            if used { "used" } else { "not used" },
            cell("warp")
        );
    }
    let align = results.config.representation.align;
    for setting in MapAlignment::CARRIED {
        let by = match setting {
            MapAlignment::CenterCovariance => "embedding covariance (whitening and colouring)",
            MapAlignment::CenterMotion => {
                "embedding moments, the shift's length scaled by the motion yardstick"
            }
            MapAlignment::CenterMean => {
                "embedding mean (the shift's length as the map predicts it)"
            }
            MapAlignment::CenterDirection => {
                "embedding moments, the shift's length that of the map where the embedding lies"
            }
            MapAlignment::CenterMoments | MapAlignment::None => "embedding moments",
        };
        let suffix = setting.transfer_suffix().unwrap_or_default();
        let (learned, translation) = (format!("learned-{suffix}"), format!("translation-{suffix}"));
        if !transfer.iter().any(|m| m.map == learned) {
            continue;
        }
        let name = setting.as_str();
        let _ = writeln!(
            md,
            "Carried by the center camera's {by} (`representation.align = \"{name}\"`, \
             the target's from the policy theme's center camera alone; {} by this run's policies): \
             learned {}; translation {}.",
            match (align == setting, space) {
                (false, _) => "not used",
                (true, MapSpace::Embedding) => "used",
                // The equivariant rows use the feature maps then, and only the translation map
                // is carried.
                (true, MapSpace::Features) => "used for the translation map",
            },
            cell(&learned),
            cell(&translation)
        );
        let (learned, translation) = (
            format!("{learned}-subspace"),
            format!("{translation}-subspace"),
        );
        if let (true, Some(share)) = (
            transfer.iter().any(|m| m.map == learned),
            results.config.representation.subspace,
        ) {
            let _ = writeln!(
                md,
                "Not in the paper: the same with the shifts kept in the principal subspace holding {:.0} % of the policy theme's \
                 center-camera embedding variance (`representation.subspace = {share}`; used by this run's policies): \
                 learned {}; translation {}.",
                share * 100.0,
                cell(&learned),
                cell(&translation)
            );
        }
    }
    map_draws_table(md, results, family);
}

/// Mean cross-track error of one setup's policies of `seed` at `iteration`.
fn seed_cte(
    results: &Results,
    family: Family,
    (setup, seed, iteration): (&str, u64, u32),
) -> Option<f64> {
    results
        .rows
        .iter()
        .find(|r| {
            r.family == family && r.setup == setup && r.seed == seed && r.iteration == iteration
        })
        .map(|r| r.mean_cte_m)
}

/// When every seed trained its own representation: per draw, how its maps carry into the
/// policy theme next to the share of the center → all-cameras gap its equivariant policy closed
/// (the draws' spread, which a shared representation hides from the intervals).
fn map_draws_table(md: &mut String, results: &Results, family: Family) {
    let seeds: std::collections::BTreeSet<u64> = results
        .map_transfer
        .iter()
        .filter(|m| m.family == family)
        .filter_map(|m| m.seed)
        .collect();
    if seeds.len() < 2 {
        return;
    }
    let used = results.config.representation.align.transfer_suffix();
    let name = |map: &str| used.map_or(map.to_string(), |s| format!("{map}-{s}"));
    // With maps on the feature maps the equivariant rows use those, applied as fitted.
    let learned_used = match results.config.representation.map_space.of(family) {
        crate::experiment::config::MapSpace::Features => "warp".to_string(),
        crate::experiment::config::MapSpace::Embedding => name("learned"),
    };
    let ratios = |seed: u64, map: &str| -> String {
        let v: Vec<String> = results
            .map_transfer
            .iter()
            .filter(|m| m.family == family && m.seed == Some(seed) && m.map == map)
            .map(|m| format!("{} {:.2}", m.camera, m.ratio))
            .collect();
        if v.is_empty() {
            "–".into()
        } else {
            v.join(", ")
        }
    };
    let iterations: std::collections::BTreeSet<u32> = results
        .rows
        .iter()
        .filter(|r| r.family == family)
        .map(|r| r.iteration)
        .collect();
    let its: Vec<String> = iterations
        .iter()
        .map(|i| format!("gap share it {i}"))
        .collect();
    let _ = writeln!(
        md,
        "\nPer representation draw (each seed trained its own; shift ratio on the policy theme's embeddings, 1: no better \
         than predicting no change; gap share: (center − equivariant) / (center − all-cameras) of that seed's mean \
         cross-track error):\n\n| seed | learned, as fitted | learned, as used | translation, as used | {} |\n|---|---|---|---|{}",
        its.join(" | "),
        "---|".repeat(its.len())
    );
    for seed in seeds {
        let shares: Vec<String> = iterations
            .iter()
            .map(|&it| {
                let cte = |setup| seed_cte(results, family, (setup, seed, it));
                match (cte("center"), cte("equivariant"), cte("all-cameras")) {
                    (Some(c), Some(e), Some(a)) if c - a > 1e-9 => {
                        format!("{:.0} %", 100.0 * (c - e) / (c - a))
                    }
                    (Some(_), Some(_), Some(_)) => "no gap".into(),
                    _ => "–".into(),
                }
            })
            .collect();
        let _ = writeln!(
            md,
            "| {seed} | {} | {} | {} | {} |",
            ratios(seed, "learned"),
            ratios(seed, &learned_used),
            ratios(seed, &name("translation")),
            shares.join(" | ")
        );
    }
}

/// A family's heading, themes, and its DAgger-iteration-0 table with the deadline misses.
fn family_tables(md: &mut String, results: &Results, agg: &[Aggregate], family: Family) {
    let c = &results.config;
    let th = c.themes.of(family);
    let in_dist = if c.in_distribution_row {
        format!(
            "; `equivariant-in-dist` uses maps trained in `{}`",
            th.policy
        )
    } else {
        String::new()
    };
    let _ = writeln!(
        md,
        "## {family}\n\nRepresentation and maps trained in `{}` (out of distribution), policies trained and tested in `{}`{in_dist}.\n",
        th.representation, th.policy
    );
    let _ = writeln!(md, "### DAgger iteration 0\n\n| setup | interventions | interventions / min | autonomy (%) | cross-track error (m) |\n|---|---|---|---|---|");
    for a in agg.iter().filter(|a| a.iteration == 0) {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} |",
            a.setup,
            pm(a.interventions, 1),
            pm(a.interventions_per_min, 2),
            pm(a.autonomy, 1),
            pm(a.cte, 2)
        );
    }
    let (fallback, steps) = results
        .rows
        .iter()
        .filter(|r| r.family == family)
        .map(|r| r.fallback_steps())
        .fold((0, 0), |(f, s), (a, b)| (f + a, s + b));
    let _ = writeln!(
        md,
        "\nActions that missed their simulator's deadline (the expert drove those steps instead): {fallback} of {steps} \
         held-out steps, every setup and iteration.{}",
        if fallback > 0 { " **These rows partly measure the expert.**" } else { "" }
    );
    map_transfer_lines(md, results, family);
    if agg.iter().any(|a| a.setup == "translation-map") {
        let _ = writeln!(
            md,
            "\n`translation-map`: M(Z) = Z + Δ_j with Δ_j the mean of Z_j − Z_c over the representation's own data (`{}`), \
             the data its learned maps were trained on; the policy's multi-camera data are never used for it.",
            th.representation
        );
    }
    if agg
        .iter()
        .any(|a| a.setup == crate::experiment::keys::EXPERT_ROW)
    {
        let _ = writeln!(
            md,
            "\n`{}`: no policy; the simulators' own expert drives the same held-out routes and meets the same pushes. \
             It is what every row imitates, so its distance is the part of a row's error that imitation could still remove.",
            crate::experiment::keys::EXPERT_ROW
        );
    }
}

/// Cross-track error (and interventions) of every setup at every DAgger iteration.
fn dagger_table(md: &mut String, agg: &[Aggregate]) {
    let its: Vec<u32> = {
        let mut v: Vec<u32> = agg.iter().map(|a| a.iteration).collect();
        v.sort_unstable();
        v.dedup();
        v
    };
    let _ = write!(
        md,
        "\n### Cross-track error (m) over DAgger iterations\n\n| setup |"
    );
    for i in &its {
        let _ = write!(md, " it {i} |");
    }
    let _ = write!(md, "\n|---|");
    for _ in &its {
        let _ = write!(md, "---|");
    }
    let _ = writeln!(md);
    let mut setups: Vec<&str> = agg.iter().map(|a| a.setup.as_str()).collect();
    setups.dedup();
    for s in setups {
        let _ = write!(md, "| {s} |");
        for i in &its {
            let cell = agg
                .iter()
                .find(|a| a.setup == s && a.iteration == *i)
                .map(|a| format!("{} ({:.0} int.)", pm(a.cte, 2), a.interventions.0))
                .unwrap_or_default();
            let _ = write!(md, " {cell} |");
        }
        let _ = writeln!(md);
    }
}

/// A vector of per-action values, `⟨+0.012, −0.003⟩`.
fn vector(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:+.4}")).collect();
    format!("⟨{}⟩", parts.join(", "))
}

/// Each setup's policies on held-out expert frames, open loop (mean over seeds): the error
/// against the expert on the center camera, and the correction learned for each other camera
/// beside the declared one. It tells apart a policy that does not steer back from one that
/// steers back by a different gain than its labels asked.
fn open_loop_section(md: &mut String, results: &Results, family: Family) {
    let rows: Vec<&EvalRow> = results
        .rows
        .iter()
        .filter(|r| r.family == family && r.open_loop.is_some())
        .collect();
    let Some(first) = rows.iter().find_map(|r| r.open_loop.as_ref()) else {
        return;
    };
    let cams: Vec<usize> = (0..first.cameras.len())
        .filter(|&c| first.cameras[c] != crate::rollout::simpool::POLICY_CAMERA)
        .collect();
    let _ = writeln!(
        md,
        "\n### Open loop on held-out expert frames\n\n{} frames the expert drove on the held-out routes, every camera, never trained on. \
         Error: root mean square of policy − expert on the center camera. Response to a camera: the mean change of the policy's action when it \
         is shown that camera's image of the same moment instead of the center's, i.e. the correction it learned for that displacement; \
         the first row gives the corrections the simulators declared (the all-cameras labels).\n",
        first.frames
    );
    let _ = write!(md, "| setup | iteration | seeds | error |");
    for &c in &cams {
        let _ = write!(md, " response to {} |", first.cameras[c]);
    }
    let _ = write!(md, "\n|---|---|---|---|");
    for _ in &cams {
        let _ = write!(md, "---|");
    }
    let _ = write!(md, "\n| declared | | | |");
    for &c in &cams {
        let _ = write!(md, " {} |", vector(&first.declared[c]));
    }
    let _ = writeln!(md);
    // In the tables' order: setups as configured, iterations in turn.
    let agg = aggregate(results, family);
    for (it, setup) in agg.iter().map(|a| (a.iteration, a.setup.as_str())) {
        let group: Vec<&OpenLoop> = rows
            .iter()
            .filter(|r| r.iteration == it && r.setup == setup)
            .filter_map(|r| r.open_loop.as_ref())
            .collect();
        if group.is_empty() {
            continue;
        }
        let mean = |f: &dyn Fn(&OpenLoop) -> &[f64]| elementwise_mean(&group, f);
        let _ = write!(
            md,
            "| {setup} | {it} | {} | {} |",
            group.len(),
            vector(&mean(&|o| &o.center_rmse))
        );
        for &c in &cams {
            let _ = write!(md, " {} |", vector(&mean(&|o| &o.response[c])));
        }
        let _ = writeln!(md);
    }
    side_answer_table(md, &rows, &cams, &first.cameras, &agg);
    shift_parts_table(md, &rows, &cams, &first.cameras, &agg);
}

/// How each setup's answer grows along a shift: its change of action on a quarter, a half and
/// the whole of the predicted and the real shift, as a gain on the declared correction (the
/// answer's component along it over that part of its length; 1: the declared correction, in
/// proportion). It tells a head that corrects small displacements in proportion from one that
/// answers only the whole camera offset it was shown.
fn shift_parts_table(
    md: &mut String,
    rows: &[&EvalRow],
    cams: &[usize],
    names: &[String],
    agg: &[Aggregate],
) {
    type Pair<'a> = (&'a OpenLoop, &'a SideAnswer);
    let parts = SideAnswer::PARTS;
    fn measured<'a>(r: &&'a EvalRow) -> Option<Pair<'a>> {
        let o = r.open_loop.as_ref()?;
        let s = o.side.as_ref()?;
        (s.part_predicted.len() == SideAnswer::PARTS.len()).then_some((o, s))
    }
    if !rows.iter().any(|r| measured(r).is_some()) {
        return;
    }
    let fractions: Vec<String> = parts
        .iter()
        .map(|a| a.to_string())
        .chain(["1".to_string()])
        .collect();
    let _ = writeln!(
        md,
        "\nThe same frames, the center embedding moved by a part ({}) of each setup's predicted shift (\"predicted\") and of the \
         real camera's (\"real\"): the policy's change of action as a gain on the declared correction (its component along the \
         correction over that part of the correction's length; 1: the declared correction, in proportion to the displacement).\n",
        fractions.join(", ")
    );
    let _ = write!(md, "| setup | iteration | seeds |");
    for &c in cams {
        let _ = write!(md, " predicted {0} | real {0} |", names[c]);
    }
    let _ = write!(md, "\n|---|---|---|");
    for _ in cams {
        let _ = write!(md, "---|---|");
    }
    let _ = writeln!(md);
    for (it, setup) in agg.iter().map(|a| (a.iteration, a.setup.as_str())) {
        let pairs: Vec<(&OpenLoop, &SideAnswer)> = rows
            .iter()
            .filter(|r| r.iteration == it && r.setup == setup)
            .filter_map(measured)
            .collect();
        let group: Vec<&(&OpenLoop, &SideAnswer)> = pairs.iter().collect();
        if group.is_empty() {
            continue;
        }
        let _ = write!(md, "| {setup} | {it} | {} |", group.len());
        for &c in cams {
            let declared = elementwise_mean(&group, &|(o, _): &Pair| &o.declared[c]);
            let norm: f64 = declared.iter().map(|d| d * d).sum();
            let gain = |answer: &[f64], part: f64| -> String {
                if norm <= 0.0 {
                    return "–".into();
                }
                let along: f64 = answer.iter().zip(&declared).map(|(a, d)| a * d).sum();
                format!("{:.2}", along / (part * norm))
            };
            let cell = |f: &dyn Fn(usize) -> Vec<f64>, whole: Vec<f64>| -> String {
                let mut g: Vec<String> = parts
                    .iter()
                    .enumerate()
                    .map(|(k, &a)| gain(&f(k), a))
                    .collect();
                g.push(gain(&whole, 1.0));
                g.join(" / ")
            };
            let predicted = cell(
                &|k| elementwise_mean(&group, &|(_, s): &Pair| &s.part_predicted[k][c]),
                elementwise_mean(&group, &|(_, s): &Pair| &s.predicted[c]),
            );
            let real = cell(
                &|k| elementwise_mean(&group, &|(_, s): &Pair| &s.part_real[k][c]),
                elementwise_mean(&group, &|(o, _): &Pair| &o.response[c]),
            );
            let _ = write!(md, " {predicted} | {real} |");
        }
        let _ = writeln!(md);
    }
}

/// The mean over `group` (one entry per seed) of the vector `f` picks from each.
fn elementwise_mean<T>(group: &[&T], f: &dyn Fn(&T) -> &[f64]) -> Vec<f64> {
    let mut acc = vec![0.0; group.first().map_or(0, |g| f(g).len())];
    for g in group {
        for (a, v) in acc.iter_mut().zip(f(g)) {
            *a += v / group.len() as f64;
        }
    }
    acc
}

/// Each setup's answer to the rows it was trained on for the other cameras, made from the same
/// held-out frames, beside the real camera's shift taken along the predicted one: where the
/// policies answer real cameras with less than the declared correction, it tells a head that
/// learned too little from maps that point elsewhere.
fn side_answer_table(
    md: &mut String,
    rows: &[&EvalRow],
    cams: &[usize],
    names: &[String],
    agg: &[Aggregate],
) {
    if !rows
        .iter()
        .any(|r| r.open_loop.as_ref().is_some_and(|o| o.side.is_some()))
    {
        return;
    }
    let _ = writeln!(
        md,
        "\nThe same frames through each setup's own rows for the other cameras (the maps' predictions from the center camera's embedding; \
         the real embeddings for all-cameras): \"predicted\" is the policy's mean change of action on them, what its labels taught it; \
         \"along\" is its change when the center embedding is moved by the real camera's shift projected on the predicted shift's direction, \
         \"across\" by what of the real shift is left (the real camera's own answer is in the table above). \
         A policy answering its predicted rows with the declared correction and the real camera with less learned its labels; \
         its maps' shift is not the real one.\n"
    );
    let _ = write!(md, "| setup | iteration | seeds |");
    for &c in cams {
        let _ = write!(
            md,
            " predicted {0} | real {0} along it | real {0} across it |",
            names[c]
        );
    }
    let _ = write!(md, "\n|---|---|---|");
    for _ in cams {
        let _ = write!(md, "---|---|---|");
    }
    let _ = writeln!(md);
    for (it, setup) in agg.iter().map(|a| (a.iteration, a.setup.as_str())) {
        let group: Vec<&SideAnswer> = rows
            .iter()
            .filter(|r| r.iteration == it && r.setup == setup)
            .filter_map(|r| r.open_loop.as_ref().and_then(|o| o.side.as_ref()))
            .collect();
        if group.is_empty() {
            continue;
        }
        let mean = |f: &dyn Fn(&SideAnswer) -> &[f64]| elementwise_mean(&group, f);
        let _ = write!(md, "| {setup} | {it} | {} |", group.len());
        for &c in cams {
            let across = if group.iter().all(|s| s.across.len() > c) {
                vector(&mean(&|s| &s.across[c]))
            } else {
                "–".to_string()
            };
            let _ = write!(
                md,
                " {} | {} | {across} |",
                vector(&mean(&|s| &s.predicted[c])),
                vector(&mean(&|s| &s.along[c]))
            );
        }
        let _ = writeln!(md);
    }
}

/// The live parameter changes and the simulators not used, when there are any.
fn run_sections(md: &mut String, results: &Results) {
    if !results.param_changes.is_empty() {
        let _ = writeln!(md, "## Live parameter changes\n\n| parameter | value | applied at | t (s) |\n|---|---|---|---|");
        for p in &results.param_changes {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {:.1} |",
                p.name, p.value, p.applied_at, p.elapsed_s
            );
        }
    }
    if !results.quarantined.is_empty() {
        let _ = writeln!(
            md,
            "## Simulators not used

Quarantined during the run; their episodes ran on the others and nothing they sent              was stored.

| simulator | implementation | family | why |
|---|---|---|---|"
        );
        for q in &results.quarantined {
            let _ = writeln!(
                md,
                "| `{}` | {} | {} | {:?}: {} |",
                q.sim_id,
                q.simulator,
                q.family,
                q.kind,
                q.reason.replace('|', "\\|")
            );
        }
    }
}

/// The label corrections the simulators of `data` declared (they label the side cameras of the
/// all-cameras and augmented setups), one line; `what` names `data` in it. Only the simulators
/// that delivered episodes of `data` are named: with more simulators than collection routes the
/// others never declared labels for it, and listing them would claim what was not used.
pub fn labels_note(data: &Dataset, what: &str) -> Option<String> {
    let names: Vec<String> = data.spec().camera_names.clone();
    let declared = data.sims().map(|info| {
        let cams: Vec<String> = info
            .cameras
            .iter()
            .filter(|c| c.label_correction.iter().any(|&v| v != 0.0))
            .map(|c| {
                let v: Vec<String> = c
                    .label_correction
                    .iter()
                    .map(|v| format!("{v:+.4}"))
                    .collect();
                format!("{} ⟨{}⟩", c.name, v.join(", "))
            })
            .collect();
        (info.sim_id.clone(), info.simulator.clone(), cams.join(", "))
    });
    let per_sim = group_declarations(declared);
    (!per_sim.is_empty()).then(|| {
        format!(
            "Label corrections declared by the simulators that delivered {what} (added to the expert's action for each camera of {}): {}.",
            names.join("/"),
            per_sim.join("; ")
        )
    })
}

/// `(sim id, simulator kind, declaration)` → one entry per kind and declaration, in order of
/// first appearance, naming its simulators: a run's sixteen embedded flyers declare the same
/// and are one entry.
fn group_declarations(declared: impl Iterator<Item = (String, String, String)>) -> Vec<String> {
    let mut groups: Vec<((String, String), Vec<String>)> = Vec::new();
    for (id, simulator, what) in declared {
        let key = (simulator, what);
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, ids)) => ids.push(id),
            None => groups.push((key, vec![id])),
        }
    }
    groups
        .into_iter()
        .map(|((simulator, what), ids)| {
            let who = match ids.len() {
                1 => format!("{} ({simulator})", id_list(&ids)),
                n => format!("{} ({n} simulators, {simulator})", id_list(&ids)),
            };
            format!("{who}: {what}")
        })
        .collect()
}

/// Simulator ids, those that differ only by a trailing number written once with their numbers
/// in runs: `emb-flying-{0–3, 5, 9}`, in number order (`2` before `10`).
fn id_list(ids: &[String]) -> String {
    let mut numbered: Vec<(String, Vec<u64>)> = Vec::new();
    let mut plain = Vec::new();
    for id in ids {
        let prefix = id.trim_end_matches(|c: char| c.is_ascii_digit());
        match id[prefix.len()..].parse::<u64>() {
            // A leading zero would not survive being written back as a number.
            Ok(n) if n.to_string() == id[prefix.len()..] => {
                match numbered.iter_mut().find(|(p, _)| p == prefix) {
                    Some((_, ns)) => ns.push(n),
                    None => numbered.push((prefix.to_string(), vec![n])),
                }
            }
            _ => plain.push(format!("`{id}`")),
        }
    }
    let mut out: Vec<String> = numbered
        .into_iter()
        .map(|(prefix, mut ns)| {
            ns.sort_unstable();
            if let [n] = ns.as_slice() {
                return format!("`{prefix}{n}`");
            }
            let mut runs: Vec<String> = Vec::new();
            let mut k = 0;
            while k < ns.len() {
                let mut j = k;
                while j + 1 < ns.len() && ns[j + 1] == ns[j] + 1 {
                    j += 1;
                }
                runs.push(if j == k {
                    ns[k].to_string()
                } else {
                    format!("{}–{}", ns[k], ns[j])
                });
                k = j + 1;
            }
            format!("`{prefix}{{{}}}`", runs.join(", "))
        })
        .collect();
    out.extend(plain);
    out.join(", ")
}

/// The paired comparisons of `family`: equivariant against every other setup, and the share of
/// the center → all-cameras gap it closes, per DAgger iteration.
fn paired_section(md: &mut String, stats: &crate::report::statistics::Statistics, family: Family) {
    let paired: Vec<_> = stats.paired.iter().filter(|p| p.family == family).collect();
    if paired.is_empty() {
        return;
    }
    let _ = writeln!(
        md,
        "\n### Paired comparisons\n\nEvery setup ran on the same seeds, routes and start states: differences are taken per \
         (seed, route) episode, intervals are 95 % hierarchical bootstrap intervals ({} resamples of seeds, then of routes \
         within each seed). Negative: equivariant stays closer to the path, or is taken over less often. \
         The in-distribution row is also compared with center: it shows what maps trained out of distribution lose.\n",
        stats.resamples
    );
    let _ = writeln!(
        md,
        "| iteration | measure | comparison | episodes | Δ | 95 % interval | interval excludes 0 |\n|---|---|---|---|---|---|---|"
    );
    let mut paired = paired;
    paired.sort_by_key(|p| (p.iteration, p.metric));
    for p in &paired {
        let _ = writeln!(
            md,
            "| {} | {} | {} − {} | {} | {:+.3} | [{:+.3}, {:+.3}] | {} |",
            p.iteration,
            p.metric.label(),
            p.subject,
            p.other,
            p.episodes,
            p.mean,
            p.lo,
            p.hi,
            if p.separated() { "yes" } else { "no" }
        );
    }
    for g in stats.gap_closed.iter().filter(|g| g.family == family) {
        if !g.share.is_finite() {
            let _ = writeln!(
                md,
                "\nIteration {}: {} is not closer to the path than center on these {} episodes, so there is no \
                 gap for equivariant to close (the share is undefined).",
                g.iteration, g.upper, g.episodes
            );
            continue;
        }
        let _ =
            writeln!(
            md,
            "\nIteration {}: equivariant closes {:.0} % of the center → {} cross-track error gap \
             (95 % interval [{:.0} %, {:.0} %], {} episodes over {} seeds{}).",
            g.iteration,
            100.0 * g.share,
            g.upper,
            100.0 * g.lo,
            100.0 * g.hi,
            g.episodes,
            g.seeds,
            if g.undefined_resamples > 0 {
                format!("; {} resamples without a positive gap left out", g.undefined_resamples)
            } else {
                String::new()
            }
        );
    }
    let _ = writeln!(md);
}

/// The measure table's header and its probe and decoder rows, before and after training.
fn probe_rows(md: &mut String, d: &crate::train::diagnostics::RepresentationDiagnostics) {
    let _ = writeln!(md, "| measure | untrained | trained |\n|---|---|---|");
    let (b, a) = (&d.before, &d.after);
    let _ = writeln!(
        md,
        "| probe R²: camera lateral offset | {:.3} | {:.3} |",
        b.probe.lateral_offset_r2, a.probe.lateral_offset_r2
    );
    if let (Some(vb), Some(va)) = (b.probe.vertical_offset_r2, a.probe.vertical_offset_r2) {
        let _ = writeln!(
            md,
            "| probe R²: camera vertical offset | {vb:.3} | {va:.3} |"
        );
    }
    let _ = writeln!(
        md,
        "| probe R²: cross-track error (center camera) | {:.3} | {:.3} |",
        b.probe.cte_r2, a.probe.cte_r2
    );
    let _ = writeln!(
        md,
        "| probe RMSE, m: cross-track error (held-out spread {:.3} m) | {:.3} | {:.3} |",
        a.probe.cte_spread_m, b.probe.cte_rmse_m, a.probe.cte_rmse_m
    );
    let _ = writeln!(
        md,
        "| probe R²: each camera's label (expert action + correction) | {:.3} | {:.3} |",
        b.probe.label_r2, a.probe.label_r2
    );
    let _ = writeln!(
        md,
        "| embedding std (mean over dimensions) | {:.3} | {:.3} |",
        b.probe.embedding_std, a.probe.embedding_std
    );
    let _ = writeln!(
        md,
        "| probe R²: side camera's lateral offset from z_j − z_c | {:.3} | {:.3} |",
        b.probe.lateral_shift_r2, a.probe.lateral_shift_r2
    );
    if let (Some(vb), Some(va)) = (b.probe.vertical_shift_r2, a.probe.vertical_shift_r2) {
        let _ = writeln!(
            md,
            "| probe R²: side camera's vertical offset from z_j − z_c | {vb:.3} | {va:.3} |"
        );
    }
    let _ = writeln!(
        md,
        "| decoder error / image spread | {:.2} | {:.2} |",
        b.decoder_ratio, a.decoder_ratio
    );
    if let (Some(sb), Some(sa)) = (b.decoder_split, a.decoder_split) {
        let _ = writeln!(
            md,
            "| the images' {k}×{k} block means: share of the spread; decoder error / their spread | {:.0} %; {:.2} | {:.0} %; {:.2} |",
            100.0 * sb.coarse_share,
            sb.coarse_ratio,
            100.0 * sa.coarse_share,
            sa.coarse_ratio,
            k = sa.block
        );
        let _ = writeln!(
            md,
            "| what lies within the blocks: decoder error / its spread | {:.2} | {:.2} |",
            sb.fine_ratio, sa.fine_ratio
        );
    }
}

/// The representation diagnostics of `models/rep-<name>-diagnostics.json` as a markdown note
/// (`None` when the run wrote none, e.g. a rig without a center camera).
pub fn diagnostics_note(dir: &Path, name: &str) -> Result<Option<String>> {
    let path = dir
        .join("models")
        .join(format!("rep-{name}-diagnostics.json"));
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).at(&path),
    };
    let d: crate::train::diagnostics::RepresentationDiagnostics = serde_json::from_slice(&bytes)?;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "Representation `{name}`: loss λ = ({}, {}, {}), L_eq in the {} form, {} Adam steps over {} epochs on {} samples; \
         probes and decoder on {} held-out samples (whole episodes).\n",
        d.loss.rc, d.loss.eq, d.loss.eq_rc,
        match d.loss.eq_form {
            crate::model::losses::EqForm::Paper => "paper's (per-element mean squared error)",
            crate::model::losses::EqForm::Spread => "spread-scaled (error / the target embeddings' spread over the batch)",
            crate::model::losses::EqForm::Shift => "shift-scaled (error / the mean squared difference of the two cameras' embeddings)",
        },
        d.steps, d.epochs, d.n_train_samples, d.n_probe_val_samples
    );
    probe_rows(&mut md, &d);
    let share = |g: Option<&crate::train::diagnostics::GradientShares>| {
        g.map(|g| {
            let [r, e, q] = g.shares();
            format!("{:.0} / {:.0} / {:.0} %", 100.0 * r, 100.0 * e, 100.0 * q)
        })
        .unwrap_or_default()
    };
    let _ = writeln!(
        md,
        "| gradient on the encoder, rc / eq / eq-rc | {} | {} |",
        share(d.gradient_shares.first()),
        share(d.gradient_shares.last())
    );
    let ratios = |v: &[f64]| {
        v.iter()
            .map(|r| format!("{r:.2}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let _ = write!(
        md,
        "\nHeld-out shift ratio ‖M(Z_c) − Z_j‖² / ‖Z_c − Z_j‖² for {} (1: no better than predicting no change): \
         jointly trained maps {}, translation map {}",
        d.maps_joint.to.join(", "),
        ratios(&d.maps_joint.learned),
        ratios(&d.maps_joint.translation)
    );
    if let Some(f) = &d.maps_fitted {
        let _ = write!(md, ", maps after the post-hoc fit {}", ratios(&f.learned));
    }
    let _ = writeln!(md, ".");
    Ok(Some(md))
}

/// Cross-track error vs DAgger iteration, one line per setup.
pub fn plot_cte(dir: &Path, results: &Results, family: Family) -> Result<()> {
    let agg = aggregate(results, family);
    if agg.is_empty() {
        return Ok(());
    }
    let path = dir.join(format!("cte_{family}.png"));
    let root = BitMapBackend::new(&path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let max_it = agg.iter().map(|a| a.iteration).max().unwrap_or(0).max(1);
    let max_cte = agg.iter().map(|a| a.cte.0 + a.cte.1).fold(0.1, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{family}: cross-track error vs DAgger iteration"),
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(-0.2f64..max_it as f64 + 0.2, 0f64..max_cte)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("DAgger iteration")
        .y_desc("cross-track error (m)")
        .x_labels(max_it as usize + 1)
        .draw()
        .map_err(plot_err)?;
    let mut setups: Vec<&str> = agg.iter().map(|a| a.setup.as_str()).collect();
    setups.dedup();
    for (k, s) in setups.iter().enumerate() {
        let color = Palette99::pick(k).to_rgba();
        let pts: Vec<(f64, f64)> = agg
            .iter()
            .filter(|a| a.setup == *s)
            .map(|a| (a.iteration as f64, a.cte.0))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(plot_err)?
            .label(s.to_string())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        chart
            .draw_series(pts.iter().map(|p| Circle::new(*p, 4, color.filled())))
            .map_err(plot_err)?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    Ok(())
}

/// The x and y range of the first episode's trajectory and reference path of every row.
fn trajectory_bounds(rows: &[&EvalRow]) -> (f32, f32, f32, f32) {
    let (mut x0, mut x1, mut y0, mut y1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
    for r in rows {
        for p in r
            .episodes
            .first()
            .map(|e| e.trajectory.as_slice())
            .unwrap_or(&[])
        {
            x0 = x0.min(p.x.min(p.ref_x));
            x1 = x1.max(p.x.max(p.ref_x));
            y0 = y0.min(p.y.min(p.ref_y));
            y1 = y1.max(p.y.max(p.ref_y));
        }
    }
    (x0, x1, y0, y1)
}

/// Driven vs reference trajectory on the first held-out route, iteration 0, first seed, for
/// center, equivariant and all-cameras; interventions marked with crosses.
pub fn plot_trajectories(dir: &Path, results: &Results, family: Family) -> Result<()> {
    let seed = results.config.seeds[0];
    let wanted = ["center", "equivariant", "all-cameras"];
    let rows: Vec<_> = results
        .rows
        .iter()
        .filter(|r| {
            r.family == family
                && r.iteration == 0
                && r.seed == seed
                && wanted.contains(&r.setup.as_str())
        })
        .collect();
    let Some(first) = rows.first().and_then(|r| r.episodes.first()) else {
        return Ok(());
    };
    let (x0, x1, y0, y1) = trajectory_bounds(&rows);
    let pad = 5.0;
    let path = dir.join(format!("trajectory_{family}.png"));
    let root = BitMapBackend::new(&path, (800, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{family}: held-out route {} (seed {seed}, iteration 0)",
                first.seed
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(32)
        .y_label_area_size(44)
        .build_cartesian_2d(
            (x0 - pad) as f64..(x1 + pad) as f64,
            (y0 - pad) as f64..(y1 + pad) as f64,
        )
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(plot_err)?;
    let reference: Vec<(f64, f64)> = first
        .trajectory
        .iter()
        .map(|p| (p.ref_x as f64, p.ref_y as f64))
        .collect();
    chart
        .draw_series(LineSeries::new(reference, BLACK.stroke_width(3)))
        .map_err(plot_err)?
        .label("reference")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(3)));
    for (k, r) in rows.iter().enumerate() {
        let Some(ep) = r.episodes.first() else {
            continue;
        };
        let color = Palette99::pick(k + 1).to_rgba();
        let pts: Vec<(f64, f64)> = ep
            .trajectory
            .iter()
            .map(|p| (p.x as f64, p.y as f64))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(plot_err)?
            .label(format!("{} ({} interventions)", r.setup, ep.interventions))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        // Mark where each takeover began.
        let starts: Vec<(f64, f64)> = ep
            .trajectory
            .windows(2)
            .filter(|w| w[1].intervening && !w[0].intervening)
            .map(|w| (w[1].x as f64, w[1].y as f64))
            .collect();
        chart
            .draw_series(
                starts
                    .into_iter()
                    .map(|p| Cross::new(p, 7, color.stroke_width(3))),
            )
            .map_err(plot_err)?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    Ok(())
}

/// Error / spread of what [`plot_reconstructions`] draws, on up to 64 samples spread over its
/// dataset.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReconstructionErrors {
    /// The decoder's [`losses::reconstruction_ratio`] on the center images.
    pub center: f64,
    /// The left and right images decoded from M_{c→side}(z_c) against the real ones.
    pub sides: f64,
}

/// Real side-camera images beside those decoded from M_{c→side}(Z_c), for a few samples;
/// `None` when the rig has no center, left and right cameras.
pub fn plot_reconstructions(
    dir: &Path,
    family: Family,
    model: &RepresentationModel,
    data: &Dataset,
    samples: usize,
) -> Result<Option<ReconstructionErrors>> {
    let spec = data.spec();
    let (Some(c), Some(l), Some(r)) = (
        spec.camera_index("center"),
        spec.camera_index("left"),
        spec.camera_index("right"),
    ) else {
        return Ok(None);
    };
    let (h, w) = (spec.height as usize, spec.width as usize);
    let n = samples.min(data.len());
    if n == 0 {
        return Ok(None);
    }
    let idx: Vec<usize> = (0..n).map(|k| k * data.len() / n).collect();
    let decode = |side: usize| -> Result<Vec<u8>> {
        let x = data.batch_images(&idx, &[c], model.device());
        let map = model
            .learned_map(c, side)
            .ok_or_else(|| LearnerError::NotFound("learned map".into()))?;
        let out = tch::no_grad(|| {
            let z = model.encode(&x.select(1, 0));
            model.decoder.forward(&map.forward(&z))
        });
        // [N, 3, H, W] in [0, 1] → [N, H, W, 3] bytes.
        let bytes = (out.clamp(0.0, 1.0) * 255.0)
            .round()
            .to_kind(tch::Kind::Uint8)
            .permute([0, 2, 3, 1])
            .contiguous()
            .to_device(tch::Device::Cpu);
        let mut v = vec![0u8; n * h * w * 3];
        let len = v.len();
        bytes.copy_data_u8(&mut v, len);
        Ok(v)
    };
    let pred_l = decode(l)?;
    let pred_r = decode(r)?;
    // Columns: real left | predicted left | real center | predicted right | real right.
    let gap = 4;
    let mut img = image::RgbImage::from_pixel(
        (5 * w + 4 * gap) as u32,
        (n * h + (n - 1) * gap) as u32,
        image::Rgb([255, 255, 255]),
    );
    for (k, &i) in idx.iter().enumerate() {
        let cols: [&[u8]; 5] = [
            data.image(i, l),
            &pred_l[k * h * w * 3..(k + 1) * h * w * 3],
            data.image(i, c),
            &pred_r[k * h * w * 3..(k + 1) * h * w * 3],
            data.image(i, r),
        ];
        for (col, src) in cols.iter().enumerate() {
            for y in 0..h {
                for x in 0..w {
                    let p = (y * w + x) * 3;
                    img.put_pixel(
                        (col * (w + gap) + x) as u32,
                        (k * (h + gap) + y) as u32,
                        image::Rgb([src[p], src[p + 1], src[p + 2]]),
                    );
                }
            }
        }
    }
    let path = dir.join(format!("reconstructions_{family}.png"));
    img.save(&path)
        .map_err(|e| LearnerError::Image(e.to_string()))?;
    let m = data.len().min(64);
    let spread: Vec<usize> = (0..m).map(|k| k * data.len() / m).collect();
    let x = data.batch_images(&spread, &[c, l, r], model.device());
    let center = x.select(1, 0);
    let z = tch::no_grad(|| model.encode(&center));
    let (mut err, mut var) = (0.0, 0.0);
    for (k, side) in [(1, l), (2, r)] {
        let map = model
            .learned_map(c, side)
            .ok_or_else(|| LearnerError::NotFound("learned map".into()))?;
        let decoded = tch::no_grad(|| model.decoder.forward(&map.forward(&z)));
        let (e, v) = losses::error_and_spread(&decoded, &x.select(1, k));
        err += e;
        var += v;
    }
    let rec = tch::no_grad(|| model.decoder.forward(&z));
    Ok(Some(ReconstructionErrors {
        center: losses::error_ratio(&rec, &center),
        sides: err / f64::max(var, 1e-12),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::statistics::tests::{results, row};
    use crate::rollout::simpool::{QuarantineKind, Quarantined};

    #[test]
    fn the_report_names_the_warm_up_and_the_last_layer_start_only_when_they_ran() {
        let mut c = crate::experiment::config::ExperimentConfig::default();
        let mut md = String::new();
        method_departures(&mut md, &c);
        assert!(
            !md.contains("eq_warmup_epochs") && !md.contains("decoder_last_init"),
            "{md}"
        );
        c.representation.loss.eq_warmup_epochs = 5.0;
        c.model.decoder_last_init = 0.1;
        let mut md = String::new();
        method_departures(&mut md, &c);
        assert!(md.contains("over the first 5 epochs"), "{md}");
        assert!(md.contains("0.1 times its initial draw"), "{md}");
    }

    /// The parts table gives each answer's component along the declared correction over that
    /// part of the correction, per camera: a head answering a quarter of the shift with a
    /// sixteenth of the correction (its square) reads 0.25 there.
    #[test]
    fn the_parts_table_gives_gains_on_the_declared_correction() {
        use crate::experiment::evaluation::{OpenLoop, SideAnswer};
        let decl = vec![vec![0.04, 0.0], vec![0.0, 0.0], vec![-0.04, 0.0]];
        let scaled = |k: f64| -> Vec<Vec<f64>> {
            decl.iter()
                .map(|d| d.iter().map(|x| x * k).collect())
                .collect()
        };
        let mut r = row("equivariant", 0, &[0.3]);
        r.open_loop = Some(OpenLoop {
            frames: 10,
            cameras: vec!["left".into(), "center".into(), "right".into()],
            center_rmse: vec![0.01, 0.01],
            // The real cameras get half the correction, and an answer across it that the gain
            // does not count.
            response: scaled(0.5).into_iter().map(|v| vec![v[0], 0.3]).collect(),
            declared: decl.clone(),
            side: Some(SideAnswer {
                predicted: scaled(1.0),
                along: scaled(0.5),
                across: scaled(0.0),
                // Predicted: the square of the part; real: in proportion, at half the gain.
                part_predicted: vec![scaled(0.0625), scaled(0.25)],
                part_real: vec![scaled(0.125), scaled(0.25)],
            }),
        });
        let mut md = String::new();
        shift_parts_table(
            &mut md,
            &[&r],
            &[0, 2],
            &["left".into(), "center".into(), "right".into()],
            &aggregate(&results(vec![r.clone()]), Family::Ground),
        );
        assert!(md.contains("| setup | iteration | seeds | predicted left | real left | predicted right | real right |"), "{md}");
        assert!(
            md.contains("| equivariant | 0 | 1 | 0.25 / 0.50 / 1.00 | 0.50 / 0.50 / 0.50 | 0.25 / 0.50 / 1.00 | 0.50 / 0.50 / 0.50 |"),
            "{md}"
        );
        // Results written before the parts were measured give no table.
        let mut old = r.clone();
        if let Some(s) = old.open_loop.as_mut().and_then(|o| o.side.as_mut()) {
            s.part_predicted.clear();
            s.part_real.clear();
        }
        let mut md = String::new();
        shift_parts_table(
            &mut md,
            &[&old],
            &[0, 2],
            &[],
            &aggregate(&results(vec![old.clone()]), Family::Ground),
        );
        assert!(md.is_empty(), "{md}");
    }

    #[test]
    fn identical_declarations_share_one_entry_in_number_order() {
        let e =
            |id: &str, kind: &str, what: &str| (id.to_string(), kind.to_string(), what.to_string());
        let mut declared: Vec<_> = [0, 1, 2, 3, 5, 9, 10, 11]
            .iter()
            .map(|k| {
                e(
                    &format!("emb-flying-{k}"),
                    "builtin-flying",
                    "left ⟨+0.0162⟩",
                )
            })
            .collect();
        // The dataset lists its simulators by id as text: 0, 1, 10, 11, 2, …
        declared.sort();
        declared.push(e("jsbsim-a", "jsbsim", "left ⟨+0.0100⟩"));
        declared.push(e("jsbsim-b", "jsbsim", "left ⟨+0.0100⟩"));
        declared.push(e("odd-7", "builtin-flying", "left ⟨+0.0300⟩"));
        declared.push(e("sim-07", "builtin-flying", "left ⟨+0.0300⟩"));
        assert_eq!(
            group_declarations(declared.into_iter()),
            [
                "`emb-flying-{0–3, 5, 9–11}` (8 simulators, builtin-flying): left ⟨+0.0162⟩",
                "`jsbsim-a`, `jsbsim-b` (2 simulators, jsbsim): left ⟨+0.0100⟩",
                "`odd-7`, `sim-07` (2 simulators, builtin-flying): left ⟨+0.0300⟩",
            ]
        );
    }

    #[test]
    fn the_report_gives_how_the_maps_carry_into_the_policy_theme() {
        let mut r = results(vec![row("center", 0, &[0.4, 0.5])]);
        r.config.families = vec![Family::Ground];
        for (map, camera, ratio) in [
            ("learned", "left", 0.66),
            ("learned", "right", 1.83),
            ("translation", "left", 0.3),
            ("translation", "right", 0.41),
            ("learned-aligned", "left", 0.2),
            ("learned-aligned", "right", 0.25),
            ("translation-aligned", "left", 0.5),
            ("translation-aligned", "right", 0.6),
            ("learned-covariance", "left", 0.1),
            ("learned-covariance", "right", 0.15),
            ("translation-covariance", "left", 0.4),
            ("translation-covariance", "right", 0.45),
        ] {
            r.map_transfer
                .push(crate::experiment::evaluation::MapTransfer {
                    family: Family::Ground,
                    fitted_in: "rural".into(),
                    measured_in: "urban".into(),
                    map: map.into(),
                    camera: camera.into(),
                    ratio,
                    cos: 0.5,
                    length: 0.0,
                    seed: None,
                });
        }
        let dir = tempfile::tempdir().unwrap();
        let md = write_report(dir.path(), &r, &[], &[]).unwrap();
        assert!(
            md.contains("learned left 0.66 (cos 0.50, length ×0.00), right 1.83 (cos 0.50, length ×0.00); translation left 0.30 (cos 0.50, length ×0.00), right 0.41 (cos 0.50, length ×0.00)."),
            "{md}"
        );
        assert!(
            md.contains(
                "not used by this run's policies): learned left 0.20 (cos 0.50, length ×0.00), right 0.25 (cos 0.50, length ×0.00); translation left 0.50 (cos 0.50, length ×0.00), right 0.60 (cos 0.50, length ×0.00)."
            ),
            "{md}"
        );
        assert!(
            md.contains(
                "(`representation.align = \"center-covariance\"`, the target's from the policy theme's center camera alone; \
                 not used by this run's policies): learned left 0.10 (cos 0.50, length ×0.00), right 0.15 (cos 0.50, length ×0.00); translation left 0.40 (cos 0.50, length ×0.00), right 0.45 (cos 0.50, length ×0.00)."
            ),
            "{md}"
        );
    }

    #[test]
    fn with_a_representation_per_seed_the_report_gives_each_draws_maps_and_gap_share() {
        let mut r = results(vec![
            row("center", 0, &[0.4, 0.4]),
            row("equivariant", 0, &[0.3, 0.3]),
            row("all-cameras", 0, &[0.2, 0.2]),
            row("center", 1, &[0.4, 0.4]),
            row("equivariant", 1, &[0.5, 0.5]),
            row("all-cameras", 1, &[0.2, 0.2]),
        ]);
        r.config.families = vec![Family::Ground];
        r.config.seeds = vec![0, 1];
        r.config.share_representation = false;
        r.config.representation.align = crate::experiment::config::MapAlignment::CenterMoments;
        for (seed, map, ratio) in [
            (0, "learned", 0.11),
            (0, "learned-aligned", 0.44),
            (0, "translation-aligned", 0.51),
            (1, "learned", 0.70),
            (1, "learned-aligned", 2.86),
            (1, "translation-aligned", 0.94),
        ] {
            r.map_transfer
                .push(crate::experiment::evaluation::MapTransfer {
                    family: Family::Ground,
                    fitted_in: "rural".into(),
                    measured_in: "urban".into(),
                    map: map.into(),
                    camera: "right".into(),
                    ratio,
                    cos: 0.5,
                    length: 1.0,
                    seed: Some(seed),
                });
        }
        let dir = tempfile::tempdir().unwrap();
        let md = write_report(dir.path(), &r, &[], &[]).unwrap();
        // The sentences describe the first seed's maps only.
        assert!(
            md.contains("learned right 0.11 (cos 0.50, length ×1.00);"),
            "{md}"
        );
        assert!(!md.contains("right 0.70 (cos"), "{md}");
        assert!(
            md.contains("| 0 | right 0.11 | right 0.44 | right 0.51 | 50 % |"),
            "{md}"
        );
        assert!(
            md.contains("| 1 | right 0.70 | right 2.86 | right 0.94 | -50 % |"),
            "{md}"
        );
        // With maps on the feature maps the equivariant rows use those: the table says so.
        r.config.representation.map_space = crate::experiment::config::MapSpace::Features.into();
        for (seed, ratio) in [(0, 0.23), (1, 0.31)] {
            let mut m = r.map_transfer[0].clone();
            (m.map, m.ratio, m.seed) = ("warp".into(), ratio, Some(seed));
            r.map_transfer.push(m);
        }
        let md = write_report(dir.path(), &r, &[], &[]).unwrap();
        assert!(
            md.contains("| 1 | right 0.70 | right 0.31 | right 0.94 | -50 % |"),
            "{md}"
        );
        // One shared representation: no per-draw table.
        r.map_transfer.retain(|m| m.seed == Some(0));
        let md = write_report(dir.path(), &r, &[], &[]).unwrap();
        assert!(!md.contains("Per representation draw"), "{md}");
    }

    #[test]
    fn the_report_says_how_many_steps_the_expert_drove_and_who_was_quarantined() {
        let mut late = row("equivariant", 0, &[0.2, 0.3]);
        late.episodes[1].fallback_steps = 4;
        let mut r = results(vec![row("center", 0, &[0.4, 0.5]), late]);
        r.config.families = vec![Family::Ground];
        r.quarantined.push(Quarantined {
            sim_id: "rogue-1".into(),
            simulator: "fake".into(),
            family: Family::Ground,
            kind: QuarantineKind::Invalid,
            reason: "3 episodes in a row failed validation".into(),
        });
        let dir = tempfile::tempdir().unwrap();
        let md = write_report(dir.path(), &r, &[], &[]).unwrap();
        assert!(md.contains("4 of 40 held-out steps"), "{md}");
        assert!(
            md.contains("**These rows partly measure the expert.**"),
            "{md}"
        );
        assert!(
            md.contains("| `rogue-1` | fake | ground | Invalid: 3 episodes"),
            "{md}"
        );
        let json = std::fs::read_to_string(dir.path().join("results.json")).unwrap();
        assert!(json.contains("\"kind\": \"invalid\""), "{json}");
    }
}
