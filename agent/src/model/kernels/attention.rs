//! Multi-head attention in one op: `softmax(Q Kᵀ · scale + bias) V` per head, heads in
//! parallel, read from and written to the linear maps' own `[b, n, heads · d]` layout.
//!
//! The op-built form splits Q, K and V into heads with three contiguous copies, runs candle's
//! batched product (one `gemm` call per head, each spread over the threads: at these sizes,
//! 80 × 32 × 80, the threads cost more than they save), a scale, a broadcast add, the softmax,
//! the second batched product and a transposed copy back; each a pass and an allocation, and as
//! many again in the backward. Here one rayon task per (batch, head) runs the two products on
//! strided views, the scale, the bias and the softmax ([`super::softmax_row`]) in its own
//! buffers; the same operations in the same order as the op-built form, so the same values up
//! to the products' rounding. When a backward can follow (an input is tracked), the forward keeps
//! each head's probabilities, `[b, heads, nq, nk]` a layer, and the backward reads them; it
//! recomputes them from Q and K (as flash attention does) only where none were kept, with the
//! same bits.
//!
//! Keys and values come as one tensor `kv: [b, nk, 2 · heads · d]` (keys, then values), so that
//! the op has at most three inputs with the bias: candle's custom ops take three. Attention
//! dropout is a fixed mask `[b, heads, nq, nk]` held by the op (the one [`crate::model::nn::Dropout`]
//! draws), applied to the probabilities before the second product.

use candle_core::{
    CpuStorage, CustomOp2, CustomOp3, Device, Layout, Result, Shape, Storage, Tensor,
};
use rayon::prelude::*;

use super::{f32_data, softmax_bwd_row, softmax_row};

/// The sizes of one attention: batch, heads, head width, queries, keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Dims {
    b: usize,
    heads: usize,
    d: usize,
    nq: usize,
    nk: usize,
}

impl Dims {
    /// The width of `q` and of the output, `heads · d`.
    fn hd(&self) -> usize {
        self.heads * self.d
    }
}

/// How the additive bias `[bb, hb, qb, nk]` broadcasts over `[b, heads, nq, nk]`: each of
/// `bb`, `hb`, `qb` is 1 or the full size.
#[derive(Debug, Clone, Copy)]
struct BiasDims {
    per_batch: bool,
    per_head: bool,
    per_query: bool,
}

impl BiasDims {
    fn of(dims: &[usize], s: &Dims) -> Result<Self> {
        match dims {
            &[bb, hb, qb, nk]
                if (bb == 1 || bb == s.b)
                    && (hb == 1 || hb == s.heads)
                    && (qb == 1 || qb == s.nq)
                    && nk == s.nk =>
            {
                Ok(BiasDims {
                    per_batch: bb == s.b && s.b > 1,
                    per_head: hb == s.heads && s.heads > 1,
                    per_query: qb == s.nq && s.nq > 1,
                })
            }
            _ => candle_core::bail!(
                "attention: bias {dims:?} does not broadcast to [{}, {}, {}, {}]",
                s.b,
                s.heads,
                s.nq,
                s.nk
            ),
        }
    }

    /// The offset of row `i` of head `h` of batch `bi` in the bias.
    fn row(&self, s: &Dims, bi: usize, h: usize, i: usize) -> usize {
        let hb = if self.per_head { s.heads } else { 1 };
        let qb = if self.per_query { s.nq } else { 1 };
        let bi = if self.per_batch { bi } else { 0 };
        let h = if self.per_head { h } else { 0 };
        let i = if self.per_query { i } else { 0 };
        ((bi * hb + h) * qb + i) * s.nk
    }

    fn len(&self, s: &Dims) -> usize {
        let pick = |on: bool, n: usize| if on { n } else { 1 };
        pick(self.per_batch, s.b) * pick(self.per_head, s.heads) * pick(self.per_query, s.nq) * s.nk
    }
}

/// A strided matrix view inside a slice: element `(r, c)` at `off + r · rs + c · cs`.
#[derive(Debug, Clone, Copy)]
struct View {
    off: usize,
    rs: usize,
    cs: usize,
}

impl View {
    fn rows(off: usize, rs: usize) -> Self {
        View { off, rs, cs: 1 }
    }

    /// The same elements read as the transpose.
    fn t(self) -> Self {
        View {
            off: self.off,
            rs: self.cs,
            cs: self.rs,
        }
    }

