//! The image path of the real server, checked exactly with the camera oracle (`models/oracle-vision`,
//! DESIGN.md "The camera oracle"): a goal drawn as grey stripes in the `goal` camera's 112 x 16 image,
//! sent as JPEG (quality 90) or RGB8, is served as the closed form c_i = s + (goal - s) * i / 7 with
//! goal_d = -2 + 4 v_d / 255, to float rounding; a JPEG whose stripe edges are other levels is served
//! within the issue's 0.02 (the encoder reads only the stripe centres); bad images stay
//! INVALID_ARGUMENT and do not disturb the next request.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_proto::v1;
use abp_tests::oracle_vision::{CAMERA, HEIGHT, STRIPE, WIDTH, goal_image, package_dir};
use abp_tests::{ORACLE_DIM, ORACLE_HISTORY, ORACLE_POINTS, ServerProcess, oracle_control_points};
use image::ImageEncoder;
use image::codecs::jpeg::JpegEncoder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tonic::Code;

/// JPEG quality the issue asks for (what a client would send over a real network).
const JPEG_QUALITY: u8 = 90;
/// Random requests per encoding.
const REQUESTS: u64 = 100;
/// Largest |served - closed form| for an RGB8 goal, which reaches the model unchanged (bytes / 255):
/// float32 rounding only. Measured 4.8e-7 over these requests; 1e-6 leaves a factor of two.
const RGB8_TOLERANCE: f32 = 1e-6;
/// The same for a clean JPEG goal. The issue allows 0.02 (about one grey level, 4 / 255 = 0.0157),
/// but the stripes are 16 pixels wide on a 16 x 16 grid, so every 8 x 8 block (and every 4:2:0 chroma
/// block) is flat: only its DC coefficient is non-zero, its quantization step at quality 90 moves the
/// level by under half a level, and the decoder rounds back to the exact byte. Measured 5.4e-7, as
/// for RGB8, so the test holds JPEG to float rounding too: a decoder that blurred, resized or mixed
/// up the layout would fail it.
const JPEG_TOLERANCE: f32 = RGB8_TOLERANCE;
/// The issue's bound for a JPEG whose blocks are not flat: here each stripe's outer 4 columns on
/// either side are bands of random level ([`roughen`]), so the quantization of each block's AC
/// coefficients reaches the centre columns the encoder reads.
/// Measured 0.0078 (half a grey level) over these requests.
const ROUGH_JPEG_TOLERANCE: f32 = 0.02;

fn jpeg(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

/// The goal a stripe level stands for: -2 + 4 v / 255.
fn goal_of(levels: &[u8]) -> Vec<f32> {
    levels
        .iter()
        .map(|&v| (-2.0 + 4.0 * f64::from(v) / 255.0) as f32)
        .collect()
}

/// How the goal image is sent.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Sent {
    /// RGB8 bytes as drawn.
    Rgb8,
    /// A JPEG of the image as drawn.
    Jpeg,
    /// A JPEG of the image with each stripe's outer 4 columns on either side at random levels.
    RoughJpeg,
}

/// Redraws columns [16d, 16d + 4) and [16d + 12, 16d + 16) of every stripe, each band at its own
/// random grey level: a sharp edge inside every 8 x 8 block, 4 columns from the centre the encoder
/// reads (as where a real stripe's border is blurred or misplaced).
fn roughen(rgb: &mut [u8], rng: &mut impl Rng) {
    let bands: Vec<[u8; 2]> = (0..ORACLE_DIM).map(|_| rng.random()).collect();
    for row in rgb.chunks_exact_mut(3 * WIDTH as usize) {
        for (col, px) in row.chunks_exact_mut(3).enumerate() {
            let [left, right] = bands[col / STRIPE];
            match col % STRIPE {
                0..4 => px.fill(left),
                12.. => px.fill(right),
                _ => {}
            }
        }
    }
}

/// A random request (state uniform in [-2, 2], random grey levels and seed) with the goal image
/// sent as `sent`, and the closed-form control points it must get.
fn request(rng: &mut impl Rng, request_id: u64, sent: Sent) -> (v1::PredictRequest, Vec<f32>) {
    let state: Vec<f32> = (0..ORACLE_HISTORY * ORACLE_DIM)
        .map(|_| rng.random_range(-2.0..=2.0))
        .collect();
    let levels: Vec<u8> = (0..ORACLE_DIM).map(|_| rng.random()).collect();
    let want = oracle_control_points(
        &state[(ORACLE_HISTORY - 1) * ORACLE_DIM..],
        &goal_of(&levels),
        ORACLE_POINTS,
    );
    let mut rgb = goal_image(&levels);
    let (encoding, data) = match sent {
        Sent::Rgb8 => (v1::ImageEncoding::Rgb8, rgb),
        Sent::Jpeg => (v1::ImageEncoding::Jpeg, jpeg(&rgb, WIDTH, HEIGHT)),
        Sent::RoughJpeg => {
            roughen(&mut rgb, rng);
            (v1::ImageEncoding::Jpeg, jpeg(&rgb, WIDTH, HEIGHT))
        }
    };
    let req = v1::PredictRequest {
        request_id,
        state,
        images: vec![v1::CameraImage {
            name: CAMERA.into(),
            width: WIDTH,
            height: HEIGHT,
            encoding: encoding as i32,
            data,
        }],
        extras: vec![],
        seed: Some(rng.random()),
        steps: None,
    };
    (req, want)
}

