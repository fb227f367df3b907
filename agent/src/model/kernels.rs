//! Fused CPU kernels for the transformer layers' elementwise work (issue 17): GELU in its erf
//! form, the softmax over the last dimension and LayerNorm, each forward and backward as one
//! pass over contiguous `f32` memory; and a linear map's product with a backward that keeps
//! the weight's gradient in the weight's layout.
//!
//! candle computes `gelu_erf` one element at a time through a scalar `erf`, and its backward
//! from eight tensor ops; the softmax the model needs gradients through was built from five ops
//! (candle's fused `softmax_last_dim` has no backward). Here each is a [`CustomOp1`] whose loops
//! have no call per element (`exp` and `erf` are polynomials written with adds, multiplies,
//! divides and bit operations), so the compiler vectorises them; an AVX2 copy of each loop is
//! chosen at run time where the CPU has it, and both copies use the same operations in the same
//! order (no FMA contraction), so they give the same bits. Large tensors are split over rayon's
//! threads by whole rows or fixed chunks: every element's value is independent of the split.
//!
//! Other dtypes and devices fall back to candle's own ops.

use candle_core::backend::BackendStorage;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

mod attention;
mod embedding;
mod param_grads;
pub use attention::attention;
pub use embedding::embedding;
pub use param_grads::{backward, set_spare_products};
pub(crate) use param_grads::{product_to_side, to_side};

/// Elements per rayon task for the elementwise kernels (below two of these: one thread).
const CHUNK: usize = 16 * 1024;

/// `e^x` for `f32`, within 2 ulp of the exact value (Cephes' `expf`): `x = n·ln 2 + r` with
/// `n` rounded to nearest, a degree-6 polynomial in `r`, and `2^n` built in the exponent bits.
/// Below −87.3 (where `e^x` leaves the normal range) it is 0, above 88.3 it saturates at
/// `e^88.3`; NaN stays NaN.
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    // adding 1.5·2^23 rounds to the nearest integer in f32 arithmetic (no `floor` call)
    const ROUND: f32 = 12_582_912.0;
    let under = x < -87.3;
    let xc = x.clamp(-87.3, 88.3);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = (xc - n * C1) - n * C2;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_2e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = (p * r * r + r) + 1.0;
    // wrapping: no overflow check in the loop (n + 127 lies in 1..=254 after the clamp)
    let scale = f32::from_bits(((n as i32).wrapping_add(127) as u32).wrapping_shl(23));
    let v = y * scale;
    if under {
        0.0
    } else if x.is_nan() {
        x
    } else {
        v
    }
}

/// `(erf(x), e^(−x²))` for `f32`, the first within 2·10⁻⁷ (Abramowitz & Stegun 7.1.26 with the
/// polynomial `exp` above); the second is what GELU's gradient needs as well.
#[inline(always)]
fn erf_f32(x: f32) -> (f32, f32) {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let p = 1.061_405_4;
    let p = p * t - 1.453_152;
    let p = p * t + 1.421_413_8;
    let p = p * t - 0.284_496_74;
    let p = p * t + 0.254_829_6;
    let e = exp_f32(-(a * a));
    let y = 1.0 - p * t * e;
    (y.copysign(x), e)
}

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1/√(2π)
const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32(x * FRAC_1_SQRT_2).0)
}

/// d GELU / dx = Φ(x) + x·φ(x), with φ(x) = e^(−x²/2)/√(2π) from the erf's own exponential.
#[inline(always)]
fn gelu_grad_one(x: f32) -> f32 {
    let (erf, e) = erf_f32(x * FRAC_1_SQRT_2);
    0.5 * (1.0 + erf) + x * FRAC_1_SQRT_2PI * e
}

/// Defines a slice kernel with an AVX2 copy chosen at run time and a portable one.
macro_rules! dispatched {
    ($(#[$m:meta])* fn $name:ident($($arg:ident: $ty:ty),*) $body:block) => {
        $(#[$m])*
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) {
                    body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2 (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use dispatched;

/// A reduction over eight interleaved lanes (element `i` into lane `i mod 8`, then the lanes
/// in order): a fixed order the compiler can keep in one vector register, unlike a serial fold.
#[inline(always)]
fn lanes(xs: &[f32], init: f32, f: impl Fn(f32, f32) -> f32 + Copy) -> f32 {
    let mut acc = [init; 8];
    let mut chunks = xs.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            acc[k] = f(acc[k], c[k]);
        }
    }
    for (k, &x) in chunks.remainder().iter().enumerate() {
        acc[k] = f(acc[k], x);
    }
    acc.iter().fold(init, |a, &x| f(a, x))
}

/// `Σ xᵢ²` over eight interleaved lanes, in the fixed order of [`lanes`].
#[inline(always)]
fn lanes_sum_sq(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let mut chunks = xs.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            acc[k] += c[k] * c[k];
        }
    }
    for (k, &x) in chunks.remainder().iter().enumerate() {
        acc[k] += x * x;
    }
    acc.iter().fold(0.0, |a, &x| a + x)
}

dispatched! {
    /// `dst[i] = gelu(src[i])`.
    fn gelu_slice(src: &[f32], dst: &mut [f32]) {
        for (d, &x) in dst.iter_mut().zip(src) {
            *d = gelu_one(x);
        }
    }
}

dispatched! {
    /// `dst[i] = g[i] · gelu'(x[i])`.
    fn gelu_bwd_slice(x: &[f32], g: &[f32], dst: &mut [f32]) {
        for ((d, &x), &g) in dst.iter_mut().zip(x).zip(g) {
            *d = g * gelu_grad_one(x);
        }
    }
}

dispatched! {
    /// The softmax of one row: `dst = e^(src − max) / Σ e^(src − max)`.
    fn softmax_row(src: &[f32], dst: &mut [f32]) {
        let max = lanes(src, f32::NEG_INFINITY, |m, x| m.max(x));
        // a row of −∞ only (every entry masked): e^(−∞ − −∞) is NaN, as in the op-built softmax
        for (d, &x) in dst.iter_mut().zip(src) {
            *d = exp_f32(x - max);
        }
        let sum = lanes(dst, 0.0, |s, x| s + x);
        for d in dst.iter_mut() {
            *d /= sum;
        }
    }
}

dispatched! {
    /// The softmax's backward for one row: `dst = y ⊙ (g − Σ g ⊙ y)`.
    fn softmax_bwd_row(y: &[f32], g: &[f32], dst: &mut [f32]) {
        for ((d, &y), &g) in dst.iter_mut().zip(y).zip(g) {
            *d = y * g;
        }
        let dot = lanes(dst, 0.0, |s, x| s + x);
        for ((d, &y), &g) in dst.iter_mut().zip(y).zip(g) {
            *d = y * (g - dot);
        }
    }
}

dispatched! {
    /// LayerNorm of one row: `dst = (x − μ) / √(σ² + eps) · w + b`, with the row's mean `μ`
    /// and (biased) variance `σ²`.
    fn layer_norm_row(x: &[f32], w: &[f32], b: &[f32], eps: f32, dst: &mut [f32]) {
        let n = x.len() as f32;
        let mean = lanes(x, 0.0, |s, v| s + v) / n;
        for (d, &v) in dst.iter_mut().zip(x) {
            *d = v - mean;
        }
        let var = lanes_sum_sq(dst) / n;
        let sd = (var + eps).sqrt();
        for ((d, &w), &b) in dst.iter_mut().zip(w).zip(b) {
            *d = *d / sd * w + b;
        }
    }
}

dispatched! {
    /// LayerNorm's backward for one row: `dx = (g − mean(g) − x̂ · mean(g ⊙ x̂)) / √(σ² + eps)`
    /// with `g = dy ⊙ w` and `x̂` the normalised row, into `dx`; the row's shares of the
    /// gain's and the bias's gradients (`dy ⊙ x̂`, `dy`) are added to `dw` and `db`.
    fn layer_norm_bwd_row(
        x: &[f32],
        w: &[f32],
        dy: &[f32],
        eps: f32,
        dx: &mut [f32],
        dw: &mut [f32],
        db: &mut [f32]
    ) {
        let n = x.len() as f32;
        let mean = lanes(x, 0.0, |s, v| s + v) / n;
        // x̂ into dx first
        for (d, &v) in dx.iter_mut().zip(x) {
            *d = v - mean;
        }
        let var = lanes_sum_sq(dx) / n;
        let sd = (var + eps).sqrt();
        for d in dx.iter_mut() {
            *d /= sd;
        }
        let mut sg = [0f32; 8];
        let mut sgx = [0f32; 8];
        for (i, (((&xh, &w), &g), (dw, db))) in dx
            .iter()
            .zip(w)
            .zip(dy)
            .zip(dw.iter_mut().zip(db.iter_mut()))
            .enumerate()
        {
            *dw += g * xh;
            *db += g;
            let gw = g * w;
            sg[i % 8] += gw;
            sgx[i % 8] += gw * xh;
        }
        let mg = sg.iter().fold(0.0, |a, &v| a + v) / n;
        let mgx = sgx.iter().fold(0.0, |a, &v| a + v) / n;
        for ((d, &w), &g) in dx.iter_mut().zip(w).zip(dy) {
            *d = (g * w - mg - *d * mgx) / sd;
        }
    }
}

/// The contiguous `f32` data of a CPU storage under `layout`.
pub(crate) fn f32_data<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only, got {:?}", storage.dtype())
    };
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: the input must be contiguous"),
    }
}

