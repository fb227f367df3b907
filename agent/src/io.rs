//! Files a person or another program reads: PNG images and `.npy` arrays, written atomically,
//! and what draws them: discs, lines and text in DejaVu Sans (shipped in `assets/fonts/`,
//! embedded in the binary; no system font is read).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ab_glyph::{point, Font, FontRef, PxScale, ScaleFont};
use image::{Rgb, RgbImage};
use stbooster_scenes::atomic::write_atomic;
use stbooster_simbridge::{Panorama, TopDown, VIEWS};

/// What went wrong writing or drawing a picture, a plot or an array.
#[derive(Debug, thiserror::Error)]
pub enum PictureError {
    #[error("npy {}: shape {shape:?} does not match {values} values", path.display())]
    NpyShape {
        path: PathBuf,
        shape: Vec<usize>,
        values: usize,
    },
    #[error("encoding {}: {source}", path.display())]
    Encode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// Writing the file (atomically: the scenes crate's `write_atomic` names it).
    #[error(transparent)]
    Write(#[from] stbooster_scenes::SceneError),
    #[error("assets/fonts/DejaVuSans.ttf (embedded): {0}")]
    Font(String),
    /// plotters could not draw a chart (`what` names it).
    #[error("drawing {what}: {message}")]
    Draw { what: String, message: String },
}

impl<E: std::error::Error + Send + Sync> From<plotters::drawing::DrawingAreaErrorKind<E>>
    for PictureError
{
    fn from(e: plotters::drawing::DrawingAreaErrorKind<E>) -> Self {
        PictureError::Draw {
            what: "a chart".into(),
            message: e.to_string(),
        }
    }
}

type Result<T, E = PictureError> = std::result::Result<T, E>;

/// Writes an `f32` array in NumPy's `.npy` format (version 1.0, little-endian, C order).
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    if shape.iter().product::<usize>() != data.len() {
        return Err(PictureError::NpyShape {
            path: path.to_path_buf(),
            shape: shape.to_vec(),
            values: data.len(),
        });
    }
    let dims = shape
        .iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let dims = if shape.len() == 1 {
        format!("{dims},")
    } else {
        dims
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({dims}), }}");
    // magic (6) + version (2) + length (2) + header + '\n' is a multiple of 64
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    Ok(write_atomic(path, &out)?)
}

/// Encodes an image as PNG and writes it atomically.
pub fn save_png(path: &Path, img: &RgbImage) -> Result<()> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|source| PictureError::Encode {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(write_atomic(path, bytes.get_ref())?)
}

/// View `i` of the panorama as an image.
pub fn view_image(p: &Panorama, i: usize) -> RgbImage {
    let (_, h, w, _) = p.rgb.dim();
    RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let (x, y) = (x as usize, y as usize);
        Rgb([
            p.rgb[[i, y, x, 0]],
            p.rgb[[i, y, x, 1]],
            p.rgb[[i, y, x, 2]],
        ])
    })
}

/// Left-to-right order of the views in a stitched panorama: behind on the far left, the
/// agent's left, straight ahead in the middle, its right, behind again on the far right (views
/// are numbered counter-clockwise, docs/BRIDGE.md).
pub const STITCH_ORDER: [usize; VIEWS] = [6, 5, 4, 3, 2, 1, 0, 11, 10, 9, 8, 7];

/// The 12 views side by side (top row) above their depth maps (bottom row, near = bright).
pub fn stitched(p: &Panorama, depth_max_m: f32) -> RgbImage {
    let (_, h, w, _) = p.rgb.dim();
    let (_, dh, dw) = p.depth.dim();
    let mut img = RgbImage::new((w * VIEWS) as u32, (h * 2) as u32);
    for (slot, &v) in STITCH_ORDER.iter().enumerate() {
        for y in 0..h {
            for x in 0..w {
                let px = Rgb([
                    p.rgb[[v, y, x, 0]],
                    p.rgb[[v, y, x, 1]],
                    p.rgb[[v, y, x, 2]],
                ]);
                img.put_pixel((slot * w + x) as u32, y as u32, px);
                let d = p.depth[[v, y * dh / h, x * dw / w]];
                let g = (255.0 * (1.0 - (d / depth_max_m).clamp(0.0, 1.0))) as u8;
                img.put_pixel((slot * w + x) as u32, (h + y) as u32, Rgb([g, g, g]));
            }
        }
    }
    img
}

/// The top-down picture as an image.
pub fn topdown_image(t: &TopDown) -> RgbImage {
    RgbImage::from_fn(t.width as u32, t.height as u32, |x, y| {
        let i = (y as usize * t.width + x as usize) * 3;
        Rgb([t.rgb[i], t.rgb[i + 1], t.rgb[i + 2]])
    })
}

