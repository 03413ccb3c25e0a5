//! A PNG of one run's joint trajectories over time with the chunk switches marked: the picture of
//! `make demo`, read from the recorder's per-tick CSV ([`abp_client::recorder::header`] layout).
//!
//! Two panels share the time axis: the six joint commands (rad) on top, the gripper aperture below;
//! every tick at which a new chunk took over is a thin vertical line in both. Text (title, axes,
//! legend) needs a TrueType font: it is read at run time from `ABP_PLOT_FONT` or a few standard
//! locations ([`FONT_CANDIDATES`]), so the build needs no font library; without one the plot is drawn
//! without text and a warning says so.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;

/// Environment variable naming a `.ttf` file for the plot's text.
pub const FONT_ENV: &str = "ABP_PLOT_FONT";
/// Fonts tried in order when [`FONT_ENV`] is unset (Debian/Ubuntu, Fedora, Arch, macOS).
pub const FONT_CANDIDATES: [&str; 6] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "/Library/Fonts/Arial.ttf",
];
/// Image size, pixels.
pub const PLOT_SIZE_PX: (u32, u32) = (1400, 820);
/// Share of the height the joint panel takes (the gripper panel gets the rest).
const JOINT_PANEL_SHARE: f64 = 0.68;
/// Font family name the loaded font is registered under.
pub(crate) const FONT_FAMILY: &str = "abp-plot";
/// Recorder CSV columns the plot needs besides the `cmd_*` ones.
const TIME_COLUMN: &str = "time_s";
const SWITCH_COLUMN: &str = "switched";
/// Prefix of the commanded-action columns.
const COMMAND_PREFIX: &str = "cmd_";
/// Name of the gripper dimension (plotted in its own panel; left out of joint-only figures).
pub(crate) const GRIPPER_NAME: &str = "gripper";

/// Why a plot could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The tick CSV could not be read.
    #[error("reading {path}: {source}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: csv::Error,
    },
    /// The tick CSV lacks a column or holds a bad value.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Drawing or encoding the PNG failed.
    #[error("drawing {path}: {reason}")]
    Draw {
        /// The output file.
        path: PathBuf,
        /// The backend's message.
        reason: String,
    },
}

/// The series of one run: tick times, the commanded value of every dimension, the switch ticks.
#[derive(Debug, Clone, PartialEq)]
pub struct TickSeries {
    /// Client time of each tick, s.
    pub time_s: Vec<f64>,
    /// (dimension name, commanded value per tick), in the CSV's order.
    pub commanded: Vec<(String, Vec<f64>)>,
    /// Indices of the ticks at which a new chunk took over.
    pub switch_indices: Vec<usize>,
}

impl TickSeries {
    /// Reads the recorder's tick CSV.
    ///
    /// # Errors
    /// [`PlotError::Csv`] if the file cannot be read, [`PlotError::Format`] for a missing column or a
    /// value that is not a number.
    pub fn from_csv(path: &Path) -> Result<Self, PlotError> {
        let csv_err = |source| PlotError::Csv {
            path: path.to_owned(),
            source,
        };
        let format_err = |reason: String| PlotError::Format {
            path: path.to_owned(),
            reason,
        };
        let mut reader = csv::Reader::from_path(path).map_err(csv_err)?;
        let header = reader.headers().map_err(csv_err)?.clone();
        let column = |name: &str| {
            header
                .iter()
                .position(|h| h == name)
                .ok_or_else(|| format_err(format!("no `{name}` column")))
        };
        let time_col = column(TIME_COLUMN)?;
        let switch_col = column(SWITCH_COLUMN)?;
        let command_cols: Vec<(String, usize)> = header
            .iter()
            .enumerate()
            .filter_map(|(i, h)| h.strip_prefix(COMMAND_PREFIX).map(|n| (n.to_owned(), i)))
            .collect();
        if command_cols.is_empty() {
            return Err(format_err(format!("no `{COMMAND_PREFIX}*` columns")));
        }
        let mut series = Self {
            time_s: Vec::new(),
            commanded: command_cols
                .iter()
                .map(|(n, _)| (n.clone(), Vec::new()))
                .collect(),
            switch_indices: Vec::new(),
        };
        for (row_index, row) in reader.records().enumerate() {
            let row = row.map_err(csv_err)?;
            let number = |col: usize| -> Result<f64, PlotError> {
                let text = row.get(col).unwrap_or_default();
                text.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        format_err(format!(
                            "row {}: `{text}` in column {} is not a finite number",
                            row_index + 1,
                            header.get(col).unwrap_or_default()
                        ))
                    })
            };
            series.time_s.push(number(time_col)?);
            if number(switch_col)? != 0.0 {
                series.switch_indices.push(row_index);
            }
            for ((_, values), (_, col)) in series.commanded.iter_mut().zip(&command_cols) {
                values.push(number(*col)?);
            }
        }
        if series.time_s.is_empty() {
            return Err(format_err("no ticks".to_owned()));
        }
        Ok(series)
    }

    /// Times of the chunk switches, s.
    pub fn switch_times_s(&self) -> Vec<f64> {
        self.switch_indices
            .iter()
            .filter_map(|&i| self.time_s.get(i).copied())
            .collect()
    }
}

