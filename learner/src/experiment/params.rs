//! The learner's live parameters, each named once: its range, what it means, and the config
//! field it reads at start and writes when a change is applied at a safe point.

use crate::error::{LearnerError, Result};
use crate::experiment::config::ExperimentConfig;
use bridge::params::ParamStore;

/// A float or an integer parameter and its inclusive range.
enum Kind {
    Float(f64, f64),
    Int(i64, i64),
}

struct LiveParam {
    name: &'static str,
    kind: Kind,
    description: &'static str,
    get: fn(&ExperimentConfig) -> f64,
    set: fn(&mut ExperimentConfig, f64),
}

const LIVE_PARAMS: [LiveParam; 9] = [
    LiveParam {
        name: "lr",
        kind: Kind::Float(1e-8, 1.0),
        description: "policy learning rate (next policy training)",
        get: |c| c.policy.adam.lr,
        set: |c, v| c.policy.adam.lr = v,
    },
    LiveParam {
        name: "representation.lr",
        kind: Kind::Float(1e-8, 1.0),
        description: "representation learning rate (next representation training)",
        get: |c| c.representation.train.adam.lr,
        set: |c, v| c.representation.train.adam.lr = v,
    },
    LiveParam {
        name: "lambda1",
        kind: Kind::Float(0.0, 1e4),
        description: "weight of L_rc",
        get: |c| c.representation.loss.rc,
        set: |c, v| c.representation.loss.rc = v,
    },
    LiveParam {
        name: "lambda2",
        kind: Kind::Float(0.0, 1e4),
        description: "weight of L_eq",
        get: |c| c.representation.loss.eq,
        set: |c, v| c.representation.loss.eq = v,
    },
    LiveParam {
        name: "lambda3",
        kind: Kind::Float(0.0, 1e4),
        description: "weight of L_eq-rc",
        get: |c| c.representation.loss.eq_rc,
        set: |c, v| c.representation.loss.eq_rc = v,
    },
    LiveParam {
        name: "batch_size",
        kind: Kind::Int(1, 65536),
        description: "policy batch size",
        get: |c| c.policy.batch_size as f64,
        set: |c, v| c.policy.batch_size = v as usize,
    },
    LiveParam {
        name: "dagger_beta",
        kind: Kind::Float(0.0, 1.0),
        description: "DAgger beta (next DAgger iteration)",
        get: |c| f64::from(c.dagger.beta),
        set: |c, v| c.dagger.beta = v as f32,
    },
    LiveParam {
        name: "epochs",
        kind: Kind::Int(1, 100_000),
        description: "policy epochs",
        get: |c| c.policy.epochs as f64,
        set: |c, v| c.policy.epochs = v as usize,
    },
    LiveParam {
        name: "representation.epochs",
        kind: Kind::Int(1, 100_000),
        description: "representation epochs",
        get: |c| c.representation.train.epochs as f64,
        set: |c, v| c.representation.train.epochs = v as usize,
    },
];

/// Registers the learner's live parameters with their values from `cfg`.
pub fn learner_params(cfg: &ExperimentConfig) -> Result<ParamStore> {
    let p = ParamStore::new();
    for lp in &LIVE_PARAMS {
        let v = (lp.get)(cfg);
        let r = match lp.kind {
            Kind::Float(lo, hi) => p.register_float(lp.name, v, lo, hi, lp.description),
            Kind::Int(lo, hi) => p.register_int(lp.name, v as i64, lo, hi, lp.description),
        };
        r.map_err(|e| LearnerError::Config(e.to_string()))?;
    }
    Ok(p)
}

/// Writes every parameter's current value into `cfg`.
pub fn apply(params: &ParamStore, cfg: &mut ExperimentConfig) {
    for lp in &LIVE_PARAMS {
        if let Some(v) = params.get_f64(lp.name) {
            (lp.set)(cfg, v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridge::wire::ParamValue;

    #[test]
    fn every_parameter_reads_and_writes_its_own_field() {
        let mut cfg = ExperimentConfig::default();
        let p = learner_params(&cfg).unwrap();
        assert_eq!(p.names().len(), LIVE_PARAMS.len());
        for (i, lp) in LIVE_PARAMS.iter().enumerate() {
            let v = match lp.kind {
                Kind::Float(lo, hi) => ParamValue::Float(lo + (hi - lo) * 0.25),
                Kind::Int(lo, _) => ParamValue::Int(lo + 7 + i as i64),
            };
            p.set(lp.name, v).unwrap();
        }
        apply(&p, &mut cfg);
        for lp in &LIVE_PARAMS {
            let want = p.get_f64(lp.name).unwrap();
            let got = (lp.get)(&cfg);
            assert!(
                (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                "{}: {got} != {want}",
                lp.name
            );
        }
    }

    #[test]
    fn the_learner_refuses_values_outside_its_ranges() {
        let p = learner_params(&ExperimentConfig::default()).unwrap();
        assert!(p.set("lr", ParamValue::Float(2.0)).is_err(), "above 1");
        assert!(p.set("lr", ParamValue::Float(0.0)).is_err(), "below 1e-8");
        assert!(p.set("batch_size", ParamValue::Int(0)).is_err());
        assert!(p.set("dagger_beta", ParamValue::Float(1.5)).is_err());
        assert!(
            p.set("epochs", ParamValue::Float(1.5)).is_err(),
            "an integer parameter"
        );
        assert!(p.set("no_such", ParamValue::Float(1.0)).is_err());
        assert!(
            p.set("lambda2", ParamValue::Float(0.0)).is_ok(),
            "a zero weight is allowed"
        );
    }
}
