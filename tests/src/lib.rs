//! End-to-end test harness: runs the real `abp-server` binary on loopback and hands out clients.
//!
//! - [`ServerProcess`] starts `target/<profile>/abp-server` with a model package on
//!   `127.0.0.1:0` (gRPC and metrics), reads the addresses it actually bound from its stdout, waits
//!   until `grpc.health.v1` reports SERVING, and terminates the process when dropped.
//!   It passes `--plaintext` unless the test asks for TLS ([`ServerProcess::start_tls`]).
//!   [`ServerProcess::start_with_fd_limit`] runs it under a `ulimit -n` of the test's choosing.
//! - [`run_to_exit`] runs the binary with arguments that must make it fail, and captures its output
//!   (with `--plaintext` unless the arguments name a transport; [`run_to_exit_exact`] adds nothing).
//! - [`oracle_model_dir`] is the repository's oracle package; [`oracle_control_points`] its closed
//!   form and [`oracle_request`] a random request with the answer it must get.
//!
//! - [`fake_policy`] is a hostile `PolicyService` for client tests (any spec, any answer, headers
//!   withheld, a server that dies mid-run).
//!
//! The tests themselves live in `tests/tests/*.rs`.

pub mod fake_policy;
pub mod oracle_vision;
pub mod proxy;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use abp_proto::v1;
use abp_proto::v1::policy_service_client::PolicyServiceClient;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// How long the server may take from spawn to printing its bound addresses.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
/// How long the server may take from binding to reporting SERVING.
pub const HEALTH_TIMEOUT: Duration = Duration::from_secs(30);
/// Server output lines the harness keeps until a test reads them (bounded: a flood test must not
/// grow the test's memory without limit).
pub const OUTPUT_LINES_KEPT: usize = 65_536;
/// Pause between health probes while waiting for SERVING.
const HEALTH_POLL_INTERVAL: Duration = Duration::from_millis(50);
/// How long [`ServerProcess::terminate`] and `Drop` wait after SIGTERM before SIGKILL.
pub const EXIT_TIMEOUT: Duration = Duration::from_secs(20);
/// Stdout line prefix with which `abp-server` announces its bound gRPC address.
pub const GRPC_ADDR_PREFIX: &str = "abp-server: grpc listening on ";
/// `Accept` header of the harness's scrapes: OpenMetrics, as Prometheus asks for it (the endpoint
/// answers the classic text format to a scrape that does not ask).
pub const OPENMETRICS_ACCEPT: &str = "application/openmetrics-text; version=1.0.0";
/// Stdout line prefix with which `abp-server` announces its bound metrics address.
pub const METRICS_ADDR_PREFIX: &str = "abp-server: metrics listening on ";

/// Why the harness could not bring a server up or talk to it.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    /// The binary is not built.
    #[error("abp-server binary not found at {0}: run `cargo build --workspace --bins` first")]
    MissingBinary(PathBuf),
    /// Spawning, signalling or reading the process failed.
    #[error("abp-server process: {0}")]
    Process(String),
    /// The server exited or stalled before it was ready; carries what it printed.
    #[error("abp-server did not become ready: {reason}\n--- server output ---\n{output}")]
    NotReady {
        /// What went wrong.
        reason: String,
        /// Everything the server printed so far (stdout and stderr).
        output: String,
    },
    /// A gRPC connection could not be made.
    #[error("connecting to abp-server: {0}")]
    Connect(#[from] tonic::transport::Error),
    /// The metrics endpoint did not answer with HTTP 200.
    #[error("metrics endpoint: {0}")]
    Metrics(String),
}

/// Path of the `abp-server` binary built into the same target directory as the running test.
pub fn server_binary() -> Result<PathBuf, HarnessError> {
    workspace_binary("abp-server")
}

