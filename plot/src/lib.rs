//! # adawam-plot: the PNG figures of AdaWAM Serve's reports
//!
//! One place for what every figure needs: the font (plotters' bitmap
//! backend draws text with a TrueType font it must be given), a line chart
//! (loss curves) and a grouped bar chart (closed-loop evaluation). The load
//! tests draw their own charts with [`plotters`] and the font from
//! [`register_font`].

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

pub use plotters;
use plotters::coord::CoordTranslate;
use plotters::prelude::*;

/// The font's default path (Debian's fonts-dejavu-core); `ADAWAM_PLOT_FONT`
/// overrides it.
pub const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The font file could not be read.
    #[error("reading the plot font {path}: {source} (apt-get install fonts-dejavu-core, or set ADAWAM_PLOT_FONT)")]
    Font {
        /// Where it was looked for.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The font is not a TrueType font plotters can use.
    #[error("{0} is not a usable TrueType font")]
    BadFont(PathBuf),
    /// Drawing or writing the PNG failed.
    #[error("drawing {path}: {message}")]
    Draw {
        /// The figure.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
    /// The font was not registered (the first attempt's error, kept for the process).
    #[error("{0}")]
    Registration(String),
    /// Nothing to draw.
    #[error("{0}: no data to plot")]
    Empty(PathBuf),
}

static FONT: OnceLock<Result<(), String>> = OnceLock::new();

/// Registers the TrueType font as plotters' `sans-serif`. The file is read
/// and registered once per process; later calls return that outcome.
pub fn register_font() -> Result<(), PlotError> {
    let done = FONT.get_or_init(|| {
        let path = PathBuf::from(
            std::env::var("ADAWAM_PLOT_FONT").unwrap_or_else(|_| DEFAULT_FONT.into()),
        );
        let bytes = std::fs::read(&path).map_err(|source| {
            PlotError::Font {
                path: path.clone(),
                source,
            }
            .to_string()
        })?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| PlotError::BadFont(path.clone()).to_string())
    });
    done.clone().map_err(PlotError::Registration)
}

/// One named line of a [`LineChart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// `(x, y)` points, in x order.
    pub points: Vec<(f64, f64)>,
}

/// Where a chart's legend goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Corner {
    /// Top right.
    #[default]
    UpperRight,
    /// Bottom right.
    LowerRight,
}

/// A line chart.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChart {
    /// Caption.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Logarithmic y axis (non-positive points are dropped).
    pub log_y: bool,
    /// The lines.
    pub series: Vec<Series>,
    /// The legend's corner.
    pub legend: Corner,
}

/// A grouped bar chart: one group per category, one bar per series.
#[derive(Debug, Clone, PartialEq)]
pub struct BarChart {
    /// Caption.
    pub title: String,
    /// Y axis label.
    pub y_label: String,
    /// The groups along x.
    pub categories: Vec<String>,
    /// `(name, one value per category)`.
    pub series: Vec<(String, Vec<f64>)>,
}

fn legend<'a, CT: CoordTranslate>(
    c: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
    corner: Corner,
    path: &Path,
) -> Result<(), PlotError> {
    let position = match corner {
        Corner::UpperRight => SeriesLabelPosition::UpperRight,
        Corner::LowerRight => SeriesLabelPosition::LowerRight,
    };
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(position)
        .draw()
        .map_err(|e| draw_err(path)(&e))
}

