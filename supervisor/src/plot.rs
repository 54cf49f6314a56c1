//! The figures the project draws: one model (title, axes labelled with their units, ticks at
//! round values, named series, horizontal limit lines, a legend) and two renderers of it:
//! SVG text for the session report (`usvla audit report`) and pixels for `usvla eval`'s PNG
//! (with the bitmap font of [`font`]).
//!
//! Both renderers draw from one layout (`Layout`), so a figure looks the same in either. A
//! renderer must never leave out the title, an axis label, the ticks or a legend entry, and
//! never draw outside the plot area what belongs inside it.

pub mod font;
mod raster;
mod svg;

pub use raster::{Canvas, encode_png};
pub use svg::escape;

/// An RGB colour.
pub type Rgb = [u8; 3];

/// Series colours, in order (the "tableau 10" palette).
pub const PALETTE: [Rgb; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// One axis: its label, its unit, and either a numeric range (given, or fitted to the data)
/// or named categories at 0, 1, 2, ...
#[derive(Clone, Debug, PartialEq)]
pub struct Axis {
    /// What is measured ("contact force").
    pub label: String,
    /// Its unit ("N"); empty for categories.
    pub unit: String,
    /// Fixed range; `None` fits the data and the limit lines.
    pub range: Option<(f64, f64)>,
    /// Category names, drawn as ticks at 0, 1, 2, ... (empty: a numeric axis).
    pub categories: Vec<String>,
}

impl Axis {
    /// A numeric axis fitted to the data.
    pub fn new(label: impl Into<String>, unit: impl Into<String>) -> Self {
        Axis {
            label: label.into(),
            unit: unit.into(),
            range: None,
            categories: Vec::new(),
        }
    }

    /// The same axis over a fixed range.
    pub fn with_range(mut self, lo: f64, hi: f64) -> Self {
        self.range = Some((lo, hi));
        self
    }

    /// A categorical axis: a series' value `k` is category `k`.
    pub fn categorical(label: impl Into<String>, categories: Vec<String>) -> Self {
        Axis {
            label: label.into(),
            unit: String::new(),
            range: None,
            categories,
        }
    }

    /// The axis title: "label (unit)".
    pub fn title(&self) -> String {
        if self.unit.is_empty() {
            self.label.clone()
        } else {
            format!("{} ({})", self.label, self.unit)
        }
    }
}

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// Straight segments between points.
    Line,
    /// Each value held until the next point's x (a step curve).
    Step,
    /// A marker at each point.
    Points,
}

/// A named series of `(x, y)` points; non-finite points break the line.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend name.
    pub name: String,
    /// Colour.
    pub colour: Rgb,
    /// How it is drawn.
    pub style: Style,
    /// The points, in x order.
    pub points: Vec<(f64, f64)>,
}

/// A horizontal line at a limit, dashed, with its legend name.
#[derive(Clone, Debug, PartialEq)]
pub struct LimitLine {
    /// Legend name ("hard limit 20 N").
    pub name: String,
    /// The value on the y axis.
    pub value: f64,
    /// Colour.
    pub colour: Rgb,
}

/// A whole figure.
#[derive(Clone, Debug, PartialEq)]
pub struct Figure {
    /// Title above the plot.
    pub title: String,
    /// Horizontal axis.
    pub x: Axis,
    /// Vertical axis.
    pub y: Axis,
    /// The data.
    pub series: Vec<Series>,
    /// Limits drawn across the plot.
    pub limits: Vec<LimitLine>,
}

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The file could not be written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        error: std::io::Error,
    },
    /// The PNG encoder failed.
    #[error("PNG: {0}")]
    Png(String),
}

/// Tick values at round numbers (1, 2 or 5 times a power of ten) covering `[lo, hi]` with
/// about `target` intervals, and the step between them. An empty or non-finite range gets
/// the ticks of `[lo - 1, lo + 1]` (or of `[0, 1]`).
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    let (lo, hi) = sane_range(lo, hi);
    let step = nice_step((hi - lo) / target.max(1) as f64);
    (ticks_with_step(lo, hi, step), step)
}

/// The multiples of `step` within `[lo, hi]`.
fn ticks_with_step(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last)
        .map(|k| round_to_step(k as f64 * step, step))
        .collect()
}

