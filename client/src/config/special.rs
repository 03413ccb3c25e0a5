//! The flags of `run` that are not plain overrides of one key, folded into the merged settings so
//! that `--print-config` shows their effect: `--merge` and `--merge-set`, `--goal` and `--extra`,
//! `--goal-at`, `--camera`.

use std::path::Path;
use std::time::Duration;

use super::{CameraSettings, ConfigError, GOAL_EXTRA, RunArgs, RunSettings, ScheduleEntry};
use crate::link::extras::{Extras, parse_named, parse_values};
use crate::merge::{MergeMode, MergeSettings};

/// `settings` (the merged layers) with the special flags of `args` applied.
///
/// - `--merge MODE`: the merged `[merge]` when it names `MODE`, else `MODE`'s defaults; then each
///   `--merge-set KEY=VALUE` on top.
/// - `--extra` and `--goal` beat `[extras]`, `goal` and the `extras_file`'s content: when either is
///   given, all of them are folded into `[extras]` (`goal` and `extras_file` then unset), in order.
/// - `--goal-at T=V,...`: one more `[[schedule]]` entry each, after the merged ones.
/// - `--camera NAME=SOURCE`: replaces the source of the `[[camera]]` of that name (keeping its
///   encoding keys), or adds one.
///
/// # Errors
/// [`ConfigError`] naming the bad flag, or the extras file that could not be read.
pub(super) fn fold(args: &RunArgs, mut settings: RunSettings) -> Result<RunSettings, ConfigError> {
    settings.merge = merge_settings(settings.merge, args.merge, &args.merge_set)?;
    if !args.extra.is_empty() || args.goal.is_some() {
        let mut extras = base_extras(&settings)?;
        for text in &args.extra {
            let (name, values) =
                parse_named(text).map_err(|e| ConfigError::Invalid(format!("--extra: {e}")))?;
            extras.insert(name, values);
        }
        if let Some(goal) = &args.goal {
            let values =
                parse_values(goal).map_err(|e| ConfigError::Invalid(format!("--goal: {e}")))?;
            extras.insert(GOAL_EXTRA.to_owned(), values);
        }
        settings.extras = extras;
        settings.goal = None;
        settings.extras_file = None;
    }
    for text in &args.goal_at {
        let (at, values) = parse_named(text)
            .map_err(|e| ConfigError::Invalid(format!("--goal-at: {e} (expected T=V,V,...)")))?;
        let at_s: f64 = at.parse().map_err(|_| {
            ConfigError::Invalid(format!("--goal-at: `{at}` is not a time in seconds"))
        })?;
        seconds("--goal-at time", at_s)?;
        settings.schedule.push(ScheduleEntry {
            at_s,
            goal: Some(values),
            extras: None,
        });
    }
    for text in &args.camera {
        let (name, source) = text
            .split_once('=')
            .map(|(n, s)| (n.trim(), s.trim()))
            .filter(|(n, s)| !n.is_empty() && !s.is_empty())
            .ok_or_else(|| {
                ConfigError::Invalid(format!(
                    "--camera {text}: expected NAME=SOURCE, e.g. --camera front=v4l2:/dev/video0"
                ))
            })?;
        match settings.camera.iter_mut().find(|c| c.name == name) {
            Some(camera) => source.clone_into(&mut camera.source),
            None => settings.camera.push(CameraSettings {
                name: name.to_owned(),
                source: source.to_owned(),
                ..CameraSettings::default()
            }),
        }
    }
    Ok(settings)
}

/// The extras the settings give, lowest precedence first: `[extras]`, `goal`, the `extras_file`.
///
/// # Errors
/// [`ConfigError::Read`] or [`ConfigError::ExtrasFile`] for the extras file.
pub(super) fn base_extras(settings: &RunSettings) -> Result<Extras, ConfigError> {
    let mut base = settings.extras.clone();
    if let Some(goal) = &settings.goal {
        base.insert(GOAL_EXTRA.to_owned(), goal.clone());
    }
    if let Some(path) = &settings.extras_file {
        base.extend(load_extras_file(path)?);
    }
    Ok(base)
}

