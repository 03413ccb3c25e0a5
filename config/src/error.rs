//! Why a binary's settings could not be loaded, naming the source (file, environment variable, flag).

use std::path::PathBuf;

/// Why the merged settings are unusable. Every variant names where the bad input came from; unknown
/// keys also list the valid ones.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The config file could not be read (missing, not a regular file, over its bound).
    #[error("config file: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why, naming the file and the OS cause.
        #[source]
        source: abp_files::FileError,
    },
    /// The config file is not valid TOML.
    #[error("config file {path}: {source}")]
    Toml {
        /// The file.
        path: PathBuf,
        /// The parser's message (line and column); boxed, figment's error is large.
        #[source]
        source: Box<figment::Error>,
    },
    /// A key that the settings do not have.
    #[error("unknown key {key} in {origin}: expected one of {valid}")]
    UnknownKey {
        /// The key as that source spells it (`modle`, `ABP_SERVER_MODLE`).
        key: String,
        /// The source: `config file PATH`, `the environment`, `command-line flags`.
        origin: String,
        /// The valid keys, spelled the same way, comma-separated.
        valid: String,
    },
    /// A setting and its older name were both given, with different values.
    #[error(
        "{origin}: {old} {old_value} and {new} {new_value} disagree ({old} is the older name of {new}; give one)"
    )]
    AliasConflict {
        /// The source that gave both.
        origin: String,
        /// The older key.
        old: String,
        /// Its value.
        old_value: String,
        /// The current key.
        new: String,
        /// Its value.
        new_value: String,
    },
    /// An environment variable with the binary's prefix whose value is not Unicode.
    #[error("environment variable {name}: the value is not valid Unicode")]
    NotUnicode {
        /// The variable (lossily decoded).
        name: String,
    },
    /// A value has the wrong type or is out of the type's range; figment's message names the key as
    /// its source spells it and the source (`for key "ABP_SERVER_MAX_BATCH" in the environment`).
    #[error("invalid configuration: {source}")]
    Invalid {
        /// Every error figment found (its text names key and source of each); boxed, it is large.
        #[source]
        source: Box<figment::Error>,
    },
    /// The settings or the flags could not be serialized (a type TOML cannot hold).
    #[error("cannot serialize the settings: {0}")]
    Serialize(String),
}
