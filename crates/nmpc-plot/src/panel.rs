//! One chart (axes, grid, shaded bands, lines, legend) on a drawing area.

use plotters::element::DashedPathElement;
use plotters::prelude::*;

use crate::axis::Axis;
use crate::canvas::{Area, DrawError, FONT};

/// Text sizes, in pixels.
pub(crate) const TITLE_SIZE: u32 = 24;
const CAPTION_SIZE: u32 = 17;
const LABEL_SIZE: u32 = 13;
const DESC_SIZE: u32 = 14;

/// Line colours (matplotlib's tab10).
pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Fills of the shaded time windows.
const BAND_COLORS: [RGBColor; 4] = [
    RGBColor(255, 170, 120),
    RGBColor(120, 180, 255),
    RGBColor(140, 220, 140),
    RGBColor(210, 150, 230),
];

/// A labelled polyline, already split at gaps and decimated.
pub(crate) struct Line {
    pub(crate) label: String,
    pub(crate) color: RGBColor,
    pub(crate) width: u32,
    pub(crate) segments: Vec<Vec<(f64, f64)>>,
}

/// A shaded x interval with its label drawn inside at the top.
pub(crate) struct Band {
    pub(crate) x0: f64,
    pub(crate) x1: f64,
    pub(crate) label: String,
    /// Index into the band colours; `None` for the grey "diverged" band.
    pub(crate) color: Option<usize>,
}

/// A dashed horizontal reference line (a latency budget).
pub(crate) struct HLine {
    pub(crate) y: f64,
    pub(crate) label: String,
    pub(crate) color: RGBColor,
}

/// Everything one chart shows.
pub(crate) struct Panel<'a> {
    pub(crate) caption: &'a str,
    pub(crate) x_label: &'a str,
    pub(crate) y_label: &'a str,
    pub(crate) x: Axis,
    pub(crate) y: Axis,
    pub(crate) lines: &'a [Line],
    pub(crate) bands: &'a [Band],
    pub(crate) hlines: &'a [HLine],
    /// An optional note drawn at the lower left inside the plot (e.g. "no data").
    pub(crate) note: Option<&'a str>,
    pub(crate) legend_at: SeriesLabelPosition,
}

/// Draws `panel` on `area`.
pub(crate) fn draw_panel(area: &Area<'_>, panel: &Panel<'_>) -> Result<(), DrawError> {
    let mut chart = ChartBuilder::on(area)
        .caption(panel.caption, (FONT, CAPTION_SIZE))
        .margin_top(6)
        .margin_left(8)
        .margin_right(18)
        .margin_bottom(4)
        .x_label_area_size(42)
        .y_label_area_size(78)
        .build_cartesian_2d(panel.x.clone(), panel.y.clone())?;

    chart
        .configure_mesh()
        .x_desc(panel.x_label)
        .y_desc(panel.y_label)
        .x_labels(64)
        .y_labels(64)
        .label_style((FONT, LABEL_SIZE))
        .axis_desc_style((FONT, DESC_SIZE))
        .bold_line_style(RGBColor(205, 205, 205))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()?;

    let (ylo, yhi) = (panel.y.lo(), panel.y.hi());
    let (xlo, xhi) = (panel.x.lo(), panel.x.hi());
    for band in panel.bands {
        let (x0, x1) = (band.x0.max(xlo), band.x1.min(xhi));
        if !(x0 <= x1) {
            continue;
        }
        let fill = match band.color {
            Some(i) => BAND_COLORS[i % BAND_COLORS.len()].mix(0.28),
            None => RGBColor(120, 120, 120).mix(0.22),
        };
        chart.draw_series(std::iter::once(Rectangle::new(
            [(x0, ylo), (x1, yhi)],
            fill.filled(),
        )))?;
        if !band.label.is_empty() {
            let style = TextStyle::from((FONT, LABEL_SIZE).into_font()).color(&RGBColor(60, 60, 60));
            chart.draw_series(std::iter::once(
                EmptyElement::at((x0, yhi)) + Text::new(band.label.clone(), (3, 3), style),
            ))?;
        }
    }

    for hline in panel.hlines {
        let color = hline.color;
        chart
            .draw_series(DashedLineSeries::new(
                vec![(xlo, hline.y), (xhi, hline.y)],
                10,
                6,
                color.stroke_width(2),
            ))?
            .label(hline.label.clone())
            .legend(move |(x, y)| {
                DashedPathElement::new(vec![(x, y), (x + 22, y)], 5, 3, color.stroke_width(2))
            });
    }

    for line in panel.lines {
        let style = line.color.stroke_width(line.width);
        let mut labelled = false;
        for seg in &line.segments {
            let annotation = if seg.len() == 1 {
                chart.draw_series(std::iter::once(Circle::new(seg[0], 1, style.filled())))?
            } else {
                chart.draw_series(LineSeries::new(seg.iter().copied(), style))?
            };
            if !labelled {
                annotation
                    .label(line.label.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
                labelled = true;
            }
        }
        if !labelled {
            chart
                .draw_series(LineSeries::new(std::iter::empty(), style))?
                .label(format!("{} (no finite data)", line.label))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
        }
    }

    if let Some(note) = panel.note {
        let style = TextStyle::from((FONT, DESC_SIZE).into_font()).color(&RGBColor(150, 30, 30));
        chart.draw_series(std::iter::once(
            EmptyElement::at((xlo, ylo)) + Text::new(note.to_string(), (6, -22), style),
        ))?;
    }

    if !panel.lines.is_empty() || !panel.hlines.is_empty() {
        chart
            .configure_series_labels()
            .position(panel.legend_at.clone())
            .margin(6)
            .label_font((FONT, LABEL_SIZE))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(170, 170, 170))
            .draw()?;
    }
    Ok(())
}

/// Splits `root` into a title strip and the rest; draws `title` centred in the strip.
pub(crate) fn titled<'a>(root: &Area<'a>, title: &str) -> Result<Area<'a>, DrawError> {
    Ok(root.titled(title, (FONT, TITLE_SIZE))?)
}
