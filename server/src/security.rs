//! Security at the gRPC edge: TLS material, bearer tokens, per-client limits and the audit log.
//!
//! - [`load_tls`] reads the PEM files into tonic's rustls [`ServerTlsConfig`] (mutual TLS with a
//!   client CA: a client certificate is required).
//! - [`TokenStore`] holds the SHA-256 digests of the tokens in `--auth-tokens` and finds the one a
//!   request presents in constant time, so neither the token nor its position leaks through timing.
//! - [`ClientLimits`] keeps one record per client (open calls, a request [`TokenBucket`]).
//! - [`layers`] is the `tower::ServiceBuilder` stack in front of every service but
//!   `grpc.health.v1.Health` (kubelet probes carry no token): [`AuthLayer`] names the [`Caller`]
//!   (token name, else the mTLS certificate subject, else the peer IP) or refuses with
//!   UNAUTHENTICATED; [`LimitLayer`] refuses with RESOURCE_EXHAUSTED, holds a stream slot for the
//!   life of the response body, and hands a [`ClientHandle`] to the service so each
//!   `StreamPredict` message is charged to the same bucket.
//!
//! Every refusal is one `audit` target line (peer address, client, reason, method) and one count in
//! `abp_rejected_total{reason}`; the token itself is never logged. That includes requests tonic
//! refuses before a handler runs (a message over the size limit, one that does not decode: see
//! [`decode_refusal`]) and connections refused at accept (`crate::connections`).
//! [`LimitLayer`] also holds each call's [`StreamGuard`], so the connection counts as busy (never
//! evicted nor reaped as idle) while a call is open on it.

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;

use sha2::{Digest as _, Sha256};
use subtle::ConstantTimeEq as _;
use tonic::transport::server::TlsConnectInfo;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};

use crate::config::TlsFiles;
use crate::connections::{ConnInfo, StreamGuard};
use crate::metrics::Metrics;

/// Path prefix of the health service, exempt from auth and limits (kubelet probes send no token).
pub const HEALTH_PATH_PREFIX: &str = "/grpc.health.v1.Health/";
/// `tracing` target of the audit lines.
pub const AUDIT_TARGET: &str = "audit";
/// At most one audit line per source and reason in this time; the rest are counted.
pub const AUDIT_INTERVAL: std::time::Duration = std::time::Duration::from_secs(1);
/// Clients remembered before idle records (no open call, full bucket) are dropped.
pub const MAX_TRACKED_CLIENTS: usize = 4096;
/// Hex digits of a token's SHA-256 used as its name when the line has none.
const TOKEN_ID_HEX_DIGITS: usize = 12;
/// Scheme of the `authorization` metadata.
const BEARER_PREFIX: &str = "Bearer ";

/// Rejection reason: no `authorization: Bearer` metadata.
pub const REASON_MISSING_TOKEN: &str = "missing_token";
/// Rejection reason: a token that is not in the file.
pub const REASON_BAD_TOKEN: &str = "bad_token";
/// Rejection reason: the client has `--max-streams-per-client` calls open.
pub const REASON_STREAM_LIMIT: &str = "stream_limit";
/// Rejection reason: the client's request bucket is empty.
pub const REASON_RATE_LIMIT: &str = "rate_limit";
/// Rejection reason: a message over `--max-message-bytes` (unary call or stream message).
pub const REASON_MESSAGE_TOO_LARGE: &str = "message_too_large";
/// Rejection reason: a message that is not valid protobuf (or gRPC framing) for its method.
pub const REASON_DECODE_ERROR: &str = "decode_error";
/// Rejection reason: a new connection while `--max-connections` are open, each with a stream.
pub const REASON_CONNECTION_LIMIT: &str = "connection_limit";
/// Rejection reason: a new connection while its IP has `--max-connections-per-ip` open, each with
/// a stream.
pub const REASON_PER_IP_CONNECTION_LIMIT: &str = "per_ip_connection_limit";
/// Rejection reason: accept failed because the process ran out of file descriptors.
pub const REASON_FD_EXHAUSTED: &str = "fd_exhausted";
/// Rejection reason: a request message waited too long for room in the budget of unfinished
/// request bytes (`--max-body-bytes-in-flight`, or its connection's share; `crate::body_budget`).
pub const REASON_BODY_BUDGET: &str = "body_budget";
/// Every rejection reason, so that `abp_rejected_total` starts at 0 for each (an alert on a rate
/// needs the series to exist before the first rejection).
pub const REJECT_REASONS: [&str; 10] = [
    REASON_MISSING_TOKEN,
    REASON_BAD_TOKEN,
    REASON_STREAM_LIMIT,
    REASON_RATE_LIMIT,
    REASON_MESSAGE_TOO_LARGE,
    REASON_DECODE_ERROR,
    REASON_CONNECTION_LIMIT,
    REASON_PER_IP_CONNECTION_LIMIT,
    REASON_FD_EXHAUSTED,
    REASON_BODY_BUDGET,
];
/// Start of the message of prost's decode errors (tonic maps them to INTERNAL).
const PROTOBUF_DECODE_PREFIX: &str = "failed to decode Protobuf message";
/// Start of the message of tonic's gRPC framing errors while reading a request (INTERNAL).
const FRAMING_ERROR_PREFIX: &str = "protocol error:";

