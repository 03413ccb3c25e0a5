//! A bounded directory listing.

use std::path::{Path, PathBuf};

use crate::error::FileError;

/// The paths of the entries of `dir` that `keep` accepts, in name order, at most `max_entries` of
/// them. Entries that vanish or cannot be read while listing are skipped (a listing is a snapshot).
///
/// Memory is bounded by `max_entries`: the listing stops at the first kept entry past the bound.
/// Nothing is opened but the directory itself (without blocking: a FIFO given as the directory is
/// refused by the OS at once).
///
/// # Errors
/// [`FileError::List`] if `dir` cannot be listed (missing, not a directory, no permission);
/// [`FileError::TooManyEntries`] past the bound.
pub fn list_dir(
    dir: &Path,
    max_entries: usize,
    mut keep: impl FnMut(&Path) -> bool,
) -> Result<Vec<PathBuf>, FileError> {
    let listing = std::fs::read_dir(dir).map_err(|source| FileError::List {
        path: dir.to_owned(),
        source,
    })?;
    let mut paths = Vec::new();
    for entry in listing.filter_map(Result::ok) {
        let path = entry.path();
        if !keep(&path) {
            continue;
        }
        if paths.len() == max_entries {
            return Err(FileError::TooManyEntries {
                path: dir.to_owned(),
                max_entries,
            });
        }
        paths.push(path);
    }
    paths.sort();
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_entries_come_sorted_and_the_bound_counts_only_them() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["c.png", "a.png", "b.txt", "d.txt", "e.txt"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        let png = |p: &Path| p.extension().is_some_and(|e| e == "png");
        let paths = list_dir(dir.path(), 2, png).unwrap();
        assert_eq!(paths, [dir.path().join("a.png"), dir.path().join("c.png")]);
        let err = list_dir(dir.path(), 1, png).unwrap_err();
        assert!(
            matches!(err, FileError::TooManyEntries { max_entries: 1, .. }),
            "{err:?}"
        );
        assert_eq!(
            err.to_string(),
            format!("{} holds more than 1 entries", dir.path().display())
        );
        assert_eq!(list_dir(dir.path(), 5, |_| true).unwrap().len(), 5);
    }

    #[test]
    fn a_file_or_a_fifo_given_as_the_directory_is_refused_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f");
        std::fs::write(&file, b"x").unwrap();
        let err = list_dir(&file, 10, |_| true).unwrap_err();
        assert!(matches!(err, FileError::List { .. }), "{err:?}");
        assert!(
            err.to_string()
                .starts_with(&format!("cannot list {}: Not a directory", file.display())),
            "{err}"
        );
        let fifo = dir.path().join("p");
        crate::testing::make_fifo(&fifo).unwrap();
        let path = fifo.clone();
        let err = crate::testing::within_hang_bound(move || {
            list_dir(&path, 10, |_| true).map(|p| p.len())
        })
        .expect("listing a FIFO blocked")
        .unwrap_err();
        assert!(matches!(err, FileError::List { .. }), "{err:?}");
    }
}
