//! The SVG renderer: a figure's [`Layout`] as an inline `<svg>` element (no external
//! references, text escaped).

use std::fmt::Write as _;

use super::{Figure, Rgb, Style, Swatch, TextMetrics};

const FONT_PX: f64 = 12.0;
/// Generous for a sans-serif face, so labels never overrun their space.
const METRICS: TextMetrics = TextMetrics {
    char_w: 0.6 * FONT_PX,
    line_h: FONT_PX + 4.0,
};

/// `text` safe inside an HTML or SVG element or a quoted attribute.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c if c.is_control() && c != '\n' && c != '\t' => out.push('\u{fffd}'),
            c => out.push(c),
        }
    }
    out
}

fn colour(c: Rgb) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

fn points(line: &[(f64, f64)]) -> String {
    let mut out = String::new();
    for (k, (x, y)) in line.iter().enumerate() {
        let sep = if k == 0 { "" } else { " " };
        let _ = write!(out, "{sep}{x:.1},{y:.1}");
    }
    out
}

/// Draws `figure` as an SVG element of `width` x `height` px.
pub(crate) fn render(figure: &Figure, width: f64, height: f64) -> String {
    let layout = figure.layout(width, height, METRICS);
    let p = layout.plot;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg class="figure" viewBox="0 0 {width} {height}" width="{width}" height="{height}" role="img" aria-label="{}" font-family="Helvetica, Arial, sans-serif" font-size="{FONT_PX}">"#,
        escape(&figure.title)
    );
    let _ = write!(s, "<title>{}</title>", escape(&figure.title));
    let _ = write!(
        s,
        r#"<rect x="0" y="0" width="{width}" height="{height}" fill="white"/>"#
    );
    // Grid and ticks.
    s.push_str(r##"<g class="grid" stroke="#e1e1e1" stroke-width="1">"##);
    for t in &layout.x_ticks {
        let _ = write!(
            s,
            r#"<line x1="{0:.1}" y1="{1:.1}" x2="{0:.1}" y2="{2:.1}"/>"#,
            t.at, p.top, p.bottom
        );
    }
    for t in &layout.y_ticks {
        let _ = write!(
            s,
            r#"<line x1="{1:.1}" y1="{0:.1}" x2="{2:.1}" y2="{0:.1}"/>"#,
            t.at, p.left, p.right
        );
    }
    s.push_str("</g>");
    let _ = write!(
        s,
        r#"<g class="axes" stroke="black" stroke-width="1"><line x1="{l:.1}" y1="{b:.1}" x2="{r:.1}" y2="{b:.1}"/><line x1="{l:.1}" y1="{t:.1}" x2="{l:.1}" y2="{b:.1}"/>"#,
        l = p.left,
        r = p.right,
        t = p.top,
        b = p.bottom
    );
    for t in &layout.x_ticks {
        let _ = write!(
            s,
            r#"<line x1="{0:.1}" y1="{1:.1}" x2="{0:.1}" y2="{2:.1}"/>"#,
            t.at,
            p.bottom,
            p.bottom + layout.tick_len
        );
    }
    for t in &layout.y_ticks {
        let _ = write!(
            s,
            r#"<line x1="{1:.1}" y1="{0:.1}" x2="{2:.1}" y2="{0:.1}"/>"#,
            t.at,
            p.left - layout.tick_len,
            p.left
        );
    }
    s.push_str("</g>");
    s.push_str(r#"<g class="tick-labels">"#);
    for t in &layout.x_ticks {
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            t.at,
            p.bottom + layout.tick_len + FONT_PX + 2.0,
            escape(&t.label)
        );
    }
    for t in &layout.y_ticks {
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
            p.left - layout.tick_len - 3.0,
            t.at + FONT_PX * 0.35,
            escape(&t.label)
        );
    }
    s.push_str("</g>");
    // Limits, then the data.
    for limit in &figure.limits {
        let y = layout.y_px(limit.value);
        if y >= p.top && y <= p.bottom {
            let _ = write!(
                s,
                r#"<line class="limit" x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{}" stroke-width="1.5" stroke-dasharray="6 4"/>"#,
                p.left,
                p.right,
                colour(limit.colour)
            );
        }
    }
    for series in &figure.series {
        let c = colour(series.colour);
        let _ = write!(
            s,
            r#"<g class="series" data-name="{}">"#,
            escape(&series.name)
        );
        for line in layout.polylines(series) {
            match (series.style, line.as_slice()) {
                (Style::Points, _) | (_, [_]) => {
                    let (x, y) = line[0];
                    let _ = write!(
                        s,
                        r#"<rect x="{:.1}" y="{:.1}" width="3" height="3" fill="{c}"/>"#,
                        x - 1.5,
                        y - 1.5
                    );
                }
                _ => {
                    let _ = write!(
                        s,
                        r#"<polyline fill="none" stroke="{c}" stroke-width="1.5" stroke-linejoin="round" points="{}"/>"#,
                        points(&line)
                    );
                }
            }
        }
        s.push_str("</g>");
    }
    // Titles and legend.
    let _ = write!(
        s,
        r#"<text class="title" x="{:.1}" y="{:.1}" text-anchor="middle" font-size="{}" font-weight="bold">{}</text>"#,
        width / 2.0,
        10.0 + FONT_PX,
        FONT_PX + 1.0,
        escape(&figure.title)
    );
    let _ = write!(
        s,
        r#"<text class="x-label" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
        (p.left + p.right) / 2.0,
        height - 10.0,
        escape(&figure.x.title())
    );
    let (yx, yy) = (10.0 + FONT_PX, (p.top + p.bottom) / 2.0);
    let _ = write!(
        s,
        r#"<text class="y-label" x="{yx:.1}" y="{yy:.1}" text-anchor="middle" transform="rotate(-90 {yx:.1} {yy:.1})">{}</text>"#,
        escape(&figure.y.title())
    );
    s.push_str(r#"<g class="legend">"#);
    for entry in &layout.legend {
        let c = colour(entry.colour);
        let mid = entry.y - FONT_PX * 0.35;
        let (x0, x1) = (entry.x, entry.x + layout.swatch_len);
        match entry.swatch {
            Swatch::Line | Swatch::Dashed => {
                let dash = if entry.swatch == Swatch::Dashed {
                    r#" stroke-dasharray="6 4""#
                } else {
                    ""
                };
                let _ = write!(
                    s,
                    r#"<line x1="{x0:.1}" y1="{mid:.1}" x2="{x1:.1}" y2="{mid:.1}" stroke="{c}" stroke-width="2"{dash}/>"#
                );
            }
            Swatch::Marker => {
                let _ = write!(
                    s,
                    r#"<rect x="{:.1}" y="{:.1}" width="5" height="5" fill="{c}"/>"#,
                    (x0 + x1) / 2.0 - 2.5,
                    mid - 2.5
                );
            }
        }
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{:.1}">{}</text>"#,
            x1 + 6.0,
            entry.y,
            escape(&entry.label)
        );
    }
    s.push_str("</g></svg>");
    s
}