/// Why the security configuration is unusable.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// A file could not be read (missing, not a regular file, over its bound).
    #[error("{what}: {source}")]
    Io {
        /// Which file.
        what: &'static str,
        /// Why, naming the file and the OS cause.
        #[source]
        source: abp_files::FileError,
    },
    /// The token file is malformed.
    #[error("auth tokens {path}: {message}")]
    Tokens {
        /// Its path.
        path: PathBuf,
        /// What is wrong (never the token itself).
        message: String,
    },
    /// rustls refused the key pair or the CA.
    #[error("TLS: {0}")]
    Tls(String),
}

/// Largest TLS certificate, key or CA file read, bytes (1 MiB: a PEM chain is a few KiB).
pub const MAX_TLS_FILE_BYTES: u64 = abp_files::MIB;
/// Largest `--auth-tokens` file read, bytes (1 MiB: thousands of named tokens).
pub const MAX_TOKEN_FILE_BYTES: u64 = abp_files::MIB;

/// The bytes of `path`, a regular file of at most `max_bytes` opened without blocking (a FIFO or a
/// device is refused at once, naming it).
fn read(what: &'static str, path: &Path, max_bytes: u64) -> Result<Vec<u8>, SecurityError> {
    abp_files::read_bounded(path, max_bytes).map_err(|source| SecurityError::Io { what, source })
}

/// Reads the TLS files and checks that rustls accepts them (so a bad key fails at start-up).
pub fn load_tls(files: &TlsFiles) -> Result<ServerTlsConfig, SecurityError> {
    let cert = read("TLS certificate", &files.cert, MAX_TLS_FILE_BYTES)?;
    let key = read("TLS key", &files.key, MAX_TLS_FILE_BYTES)?;
    let mut tls = ServerTlsConfig::new().identity(Identity::from_pem(cert, key));
    if let Some(ca) = &files.client_ca {
        let ca_pem = read("TLS client CA", ca, MAX_TLS_FILE_BYTES)?;
        tls = tls.client_ca_root(Certificate::from_pem(ca_pem));
    }
    tonic::transport::Server::builder()
        .tls_config(tls.clone())
        .map_err(|e| SecurityError::Tls(abp_logging::error_chain(&e)))?;
    Ok(tls)
}

/// The accepted bearer tokens, kept only as SHA-256 digests with their names.
#[derive(Debug, Clone)]
pub struct TokenStore {
    entries: Vec<([u8; 32], Arc<str>)>,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

impl TokenStore {
    /// Reads a token file (see [`TokenStore::parse`]).
    pub fn load(path: &Path) -> Result<Self, SecurityError> {
        let bytes = read("auth tokens", path, MAX_TOKEN_FILE_BYTES)?;
        let text = String::from_utf8(bytes).map_err(|_| SecurityError::Tokens {
            path: path.to_path_buf(),
            message: "not UTF-8".into(),
        })?;
        Self::parse(&text).map_err(|message| SecurityError::Tokens {
            path: path.to_path_buf(),
            message,
        })
    }

