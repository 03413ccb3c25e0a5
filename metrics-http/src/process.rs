//! The conventional `process_*` series every Prometheus client library exports, read from the
//! kernel at each scrape: CPU time (`getrusage`), resident and virtual memory
//! (`/proc/self/statm`), open file descriptors (`/proc/self/fd`) and their limit
//! (`getrlimit(RLIMIT_NOFILE)`), and the start time (`/proc/self/stat` and the boot time in
//! `/proc/stat`, read once). Dashboards and alerts written for any Prometheus target work on both
//! binaries unchanged.
//!
//! A scrape costs two small reads into stack buffers, one directory walk (one entry per open
//! descriptor) and two system calls; a figure that cannot be read is left out of that scrape rather
//! than reported wrong.

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::sync::OnceLock;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Unit;

/// Largest `/proc/self/statm` or `/proc/self/stat` read; both are a few hundred bytes.
const PROC_READ_BYTES: usize = 1024;
/// Field of `/proc/self/stat` holding the start time in clock ticks after boot, counted from the
/// first field after the command name's closing parenthesis (field 22 of proc(5) is index 19 there).
const STAT_STARTTIME_INDEX: usize = 19;

/// One reading of the process's figures; each `None` where the kernel would not say.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ProcessStats {
    /// User + system CPU seconds so far, all threads.
    pub cpu_seconds: Option<f64>,
    /// Resident set size, bytes.
    pub resident_memory_bytes: Option<u64>,
    /// Virtual memory size, bytes.
    pub virtual_memory_bytes: Option<u64>,
    /// Open file descriptors.
    pub open_fds: Option<u64>,
    /// The soft limit on open file descriptors (`RLIMIT_NOFILE`).
    pub max_fds: Option<u64>,
    /// Start time of the process, seconds since the Unix epoch.
    pub start_time_seconds: Option<f64>,
}

impl ProcessStats {
    /// Reads every figure now.
    pub fn read() -> Self {
        let (virtual_memory_bytes, resident_memory_bytes) = memory_bytes().unzip();
        ProcessStats {
            cpu_seconds: cpu_seconds(),
            resident_memory_bytes,
            virtual_memory_bytes,
            open_fds: open_fds(),
            max_fds: max_fds(),
            start_time_seconds: start_time_seconds(),
        }
    }
}

/// User + system CPU seconds of this process so far, all threads (`getrusage(RUSAGE_SELF)`).
pub fn cpu_seconds() -> Option<f64> {
    use nix::sys::resource::{UsageWho, getrusage};
    let usage = getrusage(UsageWho::RUSAGE_SELF).ok()?;
    let secs = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 / 1e6;
    Some(secs(usage.user_time()) + secs(usage.system_time()))
}

/// Reads at most [`PROC_READ_BYTES`] of `path` into `buf`: the text read, `None` if unreadable.
fn read_small<'a>(path: &str, buf: &'a mut [u8; PROC_READ_BYTES]) -> Option<&'a str> {
    let mut file = File::open(path).ok()?;
    let mut len = 0;
    while len < buf.len() {
        match file.read(&mut buf[len..]) {
            Ok(0) => break,
            Ok(n) => len += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return None,
        }
    }
    std::str::from_utf8(&buf[..len]).ok()
}

/// A `sysconf` value that must be positive.
fn sysconf_positive(var: nix::unistd::SysconfVar) -> Option<u64> {
    let v = nix::unistd::sysconf(var).ok()??;
    u64::try_from(v).ok().filter(|&v| v > 0)
}

/// (virtual, resident) bytes from `/proc/self/statm`'s first two fields (pages).
fn memory_bytes() -> Option<(u64, u64)> {
    let mut buf = [0u8; PROC_READ_BYTES];
    let (size, resident) = parse_statm(read_small("/proc/self/statm", &mut buf)?)?;
    let page = sysconf_positive(nix::unistd::SysconfVar::PAGE_SIZE)?;
    Some((size.checked_mul(page)?, resident.checked_mul(page)?))
}

/// (size, resident) pages of a `/proc/[pid]/statm` text.
pub fn parse_statm(text: &str) -> Option<(u64, u64)> {
    let mut fields = text.split_ascii_whitespace();
    let size = fields.next()?.parse().ok()?;
    let resident = fields.next()?.parse().ok()?;
    Some((size, resident))
}

/// Entries of `/proc/self/fd`, less the one the walk itself holds open.
fn open_fds() -> Option<u64> {
    let entries = std::fs::read_dir("/proc/self/fd").ok()?.count() as u64;
    entries.checked_sub(1)
}

/// The soft `RLIMIT_NOFILE`.
fn max_fds() -> Option<u64> {
    use nix::sys::resource::{Resource, getrlimit};
    getrlimit(Resource::RLIMIT_NOFILE)
        .ok()
        .map(|(soft, _)| soft)
}

/// Start time of this process, seconds since the epoch: fixed for its life, so computed once.
fn start_time_seconds() -> Option<f64> {
    static START: OnceLock<Option<f64>> = OnceLock::new();
    *START.get_or_init(|| {
        let mut buf = [0u8; PROC_READ_BYTES];
        let ticks = parse_stat_starttime(read_small("/proc/self/stat", &mut buf)?)?;
        let hz = sysconf_positive(nix::unistd::SysconfVar::CLK_TCK)?;
        let boot = boot_time_seconds()?;
        Some(boot as f64 + ticks as f64 / hz as f64)
    })
}