/// The tick label of `value` with as many decimals as `step` needs ("0.5", "20", never "-0").
pub fn tick_label(value: f64, step: f64) -> String {
    let decimals = if step > 0.0 && step < 1.0 {
        ((-step.log10()) - 1e-9).ceil().clamp(0.0, 9.0) as usize
    } else {
        0
    };
    let text = format!("{value:.decimals$}");
    if text.trim_start_matches(['-', '0', '.']).is_empty() {
        text.trim_start_matches('-').to_string()
    } else {
        text
    }
}

fn sane_range(lo: f64, hi: f64) -> (f64, f64) {
    match (lo.is_finite(), hi.is_finite()) {
        (true, true) if hi > lo => (lo, hi),
        (true, _) => (lo - 1.0, lo + 1.0),
        _ => (0.0, 1.0),
    }
}

fn nice_step(rough: f64) -> f64 {
    let magnitude = 10f64.powf(rough.log10().floor());
    let residual = rough / magnitude;
    let nice = if residual <= 1.0 {
        1.0
    } else if residual <= 2.0 {
        2.0
    } else if residual <= 5.0 {
        5.0
    } else {
        10.0
    };
    nice * magnitude
}

/// `value` rounded to the decimals of `step`, so that 0.1 * 3 is 0.3.
fn round_to_step(value: f64, step: f64) -> f64 {
    let scale = 10f64.powf((-step.log10()).ceil().max(0.0) + 2.0);
    (value * scale).round() / scale
}

/// Font measures a renderer lays text out with, px.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct TextMetrics {
    /// Advance of one character.
    pub char_w: f64,
    /// Height of one line.
    pub line_h: f64,
}

impl TextMetrics {
    fn width(&self, text: &str) -> f64 {
        text.chars().count() as f64 * self.char_w
    }
}

/// A rectangle, px, y down.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Rect {
    pub left: f64,
    pub top: f64,
    pub right: f64,
    pub bottom: f64,
}

impl Rect {
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.left - 0.5
            && x <= self.right + 0.5
            && y >= self.top - 0.5
            && y <= self.bottom + 0.5
    }
}

/// How one legend entry's swatch looks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Swatch {
    /// A solid line.
    Line,
    /// A dashed line (limits).
    Dashed,
    /// A marker.
    Marker,
}

/// A legend entry at its place.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct LegendEntry {
    pub label: String,
    pub colour: Rgb,
    pub swatch: Swatch,
    /// Left end of the swatch and the text's baseline, px.
    pub x: f64,
    pub y: f64,
}

/// A tick: its pixel position along the axis and its label.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Tick {
    pub at: f64,
    pub label: String,
}

/// A figure laid out on a canvas of `width` x `height` px: where everything goes.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Layout {
    pub width: f64,
    pub height: f64,
    pub metrics: TextMetrics,
    /// The plot area.
    pub plot: Rect,
    x_range: (f64, f64),
    y_range: (f64, f64),
    pub x_ticks: Vec<Tick>,
    pub y_ticks: Vec<Tick>,
    pub legend: Vec<LegendEntry>,
    /// Length of a tick mark, px.
    pub tick_len: f64,
    /// Swatch length in the legend, px.
    pub swatch_len: f64,
}

const MARGIN: f64 = 10.0;
const GAP: f64 = 6.0;
const TICK_LEN: f64 = 5.0;
const SWATCH_LEN: f64 = 24.0;

impl Figure {
    /// Legend entries: every named series, then every limit line.
    fn legend_items(&self) -> Vec<(String, Rgb, Swatch)> {
        let series = self.series.iter().filter(|s| !s.name.is_empty()).map(|s| {
            let swatch = if s.style == Style::Points {
                Swatch::Marker
            } else {
                Swatch::Line
            };
            (s.name.clone(), s.colour, swatch)
        });
        let limits = self
            .limits
            .iter()
            .map(|l| (l.name.clone(), l.colour, Swatch::Dashed));
        series.chain(limits).collect()
    }