    /// One token a line, `name:token` or a bare token (named `sha256:` and the first hex digits of
    /// its digest); blank lines and `#` comments are skipped. Names and tokens must be unique and
    /// at least one token given. Errors name the line, never the token.
    pub fn parse(text: &str) -> Result<Self, String> {
        let mut entries: Vec<([u8; 32], Arc<str>)> = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let (name, token) = match line.split_once(':') {
                Some((n, t)) => (n.trim().to_owned(), t.trim()),
                None => (String::new(), line),
            };
            if token.is_empty() || token.chars().any(char::is_whitespace) {
                return Err(format!(
                    "line {}: a token is one word without spaces",
                    i + 1
                ));
            }
            let d = digest(token);
            let name = if name.is_empty() {
                let hex: String = d.iter().map(|b| format!("{b:02x}")).collect();
                format!("sha256:{}", &hex[..TOKEN_ID_HEX_DIGITS])
            } else {
                name
            };
            if entries.iter().any(|(e, n)| *e == d || **n == *name) {
                return Err(format!("line {}: duplicate token or name {name}", i + 1));
            }
            entries.push((d, name.into()));
        }
        if entries.is_empty() {
            return Err("no tokens (every line is blank or a comment)".into());
        }
        Ok(TokenStore { entries })
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether there are no tokens (never true for a parsed store).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The name of `token`, comparing its digest with every stored digest in constant time.
    pub fn identify(&self, token: &str) -> Option<Arc<str>> {
        let d = digest(token);
        let mut found = None;
        for (stored, name) in &self.entries {
            if bool::from(stored.ct_eq(&d)) {
                found = Some(name.clone());
            }
        }
        found
    }
}

/// A token bucket: `rate_per_s` tokens a second up to `capacity`; starts full.
#[derive(Debug, Clone)]
pub struct TokenBucket {
    rate_per_s: f64,
    capacity: f64,
    tokens: f64,
    last: Instant,
}

impl TokenBucket {
    /// A full bucket refilled at `rate_per_s` holding one second of requests (at least one).
    pub fn new(rate_per_s: f64, now: Instant) -> Self {
        let capacity = rate_per_s.max(1.0);
        TokenBucket {
            rate_per_s,
            capacity,
            tokens: capacity,
            last: now,
        }
    }

    fn refill(&mut self, now: Instant) {
        let dt_s = now.saturating_duration_since(self.last).as_secs_f64();
        self.tokens = (self.tokens + dt_s * self.rate_per_s).min(self.capacity);
        self.last = now;
    }

    /// Takes one token if there is one at `now`.
    pub fn try_take(&mut self, now: Instant) -> bool {
        self.refill(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }

    /// Whether the bucket is full at `now` (the record may be forgotten).
    fn is_full(&mut self, now: Instant) -> bool {
        self.refill(now);
        self.tokens >= self.capacity
    }
}

#[derive(Debug)]
struct ClientRecord {
    open_calls: usize,
    bucket: Option<TokenBucket>,
}

/// Per-client limits: open calls and a request token bucket, one record per client name.
#[derive(Debug)]
pub struct ClientLimits {
    max_streams: Option<usize>,
    max_streams_by_address: Option<usize>,
    rate_per_s: Option<f64>,
    clients: Mutex<HashMap<Arc<str>, ClientRecord>>,
}

/// What a limit check refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitRefusal {
    /// The client has its maximum of calls open.
    Streams,
    /// The client's bucket is empty.
    Rate,
}

impl LimitRefusal {
    /// The audit and metrics reason.
    pub fn reason(self) -> &'static str {
        match self {
            LimitRefusal::Streams => REASON_STREAM_LIMIT,
            LimitRefusal::Rate => REASON_RATE_LIMIT,
        }
    }
}

impl ClientLimits {
    /// Limits of `max_streams` open calls per client named by a token or certificate,
    /// `max_streams_by_address` per client named by its address (`ip:`, or `unknown`), and
    /// `rate_per_s` requests a second per client (`None`: unlimited).
    pub fn new(
        max_streams: Option<usize>,
        max_streams_by_address: Option<usize>,
        rate_per_s: Option<f64>,
    ) -> Self {
        ClientLimits {
            max_streams,
            max_streams_by_address,
            rate_per_s,
            clients: Mutex::new(HashMap::new()),
        }
    }

    fn with_record<T>(&self, client: &Arc<str>, f: impl FnOnce(&mut ClientRecord) -> T) -> T {
        let now = Instant::now();
        let mut clients = self
            .clients
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if clients.len() >= MAX_TRACKED_CLIENTS && !clients.contains_key(client) {
            clients.retain(|_, r| {
                r.open_calls > 0 || r.bucket.as_mut().is_some_and(|b| !b.is_full(now))
            });
        }
        let record = clients
            .entry(client.clone())
            .or_insert_with(|| ClientRecord {
                open_calls: 0,
                bucket: self.rate_per_s.map(|r| TokenBucket::new(r, now)),
            });
        f(record)
    }

    /// Charges one request to `client`'s bucket.
    pub fn try_request(&self, client: &Arc<str>) -> Result<(), LimitRefusal> {
        let now = Instant::now();
        self.with_record(client, |r| match &mut r.bucket {
            Some(b) => b.try_take(now).then_some(()).ok_or(LimitRefusal::Rate),
            None => Ok(()),
        })
    }

