//! The local grid map M_t (BEVBert: An et al., "BEVBert: Multimodal Map Pre-training for
//! Language-guided Navigation", 2023), SPEC §3, and the ego frame every model module shares.
//!
//! Patch features of the 12 views (`P × P` per view) are lifted to the floor with the pooled depth
//! (pinhole model) and kept in the world frame for the whole episode (BEVBert keeps the history);
//! at each decision they are moved into the current ego frame and averaged per cell of an
//! `U × V` grid of `cell_m` cells, egocentric and heading-aligned, the agent in the centre cell.
//!
//! Conventions (docs/DESIGN.md, "Model conventions"): the agent at habitat heading θ has forward
//! `f = (−sin θ, −cos θ)` and left `l = (−cos θ, sin θ)` on the floor `(x, z)`; ego angles are
//! counter-clockwise from forward, so view `i` looks at ego angle 30°·i. Cell `(r, c)` (index
//! `r·V + c`) has its centre at `fwd = (U/2 − r − ½)·cell`, `left = (V/2 − c − ½)·cell`: row 0 is
//! farthest ahead, column 0 farthest left.

use std::sync::Arc;

use candle_core::{bail, Result};
use serde::{Deserialize, Serialize};
use stbooster_sim::{Pose, VIEWS};

use super::frame::{ego_to_world, world_to_ego};

/// The grid's geometry and the back-projection's filters. Defaults are BEVBert's / the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridConfig {
    /// Rows U (along the agent's forward axis).
    pub rows: usize,
    /// Columns V (along the agent's left axis).
    pub cols: usize,
    /// Side of a cell, metres.
    pub cell_m: f64,
    /// Points higher than this above the camera are dropped, metres.
    pub max_height_above_camera_m: f64,
    /// Horizontal (= vertical, square views) field of view of the depth / patch grid, degrees.
    pub hfov_deg: f64,
}

impl Default for GridConfig {
    fn default() -> Self {
        GridConfig {
            rows: 11,
            cols: 11,
            cell_m: 1.0,
            max_height_above_camera_m: 0.5,
            hfov_deg: 90.0,
        }
    }
}

impl GridConfig {
    /// `U · V`.
    pub fn num_cells(&self) -> usize {
        self.rows * self.cols
    }

    /// The cell holding ego point `(fwd, left)`, `None` outside the grid. A cell owns its far and
    /// left edges: `r = ⌊U/2 − fwd/cell⌋`, `c = ⌊V/2 − left/cell⌋`.
    pub fn cell_of_ego(&self, fwd: f64, left: f64) -> Option<(usize, usize)> {
        let r = (self.rows as f64 / 2.0 - fwd / self.cell_m).floor();
        let c = (self.cols as f64 / 2.0 - left / self.cell_m).floor();
        let inside = (0.0..self.rows as f64).contains(&r) && (0.0..self.cols as f64).contains(&c);
        inside.then_some((r as usize, c as usize))
    }

    /// Like [`GridConfig::cell_of_ego`] but clamped onto the border cells instead of `None`.
    pub fn cell_of_ego_clamped(&self, fwd: f64, left: f64) -> (usize, usize) {
        let r = (self.rows as f64 / 2.0 - fwd / self.cell_m).floor();
        let c = (self.cols as f64 / 2.0 - left / self.cell_m).floor();
        (
            r.clamp(0.0, (self.rows - 1) as f64) as usize,
            c.clamp(0.0, (self.cols - 1) as f64) as usize,
        )
    }

    /// Ego coordinates `(fwd, left)` of cell `(r, c)`'s centre, metres.
    pub fn cell_centre_ego(&self, r: usize, c: usize) -> (f64, f64) {
        (
            (self.rows as f64 / 2.0 - r as f64 - 0.5) * self.cell_m,
            (self.cols as f64 / 2.0 - c as f64 - 0.5) * self.cell_m,
        )
    }

