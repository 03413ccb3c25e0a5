//! `--print-config`: the effective settings as TOML, which read back as a config file give the
//! same settings.

use serde::Serialize;

use crate::error::ConfigError;

/// `settings` as a TOML document (keys without a value, `None`, are left out).
pub fn to_toml<S: Serialize>(settings: &S) -> Result<String, ConfigError> {
    toml::to_string_pretty(settings).map_err(|e| ConfigError::Serialize(e.to_string()))
}
