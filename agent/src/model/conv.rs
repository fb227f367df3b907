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
//! Where the CPU has AVX2 and FMA and the output channels come in sixteens, the forward is
//! instead [`direct`]'s convolution straight from the zero-padded input ([`DirectConv`]), with
//! no unfolded copy; its backward is the same im2col products as above.
//!
//! Other dtypes and devices fall back to candle's `conv2d` around two transposes.

mod direct;

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Device, Layout, Result, Shape, Tensor};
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

/// A convolution of NHWC `x` with a candle-layout weight `[cout, cin, k, k]` and a bias, and
/// with `relu` its ReLU, as one pass of [`direct`]'s tiles over the zero-padded input (the
/// unfolded matrix is not made). Its backward unfolds the input then ([`Im2col`]) and gives the
/// same products and gathers as the im2col form's backward.
#[derive(Debug, Clone, Copy)]
struct DirectConv {
    window: Window,
    relu: bool,
}

impl DirectConv {
    /// `x` (`[n, h, w, c]`) with `pad` zeros on every side, cut to the rows and columns the
    /// windows reach: `(padded, hp, wp)`. The input itself where there is no padding.
    fn padded<'a>(
        &self,
        x: &'a [f32],
        (n, h, w, c): (usize, usize, usize, usize),
        (ho, wo): (usize, usize),
    ) -> (std::borrow::Cow<'a, [f32]>, usize, usize) {
        let Window { k, stride, pad } = self.window;
        if pad == 0 {
            return (std::borrow::Cow::Borrowed(x), h, w);
        }
        let (hp, wp) = ((ho - 1) * stride + k, (wo - 1) * stride + k);
        let mut xp = vec![0f32; n * hp * wp * c];
        let cols = w.min(wp.saturating_sub(pad));
        if !xp.is_empty() && cols > 0 {
            xp.par_chunks_mut(hp * wp * c)
                .enumerate()
                .for_each(|(img, dst)| {
                    for iy in 0..h.min(hp.saturating_sub(pad)) {
                        let from = &x[(img * h + iy) * w * c..][..cols * c];
                        dst[((iy + pad) * wp + pad) * c..][..cols * c].copy_from_slice(from);
                    }
                });
        }
        (std::borrow::Cow::Owned(xp), hp, wp)
    }
}

