//! The families of `abp_client_*`, encoded at each scrape from the run's telemetry: counters are
//! the atomics the threads already keep (read with relaxed loads), histograms are the
//! `prometheus-client` histograms the recorder and the link observe into.

use std::sync::atomic::{AtomicU64, Ordering};

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Unit;

use super::MetricsSources;
use super::labels::{DROP_REASONS, HELD_REASONS, refusal_codes};
use crate::control::record::MAX_DOF;
use crate::safety::SafetyKind;

/// Encodes every family of a run from its [`MetricsSources`].
#[derive(Debug)]
pub struct RunCollector {
    sources: MetricsSources,
}

impl RunCollector {
    /// A collector over `sources`.
    pub fn new(sources: MetricsSources) -> Self {
        Self { sources }
    }
}

fn load(a: &AtomicU64) -> u64 {
    a.load(Ordering::Relaxed)
}

/// One unlabelled counter.
fn counter(
    encoder: &mut DescriptorEncoder,
    name: &str,
    help: &str,
    value: u64,
) -> Result<(), std::fmt::Error> {
    let metric = encoder.encode_descriptor(name, help, None, MetricType::Counter)?;
    ConstCounter::new(value).encode(metric)
}

/// A counter family with one label, one series per `(value, count)`.
fn labelled_counters<'a>(
    encoder: &mut DescriptorEncoder,
    name: &str,
    help: &str,
    label: &str,
    series: impl IntoIterator<Item = (&'a str, u64)>,
) -> Result<(), std::fmt::Error> {
    let mut family = encoder.encode_descriptor(name, help, None, MetricType::Counter)?;
    for (value, count) in series {
        let labels = [(label, value)];
        ConstCounter::new(count).encode(family.encode_family(&labels)?)?;
    }
    Ok(())
}

impl Collector for RunCollector {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let s = &self.sources;
        let (live, c) = (&s.live, &s.link.counters);

        let info = &s.info;
        let labels = [
            ("model", info.model.as_str()),
            ("model_version", info.model_version.as_str()),
            ("version", env!("CARGO_PKG_VERSION")),
            ("mode", info.mode.as_str()),
            ("merge", info.merge.as_str()),
        ];
        let mut family = encoder.encode_descriptor(
            "info",
            "The run: model, model version, client version, execution and merge mode (always 1)",
            None,
            MetricType::Gauge,
        )?;
        ConstGauge::new(1i64).encode(family.encode_family(&labels)?)?;

        // The tick.
        counter(
            &mut encoder,
            "ticks",
            "Control ticks executed",
            load(&live.ticks),
        )?;
        counter(
            &mut encoder,
            "missed_deadlines",
            "Tick deadlines skipped after an overrun of a full period",
            load(&live.missed_deadlines),
        )?;
        let metric = encoder.encode_descriptor(
            "tick_period_error",
            "|tick interval - nominal period|",
            Some(&Unit::Seconds),
            MetricType::Histogram,
        )?;
        s.ticks.period_error_seconds.encode(metric)?;
        let held = [
            load(&live.starved_ticks),
            load(&live.startup_hold_ticks),
            load(&live.sync_wait_ticks),
        ];
        labelled_counters(
            &mut encoder,
            "held_ticks",
            "Ticks that held the arm instead of following a plan: starved (the plan ran out), \
             first_plan (none yet), sync_wait (sync mode waiting for its chunk)",
            "reason",
            HELD_REASONS.into_iter().zip(held),
        )?;
        counter(
            &mut encoder,
            "limited_ticks",
            "Ticks whose command a safety limit changed",
            load(&live.limited_ticks),
        )?;
        let mut family = encoder.encode_descriptor(
            "safety_interventions",
            "Ticks on which a safety limit changed a joint's command, by joint and kind",
            None,
            MetricType::Counter,
        )?;
        for (j, joint) in s.joints.iter().enumerate().take(MAX_DOF) {
            for kind in SafetyKind::ALL {
                let labels = [("joint", joint.as_str()), ("kind", kind.as_str())];
                ConstCounter::new(s.ticks.interventions(j, kind))
                    .encode(family.encode_family(&labels)?)?;
            }
        }

