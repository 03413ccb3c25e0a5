//! The gRPC edge: everything between a TCP connection and the service, one job a module.
//!
//! - [`tls`]: TLS and mutual TLS material from PEM files ([`load_tls`]).
//! - [`auth`]: bearer tokens ([`TokenStore`]: SHA-256 digests, constant-time lookup) and
//!   [`AuthLayer`], which names the [`auth::Caller`] or refuses with UNAUTHENTICATED.
//! - [`limits`]: per-client open calls and request rate ([`ClientLimits`]) and [`LimitLayer`],
//!   which refuses with RESOURCE_EXHAUSTED and hands a [`limits::ClientHandle`] to the service.
//! - [`audit`]: the `audit` tracing target and `abp_rejected_total{reason}`, the one place every
//!   refusal (of a call, a message or a connection) is recorded ([`Audit`]).
//! - [`connections`]: the gRPC port's accept loop, connection table, caps, eviction and idle reap.
//! - [`age`]: the maximum connection age ([`ConnectionAge`]): the jittered deadline at which a
//!   stream is told to move to another replica, and the grace after which it ends.
//! - [`files`]: bounded reads of the edge's files and [`SecurityError`].
//!
//! Imports run one way: `audit` over `crate::metrics` and `crate::labels`; `connections` over
//! `audit`; `auth` and `limits` over both; [`layers`] here stacks them for `crate::app`.

pub mod age;
pub mod audit;
pub mod auth;
pub mod connections;
pub mod files;
pub mod limits;
pub mod tls;

use std::sync::Arc;

pub use age::ConnectionAge;
pub use audit::Audit;
pub use auth::{AuthLayer, TokenStore};
pub use files::SecurityError;
pub use limits::{ClientLimits, LimitLayer};
pub use tls::load_tls;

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
        .layer(AuthLayer::new(tokens, audit.clone()))
        .layer(LimitLayer::new(limits, audit))
}