/// Runs `f` over aligned pieces of one or more inputs and an output of `n` elements, in
/// parallel pieces of `piece` elements when there are at least two.
fn map_pieces<F>(inputs: &[&[f32]], n: usize, piece: usize, f: F) -> Vec<f32>
where
    F: Fn(&[&[f32]], &mut [f32]) + Sync,
{
    let mut dst = vec![0f32; n];
    let piece = piece.max(1);
    if n < 2 * piece {
        f(inputs, &mut dst);
    } else {
        dst.par_chunks_mut(piece).enumerate().for_each(|(k, d)| {
            let lo = k * piece;
            let parts: Vec<&[f32]> = inputs.iter().map(|x| &x[lo..lo + d.len()]).collect();
            f(&parts, d);
        });
    }
    dst
}

/// Rows per rayon task so that a task holds about [`CHUNK`] elements.
fn row_piece(row: usize) -> usize {
    (CHUNK / row.max(1)).max(1) * row.max(1)
}

/// Runs `f` row by row (rows of `row` elements), in parallel groups of whole rows.
fn map_rows<F>(inputs: &[&[f32]], n: usize, row: usize, f: F) -> Vec<f32>
where
    F: Fn(&[&[f32]], &mut [f32]) + Sync,
{
    let row = row.max(1);
    map_pieces(inputs, n, row_piece(row), |parts, d| {
        for (k, dr) in d.chunks_mut(row).enumerate() {
            let lo = k * row;
            let rows: Vec<&[f32]> = parts.iter().map(|x| &x[lo..lo + row]).collect();
            f(&rows, dr);
        }
    })
}

/// The largest absolute difference between two tensors of one shape (the tests' comparisons of
/// a kernel against the ops it replaces).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Asserts that `grad` is `loss`'s gradient at `x0` by central differences of step `eps`,
/// element by element, within `tol · (1 + |difference|)`.
#[cfg(test)]
pub(crate) fn assert_finite_differences(
    x0: &[f32],
    eps: f32,
    tol: f32,
    loss: impl Fn(&[f32]) -> f32,
    grad: &[f32],
) {
    for i in 0..x0.len() {
        let (mut up, mut down) = (x0.to_vec(), x0.to_vec());
        up[i] += eps;
        down[i] -= eps;
        let fd = (loss(&up) - loss(&down)) / (2.0 * eps);
        assert!(
            (fd - grad[i]).abs() < tol * (1.0 + fd.abs()),
            "element {i}: finite difference {fd}, gradient {}",
            grad[i]
        );
    }
}

fn fused(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && matches!(t.device(), Device::Cpu)
}

/// How a kernel walks its tensors: in fixed chunks of elements, or by rows of the last
/// dimension.
#[derive(Clone, Copy)]
enum Walk {
    Elements,
    Rows,
}

/// Runs `f` over `inputs` (equal lengths) the way `walk` says, into a new buffer.
fn walk(walk: Walk, inputs: &[&[f32]], layout: &Layout, f: fn(&[&[f32]], &mut [f32])) -> Vec<f32> {
    let n = inputs[0].len();
    match walk {
        Walk::Elements => map_pieces(inputs, n, CHUNK, f),
        Walk::Rows => {
            let row = layout.shape().dims().last().copied().unwrap_or(1);
            map_rows(inputs, n, row, f)
        }
    }
}

/// A fused op's backward, `dx = f(saved, dy)`, where `saved` is the forward's input or output.
struct Backward {
    name: &'static str,
    walk: Walk,
    f: fn(&[&[f32]], &mut [f32]),
}

impl CustomOp2 for Backward {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let a = f32_data(s1, l1, self.name)?;
        let g = f32_data(s2, l2, self.name)?;
        if a.len() != g.len() {
            candle_core::bail!("{}: {} values, {} gradients", self.name, a.len(), g.len());
        }
        let d = walk(self.walk, &[a, g], l1, self.f);
        Ok((CpuStorage::F32(d), l1.shape().clone()))
    }
}

/// A fused op: `y = f(x)`, its backward from `x` (`from_input`) or from `y`.
struct Fused {
    name: &'static str,
    walk: Walk,
    f: fn(&[&[f32]], &mut [f32]),
    backward: Backward,
    from_input: bool,
}

impl CustomOp1 for Fused {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(s, l, self.name)?;
        let y = walk(self.walk, &[x], l, self.f);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let saved = if self.from_input { arg } else { res };
        Ok(Some(
            saved
                .contiguous()?
                .apply_op2_no_bwd(&grad.contiguous()?, &self.backward)?,
        ))
    }
}

const GELU: Fused = Fused {
    name: "fused-gelu-erf",
    walk: Walk::Elements,
    f: |x, d| gelu_slice(x[0], d),
    backward: Backward {
        name: "fused-gelu-erf-bwd",
        walk: Walk::Elements,
        f: |xg, d| gelu_bwd_slice(xg[0], xg[1], d),
    },
    from_input: true,
};

const SOFTMAX: Fused = Fused {
    name: "fused-softmax-last-dim",
    walk: Walk::Rows,
    f: |x, d| softmax_row(x[0], d),
    backward: Backward {
        name: "fused-softmax-last-dim-bwd",
        walk: Walk::Rows,
        f: |yg, d| softmax_bwd_row(yg[0], yg[1], d),
    },
    from_input: false,
};

/// LayerNorm over the last dimension, `(x − μ) / √(σ² + eps) · w + b`, with the gradients of
/// `x`, the gain `w` and the bias `b` (each `[h]`, `h` the last dimension).
struct LayerNormOp {
    eps: f32,
}

