//! A minimal custom simulator: a point vehicle in a straight corridor, three cameras looking
//! at a floor with a dark road band between two bright lines. Everything a simulator author
//! writes is here: the [`Simulator`] trait (state, step, expert, render) and a `main` that
//! hands it to the SDK's adapter loop, which speaks the protocol (info, control, lockstep
//! actions, interventions, live parameters). It depends on `equibridge-sim-sdk` and
//! `equibridge-bridge` only: no renderer, no libtorch.
//!
//! ```text
//! cargo run --release -p equibridge-example-sim -- --id corridor-0
//! ```

use bridge::wire::{ActionSpec, CameraInfo, Family, ImageEncoding, ImageSpec, Pose, VehicleState};
use bridge::{NodeId, ZenohArgs};
use clap::Parser;
use sim::{Adapter, AdapterConfig, EpisodeConfig, LabelSource, RigConfig, SimError, Simulator};

/// Half the road's width, m: beyond it the vehicle is off course.
const HALF_ROAD: f32 = 1.5;
const DT: f32 = 0.05;
const LENGTH: f32 = 60.0;
/// Steering → lateral velocity (m/s per unit of steering at 1 m/s).
const STEER_GAIN: f32 = 0.5;
/// The expert steers back to the middle: steer = -K · lateral.
const K_EXPERT: f32 = 0.8;

struct Corridor {
    rig: RigConfig,
    speed: f32,
    /// Along the corridor and across it (+ = right), m.
    x: f32,
    y: f32,
}

impl Corridor {
    fn offsets(&self) -> [(&'static str, f32); 3] {
        let o = self.rig.camera_offset;
        [("left", -o), ("center", 0.0), ("right", o)]
    }
}

impl Simulator for Corridor {
    fn family(&self) -> Family {
        Family::Ground
    }
    fn name(&self) -> &'static str {
        "example-corridor"
    }
    fn themes(&self) -> Vec<String> {
        vec!["corridor".into()]
    }
    fn cameras(&self) -> Vec<CameraInfo> {
        self.offsets()
            .iter()
            .map(|&(name, dy)| CameraInfo {
                name: name.into(),
                pose: Pose {
                    position: [0.0, dy, 1.2],
                    yaw: 0.0,
                    pitch: -0.2,
                    roll: 0.0,
                },
                hfov_deg: 90.0,
                // The expert's response to standing where this camera is: a camera at -o
                // (left) sees what the vehicle would see at y = -o, where the expert steers
                // +K·o (right). Derived from the expert, as the protocol asks.
                label_correction: vec![match self.rig.labels {
                    LabelSource::Expert => -K_EXPERT * dy,
                    LabelSource::Paper if dy == 0.0 => 0.0,
                    LabelSource::Paper => -0.05 * dy.signum(),
                }],
            })
            .collect()
    }
    fn image_spec(&self) -> ImageSpec {
        ImageSpec {
            width: self.rig.width,
            height: self.rig.height,
            encoding: ImageEncoding::Rgb8,
        }
    }
    fn actions(&self) -> Vec<ActionSpec> {
        vec![ActionSpec {
            name: "steering".into(),
            unit: "1".into(),
            min: -1.0,
            max: 1.0,
        }]
    }
    fn dt(&self) -> f32 {
        DT
    }
    fn configure_rig(&mut self, rig: &RigConfig) -> Result<(), SimError> {
        rig.validate()?;
        self.rig = rig.clone();
        Ok(())
    }
    fn reset(&mut self, cfg: &EpisodeConfig) -> Result<(), SimError> {
        self.speed = cfg.speed;
        self.x = 0.0;
        // The seed decides where the vehicle starts across the road.
        self.y = ((cfg.seed % 7) as f32 - 3.0) * 0.15;
        Ok(())
    }
    fn step(&mut self, action: &[f32]) -> Result<(), SimError> {
        let steer = action.first().copied().unwrap_or(0.0);
        self.x += self.speed * DT;
        self.y += STEER_GAIN * self.speed * steer * DT;
        Ok(())
    }
    fn render(&self, out: &mut [Vec<u8>]) {
        let (w, h) = (self.rig.width as usize, self.rig.height as usize);
        for (img, (_, dy)) in out.iter_mut().zip(self.offsets()) {
            img.resize(w * h * 3, 0);
            let cam_y = self.y + dy;
            for r in 0..h {
                // Rows below the horizon see the floor at distance 1.2 / tan(angle down).
                let down = 0.2 + (r as f32 / h as f32 - 0.5) * 0.9;
                for c in 0..w {
                    let px = &mut img[(r * w + c) * 3..][..3];
                    if down <= 0.01 {
                        px.copy_from_slice(&[150, 190, 230]);
                        continue;
                    }
                    let dist = 1.2 / down.tan();
                    let across = cam_y + dist * (c as f32 / w as f32 - 0.5) * 2.0;
                    let colour = match across.abs() {
                        a if a < HALF_ROAD - 0.15 => [70, 70, 75],
                        a if a < HALF_ROAD => [235, 235, 220],
                        _ => [80, 140, 60],
                    };
                    px.copy_from_slice(&colour);
                }
            }
        }
    }
    fn expert_action(&mut self) -> Vec<f32> {
        vec![(-K_EXPERT * self.y).clamp(-1.0, 1.0)]
    }
    fn state(&self) -> VehicleState {
        VehicleState {
            position: [self.x, self.y, 0.0],
            yaw: 0.0,
            speed: self.speed,
            cross_track_error: self.y,
            vertical_error: 0.0,
            progress: (self.x / LENGTH).clamp(0.0, 1.0),
            intervening: false,
            interventions: 0,
        }
    }
    fn off_course(&self) -> bool {
        self.y.abs() > HALF_ROAD
    }
    fn finished(&self) -> bool {
        self.x >= LENGTH
    }
}

#[derive(Parser)]
struct Args {
    /// Node id on the bridge.
    #[arg(long, default_value = "corridor-0")]
    id: String,
    #[arg(long, default_value_t = 200)]
    width: u32,
    #[arg(long, default_value_t = 66)]
    height: u32,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let rig = RigConfig {
        camera_offset: 0.25,
        width: args.width,
        height: args.height,
        labels: LabelSource::Expert,
    };
    let sim = Corridor {
        rig: rig.clone(),
        speed: 5.0,
        x: 0.0,
        y: 0.0,
    };
    let session = args.zenoh.open().await?;
    let cfg = AdapterConfig::new(NodeId::new(args.id)?, 5.0, rig);
    let adapter = Adapter::new(session, args.zenoh.key_space()?, Box::new(sim), cfg)?;
    adapter
        .run(async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await?;
    Ok(())
}
