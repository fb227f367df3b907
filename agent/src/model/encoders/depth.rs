//! The depth encoder (SPEC §3: "a small ResNet → 128"): a trainable CNN over each view's depth,
//! randomly initialised and trained with the waypoint predictor (CWP's depth ResNet was
//! pretrained on PointGoal navigation; no such network ships in a registry, see the issue).
//!
//! A patchify stem (a `p×p` conv of stride `p`, p = 4: depth is smooth, and the cost of every
//! later layer falls by p²), then one residual block per further width, each halving the
//! resolution (3×3/2 conv → ReLU → 3×3 conv, plus a 1×1/2 projection shortcut, ReLU after the
//! sum), then a global average pool and a linear map to `out_dim`. No normalisation layers (so
//! nothing fused that would cut the autograd graph); ReLU only. Trained on 2 CPU cores, so small:
//! about 0.5 GMAC per 12-view panorama at 256² (4× less than a stride-2 stem would cost).
//!
//! Input: `[n, 1, H', W']` depth in metres divided by 10 (so in `[0, 1]`); [`DepthEncoder::encode_metres`]
//! takes the panorama layout `[n, H', W']` in metres.

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Module, Result, Shape, Tensor};
use candle_nn::{conv2d, Conv2d, Conv2dConfig, VarBuilder};
use rayon::prelude::*;

use crate::model::nn::{linear, Linear};
use serde::{Deserialize, Serialize};

use crate::model::conv::{conv2d_nhwc, conv2d_nhwc_relu};
use crate::model::kernels;

/// Sizes of the depth encoder (`[depth_encoder]` in a config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthEncoderConfig {
    /// Side (and stride) of the patchify stem, in pixels.
    pub stem_patch: usize,
    /// Channels of the stem and of each residual stage (each stage halves the resolution).
    pub channels: Vec<usize>,
    /// Size of the global feature per view.
    pub out_dim: usize,
}

impl Default for DepthEncoderConfig {
    /// Stem 4×4/4 to 16, stages 32 / 64 / 128, → 128: a stride-32 map (8×8 at 256², 4×4 at
    /// 128²).
    fn default() -> Self {
        DepthEncoderConfig {
            stem_patch: 4,
            channels: vec![16, 32, 64, 128],
            out_dim: 128,
        }
    }
}

/// What the depth encoder gives for `n` views.
#[derive(Debug, Clone)]
pub struct DepthFeatures {
    /// `[n, out_dim]`
    pub global: Tensor,
    /// `[n, h, w, channels.last]`: the last feature map (row 0 at the top), NHWC.
    pub map: Tensor,
}

#[derive(Debug, Clone)]
struct ResBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    shortcut: Conv2d,
}

impl ResBlock {
    fn new(vb: VarBuilder, cin: usize, cout: usize) -> Result<Self> {
        let s2 = Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        };
        let s1 = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let proj = Conv2dConfig {
            stride: 2,
            ..Default::default()
        };
        Ok(ResBlock {
            conv1: conv2d(cin, cout, 3, s2, vb.pp("conv1"))?,
            conv2: conv2d(cout, cout, 3, s1, vb.pp("conv2"))?,
            shortcut: conv2d(cin, cout, 1, proj, vb.pp("shortcut"))?,
        })
    }
}

impl ResBlock {
    /// NHWC in, NHWC out (the convolutions of [`conv2d_nhwc`]; the variables keep `Conv2d`'s
    /// layout and names).
    fn forward_nhwc(&self, x: &Tensor) -> Result<Tensor> {
        let c1 = &self.conv1;
        let y = conv2d_nhwc_relu(x, c1.weight(), c1.bias(), 2, 1)?;
        let y = conv_nhwc(&self.conv2, &y, 1, 1)?;
        (y + conv_nhwc(&self.shortcut, x, 2, 0)?)?.relu()
    }
}

/// `conv` over NHWC `x` with the given stride and padding.
fn conv_nhwc(conv: &Conv2d, x: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    conv2d_nhwc(x, conv.weight(), conv.bias(), stride, pad)
}

/// Depth in metres `[n, H, W]` → the stem's patches `[n·(H/p)·(W/p), p·p]` of
/// `clamp(d, 0, 10) / 10`, patch by patch in (row, column) order, edge pixels beyond a whole
/// patch dropped: what `clamp`, the division, and [`DepthEncoder::patchify`]'s five-dimensional
/// permute give, with the same bits (candle's `maximum`, `minimum` and `affine` expressions), in
/// one pass where those took four and a strided copy.
#[derive(Debug, Clone, Copy)]
struct MetrePatches {
    p: usize,
}

