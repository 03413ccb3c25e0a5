//! Bounded reads of one regular file.

use std::fs::File;
use std::io::Read as _;
use std::os::unix::fs::OpenOptionsExt as _;
use std::path::Path;

use crate::error::{FileError, FileKind};

/// Opens `path` for reading without blocking and checks that it is a regular file of at most
/// `max_bytes`; returns the file and its size in bytes.
///
/// The path is looked up first (so a device is never opened: opening one can have effects, and a
/// FIFO's open waits for a writer), then opened with `O_NONBLOCK | O_NOCTTY`, and the opened handle
/// is examined again with `fstat`: what is checked is what is read, even if the path was swapped in
/// between. Symlinks are followed; their target is what counts.
///
/// # Errors
/// [`FileError::Open`], [`FileError::Metadata`], [`FileError::NotRegular`] or
/// [`FileError::TooLarge`], each naming `path`.
pub fn open_regular(path: &Path, max_bytes: u64) -> Result<(File, u64), FileError> {
    let looked_up = std::fs::metadata(path).map_err(|source| FileError::Open {
        path: path.to_owned(),
        source,
    })?;
    check(path, &looked_up, max_bytes)?;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(path)
        .map_err(|source| FileError::Open {
            path: path.to_owned(),
            source,
        })?;
    let opened = file.metadata().map_err(|source| FileError::Metadata {
        path: path.to_owned(),
        source,
    })?;
    let size_bytes = check(path, &opened, max_bytes)?;
    Ok((file, size_bytes))
}

/// The size of a regular file within the bound, or why not.
fn check(path: &Path, metadata: &std::fs::Metadata, max_bytes: u64) -> Result<u64, FileError> {
    if !metadata.is_file() {
        return Err(FileError::NotRegular {
            path: path.to_owned(),
            kind: FileKind::of(metadata.file_type()),
        });
    }
    let size_bytes = metadata.len();
    if size_bytes > max_bytes {
        return Err(FileError::TooLarge {
            path: path.to_owned(),
            size_bytes,
            max_bytes,
        });
    }
    Ok(size_bytes)
}

/// The bytes of the regular file `path`, at most `max_bytes` of them (see [`open_regular`]).
///
/// At most `max_bytes + 1` bytes are read whatever the file's size claims, so a file that grows while
/// it is read (or a `/proc` file whose size reads as 0) is refused in bounded memory.
///
/// # Errors
/// As [`open_regular`]; [`FileError::Read`] for an I/O error part-way, [`FileError::GrewPastBound`]
/// when more than `max_bytes` came.
pub fn read_bounded(path: &Path, max_bytes: u64) -> Result<Vec<u8>, FileError> {
    let (file, size_bytes) = open_regular(path, max_bytes)?;
    // The size is within the bound (checked on the handle); one byte more tells growth apart.
    let capacity = usize::try_from(size_bytes.saturating_add(1)).unwrap_or(0);
    let mut bytes = Vec::with_capacity(capacity);
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|source| FileError::Read {
            path: path.to_owned(),
            source,
        })?;
    if bytes.len() as u64 > max_bytes {
        return Err(FileError::GrewPastBound {
            path: path.to_owned(),
            max_bytes,
        });
    }
    Ok(bytes)
}