    /// Opens a call for `client`: a stream slot (released when the returned guard drops) and one
    /// request from its bucket.
    pub fn open_call(self: &Arc<Self>, client: &Arc<str>) -> Result<CallSlot, LimitRefusal> {
        let now = Instant::now();
        let max = if is_address_name(client) {
            self.max_streams_by_address
        } else {
            self.max_streams
        };
        self.with_record(client, |r| {
            if max.is_some_and(|m| r.open_calls >= m) {
                return Err(LimitRefusal::Streams);
            }
            if let Some(b) = &mut r.bucket
                && !b.try_take(now)
            {
                return Err(LimitRefusal::Rate);
            }
            r.open_calls += 1;
            Ok(())
        })?;
        Ok(CallSlot {
            limits: self.clone(),
            client: client.clone(),
        })
    }

    /// Open calls of `client` now.
    pub fn open_calls(&self, client: &str) -> usize {
        self.clients
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .get(client)
            .map_or(0, |r| r.open_calls)
    }
}

/// Whether a client name is only an address (no token, no certificate named it).
fn is_address_name(client: &str) -> bool {
    client.starts_with("ip:") || client == "unknown"
}

/// One open call of a client; dropping it frees the slot.
#[derive(Debug)]
pub struct CallSlot {
    limits: Arc<ClientLimits>,
    client: Arc<str>,
}

impl Drop for CallSlot {
    fn drop(&mut self) {
        let mut clients = self
            .limits
            .clients
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(r) = clients.get_mut(&self.client) {
            r.open_calls = r.open_calls.saturating_sub(1);
        }
    }
}

/// Who made a call, for the service: charges stream messages to the same limits and audits.
#[derive(Debug, Clone)]
pub struct ClientHandle {
    /// The client's name (`token:NAME`, `cert:SUBJECT` or `ip:ADDR`).
    pub client: Arc<str>,
    /// The peer address, if known.
    pub peer: Option<SocketAddr>,
    limits: Arc<ClientLimits>,
    audit: Arc<Audit>,
}

impl ClientHandle {
    /// Charges one stream message; on refusal audits and counts it.
    pub fn try_message(&self, method: &str) -> Result<(), LimitRefusal> {
        self.limits.try_request(&self.client).inspect_err(|r| {
            self.reject(r.reason(), method);
        })
    }

    /// Audits and counts a refusal of this client.
    pub fn reject(&self, reason: &'static str, method: &str) {
        self.audit.reject(self.peer, &self.client, reason, method);
    }
}

/// Audit lines of one source (peer IP for refused tokens, else the client) and reason: at most one
/// per [`AUDIT_INTERVAL`], so a flood of refusals cannot flood the log.
#[derive(Debug, Clone, Copy)]
struct AuditWindow {
    last_line: Instant,
    suppressed: u64,
}

/// Refusals: every one counted in `abp_rejected_total{reason}`, one `audit` line per source and
/// reason per [`AUDIT_INTERVAL`] carrying how many were not logged since the previous line.
#[derive(Debug)]
pub struct Audit {
    metrics: Arc<Metrics>,
    recent: Mutex<HashMap<(String, &'static str), AuditWindow>>,
}

impl Audit {
    /// An audit log counting into `metrics`.
    pub fn new(metrics: Arc<Metrics>) -> Self {
        Audit {
            metrics,
            recent: Mutex::new(HashMap::new()),
        }
    }

    /// Whether a refusal of `source` for `reason` at `now` gets a line, and if so how many were
    /// suppressed before it.
    fn admit(&self, source: String, reason: &'static str, now: Instant) -> Option<u64> {
        let mut recent = self
            .recent
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if recent.len() >= MAX_TRACKED_CLIENTS {
            recent.retain(|_, w| now.saturating_duration_since(w.last_line) < AUDIT_INTERVAL);
        }
        match recent.get_mut(&(source.clone(), reason)) {
            Some(w) if now.saturating_duration_since(w.last_line) < AUDIT_INTERVAL => {
                w.suppressed += 1;
                None
            }
            Some(w) => {
                let suppressed = w.suppressed;
                *w = AuditWindow {
                    last_line: now,
                    suppressed: 0,
                };
                Some(suppressed)
            }
            None => {
                if recent.len() < MAX_TRACKED_CLIENTS {
                    recent.insert(
                        (source, reason),
                        AuditWindow {
                            last_line: now,
                            suppressed: 0,
                        },
                    );
                }
                Some(0)
            }
        }
    }

