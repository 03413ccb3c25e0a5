//! SIGTERM drains: requests already admitted are answered, streams end with UNAVAILABLE after
//! their answers, new connections are refused, and the process exits cleanly.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::time::Duration;

use abp_tests::{
    ServerProcess, check_oracle_response, metric_value, oracle_model_dir, oracle_request,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tonic::Code;

/// Unary requests in flight at SIGTERM.
const UNARY: u64 = 20;
/// Requests pipelined on the stream at SIGTERM (the server's per-stream in-flight limit).
const STREAMED: u64 = 4;
/// Polls of `/metrics` while waiting for every request to be admitted.
const ADMISSION_POLLS: usize = 500;
/// Pause between those polls.
const ADMISSION_POLL_INTERVAL: Duration = Duration::from_millis(10);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_answers_every_admitted_request_then_exits() {
    // A one-second batch window keeps every request waiting in the batcher when SIGTERM lands.
    let mut server = ServerProcess::start(
        &oracle_model_dir(),
        &["--max-batch", "64", "--max-wait-ms", "1000"],
    )
    .await
    .unwrap();
    let client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(31);

    let mut unary = Vec::new();
    for id in 0..UNARY {
        let (req, want) = oracle_request(&mut rng, id);
        let mut client = client.clone();
        unary.push(tokio::spawn(async move {
            (id, want, client.predict(req).await)
        }));
    }
    let (requests, wants): (Vec<_>, Vec<_>) = (0..STREAMED)
        .map(|i| oracle_request(&mut rng, 100 + i))
        .unzip();
    // The request stream stays open (a robot would keep sending): only the server may end it.
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    for r in requests {
        tx.send(r).await.unwrap();
    }
    let mut stream_client = client.clone();
    let stream = tokio::spawn(async move {
        let mut answers = stream_client
            .stream_predict(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await?
            .into_inner();
        let mut got = Vec::new();
        loop {
            match answers.message().await {
                Ok(Some(resp)) => got.push(resp),
                Ok(None) => return Ok::<_, tonic::Status>((got, None)),
                Err(status) => return Ok((got, Some(status))),
            }
        }
    });

    let want_in_flight = (UNARY + STREAMED) as f64;
    let mut admitted = false;
    for _ in 0..ADMISSION_POLLS {
        let text = server.metrics_text().await.unwrap();
        if metric_value(&text, "abp_requests_in_flight") == Some(want_in_flight) {
            admitted = true;
            break;
        }
        tokio::time::sleep(ADMISSION_POLL_INTERVAL).await;
    }
    assert!(
        admitted,
        "requests were not all admitted: {}",
        server.metrics_text().await.unwrap()
    );
    server.send_sigterm().unwrap();

    for t in unary {
        let (id, want, result) = t.await.unwrap();
        let resp = result
            .unwrap_or_else(|s| panic!("request {id} in flight at SIGTERM was refused: {s:?}"));
        check_oracle_response(&resp.into_inner(), id, &want).unwrap();
    }
    let (answers, end): (Vec<_>, Option<tonic::Status>) = stream.await.unwrap().unwrap();
    assert_eq!(
        answers.len(),
        STREAMED as usize,
        "every streamed request is answered before the stream ends"
    );
    for (i, (resp, want)) in answers.iter().zip(&wants).enumerate() {
        check_oracle_response(resp, 100 + i as u64, want).unwrap();
    }
    let end = end.expect("the stream ends with a status");
    assert_eq!(end.code(), Code::Unavailable, "{end:?}");
    drop(tx);

    let status = tokio::task::spawn_blocking(move || {
        let status = server.wait_exit();
        (status, server.output())
    })
    .await
    .unwrap();
    let (exit, output) = status;
    assert!(exit.unwrap().success(), "{output}");
    assert!(output.contains("abp-server: stopped"), "{output}");
}
