//! The gRPC `PolicyService`: a thin adapter from wire messages to validation and the batcher.
//!
//! `Predict` answers with a gRPC status on refusal. `StreamPredict` answers every request in order
//! (a bounded number of them in flight per stream) and puts refusals in-band, so one bad request
//! does not end a robot's session. On shutdown, streams stop reading, answer what is in flight and
//! end with UNAVAILABLE so clients reconnect elsewhere. With a maximum connection age
//! (`crate::edge::age`), a stream past its connection's deadline flags its responses
//! `stream_ending` and ends cleanly after the grace; `GetPolicySpec` reports the open streams so
//! that a moving client can pick the least-loaded replica. Under load each stream response carries
//! the chunk interval the batcher's pacing advises (`crate::pacing`).

use std::pin::Pin;
use std::sync::Arc;

use abp_proto::ApiError;
use abp_proto::convert::error_response;
use abp_proto::domain::{Chunk, ImageEncoding, Observation, PolicySpec};
use abp_proto::v1;
use abp_proto::v1::policy_service_server::PolicyService;
use futures::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::transport::server::TlsConnectInfo;
use tonic::{Request, Response, Status, Streaming};

use crate::batcher::Batcher;
use crate::edge::age::{ConnectionAge, StreamDeadline, age_limited};
use crate::edge::audit::decode_refusal;
use crate::edge::connections::ConnInfo;
use crate::edge::limits::ClientHandle;
use crate::labels::{PREDICT, STREAM_PREDICT as STREAM};
use crate::metrics::Metrics;
use crate::ranges::InputRanges;
use crate::validate::validate;

/// Requests of one stream that may be in the model at once; more wait unread in the stream
/// (gRPC flow control pushes back on the client).
pub const MAX_IN_FLIGHT_PER_STREAM: usize = 4;
/// gRPC path of `StreamPredict`, as the audit lines name methods.
const STREAM_PATH: &str = "/abpolicy.v1.PolicyService/StreamPredict";

/// The service state shared by every call.
#[derive(Clone)]
pub struct PolicyServiceImpl {
    spec: Arc<PolicySpec>,
    wire_spec: Arc<v1::PolicySpec>,
    ranges: Arc<InputRanges>,
    batcher: Arc<Batcher>,
    metrics: Arc<Metrics>,
    shutdown: CancellationToken,
    /// One permit per request whose JPEG images may decode at once: the decodes run on blocking
    /// threads, and the rest wait here (asynchronously) instead of piling up threads.
    decode_permits: Arc<tokio::sync::Semaphore>,
    /// Maximum connection age of the streams; `None`: they live as long as the client wants.
    age: Option<ConnectionAge>,
}

impl PolicyServiceImpl {
    /// A service answering for `spec` through `batcher`, refusing inputs outside `ranges`;
    /// `shutdown` ends the streams; at most `decode_threads` requests decode JPEG images at once.
    pub fn new(
        spec: PolicySpec,
        ranges: InputRanges,
        batcher: Arc<Batcher>,
        metrics: Arc<Metrics>,
        shutdown: CancellationToken,
        decode_threads: usize,
    ) -> Self {
        let wire_spec = Arc::new(v1::PolicySpec::from(&spec));
        PolicyServiceImpl {
            spec: Arc::new(spec),
            wire_spec,
            ranges: Arc::new(ranges),
            batcher,
            metrics,
            shutdown,
            decode_permits: Arc::new(tokio::sync::Semaphore::new(decode_threads.max(1))),
            age: None,
        }
    }

    /// The service with `age` applied to every `StreamPredict` stream (see `crate::edge::age`).
    #[must_use]
    pub fn with_connection_age(mut self, age: Option<ConnectionAge>) -> Self {
        self.age = age;
        self
    }

    /// The deadline of a stream on the connection `req` came on (accepted now when unknown, as for a
    /// server on a listener of its own that tracks no connections).
    fn stream_deadline<T>(&self, req: &Request<T>) -> Option<StreamDeadline> {
        let age = self.age?;
        let ext = req.extensions();
        let accepted = ext
            .get::<ConnInfo>()
            .or_else(|| {
                ext.get::<TlsConnectInfo<ConnInfo>>()
                    .map(TlsConnectInfo::get_ref)
            })
            .map_or_else(std::time::Instant::now, |c| c.entry.accepted_at());
        Some(age.deadline(accepted, rand::random::<f64>()))
    }

