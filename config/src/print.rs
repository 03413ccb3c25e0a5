//! `--print-config`: the effective settings as TOML, which read back as a config file give the
//! same settings, with every key the settings accept: one that has no value (`None`, its default is
//! derived at start-up) is named in a comment, so the output lists every key an operator can set.

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::ConfigError;
use crate::keys::keys;

/// Comment line prefix naming a key without a value in [`to_toml`]'s output.
pub const UNSET_PREFIX: &str = "# unset: ";

/// `settings` as a TOML document: `# unset: KEY` lines for the keys without a value, then the keys
/// with one.
pub fn to_toml<S: Serialize + DeserializeOwned>(settings: &S) -> Result<String, ConfigError> {
    let text =
        toml::to_string_pretty(settings).map_err(|e| ConfigError::Serialize(e.to_string()))?;
    let table: toml::Table =
        toml::from_str(&text).map_err(|e| ConfigError::Serialize(e.to_string()))?;
    let mut out = String::new();
    for key in keys::<S>().into_iter().filter(|k| !table.contains_key(*k)) {
        out.push_str(UNSET_PREFIX);
        out.push_str(key);
        out.push('\n');
    }
    out.push_str(&text);
    Ok(out)
}
