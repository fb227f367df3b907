//! Convolutions over NHWC maps as im2col + one matrix product, forward and backward (issue 17
//! item 3): the depth encoder's 3×3 and 1×1 convolutions.
//!
//! candle's `conv2d` works on NCHW: it unfolds the input, multiplies, then transposes the result
//! back to NCHW and copies it, and its backward goes through `conv_transpose2d`, a direct loop.
//! Here the map stays NHWC from layer to layer, so the unfolded rows are contiguous runs of
//! channels and the product's output already is the next layer's input: [`Im2col`] copies each
//! output pixel's `k×k` window (taps in (row, column, channel) order, zeros outside), and one
//! linear map over it follows ([`kernels::linear`](super::kernels::linear)) with the weight
//! as `[cout, k·k·cin]` (one contiguous copy of the small weight per forward; the product's
//! weight gradient comes out in that layout), with the bias (and the ReLU that follows,
//! [`conv2d_nhwc_relu`]) in the product's pass. The input's gradient is [`Col2im`], which
//! gathers every input pixel's taps
//! (no scattered adds, so the sum order is fixed and each pixel's value does not depend on
//! how the rows are split over threads).
//!
//! Other dtypes and devices fall back to candle's `conv2d` around two transposes.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::kernels::{self, f32_data};

/// A square `k×k` window with stride `stride` and `pad` zeros on every side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Window {
    /// Output side for an input side `n`; `None` where the window does not fit once.
    pub fn out(&self, n: usize) -> Option<usize> {
        let s = self.stride.max(1);
        (n + 2 * self.pad)
            .checked_sub(self.k)
            .map(|span| span / s + 1)
    }

    /// The input index of output `o`'s tap `t`, `None` in the padding.
    #[inline(always)]
    fn tap(&self, o: usize, t: usize, n: usize) -> Option<usize> {
        (o * self.stride + t)
            .checked_sub(self.pad)
            .filter(|&i| i < n)
    }

    /// The taps `lo..hi` of output `o` that fall inside a side of `n` (`lo ≥ hi` when none).
    #[inline(always)]
    fn inside(&self, o: usize, n: usize) -> (usize, usize) {
        let start = o * self.stride;
        let lo = self.pad.saturating_sub(start).min(self.k);
        let hi = (n + self.pad).saturating_sub(start).min(self.k);
        (lo, hi)
    }

    fn sizes(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        match (self.out(h), self.out(w)) {
            (Some(ho), Some(wo)) if self.k > 0 && self.stride > 0 => Ok((ho, wo)),
            _ => candle_core::bail!(
                "a {k}×{k} window of stride {s} with padding {p} does not fit a {h}×{w} map",
                k = self.k,
                s = self.stride,
                p = self.pad
            ),
        }
    }
}

/// `[n, h, w, c]` → `[n, ho, wo, k·k·c]`: each output pixel's window, taps in (row, column,
/// channel) order, zero in the padding.
#[derive(Debug, Clone, Copy)]
pub struct Im2col(pub Window);

