//! Robustness sweeps (`stbooster eval --sweep disturb.X=v1,v2,…`): one metrics row per level in
//! `sweep.json` (rows of other agents or checkpoints already there are kept, so runs of two
//! agents into the same directory compare), and `sweep.png`: SR and SPL against the level, one
//! line per agent/checkpoint.

use std::path::Path;

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use stbooster_scenes::episodes::write_atomic;

use super::pictures::draw_text;
use super::record::Summary;
use crate::io::{line, save_png};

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
pub fn write_sweep(dir: &Path, key: &str, rows: &[SweepRow]) -> Result<Vec<SweepRow>> {
    let path = dir.join("sweep.json");
    let mut all: Vec<SweepRow> = if path.is_file() {
        serde_json::from_str(&std::fs::read_to_string(&path)?)
            .with_context(|| format!("{}: not a sweep file", path.display()))?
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
        (serde_json::to_string_pretty(&all)? + "\n").as_bytes(),
    )?;
    let img = plot(key, &all);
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

/// SR (left) and SPL (right) in percent against the level, one line per label.
pub fn plot(key: &str, rows: &[SweepRow]) -> RgbImage {
    let (w, h) = (760u32, 340u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let rows: Vec<&SweepRow> = rows.iter().filter(|r| r.key == key).collect();
    let mut labels: Vec<&str> = rows.iter().map(|r| r.label.as_str()).collect();
    labels.sort();
    labels.dedup();
    let max_level = rows
        .iter()
        .map(|r| r.level)
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let black = Rgb([0, 0, 0]);
    let grey = Rgb([200, 200, 200]);
    for (panel, (name, get)) in [
        ("SR %", (|s: &Summary| s.SR) as fn(&Summary) -> f64),
        ("SPL %", |s: &Summary| s.SPL),
    ]
    .iter()
    .enumerate()
    {
        let (x0, y0, pw, ph) = (50.0 + panel as f64 * 370.0, 40.0, 300.0, 240.0);
        let to_px = |level: f64, v: f64| {
            (
                x0 + level / max_level * pw,
                y0 + ph - v.clamp(0.0, 1.0) * ph,
            )
        };
        for k in 0..=4 {
            let y = y0 + ph * k as f64 / 4.0;
            line(&mut img, (x0, y), (x0 + pw, y), 0.5, grey);
            draw_text(
                &mut img,
                (x0 - 32.0) as u32,
                (y - 3.0) as u32,
                &format!("{}", 100 - 25 * k),
                1,
                black,
            );
        }
        line(&mut img, (x0, y0), (x0, y0 + ph), 0.7, black);
        line(&mut img, (x0, y0 + ph), (x0 + pw, y0 + ph), 0.7, black);
        draw_text(&mut img, x0 as u32, 20, name, 2, black);
        draw_text(&mut img, x0 as u32, (y0 + ph + 12.0) as u32, "0", 1, black);
        draw_text(
            &mut img,
            (x0 + pw - 20.0) as u32,
            (y0 + ph + 12.0) as u32,
            &format!("{max_level}"),
            1,
            black,
        );
        for (li, label) in labels.iter().enumerate() {
            let c = Rgb(COLOURS[li % COLOURS.len()]);
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .filter(|r| r.label == *label)
                .map(|r| to_px(r.level, get(&r.summary)))
                .collect();
            for seg in pts.windows(2) {
                line(&mut img, seg[0], seg[1], 1.5, c);
            }
            for p in &pts {
                crate::io::disc(&mut img, p.0, p.1, 3.5, c);
            }
        }
    }
    draw_text(&mut img, 50, h - 22, &key.to_uppercase(), 1, black);
    for (li, label) in labels.iter().enumerate() {
        let c = Rgb(COLOURS[li % COLOURS.len()]);
        let x = 300 + 150 * li as u32;
        line(
            &mut img,
            (x as f64, (h - 19) as f64),
            (x as f64 + 18.0, (h - 19) as f64),
            1.5,
            c,
        );
        draw_text(&mut img, x + 24, h - 22, &label.to_uppercase(), 1, black);
    }
    img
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
                TL: 1.0,
                NE: 1.0,
                OSR: sr,
                SR: sr,
                SPL: sr / 2.0,
                nDTW: 0.5,
                SDTW: 0.2,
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
                .SR,
            0.7
        );
        let img = image::open(dir.path().join("sweep.png")).unwrap().to_rgb8();
        // the teacher's SR point at level 0 (100 %) is at the panel's top-left corner
        let colours: Vec<Rgb<u8>> = [(50u32, 40u32)]
            .iter()
            .map(|&(x, y)| *img.get_pixel(x, y))
            .collect();
        assert!(colours.iter().all(|c| c.0 != [255, 255, 255]));
        let n_colours = img
            .pixels()
            .filter(|p| p.0 == COLOURS[0] || p.0 == COLOURS[1])
            .count();
        assert!(n_colours > 50);
    }
}
