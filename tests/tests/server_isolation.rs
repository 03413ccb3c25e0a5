//! One robot cannot fail another robot's request (issue 10, item 1).
//!
//! Attackers send states of -3.4e38: finite, so they pass the wire checks, but they drive the oracle
//! to non-finite control points. A well-behaved robot streams at the same time, in the same batches.
//! - With the default range margin the attack is refused at the door (INVALID_ARGUMENT naming the
//!   field, index, value and allowed range) and never reaches a batch.
//! - With the input check off (`--range-margin 0`) the attack reaches the model beside the robot's
//!   requests; the per-request output check fails only the attacker's requests.
//!
//! Either way the well-behaved robot gets every answer, exact to the oracle's closed form.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use abp_proto::v1;
use abp_tests::{ServerProcess, check_oracle_response, oracle_model_dir, oracle_request};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tonic::Code;

/// Attacker tasks, as in the reproduction.
const ATTACKERS: usize = 8;
/// Requests the well-behaved robot sends on its stream.
const ROBOT_REQUESTS: u64 = 200;
/// The poisoning value: the most negative finite f32.
const POISON: f32 = -3.4e38;
/// Batching window, so the robot's requests share batches with the attack.
const BATCH_ARGS: [&str; 4] = ["--max-batch", "16", "--max-wait-ms", "2"];

/// What the attackers saw.
#[derive(Debug, Default)]
struct AttackOutcome {
    sent: u64,
    refusals: Vec<(Code, String)>,
}

/// A valid oracle request whose state is all [`POISON`].
fn poisoned(id: u64) -> v1::PredictRequest {
    let mut rng = ChaCha8Rng::seed_from_u64(id);
    let (mut req, _) = oracle_request(&mut rng, id);
    req.state.iter_mut().for_each(|v| *v = POISON);
    req
}

/// Runs [`ATTACKERS`] unary attackers until `stop`, then returns everything they were told.
async fn attack(
    server: &ServerProcess,
    stop: Arc<AtomicBool>,
) -> Vec<tokio::task::JoinHandle<AttackOutcome>> {
    let mut tasks = Vec::new();
    for a in 0..ATTACKERS {
        let mut client = server.client().await.unwrap();
        let stop = stop.clone();
        tasks.push(tokio::spawn(async move {
            let mut out = AttackOutcome::default();
            let mut id = (a as u64) << 32;
            while !stop.load(Ordering::Relaxed) {
                id += 1;
                out.sent += 1;
                match client.predict(poisoned(id)).await {
                    Ok(_) => panic!("poisoned request {id} was answered with control points"),
                    Err(s) => out.refusals.push((s.code(), s.message().to_owned())),
                }
            }
            out
        }));
    }
    tasks
}

/// Streams [`ROBOT_REQUESTS`] oracle requests one at a time; returns the largest server batch its
/// answers report. Panics on any error or wrong answer.
async fn well_behaved_robot(server: &ServerProcess) -> u32 {
    let mut client = server.client().await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (first, mut want) = oracle_request(&mut rng, 1);
    tx.send(first).await.unwrap();
    let mut answers = client
        .stream_predict(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let mut largest_batch = 0;
    for id in 1..=ROBOT_REQUESTS {
        let resp = tokio::time::timeout(Duration::from_secs(10), answers.message())
            .await
            .expect("robot answer timed out")
            .unwrap()
            .expect("stream ended");
        check_oracle_response(&resp, id, &want).unwrap();
        largest_batch = largest_batch.max(resp.timings.map_or(0, |t| t.batch_size));
        if id < ROBOT_REQUESTS {
            let (next, w) = oracle_request(&mut rng, id + 1);
            want = w;
            tx.send(next).await.unwrap();
        }
    }
    largest_batch
}

/// The robot runs while the attack goes on; returns (largest batch, attack outcomes).
async fn robot_under_attack(server: &ServerProcess) -> (u32, Vec<AttackOutcome>) {
    let stop = Arc::new(AtomicBool::new(false));
    let attackers = attack(server, stop.clone()).await;
    let largest_batch = well_behaved_robot(server).await;
    stop.store(true, Ordering::Relaxed);
    let mut outcomes = Vec::new();
    for t in attackers {
        outcomes.push(t.await.unwrap());
    }
    (largest_batch, outcomes)
}

/// Every refusal the attackers got; at least one per attacker.
fn refusals(outcomes: &[AttackOutcome]) -> Vec<&(Code, String)> {
    let all: Vec<_> = outcomes.iter().flat_map(|o| &o.refusals).collect();
    assert!(
        all.len() >= ATTACKERS,
        "the attack sent too little: {}",
        all.len()
    );
    all
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_range_states_are_refused_before_they_reach_a_batch() {
    let server = ServerProcess::start(&oracle_model_dir(), &BATCH_ARGS)
        .await
        .unwrap();
    let (_, outcomes) = robot_under_attack(&server).await;
    for (code, message) in refusals(&outcomes) {
        assert_eq!(*code, Code::InvalidArgument, "{message}");
        // The oracle's states lie in [-2, 2]: 10 widths (40) beyond either end are allowed.
        assert_eq!(
            message,
            "state[0]: value -340000000000000000000000000000000000000 (row 0, dimension 0) is outside \
             the allowed range [-42, 42] (policy.json range [-2, 2] widened by 10 ranges each side; \
             --range-margin)"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_poisoned_request_in_a_shared_batch_fails_alone() {
    let mut args = BATCH_ARGS.to_vec();
    args.extend(["--range-margin", "0"]);
    let server = ServerProcess::start(&oracle_model_dir(), &args)
        .await
        .unwrap();
    let (largest_batch, outcomes) = robot_under_attack(&server).await;
    // The robot's requests did share batches with the attack (the only other traffic).
    assert!(
        largest_batch >= 2,
        "the robot never shared a batch: {largest_batch}"
    );
    for (code, message) in refusals(&outcomes) {
        assert_eq!(*code, Code::Internal, "{message}");
        // The error names a position in the attacker's own N x D points, never another request's.
        assert!(
            message.starts_with("internal: the model produced a non-finite control point")
                && message.ends_with("for this request"),
            "{message}"
        );
    }
}