    /// Counts a refused request and logs it (rate-limited per source and reason).
    pub fn reject(
        &self,
        peer: Option<SocketAddr>,
        client: &str,
        reason: &'static str,
        method: &str,
    ) {
        self.metrics.reject(reason);
        // A refused token has no trustworthy name: its source is the peer's IP.
        let source = if reason == REASON_MISSING_TOKEN || reason == REASON_BAD_TOKEN {
            peer.map_or_else(|| "unknown".to_owned(), |p| p.ip().to_string())
        } else {
            client.to_owned()
        };
        if let Some(suppressed) = self.admit(source, reason, Instant::now()) {
            let peer = peer.map_or_else(|| "unknown".to_owned(), |p| p.to_string());
            tracing::warn!(
                target: AUDIT_TARGET,
                peer = %peer,
                client,
                reason,
                method,
                suppressed,
                "request rejected"
            );
        }
    }
}

/// Who a call is from: set by [`AuthLayer`], read by [`LimitLayer`].
#[derive(Debug, Clone)]
pub struct Caller {
    /// `token:NAME`, `cert:SUBJECT`, `ip:ADDR` or `unknown`.
    pub client: Arc<str>,
    /// The peer address, if known.
    pub peer: Option<SocketAddr>,
}

/// The layers in front of the gRPC services, outermost first: [`AuthLayer`], then [`LimitLayer`];
/// refusals go to `audit` (shared with the accept loop, so one rate limit covers both).
pub fn layers(
    tokens: Option<TokenStore>,
    limits: Arc<ClientLimits>,
    audit: Arc<Audit>,
) -> tower::ServiceBuilder<
    tower::layer::util::Stack<
        LimitLayer,
        tower::layer::util::Stack<AuthLayer, tower::layer::util::Identity>,
    >,
> {
    tower::ServiceBuilder::new()
        .layer(AuthLayer {
            tokens: tokens.map(Arc::new),
            audit: audit.clone(),
        })
        .layer(LimitLayer { limits, audit })
}

type BoxFuture<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

fn is_exempt<B>(req: &http::Request<B>) -> bool {
    req.uri().path().starts_with(HEALTH_PATH_PREFIX)
}

/// Authentication: names the caller (see the module docs) or refuses with UNAUTHENTICATED.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    tokens: Option<Arc<TokenStore>>,
    audit: Arc<Audit>,
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = AuthService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        AuthService {
            inner,
            layer: self.clone(),
        }
    }
}

/// The service of [`AuthLayer`].
#[derive(Debug, Clone)]
pub struct AuthService<S> {
    inner: S,
    layer: AuthLayer,
}

impl AuthLayer {
    /// The caller of `req`, or the refusal (already audited).
    fn identify<B>(&self, req: &http::Request<B>) -> Result<Caller, tonic::Status> {
        let peer = peer_addr(req);
        let subject = cert_subject(req);
        let Some(tokens) = &self.tokens else {
            let client = match (subject, peer) {
                (Some(s), _) => s.into(),
                (None, Some(a)) => format!("ip:{}", a.ip()).into(),
                (None, None) => "unknown".into(),
            };
            return Ok(Caller { client, peer });
        };
        let presented = req
            .headers()
            .get(http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix(BEARER_PREFIX))
            .map(str::trim);
        let who = subject.as_deref().unwrap_or("-");
        let method = req.uri().path();
        match presented.map(|t| tokens.identify(t)) {
            Some(Some(name)) => Ok(Caller {
                client: format!("token:{name}").into(),
                peer,
            }),
            Some(None) => {
                self.audit.reject(peer, who, REASON_BAD_TOKEN, method);
                Err(tonic::Status::unauthenticated("invalid bearer token"))
            }
            None => {
                self.audit.reject(peer, who, REASON_MISSING_TOKEN, method);
                Err(tonic::Status::unauthenticated(
                    "missing `authorization: Bearer <token>` metadata",
                ))
            }
        }
    }
}

impl<S, B, RB> tower::Service<http::Request<B>> for AuthService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<RB>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
    RB: Default + Send + 'static,
{
    type Response = http::Response<RB>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        // The clone may not be ready; the ready one serves this call (tower's usual swap).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        if !is_exempt(&req) {
            match self.layer.identify(&req) {
                Ok(caller) => {
                    req.extensions_mut().insert(caller);
                }
                Err(status) => return Box::pin(async move { Ok(status.into_http::<RB>()) }),
            }
        }
        Box::pin(inner.call(req))
    }
}

/// Per-client limits: a stream slot held for the life of the response body and one request from
/// the client's bucket; refuses with RESOURCE_EXHAUSTED. Hands a [`ClientHandle`] to the service.
#[derive(Debug, Clone)]
pub struct LimitLayer {
    limits: Arc<ClientLimits>,
    audit: Arc<Audit>,
}