        // The link.
        counter(
            &mut encoder,
            "requests",
            "Observations sent to the policy server",
            load(&c.requests),
        )?;
        counter(
            &mut encoder,
            "inferences",
            "Chunks received and handed to the tick as plans",
            load(&c.inferences),
        )?;
        let metric = encoder.encode_descriptor(
            "round_trip",
            "Request sent to response received",
            Some(&Unit::Seconds),
            MetricType::Histogram,
        )?;
        s.link.round_trip_seconds.encode(metric)?;
        let dropped = [
            load(&c.stale_responses),
            load(&c.error_responses),
            load(&c.invalid_responses),
        ];
        labelled_counters(
            &mut encoder,
            "responses_dropped",
            "Responses that never became a plan: stale (u_sw past the chunk's end), refused (the \
             server answered with an error), invalid (broke the protocol; the stream is replaced)",
            "reason",
            DROP_REASONS.into_iter().zip(dropped),
        )?;
        labelled_counters(
            &mut encoder,
            "refused_responses",
            "Requests the server refused on the stream, by gRPC code",
            "code",
            refusal_codes().map(|(code, label)| (label, load(&c.refused_by_code[code]))),
        )?;
        counter(
            &mut encoder,
            "responses_out_of_range",
            "Invalid responses with a control point outside the widened action range",
            load(&c.refused_out_of_range),
        )?;
        counter(
            &mut encoder,
            "ccr_fallbacks",
            "CCR refits that could not be solved (the raw chunk ran instead)",
            load(&c.ccr_fallbacks),
        )?;
        counter(
            &mut encoder,
            "reconnects",
            "Policy sessions re-established after a break",
            load(&c.reconnects),
        )?;
        counter(
            &mut encoder,
            "rebalances",
            "Policy sessions moved to the least-loaded replica when the server asked (its maximum connection age)",
            load(&c.rebalances),
        )?;
        counter(
            &mut encoder,
            "connect_failures",
            "Failed connection attempts to the policy server",
            load(&c.connect_failures),
        )?;
        counter(
            &mut encoder,
            "stream_breaks",
            "Policy sessions that ended (stream error, close or silence)",
            load(&c.stream_breaks),
        )?;
        counter(
            &mut encoder,
            "response_timeouts",
            "Policy sessions ended because no response came in time",
            load(&c.response_timeouts),
        )?;
        let metric = encoder.encode_descriptor(
            "link_up",
            "Whether a policy session is up (1) or the arm is on its own (0)",
            None,
            MetricType::Gauge,
        )?;
        ConstGauge::new(i64::from(c.connected.load(Ordering::Relaxed))).encode(metric)?;
        counter(
            &mut encoder,
            "paced_requests",
            "Fresh observations not sent because the server's advised interval had not passed (server-advised pacing)",
            load(&c.paced_requests),
        )?;
        let metric = encoder.encode_descriptor(
            "advised_interval",
            "Chunk interval the server advised in its last response (0: none)",
            Some(&Unit::Seconds),
            MetricType::Gauge,
        )?;
        ConstGauge::new(f64::from(c.advised_interval_ms.load(Ordering::Relaxed)) / 1e3)
            .encode(metric)?;

        // The cameras.
        let mut family = encoder.encode_descriptor(
            "image_age",
            "Age of each camera image sent, at the tick whose observation carries it",
            Some(&Unit::Seconds),
            MetricType::Histogram,
        )?;
        for camera in &s.images.cameras {
            let labels = [("camera", camera.name.as_str())];
            camera.age_seconds.encode(family.encode_family(&labels)?)?;
        }
        labelled_counters(
            &mut encoder,
            "images_withheld",
            "Observations held back because this camera's image was missing or older than \
             max_image_age",
            "camera",
            s.images
                .cameras
                .iter()
                .map(|camera| (camera.name.as_str(), load(&camera.stale))),
        )?;
        counter(
            &mut encoder,
            "stale_image_ticks",
            "Ticks whose observation was held back for a missing or too old camera image",
            load(&s.images.stale_image_ticks),
        )?;
        Ok(())
    }
}