    /// Validates and runs one request.
    async fn answer(&self, req: v1::PredictRequest) -> Result<Chunk, ApiError> {
        if self.shutdown.is_cancelled() {
            return Err(ApiError::Unavailable("server is shutting down".into()));
        }
        let obs = Observation::try_from(req)?;
        // JPEG decoding is real work: keep it off the async threads, on a bounded number of
        // blocking threads.
        let valid = if obs.images.iter().any(|i| i.encoding == ImageEncoding::Jpeg) {
            let permit = Arc::clone(&self.decode_permits)
                .acquire_owned()
                .await
                .map_err(|_| ApiError::Unavailable("server is shutting down".into()))?;
            let spec = self.spec.clone();
            tokio::task::spawn_blocking(move || {
                let _permit = permit;
                validate(obs, &spec)
            })
            .await
            .map_err(|e| ApiError::Internal(format!("validation task: {e}")))??
        } else {
            validate(obs, &self.spec)?
        };
        // Before batching: an absurd value must not reach the model beside other robots' requests.
        self.ranges.check(&valid)?;
        self.batcher.predict(valid).await
    }
}

/// Keeps the in-flight streams gauge right however a stream ends.
struct StreamGuard(Arc<Metrics>);

impl StreamGuard {
    fn new(metrics: Arc<Metrics>) -> Self {
        metrics.streams_in_flight.inc();
        StreamGuard(metrics)
    }
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.streams_in_flight.dec();
    }
}

type ResponseStream =
    Pin<Box<dyn Stream<Item = Result<v1::PredictResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl PolicyService for PolicyServiceImpl {
    async fn get_policy_spec(
        &self,
        _req: Request<v1::GetPolicySpecRequest>,
    ) -> Result<Response<v1::PolicySpec>, Status> {
        let mut spec = (*self.wire_spec).clone();
        spec.open_streams =
            Some(u32::try_from(self.metrics.streams_in_flight.get().max(0)).unwrap_or(u32::MAX));
        Ok(Response::new(spec))
    }

    async fn predict(
        &self,
        req: Request<v1::PredictRequest>,
    ) -> Result<Response<v1::PredictResponse>, Status> {
        self.metrics.request(PREDICT);
        match self.answer(req.into_inner()).await {
            Ok(chunk) => Ok(Response::new(chunk.into())),
            Err(e) => {
                self.metrics.error(PREDICT, e.code());
                Err(e.into())
            }
        }
    }

    type StreamPredictStream = ResponseStream;

    async fn stream_predict(
        &self,
        req: Request<Streaming<v1::PredictRequest>>,
    ) -> Result<Response<Self::StreamPredictStream>, Status> {
        let guard = Arc::new(StreamGuard::new(self.metrics.clone()));
        let deadline = self.stream_deadline(&req);
        // Set by the limits layer (`crate::edge::limits`): each message is charged to the client's request rate.
        let client = req.extensions().get::<ClientHandle>().cloned();
        let this = self.clone();
        let stop = self.shutdown.clone();
        // The age's cut: no request is read past the deadline plus the grace (`edge::age`).
        let cut = CancellationToken::new();
        let answers = req
            .into_inner()
            .take_until(stop.clone().cancelled_owned())
            .take_until(cut.clone().cancelled_owned())
            .map(move |item| {
                let this = this.clone();
                let _guard = guard.clone();
                let client = client.clone();
                async move {
                    // An oversized or undecodable message ends this stream; audit and count it
                    // (the unary path is counted by the limits layer).
                    let req = item.inspect_err(|status| {
                        if let (Some(c), Some(reason)) = (&client, decode_refusal(status)) {
                            c.reject(reason, STREAM_PATH);
                        }
                    })?;
                    let id = req.request_id;
                    this.metrics.request(STREAM);
                    if let Some(c) = &client
                        && c.try_message(STREAM_PATH).is_err()
                    {
                        let e = ApiError::ResourceExhausted(
                            "request rate over this client's limit (--max-requests-per-second-per-client)"
                                .into(),
                        );
                        this.metrics.error(STREAM, e.code());
                        return Ok(error_response(id, &this.spec.model_version, &e));
                    }
                    Ok(match this.answer(req).await {
                        Ok(chunk) => {
                            let mut response = v1::PredictResponse::from(chunk);
                            // Read as the chunk is answered: the advice for the stream's next request.
                            response.advised_interval_ms = this.batcher.advised_interval_ms();
                            response
                        }
                        Err(e) => {
                            this.metrics.error(STREAM, e.code());
                            error_response(id, &this.spec.model_version, &e)
                        }
                    })
                }
            })
            .buffered(MAX_IN_FLIGHT_PER_STREAM);
        let answers: ResponseStream = match deadline {
            Some(d) => Box::pin(age_limited(answers, d, cut)),
            None => Box::pin(answers),
        };
        let farewell = futures::stream::once(async move { stop.is_cancelled() }).filter_map(
            |stopped| async move {
                stopped.then(|| Err(Status::unavailable("server is shutting down")))
            },
        );
        Ok(Response::new(Box::pin(answers.chain(farewell))))
    }
}