    /// Whether an `r × c` matrix through this view lies inside `len` values.
    fn fits(&self, r: usize, c: usize, len: usize) -> bool {
        r == 0 || c == 0 || self.off + (r - 1) * self.rs + (c - 1) * self.cs < len
    }
}

/// `dst = beta · lhs · rhs` (`m × k` times `k × n`), one thread, through `gemm`; `false` (and
/// nothing written) if a view would leave its slice.
#[allow(clippy::too_many_arguments)] // three views and the sizes
fn product(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dv: View,
    lhs: &[f32],
    lv: View,
    rhs: &[f32],
    rv: View,
    beta: f32,
) -> bool {
    if !(dv.fits(m, n, dst.len()) && lv.fits(m, k, lhs.len()) && rv.fits(k, n, rhs.len())) {
        return false;
    }
    if m == 0 || n == 0 {
        return true;
    }
    if k == 0 {
        for r in 0..m {
            for c in 0..n {
                dst[dv.off + r * dv.rs + c * dv.cs] = 0.0;
            }
        }
        return true;
    }
    // SAFETY: the three views fit their slices (checked above), so every element gemm reads or
    // writes lies inside them; `dst` is borrowed mutably and the inputs shared, so they do not
    // overlap.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(dv.off),
            dv.cs as isize,
            dv.rs as isize,
            false,
            lhs.as_ptr().add(lv.off),
            lv.cs as isize,
            lv.rs as isize,
            rhs.as_ptr().add(rv.off),
            rv.cs as isize,
            rv.rs as isize,
            0.0,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    true
}

/// The probabilities of head `h` of batch `bi`, `[nq, nk]`: `softmax(Q_h K_hᵀ · scale + bias)`.
fn probabilities(
    s: &Dims,
    scale: f32,
    q: &[f32],
    kv: &[f32],
    bias: Option<(&[f32], BiasDims)>,
    bi: usize,
    h: usize,
) -> Result<Vec<f32>> {
    let (hd, d) = (s.hd(), s.d);
    let mut logits = vec![0f32; s.nq * s.nk];
    let qv = View::rows(bi * s.nq * hd + h * d, hd);
    let kv_view = View::rows(bi * s.nk * 2 * hd + h * d, 2 * hd);
    if !product(
        (s.nq, s.nk, d),
        &mut logits,
        View::rows(0, s.nk),
        q,
        qv,
        kv,
        kv_view.t(),
        1.0,
    ) {
        candle_core::bail!("attention: queries or keys shorter than their shape");
    }
    let mut p = vec![0f32; s.nq * s.nk];
    for (i, (row, prow)) in logits
        .chunks_exact_mut(s.nk)
        .zip(p.chunks_exact_mut(s.nk))
        .enumerate()
    {
        // the op-built form's order: the product times the scale, then the bias
        for v in row.iter_mut() {
            *v *= scale;
        }
        if let Some((b, bd)) = bias {
            let o = bd.row(s, bi, h, i);
            for (v, &bv) in row.iter_mut().zip(&b[o..o + s.nk]) {
                *v += bv;
            }
        }
        softmax_row(row, prow);
    }
    Ok(p)
}

/// The checked sizes of `q: [b, nq, hd]` and `kv: [b, nk, 2·hd]` for `heads` heads.
fn dims_of(lq: &Layout, lkv: &Layout, heads: usize) -> Result<Dims> {
    match (lq.dims(), lkv.dims()) {
        (&[b, nq, hd], &[bk, nk, hd2])
            if b == bk && heads > 0 && hd.is_multiple_of(heads) && hd2 == 2 * hd && hd > 0 =>
        {
            Ok(Dims {
                b,
                heads,
                d: hd / heads,
                nq,
                nk,
            })
        }
        (q, kv) => candle_core::bail!(
            "attention: queries {q:?} against keys and values {kv:?} for {heads} heads"
        ),
    }
}

/// The gradients of `q`, `kv` and (where asked for) the bias, as values.
type Grads = (Vec<f32>, Vec<f32>, Option<Vec<f32>>);