/// Path of the workspace binary `name` built into the same target directory as the running test.
///
/// Test executables live in `target/<profile>/deps/`; the binary sits in `target/<profile>/`.
pub fn workspace_binary(name: &str) -> Result<PathBuf, HarnessError> {
    let exe =
        std::env::current_exe().map_err(|e| HarnessError::Process(format!("current_exe: {e}")))?;
    let profile_dir = exe
        .parent()
        .and_then(|deps| {
            if deps.ends_with("deps") {
                deps.parent()
            } else {
                Some(deps)
            }
        })
        .ok_or_else(|| {
            HarnessError::Process(format!("unexpected test executable path {}", exe.display()))
        })?;
    let bin = profile_dir.join(name);
    if bin.is_file() {
        Ok(bin)
    } else {
        Err(HarnessError::MissingBinary(bin))
    }
}

/// The repository's root directory (the workspace).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The oracle model package shipped in `models/oracle`.
pub fn oracle_model_dir() -> PathBuf {
    repo_root().join("models").join("oracle")
}

/// Control points the oracle must serve: `c_i = s + (g - s) * i / (N - 1)`, N x D row-major.
///
/// `newest_state` is the last state row of the request and `goal` the `goal` extra, both raw.
pub fn oracle_control_points(newest_state: &[f32], goal: &[f32], num_points: usize) -> Vec<f32> {
    let last = (num_points.max(2) - 1) as f64;
    let mut out = Vec::with_capacity(num_points * goal.len());
    for i in 0..num_points {
        let frac = i as f64 / last;
        for (s, g) in newest_state.iter().zip(goal) {
            out.push((f64::from(*s) + (f64::from(*g) - f64::from(*s)) * frac) as f32);
        }
    }
    out
}

/// Action dimensions D of the oracle.
pub const ORACLE_DIM: usize = 7;
/// Control points N of the oracle.
pub const ORACLE_POINTS: usize = 8;
/// State history length of the oracle.
pub const ORACLE_HISTORY: usize = 8;
/// Tolerance on served oracle control points (DESIGN.md: exact to 1e-5).
pub const ORACLE_TOLERANCE: f32 = 1e-5;

/// A random oracle request (states and goal uniform in the normalization range [-2, 2], a random
/// seed) and the control points it must be answered with.
pub fn oracle_request(rng: &mut impl rand::Rng, request_id: u64) -> (v1::PredictRequest, Vec<f32>) {
    let state: Vec<f32> = (0..ORACLE_HISTORY * ORACLE_DIM)
        .map(|_| rng.random_range(-2.0..=2.0))
        .collect();
    let goal: Vec<f32> = (0..ORACLE_DIM)
        .map(|_| rng.random_range(-2.0..=2.0))
        .collect();
    let want = oracle_control_points(
        &state[(ORACLE_HISTORY - 1) * ORACLE_DIM..],
        &goal,
        ORACLE_POINTS,
    );
    let req = v1::PredictRequest {
        request_id,
        state,
        images: vec![],
        extras: vec![v1::NamedTensor {
            name: "goal".into(),
            shape: vec![ORACLE_DIM as u32],
            data: goal,
        }],
        seed: Some(rng.random()),
        steps: None,
    };
    (req, want)
}

/// Checks a response carries `request_id` and control points within [`ORACLE_TOLERANCE`] of `want`.
pub fn check_oracle_response(
    resp: &v1::PredictResponse,
    request_id: u64,
    want: &[f32],
) -> Result<(), String> {
    if resp.request_id != request_id {
        return Err(format!(
            "response for request {} where {request_id} was expected",
            resp.request_id
        ));
    }
    let cp = match &resp.result {
        Some(v1::predict_response::Result::ControlPoints(cp)) => cp,
        other => {
            return Err(format!(
                "request {request_id}: expected control points, got {other:?}"
            ));
        }
    };
    if (cp.num_points as usize, cp.action_dim as usize) != (ORACLE_POINTS, ORACLE_DIM)
        || cp.data.len() != want.len()
    {
        return Err(format!(
            "request {request_id}: shape {}x{} with {} values",
            cp.num_points,
            cp.action_dim,
            cp.data.len()
        ));
    }
    for (i, (g, w)) in cp.data.iter().zip(want).enumerate() {
        if (g - w).abs() > ORACLE_TOLERANCE {
            return Err(format!(
                "request {request_id}: control value {i} is {g}, closed form {w}"
            ));
        }
    }
    Ok(())
}