/// The largest |served - want| of one answer.
fn error_of(resp: &v1::PredictResponse, request_id: u64, want: &[f32]) -> f32 {
    assert_eq!(resp.request_id, request_id);
    let Some(v1::predict_response::Result::ControlPoints(cp)) = &resp.result else {
        panic!("request {request_id}: expected control points, got {resp:?}");
    };
    assert_eq!(
        (cp.num_points as usize, cp.action_dim as usize),
        (ORACLE_POINTS, ORACLE_DIM)
    );
    assert_eq!(cp.data.len(), want.len());
    cp.data
        .iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0, f32::max)
}

/// Sends `REQUESTS` random goal images as `sent` and returns the worst error.
async fn worst_error(sent: Sent, seed: u64) -> f32 {
    let server = ServerProcess::start(&package_dir(), &[]).await.unwrap();
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut worst = 0.0f32;
    for id in 0..REQUESTS {
        let (req, want) = request(&mut rng, id, sent);
        let resp = client.predict(req).await.unwrap().into_inner();
        worst = worst.max(error_of(&resp, id, &want));
    }
    eprintln!("{sent:?}: worst error {worst:.2e} over {REQUESTS} requests");
    worst
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_jpeg_goal_is_served_as_the_closed_form() {
    let worst = worst_error(Sent::Jpeg, 21).await;
    assert!(worst <= JPEG_TOLERANCE, "worst error {worst}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_jpeg_goal_with_other_levels_at_the_stripe_edges_is_served_within_the_issue_bound() {
    let worst = worst_error(Sent::RoughJpeg, 24).await;
    assert!(worst <= ROUGH_JPEG_TOLERANCE, "worst error {worst}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_rgb8_goal_is_served_as_the_closed_form_to_float_rounding() {
    let worst = worst_error(Sent::Rgb8, 22).await;
    assert!(worst <= RGB8_TOLERANCE, "worst error {worst}");
}

/// Turns a good image into a bad one.
type Spoil = Box<dyn Fn(&mut v1::CameraImage)>;
/// A bad image made from a good one, and the start of the message it must be refused with.
type BadImage = (&'static str, Spoil, &'static str);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_images_are_invalid_argument_and_the_server_keeps_serving() {
    let server = ServerProcess::start(&package_dir(), &[]).await.unwrap();
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let cases: Vec<BadImage> = vec![
        (
            "RGB8 of the wrong size",
            Box::new(|img| {
                img.width = WIDTH - 1;
                img.data
                    .truncate(3 * (WIDTH as usize - 1) * HEIGHT as usize);
            }),
            "images[goal].width/height: is 111x16, expected 112x16",
        ),
        (
            "JPEG of the wrong size, declared as the right one",
            Box::new(|img| img.data = jpeg(&goal_image(&[9; 7]).repeat(2), WIDTH, 2 * HEIGHT)),
            "images[goal].data: is not a 112x16 JPEG",
        ),
        (
            "unknown camera",
            Box::new(|img| img.name = "wrist".into()),
            "images[0].name: unknown camera `wrist`, the model takes [\"goal\"]",
        ),
        (
            "corrupt JPEG",
            Box::new(|img| {
                let half = img.data.len() / 2;
                img.data[half..].fill(0xAA);
            }),
            "images[goal].data: is not a 112x16 JPEG",
        ),
        (
            "bytes that are no JPEG at all",
            Box::new(|img| img.data = b"not a jpeg".to_vec()),
            "images[goal].data: is not a 112x16 JPEG",
        ),
    ];
    for (id, (what, spoil, message)) in (0u64..).zip(&cases) {
        let (mut req, _) = request(&mut rng, id, Sent::Jpeg);
        spoil(&mut req.images[0]);
        let status = client.predict(req).await.expect_err(what);
        assert_eq!(status.code(), Code::InvalidArgument, "{what}: {status:?}");
        assert!(
            status.message().starts_with(message),
            "{what}: `{}` does not start with `{message}`",
            status.message()
        );
        // The refusal hurt no one: the next good image is served.
        let (req, want) = request(&mut rng, 1000 + id, Sent::Jpeg);
        let resp = client.predict(req).await.unwrap().into_inner();
        assert!(
            error_of(&resp, 1000 + id, &want) <= JPEG_TOLERANCE,
            "{what}"
        );
    }
}