impl<S> tower::Layer<S> for LimitLayer {
    type Service = LimitService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        LimitService {
            inner,
            layer: self.clone(),
        }
    }
}

/// The service of [`LimitLayer`].
#[derive(Debug, Clone)]
pub struct LimitService<S> {
    inner: S,
    layer: LimitLayer,
}

impl<S, B> tower::Service<http::Request<B>> for LimitService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = http::Response<GuardedBody>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        // Every call, health included, keeps its connection busy until its response body ends.
        let stream = conn_info(&req).map(|c| c.entry.open_stream());
        // Set by AuthLayer on every call but health's.
        let caller = req.extensions().get::<Caller>().cloned();
        let peer = peer_addr(&req);
        let audit = self.layer.audit.clone();
        let uri = req.uri().clone();
        let slot = if is_exempt(&req) {
            None
        } else {
            let caller = caller.clone().unwrap_or_else(|| Caller {
                client: "unknown".into(),
                peer,
            });
            let l = &self.layer;
            match l.limits.open_call(&caller.client) {
                Ok(slot) => {
                    req.extensions_mut().insert(ClientHandle {
                        client: caller.client,
                        peer: caller.peer,
                        limits: l.limits.clone(),
                        audit: l.audit.clone(),
                    });
                    Some(slot)
                }
                Err(refused) => {
                    l.audit.reject(
                        caller.peer,
                        &caller.client,
                        refused.reason(),
                        req.uri().path(),
                    );
                    let status = match refused {
                        LimitRefusal::Streams => tonic::Status::resource_exhausted(
                            "too many open calls for this client (--max-streams-per-client)",
                        ),
                        LimitRefusal::Rate => tonic::Status::resource_exhausted(
                            "request rate over this client's limit (--max-requests-per-second-per-client)",
                        ),
                    };
                    return Box::pin(async move { Ok(status.into_http::<GuardedBody>()) });
                }
            }
        };
        Box::pin(async move {
            let resp = inner.call(req).await?;
            // A request tonic refused before the handler ran carries its status here.
            if let Some(reason) = resp
                .extensions()
                .get::<tonic::Status>()
                .and_then(decode_refusal)
            {
                let client = caller.as_ref().map_or_else(
                    || peer.map_or_else(|| "unknown".to_owned(), |a| format!("ip:{}", a.ip())),
                    |c| c.client.to_string(),
                );
                audit.reject(peer, &client, reason, uri.path());
            }
            Ok(resp.map(|body| GuardedBody {
                body,
                _slot: slot,
                _stream: stream,
            }))
        })
    }
}

/// The refusal reason of a status tonic's decoder produced for a request message: OUT_OF_RANGE
/// is a message over the size limit (no handler of ours returns that code), INTERNAL with
/// prost's or tonic's framing message a message that does not decode. `None` for anything else.
pub fn decode_refusal(status: &tonic::Status) -> Option<&'static str> {
    match status.code() {
        tonic::Code::OutOfRange => Some(REASON_MESSAGE_TOO_LARGE),
        tonic::Code::Internal
            if status.message().starts_with(PROTOBUF_DECODE_PREFIX)
                || status.message().starts_with(FRAMING_ERROR_PREFIX) =>
        {
            Some(REASON_DECODE_ERROR)
        }
        _ => None,
    }
}

/// The connection a request came on (set by `crate::connections::TrackedStream`, inside
/// `TlsConnectInfo` on a TLS server).
pub(crate) fn conn_info<B>(req: &http::Request<B>) -> Option<&ConnInfo> {
    let ext = req.extensions();
    ext.get::<ConnInfo>().or_else(|| {
        ext.get::<TlsConnectInfo<ConnInfo>>()
            .map(TlsConnectInfo::get_ref)
    })
}

fn peer_addr<B>(req: &http::Request<B>) -> Option<SocketAddr> {
    conn_info(req).and_then(|c| c.tcp.remote_addr())
}

/// `cert:` and the subject of the client's leaf certificate, if it presented one.
fn cert_subject<B>(req: &http::Request<B>) -> Option<String> {
    let certs = req
        .extensions()
        .get::<TlsConnectInfo<ConnInfo>>()?
        .peer_certs()?;
    let leaf = certs.first()?;
    let (_, cert) = x509_parser::parse_x509_certificate(leaf.as_ref()).ok()?;
    Some(format!("cert:{}", cert.subject()))
}

