//! The binaries' own stderr lines, which are not log events of any module: the start banner, the
//! periodic status, "report written", the last line before a non-zero exit, and panics in JSON.

use crate::is_json;

/// The `target` of every operator record in JSON, so that a log shipper can pick them out (and so
/// that [`crate::init`]'s filter lets them through whatever `RUST_LOG` says).
pub const OPERATOR_TARGET: &str = "abp::operator";

/// What an operator line is, the `kind` field of its JSON record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineKind {
    /// What the binary is about to do (model, server, mode), once at start.
    Banner,
    /// A periodic status line (the client's `--status-interval`, the load tester's steps).
    Status,
    /// A report or where it was written.
    Report,
    /// Anything else an operator should see once (stopping on Ctrl-C).
    Notice,
}

impl LineKind {
    /// The `kind` field's value.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Banner => "banner",
            Self::Status => "status",
            Self::Report => "report",
            Self::Notice => "notice",
        }
    }
}

/// Writes `text` on stderr as it is, or in JSON one INFO record with `kind` and the binary's name.
pub fn operator_line(kind: LineKind, text: &str) {
    if is_json() {
        tracing::info!(target: OPERATOR_TARGET, kind = kind.as_str(), binary = binary(), "{text}");
    } else {
        eprintln!("{text}");
    }
}

/// The last line before a non-zero exit: `text` as it is, or in JSON one ERROR record (`kind` fatal).
pub fn fatal(text: &str) {
    if is_json() {
        tracing::error!(target: OPERATOR_TARGET, kind = "fatal", binary = binary(), "{text}");
    } else {
        eprintln!("{text}");
    }
}

/// Replaces the runtime's plain-text panic message with one ERROR record (`kind` panic, where).
pub(crate) fn log_panics() {
    std::panic::set_hook(Box::new(|info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<&str>()
            .copied()
            .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
            .unwrap_or("(no message)");
        let location = info
            .location()
            .map(|l| format!("{}:{}", l.file(), l.line()))
            .unwrap_or_default();
        let thread = std::thread::current();
        tracing::error!(
            target: OPERATOR_TARGET,
            kind = "panic",
            binary = binary(),
            thread = thread.name().unwrap_or("unnamed"),
            location,
            "panicked: {message}"
        );
    }));
}

/// This process's file name (`abp-client`), from its first argument.
fn binary() -> &'static str {
    static NAME: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    NAME.get_or_init(|| {
        std::env::args_os()
            .next()
            .and_then(|a| {
                std::path::Path::new(&a)
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
            })
            .unwrap_or_default()
    })
}
