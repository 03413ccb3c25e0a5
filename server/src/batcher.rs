//! Cross-robot batching: one bounded queue for the requests of every stream, and worker OS threads
//! that each own a model ([`BatchExecutor`], one ONNX session pair per worker).
//!
//! A worker takes the gather lock, blocks for the first request, then collects more until the
//! batch is full or `max_wait` has passed since the first; it releases the lock (so the next worker
//! gathers the next batch while this one computes), groups the batch by step count, runs each group
//! and answers every request through its own oneshot channel. Each request's control points are checked
//! on their own (finite, inside the widened action range): a request whose rows are unusable fails
//! alone and the rest of its batch is answered. A full queue refuses new requests with
//! RESOURCE_EXHAUSTED instead of letting latency grow without bound. With pacing
//! ([`Batcher::start_paced`]) every executed group is also reported to the [`Pacing`] estimator,
//! whose advice the service puts in each stream response.

use std::panic::AssertUnwindSafe;
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use abp_proto::ApiError;
use abp_proto::domain::{Chunk, ControlPoints, ServerTimings};
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use tokio::sync::oneshot;

use crate::engine::{BatchExecutor, EngineError};
use crate::metrics::Metrics;
use crate::pacing::{BatchSample, Pacing};
use crate::ranges::OutputRanges;
use crate::validate::ValidRequest;

/// What a request is answered with.
pub type Reply = Result<Chunk, ApiError>;

/// Batching limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatcherConfig {
    /// Most requests in one batch.
    pub max_batch: usize,
    /// Longest a batch waits for more requests after its first one arrived.
    pub max_wait: Duration,
    /// Most requests waiting in the queue; beyond it requests are refused.
    pub queue_capacity: usize,
}

/// Shape of the served control points, for slicing a batch's output, and their per-request check.
#[derive(Debug, Clone)]
pub struct OutputShape {
    /// Control points N.
    pub num_points: usize,
    /// Action dimensions D.
    pub action_dim: usize,
    /// Version string put in every answer.
    pub model_version: String,
    /// What each request's control points must satisfy.
    pub ranges: OutputRanges,
}

struct Job {
    request: ValidRequest,
    admitted: Instant,
    reply: oneshot::Sender<Reply>,
}

/// The queue and its workers.
pub struct Batcher {
    tx: RwLock<Option<Sender<Job>>>,
    workers: Mutex<Vec<JoinHandle<()>>>,
    metrics: Arc<Metrics>,
    queue_capacity: usize,
    pacing: Option<Arc<Pacing>>,
}