impl CustomOp1 for Im2col {
    fn name(&self) -> &'static str {
        "nhwc-im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(storage, layout, self.name())?;
        let (n, h, w, c) = layout.shape().dims4()?;
        let win = self.0;
        let (ho, wo) = win.sizes(h, w)?;
        let k = win.k;
        let taps = k * k * c;
        // every element written once, the padding's zeros included: no memset of the whole
        // buffer first (nine times the input for a 3×3 window)
        let len = n * ho * wo * taps;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        if len > 0 {
            // one task per output row of one image
            out.spare_capacity_mut()
                .par_chunks_mut(wo * taps)
                .enumerate()
                .for_each(|(row, orow)| {
                    let (ni, oy) = (row / ho, row % ho);
                    for ky in 0..k {
                        let line = win
                            .tap(oy, ky, h)
                            .map(|iy| &x[(ni * h + iy) * w * c..][..w * c]);
                        for ox in 0..wo {
                            let dst = &mut orow[ox * taps + ky * k * c..][..k * c];
                            let Some(line) = line else {
                                dst.fill(MaybeUninit::new(0.0));
                                continue;
                            };
                            // the taps inside the map are consecutive pixels of one line: one
                            // copy for them, zeros for the padding on either side
                            let (lo, hi) = win.inside(ox, w);
                            dst[..lo * c].fill(MaybeUninit::new(0.0));
                            if lo < hi {
                                let ix = ox * win.stride + lo - win.pad;
                                write_copy(
                                    &mut dst[lo * c..hi * c],
                                    &line[ix * c..][..(hi - lo) * c],
                                );
                            }
                            dst[hi.max(lo) * c..].fill(MaybeUninit::new(0.0));
                        }
                    }
                });
            // SAFETY: the rows cover all `len` elements, and every (row, ky, ox, kx) tap of c
            // values was written above, with the input's values or with zeros
            unsafe { out.set_len(len) };
        }
        Ok((CpuStorage::F32(out), Shape::from((n, ho, wo, taps))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (_, h, w, _) = arg.dims4()?;
        let back = Col2im {
            window: self.0,
            h,
            w,
        };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&back)?))
    }
}

/// `dst` ← `src` (equal lengths), for the spare capacity of a vector being filled.
#[inline(always)]
fn write_copy(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    let n = dst.len().min(src.len());
    // SAFETY: both hold at least n values; a shared and a unique borrow do not overlap, and
    // `MaybeUninit<f32>` has f32's layout
    unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast::<f32>(), n) };
}

/// The adjoint of [`Im2col`]: `[n, ho, wo, k·k·c]` → `[n, h, w, c]`, each input pixel the sum of
/// the taps that copied it, gathered in (row, column) tap order.
#[derive(Debug, Clone, Copy)]
pub struct Col2im {
    pub window: Window,
    pub h: usize,
    pub w: usize,
}

impl CustomOp1 for Col2im {
    fn name(&self) -> &'static str {
        "nhwc-col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_data(storage, layout, self.name())?;
        let (n, ho, wo, taps) = layout.shape().dims4()?;
        let win = self.window;
        let (h, w, k, s, p) = (self.h, self.w, win.k, win.stride, win.pad);
        if win.sizes(h, w)? != (ho, wo) || taps % (k * k) != 0 {
            candle_core::bail!(
                "col2im: a [{n}, {ho}, {wo}, {taps}] gradient does not come from a {k}×{k} \
                 window over a {h}×{w} map"
            );
        }
        let c = taps / (k * k);
        // the outputs whose tap t reads input index i: o·s + t − p = i
        let source = |i: usize, t: usize, outs: usize| -> Option<usize> {
            let j = (i + p).checked_sub(t)?;
            (j % s == 0 && j / s < outs).then_some(j / s)
        };
        let mut dx = vec![0f32; n * h * w * c];
        if !dx.is_empty() {
            dx.par_chunks_mut(w * c)
                .enumerate()
                .for_each(|(row, drow)| {
                    let (ni, iy) = (row / h, row % h);
                    for ky in 0..k {
                        let Some(oy) = source(iy, ky, ho) else {
                            continue;
                        };
                        let grow = &g[(ni * ho + oy) * wo * taps..][..wo * taps];
                        for ix in 0..w {
                            let d = &mut drow[ix * c..(ix + 1) * c];
                            for kx in 0..k {
                                if let Some(ox) = source(ix, kx, wo) {
                                    let src = &grow[ox * taps + (ky * k + kx) * c..][..c];
                                    for (a, &b) in d.iter_mut().zip(src) {
                                        *a += b;
                                    }
                                }
                            }
                        }
                    }
                });
        }
        Ok((CpuStorage::F32(dx), Shape::from((n, h, w, c))))
    }
}