/// The rows of `x` and their length, after checking that `w` (and `b`) hold one value per column.
fn ln_rows(x: &[f32], lx: &Layout, others: &[&[f32]], op: &str) -> Result<(usize, usize)> {
    let h = lx.shape().dims().last().copied().unwrap_or(1);
    if h == 0 || !x.len().is_multiple_of(h) {
        candle_core::bail!("{op}: {} values do not make rows of {h}", x.len());
    }
    for o in others {
        if o.len() != h {
            candle_core::bail!("{op}: {} parameters for rows of {h}", o.len());
        }
    }
    Ok((x.len() / h, h))
}

/// The contiguous `f32` data of a LayerNorm kernel's three inputs.
fn ln_inputs<'a>(inputs: [(&'a CpuStorage, &Layout); 3], op: &str) -> Result<[&'a [f32]; 3]> {
    let [a, b, c] = inputs;
    Ok([
        f32_data(a.0, a.1, op)?,
        f32_data(b.0, b.1, op)?,
        f32_data(c.0, c.1, op)?,
    ])
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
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
        let [x, w, b] = ln_inputs([(sx, lx), (sw, lw), (sb, lb)], self.name())?;
        let (_, h) = ln_rows(x, lx, &[w, b], self.name())?;
        let eps = self.eps;
        let y = map_rows(&[x], x.len(), h, |r, d| layer_norm_row(r[0], w, b, eps, d));
        Ok((CpuStorage::F32(y), lx.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let h = w.elem_count();
        let rows = x.elem_count() / h.max(1);
        // one buffer: the rows of dx, then dw, then db
        let packed = x.contiguous()?.apply_op3_no_bwd(
            &w.contiguous()?,
            &grad.contiguous()?,
            &LayerNormBwd { eps: self.eps },
        )?;
        let dx = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let dw = packed.narrow(0, rows, 1)?.reshape(w.shape())?;
        let db = packed.narrow(0, rows + 1, 1)?.reshape(b.shape())?;
        Ok((Some(dx), to_side(w, dw)?, to_side(b, db)?))
    }
}

/// [`LayerNormOp`]'s backward: `(x, w, dy)` → `[rows + 2, h]` holding `dx`, `dw`, `db`. The
/// gain's and bias's gradients are summed over fixed blocks of rows, then the blocks in order,
/// so the bits do not depend on the number of threads.
struct LayerNormBwd {
    eps: f32,
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "fused-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, w, dy] = ln_inputs([(sx, lx), (sw, lw), (sg, lg)], self.name())?;
        let (rows, h) = ln_rows(x, lx, &[w], self.name())?;
        if dy.len() != x.len() {
            candle_core::bail!(
                "{}: {} values, {} gradients",
                self.name(),
                x.len(),
                dy.len()
            );
        }
        let eps = self.eps;
        let mut out = vec![0f32; (rows + 2) * h];
        let (dx, tail) = out.split_at_mut(rows * h);
        let piece = row_piece(h);
        let block = |k: usize, d: &mut [f32]| -> Vec<f32> {
            let mut p = vec![0f32; 2 * h];
            let (pw, pb) = p.split_at_mut(h);
            let lo = k * piece;
            for (j, dr) in d.chunks_mut(h).enumerate() {
                let o = lo + j * h;
                layer_norm_bwd_row(&x[o..o + h], w, &dy[o..o + h], eps, dr, pw, pb);
            }
            p
        };
        let partials: Vec<Vec<f32>> = if dx.len() < 2 * piece {
            vec![block(0, dx)]
        } else {
            dx.par_chunks_mut(piece)
                .enumerate()
                .map(|(k, d)| block(k, d))
                .collect()
        };
        for p in &partials {
            for (t, v) in tail.iter_mut().zip(p) {
                *t += v;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((rows + 2, h))))
    }
}

/// LayerNorm over the last dimension with gain `w` and bias `b` (`[h]` each) and the gradients
/// of all three, fused on the CPU for `f32`; `None` where it does not apply (another dtype or
/// device, or parameters of another shape), for the caller's own ops.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Option<Tensor>> {
    let h = x.dims().last().copied().unwrap_or(0);
    if fused(x) && fused(w) && fused(b) && h > 0 && w.dims() == [h] && b.dims() == [h] {
        Ok(Some(x.contiguous()?.apply_op3(
            &w.contiguous()?,
            &b.contiguous()?,
            LayerNormOp { eps: eps as f32 },
        )?))
    } else {
        Ok(None)
    }
}

/// LayerNorm from primitive ops (the fused kernel's reference, and the form for other dtypes
/// and devices).
pub fn layer_norm_ops(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(candle_core::D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(candle_core::D::Minus1)?;
    let xn = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    xn.broadcast_mul(w)?.broadcast_add(b)
}

/// A matrix of `rows × cols` inside a slice: its elements at `row · rs + col · cs`.
#[derive(Clone, Copy)]
struct Strided<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl Strided<'_> {
    /// Whether every element of a `rows × cols` view lies inside the slice.
    fn fits(&self, rows: usize, cols: usize) -> bool {
        if rows == 0 || cols == 0 {
            return true;
        }
        (rows - 1)
            .checked_mul(self.rs)
            .zip((cols - 1).checked_mul(self.cs))
            .and_then(|(a, b)| a.checked_add(b))
            .is_some_and(|last| last < self.data.len())
    }
}

/// `a · b` (`m × k` times `k × n`) into a fresh row-major `m × n`, through `gemm` as candle's
/// matmul calls it (no read of the destination, `alpha` 0, `beta` 1), so candle's bits; over
/// rayon's threads unless `one_thread` (the bits do not depend on the threads: `gemm` splits
/// the output, not the sums). The output is not zero-filled: with `read_dst` false gemm writes
/// every element without reading it (its micro-kernels store `beta · acc`), so a memset of
/// each output (3.6% of a training step's samples) bought nothing.
fn gemm_product(
    (m, n, k): (usize, usize, usize),
    a: Strided,
    b: Strided,
    one_thread: bool,
) -> Result<Vec<f32>> {
    if !a.fits(m, k) || !b.fits(k, n) {
        candle_core::bail!("product: a {m} × {k} by {k} × {n} product over views past their data");
    }
    let mut dst = Vec::with_capacity(m * n);
    if m == 0 || n == 0 || k == 0 {
        dst.resize(m * n, 0.0);
        return Ok(dst);
    }
    // (not asked on one thread: from a thread outside any pool, rayon would start its global
    // pool to answer)
    let threads = if one_thread {
        1
    } else {
        rayon::current_num_threads()
    };
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: dst's allocation holds m·n values, written with row stride n, each once, before
    // `set_len` makes them the vector's (gemm reads none of them: `read_dst` is false); every
    // element gemm reads of `a` and `b` lies inside its slice (`fits`, checked above).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
        dst.set_len(m * n);
    }
    Ok(dst)
}