/// The attention op: `q`, `kv` and, as a third input, the bias.
#[derive(Debug)]
struct AttentionOp {
    heads: usize,
    scale: f32,
    /// Attention dropout's mask `[b, heads, nq, nk]` (0 or `1 / (1 − p)`), a constant.
    drop: Option<Tensor>,
    /// Whether a backward can follow (an input is tracked): the forward then keeps each head's
    /// probabilities (before the mask) in `saved`, and the backward reads them rather than
    /// recomputing them from Q and K (the same values: the same operations).
    keep: bool,
    saved: std::sync::Mutex<Option<Vec<Vec<f32>>>>,
}

/// The `f32` values of a contiguous CPU tensor (read under its storage's lock).
fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(f32_data(cpu, layout, "attention")?),
        _ => candle_core::bail!("attention: a CPU tensor was expected"),
    }
}

impl AttentionOp {
    /// The probabilities the forward kept.
    fn saved_lock(&self) -> Result<std::sync::MutexGuard<'_, Option<Vec<Vec<f32>>>>> {
        self.saved.lock().map_err(|_| {
            candle_core::Error::Msg("attention: a kernel panicked holding its probabilities".into())
        })
    }

    /// The output `[b, nq, hd]` from the inputs' values.
    fn forward(
        &self,
        s: &Dims,
        q: &[f32],
        kv: &[f32],
        bias: Option<(&[f32], BiasDims)>,
        drop: Option<&[f32]>,
    ) -> Result<Vec<f32>> {
        let (hd, d) = (s.hd(), s.d);
        let per_head: Vec<(Vec<f32>, Option<Vec<f32>>)> = (0..s.b * s.heads)
            .into_par_iter()
            .map(|t| {
                let (bi, h) = (t / s.heads, t % s.heads);
                let mut p = probabilities(s, self.scale, q, kv, bias, bi, h)?;
                // with a mask the probabilities before it are kept; without, `p` itself below
                let masked_from = (self.keep && drop.is_some()).then(|| p.clone());
                if let Some(m) = drop {
                    let o = t * s.nq * s.nk;
                    for (v, &mv) in p.iter_mut().zip(&m[o..o + s.nq * s.nk]) {
                        *v *= mv;
                    }
                }
                let mut out = vec![0f32; s.nq * d];
                let vv = View::rows(bi * s.nk * 2 * hd + hd + h * d, 2 * hd);
                if !product(
                    (s.nq, d, s.nk),
                    &mut out,
                    View::rows(0, d),
                    &p,
                    View::rows(0, s.nk),
                    kv,
                    vv,
                    1.0,
                ) {
                    candle_core::bail!("attention: values shorter than their shape");
                }
                let kept = match (self.keep, masked_from) {
                    (true, None) => Some(p),
                    (_, k) => k,
                };
                Ok((out, kept))
            })
            .collect::<Result<_>>()?;
        let mut y = vec![0f32; s.b * s.nq * hd];
        let mut kept = Vec::with_capacity(if self.keep { per_head.len() } else { 0 });
        let per_head: Vec<Vec<f32>> = per_head
            .into_iter()
            .map(|(out, p)| {
                kept.extend(p);
                out
            })
            .collect();
        if self.keep {
            *self.saved_lock()? = Some(kept);
        }
        for (t, out) in per_head.iter().enumerate() {
            let (bi, h) = (t / s.heads, t % s.heads);
            for (i, row) in out.chunks_exact(d).enumerate() {
                let o = (bi * s.nq + i) * hd + h * d;
                y[o..o + d].copy_from_slice(row);
            }
        }
        Ok(y)
    }

    /// The gradients of `q`, `kv` and (with `want_bias`) the bias, from `dy: [b, nq, hd]`.
    fn backward(
        &self,
        s: &Dims,
        (q, kv, dy): (&[f32], &[f32], &[f32]),
        bias: Option<(&[f32], BiasDims)>,
        drop: Option<&[f32]>,
        want_bias: bool,
    ) -> Result<Grads> {
        let (hd, d, nq, nk) = (s.hd(), s.d, s.nq, s.nk);
        type Head = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);
        let guard = self.saved_lock()?;
        let saved = guard
            .as_deref()
            .filter(|ps| ps.len() == s.b * s.heads && ps.iter().all(|p| p.len() == nq * nk));
        let per_head: Vec<Head> = (0..s.b * s.heads)
            .into_par_iter()
            .map(|t| {
                let (bi, h) = (t / s.heads, t % s.heads);
                let p: std::borrow::Cow<[f32]> = match saved {
                    Some(ps) => std::borrow::Cow::Borrowed(&ps[t]),
                    None => {
                        std::borrow::Cow::Owned(probabilities(s, self.scale, q, kv, bias, bi, h)?)
                    }
                };
                let mask = drop.map(|m| &m[t * nq * nk..(t + 1) * nq * nk]);
                let pd: std::borrow::Cow<[f32]> = match mask {
                    Some(m) => {
                        std::borrow::Cow::Owned(p.iter().zip(m).map(|(&a, &b)| a * b).collect())
                    }
                    None => std::borrow::Cow::Borrowed(&p),
                };
                let dyv = View::rows(bi * nq * hd + h * d, hd);
                let kview = View::rows(bi * nk * 2 * hd + h * d, 2 * hd);
                let vview = View::rows(bi * nk * 2 * hd + hd + h * d, 2 * hd);
                let qview = View::rows(bi * nq * hd + h * d, hd);
                let short = || candle_core::bail!("attention: a gradient shorter than its shape");
                // dV = P'ᵀ dY
                let mut dv = vec![0f32; nk * d];
                if !product(
                    (nk, d, nq),
                    &mut dv,
                    View::rows(0, d),
                    &pd,
                    View::rows(0, nk).t(),
                    dy,
                    dyv,
                    1.0,
                ) {
                    return short();
                }
                // dP' = dY Vᵀ, then through the mask and the softmax
                let mut dp = vec![0f32; nq * nk];
                if !product(
                    (nq, nk, d),
                    &mut dp,
                    View::rows(0, nk),
                    dy,
                    dyv,
                    kv,
                    vview.t(),
                    1.0,
                ) {
                    return short();
                }
                if let Some(m) = mask {
                    for (g, &mv) in dp.iter_mut().zip(m) {
                        *g *= mv;
                    }
                }
                let mut ds = vec![0f32; nq * nk];
                for ((prow, grow), drow) in p
                    .chunks_exact(nk)
                    .zip(dp.chunks_exact(nk))
                    .zip(ds.chunks_exact_mut(nk))
                {
                    softmax_bwd_row(prow, grow, drow);
                }
                // dQ = dS K · scale, dK = dSᵀ Q · scale
                let mut dq = vec![0f32; nq * d];
                let mut dk = vec![0f32; nk * d];
                if !product(
                    (nq, d, nk),
                    &mut dq,
                    View::rows(0, d),
                    &ds,
                    View::rows(0, nk),
                    kv,
                    kview,
                    self.scale,
                ) || !product(
                    (nk, d, nq),
                    &mut dk,
                    View::rows(0, d),
                    &ds,
                    View::rows(0, nk).t(),
                    q,
                    qview,
                    self.scale,
                ) {
                    return short();
                }
                Ok((dq, dk, dv, ds))
            })
            .collect::<Result<_>>()?;
        let mut dq = vec![0f32; s.b * nq * hd];
        let mut dkv = vec![0f32; s.b * nk * 2 * hd];
        let mut dbias = match bias {
            Some((_, bd)) if want_bias => Some(vec![0f32; bd.len(s)]),
            _ => None,
        };
        for (t, (hq, hk, hv, hs)) in per_head.iter().enumerate() {
            let (bi, h) = (t / s.heads, t % s.heads);
            for (i, row) in hq.chunks_exact(d).enumerate() {
                let o = (bi * nq + i) * hd + h * d;
                dq[o..o + d].copy_from_slice(row);
            }
            for (j, (rk, rv)) in hk.chunks_exact(d).zip(hv.chunks_exact(d)).enumerate() {
                let o = (bi * nk + j) * 2 * hd + h * d;
                dkv[o..o + d].copy_from_slice(rk);
                dkv[o + hd..o + hd + d].copy_from_slice(rv);
            }
            if let (Some(db), Some((_, bd))) = (dbias.as_mut(), bias) {
                for (i, row) in hs.chunks_exact(nk).enumerate() {
                    let o = bd.row(s, bi, h, i);
                    for (a, &g) in db[o..o + nk].iter_mut().zip(row) {
                        *a += g;
                    }
                }
            }
        }
        Ok((dq, dkv, dbias))
    }

    fn checked_drop(&self, s: &Dims) -> Result<()> {
        if let Some(m) = &self.drop {
            if m.dims() != [s.b, s.heads, s.nq, s.nk] {
                candle_core::bail!(
                    "attention: dropout mask {:?} for [{}, {}, {}, {}]",
                    m.dims(),
                    s.b,
                    s.heads,
                    s.nq,
                    s.nk
                );
            }
        }
        Ok(())
    }

    fn run_forward(
        &self,
        (q, lq): (&[f32], &Layout),
        (kv, lkv): (&[f32], &Layout),
        bias: Option<(&[f32], &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let s = dims_of(lq, lkv, self.heads)?;
        self.checked_drop(&s)?;
        let bias = match bias {
            Some((b, lb)) => Some((b, BiasDims::of(lb.dims(), &s)?)),
            None => None,
        };
        let y = match &self.drop {
            Some(m) => with_values(m, |m| self.forward(&s, q, kv, bias, Some(m)))?,
            None => self.forward(&s, q, kv, bias, None)?,
        };
        Ok((CpuStorage::F32(y), Shape::from((s.b, s.nq, s.hd()))))
    }

    /// The gradients of `q`, `kv` and, where `bias` comes with `true`, of the bias (which the
    /// probabilities are recomputed with either way).
    fn run_backward(
        &self,
        q: &Tensor,
        kv: &Tensor,
        bias: Option<(&Tensor, bool)>,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor, Option<Tensor>)> {
        let s = dims_of(q.layout(), kv.layout(), self.heads)?;
        let grads = with_values(q, |qd| {
            with_values(kv, |kvd| {
                with_values(grad, |gd| {
                    let inputs = (qd, kvd, gd);
                    let want = bias.is_some_and(|(_, w)| w);
                    let run = |bias: Option<(&[f32], BiasDims)>| match &self.drop {
                        Some(m) => {
                            with_values(m, |m| self.backward(&s, inputs, bias, Some(m), want))
                        }
                        None => self.backward(&s, inputs, bias, None, want),
                    };
                    match bias {
                        Some((b, _)) => {
                            let bd = BiasDims::of(b.dims(), &s)?;
                            with_values(b, |bv| run(Some((bv, bd))))
                        }
                        None => run(None),
                    }
                })
            })
        })?;
        let (dq, dkv, dbias) = grads;
        let dev = Device::Cpu;
        let dq = Tensor::from_vec(dq, q.shape(), &dev)?;
        let dkv = Tensor::from_vec(dkv, kv.shape(), &dev)?;
        let dbias = match (dbias, bias) {
            (Some(g), Some((b, _))) => Some(Tensor::from_vec(g, b.shape(), &dev)?),
            _ => None,
        };
        Ok((dq, dkv, dbias))
    }
}

