//! What a camera frame costs the robot PC between capture and the wire: centre crop, resize to the
//! paper's 224 x 224 and JPEG encode (the work of each capture thread, per frame), for what USB
//! cameras deliver: 640 x 480 RGB, YUYV and MJPEG, and MJPEG already at 224 x 224 (passed through).
//! Also the bytes one 224 x 224 image takes on the wire, so two cameras' bytes per observation.
//!
//! The scene is synthetic (smooth gradients, shapes and sensor noise), not a photograph: JPEG sizes
//! and decode times of real scenes differ with their texture.
//!
//! `cargo bench -p abp-client --bench camera_preprocess` prints a Markdown table of medians.
//! `ABP_BENCH_SECONDS` sets the measuring time per row (default 2).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark that cannot run should stop loudly

use std::time::{Duration, Instant};

use abp_client::camera::source::{PixelFormat, RawFrame};
use abp_client::camera::{EncodedFrame, OutputEncoding, Preprocessor};
use image::codecs::jpeg::JpegEncoder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The model's input side (the paper's DINOv2 input).
const SIDE: u32 = 224;
/// What a USB camera delivers.
const CAM_W: u32 = 640;
const CAM_H: u32 = 480;

/// A `w x h` RGB8 scene: gradients, a few flat boxes (objects on a table) and sensor noise.
fn scene(w: u32, h: u32, rng: &mut ChaCha8Rng) -> Vec<u8> {
    let boxes: Vec<(u32, u32, u32, u32, [u8; 3])> = (0..6)
        .map(|_| {
            let (x, y) = (
                rng.random_range(0..w * 3 / 4),
                rng.random_range(0..h * 3 / 4),
            );
            (
                x,
                y,
                w / 8,
                h / 8,
                [rng.random(), rng.random(), rng.random()],
            )
        })
        .collect();
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let inside = boxes
                .iter()
                .find(|(bx, by, bw, bh, _)| x >= *bx && x < bx + bw && y >= *by && y < by + bh);
            for c in 0..3u32 {
                let base = match inside {
                    Some(b) => f32::from(b.4[c as usize]),
                    None => (x * (c + 1) + y * (3 - c)) as f32 * 255.0 / (4.0 * w as f32),
                };
                let noisy = base + rng.random_range(-6.0..6.0);
                rgb.push(noisy.clamp(0.0, 255.0) as u8);
            }
        }
    }
    rgb
}

fn jpeg(rgb: &[u8], w: u32, h: u32, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, quality)
        .encode(rgb, w, h, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

/// BT.601 limited-range YUYV of `rgb` (two pixels share the chroma of their mean).
fn yuyv(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::with_capacity((w * h * 2) as usize);
    for pair in rgb.chunks_exact(6).take((w * h / 2) as usize) {
        let px = |k: usize| {
            let (r, g, b) = (
                f32::from(pair[3 * k]),
                f32::from(pair[3 * k + 1]),
                f32::from(pair[3 * k + 2]),
            );
            (
                16.0 + 0.257 * r + 0.504 * g + 0.098 * b,
                128.0 - 0.148 * r - 0.291 * g + 0.439 * b,
                128.0 + 0.439 * r - 0.368 * g - 0.071 * b,
            )
        };
        let (y0, u0, v0) = px(0);
        let (y1, u1, v1) = px(1);
        for v in [y0, (u0 + u1) / 2.0, y1, (v0 + v1) / 2.0] {
            out.push(v.round().clamp(0.0, 255.0) as u8);
        }
    }
    out
}

fn measure_seconds() -> Duration {
    let s = std::env::var("ABP_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .unwrap_or(2.0);
    Duration::from_secs_f64(s.max(0.1))
}

/// Median time of `pre.apply(raw)` over `budget`, and the output's size.
fn time_apply(pre: &mut Preprocessor, raw: &RawFrame, budget: Duration) -> (Duration, usize) {
    let mut out = EncodedFrame::empty();
    pre.apply(raw, &mut out).unwrap(); // warm the buffers
    let mut samples = Vec::new();
    let start = Instant::now();
    while start.elapsed() < budget || samples.len() < 10 {
        let t = Instant::now();
        pre.apply(raw, &mut out).unwrap();
        samples.push(t.elapsed());
    }
    samples.sort();
    (samples[samples.len() / 2], out.data.len())
}

fn main() {
    let budget = measure_seconds();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let big = scene(CAM_W, CAM_H, &mut rng);
    let small = scene(SIDE, SIDE, &mut rng);
    let frame = |w, h, format, data| RawFrame {
        width: w,
        height: h,
        format,
        data,
    };
    let cases = [
        (
            "640x480 RGB8 -> 224x224 JPEG q90",
            frame(CAM_W, CAM_H, PixelFormat::Rgb8, big.clone()),
            OutputEncoding::Jpeg { quality: 90 },
        ),
        (
            "640x480 RGB8 -> 224x224 JPEG q85",
            frame(CAM_W, CAM_H, PixelFormat::Rgb8, big.clone()),
            OutputEncoding::Jpeg { quality: 85 },
        ),
        (
            "640x480 YUYV -> 224x224 JPEG q90",
            frame(CAM_W, CAM_H, PixelFormat::Yuyv, yuyv(&big, CAM_W, CAM_H)),
            OutputEncoding::Jpeg { quality: 90 },
        ),
        (
            "640x480 MJPEG -> 224x224 JPEG q90 (decode, resize, encode)",
            frame(
                CAM_W,
                CAM_H,
                PixelFormat::Jpeg,
                jpeg(&big, CAM_W, CAM_H, 90),
            ),
            OutputEncoding::Jpeg { quality: 90 },
        ),
        (
            "224x224 MJPEG passed through",
            frame(SIDE, SIDE, PixelFormat::Jpeg, jpeg(&small, SIDE, SIDE, 90)),
            OutputEncoding::Jpeg { quality: 90 },
        ),
        (
            "640x480 RGB8 -> 224x224 RGB8 (loopback)",
            frame(CAM_W, CAM_H, PixelFormat::Rgb8, big),
            OutputEncoding::Rgb8,
        ),
    ];
    println!(
        "| capture -> wire, per frame | median | bytes per image | bytes per observation, two cameras |"
    );
    println!("|---|---|---|---|");
    for (name, raw, encoding) in &cases {
        let mut pre = Preprocessor::new(SIDE, SIDE, *encoding).unwrap();
        let (median, bytes) = time_apply(&mut pre, raw, budget);
        println!(
            "| {name} | {:.2} ms | {bytes} | {} |",
            median.as_secs_f64() * 1e3,
            2 * bytes
        );
    }
}
