//! One budget for the bytes of request messages the server holds before they are whole, so that
//! peers sending messages they never finish cannot make the server hold unbounded memory.
//!
//! tonic reads a request body as it arrives and keeps a message's bytes until its last one comes;
//! a peer that sends all but the last byte of many large messages keeps all of them in memory.
//! [`BudgetedBody`] wraps every request body: each DATA frame's bytes are charged, before tonic
//! sees them, to the connection's share ([`crate::edge::connections::ConnEntry`]) and to the one global
//! [`BodyBudget`]; the bytes of a message are given back as soon as its last byte has passed
//! (and all at once when the body ends or is dropped). [`Framing`] follows the gRPC length
//! prefixes to know which bytes belong to an unfinished message.
//!
//! A frame that does not fit waits (the body is not read meanwhile, so HTTP/2 flow control stops
//! the peer after one window) for at most [`BUDGET_WAIT`]; then the call is refused with
//! RESOURCE_EXHAUSTED, audited and counted as `body_budget`.
//!
//! What the server holds of unfinished request messages is therefore at most the global budget,
//! and one connection at most its share of it (so one peer cannot take all of it), plus what
//! HTTP/2 buffers unread: at most one connection window per connection.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use http_body::Frame;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::codegen::Bytes;

use crate::edge::audit::Audit;
use crate::edge::connections::conn_info;
use crate::edge::limits::ClientHandle;
use crate::labels::RejectReason;

/// Longest a request frame waits for room in the budget before its call is refused.
pub const BUDGET_WAIT: Duration = Duration::from_secs(2);
/// Bytes of the gRPC message prefix: a compression flag and a big-endian 32-bit length.
pub const GRPC_PREFIX_BYTES: usize = 5;
/// Smallest share of the budget one connection gets (room for many HTTP/2 frames of 16 KiB).
pub const MIN_CONNECTION_SHARE_BYTES: usize = 1 << 20;
/// Whole messages of the largest size one connection may have unfinished at once: its share of
/// the budget is this many times `max_message_bytes` (at least [`MIN_CONNECTION_SHARE_BYTES`]).
pub const CONNECTION_SHARE_MESSAGES: usize = 2;
/// What a refused call's status says.
const REFUSED_MESSAGE: &str = "request bytes in flight over the server's budget \
(--max-body-bytes-in-flight) or this connection's share of it";

/// One connection's share of the budget for messages of at most `max_message_bytes`.
pub fn connection_share_bytes(max_message_bytes: usize) -> usize {
    max_message_bytes
        .saturating_add(GRPC_PREFIX_BYTES)
        .saturating_mul(CONNECTION_SHARE_MESSAGES)
        .max(MIN_CONNECTION_SHARE_BYTES)
}

/// Where a gRPC message stream stands: how many bytes of the current message have arrived.
/// Pure arithmetic on the length prefixes, no I/O.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Framing {
    prefix: [u8; GRPC_PREFIX_BYTES],
    prefix_seen: usize,
    body_len: usize,
    body_seen: usize,
}

impl Framing {
    /// Follows `data`, the next bytes of the body.
    pub fn feed(&mut self, mut data: &[u8]) {
        while !data.is_empty() {
            if self.prefix_seen < GRPC_PREFIX_BYTES {
                let take = (GRPC_PREFIX_BYTES - self.prefix_seen).min(data.len());
                self.prefix[self.prefix_seen..self.prefix_seen + take]
                    .copy_from_slice(&data[..take]);
                self.prefix_seen += take;
                data = &data[take..];
                if self.prefix_seen == GRPC_PREFIX_BYTES {
                    let [_, a, b, c, d] = self.prefix;
                    self.body_len =
                        usize::try_from(u32::from_be_bytes([a, b, c, d])).unwrap_or(usize::MAX);
                    self.body_seen = 0;
                }
            } else {
                let take = (self.body_len - self.body_seen).min(data.len());
                self.body_seen += take;
                data = &data[take..];
            }
            if self.prefix_seen == GRPC_PREFIX_BYTES && self.body_seen == self.body_len {
                *self = Framing::default();
            }
        }
    }

