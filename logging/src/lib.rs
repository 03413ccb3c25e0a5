//! What every ABPolicy binary prints for an operator, set up once so the binaries cannot drift apart.
//!
//! - [`init`] installs the process-wide `tracing` subscriber: logs on stderr, filtered by `RUST_LOG`
//!   (else the binary's default), the same fields everywhere (time, level, target, message, fields);
//!   [`LogFormat::Text`] writes colour codes only when stderr is a terminal, [`LogFormat::Json`] one
//!   JSON object a line for log shippers.
//! - [`error_chain`] puts an error and its causes on one line, for the one line a failing binary prints.

use std::io::IsTerminal as _;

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

/// Installs the subscriber for this process: stderr, `RUST_LOG` or else `default_filter` (an
/// `EnvFilter` directive such as `"info,ort=warn"`), in `format`. A second call does nothing (a test
/// harness or a library may have installed one first).
pub fn init(format: LogFormat, default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(true);
    // A subscriber already set elsewhere wins; logging set-up is not worth failing a run for.
    let _ = match format {
        LogFormat::Text => builder
            .with_ansi(std::io::stderr().is_terminal())
            .try_init(),
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(false)
            .try_init(),
    };
}

/// `error: cause: cause ...` on one line: each cause whose text the line does not already hold is
/// appended, and line breaks inside messages become spaces.
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut line = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        let text = cause.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        source = cause.source();
    }
    line.replace(['\n', '\r'], " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug)]
    struct Layer(&'static str, Option<Box<Layer>>);

    impl std::fmt::Display for Layer {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str(self.0)
        }
    }

    impl std::error::Error for Layer {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            self.1.as_deref().map(|l| l as _)
        }
    }

    fn chain(texts: &[&'static str]) -> Layer {
        texts
            .iter()
            .rev()
            .fold(None, |inner, t| Some(Layer(t, inner.map(Box::new))))
            .unwrap_or(Layer("", None))
    }

    #[test]
    fn causes_are_joined_on_one_line() {
        let e = chain(&[
            "connect to 10.0.0.7:50051",
            "tcp connect",
            "Connection refused (os error 111)",
        ]);
        assert_eq!(
            error_chain(&e),
            "connect to 10.0.0.7:50051: tcp connect: Connection refused (os error 111)"
        );
    }

    #[test]
    fn a_cause_the_message_already_quotes_is_not_repeated() {
        let e = chain(&["config x.toml: invalid value", "invalid value"]);
        assert_eq!(error_chain(&e), "config x.toml: invalid value");
    }

    #[test]
    fn line_breaks_become_spaces() {
        let e = chain(&["parse error\nat line 3", "expected `=`\r\n"]);
        assert_eq!(error_chain(&e), "parse error at line 3: expected `=`  ");
    }

    #[test]
    fn the_format_names_are_the_flag_values() {
        use clap::ValueEnum as _;
        assert_eq!(LogFormat::from_str("json", false), Ok(LogFormat::Json));
        assert_eq!(LogFormat::from_str("text", false), Ok(LogFormat::Text));
        assert!(LogFormat::from_str("xml", false).is_err());
        assert_eq!(LogFormat::default(), LogFormat::Text);
    }
}