#[cfg(test)]
mod tests {
    use super::super::{Axis, LimitLine, PALETTE, Series};
    use super::*;

    #[test]
    fn the_svg_has_title_axis_titles_with_units_ticks_and_legend() {
        let figure = Figure {
            title: "Contact force <measured>".into(),
            x: Axis::new("robot time", "s"),
            y: Axis::new("force", "N"),
            series: vec![Series {
                name: "force along the probe axis".into(),
                colour: PALETTE[0],
                style: Style::Line,
                points: vec![(0.0, 0.0), (10.0, 6.5), (36.5, 1.0)],
            }],
            limits: vec![LimitLine {
                name: "hard limit 20 N".into(),
                value: 20.0,
                colour: PALETTE[3],
            }],
        };
        let svg = figure.to_svg(640, 320);
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>"));
        for wanted in [
            ">Contact force &lt;measured&gt;</text>",
            ">robot time (s)</text>",
            ">force (N)</text>",
            ">force along the probe axis</text>",
            ">hard limit 20 N</text>",
            ">0</text>",
            ">35</text>",
            ">20</text>",
            "stroke-dasharray",
            "<polyline",
        ] {
            assert!(svg.contains(wanted), "{wanted} missing from {svg}");
        }
        assert!(!svg.contains("http"), "no external reference: {svg}");
    }

    #[test]
    fn escaping_leaves_no_markup() {
        assert_eq!(
            escape(r#"<script>alert("x") & 'y'</script>"#),
            "&lt;script&gt;alert(&quot;x&quot;) &amp; &#39;y&#39;&lt;/script&gt;"
        );
        assert_eq!(escape("a\u{0}b"), "a\u{fffd}b");
    }
}
