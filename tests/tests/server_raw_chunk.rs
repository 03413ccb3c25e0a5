//! A raw-chunk package (docs/model-package.md, "Raw-chunk packages") through the real `abp-server`:
//! `models/raw-chunk-oracle`'s chunks are fitted onto its spline and served as control points equal to
//! scipy's `make_lsq_spline` fit of the same chunk (server/tests/fixtures/raw_chunk/golden.json), on
//! `Predict` and `StreamPredict`; the fit residual is on `/metrics`; a hostile chunk graph stops the
//! server at start-up with one line.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::path::PathBuf;

use abp_proto::v1;
use abp_tests::{ServerProcess, metric_value, repo_root, run_to_exit};

const N: usize = 8;
const D: usize = 2;

fn package_dir() -> PathBuf {
    repo_root().join("models/raw-chunk-oracle")
}

fn fixtures() -> PathBuf {
    repo_root().join("server/tests/fixtures/raw_chunk")
}

/// (request, scipy's control points, scipy's residual RMS and largest) of each golden case.
fn golden(id0: u64) -> Vec<(v1::PredictRequest, Vec<f64>, f64, f64)> {
    let text = std::fs::read_to_string(fixtures().join("golden.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let nums = |c: &serde_json::Value, k: &str| -> Vec<f64> {
        c[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let tensor = |name: &str, shape: Vec<u32>, data: Vec<f64>| v1::NamedTensor {
        name: name.to_owned(),
        shape,
        data: data.into_iter().map(|x| x as f32).collect(),
    };
    v["cases"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let req = v1::PredictRequest {
                request_id: id0 + i as u64,
                state: nums(c, "state").into_iter().map(|x| x as f32).collect(),
                images: vec![],
                extras: vec![
                    tensor("coef", vec![4, 2], nums(c, "coef")),
                    tensor("wave", vec![2], nums(c, "wave")),
                    tensor("noise_gain", vec![1], vec![0.0]),
                ],
                seed: Some(i as u64),
                steps: None,
            };
            (
                req,
                nums(c, "control_points"),
                c["residual_rms"].as_f64().unwrap(),
                c["residual_max"].as_f64().unwrap(),
            )
        })
        .collect()
}

fn assert_scipy(resp: &v1::PredictResponse, want: &[f64]) {
    let Some(v1::predict_response::Result::ControlPoints(cp)) = &resp.result else {
        panic!(
            "request {}: no control points: {:?}",
            resp.request_id, resp.result
        );
    };
    assert_eq!((cp.num_points as usize, cp.action_dim as usize), (N, D));
    for (i, (got, want)) in cp.data.iter().zip(want).enumerate() {
        assert!(
            (f64::from(*got) - want).abs() < 2e-6,
            "request {} value {i}: {got} vs scipy {want}",
            resp.request_id
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_chunks_are_served_as_scipys_fit_with_the_residual_on_metrics() {
    let mut server = ServerProcess::start(&package_dir(), &[]).await.unwrap();
    let mut client = server.client().await.unwrap();
    let spec = client
        .get_policy_spec(v1::GetPolicySpecRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(spec.model_name, "raw-chunk-oracle");
    let cases = golden(100);
    for (req, want, _, _) in &cases {
        let resp = client.predict(req.clone()).await.unwrap().into_inner();
        assert_scipy(&resp, want);
    }
    // The same on a stream, in order.
    let stream_cases = golden(200);
    let requests: Vec<v1::PredictRequest> = stream_cases.iter().map(|c| c.0.clone()).collect();
    let mut answers = client
        .stream_predict(futures::stream::iter(requests))
        .await
        .unwrap()
        .into_inner();
    for (req, want, _, _) in &stream_cases {
        let resp = answers
            .message()
            .await
            .unwrap()
            .expect("one answer a request");
        assert_eq!(resp.request_id, req.request_id);
        assert_scipy(&resp, want);
    }
    let text = server.metrics_text().await.unwrap();
    let count = metric_value(&text, "abp_fit_residual_rms_count").unwrap();
    assert_eq!(count, 12.0, "{text}");
    let want_rms: f64 = cases.iter().map(|c| 2.0 * c.2).sum();
    let want_max: f64 = cases.iter().map(|c| 2.0 * c.3).sum();
    let got_rms = metric_value(&text, "abp_fit_residual_rms_sum").unwrap();
    let got_max = metric_value(&text, "abp_fit_residual_max_sum").unwrap();
    assert!(
        (got_rms - want_rms).abs() < 1e-5,
        "{got_rms} vs scipy {want_rms}"
    );
    assert!(
        (got_max - want_max).abs() < 1e-5,
        "{got_max} vs scipy {want_max}"
    );
    // The three cubic cases (six requests) fit to round-off, the three with a sine do not.
    assert_eq!(
        metric_value(&text, "abp_fit_residual_rms_bucket{le=\"0.000001\"}"),
        Some(6.0),
        "{text}"
    );
    server.terminate().unwrap();
    let out = server.output();
    assert!(
        out.contains("raw chunk (30 steps from u = 1, fitted"),
        "{out}"
    );
}

#[test]
fn a_chunk_graph_that_returns_nan_stops_the_server_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        package_dir().join("policy.json"),
        dir.path().join("policy.json"),
    )
    .unwrap();
    std::fs::copy(fixtures().join("nan.onnx"), dir.path().join("chunk.onnx")).unwrap();
    let out = run_to_exit(
        &[
            "--model",
            dir.path().to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
            "--metrics",
            "127.0.0.1:0",
        ],
        &[],
    )
    .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let last = out.error_line();
    assert!(
        last.starts_with("abp-server: error: model package ")
            && last.ends_with(
                "chunk.onnx fails the package check: the chunk graph returned a non-finite action on the probe observation (every input at the middle of its range)"
            ),
        "{out:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunk_that_is_nan_for_one_observation_fails_that_request_with_a_clear_status() {
    // sqrt(coef[0]) on every row: finite on the load-time probe (coef 0), NaN for a negative one.
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        package_dir().join("policy.json"),
        dir.path().join("policy.json"),
    )
    .unwrap();
    std::fs::copy(fixtures().join("sqrt.onnx"), dir.path().join("chunk.onnx")).unwrap();
    let server = ServerProcess::start(dir.path(), &[]).await.unwrap();
    let mut client = server.client().await.unwrap();
    let mut req = golden(1).remove(0).0;
    req.extras[0].data = vec![0.25, 0.16, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let resp = client.predict(req.clone()).await.unwrap().into_inner();
    // (0.5, 0.4) normalized on [-4, 4] is (2, 1.6): a constant chunk, constant control points.
    let want: Vec<f64> = (0..N).flat_map(|_| [2.0, 1.6]).collect();
    assert_scipy(&resp, &want);
    req.extras[0].data[0] = -0.25;
    let status = client.predict(req.clone()).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::Internal, "{status:?}");
    assert!(
        status
            .message()
            .contains("the model produced a non-finite control point NaN (point 0, dimension 0)"),
        "{status:?}"
    );
    // The server goes on serving.
    req.extras[0].data[0] = 0.25;
    let resp = client.predict(req).await.unwrap().into_inner();
    assert_scipy(&resp, &want);
}
