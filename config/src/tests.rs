//! The layering as a binary uses it: precedence, unknown keys, type errors, aliases, help text,
//! print-config round trip.

use std::path::{Path, PathBuf};

use clap::Parser;
use serde::{Deserialize, Serialize};

use crate::{ConfigError, Loader, keys, parse_flags, to_toml, try_parse_flags_from};

const PREFIX: &str = "ABP_TEST_";

/// Four keys, one per layer that may set it last, plus a few types.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Settings {
    a: u32,
    b: u32,
    c: u32,
    d: u32,
    rate_hz: f64,
    name: String,
    fast: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    model: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    limit: Option<usize>,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            a: 1,
            b: 1,
            c: 1,
            d: 1,
            rate_hz: 30.0,
            name: "robot".into(),
            fast: false,
            model: None,
            limit: None,
        }
    }
}

/// The flags: same names, only the given ones serialized.
#[derive(Debug, Default, Parser, Serialize)]
#[command(name = "abp-test")]
struct Flags {
    /// Key a.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    a: Option<u32>,
    /// Key b.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    b: Option<u32>,
    /// Key c.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    c: Option<u32>,
    /// Key d.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    d: Option<u32>,
    /// Control rate.
    #[arg(long, value_name = "HZ")]
    #[serde(skip_serializing_if = "Option::is_none")]
    rate_hz: Option<f64>,
    /// Robot name.
    ///
    /// A second paragraph, only in --help's long form.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    name: Option<String>,
    /// Go fast.
    #[arg(long)]
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    fast: bool,
    /// Model directory (no default).
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    model: Option<PathBuf>,
    /// Not a settings key: must not get a default.
    #[arg(long)]
    #[serde(skip)]
    config: Option<PathBuf>,
}

fn flags(args: &[&str]) -> Flags {
    try_parse_flags_from::<Flags, Settings, _, _>(
        std::iter::once("abp-test").chain(args.iter().copied()),
    )
    .unwrap()
}

fn write(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("c.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// A loader that reads `env` instead of the process environment.
fn loader(env: &[(&str, &str)]) -> Loader {
    Loader::new(PREFIX).env_vars(env.iter().map(|&(k, v)| (k, v)))
}

#[test]
fn each_layer_beats_the_one_below_and_only_for_the_keys_it_sets() {
    let dir = tempfile::tempdir().unwrap();
    let file = write(dir.path(), "b = 2\nc = 2\nd = 2\n");
    let s: Settings = loader(&[("ABP_TEST_C", "3"), ("ABP_TEST_D", "3")])
        .file(Some(&file))
        .flags(&flags(&["--d", "4"]))
        .load()
        .unwrap();
    assert_eq!((s.a, s.b, s.c, s.d), (1, 2, 3, 4));
    assert_eq!(
        s,
        Settings {
            a: 1,
            b: 2,
            c: 3,
            d: 4,
            ..Settings::default()
        }
    );

    // No file, no variables, no flags: exactly the defaults.
    let s: Settings = loader(&[]).flags(&flags(&[])).load().unwrap();
    assert_eq!(s, Settings::default());
    // Variables of other prefixes are ignored.
    let s: Settings = loader(&[("ABP_OTHER_A", "9"), ("ABP_TESTA", "9"), ("PATH", "/bin")])
        .load()
        .unwrap();
    assert_eq!(s, Settings::default());
}

#[test]
fn environment_values_are_typed_like_toml_values() {
    let s: Settings = loader(&[
        ("ABP_TEST_RATE_HZ", "100"),
        ("ABP_TEST_NAME", "arm-1"),
        ("ABP_TEST_FAST", "true"),
        ("ABP_TEST_MODEL", "models/oracle"),
        ("ABP_TEST_LIMIT", "8"),
    ])
    .load()
    .unwrap();
    assert_eq!(
        (s.rate_hz, s.name.as_str(), s.fast, s.model, s.limit),
        (
            100.0,
            "arm-1",
            true,
            Some(PathBuf::from("models/oracle")),
            Some(8)
        )
    );
}

#[test]
fn an_unknown_key_in_the_file_is_refused_naming_the_file_and_the_valid_keys() {
    let dir = tempfile::tempdir().unwrap();
    let file = write(dir.path(), "modle = \"x\"\n");
    let err = loader(&[])
        .file(Some(&file))
        .load::<Settings>()
        .unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, ConfigError::UnknownKey { .. }), "{err:?}");
    assert!(text.contains("`modle`"), "{text}");
    assert!(text.contains(&file.display().to_string()), "{text}");
    assert!(
        text.contains("`model`, `limit`") || text.contains("`model`"),
        "{text}"
    );
    for key in keys::<Settings>() {
        assert!(text.contains(&format!("`{key}`")), "{key}: {text}");
    }
}