impl CustomOp2 for AttentionOp {
    fn name(&self) -> &'static str {
        "attention"
    }

    fn cpu_fwd(
        &self,
        sq: &CpuStorage,
        lq: &Layout,
        skv: &CpuStorage,
        lkv: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let q = f32_data(sq, lq, "attention")?;
        let kv = f32_data(skv, lkv, "attention")?;
        self.run_forward((q, lq), (kv, lkv), None)
    }

    fn bwd(
        &self,
        q: &Tensor,
        kv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dq, dkv, _) = self.run_backward(q, kv, None, grad)?;
        Ok((Some(dq), Some(dkv)))
    }
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "attention-bias"
    }

    fn cpu_fwd(
        &self,
        sq: &CpuStorage,
        lq: &Layout,
        skv: &CpuStorage,
        lkv: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let q = f32_data(sq, lq, "attention")?;
        let kv = f32_data(skv, lkv, "attention")?;
        let b = f32_data(sb, lb, "attention")?;
        self.run_forward((q, lq), (kv, lkv), Some((b, lb)))
    }

    fn bwd(
        &self,
        q: &Tensor,
        kv: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // a constant bias (a key mask) needs no gradient
        let tracked = bias.track_op();
        let (dq, dkv, dbias) = self.run_backward(q, kv, Some((bias, tracked)), grad)?;
        Ok((Some(dq), Some(dkv), dbias))
    }
}

