//! The files a run writes (`--record`, `--report`), checked before it starts: an unwritable path
//! used to be found only after the arm had run, losing the record of the run it was asked for.

use std::fs::OpenOptions;
use std::io::ErrorKind;
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;

use super::ConfigError;

/// Checks that `path` (the file of setting `what`) can be opened for writing, leaving nothing
/// behind: a new file is created and removed again, an existing one is opened without truncating
/// it. The open never blocks (a FIFO nobody reads is refused instead of hanging the start-up).
///
/// # Errors
/// [`ConfigError::Unwritable`] naming the setting, the path and the OS cause.
pub fn check_writable(what: &str, path: &Path) -> Result<(), ConfigError> {
    let unwritable = |source| ConfigError::Unwritable {
        what: what.to_owned(),
        path: path.to_owned(),
        source,
    };
    let mut options = OpenOptions::new();
    options.write(true).custom_flags(libc::O_NONBLOCK);
    match options.clone().create_new(true).open(path) {
        Ok(file) => {
            drop(file);
            std::fs::remove_file(path).map_err(unwritable)
        }
        Err(e) if e.kind() == ErrorKind::AlreadyExists => {
            options.open(path).map(drop).map_err(unwritable)
        }
        Err(e) => Err(unwritable(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_writable_path_passes_and_is_left_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let new = dir.path().join("report.json");
        check_writable("report", &new).unwrap();
        assert!(!new.exists(), "the check left a file behind");
        let old = dir.path().join("old.csv");
        std::fs::write(&old, "kept").unwrap();
        check_writable("record", &old).unwrap();
        assert_eq!(std::fs::read_to_string(&old).unwrap(), "kept");
    }

    #[test]
    fn an_unwritable_path_is_refused_naming_it_and_the_os_cause() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("file");
        std::fs::write(&file, "").unwrap();
        let fifo = dir.path().join("fifo");
        abp_files::testing::make_fifo(&fifo).unwrap();
        let cases = [
            (
                dir.path().join("missing/report.json"),
                "No such file or directory",
            ),
            (dir.path().to_owned(), "Is a directory"),
            (file.join("below-a-file"), "Not a directory"),
            // Nobody reads the FIFO: refused at once, not a start-up hung forever.
            (fifo, "No such device or address"),
        ];
        for (path, cause) in cases {
            let e = check_writable("report", &path).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("report {}: cannot be written: ", path.display()))
                    && e.contains(cause),
                "{e}"
            );
        }
    }
}