    /// Bytes of the message that has begun but not ended (prefix included); 0 between messages.
    pub fn unfinished_bytes(&self) -> usize {
        self.prefix_seen + self.body_seen
    }
}

/// The global budget: one permit per byte of unfinished request messages, across all
/// connections.
#[derive(Debug)]
pub struct BodyBudget {
    bytes: Arc<Semaphore>,
    total_bytes: usize,
    wait: Duration,
    audit: Arc<Audit>,
}

impl BodyBudget {
    /// A budget of `total_bytes`; frames wait at most `wait` for room; refusals go to `audit`.
    pub fn new(total_bytes: usize, wait: Duration, audit: Arc<Audit>) -> Self {
        let total_bytes = total_bytes.min(Semaphore::MAX_PERMITS);
        BodyBudget {
            bytes: Arc::new(Semaphore::new(total_bytes)),
            total_bytes,
            wait,
            audit,
        }
    }

    /// Bytes charged now.
    pub fn in_flight_bytes(&self) -> usize {
        self.total_bytes - self.bytes.available_permits()
    }
}

/// Bytes charged to the global budget and, when the request came on a tracked connection, to
/// that connection's share; both are given back when it drops.
#[derive(Debug)]
struct Charge {
    global: OwnedSemaphorePermit,
    connection: Option<OwnedSemaphorePermit>,
}

impl Charge {
    fn bytes(&self) -> usize {
        self.global.num_permits()
    }

    fn merge(&mut self, other: Charge) {
        self.global.merge(other.global);
        match (&mut self.connection, other.connection) {
            (Some(mine), Some(theirs)) => mine.merge(theirs),
            (mine @ None, theirs) => *mine = theirs,
            (Some(_), None) => {}
        }
    }

    /// Gives `bytes` back (at most what is held).
    fn release(&mut self, bytes: usize) {
        let bytes = bytes.min(self.bytes());
        drop(self.global.split(bytes));
        if let Some(c) = &mut self.connection {
            drop(c.split(bytes.min(c.num_permits())));
        }
    }
}

fn try_charge(budget: &BodyBudget, share: Option<&Arc<Semaphore>>, bytes: u32) -> Option<Charge> {
    let connection = match share {
        Some(s) => Some(s.clone().try_acquire_many_owned(bytes).ok()?),
        None => None,
    };
    let global = budget.bytes.clone().try_acquire_many_owned(bytes).ok()?;
    Some(Charge { global, connection })
}

/// Waits at most the budget's wait for `bytes` (connection share first, then the global budget).
async fn charge(
    global: Arc<Semaphore>,
    share: Option<Arc<Semaphore>>,
    bytes: u32,
    wait: Duration,
) -> Option<Charge> {
    let acquire = async move {
        let connection = match share {
            Some(s) => Some(s.acquire_many_owned(bytes).await.ok()?),
            None => None,
        };
        let global = global.acquire_many_owned(bytes).await.ok()?;
        Some(Charge { global, connection })
    };
    tokio::time::timeout(wait, acquire).await.ok().flatten()
}

type ChargeFuture = Pin<Box<dyn Future<Output = Option<Charge>> + Send>>;

/// Who a refusal is audited as.
#[derive(Debug, Clone)]
struct Requester {
    peer: Option<std::net::SocketAddr>,
    client: String,
    method: String,
}

/// A request body whose unfinished message bytes are charged to the budget (see the module docs).
pub struct BudgetedBody {
    inner: tonic::body::Body,
    budget: Arc<BodyBudget>,
    share: Option<Arc<Semaphore>>,
    framing: Framing,
    held: Option<Charge>,
    waiting: Option<(Frame<Bytes>, ChargeFuture)>,
    requester: Requester,
    refused: bool,
}

impl std::fmt::Debug for BudgetedBody {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BudgetedBody")
            .field("framing", &self.framing)
            .field("held_bytes", &self.held.as_ref().map_or(0, Charge::bytes))
            .field("waiting", &self.waiting.is_some())
            .finish_non_exhaustive()
    }
}