/// Multi-head attention `softmax(Q Kᵀ · scale + bias) V` with its gradients, for `q: [b, nq,
/// heads · d]`, `kv: [b, nk, 2 · heads · d]` (each key row, then its value row), `bias`
/// additive and broadcastable to `[b, heads, nq, nk]` (each of its first three dimensions 1 or
/// full), and `drop` attention dropout's mask `[b, heads, nq, nk]`: the fused op on the CPU for
/// `f32`; `None` where it does not apply (another dtype or device), for the caller's own ops.
/// Returns `[b, nq, heads · d]`.
pub fn attention(
    q: &Tensor,
    kv: &Tensor,
    bias: Option<&Tensor>,
    drop: Option<Tensor>,
    heads: usize,
    scale: f32,
) -> Result<Option<Tensor>> {
    let fits = super::fused;
    if !(fits(q) && fits(kv) && bias.is_none_or(fits) && drop.as_ref().is_none_or(fits)) {
        return Ok(None);
    }
    let drop = match drop {
        Some(m) => Some(m.contiguous()?),
        None => None,
    };
    let keep = q.track_op() || kv.track_op() || bias.is_some_and(|b| b.track_op());
    let op = AttentionOp {
        heads,
        scale,
        drop,
        keep,
        saved: std::sync::Mutex::new(None),
    };
    let (q, kv) = (q.contiguous()?, kv.contiguous()?);
    Ok(Some(match bias {
        Some(b) => {
            let b = if b.rank() == 4 {
                b.contiguous()?
            } else {
                // a lower-rank bias broadcasts from the right, as `broadcast_add` does
                let mut dims = vec![1usize; 4usize.saturating_sub(b.rank())];
                dims.extend_from_slice(b.dims());
                b.contiguous()?.reshape(dims)?
            };
            q.apply_op3(&kv, &b, op)?
        }
        None => q.apply_op2(&kv, op)?,
    }))
}

