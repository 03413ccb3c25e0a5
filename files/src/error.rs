//! Why a file was not read: every variant names the file and the cause (the OS error, or what the path
//! turned out to be).

use std::fmt;
use std::path::PathBuf;

/// What a path that is not a regular file is, from `stat` of its target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// A directory.
    Directory,
    /// A named pipe: reading it would wait for a writer.
    Fifo,
    /// A character device such as `/dev/zero`, `/dev/urandom` or a terminal: endless or blocking.
    CharDevice,
    /// A block device (a disk).
    BlockDevice,
    /// A Unix socket.
    Socket,
    /// None of the kinds above (never a regular file).
    Other,
}

impl FileKind {
    /// The kind of `file_type` (which is not a regular file).
    pub(crate) fn of(file_type: std::fs::FileType) -> Self {
        use std::os::unix::fs::FileTypeExt as _;
        if file_type.is_dir() {
            FileKind::Directory
        } else if file_type.is_fifo() {
            FileKind::Fifo
        } else if file_type.is_char_device() {
            FileKind::CharDevice
        } else if file_type.is_block_device() {
            FileKind::BlockDevice
        } else if file_type.is_socket() {
            FileKind::Socket
        } else {
            FileKind::Other
        }
    }
}

impl fmt::Display for FileKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FileKind::Directory => "a directory",
            FileKind::Fifo => "a FIFO",
            FileKind::CharDevice => "a character device",
            FileKind::BlockDevice => "a block device",
            FileKind::Socket => "a socket",
            FileKind::Other => "not a file of a known type",
        })
    }
}

/// Why a file was not read. The message starts with or names the path, so a caller can prefix it
/// with which setting gave the file (`config file: ...`).
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// The path could not be opened or looked up (missing, no permission, a dangling symlink).
    #[error("cannot open {}: {source}", path.display())]
    Open {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The opened handle could not be examined (`fstat` failed).
    #[error("cannot examine {}: {source}", path.display())]
    Metadata {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The path (after symlinks) is not a regular file.
    #[error("{} is {kind}, not a regular file", path.display())]
    NotRegular {
        /// The file.
        path: PathBuf,
        /// What it is.
        kind: FileKind,
    },
    /// The file is larger than the caller's bound.
    #[error("{} is {size_bytes} bytes, more than the {max_bytes} bytes allowed", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Its size when opened.
        size_bytes: u64,
        /// The bound.
        max_bytes: u64,
    },
    /// The file grew past the bound while it was read.
    #[error("{} grew past the {max_bytes} bytes allowed while it was read", path.display())]
    GrewPastBound {
        /// The file.
        path: PathBuf,
        /// The bound.
        max_bytes: u64,
    },
    /// Reading failed part-way.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The file was read as text but is not UTF-8.
    #[error("{} is not UTF-8 text: {source}", path.display())]
    NotUtf8 {
        /// The file.
        path: PathBuf,
        /// Where the first invalid byte is.
        #[source]
        source: std::str::Utf8Error,
    },
    /// A directory could not be listed.
    #[error("cannot list {}: {source}", path.display())]
    List {
        /// The directory.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A directory holds more entries than the caller's bound.
    #[error("{} holds more than {max_entries} entries", path.display())]
    TooManyEntries {
        /// The directory.
        path: PathBuf,
        /// The bound.
        max_entries: usize,
    },
}

impl FileError {
    /// The file or directory the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            FileError::Open { path, .. }
            | FileError::Metadata { path, .. }
            | FileError::NotRegular { path, .. }
            | FileError::TooLarge { path, .. }
            | FileError::GrewPastBound { path, .. }
            | FileError::Read { path, .. }
            | FileError::NotUtf8 { path, .. }
            | FileError::List { path, .. }
            | FileError::TooManyEntries { path, .. } => path,
        }
    }
}
