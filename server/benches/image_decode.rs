//! What camera images cost the server: JPEG decodes per second on one core for a 224x224 frame at
//! quality 85, and the validation time a request with two such cameras adds over one without images
//! (decode, layout to channels-first floats in [0, 1]). This is the work the bounded decode pool
//! (`decode_threads`) spreads over blocking threads.
//!
//! `cargo bench -p abp-server --bench image_decode` prints a Markdown table of medians.
//! `ABP_BENCH_SECONDS` sets the measuring time per row (default 2).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark that cannot run should stop loudly

use std::path::Path;
use std::time::{Duration, Instant};

use abp_proto::domain::{CameraImage, CameraSpec, ImageEncoding, Observation, PolicySpec};
use abp_server::package::ModelPackage;
use abp_server::validate::validate;
use image::codecs::jpeg::JpegEncoder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Camera frame size of the paper's policy input.
const SIDE: u32 = 224;
/// JPEG quality of the measured frames.
const QUALITY: u8 = 85;

/// A 224x224 JPEG of a smooth scene with sensor noise (a flat image would decode unrealistically fast).
fn frame(rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut rgb = Vec::with_capacity((SIDE * SIDE * 3) as usize);
    for y in 0..SIDE {
        for x in 0..SIDE {
            for c in 0..3u32 {
                let base = (x * (c + 1) + y * (3 - c)) as f32 * 255.0 / (4.0 * SIDE as f32);
                let noisy = base + rng.random_range(-12.0..12.0);
                rgb.push(noisy.clamp(0.0, 255.0) as u8);
            }
        }
    }
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, QUALITY)
        .encode(&rgb, SIDE, SIDE, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

fn with_cameras(spec: &PolicySpec, names: &[&str]) -> PolicySpec {
    let mut spec = spec.clone();
    spec.observation.cameras = names
        .iter()
        .map(|n| CameraSpec {
            name: (*n).to_owned(),
            width: SIDE,
            height: SIDE,
        })
        .collect();
    spec
}

fn observation(spec: &PolicySpec, images: Vec<CameraImage>) -> Observation {
    let o = &spec.observation;
    Observation {
        request_id: 1,
        state: vec![0.1; o.state_history * o.state_dim],
        images,
        extras: vec![],
        steps: None,
        seed: None,
    }
}

/// Median time of `run` over `seconds` of repetitions.
fn median(seconds: f64, mut run: impl FnMut()) -> Duration {
    for _ in 0..5 {
        run();
    }
    let mut times = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds || times.len() < 20 {
        let t = Instant::now();
        run();
        times.push(t.elapsed());
    }
    times.sort();
    times[times.len() / 2]
}

fn main() {
    let seconds: f64 = std::env::var("ABP_BENCH_SECONDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2.0);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/oracle-vision");
    let base = ModelPackage::load(&dir, None).unwrap().spec;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let jpegs = [frame(&mut rng), frame(&mut rng)];
    let image = |name: &str, data: &[u8]| CameraImage {
        name: name.to_owned(),
        width: SIDE,
        height: SIDE,
        encoding: ImageEncoding::Jpeg,
        data: data.to_vec(),
    };
    let none = with_cameras(&base, &[]);
    let one = with_cameras(&base, &["front"]);
    let two = with_cameras(&base, &["front", "wrist"]);
    let obs_none = observation(&none, vec![]);
    let obs_one = observation(&one, vec![image("front", &jpegs[0])]);
    let obs_two = observation(
        &two,
        vec![image("front", &jpegs[0]), image("wrist", &jpegs[1])],
    );
    let t_none = median(seconds, || {
        validate(obs_none.clone(), &none).unwrap();
    });
    let t_one = median(seconds, || {
        validate(obs_one.clone(), &one).unwrap();
    });
    let t_two = median(seconds, || {
        validate(obs_two.clone(), &two).unwrap();
    });
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    println!(
        "224x224 JPEG q{QUALITY}: {} and {} bytes; medians over {seconds} s each, one thread",
        jpegs[0].len(),
        jpegs[1].len()
    );
    println!("| request | validate median | decodes per second per core |");
    println!("|---|---|---|");
    println!("| no image | {:.1} µs | — |", us(t_none));
    println!(
        "| one camera | {:.1} µs | {:.0} |",
        us(t_one),
        1.0 / (t_one - t_none.min(t_one)).as_secs_f64()
    );
    println!(
        "| two cameras | {:.1} µs (+{:.1} µs over no image) | {:.0} |",
        us(t_two),
        us(t_two.saturating_sub(t_none)),
        2.0 / (t_two - t_none.min(t_two)).as_secs_f64()
    );
}