    fn finite_values(&self, of_x: bool) -> impl Iterator<Item = f64> + '_ {
        let points = self
            .series
            .iter()
            .flat_map(|s| s.points.iter())
            .map(move |&(x, y)| if of_x { x } else { y });
        let limits = self.limits.iter().filter(move |_| !of_x).map(|l| l.value);
        points.chain(limits).filter(|v| v.is_finite())
    }

    /// The range and ticks (data values) of one axis.
    fn axis_ticks(&self, axis: &Axis, of_x: bool) -> ((f64, f64), Vec<(f64, String)>) {
        if !axis.categories.is_empty() {
            let n = axis.categories.len() as f64;
            let ticks = axis
                .categories
                .iter()
                .enumerate()
                .map(|(k, name)| (k as f64, name.clone()))
                .collect();
            return ((-0.5, n - 0.5), ticks);
        }
        let target = if of_x { 8 } else { 6 };
        let (range, step) = match axis.range {
            Some((lo, hi)) => {
                let range = sane_range(lo, hi);
                (range, nice_ticks(range.0, range.1, target).1)
            }
            None => {
                // Fitted: the data and the limits, widened to whole steps.
                let (lo, hi) = self
                    .finite_values(of_x)
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                        (lo.min(v), hi.max(v))
                    });
                let (lo, hi) = sane_range(lo, hi);
                let step = nice_ticks(lo, hi, target).1;
                (
                    ((lo / step).floor() * step, (hi / step).ceil() * step),
                    step,
                )
            }
        };
        let values = ticks_with_step(range.0, range.1, step);
        let ticks = values
            .into_iter()
            .map(|v| (v, tick_label(v, step)))
            .collect();
        (range, ticks)
    }

    /// Where everything goes on a `width` x `height` canvas with text of `metrics`.
    pub(crate) fn layout(&self, width: f64, height: f64, metrics: TextMetrics) -> Layout {
        let (x_range, x_ticks) = self.axis_ticks(&self.x, true);
        let (y_range, y_ticks) = self.axis_ticks(&self.y, false);
        let items = self.legend_items();
        let legend_w = items
            .iter()
            .map(|(label, _, _)| SWATCH_LEN + GAP + metrics.width(label))
            .fold(0.0, f64::max);
        let legend_w = if items.is_empty() {
            0.0
        } else {
            legend_w + 2.0 * GAP
        };
        let y_tick_w = y_ticks
            .iter()
            .map(|(_, label)| metrics.width(label))
            .fold(0.0, f64::max);
        let last_x_label_half = x_ticks
            .last()
            .map_or(0.0, |(_, label)| metrics.width(label) / 2.0);
        let plot = Rect {
            left: MARGIN + metrics.line_h + GAP + y_tick_w + GAP + TICK_LEN,
            top: MARGIN + metrics.line_h + 2.0 * GAP,
            right: width - MARGIN - legend_w.max(last_x_label_half),
            bottom: height - MARGIN - 2.0 * metrics.line_h - 2.0 * GAP - TICK_LEN,
        };
        let legend_left = plot.right + 2.0 * GAP;
        let legend = items
            .into_iter()
            .enumerate()
            .map(|(k, (label, colour, swatch))| LegendEntry {
                label,
                colour,
                swatch,
                x: legend_left,
                y: plot.top + (k as f64 + 1.0) * (metrics.line_h + 2.0),
            })
            .collect();
        let mut layout = Layout {
            width,
            height,
            metrics,
            plot,
            x_range,
            y_range,
            x_ticks: Vec::new(),
            y_ticks: Vec::new(),
            legend,
            tick_len: TICK_LEN,
            swatch_len: SWATCH_LEN,
        };
        layout.x_ticks = x_ticks
            .into_iter()
            .map(|(v, label)| Tick {
                at: layout.x_px(v),
                label,
            })
            .collect();
        layout.y_ticks = y_ticks
            .into_iter()
            .map(|(v, label)| Tick {
                at: layout.y_px(v),
                label,
            })
            .collect();
        layout
    }

    /// An SVG element of `width` x `height` px (no XML declaration, for inline use in HTML).
    pub fn to_svg(&self, width: u32, height: u32) -> String {
        svg::render(self, f64::from(width), f64::from(height))
    }

    /// The figure drawn on a canvas of `width` x `height` px.
    pub fn to_canvas(&self, width: u32, height: u32) -> Canvas {
        raster::render(self, width, height)
    }

    /// Writes the figure as a `width` x `height` PNG file.
    pub fn write_png(
        &self,
        path: &std::path::Path,
        width: u32,
        height: u32,
    ) -> Result<(), PlotError> {
        let bytes = self.to_canvas(width, height).to_png()?;
        std::fs::write(path, bytes).map_err(|error| PlotError::Io {
            path: path.display().to_string(),
            error,
        })
    }
}

