//! The merge: defaults < TOML file < environment variables with the binary's prefix < flags.
//!
//! Each layer becomes one figment provider whose metadata names it, so a type error says which
//! file, variable or flag held the value. Before the merge each layer's keys are checked against
//! the settings' keys (an unknown key fails, listing the valid ones in that source's spelling) and
//! older key names are renamed to the current ones.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use figment::value::{Dict, Map, Num, Value};
use figment::{Figment, Metadata, Profile, Provider};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::ConfigError;
use crate::keys::keys;

/// Metadata name of the defaults layer.
const DEFAULTS: &str = "the defaults";
/// Metadata name of the flags layer.
const FLAGS: &str = "command-line flags";
/// Metadata name of the environment layer.
const ENVIRONMENT: &str = "the environment";
/// Metadata name of the file layer (figment prints the path before it).
const FILE: &str = "TOML file";
/// Largest config file read, bytes (1 MiB; a deployment's file is a few KiB). The file must be a
/// regular file: a FIFO or a device is refused at once, naming it (see [`abp_files::read_bounded`]).
pub const MAX_CONFIG_FILE_BYTES: u64 = abp_files::MIB;

/// Where one binary's settings come from; [`Loader::load`] merges them.
///
/// The environment layer takes every variable that starts with the prefix: the rest of the name,
/// lower-cased, is the key (`ABP_SERVER_MAX_BATCH=8` sets `max_batch`), and the value is read like a
/// TOML value (`8`, `true`, `0.5`; anything else is a string). Keys are flat: nested tables come only
/// from the file.
#[derive(Debug, Clone)]
pub struct Loader {
    env_prefix: String,
    file: Option<PathBuf>,
    env: Option<Vec<(OsString, OsString)>>,
    flags: Option<Dict>,
    flags_error: Option<String>,
    aliases: Vec<(String, String)>,
}

impl Loader {
    /// A loader for a binary whose environment variables start with `env_prefix` (e.g. `ABP_SERVER_`).
    pub fn new(env_prefix: impl Into<String>) -> Self {
        Loader {
            env_prefix: env_prefix.into(),
            file: None,
            env: None,
            flags: None,
            flags_error: None,
            aliases: Vec::new(),
        }
    }

    /// The TOML file layer (`--config`); `None`: no file. The file must exist.
    pub fn file(mut self, path: Option<&Path>) -> Self {
        self.file = path.map(Path::to_path_buf);
        self
    }

    /// Reads the environment layer from `vars` instead of the process environment (tests, or a
    /// binary that filters its environment first).
    pub fn env_vars<I, K, V>(mut self, vars: I) -> Self
    where
        I: IntoIterator<Item = (K, V)>,
        K: Into<OsString>,
        V: Into<OsString>,
    {
        self.env = Some(
            vars.into_iter()
                .map(|(k, v)| (k.into(), v.into()))
                .collect(),
        );
        self
    }

    /// The flags layer: `flags` serialized, so it must serialize only the flags actually given
    /// (clap `Option` fields with `#[serde(skip_serializing_if = "Option::is_none")]`).
    pub fn flags<F: Serialize>(mut self, flags: &F) -> Self {
        match to_dict(flags) {
            Ok(dict) => self.flags = Some(dict),
            Err(e) => self.flags_error = Some(e),
        }
        self
    }

    /// Accepts `old` as an older name of the key `new` in every layer. A layer giving both with
    /// different values is an error; otherwise the higher layer wins whichever name it used.
    pub fn alias(mut self, old: impl Into<String>, new: impl Into<String>) -> Self {
        self.aliases.push((old.into(), new.into()));
        self
    }

