//! Flags with every default in `--help`, taken from the settings' `Default`, so no doc comment
//! carries a hand-typed default that can drift from the code.

use std::collections::BTreeMap;
use std::ffi::OsString;

use clap::{Command, Parser};
use figment::value::{Dict, Value};
use serde::Serialize;

use crate::layers::{show, to_dict};

/// `cmd` with ` [default: X]` appended to the help of each of its arguments whose id is a key of
/// `S` with a value in `S::default()` (clap's derive names an argument after its field, so a flag
/// field `max_batch` matches the settings key `max_batch`). A key inside a table is spelled with
/// dots, so a flag of a nested key names it with `#[arg(id = "piper.speed_rate_pct")]`. Switches
/// (flags that take no value) and keys without a default (`Option` fields that are `None`) are left
/// as they are. Subcommands are not touched: apply it to one with
/// `cmd.mut_subcommand("run", document_defaults::<RunSettings>)` (see [`parse_with`]).
pub fn document_defaults<S: Serialize + Default>(cmd: Command) -> Command {
    let defaults = default_values::<S>();
    cmd.mut_args(|arg| {
        let Some(value) = defaults.get(arg.get_id().as_str()) else {
            return arg;
        };
        if !arg.get_action().takes_values() {
            return arg;
        }
        let note = format!("[default: {value}]");
        let help = match arg.get_help() {
            Some(h) => format!("{h} {note}"),
            None => note.clone(),
        };
        let long = arg.get_long_help().map(|h| format!("{h} {note}"));
        let arg = arg.help(help);
        match long {
            Some(h) => arg.long_help(h),
            None => arg,
        }
    })
}

/// Each key of `S::default()` and its value as a user would type it (empty if `S` cannot be
/// serialized: the help then shows no defaults rather than failing). The keys of a table are listed
/// one by one, dotted (`piper.speed_rate_pct`), not the table itself.
pub fn default_values<S: Serialize + Default>() -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    if let Ok(dict) = to_dict(&S::default()) {
        leaves("", &dict, &mut out);
    }
    out
}

/// The values of `dict` and of the tables inside it into `out`, keyed `prefix` + dotted path.
fn leaves(prefix: &str, dict: &Dict, out: &mut BTreeMap<String, String>) {
    for (key, value) in dict {
        let path = format!("{prefix}{key}");
        match value {
            Value::Dict(_, inner) => leaves(&format!("{path}."), inner, out),
            other => {
                out.insert(path, show(other));
            }
        }
    }
}

/// Parses the process's arguments into `C` with [`document_defaults`]`::<S>` applied, exiting as
/// `C::parse()` does on `--help`, `--version` or a usage error.
pub fn parse_flags<C: Parser, S: Serialize + Default>() -> C {
    try_parse_flags_from::<C, S, _, _>(std::env::args_os()).unwrap_or_else(|e| e.exit())
}

/// Parses the process's arguments into `C` after `edit` has changed its command, exiting as
/// `C::parse()` does on `--help`, `--version` or a usage error. For a binary whose settings belong
/// to a subcommand: `parse_with::<Cli>(|c| c.mut_subcommand("run", document_defaults::<RunSettings>))`.
pub fn parse_with<C: Parser>(edit: impl FnOnce(Command) -> Command) -> C {
    try_parse_with::<C, _, _>(std::env::args_os(), edit).unwrap_or_else(|e| e.exit())
}

/// [`parse_flags`] from `args` (the first is the binary name), returning clap's error (which is
/// also what `--help` and `--version` return: its text is the help).
pub fn try_parse_flags_from<C, S, I, T>(args: I) -> Result<C, clap::Error>
where
    C: Parser,
    S: Serialize + Default,
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    try_parse_with::<C, I, T>(args, document_defaults::<S>)
}

/// [`parse_with`] from `args` (the first is the binary name), returning clap's error (which is also
/// what `--help` and `--version` return: its text is the help).
pub fn try_parse_with<C, I, T>(
    args: I,
    edit: impl FnOnce(Command) -> Command,
) -> Result<C, clap::Error>
where
    C: Parser,
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let mut cmd = edit(C::command());
    let mut matches = cmd.try_get_matches_from_mut(args)?;
    C::from_arg_matches_mut(&mut matches).map_err(|e| e.format(&mut cmd))
}