/// Draws a filled disc. Only the pixels of the image under its bounding box are visited, so a
/// centre far off the image (or not finite) costs nothing and draws nothing.
pub fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, c: Rgb<u8>) {
    let (w, h) = (img.width() as f64, img.height() as f64);
    if !(cx.is_finite() && cy.is_finite() && r >= 0.0) {
        return;
    }
    let (cx, cy, ri) = (cx.round(), cy.round(), r.ceil());
    let (x0, x1) = ((cx - ri).max(0.0), (cx + ri).min(w - 1.0));
    let (y0, y1) = ((cy - ri).max(0.0), (cy + ri).min(h - 1.0));
    if x0 > x1 || y0 > y1 {
        return;
    }
    for y in y0 as u32..=y1 as u32 {
        for x in x0 as u32..=x1 as u32 {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            if dx * dx + dy * dy <= r * r {
                img.put_pixel(x, y, c);
            }
        }
    }
}

/// The part of segment `a → b` inside the box with corners `(x0, y0)` and `(x1, y1)`
/// (Liang–Barsky), `None` when it misses the box or an end is not finite. Computed on halved
/// coordinates so that ends near ±1e308 do not overflow.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (x0, y0, x1, y1): (f64, f64, f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    if ![a.0, a.1, b.0, b.1].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (hdx, hdy) = (b.0 * 0.5 - a.0 * 0.5, b.1 * 0.5 - a.1 * 0.5);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-hdx, a.0 * 0.5 - x0 * 0.5),
        (hdx, x1 * 0.5 - a.0 * 0.5),
        (-hdy, a.1 * 0.5 - y0 * 0.5),
        (hdy, y1 * 0.5 - a.1 * 0.5),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    if t0 > t1 {
        return None;
    }
    if t0 == 0.0 && t1 == 1.0 {
        return Some((a, b));
    }
    let at = |t: f64| (a.0 * (1.0 - t) + b.0 * t, a.1 * (1.0 - t) + b.1 * t);
    Some((at(t0), at(t1)))
}

/// Draws a thick line segment. The segment is first clipped to the image (grown by the
/// thickness), so its cost is bounded by the image's size whatever its ends.
pub fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), r: f64, c: Rgb<u8>) {
    let pad = r.max(0.0) + 1.0;
    let bounds = (
        -pad,
        -pad,
        img.width() as f64 + pad,
        img.height() as f64 + pad,
    );
    let Some((a, b)) = clip_segment(a, b, bounds) else {
        return;
    };
    let n = ((b.0 - a.0).hypot(b.1 - a.1)).ceil().max(1.0) as usize;
    for i in 0..=n {
        let t = i as f64 / n as f64;
        disc(img, a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, r, c);
    }
}

/// DejaVu Sans (Bitstream Vera licence, `assets/fonts/LICENSE-DejaVu.txt`), the font of every
/// label in the pictures and plots.
pub const DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// The font family name plotters' text styles use for [`DEJAVU_SANS`] (see [`plot_font`]).
pub const PLOT_FONT: &str = "sans-serif";

/// [`DEJAVU_SANS`] parsed once.
pub fn font() -> Result<&'static FontRef<'static>> {
    static FONT: OnceLock<std::result::Result<FontRef<'static>, String>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(DEJAVU_SANS).map_err(|e| e.to_string()))
        .as_ref()
        .map_err(|e| PictureError::Font(e.clone()))
}

/// Registers [`DEJAVU_SANS`] with plotters as [`PLOT_FONT`] (once; later calls return the first
/// call's outcome). Call it before drawing text with plotters.
pub fn plot_font() -> Result<&'static str> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(PLOT_FONT, plotters::style::FontStyle::Normal, DEJAVU_SANS)
            .is_ok()
    });
    if !ok {
        return Err(PictureError::Font(format!(
            "plotters could not register it as {PLOT_FONT:?}"
        )));
    }
    Ok(PLOT_FONT)
}

