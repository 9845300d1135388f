//! One chart (axes, grid, shaded bands, lines, legend) on a drawing area.

use plotters::element::DashedPathElement;
use plotters::prelude::*;

use crate::axis::Axis;
use crate::canvas::{Area, Canvas, DrawError, FONT};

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

/// The narrowest a shaded window is drawn, pixels.
const MIN_BAND_PX: f64 = 3.0;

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

impl Band {
    /// The windows `marks` as bands (a window with a non-finite end is left out), coloured in
    /// order.
    pub(crate) fn windows(marks: &[crate::Window]) -> Vec<Band> {
        marks
            .iter()
            .enumerate()
            .filter(|(_, w)| w.start_s.is_finite() && w.end_s.is_finite())
            .map(|(i, w)| Band {
                x0: w.start_s.min(w.end_s),
                x1: w.start_s.max(w.end_s),
                label: w.label.clone(),
                color: Some(i),
            })
            .collect()
    }
}

/// A dashed horizontal reference line (a latency budget, a torque limit); one with an empty
/// label has no legend entry.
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
    // A band is at least MIN_BAND_PX wide, so that a window of a few ticks in a run of
    // seconds is still seen.
    let px = chart.plotting_area().get_pixel_range().0;
    let min_w = (xhi - xlo) * MIN_BAND_PX / f64::from((px.end - px.start).max(1));
    let mut labels: Vec<(f64, &Band)> = Vec::new();
    for band in panel.bands {
        let (x0, x1) = (band.x0.max(xlo), band.x1.min(xhi));
        if x0.is_nan() || x1.is_nan() || x0 > x1 {
            continue;
        }
        let x1 = x1.max((x0 + min_w).min(xhi));
        let fill = match band.color {
            Some(i) => BAND_COLORS[i % BAND_COLORS.len()].mix(0.28),
            None => RGBColor(120, 120, 120).mix(0.22),
        };
        chart.draw_series(std::iter::once(Rectangle::new(
            [(x0, ylo), (x1, yhi)],
            fill.filled(),
        )))?;
        if !band.label.is_empty() {
            labels.push((x0, band));
        }
    }
    draw_band_labels(area, &chart, &labels)?;

    for hline in panel.hlines {
        let color = hline.color;
        let series = chart.draw_series(DashedLineSeries::new(
            vec![(xlo, hline.y), (xhi, hline.y)],
            10,
            6,
            color.stroke_width(2),
        ))?;
        // A line without a label has no legend entry (the second of a pair at +-limit).
        if !hline.label.is_empty() {
            series.label(hline.label.clone()).legend(move |(x, y)| {
                DashedPathElement::new(vec![(x, y), (x + 22, y)], 5, 3, color.stroke_width(2))
            });
        }
    }

    let base = area.get_base_pixel();
    for line in panel.lines {
        let style = line.color.stroke_width(line.width);
        let thin = line.color.stroke_width(1);
        // The legend entry, on an empty series.
        let label = if line.segments.is_empty() {
            format!("{} (no finite data)", line.label)
        } else {
            line.label.clone()
        };
        chart
            .draw_series(LineSeries::new(std::iter::empty(), style))?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
        let w = line.width.max(1) as i32;
        let shift = (w - 1) / 2;
        for seg in &line.segments {
            let mut px: Vec<(i32, i32)> = seg
                .iter()
                .map(|p| {
                    let (x, y) = chart.backend_coord(p);
                    (x - base.0, y - base.1)
                })
                .collect();
            px = pixel_m4(&px);
            if px.len() == 1 {
                area.draw(&Circle::new(px[0], 2, style.filled()))?;
                continue;
            }
            // Plotters strokes wide lines as polygons, whose joins spike where a decimated
            // line turns back within a pixel column: a wide line is 1-pixel lines side by side.
            for ox in 0..w {
                for oy in 0..w {
                    area.draw(&PathElement::new(
                        px.iter()
                            .map(|&(x, y)| (x + ox - shift, y + oy - shift))
                            .collect::<Vec<_>>(),
                        thin,
                    ))?;
                }
            }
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

/// Labels the shaded bands inside the plot: windows at the top, from their start, stacked in
/// rows so that labels never overlap; the diverged tail at the bottom (clear of the legend at
/// the upper right). A label that would run past the right edge is moved left to end there.
fn draw_band_labels<'a>(
    area: &Area<'a>,
    chart: &ChartContext<'a, Canvas<'a>, Cartesian2d<Axis, Axis>>,
    labels: &[(f64, &Band)],
) -> Result<(), DrawError> {
    let style = TextStyle::from((FONT, LABEL_SIZE).into_font()).color(&RGBColor(60, 60, 60));
    let base = area.get_base_pixel();
    let (xr, yr) = chart.plotting_area().get_pixel_range();
    let (left, right) = (xr.start - base.0, xr.end - base.0);
    let (top, bottom) = (yr.start - base.1, yr.end - base.1);
    let row_h = LABEL_SIZE as i32 + 3;
    // Occupied x spans per row at the top.
    let mut rows: Vec<Vec<(i32, i32)>> = Vec::new();
    for (x0, band) in labels {
        let (w, _) = area.estimate_text_size(&band.label, &style)?;
        let w = w as i32;
        let start = chart.backend_coord(&(*x0, 0.0)).0 - base.0 + 3;
        let x = start.min(right - w - 3).max(left + 3);
        let y = match band.color {
            Some(_) => {
                let span = (x - 4, x + w + 4);
                let free =
                    |row: &Vec<(i32, i32)>| row.iter().all(|&(a, b)| span.1 <= a || b <= span.0);
                let k = match rows.iter().position(free) {
                    Some(k) => k,
                    None => {
                        rows.push(Vec::new());
                        rows.len() - 1
                    }
                };
                rows[k].push(span);
                top + 3 + k as i32 * row_h
            }
            None => bottom - row_h - 1,
        };
        area.draw(&Text::new(band.label.clone(), (x, y), style.clone()))?;
    }
    Ok(())
}

/// Splits `root` into a title strip and the rest; draws `title` centred in the strip.
pub(crate) fn titled<'a>(root: &Area<'a>, title: &str) -> Result<Area<'a>, DrawError> {
    Ok(root.titled(title, (FONT, TITLE_SIZE))?)
}

