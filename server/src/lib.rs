//! ABPolicy gRPC policy server: serves B-spline control points sampled by flow matching from an
//! ONNX model package, batching the requests of many robots together.
//!
//! Layout (request path top to bottom):
//! - [`config`]: one `Settings` struct from defaults < TOML file < `ABP_SERVER_*` < flags (`abp-config`),
//!   checked into the `ServerConfig` the rest runs with.
//! - [`app`]: wiring and the one shutdown path (`prepare`, then `serve`).
//! - [`edge`]: the gRPC edge, one job a module: TLS material, bearer tokens, per-client limits
//!   (tower layers), audit lines, and the port's accept loop (connection caps, eviction, idle
//!   timeout).
//! - [`body_budget`]: one budget for the bytes of unfinished request messages (a tower layer).
//! - [`service`]: the tonic `PolicyService` adapter (unary and streaming, in-band errors on streams).
//! - [`validate`]: checks an observation against the served spec; decodes JPEG and RGB8 images.
//! - [`ranges`]: plausible input and output ranges from the package's statistics (batch isolation).
//! - [`batcher`]: bounded queue, batch gathering across streams, worker OS threads, admission control.
//! - [`pacing`]: the chunk interval each stream can be served at under load, from what the batcher
//!   measures (`PredictResponse.advised_interval_ms`).
//! - [`engine`]: one worker's ONNX sessions, the graph checks against `policy.json`, the batch run.
//! - [`sampler`]: Euler flow sampling, seeded noise and min-max normalization (pure functions).
//! - [`package`]: model package loading and `policy.json` checks.
//! - [`runtime`]: loading ONNX Runtime and building sessions on CPU, CUDA or TensorRT.
//! - [`metrics`]: Prometheus metrics, served by the bounded endpoint of `abp_metrics_http`.
//! - [`labels`]: every label value the metrics carry, declared once.
//!
//! Imports run one way, top to bottom: `app` over `service` and `edge`, `service` over the
//! batcher and the edge, the batcher over `pacing`, the edge over `metrics`, `metrics` over `labels`.

pub mod app;
pub mod batcher;
pub mod body_budget;
pub mod config;
pub mod edge;
pub mod engine;
pub mod labels;
pub mod metrics;
pub mod pacing;
pub mod package;
pub mod ranges;
pub mod runtime;
pub mod sampler;
pub mod service;
pub mod validate;