#[test]
fn an_unknown_prefixed_variable_is_refused_naming_it_and_the_valid_variables() {
    let err = loader(&[("ABP_TEST_MODLE", "x")])
        .load::<Settings>()
        .unwrap_err();
    let text = err.to_string();
    assert!(text.contains("ABP_TEST_MODLE"), "{text}");
    assert!(text.contains("environment"), "{text}");
    assert!(
        text.contains("ABP_TEST_MODEL") && text.contains("ABP_TEST_RATE_HZ"),
        "{text}"
    );
}

#[test]
fn a_type_error_names_the_key_and_its_source() {
    let dir = tempfile::tempdir().unwrap();
    let file = write(dir.path(), "a = \"many\"\n");
    let text = loader(&[])
        .file(Some(&file))
        .load::<Settings>()
        .unwrap_err()
        .to_string();
    assert!(text.contains("\"a\""), "{text}");
    assert!(text.contains("c.toml"), "{text}");
    assert!(text.contains("expected u32"), "{text}");

    let text = loader(&[("ABP_TEST_B", "-3")])
        .load::<Settings>()
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("ABP_TEST_B") && text.contains("environment"),
        "{text}"
    );

    let text = loader(&[("ABP_TEST_FAST", "sometimes")])
        .load::<Settings>()
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("ABP_TEST_FAST") && text.contains("bool"),
        "{text}"
    );
}

#[test]
fn file_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("none.toml");
    let err = loader(&[])
        .file(Some(&missing))
        .load::<Settings>()
        .unwrap_err();
    assert!(matches!(err, ConfigError::Read { .. }));
    assert!(err.to_string().contains("none.toml"), "{err}");
    assert!(std::error::Error::source(&err).is_some());

    let bad = write(dir.path(), "a = = 1\n");
    let err = loader(&[]).file(Some(&bad)).load::<Settings>().unwrap_err();
    assert!(matches!(err, ConfigError::Toml { .. }), "{err:?}");
    assert!(err.to_string().contains("c.toml"), "{err}");
}

#[test]
fn an_older_key_name_is_renamed_per_layer_and_a_conflict_in_one_layer_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let l = |env: &[(&str, &str)], file: &str| {
        let file = write(dir.path(), file);
        loader(env)
            .alias("old_b", "b")
            .file(Some(&file))
            .load::<Settings>()
    };
    assert_eq!(l(&[], "old_b = 5\n").unwrap().b, 5);
    assert_eq!(l(&[], "old_b = 5\nb = 5\n").unwrap().b, 5);
    // A higher layer wins whichever name each layer uses.
    assert_eq!(l(&[("ABP_TEST_B", "7")], "old_b = 5\n").unwrap().b, 7);
    assert_eq!(l(&[("ABP_TEST_OLD_B", "7")], "b = 5\n").unwrap().b, 7);
    let err = l(&[], "old_b = 5\nb = 6\n").unwrap_err();
    assert!(matches!(err, ConfigError::AliasConflict { .. }), "{err:?}");
    assert!(err.to_string().contains("disagree"), "{err}");
    // The older name is a valid key in the unknown-key list.
    assert!(
        l(&[], "zzz = 1\n")
            .unwrap_err()
            .to_string()
            .contains("`old_b`")
    );
}