impl Batcher {
    /// Starts one worker thread per executor.
    pub fn start<E: BatchExecutor>(
        executors: Vec<E>,
        config: BatcherConfig,
        shape: OutputShape,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Self> {
        Self::start_paced(executors, config, shape, metrics, None)
    }

    /// Starts one worker thread per executor, each reporting its batches to `pacing` (`None`: no
    /// pacing advice).
    pub fn start_paced<E: BatchExecutor>(
        executors: Vec<E>,
        config: BatcherConfig,
        shape: OutputShape,
        metrics: Arc<Metrics>,
        pacing: Option<Arc<Pacing>>,
    ) -> std::io::Result<Self> {
        let capacity = config.queue_capacity.max(1);
        let (tx, rx) = crossbeam_channel::bounded::<Job>(capacity);
        let gather_lock = Arc::new(Mutex::new(()));
        let shape = Arc::new(shape);
        let mut workers = Vec::with_capacity(executors.len());
        for (i, exec) in executors.into_iter().enumerate() {
            let worker = Worker {
                exec,
                rx: rx.clone(),
                gather_lock: gather_lock.clone(),
                config,
                shape: shape.clone(),
                metrics: metrics.clone(),
                pacing: pacing.clone(),
            };
            workers.push(
                std::thread::Builder::new()
                    .name(format!("abp-worker-{i}"))
                    .spawn(move || worker.run())?,
            );
        }
        Ok(Batcher {
            tx: RwLock::new(Some(tx)),
            workers: Mutex::new(workers),
            metrics,
            queue_capacity: capacity,
            pacing,
        })
    }

    /// The chunk interval to advise each stream now, ms (0: no advice, or pacing is off).
    pub fn advised_interval_ms(&self) -> u32 {
        self.pacing.as_ref().map_or(0, |p| p.advised_ms())
    }

    /// Admits a request; its answer arrives on the returned channel. Refuses with
    /// RESOURCE_EXHAUSTED when the queue is full and UNAVAILABLE after [`Batcher::close`].
    pub fn submit(&self, request: ValidRequest) -> Result<oneshot::Receiver<Reply>, ApiError> {
        let (reply, answer) = oneshot::channel();
        let guard = self.tx.read().unwrap_or_else(PoisonError::into_inner);
        let Some(tx) = guard.as_ref() else {
            return Err(ApiError::Unavailable("server is shutting down".into()));
        };
        self.metrics.requests_in_flight.inc();
        match tx.try_send(Job {
            request,
            admitted: Instant::now(),
            reply,
        }) {
            Ok(()) => Ok(answer),
            Err(e) => {
                self.metrics.requests_in_flight.dec();
                Err(match e {
                    TrySendError::Full(_) => ApiError::ResourceExhausted(format!(
                        "batch queue full ({} requests waiting); retry later",
                        self.queue_capacity
                    )),
                    TrySendError::Disconnected(_) => {
                        ApiError::Unavailable("server is shutting down".into())
                    }
                })
            }
        }
    }

    /// Admits a request and waits for its answer.
    pub async fn predict(&self, request: ValidRequest) -> Reply {
        let answer = self.submit(request)?;
        answer
            .await
            .unwrap_or_else(|_| Err(ApiError::Internal("the worker dropped the request".into())))
    }

    /// Stops admitting; the workers answer what is queued and then exit.
    pub fn close(&self) {
        self.tx
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
    }

    /// Closes the queue and waits (blocking) for every worker to finish its last batch.
    pub fn shutdown(&self) {
        self.close();
        let workers =
            std::mem::take(&mut *self.workers.lock().unwrap_or_else(PoisonError::into_inner));
        for w in workers {
            if w.join().is_err() {
                tracing::error!("a batch worker panicked");
            }
        }
    }
}

struct Worker<E> {
    exec: E,
    rx: Receiver<Job>,
    gather_lock: Arc<Mutex<()>>,
    config: BatcherConfig,
    shape: Arc<OutputShape>,
    metrics: Arc<Metrics>,
    pacing: Option<Arc<Pacing>>,
}

impl<E: BatchExecutor> Worker<E> {
    fn run(mut self) {
        let max_batch = self.config.max_batch.max(1);
        let mut jobs: Vec<Job> = Vec::with_capacity(max_batch);
        let mut out = Vec::new();
        loop {
            {
                let _gathering = self
                    .gather_lock
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner);
                if !gather(&self.rx, &mut jobs, max_batch, self.config.max_wait) {
                    return;
                }
            }
            // Stable sort: arrival order within each step count.
            jobs.sort_by_key(|j| j.request.steps);
            while !jobs.is_empty() {
                let steps = jobs[0].request.steps;
                let len = jobs.iter().take_while(|j| j.request.steps == steps).count();
                let group: Vec<Job> = jobs.drain(..len).collect();
                self.run_group(group, steps, &mut out);
            }
        }
    }