impl Layout {
    /// Pixel column of data value `x`.
    pub fn x_px(&self, x: f64) -> f64 {
        let (lo, hi) = self.x_range;
        self.plot.left + (x - lo) / (hi - lo) * (self.plot.right - self.plot.left)
    }

    /// Pixel row of data value `y`.
    pub fn y_px(&self, y: f64) -> f64 {
        let (lo, hi) = self.y_range;
        self.plot.bottom - (y - lo) / (hi - lo) * (self.plot.bottom - self.plot.top)
    }

    /// A series as pixel polylines clipped to the plot area (broken at non-finite points and
    /// where the curve leaves the area; a step curve holds each value to the next x). For
    /// [`Style::Points`], each polyline is one marker inside the area.
    pub fn polylines(&self, series: &Series) -> Vec<Vec<(f64, f64)>> {
        let mut raw: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
        for &(x, y) in &series.points {
            let current = raw.last_mut().expect("never empty");
            if !(x.is_finite() && y.is_finite()) {
                if !current.is_empty() {
                    raw.push(Vec::new());
                }
                continue;
            }
            // Far off the scale the direction is kept exactly enough and the numbers stay finite.
            let far = 1e12;
            let p = (self.x_px(x).clamp(-far, far), self.y_px(y).clamp(-far, far));
            if series.style == Style::Step
                && let Some(&(_, last_y)) = current.last()
            {
                current.push((p.0, last_y));
            }
            current.push(p);
        }
        let mut lines = Vec::new();
        for line in raw.into_iter().filter(|l| !l.is_empty()) {
            if series.style == Style::Points || line.len() == 1 {
                lines.extend(
                    line.into_iter()
                        .filter(|p| self.plot.contains(p.0, p.1))
                        .map(|p| vec![p]),
                );
                continue;
            }
            let mut current: Vec<(f64, f64)> = Vec::new();
            for pair in line.windows(2) {
                match clip_segment(pair[0], pair[1], &self.plot) {
                    Some((a, b)) => {
                        if current.last() != Some(&a) && !current.is_empty() {
                            lines.push(std::mem::take(&mut current));
                        }
                        if current.is_empty() {
                            current.push(a);
                        }
                        current.push(b);
                    }
                    None if !current.is_empty() => lines.push(std::mem::take(&mut current)),
                    None => {}
                }
            }
            if !current.is_empty() {
                lines.push(current);
            }
        }
        lines
    }
}