/// Loads and registers the plot font once per process; `true` if text can be drawn.
pub(crate) fn font_available() -> bool {
    static LOADED: OnceLock<bool> = OnceLock::new();
    *LOADED.get_or_init(|| {
        let from_env = std::env::var_os(FONT_ENV).map(PathBuf::from);
        let candidates = from_env
            .into_iter()
            .chain(FONT_CANDIDATES.iter().map(PathBuf::from));
        for path in candidates {
            let Ok(bytes) = std::fs::read(&path) else {
                continue;
            };
            // Registered fonts must live for the whole process; this runs once.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, bytes).is_ok() {
                tracing::debug!("plot font {}", path.display());
                return true;
            }
            tracing::warn!("{} is not a usable TrueType font", path.display());
        }
        tracing::warn!(
            "no TrueType font found (set {FONT_ENV}=FILE.ttf): the plot is drawn without text"
        );
        false
    })
}

/// Line colour of dimension `i`.
fn dimension_color(i: usize) -> RGBColor {
    const COLORS: [RGBColor; 7] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(23, 190, 207),
    ];
    COLORS[i % COLORS.len()]
}

/// Colour of the chunk-switch markers.
const SWITCH_COLOR: RGBColor = RGBColor(185, 195, 215);

/// (min, max) of `values` padded by 5 % (a flat series gets ±0.05).
fn padded_range<'a>(values: impl Iterator<Item = &'a f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(*v), hi.max(*v))
    });
    if !lo.is_finite() || !hi.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(0.05);
    (lo - pad, hi + pad)
}

/// Draws the legend of `chart`'s labelled series in the upper right, in `font_px` text on a
/// translucent white box (the house style of every plot here).
pub(crate) fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    font_px: u32,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .label_font((FONT_FAMILY, font_px))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| e.to_string())
}

