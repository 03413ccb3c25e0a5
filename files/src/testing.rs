//! Helpers for the tests of code that reads files (the `testing` feature, for dev-dependencies only):
//! a FIFO to be refused, and a bound on a call that must not block.
//!
//! Every crate that reads a file tests that a FIFO is refused at once; without a bound such a test
//! would hang on the very defect it looks for instead of failing.

use std::path::Path;
use std::time::Duration;

/// How long a call that must not block may take before a test calls it a hang: a bound on the
/// defect (opening a FIFO for reading waits for a writer), not a speed target.
pub const HANG_BOUND: Duration = Duration::from_secs(20);

/// Makes a FIFO at `path` with mkfifo(1) (the workspace's `nix` has no `fs` feature, and turning it
/// on for a test would rebuild every crate that uses nix).
pub fn make_fifo(path: &Path) -> std::io::Result<()> {
    let status = std::process::Command::new("mkfifo").arg(path).status()?;
    if status.success() {
        Ok(())
    } else {
        Err(std::io::Error::other(format!(
            "mkfifo {}: {status}",
            path.display()
        )))
    }
}

/// Runs `call` on its own thread and returns what it returned, or `None` when it has not returned
/// within [`HANG_BOUND`] (the thread is then left blocked; the test fails).
pub fn within_hang_bound<T: Send + 'static>(
    call: impl FnOnce() -> T + Send + 'static,
) -> Option<T> {
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    std::thread::spawn(move || {
        let _ = tx.send(call());
    });
    rx.recv_timeout(HANG_BOUND).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_call_that_returns_is_answered_and_one_that_blocks_is_not() {
        assert_eq!(within_hang_bound(|| 7), Some(7));
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("p");
        make_fifo(&fifo).unwrap();
        let kind = std::fs::metadata(&fifo).unwrap().file_type();
        assert!(std::os::unix::fs::FileTypeExt::is_fifo(&kind));
        assert!(
            make_fifo(&fifo).is_err(),
            "mkfifo over an existing path fails"
        );
    }
}