/// What a server run that ended by itself printed.
#[derive(Debug)]
pub struct ExitOutput {
    /// Exit status.
    pub status: ExitStatus,
    /// Standard output.
    pub stdout: String,
    /// Standard error.
    pub stderr: String,
}

impl ExitOutput {
    /// The last non-empty line of stderr: where a start-up failure's one error line must be.
    pub fn error_line(&self) -> &str {
        self.stderr
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("")
    }
}

/// Flags that choose the server's transport; without one the harness adds `--plaintext`.
const TRANSPORT_FLAGS: [&str; 3] = ["--plaintext", "--tls-cert", "--tls-key"];

/// `args` plus `--plaintext` unless they already choose a transport.
fn with_plaintext<'a>(args: &[&'a str]) -> Vec<&'a str> {
    let mut all = args.to_vec();
    if !args.iter().any(|a| TRANSPORT_FLAGS.contains(a)) {
        all.push("--plaintext");
    }
    all
}

/// Runs `abp-server ARGS` with extra environment `envs`, expecting it to exit by itself (a start-up
/// failure); killed after [`STARTUP_TIMEOUT`] if it does not. Adds `--plaintext` unless `args`
/// choose a transport, so the failure under test is not the missing-TLS refusal.
pub fn run_to_exit(args: &[&str], envs: &[(&str, &str)]) -> Result<ExitOutput, HarnessError> {
    run_to_exit_exact(&with_plaintext(args), envs)
}

/// [`run_to_exit`] with exactly `args` (no `--plaintext` added).
pub fn run_to_exit_exact(args: &[&str], envs: &[(&str, &str)]) -> Result<ExitOutput, HarnessError> {
    let bin = server_binary()?;
    let mut child = Command::new(&bin)
        .args(args)
        .envs(envs.iter().copied())
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| HarnessError::Process(format!("spawn {}: {e}", bin.display())))?;
    // One message per stream: stdout and stderr, each read whole.
    let (tx, rx) = mpsc::sync_channel(2);
    let (out_tx, err_tx) = (tx.clone(), tx);
    let stdout = child.stdout.take();
    let stderr = child.stderr.take();
    let read_all =
        |src: Option<Box<dyn Read + Send>>, tx: mpsc::SyncSender<(bool, String)>, is_out: bool| {
            std::thread::spawn(move || {
                let mut text = String::new();
                if let Some(mut s) = src {
                    let _ = s.read_to_string(&mut text);
                }
                let _ = tx.send((is_out, text));
            })
        };
    read_all(
        stdout.map(|s| Box::new(s) as Box<dyn Read + Send>),
        out_tx,
        true,
    );
    read_all(
        stderr.map(|s| Box::new(s) as Box<dyn Read + Send>),
        err_tx,
        false,
    );
    let deadline = Instant::now() + STARTUP_TIMEOUT;
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status,
            Ok(None) if Instant::now() < deadline => std::thread::sleep(HEALTH_POLL_INTERVAL),
            Ok(None) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(HarnessError::Process(format!(
                    "still running after {STARTUP_TIMEOUT:?}"
                )));
            }
            Err(e) => return Err(HarnessError::Process(format!("wait: {e}"))),
        }
    };
    let (mut out, mut err) = (String::new(), String::new());
    for _ in 0..2 {
        match rx.recv_timeout(EXIT_TIMEOUT) {
            Ok((true, text)) => out = text,
            Ok((false, text)) => err = text,
            Err(_) => break,
        }
    }
    Ok(ExitOutput {
        status,
        stdout: out,
        stderr: err,
    })
}

/// A running `abp-server` process; SIGTERM then SIGKILL when dropped.
pub struct ServerProcess {
    child: Option<Child>,
    grpc_addr: SocketAddr,
    metrics_addr: SocketAddr,
    output: mpsc::Receiver<String>,
    captured: Vec<String>,
    tls: Option<ClientTlsConfig>,
}

