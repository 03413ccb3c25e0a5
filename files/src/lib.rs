//! Reads of regular files with a byte bound, opened without blocking, for every file an ABPolicy
//! binary reads (config TOML, extras JSON, tokens, TLS PEM, `policy.json`, ONNX graphs, replay frames).
//!
//! A path given by an operator may name anything: a FIFO (opening it for reading would wait for a
//! writer forever), `/dev/zero` or `/dev/urandom` (endless), a directory, a socket, or a regular file
//! that keeps growing while it is read. Each of them is refused here with one [`FileError`] naming the
//! file, what it is and the OS cause, before anything large is allocated:
//! - [`open_regular`] opens without blocking (`O_NONBLOCK`, `O_NOCTTY`), checks the opened handle
//!   with `fstat` (symlinks are followed: the target is what counts) and the size against the bound;
//! - [`read_bounded`] and [`read_to_string_bounded`] then read at most one byte more than the bound,
//!   so a file that grows while read is still refused in bounded memory;
//! - [`list_dir`] lists a directory's entries up to a bound.
//!
//! Modules: `error` (the refusals), `read` (the file reads), `dir` (the listing), and `testing`
//! (a FIFO and a hang bound for other crates' tests, behind the `testing` feature).

mod dir;
mod error;
mod read;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

pub use dir::list_dir;
pub use error::{FileError, FileKind};
pub use read::{open_regular, read_bounded, read_to_string_bounded};

/// One mebibyte, bytes: the unit the callers' bounds are written in.
pub const MIB: u64 = 1 << 20;
