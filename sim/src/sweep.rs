//! Success against round-trip latency: one served policy evaluated in virtual time on the same seeds
//! at a list of fixed round trips, per execution mode, written as a CSV and drawn as a PNG (success
//! rate with its 95 % interval against the round trip, one line per mode). The figure the paper argues
//! from but does not draw: how much latency each way of executing chunks tolerates.

use std::io::Write;
use std::path::Path;
use std::time::Duration;

use abp_client::control::ExecutionMode;
use plotters::prelude::*;
use serde::Serialize;

use super::eval::{EvalConfig, EvalError, run_eval};
use super::latency::{LatencyModel, RoundTrip};
use super::plot::{FONT_FAMILY, PlotError, draw_legend, font_available};

/// One cell of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepPoint {
    /// Execution mode.
    pub mode: String,
    /// The modelled round trip, ms.
    pub round_trip_ms: f64,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that succeeded.
    pub successes: usize,
    /// 95 % Wilson interval of the success rate.
    pub success_ci95: (f64, f64),
    /// Mean completion time of the successes, s.
    pub completion_time_mean_s: Option<f64>,
    /// Ticks the arm held without a plan, over all episodes.
    pub starved_ticks: u64,
}

/// Evaluates `base` (its server, task, seeds, episodes and merge) in virtual time at each round trip
/// of `round_trips_ms` for each of `modes`; `on_point` sees each cell as it finishes.
///
/// # Errors
/// As [`run_eval`]; [`EvalError::Config`] for a negative or non-finite round trip.
pub async fn run_sweep(
    base: &EvalConfig,
    modes: &[ExecutionMode],
    round_trips_ms: &[f64],
    mut on_point: impl FnMut(&SweepPoint),
) -> Result<Vec<SweepPoint>, EvalError> {
    let mut points = Vec::with_capacity(modes.len() * round_trips_ms.len());
    for &mode in modes {
        for &ms in round_trips_ms {
            if !(ms.is_finite() && ms >= 0.0) {
                return Err(EvalError::Config(format!(
                    "round trip {ms} ms must be a finite number >= 0"
                )));
            }
            let mut config = base.clone();
            config.mode = mode;
            config.network = Some(LatencyModel::new(RoundTrip::Fixed(
                Duration::from_secs_f64(ms / 1e3),
            )));
            let report = run_eval(&config, |_, _| None, |_| {}).await?;
            let s = &report.summary;
            let point = SweepPoint {
                mode: mode.as_str().to_owned(),
                round_trip_ms: ms,
                episodes: s.episodes,
                successes: s.successes,
                success_ci95: s.success_ci95,
                completion_time_mean_s: s.completion_time_mean_s,
                starved_ticks: s.starved_ticks,
            };
            on_point(&point);
            points.push(point);
        }
    }
    Ok(points)
}

/// Header of the sweep CSV.
pub const SWEEP_CSV_HEADER: &str = "mode,round_trip_ms,episodes,successes,success_rate,ci95_low,ci95_high,completion_time_mean_s,starved_ticks";

/// Writes the points as CSV (one row per cell).
///
/// # Errors
/// The I/O error.
pub fn write_sweep_csv(path: &Path, points: &[SweepPoint]) -> std::io::Result<()> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(out, "{SWEEP_CSV_HEADER}")?;
    for p in points {
        writeln!(
            out,
            "{},{},{},{},{:.4},{:.4},{:.4},{},{}",
            p.mode,
            p.round_trip_ms,
            p.episodes,
            p.successes,
            p.successes as f64 / p.episodes.max(1) as f64,
            p.success_ci95.0,
            p.success_ci95.1,
            p.completion_time_mean_s
                .map_or_else(String::new, |t| format!("{t:.3}")),
            p.starved_ticks
        )?;
    }
    out.flush()
}

/// Line colour of mode number `i`.
fn mode_color(i: usize) -> RGBColor {
    [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
    ][i % 3]
}

