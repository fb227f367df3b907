//! PNG plots of a run's curves (`DIR/plots/<key>.png`) from `train.jsonl`: every logged value
//! against the iteration, the raw points in a light colour and a moving average over them.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

use super::state::{read_log, Result, TrainError, LOG};
use crate::eval::pictures::draw_text;
use crate::io::{disc, line, save_png};

/// The keys plotted when present in the log.
pub const CURVES: &[&str] = &[
    "loss",
    "loss_waypoint",
    "loss_mlm",
    "loss_hsap",
    "loss_gahp",
    "hsap_acc",
    "mlm_acc",
    "loss_contrast",
    "contrast_acc",
    "contrast_ratio",
    "goal_room_bce",
    "goal_room_acc",
    "landmark_bce",
    "landmark_acc",
    "teacher_ratio",
    "episode_success",
    "val_SR",
    "val_SPL",
    "val_matched",
    "lr",
    "grad_norm",
    "it_s",
];

/// One curve: `(iteration, value)` points.
pub fn curve(records: &[serde_json::Value], key: &str) -> Vec<(f64, f64)> {
    records
        .iter()
        .filter_map(|r| {
            let it = r.get("iteration")?.as_f64()?;
            let v = r.get(key)?.as_f64()?;
            v.is_finite().then_some((it, v))
        })
        .collect()
}

/// Draws one curve with a moving average of `window` points.
pub fn draw(key: &str, pts: &[(f64, f64)], window: usize) -> RgbImage {
    let (w, h) = (640u32, 320u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let black = Rgb([0, 0, 0]);
    let grey = Rgb([210, 210, 210]);
    let (x0, y0, pw, ph) = (70.0, 36.0, 540.0, 240.0);
    let (xmin, xmax) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p.0), a.1.max(p.0))
    });
    let (ymin, ymax) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p.1), a.1.max(p.1))
    });
    let (xmin, xmax) = if xmin.is_finite() {
        (xmin, xmax.max(xmin + 1.0))
    } else {
        (0.0, 1.0)
    };
    let (ymin, ymax) = if ymin.is_finite() {
        let pad = ((ymax - ymin) * 0.05).max(1e-9);
        (ymin - pad, ymax + pad)
    } else {
        (0.0, 1.0)
    };
    let px = |p: (f64, f64)| {
        (
            x0 + (p.0 - xmin) / (xmax - xmin) * pw,
            y0 + ph - (p.1 - ymin) / (ymax - ymin) * ph,
        )
    };
    for k in 0..=4 {
        let y = y0 + ph * k as f64 / 4.0;
        line(&mut img, (x0, y), (x0 + pw, y), 0.5, grey);
        let v = ymax - (ymax - ymin) * k as f64 / 4.0;
        draw_text(&mut img, 4, (y - 3.0) as u32, &format!("{v:.3}"), 1, black);
    }
    line(&mut img, (x0, y0), (x0, y0 + ph), 0.7, black);
    line(&mut img, (x0, y0 + ph), (x0 + pw, y0 + ph), 0.7, black);
    draw_text(&mut img, x0 as u32, 12, &key.to_uppercase(), 2, black);
    draw_text(
        &mut img,
        x0 as u32,
        (y0 + ph + 12.0) as u32,
        &format!("{xmin}"),
        1,
        black,
    );
    draw_text(
        &mut img,
        (x0 + pw - 60.0) as u32,
        (y0 + ph + 12.0) as u32,
        &format!("IT {xmax}"),
        1,
        black,
    );
    let light = Rgb([158, 202, 225]);
    for p in pts {
        let (x, y) = px(*p);
        disc(&mut img, x, y, 1.2, light);
    }
    let w = window.max(1);
    let avg: Vec<(f64, f64)> = (0..pts.len())
        .map(|i| {
            let lo = i.saturating_sub(w - 1);
            let s: f64 = pts[lo..=i].iter().map(|p| p.1).sum();
            (pts[i].0, s / (i + 1 - lo) as f64)
        })
        .collect();
    for seg in avg.windows(2) {
        line(&mut img, px(seg[0]), px(seg[1]), 1.5, Rgb([31, 119, 180]));
    }
    img
}

/// Redraws `dir/plots/*.png` from `dir/train.jsonl`; returns the files written.
pub fn write_plots(dir: &Path) -> Result<Vec<PathBuf>> {
    let records = read_log(&dir.join(LOG))?;
    let mut out = vec![];
    for key in CURVES {
        let pts = curve(&records, key);
        if pts.is_empty() {
            continue;
        }
        let window = (pts.len() / 20).clamp(1, 50);
        let p = dir.join("plots").join(format!("{key}.png"));
        save_png(&p, &draw(key, &pts, window)).map_err(|e| TrainError::Invalid(e.to_string()))?;
        out.push(p);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_falling_curve_is_drawn_falling() {
        let pts: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, 10.0 - i as f64 * 0.2)).collect();
        let img = draw("loss", &pts, 1);
        // the average line's blue is near the top left and the bottom right, not the reverse
        let blue = |x: u32, y0: u32, y1: u32| (y0..y1).any(|y| img.get_pixel(x, y)[2] == 180);
        assert!(blue(75, 30, 90) && blue(600, 230, 290));
        assert!(!blue(600, 30, 90));
        let recs = vec![
            serde_json::json!({"iteration": 1, "loss": 2.0}),
            serde_json::json!({"iteration": 2, "loss": f64::NAN.to_string()}),
        ];
        assert_eq!(curve(&recs, "loss"), vec![(1.0, 2.0)]);
    }
}