    fn run_group(&mut self, group: Vec<Job>, steps: u32, out: &mut Vec<f32>) {
        let started = Instant::now();
        let (requests, replies): (Vec<ValidRequest>, Vec<(oneshot::Sender<Reply>, Instant)>) =
            group
                .into_iter()
                .map(|j| (j.request, (j.reply, j.admitted)))
                .unzip();
        let b = requests.len();
        self.metrics.batch_size.observe(b as f64);
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
            self.exec.execute(&requests, steps, out)
        }))
        .unwrap_or_else(|_| Err(EngineError::BadOutput("the model panicked".into())));
        let done = Instant::now();
        if let Some(pacing) = &self.pacing {
            let queue_wait_sum = replies
                .iter()
                .map(|(_, admitted)| started.saturating_duration_since(*admitted))
                .sum();
            let open_streams = usize::try_from(self.metrics.streams_in_flight.get()).unwrap_or(0);
            pacing.record(
                BatchSample {
                    at: done,
                    size: b,
                    service: done.saturating_duration_since(started),
                    queue_wait_sum,
                },
                open_streams,
            );
        }
        let per = self.shape.num_points * self.shape.action_dim;
        match result {
            Ok(t) => {
                self.metrics.encode_seconds.observe(t.encode_ms / 1e3);
                self.metrics.denoise_seconds.observe(t.denoise_ms / 1e3);
                // A non-finite residual belongs to a request the output check refuses below.
                for r in self.exec.fit_residuals().iter().filter(|r| r.is_finite()) {
                    self.metrics.fit_residual_rms.observe(r.rms);
                    self.metrics.fit_residual_max.observe(r.max_abs);
                }
                for (i, ((reply, admitted), req)) in replies.into_iter().zip(&requests).enumerate()
                {
                    let queue_wait = started.saturating_duration_since(admitted);
                    self.metrics
                        .queue_wait_seconds
                        .observe(queue_wait.as_secs_f64());
                    let data = out.get(i * per..(i + 1) * per);
                    let checked = data.map(|d| self.shape.ranges.check(d).map(|()| d.to_vec()));
                    let answer = match checked {
                        Some(Err(e)) => {
                            tracing::warn!(
                                request_id = req.request_id,
                                batch = b,
                                error = %e,
                                "request's control points refused; the rest of the batch is answered"
                            );
                            Err(e)
                        }
                        Some(Ok(data)) => Ok(Chunk {
                            request_id: req.request_id,
                            control_points: ControlPoints {
                                num_points: self.shape.num_points,
                                action_dim: self.shape.action_dim,
                                data,
                            },
                            model_version: self.shape.model_version.clone(),
                            timings: ServerTimings {
                                queue_wait_ms: queue_wait.as_secs_f64() * 1e3,
                                encode_ms: t.encode_ms,
                                denoise_ms: t.denoise_ms,
                                total_ms: done.saturating_duration_since(admitted).as_secs_f64()
                                    * 1e3,
                                batch_size: u32::try_from(b).unwrap_or(u32::MAX),
                            },
                        }),
                        None => Err(ApiError::Internal(format!(
                            "the model returned {} values for {b} requests",
                            out.len()
                        ))),
                    };
                    self.metrics.requests_in_flight.dec();
                    // A closed channel means the caller went away; nothing to do.
                    let _ = reply.send(answer);
                }
            }
            Err(e) => {
                tracing::error!(batch = b, steps, error = %e, "batch failed");
                for (reply, _) in replies {
                    self.metrics.requests_in_flight.dec();
                    let _ = reply.send(Err(ApiError::Internal(format!("model failed: {e}"))));
                }
            }
        }
    }
}

