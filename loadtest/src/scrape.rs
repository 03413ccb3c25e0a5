//! Reading the server's CPU time from its Prometheus `/metrics` endpoint: one bounded HTTP/1.1 GET
//! (hyper) and a parser for the two samples the load test needs, `process_cpu_seconds_total` and
//! `abp_cpu_cores`. The peer is not trusted: the exchange has a deadline, the body a size limit, and
//! every way it can go wrong is a [`ScrapeError`], never a panic.

use std::net::IpAddr;
use std::time::Duration;

use http_body_util::{BodyExt, Empty, Limited};
use hyper::body::Bytes;
use hyper_util::rt::TokioIo;

/// The server's CPU time counter (`abp_server::metrics`), in seconds.
pub const CPU_SECONDS_METRIC: &str = "process_cpu_seconds_total";
/// The server's usable cores.
pub const CPU_CORES_METRIC: &str = "abp_cpu_cores";
/// Longest a scrape may take, connect to last byte.
pub const SCRAPE_TIMEOUT: Duration = Duration::from_secs(2);
/// Largest `/metrics` body read (the server's is about 20 KiB).
pub const MAX_BODY_BYTES: usize = 1 << 20;

/// Why a scrape gave no CPU figure.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScrapeError {
    /// The `--metrics` address cannot be used.
    #[error("metrics address `{url}`: {reason}")]
    BadUrl {
        /// As given.
        url: String,
        /// Why not.
        reason: String,
    },
    /// No connection.
    #[error("connecting to {0}: {1}")]
    Connect(String, String),
    /// The exchange did not finish within the deadline.
    #[error("no complete answer from {0} within {1:?}")]
    Timeout(String, Duration),
    /// The peer did not speak HTTP, or broke off.
    #[error("HTTP from {0}: {1}")]
    Http(String, String),
    /// A status other than 200.
    #[error("{0} answered HTTP {1}")]
    Status(String, u16),
    /// The body was over [`MAX_BODY_BYTES`].
    #[error("{0} sent more than {1} bytes")]
    TooLarge(String, usize),
    /// The body was not UTF-8 text.
    #[error("{0} sent a body that is not UTF-8 text")]
    NotText(String),
    /// The sample is missing or not a finite non-negative number.
    #[error("{0} has no usable `{1}` sample")]
    Missing(String, &'static str),
}

/// A `/metrics` address: `http://HOST:PORT[/PATH]`, or `HOST:PORT` (path `/metrics`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetricsUrl {
    host: String,
    port: u16,
    path: String,
}

impl MetricsUrl {
    /// Parses `text`.
    ///
    /// # Errors
    /// [`ScrapeError::BadUrl`] for another scheme than `http`, no host or no port.
    pub fn parse(text: &str) -> Result<Self, ScrapeError> {
        let bad = |reason: &str| ScrapeError::BadUrl {
            url: text.to_owned(),
            reason: reason.to_owned(),
        };
        let full = if text.contains("://") {
            text.to_owned()
        } else {
            format!("http://{text}")
        };
        let uri: hyper::Uri = full.parse().map_err(|e| bad(&format!("{e}")))?;
        if uri.scheme_str() != Some("http") {
            return Err(bad(
                "only http:// is supported (the metrics port is plain HTTP)",
            ));
        }
        let host = uri.host().ok_or_else(|| bad("no host"))?;
        let host = host
            .trim_start_matches('[')
            .trim_end_matches(']')
            .to_owned();
        if host.is_empty() {
            return Err(bad("no host"));
        }
        let port = uri.port_u16().ok_or_else(|| bad("no port"))?;
        let path = match uri.path() {
            "" | "/" => "/metrics".to_owned(),
            p => p.to_owned(),
        };
        Ok(Self { host, port, path })
    }

    /// Whether the address is on this host (a loopback IP or `localhost`).
    pub fn is_loopback(&self) -> bool {
        self.host.eq_ignore_ascii_case("localhost")
            || self.host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
    }

    fn authority(&self) -> String {
        if self.host.contains(':') {
            format!("[{}]:{}", self.host, self.port)
        } else {
            format!("{}:{}", self.host, self.port)
        }
    }
}

impl std::fmt::Display for MetricsUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "http://{}{}", self.authority(), self.path)
    }
}

/// One reading of the server's CPU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpuSample {
    /// `process_cpu_seconds_total`.
    pub cpu_seconds: f64,
    /// `abp_cpu_cores`, if exported.
    pub cores: Option<f64>,
}

