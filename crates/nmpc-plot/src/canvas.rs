//! Rendering into memory and writing the PNG, with the embedded font registered first.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::{point, Font, FontRef, PxScale, ScaleFont};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, VPos};
use plotters::style::{register_font, FontStyle};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind,
};

use crate::PlotError;

/// DejaVu Sans, shipped in `assets/` (Bitstream Vera license, see `assets/DejaVuSans-LICENSE.txt`).
static DEJAVU_SANS: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// The font family every text style of this crate uses.
pub(crate) const FONT: &str = "sans-serif";

/// The drawing area every figure is drawn on.
pub(crate) type Area<'a> = DrawingArea<Canvas<'a>, Shift>;

/// The embedded font, parsed once.
fn font() -> Option<&'static FontRef<'static>> {
    static FONT_REF: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT_REF
        .get_or_init(|| FontRef::try_from_slice(DEJAVU_SANS).ok())
        .as_ref()
}

/// An RGB bitmap backend whose text is laid out properly.
///
/// Plotters' `ab_glyph` text drops every glyph's left side bearing, which spaces letters
/// unevenly ("refe renc e"). This backend delegates all drawing to [`BitMapBackend`] but
/// draws text itself with `ab_glyph`, glyph by glyph at its true position, in the same
/// layout box plotters assumes (the advance widths with kerning, by size / 1.24 high), so
/// plotters' own label placement still fits.
pub(crate) struct Canvas<'a> {
    inner: BitMapBackend<'a>,
}

/// Plotters' layout box of `text` at `size` px: (advance width with kerning, size / 1.24).
fn text_box(font: &FontRef<'static>, size: f32, text: &str) -> (i32, i32) {
    let scaled = font.as_scaled(PxScale::from(size));
    let mut width = 0f32;
    let mut prev = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = prev {
            width += scaled.kern(p, id);
        }
        width += scaled.h_advance(id);
        prev = Some(id);
    }
    (width as i32, (size / 1.24) as i32)
}

impl<'a> DrawingBackend for Canvas<'a> {
    type ErrorType = <BitMapBackend<'a> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }

    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.ensure_prepared()
    }

    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.present()
    }

    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_pixel(point, color)
    }

    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_line(from, to, style)
    }

    fn draw_rect<S: BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }

    fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_path(path, style)
    }

    fn draw_circle<S: BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_circle(center, radius, style, fill)
    }

    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.fill_polygon(vert, style)
    }

    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.blit_bitmap(pos, size, src)
    }

    fn estimate_text_size<TStyle: BackendTextStyle>(
        &self,
        text: &str,
        style: &TStyle,
    ) -> Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
        match font() {
            Some(font) => {
                let (w, h) = text_box(font, style.size() as f32, text);
                Ok((w.max(0) as u32, h.max(0) as u32))
            }
            None => self.inner.estimate_text_size(text, style),
        }
    }

    fn draw_text<TStyle: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &TStyle,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let Some(font) = font() else {
            return self.inner.draw_text(text, style, pos);
        };
        let color = style.color();
        let size = style.size() as f32;
        if color.alpha <= 0.0 || text.is_empty() || !(size.is_finite() && size > 0.0) {
            return Ok(());
        }
        let scale = PxScale::from(size);
        let scaled = font.as_scaled(scale);
        let (width, height) = text_box(font, size, text);
        let anchor = style.anchor();
        let dx = match anchor.h_pos {
            HPos::Left => 0,
            HPos::Right => -width,
            HPos::Center => -width / 2,
        };
        let dy = match anchor.v_pos {
            VPos::Top => 0,
            VPos::Center => -height / 2,
            VPos::Bottom => -height,
        };
        // The box holds capitals and descenders: the baseline sits a cap height below its top.
        let cap = font
            .outline_glyph(scaled.scaled_glyph('H'))
            .map_or(size * 0.63, |g| -g.px_bounds().min.y);
        let trans = style.transform();
        let (w, h) = self.inner.get_size();
        let mut pen = 0f32;
        let mut prev = None;
        let mut result = Ok(());
        for c in text.chars() {
            let id = scaled.glyph_id(c);
            if let Some(p) = prev {
                pen += scaled.kern(p, id);
            }
            let glyph = id.with_scale_and_position(scale, point(pen, cap));
            if let Some(outline) = font.outline_glyph(glyph) {
                let bounds = outline.px_bounds();
                let inner = &mut self.inner;
                outline.draw(|x, y, coverage| {
                    if result.is_err() || coverage <= 0.0 {
                        return;
                    }
                    let lx = bounds.min.x as i32 + x as i32 + dx;
                    let ly = bounds.min.y as i32 + y as i32 + dy;
                    let (tx, ty) = trans.transform(lx, ly);
                    let (px, py) = (pos.0 + tx, pos.1 + ty);
                    if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                        result = inner.draw_pixel(
                            (px, py),
                            BackendColor {
                                alpha: color.alpha * f64::from(coverage.min(1.0)),
                                rgb: color.rgb,
                            },
                        );
                    }
                });
            }
            pen += scaled.h_advance(id);
            prev = Some(id);
        }
        result
    }
}