/// The part of segment `a`-`b` inside `r` (Liang-Barsky), if any.
fn clip_segment(a: (f64, f64), b: (f64, f64), r: &Rect) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - r.left),
        (dx, r.right - a.0),
        (-dy, a.1 - r.top),
        (dy, r.bottom - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else if p < 0.0 {
            t0 = t0.max(q / p);
        } else {
            t1 = t1.min(q / p);
        }
        if t0 > t1 {
            return None;
        }
    }
    let at = |t: f64| (a.0 + t * dx, a.1 + t * dy);
    Some((
        if t0 > 0.0 { at(t0) } else { a },
        if t1 < 1.0 { at(t1) } else { b },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure() -> Figure {
        Figure {
            title: "Contact force".into(),
            x: Axis::new("robot time", "s"),
            y: Axis::new("force", "N"),
            series: vec![Series {
                name: "measured force".into(),
                colour: PALETTE[0],
                style: Style::Line,
                points: vec![
                    (0.0, 0.0),
                    (1.0, 4.0),
                    (f64::NAN, 1.0),
                    (2.0, 7.3),
                    (3.0, 6.0),
                ],
            }],
            limits: vec![LimitLine {
                name: "hard limit 20 N".into(),
                value: 20.0,
                colour: PALETTE[3],
            }],
        }
    }

    #[test]
    fn ticks_are_round_numbers_covering_the_range() {
        assert_eq!(
            nice_ticks(0.0, 10.0, 5),
            (vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0], 2.0)
        );
        assert_eq!(
            nice_ticks(0.0, 36.5, 8).0,
            vec![0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0]
        );
        let (ticks, step) = nice_ticks(-0.013, 0.021, 6);
        assert_eq!(step, 0.01);
        assert_eq!(ticks.first(), Some(&-0.01));
        assert_eq!(ticks.last(), Some(&0.02));
        assert_eq!(nice_ticks(0.0, 0.3, 3).0, vec![0.0, 0.1, 0.2, 0.3]);
        // Degenerate ranges still give ticks.
        assert_eq!(nice_ticks(5.0, 5.0, 4).0, vec![4.0, 4.5, 5.0, 5.5, 6.0]);
        assert!(!nice_ticks(f64::NAN, f64::NAN, 4).0.is_empty());
    }

    #[test]
    fn tick_labels_have_the_decimals_of_the_step() {
        assert_eq!(tick_label(0.30000000000000004, 0.1), "0.3");
        assert_eq!(tick_label(20.0, 5.0), "20");
        assert_eq!(tick_label(-0.0, 0.5), "0.0");
        assert_eq!(tick_label(-0.01, 0.005), "-0.010");
    }

    #[test]
    fn a_fitted_axis_covers_the_data_and_the_limits() {
        let layout = figure().layout(
            600.0,
            300.0,
            TextMetrics {
                char_w: 7.0,
                line_h: 14.0,
            },
        );
        let labels: Vec<&str> = layout.y_ticks.iter().map(|t| t.label.as_str()).collect();
        assert_eq!(labels.first(), Some(&"0"));
        assert_eq!(labels.last(), Some(&"20"));
        // Ticks lie within the plot area, top to bottom.
        for t in &layout.y_ticks {
            assert!(t.at >= layout.plot.top - 1e-9 && t.at <= layout.plot.bottom + 1e-9);
        }
        // The legend sits right of the plot, one entry per series and limit.
        assert_eq!(layout.legend.len(), 2);
        assert!(layout.legend.iter().all(|e| e.x > layout.plot.right));
    }

    #[test]
    fn a_nan_breaks_the_line_and_a_step_holds_its_value() {
        let f = figure();
        let layout = f.layout(
            600.0,
            300.0,
            TextMetrics {
                char_w: 7.0,
                line_h: 14.0,
            },
        );
        assert_eq!(layout.polylines(&f.series[0]).len(), 2);
        let step = Series {
            style: Style::Step,
            ..f.series[0].clone()
        };
        let lines = layout.polylines(&step);
        // (0,0) (1,0) (1,4) then after the break (2,7.3) (3,7.3) (3,6).
        assert_eq!(lines[0].len(), 3);
        assert_eq!(lines[0][1].1, lines[0][0].1);
        assert_eq!(lines[1].len(), 3);
    }

    #[test]
    fn curves_are_clipped_to_the_plot_area() {
        let f = Figure {
            y: Axis::new("force", "N").with_range(0.0, 10.0),
            series: vec![Series {
                points: vec![(0.0, 5.0), (1.0, 1e300), (2.0, 5.0), (3.0, 5.0)],
                ..figure().series[0].clone()
            }],
            ..figure()
        };
        let layout = f.layout(
            600.0,
            300.0,
            TextMetrics {
                char_w: 7.0,
                line_h: 14.0,
            },
        );
        let lines = layout.polylines(&f.series[0]);
        // Up to the top edge, then back from it: two pieces, every point inside the area.
        assert_eq!(lines.len(), 2, "{lines:?}");
        for p in lines.iter().flatten() {
            assert!(layout.plot.contains(p.0, p.1), "{p:?}");
        }
        assert!((lines[0][1].1 - layout.plot.top).abs() < 1e-6);
    }

    #[test]
    fn categories_are_ticks_at_whole_numbers() {
        let f = Figure {
            y: Axis::categorical("state", vec!["idle".into(), "scan".into()]),
            ..figure()
        };
        let layout = f.layout(
            600.0,
            300.0,
            TextMetrics {
                char_w: 7.0,
                line_h: 14.0,
            },
        );
        let labels: Vec<&str> = layout.y_ticks.iter().map(|t| t.label.as_str()).collect();
        assert_eq!(labels, ["idle", "scan"]);
        assert!((layout.y_ticks[0].at - layout.y_px(0.0)).abs() < 1e-9);
    }
}