/// The value of the unlabelled sample `name` in Prometheus or OpenMetrics text (`name value
/// [timestamp]`), if present and a finite non-negative number; the first one wins.
pub fn sample(text: &str, name: &str) -> Option<f64> {
    text.lines().find_map(|line| {
        let rest = line.strip_prefix(name)?;
        let value = rest.strip_prefix(' ')?.split_whitespace().next()?;
        value
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v >= 0.0)
    })
}

/// The CPU figures in a `/metrics` body.
///
/// # Errors
/// [`ScrapeError::Missing`] without a usable [`CPU_SECONDS_METRIC`].
pub fn parse_cpu(text: &str, from: &str) -> Result<CpuSample, ScrapeError> {
    let cpu_seconds = sample(text, CPU_SECONDS_METRIC)
        .ok_or_else(|| ScrapeError::Missing(from.to_owned(), CPU_SECONDS_METRIC))?;
    Ok(CpuSample {
        cpu_seconds,
        cores: sample(text, CPU_CORES_METRIC).filter(|&c| c >= 1.0),
    })
}

/// GETs `url` within `timeout`, reading at most `max_bytes` of body.
///
/// # Errors
/// [`ScrapeError`]: no connection, timeout, not HTTP, not 200, too large, not text.
pub async fn fetch(
    url: &MetricsUrl,
    timeout: Duration,
    max_bytes: usize,
) -> Result<String, ScrapeError> {
    let name = url.to_string();
    match tokio::time::timeout(timeout, exchange(url, &name, max_bytes)).await {
        Ok(result) => result,
        Err(_) => Err(ScrapeError::Timeout(name, timeout)),
    }
}

async fn exchange(url: &MetricsUrl, name: &str, max_bytes: usize) -> Result<String, ScrapeError> {
    let http = |e: &dyn std::fmt::Display| ScrapeError::Http(name.to_owned(), e.to_string());
    let stream = tokio::net::TcpStream::connect((url.host.as_str(), url.port))
        .await
        .map_err(|e| ScrapeError::Connect(name.to_owned(), e.to_string()))?;
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
        .await
        .map_err(|e| http(&e))?;
    let request = hyper::Request::get(url.path.as_str())
        .header(hyper::header::HOST, url.authority())
        .header(hyper::header::CONNECTION, "close")
        .body(Empty::<Bytes>::new())
        .map_err(|e| http(&e))?;
    let read = async {
        let response = sender.send_request(request).await.map_err(|e| http(&e))?;
        if response.status() != hyper::StatusCode::OK {
            return Err(ScrapeError::Status(
                name.to_owned(),
                response.status().as_u16(),
            ));
        }
        let body = Limited::new(response.into_body(), max_bytes)
            .collect()
            .await
            .map_err(|e| {
                if e.is::<http_body_util::LengthLimitError>() {
                    ScrapeError::TooLarge(name.to_owned(), max_bytes)
                } else {
                    http(&e)
                }
            })?
            .to_bytes();
        String::from_utf8(body.to_vec()).map_err(|_| ScrapeError::NotText(name.to_owned()))
    };
    // The connection future drives the socket; the read finishes first unless the peer breaks off.
    tokio::pin!(conn, read);
    tokio::select! {
        biased;
        r = &mut read => r,
        c = &mut conn => match c {
            Ok(()) => read.await,
            Err(e) => Err(http(&e)),
        },
    }
}

/// Scrapes the CPU figures from `url` ([`SCRAPE_TIMEOUT`], [`MAX_BODY_BYTES`]).
///
/// # Errors
/// As [`fetch`] and [`parse_cpu`].
pub async fn scrape_cpu(url: &MetricsUrl) -> Result<CpuSample, ScrapeError> {
    let text = fetch(url, SCRAPE_TIMEOUT, MAX_BODY_BYTES).await?;
    parse_cpu(&text, &url.to_string())
}

/// The load tester's own CPU seconds so far (user + system, all threads), `None` if unavailable.
pub fn own_cpu_seconds() -> Option<f64> {
    use nix::sys::resource::{UsageWho, getrusage};
    let usage = getrusage(UsageWho::RUSAGE_SELF).ok()?;
    let secs = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 / 1e6;
    Some(secs(usage.user_time()) + secs(usage.system_time()))
}