/// A drawing failure, as text (plotters' error types borrow the backend).
#[derive(Debug)]
pub(crate) struct DrawError(pub(crate) String);

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for DrawError {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        Self(e.to_string())
    }
}

/// Registers the embedded font under the generic family names, once per process.
fn fonts_registered() -> bool {
    static DONE: OnceLock<bool> = OnceLock::new();
    *DONE.get_or_init(|| {
        ["sans-serif", "serif", "monospace"].iter().all(|name| {
            [FontStyle::Normal, FontStyle::Bold]
                .into_iter()
                .all(|style| register_font(name, style, DEJAVU_SANS).is_ok())
        })
    })
}

/// Creates `dir` and its parents when missing.
pub(crate) fn ensure_dir(dir: &Path) -> Result<(), PlotError> {
    nmpc_fs::ensure_dir(dir).map_err(|source| PlotError::CreateDir {
        path: dir.to_path_buf(),
        source,
    })
}

/// Draws a `width` x `height` figure with `draw` on a white canvas and writes it to `path`
/// as an RGB PNG. The file is written beside its final name and renamed into place, so a
/// reader never sees half a PNG.
pub(crate) fn render(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> Result<(), DrawError>,
) -> Result<(), PlotError> {
    if !fonts_registered() {
        return Err(PlotError::Font {
            path: path.to_path_buf(),
        });
    }
    if let Some(parent) = path.parent() {
        ensure_dir(parent)?;
    }
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    // Plotters is not known to panic on the inputs we give it, but a plot is never worth a
    // crashed caller: a panic inside it becomes an error naming the file.
    let drawn = catch_unwind(AssertUnwindSafe(|| -> Result<(), DrawError> {
        let root = Canvas {
            inner: BitMapBackend::with_buffer(&mut buf, (width, height)),
        }
        .into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
        Ok(())
    }));
    match drawn {
        Ok(Ok(())) => {}
        Ok(Err(DrawError(message))) => {
            return Err(PlotError::Draw {
                path: path.to_path_buf(),
                message,
            })
        }
        Err(_) => {
            return Err(PlotError::Draw {
                path: path.to_path_buf(),
                message: "the plotting library panicked".to_string(),
            })
        }
    }
    write_png(path, width, height, &buf)
}

/// Encodes an 8-bit RGB PNG in memory, then writes it through a temporary file renamed into
/// place.
fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), PlotError> {
    let enc_err = |source| PlotError::Encode {
        path: path.to_path_buf(),
        source,
    };
    let mut bytes = Vec::with_capacity(rgb.len() / 8);
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder.write_header().map_err(enc_err)?;
        writer.write_image_data(rgb).map_err(enc_err)?;
        writer.finish().map_err(enc_err)?;
    }
    nmpc_fs::write_file(path, &bytes).map_err(|source| PlotError::Io {
        path: path.to_path_buf(),
        source,
    })
}