/// `[cout, cin, k, k]` → `[cout, k·k·cin]`: a convolution weight's rows in [`Im2col`]'s
/// (row, column, channel) tap order, in one pass per output channel. candle's `permute` then
/// `contiguous` walked a four-dimensional strided index per element for the same copy, at every
/// forward (about 6% of the depth encoder's samples); its backward is [`ChannelOrder`], which
/// gives the weight's gradient contiguous in the weight's own layout.
#[derive(Debug, Clone, Copy)]
pub struct TapOrder;

impl CustomOp1 for TapOrder {
    fn name(&self) -> &'static str {
        "conv-weight-tap-order"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let wt = f32_data(storage, layout, self.name())?;
        let (cout, cin, kh, kw) = layout.shape().dims4()?;
        let taps = kh * kw;
        let mut out = Vec::with_capacity(wt.len());
        // (a weight with no channel or no tap has no rows to reorder)
        for row in wt.chunks_exact((cin * taps).max(1)) {
            for t in 0..taps {
                out.extend((0..cin).map(|c| row[c * taps + t]));
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((cout, taps * cin))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (_, cin, kh, kw) = arg.dims4()?;
        let back = ChannelOrder { cin, kh, kw };
        kernels::to_side(arg, grad.contiguous()?.apply_op1_no_bwd(&back)?)
    }
}

/// The inverse of [`TapOrder`]: `[cout, kh·kw·cin]` → `[cout, cin, kh, kw]`.
#[derive(Debug, Clone, Copy)]
pub struct ChannelOrder {
    pub cin: usize,
    pub kh: usize,
    pub kw: usize,
}

impl CustomOp1 for ChannelOrder {
    fn name(&self) -> &'static str {
        "conv-weight-channel-order"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_data(storage, layout, self.name())?;
        let (cout, width) = layout.shape().dims2()?;
        let (cin, taps) = (self.cin, self.kh * self.kw);
        if width != cin * taps {
            candle_core::bail!(
                "{}: rows of {width} for a [{cout}, {cin}, {}, {}] weight",
                self.name(),
                self.kh,
                self.kw
            );
        }
        let mut out = Vec::with_capacity(g.len());
        for row in g.chunks_exact(width.max(1)) {
            for c in 0..cin {
                out.extend((0..taps).map(|t| row[t * cin + c]));
            }
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((cout, cin, self.kh, self.kw)),
        ))
    }
}

/// A convolution of NHWC `x` (`[n, h, w, cin]`) with a candle-layout `weight` (`[cout, cin, k,
/// k]`) and optional `bias` (`[cout]`), `pad` zeros on every side: `[n, ho, wo, cout]`, with
/// gradients for all three. im2col + one linear map on the CPU for `f32`; candle's `conv2d`
/// elsewhere.
pub fn conv2d_nhwc(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    conv(x, weight, bias, stride, pad, false)
}

/// [`conv2d_nhwc`] followed by a ReLU, on the CPU in the product's own pass
/// ([`kernels::linear_relu`](super::kernels::linear_relu)).
pub fn conv2d_nhwc_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    conv(x, weight, bias, stride, pad, true)
}

