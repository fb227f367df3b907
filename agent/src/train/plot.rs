//! PNG plots of a run's curves (`DIR/plots/<key>.png`) from `train.jsonl`: every logged value
//! against the iteration, the raw points in a light colour and a moving average over them.

use std::path::{Path, PathBuf};

use image::RgbImage;
use plotters::prelude::*;

use super::state::{read_log, Result, TrainError, LOG};
use crate::io::{plot_font, save_png, PictureError};

/// Size of each plot, pixels.
pub const SIZE: (u32, u32) = (640, 320);
/// The raw points.
pub const RAW: RGBColor = RGBColor(158, 202, 225);
/// The moving average.
pub const AVERAGE: RGBColor = RGBColor(31, 119, 180);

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

/// The moving average over the last `window` points (fewer at the start), at each point.
pub fn moving_average(pts: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let w = window.max(1);
    (0..pts.len())
        .map(|i| {
            let lo = i.saturating_sub(w - 1);
            let s: f64 = pts[lo..=i].iter().map(|p| p.1).sum();
            (pts[i].0, s / (i + 1 - lo) as f64)
        })
        .collect()
}

/// A tick label of value `v` on an axis spanning `span`: as many decimals as a tenth of the span
/// needs, in scientific notation for magnitudes of a million and more.
pub fn tick_label(v: f64, span: f64) -> String {
    if v.abs() >= 1e6 {
        return format!("{v:.2e}");
    }
    let step = span / 10.0;
    let decimals = if step.is_finite() && step > 0.0 {
        (-step.log10() - 1e-9).ceil().clamp(0.0, 12.0) as usize
    } else {
        3
    };
    format!("{v:.decimals$}")
}

