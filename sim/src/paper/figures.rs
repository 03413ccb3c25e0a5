//! The report's figures as PNGs: success curves with their 95 % intervals (latency, inference rate),
//! the acceleration profile around chunk boundaries (Figure 3) and boundary acceleration against the
//! fusion window with CCR as the reference line (Figure 4).

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::boundary::BoundaryProfile;
use crate::plot::{FONT_FAMILY, PlotError, draw_legend, font_available};

/// Size of every figure, pixels.
const FIGURE_SIZE_PX: (u32, u32) = (1100, 640);

/// One line of a success figure: its label and its points (x, successes, episodes, 95 % interval).
#[derive(Debug, Clone, PartialEq)]
pub struct SuccessCurve {
    /// Legend label.
    pub label: String,
    /// The points, in x order.
    pub points: Vec<SuccessPoint>,
}

/// A success point: (x, successes, episodes, (low, high) in [0, 1]).
pub type SuccessPoint = (f64, usize, usize, (f64, f64));

impl SuccessCurve {
    /// Groups labelled points into one curve per label, in the order the labels first appear and
    /// each curve's points in the order given.
    pub fn by_label<L: AsRef<str>>(
        points: impl IntoIterator<Item = (L, SuccessPoint)>,
    ) -> Vec<Self> {
        let mut curves: Vec<SuccessCurve> = Vec::new();
        for (label, point) in points {
            let label = label.as_ref();
            match curves.iter_mut().find(|c| c.label == label) {
                Some(curve) => curve.points.push(point),
                None => curves.push(SuccessCurve {
                    label: label.to_owned(),
                    points: vec![point],
                }),
            }
        }
        curves
    }
}

/// Line colour number `i`.
pub(crate) fn series_color(i: usize) -> RGBColor {
    [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
    ][i % 5]
}

fn draw_error(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> PlotError + '_ {
    move |e| PlotError::Draw {
        path: path.to_owned(),
        reason: e.to_string(),
    }
}

/// A white canvas for `path`, and whether text can be drawn.
fn canvas(path: &Path) -> Result<(DrawingArea<BitMapBackend<'_>, Shift>, bool), PlotError> {
    let root = BitMapBackend::new(path, FIGURE_SIZE_PX).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_error(path)(&e))?;
    Ok((root, font_available()))
}

/// The chart frame: caption and axis labels when a font is there.
fn frame<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    text: bool,
    title: &str,
) -> ChartBuilder<'a, 'b, BitMapBackend<'b>> {
    let mut builder = ChartBuilder::on(root);
    builder.margin(16);
    if text {
        builder
            .caption(title, (FONT_FAMILY, 22))
            .x_label_area_size(46)
            .y_label_area_size(72);
    }
    builder
}