    /// The cell position feature `(cos φ, sin φ, ρ / (U/2))` of every cell, row-major: `φ` the ego
    /// angle of the cell centre (0 for the agent's cell), `ρ` its distance from the agent in cells.
    pub fn cell_position_features(&self) -> Vec<[f32; 3]> {
        let half = self.rows as f64 / 2.0;
        (0..self.rows)
            .flat_map(|r| (0..self.cols).map(move |c| (r, c)))
            .map(|(r, c)| {
                let (f, l) = self.cell_centre_ego(r, c);
                let rho = f.hypot(l) / self.cell_m;
                let phi = if rho > 0.0 { l.atan2(f) } else { 0.0 };
                [phi.cos() as f32, phi.sin() as f32, (rho / half) as f32]
            })
            .collect()
    }
}

/// One back-projected patch: which patch, and where it lands in the ego frame (metres; `height`
/// relative to the camera, up positive).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackProjected {
    pub view: usize,
    pub row: usize,
    pub col: usize,
    pub fwd: f64,
    pub left: f64,
    pub height: f64,
}

/// Lifts a pooled z-depth panorama `patch_depth: [12, P, P]` (metres) to ego-frame points.
///
/// Pinhole model on the `P × P` patch grid: `f = P / (2 tan(HFOV/2))`, patch centres at
/// `(col + ½, row + ½)`, principal point `(P/2, P/2)`, row 0 at the top. In view `i`'s camera
/// frame a patch at z-depth `z` is `z` ahead, `(P/2 − col − ½)·z/f` to the left and
/// `(P/2 − row − ½)·z/f` up; view `i` is then turned by 30°·i counter-clockwise. Patches with zero
/// (or invalid) depth and points more than `max_height_above_camera_m` above the camera are
/// dropped. Returned view-major, then row, then column.
pub fn back_project(patch_depth: &[f32], p: usize, cfg: &GridConfig) -> Result<Vec<BackProjected>> {
    if patch_depth.len() != VIEWS * p * p {
        bail!(
            "back_project: {} depth values, expected {VIEWS} × {p} × {p}",
            patch_depth.len()
        );
    }
    let focal = p as f64 / (2.0 * (cfg.hfov_deg.to_radians() / 2.0).tan());
    let half = p as f64 / 2.0;
    let mut out = Vec::with_capacity(patch_depth.len());
    for view in 0..VIEWS {
        let (sa, ca) = (view as f64 * 30f64.to_radians()).sin_cos();
        for row in 0..p {
            for col in 0..p {
                let z = patch_depth[(view * p + row) * p + col] as f64;
                if z.is_nan() || z <= 0.0 {
                    continue;
                }
                let height = (half - row as f64 - 0.5) * z / focal;
                if height > cfg.max_height_above_camera_m {
                    continue;
                }
                let lc = (half - col as f64 - 0.5) * z / focal;
                out.push(BackProjected {
                    view,
                    row,
                    col,
                    fwd: z * ca - lc * sa,
                    left: z * sa + lc * ca,
                    height,
                });
            }
        }
    }
    Ok(out)
}