impl CustomOp1 for MetrePatches {
    fn name(&self) -> &'static str {
        "depth-metre-patches"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = kernels::f32_data(storage, layout, self.name())?;
        let (n, h, w) = layout.shape().dims3()?;
        let p = self.p.max(1);
        let (gh, gw) = (h / p, w / p);
        // candle's `x / 10.0` is `affine(1 / 10, 0)`: `v * mul + add` in f32
        let (mul, add) = ((1.0f64 / 10.0) as f32, 0f32);
        let scale = |v: f32| {
            let v = if v < 0.0 { 0.0 } else { v }; // maximum(v, 0)
            let v = if v > 10.0 { 10.0 } else { v }; // minimum(v, 10)
            v * mul + add
        };
        let row = gw * p * p;
        let mut out = vec![0f32; n * gh * row];
        if row > 0 {
            // one task per row of patches of one view
            out.par_chunks_mut(row).enumerate().for_each(|(r, dst)| {
                let (img, gy) = (r / gh, r % gh);
                for (gx, patch) in dst.chunks_exact_mut(p * p).enumerate() {
                    for (py, line) in patch.chunks_exact_mut(p).enumerate() {
                        let src = &d[(img * h + gy * p + py) * w + gx * p..][..p];
                        for (o, &v) in line.iter_mut().zip(src) {
                            *o = scale(v);
                        }
                    }
                }
            });
        }
        Ok((CpuStorage::F32(out), Shape::from((n * gh * gw, p * p))))
    }
}

/// The depth CNN, trainable.
#[derive(Debug, Clone)]
pub struct DepthEncoder {
    stem: Conv2d,
    blocks: Vec<ResBlock>,
    proj: Linear,
    cfg: DepthEncoderConfig,
}

