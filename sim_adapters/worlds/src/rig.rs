//! Default rigs of the built-in families and the factory that builds a built-in simulator.

use crate::flying::FlyingSim;
use crate::ground::GroundSim;
use bridge::wire::Family;
use sim::{LabelSource, RigConfig, Simulator};

/// Default rig of a family: 66×200 images (PilotNet's input); side cameras 0.25 m (ground) or
/// 0.5 m (flying, matching its ±0.5 m vertical offsets) from the centre.
pub fn default_rig(family: Family) -> RigConfig {
    RigConfig {
        camera_offset: match family {
            Family::Ground => 0.25,
            Family::Flying => 0.5,
        },
        width: 200,
        height: 66,
        labels: LabelSource::Expert,
    }
}

/// Default forward speed of a family, m/s.
pub fn default_speed(family: Family) -> f32 {
    match family {
        Family::Ground => crate::ground::DEFAULT_SPEED,
        Family::Flying => crate::flying::DEFAULT_SPEED,
    }
}

/// A built-in simulator of `family` with `rig` (an invalid rig falls back to the default one).
pub fn builtin(family: Family, rig: RigConfig) -> Box<dyn Simulator> {
    match family {
        Family::Ground => Box::new(GroundSim::new(rig)),
        Family::Flying => Box::new(FlyingSim::new(rig)),
    }
}
