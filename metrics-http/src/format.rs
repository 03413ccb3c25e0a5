//! Which text format a scrape is answered in, chosen by its `Accept` header, and the registry's
//! text in that format through `prometheus-client`'s own encoders.
//!
//! Two formats are served: OpenMetrics 1.0.0 (what Prometheus asks for first) and the classic
//! Prometheus text format 0.0.4 (what `promtool check metrics`, older scrapers and a bare `curl`
//! read). A scraper that names `application/openmetrics-text` with a higher or equal preference
//! than any classic type it names gets OpenMetrics; everyone else, a missing or unreadable header
//! included, gets the classic format, as the reference Go client does.

use prometheus_client::registry::Registry;

/// Content type of the OpenMetrics text format.
pub const OPENMETRICS_CONTENT_TYPE: &str =
    "application/openmetrics-text; version=1.0.0; charset=utf-8";
/// Content type of the classic Prometheus text format (`prometheus-client`'s own constant).
pub const TEXT_CONTENT_TYPE: &str = prometheus_client::encoding::prometheus_text::CONTENT_TYPE;
/// Media type a scraper names to ask for OpenMetrics.
const OPENMETRICS_MEDIA_TYPE: &str = "application/openmetrics-text";
/// Most `Accept` entries looked at; the rest of a longer header is ignored (the endpoint's request
/// buffer already bounds the header's bytes).
const MAX_ACCEPT_ENTRIES: usize = 32;

/// A text format the endpoint answers in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    /// OpenMetrics 1.0.0 text (`# UNIT` lines, counter families without `_total`, `# EOF`).
    OpenMetrics,
    /// Prometheus text 0.0.4 (no `# UNIT`, `# EOF` or exemplars; `# TYPE` names the sample).
    Text,
}

impl Format {
    /// The `Content-Type` of an answer in this format.
    pub const fn content_type(self) -> &'static str {
        match self {
            Format::OpenMetrics => OPENMETRICS_CONTENT_TYPE,
            Format::Text => TEXT_CONTENT_TYPE,
        }
    }

    /// The format an `Accept` header asks for: OpenMetrics when its best-preferred entry among
    /// `application/openmetrics-text`, `text/plain`, `text/*` and `*/*` is OpenMetrics (an earlier
    /// entry wins a tie), the classic format otherwise. Entries with `q=0` or an unreadable `q` are
    /// refusals and count for nothing; `None` (no header, or not ASCII) is the classic format.
    pub fn negotiate(accept: Option<&str>) -> Format {
        let Some(accept) = accept else {
            return Format::Text;
        };
        let mut best: Option<(f32, Format)> = None;
        for entry in accept.split(',').take(MAX_ACCEPT_ENTRIES) {
            let mut parts = entry.split(';');
            let media = parts.next().unwrap_or("").trim();
            let format = if media.eq_ignore_ascii_case(OPENMETRICS_MEDIA_TYPE) {
                Format::OpenMetrics
            } else if ["text/plain", "text/*", "*/*"]
                .iter()
                .any(|m| media.eq_ignore_ascii_case(m))
            {
                Format::Text
            } else {
                continue;
            };
            let Some(q) = quality(parts) else { continue };
            if q > 0.0 && best.is_none_or(|(b, _)| q > b) {
                best = Some((q, format));
            }
        }
        best.map_or(Format::Text, |(_, format)| format)
    }
}

/// The `q` parameter among an entry's parameters: 1 when absent, `None` when it is not a number in
/// 0..=1.
fn quality<'a>(params: impl Iterator<Item = &'a str>) -> Option<f32> {
    for param in params {
        let Some((key, value)) = param.split_once('=') else {
            continue;
        };
        if key.trim().eq_ignore_ascii_case("q") {
            let q: f32 = value.trim().parse().ok()?;
            return (0.0..=1.0).contains(&q).then_some(q);
        }
    }
    Some(1.0)
}

/// `registry`'s text in `format`, through `prometheus-client`'s encoder for it; empty if encoding
/// failed (which the endpoint answers with HTTP 500, never a partial text).
pub fn encode(registry: &Registry, format: Format) -> String {
    let mut out = String::new();
    let encoded = match format {
        Format::OpenMetrics => prometheus_client::encoding::text::encode(&mut out, registry),
        Format::Text => prometheus_client::encoding::prometheus_text::encode(&mut out, registry),
    };
    if encoded.is_err() {
        out.clear();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The header Prometheus 2.42 sends (scrape/scrape.go's `scrapeAcceptHeader`).
    const PROMETHEUS_ACCEPT: &str = "application/openmetrics-text;version=1.0.0,\
        application/openmetrics-text;version=0.0.1;q=0.75,text/plain;version=0.0.4;q=0.5,*/*;q=0.1";

    #[test]
    fn each_scraper_gets_the_format_it_prefers() {
        let cases = [
            (None, Format::Text),
            (Some(PROMETHEUS_ACCEPT), Format::OpenMetrics),
            (Some("text/plain; version=0.0.4"), Format::Text),
            (Some("*/*"), Format::Text), // curl
            (Some("application/openmetrics-text"), Format::OpenMetrics),
            (
                Some("Application/OpenMetrics-Text; Version=1.0.0"),
                Format::OpenMetrics,
            ),
            (
                Some("text/plain;q=0.9, application/openmetrics-text;q=0.5"),
                Format::Text,
            ),
            (
                Some("application/openmetrics-text;q=0.5, text/plain;q=0.5"),
                Format::OpenMetrics,
            ),
            (Some("application/openmetrics-text;q=0"), Format::Text),
            (Some("application/json"), Format::Text),
            (Some(""), Format::Text),
        ];
        for (accept, want) in cases {
            assert_eq!(Format::negotiate(accept), want, "{accept:?}");
        }
    }

    #[test]
    fn hostile_headers_fall_back_to_the_classic_format() {
        let long = "application/json,".repeat(MAX_ACCEPT_ENTRIES) + "application/openmetrics-text";
        for accept in [
            "application/openmetrics-text;q=nan",
            "application/openmetrics-text;q=2",
            "application/openmetrics-text;q=-1",
            "application/openmetrics-text;q=",
            ";;;,,,;=;q",
            long.as_str(),
        ] {
            assert_eq!(
                Format::negotiate(Some(accept)),
                Format::Text,
                "{accept:.80}"
            );
        }
    }

    #[test]
    fn each_format_is_encoded_by_its_own_encoder() {
        use prometheus_client::metrics::counter::Counter;
        let mut registry = Registry::default();
        let counter: Counter = Counter::default();
        registry.register("ticks", "Ticks", counter.clone());
        counter.inc();
        assert_eq!(
            encode(&registry, Format::OpenMetrics),
            "# HELP ticks Ticks.\n# TYPE ticks counter\nticks_total 1\n# EOF\n"
        );
        assert_eq!(
            encode(&registry, Format::Text),
            "# HELP ticks_total Ticks.\n# TYPE ticks_total counter\nticks_total 1\n"
        );
        assert_eq!(
            Format::Text.content_type(),
            "text/plain; version=0.0.4; charset=utf-8"
        );
    }
}
