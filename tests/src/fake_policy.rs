//! A hostile policy server for client tests: speaks `PolicyService` on loopback, serves any spec it
//! is given, and answers each request with whatever the test's function returns, on the wire exactly
//! as a real server would (or worse).
//!
//! - [`FakeBehaviour::answer`] turns a request into control points (any values: NaN, 1e6, limits);
//!   returning `None` leaves the request unanswered (a silent server).
//! - [`FakeBehaviour::headers_with_first_reply`] holds the response headers of `StreamPredict` until
//!   the first reply is ready (grpc-python's default behaviour).
//! - [`FakeBehaviour::die_after_responses`]: after that many responses in all, open streams end with
//!   UNAVAILABLE and new streams are refused; `GetPolicySpec` keeps answering (a half-dead server).
//! - [`FakeBehaviour::advise`] puts any `advised_interval_ms` in each response (pacing advice: 0,
//!   absurd, flapping).

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use abp_proto::v1;
use abp_proto::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use futures::Stream;
use tokio::sync::{mpsc, oneshot};
use tonic::{Request, Response, Status, Streaming};

/// Control points (N x D, row-major) for request `request`, the `n`-th request the server received
/// (from 0); `None`: do not answer it.
pub type AnswerFn = Arc<dyn Fn(&v1::PredictRequest, u64) -> Option<Vec<f32>> + Send + Sync>;

/// The `advised_interval_ms` of the response to the `n`-th request (from 0).
pub type AdviseFn = Arc<dyn Fn(u64) -> u32 + Send + Sync>;

/// How the fake server behaves.
#[derive(Clone)]
pub struct FakeBehaviour {
    /// The spec `GetPolicySpec` returns.
    pub spec: v1::PolicySpec,
    /// The answer to each request.
    pub answer: AnswerFn,
    /// Send `StreamPredict`'s headers only together with the first reply.
    pub headers_with_first_reply: bool,
    /// After this many responses, streams end with UNAVAILABLE and new ones are refused.
    pub die_after_responses: Option<u64>,
    /// The pacing advice of each response (`None`: none).
    pub advise: Option<AdviseFn>,
}

/// What the fake server saw and did.
#[derive(Debug, Default)]
pub struct FakeStats {
    /// `GetPolicySpec` calls.
    pub spec_calls: AtomicU64,
    /// `StreamPredict` calls (accepted or refused).
    pub streams: AtomicU64,
    /// Requests received on streams.
    pub requests: AtomicU64,
    /// Responses sent.
    pub responses: AtomicU64,
}

/// A running fake server; stops when dropped.
pub struct FakePolicyServer {
    addr: SocketAddr,
    stats: Arc<FakeStats>,
    stop: Option<oneshot::Sender<()>>,
}

impl FakePolicyServer {
    /// Serves `behaviour` on `127.0.0.1:0`.
    ///
    /// # Errors
    /// When the port cannot be bound.
    pub async fn start(behaviour: FakeBehaviour) -> std::io::Result<Self> {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let stats = Arc::new(FakeStats::default());
        let service = FakeService {
            behaviour: Arc::new(behaviour),
            stats: stats.clone(),
        };
        let (stop, stopped) = oneshot::channel::<()>();
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(PolicyServiceServer::new(service))
                .serve_with_incoming_shutdown(
                    tokio_stream::wrappers::TcpListenerStream::new(listener),
                    async {
                        let _ = stopped.await;
                    },
                ),
        );
        Ok(FakePolicyServer {
            addr,
            stats,
            stop: Some(stop),
        })
    }

    /// `http://127.0.0.1:PORT`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// What the server saw so far.
    pub fn stats(&self) -> &FakeStats {
        &self.stats
    }
}

impl Drop for FakePolicyServer {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

#[derive(Clone)]
struct FakeService {
    behaviour: Arc<FakeBehaviour>,
    stats: Arc<FakeStats>,
}

impl FakeService {
    fn dead(&self) -> bool {
        self.behaviour
            .die_after_responses
            .is_some_and(|n| self.stats.responses.load(Ordering::Relaxed) >= n)
    }

    /// The response to `req`, if the behaviour answers it.
    fn respond(&self, req: &v1::PredictRequest) -> Option<v1::PredictResponse> {
        let n = self.stats.requests.fetch_add(1, Ordering::Relaxed);
        let data = (self.behaviour.answer)(req, n)?;
        let spec = &self.behaviour.spec;
        let num_points = spec.spline.as_ref().map_or(0, |s| s.num_control_points);
        self.stats.responses.fetch_add(1, Ordering::Relaxed);
        Some(v1::PredictResponse {
            request_id: req.request_id,
            result: Some(v1::predict_response::Result::ControlPoints(
                v1::ControlPoints {
                    num_points,
                    action_dim: spec.action_dim,
                    data,
                },
            )),
            model_version: spec.model_version.clone(),
            timings: None,
            stream_ending: false,
            advised_interval_ms: self.behaviour.advise.as_ref().map_or(0, |a| a(n)),
        })
    }
}

type ResponseStream =
    Pin<Box<dyn Stream<Item = Result<v1::PredictResponse, Status>> + Send + 'static>>;

/// Replies a stream may have queued.
const STREAM_BUFFER: usize = 4;

#[tonic::async_trait]
impl PolicyService for FakeService {
    async fn get_policy_spec(
        &self,
        _req: Request<v1::GetPolicySpecRequest>,
    ) -> Result<Response<v1::PolicySpec>, Status> {
        self.stats.spec_calls.fetch_add(1, Ordering::Relaxed);
        Ok(Response::new(self.behaviour.spec.clone()))
    }

    async fn predict(
        &self,
        req: Request<v1::PredictRequest>,
    ) -> Result<Response<v1::PredictResponse>, Status> {
        self.respond(&req.into_inner())
            .map(Response::new)
            .ok_or_else(|| Status::unavailable("the fake server does not answer"))
    }

    type StreamPredictStream = ResponseStream;

    async fn stream_predict(
        &self,
        req: Request<Streaming<v1::PredictRequest>>,
    ) -> Result<Response<Self::StreamPredictStream>, Status> {
        self.stats.streams.fetch_add(1, Ordering::Relaxed);
        if self.dead() {
            return Err(Status::unavailable("the fake server is down"));
        }
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(STREAM_BUFFER);
        if self.behaviour.headers_with_first_reply {
            // Like grpc-python: nothing, headers included, goes out before the first reply.
            let first = inbound
                .message()
                .await?
                .ok_or_else(|| Status::cancelled("stream closed before its first request"))?;
            if let Some(reply) = self.respond(&first) {
                let _ = tx.send(Ok(reply)).await;
            }
        }
        let this = self.clone();
        tokio::spawn(async move {
            while let Ok(Some(req)) = inbound.message().await {
                if this.dead() {
                    let _ = tx
                        .send(Err(Status::unavailable("the fake server died")))
                        .await;
                    return;
                }
                if let Some(reply) = this.respond(&req)
                    && tx.send(Ok(reply)).await.is_err()
                {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }
}
