//! The per-episode pictures of `DIR/pictures/` (issue "Eval episodes end to end"): a top-down map
//! of the house with the episode drawn over it, what people look at before they read numbers.
//!
//! Layers, bottom to top: the GAH `H_t` (SPEC §3, VGWG) of every decision that recorded one, as a
//! magenta tint over its 11 m × 11 m egocentric square (rotated by the decision's heading,
//! docs/DESIGN.md "Model conventions"); the goal's success circle (red ring); the reference path
//! (blue); the low-level trajectory (orange); the last decision's graph — ghosts as hollow grey
//! circles, visited nodes as filled dark discs; the chosen waypoints (teal crosses); the start
//! (green disc with an arrow along the first decision's heading) and the goal (red disc). Below
//! the map, a legend strip in DejaVu Sans (embedded, [`crate::io::draw_text`]): the episode id,
//! SR, NE, SPL and the colour keys. Pure: data in, image out; [`write_episode_picture`] is the only I/O.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use stbooster_simbridge::TopDown;

use super::record::{DecisionRecord, EpisodeRecord};
use crate::io::{disc, draw_text, line, save_png, topdown_image, PictureError};
use crate::model::frame::world_to_ego;
use crate::model::grid_map::GridConfig;

/// The reference path.
pub const REFERENCE: Rgb<u8> = Rgb([30, 90, 230]);
/// The low-level trajectory.
pub const TRAJECTORY: Rgb<u8> = Rgb([255, 140, 0]);
/// The start disc and heading arrow.
pub const START: Rgb<u8> = Rgb([30, 170, 60]);
/// The goal disc and its success circle.
pub const GOAL: Rgb<u8> = Rgb([220, 20, 20]);
/// Visited nodes of the last decision's graph.
pub const VISITED: Rgb<u8> = Rgb([40, 40, 40]);
/// Ghost nodes of the last decision's graph.
pub const GHOST: Rgb<u8> = Rgb([90, 90, 90]);
/// Chosen waypoints.
pub const WAYPOINT: Rgb<u8> = Rgb([0, 160, 170]);
/// The GAH tint at its peak.
pub const GAH_TINT: Rgb<u8> = Rgb([230, 0, 200]);
/// Opacity of the GAH tint where the heatmap is at its maximum.
pub const GAH_MAX_ALPHA: f64 = 0.6;
/// Side of the GAH's egocentric square, metres (the grid map's 11 × 1 m).
pub const GAH_EXTENT_M: f64 = 11.0;

const LEGEND_BG: Rgb<u8> = Rgb([255, 255, 255]);
const LEGEND_FG: Rgb<u8> = Rgb([20, 20, 20]);

/// Draws episode `rec` over the top-down map `td` of its house. `reference_path` and `goal` are
/// habitat points (`[x, y, z]`, the episode frame), `goal_radius_m` the success distance. The
/// result is the map (same pixels ↔ floor mapping as `td`, so `td.to_pixel` applies) with a
/// legend strip appended below it.
pub fn draw_episode(
    td: &TopDown,
    reference_path: &[[f64; 3]],
    goal: [f64; 3],
    goal_radius_m: f64,
    rec: &EpisodeRecord,
) -> RgbImage {
    let mut img = topdown_image(td);
    let s = pixel_scale(td);
    let px = |q: [f64; 3]| td.to_pixel(q[0], q[2]);

    // the GAH of at most three decisions (the first, middle and last that have one): more
    // overlays would hide the house
    let with_gah: Vec<&DecisionRecord> = rec.decisions.iter().filter(|d| d.gah.is_some()).collect();
    let mut shown: Vec<usize> = match with_gah.len() {
        0 => vec![],
        n => vec![0, n / 2, n - 1],
    };
    shown.dedup();
    for i in shown {
        tint_gah(&mut img, td, with_gah[i]);
    }

    let (gx, gy) = px(goal);
    ring(
        &mut img,
        gx,
        gy,
        goal_radius_m / td.metres_per_pixel,
        0.8 * s,
        GOAL,
    );

    polyline(
        &mut img,
        reference_path.iter().map(|&q| px(q)),
        1.5 * s,
        REFERENCE,
    );
    polyline(
        &mut img,
        rec.trajectory.iter().map(|&q| px(q)),
        s,
        TRAJECTORY,
    );

    if let Some(last) = rec.decisions.last() {
        for &q in &last.ghost_nodes {
            let (x, y) = px(q);
            ring(&mut img, x, y, 2.5 * s, 0.6 * s, GHOST);
        }
        for &q in &last.visited_nodes {
            let (x, y) = px(q);
            disc(&mut img, x, y, 2.5 * s, VISITED);
        }
    }
    for q in rec.decisions.iter().filter_map(|d| d.chosen) {
        let (x, y) = px(q);
        cross(&mut img, x, y, 3.5 * s, 0.5 * s, WAYPOINT);
    }

    let start = rec
        .trajectory
        .first()
        .copied()
        .or_else(|| rec.decisions.first().map(|d| d.position));
    if let Some(p) = start {
        let (x, y) = px(p);
        if let Some(d) = rec.decisions.first() {
            let len = (0.8 / td.metres_per_pixel).max(10.0 * s);
            arrow(&mut img, (x, y), d.heading, len, 0.7 * s, START);
        }
        disc(&mut img, x, y, 4.0 * s, START);
    }
    disc(&mut img, gx, gy, 4.0 * s, GOAL);

    with_legend(img, rec)
}

