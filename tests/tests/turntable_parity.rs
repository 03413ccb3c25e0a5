//! Export parity through the real server: each committed turntable package (`models/turntable`, the
//! privileged-state policy; `models/turntable-vision`, the two-camera policy; and the packages of
//! `make paper`: the BiAP ablation `turntable-p0`, the raw-action baseline `turntable-raw`, and the
//! push and stack policies with their raw-action baselines; `models/mujoco-lift-vision`, the MuJoCo
//! world's pixel policy, and its raw-action baseline `mujoco-lift-vision-raw`) served by
//! `abp-server` answers the recorded observations of its `parity_requests.json` with the control
//! points the PyTorch sampler gave for the same seeds (the server's ChaCha8 noise, reproduced by
//! `abp_train.noise`), to 1e-4 in normalized action units. `parity_expected.json` is written at export
//! time by `python -m abp_train.sample --checkpoint CKPT --requests parity_requests.json` (see each
//! package's README), so this checks the committed package against its PyTorch model. The vision
//! requests carry their frames as PNGs (`image_files`), sent here as raw RGB8: the server's pixel
//! scaling (value / 255) is part of what is checked.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::path::Path;

use abp_proto::v1;
use abp_tests::{ServerProcess, repo_root};

/// Largest allowed difference, normalized action units (DESIGN.md / issue 5: 1e-4).
const PARITY_TOLERANCE: f64 = 1e-4;

fn read_json(dir: &Path, name: &str) -> serde_json::Value {
    let path = dir.join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    match v {
        serde_json::Value::Array(items) => items.iter().flat_map(floats).collect(),
        other => vec![other.as_f64().expect("a number")],
    }
}

/// The request's frames (`image_files`, in the policy's camera order) as raw RGB8 camera images.
fn images(dir: &Path, policy: &serde_json::Value, req: &serde_json::Value) -> Vec<v1::CameraImage> {
    let cameras = policy["observation"]["cameras"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let files = req["image_files"].as_array().cloned().unwrap_or_default();
    assert_eq!(
        files.len(),
        cameras.len(),
        "{}: one frame per camera",
        req["source"]
    );
    cameras
        .iter()
        .zip(&files)
        .map(|(camera, file)| {
            let path = dir.join(file.as_str().unwrap());
            let rgb = image::open(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
                .to_rgb8();
            assert_eq!(
                (u64::from(rgb.width()), u64::from(rgb.height())),
                (
                    camera["width"].as_u64().unwrap(),
                    camera["height"].as_u64().unwrap()
                ),
                "{}",
                path.display()
            );
            v1::CameraImage {
                name: camera["name"].as_str().unwrap().to_owned(),
                width: rgb.width(),
                height: rgb.height(),
                encoding: v1::ImageEncoding::Rgb8 as i32,
                data: rgb.into_raw(),
            }
        })
        .collect()
}

/// Every parity request of the package in `models/<name>` through a fresh server running `layout`
/// (`abp-server --layout`), checked to 1e-4.
async fn served_package_matches_its_pytorch_sampler(name: &str, layout: &str) {
    let dir = repo_root().join("models").join(name);
    let policy = read_json(&dir, "policy.json");
    let requests = read_json(&dir, "parity_requests.json")["requests"]
        .as_array()
        .unwrap()
        .clone();
    let expected = read_json(&dir, "parity_expected.json")["results"]
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(requests.len(), expected.len());
    assert!(
        requests.len() >= 4,
        "the fixture covers several observations"
    );
    let lo = floats(&policy["normalization"]["action_min"]);
    let hi = floats(&policy["normalization"]["action_max"]);
    let dim = lo.len();
    let extras: Vec<(String, Vec<u32>)> = policy["observation"]["extras"]
        .as_array()
        .cloned()
        .unwrap_or_default()
        .iter()
        .map(|e| {
            let shape = e["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s.as_u64().unwrap() as u32);
            (e["name"].as_str().unwrap().to_owned(), shape.collect())
        })
        .collect();

    let server = ServerProcess::start(&dir, &["--layout", layout])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    for (i, (req, want)) in requests.iter().zip(&expected).enumerate() {
        let seed = req["seed"].as_u64().unwrap();
        assert_eq!(want["seed"].as_u64(), Some(seed));
        let request = v1::PredictRequest {
            request_id: i as u64,
            state: floats(&req["state"]).iter().map(|v| *v as f32).collect(),
            images: images(&dir, &policy, req),
            extras: extras
                .iter()
                .map(|(name, shape)| v1::NamedTensor {
                    name: name.clone(),
                    shape: shape.clone(),
                    data: floats(&req["extras"][name])
                        .iter()
                        .map(|v| *v as f32)
                        .collect(),
                })
                .collect(),
            seed: Some(seed),
            steps: req["steps"].as_u64().map(|s| s as u32),
        };
        let resp = client.predict(request).await.unwrap().into_inner();
        let Some(v1::predict_response::Result::ControlPoints(cp)) = resp.result else {
            panic!("request {i}: no control points: {:?}", resp.result);
        };
        let want = floats(&want["control_points"]);
        assert_eq!(cp.action_dim as usize, dim);
        assert_eq!(cp.data.len(), want.len(), "request {i}: N x D");
        for (k, (got, want)) in cp.data.iter().zip(&want).enumerate() {
            let d = k % dim;
            let diff = (f64::from(*got) - want).abs() / (hi[d] - lo[d]);
            assert!(
                diff <= PARITY_TOLERANCE,
                "{layout}: request {i} ({}), value {k}: served {got}, PyTorch {want}, {diff:.2e} normalized",
                req["source"]
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_state_package_matches_the_pytorch_sampler() {
    served_package_matches_its_pytorch_sampler("turntable", "auto").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_vision_package_matches_the_pytorch_sampler() {
    // The demo policy carries every layout (abp_train.layout): each must give PyTorch's points.
    for layout in ["per-step", "hoisted", "unrolled"] {
        served_package_matches_its_pytorch_sampler("turntable-vision", layout).await;
    }
}

/// The MuJoCo world's pixel policy (`models/mujoco-lift-vision`, `make demo WORLD=mujoco`): its frames
/// are the rasterizer's pictures of the physics, its requests taken from the MuJoCo recording.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_mujoco_package_matches_its_pytorch_sampler() {
    served_package_matches_its_pytorch_sampler("mujoco-lift-vision", "auto").await;
}

/// The packages of `make paper` besides `models/turntable`: P = 0, a degree-1 raw-action chunk of 40
/// points (also the MuJoCo world's pixel baseline), and the push and stack tasks' extra goal tensors all
/// go through the same server path.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_paper_packages_match_their_pytorch_samplers() {
    for name in [
        "turntable-p0",
        "turntable-raw",
        "push",
        "push-raw",
        "stack",
        "stack-raw",
        "mujoco-lift-vision-raw",
    ] {
        served_package_matches_its_pytorch_sampler(name, "auto").await;
    }
}
