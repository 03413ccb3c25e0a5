//! The drift check of `make paper`: each cell's success rate against the committed report's. Virtual
//! time is deterministic, so on one machine a rerun gives the same counts; across machines ONNX
//! Runtime's kernels may round differently and move an outcome here and there. A cell has drifted when
//! its new success rate lies outside the committed cell's 95 % interval: more than the committed
//! measurement's own uncertainty, so something changed (the code, the model, the settings).

use super::run::PaperResults;

/// One cell compared.
#[derive(Debug, Clone, PartialEq)]
pub struct CellDrift {
    /// The cell.
    pub id: String,
    /// Committed successes / episodes.
    pub committed: (usize, usize),
    /// The committed 95 % interval.
    pub committed_ci95: (f64, f64),
    /// New successes / episodes.
    pub now: (usize, usize),
    /// Whether the new rate lies outside the committed interval.
    pub drifted: bool,
}

/// The comparison of a run with the committed results.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Drift {
    /// Cells in both with the same episode count.
    pub compared: Vec<CellDrift>,
    /// Cells in both whose episode counts differ (a shorter run): not compared.
    pub skipped: Vec<String>,
    /// Cells of this run the committed results lack.
    pub new: Vec<String>,
}

impl Drift {
    /// The cells that drifted.
    pub fn drifted(&self) -> impl Iterator<Item = &CellDrift> {
        self.compared.iter().filter(|c| c.drifted)
    }
}

/// Compares `now` with `committed` cell by cell.
pub fn compare(now: &PaperResults, committed: &PaperResults) -> Drift {
    let mut drift = Drift::default();
    for cell in &now.cells {
        let Some(old) = committed.cell(&cell.id) else {
            drift.new.push(cell.id.clone());
            continue;
        };
        let (s, n) = (cell.summary.successes, cell.summary.episodes);
        let (old_s, old_n) = (old.summary.successes, old.summary.episodes);
        if n != old_n {
            drift.skipped.push(cell.id.clone());
            continue;
        }
        let rate = s as f64 / n.max(1) as f64;
        let (lo, hi) = old.summary.success_ci95;
        drift.compared.push(CellDrift {
            id: cell.id.clone(),
            committed: (old_s, old_n),
            committed_ci95: (lo, hi),
            now: (s, n),
            drifted: rate < lo || rate > hi,
        });
    }
    drift
}

impl std::fmt::Display for Drift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let moved: Vec<&CellDrift> = self.drifted().collect();
        writeln!(
            f,
            "drift check: {} cells compared, {} moved outside the committed 95 % interval, {} not compared (other episode count), {} new",
            self.compared.len(),
            moved.len(),
            self.skipped.len(),
            self.new.len()
        )?;
        for c in moved {
            writeln!(
                f,
                "  MOVED {}: {}/{} now, {}/{} committed (interval {:.0}-{:.0} %)",
                c.id,
                c.now.0,
                c.now.1,
                c.committed.0,
                c.committed.1,
                100.0 * c.committed_ci95.0,
                100.0 * c.committed_ci95.1
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper::run::tests::result_with;

    #[test]
    fn a_cell_outside_the_committed_interval_drifts_and_one_inside_does_not() {
        // Committed 90/100: Wilson 95 % interval 82.6-94.5 %.
        let committed = PaperResults {
            table_episodes: 100,
            figure_episodes: 40,
            cells: vec![
                result_with("a", 90, 100),
                result_with("b", 90, 100),
                result_with("c", 20, 40),
            ],
            wall_s: 0.0,
        };
        let now = PaperResults {
            cells: vec![
                result_with("a", 83, 100),
                result_with("b", 82, 100),
                result_with("c", 5, 20),
                result_with("d", 1, 1),
            ],
            ..committed.clone()
        };
        let drift = compare(&now, &committed);
        assert_eq!(drift.compared.len(), 2);
        let moved: Vec<&str> = drift.drifted().map(|c| c.id.as_str()).collect();
        assert_eq!(moved, ["b"]);
        assert_eq!(drift.skipped, ["c"]);
        assert_eq!(drift.new, ["d"]);
        let text = drift.to_string();
        assert!(
            text.contains("MOVED b: 82/100 now, 90/100 committed"),
            "{text}"
        );
        assert!(compare(&committed, &committed).drifted().next().is_none());
    }
}