impl DepthEncoder {
    /// Variables: `stem`, `blocks.{i}.{conv1,conv2,shortcut}`, `proj` (weights and biases).
    pub fn new(vb: VarBuilder, cfg: &DepthEncoderConfig) -> Result<Self> {
        let Some(&first) = cfg.channels.first() else {
            candle_core::bail!("depth encoder needs at least one channel width");
        };
        let p = cfg.stem_patch.max(1);
        let stem_cfg = Conv2dConfig {
            stride: p,
            ..Default::default()
        };
        let stem = conv2d(1, first, p, stem_cfg, vb.pp("stem"))?;
        let blocks = cfg
            .channels
            .windows(2)
            .enumerate()
            .map(|(i, w)| ResBlock::new(vb.pp(format!("blocks.{i}")), w[0], w[1]))
            .collect::<Result<Vec<_>>>()?;
        let last = cfg.channels[cfg.channels.len() - 1];
        Ok(DepthEncoder {
            stem,
            blocks,
            proj: linear(last, cfg.out_dim, vb.pp("proj"))?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &DepthEncoderConfig {
        &self.cfg
    }

    /// Global feature size.
    pub fn out_dim(&self) -> usize {
        self.cfg.out_dim
    }

    /// Side of the feature map for an `h × w` input.
    pub fn map_size(&self, h: usize, w: usize) -> (usize, usize) {
        let p = self.cfg.stem_patch.max(1);
        (1..self.cfg.channels.len())
            .fold((h / p, w / p), |(h, w), _| (h.div_ceil(2), w.div_ceil(2)))
    }

    /// The stem and its ReLU as a matrix product over non-overlapping `p×p` patches (what the
    /// `p×p`, stride-p convolution computes; its backward is far cheaper in this form): `[n, 1,
    /// H, W]` → `[n, H/p, W/p, C]` (NHWC), edge pixels beyond a whole patch dropped.
    fn patchify(&self, x: &Tensor) -> Result<Tensor> {
        let (n, _, h, w) = x.dims4()?;
        let p = self.cfg.stem_patch.max(1);
        let (gh, gw) = (h / p, w / p);
        let patches = x
            .narrow(2, 0, gh * p)?
            .narrow(3, 0, gw * p)?
            .reshape((n, gh, p, gw, p))?
            .permute((0, 1, 3, 2, 4))?
            .reshape((n * gh * gw, p * p))?;
        self.stem(&patches, (n, gh, gw))
    }

    /// The stem's product and ReLU over its patches `[n·gh·gw, p·p]`: `[n, gh, gw, C]`.
    fn stem(&self, patches: &Tensor, (n, gh, gw): (usize, usize, usize)) -> Result<Tensor> {
        let p = self.cfg.stem_patch.max(1);
        let c = self.cfg.channels[0];
        let weight = self.stem.weight().reshape((c, p * p))?;
        let y = match self.stem.bias() {
            Some(b) => kernels::linear_relu(patches, &weight, b)?,
            None => kernels::linear(patches, &weight, None)?.relu()?,
        };
        y.reshape((n, gh, gw, c))
    }

    /// `depth`: `[n, 1, H', W']`, metres / 10.
    pub fn forward(&self, depth: &Tensor) -> Result<DepthFeatures> {
        let (_, c, _, _) = depth.dims4()?;
        if c != 1 {
            candle_core::bail!("depth input must be [n, 1, H, W], got {:?}", depth.dims());
        }
        // NHWC from the stem on: each convolution's product is the next one's input
        self.blocks_from(self.patchify(depth)?)
    }

    /// The residual blocks, the pooling and the projection over the stem's NHWC map.
    fn blocks_from(&self, stem: Tensor) -> Result<DepthFeatures> {
        let mut x = stem;
        for b in &self.blocks {
            x = b.forward_nhwc(&x)?;
        }
        let (n, h, w, c) = x.dims4()?;
        let pooled = x.reshape((n, h * w, c))?.mean(1)?;
        Ok(DepthFeatures {
            global: self.proj.forward(&pooled)?,
            map: x,
        })
    }

    /// `depth`: the panorama's `f32 [n, H', W']` in metres (clipped to [0, 10] here).
    pub fn encode_metres(&self, depth: &Tensor) -> Result<DepthFeatures> {
        let p = self.cfg.stem_patch.max(1);
        let fast = depth.dtype() == DType::F32 && matches!(depth.device(), Device::Cpu);
        if !fast || depth.rank() != 3 || depth.track_op() {
            let x = (depth.clamp(0f32, 10f32)? / 10.0)?.unsqueeze(1)?;
            return self.forward(&x);
        }
        // the clip, the scale and the stem's patches in one pass (a depth image is data, never
        // a variable, so the op needs no backward; a tracked one takes the path above)
        let (n, h, w) = depth.dims3()?;
        let patches = depth.contiguous()?.apply_op1_no_bwd(&MetrePatches { p })?;
        self.blocks_from(self.stem(&patches, (n, h / p, w / p))?)
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_util::assert_all_gradients;
    use super::*;
    use crate::model::kernels::max_abs_diff;
    use candle_nn::VarMap;

    /// The default-sized encoder over `vm`'s fresh variables, on the CPU.
    fn default_encoder(vm: &VarMap) -> DepthEncoder {
        DepthEncoder::new(
            VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu),
            &Default::default(),
        )
        .unwrap()
    }

    #[test]
    fn shapes_for_vln_ce_and_cpu_depth_sizes() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = default_encoder(&vm);
        for (side, map) in [(256usize, 8usize), (128, 4), (90, 3)] {
            let d = Tensor::rand(0f32, 10.0, (2, side, side), &dev).unwrap();
            let f = enc.encode_metres(&d).unwrap();
            assert_eq!(f.global.dims(), &[2, 128]);
            assert_eq!(f.map.dims(), &[2, map, map, 128]);
            assert_eq!(enc.map_size(side, side), (map, map));
        }
    }

    #[test]
    fn patchify_stem_equals_the_strided_convolution_and_its_relu() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = default_encoder(&vm);
        let x = Tensor::rand(0f32, 1.0, (2, 1, 18, 13), &dev).unwrap();
        let ours = enc.patchify(&x).unwrap();
        let reference = enc
            .stem
            .forward(&x)
            .unwrap()
            .relu()
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        assert_eq!(ours.dims(), &[2, 4, 3, 16]);
        assert!(max_abs_diff(&ours, &reference) < 1e-5);
    }

    #[test]
    fn the_one_pass_metre_patches_give_the_clip_and_scale_path_bit_for_bit() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = default_encoder(&vm);
        // beyond both ends of the clip, and sides that leave edge pixels outside a whole patch
        let d = Tensor::rand(-3f32, 14.0, (3, 34, 29), &dev).unwrap();
        let ours = enc.encode_metres(&d).unwrap();
        let x = (d.clamp(0f32, 10f32).unwrap() / 10.0)
            .unwrap()
            .unsqueeze(1)
            .unwrap();
        let theirs = enc.forward(&x).unwrap();
        assert_eq!(ours.map.dims(), theirs.map.dims());
        assert_eq!(max_abs_diff(&ours.map, &theirs.map), 0.0);
        assert_eq!(max_abs_diff(&ours.global, &theirs.global), 0.0);
        // and the variables' gradients through both
        let grads = |f: &DepthFeatures| {
            (f.global.sqr().unwrap().sum_all().unwrap() + f.map.sum_all().unwrap())
                .unwrap()
                .backward()
                .unwrap()
        };
        let (go, gt) = (grads(&ours), grads(&theirs));
        for (name, v) in vm.data().lock().unwrap().iter() {
            let (a, b) = (go.get(v).unwrap(), gt.get(v).unwrap());
            assert_eq!(max_abs_diff(a, b), 0.0, "{name}");
        }
    }