#[cfg(test)]
mod tests {
    use super::super::{assert_finite_differences, max_abs_diff, softmax_last_dim_ops};
    use super::*;
    use candle_core::{Var, D};

    /// Deterministic values in about [−1, 1].
    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let x = (i as u32)
                    .wrapping_mul(2_654_435_761)
                    .wrapping_add(seed * 97);
                (x % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// The op-built attention the kernel replaces (`nn::Attention`'s form before it).
    fn reference(
        q: &Tensor,
        kv: &Tensor,
        bias: Option<&Tensor>,
        drop: Option<&Tensor>,
        heads: usize,
        scale: f64,
    ) -> Tensor {
        let (b, nq, hd) = q.dims3().unwrap();
        let nk = kv.dim(1).unwrap();
        let d = hd / heads;
        let split = |x: &Tensor, n: usize| {
            x.reshape((b, n, heads, d))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let (qh, kh, vh) = (
            split(q, nq),
            split(&kv.narrow(D::Minus1, 0, hd).unwrap(), nk),
            split(&kv.narrow(D::Minus1, hd, hd).unwrap(), nk),
        );
        let mut logits = (qh.matmul(&kh.t().unwrap()).unwrap() * scale).unwrap();
        if let Some(bias) = bias {
            logits = logits.broadcast_add(bias).unwrap();
        }
        let mut att = softmax_last_dim_ops(&logits).unwrap();
        if let Some(m) = drop {
            att = att.mul(m).unwrap();
        }
        att.matmul(&vh)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, nq, hd))
            .unwrap()
    }

    struct Case {
        b: usize,
        heads: usize,
        d: usize,
        nq: usize,
        nk: usize,
        bias: Option<[usize; 4]>,
        bias_tracked: bool,
        drop: bool,
    }