/// Draws one curve ([`SIZE`]): the raw points in [`RAW`], their moving average over `window`
/// points in [`AVERAGE`], axes with ticks, the iteration below and `key` as the title.
pub fn draw(
    key: &str,
    pts: &[(f64, f64)],
    window: usize,
) -> std::result::Result<RgbImage, PictureError> {
    let font = plot_font()?;
    let (w, h) = SIZE;
    let (xmin, xmax) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p.0), a.1.max(p.0))
    });
    let (ymin, ymax) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p.1), a.1.max(p.1))
    });
    // values beyond ±f64::MAX / 4 are clipped, so that the axes' spans stay finite
    let lim = f64::MAX / 4.0;
    let (xmin, xmax, ymin, ymax) = (xmin.max(-lim), xmax.min(lim), ymin.max(-lim), ymax.min(lim));
    let (xmin, xmax) = if xmin.is_finite() {
        (xmin, xmax.max(xmin + 1.0))
    } else {
        (0.0, 1.0)
    };
    let (ymin, ymax) = if ymin.is_finite() {
        let pad = ((ymax - ymin) * 0.05).max(1e-9 * ymax.abs().max(1.0));
        (ymin - pad, ymax + pad)
    } else {
        (0.0, 1.0)
    };
    let avg = moving_average(pts, window);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(key, (font, 20))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(xmin..xmax, ymin..ymax)?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| tick_label(*v, ymax - ymin))
            .label_style((font, 12))
            .axis_desc_style((font, 13))
            .light_line_style(RGBColor(240, 240, 240))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()?;
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 2, RAW.filled())))?
            .label("raw")
            .legend(|(x, y)| Circle::new((x + 10, y), 3, RAW.filled()));
        chart
            .draw_series(LineSeries::new(avg, AVERAGE.stroke_width(2)))?
            .label(format!("moving average ({} points)", window.max(1)))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], AVERAGE.stroke_width(2)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((font, 12))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(190, 190, 190))
            .draw()?;
        root.present()?;
    }
    RgbImage::from_raw(w, h, buf).ok_or_else(|| PictureError::Draw {
        what: format!("the plot of {key}"),
        message: format!("its buffer is not {w} × {h} RGB"),
    })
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
        draw(key, &pts, window)
            .and_then(|img| save_png(&p, &img))
            .map_err(|e| TrainError::Invalid(format!("{}: {e}", p.display())))?;
        out.push(p);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels of the moving average's colour (anti-aliased edges included).
    fn average_pixels(img: &RgbImage) -> Vec<(u32, u32)> {
        img.enumerate_pixels()
            .filter(|(_, _, p)| p[0] < 110 && p[2] > 150 && p[2] as i32 - p[0] as i32 > 90)
            .map(|(x, y, _)| (x, y))
            .collect()
    }

    #[test]
    fn a_falling_curve_is_drawn_falling() {
        let pts: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, 10.0 - i as f64 * 0.2)).collect();
        let img = draw("loss", &pts, 1).unwrap();
        assert_eq!(img.dimensions(), SIZE);
        // the average's blue is in the top-left and the bottom-right of the picture, and not in
        // the bottom-left or top-right (the legend's sample line sits top-right: skip its box)
        let (w, h) = SIZE;
        let blue = average_pixels(&img);
        let any = |x0: u32, x1: u32, y0: u32, y1: u32| {
            blue.iter()
                .any(|&(x, y)| (x0..x1).contains(&x) && (y0..y1).contains(&y))
        };
        assert!(any(0, w / 4, 0, h / 2), "top left");
        assert!(any(3 * w / 4, w, h / 2, h), "bottom right");
        assert!(!any(0, w / 4, 2 * h / 3, h), "not bottom left");
        assert!(
            !any(3 * w / 4, w, h / 3, h / 2),
            "not top right (below the legend)"
        );
        // the raw points are drawn, and there is text (black-ish pixels) for title and ticks
        assert!(img.pixels().any(|p| p.0 == [RAW.0, RAW.1, RAW.2]));
        assert!(
            img.pixels()
                .filter(|p| p[0] < 80 && p[1] < 80 && p[2] < 80)
                .count()
                > 200
        );
        let recs = vec![
            serde_json::json!({"iteration": 1, "loss": 2.0}),
            serde_json::json!({"iteration": 2, "loss": f64::NAN.to_string()}),
        ];
        assert_eq!(curve(&recs, "loss"), vec![(1.0, 2.0)]);
    }

    #[test]
    fn tick_labels_have_the_decimals_the_axis_needs() {
        assert_eq!(tick_label(0.00009, 0.0001), "0.00009");
        assert_eq!(tick_label(2.5, 3.0), "2.5");
        assert_eq!(tick_label(1500.0, 3000.0), "1500");
        assert_eq!(tick_label(2e300, 1e300), "2.00e300");
        assert_eq!(tick_label(1.0, 0.0), "1.000");
    }

    #[test]
    fn moving_average_and_degenerate_curves() {
        let pts = [(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)];
        assert_eq!(
            moving_average(&pts, 2),
            vec![(0.0, 1.0), (1.0, 2.0), (2.0, 4.0)]
        );
        // one point, a flat curve, no point, huge values: a picture each, no panic
        for pts in [
            vec![(5.0, 1.0)],
            vec![(0.0, 2.0), (1.0, 2.0)],
            vec![],
            vec![(0.0, 1e300), (1.0, -1e300)],
            vec![(0.0, f64::MAX), (1.0, -f64::MAX)],
        ] {
            assert_eq!(draw("x", &pts, 3).unwrap().dimensions(), SIZE);
        }
    }

    #[test]
    fn write_plots_writes_a_png_per_logged_curve() {
        let dir = tempfile::tempdir().unwrap();
        let log: String = (1..=30)
            .map(|i| {
                format!(
                    "{{\"iteration\": {i}, \"loss\": {}, \"lr\": 0.0001}}\n",
                    1.0 / i as f64
                )
            })
            .collect();
        std::fs::write(dir.path().join(LOG), log).unwrap();
        let files = write_plots(dir.path()).unwrap();
        assert_eq!(
            files,
            vec![
                dir.path().join("plots/loss.png"),
                dir.path().join("plots/lr.png")
            ]
        );
        let img = image::open(&files[0]).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), SIZE);
    }
}
