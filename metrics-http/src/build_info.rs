//! `abp_build_info{binary,version,profile,arch} 1`: which build of which binary a target runs, so
//! that a fleet's versions can be counted and a mixed rollout seen (`count by (version)
//! (abp_build_info)`). Both binaries export it under the same name, told apart by `binary`.

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::gauge::ConstGauge;

/// Name of the family (no prefix is added: register the collector at a registry's root).
pub const BUILD_INFO: &str = "abp_build_info";

/// Encodes the one `abp_build_info` series of a binary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BuildInfo {
    /// The binary's name, e.g. `abp-server`.
    pub binary: &'static str,
    /// The binary crate's version (its `CARGO_PKG_VERSION`).
    pub version: &'static str,
}

impl BuildInfo {
    /// `release` for an optimised build without debug assertions, `debug` otherwise.
    pub const PROFILE: &'static str = if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    };
}

impl Collector for BuildInfo {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let labels = [
            ("binary", self.binary),
            ("version", self.version),
            ("profile", Self::PROFILE),
            ("arch", std::env::consts::ARCH),
        ];
        let mut family = encoder.encode_descriptor(
            BUILD_INFO,
            "The running build: binary, version, build profile and CPU architecture (always 1)",
            None,
            MetricType::Gauge,
        )?;
        ConstGauge::new(1i64).encode(family.encode_family(&labels)?)
    }
}

#[cfg(test)]
mod tests {
    use prometheus_client::registry::Registry;

    use super::*;
    use crate::format::{Format, encode};

    #[test]
    fn one_series_with_the_build_s_labels_in_both_formats() {
        let mut registry = Registry::default();
        registry.register_collector(Box::new(BuildInfo {
            binary: "abp-test",
            version: "9.8.7",
        }));
        let series = format!(
            "abp_build_info{{binary=\"abp-test\",version=\"9.8.7\",profile=\"{}\",arch=\"{}\"}} 1\n",
            BuildInfo::PROFILE,
            std::env::consts::ARCH
        );
        for format in [Format::OpenMetrics, Format::Text] {
            let text = encode(&registry, format);
            assert!(text.contains("# TYPE abp_build_info gauge\n"), "{text}");
            assert!(text.contains(&series), "{text}");
        }
    }
}
