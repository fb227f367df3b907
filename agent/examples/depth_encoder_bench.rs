//! Per-call times of the depth encoder (default config, fresh weights) over 12 random 128²
//! views: the forward alone and forward + backward, medians and 10th percentiles of `N` calls
//! (docs/PERFORMANCE.md, session 24). The allocator and candle's
//! element-wise threads are set as `stbooster`'s `main` sets them.
//!
//!     cargo run --example depth_encoder_bench -- [N] [--forward]     # N = 300 by default
//!
//! `--forward` times the forward alone (for a profile of it).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use stbooster::model::encoders::depth::DepthEncoder;

/// The median and the 10th percentile of `v`, ms.
fn summary(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[v.len() / 10])
}

fn main() -> anyhow::Result<()> {
    // SAFETY: mallopt only changes the allocator's parameters; called before any thread starts
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
    // and candle's element-wise maps on the calling thread, as `main` runs them
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    let n: usize = match std::env::args().nth(1) {
        Some(s) => s.parse().map_err(|e| anyhow::anyhow!("N = {s:?}: {e}"))?,
        None => 300,
    };
    let n = n.max(3);
    let forward_only = std::env::args().any(|a| a == "--forward");
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let enc = DepthEncoder::new(
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
        &Default::default(),
    )?;
    let depth = Tensor::rand(0f32, 10.0, (12, 128, 128), &dev)?;
    let mut forward = Vec::with_capacity(n);
    for _ in 0..n {
        let t = Instant::now();
        let f = enc.encode_metres(&depth)?;
        f.global.sum_all()?.to_scalar::<f32>()?;
        forward.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mut both = Vec::with_capacity(n / 3);
    for _ in 0..if forward_only { 3 } else { n / 3 } {
        let t = Instant::now();
        let f = enc.encode_metres(&depth)?;
        let loss = (f.global.sqr()?.sum_all()? + f.map.sum_all()?)?;
        loss.backward()?;
        both.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (fm, f10) = summary(forward);
    let (bm, b10) = summary(both);
    println!(
        "depth encoder, 12 views 128²: forward median {fm:.3} ms (p10 {f10:.3}); \
         forward + backward median {bm:.3} ms (p10 {b10:.3})"
    );
    Ok(())
}