impl CustomOp3 for DirectConv {
    fn name(&self) -> &'static str {
        if self.relu {
            "nhwc-direct-conv-relu"
        } else {
            "nhwc-direct-conv"
        }
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(sx, lx, self.name())?;
        let wt = f32_data(sw, lw, self.name())?;
        let b = f32_data(sb, lb, self.name())?;
        let (n, h, w, c) = lx.shape().dims4()?;
        let (cout, cin, kh, kw) = lw.shape().dims4()?;
        let win = self.window;
        let (ho, wo) = win.sizes(h, w)?;
        if cin != c || kh != win.k || kw != win.k || b.len() != cout {
            candle_core::bail!(
                "{}: a {:?} weight and a {:?} bias over a map of {c} channels",
                self.name(),
                lw.dims(),
                lb.dims()
            );
        }
        let (xp, hp, wp) = self.padded(x, (n, h, w, c), (ho, wo));
        let geometry = direct::Geometry {
            n,
            hp,
            wp,
            cin,
            k: win.k,
            s: win.stride,
            ho,
            wo,
            cout,
        };
        let packed = direct::pack_weight(wt, cout, cin, win.k);
        let Some(y) = direct::forward(&xp, geometry, &packed, b, self.relu) else {
            candle_core::bail!(
                "{}: no direct kernel for {geometry:?} on this CPU",
                self.name()
            );
        };
        Ok((CpuStorage::F32(y), Shape::from((n, ho, wo, cout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = if self.relu {
            kernels::relu_backward(res, grad)?
        } else {
            grad.contiguous()?
        };
        let (n, h, w, _) = x.dims4()?;
        let (cout, cin, k, _) = weight.dims4()?;
        let (ho, wo) = self.window.sizes(h, w)?;
        let rows = g.reshape((n * ho * wo, cout))?;
        let taps = k * k * cin;
        let one_by_one = k == 1 && self.window.stride == 1 && self.window.pad == 0;
        let dx = if x.track_op() {
            let wmat = weight.detach().contiguous()?.apply_op1_no_bwd(&TapOrder)?;
            let cols = rows.matmul(&wmat)?;
            Some(if one_by_one {
                cols.reshape(x.shape())?
            } else {
                let back = Col2im {
                    window: self.window,
                    h,
                    w,
                };
                cols.reshape((n, ho, wo, taps))?.apply_op1_no_bwd(&back)?
            })
        } else {
            None
        };
        let dw = if weight.track_op() {
            let x = x.detach().contiguous()?;
            let cols = if one_by_one {
                x
            } else {
                x.apply_op1_no_bwd(&Im2col(self.window))?
            };
            let gw = rows.t()?.matmul(&cols.reshape((n * ho * wo, taps))?)?;
            let back = ChannelOrder { cin, kh: k, kw: k };
            kernels::to_side(weight, gw.apply_op1_no_bwd(&back)?)?
        } else {
            None
        };
        let db = if bias.track_op() {
            kernels::to_side(bias, kernels::column_sums(&rows)?)?
        } else {
            None
        };
        Ok((dx, dw, db))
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
    let (_, h, w, c) = x.dims4()?;
    let (_, cin, kh, kw) = weight.dims4()?;
    if cin != c || kh != kw {
        candle_core::bail!(
            "conv2d_nhwc: a {:?} weight over a map of {c} channels (square kernels only)",
            weight.dims()
        );
    }
    let win = Window { k: kh, stride, pad };
    // the sizes are checked here, before any path
    win.sizes(h, w)?;
    let fast = x.dtype() == DType::F32 && matches!(x.device(), Device::Cpu);
    match bias {
        Some(b) if fast && direct_fits(weight, b) => x.contiguous()?.apply_op3(
            &weight.contiguous()?,
            &b.contiguous()?,
            DirectConv { window: win, relu },
        ),
        _ if fast => unfolded(x, weight, bias, win, relu),
        _ => candles(x, weight, bias, stride, pad, relu),
    }
}

/// Whether [`DirectConv`] takes a weight and bias: `f32` on the CPU, output channels in
/// sixteens, a CPU with the kernel.
fn direct_fits(weight: &Tensor, bias: &Tensor) -> bool {
    let cout = weight.dim(0).unwrap_or(0);
    weight.dtype() == DType::F32
        && bias.dtype() == DType::F32
        && matches!(bias.device(), Device::Cpu)
        && bias.dims() == [cout]
        && cout > 0
        && cout.is_multiple_of(direct::LANES)
        && direct::available()
}

/// The im2col form: the unfolded windows, then one linear map (with the bias and the ReLU in
/// its pass).
fn unfolded(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    win: Window,
    relu: bool,
) -> Result<Tensor> {
    let (n, h, w, _) = x.dims4()?;
    let (cout, cin, kh, kw) = weight.dims4()?;
    let (ho, wo) = win.sizes(h, w)?;
    let cols = if kh == 1 && win.stride == 1 && win.pad == 0 {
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
    y.reshape((n, ho, wo, cout))
}

/// candle's NCHW `conv2d` around two transposes (other dtypes and devices).
fn candles(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
    relu: bool,
) -> Result<Tensor> {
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

    /// Cases [`DirectConv`] takes (output channels in sixteens), with pixel counts that leave a
    /// short last tile, each window size and stride, and a padding of 2.
    const DIRECT: [(usize, usize, usize, usize, usize, usize, usize); 5] = [
        // (h, w, cin, cout, k, stride, pad)
        (9, 7, 5, 16, 3, 2, 1),
        (7, 5, 3, 16, 2, 1, 0),
        (7, 5, 8, 16, 1, 2, 0),
        (5, 7, 3, 48, 3, 1, 2),
        (4, 4, 16, 32, 1, 1, 0),
    ];

    fn direct_inputs((h, w, cin, cout, k): (usize, usize, usize, usize, usize)) -> (Var, Var, Var) {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, h, w, cin), &dev).unwrap()).unwrap();
        let wt =
            Var::from_tensor(&Tensor::randn(0f32, 0.3, (cout, cin, k, k), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.1, cout, &dev).unwrap()).unwrap();
        (x, wt, b)
    }

    #[test]
    fn the_direct_kernel_equals_the_unfolded_form_and_candles() {
        if !direct::available() {
            eprintln!("no AVX2 + FMA on this CPU: the direct kernel is not used");
            return;
        }
        let dev = Device::Cpu;
        for ((h, w, cin, cout, k, s, p), relu) in DIRECT
            .into_iter()
            .flat_map(|case| [(case, false), (case, true)])
        {
            let case = format!("{h}×{w}×{cin} → {cout}, k {k} s {s} p {p}, relu {relu}");
            let (x, wt, b) = direct_inputs((h, w, cin, cout, k));
            assert!(direct_fits(&wt, &b), "{case}");
            let win = Window {
                k,
                stride: s,
                pad: p,
            };
            let ours = conv(&x, &wt, Some(&b), s, p, relu).unwrap();
            let unfolded = unfolded(&x, &wt, Some(&b), win, relu).unwrap();
            let mut theirs = reference(&x, &wt, &b, s, p);
            if relu {
                theirs = theirs.relu().unwrap();
            }
            assert_eq!(ours.dims(), unfolded.dims(), "{case}");
            let scale = max_abs_diff(&theirs, &theirs.zeros_like().unwrap());
            for (name, other) in [("unfolded", &unfolded), ("candle", &theirs)] {
                let diff = max_abs_diff(&ours, other);
                assert!(
                    diff < 1e-6 * (1.0 + scale),
                    "{case}: {name} {diff} at {scale}"
                );
            }
            let mix = Tensor::randn(0f32, 1.0, ours.dims(), &dev).unwrap();
            let loss = |y: &Tensor| (y * &mix).unwrap().sum_all().unwrap().backward().unwrap();
            let (go, gu, gt) = (loss(&ours), loss(&unfolded), loss(&theirs));
            for (name, v) in [("input", &x), ("weight", &wt), ("bias", &b)] {
                let a = go.get(v).unwrap();
                for (which, r) in [("unfolded", &gu), ("candle", &gt)] {
                    let d = max_abs_diff(a, r.get(v).unwrap());
                    assert!(
                        d < 1e-4,
                        "{case}: the {name}'s gradient against {which}: {d}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_direct_kernel_does_not_depend_on_the_thread_count() {
        if !direct::available() {
            return;
        }
        let (x, wt, b) = direct_inputs((13, 11, 6, 32, 3));
        let at = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                conv(&x, &wt, Some(&b), 2, 1, true)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
        };
        let one = at(1);
        assert_eq!(one, at(3));
        assert_eq!(one, at(2));
    }

    #[test]
    fn the_direct_kernel_refuses_sizes_that_do_not_fit() {
        let g = direct::Geometry {
            n: 1,
            hp: 4,
            wp: 4,
            cin: 2,
            k: 3,
            s: 1,
            ho: 2,
            wo: 2,
            cout: 16,
        };
        let x = vec![0f32; 32];
        let w = direct::pack_weight(&vec![0f32; 16 * 2 * 9], 16, 2, 3);
        assert_eq!(w.len(), 2 * 9);
        let b = vec![0f32; 16];
        if direct::available() {
            assert_eq!(direct::forward(&x, g, &w, &b, false), Some(vec![0f32; 64]));
        }
        // a window past the input, a short input, channels not in sixteens, a short bias
        let wide = direct::Geometry { wo: 3, ..g };
        assert!(direct::forward(&x, wide, &w, &b, false).is_none());
        assert!(direct::forward(&x[1..], g, &w, &b, false).is_none());
        assert!(direct::pack_weight(&vec![0f32; 15 * 18], 15, 2, 3).is_empty());
        assert!(direct::forward(&x, g, &w, &b[1..], false).is_none());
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