/// Draws `series` to the PNG `path` with `title` above it.
///
/// # Errors
/// [`PlotError::Draw`] if the image cannot be drawn or written.
pub fn plot_trajectories(path: &Path, series: &TickSeries, title: &str) -> Result<(), PlotError> {
    let draw_err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.to_owned(),
        reason: e.to_string(),
    };
    let text = font_available();
    let root = BitMapBackend::new(path, PLOT_SIZE_PX).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(&e))?;
    let root = if text {
        root.titled(title, (FONT_FAMILY, 24))
            .map_err(|e| draw_err(&e))?
    } else {
        root
    };
    let split_px = (f64::from(root.dim_in_pixel().1) * JOINT_PANEL_SHARE) as u32;
    let (upper, lower) = root.split_vertically(split_px);
    let t_start = series.time_s.first().copied().unwrap_or(0.0);
    let t_end = series
        .time_s
        .last()
        .copied()
        .unwrap_or(1.0)
        .max(t_start + 1e-3);
    let switches = series.switch_times_s();
    let (joints, gripper): (Vec<_>, Vec<_>) = series
        .commanded
        .iter()
        .enumerate()
        .partition(|(_, (name, _))| name != GRIPPER_NAME);
    for (area, dims, y_label) in [
        (&upper, &joints, "joint command (rad)"),
        (&lower, &gripper, "gripper aperture"),
    ] {
        if dims.is_empty() {
            continue;
        }
        let (y_lo, y_hi) = padded_range(dims.iter().flat_map(|(_, (_, v))| v.iter()));
        let mut builder = ChartBuilder::on(area);
        builder.margin(12);
        if text {
            builder.x_label_area_size(40).y_label_area_size(70);
        }
        let mut chart = builder
            .build_cartesian_2d(t_start..t_end, y_lo..y_hi)
            .map_err(|e| draw_err(&e))?;
        if text {
            chart
                .configure_mesh()
                .x_desc("time (s)")
                .y_desc(y_label)
                .label_style((FONT_FAMILY, 16))
                .axis_desc_style((FONT_FAMILY, 18))
                // No grid: the only vertical lines are the chunk switches.
                .disable_mesh()
                .draw()
                .map_err(|e| draw_err(&e))?;
        }
        chart
            .draw_series(
                switches
                    .iter()
                    .map(|&t| PathElement::new(vec![(t, y_lo), (t, y_hi)], SWITCH_COLOR)),
            )
            .map_err(|e| draw_err(&e))?
            .label("chunk switch")
            .legend(|(x, y)| PathElement::new(vec![(x, y - 8), (x, y + 8)], SWITCH_COLOR));
        for (i, (name, values)) in dims {
            let color = dimension_color(*i);
            chart
                .draw_series(LineSeries::new(
                    series.time_s.iter().copied().zip(values.iter().copied()),
                    color.stroke_width(2),
                ))
                .map_err(|e| draw_err(&e))?
                .label(name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        if text {
            draw_legend(&mut chart, 15).map_err(|e| draw_err(&e))?;
        }
    }
    root.present().map_err(|e| draw_err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_csv(dir: &Path, body: &str) -> PathBuf {
        let path = dir.join("ticks.csv");
        std::fs::write(&path, body).unwrap();
        path
    }

    #[test]
    fn reads_the_recorder_layout() {
        let names: Vec<String> = ["j1", "gripper"].map(str::to_owned).to_vec();
        let mut text = abp_client::recorder::header(&names).join(",");
        text.push('\n');
        // tick,time_s,u,trajectory_id,switched,starved,sync_wait,limited,wake_late_us,cmd..,meas..,plan..
        text.push_str("0,0.0,,0,0,0,1,0,1.0,0.1,0.5,0.1,0.5,0.1,0.5\n");
        text.push_str("1,0.033333,8.0,1,1,0,0,0,1.0,0.2,0.4,0.2,0.4,0.2,0.4\n");
        text.push_str("2,0.066667,9.0,1,0,0,0,0,1.0,0.3,0.3,0.3,0.3,0.3,0.3\n");
        let dir = tempfile::tempdir().unwrap();
        let series = TickSeries::from_csv(&write_csv(dir.path(), &text)).unwrap();
        assert_eq!(series.time_s, vec![0.0, 0.033333, 0.066667]);
        assert_eq!(series.switch_indices, vec![1]);
        assert_eq!(series.switch_times_s(), vec![0.033333]);
        assert_eq!(
            series.commanded,
            vec![
                ("j1".to_owned(), vec![0.1, 0.2, 0.3]),
                ("gripper".to_owned(), vec![0.5, 0.4, 0.3]),
            ]
        );
        let png = dir.path().join("plot.png");
        plot_trajectories(&png, &series, "test").unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    }

    #[test]
    fn a_bad_value_names_its_row_and_column() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_csv(dir.path(), "time_s,switched,cmd_j1\n0.0,0,0.1\n0.1,0,nan\n");
        let err = TickSeries::from_csv(&path).unwrap_err().to_string();
        assert!(err.contains("row 2") && err.contains("cmd_j1"), "{err}");
        let path = write_csv(dir.path(), "time_s,cmd_j1\n0.0,0.1\n");
        let err = TickSeries::from_csv(&path).unwrap_err().to_string();
        assert!(err.contains("no `switched` column"), "{err}");
    }
}