    /// The merged settings: `S::default()` < file < environment < flags, each key from the highest
    /// layer that has it.
    pub fn load<S: Serialize + DeserializeOwned + Default>(&self) -> Result<S, ConfigError> {
        let known = keys::<S>();
        let defaults = to_dict(&S::default()).map_err(ConfigError::Serialize)?;
        let mut figment = Figment::from(Layer {
            metadata: Metadata::named(DEFAULTS).interpolater(|_, keys| keys.join(".")),
            dict: defaults,
        });
        if let Some(path) = &self.file {
            let dict = self.file_layer(path)?;
            let origin = format!("config file {}", path.display());
            let dict = self.checked(dict, &known, &origin, |k| format!("`{k}`"))?;
            figment = figment.merge(Layer {
                metadata: Metadata::from(FILE, path.as_path())
                    .interpolater(|_, keys| keys.join(".")),
                dict,
            });
        }
        let prefix = self.env_prefix.clone();
        let env = self.env_layer()?;
        let dict = self.checked(env, &known, ENVIRONMENT, |k| {
            format!("{prefix}{}", k.to_uppercase())
        })?;
        figment = figment.merge(Layer {
            metadata: Metadata::named(ENVIRONMENT)
                .interpolater(move |_, keys| format!("{prefix}{}", keys.join("_").to_uppercase())),
            dict,
        });
        if let Some(e) = &self.flags_error {
            return Err(ConfigError::Serialize(e.clone()));
        }
        if let Some(flags) = &self.flags {
            let dict = self.checked(flags.clone(), &known, FLAGS, flag_name)?;
            figment = figment.merge(Layer {
                metadata: Metadata::named(FLAGS).interpolater(|_, keys| flag_name(&keys.join("."))),
                dict,
            });
        }
        figment.extract().map_err(|source| ConfigError::Invalid {
            source: Box::new(source),
        })
    }

    /// The file's top-level table.
    fn file_layer(&self, path: &Path) -> Result<Dict, ConfigError> {
        use figment::providers::{Format as _, Toml};
        let text =
            abp_files::read_to_string_bounded(path, MAX_CONFIG_FILE_BYTES).map_err(|source| {
                ConfigError::Read {
                    path: path.to_path_buf(),
                    source,
                }
            })?;
        let mut map = Toml::string(&text)
            .data()
            .map_err(|source| ConfigError::Toml {
                path: path.to_path_buf(),
                source: Box::new(source),
            })?;
        Ok(map.remove(&Profile::Default).unwrap_or_default())
    }

    /// The variables with the prefix, keyed by the rest of the name in lower case.
    fn env_layer(&self) -> Result<Dict, ConfigError> {
        let vars = match &self.env {
            Some(vars) => vars.clone(),
            None => std::env::vars_os().collect(),
        };
        let mut dict = Dict::new();
        for (name, value) in vars {
            let Some(key) = name
                .to_str()
                .and_then(|n| n.strip_prefix(self.env_prefix.as_str()))
            else {
                continue;
            };
            let value = value.into_string().map_err(|_| ConfigError::NotUnicode {
                name: name.to_string_lossy().into_owned(),
            })?;
            let value = match value.parse::<Value>() {
                Ok(v) => v,
                Err(never) => match never {},
            };
            dict.insert(key.to_lowercase(), value);
        }
        Ok(dict)
    }

    /// `dict` with older key names renamed, after checking that every key is one of `known`
    /// (skipped when `known` is empty: serde's `deny_unknown_fields` still applies).
    fn checked(
        &self,
        mut dict: Dict,
        known: &[&str],
        origin: &str,
        spell: impl Fn(&str) -> String,
    ) -> Result<Dict, ConfigError> {
        for (old, new) in &self.aliases {
            let Some(old_value) = dict.remove(old) else {
                continue;
            };
            match dict.get(new) {
                Some(new_value) if !same(new_value, &old_value) => {
                    return Err(ConfigError::AliasConflict {
                        origin: origin.to_owned(),
                        old: spell(old),
                        old_value: show(&old_value),
                        new: spell(new),
                        new_value: show(new_value),
                    });
                }
                Some(_) => {}
                None => {
                    dict.insert(new.clone(), old_value);
                }
            }
        }
        if known.is_empty() {
            return Ok(dict);
        }
        if let Some(key) = dict.keys().find(|k| !known.contains(&k.as_str())) {
            let valid = known
                .iter()
                .copied()
                .chain(self.aliases.iter().map(|(old, _)| old.as_str()))
                .map(&spell)
                .collect::<Vec<_>>()
                .join(", ");
            return Err(ConfigError::UnknownKey {
                key: spell(key),
                origin: origin.to_owned(),
                valid,
            });
        }
        Ok(dict)
    }
}

/// One layer: a table and the metadata that names its source.
struct Layer {
    metadata: Metadata,
    dict: Dict,
}