/// Writes `dir/pictures/{episode_id}.png` atomically (characters of the id other than ASCII
/// letters, digits, `.`, `-` and `_` become `_`) and returns its path.
pub fn write_episode_picture(
    dir: &Path,
    td: &TopDown,
    reference_path: &[[f64; 3]],
    goal: [f64; 3],
    goal_radius_m: f64,
    rec: &EpisodeRecord,
) -> Result<PathBuf, PictureError> {
    let path = picture_path(dir, &rec.episode_id);
    save_png(
        &path,
        &draw_episode(td, reference_path, goal, goal_radius_m, rec),
    )?;
    Ok(path)
}

/// `dir/pictures/{episode_id}.png`, the id made safe as a file name.
pub fn picture_path(dir: &Path, episode_id: &str) -> PathBuf {
    let safe: String = episode_id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_') {
                c
            } else {
                '_'
            }
        })
        .collect();
    dir.join("pictures").join(format!("{safe}.png"))
}

/// Marker sizes are in pixels of a 400-pixel-wide map, scaled up for larger maps.
fn pixel_scale(td: &TopDown) -> f64 {
    (td.width.max(td.height) as f64 / 400.0).max(1.0)
}

fn blend(a: Rgb<u8>, b: Rgb<u8>, alpha: f64) -> Rgb<u8> {
    let mix = |x: u8, y: u8| (x as f64 * (1.0 - alpha) + y as f64 * alpha).round() as u8;
    Rgb([mix(a[0], b[0]), mix(a[1], b[1]), mix(a[2], b[2])])
}

