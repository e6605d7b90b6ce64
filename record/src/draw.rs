//! A picture of a recorded episode, drawn from the recording alone: a few steps of every
//! camera, side by side, and the driven trajectory against the reference path.

use crate::reader::RecordedEpisode;
use crate::RecordError;
use bridge::wire::ImageEncoding;
use image::{Rgb, RgbImage};
use std::path::Path;

const ROWS: usize = 4;
const SCALE: u32 = 2;
const PLOT: u32 = 320;
const BG: Rgb<u8> = Rgb([250, 250, 250]);

/// Draws `ep` (of a simulator whose images are `width × height` in `encoding`) into `out`.
pub fn draw_episode(
    ep: &RecordedEpisode,
    width: u32,
    height: u32,
    encoding: ImageEncoding,
    out: &Path,
) -> Result<(), RecordError> {
    let bad = |what: String| RecordError::Shape(format!("{}: {what}", out.display()));
    if ep.steps.is_empty() {
        return Err(bad("the episode has no step".into()));
    }
    let cams = ep.steps[0].images.len() as u32;
    let (cw, ch) = (width * SCALE, height * SCALE);
    let grid_w = cams * cw + (cams + 1) * 4;
    let grid_h = ROWS as u32 * ch + (ROWS as u32 + 1) * 4;
    let mut img = RgbImage::from_pixel(grid_w + PLOT + 8, grid_h.max(PLOT + 8), BG);
    let n = ep.steps.len();
    for r in 0..ROWS {
        let k = (r * (n - 1)) / (ROWS - 1).max(1);
        for (c, bytes) in ep.steps[k].images.iter().enumerate() {
            let frame = match decode(bytes, width, height, encoding) {
                Some(f) => f,
                None => continue, // a camera this step did not carry: left blank
            };
            let (x0, y0) = (4 + c as u32 * (cw + 4), 4 + r as u32 * (ch + 4));
            for y in 0..ch {
                for x in 0..cw {
                    img.put_pixel(x0 + x, y0 + y, *frame.get_pixel(x / SCALE, y / SCALE));
                }
            }
        }
    }
    plot_trajectory(&mut img, ep, grid_w + 4, 4);
    img.save(out).map_err(|e| bad(e.to_string()))
}

fn decode(bytes: &[u8], width: u32, height: u32, encoding: ImageEncoding) -> Option<RgbImage> {
    if bytes.is_empty() {
        return None;
    }
    match encoding {
        ImageEncoding::Rgb8 => RgbImage::from_raw(width, height, bytes.to_vec()),
        ImageEncoding::Png | ImageEncoding::Jpeg => {
            image::load_from_memory(bytes).ok().map(|i| i.to_rgb8())
        }
    }
}

/// The vehicle's positions (blue) and the reference points beside them (grey, from the signed
/// cross-track error as the learner computes them), fitted into a `PLOT` square at `(x0, y0)`.
fn plot_trajectory(img: &mut RgbImage, ep: &RecordedEpisode, x0: u32, y0: u32) {
    let pts: Vec<([f32; 2], [f32; 2])> = ep
        .steps
        .iter()
        .map(|s| {
            let st = &s.step.state;
            let p = [st.position[0], st.position[1]];
            (p, st.reference_point())
        })
        .collect();
    let all = pts.iter().flat_map(|(p, r)| [*p, *r]);
    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
    for q in all {
        for d in 0..2 {
            lo[d] = lo[d].min(q[d]);
            hi[d] = hi[d].max(q[d]);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-3);
    let px = |q: [f32; 2]| -> (i64, i64) {
        let s = (PLOT - 20) as f32 / span;
        (
            x0 as i64 + 10 + ((q[0] - lo[0]) * s) as i64,
            y0 as i64 + PLOT as i64 - 10 - ((q[1] - lo[1]) * s) as i64,
        )
    };
    for w in pts.windows(2) {
        line(img, px(w[0].1), px(w[1].1), Rgb([150, 150, 150]));
    }
    for w in pts.windows(2) {
        line(img, px(w[0].0), px(w[1].0), Rgb([30, 90, 200]));
    }
}

/// Bresenham, clipped to the image.
fn line(img: &mut RgbImage, a: (i64, i64), b: (i64, i64), c: Rgb<u8>) {
    let (mut x, mut y) = a;
    let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
    let (sx, sy) = (
        if a.0 < b.0 { 1 } else { -1 },
        if a.1 < b.1 { 1 } else { -1 },
    );
    let mut err = dx + dy;
    loop {
        if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, c);
        }
        if (x, y) == b {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}