impl BudgetedBody {
    /// Adds a frame's charge and gives back what belongs to messages that are now whole.
    fn account(&mut self, data: &[u8], charge: Charge) {
        match &mut self.held {
            Some(h) => h.merge(charge),
            None => self.held = Some(charge),
        }
        self.framing.feed(data);
        let keep = self.framing.unfinished_bytes();
        if let Some(h) = &mut self.held {
            let surplus = h.bytes().saturating_sub(keep);
            h.release(surplus);
        }
    }

    fn refuse(&mut self) -> tonic::Status {
        self.refused = true;
        self.held = None;
        let r = &self.requester;
        self.budget
            .audit
            .reject(r.peer, &r.client, RejectReason::BodyBudget, &r.method);
        tonic::Status::resource_exhausted(REFUSED_MESSAGE)
    }
}

impl http_body::Body for BudgetedBody {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        let this = self.get_mut();
        if this.refused {
            return Poll::Ready(None);
        }
        loop {
            if let Some((_, wait)) = &mut this.waiting {
                let Poll::Ready(charged) = wait.as_mut().poll(cx) else {
                    return Poll::Pending;
                };
                let Some((frame, _)) = this.waiting.take() else {
                    return Poll::Ready(None);
                };
                return Poll::Ready(Some(match charged {
                    Some(charge) => {
                        if let Some(data) = frame.data_ref() {
                            this.account(data, charge);
                        }
                        Ok(frame)
                    }
                    None => Err(this.refuse()),
                }));
            }
            let frame = match Pin::new(&mut this.inner).poll_frame(cx) {
                Poll::Pending => return Poll::Pending,
                Poll::Ready(Some(Ok(frame))) => frame,
                Poll::Ready(other) => {
                    // The body ended (or failed): nothing it carried is held any more.
                    this.held = None;
                    return Poll::Ready(other);
                }
            };
            let Some(data) = frame.data_ref().filter(|d| !d.is_empty()) else {
                return Poll::Ready(Some(Ok(frame)));
            };
            // hyper's DATA frames are at most 16 KiB; a larger one can never be charged.
            let Ok(bytes) = u32::try_from(data.len()) else {
                return Poll::Ready(Some(Err(this.refuse())));
            };
            if let Some(charge) = try_charge(&this.budget, this.share.as_ref(), bytes) {
                let data = data.clone();
                this.account(&data, charge);
                return Poll::Ready(Some(Ok(frame)));
            }
            let wait = Box::pin(charge(
                this.budget.bytes.clone(),
                this.share.clone(),
                bytes,
                this.budget.wait,
            ));
            this.waiting = Some((frame, wait));
        }
    }

    fn is_end_stream(&self) -> bool {
        self.refused || (self.waiting.is_none() && self.inner.is_end_stream())
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// The tower layer that wraps every request body in a [`BudgetedBody`].
#[derive(Debug, Clone)]
pub struct BodyBudgetLayer {
    budget: Arc<BodyBudget>,
}

impl BodyBudgetLayer {
    /// Charges every request body to `budget`.
    pub fn new(budget: Arc<BodyBudget>) -> Self {
        BodyBudgetLayer { budget }
    }
}

impl<S> tower::Layer<S> for BodyBudgetLayer {
    type Service = BodyBudgetService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        BodyBudgetService {
            inner,
            budget: self.budget.clone(),
        }
    }
}

/// The service of [`BodyBudgetLayer`].
#[derive(Debug, Clone)]
pub struct BodyBudgetService<S> {
    inner: S,
    budget: Arc<BodyBudget>,
}