/// Draws success (%) with its 95 % interval as a capped bar against x, one line per curve.
///
/// # Errors
/// [`PlotError::Draw`] if the image cannot be drawn or written.
pub fn plot_success_curves(
    path: &Path,
    title: &str,
    x_desc: &str,
    curves: &[SuccessCurve],
) -> Result<(), PlotError> {
    let err = draw_error(path);
    let (root, text) = canvas(path)?;
    let xs = curves.iter().flat_map(|c| c.points.iter().map(|p| p.0));
    let x_max = xs.clone().fold(1.0, f64::max);
    let x_min = xs.fold(0.0, f64::min);
    let span = x_max - x_min;
    let mut chart = frame(&root, text, title)
        .build_cartesian_2d(x_min - 0.02 * span..x_max + 0.02 * span, 0.0..102.0)
        .map_err(|e| err(&e))?;
    if text {
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc("success (%), 95 % interval")
            .label_style((FONT_FAMILY, 16))
            .axis_desc_style((FONT_FAMILY, 18))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|e| err(&e))?;
    }
    let cap = 0.01 * span;
    for (i, curve) in curves.iter().enumerate() {
        let color = series_color(i);
        let rate = |s: usize, n: usize| 100.0 * s as f64 / n.max(1) as f64;
        chart
            .draw_series(LineSeries::new(
                curve.points.iter().map(|&(x, s, n, _)| (x, rate(s, n))),
                color.stroke_width(3),
            ))
            .map_err(|e| err(&e))?
            .label(curve.label.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
        chart
            .draw_series(curve.points.iter().flat_map(|&(x, _, _, (lo, hi))| {
                let (lo, hi) = (100.0 * lo, 100.0 * hi);
                [
                    PathElement::new(vec![(x, lo), (x, hi)], color.stroke_width(2)),
                    PathElement::new(vec![(x - cap, lo), (x + cap, lo)], color.stroke_width(2)),
                    PathElement::new(vec![(x - cap, hi), (x + cap, hi)], color.stroke_width(2)),
                ]
            }))
            .map_err(|e| err(&e))?;
    }
    if text {
        draw_legend(&mut chart, 16).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Figure 3: mean |acceleration| against the tick offset from the chunk switch, one line per profile.
///
/// # Errors
/// [`PlotError::Draw`] if the image cannot be drawn or written.
pub fn plot_boundary_profiles(
    path: &Path,
    title: &str,
    profiles: &[(String, &BoundaryProfile)],
) -> Result<(), PlotError> {
    let err = draw_error(path);
    let (root, text) = canvas(path)?;
    let half = profiles
        .iter()
        .flat_map(|(_, p)| p.offsets.iter().map(|o| o.unsigned_abs()))
        .max()
        .unwrap_or(1) as f64;
    let y_max = profiles
        .iter()
        .flat_map(|(_, p)| p.mean_abs_acceleration.iter().copied())
        .fold(1e-6, f64::max);
    let mut chart = frame(&root, text, title)
        .build_cartesian_2d(-half - 0.3..half + 0.3, 0.0..1.08 * y_max)
        .map_err(|e| err(&e))?;
    if text {
        chart
            .configure_mesh()
            .x_desc("ticks from the chunk switch (0: first tick of the new chunk)")
            .y_desc("mean max-joint |acceleration| (rad/s²)")
            .label_style((FONT_FAMILY, 16))
            .axis_desc_style((FONT_FAMILY, 18))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|e| err(&e))?;
    }
    for (i, (label, profile)) in profiles.iter().enumerate() {
        let color = series_color(i);
        let points: Vec<(f64, f64)> = profile
            .offsets
            .iter()
            .zip(&profile.mean_abs_acceleration)
            .map(|(&o, &a)| (o as f64, a))
            .collect();
        chart
            .draw_series(LineSeries::new(points.clone(), color.stroke_width(3)))
            .map_err(|e| err(&e))?
            .label(format!("{label} ({} switches)", profile.switches))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled())))
            .map_err(|e| err(&e))?;
    }
    if text {
        draw_legend(&mut chart, 16).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Figure 4: boundary acceleration against the fusion window (one point per window), with CCR's
/// value as a dashed horizontal line; `y_desc` names the figure on the y axis.
///
/// # Errors
/// [`PlotError::Draw`] if the image cannot be drawn or written.
pub fn plot_fusion_windows(
    path: &Path,
    title: &str,
    y_desc: &str,
    fusion: &[(f64, f64)],
    ccr: f64,
) -> Result<(), PlotError> {
    let err = draw_error(path);
    let (root, text) = canvas(path)?;
    let x_max = fusion.iter().map(|p| p.0).fold(1.0, f64::max);
    let y_max = fusion.iter().map(|p| p.1).fold(ccr, f64::max).max(1e-6);
    let mut chart = frame(&root, text, title)
        .build_cartesian_2d(0.0..1.05 * x_max, 0.0..1.1 * y_max)
        .map_err(|e| err(&e))?;
    if text {
        chart
            .configure_mesh()
            .x_desc("fusion window (chunk steps)")
            .y_desc(y_desc)
            .label_style((FONT_FAMILY, 16))
            .axis_desc_style((FONT_FAMILY, 18))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|e| err(&e))?;
    }
    let fusion_color = series_color(1);
    chart
        .draw_series(LineSeries::new(
            fusion.iter().copied(),
            fusion_color.stroke_width(3),
        ))
        .map_err(|e| err(&e))?
        .label("weighted fusion")
        .legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], fusion_color.stroke_width(3))
        });
    chart
        .draw_series(
            fusion
                .iter()
                .map(|&p| Circle::new(p, 5, fusion_color.filled())),
        )
        .map_err(|e| err(&e))?;
    let ccr_color = series_color(0);
    // Dashes: one short segment per 2 % of the x range.
    let dash = 0.02 * x_max;
    chart
        .draw_series((0..50).step_by(2).map(|k| {
            let x0 = k as f64 * dash;
            PathElement::new(vec![(x0, ccr), (x0 + dash, ccr)], ccr_color.stroke_width(3))
        }))
        .map_err(|e| err(&e))?
        .label("CCR")
        .legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], ccr_color.stroke_width(3))
        });
    if text {
        draw_legend(&mut chart, 16).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_group_by_label_in_first_seen_order() {
        let p = |x: f64| (x, 1, 2, (0.1, 0.9));
        let curves =
            SuccessCurve::by_label([("sync", p(0.0)), ("async", p(0.0)), ("sync", p(1.0))]);
        let labels: Vec<&str> = curves.iter().map(|c| c.label.as_str()).collect();
        assert_eq!(labels, ["sync", "async"]);
        assert_eq!(curves[0].points, [p(0.0), p(1.0)]);
        assert_eq!(curves[1].points, [p(0.0)]);
    }

    #[test]
    fn every_figure_is_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let curves = [
            SuccessCurve {
                label: "async".to_owned(),
                points: vec![(0.0, 20, 20, (0.84, 1.0)), (300.0, 12, 20, (0.39, 0.78))],
            },
            SuccessCurve {
                label: "sync".to_owned(),
                points: vec![(0.0, 3, 20, (0.05, 0.36)), (300.0, 0, 20, (0.0, 0.16))],
            },
        ];
        let success = dir.path().join("success.png");
        plot_success_curves(&success, "t", "round trip (ms)", &curves).unwrap();
        let profile = BoundaryProfile {
            offsets: vec![-1, 0, 1],
            mean_abs_acceleration: vec![0.5, 3.0, 0.4],
            switches: 7,
        };
        let boundary = dir.path().join("boundary.png");
        plot_boundary_profiles(&boundary, "t", &[("raw".to_owned(), &profile)]).unwrap();
        let fusion = dir.path().join("fusion.png");
        plot_fusion_windows(&fusion, "t", "y", &[(2.0, 3.0), (16.0, 1.0)], 0.5).unwrap();
        for png in [success, boundary, fusion] {
            assert!(std::fs::metadata(&png).unwrap().len() > 2000, "{png:?}");
        }
    }
}