/// The start time field (clock ticks after boot) of a `/proc/[pid]/stat` text; the command name
/// in parentheses may hold spaces and parentheses itself, so fields are counted after its last `)`.
pub fn parse_stat_starttime(text: &str) -> Option<u64> {
    let (_, rest) = text.rsplit_once(')')?;
    rest.split_ascii_whitespace()
        .nth(STAT_STARTTIME_INDEX)?
        .parse()
        .ok()
}

/// The `btime` line of `/proc/stat`: boot time, seconds since the epoch.
fn boot_time_seconds() -> Option<u64> {
    let file = File::open("/proc/stat").ok()?;
    let mut line = String::new();
    let mut reader = BufReader::new(file);
    loop {
        line.clear();
        if reader.read_line(&mut line).ok()? == 0 {
            return None;
        }
        if let Some(v) = line.strip_prefix("btime ") {
            return v.trim().parse().ok();
        }
    }
}

/// Encodes [`ProcessStats`] as `process_cpu_seconds_total`, `process_resident_memory_bytes`,
/// `process_virtual_memory_bytes`, `process_open_fds`, `process_max_fds` and
/// `process_start_time_seconds`, read afresh at each scrape. Register it at a registry's root so
/// that the names keep no prefix.
#[derive(Debug, Clone, Copy, Default)]
pub struct ProcessCollector;

/// One unlabelled gauge of a float value.
fn gauge(
    encoder: &mut DescriptorEncoder,
    name: &str,
    help: &str,
    unit: Option<&Unit>,
    value: Option<f64>,
) -> Result<(), std::fmt::Error> {
    let Some(value) = value else { return Ok(()) };
    let metric = encoder.encode_descriptor(name, help, unit, MetricType::Gauge)?;
    ConstGauge::new(value).encode(metric)
}

/// One unlabelled gauge of a count, written as an integer (a count past `i64::MAX` is left out).
fn count_gauge(
    encoder: &mut DescriptorEncoder,
    name: &str,
    help: &str,
    unit: Option<&Unit>,
    value: Option<u64>,
) -> Result<(), std::fmt::Error> {
    let Some(value) = value.and_then(|v| i64::try_from(v).ok()) else {
        return Ok(());
    };
    let metric = encoder.encode_descriptor(name, help, unit, MetricType::Gauge)?;
    ConstGauge::new(value).encode(metric)
}

impl Collector for ProcessCollector {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let s = ProcessStats::read();
        if let Some(seconds) = s.cpu_seconds {
            let metric = encoder.encode_descriptor(
                "process_cpu",
                "Total user and system CPU time spent in seconds",
                Some(&Unit::Seconds),
                MetricType::Counter,
            )?;
            ConstCounter::new(seconds).encode(metric)?;
        }
        count_gauge(
            &mut encoder,
            "process_resident_memory",
            "Resident memory size in bytes",
            Some(&Unit::Bytes),
            s.resident_memory_bytes,
        )?;
        count_gauge(
            &mut encoder,
            "process_virtual_memory",
            "Virtual memory size in bytes",
            Some(&Unit::Bytes),
            s.virtual_memory_bytes,
        )?;
        count_gauge(
            &mut encoder,
            "process_open_fds",
            "Number of open file descriptors",
            None,
            s.open_fds,
        )?;
        count_gauge(
            &mut encoder,
            "process_max_fds",
            "Maximum number of open file descriptors",
            None,
            s.max_fds,
        )?;
        gauge(
            &mut encoder,
            "process_start_time",
            "Start time of the process since unix epoch in seconds",
            Some(&Unit::Seconds),
            s.start_time_seconds,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_proc_texts_are_parsed_field_by_field() {
        assert_eq!(parse_statm("5321 1234 800 1 0 900 0\n"), Some((5321, 1234)));
        // A command name with spaces and parentheses of its own.
        let stat = "4242 (a b) (c)) S 1 4242 4242 0 -1 4194560 100 0 0 0 5 3 0 0 20 0 9 0 987654 \
                    12345678 300 18446744073709551615 1 1 0 0 0 0 0 0 0 0 0 0 17 1 0 0 0 0 0\n";
        assert_eq!(parse_stat_starttime(stat), Some(987654));
    }

    #[test]
    fn hostile_proc_texts_give_none_not_a_panic() {
        for text in ["", "x y", "12", "-1 5", "99999999999999999999999 1"] {
            assert_eq!(parse_statm(text), None, "{text:?}");
        }
        for text in [
            "",
            "1 (x",
            "1 (x) S 1 2",
            "1 (x) S 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 z",
        ] {
            assert_eq!(parse_stat_starttime(text), None, "{text:?}");
        }
    }

    #[test]
    fn this_process_s_figures_are_plausible() {
        let s = ProcessStats::read();
        let rss = s.resident_memory_bytes.unwrap();
        assert!(rss > 0 && rss <= s.virtual_memory_bytes.unwrap(), "{s:?}");
        // An extra descriptor shows up in the count.
        let before = s.open_fds.unwrap();
        let extra = File::open("/proc/self/stat").unwrap();
        assert_eq!(open_fds().unwrap(), before + 1);
        drop(extra);
        assert!(before >= 3 && before <= s.max_fds.unwrap(), "{s:?}");
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64();
        let start = s.start_time_seconds.unwrap();
        // A test binary started within the last hour, and not in the future (clock ticks are 10 ms).
        assert!(
            start <= now + 0.02 && start > now - 3600.0,
            "{start} vs {now}"
        );
        assert!(s.cpu_seconds.unwrap() >= 0.0);
    }
}