impl ServerProcess {
    /// Starts the server on `model_dir` with loopback ports chosen by the OS and waits for SERVING.
    ///
    /// `extra_args` go after the harness's own (`--model`, `--listen`, `--metrics`, and
    /// `--plaintext` unless they choose a transport), so a test can add e.g.
    /// `["--max-batch", "16", "--max-wait-ms", "5"]`.
    pub async fn start(model_dir: &Path, extra_args: &[&str]) -> Result<Self, HarnessError> {
        Self::launch(model_dir, &with_plaintext(extra_args), None, None).await
    }

    /// [`ServerProcess::start`] with the gRPC port at `listen` (a test that brings a replica up at
    /// an address a client pool already names, or restarts one where it was).
    pub async fn start_at(
        model_dir: &Path,
        listen: SocketAddr,
        extra_args: &[&str],
    ) -> Result<Self, HarnessError> {
        let listen = listen.to_string();
        let args = [&["--listen", listen.as_str()][..], extra_args].concat();
        Self::launch(model_dir, &with_plaintext(&args), None, None).await
    }

    /// Starts a TLS server (`extra_args` carry `--tls-cert`, `--tls-key`, ...) and waits for
    /// SERVING over TLS; `client_tls` (the CA to trust, a client identity for mutual TLS) is used
    /// for the health probe and every channel [`ServerProcess::channel`] makes.
    pub async fn start_tls(
        model_dir: &Path,
        extra_args: &[&str],
        client_tls: ClientTlsConfig,
    ) -> Result<Self, HarnessError> {
        Self::launch(model_dir, extra_args, Some(client_tls), None).await
    }

    /// [`ServerProcess::start`] (plaintext) or [`ServerProcess::start_tls`] (with `client_tls`),
    /// with the server's file-descriptor limit (`ulimit -n`, soft and hard) set to `fd_limit`
    /// through `bash`, for tests that exhaust descriptors.
    pub async fn start_with_fd_limit(
        model_dir: &Path,
        extra_args: &[&str],
        client_tls: Option<ClientTlsConfig>,
        fd_limit: u64,
    ) -> Result<Self, HarnessError> {
        let args = match client_tls {
            Some(_) => extra_args.to_vec(),
            None => with_plaintext(extra_args),
        };
        Self::launch(model_dir, &args, client_tls, Some(fd_limit)).await
    }