/// The first, lowest, highest and last point of each run of points in the same pixel column,
/// in their order: the same pixels as the whole polyline, at most four points a column.
pub(crate) fn pixel_m4(px: &[(i32, i32)]) -> Vec<(i32, i32)> {
    let mut out = Vec::with_capacity(px.len().min(4096));
    let mut start = 0;
    while start < px.len() {
        let col = px[start].0;
        let mut end = start + 1;
        while end < px.len() && px[end].0 == col {
            end += 1;
        }
        let run = &px[start..end];
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in run.iter().enumerate() {
            if p.1 < run[lo].1 {
                lo = i;
            }
            if p.1 > run[hi].1 {
                hi = i;
            }
        }
        let mut keep = [0, lo, hi, run.len() - 1];
        keep.sort_unstable();
        let mut prev = usize::MAX;
        for k in keep {
            if k != prev && out.last() != Some(&run[k]) {
                out.push(run[k]);
            }
            prev = k;
        }
        start = end;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::pixel_m4;

    #[test]
    fn pixel_m4_keeps_extremes_per_column() {
        let px = [(0, 5), (0, 1), (0, 9), (0, 4), (1, 4), (2, 3), (2, 3)];
        assert_eq!(
            pixel_m4(&px),
            vec![(0, 5), (0, 1), (0, 9), (0, 4), (1, 4), (2, 3)]
        );
        assert!(pixel_m4(&[]).is_empty());
    }
}
