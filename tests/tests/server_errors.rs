//! Every kind of bad input is refused with INVALID_ARGUMENT naming the field and the expected
//! shape; on a stream the refusal is in-band and the same stream keeps serving. Overload is
//! refused with RESOURCE_EXHAUSTED.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_proto::v1;
use abp_tests::{
    ServerProcess, check_oracle_response, metric_value, oracle_model_dir, oracle_request,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tonic::Code;

/// A bad request derived from a good one, and the start of the message it must be refused with.
type BadCase = (
    &'static str,
    Box<dyn Fn(&mut v1::PredictRequest)>,
    &'static str,
);

fn image(encoding: v1::ImageEncoding) -> v1::CameraImage {
    v1::CameraImage {
        name: "wrist".into(),
        width: 2,
        height: 2,
        encoding: encoding as i32,
        data: vec![0; 12],
    }
}

fn bad_cases() -> Vec<BadCase> {
    vec![
        (
            "short state",
            Box::new(|r| r.state.truncate(55)),
            "state: has 55 values, expected state_history x state_dim = 8 x 7 = 56",
        ),
        (
            "long state",
            Box::new(|r| r.state.push(0.0)),
            "state: has 57 values, expected state_history x state_dim",
        ),
        (
            "NaN state",
            Box::new(|r| r.state[3] = f32::NAN),
            "state[3]: must be finite, got NaN",
        ),
        (
            "infinite state",
            Box::new(|r| r.state[10] = f32::INFINITY),
            "state[10]: must be finite, got inf",
        ),
        (
            "missing goal",
            Box::new(|r| r.extras.clear()),
            "extras[goal]: expected exactly one tensor `goal` of shape [7]",
        ),
        (
            "duplicate goal",
            Box::new(|r| r.extras.push(r.extras[0].clone())),
            "extras[goal]: expected exactly one tensor `goal` of shape [7]",
        ),
        (
            "goal of wrong shape",
            Box::new(|r| r.extras[0].shape = vec![1, 7]),
            "extras[goal].shape: is [1, 7], expected [7]",
        ),
        (
            "goal data shorter than its shape",
            Box::new(|r| {
                r.extras[0].data.pop();
            }),
            "extras[goal].data: has 6 values but shape [7] needs 7",
        ),
        (
            "infinite goal",
            Box::new(|r| r.extras[0].data[2] = f32::NEG_INFINITY),
            "extras[goal].data[2]: must be finite, got -inf",
        ),
        (
            "unknown extra",
            Box::new(|r| {
                r.extras.push(v1::NamedTensor {
                    name: "speed".into(),
                    shape: vec![1],
                    data: vec![1.0],
                })
            }),
            "extras[1].name: unknown extra `speed`, the model takes [\"goal\"]",
        ),
        (
            "RGB8 image for a model without cameras",
            Box::new(|r| r.images.push(image(v1::ImageEncoding::Rgb8))),
            "images[0].name: unknown camera `wrist`, the model takes []",
        ),
        (
            "JPEG image for a model without cameras",
            Box::new(|r| r.images.push(image(v1::ImageEncoding::Jpeg))),
            "images[0].name: unknown camera `wrist`, the model takes []",
        ),
        (
            "image without encoding",
            Box::new(|r| r.images.push(image(v1::ImageEncoding::Unspecified))),
            "images[wrist].encoding: must be IMAGE_ENCODING_RGB8 or IMAGE_ENCODING_JPEG, got 0",
        ),
        (
            "zero steps",
            Box::new(|r| r.steps = Some(0)),
            "steps: 0 is out of range 1..=1000",
        ),
        (
            "too many steps",
            Box::new(|r| r.steps = Some(1001)),
            "steps: 1001 is out of range 1..=1000",
        ),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predict_refuses_every_bad_input_with_invalid_argument() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let cases = bad_cases();
    for (i, (what, edit, message)) in cases.iter().enumerate() {
        let (mut req, _) = oracle_request(&mut rng, i as u64);
        edit(&mut req);
        let status = client.predict(req).await.expect_err(what);
        assert_eq!(status.code(), Code::InvalidArgument, "{what}: {status:?}");
        assert!(
            status.message().starts_with(message),
            "{what}: `{}` should start with `{message}`",
            status.message()
        );
        // The connection is fine: a good request right after is answered.
        let (good, want) = oracle_request(&mut rng, 500 + i as u64);
        check_oracle_response(
            &client.predict(good).await.unwrap().into_inner(),
            500 + i as u64,
            &want,
        )
        .unwrap();
    }
    let text = server.metrics_text().await.unwrap();
    let refused = metric_value(
        &text,
        "abp_errors_total{method=\"predict\",code=\"invalid_argument\"}",
    );
    assert_eq!(refused, Some(cases.len() as f64));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_answers_bad_requests_in_band_and_keeps_serving() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let cases = bad_cases();
    // Bad and good requests alternate on one stream.
    let mut requests = Vec::new();
    let mut expected = Vec::new();
    for (i, (_, edit, message)) in cases.iter().enumerate() {
        let (mut bad, _) = oracle_request(&mut rng, 2 * i as u64);
        edit(&mut bad);
        requests.push(bad);
        expected.push(Err(*message));
        let (good, want) = oracle_request(&mut rng, 2 * i as u64 + 1);
        requests.push(good);
        expected.push(Ok(want));
    }
    let mut answers = client
        .stream_predict(tokio_stream::iter(requests))
        .await
        .unwrap()
        .into_inner();
    for (n, exp) in expected.into_iter().enumerate() {
        let resp = answers
            .message()
            .await
            .unwrap()
            .unwrap_or_else(|| panic!("stream ended before answer {n}"));
        match exp {
            Ok(want) => check_oracle_response(&resp, n as u64, &want).unwrap(),
            Err(message) => {
                assert_eq!(resp.request_id, n as u64);
                let Some(v1::predict_response::Result::Error(err)) = resp.result else {
                    panic!(
                        "request {n} should be refused with `{message}`, got {:?}",
                        resp.result
                    );
                };
                assert_eq!(err.code, Code::InvalidArgument as i32, "{err:?}");
                assert!(
                    err.message.starts_with(message),
                    "`{}` should start with `{message}`",
                    err.message
                );
                assert_eq!(resp.model_version, "1.0.0");
            }
        }
    }
    assert!(answers.message().await.unwrap().is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_refused_with_resource_exhausted() {
    // One worker, one request per batch, one place in the queue, and slow requests (1000 steps).
    // The 40 calls share one connection: room for all of them as HTTP/2 streams, so that what refuses
    // them is the batch queue (past the default 32 streams a connection, a call sent before the
    // server's SETTINGS frame arrives is reset with REFUSED_STREAM instead: server_memory's subject).
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("server.toml");
    std::fs::write(
        &config,
        "workers = 1\nmax_batch = 1\nqueue_capacity = 1\nmax_concurrent_streams_per_connection = 64\n",
    )
    .unwrap();
    let server = ServerProcess::start(&oracle_model_dir(), &["--config", config.to_str().unwrap()])
        .await
        .unwrap();
    let client = server.client().await.unwrap();
    let mut tasks = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    for id in 0..40 {
        let (mut req, want) = oracle_request(&mut rng, id);
        req.steps = Some(1000);
        let mut client = client.clone();
        tasks.push(tokio::spawn(async move {
            (id, want, client.predict(req).await)
        }));
    }
    let (mut served, mut refused) = (0, 0);
    for t in tasks {
        let (id, want, result) = t.await.unwrap();
        match result {
            Ok(resp) => {
                check_oracle_response(&resp.into_inner(), id, &want).unwrap();
                served += 1;
            }
            Err(status) => {
                assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
                assert!(
                    status
                        .message()
                        .contains("batch queue full (1 requests waiting)"),
                    "{status:?}"
                );
                refused += 1;
            }
        }
    }
    assert!(
        served >= 1 && refused >= 1,
        "served {served}, refused {refused}"
    );
    let text = server.metrics_text().await.unwrap();
    assert_eq!(
        metric_value(
            &text,
            "abp_errors_total{method=\"predict\",code=\"resource_exhausted\"}"
        ),
        Some(f64::from(refused))
    );
}
