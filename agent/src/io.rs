//! Files a person or another program reads: PNG images and `.npy` arrays, written atomically.

use std::path::Path;

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use stbooster_scenes::episodes::write_atomic;
use stbooster_simbridge::{Panorama, TopDown, VIEWS};

/// Writes an `f32` array in NumPy's `.npy` format (version 1.0, little-endian, C order).
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    anyhow::ensure!(
        shape.iter().product::<usize>() == data.len(),
        "npy {}: shape {shape:?} does not match {} values",
        path.display(),
        data.len()
    );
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
    write_atomic(path, &out).with_context(|| format!("writing {}", path.display()))
}

/// Encodes an image as PNG and writes it atomically.
pub fn save_png(path: &Path, img: &RgbImage) -> Result<()> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .with_context(|| format!("encoding {}", path.display()))?;
    write_atomic(path, bytes.get_ref()).with_context(|| format!("writing {}", path.display()))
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

/// Draws a filled disc.
pub fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, c: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let ri = r.ceil() as i64;
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let (x, y) = (cx.round() as i64 + dx, cy.round() as i64 + dy);
            if (dx * dx + dy * dy) as f64 <= r * r && x >= 0 && y >= 0 && x < w && y < h {
                img.put_pixel(x as u32, y as u32, c);
            }
        }
    }
}

/// Draws a thick line segment.
pub fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), r: f64, c: Rgb<u8>) {
    let n = ((b.0 - a.0).hypot(b.1 - a.1)).ceil().max(1.0) as usize;
    for i in 0..=n {
        let t = i as f64 / n as f64;
        disc(img, a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, r, c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