/// Tints every map pixel inside decision `d`'s GAH square by the heatmap's value there,
/// normalised to [0, 1] over the heatmap (min ↦ clear, max ↦ [`GAH_MAX_ALPHA`]).
fn tint_gah(img: &mut RgbImage, td: &TopDown, d: &DecisionRecord) {
    let Some(gah) = d.gah.as_deref() else {
        return;
    };
    let side = (gah.len() as f64).sqrt().round() as usize;
    if side == 0 || side * side != gah.len() {
        tracing::warn!(
            "decision {}: GAH of {} values is not square; not drawn",
            d.step,
            gah.len()
        );
        return;
    }
    let grid = GridConfig {
        rows: side,
        cols: side,
        cell_m: GAH_EXTENT_M / side as f64,
        ..GridConfig::default()
    };
    let finite = gah.iter().copied().filter(|v| v.is_finite());
    let lo = finite.clone().fold(f32::INFINITY, f32::min);
    let hi = finite.fold(f32::NEG_INFINITY, f32::max);
    if hi <= lo {
        return; // flat, or no finite value: nothing to show (lo, hi are never NaN)
    }
    // Bounding box of the rotated square: its half-diagonal around the agent.
    let reach = GAH_EXTENT_M / 2.0 * std::f64::consts::SQRT_2 / td.metres_per_pixel;
    let (cx, cy) = td.to_pixel(d.position[0], d.position[2]);
    let x0 = (cx - reach).floor().max(0.0) as u32;
    let y0 = (cy - reach).floor().max(0.0) as u32;
    let x1 = ((cx + reach).ceil().max(0.0) as u32).min(img.width());
    let y1 = ((cy + reach).ceil().max(0.0) as u32).min(img.height());
    for y in y0..y1 {
        for x in x0..x1 {
            let q = [
                td.x_min + (x as f64 + 0.5) * td.metres_per_pixel,
                d.position[1],
                td.z_min + (y as f64 + 0.5) * td.metres_per_pixel,
            ];
            let (fwd, left) = world_to_ego(d.position, d.heading, q);
            let Some((r, c)) = grid.cell_of_ego(fwd, left) else {
                continue;
            };
            let v = gah[r * side + c];
            if !v.is_finite() {
                continue;
            }
            let alpha = GAH_MAX_ALPHA * ((v - lo) / (hi - lo)) as f64;
            if alpha > 0.0 {
                let p = img.get_pixel_mut(x, y);
                *p = blend(*p, GAH_TINT, alpha);
            }
        }
    }
}

fn polyline(img: &mut RgbImage, points: impl Iterator<Item = (f64, f64)>, r: f64, c: Rgb<u8>) {
    let mut prev: Option<(f64, f64)> = None;
    for p in points {
        match prev {
            Some(a) => line(img, a, p, r, c),
            None => disc(img, p.0, p.1, r, c),
        }
        prev = Some(p);
    }
}

/// A circle of radius `r` drawn `thickness` wide on either side. Only the image's pixels under
/// its bounding box are visited (a centre or radius far off the image costs nothing).
fn ring(img: &mut RgbImage, cx: f64, cy: f64, r: f64, thickness: f64, c: Rgb<u8>) {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let outer = r + thickness;
    if !(cx.is_finite() && cy.is_finite() && outer.is_finite() && outer >= 0.0) {
        return;
    }
    let inner = (r - thickness).max(0.0);
    let (icx, icy, ri) = (cx.round(), cy.round(), outer.ceil());
    let (x0, x1) = ((icx - ri).max(0.0), (icx + ri).min(w - 1.0));
    let (y0, y1) = ((icy - ri).max(0.0), (icy + ri).min(h - 1.0));
    if x0 > x1 || y0 > y1 {
        return;
    }
    for y in y0 as u32..=y1 as u32 {
        for x in x0 as u32..=x1 as u32 {
            let (dx, dy) = (x as f64 - icx, y as f64 - icy);
            let d2 = dx * dx + dy * dy;
            if d2 <= outer * outer && d2 >= inner * inner {
                img.put_pixel(x, y, c);
            }
        }
    }
}

/// A diagonal cross of half-size `half`.
fn cross(img: &mut RgbImage, cx: f64, cy: f64, half: f64, r: f64, c: Rgb<u8>) {
    line(img, (cx - half, cy - half), (cx + half, cy + half), r, c);
    line(img, (cx - half, cy + half), (cx + half, cy - half), r, c);
}

/// An arrow from `from` along habitat heading `heading` (forward `(−sin θ, −cos θ)` on the floor
/// `(x, z)`, which is also the pixel direction `(col, row)`), `len` pixels long.
fn arrow(img: &mut RgbImage, from: (f64, f64), heading: f64, len: f64, r: f64, c: Rgb<u8>) {
    let dir = (-heading.sin(), -heading.cos());
    let tip = (from.0 + dir.0 * len, from.1 + dir.1 * len);
    line(img, from, tip, r, c);
    let head = len * 0.35;
    for side in [-1.0, 1.0] {
        let a = side * 150f64.to_radians();
        let (ca, sa) = (a.cos(), a.sin());
        let d = (dir.0 * ca - dir.1 * sa, dir.0 * sa + dir.1 * ca);
        line(img, tip, (tip.0 + d.0 * head, tip.1 + d.1 * head), r, c);
    }
}

