//! `Predict` and `StreamPredict` of the real server answer the oracle's closed form
//! c_i = s + (g - s) * i / 7 to 1e-5, whatever the seed, the step count and the batch.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_tests::{ServerProcess, check_oracle_response, oracle_model_dir, oracle_request};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Random observations per test.
const REQUESTS: u64 = 200;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predict_answers_the_closed_form() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for id in 0..REQUESTS {
        let (mut req, want) = oracle_request(&mut rng, 1000 + id);
        // A third of the requests bring their own step count, one in ten no seed.
        if id % 3 == 0 {
            req.steps = Some(rng.random_range(1..=30));
        }
        if id % 10 == 0 {
            req.seed = None;
        }
        let resp = client.predict(req).await.unwrap().into_inner();
        check_oracle_response(&resp, 1000 + id, &want).unwrap();
        assert_eq!(resp.model_version, "1.0.0");
        let t = resp.timings.expect("timings");
        assert!(
            t.batch_size >= 1 && t.total_ms >= t.queue_wait_ms && t.total_ms > 0.0,
            "{t:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_seed_gives_the_same_answer() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (req, want) = oracle_request(&mut rng, 1);
    let a = client.predict(req.clone()).await.unwrap().into_inner();
    let b = client.predict(req).await.unwrap().into_inner();
    check_oracle_response(&a, 1, &want).unwrap();
    assert_eq!(a.result, b.result);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_predict_answers_every_request_in_order() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    // Sparse, non-monotonic ids: the server must echo them, not count.
    let (requests, wants): (Vec<_>, Vec<_>) = (0..REQUESTS)
        .map(|i| oracle_request(&mut rng, (i * 7919) % 1009 + i * 100_000))
        .unzip();
    let ids: Vec<u64> = requests.iter().map(|r| r.request_id).collect();
    let mut answers = client
        .stream_predict(tokio_stream::iter(requests))
        .await
        .unwrap()
        .into_inner();
    for (id, want) in ids.iter().zip(&wants) {
        let resp = answers
            .message()
            .await
            .unwrap()
            .expect("one answer per request");
        check_oracle_response(&resp, *id, want).unwrap();
    }
    assert!(
        answers.message().await.unwrap().is_none(),
        "no answer beyond the requests"
    );
}