/// `s` seconds as a duration; `what` names the setting in the error.
///
/// # Errors
/// [`ConfigError::Invalid`] for a negative or non-finite number.
pub(super) fn seconds(what: &str, s: f64) -> Result<Duration, ConfigError> {
    Duration::try_from_secs_f64(s).map_err(|_| {
        ConfigError::Invalid(format!(
            "{what} = {s} must be a non-negative number of seconds"
        ))
    })
}

/// Largest extras file read, bytes (1 MiB: about 100 000 numbers as JSON).
const MAX_EXTRAS_FILE_BYTES: u64 = abp_files::MIB;

/// The JSON object `{"name": [values...]}` in `path`, a regular file of at most
/// [`MAX_EXTRAS_FILE_BYTES`] (a FIFO or `/dev/zero` is refused at once, naming the file).
fn load_extras_file(path: &Path) -> Result<Extras, ConfigError> {
    let text =
        abp_files::read_to_string_bounded(path, MAX_EXTRAS_FILE_BYTES).map_err(|source| {
            ConfigError::Read {
                path: path.to_owned(),
                source,
            }
        })?;
    serde_json::from_str::<Extras>(&text).map_err(|e| ConfigError::ExtrasFile {
        path: path.to_owned(),
        message: format!("expected {{\"name\": [numbers...]}}: {e}"),
    })
}

/// The merge mode and its settings: `mode` (the merged `[merge]` applies when it names the same
/// mode, else that mode's defaults), then each `KEY=VALUE` of `sets`.
fn merge_settings(
    merged: MergeSettings,
    mode: Option<MergeMode>,
    sets: &[String],
) -> Result<MergeSettings, ConfigError> {
    let mut merge = match mode {
        Some(mode) if merged.mode() == mode => merged,
        Some(mode) => MergeSettings::defaults_for(mode),
        None => merged,
    };
    for pair in sets {
        let (key, value) = pair.split_once('=').ok_or_else(|| {
            ConfigError::Invalid(format!("--merge-set {pair}: expected KEY=VALUE"))
        })?;
        merge = merge
            .with(key.trim(), value.trim())
            .map_err(|e| ConfigError::Invalid(format!("--merge-set: {e}")))?;
    }
    Ok(merge)
}

#[cfg(test)]
mod extras_file_tests {
    use super::*;

    /// `load_extras_file` on a thread; a read that never returns fails the test (a bound on the
    /// defect of a FIFO hanging start-up, not a speed target).
    fn load_in_bounded_time(path: &Path) -> Result<Extras, ConfigError> {
        let path = path.to_owned();
        abp_files::testing::within_hang_bound(move || load_extras_file(&path))
            .expect("reading the extras file blocked")
    }

    #[test]
    fn endless_devices_and_fifos_are_refused_at_once_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("extras.json");
        abp_files::testing::make_fifo(&fifo).unwrap();
        let link = dir.path().join("link.json");
        std::os::unix::fs::symlink("/dev/urandom", &link).unwrap();
        for (path, what) in [
            (Path::new("/dev/zero"), "a character device"),
            (link.as_path(), "a character device"),
            (fifo.as_path(), "a FIFO"),
        ] {
            let err = load_in_bounded_time(path).unwrap_err();
            assert!(matches!(err, ConfigError::Read { .. }), "{err:?}");
            assert_eq!(
                err.to_string(),
                format!(
                    "extras file: {} is {what}, not a regular file",
                    path.display()
                )
            );
        }
    }

    #[test]
    fn an_extras_file_over_one_mib_is_refused_and_one_within_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("extras.json");
        // Valid JSON of exactly the bound plus one byte: refused from its size, never parsed.
        let mut text = String::from("{\"goal\": [0.5]}");
        text.push_str(&" ".repeat(MAX_EXTRAS_FILE_BYTES as usize + 1 - text.len()));
        std::fs::write(&path, &text).unwrap();
        let err = load_extras_file(&path).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!(
                "extras file: {} is 1048577 bytes, more than the 1048576 bytes allowed",
                path.display()
            )
        );
        text.pop();
        std::fs::write(&path, &text).unwrap();
        let extras = load_extras_file(&path).unwrap();
        assert_eq!(extras.get("goal").map(Vec::as_slice), Some(&[0.5_f32][..]));
    }
}