impl<S> tower::Service<http::Request<tonic::body::Body>> for BodyBudgetService<S>
where
    S: tower::Service<http::Request<tonic::body::Body>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<tonic::body::Body>) -> Self::Future {
        let conn = conn_info(&req);
        let share = conn.map(|c| c.entry.body_share());
        let peer = conn.and_then(|c| c.tcp.remote_addr());
        let client = req.extensions().get::<ClientHandle>().map_or_else(
            || peer.map_or_else(|| "unknown".to_owned(), |a| format!("ip:{}", a.ip())),
            |h| h.client.to_string(),
        );
        let requester = Requester {
            peer,
            client,
            method: req.uri().path().to_owned(),
        };
        let budget = self.budget.clone();
        let req = req.map(|inner| {
            tonic::body::Body::new(BudgetedBody {
                inner,
                budget,
                share,
                framing: Framing::default(),
                held: None,
                waiting: None,
                requester,
                refused: false,
            })
        });
        self.inner.call(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(len: u32) -> Vec<u8> {
        let mut m = vec![0u8];
        m.extend_from_slice(&len.to_be_bytes());
        m.extend(std::iter::repeat_n(7u8, len as usize));
        m
    }

    #[test]
    fn framing_counts_only_the_unfinished_message_however_the_bytes_are_cut() {
        // Two whole messages, an empty one and 3 bytes into a fourth (prefix 5 + 100 body).
        let mut bytes = message(10);
        bytes.extend(message(0));
        bytes.extend(message(20));
        let fourth = message(100);
        bytes.extend(&fourth[..8]);
        for cut in [1, 2, 3, 5, 7, 16, 1000] {
            let mut f = Framing::default();
            for chunk in bytes.chunks(cut) {
                f.feed(chunk);
            }
            assert_eq!(f.unfinished_bytes(), 8, "chunks of {cut}");
            f.feed(&fourth[8..]);
            assert_eq!(f.unfinished_bytes(), 0, "chunks of {cut}");
        }
        let mut f = Framing::default();
        f.feed(&[0, 0, 0]);
        assert_eq!(f.unfinished_bytes(), 3);
        // A prefix that declares 4 GiB - 1: everything that follows belongs to that message.
        let mut f = Framing::default();
        f.feed(&[0, 0xff, 0xff, 0xff, 0xff, 1, 2]);
        assert_eq!(f.unfinished_bytes(), 7);
    }

    #[test]
    fn a_connection_share_holds_two_of_the_largest_messages() {
        assert_eq!(connection_share_bytes(16 << 20), 2 * ((16 << 20) + 5));
        assert_eq!(connection_share_bytes(100), MIN_CONNECTION_SHARE_BYTES);
        assert_eq!(connection_share_bytes(usize::MAX), usize::MAX);
    }

    /// A body of `chunks`, each one DATA frame.
    fn body_of(chunks: Vec<Vec<u8>>) -> tonic::body::Body {
        let frames = futures::stream::iter(
            chunks
                .into_iter()
                .map(|c| Ok::<_, tonic::Status>(Frame::data(Bytes::from(c)))),
        );
        tonic::body::Body::new(http_body_util_stream(frames))
    }

    /// `http_body::Body` over a stream of frames (the server has no http-body-util).
    fn http_body_util_stream<S>(s: S) -> StreamBody<S> {
        StreamBody(s)
    }

    /// See [`http_body_util_stream`].
    struct StreamBody<S>(S);

    impl<S> http_body::Body for StreamBody<S>
    where
        S: futures::Stream<Item = Result<Frame<Bytes>, tonic::Status>> + Unpin,
    {
        type Data = Bytes;
        type Error = tonic::Status;

        fn poll_frame(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
        ) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
            futures::Stream::poll_next(Pin::new(&mut self.0), cx)
        }
    }

    fn budgeted(
        inner: tonic::body::Body,
        budget: &Arc<BodyBudget>,
        share: Option<Arc<Semaphore>>,
    ) -> BudgetedBody {
        BudgetedBody {
            inner,
            budget: budget.clone(),
            share,
            framing: Framing::default(),
            held: None,
            waiting: None,
            requester: Requester {
                peer: None,
                client: "ip:127.0.0.1".into(),
                method: "/test".into(),
            },
            refused: false,
        }
    }

    async fn next(b: &mut BudgetedBody) -> Option<Result<Frame<Bytes>, tonic::Status>> {
        std::future::poll_fn(|cx| http_body::Body::poll_frame(Pin::new(&mut *b), cx)).await
    }

    fn budget(total: usize, wait: Duration) -> (Arc<BodyBudget>, Arc<crate::metrics::Metrics>) {
        let metrics = Arc::new(crate::metrics::Metrics::new());
        let audit = Arc::new(Audit::new(metrics.clone()));
        (Arc::new(BodyBudget::new(total, wait, audit)), metrics)
    }

    #[tokio::test]
    async fn unfinished_bytes_stay_charged_and_whole_messages_are_given_back() {
        let (budget, _) = budget(1000, BUDGET_WAIT);
        let share = Arc::new(Semaphore::new(500));
        let m = message(200); // 205 bytes
        let mut b = budgeted(
            body_of(vec![
                m[..100].to_vec(),
                m[100..].to_vec(),
                message(300)[..50].to_vec(),
            ]),
            &budget,
            Some(share.clone()),
        );
        next(&mut b).await.unwrap().unwrap();
        assert_eq!(budget.in_flight_bytes(), 100);
        assert_eq!(share.available_permits(), 400);
        next(&mut b).await.unwrap().unwrap();
        assert_eq!(budget.in_flight_bytes(), 0, "a whole message is given back");
        assert_eq!(share.available_permits(), 500);
        next(&mut b).await.unwrap().unwrap();
        assert_eq!(budget.in_flight_bytes(), 50);
        assert_eq!(share.available_permits(), 450);
        drop(b);
        assert_eq!(
            budget.in_flight_bytes(),
            0,
            "a dropped body gives everything back"
        );
        assert_eq!(share.available_permits(), 500);
    }

    #[tokio::test(start_paused = true)]
    async fn a_frame_over_the_budget_waits_then_is_refused_and_audited() {
        let (budget, metrics) = budget(100, Duration::from_secs(2));
        let m = message(150);
        let mut b = budgeted(
            body_of(vec![m[..80].to_vec(), m[80..].to_vec()]),
            &budget,
            None,
        );
        next(&mut b).await.unwrap().unwrap();
        assert_eq!(budget.in_flight_bytes(), 80);
        // 75 more bytes do not fit in the 20 left: the frame waits 2 s (paused clock), then the
        // call is refused and the body ends.
        let status = next(&mut b).await.unwrap().unwrap_err();
        assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
        assert!(status.message().contains("--max-body-bytes-in-flight"));
        assert!(next(&mut b).await.is_none());
        assert_eq!(budget.in_flight_bytes(), 0);
        let text = metrics.encode(abp_metrics_http::Format::OpenMetrics);
        assert!(
            text.contains("abp_rejected_total{reason=\"body_budget\"} 1"),
            "{text}"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_waiting_frame_goes_on_when_another_body_gives_bytes_back() {
        let (budget, _) = budget(100, Duration::from_secs(2));
        let hog = message(150);
        let mut a = budgeted(body_of(vec![hog[..90].to_vec()]), &budget, None);
        next(&mut a).await.unwrap().unwrap();
        let mut b = budgeted(body_of(vec![message(40)]), &budget, None);
        let waiting = tokio::spawn(async move { next(&mut b).await.map(|r| r.is_ok()) });
        tokio::time::sleep(Duration::from_secs(1)).await;
        assert!(!waiting.is_finished());
        drop(a);
        assert_eq!(waiting.await.unwrap(), Some(true));
        assert_eq!(budget.in_flight_bytes(), 0);
    }

    #[tokio::test(start_paused = true)]
    async fn one_connection_cannot_take_more_than_its_share() {
        let (budget, _) = budget(1000, Duration::from_secs(2));
        let share = Arc::new(Semaphore::new(100));
        let m = message(500);
        let mut b = budgeted(
            body_of(vec![m[..100].to_vec(), m[100..110].to_vec()]),
            &budget,
            Some(share),
        );
        next(&mut b).await.unwrap().unwrap();
        let status = next(&mut b).await.unwrap().unwrap_err();
        assert_eq!(status.code(), tonic::Code::ResourceExhausted);
        assert_eq!(budget.in_flight_bytes(), 0);
    }
}