/// Blocks for the first job, then adds jobs until `max_batch` or `max_wait` after the first.
/// Returns false when the queue is closed and empty.
fn gather(rx: &Receiver<Job>, jobs: &mut Vec<Job>, max_batch: usize, max_wait: Duration) -> bool {
    let Ok(first) = rx.recv() else { return false };
    let deadline = first.admitted + max_wait;
    jobs.push(first);
    while jobs.len() < max_batch {
        match rx.recv_deadline(deadline) {
            Ok(job) => jobs.push(job),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    true
}

#[cfg(test)]
mod tests {

    use std::sync::mpsc;

    use super::*;
    use crate::engine::BatchTimings;

    /// Answers request r with N x D copies of its id; reports each batch (ids, steps) before
    /// running it, then waits for the test to open the gate.
    struct GatedEcho {
        started: mpsc::SyncSender<(Vec<u64>, u32)>,
        gate: mpsc::Receiver<()>,
    }

    impl BatchExecutor for GatedEcho {
        fn execute(
            &mut self,
            batch: &[ValidRequest],
            steps: u32,
            out: &mut Vec<f32>,
        ) -> Result<BatchTimings, EngineError> {
            let _ = self
                .started
                .send((batch.iter().map(|r| r.request_id).collect(), steps));
            self.gate
                .recv()
                .map_err(|_| EngineError::BadBatch("gate closed".into()))?;
            out.clear();
            for r in batch {
                if r.request_id == FAILING_ID {
                    return Err(EngineError::BadOutput("fake failure".into()));
                }
                let value = match r.request_id {
                    POISONED_ID => f32::NAN,
                    WILD_ID => 1e6,
                    id => id as f32,
                };
                out.extend(std::iter::repeat_n(value, 2 * 3));
            }
            Ok(BatchTimings {
                encode_ms: 1.0,
                denoise_ms: 2.0,
            })
        }
    }

    const FAILING_ID: u64 = 666;
    /// Its rows come out NaN.
    const POISONED_ID: u64 = 667;
    /// Its rows come out finite but far outside the action range.
    const WILD_ID: u64 = 668;

    fn request(id: u64, steps: u32) -> ValidRequest {
        ValidRequest {
            request_id: id,
            state: vec![],
            images: vec![],
            extras: vec![],
            seed: None,
            steps,
        }
    }

    struct Rig {
        batcher: Batcher,
        started: mpsc::Receiver<(Vec<u64>, u32)>,
        gate: mpsc::SyncSender<()>,
        metrics: Arc<Metrics>,
    }

    fn rig(max_batch: usize, queue_capacity: usize) -> Rig {
        // Bounded like every queue; far more than a test submits.
        let (started_tx, started) = mpsc::sync_channel(64);
        let (gate, gate_rx) = mpsc::sync_channel(64);
        let metrics = Arc::new(Metrics::new());
        let config = BatcherConfig {
            max_batch,
            max_wait: Duration::ZERO,
            queue_capacity,
        };
        let shape = OutputShape {
            num_points: 2,
            action_dim: 3,
            model_version: "v1".into(),
            // Actions in [-1000, 1000] widened by 10 ranges: ids up to 21000 pass.
            ranges: OutputRanges::new(&[-1000.0; 3], &[1000.0; 3], 10.0),
        };
        let batcher = Batcher::start(
            vec![GatedEcho {
                started: started_tx,
                gate: gate_rx,
            }],
            config,
            shape,
            metrics.clone(),
        )
        .unwrap();
        Rig {
            batcher,
            started,
            gate,
            metrics,
        }
    }

    fn answer(rx: oneshot::Receiver<Reply>) -> Reply {
        rx.blocking_recv().unwrap()
    }

    #[test]
    fn queued_requests_form_one_batch_and_each_gets_its_own_answer() {
        let r = rig(16, 64);
        let first = r.batcher.submit(request(0, 10)).unwrap();
        assert_eq!(r.started.recv().unwrap(), (vec![0], 10)); // the worker is busy with request 0
        let rest: Vec<_> = (1..=5)
            .map(|i| r.batcher.submit(request(i, 10)).unwrap())
            .collect();
        r.gate.send(()).unwrap();
        r.gate.send(()).unwrap();
        assert_eq!(r.started.recv().unwrap(), (vec![1, 2, 3, 4, 5], 10));
        let c = answer(first).unwrap();
        assert_eq!(
            (c.request_id, c.control_points.data, c.model_version),
            (0, vec![0.0; 6], "v1".to_string())
        );
        for (i, rx) in rest.into_iter().enumerate() {
            let c = answer(rx).unwrap();
            let id = i as u64 + 1;
            assert_eq!(
                (c.request_id, c.control_points.data[5], c.timings.batch_size),
                (id, id as f32, 5)
            );
            assert_eq!((c.timings.encode_ms, c.timings.denoise_ms), (1.0, 2.0));
        }
        assert_eq!(r.metrics.requests_in_flight.get(), 0);
    }

    #[test]
    fn a_batch_is_split_by_step_count_keeping_arrival_order() {
        let r = rig(16, 64);
        let _first = r.batcher.submit(request(0, 10)).unwrap();
        r.started.recv().unwrap();
        let _rest: Vec<_> = [(1, 10), (2, 5), (3, 10), (4, 5)]
            .into_iter()
            .map(|(id, steps)| r.batcher.submit(request(id, steps)).unwrap())
            .collect();
        for _ in 0..3 {
            r.gate.send(()).unwrap();
        }
        assert_eq!(r.started.recv().unwrap(), (vec![2, 4], 5));
        assert_eq!(r.started.recv().unwrap(), (vec![1, 3], 10));
    }

    #[test]
    fn batches_never_exceed_max_batch() {
        let r = rig(3, 64);
        let _first = r.batcher.submit(request(0, 1)).unwrap();
        r.started.recv().unwrap();
        let _rest: Vec<_> = (1..=7)
            .map(|i| r.batcher.submit(request(i, 1)).unwrap())
            .collect();
        for _ in 0..4 {
            r.gate.send(()).unwrap();
        }
        let sizes: Vec<Vec<u64>> = (0..3).map(|_| r.started.recv().unwrap().0).collect();
        assert_eq!(sizes, vec![vec![1, 2, 3], vec![4, 5, 6], vec![7]]);
    }

    #[test]
    fn a_full_queue_refuses_with_resource_exhausted() {
        let r = rig(16, 2);
        let _first = r.batcher.submit(request(0, 1)).unwrap();
        r.started.recv().unwrap(); // taken off the queue: 2 places left
        let _a = r.batcher.submit(request(1, 1)).unwrap();
        let _b = r.batcher.submit(request(2, 1)).unwrap();
        let err = r.batcher.submit(request(3, 1)).unwrap_err();
        assert_eq!(
            err,
            ApiError::ResourceExhausted(
                "batch queue full (2 requests waiting); retry later".into()
            )
        );
        assert_eq!(r.metrics.requests_in_flight.get(), 3);
    }

    #[test]
    fn a_failed_batch_answers_every_request_with_internal() {
        let r = rig(16, 64);
        let _first = r.batcher.submit(request(0, 1)).unwrap();
        r.started.recv().unwrap();
        let a = r.batcher.submit(request(1, 1)).unwrap();
        let b = r.batcher.submit(request(FAILING_ID, 1)).unwrap();
        r.gate.send(()).unwrap();
        r.gate.send(()).unwrap();
        for rx in [a, b] {
            assert_eq!(
                answer(rx).unwrap_err(),
                ApiError::Internal("model failed: fake failure".into())
            );
        }
    }

    #[test]
    fn unusable_rows_fail_only_their_own_request() {
        let r = rig(16, 64);
        let _first = r.batcher.submit(request(0, 1)).unwrap();
        r.started.recv().unwrap();
        let ids = [1, POISONED_ID, 2, WILD_ID, 3];
        let answers: Vec<_> = ids
            .iter()
            .map(|&id| r.batcher.submit(request(id, 1)).unwrap())
            .collect();
        r.gate.send(()).unwrap();
        r.gate.send(()).unwrap();
        assert_eq!(r.started.recv().unwrap().0, ids.to_vec());
        let replies: Vec<Reply> = answers.into_iter().map(answer).collect();
        for (id, reply) in ids.iter().zip(&replies) {
            match *id {
                POISONED_ID => assert_eq!(
                    reply.as_ref().unwrap_err(),
                    &ApiError::Internal(
                        "the model produced a non-finite control point NaN (point 0, dimension 0) for this request".into()
                    )
                ),
                WILD_ID => {
                    let e = reply.as_ref().unwrap_err().to_string();
                    assert!(e.contains("control point 1000000 (point 0, dimension 0)"), "{e}");
                }
                id => {
                    let c = reply.as_ref().unwrap();
                    assert_eq!((c.request_id, c.control_points.data[5]), (id, id as f32));
                    assert_eq!(c.timings.batch_size, 5);
                }
            }
        }
        assert_eq!(r.metrics.requests_in_flight.get(), 0);
    }

    #[test]
    fn shutdown_answers_what_is_queued_then_refuses() {
        let r = rig(2, 64);
        let first = r.batcher.submit(request(0, 1)).unwrap();
        r.started.recv().unwrap();
        let queued: Vec<_> = (1..=3)
            .map(|i| r.batcher.submit(request(i, 1)).unwrap())
            .collect();
        r.batcher.close();
        assert!(matches!(
            r.batcher.submit(request(9, 1)),
            Err(ApiError::Unavailable(_))
        ));
        for _ in 0..3 {
            r.gate.send(()).unwrap();
        }
        r.batcher.shutdown();
        assert_eq!(answer(first).unwrap().request_id, 0);
        let ids: Vec<u64> = queued
            .into_iter()
            .map(|rx| answer(rx).unwrap().request_id)
            .collect();
        assert_eq!(ids, vec![1, 2, 3]);
    }
}
