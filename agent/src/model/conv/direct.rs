//! A direct convolution over NHWC maps (issue 17 item 3): each output tile of [`PIXELS`] pixels
//! by [`LANES`] output channels sums its window's taps straight from the (zero-padded) input,
//! with no unfolded copy of it.
//!
//! For a fixed kernel row `ky`, an output pixel's taps `(kx, c)` are `k·cin` consecutive values
//! of one padded input line, and the packed weight holds the same `k·cin` taps for 16 output
//! channels contiguously, so the tile's inner loop is `gemm`'s: two vector loads of weights and
//! one broadcast per pixel for twelve fused multiply-adds. The unfolded matrix of
//! [`Im2col`](super::Im2col) (nine times a 3×3 convolution's input, written, then read again
//! by `gemm`'s packing) is not made. Each output value is one sum in the fixed (row, column,
//! channel) tap order, the bias added after it, so a value does not depend on how the tiles are
//! split over threads.
//!
//! AVX2 with FMA only (chosen at run time, [`available`]); elsewhere the caller keeps the
//! im2col form.

use rayon::prelude::*;

/// Output channels per tile: two AVX vectors.
pub(super) const LANES: usize = 16;
/// Output pixels per tile.
const PIXELS: usize = 6;

/// Whether this CPU runs the kernel (x86-64 with AVX2 and FMA).
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The sizes of one convolution: `n` images of `hp × wp × cin` padded input (the padding
/// already in it), a `k×k` window of stride `s`, `ho × wo × cout` outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Geometry {
    pub n: usize,
    pub hp: usize,
    pub wp: usize,
    pub cin: usize,
    pub k: usize,
    pub s: usize,
    pub ho: usize,
    pub wo: usize,
    pub cout: usize,
}

impl Geometry {
    /// Whether every window lies inside the padded input and the output channels fill whole
    /// tiles.
    fn fits(&self, xp: usize, wpk: usize, bias: usize) -> bool {
        let g = self;
        g.k > 0
            && g.s > 0
            && g.cin > 0
            && g.cout > 0
            && g.cout.is_multiple_of(LANES)
            && g.ho > 0
            && g.wo > 0
            && (g.ho - 1) * g.s + g.k <= g.hp
            && (g.wo - 1) * g.s + g.k <= g.wp
            && xp == g.n * g.hp * g.wp * g.cin
            && wpk == g.cout / LANES * g.k * g.k * g.cin
            && bias == g.cout
    }
}

/// One tap's weights for a block of [`LANES`] output channels, aligned so that the kernel's
/// two vector loads of it are aligned loads.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(64))]
pub(super) struct Tap(pub [f32; LANES]);

/// `[cout, cin, k, k]` → `[cout / 16][ky][kx·cin + c]` taps of 16 weights: for each block of
/// [`LANES`] output channels, its taps in (row, column, channel) order. Empty where `cout` is
/// not a multiple of 16 or `w` is not `cout·cin·k·k` values ([`forward`] then refuses it).
pub(super) fn pack_weight(w: &[f32], cout: usize, cin: usize, k: usize) -> Vec<Tap> {
    let taps = k * k;
    if !cout.is_multiple_of(LANES) || cin * taps == 0 || w.len() != cout * cin * taps {
        return Vec::new();
    }
    let mut out = vec![Tap([0f32; LANES]); cout / LANES * taps * cin];
    // one block of output channels per task
    out.par_chunks_mut(taps * cin)
        .enumerate()
        .for_each(|(b, blk)| {
            for l in 0..LANES {
                let row = &w[(b * LANES + l) * cin * taps..][..cin * taps];
                for (c, wc) in row.chunks_exact(taps).enumerate() {
                    for (t, &v) in wc.iter().enumerate() {
                        blk[t * cin + c].0[l] = v;
                    }
                }
            }
        });
    out
}

/// A pointer the tiles of one output share; each task writes disjoint elements.
#[derive(Clone, Copy)]
struct Out(*mut f32);
// SAFETY: the tasks write disjoint (pixel, channel-block) regions of one live allocation
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

impl Out {
    /// The pointer `i` values in (a method, so that a closure captures the whole `Out`).
    ///
    /// # Safety
    /// `i` must lie inside the allocation.
    unsafe fn at(self, i: usize) -> *mut f32 {
        // SAFETY: the caller's contract
        unsafe { self.0.add(i) }
    }
}

