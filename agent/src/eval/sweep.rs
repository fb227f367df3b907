//! Robustness sweeps (`stbooster eval --sweep disturb.X=v1,v2,…`): one metrics row per level in
//! `sweep.json` (rows of other agents or checkpoints already there are kept, so runs of two
//! agents into the same directory compare), and `sweep.png`: SR and SPL against the level, one
//! line per agent/checkpoint.

use std::path::Path;

use image::RgbImage;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use stbooster_scenes::atomic::write_atomic;

use super::record::Summary;
use super::EvalError;
use crate::io::{plot_font, save_png, PictureError};

/// One row of `sweep.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    /// Agent (and checkpoint) the row belongs to.
    pub label: String,
    /// The swept key, e.g. `disturb.waypoint_ratio`.
    pub key: String,
    pub level: f64,
    pub summary: Summary,
}

/// Merges `rows` into `dir/sweep.json` (replacing rows of the same label, key and level) and
/// redraws `dir/sweep.png` for `key`.
pub fn write_sweep(dir: &Path, key: &str, rows: &[SweepRow]) -> Result<Vec<SweepRow>, EvalError> {
    let path = dir.join("sweep.json");
    let mut all: Vec<SweepRow> = if path.is_file() {
        let text =
            std::fs::read_to_string(&path).map_err(|e| EvalError::io("reading", &path, e))?;
        serde_json::from_str(&text).map_err(|error| EvalError::SweepFile {
            path: path.clone(),
            error,
        })?
    } else {
        vec![]
    };
    all.retain(|r| {
        !rows
            .iter()
            .any(|n| n.label == r.label && n.key == r.key && n.level == r.level)
    });
    all.extend(rows.iter().cloned());
    all.sort_by(|a, b| {
        (&a.key, &a.label)
            .cmp(&(&b.key, &b.label))
            .then(a.level.total_cmp(&b.level))
    });
    write_atomic(
        &path,
        (serde_json::to_string_pretty(&all).map_err(|e| EvalError::serialise("sweep.json", e))?
            + "\n")
            .as_bytes(),
    )?;
    let img = plot(key, &all)?;
    save_png(&dir.join("sweep.png"), &img)?;
    Ok(all)
}

const COLOURS: [[u8; 3]; 6] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [148, 103, 189],
    [255, 127, 14],
    [23, 190, 207],
];

/// Size of `sweep.png`, pixels.
pub const SIZE: (u32, u32) = (760, 340);
/// Height of the legend strip along the bottom, pixels.
const LEGEND_H: u32 = 30;