/// Legend text height (ascender to descender), pixels of a 400-pixel-wide picture.
const LEGEND_TEXT_PX: f32 = 12.0;

/// The map with a legend strip below it: the episode's id and metrics, then the colour keys.
fn with_legend(map: RgbImage, rec: &EpisodeRecord) -> RgbImage {
    let k = (map.width() / 400).max(1);
    let text_px = LEGEND_TEXT_PX * k as f32;
    let line_h = 14 * k;
    let pad = 3 * k;
    let strip = 2 * line_h + 2 * pad;
    let mut img = RgbImage::from_pixel(map.width(), map.height() + strip, LEGEND_BG);
    image::imageops::replace(&mut img, &map, 0, 0);

    let y0 = map.height() + pad;
    let mut text = format!(
        "Episode {}   SR {}   NE {:.2} m   SPL {:.2}",
        rec.episode_id, rec.success as u8, rec.NE, rec.SPL
    );
    if rec.error.is_some() {
        text.push_str("   error");
    }
    draw_text(&mut img, pad, y0, &text, text_px, LEGEND_FG);

    let keys = [
        (REFERENCE, "reference"),
        (TRAJECTORY, "path"),
        (START, "start"),
        (GOAL, "goal"),
        (VISITED, "node"),
        (GHOST, "ghost"),
        (WAYPOINT, "waypoint"),
        (GAH_TINT, "GAH"),
    ];
    let y = y0 + line_h;
    let mut x = pad;
    for (c, label) in keys {
        // a swatch as tall as the capitals, its top level with theirs
        for dy in 2 * k..10 * k {
            for dx in 0..8 * k {
                if x + dx < img.width() && y + dy < img.height() {
                    img.put_pixel(x + dx, y + dy, c);
                }
            }
        }
        x = draw_text(&mut img, x + 10 * k, y, label, text_px, LEGEND_FG) + 6 * k;
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    const BG: Rgb<u8> = Rgb([200, 200, 200]);

    /// A 200 × 200 grey map of 0.05 m pixels over x, z ∈ [0, 10] m.
    fn topdown() -> TopDown {
        TopDown {
            rgb: [BG.0; 200 * 200].concat(),
            height: 200,
            width: 200,
            x_min: 0.0,
            z_min: 0.0,
            metres_per_pixel: 0.05,
        }
    }

    fn record(trajectory: Vec<[f64; 3]>, decisions: Vec<DecisionRecord>) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: "7".into(),
            scene_id: "house_0".into(),
            instruction: "walk".into(),
            stopped: true,
            success: true,
            TL: 6.0,
            NE: 0.5,
            OSR: 1.0,
            SPL: 0.9,
            nDTW: 0.8,
            SDTW: 0.8,
            geodesic_start: 6.0,
            trajectory,
            actions: vec![],
            decisions,
            error: None,
        }
    }

    fn decision(position: [f64; 3], heading: f64, gah: Option<Vec<f32>>) -> DecisionRecord {
        DecisionRecord {
            step: 0,
            position,
            candidates: vec![],
            fused_candidates: vec![],
            chosen: None,
            gamma: None,
            stop_prob: None,
            visited_nodes: vec![],
            ghost_nodes: vec![],
            gah,
            heading,
            experts_agree: None,
            room_here: None,
        }
    }

    fn at(img: &RgbImage, td: &TopDown, x: f64, z: f64) -> Rgb<u8> {
        let (c, r) = td.to_pixel(x, z);
        *img.get_pixel(c.round() as u32, r.round() as u32)
    }

    #[test]
    fn goal_trajectory_reference_nodes_and_waypoints_land_on_their_pixels() {
        let td = topdown();
        // A straight walk along z = 5 from x = 2 to x = 8, the reference along z = 7.
        let traj: Vec<[f64; 3]> = (0..=24)
            .map(|i| [2.0 + 0.25 * i as f64, 0.0, 5.0])
            .collect();
        let reference = [[2.0, 0.0, 7.0], [8.0, 0.0, 7.0]];
        let mut d = decision([2.0, 0.0, 5.0], -std::f64::consts::FRAC_PI_2, None);
        d.chosen = Some([5.0, 0.0, 2.0]);
        d.visited_nodes = vec![[2.0, 0.0, 3.0]];
        d.ghost_nodes = vec![[8.0, 0.0, 3.0]];
        let rec = record(traj, vec![d]);
        let goal = [8.0, 0.0, 5.0];
        let img = draw_episode(&td, &reference, goal, 1.0, &rec);

        assert!(img.height() > 200, "a legend strip below the map");
        assert_eq!(at(&img, &td, 8.0, 5.0), GOAL);
        // The success circle (1 m = 20 px) passes 1 m below the goal.
        assert_eq!(at(&img, &td, 8.0, 6.0), GOAL);
        for x in [3.5, 4.5, 5.0, 6.0] {
            assert_eq!(at(&img, &td, x, 5.0), TRAJECTORY, "x = {x}");
            assert_eq!(at(&img, &td, x, 7.0), REFERENCE, "x = {x}");
        }
        assert_eq!(at(&img, &td, 5.0, 6.0), BG, "nothing between the two paths");
        assert_eq!(at(&img, &td, 2.0, 5.0), START);
        // Heading −π/2 faces +x: the arrow runs along the trajectory, ahead of the start disc.
        assert_eq!(at(&img, &td, 2.4, 5.0), START);
        assert_eq!(at(&img, &td, 2.0, 3.0), VISITED);
        assert_eq!(at(&img, &td, 8.0, 3.0), BG, "a ghost is hollow");
        assert_eq!(at(&img, &td, 8.0 + 2.5 * 0.05, 3.0), GHOST);
        assert_eq!(at(&img, &td, 5.0, 2.0), WAYPOINT);
    }

    /// Regression (issue 19): a goal at x = 1e308 panicked in `ring` (integer overflow) and a
    /// goal or reference point 1e6 m away took seconds to draw. Far points draw nothing,
    /// at once.
    #[test]
    fn far_goals_and_reference_points_draw_quickly_without_panicking() {
        let td = topdown();
        let traj = vec![[2.0, 0.0, 5.0], [2.25, 0.0, 5.0]];
        let rec = record(traj, vec![decision([2.0, 0.0, 5.0], 0.0, None)]);
        let t = std::time::Instant::now();
        for far in [1e308, -1e308, 1e6, f64::MAX] {
            let reference = [[2.0, 0.0, 7.0], [far, 0.0, -far], [8.0, 0.0, 7.0]];
            for goal in [[far, 0.0, 5.0], [5.0, 0.0, far], [5.0, 0.0, 5.0]] {
                for radius in [3.0, far.abs()] {
                    let img = draw_episode(&td, &reference, goal, radius, &rec);
                    assert_eq!(img.width(), 200);
                }
            }
        }
        assert!(t.elapsed().as_secs_f64() < 5.0, "{:?}", t.elapsed());
        // the trajectory is still drawn when the goal is off the map
        let reference = [[2.0, 0.0, 7.0], [8.0, 0.0, 7.0]];
        let img = draw_episode(&td, &reference, [1e308, 0.0, 5.0], 3.0, &rec);
        assert_eq!(at(&img, &td, 2.0, 7.0), REFERENCE);
        assert_eq!(at(&img, &td, 2.0, 5.0), START);
    }

    #[test]
    fn gah_bump_ahead_tints_ahead_not_behind() {
        let td = topdown();
        let p = [5.0, 0.0, 5.0];
        // A bump in GAH row 10, centre column 27: 3.4 m straight ahead; a half-height one in the
        // agent's row 27, column 10: 3.4 m to its left.
        let mut gah = vec![0.0f32; 55 * 55];
        gah[10 * 55 + 27] = 1.0;
        gah[27 * 55 + 10] = 0.5;
        for (heading, ahead, behind, left, right) in [
            // θ = 0 faces −z, its left is −x
            (0.0, (5.0, 1.6), (5.0, 8.4), (1.6, 5.0), (8.4, 5.0)),
            // θ = π/2 faces −x, its left is +z
            (
                std::f64::consts::FRAC_PI_2,
                (1.6, 5.0),
                (8.4, 5.0),
                (5.0, 8.4),
                (5.0, 1.6),
            ),
        ] {
            let rec = record(vec![], vec![decision(p, heading, Some(gah.clone()))]);
            let img = draw_episode(&td, &[], [0.5, 0.0, 9.5], 0.1, &rec);
            let peak = blend(BG, GAH_TINT, GAH_MAX_ALPHA);
            let half = blend(BG, GAH_TINT, GAH_MAX_ALPHA * 0.5);
            assert_eq!(at(&img, &td, ahead.0, ahead.1), peak, "θ = {heading}");
            assert_eq!(at(&img, &td, behind.0, behind.1), BG, "θ = {heading}");
            assert_eq!(at(&img, &td, left.0, left.1), half, "θ = {heading}");
            assert_eq!(at(&img, &td, right.0, right.1), BG, "θ = {heading}");
        }
    }

    #[test]
    fn gah_of_the_wrong_size_or_flat_is_skipped() {
        let td = topdown();
        let rec = record(
            vec![],
            vec![
                decision([5.0, 0.0, 5.0], 0.0, Some(vec![1.0; 10])),
                decision([5.0, 0.0, 5.0], 0.0, Some(vec![1.0; 55 * 55])),
            ],
        );
        let img = draw_episode(&td, &[], [0.5, 0.0, 9.5], 0.1, &rec);
        assert_eq!(at(&img, &td, 5.0, 1.6), BG);
    }

    #[test]
    fn the_legend_strip_carries_text_and_every_colour_key() {
        let td = topdown();
        let img = draw_episode(&td, &[], [0.5, 0.0, 9.5], 0.1, &record(vec![], vec![]));
        assert_eq!(img.width(), 200);
        let strip: Vec<Rgb<u8>> = (200..img.height())
            .flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .map(|(x, y)| *img.get_pixel(x, y))
            .collect();
        // anti-aliased text: dark greys, and greys between them and the background
        assert!(strip.iter().filter(|p| p[0] < 100 && p[0] == p[2]).count() > 100);
        assert!(strip
            .iter()
            .any(|p| *p != LEGEND_FG && *p != LEGEND_BG && p[0] == p[1] && p[1] == p[2]));
        // the keys that fit in 200 pixels (reference, path, start, …) have their swatch
        for c in [REFERENCE, TRAJECTORY, START] {
            assert!(strip.iter().filter(|p| **p == c).count() >= 64, "{c:?}");
        }
        // on a 400-pixel map all eight fit
        let wide = TopDown {
            rgb: [BG.0; 400 * 100].concat(),
            height: 100,
            width: 400,
            ..topdown()
        };
        let img = draw_episode(&wide, &[], [0.5, 0.0, 9.5], 0.1, &record(vec![], vec![]));
        for c in [
            REFERENCE, TRAJECTORY, START, GOAL, VISITED, GHOST, WAYPOINT, GAH_TINT,
        ] {
            let n = (100..img.height())
                .flat_map(|y| (0..400).map(move |x| (x, y)))
                .filter(|&(x, y)| *img.get_pixel(x, y) == c)
                .count();
            // (the greys of VISITED and GHOST also occur in the text's anti-aliasing)
            assert!(n >= 64, "{c:?}: {n}");
        }
    }

    #[test]
    fn writes_the_picture_under_pictures() {
        let dir = tempfile::tempdir().unwrap();
        let td = topdown();
        let mut rec = record(vec![[1.0, 0.0, 1.0], [2.0, 0.0, 1.0]], vec![]);
        rec.episode_id = "val/42".into();
        let path = write_episode_picture(dir.path(), &td, &[], [2.0, 0.0, 1.0], 3.0, &rec).unwrap();
        assert_eq!(path, dir.path().join("pictures").join("val_42.png"));
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.width(), 200);
        assert_eq!(*img.get_pixel(0, 199), BG);
    }
}
