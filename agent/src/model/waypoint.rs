//! The waypoint predictor WP (CWP: Hong et al., "Bridging the Gap Between Learning in Discrete
//! and Continuous Environments for Vision-and-Language Navigation", 2022), SPEC §3.
//!
//! Per-view depth features `[b, 12, input_dim]` are projected to the hidden size and run through a
//! 2-layer transformer in which view `i` attends only to views `i − 1, i, i + 1` (circular); a
//! per-view head then predicts the logits of the polar bins the view covers. The result is a
//! heatmap of logits `[b, 120 angles, 12 distances]`; [`heatmap_probs`] turns it into P_t (a
//! softmax over all 1440 bins) and [`nms`] picks the candidate waypoints.
//!
//! Polar layout (docs/DESIGN.md, "Model conventions"): row-major `[angle][distance]`, index
//! `a · 12 + d`; angle bin `a` is centred at ego angle `3° · a` (counter-clockwise from forward),
//! distance bin `d` at `0.25 · (d + 1)` m. View `i` covers the 10 angle bins centred on bin `10 i`,
//! i.e. bins `10i − 5 … 10i + 4` (wrapped): its head outputs 120 = 10 × 12 values, row-major
//! `[k][d]`, and value `(k, d)` is the logit of angle bin `(10i − 5 + k) mod 120`, distance `d`.
//! There is no view-position embedding (as in CWP): the predictor is rotation-equivariant, so a
//! panorama turned by one view turns the heatmap by 10 angle bins.

use candle_core::{bail, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::model::nn::{linear, Linear};
use serde::{Deserialize, Serialize};
use stbooster_sim::VIEWS;

use super::nn::{self, BertLayer, Dropout, Head};

const LN_EPS: f64 = 1e-12;

/// The waypoint predictor's sizes and the polar grid. Defaults are the paper's / CWP's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WaypointConfig {
    /// Per-view input feature size (the depth encoder's output).
    pub input_dim: usize,
    /// Transformer hidden size.
    pub hidden: usize,
    /// Attention heads.
    pub heads: usize,
    /// Feed-forward (intermediate) size of the transformer layers.
    pub ffn: usize,
    /// Transformer layers (each widens the receptive field by one view on each side).
    pub layers: usize,
    /// Angle bins over 360° (a multiple of the 12 views).
    pub angle_bins: usize,
    /// Distance bins.
    pub distance_bins: usize,
    /// Width of an angle bin, degrees (`angle_bins · angle_bin_deg` = 360).
    pub angle_bin_deg: f64,
    /// Width of a distance bin, metres; bin `d` is centred at `(d + 1) · distance_bin_m`.
    pub distance_bin_m: f64,
    /// NMS half-window on the angle axis, in bins (wraps around).
    pub nms_angle_window: usize,
    /// NMS half-window on the distance axis, in bins (clamped at the ends).
    pub nms_distance_window: usize,
    /// Candidates NMS keeps at most.
    pub max_candidates: usize,
    /// σ of the training target's Gaussian on the angle axis, in bins.
    pub target_sigma_angle_bins: f64,
    /// σ of the training target's Gaussian on the distance axis, in bins.
    pub target_sigma_distance_bins: f64,
    /// Peak value of the training target (CWP scales the max-normalised map to 10).
    pub target_peak: f64,
}

impl Default for WaypointConfig {
    fn default() -> Self {
        WaypointConfig {
            input_dim: 128,
            hidden: 768,
            heads: 12,
            ffn: 3072,
            layers: 2,
            angle_bins: 120,
            distance_bins: 12,
            angle_bin_deg: 3.0,
            distance_bin_m: 0.25,
            nms_angle_window: 5,
            nms_distance_window: 7,
            max_candidates: 5,
            target_sigma_angle_bins: 1.0,
            target_sigma_distance_bins: 2.0,
            target_peak: 10.0,
        }
    }
}

