//! VGWG, the visual-grounded waypoint guidance (SPEC §3): the guided attention heatmap (GAH)
//! `H_t = HFFN(M̃^f)`, its ground truth `H*_t`, and its fusion with the waypoint predictor's P_t.
//!
//! HFFN gives `m · n` = 25 values per grid cell, arranged into a `(mU) × (nV)` = 55 × 55
//! egocentric heatmap of 0.2 m cells over the same 11 m × 11 m as the grid (docs/DESIGN.md,
//! "Model conventions"): grid cell `(r, c)`'s values fill GAH rows `5r … 5r+4`, columns
//! `5c … 5c+4`, row-major, and GAH cell `(R, C)` is centred at
//! `fwd = (55/2 − R − ½)·0.2`, `left = (55/2 − C − ½)·0.2`. The fusion samples `H_t` bilinearly at
//! every polar bin centre of the waypoint predictor, `Ĥ_t = δ·H^polar + P_t`, and NMS runs again
//! on `Ĥ_t`.

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::grid_map::GridConfig;
use super::nn::Head;
use super::waypoint::WaypointConfig;

const LN_EPS: f64 = 1e-12;

/// VGWG's sizes and constants. Defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GahConfig {
    /// GAH cells per grid cell along each axis (m = n).
    pub sub_cells: usize,
    /// σ of the ground truth's Gaussian bump, in GAH cells.
    pub sigma_cells: f64,
    /// Peak value of the ground truth (ρ).
    pub rho: f64,
    /// Weight of the GAH in the fusion `Ĥ = δ·H^polar + P` (δ).
    pub delta: f64,
}

impl Default for GahConfig {
    fn default() -> Self {
        GahConfig {
            sub_cells: 5,
            sigma_cells: 2.0,
            rho: 10.0,
            delta: 1e-5,
        }
    }
}

/// The GAH's geometry: `rows × cols` cells of `cell_m`, the grid's area subdivided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GahGrid {
    pub rows: usize,
    pub cols: usize,
    pub cell_m: f64,
}

impl GahGrid {
    /// The GAH over `grid`, each grid cell split into `cfg.sub_cells²` cells (55 × 55 × 0.2 m).
    pub fn new(grid: &GridConfig, cfg: &GahConfig) -> Self {
        GahGrid {
            rows: grid.rows * cfg.sub_cells,
            cols: grid.cols * cfg.sub_cells,
            cell_m: grid.cell_m / cfg.sub_cells as f64,
        }
    }

    /// `rows · cols`.
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Ego `(fwd, left)` of GAH cell `(r, c)`'s centre, metres.
    pub fn cell_centre_ego(&self, r: usize, c: usize) -> (f64, f64) {
        (
            (self.rows as f64 / 2.0 - r as f64 - 0.5) * self.cell_m,
            (self.cols as f64 / 2.0 - c as f64 - 0.5) * self.cell_m,
        )
    }

    /// Continuous `(row, col)` of ego point `(fwd, left)`: integer values are cell centres.
    pub fn ego_to_rc(&self, fwd: f64, left: f64) -> (f64, f64) {
        (
            self.rows as f64 / 2.0 - fwd / self.cell_m - 0.5,
            self.cols as f64 / 2.0 - left / self.cell_m - 0.5,
        )
    }

    /// Half extents `(fwd, left)` of the map, metres (5.5, 5.5).
    pub fn half_extent(&self) -> (f64, f64) {
        (
            self.rows as f64 * self.cell_m / 2.0,
            self.cols as f64 * self.cell_m / 2.0,
        )
    }
}

/// HFFN: a per-cell MLP (`Linear → ReLU → LN → Linear`, hidden → hidden → m·n) whose outputs
/// tile the GAH. Weights under `vb` as [`Head`]'s (`0`, `2`, `3`).
#[derive(Debug, Clone)]
pub struct Hffn {
    head: Head,
    rows: usize,
    cols: usize,
    sub: usize,
}

impl Hffn {
    pub fn new(vb: VarBuilder, hidden: usize, grid: &GridConfig, cfg: &GahConfig) -> Result<Self> {
        let sub = cfg.sub_cells;
        Ok(Hffn {
            head: Head::new(vb, hidden, hidden, sub * sub, LN_EPS)?,
            rows: grid.rows,
            cols: grid.cols,
            sub,
        })
    }