/// `x · wᵀ` for `x` of `m` rows of `k` and `w: [n, k]` (both contiguous): the call into `gemm`
/// that candle's `x.matmul(&w.t())` makes, so the same bits.
fn product_xwt(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Result<Vec<f32>> {
    // w's n rows of k read as the k × n matrix wᵀ: row stride 1, column stride k
    gemm_product(
        (m, n, k),
        Strided {
            data: x,
            rs: k,
            cs: 1,
        },
        Strided {
            data: w,
            rs: 1,
            cs: k,
        },
        false,
    )
}

/// `a · b` for two matrices (any strides), without a gradient: what candle's `a.matmul(&b)` gives
/// (the same call into `gemm`, so the same bits, [`gemm_product`]), for the products of a
/// backward. candle's matmul zero-fills its output first, and asks
/// `candle_core::utils::get_num_threads` for its threads, which reads `RAYON_NUM_THREADS` and,
/// where it is unset, parses `/proc/cpuinfo` (`num_cpus::get_physical`; reading the file alone
/// took 54 µs here, `python3 -c` timing 200 reads) at every call; here the output is written
/// once and the count is rayon's. Other dtypes and devices go to candle's matmul.
pub(crate) fn product(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    product_on(a, b, false)
}

/// [`product`] on the calling thread alone (`one_thread`: no rayon task, whichever thread
/// calls), else over rayon's threads; the same bits either way.
pub(crate) fn product_on(a: &Tensor, b: &Tensor, one_thread: bool) -> Result<Tensor> {
    if fused(a) && fused(b) && a.rank() == 2 && b.rank() == 2 {
        a.apply_op2_no_bwd(b, &ProductOp { one_thread })
    } else {
        a.matmul(b)
    }
}

/// [`product`]'s op.
struct ProductOp {
    one_thread: bool,
}

/// One operand of [`ProductOp`]: its data from the layout's start, with its strides.
fn operand<'a>(s: &'a CpuStorage, l: &Layout) -> Result<Strided<'a>> {
    let CpuStorage::F32(data) = s else {
        candle_core::bail!("product: f32 only, got {:?}", s.dtype())
    };
    let (rs, cs) = match l.stride() {
        &[rs, cs] => (rs, cs),
        st => candle_core::bail!("product: a matrix, got strides {st:?}"),
    };
    Ok(Strided {
        data: data.get(l.start_offset()..).unwrap_or(&[]),
        rs,
        cs,
    })
}

impl CustomOp2 for ProductOp {
    fn name(&self) -> &'static str {
        "product"
    }

    fn cpu_fwd(
        &self,
        sa: &CpuStorage,
        la: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let ((m, k), (kb, n)) = (la.shape().dims2()?, lb.shape().dims2()?);
        if k != kb {
            candle_core::bail!("product: {:?} times {:?}", la.dims(), lb.dims());
        }
        let dst = gemm_product(
            (m, n, k),
            operand(sa, la)?,
            operand(sb, lb)?,
            self.one_thread,
        )?;
        Ok((CpuStorage::F32(dst), Shape::from((m, n))))
    }
}

/// A linear map over the last dimension of `x` (`[…, in]`, contiguous) with `w: [out, in]` and,
/// with `bias`, `b: [out]`: `y = x · wᵀ (+ b)`, the values candle's `x.matmul(&w.t())` and
/// `broadcast_add(b)` give (the same call into `gemm`, the same adds). The backward gives
/// `w`'s gradient in `w`'s own layout, `dyᵀ · x`, and `b`'s as the column sums of `dy` in
/// row order (candle's order). candle's autograd of the op-built form computes `xᵀ · dy`, adds
/// it to a fresh zero tensor for the `w.t()` node and then that node's transposed view to
/// `w`'s gradient element by element through strides, at every use of the weight; and the
/// bias's broadcast adds an activation-sized zero tensor and a strided reduction.
struct LinearOp;

/// The sizes `(m, n, k)` of a linear map's product: `x`'s rows, `w`'s rows, their common width.
fn linear_sizes(x: &[f32], lx: &Layout, lw: &Layout) -> Result<(usize, usize, usize)> {
    match (lx.dims().last(), lw.dims()) {
        (Some(&k), &[n, wk]) if k == wk && k > 0 => Ok((x.len() / k, n, k)),
        _ => candle_core::bail!(
            "linear: input {:?} against weight {:?}",
            lx.dims(),
            lw.dims()
        ),
    }
}

/// `x`'s shape with its last dimension `n`.
fn linear_shape(lx: &Layout, n: usize) -> Shape {
    let mut dims = lx.dims().to_vec();
    if let Some(last) = dims.last_mut() {
        *last = n;
    }
    Shape::from(dims)
}

/// The gradients of `x` and `w` from `dy` (`[m, n]` as `grad`, returned as the third), each
/// only where its tensor is tracked: an input that no variable reaches (the stem's depth
/// patches, the frozen encoders' features) gets no product and no entry in candle's gradient
/// store, which would have added it to a fresh zero tensor. A variable weight's gradient goes
/// to the side store of [`backward`] when one is active ([`to_side`]).
fn linear_grads(
    x: &Tensor,
    w: &Tensor,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Tensor)> {
    let (n, k) = w.dims2()?;
    let m = x.elem_count() / k.max(1);
    let g = grad.detach().contiguous()?.reshape((m, n))?;
    let dx = if x.track_op() {
        Some(product(&g, &w.detach())?.reshape(x.shape())?)
    } else {
        None
    };
    let dw = if w.track_op() {
        product_to_side(w, g.clone(), x.detach().reshape((m, k))?)?
    } else {
        None
    };
    Ok((dx, dw, g))
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(sx, lx, self.name())?;
        let w = f32_data(sw, lw, self.name())?;
        let (m, n, k) = linear_sizes(x, lx, lw)?;
        let y = product_xwt(x, w, m, n, k)?;
        Ok((CpuStorage::F32(y), linear_shape(lx, n)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = linear_grads(x, w, grad)?;
        Ok((dx, dw))
    }
}

/// The activation a [`LinearBiasOp`] applies in the product's own pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Act {
    None,
    /// `max(v, 0)`, candle's `relu`.
    Relu,
    /// `min(max(v, 0), 6)`, candle's `clamp(0, 6)` (EfficientNet's ReLU6).
    Relu6,
}

/// [`LinearOp`] with its bias, and with an activation in the same pass (`y = max(x · wᵀ + b,
/// 0)` for the ReLU, the values of candle's `relu` after the add; `min(max(…, 0), 6)` for the
/// ReLU6, those of candle's `clamp(0, 6)`). The ReLU's backward passes `dy` where `y > 0`, the
/// ReLU6's where `0 < y < 6`; candle's pass it where the pre-activation is `≥ 0` (and `≤ 6`),
/// so the two differ only where a pre-activation is exactly at a bound.
struct LinearBiasOp {
    act: Act,
}

/// The ReLU's backward from its output: `dy` where `y > 0`, else 0.
const RELU_BWD: Backward = Backward {
    name: "relu-bwd",
    walk: Walk::Elements,
    f: |yg, d| {
        for ((o, &y), &g) in d.iter_mut().zip(yg[0]).zip(yg[1]) {
            *o = if y > 0.0 { g } else { 0.0 };
        }
    },
};

/// The ReLU6's backward from its output: `dy` where `0 < y < 6`, else 0.
const RELU6_BWD: Backward = Backward {
    name: "relu6-bwd",
    walk: Walk::Elements,
    f: |yg, d| {
        for ((o, &y), &g) in d.iter_mut().zip(yg[0]).zip(yg[1]) {
            *o = if y > 0.0 && y < 6.0 { g } else { 0.0 };
        }
    },
};