/// Draws success rate (with its 95 % interval as a bar) against the round trip, one line per mode.
///
/// # Errors
/// [`PlotError::Draw`] if the image cannot be drawn or written.
pub fn plot_sweep(path: &Path, points: &[SweepPoint], title: &str) -> Result<(), PlotError> {
    let draw_err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.to_owned(),
        reason: e.to_string(),
    };
    let text = font_available();
    let root = BitMapBackend::new(path, (1100, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(&e))?;
    let x_max = points.iter().map(|p| p.round_trip_ms).fold(1.0, f64::max);
    let mut builder = ChartBuilder::on(&root);
    builder.margin(16);
    if text {
        builder
            .caption(title, (FONT_FAMILY, 22))
            .x_label_area_size(46)
            .y_label_area_size(64);
    }
    let mut chart = builder
        .build_cartesian_2d(-0.02 * x_max..1.02 * x_max, 0.0..102.0)
        .map_err(|e| draw_err(&e))?;
    if text {
        chart
            .configure_mesh()
            .x_desc("round trip (ms)")
            .y_desc("success (%), 95 % interval")
            .label_style((FONT_FAMILY, 16))
            .axis_desc_style((FONT_FAMILY, 18))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|e| draw_err(&e))?;
    }
    let mut modes: Vec<&str> = points.iter().map(|p| p.mode.as_str()).collect();
    modes.dedup();
    for (i, mode) in modes.iter().enumerate() {
        let color = mode_color(i);
        let cells: Vec<&SweepPoint> = points.iter().filter(|p| p.mode == *mode).collect();
        let rate = |p: &SweepPoint| 100.0 * p.successes as f64 / p.episodes.max(1) as f64;
        chart
            .draw_series(LineSeries::new(
                cells.iter().map(|p| (p.round_trip_ms, rate(p))),
                color.stroke_width(3),
            ))
            .map_err(|e| draw_err(&e))?
            .label(*mode)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
        // The interval as a vertical bar with caps (a cap is 1 % of the x range wide).
        let cap = 0.01 * x_max;
        chart
            .draw_series(cells.iter().flat_map(|p| {
                let (x, lo, hi) = (
                    p.round_trip_ms,
                    100.0 * p.success_ci95.0,
                    100.0 * p.success_ci95.1,
                );
                [
                    PathElement::new(vec![(x, lo), (x, hi)], color.stroke_width(2)),
                    PathElement::new(vec![(x - cap, lo), (x + cap, lo)], color.stroke_width(2)),
                    PathElement::new(vec![(x - cap, hi), (x + cap, hi)], color.stroke_width(2)),
                ]
            }))
            .map_err(|e| draw_err(&e))?;
    }
    if text {
        draw_legend(&mut chart, 16).map_err(|e| draw_err(&e))?;
    }
    root.present().map_err(|e| draw_err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(mode: &str, ms: f64, successes: usize) -> SweepPoint {
        SweepPoint {
            mode: mode.to_owned(),
            round_trip_ms: ms,
            episodes: 20,
            successes,
            success_ci95: crate::confidence::wilson_interval(
                successes,
                20,
                crate::confidence::Z_95,
            )
            .unwrap(),
            completion_time_mean_s: (successes > 0).then_some(3.1),
            starved_ticks: 0,
        }
    }

    #[test]
    fn writes_one_row_per_cell_and_draws_the_figure() {
        let dir = tempfile::tempdir().unwrap();
        let points = [
            point("async", 0.0, 20),
            point("async", 300.0, 12),
            point("sync", 0.0, 14),
            point("sync", 300.0, 0),
        ];
        let csv = dir.path().join("sweep.csv");
        write_sweep_csv(&csv, &points).unwrap();
        let text = std::fs::read_to_string(&csv).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], SWEEP_CSV_HEADER);
        assert_eq!(lines.len(), 5);
        assert!(
            lines[2].starts_with("async,300,20,12,0.6000,"),
            "{}",
            lines[2]
        );
        assert!(
            lines[4].ends_with(",0.0000,0.0000,0.1611,,0"),
            "{}",
            lines[4]
        );
        let png = dir.path().join("sweep.png");
        plot_sweep(&png, &points, "sweep").unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 2000);
    }
}