    async fn launch(
        model_dir: &Path,
        extra_args: &[&str],
        tls: Option<ClientTlsConfig>,
        fd_limit: Option<u64>,
    ) -> Result<Self, HarnessError> {
        let bin = server_binary()?;
        let mut cmd = match fd_limit {
            None => Command::new(&bin),
            Some(n) => {
                // `exec` keeps the pid: signals and `pid()` reach the server itself.
                let mut c = Command::new("bash");
                c.arg("-c")
                    .arg(format!("ulimit -n {n} && exec \"$0\" \"$@\""))
                    .arg(&bin);
                c
            }
        };
        // A `--listen` of the caller's replaces the harness's own (flags may not repeat).
        let listen = if extra_args.contains(&"--listen") {
            &[][..]
        } else {
            &["--listen", "127.0.0.1:0"][..]
        };
        cmd.arg("--model")
            .arg(model_dir)
            .args(listen)
            .args(["--metrics", "127.0.0.1:0"])
            .args(extra_args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if std::env::var_os("RUST_LOG").is_none() {
            cmd.env("RUST_LOG", "warn");
        }
        let mut child = cmd
            .spawn()
            .map_err(|e| HarnessError::Process(format!("spawn {}: {e}", bin.display())))?;
        let (tx, rx) = mpsc::sync_channel(OUTPUT_LINES_KEPT);
        if let Some(stdout) = child.stdout.take() {
            spawn_line_reader(stdout, tx.clone());
        }
        if let Some(stderr) = child.stderr.take() {
            spawn_line_reader(stderr, tx);
        }
        let mut server = ServerProcess {
            child: Some(child),
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            metrics_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            output: rx,
            captured: Vec::new(),
            tls,
        };
        server.read_addresses()?;
        server.wait_serving().await?;
        Ok(server)
    }

    /// Reads the server's output until both bound addresses were announced.
    fn read_addresses(&mut self) -> Result<(), HarnessError> {
        let deadline = Instant::now() + STARTUP_TIMEOUT;
        let (mut grpc, mut metrics) = (None, None);
        while grpc.is_none() || metrics.is_none() {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.output.recv_timeout(left) {
                Ok(line) => {
                    if let Some(a) = line.strip_prefix(GRPC_ADDR_PREFIX) {
                        grpc = a.trim().parse::<SocketAddr>().ok();
                    }
                    if let Some(a) = line.strip_prefix(METRICS_ADDR_PREFIX) {
                        metrics = a.trim().parse::<SocketAddr>().ok();
                    }
                    self.captured.push(line);
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    return Err(self.not_ready("no bound addresses printed in time"));
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    let status = self.child.as_mut().and_then(|c| c.wait().ok());
                    return Err(self.not_ready(&format!("process exited ({status:?})")));
                }
            }
        }
        if let (Some(g), Some(m)) = (grpc, metrics) {
            self.grpc_addr = g;
            self.metrics_addr = m;
        }
        Ok(())
    }

    /// Probes `grpc.health.v1` until the server reports SERVING.
    async fn wait_serving(&mut self) -> Result<(), HarnessError> {
        let deadline = Instant::now() + HEALTH_TIMEOUT;
        loop {
            if let Ok(channel) = self.channel().await {
                let mut health = HealthClient::new(channel);
                if let Ok(resp) = health
                    .check(HealthCheckRequest {
                        service: String::new(),
                    })
                    .await
                    && resp.into_inner().status == ServingStatus::Serving as i32
                {
                    return Ok(());
                }
            }
            if Instant::now() >= deadline {
                self.drain_output();
                return Err(self.not_ready("health never reported SERVING"));
            }
            tokio::time::sleep(HEALTH_POLL_INTERVAL).await;
        }
    }

    fn not_ready(&mut self, reason: &str) -> HarnessError {
        self.drain_output();
        HarnessError::NotReady {
            reason: reason.to_owned(),
            output: self.captured.join("\n"),
        }
    }

    fn drain_output(&mut self) {
        while let Ok(line) = self.output.try_recv() {
            self.captured.push(line);
        }
    }

    /// The gRPC address the server bound.
    pub fn grpc_addr(&self) -> SocketAddr {
        self.grpc_addr
    }

    /// The metrics HTTP address the server bound.
    pub fn metrics_addr(&self) -> SocketAddr {
        self.metrics_addr
    }

    /// `http://127.0.0.1:PORT` (`https://` for a TLS server), for building channels by hand.
    pub fn url(&self) -> String {
        let scheme = if self.tls.is_some() { "https" } else { "http" };
        format!("{scheme}://{}", self.grpc_addr)
    }

    /// A new connected channel (its own HTTP/2 connection), over TLS for a TLS server.
    pub async fn channel(&self) -> Result<Channel, HarnessError> {
        let mut endpoint =
            Endpoint::from_shared(self.url()).map_err(|e| HarnessError::Process(e.to_string()))?;
        if let Some(tls) = &self.tls {
            endpoint = endpoint.tls_config(tls.clone())?;
        }
        Ok(endpoint.connect().await?)
    }

    /// OS process id of the server.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// A new connected `PolicyService` client (its own HTTP/2 connection).
    pub async fn client(&self) -> Result<PolicyServiceClient<Channel>, HarnessError> {
        Ok(PolicyServiceClient::new(self.channel().await?))
    }

    /// A new connected `grpc.health.v1` client.
    pub async fn health_client(&self) -> Result<HealthClient<Channel>, HarnessError> {
        Ok(HealthClient::new(self.channel().await?))
    }

    /// The OpenMetrics text served at `/metrics` (asked for as Prometheus asks).
    pub async fn metrics_text(&self) -> Result<String, HarnessError> {
        let addr = self.metrics_addr;
        tokio::task::spawn_blocking(move || http_get(addr, "/metrics"))
            .await
            .map_err(|e| HarnessError::Metrics(e.to_string()))?
    }

    /// Sends SIGTERM without waiting (for drain tests).
    pub fn send_sigterm(&self) -> Result<(), HarnessError> {
        let pid = self
            .pid()
            .ok_or_else(|| HarnessError::Process("already reaped".into()))?;
        let pid = i32::try_from(pid).map_err(|e| HarnessError::Process(e.to_string()))?;
        kill(Pid::from_raw(pid), Signal::SIGTERM)
            .map_err(|e| HarnessError::Process(format!("SIGTERM: {e}")))
    }

    /// Waits (blocking, at most [`EXIT_TIMEOUT`]) for the process to exit; SIGKILL after that.
    pub fn wait_exit(&mut self) -> Result<ExitStatus, HarnessError> {
        let mut child = self
            .child
            .take()
            .ok_or_else(|| HarnessError::Process("already reaped".into()))?;
        let deadline = Instant::now() + EXIT_TIMEOUT;
        loop {
            match child.try_wait() {
                Ok(Some(status)) => return Ok(status),
                Ok(None) if Instant::now() < deadline => std::thread::sleep(HEALTH_POLL_INTERVAL),
                Ok(None) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(HarnessError::Process(format!(
                        "did not exit within {EXIT_TIMEOUT:?} of SIGTERM"
                    )));
                }
                Err(e) => return Err(HarnessError::Process(format!("wait: {e}"))),
            }
        }
    }