    /// `cells: [b, U·V, h]` (row-major cells) → the per-cell values `[b, U·V, m·n]`.
    pub fn forward_cells(&self, cells: &Tensor) -> Result<Tensor> {
        let (b, n, h) = cells.dims3()?;
        if n != self.rows * self.cols {
            bail!(
                "HFFN: cell features have shape [{b}, {n}, {h}], expected [b, {} × {}, h]",
                self.rows,
                self.cols
            );
        }
        self.head.forward(cells)
    }

    /// `cells: [b, U·V, h]` → `H_t: [b, U·m, V·n]` (55 × 55), arranged as the module doc says.
    pub fn forward(&self, cells: &Tensor) -> Result<Tensor> {
        let b = cells.dim(0)?;
        let (u, v, s) = (self.rows, self.cols, self.sub);
        self.forward_cells(cells)?
            .reshape((b, u, v, s, s))?
            .permute((0, 1, 3, 2, 4))?
            .reshape((b, u * s, v * s))
    }
}

/// GAHP's loss: mean squared error between `H_t` and `H*_t`, both `[b, 55, 55]`; a scalar.
pub fn gah_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    if pred.dims() != target.dims() {
        bail!(
            "GAH loss: prediction {:?} and target {:?} differ in shape",
            pred.dims(),
            target.dims()
        );
    }
    (pred - target.to_dtype(pred.dtype())?)?.sqr()?.mean_all()
}

/// `H*_t` for the next reference waypoint at ego `target_ego = (fwd, left)` metres: a point outside
/// the map is first moved along its bearing onto the map's border (the rectangle ±5.5 m); then a
/// Gaussian bump of σ = `sigma_cells` GAH cells around it, normalised to a maximum of 1 over the
/// cell centres and scaled by ρ. Returns `[rows · cols]` row-major.
pub fn gah_target(target_ego: (f64, f64), g: &GahGrid, cfg: &GahConfig) -> Vec<f32> {
    let (mut f, mut l) = target_ego;
    let (hf, hl) = g.half_extent();
    let mut s: f64 = 1.0;
    if f.abs() > hf {
        s = s.min(hf / f.abs());
    }
    if l.abs() > hl {
        s = s.min(hl / l.abs());
    }
    f *= s;
    l *= s;
    let sig2 = 2.0 * (cfg.sigma_cells * g.cell_m).powi(2);
    let mut out: Vec<f64> = (0..g.rows)
        .flat_map(|r| (0..g.cols).map(move |c| (r, c)))
        .map(|(r, c)| {
            let (cf, cl) = g.cell_centre_ego(r, c);
            (-((cf - f).powi(2) + (cl - l).powi(2)) / sig2).exp()
        })
        .collect();
    let max = out.iter().copied().fold(0.0, f64::max);
    if max > 0.0 {
        for v in &mut out {
            *v *= cfg.rho / max;
        }
    }
    out.into_iter().map(|v| v as f32).collect()
}

/// Bilinear sample of a heatmap `[rows · cols]` at continuous `(row, col)` (integers are cell
/// centres), clamped to the border cells.
fn bilinear(h: &[f32], g: &GahGrid, r: f64, c: f64) -> f64 {
    let r = r.clamp(0.0, (g.rows - 1) as f64);
    let c = c.clamp(0.0, (g.cols - 1) as f64);
    let (r0, c0) = (r.floor() as usize, c.floor() as usize);
    let (r1, c1) = ((r0 + 1).min(g.rows - 1), (c0 + 1).min(g.cols - 1));
    let (tr, tc) = (r - r0 as f64, c - c0 as f64);
    let at = |r: usize, c: usize| h[r * g.cols + c] as f64;
    (1.0 - tr) * ((1.0 - tc) * at(r0, c0) + tc * at(r0, c1))
        + tr * ((1.0 - tc) * at(r1, c0) + tc * at(r1, c1))
}

/// `H^polar`: `gah: [rows · cols]` sampled bilinearly at every polar bin centre
/// `(θ_a, r_d)` of the waypoint predictor (ego point `(r cos θ, r sin θ)`), `[angle][distance]`.
pub fn polar_resample(gah: &[f32], g: &GahGrid, wp: &WaypointConfig) -> Result<Vec<f32>> {
    if gah.len() != g.len() {
        bail!(
            "polar_resample: a GAH of {} values, expected {} × {}",
            gah.len(),
            g.rows,
            g.cols
        );
    }
    let mut out = Vec::with_capacity(wp.num_bins());
    for a in 0..wp.angle_bins {
        let (s, c) = wp.bin_angle_rad(a).sin_cos();
        for d in 0..wp.distance_bins {
            let r = wp.bin_distance_m(d);
            let (row, col) = g.ego_to_rc(r * c, r * s);
            out.push(bilinear(gah, g, row, col) as f32);
        }
    }
    Ok(out)
}