/// Draws `text` in DejaVu Sans, `px` pixels from the font's ascender to its descender, with
/// the top of the line at `(x, y)`; glyphs are anti-aliased over what is under them, and
/// characters the font lacks are drawn as its empty box. Pixels outside the image are
/// skipped. Returns the x just after the last glyph (`x` itself when the font is unusable).
pub fn draw_text(img: &mut RgbImage, x: u32, y: u32, text: &str, px: f32, c: Rgb<u8>) -> u32 {
    let font = match font() {
        Ok(f) => f,
        Err(e) => {
            tracing::warn!("{e}; text {text:?} not drawn");
            return x;
        }
    };
    let px = if px.is_finite() {
        px.clamp(1.0, 1000.0)
    } else {
        1.0
    };
    let scale = PxScale::from(px);
    let scaled = font.as_scaled(scale);
    let baseline = y as f32 + scaled.ascent();
    let mut caret = x as f32;
    let mut prev = None;
    for ch in text.chars() {
        let id = font.glyph_id(ch);
        if let Some(p) = prev {
            caret += scaled.kern(p, id);
        }
        prev = Some(id);
        let glyph = id.with_scale_and_position(scale, point(caret, baseline));
        caret += scaled.h_advance(id);
        let Some(outline) = font.outline_glyph(glyph) else {
            continue; // a space
        };
        let b = outline.px_bounds();
        outline.draw(|gx, gy, coverage| {
            let (px, py) = (b.min.x as i64 + gx as i64, b.min.y as i64 + gy as i64);
            if px < 0 || py < 0 || px >= img.width() as i64 || py >= img.height() as i64 {
                return;
            }
            let p = img.get_pixel_mut(px as u32, py as u32);
            let a = coverage.clamp(0.0, 1.0);
            let mix = |u: u8, v: u8| (u as f32 * (1.0 - a) + v as f32 * a).round() as u8;
            *p = Rgb([mix(p[0], c[0]), mix(p[1], c[1]), mix(p[2], c[2])]);
        });
    }
    caret.ceil().max(x as f32) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_drawn_in_its_box_and_wider_text_ends_further_right() {
        let white = Rgb([255, 255, 255]);
        let black = Rgb([0, 0, 0]);
        let mut img = RgbImage::from_pixel(200, 40, white);
        let end = draw_text(&mut img, 10, 5, "Hi", 20.0, black);
        assert!(end > 10 && end < 60, "{end}");
        let inked: Vec<(u32, u32)> = img
            .enumerate_pixels()
            .filter(|(_, _, p)| **p != white)
            .map(|(x, y, _)| (x, y))
            .collect();
        assert!(inked.len() > 40, "{} inked pixels", inked.len());
        assert!(inked
            .iter()
            .all(|&(x, y)| (10..=end).contains(&x) && (5..25).contains(&y)));
        // the stems of 'H' are solid black somewhere
        assert!(img.pixels().any(|p| *p == black));
        let mut wide = RgbImage::from_pixel(400, 40, white);
        assert!(draw_text(&mut wide, 10, 5, "Hi there, SPL 0.90", 20.0, black) > end + 50);
        // off the image, odd sizes and characters the font lacks: nothing panics
        for px in [f32::NAN, -3.0, 0.0, 1e9] {
            draw_text(&mut img, 190, 35, "W\u{10FFFF}\u{1F600}é", px, black);
        }
        draw_text(
            &mut img,
            u32::MAX - 5,
            u32::MAX - 5,
            "far away",
            20.0,
            black,
        );
        assert!(plot_font().is_ok());
    }

    #[test]
    fn npy_header_is_aligned_and_parsable() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        write_npy_f32(&p, &[2, 3], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[..6], b"\x93NUMPY");
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(header.contains("'shape': (2, 3)"), "{header}");
        assert_eq!(b.len(), 10 + hl + 24);
        assert_eq!(
            f32::from_le_bytes(b[10 + hl + 20..].try_into().unwrap()),
            5.0
        );
    }

    /// Regression (issue 19): a reference-path point at 1e308 overflowed `disc`'s pixel
    /// arithmetic (a panic), and a point 1e6 m away took seconds of drawing. Ends far off the
    /// image draw only what crosses it, at once.
    #[test]
    fn far_and_huge_coordinates_draw_what_crosses_the_image_and_never_panic() {
        let blank = RgbImage::new(50, 40);
        let red = Rgb([255, 0, 0]);
        let t = std::time::Instant::now();
        for far in [1e308, -1e308, 1e6, -1e6, f64::MAX, f64::INFINITY, f64::NAN] {
            let mut img = blank.clone();
            disc(&mut img, far, 10.0, 3.0, red);
            disc(&mut img, 10.0, far, 3.0, red);
            disc(&mut img, 10.0, 10.0, far.abs(), red);
            line(&mut img, (far, -far), (-far, far), 2.0, red);
            line(&mut img, (far, far), (far, -far), 2.0, red);
            line(&mut img, (10.0, 10.0), (far, 10.0), 2.0, red);
        }
        assert!(t.elapsed().as_secs_f64() < 1.0, "{:?}", t.elapsed());
        // a horizontal line from inside to x = 1e308 colours its row to the right edge
        let mut img = blank.clone();
        line(&mut img, (10.0, 20.0), (1e308, 20.0), 0.0, red);
        assert!((10..50).all(|x| *img.get_pixel(x, 20) == red));
        assert!((0..10).all(|x| *img.get_pixel(x, 20) != red));
        // a line that misses the image draws nothing
        let mut img = blank.clone();
        line(&mut img, (-1e308, -5.0), (1e308, -5.0), 1.0, red);
        assert_eq!(img, blank);
        // inside the image a line is drawn exactly as before the clipping existed
        let mut img = blank.clone();
        line(&mut img, (5.0, 5.0), (30.0, 17.0), 1.0, red);
        let mut want = blank;
        let n = (25f64.hypot(12.0)).ceil() as usize;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (cx, cy) = (
                (5.0 + 25.0 * t).round() as i64,
                (5.0 + 12.0 * t).round() as i64,
            );
            for (dx, dy) in [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)] {
                want.put_pixel((cx + dx) as u32, (cy + dy) as u32, red);
            }
        }
        assert_eq!(img, want);
    }
}