    fn check(c: Case) {
        let dev = Device::Cpu;
        let hd = c.heads * c.d;
        let q = Var::from_vec(values(c.b * c.nq * hd, 1), (c.b, c.nq, hd), &dev).unwrap();
        let kv = Var::from_vec(values(c.b * c.nk * 2 * hd, 2), (c.b, c.nk, 2 * hd), &dev).unwrap();
        let bias = c.bias.map(|dims| {
            let n = dims.iter().product();
            let vals: Vec<f32> = values(n, 3).iter().map(|v| v * 2.0).collect();
            Var::from_vec(vals, dims.to_vec(), &dev).unwrap()
        });
        let bias_t = bias.as_ref().map(|v| {
            if c.bias_tracked {
                v.as_tensor().clone()
            } else {
                v.as_tensor().detach()
            }
        });
        let drop = c.drop.then(|| {
            let n = c.b * c.heads * c.nq * c.nk;
            let m: Vec<f32> = values(n, 4)
                .iter()
                .map(|&v| if v < -0.6 { 0.0 } else { 1.25 })
                .collect();
            Tensor::from_vec(m, (c.b, c.heads, c.nq, c.nk), &dev).unwrap()
        });
        let scale = 1.0 / (c.d as f64).sqrt();
        let w = Tensor::from_vec(values(c.b * c.nq * hd, 5), (c.b, c.nq, hd), &dev).unwrap();
        let y = attention(
            q.as_tensor(),
            kv.as_tensor(),
            bias_t.as_ref(),
            drop.clone(),
            c.heads,
            scale as f32,
        )
        .unwrap()
        .expect("the fused kernel applies on the CPU");
        let r = reference(
            q.as_tensor(),
            kv.as_tensor(),
            bias_t.as_ref(),
            drop.as_ref(),
            c.heads,
            scale,
        );
        assert_eq!(y.dims(), r.dims());
        assert!(
            max_abs_diff(&y, &r) < 1e-6,
            "values differ by {}",
            max_abs_diff(&y, &r)
        );
        let gy = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gr = (r * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [("q", &q), ("kv", &kv)] {
            let (a, b) = (gy.get(v).unwrap(), gr.get(v).unwrap());
            assert!(
                max_abs_diff(a, b) < 1e-5,
                "{name}'s gradient differs by {} (b {}, heads {}, nq {}, nk {}, bias {:?}, drop {})",
                max_abs_diff(a, b),
                c.b,
                c.heads,
                c.nq,
                c.nk,
                c.bias,
                c.drop
            );
        }
        if let Some(bv) = &bias {
            match (gy.get(bv), gr.get(bv)) {
                (Some(a), Some(b)) => {
                    assert!(c.bias_tracked);
                    assert_eq!(a.dims(), bv.dims());
                    assert!(
                        max_abs_diff(a, b) < 1e-5,
                        "the bias's gradient differs by {}",
                        max_abs_diff(a, b)
                    );
                }
                (None, None) => assert!(!c.bias_tracked),
                (a, b) => panic!(
                    "bias gradient: kernel {:?}, reference {:?}",
                    a.is_some(),
                    b.is_some()
                ),
            }
        }
    }

    /// The backward from the probabilities the forward kept gives the bits of the backward that
    /// recomputes them from Q and K, with a bias and a dropout mask.
    #[test]
    fn the_kept_probabilities_give_the_recomputed_backwards_bits() {
        let s = Dims {
            b: 2,
            heads: 3,
            d: 4,
            nq: 5,
            nk: 7,
        };
        let hd = s.hd();
        let q = values(s.b * s.nq * hd, 1);
        let kv = values(s.b * s.nk * 2 * hd, 2);
        let dy = values(s.b * s.nq * hd, 5);
        let b = values(s.b * s.nk, 3);
        let bd = BiasDims::of(&[s.b, 1, 1, s.nk], &s).unwrap();
        let m: Vec<f32> = values(s.b * s.heads * s.nq * s.nk, 4)
            .iter()
            .map(|&v| if v < -0.6 { 0.0 } else { 1.25 })
            .collect();
        let op = |keep| AttentionOp {
            heads: s.heads,
            scale: 0.5,
            drop: None,
            keep,
            saved: std::sync::Mutex::new(None),
        };
        let (kept, fresh) = (op(true), op(false));
        let y = kept.forward(&s, &q, &kv, Some((&b, bd)), Some(&m)).unwrap();
        assert_eq!(
            y,
            fresh
                .forward(&s, &q, &kv, Some((&b, bd)), Some(&m))
                .unwrap()
        );
        let saved = kept.saved.lock().unwrap().as_ref().map(|p| p.len());
        assert_eq!(saved, Some(s.b * s.heads), "the forward kept every head's");
        assert!(fresh.saved.lock().unwrap().is_none());
        let inputs = (&q[..], &kv[..], &dy[..]);
        let a = kept
            .backward(&s, inputs, Some((&b, bd)), Some(&m), true)
            .unwrap();
        let r = fresh
            .backward(&s, inputs, Some((&b, bd)), Some(&m), true)
            .unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.0), bits(&r.0), "dq");
        assert_eq!(bits(&a.1), bits(&r.1), "dkv");
        assert_eq!(
            bits(a.2.as_deref().unwrap()),
            bits(r.2.as_deref().unwrap()),
            "dbias"
        );
    }

    #[test]
    fn attention_matches_the_op_built_form_with_its_gradients() {
        let base = |bias, tracked, drop| Case {
            b: 1,
            heads: 4,
            d: 8,
            nq: 7,
            nk: 11,
            bias,
            bias_tracked: tracked,
            drop,
        };
        check(base(None, false, false));
        // a key mask (a constant), a graph bias over queries and keys (with its gradient), a
        // bias per head, and dropout
        check(base(Some([1, 1, 1, 11]), false, false));
        check(base(Some([1, 1, 7, 11]), true, false));
        check(base(Some([1, 4, 7, 11]), true, true));
        check(base(None, false, true));
        // a batch of two, the bias per batch and broadcast over queries
        check(Case {
            b: 2,
            heads: 3,
            d: 5,
            nq: 4,
            nk: 6,
            bias: Some([2, 1, 1, 6]),
            bias_tracked: true,
            drop: true,
        });
        // one query, one key
        check(Case {
            b: 1,
            heads: 2,
            d: 3,
            nq: 1,
            nk: 1,
            bias: Some([1, 1, 1, 1]),
            bias_tracked: true,
            drop: false,
        });
    }

    #[test]
    fn attention_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let (heads, d, nq, nk) = (4, 8, 7, 11);
        let hd = heads * d;
        let q0 = values(nq * hd, 7);
        let kv0 = values(nk * 2 * hd, 8);
        let b0 = values(nq * nk, 9);
        let w = Tensor::from_vec(values(nq * hd, 10), (1, nq, hd), &dev).unwrap();
        let loss = |q: &Tensor, kv: &Tensor, b: &Tensor| {
            let y = attention(q, kv, Some(b), None, heads, 0.7)
                .unwrap()
                .unwrap();
            (y * &w).unwrap().sum_all().unwrap()
        };
        let t = |v: &[f32], dims: &[usize]| Tensor::from_vec(v.to_vec(), dims, &dev).unwrap();
        let (qd, kvd, bd) = ([1, nq, hd], [1, nk, 2 * hd], [1, 1, nq, nk]);
        let q = Var::from_vec(q0.clone(), &qd[..], &dev).unwrap();
        let kv = Var::from_vec(kv0.clone(), &kvd[..], &dev).unwrap();
        let b = Var::from_vec(b0.clone(), &bd[..], &dev).unwrap();
        let g = loss(q.as_tensor(), kv.as_tensor(), b.as_tensor())
            .backward()
            .unwrap();
        let flat =
            |v: &Var| -> Vec<f32> { g.get(v).unwrap().flatten_all().unwrap().to_vec1().unwrap() };
        let value = |x: Tensor| -> f32 { x.to_scalar().unwrap() };
        assert_finite_differences(
            &q0,
            1e-2,
            1e-2,
            |x| value(loss(&t(x, &qd), &t(&kv0, &kvd), &t(&b0, &bd))),
            &flat(&q),
        );
        assert_finite_differences(
            &kv0,
            1e-2,
            1e-2,
            |x| value(loss(&t(&q0, &qd), &t(x, &kvd), &t(&b0, &bd))),
            &flat(&kv),
        );
        assert_finite_differences(
            &b0,
            1e-2,
            1e-2,
            |x| value(loss(&t(&q0, &qd), &t(&kv0, &kvd), &t(x, &bd))),
            &flat(&b),
        );
    }

    #[test]
    fn attention_refuses_shapes_that_do_not_fit() {
        let dev = Device::Cpu;
        let q = Tensor::zeros((1, 3, 8), candle_core::DType::F32, &dev).unwrap();
        let kv = Tensor::zeros((1, 5, 12), candle_core::DType::F32, &dev).unwrap();
        let e = attention(&q, &kv, None, None, 2, 1.0).unwrap_err();
        assert!(e.to_string().contains("keys and values"), "{e}");
        let kv = Tensor::zeros((1, 5, 16), candle_core::DType::F32, &dev).unwrap();
        let bias = Tensor::zeros((1, 2, 3, 4), candle_core::DType::F32, &dev).unwrap();
        let e = attention(&q, &kv, Some(&bias), None, 2, 1.0).unwrap_err();
        assert!(e.to_string().contains("does not broadcast"), "{e}");
        let drop = Tensor::ones((1, 2, 3, 4), candle_core::DType::F32, &dev).unwrap();
        let e = attention(&q, &kv, None, Some(drop), 2, 1.0).unwrap_err();
        assert!(e.to_string().contains("dropout mask"), "{e}");
    }
}