/// `Ĥ_t = δ·H^polar + P_t`, element-wise over the polar bins.
pub fn fuse(gah_polar: &[f32], p: &[f32], delta: f64) -> Result<Vec<f32>> {
    if gah_polar.len() != p.len() {
        bail!(
            "fuse: H^polar has {} values, P_t {}",
            gah_polar.len(),
            p.len()
        );
    }
    Ok(gah_polar
        .iter()
        .zip(p)
        .map(|(&h, &p)| (delta * h as f64 + p as f64) as f32)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::waypoint::{heatmap_probs, nms};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn argmax(v: &[f32]) -> usize {
        (0..v.len())
            .max_by(|&i, &j| v[i].total_cmp(&v[j]).then(j.cmp(&i)))
            .unwrap()
    }

    #[test]
    fn hffn_tiles_each_cells_values_into_a_5x5_block() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let (grid, cfg) = (GridConfig::default(), GahConfig::default());
        let hffn = Hffn::new(vb, 16, &grid, &cfg).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 121, 16), &dev).unwrap();
        let h = hffn.forward(&x).unwrap();
        assert_eq!(h.dims(), &[2, 55, 55]);
        let per_cell = hffn.forward_cells(&x).unwrap().to_vec3::<f32>().unwrap();
        let h = h.to_vec3::<f32>().unwrap();
        for b in 0..2 {
            for (r, c, k) in [(0, 0, 0), (0, 0, 7), (3, 9, 24), (10, 10, 13), (5, 5, 4)] {
                let (i, j) = (k / 5, k % 5);
                assert_eq!(h[b][5 * r + i][5 * c + j], per_cell[b][r * 11 + c][k]);
            }
        }
        // the loss reaches every HFFN parameter
        let t = Tensor::from_vec(
            gah_target((1.0, 2.0), &GahGrid::new(&grid, &cfg), &cfg),
            (1, 55, 55),
            &dev,
        )
        .unwrap()
        .repeat((2, 1, 1))
        .unwrap();
        let grads = gah_loss(&hffn.forward(&x).unwrap(), &t)
            .unwrap()
            .backward()
            .unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            assert!(
                g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0,
                "{name}"
            );
        }
        assert!(hffn
            .forward(&Tensor::zeros((1, 120, 16), DType::F32, &dev).unwrap())
            .is_err());
    }

    #[test]
    fn gah_geometry_matches_the_grid_convention() {
        let g = GahGrid::new(&GridConfig::default(), &GahConfig::default());
        assert_eq!((g.rows, g.cols, g.len()), (55, 55, 3025));
        assert!((g.cell_m - 0.2).abs() < 1e-15);
        let (f, l) = g.cell_centre_ego(27, 27);
        assert!(f.abs() < 1e-12 && l.abs() < 1e-12);
        let (f, l) = g.cell_centre_ego(0, 54);
        assert!((f - 5.4).abs() < 1e-12 && (l + 5.4).abs() < 1e-12);
        let (r, c) = g.ego_to_rc(1.0, -2.0);
        assert!((r - 22.0).abs() < 1e-9 && (c - 37.0).abs() < 1e-9);
        // GAH cells 5r … 5r+4 lie inside grid cell r
        let grid = GridConfig::default();
        for (gr, gc) in [(0, 0), (12, 40), (27, 27), (54, 3)] {
            let (f, l) = g.cell_centre_ego(gr, gc);
            assert_eq!(grid.cell_of_ego(f, l), Some((gr / 5, gc / 5)));
        }
    }

    #[test]
    fn target_peaks_at_the_waypoint_and_is_clamped_to_the_border() {
        let cfg = GahConfig::default();
        let g = GahGrid::new(&GridConfig::default(), &cfg);
        let t = gah_target((1.0, -2.0), &g, &cfg);
        assert_eq!(argmax(&t), 22 * 55 + 37);
        assert!((t[22 * 55 + 37] - 10.0).abs() < 1e-6);
        // σ = 2 cells: two cells away is 10·e^(−1/2)
        assert!((t[24 * 55 + 37] - 10.0 * (-0.5f32).exp()).abs() < 1e-5);
        // 20 m ahead → onto the front border at (5.5, 0): the peak is row 0, max still 10
        let t = gah_target((20.0, 0.0), &g, &cfg);
        assert_eq!(argmax(&t), 27);
        assert!((t[27] - 10.0).abs() < 1e-6);
        // bearing 45° far away → the front-left corner
        assert_eq!(argmax(&gah_target((10.0, 10.0), &g, &cfg)), 0);
        // bearing kept: (12, −6) → (5.5, −2.75) → row 0, column ⌊27.5 + 13.75⌋ = 41
        assert_eq!(argmax(&gah_target((12.0, -6.0), &g, &cfg)), 41);
    }

    #[test]
    fn polar_resampling_of_a_bump_peaks_at_its_bin() {
        let cfg = GahConfig::default();
        let g = GahGrid::new(&GridConfig::default(), &cfg);
        let wp = WaypointConfig::default();
        // (angle bin, distance bin) whose centre is also a GAH cell centre
        for (a, d) in [(0usize, 3usize), (30, 7), (60, 11), (90, 3), (45, 7)] {
            let (th, r) = (wp.bin_angle_rad(a), wp.bin_distance_m(d));
            let t = gah_target((r * th.cos(), r * th.sin()), &g, &cfg);
            let polar = polar_resample(&t, &g, &wp).unwrap();
            assert_eq!(polar.len(), 1440);
            let best = argmax(&polar);
            assert_eq!((best / 12, best % 12), (a, d), "bump at bin ({a}, {d})");
            if a % 30 == 0 {
                assert!((polar[best] - 10.0).abs() < 1e-5, "{}", polar[best]);
            }
        }
        // a bump between bin centres still peaks at the nearest bin
        let (th, r) = (40.0f64.to_radians(), 2.05);
        let polar =
            polar_resample(&gah_target((r * th.cos(), r * th.sin()), &g, &cfg), &g, &wp).unwrap();
        let best = argmax(&polar);
        assert!(
            (best / 12).abs_diff(13) <= 1 && best % 12 == 7,
            "{} {}",
            best / 12,
            best % 12
        );
    }

    #[test]
    fn fusion_with_zero_delta_keeps_the_candidates_and_a_large_one_moves_them_to_the_bump() {
        let dev = Device::Cpu;
        let wp = WaypointConfig::default();
        let cfg = GahConfig::default();
        let g = GahGrid::new(&GridConfig::default(), &cfg);
        // random logits with a clear winner at bin (10, 2)
        let mut l = (Tensor::randn(0f32, 1.0, (1440,), &dev).unwrap() * 2.0)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        l[10 * 12 + 2] = 20.0;
        let logits = Tensor::from_vec(l, (1, 120, 12), &dev).unwrap();
        let p = heatmap_probs(&logits)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // the GAH bump at bin (60, 7): 2 m straight behind
        let (th, r) = (wp.bin_angle_rad(60), wp.bin_distance_m(7));
        let polar =
            polar_resample(&gah_target((r * th.cos(), r * th.sin()), &g, &cfg), &g, &wp).unwrap();
        let base = nms(&p, &wp).unwrap();
        assert_eq!(nms(&fuse(&polar, &p, 0.0).unwrap(), &wp).unwrap(), base);
        assert_eq!(fuse(&polar, &p, 0.0).unwrap(), p);
        let moved = nms(&fuse(&polar, &p, 1.0).unwrap(), &wp).unwrap();
        assert_eq!((base[0].angle_bin, base[0].distance_bin), (10, 2));
        assert_eq!((moved[0].angle_bin, moved[0].distance_bin), (60, 7));
        // the paper's δ = 1e-5 nudges: the fused score at the bump bin rises by δ·10
        let fused = fuse(&polar, &p, cfg.delta).unwrap();
        let i = 60 * 12 + 7;
        assert!((fused[i] - p[i] - 1e-4).abs() < 1e-7);
    }

    /// Regression (issue 19): a GAH or heatmap of the wrong length was an `assert!`.
    #[test]
    fn a_gah_or_heatmap_of_the_wrong_length_is_an_error() {
        let cfg = GahConfig::default();
        let g = GahGrid::new(&GridConfig::default(), &cfg);
        let wp = WaypointConfig::default();
        let e = polar_resample(&[0.0; 3], &g, &wp).unwrap_err().to_string();
        assert!(e.contains("a GAH of 3 values"), "{e}");
        let e = fuse(&[0.0; 3], &[0.0; 4], 1.0).unwrap_err().to_string();
        assert!(e.contains("3 values") && e.contains("4"), "{e}");
    }
}