impl Provider for Layer {
    fn metadata(&self) -> Metadata {
        self.metadata.clone()
    }

    fn data(&self) -> Result<Map<Profile, Dict>, figment::Error> {
        Ok(Profile::Default.collect(self.dict.clone()))
    }
}

/// `value` as a table of top-level keys (`None` fields skipped by its `Serialize` are absent).
pub(crate) fn to_dict<T: Serialize>(value: &T) -> Result<Dict, String> {
    match Value::serialize(value) {
        Ok(Value::Dict(_, dict)) => Ok(dict),
        Ok(other) => Err(format!(
            "expected a struct of settings, found {}",
            other.to_actual()
        )),
        Err(e) => Err(e.to_string()),
    }
}

/// The flag spelling of a key: `max_batch` -> `--max-batch`.
fn flag_name(key: &str) -> String {
    format!("--{}", key.replace('_', "-"))
}

/// Two values equal as data (figment's `PartialEq` would compare their source tags too): numbers
/// by value, so `4096` and `4096.0` agree.
fn same(a: &Value, b: &Value) -> bool {
    match (a.to_num(), b.to_num()) {
        (Some(x), Some(y)) => as_f64(x) == as_f64(y),
        _ => show(a) == show(b),
    }
}

/// A number as `f64`, whatever its width.
fn as_f64(n: Num) -> Option<f64> {
    #[allow(clippy::cast_precision_loss)] // only compared for equality; exact below 2^53
    n.to_u128()
        .map(|u| u as f64)
        .or_else(|| n.to_i128().map(|i| i as f64))
        .or_else(|| n.to_f64())
}

/// A value as a user would type it (strings without quotes, `60.0` as `60`).
pub(crate) fn show(value: &Value) -> String {
    match value {
        Value::String(_, s) => s.clone(),
        Value::Char(_, c) => c.to_string(),
        Value::Bool(_, b) => b.to_string(),
        Value::Num(_, n) => n
            .to_u128()
            .map(|u| u.to_string())
            .or_else(|| n.to_i128().map(|i| i.to_string()))
            .or_else(|| n.to_f64().map(|f| f.to_string()))
            .unwrap_or_default(),
        other => toml::Value::try_from(other)
            .map(|v| v.to_string())
            .unwrap_or_else(|_| format!("{other:?}")),
    }
}

#[cfg(test)]
mod file_tests {
    use super::*;

    /// `file_layer(path)` on a thread; a read that never returns fails the test (a bound on the
    /// defect of a FIFO hanging start-up, not a speed target).
    fn file_layer_in_bounded_time(path: &Path) -> Result<Dict, ConfigError> {
        let path = path.to_owned();
        abp_files::testing::within_hang_bound(move || Loader::new("ABP_TEST_").file_layer(&path))
            .expect("reading the config file blocked")
    }

    #[test]
    fn a_config_file_that_is_a_device_or_a_fifo_is_refused_at_once_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("server.toml");
        abp_files::testing::make_fifo(&fifo).unwrap();
        for (path, what) in [
            (Path::new("/dev/zero"), "a character device"),
            (fifo.as_path(), "a FIFO"),
        ] {
            let err = file_layer_in_bounded_time(path).unwrap_err();
            assert!(matches!(err, ConfigError::Read { .. }), "{err:?}");
            assert_eq!(
                err.to_string(),
                format!(
                    "config file: {} is {what}, not a regular file",
                    path.display()
                )
            );
        }
    }

    #[test]
    fn a_config_file_over_one_mib_is_refused_and_one_within_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        let mut text = String::from("a = 1\n");
        text.push_str(&"#".repeat(MAX_CONFIG_FILE_BYTES as usize + 1 - text.len()));
        std::fs::write(&path, &text).unwrap();
        let err = file_layer_in_bounded_time(&path).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!(
                "config file: {} is 1048577 bytes, more than the 1048576 bytes allowed",
                path.display()
            )
        );
        text.pop();
        std::fs::write(&path, &text).unwrap();
        let dict = file_layer_in_bounded_time(&path).unwrap();
        assert_eq!(dict.get("a").map(show).as_deref(), Some("1"), "{dict:?}");
    }
}
