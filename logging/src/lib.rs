//! What every ABPolicy binary prints for an operator, set up once so the binaries cannot drift apart.
//!
//! - [`init`] installs the process-wide `tracing` subscriber: logs on stderr, filtered by `RUST_LOG`
//!   (else the binary's default), the same fields everywhere (time, level, target, message, fields);
//!   [`LogFormat::Text`] writes colour codes only when stderr is a terminal, [`LogFormat::Json`] one
//!   JSON object a line for log shippers.
//! - [`operator_line`] and [`fatal`] are the binaries' own stderr lines (banners, periodic status,
//!   report notices, the last line before a non-zero exit): plain text as they always were, or, in
//!   JSON, records like every other, so that with `--log-format json` every stderr line is an object.
//! - [`error_chain`] puts an error and its causes on one line, for the one line a failing binary prints.

mod operator;

use std::io::IsTerminal as _;
use std::sync::OnceLock;

pub use operator::{LineKind, OPERATOR_TARGET, fatal, operator_line};

/// How log lines are written (`--log-format`, or `log_format = "json"` in a binary's config file:
/// serde names are the flag's values).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable `time LEVEL target: message key=value` lines; colour only on a terminal.
    #[default]
    Text,
    /// One JSON object a line (`timestamp`, `level`, `target`, `message` and the event's fields).
    Json,
}

/// The format [`init`] installed; unset until then (the binaries' own lines are then plain text).
static FORMAT: OnceLock<LogFormat> = OnceLock::new();

/// Installs the subscriber for this process: stderr, `RUST_LOG` or else `default_filter` (an
/// `EnvFilter` directive such as `"info,ort=warn"`), in `format`. A second call does nothing (a test
/// harness or a library may have installed one first).
///
/// The operator lines ([`OPERATOR_TARGET`]) pass whatever the filter says, as they do in text; in
/// JSON a panic is logged as one ERROR record too, in place of the runtime's plain-text message.
pub fn init(format: LogFormat, default_filter: &str) {
    if FORMAT.set(format).is_err() {
        return;
    }
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let filter = match format!("{OPERATOR_TARGET}=info").parse() {
        Ok(directive) => filter.add_directive(directive),
        Err(_) => filter,
    };
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(true);
    // A subscriber already set elsewhere wins; logging set-up is not worth failing a run for.
    let _ = match format {
        LogFormat::Text => builder
            .with_ansi(std::io::stderr().is_terminal())
            .try_init(),
        LogFormat::Json => {
            operator::log_panics();
            builder
                .json()
                .flatten_event(true)
                .with_current_span(false)
                .try_init()
        }
    };
}

/// Whether [`init`] set this process to log JSON: a binary then hides its progress bars and writes
/// its status lines through [`operator_line`] only.
pub fn is_json() -> bool {
    FORMAT.get() == Some(&LogFormat::Json)
}

/// Whether [`init`] has run: a binary that fails before it knows its configured format (a config
/// file it cannot read) initialises from [`format_hint`] before its [`fatal`] line.
pub fn is_initialized() -> bool {
    FORMAT.get().is_some()
}

/// The format asked for on the command line (`--log-format json`, `--log-format=json`) or else in
/// `env_var`, for a binary that must print a fatal line before its configuration could be read.
pub fn format_hint(env_var: &str) -> LogFormat {
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        let value = match arg.strip_prefix("--log-format") {
            Some("") => args.next(),
            Some(rest) => rest.strip_prefix('=').map(str::to_owned),
            None => None,
        };
        if let Some(value) = value {
            return parse_format(&value);
        }
    }
    std::env::var(env_var).map_or(LogFormat::Text, |v| parse_format(&v))
}

fn parse_format(value: &str) -> LogFormat {
    use clap::ValueEnum as _;
    LogFormat::from_str(value.trim(), true).unwrap_or_default()
}

/// `error: cause: cause ...` on one line (defined in `abp-robot`, with the typed robot errors, so
/// that drivers can use it without this crate's subscriber set-up).
pub use abp_robot::error_chain;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_format_names_are_the_flag_values() {
        use clap::ValueEnum as _;
        assert_eq!(LogFormat::from_str("json", false), Ok(LogFormat::Json));
        assert_eq!(LogFormat::from_str("text", false), Ok(LogFormat::Text));
        assert!(LogFormat::from_str("xml", false).is_err());
        assert_eq!(LogFormat::default(), LogFormat::Text);
    }

    #[test]
    fn an_unknown_hint_is_text() {
        assert_eq!(parse_format("json"), LogFormat::Json);
        assert_eq!(parse_format(" JSON "), LogFormat::Json);
        assert_eq!(parse_format("xml"), LogFormat::Text);
        assert_eq!(parse_format(""), LogFormat::Text);
    }
}
