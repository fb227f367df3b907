//! Per-call times of the text encoder's forward (MiniLM-L6's sizes, fresh weights) over one
//! instruction of `L` random WordPiece ids: median and 10th percentile of `N` calls, for a
//! profile of the text row of `bench-model` (docs/PERFORMANCE.md, session 27). The allocator and
//! candle's element-wise threads are set as `stbooster`'s `main` sets them.
//!
//!     cargo run --example text_encoder_bench -- [N] [L]     # N = 300, L = 83 by default

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use stbooster::model::encoders::text::{BertConfig, TextEncoder};

/// The median and the 10th percentile of `v`, ms.
fn summary(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[v.len() / 10])
}

fn arg(i: usize, default: usize) -> anyhow::Result<usize> {
    match std::env::args().nth(i) {
        Some(s) => s
            .parse()
            .map_err(|e| anyhow::anyhow!("argument {i} = {s:?}: {e}")),
        None => Ok(default),
    }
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
    let n = arg(1, 300)?.max(3);
    let l = arg(2, 83)?.max(1);
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let cfg = BertConfig::minilm_l6();
    let enc = TextEncoder::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg)?;
    let ids: Vec<u32> = (0..l as u32).map(|i| (i * 7919 + 101) % 30000).collect();
    let ids = Tensor::from_vec(ids, (1, l), &dev)?;
    let mask = Tensor::ones((1, l), DType::F32, &dev)?;
    let mut t = Vec::with_capacity(n);
    for _ in 0..n {
        let start = Instant::now();
        let y = enc.forward(&ids, None, &mask)?;
        y.sum_all()?.to_scalar::<f32>()?;
        t.push(start.elapsed().as_secs_f64() * 1e3);
    }
    let (med, p10) = summary(t);
    println!("text encoder, one instruction of {l} ids: forward median {med:.3} ms (p10 {p10:.3})");
    Ok(())
}