/// [`read_bounded`] as UTF-8 text.
///
/// # Errors
/// As [`read_bounded`]; [`FileError::NotUtf8`] for bytes that are not UTF-8.
pub fn read_to_string_bounded(path: &Path, max_bytes: u64) -> Result<String, FileError> {
    String::from_utf8(read_bounded(path, max_bytes)?).map_err(|e| FileError::NotUtf8 {
        path: path.to_owned(),
        source: e.utf8_error(),
    })
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use crate::testing::{make_fifo, within_hang_bound};

    /// `read_bounded(path, max)` on a thread, failing the test if it never returns.
    fn read_in_bounded_time(path: PathBuf, max_bytes: u64) -> Result<Vec<u8>, FileError> {
        within_hang_bound(move || read_bounded(&path, max_bytes))
            .expect("the read blocked: opening without O_NONBLOCK waits for a writer")
    }

    #[test]
    fn a_regular_file_is_read_whole_up_to_exactly_the_bound() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.bin");
        let data: Vec<u8> = (0..=255).collect();
        std::fs::write(&path, &data).unwrap();
        assert_eq!(read_bounded(&path, 256).unwrap(), data);
        assert_eq!(read_bounded(&path, 10_000).unwrap(), data);
        std::fs::write(&path, "héllo\n").unwrap();
        assert_eq!(read_to_string_bounded(&path, 7).unwrap(), "héllo\n");
        std::fs::write(&path, b"").unwrap();
        assert_eq!(read_bounded(&path, 0).unwrap(), b"");
    }

    #[test]
    fn one_byte_over_the_bound_is_refused_from_the_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.toml");
        std::fs::write(&path, vec![b'x'; 1025]).unwrap();
        let err = read_bounded(&path, 1024).unwrap_err();
        assert!(
            matches!(
                err,
                FileError::TooLarge {
                    size_bytes: 1025,
                    max_bytes: 1024,
                    ..
                }
            ),
            "{err:?}"
        );
        assert_eq!(
            err.to_string(),
            format!(
                "{} is 1025 bytes, more than the 1024 bytes allowed",
                path.display()
            )
        );
    }

    #[test]
    fn endless_devices_are_refused_without_reading_them() {
        for dev in ["/dev/zero", "/dev/urandom", "/dev/null"] {
            let err = read_in_bounded_time(PathBuf::from(dev), 1 << 20).unwrap_err();
            assert!(
                matches!(
                    err,
                    FileError::NotRegular {
                        kind: FileKind::CharDevice,
                        ..
                    }
                ),
                "{dev}: {err:?}"
            );
            assert_eq!(
                err.to_string(),
                format!("{dev} is a character device, not a regular file")
            );
        }
    }

    #[test]
    fn a_symlink_counts_as_its_target_and_the_error_names_the_link() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("frame.png");
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        let err = read_in_bounded_time(link.clone(), 64 << 20).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!(
                "{} is a character device, not a regular file",
                link.display()
            )
        );
        assert_eq!(err.path(), link);

        let target = dir.path().join("real.json");
        std::fs::write(&target, b"{}").unwrap();
        let good = dir.path().join("good.json");
        std::os::unix::fs::symlink(&target, &good).unwrap();
        assert_eq!(read_bounded(&good, 2).unwrap(), b"{}");

        let dangling = dir.path().join("dangling.json");
        std::os::unix::fs::symlink(dir.path().join("absent"), &dangling).unwrap();
        let err = read_bounded(&dangling, 2).unwrap_err();
        match &err {
            FileError::Open { source, .. } => {
                assert_eq!(source.kind(), std::io::ErrorKind::NotFound)
            }
            other => panic!("{other:?}"),
        }
        assert!(
            err.to_string()
                .starts_with(&format!("cannot open {}: ", dangling.display())),
            "{err}"
        );
    }

    #[test]
    fn a_fifo_without_a_writer_is_refused_at_once_instead_of_hanging() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("extras.json");
        make_fifo(&fifo).unwrap();
        let err = read_in_bounded_time(fifo.clone(), 1 << 20).unwrap_err();
        assert!(
            matches!(
                err,
                FileError::NotRegular {
                    kind: FileKind::Fifo,
                    ..
                }
            ),
            "{err:?}"
        );
        assert_eq!(
            err.to_string(),
            format!("{} is a FIFO, not a regular file", fifo.display())
        );
    }

    #[test]
    fn the_opened_handle_is_checked_even_where_the_lookup_passes() {
        // open_regular's second check runs on the handle: a FIFO opened O_NONBLOCK comes back at
        // once (no writer needed), so even a path swapped after the lookup cannot hang the read.
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("p");
        make_fifo(&fifo).unwrap();
        let file = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
            .open(&fifo)
            .unwrap();
        let err = check(&fifo, &file.metadata().unwrap(), 10).unwrap_err();
        assert!(
            matches!(
                err,
                FileError::NotRegular {
                    kind: FileKind::Fifo,
                    ..
                }
            ),
            "{err:?}"
        );
    }

    #[test]
    fn directories_and_sockets_are_refused_by_kind() {
        let dir = tempfile::tempdir().unwrap();
        let err = read_bounded(dir.path(), 1024).unwrap_err();
        assert!(
            matches!(
                err,
                FileError::NotRegular {
                    kind: FileKind::Directory,
                    ..
                }
            ),
            "{err:?}"
        );
        let socket = dir.path().join("s.sock");
        let _listener = std::os::unix::net::UnixListener::bind(&socket).unwrap();
        let err = read_in_bounded_time(socket.clone(), 1024).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!("{} is a socket, not a regular file", socket.display())
        );
    }

    #[test]
    fn a_file_that_yields_more_than_its_size_is_still_bounded() {
        // /proc files are regular files whose size reads as 0 but which yield text: exactly a file
        // that "grew" after its size was checked. Only max_bytes + 1 bytes are read.
        let path = Path::new("/proc/self/status");
        let (_, size) = open_regular(path, 16).unwrap();
        assert_eq!(size, 0, "a /proc file's size reads as 0");
        let err = read_bounded(path, 16).unwrap_err();
        assert!(
            matches!(err, FileError::GrewPastBound { max_bytes: 16, .. }),
            "{err:?}"
        );
        assert_eq!(
            err.to_string(),
            "/proc/self/status grew past the 16 bytes allowed while it was read"
        );
        // With room enough it reads whole.
        let text = read_to_string_bounded(path, 1 << 20).unwrap();
        assert!(text.starts_with("Name:"), "{text}");
    }

    #[test]
    fn text_that_is_not_utf8_names_the_file_and_the_offset() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, b"ok = 1\n\xff\n").unwrap();
        let err = read_to_string_bounded(&path, 100).unwrap_err();
        assert!(matches!(err, FileError::NotUtf8 { .. }), "{err:?}");
        assert_eq!(
            err.to_string(),
            format!(
                "{} is not UTF-8 text: invalid utf-8 sequence of 1 bytes from index 7",
                path.display()
            )
        );
    }

    #[test]
    fn a_missing_file_names_the_os_cause() {
        let err = read_bounded(Path::new("/nonexistent/abp/x.toml"), 10).unwrap_err();
        assert!(
            err.to_string()
                .starts_with("cannot open /nonexistent/abp/x.toml: No such file or directory"),
            "{err}"
        );
        assert!(std::error::Error::source(&err).is_some());
    }
}