impl WaypointConfig {
    /// Checks the sizes fit together; the message names the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.angle_bins == 0 || !self.angle_bins.is_multiple_of(VIEWS) {
            return Err(format!(
                "waypoint.angle_bins = {} must be a positive multiple of the {VIEWS} views",
                self.angle_bins
            ));
        }
        if ((self.angle_bins as f64) * self.angle_bin_deg - 360.0).abs() > 1e-6 {
            return Err(format!(
                "waypoint.angle_bins × angle_bin_deg = {} × {} must cover 360°",
                self.angle_bins, self.angle_bin_deg
            ));
        }
        if self.distance_bins == 0 || self.distance_bin_m <= 0.0 {
            return Err(format!(
                "waypoint.distance_bins = {} and distance_bin_m = {} must be positive",
                self.distance_bins, self.distance_bin_m
            ));
        }
        if self.heads == 0 || !self.hidden.is_multiple_of(self.heads) {
            return Err(format!(
                "waypoint.hidden = {} must be divisible by waypoint.heads = {}",
                self.hidden, self.heads
            ));
        }
        Ok(())
    }

    /// Number of polar bins (`angle_bins · distance_bins`, 1440).
    pub fn num_bins(&self) -> usize {
        self.angle_bins * self.distance_bins
    }

    /// Angle bins per view (10).
    pub fn bins_per_view(&self) -> usize {
        self.angle_bins / VIEWS
    }

    /// Ego angle of angle bin `a`'s centre, radians in `[0, 2π)`, counter-clockwise from forward.
    pub fn bin_angle_rad(&self, a: usize) -> f64 {
        (a as f64 * self.angle_bin_deg).to_radians()
    }

    /// Distance of distance bin `d`'s centre, metres.
    pub fn bin_distance_m(&self, d: usize) -> f64 {
        (d as f64 + 1.0) * self.distance_bin_m
    }
}

/// The CWP waypoint predictor.
#[derive(Debug, Clone)]
pub struct WaypointPredictor {
    input: Linear,
    layers: Vec<BertLayer>,
    head: Head,
    /// Additive neighbour mask `[1, 1, 12, 12]`: 0 for `|i − j| ≤ 1` (circular), −1e4 elsewhere.
    mask: Tensor,
    cfg: WaypointConfig,
}