/// SR (left) and SPL (right) in percent against the level of `key`, one line with its points
/// per label, the labels' colours in a strip below ([`SIZE`]).
pub fn plot(key: &str, rows: &[SweepRow]) -> Result<RgbImage, PictureError> {
    let font = plot_font()?;
    let (w, h) = SIZE;
    let rows: Vec<&SweepRow> = rows.iter().filter(|r| r.key == key).collect();
    let mut labels: Vec<&str> = rows.iter().map(|r| r.label.as_str()).collect();
    labels.sort();
    labels.dedup();
    let max_level = rows
        .iter()
        .map(|r| r.level)
        .filter(|l| l.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let colour = |li: usize| {
        let [r, g, b] = COLOURS[li % COLOURS.len()];
        RGBColor(r, g, b)
    };
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let (charts, legend) = root.split_vertically(h - LEGEND_H);
        let panels = charts.split_evenly((1, 2));
        for (area, (name, get)) in panels.iter().zip([
            ("SR %", (|s: &Summary| s.mean.SR) as fn(&Summary) -> f64),
            ("SPL %", |s: &Summary| s.mean.SPL),
        ]) {
            let mut chart = ChartBuilder::on(area)
                .caption(name, (font, 18))
                .margin(10)
                .x_label_area_size(38)
                .y_label_area_size(40)
                .build_cartesian_2d(0.0..max_level, 0.0..100.0)?;
            chart
                .configure_mesh()
                .x_desc(key)
                .y_labels(5)
                .y_label_formatter(&|v| format!("{v:.0}"))
                .label_style((font, 12))
                .axis_desc_style((font, 13))
                .light_line_style(RGBColor(240, 240, 240))
                .bold_line_style(RGBColor(215, 215, 215))
                .draw()?;
            for (li, label) in labels.iter().enumerate() {
                let c = colour(li);
                let pts: Vec<(f64, f64)> = rows
                    .iter()
                    .filter(|r| r.label == *label && r.level.is_finite())
                    .map(|r| (r.level, 100.0 * get(&r.summary).clamp(0.0, 1.0)))
                    .collect();
                chart.draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))?;
                chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
            }
        }
        let style = (font, 13).into_font().color(&BLACK);
        let mut x = 50i32;
        let y = (LEGEND_H / 2) as i32;
        for (li, label) in labels.iter().enumerate() {
            let c = colour(li);
            legend.draw(&PathElement::new(
                vec![(x, y), (x + 20, y)],
                c.stroke_width(3),
            ))?;
            legend.draw(&Circle::new((x + 10, y), 4, c.filled()))?;
            legend.draw(&Text::new(
                label.to_string(),
                (x + 26, y - 8),
                style.clone(),
            ))?;
            let (tw, _) = legend.estimate_text_size(label, &style)?;
            x += 26 + tw as i32 + 24;
        }
        root.present()?;
    }
    RgbImage::from_raw(w, h, buf).ok_or_else(|| PictureError::Draw {
        what: format!("the sweep plot of {key}"),
        message: format!("its buffer is not {w} × {h} RGB"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(label: &str, level: f64, sr: f64) -> SweepRow {
        SweepRow {
            label: label.into(),
            key: "disturb.waypoint_ratio".into(),
            level,
            summary: Summary {
                split: "s".into(),
                agent: label.into(),
                episodes: 3,
                mean: crate::eval::metrics::EpisodeMetrics {
                    TL: 1.0,
                    NE: 1.0,
                    OSR: sr,
                    SR: sr,
                    SPL: sr / 2.0,
                    nDTW: 0.5,
                    SDTW: 0.2,
                },
                episodes_total: 3,
                episodes_failed: 0,
                complete: true,
                ndtw_reference: String::new(),
            },
        }
    }

    #[test]
    fn rows_merge_by_label_and_level_and_the_plot_draws_a_line_per_label() {
        let dir = tempfile::tempdir().unwrap();
        write_sweep(
            dir.path(),
            "disturb.waypoint_ratio",
            &[row("teacher", 0.0, 1.0), row("teacher", 0.5, 0.6)],
        )
        .unwrap();
        let all = write_sweep(
            dir.path(),
            "disturb.waypoint_ratio",
            &[row("random", 0.0, 0.1), row("teacher", 0.5, 0.7)],
        )
        .unwrap();
        assert_eq!(all.len(), 3);
        assert_eq!(
            all.iter()
                .find(|r| r.label == "teacher" && r.level == 0.5)
                .unwrap()
                .summary
                .mean
                .SR,
            0.7
        );
        let img = image::open(dir.path().join("sweep.png")).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), SIZE);
        // labels sort "random" (COLOURS[0]), "teacher" (COLOURS[1]). In the SR panel (left
        // half) the teacher starts at 100 % (top left) and the random agent's one point is at
        // 10 % (bottom left).
        let (w, h) = SIZE;
        let has = |c: [u8; 3], x0: u32, x1: u32, y0: u32, y1: u32| {
            (x0..x1).any(|x| (y0..y1).any(|y| img.get_pixel(x, y).0 == c))
        };
        assert!(has(COLOURS[1], 0, w / 4, 0, h / 3), "teacher at 100 % SR");
        assert!(
            has(COLOURS[0], 0, w / 4, h / 2, h - 40),
            "random at 10 % SR"
        );
        assert!(
            !has(COLOURS[0], 0, w / 2, 0, h / 2),
            "nothing random up there"
        );
        let n_colours = img
            .pixels()
            .filter(|p| p.0 == COLOURS[0] || p.0 == COLOURS[1])
            .count();
        assert!(n_colours > 50);
        // ticks, titles and the legend's labels: dark text pixels
        assert!(
            img.pixels()
                .filter(|p| p[0] < 80 && p[1] < 80 && p[2] < 80)
                .count()
                > 300
        );
    }

    #[test]
    fn a_sweep_of_one_level_or_no_row_still_plots() {
        let mut r = row("teacher", 0.0, 0.5);
        assert_eq!(
            plot("disturb.waypoint_ratio", &[r.clone()])
                .unwrap()
                .dimensions(),
            SIZE
        );
        assert_eq!(plot("other.key", &[r.clone()]).unwrap().dimensions(), SIZE);
        r.level = f64::NAN;
        r.summary.mean.SR = f64::INFINITY;
        assert_eq!(
            plot("disturb.waypoint_ratio", &[r]).unwrap().dimensions(),
            SIZE
        );
    }
}