    /// The encoder as it was before the NHWC convolutions (candle's NCHW `conv2d` layers).
    fn nchw_reference(enc: &DepthEncoder, x: &Tensor) -> (Tensor, Tensor) {
        let mut x = enc.stem.forward(x).unwrap().relu().unwrap();
        for b in &enc.blocks {
            let y = b.conv1.forward(&x).unwrap().relu().unwrap();
            let y = b.conv2.forward(&y).unwrap();
            x = (y + b.shortcut.forward(&x).unwrap())
                .unwrap()
                .relu()
                .unwrap();
        }
        let pooled = x.mean(3).unwrap().mean(2).unwrap();
        (
            enc.proj.forward(&pooled).unwrap(),
            x.permute((0, 2, 3, 1)).unwrap(),
        )
    }

    #[test]
    fn the_nhwc_encoder_equals_the_nchw_convolutions_with_their_gradients() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = default_encoder(&vm);
        // even sides: candle's own conv2d backward gets the shape wrong for odd ones at stride 2
        let x = Tensor::rand(0f32, 1.0, (3, 1, 64, 32), &dev).unwrap();
        let ours = enc.forward(&x).unwrap();
        let (global, map) = nchw_reference(&enc, &x);
        assert_eq!(ours.map.dims(), map.dims());
        assert!(max_abs_diff(&ours.global, &global) < 1e-5);
        assert!(max_abs_diff(&ours.map, &map) < 1e-5);
        let mix = Tensor::randn(0f32, 1.0, map.dims(), &dev).unwrap();
        let loss = |g: &Tensor, m: &Tensor| {
            (g.sqr().unwrap().sum_all().unwrap() + (m * &mix).unwrap().sum_all().unwrap())
                .unwrap()
                .backward()
                .unwrap()
        };
        let (go, gr) = (loss(&ours.global, &ours.map), loss(&global, &map));
        for (name, v) in vm.data().lock().unwrap().iter() {
            let (a, b) = (go.get(v).unwrap(), gr.get(v).unwrap());
            let scale = max_abs_diff(b, &b.zeros_like().unwrap());
            assert!(max_abs_diff(a, b) <= 1e-4 * (1.0 + scale), "{name}");
        }
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cfg = DepthEncoderConfig {
            stem_patch: 2,
            channels: vec![4, 8, 8],
            out_dim: 6,
        };
        let enc = DepthEncoder::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
        let d = Tensor::rand(0f32, 10.0, (3, 32, 32), &dev).unwrap();
        let f = enc.encode_metres(&d).unwrap();
        let loss = (f.global.sqr().unwrap().sum_all().unwrap() + f.map.sum_all().unwrap()).unwrap();
        assert_all_gradients(&vm, &loss.backward().unwrap());
    }

    #[test]
    fn different_depth_gives_different_features() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let enc = default_encoder(&vm);
        let near = Tensor::full(1f32, (1, 64, 64), &dev).unwrap();
        let far = Tensor::full(8f32, (1, 64, 64), &dev).unwrap();
        let a = enc.encode_metres(&near).unwrap().global;
        let b = enc.encode_metres(&far).unwrap().global;
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d > 1e-4, "{d}");
    }
}