fn draw_err(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> PlotError + '_ {
    move |e| PlotError::Draw {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Draws `chart` into the PNG `path` (900x520).
pub fn line_chart(path: &Path, chart: &LineChart) -> Result<(), PlotError> {
    register_font()?;
    let err = draw_err(path);
    let keep = |y: f64| y.is_finite() && (!chart.log_y || y > 0.0);
    let pts: Vec<(f64, f64)> = chart
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|p| p.0.is_finite() && keep(p.1))
        .collect();
    if pts.is_empty() {
        return Err(PlotError::Empty(path.to_path_buf()));
    }
    let (x0, x1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let root = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut builder = ChartBuilder::on(&root);
    builder
        .caption(&chart.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60);
    macro_rules! finish {
        ($c:expr) => {{
            let mut c = $c;
            c.configure_mesh()
                .x_desc(chart.x_label.as_str())
                .y_desc(chart.y_label.as_str())
                .draw()
                .map_err(|e| err(&e))?;
            for (j, s) in chart.series.iter().enumerate() {
                let color = Palette99::pick(j).to_rgba();
                c.draw_series(LineSeries::new(
                    s.points.iter().copied().filter(|p| keep(p.1)),
                    color.stroke_width(2),
                ))
                .map_err(|e| err(&e))?
                .label(s.name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            }
            legend(&mut c, chart.legend, path)?;
        }};
    }
    if chart.log_y {
        let (lo, hi) = (y0 * 0.8, (y1 * 1.25).max(y0 * 1.01));
        finish!(builder
            .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
            .map_err(|e| err(&e))?);
    } else {
        let pad = ((y1 - y0) * 0.08).max(1e-9);
        finish!(builder
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|e| err(&e))?);
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Draws `chart` into the PNG `path` (900x520). Bars start at zero.
pub fn bar_chart(path: &Path, chart: &BarChart) -> Result<(), PlotError> {
    register_font()?;
    let err = draw_err(path);
    let groups = chart.categories.len();
    let bars = chart.series.len();
    if groups == 0 || bars == 0 {
        return Err(PlotError::Empty(path.to_path_buf()));
    }
    let ymax = chart
        .series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-9)
        * 1.15;
    let root = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let cats = chart.categories.clone();
    let mut c = ChartBuilder::on(&root)
        .caption(&chart.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..groups as f64, 0.0..ymax)
        .map_err(|e| err(&e))?;
    c.configure_mesh()
        .disable_x_mesh()
        .x_labels(groups * 2 + 1)
        .x_label_formatter(&|x: &f64| {
            let i = x.floor() as usize;
            if (x - x.floor() - 0.5).abs() < 1e-6 && i < cats.len() {
                cats[i].clone()
            } else {
                String::new()
            }
        })
        .y_desc(chart.y_label.as_str())
        .draw()
        .map_err(|e| err(&e))?;
    let width = 0.8 / bars as f64;
    for (j, (name, values)) in chart.series.iter().enumerate() {
        let color = Palette99::pick(j).to_rgba();
        c.draw_series(values.iter().enumerate().map(|(g, &v)| {
            let x = g as f64 + 0.1 + j as f64 * width;
            Rectangle::new([(x, 0.0), (x + width * 0.95, v.max(0.0))], color.filled())
        }))
        .map_err(|e| err(&e))?
        .label(name.clone())
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled()));
    }
    legend(&mut c, Corner::UpperRight, path)?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn font_present() -> bool {
        std::path::Path::new(DEFAULT_FONT).exists() || std::env::var("ADAWAM_PLOT_FONT").is_ok()
    }

    #[test]
    fn draws_pngs_and_refuses_empty_data() {
        if !font_present() {
            // scripts/system-deps.sh installs the font; without it the
            // error names the package (checked below).
            assert!(register_font()
                .unwrap_err()
                .to_string()
                .contains("fonts-dejavu-core"));
            return;
        }
        let dir = std::env::temp_dir().join(format!("adawam-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let lines = LineChart {
            title: "loss".into(),
            x_label: "step".into(),
            y_label: "loss".into(),
            log_y: true,
            series: vec![Series {
                name: "a".into(),
                points: (1..50).map(|i| (i as f64, 1.0 / i as f64)).collect(),
            }],
            legend: Corner::UpperRight,
        };
        line_chart(&dir.join("l.png"), &lines).unwrap();
        let bars = BarChart {
            title: "rates".into(),
            y_label: "%".into(),
            categories: vec!["seen".into(), "unseen".into()],
            series: vec![("x".into(), vec![1.0, 2.0]), ("y".into(), vec![0.5, 3.0])],
        };
        bar_chart(&dir.join("b.png"), &bars).unwrap();
        for f in ["l.png", "b.png"] {
            let bytes = std::fs::read(dir.join(f)).unwrap();
            assert_eq!(&bytes[1..4], b"PNG", "{f}");
        }
        let empty = LineChart {
            series: vec![],
            ..lines
        };
        assert!(matches!(
            line_chart(&dir.join("e.png"), &empty),
            Err(PlotError::Empty(_))
        ));
        std::fs::remove_dir_all(&dir).ok();
    }
}