#[test]
fn help_shows_every_default_from_the_settings_and_no_others() {
    let err = try_parse_flags_from::<Flags, Settings, _, _>(["abp-test", "--help"]).unwrap_err();
    assert_eq!(err.kind(), clap::error::ErrorKind::DisplayHelp);
    let help = err.to_string();
    for want in [
        "Key a [default: 1]",
        "Control rate [default: 30]",
        "A second paragraph, only in --help's long form. [default: robot]",
    ] {
        assert!(help.contains(want), "{want}: {help}");
    }
    // Switches, keys without a default and non-settings flags get none.
    assert_eq!(help.matches("[default:").count(), 6, "{help}");
    let short = try_parse_flags_from::<Flags, Settings, _, _>(["abp-test", "-h"])
        .unwrap_err()
        .to_string();
    assert!(short.contains("Robot name [default: robot]"), "{short}");
    // The long help keeps the second paragraph and gets the default at its end.
    assert!(!short.contains("second paragraph"), "{short}");
    // A parse with the documented command still fills only the given flags.
    let f = flags(&["--rate-hz", "50"]);
    assert_eq!((f.rate_hz, f.a, f.config), (Some(50.0), None, None));
    let _ = parse_flags::<Flags, Settings>; // the process-argument entry point exists
}

#[test]
fn printed_settings_read_back_as_a_file_give_the_same_settings() {
    let dir = tempfile::tempdir().unwrap();
    let s: Settings = loader(&[("ABP_TEST_C", "3"), ("ABP_TEST_MODEL", "m")])
        .flags(&flags(&["--rate-hz", "12.5", "--fast"]))
        .load()
        .unwrap();
    let text = to_toml(&s).unwrap();
    assert!(
        text.contains("rate_hz = 12.5") && text.contains("model = \"m\""),
        "{text}"
    );
    // A key without a value is named, as a comment, and is not given a value.
    assert!(text.starts_with("# unset: limit\n"), "{text}");
    assert!(!text.contains("limit ="), "{text}");
    let file = write(dir.path(), &text);
    let back: Settings = loader(&[]).file(Some(&file)).load().unwrap();
    assert_eq!(back, s);
}

/// Settings with a table, for the dotted-key defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Nested {
    rate_hz: f64,
    arm: Arm,
}

/// The table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Arm {
    speed_pct: u8,
}

impl Default for Nested {
    fn default() -> Self {
        Nested {
            rate_hz: 30.0,
            arm: Arm::default(),
        }
    }
}

impl Default for Arm {
    fn default() -> Self {
        Arm { speed_pct: 50 }
    }
}

/// A binary whose settings belong to its `run` subcommand.
#[derive(Debug, Parser)]
#[command(name = "abp-nested")]
struct NestedCli {
    #[command(subcommand)]
    command: NestedCommand,
}

#[derive(Debug, clap::Subcommand)]
enum NestedCommand {
    /// Run.
    Run {
        /// Control rate.
        #[arg(long = "rate")]
        rate_hz: Option<f64>,
        /// Arm speed (a key of the `arm` table).
        #[arg(long = "speed-pct", id = "arm.speed_pct")]
        speed_pct: Option<u8>,
    },
}

#[test]
fn defaults_of_table_keys_are_dotted_and_subcommands_are_documented_through_parse_with() {
    let defaults = crate::default_values::<Nested>();
    assert_eq!(
        defaults.get("arm.speed_pct").map(String::as_str),
        Some("50")
    );
    assert_eq!(defaults.get("rate_hz").map(String::as_str), Some("30"));
    assert!(!defaults.contains_key("arm"));
    let edit = |c: clap::Command| c.mut_subcommand("run", crate::document_defaults::<Nested>);
    let help = crate::try_parse_with::<NestedCli, _, _>(["abp-nested", "run", "--help"], edit)
        .unwrap_err()
        .to_string();
    assert!(help.contains("Control rate [default: 30]"), "{help}");
    assert!(help.contains("[default: 50]"), "{help}");
    let cli =
        crate::try_parse_with::<NestedCli, _, _>(["abp-nested", "run", "--speed-pct", "7"], edit)
            .unwrap();
    let NestedCommand::Run { rate_hz, speed_pct } = cli.command;
    assert_eq!((rate_hz, speed_pct), (None, Some(7)));
}