/// CPU time of the whole host so far, in clock ticks: `(busy, total)` from the first line of
/// `/proc/stat` (busy = total - idle - iowait); `None` where there is no `/proc/stat` or it does not
/// parse.
pub fn host_cpu_ticks() -> Option<(u64, u64)> {
    use std::io::Read as _;
    let mut text = String::new();
    std::fs::File::open("/proc/stat")
        .ok()?
        .take(64 * 1024)
        .read_to_string(&mut text)
        .ok()?;
    parse_proc_stat(&text)
}

/// `(busy, total)` ticks from `/proc/stat` text (its `cpu ` line).
pub fn parse_proc_stat(text: &str) -> Option<(u64, u64)> {
    let line = text.lines().find(|l| l.starts_with("cpu "))?;
    let fields: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .map(str::parse)
        .collect::<Result<_, _>>()
        .ok()?;
    // user nice system idle iowait irq softirq steal [guest guest_nice: already in user and nice]
    let counted = fields.get(..8.min(fields.len()))?;
    if counted.len() < 4 {
        return None;
    }
    let total = counted.iter().try_fold(0u64, |a, &v| a.checked_add(v))?;
    let idle = counted[3].checked_add(counted.get(4).copied().unwrap_or(0))?;
    Some((total.checked_sub(idle)?, total))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::net::TcpListener;

    const BODY: &str = "# HELP process_cpu_seconds Total user and system CPU time spent in seconds\n\
        # TYPE process_cpu_seconds counter\n\
        process_cpu_seconds_total 12.5\n\
        # TYPE abp_cpu_cores gauge\n\
        abp_cpu_cores 2\n\
        abp_requests_total{method=\"predict\"} 7\n# EOF\n";

    #[test]
    fn samples_are_read_by_exact_name() {
        assert_eq!(sample(BODY, CPU_SECONDS_METRIC), Some(12.5));
        assert_eq!(sample(BODY, CPU_CORES_METRIC), Some(2.0));
        // A longer name with the same start, labels, comments: not the sample.
        assert_eq!(
            sample("process_cpu_seconds_total_x 3\n", CPU_SECONDS_METRIC),
            None
        );
        assert_eq!(
            sample("process_cpu_seconds_total{a=\"b\"} 3\n", CPU_SECONDS_METRIC),
            None
        );
        assert_eq!(
            sample("# process_cpu_seconds_total 3\n", CPU_SECONDS_METRIC),
            None
        );
        // With a timestamp; NaN, negative, infinite and junk values refused.
        assert_eq!(
            sample(
                "process_cpu_seconds_total 3 1700000000\n",
                CPU_SECONDS_METRIC
            ),
            Some(3.0)
        );
        for bad in ["NaN", "-1", "+Inf", "1e999", "x", ""] {
            let text = format!("process_cpu_seconds_total {bad}\n");
            assert_eq!(sample(&text, CPU_SECONDS_METRIC), None, "{bad}");
        }
        let parsed = parse_cpu(BODY, "m").unwrap();
        assert_eq!((parsed.cpu_seconds, parsed.cores), (12.5, Some(2.0)));
        assert_eq!(
            parse_cpu("abp_cpu_cores 2\n", "m"),
            Err(ScrapeError::Missing("m".to_owned(), CPU_SECONDS_METRIC))
        );
    }

    #[test]
    fn host_cpu_comes_from_the_cpu_line_of_proc_stat() {
        let text = "cpu  100 5 50 800 20 3 2 0 7 0\ncpu0 50 2 25 400 10 1 1 0 0 0\nintr 1 2\n";
        // total = 100+5+50+800+20+3+2+0 = 980; idle + iowait = 820.
        assert_eq!(parse_proc_stat(text), Some((160, 980)));
        assert_eq!(parse_proc_stat("cpu  1 2 3\n"), None);
        assert_eq!(parse_proc_stat("cpu  1 2 x 4\n"), None);
        assert_eq!(parse_proc_stat("intr 1\n"), None);
        if cfg!(target_os = "linux") {
            let (busy, total) = host_cpu_ticks().unwrap();
            assert!(busy <= total && total > 0);
        }
    }

    #[test]
    fn metrics_addresses_parse_with_a_default_path() {
        let u = MetricsUrl::parse("127.0.0.1:9464").unwrap();
        assert_eq!(u.to_string(), "http://127.0.0.1:9464/metrics");
        assert!(u.is_loopback());
        let u = MetricsUrl::parse("http://10.0.0.5:9464/stats").unwrap();
        assert_eq!(u.to_string(), "http://10.0.0.5:9464/stats");
        assert!(!u.is_loopback());
        assert!(
            MetricsUrl::parse("http://localhost:1/")
                .unwrap()
                .is_loopback()
        );
        assert!(
            MetricsUrl::parse("http://[::1]:9464")
                .unwrap()
                .is_loopback()
        );
        for bad in ["https://h:1", "http://h", "", "::::", "http://:80"] {
            assert!(MetricsUrl::parse(bad).is_err(), "{bad}");
        }
    }

    /// A fake peer on 127.0.0.1 that answers every connection with `reply` (after reading the
    /// request head), then holds the connection open for `hold`.
    async fn peer(reply: Vec<u8>, hold: Duration) -> MetricsUrl {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        tokio::spawn(async move {
            while let Ok((mut socket, _)) = listener.accept().await {
                let reply = reply.clone();
                tokio::spawn(async move {
                    let mut head = [0u8; 1024];
                    let _ = socket.read(&mut head).await;
                    let _ = socket.write_all(&reply).await;
                    tokio::time::sleep(hold).await;
                });
            }
        });
        MetricsUrl::parse(&format!("127.0.0.1:{port}")).unwrap()
    }

    fn http_ok(body: &str) -> Vec<u8> {
        format!(
            "HTTP/1.1 200 OK\r\ncontent-type: text/plain\r\ncontent-length: {}\r\n\r\n{body}",
            body.len()
        )
        .into_bytes()
    }

    const SHORT: Duration = Duration::from_millis(300);

    #[tokio::test]
    async fn a_good_peer_is_read() {
        let url = peer(http_ok(BODY), Duration::ZERO).await;
        let cpu = scrape_cpu(&url).await.unwrap();
        assert_eq!((cpu.cpu_seconds, cpu.cores), (12.5, Some(2.0)));
    }

    #[tokio::test]
    async fn a_hostile_peer_gives_an_error_never_a_panic() {
        // Garbage instead of HTTP.
        let url = peer(b"\x00\xffgarbage\r\n\r\n".to_vec(), Duration::ZERO).await;
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::Http(..))
        ));
        // A body over the limit, declared or not.
        let huge = "x".repeat(10_000);
        let url = peer(http_ok(&huge), Duration::ZERO).await;
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::TooLarge(..))
        ));
        let mut chunked = b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n".to_vec();
        for _ in 0..10 {
            chunked.extend_from_slice(format!("3e8\r\n{}\r\n", "y".repeat(1000)).as_bytes());
        }
        let url = peer(chunked, Duration::from_secs(5)).await;
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::TooLarge(..))
        ));
        // Well-formed HTTP without the metric; not 200; not text.
        let url = peer(http_ok("abp_requests_total 3\n"), Duration::ZERO).await;
        assert!(matches!(
            scrape_cpu(&url).await,
            Err(ScrapeError::Missing(..))
        ));
        let url = peer(
            b"HTTP/1.1 500 Internal Server Error\r\ncontent-length: 0\r\n\r\n".to_vec(),
            Duration::ZERO,
        )
        .await;
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::Status(_, 500))
        ));
        let url = peer(
            b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\n\xff\xfe".to_vec(),
            Duration::ZERO,
        )
        .await;
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::NotText(..))
        ));
        // A body cut short by the peer closing.
        let url = peer(
            b"HTTP/1.1 200 OK\r\ncontent-length: 100\r\n\r\nabc".to_vec(),
            Duration::ZERO,
        )
        .await;
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::Http(..))
        ));
        // No listener at all.
        let closed = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            l.local_addr().unwrap().port()
        };
        let url = MetricsUrl::parse(&format!("127.0.0.1:{closed}")).unwrap();
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::Connect(..))
        ));
    }

    #[tokio::test]
    async fn a_slow_peer_is_cut_off_at_the_deadline() {
        // Headers, then nothing more for longer than the deadline.
        let url = peer(
            b"HTTP/1.1 200 OK\r\ncontent-length: 100\r\n\r\nproc".to_vec(),
            Duration::from_secs(30),
        )
        .await;
        assert_eq!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::Timeout(url.to_string(), SHORT))
        );
        // Silent from the start.
        let url = peer(Vec::new(), Duration::from_secs(30)).await;
        assert!(matches!(
            fetch(&url, SHORT, 4096).await,
            Err(ScrapeError::Timeout(..))
        ));
    }
}