/// A response body that holds the call's stream slot and its connection's [`StreamGuard`] until
/// the body ends or is dropped.
#[derive(Debug, Default)]
pub struct GuardedBody {
    body: tonic::body::Body,
    _slot: Option<CallSlot>,
    _stream: Option<StreamGuard>,
}

impl http_body::Body for GuardedBody {
    type Data = <tonic::body::Body as http_body::Body>::Data;
    type Error = <tonic::body::Body as http_body::Body>::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

#[cfg(test)]
mod tests {

    use std::time::Duration;

    use super::*;

    #[test]
    fn token_lines_named_bare_and_commented() {
        let store = TokenStore::parse(
            "# robots\nrobot-1:s3cret-a\n\n  s3cret-b  # bare, named by digest\nops : s3cret-c\n",
        )
        .unwrap();
        assert_eq!(store.len(), 3);
        assert_eq!(store.identify("s3cret-a").as_deref(), Some("robot-1"));
        assert_eq!(store.identify("s3cret-c").as_deref(), Some("ops"));
        let bare = store.identify("s3cret-b").unwrap();
        assert!(
            bare.starts_with("sha256:") && bare.len() == 7 + TOKEN_ID_HEX_DIGITS,
            "{bare}"
        );
        assert_eq!(store.identify("s3cret"), None);
        assert_eq!(store.identify(""), None);
    }

    #[test]
    fn bad_token_files_are_refused_without_quoting_the_token() {
        let dup = TokenStore::parse("a:tok-1\nb:tok-1\n").unwrap_err();
        assert!(dup.contains("line 2") && !dup.contains("tok-1"), "{dup}");
        assert!(TokenStore::parse("a:tok-1\na:tok-2\n").is_err());
        assert!(TokenStore::parse("# only a comment\n\n").is_err());
        let spaced = TokenStore::parse("a:two words\n").unwrap_err();
        assert!(
            spaced.contains("line 1") && !spaced.contains("two"),
            "{spaced}"
        );
    }

    #[test]
    fn bucket_holds_one_second_and_refills_at_the_rate() {
        let t0 = Instant::now();
        let mut b = TokenBucket::new(4.0, t0);
        assert_eq!((0..6).filter(|_| b.try_take(t0)).count(), 4);
        assert!(!b.try_take(t0 + Duration::from_millis(200)));
        assert!(b.try_take(t0 + Duration::from_millis(250)));
        assert!(!b.try_take(t0 + Duration::from_millis(250)));
        // A long pause refills to the capacity, not beyond.
        let later = t0 + Duration::from_secs(60);
        assert_eq!((0..10).filter(|_| b.try_take(later)).count(), 4);
        // A slow rate still allows a burst of one.
        let mut slow = TokenBucket::new(0.1, t0);
        assert!(slow.try_take(t0));
        assert!(!slow.try_take(t0 + Duration::from_secs(9)));
        assert!(slow.try_take(t0 + Duration::from_secs(10)));
    }

    #[test]
    fn stream_slots_are_per_client_and_freed_on_drop() {
        let limits = Arc::new(ClientLimits::new(Some(2), Some(2), None));
        let (a, b): (Arc<str>, Arc<str>) = ("token:a".into(), "token:b".into());
        let s1 = limits.open_call(&a).unwrap();
        let _s2 = limits.open_call(&a).unwrap();
        assert_eq!(limits.open_call(&a).unwrap_err(), LimitRefusal::Streams);
        let _b1 = limits.open_call(&b).unwrap();
        assert_eq!(limits.open_calls("token:a"), 2);
        drop(s1);
        assert_eq!(limits.open_calls("token:a"), 1);
        let _s3 = limits.open_call(&a).unwrap();
    }

    #[test]
    fn the_default_stream_limit_holds_named_clients_and_leaves_addresses_to_their_own() {
        // As the server builds it when max_streams_per_client is unset.
        let limits = Arc::new(ClientLimits::new(Some(8), None, None));
        let robot: Arc<str> = "token:robot-1".into();
        let cert: Arc<str> = "cert:CN=robot-2".into();
        let nat: Arc<str> = "ip:10.0.0.7".into();
        for named in [&robot, &cert] {
            let slots: Vec<_> = (0..8).map(|_| limits.open_call(named).unwrap()).collect();
            assert_eq!(limits.open_call(named).unwrap_err(), LimitRefusal::Streams);
            drop(slots);
        }
        // A fleet behind one NAT: 100 robots' streams from one address.
        let fleet: Vec<_> = (0..100).map(|_| limits.open_call(&nat).unwrap()).collect();
        assert_eq!(limits.open_calls("ip:10.0.0.7"), fleet.len());
        // Given explicitly, the limit holds addresses too.
        let strict = Arc::new(ClientLimits::new(Some(2), Some(2), None));
        let _two = (
            strict.open_call(&nat).unwrap(),
            strict.open_call(&nat).unwrap(),
        );
        assert_eq!(strict.open_call(&nat).unwrap_err(), LimitRefusal::Streams);
    }

