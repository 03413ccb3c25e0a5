//! Export parity through the real server: `models/turntable` served by `abp-server` answers the
//! recorded observations of `parity_requests.json` with the control points the PyTorch sampler gave
//! for the same seeds (the server's ChaCha8 noise, reproduced by `abp_train.noise`), to 1e-4 in
//! normalized action units. `parity_expected.json` is written at export time by
//! `python -m abp_train.sample --checkpoint CKPT --requests parity_requests.json` (see
//! `models/turntable/README.md`), so this checks the committed package against its PyTorch model.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_proto::v1;
use abp_tests::{ServerProcess, repo_root};

/// Largest allowed difference, normalized action units (DESIGN.md / issue 5: 1e-4).
const PARITY_TOLERANCE: f64 = 1e-4;

fn read_json(name: &str) -> serde_json::Value {
    let path = repo_root().join("models/turntable").join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    match v {
        serde_json::Value::Array(items) => items.iter().flat_map(floats).collect(),
        other => vec![other.as_f64().expect("a number")],
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_package_matches_the_pytorch_sampler() {
    let dir = repo_root().join("models/turntable");
    let policy = read_json("policy.json");
    let requests = read_json("parity_requests.json")["requests"]
        .as_array()
        .unwrap()
        .clone();
    let expected = read_json("parity_expected.json")["results"]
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

    let server = ServerProcess::start(&dir, &[]).await.unwrap();
    let mut client = server.client().await.unwrap();
    for (i, (req, want)) in requests.iter().zip(&expected).enumerate() {
        let seed = req["seed"].as_u64().unwrap();
        assert_eq!(want["seed"].as_u64(), Some(seed));
        let block: Vec<f32> = floats(&req["extras"]["block"])
            .iter()
            .map(|v| *v as f32)
            .collect();
        let request = v1::PredictRequest {
            request_id: i as u64,
            state: floats(&req["state"]).iter().map(|v| *v as f32).collect(),
            images: vec![],
            extras: vec![v1::NamedTensor {
                name: "block".into(),
                shape: vec![block.len() as u32],
                data: block,
            }],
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
                "request {i} ({}), value {k}: served {got}, PyTorch {want}, {diff:.2e} normalized",
                req["source"]
            );
        }
    }
}