/// `[n·ho·wo, cout]`: the convolution of the padded NHWC input `xp` with the packed weight
/// `wpk` ([`pack_weight`]), plus `bias`, and with `relu` its `max(·, 0)`. `None` where the sizes
/// do not fit (the caller checks them first) or the CPU lacks the kernel.
pub(super) fn forward(
    xp: &[f32],
    g: Geometry,
    wpk: &[Tap],
    bias: &[f32],
    relu: bool,
) -> Option<Vec<f32>> {
    if !available() || !g.fits(xp.len(), wpk.len(), bias.len()) {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let pixels = g.n * g.ho * g.wo;
        let blocks = g.cout / LANES;
        let groups = pixels.div_ceil(PIXELS);
        // about four tasks a thread: blocks of output channels first (each task reads its
        // block's weights once), then runs of pixel groups (the values do not depend on it)
        let chunks = (4 * rayon::current_num_threads() / blocks).clamp(1, groups);
        let per = groups.div_ceil(chunks);
        let len = pixels * g.cout;
        let mut y: Vec<f32> = Vec::with_capacity(len);
        let out = Out(y.as_mut_ptr());
        let block_len = g.k * g.k * g.cin;
        (0..blocks * chunks).into_par_iter().for_each(|task| {
            let (b, chunk) = (task / chunks, task % chunks);
            let wblk = &wpk[b * block_len..][..block_len];
            let bblk = &bias[b * LANES..][..LANES];
            let mut spare = [0f32; LANES];
            for group in chunk * per..((chunk + 1) * per).min(groups) {
                let p0 = group * PIXELS;
                let q = PIXELS.min(pixels - p0);
                // a short last tile repeats its first pixel's window into a spare output
                let mut src = [xp.as_ptr(); PIXELS];
                let mut dst = [spare.as_mut_ptr(); PIXELS];
                for i in 0..q {
                    let p = p0 + i;
                    let (img, oy, ox) = (p / (g.ho * g.wo), (p / g.wo) % g.ho, p % g.wo);
                    // SAFETY: the window's first tap is inside xp (`fits`: every window is)
                    src[i] = unsafe {
                        xp.as_ptr()
                            .add(((img * g.hp + oy * g.s) * g.wp + ox * g.s) * g.cin)
                    };
                    // SAFETY: p < pixels and the block's 16 channels < cout: inside y's capacity
                    dst[i] = unsafe { out.at(p * g.cout + b * LANES) };
                }
                for i in q..PIXELS {
                    src[i] = src[0];
                }
                let rs = g.wp * g.cin;
                let kc = g.k * g.cin;
                // SAFETY: AVX2 and FMA are present (`available`); each of the q pixels reads
                // `k` rows of `kc` values from its window's start, `rs` apart, all inside xp
                // (`fits`); the weight block holds k·kc taps, the bias 16 values; each pixel
                // writes 16 values of its own row of y, in a block no other task writes
                unsafe { avx2::tile(&src, &dst, rs, g.k, kc, wblk, bblk, relu) };
            }
        });
        // SAFETY: the tasks cover every (pixel group, channel block) pair once, and each tile
        // wrote its pixels' 16 channels of the block: all `len` values
        unsafe { y.set_len(len) };
        Some(y)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = relu;
        None
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Tap, PIXELS};

    /// One tile: [`PIXELS`] pixels (window starts `src`, outputs `dst`) by 16 output channels,
    /// its twelve accumulators named (in registers at the crate's `opt-level`, where an array of
    /// them was kept on the stack).
    ///
    /// # Safety
    /// AVX2 and FMA must be present; for each pixel, `src[i] + ky·rs + j` must be readable for
    /// `ky < k`, `j < kc`, and `dst[i]` writable for 16 values; `w` holds `k·kc` taps and `b`
    /// 16 values.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn tile(
        src: &[*const f32; PIXELS],
        dst: &[*mut f32; PIXELS],
        rs: usize,
        k: usize,
        kc: usize,
        w: &[Tap],
        b: &[f32],
        relu: bool,
    ) {
        // SAFETY: the caller's contract (above). The pointers advance by `wrapping_add` and
        // the loads take raw pointers, so that this crate's debug checks (`ptr::add`'s
        // precondition, a dereference's alignment) stay out of the inner loop; every address
        // read is inside the caller's slices
        unsafe {
            let z = _mm256_setzero_ps();
            let (mut l0, mut l1, mut l2, mut l3, mut l4, mut l5) = (z, z, z, z, z, z);
            let (mut h0, mut h1, mut h2, mut h3, mut h4, mut h5) = (z, z, z, z, z, z);
            let w = w.as_ptr();
            for ky in 0..k {
                let off = ky * rs;
                let mut wp = w.wrapping_add(ky * kc);
                let [p0, p1, p2, p3, p4, p5] = src.map(|p| p.wrapping_add(off));
                for j in 0..kc {
                    // aligned loads: a `Tap` is 64-byte aligned
                    let w0 = _mm256_load_ps(wp.cast::<f32>());
                    let w1 = _mm256_load_ps(wp.cast::<f32>().wrapping_add(8));
                    macro_rules! tap {
                        ($p:ident, $lo:ident, $hi:ident) => {
                            let v = _mm256_broadcastss_ps(_mm_load_ss($p.wrapping_add(j)));
                            $lo = _mm256_fmadd_ps(v, w0, $lo);
                            $hi = _mm256_fmadd_ps(v, w1, $hi);
                        };
                    }
                    tap!(p0, l0, h0);
                    tap!(p1, l1, h1);
                    tap!(p2, l2, h2);
                    tap!(p3, l3, h3);
                    tap!(p4, l4, h4);
                    tap!(p5, l5, h5);
                    wp = wp.wrapping_add(1);
                }
            }
            let (b0, b1) = (
                _mm256_loadu_ps(b.as_ptr()),
                _mm256_loadu_ps(b.as_ptr().wrapping_add(8)),
            );
            let sums = [(l0, h0), (l1, h1), (l2, h2), (l3, h3), (l4, h4), (l5, h5)];
            for (&d, (lo, hi)) in dst.iter().zip(sums) {
                let (mut y0, mut y1) = (_mm256_add_ps(lo, b0), _mm256_add_ps(hi, b1));
                if relu {
                    // max(y, 0) gives 0 for a NaN y, as candle's relu does
                    y0 = _mm256_max_ps(y0, z);
                    y1 = _mm256_max_ps(y1, z);
                }
                _mm256_storeu_ps(d, y0);
                _mm256_storeu_ps(d.wrapping_add(8), y1);
            }
        }
    }
}
