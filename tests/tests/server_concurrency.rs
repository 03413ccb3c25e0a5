//! Many robots at once: 100 concurrent streams each get their answers in order and right, and
//! the batcher really forms batches of more than one request (read from `/metrics`).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_tests::{
    ServerProcess, check_oracle_response, metric_value, oracle_model_dir, oracle_request,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Concurrent robot sessions.
const STREAMS: u64 = 100;
/// Requests per session.
const REQUESTS_PER_STREAM: u64 = 20;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hundred_concurrent_streams_stay_in_order_and_batch() {
    // A 20 ms window so the requests of many streams meet in one batch.
    let server = ServerProcess::start(
        &oracle_model_dir(),
        &["--max-batch", "64", "--max-wait-ms", "20"],
    )
    .await
    .unwrap();
    let mut tasks = Vec::new();
    for stream in 0..STREAMS {
        let mut client = server.client().await.unwrap();
        tasks.push(tokio::spawn(async move {
            let mut rng = ChaCha8Rng::seed_from_u64(stream);
            let (requests, wants): (Vec<_>, Vec<_>) = (0..REQUESTS_PER_STREAM)
                .map(|i| oracle_request(&mut rng, stream * 1000 + i))
                .unzip();
            let mut answers = client
                .stream_predict(tokio_stream::iter(requests))
                .await?
                .into_inner();
            let mut largest_batch = 0;
            for (i, want) in wants.iter().enumerate() {
                let resp = answers.message().await?.expect("one answer per request");
                if let Err(e) = check_oracle_response(&resp, stream * 1000 + i as u64, want) {
                    panic!("stream {stream}: {e}");
                }
                largest_batch = largest_batch.max(resp.timings.map_or(0, |t| t.batch_size));
            }
            assert!(answers.message().await?.is_none());
            Ok::<u32, tonic::Status>(largest_batch)
        }));
    }
    let mut largest_batch = 0;
    for t in tasks {
        largest_batch = largest_batch.max(t.await.unwrap().unwrap());
    }
    assert!(
        largest_batch > 1,
        "responses report batches of at most {largest_batch}"
    );

    let text = server.metrics_text().await.unwrap();
    let total = (STREAMS * REQUESTS_PER_STREAM) as f64;
    let batches = metric_value(&text, "abp_batch_size_count").expect("batch count");
    let batched_requests = metric_value(&text, "abp_batch_size_sum").expect("batch sum");
    let single = metric_value(&text, "abp_batch_size_bucket{le=\"1.0\"}").expect("size-1 bucket");
    assert_eq!(
        batched_requests, total,
        "every request ran in exactly one batch"
    );
    assert!(single < batches, "all {batches} batches had one request");
    assert!(
        batches < total,
        "{batches} batches for {total} requests: nothing was batched"
    );
    assert_eq!(
        metric_value(&text, "abp_requests_total{method=\"stream_predict\"}"),
        Some(total)
    );
    assert_eq!(metric_value(&text, "abp_requests_in_flight"), Some(0.0));
}