impl CustomOp3 for LinearBiasOp {
    fn name(&self) -> &'static str {
        match self.act {
            Act::None => "linear-bias",
            Act::Relu => "linear-bias-relu",
            Act::Relu6 => "linear-bias-relu6",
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
        let w = f32_data(sw, lw, self.name())?;
        let b = f32_data(sb, lb, self.name())?;
        let (m, n, k) = linear_sizes(x, lx, lw)?;
        if b.len() != n {
            candle_core::bail!("linear: bias {:?} for {n} outputs", lb.dims());
        }
        let mut y = product_xwt(x, w, m, n, k)?;
        let act = self.act;
        let add = |rows: &mut [f32]| {
            for row in rows.chunks_mut(n) {
                match act {
                    Act::None => row.iter_mut().zip(b).for_each(|(v, &bj)| *v += bj),
                    Act::Relu => row
                        .iter_mut()
                        .zip(b)
                        .for_each(|(v, &bj)| *v = (*v + bj).max(0.0)),
                    // max then min, as candle's clamp (a NaN becomes 0, where `f32::clamp` keeps it)
                    #[allow(clippy::manual_clamp)]
                    Act::Relu6 => row
                        .iter_mut()
                        .zip(b)
                        .for_each(|(v, &bj)| *v = (*v + bj).max(0.0).min(6.0)),
                }
            }
        };
        // the epilogue is a pass of its own over the product: in parallel once it is large
        if y.len() >= 2 * CHUNK {
            y.par_chunks_mut(row_piece(n)).for_each(add);
        } else {
            add(&mut y);
        }
        Ok((CpuStorage::F32(y), linear_shape(lx, n)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let masked;
        let mask = match self.act {
            Act::None => None,
            Act::Relu => Some(&RELU_BWD),
            Act::Relu6 => Some(&RELU6_BWD),
        };
        let grad = match mask {
            Some(m) => {
                masked = res.contiguous()?.apply_op2_no_bwd(&grad.contiguous()?, m)?;
                &masked
            }
            None => grad,
        };
        let (dx, dw, g) = linear_grads(x, w, grad)?;
        let db = if b.track_op() {
            to_side(b, g.apply_op1_no_bwd(&ColumnSums)?.reshape(b.shape())?)?
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

/// The ReLU's backward from its output `y`: `dy` where `y > 0`, else 0 (what the fused
/// products' ReLU passes back).
pub(crate) fn relu_backward(y: &Tensor, dy: &Tensor) -> Result<Tensor> {
    y.contiguous()?
        .apply_op2_no_bwd(&dy.contiguous()?, &RELU_BWD)
}

/// The column sums of an `[m, n]` matrix `g` (a bias's gradient), in [`ColumnSums`]' order.
pub(crate) fn column_sums(g: &Tensor) -> Result<Tensor> {
    g.contiguous()?.apply_op1_no_bwd(&ColumnSums)
}

/// The column sums of an `[m, n]` matrix, row after row from zero (the order of candle's sum
/// over the first dimension).
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_data(s, l, self.name())?;
        let n = match l.dims() {
            &[_, n] if n > 0 => n,
            d => candle_core::bail!("column sums of a {d:?} tensor"),
        };
        let mut acc = vec![0f32; n];
        for row in g.chunks_exact(n) {
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
        Ok((CpuStorage::F32(acc), Shape::from(n)))
    }
}

/// `x · wᵀ (+ b)` over the last dimension of `x`, for `w: [out, in]` and `b: [out]` (a linear
/// map), with its gradients: [`LinearOp`] / [`LinearBiasOp`] on the CPU for `f32`, candle's
/// ops elsewhere ([`linear_ops`]).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let k = x.dims().last().copied().unwrap_or(0);
    let fits = fused(x) && fused(w) && w.rank() == 2 && w.dim(1)? == k && k > 0;
    match b {
        Some(b) if fits && fused(b) && b.dims() == [w.dim(0)?] => x.contiguous()?.apply_op3(
            &w.contiguous()?,
            &b.contiguous()?,
            LinearBiasOp { act: Act::None },
        ),
        None if fits => x.contiguous()?.apply_op2(&w.contiguous()?, LinearOp),
        _ => linear_ops(x, w, b),
    }
}

/// `max(x · wᵀ + b, 0)` over the last dimension of `x`: a linear map and its ReLU in one pass
/// ([`LinearBiasOp`] on the CPU for `f32`, the same values as [`linear`] then `relu`), candle's
/// ops elsewhere.
pub fn linear_relu(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    linear_act(x, w, b, Act::Relu)
}

/// `min(max(x · wᵀ + b, 0), 6)` over the last dimension of `x`: a linear map and its ReLU6
/// (EfficientNet's pointwise convolutions) in one pass, the same values as [`linear`] then
/// `clamp(0, 6)`; candle's ops elsewhere.
pub fn linear_relu6(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    linear_act(x, w, b, Act::Relu6)
}

fn linear_act(x: &Tensor, w: &Tensor, b: &Tensor, act: Act) -> Result<Tensor> {
    let k = x.dims().last().copied().unwrap_or(0);
    let fits = fused(x) && fused(w) && fused(b) && w.rank() == 2 && w.dim(1)? == k && k > 0;
    if fits && b.dims() == [w.dim(0)?] {
        x.contiguous()?
            .apply_op3(&w.contiguous()?, &b.contiguous()?, LinearBiasOp { act })
    } else {
        let y = linear_ops(x, w, Some(b))?;
        match act {
            Act::None => Ok(y),
            Act::Relu => y.relu(),
            Act::Relu6 => y.clamp(0f32, 6f32),
        }
    }
}

/// `x · wᵀ (+ b)` from candle's ops (the kernels' reference and the form elsewhere): the
/// leading dimensions of `x` flattened into rows, as `candle_nn::Linear` does.
pub fn linear_ops(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims();
    let y = if dims.len() <= 2 {
        x.matmul(&w.t()?)?
    } else {
        let k = dims[dims.len() - 1];
        let rows = x.elem_count() / k.max(1);
        let mut out = dims.to_vec();
        let last = out.len() - 1;
        out[last] = w.dim(0)?;
        x.contiguous()?
            .reshape((rows, k))?
            .matmul(&w.t()?)?
            .reshape(out)?
    };
    match b {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// GELU in its erf form, `x·Φ(x)`, with its gradient; fused on the CPU for `f32` (within 10⁻⁶ of
/// the exact function), candle's `gelu_erf` elsewhere.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if fused(x) {
        x.contiguous()?.apply_op1(GELU)
    } else {
        x.gelu_erf()
    }
}

/// The softmax over the last dimension with its gradient, fused on the CPU for `f32`; `None`
/// where it does not apply (another dtype or device), for the caller's own ops.
pub fn softmax_last_dim(x: &Tensor) -> Result<Option<Tensor>> {
    if fused(x) && x.rank() > 0 {
        Ok(Some(x.contiguous()?.apply_op1(SOFTMAX)?))
    } else {
        Ok(None)
    }
}

/// The softmax over the last dimension from primitive ops (the fused kernel's reference, and
/// the form for other dtypes and devices).
pub fn softmax_last_dim_ops(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(candle_core::D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(candle_core::D::Minus1)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// erf in f64 (Abramowitz & Stegun 7.1.28 is too coarse; this is the series / continued
    /// fraction pair, exact to ~1e-15 over the range tested).
    fn erf64(x: f64) -> f64 {
        if x.abs() < 3.0 {
            // Maclaurin series
            let mut sum = 0.0;
            let mut term = x;
            let mut n = 0.0;
            while term.abs() > 1e-18 {
                sum += term / (2.0 * n + 1.0);
                n += 1.0;
                term *= -x * x / n;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // continued fraction for erfc
            let a = x.abs();
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = (k as f64 / 2.0) / (a + f);
            }
            let erfc = (-a * a).exp() / std::f64::consts::PI.sqrt() / (a + f);
            (1.0 - erfc).copysign(x)
        }
    }

    fn grid() -> Vec<f32> {
        (-4000..=4000).map(|i| i as f32 * 0.0025).collect()
    }

    /// The backward's products give candle's matmul bits on plain, transposed and offset views,
    /// over shapes on both sides of gemm's thresholds, and refuse a shape mismatch.
    #[test]
    fn the_product_gives_candles_matmul_bits() {
        let dev = Device::Cpu;
        let bits = |t: &Tensor| -> Vec<u32> {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        for (m, k, n) in [
            (1, 1, 1),
            (3, 5, 7),
            (7, 384, 384),
            (121, 384, 96),
            (300, 70, 200),
        ] {
            let a = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, (k, n), &dev).unwrap();
            let at = Tensor::randn(0f32, 1.0, (k, m), &dev).unwrap();
            let wide = Tensor::randn(0f32, 1.0, (k, n + 3), &dev).unwrap();
            let cases = [
                (a.clone(), b.clone()),
                (at.t().unwrap(), b.clone()),
                (a.clone(), b.t().unwrap().contiguous().unwrap().t().unwrap()),
                (a.clone(), wide.narrow(1, 2, n).unwrap()),
            ];
            for (i, (x, y)) in cases.iter().enumerate() {
                let want = x.matmul(y).unwrap();
                let got = product(x, y).unwrap();
                assert_eq!(got.dims(), want.dims());
                assert_eq!(bits(&got), bits(&want), "{m}×{k}×{n}, case {i}");
            }
        }
        let empty = product(
            &Tensor::zeros((4, 0), DType::F32, &dev).unwrap(),
            &Tensor::zeros((0, 3), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        assert_eq!(bits(&empty), vec![0; 12]);
        let a = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
        assert!(product(&a, &a).is_err());
    }

    #[test]
    fn exp_is_within_two_ulp_and_handles_the_ends() {
        for i in -8730..=8830 {
            let x = i as f32 * 0.01;
            let want = (x as f64).exp();
            let got = exp_f32(x) as f64;
            let ulp = (want as f32).abs() as f64 * f32::EPSILON as f64;
            assert!(
                (got - want).abs() <= 2.0 * ulp,
                "exp({x}) = {got}, want {want}"
            );
        }
        assert_eq!(exp_f32(-100.0), 0.0);
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert!(exp_f32(f32::NAN).is_nan());
        assert!(exp_f32(1000.0).is_finite());
    }

    #[test]
    fn gelu_is_within_1e6_of_the_exact_function_and_of_candles() {
        let xs: Vec<f32> = grid().into_iter().chain([-30.0, -9.0, 9.0, 30.0]).collect();
        let t = Tensor::new(xs.as_slice(), &Device::Cpu).unwrap();
        let ours: Vec<f32> = gelu_erf(&t).unwrap().to_vec1().unwrap();
        let candle: Vec<f32> = t.gelu_erf().unwrap().to_vec1().unwrap();
        for ((&x, &a), &c) in xs.iter().zip(&ours).zip(&candle) {
            let x64 = x as f64;
            let exact = 0.5 * x64 * (1.0 + erf64(x64 / 2f64.sqrt()));
            assert!(
                (a as f64 - exact).abs() < 1e-6,
                "gelu({x}) = {a}, exact {exact}"
            );
            assert!((a - c).abs() < 1e-6, "gelu({x}) = {a}, candle {c}");
        }
    }

    #[test]
    fn gelu_gradient_matches_finite_differences_and_candles_backward() {
        let xs: Vec<f32> = grid().into_iter().step_by(7).collect();
        let v = Var::new(xs.as_slice(), &Device::Cpu).unwrap();
        let w = Tensor::new(
            (0..xs.len())
                .map(|i| ((i % 5) as f32 - 2.0) * 0.3)
                .collect::<Vec<_>>(),
            &Device::Cpu,
        )
        .unwrap();
        let ours = gelu_erf(v.as_tensor())
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap();
        let g: Vec<f32> = ours.backward().unwrap().get(&v).unwrap().to_vec1().unwrap();
        let theirs = v
            .as_tensor()
            .gelu_erf()
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap();
        let gc: Vec<f32> = theirs
            .backward()
            .unwrap()
            .get(&v)
            .unwrap()
            .to_vec1()
            .unwrap();
        let wv: Vec<f32> = w.to_vec1().unwrap();
        let f = |x: f64| 0.5 * x * (1.0 + erf64(x / 2f64.sqrt()));
        for (i, &x) in xs.iter().enumerate() {
            let h = 1e-4;
            let fd = (f(x as f64 + h) - f(x as f64 - h)) / (2.0 * h) * wv[i] as f64;
            assert!(
                (g[i] as f64 - fd).abs() < 2e-6,
                "d gelu({x}): {} vs {fd}",
                g[i]
            );
            // candle's backward uses 1/√(2π) ≈ 0.398942 (6 digits)
            assert!(
                (g[i] - gc[i]).abs() < 1e-5,
                "d gelu({x}): {} vs candle {}",
                g[i],
                gc[i]
            );
        }
    }

    fn op_softmax(x: &Tensor) -> Tensor {
        softmax_last_dim_ops(x).unwrap()
    }

    fn logits(rows: usize, cols: usize) -> Vec<f32> {
        (0..rows * cols)
            .map(|i| ((i * 7919) % 1000) as f32 / 50.0 - 10.0)
            .collect()
    }

    #[test]
    fn softmax_equals_the_op_built_one_in_value_and_gradient() {
        // big enough for the parallel path (rows split over threads) and a small one
        for (rows, cols) in [(3, 5), (12 * 121, 121)] {
            let x = logits(rows, cols);
            let v = Var::new(x.as_slice(), &Device::Cpu)
                .unwrap()
                .as_tensor()
                .reshape((rows, cols))
                .unwrap();
            let v = Var::from_tensor(&v).unwrap();
            let w = Tensor::new(logits(rows, cols).as_slice(), &Device::Cpu)
                .unwrap()
                .reshape((rows, cols))
                .unwrap();
            let ours = softmax_last_dim(v.as_tensor()).unwrap().unwrap();
            let theirs = op_softmax(v.as_tensor());
            let a: Vec<f32> = ours.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = theirs.flatten_all().unwrap().to_vec1().unwrap();
            for (p, q) in a.iter().zip(&b) {
                assert!(
                    (p - q).abs() <= 1e-6 * q.abs().max(1e-30) + 1e-9,
                    "{p} vs {q}"
                );
            }
            let ga = ours.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = theirs
                .mul(&w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let ga: Vec<f32> = ga
                .get(&v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let gb: Vec<f32> = gb
                .get(&v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for (p, q) in ga.iter().zip(&gb) {
                assert!((p - q).abs() < 1e-5, "grad {p} vs {q}");
            }
        }
    }

    #[test]
    fn softmax_gradient_matches_finite_differences() {
        let x = [0.3f32, -1.2, 2.0, 0.0, 0.7];
        let w = [1.0f32, -0.5, 0.25, 2.0, -1.0];
        let f = |x: &[f64]| {
            let m = x.iter().cloned().fold(f64::MIN, f64::max);
            let s: f64 = x.iter().map(|v| (v - m).exp()).sum();
            x.iter()
                .zip(&w)
                .map(|(v, &w)| (v - m).exp() / s * w as f64)
                .sum::<f64>()
        };
        let v = Var::new(&x[..], &Device::Cpu).unwrap();
        let wt = Tensor::new(&w[..], &Device::Cpu).unwrap();
        let y = softmax_last_dim(v.as_tensor()).unwrap().unwrap();
        let g: Vec<f32> = y
            .mul(&wt)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
            .get(&v)
            .unwrap()
            .to_vec1()
            .unwrap();
        for i in 0..x.len() {
            let mut a: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let mut b = a.clone();
            a[i] += 1e-5;
            b[i] -= 1e-5;
            let fd = (f(&a) - f(&b)) / 2e-5;
            assert!((g[i] as f64 - fd).abs() < 1e-5, "{i}: {} vs {fd}", g[i]);
        }
    }

    #[test]
    fn masked_entries_get_zero_and_the_split_does_not_change_a_bit() {
        let mut x = logits(200, 121);
        for i in (0..x.len()).step_by(3) {
            x[i] = f32::NEG_INFINITY;
        }
        let t = Tensor::new(x.as_slice(), &Device::Cpu)
            .unwrap()
            .reshape((200, 121))
            .unwrap();
        let all: Vec<f32> = softmax_last_dim(&t)
            .unwrap()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for i in (0..x.len()).step_by(3) {
            assert_eq!(all[i], 0.0);
        }
        // row by row, one thread: the same bits as the parallel whole
        for r in 0..200 {
            let mut d = vec![0f32; 121];
            softmax_row(&x[r * 121..(r + 1) * 121], &mut d);
            assert_eq!(&d[..], &all[r * 121..(r + 1) * 121]);
        }
        // the portable loop and the dispatched one agree bit for bit
        let xs = grid();
        let mut a = vec![0f32; xs.len()];
        gelu_slice(&xs, &mut a);
        let b: Vec<f32> = xs.iter().map(|&x| gelu_one(x)).collect();
        assert_eq!(a, b);
    }

    /// A `[rows, h]` input, a gain and a bias for the LayerNorm tests.
    fn ln_inputs(rows: usize, h: usize) -> (Var, Var, Var) {
        let dev = Device::Cpu;
        let x: Vec<f32> = (0..rows * h)
            .map(|i| ((i * 7919 % 1009) as f32 / 504.5 - 1.0) * (1.0 + (i / h % 5) as f32))
            .collect();
        let w: Vec<f32> = (0..h).map(|i| 0.5 + (i * 31 % 17) as f32 / 17.0).collect();
        let b: Vec<f32> = (0..h).map(|i| (i * 13 % 11) as f32 / 11.0 - 0.5).collect();
        (
            Var::from_vec(x, (rows, h), &dev).unwrap(),
            Var::from_vec(w, h, &dev).unwrap(),
            Var::from_vec(b, h, &dev).unwrap(),
        )
    }

    /// The values of `LayerNorm(x)` and the gradients of `Σ c ⊙ LayerNorm(x)` with respect to
    /// `x`, `w` and `b`, from the fused kernel or from the ops.
    fn ln_run(x: &Var, w: &Var, b: &Var, fused: bool) -> [Vec<f32>; 4] {
        let (xt, wt, bt) = (x.as_tensor(), w.as_tensor(), b.as_tensor());
        let y = if fused {
            layer_norm(xt, wt, bt, 1e-12).unwrap().unwrap()
        } else {
            layer_norm_ops(xt, wt, bt, 1e-12).unwrap()
        };
        let n = y.elem_count();
        let c: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
            .collect();
        let c = Tensor::from_vec(c, y.shape(), &Device::Cpu).unwrap();
        let g = y.mul(&c).unwrap().sum_all().unwrap().backward().unwrap();
        let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        [
            flat(&y),
            flat(g.get(xt).unwrap()),
            flat(g.get(wt).unwrap()),
            flat(g.get(bt).unwrap()),
        ]
    }

    #[test]
    fn layer_norm_equals_the_op_built_one_in_value_and_gradient() {
        // a small one, the text encoder's rows, and one big enough for the parallel split
        for (rows, h) in [(3, 7), (83, 384), (12 * 121, 384)] {
            let (x, w, b) = ln_inputs(rows, h);
            let ours = ln_run(&x, &w, &b, true);
            let theirs = ln_run(&x, &w, &b, false);
            for (k, what) in ["value", "dx", "dw", "db"].iter().enumerate() {
                let scale = theirs[k].iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
                for (i, (p, q)) in ours[k].iter().zip(&theirs[k]).enumerate() {
                    assert!(
                        (p - q).abs() <= 2e-5 * scale,
                        "{rows}×{h} {what}[{i}]: {p} vs {q}"
                    );
                }
            }
        }
    }

    #[test]
    fn layer_norm_gradient_matches_finite_differences() {
        let (rows, h) = (3, 6);
        let (x, w, b) = ln_inputs(rows, h);
        let [_, gx, gw, gb] = ln_run(&x, &w, &b, true);
        let to64 = |v: &Var| -> Vec<f64> {
            let f: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            f.into_iter().map(f64::from).collect()
        };
        let (x0, w0, b0) = (to64(&x), to64(&w), to64(&b));
        // the loss of ln_run in f64
        let loss = |x: &[f64], w: &[f64], b: &[f64]| -> f64 {
            let mut total = 0.0;
            for r in 0..rows {
                let row = &x[r * h..(r + 1) * h];
                let m = row.iter().sum::<f64>() / h as f64;
                let v = row.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / h as f64;
                for j in 0..h {
                    let i = r * h + j;
                    let c = ((i * 37 % 23) as f64 - 11.0) / 7.0;
                    total += c * ((row[j] - m) / (v + 1e-12).sqrt() * w[j] + b[j]);
                }
            }
            total
        };
        let fd = |which: usize, i: usize| -> f64 {
            let (mut a, mut z) = (
                [x0.clone(), w0.clone(), b0.clone()],
                [x0.clone(), w0.clone(), b0.clone()],
            );
            a[which][i] += 1e-6;
            z[which][i] -= 1e-6;
            (loss(&a[0], &a[1], &a[2]) - loss(&z[0], &z[1], &z[2])) / 2e-6
        };
        for (which, g) in [(0, &gx), (1, &gw), (2, &gb)] {
            for (i, &gi) in g.iter().enumerate() {
                let want = fd(which, i);
                assert!(
                    (gi as f64 - want).abs() < 1e-3 * want.abs().max(1.0),
                    "input {which} [{i}]: {gi} vs {want}"
                );
            }
        }
    }

    #[test]
    fn layer_norm_bits_do_not_depend_on_the_threads() {
        let (x, w, b) = ln_inputs(12 * 121, 384);
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| ln_run(&x, &w, &b, true))
        };
        assert_eq!(run(1), run(2));
        // a row alone gives the row's bits of the whole
        let all = run(2);
        let xs: Vec<f32> = x.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let (wv, bv): (Vec<f32>, Vec<f32>) = (
            w.as_tensor().to_vec1().unwrap(),
            b.as_tensor().to_vec1().unwrap(),
        );
        let mut d = vec![0f32; 384];
        layer_norm_row(&xs[500 * 384..501 * 384], &wv, &bv, 1e-12, &mut d);
        assert_eq!(&d[..], &all[0][500 * 384..501 * 384]);
    }

    #[test]
    fn linear_equals_candles_product_in_value_and_gradient() {
        let dev = Device::Cpu;
        // a 2-D and a 3-D input, a weight used twice (its gradients summed), and a size past
        // gemm's threading threshold; with and without a bias
        for (lead, k, n) in [
            (vec![5usize], 7usize, 3usize),
            (vec![2, 11], 384, 96),
            (vec![1, 121], 384, 1536),
        ] {
            let rows: usize = lead.iter().product();
            let ramp = |len: usize, s: f32| -> Vec<f32> {
                (0..len)
                    .map(|i| ((i * 7919 % 1009) as f32 / 504.5 - 1.0) * s)
                    .collect()
            };
            let mut xd = lead.clone();
            xd.push(k);
            let x = Var::from_vec(ramp(rows * k, 1.0), xd.as_slice(), &dev).unwrap();
            let w = Var::from_vec(ramp(n * k, 0.1), (n, k), &dev).unwrap();
            let bias = Var::from_vec(ramp(n, 0.5), n, &dev).unwrap();
            let c: Vec<f32> = ramp(rows * n, 2.0);
            type Product = fn(&Tensor, &Tensor, Option<&Tensor>) -> Result<Tensor>;
            let run = |f: Product, with_bias: bool| -> Vec<Vec<f32>> {
                let b = with_bias.then(|| bias.as_tensor());
                let y = f(x.as_tensor(), w.as_tensor(), b).unwrap();
                let y2 = f(x.as_tensor(), w.as_tensor(), b).unwrap();
                let ct = Tensor::from_vec(c.clone(), y.shape(), &dev).unwrap();
                let loss = (y.mul(&ct).unwrap().sum_all().unwrap()
                    + y2.sqr().unwrap().sum_all().unwrap())
                .unwrap();
                let g = loss.backward().unwrap();
                let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
                let mut out = vec![
                    flat(&y),
                    flat(g.get(x.as_tensor()).unwrap()),
                    flat(g.get(w.as_tensor()).unwrap()),
                ];
                if with_bias {
                    out.push(flat(g.get(bias.as_tensor()).unwrap()));
                }
                out
            };
            for with_bias in [false, true] {
                let ours = run(linear, with_bias);
                let theirs = run(linear_ops, with_bias);
                let case = format!("{lead:?}×{k}→{n}, bias {with_bias}");
                // the forward is the same call into gemm and the same adds: the same bits
                assert_eq!(ours[0], theirs[0], "{case}: value");
                for (kind, what) in ["", "dx", "dw", "db"].iter().enumerate().skip(1) {
                    let Some(want) = theirs.get(kind) else {
                        continue;
                    };
                    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
                    for (i, (p, q)) in ours[kind].iter().zip(want).enumerate() {
                        assert!(
                            (p - q).abs() <= 1e-5 * scale,
                            "{case}: {what}[{i}]: {p} vs {q}"
                        );
                    }
                }
            }
        }
        // a weight or a bias that does not match the input is an error, not a panic
        let x = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
        let w = Tensor::zeros((4, 5), DType::F32, &dev).unwrap();
        assert!(linear(&x, &w, None).is_err());
        let w = Tensor::zeros((4, 3), DType::F32, &dev).unwrap();
        let b = Tensor::zeros(5, DType::F32, &dev).unwrap();
        assert!(linear(&x, &w, Some(&b)).is_err());
    }

    #[test]
    fn an_untracked_input_or_weight_gets_no_gradient_and_the_others_theirs() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (6, 5), &dev).unwrap();
        let wv = Var::from_tensor(&Tensor::randn(0f32, 0.3, (4, 5), &dev).unwrap()).unwrap();
        let bv = Var::from_tensor(&Tensor::randn(0f32, 0.3, 4, &dev).unwrap()).unwrap();
        let xv = Var::from_tensor(&x).unwrap();
        let w = wv.as_tensor().detach();
        for relu in [false, true] {
            let y = |x: &Tensor, w: &Tensor| {
                if relu {
                    linear_relu(x, w, &bv).unwrap()
                } else {
                    linear(x, w, Some(&bv)).unwrap()
                }
            };
            let loss = |y: Tensor| y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            // the input is data: the weight and the bias get theirs, the input none
            let data = loss(y(&x, &wv));
            let all = loss(y(&xv, &wv));
            assert!(data.get(&x).is_none(), "relu {relu}");
            for v in [wv.as_tensor(), bv.as_tensor()] {
                let (a, b) = (data.get(v).unwrap(), all.get(v).unwrap());
                assert_eq!(max_abs_diff(a, b), 0.0, "relu {relu}");
            }
            // a frozen weight: the input gets its gradient, the weight none
            let frozen = loss(y(&xv, &w));
            assert!(frozen.get(&w).is_none(), "relu {relu}");
            let (a, b) = (frozen.get(&xv).unwrap(), all.get(&xv).unwrap());
            assert_eq!(max_abs_diff(a, b), 0.0, "relu {relu}");
        }
    }

    #[test]
    fn linear_relu_equals_linear_then_relu_in_value_and_gradient() {
        let dev = Device::Cpu;
        for relu6 in [false, true] {
            // small, and past the epilogue's parallel threshold (3072 rows of 32: a depth block's)
            for (rows, k, n) in [(5usize, 7usize, 3usize), (3072, 144, 32), (121, 384, 96)] {
                let ramp = |len: usize, s: f32, o: usize| -> Vec<f32> {
                    (0..len)
                        .map(|i| (((i + o) * 7919 % 1009) as f32 / 504.5 - 1.0) * s)
                        .collect()
                };
                let x = Var::from_vec(ramp(rows * k, 1.0, 0), (rows, k), &dev).unwrap();
                let w = Var::from_vec(ramp(n * k, if relu6 { 1.0 } else { 0.1 }, 3), (n, k), &dev)
                    .unwrap();
                let b = Var::from_vec(ramp(n, 0.5, 5), n, &dev).unwrap();
                let c = Tensor::from_vec(ramp(rows * n, 2.0, 11), (rows, n), &dev).unwrap();
                let run = |fused: bool| -> Vec<Vec<f32>> {
                    let y = match (fused, relu6) {
                        (true, false) => linear_relu(&x, &w, &b).unwrap(),
                        (true, true) => linear_relu6(&x, &w, &b).unwrap(),
                        (false, false) => linear_ops(&x, &w, Some(&b)).unwrap().relu().unwrap(),
                        (false, true) => linear_ops(&x, &w, Some(&b))
                            .unwrap()
                            .clamp(0f32, 6f32)
                            .unwrap(),
                    };
                    let g = (&y * &c).unwrap().sum_all().unwrap().backward().unwrap();
                    let flat =
                        |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
                    vec![
                        flat(&y),
                        flat(g.get(&x).unwrap()),
                        flat(g.get(&w).unwrap()),
                        flat(g.get(&b).unwrap()),
                    ]
                };
                let (ours, theirs) = (run(true), run(false));
                let case = format!("{rows}×{k}→{n}, ReLU6 {relu6}");
                assert!(ours[0].contains(&0.0) && ours[0].iter().any(|&v| v > 0.0));
                if rows > 5 {
                    assert_eq!(ours[0].contains(&6.0), relu6, "{case}: the upper bound");
                }
                assert_eq!(ours[0], theirs[0], "{case}: value");
                for (kind, what) in ["dx", "dw", "db"].iter().enumerate() {
                    let want = &theirs[kind + 1];
                    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
                    for (i, (p, q)) in ours[kind + 1].iter().zip(want).enumerate() {
                        assert!(
                            (p - q).abs() <= 1e-5 * scale,
                            "{case}: {what}[{i}]: {p} vs {q}"
                        );
                    }
                }
            }
        }

        // the gradient against finite differences, away from the ReLU's kink
        let (rows, k, n) = (3usize, 4usize, 5usize);
        let x0: Vec<f32> = (0..rows * k)
            .map(|i| ((i * 5 % 7) as f32 - 3.0) / 3.0)
            .collect();
        let w = Tensor::from_vec(
            (0..n * k)
                .map(|i| ((i * 3 % 11) as f32 - 5.0) / 7.0)
                .collect::<Vec<f32>>(),
            (n, k),
            &dev,
        )
        .unwrap();
        let b = Tensor::from_vec(vec![0.1f32, -0.2, 0.3, -0.05, 0.15], n, &dev).unwrap();
        // Σ relu(x · wᵀ + b)²
        let loss_of = |x: &Tensor| {
            let y = linear_relu(x, &w, &b).unwrap();
            (&y * &y).unwrap().sum_all().unwrap()
        };
        let loss = |v: &[f32]| -> f32 {
            let x = Tensor::from_slice(v, (rows, k), &dev).unwrap();
            loss_of(&x).to_scalar().unwrap()
        };
        let x = Var::from_slice(&x0, (rows, k), &dev).unwrap();
        let g = loss_of(&x).backward().unwrap();
        let g: Vec<f32> = g.get(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_finite_differences(&x0, 1e-3, 1e-2, loss, &g);
    }
}