    /// SIGTERM, then waits for the exit status.
    pub fn terminate(&mut self) -> Result<ExitStatus, HarnessError> {
        self.send_sigterm()?;
        self.wait_exit()
    }

    /// Everything the server printed so far (stdout and stderr, interleaved by arrival).
    pub fn output(&mut self) -> String {
        self.drain_output();
        self.captured.join("\n")
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        if self.child.is_some() {
            let _ = self.send_sigterm();
            let _ = self.wait_exit();
        }
    }
}

/// Reads `source` line by line into `tx`, draining it to the end so the server never blocks on a full
/// pipe; lines beyond [`OUTPUT_LINES_KEPT`] not yet taken by the test are dropped.
fn spawn_line_reader<R: Read + Send + 'static>(source: R, tx: mpsc::SyncSender<String>) {
    std::thread::spawn(move || {
        for line in BufReader::new(source).lines() {
            let Ok(line) = line else { break };
            if let Err(mpsc::TrySendError::Disconnected(_)) = tx.try_send(line) {
                break;
            }
        }
    });
}

/// Minimal HTTP/1.1 GET over loopback; returns the body of a 200 answer.
fn http_get(addr: SocketAddr, path: &str) -> Result<String, HarnessError> {
    let err = |e: std::io::Error| HarnessError::Metrics(format!("{addr}{path}: {e}"));
    let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).map_err(err)?;
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .map_err(err)?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: {OPENMETRICS_ACCEPT}\r\nConnection: close\r\n\r\n"
    )
    .map_err(err)?;
    let mut raw = String::new();
    stream.read_to_string(&mut raw).map_err(err)?;
    let (head, body) = raw
        .split_once("\r\n\r\n")
        .ok_or_else(|| HarnessError::Metrics(format!("malformed answer: {raw:.200}")))?;
    if !head.starts_with("HTTP/1.1 200") {
        return Err(HarnessError::Metrics(format!(
            "status line: {}",
            head.lines().next().unwrap_or("")
        )));
    }
    Ok(body.to_owned())
}

/// Value of one metric sample in Prometheus text (`name{labels} value`), matched on the whole
/// series name including labels, e.g. `abp_requests_total{code="ok"}`.
pub fn metric_value(text: &str, series: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        l.rsplit_once(' ')
            .filter(|(name, _)| *name == series)
            .and_then(|(_, v)| v.parse().ok())
    })
}