fn conv(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
    relu: bool,
) -> Result<Tensor> {
    let (n, h, w, c) = x.dims4()?;
    let (cout, cin, kh, kw) = weight.dims4()?;
    if cin != c || kh != kw {
        candle_core::bail!(
            "conv2d_nhwc: a {:?} weight over a map of {c} channels (square kernels only)",
            weight.dims()
        );
    }
    let win = Window { k: kh, stride, pad };
    let (ho, wo) = win.sizes(h, w)?;
    let fast = x.dtype() == DType::F32 && matches!(x.device(), Device::Cpu);
    if fast {
        let cols = if kh == 1 && stride == 1 && pad == 0 {
            x.contiguous()?
        } else {
            x.contiguous()?.apply_op1(Im2col(win))?
        };
        let rows = cols.reshape((n * ho * wo, cin * kh * kw))?;
        // the weight's rows in the columns' (row, column, channel) tap order
        let wmat = weight.contiguous()?.apply_op1(TapOrder)?;
        let y = match (bias, relu) {
            (Some(b), true) => kernels::linear_relu(&rows, &wmat, b)?,
            (b, false) => kernels::linear(&rows, &wmat, b)?,
            (None, true) => kernels::linear(&rows, &wmat, None)?.relu()?,
        };
        return y.reshape((n, ho, wo, cout));
    }
    let y = x
        .permute((0, 3, 1, 2))?
        .contiguous()?
        .conv2d(weight, pad, stride, 1, 1)?
        .permute((0, 2, 3, 1))?;
    let y = match bias {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    if relu {
        y.relu()
    } else {
        Ok(y)
    }
}

#[cfg(test)]
mod tests {
    use super::super::kernels::{assert_finite_differences, max_abs_diff};
    use super::*;
    use candle_core::Var;

    /// The reference: candle's NCHW `conv2d` around two transposes.
    fn reference(x: &Tensor, w: &Tensor, b: &Tensor, stride: usize, pad: usize) -> Tensor {
        x.permute((0, 3, 1, 2))
            .unwrap()
            .contiguous()
            .unwrap()
            .conv2d(w, pad, stride, 1, 1)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap()
            .broadcast_add(b)
            .unwrap()
    }

    /// The depth encoder's shapes and the odd edges: 3×3 of stride 1 and 2 with padding 1, the
    /// 1×1 stride-2 shortcut, odd sides, a 2×2 window without padding.
    const CASES: [(usize, usize, usize, usize, usize, usize, usize); 6] = [
        // (h, w, cin, cout, k, stride, pad)
        (16, 16, 16, 32, 3, 2, 1),
        (8, 8, 32, 32, 3, 1, 1),
        (9, 7, 4, 6, 3, 2, 1),
        (9, 7, 4, 6, 1, 2, 0),
        (5, 6, 3, 5, 2, 1, 0),
        (3, 3, 2, 3, 1, 1, 0),
    ];

    #[test]
    fn equals_candles_convolution_forward_and_backward() {
        let dev = Device::Cpu;
        for ((h, w, cin, cout, k, s, p), relu) in CASES
            .into_iter()
            .flat_map(|case| [(case, false), (case, true)])
        {
            let x =
                Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, h, w, cin), &dev).unwrap()).unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 0.3, (cout, cin, k, k), &dev).unwrap())
                .unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 0.1, cout, &dev).unwrap()).unwrap();
            let (ours, theirs) = if relu {
                (
                    conv2d_nhwc_relu(&x, &wt, Some(&b), s, p).unwrap(),
                    reference(&x, &wt, &b, s, p).relu().unwrap(),
                )
            } else {
                (
                    conv2d_nhwc(&x, &wt, Some(&b), s, p).unwrap(),
                    reference(&x, &wt, &b, s, p),
                )
            };
            let case = format!("{h}×{w}×{cin} → {cout}, k {k} s {s} p {p}, relu {relu}");
            assert_eq!(ours.dims(), theirs.dims(), "{case}");
            // candle's NCHW product sums the taps in another order
            let scale = max_abs_diff(&theirs, &theirs.zeros_like().unwrap());
            let diff = max_abs_diff(&ours, &theirs);
            assert!(
                diff < 1e-6 * (1.0 + scale),
                "{case}: {diff} at scale {scale}"
            );
            // a loss that weighs every output differently, so each gradient is checked whole
            let mix = Tensor::randn(0f32, 1.0, ours.dims(), &dev).unwrap();
            let go = (&ours * &mix)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gt = (&theirs * &mix)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, v) in [("input", &x), ("weight", &wt), ("bias", &b)] {
                let (a, r) = (go.get(v).unwrap(), gt.get(v).unwrap());
                assert!(max_abs_diff(a, r) < 1e-4, "{case}: the {name}'s gradient");
            }
        }
    }

    #[test]
    fn the_input_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let (h, w, c) = (5, 4, 2);
        let x0: Vec<f32> = (0..h * w * c)
            .map(|i| ((i * 7 % 11) as f32 - 5.0) / 5.0)
            .collect();
        let wt = Tensor::randn(0f32, 0.5, (3, c, 3, 3), &dev).unwrap();
        let mix = Tensor::randn(0f32, 1.0, (1, 3, 2, 3), &dev).unwrap();
        let loss = |v: &[f32]| -> f32 {
            let x = Tensor::from_slice(v, (1, h, w, c), &dev).unwrap();
            let y = conv2d_nhwc(&x, &wt, None, 2, 1).unwrap();
            (y.sqr().unwrap() * &mix)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let x = Var::from_slice(&x0, (1, h, w, c), &dev).unwrap();
        let y = conv2d_nhwc(&x, &wt, None, 2, 1).unwrap();
        let grads = (y.sqr().unwrap() * &mix)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g = grads
            .get(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_finite_differences(&x0, 1e-2, 2e-3, loss, &g);
    }

    #[test]
    fn a_window_that_does_not_fit_is_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 2, 2, 3), DType::F32, &dev).unwrap();
        let wt = Tensor::zeros((4, 3, 3, 3), DType::F32, &dev).unwrap();
        let err = conv2d_nhwc(&x, &wt, None, 1, 0).unwrap_err().to_string();
        assert!(err.contains("does not fit a 2×2 map"), "{err}");
        let wrong = Tensor::zeros((4, 5, 3, 3), DType::F32, &dev).unwrap();
        assert!(conv2d_nhwc(&x, &wrong, None, 1, 1).is_err());
        assert!(Window {
            k: 3,
            stride: 0,
            pad: 1
        }
        .sizes(4, 4)
        .is_err());
    }

    #[test]
    fn the_tap_order_is_candles_permute_and_its_inverse_gives_the_weight_back() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (5, 3, 3, 2), &dev).unwrap();
        let ours = w.apply_op1(TapOrder).unwrap();
        let theirs = w
            .permute((0, 2, 3, 1))
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((5, 18))
            .unwrap();
        assert_eq!(ours.dims(), &[5, 18]);
        assert_eq!(max_abs_diff(&ours, &theirs), 0.0);
        let back = ChannelOrder {
            cin: 3,
            kh: 3,
            kw: 2,
        };
        let again = ours.apply_op1_no_bwd(&back).unwrap();
        assert_eq!(again.dims(), w.dims());
        assert_eq!(max_abs_diff(&again, &w), 0.0);
        let err = Tensor::zeros((5, 17), DType::F32, &dev)
            .unwrap()
            .apply_op1_no_bwd(&back)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("rows of 17 for a [5, 3, 3, 2] weight"),
            "{err}"
        );
        // an empty weight is an empty matrix, not a panic
        let empty = Tensor::zeros((4, 0, 3, 3), DType::F32, &dev).unwrap();
        assert_eq!(empty.apply_op1(TapOrder).unwrap().dims(), &[4, 0]);
    }

    #[test]
    fn a_strided_input_is_made_contiguous_first() {
        let dev = Device::Cpu;
        let nchw = Tensor::randn(0f32, 1.0, (2, 4, 6, 5), &dev).unwrap();
        let x = nchw.permute((0, 2, 3, 1)).unwrap();
        assert!(!x.is_contiguous());
        let wt = Tensor::randn(0f32, 0.3, (3, 4, 3, 3), &dev).unwrap();
        let b = Tensor::zeros(3, DType::F32, &dev).unwrap();
        let ours = conv2d_nhwc(&x, &wt, Some(&b), 1, 1).unwrap();
        assert!(max_abs_diff(&ours, &reference(&x, &wt, &b, 1, 1)) < 1e-5);
    }
}