impl WaypointPredictor {
    /// Weights: `input` (Linear input_dim → hidden, then ReLU), `layer.{i}` (BERT layers),
    /// `head` (`Linear → ReLU → LN → Linear`, hidden → hidden/2 → bins_per_view · distance_bins).
    pub fn new(vb: VarBuilder, cfg: &WaypointConfig, dropout: &Dropout) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            bail!("{e}");
        }
        let input = linear(cfg.input_dim, cfg.hidden, vb.pp("input"))?;
        let layers = (0..cfg.layers)
            .map(|i| {
                BertLayer::new(
                    vb.pp("layer").pp(i),
                    cfg.hidden,
                    cfg.heads,
                    cfg.ffn,
                    LN_EPS,
                    dropout,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let out = cfg.bins_per_view() * cfg.distance_bins;
        let head = Head::new(
            vb.pp("head"),
            cfg.hidden,
            (cfg.hidden / 2).max(1),
            out,
            LN_EPS,
        )?;
        let mut m = vec![-1e4f32; VIEWS * VIEWS];
        for i in 0..VIEWS {
            for j in [i + VIEWS - 1, i, i + 1] {
                m[i * VIEWS + j % VIEWS] = 0.0;
            }
        }
        let mask = Tensor::from_vec(m, (1, 1, VIEWS, VIEWS), vb.device())?.to_dtype(vb.dtype())?;
        Ok(WaypointPredictor {
            input,
            layers,
            head,
            mask,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &WaypointConfig {
        &self.cfg
    }

    /// `view_feats: [b, 12, input_dim]` (view `i` looks at ego angle 30°·i) →
    /// logits `[b, angle_bins, distance_bins]` in the layout of the module doc.
    pub fn forward(&self, view_feats: &Tensor) -> Result<Tensor> {
        let (b, n, d) = view_feats.dims3()?;
        if n != VIEWS || d != self.cfg.input_dim {
            bail!(
                "waypoint predictor: view features have shape [{b}, {n}, {d}], expected [b, {VIEWS}, {}]",
                self.cfg.input_dim
            );
        }
        let mut x = self.input.forward_relu(view_feats)?;
        for layer in &self.layers {
            x = layer.forward(&x, Some(&self.mask))?;
        }
        let (na, nd) = (self.cfg.angle_bins, self.cfg.distance_bins);
        // [b, 12, bins_per_view · nd] → [b, na, nd]: row 10i + k holds view i's bin k.
        let raw = self.head.forward(&x)?.reshape((b, na, nd))?;
        // view i's bin k is angle bin 10i − 5 + k: out[a] = raw[(a + 5) mod na].
        let off = self.cfg.bins_per_view() / 2;
        if off == 0 {
            return Ok(raw);
        }
        Tensor::cat(&[raw.narrow(1, off, na - off)?, raw.narrow(1, 0, off)?], 1)
    }
}

/// P_t: softmax over all bins of each heatmap. `logits: [b, A, Dd]` → `[b, A, Dd]`.
pub fn heatmap_probs(logits: &Tensor) -> Result<Tensor> {
    let (b, a, d) = logits.dims3()?;
    nn::softmax(&logits.reshape((b, a * d))?, D::Minus1)?.reshape((b, a, d))
}

/// The waypoint predictor's loss: mean squared error between the logits and the target heatmap
/// of [`waypoint_targets`] (CWP regresses the logits onto the 0–10 target, not P_t).
/// Both `[b, A, Dd]`; returns a scalar.
pub fn waypoint_loss(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    if logits.dims() != target.dims() {
        bail!(
            "waypoint loss: logits {:?} and target {:?} differ in shape",
            logits.dims(),
            target.dims()
        );
    }
    (logits - target.to_dtype(logits.dtype())?)?
        .sqr()?
        .mean_all()
}

/// A candidate waypoint picked by [`nms`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Candidate {
    pub angle_bin: usize,
    pub distance_bin: usize,
    /// Ego angle of the bin centre, radians in `[0, 2π)`, counter-clockwise from forward.
    pub angle_rad: f64,
    /// Distance of the bin centre, metres.
    pub distance_m: f64,
    /// The heat value at the bin.
    pub score: f32,
}

impl Candidate {
    /// Ego coordinates `(fwd, left)` in metres.
    pub fn ego(&self) -> (f64, f64) {
        (
            self.distance_m * self.angle_rad.cos(),
            self.distance_m * self.angle_rad.sin(),
        )
    }
}

/// Non-maximum suppression on a polar heatmap `heat: [angle_bins · distance_bins]` (row-major
/// `[angle][distance]`).
///
/// A bin is a peak when no bin in its window (±`nms_angle_window` angle bins, wrapping around;
/// ±`nms_distance_window` distance bins, clamped) is larger, and no *equal* bin in the window has
/// a smaller flat index (so a plateau gives one peak, its first bin). Bins with a score ≤ 0 are
/// never candidates (ETPNav keeps the non-zero entries of the suppressed map; P_t and Ĥ_t are
/// positive). Peaks are returned by descending score, ties by ascending flat index, at most
/// `max_candidates`.
pub fn nms(heat: &[f32], cfg: &WaypointConfig) -> Result<Vec<Candidate>> {
    let (na, nd) = (cfg.angle_bins, cfg.distance_bins);
    if heat.len() != na * nd {
        bail!(
            "nms: heatmap has {} values, expected {na} × {nd}",
            heat.len()
        );
    }
    let wa = cfg.nms_angle_window as isize;
    let wd = cfg.nms_distance_window;
    let mut peaks: Vec<(usize, f32)> = Vec::new();
    for a in 0..na {
        for d in 0..nd {
            let i = a * nd + d;
            let h = heat[i];
            if h.is_nan() || h <= 0.0 {
                continue;
            }
            let mut is_peak = true;
            'window: for da in -wa..=wa {
                let a2 = (a as isize + da).rem_euclid(na as isize) as usize;
                for d2 in d.saturating_sub(wd)..=(d + wd).min(nd - 1) {
                    let j = a2 * nd + d2;
                    let o = heat[j];
                    if j != i && (o > h || (o == h && j < i)) {
                        is_peak = false;
                        break 'window;
                    }
                }
            }
            if is_peak {
                peaks.push((i, h));
            }
        }
    }
    peaks.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
    peaks.truncate(cfg.max_candidates);
    Ok(peaks
        .into_iter()
        .map(|(i, score)| {
            let (a, d) = (i / nd, i % nd);
            Candidate {
                angle_bin: a,
                distance_bin: d,
                angle_rad: cfg.bin_angle_rad(a),
                distance_m: cfg.bin_distance_m(d),
                score,
            }
        })
        .collect())
}

/// The training target of one viewpoint: `neighbours_ego` are its graph neighbours as
/// `(ego angle rad, distance m)` (angle counter-clockwise from the agent's forward).
///
/// Each neighbour is placed at its nearest bin (angle rounded and wrapped; distance rounded to the
/// nearest bin centre and clamped into `0 … distance_bins − 1`, so a neighbour beyond 3 m lands in
/// the last ring), a Gaussian (σ = `target_sigma_angle_bins` × `target_sigma_distance_bins`,
/// circular on the angle axis, not truncated) is put around each placed bin, overlapping bumps take
/// the maximum, and the map is max-normalised and scaled to `target_peak`. No neighbours → zeros.
/// Returns `[angle_bins · distance_bins]`, row-major `[angle][distance]`.
pub fn waypoint_targets(neighbours_ego: &[(f64, f64)], cfg: &WaypointConfig) -> Vec<f32> {
    let (na, nd) = (cfg.angle_bins, cfg.distance_bins);
    let mut out = vec![0f64; na * nd];
    let (sa, sd) = (cfg.target_sigma_angle_bins, cfg.target_sigma_distance_bins);
    for &(angle, dist) in neighbours_ego {
        let a0 = (angle.to_degrees() / cfg.angle_bin_deg).round();
        let a0 = (a0 as i64).rem_euclid(na as i64) as usize;
        let d0 = (dist / cfg.distance_bin_m - 1.0)
            .round()
            .clamp(0.0, (nd - 1) as f64) as usize;
        for a in 0..na {
            let diff = a.abs_diff(a0);
            let da = diff.min(na - diff) as f64;
            for d in 0..nd {
                let dd = d as f64 - d0 as f64;
                let g = (-(da * da) / (2.0 * sa * sa) - dd * dd / (2.0 * sd * sd)).exp();
                let v = &mut out[a * nd + d];
                *v = v.max(g);
            }
        }
    }
    let max = out.iter().copied().fold(0.0, f64::max);
    if max > 0.0 {
        for v in &mut out {
            *v *= cfg.target_peak / max;
        }
    }
    out.into_iter().map(|v| v as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nms_of_a_heatmap_of_the_wrong_size_is_an_error() {
        let cfg = WaypointConfig::default();
        let e = nms(&[1.0; 7], &cfg).unwrap_err();
        assert!(e.to_string().contains("heatmap has 7 values"), "{e}");
    }
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn small_cfg() -> WaypointConfig {
        WaypointConfig {
            input_dim: 8,
            hidden: 16,
            heads: 4,
            ffn: 32,
            ..WaypointConfig::default()
        }
    }

    fn heat_with(peaks: &[(usize, usize, f32)]) -> Vec<f32> {
        let mut h = vec![0f32; 1440];
        for &(a, d, v) in peaks {
            h[a * 12 + d] = v;
        }
        h
    }

    fn bins(c: &[Candidate]) -> Vec<(usize, usize)> {
        c.iter().map(|c| (c.angle_bin, c.distance_bin)).collect()
    }

    #[test]
    fn nms_wraps_around_the_angle_axis() {
        let cfg = WaypointConfig::default();
        // 119 and 2 are 3 bins apart across the seam; 117 and 0 too; 10 is 11 bins from 119.
        let h = heat_with(&[(119, 6, 1.0), (2, 6, 0.8), (10, 6, 0.5)]);
        assert_eq!(bins(&nms(&h, &cfg).unwrap()), vec![(119, 6), (10, 6)]);
        let h = heat_with(&[(0, 3, 0.9), (117, 3, 0.7), (60, 3, 0.2)]);
        let c = nms(&h, &cfg).unwrap();
        assert_eq!(bins(&c), vec![(0, 3), (60, 3)]);
        assert_eq!(c[0].score, 0.9);
        assert_eq!(c[1].angle_rad, 180f64.to_radians());
        assert_eq!(c[1].distance_m, 1.0);
    }

    #[test]
    fn nms_suppression_window_is_5_angle_by_7_distance_bins() {
        let cfg = WaypointConfig::default();
        let cases = [
            ((55, 7), false),
            ((45, 7), false),
            ((55, 0), false),
            ((56, 0), true),
            ((44, 0), true),
            ((50, 8), true),
            ((45, 11), true),
        ];
        for ((a, d), kept) in cases {
            let h = heat_with(&[(50, 0, 1.0), (a, d, 0.5)]);
            let want = if kept {
                vec![(50, 0), (a, d)]
            } else {
                vec![(50, 0)]
            };
            assert_eq!(
                bins(&nms(&h, &cfg).unwrap()),
                want,
                "second peak at ({a}, {d})"
            );
        }
    }

    #[test]
    fn nms_keeps_at_most_five_by_descending_score_and_breaks_ties_by_index() {
        let cfg = WaypointConfig::default();
        let peaks: Vec<_> = (0..8)
            .map(|k| (k * 15, k % 12, 0.1 + 0.1 * k as f32))
            .collect();
        let c = nms(&heat_with(&peaks), &cfg).unwrap();
        assert_eq!(bins(&c), vec![(105, 7), (90, 6), (75, 5), (60, 4), (45, 3)]);
        assert!(c.windows(2).all(|w| w[0].score >= w[1].score));
        // a plateau (two equal neighbouring bins) gives one peak, the first bin
        let c = nms(
            &heat_with(&[(30, 4, 0.5), (31, 4, 0.5), (90, 0, 0.5)]),
            &cfg,
        )
        .unwrap();
        assert_eq!(bins(&c), vec![(30, 4), (90, 0)]);
    }

    #[test]
    fn candidate_ego_coordinates() {
        let cfg = WaypointConfig::default();
        let c = nms(&heat_with(&[(30, 7, 1.0)]), &cfg).unwrap()[0];
        let (f, l) = c.ego();
        assert!(f.abs() < 1e-12 && (l - 2.0).abs() < 1e-12, "{f} {l}");
        let c = nms(&heat_with(&[(60, 3, 1.0)]), &cfg).unwrap()[0];
        let (f, l) = c.ego();
        assert!((f + 1.0).abs() < 1e-12 && l.abs() < 1e-12, "{f} {l}");
    }

    #[test]
    fn forward_shapes_and_probabilities() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = small_cfg();
        let wp = WaypointPredictor::new(vb, &cfg, &Dropout::off()).unwrap();
        let x = Tensor::randn(0f32, 1.0, (3, 12, 8), &dev).unwrap();
        let logits = wp.forward(&x).unwrap();
        assert_eq!(logits.dims(), &[3, 120, 12]);
        let p = heatmap_probs(&logits).unwrap();
        assert_eq!(p.dims(), &[3, 120, 12]);
        let sums = p.sum((1, 2)).unwrap().to_vec1::<f32>().unwrap();
        for s in sums {
            assert!((s - 1.0).abs() < 1e-5, "{s}");
        }
        let bad = Tensor::randn(0f32, 1.0, (3, 11, 8), &dev).unwrap();
        assert!(wp.forward(&bad).is_err());
    }

    /// Angle bins of view `i` (10i − 5 … 10i + 4, wrapped).
    fn view_bins(i: usize) -> Vec<usize> {
        (0..10).map(|k| (10 * i + 120 - 5 + k) % 120).collect()
    }

    #[test]
    fn views_attend_only_to_their_neighbours() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        // wide enough that the head's ReLU → LN never sees a single live unit (whose normalised
        // output would not depend on its input)
        let cfg = WaypointConfig {
            hidden: 64,
            ffn: 64,
            ..small_cfg()
        };
        let wp = WaypointPredictor::new(vb, &cfg, &Dropout::off()).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 12, 8), &dev).unwrap();
        let mut v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for e in &mut v[6 * 8..7 * 8] {
            *e += 3.0;
        }
        let x2 = Tensor::from_vec(v, (1, 12, 8), &dev).unwrap();
        let l1 = wp
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let l2 = wp
            .forward(&x2)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // two layers: view 6 reaches views 4 … 8; the others must not move at all
        for view in 0..12usize {
            let dist = view.abs_diff(6).min(12 - view.abs_diff(6));
            let change = view_bins(view)
                .into_iter()
                .flat_map(|a| (0..12).map(move |d| a * 12 + d))
                .map(|i| (l1[i] - l2[i]).abs())
                .fold(0f32, f32::max);
            if dist >= 3 {
                assert!(change < 1e-6, "view {view} changed by {change}");
            } else {
                assert!(change > 1e-4, "view {view} did not change ({change})");
            }
        }
    }

    #[test]
    fn rotating_the_panorama_rotates_the_heatmap_by_ten_bins() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let wp = WaypointPredictor::new(vb, &small_cfg(), &Dropout::off()).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 12, 8), &dev).unwrap();
        // view i's features moved to view i + 1
        let rolled = Tensor::cat(
            &[x.narrow(1, 11, 1).unwrap(), x.narrow(1, 0, 11).unwrap()],
            1,
        )
        .unwrap();
        let l1 = wp
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let l2 = wp
            .forward(&rolled)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for a in 0..120 {
            for d in 0..12 {
                let (u, w) = (l1[a * 12 + d], l2[((a + 10) % 120) * 12 + d]);
                assert!((u - w).abs() < 1e-4, "bin ({a}, {d}): {u} vs {w}");
            }
        }
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = small_cfg();
        let wp = WaypointPredictor::new(vb, &cfg, &Dropout::off()).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 12, 8), &dev).unwrap();
        let t = waypoint_targets(&[(0.3, 1.2), (2.0, 2.6)], &cfg);
        let t = Tensor::from_vec([t.clone(), t].concat(), (2, 120, 12), &dev).unwrap();
        let loss = waypoint_loss(&wp.forward(&x).unwrap(), &t).unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let s = g
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(s > 0.0, "{name}: zero gradient");
        }
    }

    #[test]
    fn targets_peak_at_the_neighbour_bins_with_value_ten() {
        let cfg = WaypointConfig::default();
        // 90° (bin 30) at 1.5 m (bin 5); −6° (bin 118) at 0.75 m (bin 2); 10 m → last ring
        let t = waypoint_targets(
            &[(90f64.to_radians(), 1.5), (-6f64.to_radians(), 0.75)],
            &cfg,
        );
        assert_eq!(t.len(), 1440);
        assert!((t[30 * 12 + 5] - 10.0).abs() < 1e-6);
        assert!((t[118 * 12 + 2] - 10.0).abs() < 1e-6);
        let max = t.iter().copied().fold(0f32, f32::max);
        assert!((max - 10.0).abs() < 1e-6);
        // Gaussian: one angle bin off = 10·e^(−1/2); two distance bins off = 10·e^(−1/2)
        let e = 10.0 * (-0.5f32).exp();
        assert!((t[31 * 12 + 5] - e).abs() < 1e-5);
        assert!((t[30 * 12 + 7] - e).abs() < 1e-5);
        // wrap: bin 119 is one angle bin from 118, bin 0 two
        assert!((t[119 * 12 + 2] - e).abs() < 1e-5);
        assert!((t[2] - 10.0 * (-2.0f32).exp()).abs() < 1e-5);
        // overlapping bumps take the max, not the sum
        let t = waypoint_targets(&[(0.0, 1.0), (3f64.to_radians(), 1.0)], &cfg);
        assert!((t[3] - 10.0).abs() < 1e-6 && (t[12 + 3] - 10.0).abs() < 1e-6);
        let t = waypoint_targets(&[(0.0, 10.0)], &cfg);
        assert!((t[11] - 10.0).abs() < 1e-6);
        assert!(waypoint_targets(&[], &cfg).iter().all(|&v| v == 0.0));
    }

    #[test]
    fn config_rejects_mismatched_sizes() {
        let bad = WaypointConfig {
            angle_bins: 100,
            ..WaypointConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("angle_bins"));
        let toml = "hidden = 64\nheads = 4\nbogus = 1\n";
        assert!(toml::from_str::<WaypointConfig>(toml).is_err());
        let c: WaypointConfig = toml::from_str("hidden = 64\nheads = 4\n").unwrap();
        assert_eq!((c.hidden, c.angle_bins), (64, 120));
    }
}