    #[test]
    fn audit_lines_are_one_per_source_and_reason_per_interval() {
        let audit = Audit::new(Arc::new(Metrics::new()));
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        assert_eq!(audit.admit("1.2.3.4".into(), REASON_BAD_TOKEN, t0), Some(0));
        assert_eq!(
            audit.admit("1.2.3.4".into(), REASON_BAD_TOKEN, t0 + ms(10)),
            None
        );
        assert_eq!(
            audit.admit("1.2.3.4".into(), REASON_BAD_TOKEN, t0 + ms(999)),
            None
        );
        // Another reason or source has its own window.
        assert_eq!(
            audit.admit("1.2.3.4".into(), REASON_MISSING_TOKEN, t0 + ms(20)),
            Some(0)
        );
        assert_eq!(
            audit.admit("5.6.7.8".into(), REASON_BAD_TOKEN, t0 + ms(30)),
            Some(0)
        );
        // After the interval: a line again, saying how many were not logged.
        assert_eq!(
            audit.admit("1.2.3.4".into(), REASON_BAD_TOKEN, t0 + ms(1000)),
            Some(2)
        );
        assert_eq!(
            audit.admit("1.2.3.4".into(), REASON_BAD_TOKEN, t0 + ms(2500)),
            Some(0)
        );
    }

    #[test]
    fn decoder_statuses_are_refusals_and_handler_statuses_are_not() {
        use tonic::Status;
        let too_large = Status::out_of_range(
            "Error, decoded message length too large: found 9 bytes, the limit is: 4 bytes",
        );
        assert_eq!(decode_refusal(&too_large), Some(REASON_MESSAGE_TOO_LARGE));
        let garbage = Status::internal(
            "failed to decode Protobuf message: PredictRequest.request_id: invalid wire type",
        );
        assert_eq!(decode_refusal(&garbage), Some(REASON_DECODE_ERROR));
        let framing =
            Status::internal("protocol error: received message with invalid compression flag: 7");
        assert_eq!(decode_refusal(&framing), Some(REASON_DECODE_ERROR));
        for status in [
            Status::internal("internal: validation task: panicked"),
            Status::invalid_argument("state: expected 56 values"),
            Status::resource_exhausted("overloaded: queue full"),
        ] {
            assert_eq!(decode_refusal(&status), None, "{status:?}");
        }
    }

    #[test]
    fn calls_and_messages_share_the_rate() {
        let limits = Arc::new(ClientLimits::new(None, None, Some(0.01)));
        let a: Arc<str> = "ip:127.0.0.1".into();
        assert!(limits.try_request(&a).is_ok());
        assert_eq!(limits.try_request(&a).unwrap_err(), LimitRefusal::Rate);
        assert_eq!(limits.open_call(&a).unwrap_err(), LimitRefusal::Rate);
    }
}

#[cfg(test)]
mod file_tests {
    use super::*;

    #[test]
    fn token_and_tls_files_that_are_fifos_or_devices_are_refused_at_once_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("tokens");
        abp_files::testing::make_fifo(&fifo).unwrap();
        let path = fifo.clone();
        // std::fs::read of a FIFO waits for a writer: bounded so that the defect fails the test.
        let err = abp_files::testing::within_hang_bound(move || TokenStore::load(&path).map(drop))
            .expect("reading the token file blocked")
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            format!(
                "auth tokens: {} is a FIFO, not a regular file",
                fifo.display()
            )
        );
        let files = TlsFiles {
            cert: PathBuf::from("/dev/zero"),
            key: PathBuf::from("/dev/zero"),
            client_ca: None,
        };
        let err = load_tls(&files).unwrap_err();
        assert_eq!(
            err.to_string(),
            "TLS certificate: /dev/zero is a character device, not a regular file"
        );
        let big = dir.path().join("big-tokens");
        std::fs::File::create(&big)
            .unwrap()
            .set_len(MAX_TOKEN_FILE_BYTES + 1)
            .unwrap();
        let err = TokenStore::load(&big).unwrap_err();
        assert!(
            err.to_string()
                .ends_with("is 1048577 bytes, more than the 1048576 bytes allowed"),
            "{err}"
        );
    }
}
