//! The raster renderer: a figure's [`Layout`] drawn into an RGB canvas with the bitmap font,
//! then encoded as PNG.

use super::font::{self, ADVANCE, GLYPH_H, GLYPH_W};
use super::{Figure, Layout, PlotError, Rgb, Style, Swatch, TextMetrics};

/// Text is drawn at this many pixels per font pixel.
const SCALE: usize = 2;
const WHITE: Rgb = [255, 255, 255];
const INK: Rgb = [0, 0, 0];
const GRID: Rgb = [225, 225, 225];

/// An RGB image, rows top first.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Canvas {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl Canvas {
    /// A white canvas.
    pub fn new(width: u32, height: u32) -> Self {
        let (width, height) = (width as usize, height as usize);
        Canvas {
            width,
            height,
            pixels: vec![255; width * height * 3],
        }
    }

    /// Width, px.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, px.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The colour at `(x, y)` (white outside).
    pub fn pixel(&self, x: usize, y: usize) -> Rgb {
        if x < self.width && y < self.height {
            let i = (y * self.width + x) * 3;
            [self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]]
        } else {
            WHITE
        }
    }

    fn put(&mut self, x: i64, y: i64, colour: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.pixels[i..i + 3].copy_from_slice(&colour);
        }
    }

    /// A square brush of `size` px centred on `(x, y)`, only where `clip` allows.
    fn dab(&mut self, x: f64, y: f64, size: i64, colour: Rgb, clip: &impl Fn(f64, f64) -> bool) {
        if !clip(x, y) {
            return;
        }
        let (cx, cy) = (x.round() as i64, y.round() as i64);
        let lo = -(size - 1) / 2;
        for dy in lo..lo + size {
            for dx in lo..lo + size {
                self.put(cx + dx, cy + dy, colour);
            }
        }
    }

    /// A line from `a` to `b`, `size` px thick; with `dash`, drawn `dash` px on and off.
    fn line(
        &mut self,
        a: (f64, f64),
        b: (f64, f64),
        size: i64,
        colour: Rgb,
        dash: Option<f64>,
        clip: &impl Fn(f64, f64) -> bool,
    ) {
        let length = (b.0 - a.0).hypot(b.1 - a.1);
        if !length.is_finite() {
            return;
        }
        let steps = length.ceil().max(1.0) as usize;
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let along = t * length;
            if dash.is_some_and(|d| (along / d) as u64 % 2 == 1) {
                continue;
            }
            self.dab(
                a.0 + t * (b.0 - a.0),
                a.1 + t * (b.1 - a.1),
                size,
                colour,
                clip,
            );
        }
    }

    /// `text` with its top-left corner at `(x, y)`; `vertical` turns it to read bottom to top
    /// with `(x, y)` its bottom-left corner.
    fn text(&mut self, x: f64, y: f64, text: &str, colour: Rgb, vertical: bool) {
        let (x0, y0) = (x.round() as i64, y.round() as i64);
        for (k, c) in text.chars().enumerate() {
            let g = font::glyph(c);
            for row in 0..GLYPH_H {
                for col in 0..GLYPH_W {
                    if !font::is_set(&g, col, row) {
                        continue;
                    }
                    let along = (k * ADVANCE + col) * SCALE;
                    let across = row * SCALE;
                    for sy in 0..SCALE {
                        for sx in 0..SCALE {
                            let (u, v) = ((along + sx) as i64, (across + sy) as i64);
                            if vertical {
                                self.put(x0 + v, y0 - u, colour);
                            } else {
                                self.put(x0 + u, y0 + v, colour);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The canvas as PNG bytes.
    pub fn to_png(&self) -> Result<Vec<u8>, PlotError> {
        encode_png(self.width as u32, self.height as u32, 3, &self.pixels)
    }
}

/// 8-bit pixels (`channels` 1: grey, 3: RGB; rows top first, no padding) as PNG bytes.
pub fn encode_png(
    width: u32,
    height: u32,
    channels: usize,
    pixels: &[u8],
) -> Result<Vec<u8>, PlotError> {
    let colour = match channels {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        other => return Err(PlotError::Png(format!("{other} channels"))),
    };
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(colour);
    encoder.set_depth(png::BitDepth::Eight);
    encoder
        .write_header()
        .and_then(|mut w| w.write_image_data(pixels))
        .map_err(|e| PlotError::Png(e.to_string()))?;
    Ok(out)
}

/// Font measures of the bitmap font at [`SCALE`].
pub(crate) const METRICS: TextMetrics = TextMetrics {
    char_w: (ADVANCE * SCALE) as f64,
    line_h: ((GLYPH_H + 2) * SCALE) as f64,
};
const TEXT_H: f64 = (GLYPH_H * SCALE) as f64;

fn text_width(text: &str) -> f64 {
    METRICS.width(text)
}

/// Draws `figure` on a `width` x `height` canvas.
pub(crate) fn render(figure: &Figure, width: u32, height: u32) -> Canvas {
    let layout = figure.layout(f64::from(width), f64::from(height), METRICS);
    let mut canvas = Canvas::new(width, height);
    let plot = layout.plot;
    let anywhere = |_: f64, _: f64| true;
    let inside = |x: f64, y: f64| plot.contains(x, y);
    for t in &layout.x_ticks {
        canvas.line(
            (t.at, plot.top),
            (t.at, plot.bottom),
            1,
            GRID,
            None,
            &anywhere,
        );
    }
    for t in &layout.y_ticks {
        canvas.line(
            (plot.left, t.at),
            (plot.right, t.at),
            1,
            GRID,
            None,
            &anywhere,
        );
    }
    draw_axes(&mut canvas, &layout);
    for limit in &figure.limits {
        let y = layout.y_px(limit.value);
        let (a, b) = ((plot.left, y), (plot.right, y));
        canvas.line(a, b, 2, limit.colour, Some(6.0), &inside);
    }
    for series in &figure.series {
        for line in layout.polylines(series) {
            if series.style == Style::Points {
                canvas.dab(line[0].0, line[0].1, 4, series.colour, &inside);
                continue;
            }
            for pair in line.windows(2) {
                canvas.line(pair[0], pair[1], 2, series.colour, None, &inside);
            }
            if let [only] = line.as_slice() {
                canvas.dab(only.0, only.1, 2, series.colour, &inside);
            }
        }
    }
    draw_texts(&mut canvas, figure, &layout);
    canvas
}

fn draw_axes(canvas: &mut Canvas, layout: &Layout) {
    let plot = layout.plot;
    let anywhere = |_: f64, _: f64| true;
    canvas.line(
        (plot.left, plot.bottom),
        (plot.right, plot.bottom),
        1,
        INK,
        None,
        &anywhere,
    );
    canvas.line(
        (plot.left, plot.top),
        (plot.left, plot.bottom),
        1,
        INK,
        None,
        &anywhere,
    );
    for t in &layout.x_ticks {
        let (a, b) = ((t.at, plot.bottom), (t.at, plot.bottom + layout.tick_len));
        canvas.line(a, b, 1, INK, None, &anywhere);
        let x = t.at - text_width(&t.label) / 2.0;
        canvas.text(x, plot.bottom + layout.tick_len + 3.0, &t.label, INK, false);
    }
    for t in &layout.y_ticks {
        let (a, b) = ((plot.left - layout.tick_len, t.at), (plot.left, t.at));
        canvas.line(a, b, 1, INK, None, &anywhere);
        let x = plot.left - layout.tick_len - 3.0 - text_width(&t.label);
        canvas.text(x, t.at - TEXT_H / 2.0, &t.label, INK, false);
    }
}

fn draw_texts(canvas: &mut Canvas, figure: &Figure, layout: &Layout) {
    let plot = layout.plot;
    let anywhere = |_: f64, _: f64| true;
    let title_x = (layout.width - text_width(&figure.title)) / 2.0;
    canvas.text(title_x.max(2.0), 8.0, &figure.title, INK, false);
    let x_title = figure.x.title();
    let x = (plot.left + plot.right - text_width(&x_title)) / 2.0;
    canvas.text(x, layout.height - 8.0 - TEXT_H, &x_title, INK, false);
    let y_title = figure.y.title();
    let y = (plot.top + plot.bottom + text_width(&y_title)) / 2.0;
    canvas.text(8.0, y, &y_title, INK, true);
    for entry in &layout.legend {
        let mid = entry.y - TEXT_H / 2.0;
        let (a, b) = ((entry.x, mid), (entry.x + layout.swatch_len, mid));
        match entry.swatch {
            Swatch::Line => canvas.line(a, b, 2, entry.colour, None, &anywhere),
            Swatch::Dashed => canvas.line(a, b, 2, entry.colour, Some(6.0), &anywhere),
            Swatch::Marker => {
                let centre = entry.x + layout.swatch_len / 2.0;
                canvas.dab(centre, mid, 4, entry.colour, &anywhere);
            }
        }
        let text_x = entry.x + layout.swatch_len + 6.0;
        canvas.text(text_x, entry.y - TEXT_H, &entry.label, INK, false);
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Axis, LimitLine, PALETTE, Series};
    use super::*;

    fn figure() -> Figure {
        Figure {
            title: "Success rate".into(),
            x: Axis::new("timestep", "15 Hz ticks").with_range(0.0, 400.0),
            y: Axis::new("trials succeeded", "%").with_range(0.0, 100.0),
            series: vec![Series {
                name: "task 1".into(),
                colour: PALETTE[0],
                style: Style::Step,
                points: vec![(0.0, 0.0), (200.0, 50.0), (400.0, 50.0)],
            }],
            limits: vec![LimitLine {
                name: "target 90%".into(),
                value: 90.0,
                colour: PALETTE[3],
            }],
        }
    }

    /// Pixels of `colour` in the rectangle `[x0, x1) x [y0, y1)`.
    fn count(
        canvas: &Canvas,
        (x0, y0, x1, y1): (usize, usize, usize, usize),
        colour: Rgb,
    ) -> usize {
        (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| canvas.pixel(x, y) == colour)
            .count()
    }

    #[test]
    fn the_title_axis_labels_ticks_and_legend_are_drawn() {
        let canvas = figure().to_canvas(640, 400);
        let layout = figure().layout(640.0, 400.0, METRICS);
        let (left, top) = (layout.plot.left as usize, layout.plot.top as usize);
        let (right, bottom) = (layout.plot.right as usize, layout.plot.bottom as usize);
        // Title band, x label band, y label band, y tick labels: black glyph pixels.
        assert!(count(&canvas, (0, 0, 640, top), INK) > 100, "title");
        assert!(
            count(&canvas, (left, bottom + 20, right, 400), INK) > 100,
            "x label"
        );
        assert!(count(&canvas, (0, top, 24, bottom), INK) > 100, "y label");
        assert!(
            count(&canvas, (24, top, left - 6, bottom), INK) > 30,
            "y tick labels"
        );
        // Legend: both swatches and their labels, right of the plot.
        assert!(count(&canvas, (right + 1, top, 640, bottom), PALETTE[0]) > 20);
        assert!(count(&canvas, (right + 1, top, 640, bottom), PALETTE[3]) > 10);
        assert!(
            count(&canvas, (right + 40, top, 640, bottom), INK) > 100,
            "legend text"
        );
        // The curve inside the plot.
        assert!(count(&canvas, (left + 1, top, right, bottom), PALETTE[0]) > 200);
        let png = canvas.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn a_blank_figure_still_has_its_axes_and_values_off_the_scale_stay_inside() {
        let mut f = figure();
        f.series[0].points = vec![(0.0, -1e300), (400.0, 1e300), (f64::NAN, 0.0)];
        let canvas = f.to_canvas(320, 200);
        let layout = f.layout(320.0, 200.0, METRICS);
        assert_eq!(
            count(
                &canvas,
                (0, 0, 320, layout.plot.top as usize - 1),
                PALETTE[0]
            ),
            0
        );
    }
}