/// Average-pools a depth panorama `depth: [12, H, W]` to `[12, P, P]` with PyTorch's adaptive
/// bins (rows `⌊i·H/P⌋ … ⌈(i+1)·H/P⌉`). Zero pixels (no reading) are left out of the mean, so
/// that a patch half on a missing reading does not land at half its distance; a patch with no
/// reading at all pools to 0 and is dropped by [`back_project`].
pub fn avg_pool_depth(depth: &[f32], h: usize, w: usize, p: usize) -> Result<Vec<f32>> {
    if depth.len() != VIEWS * h * w || p == 0 {
        bail!(
            "avg_pool_depth: {} depth values pooled to {p} × {p}, expected {VIEWS} × {h} × {w} values and a grid of at least 1",
            depth.len()
        );
    }
    let bin = |i: usize, n: usize| (i * n / p, ((i + 1) * n).div_ceil(p));
    let mut out = vec![0f32; VIEWS * p * p];
    for v in 0..VIEWS {
        for i in 0..p {
            let (r0, r1) = bin(i, h);
            for j in 0..p {
                let (c0, c1) = bin(j, w);
                let (mut sum, mut n) = (0f64, 0usize);
                for r in r0..r1 {
                    for &d in &depth[(v * h + r) * w + c0..(v * h + r) * w + c1] {
                        if d > 0.0 {
                            sum += d as f64;
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    out[(v * p + i) * p + j] = (sum / n as f64) as f32;
                }
            }
        }
    }
    Ok(out)
}

/// The points of one decision, in the world frame.
#[derive(Debug)]
struct Chunk {
    step: usize,
    /// habitat `(x, z)` of each point
    xz: Vec<[f64; 2]>,
    /// `[points, dim]`
    feats: Vec<f32>,
}

/// M_t: every back-projected patch feature of the episode, in the world frame. `Clone` is cheap
/// (the per-decision point sets are shared), so Algorithm 1 can update the previous map again.
#[derive(Debug, Clone)]
pub struct GridMap {
    cfg: GridConfig,
    dim: usize,
    chunks: Vec<Arc<Chunk>>,
}

impl GridMap {
    /// An empty map for patch features of `dim` values.
    pub fn new(cfg: GridConfig, dim: usize) -> Self {
        GridMap {
            cfg,
            dim,
            chunks: Vec::new(),
        }
    }

    pub fn config(&self) -> &GridConfig {
        &self.cfg
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Points held, over all decisions.
    pub fn num_points(&self) -> usize {
        self.chunks.iter().map(|c| c.xz.len()).sum()
    }

    /// The decision steps that added points, in order.
    pub fn steps(&self) -> Vec<usize> {
        self.chunks.iter().map(|c| c.step).collect()
    }

    /// Adds one decision's panorama seen from `pose`: `patch_feats: [12, P, P, dim]`,
    /// `pooled_depth: [12, P, P]` z-depth metres (see [`avg_pool_depth`]).
    pub fn update(
        &mut self,
        pose: &Pose,
        patch_feats: &[f32],
        pooled_depth: &[f32],
        p: usize,
        step: usize,
    ) -> Result<()> {
        if patch_feats.len() != VIEWS * p * p * self.dim {
            bail!(
                "grid map: {} patch feature values, expected {VIEWS} × {p} × {p} × {}",
                patch_feats.len(),
                self.dim
            );
        }
        let pts = back_project(pooled_depth, p, &self.cfg)?;
        let mut xz = Vec::with_capacity(pts.len());
        let mut feats = Vec::with_capacity(pts.len() * self.dim);
        for q in &pts {
            let w = ego_to_world(pose.position, pose.heading, q.fwd, q.left);
            xz.push([w[0], w[2]]);
            let at = ((q.view * p + q.row) * p + q.col) * self.dim;
            feats.extend_from_slice(&patch_feats[at..at + self.dim]);
        }
        self.chunks.push(Arc::new(Chunk { step, xz, feats }));
        Ok(())
    }

    /// The grid seen from `pose`: the mean feature of each cell, `[U·V, dim]` row-major (empty
    /// cells 0), and the number of points in each cell, `[U·V]`.
    pub fn cells(&self, pose: &Pose) -> (Vec<f32>, Vec<u32>) {
        let d = self.dim;
        let mut sum = vec![0f64; self.cfg.num_cells() * d];
        let mut counts = vec![0u32; self.cfg.num_cells()];
        for chunk in &self.chunks {
            for (k, xz) in chunk.xz.iter().enumerate() {
                let q = [xz[0], pose.position[1], xz[1]];
                let (fwd, left) = world_to_ego(pose.position, pose.heading, q);
                let Some((r, c)) = self.cfg.cell_of_ego(fwd, left) else {
                    continue;
                };
                let cell = r * self.cfg.cols + c;
                counts[cell] += 1;
                for (s, &f) in sum[cell * d..(cell + 1) * d]
                    .iter_mut()
                    .zip(&chunk.feats[k * d..(k + 1) * d])
                {
                    *s += f as f64;
                }
            }
        }
        let mean = sum
            .chunks(d.max(1))
            .zip(&counts)
            .flat_map(|(s, &n)| {
                s.iter()
                    .map(move |&v| if n > 0 { (v / n as f64) as f32 } else { 0.0 })
            })
            .collect();
        (mean, counts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, z: f64, heading: f64) -> Pose {
        Pose {
            position: [x, 0.0, z],
            heading,
        }
    }

    #[test]
    fn cells_of_the_ego_frame() {
        let g = GridConfig::default();
        assert_eq!(g.cell_centre_ego(5, 5), (0.0, 0.0));
        assert_eq!(g.cell_centre_ego(0, 0), (5.0, 5.0));
        assert_eq!(g.cell_centre_ego(10, 0), (-5.0, 5.0));
        assert_eq!(g.cell_of_ego(0.0, 0.0), Some((5, 5)));
        assert_eq!(g.cell_of_ego(5.4, 5.4), Some((0, 0)));
        assert_eq!(g.cell_of_ego(-5.4, -5.4), Some((10, 10)));
        assert_eq!(g.cell_of_ego(1.0, -0.2), Some((4, 5)));
        assert_eq!(g.cell_of_ego(5.6, 0.0), None);
        assert_eq!(g.cell_of_ego(0.0, -5.6), None);
        assert_eq!(g.cell_of_ego_clamped(-9.0, 7.0), (10, 0));
        for r in 0..11 {
            for c in 0..11 {
                let (f, l) = g.cell_centre_ego(r, c);
                assert_eq!(g.cell_of_ego(f, l), Some((r, c)));
            }
        }
    }

    #[test]
    fn cell_position_features_by_hand() {
        let g = GridConfig::default();
        let f = g.cell_position_features();
        assert_eq!(f.len(), 121);
        let close = |x: [f32; 3], y: [f32; 3]| {
            assert!(
                x.iter().zip(&y).all(|(u, v)| (u - v).abs() < 1e-6),
                "{x:?} vs {y:?}"
            )
        };
        close(f[5 * 11 + 5], [1.0, 0.0, 0.0]);
        close(f[4 * 11 + 5], [1.0, 0.0, 1.0 / 5.5]); // 1 m ahead
        close(f[5 * 11 + 4], [0.0, 1.0, 1.0 / 5.5]); // 1 m left
        close(f[5 * 11 + 8], [0.0, -1.0, 3.0 / 5.5]); // 3 m right
        let s = std::f32::consts::FRAC_1_SQRT_2;
        close(f[10 * 11], [-s, s, 50f32.sqrt() / 5.5]); // behind-left corner
    }

    /// Depth 2.4 m on every patch of the given views (P = 4, HFOV 90°: f = 2, so the columns sit
    /// at ±0.6 m and ±1.8 m beside the view axis, the rows at ±0.6 m and ±1.8 m in height).
    fn wall_depth(views: &[usize]) -> Vec<f32> {
        let mut d = vec![0f32; 12 * 16];
        for &v in views {
            d[v * 16..(v + 1) * 16].fill(2.4);
        }
        d
    }

    #[test]
    fn back_projection_of_a_wall_at_two_point_four_metres() {
        let g = GridConfig::default();
        let pts = back_project(&wall_depth(&(0..12).collect::<Vec<_>>()), 4, &g).unwrap();
        // (2.4 as f32 is 2.4 to 1e-7)
        // rows 0 and 1 (1.8 m and 0.6 m above the camera) are dropped
        assert_eq!(pts.len(), 12 * 8);
        assert!(pts.iter().all(|q| q.row >= 2));
        let view0: Vec<_> = pts.iter().filter(|q| q.view == 0 && q.row == 2).collect();
        let want = [1.8, 0.6, -0.6, -1.8];
        for (q, l) in view0.iter().zip(want) {
            assert!(
                (q.fwd - 2.4).abs() < 1e-6
                    && (q.left - l).abs() < 1e-6
                    && (q.height + 0.6).abs() < 1e-6
            );
        }
        // view 3 looks left: the wall is 2.4 m to the left, column 0 is ahead
        let view3: Vec<_> = pts.iter().filter(|q| q.view == 3 && q.row == 3).collect();
        for (q, f) in view3.iter().zip([-1.8, -0.6, 0.6, 1.8]) {
            assert!(
                (q.left - 2.4).abs() < 1e-6
                    && (q.fwd - f).abs() < 1e-6
                    && (q.height + 1.8).abs() < 1e-6
            );
        }
        // every point is 2.4 m along its own view's axis
        for q in &pts {
            let (s, c) = (q.view as f64 * 30f64.to_radians()).sin_cos();
            assert!((q.fwd * c + q.left * s - 2.4).abs() < 1e-6);
        }
    }

    #[test]
    fn a_box_of_walls_lands_in_the_expected_cells() {
        let g = GridConfig::default();
        let mut m = GridMap::new(g.clone(), 1);
        // feature of a patch = its view index
        let feats: Vec<f32> = (0..12 * 16).map(|i| (i / 16) as f32).collect();
        let at = pose(0.0, 0.0, 0.0);
        m.update(&at, &feats, &wall_depth(&[0, 3, 6, 9]), 4, 0)
            .unwrap();
        let (mean, counts) = m.cells(&at);
        let mut want_counts = [0u32; 121];
        let mut want_mean = [0f32; 121];
        // corners hold two views' columns, the other ring cells one view's
        let ring: [((usize, usize), u32, f32); 12] = [
            ((3, 3), 4, 1.5),
            ((3, 7), 4, 4.5),
            ((7, 3), 4, 4.5),
            ((7, 7), 4, 7.5),
            ((3, 4), 2, 0.0),
            ((3, 6), 2, 0.0),
            ((4, 3), 2, 3.0),
            ((6, 3), 2, 3.0),
            ((7, 4), 2, 6.0),
            ((7, 6), 2, 6.0),
            ((4, 7), 2, 9.0),
            ((6, 7), 2, 9.0),
        ];
        for ((r, c), n, v) in ring {
            want_counts[r * 11 + c] = n;
            want_mean[r * 11 + c] = v;
        }
        assert_eq!(counts, want_counts.to_vec());
        for (i, (a, b)) in mean.iter().zip(want_mean).enumerate() {
            assert!((a - b).abs() < 1e-6, "cell {i}: {a} vs {b}");
        }
        // seen from 2 m further ahead (−z), the box is 2 rows nearer
        let (_, counts) = m.cells(&pose(0.0, -2.0, 0.0));
        assert_eq!(counts[5 * 11 + 3], 4);
        assert_eq!(counts[9 * 11 + 7], 4);
        assert_eq!(counts.iter().sum::<u32>(), 32);
    }

    /// A deterministic pseudo-random sequence in [0, 1).
    fn noise(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32) / (1u64 << 24) as f32
            })
            .collect()
    }

    #[test]
    fn turning_the_panorama_by_one_view_and_the_heading_by_30_degrees_gives_the_same_map() {
        let (p, d) = (5, 3);
        let depth: Vec<f32> = noise(12 * p * p, 1)
            .into_iter()
            .map(|v| 0.5 + 4.5 * v)
            .collect();
        let feats = noise(12 * p * p * d, 2);
        let roll = |x: &[f32], per_view: usize| {
            let mut y = vec![0f32; x.len()];
            for v in 0..12 {
                let w = (v + 1) % 12;
                y[w * per_view..(w + 1) * per_view]
                    .copy_from_slice(&x[v * per_view..(v + 1) * per_view]);
            }
            y
        };
        let g = GridConfig::default();
        let (mut a, mut b) = (GridMap::new(g.clone(), d), GridMap::new(g, d));
        let theta = 0.7;
        a.update(&pose(0.3, 0.1, theta), &feats, &depth, p, 0)
            .unwrap();
        let turned = pose(0.3, 0.1, theta - 30f64.to_radians());
        b.update(
            &turned,
            &roll(&feats, p * p * d),
            &roll(&depth, p * p),
            p,
            0,
        )
        .unwrap();
        for q in [pose(0.3, 0.1, theta), pose(-0.6, 1.2, 2.5)] {
            let (ma, ca) = a.cells(&q);
            let (mb, cb) = b.cells(&q);
            assert_eq!(ca, cb);
            assert!(ca.iter().sum::<u32>() > 50);
            for (x, y) in ma.iter().zip(&mb) {
                assert!((x - y).abs() < 1e-5, "{x} vs {y}");
            }
        }
    }

    #[test]
    fn the_map_keeps_history_and_clones_share_it() {
        let g = GridConfig::default();
        let mut m = GridMap::new(g, 1);
        let feats = vec![1f32; 12 * 16];
        m.update(&pose(0.0, 0.0, 0.0), &feats, &wall_depth(&[0]), 4, 0)
            .unwrap();
        let before = m.clone();
        m.update(
            &pose(0.0, 0.0, 0.0),
            &vec![3f32; 12 * 16],
            &wall_depth(&[0]),
            4,
            1,
        )
        .unwrap();
        assert_eq!((before.num_points(), m.num_points()), (8, 16));
        assert_eq!(m.steps(), vec![0, 1]);
        let (mean, counts) = m.cells(&pose(0.0, 0.0, 0.0));
        assert_eq!(counts[3 * 11 + 3], 4);
        assert!((mean[3 * 11 + 3] - 2.0).abs() < 1e-6);
        // points beyond the grid are kept and come back into view
        let mut far = GridMap::new(GridConfig::default(), 1);
        let mut depth = vec![0f32; 12 * 16];
        depth[..16].fill(8.0);
        far.update(&pose(0.0, 0.0, 0.0), &feats, &depth, 4, 0)
            .unwrap();
        assert_eq!(far.cells(&pose(0.0, 0.0, 0.0)).1.iter().sum::<u32>(), 0);
        // from 5 m ahead the wall is 3 m away; its columns at ±2 m are in, those at ±6 m are not
        assert_eq!(far.cells(&pose(0.0, -5.0, 0.0)).1.iter().sum::<u32>(), 4);
    }

    #[test]
    fn average_pooling_skips_zero_pixels() {
        let (h, w) = (4, 4);
        let mut depth = vec![0f32; 12 * h * w];
        // view 0: top-left block [1, 3; 0, 0], top-right block all zero, bottom row 2.0
        depth[0] = 1.0;
        depth[1] = 3.0;
        depth[8..16].fill(2.0);
        let pooled = avg_pool_depth(&depth, h, w, 2).unwrap();
        assert_eq!(&pooled[..4], &[2.0, 0.0, 2.0, 2.0]);
        // adaptive bins overlap when P does not divide H: 3 → 2 uses rows [0, 2) and [1, 3)
        let depth: Vec<f32> = (0..12 * 9).map(|i| 1.0 + (i % 9) as f32).collect();
        let pooled = avg_pool_depth(&depth, 3, 3, 2).unwrap();
        assert_eq!(&pooled[..4], &[3.0, 4.0, 6.0, 7.0]);
    }

    /// Regression (issue 19): wrong buffer sizes were `assert!`s (a panic of the whole run);
    /// they are errors naming the sizes.
    #[test]
    fn buffers_of_the_wrong_size_are_errors_not_panics() {
        let g = GridConfig::default();
        let e = back_project(&[1.0; 5], 4, &g).unwrap_err().to_string();
        assert!(
            e.contains("5 depth values") && e.contains("12 × 4 × 4"),
            "{e}"
        );
        let e = avg_pool_depth(&[1.0; 7], 3, 3, 2).unwrap_err().to_string();
        assert!(e.contains("7 depth values"), "{e}");
        assert!(avg_pool_depth(&[1.0; 12 * 9], 3, 3, 0).is_err());
        let mut m = GridMap::new(g, 2);
        let e = m
            .update(&pose(0.0, 0.0, 0.0), &[0.0; 3], &wall_depth(&[0]), 4, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 patch feature values"), "{e}");
        assert_eq!(m.num_points(), 0);
    }
}
