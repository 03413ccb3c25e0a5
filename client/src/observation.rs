//! The observation the control tick publishes for the policy link: the newest measured state history
//! (oldest first), its capture time on the client clock, and the sync-mode request number.
//!
//! The tick overwrites one preallocated observation in place through a `tokio::sync::watch` channel
//! (`send_modify`, a copy of `history x dim` floats under the channel's lock), so the link always reads
//! the newest one and the tick never allocates.

use std::time::Duration;

/// The newest observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Tick the state was measured at (`u64::MAX` before the first tick).
    pub tick: u64,
    /// Capture time on the client clock.
    pub t_obs: Duration,
    /// `history x dim` measured states, row-major, oldest first.
    pub state: Vec<f64>,
    /// Sync mode: the number of the chunk the arm is waiting for (0 = not waiting / async mode).
    pub sync_request: u64,
}

impl Observation {
    /// An observation with room for `history x dim` values and no data yet.
    pub fn empty(history: usize, dim: usize) -> Self {
        Self {
            tick: u64::MAX,
            t_obs: Duration::ZERO,
            state: vec![0.0; history * dim],
            sync_request: 0,
        }
    }

    /// Whether a tick has written it.
    pub fn is_valid(&self) -> bool {
        self.tick != u64::MAX
    }
}

/// The last `history` measured states, as a ring. Before `history` states have been seen, the missing
/// older entries repeat the first state (never zeros).
#[derive(Debug, Clone)]
pub struct StateWindow {
    history: usize,
    dim: usize,
    ring: Vec<f64>,
    /// Index of the slot the next state goes to.
    next: usize,
    seen: usize,
}

impl StateWindow {
    /// A window of `history` states of `dim` values.
    pub fn new(history: usize, dim: usize) -> Self {
        let history = history.max(1);
        Self {
            history,
            dim,
            ring: vec![0.0; history * dim],
            next: 0,
            seen: 0,
        }
    }

    /// Appends the newest state (allocation-free).
    pub fn push(&mut self, state: &[f64]) {
        let dim = self.dim;
        if self.seen == 0 {
            // Fill the whole window with the first state.
            for slot in 0..self.history {
                for (d, v) in self.ring[slot * dim..(slot + 1) * dim]
                    .iter_mut()
                    .enumerate()
                {
                    *v = state.get(d).copied().unwrap_or(0.0);
                }
            }
            self.next = 1 % self.history;
        } else {
            let slot = self.next;
            for (d, v) in self.ring[slot * dim..(slot + 1) * dim]
                .iter_mut()
                .enumerate()
            {
                *v = state.get(d).copied().unwrap_or(0.0);
            }
            self.next = (slot + 1) % self.history;
        }
        self.seen += 1;
    }

    /// Writes the window oldest first into `out` (`history x dim` values; a shorter `out` gets the
    /// newest rows that fit).
    pub fn write_into(&self, out: &mut [f64]) {
        let dim = self.dim;
        let rows = (out.len() / dim.max(1)).min(self.history);
        // Oldest first: the slot at `next` is the oldest.
        let skip = self.history - rows;
        for r in 0..rows {
            let slot = (self.next + skip + r) % self.history;
            out[r * dim..(r + 1) * dim].copy_from_slice(&self.ring[slot * dim..(slot + 1) * dim]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeats_the_first_state_until_the_window_fills() {
        let mut w = StateWindow::new(4, 2);
        w.push(&[1.0, -1.0]);
        let mut out = [9.0; 8];
        w.write_into(&mut out);
        assert_eq!(out, [1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0]);
        w.push(&[2.0, -2.0]);
        w.write_into(&mut out);
        assert_eq!(out, [1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 2.0, -2.0]);
    }

    #[test]
    fn keeps_the_newest_states_oldest_first() {
        let mut w = StateWindow::new(3, 1);
        for k in 0..7 {
            w.push(&[k as f64]);
        }
        let mut out = [0.0; 3];
        w.write_into(&mut out);
        assert_eq!(out, [4.0, 5.0, 6.0]);
        let mut short = [0.0; 2];
        w.write_into(&mut short);
        assert_eq!(short, [5.0, 6.0]);
    }
}
