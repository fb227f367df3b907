//! `x · wᵀ` (x: m × k, w: n × k, both row-major, as `kernels::linear` computes it) through the
//! `gemm` crate (on a rayon pool of T threads, as candle calls it) and through Debian's
//! OpenBLAS `cblas_sgemm` (T threads), at the shapes of the model's products: the decision's
//! and text layers' linear maps, a batch of 8 decisions, and the depth encoder's convolutions as
//! im2col products. Prints a markdown table of the best of 5 timings of each and the largest
//! difference between the two results.
//!
//! usage: blas_bench [T]   (default 2)

use std::time::Instant;

#[link(name = "openblas")]
extern "C" {
    #[allow(clippy::too_many_arguments)]
    fn cblas_sgemm(
        order: i32,
        trans_a: i32,
        trans_b: i32,
        m: i32,
        n: i32,
        k: i32,
        alpha: f32,
        a: *const f32,
        lda: i32,
        b: *const f32,
        ldb: i32,
        beta: f32,
        c: *mut f32,
        ldc: i32,
    );
    fn openblas_set_num_threads(n: i32);
}

const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;

/// The call `kernels::product_xwt` makes.
fn with_gemm(
    x: &[f32],
    w: &[f32],
    d: &mut [f32],
    (m, n, k): (usize, usize, usize),
    threads: usize,
) {
    assert!(x.len() >= m * k && w.len() >= n * k && d.len() >= m * n);
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the three slices hold the m·k, n·k and m·n values the strides address (checked)
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            d.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

fn with_openblas(x: &[f32], w: &[f32], d: &mut [f32], (m, n, k): (usize, usize, usize)) {
    assert!(x.len() >= m * k && w.len() >= n * k && d.len() >= m * n);
    // SAFETY: as above; row-major x (lda k), wᵀ read from row-major w (ldb k), d (ldc n)
    unsafe {
        cblas_sgemm(
            ROW_MAJOR,
            NO_TRANS,
            TRANS,
            m as i32,
            n as i32,
            k as i32,
            1.0,
            x.as_ptr(),
            k as i32,
            w.as_ptr(),
            k as i32,
            0.0,
            d.as_mut_ptr(),
            n as i32,
        );
    }
}

/// Best of 5 rounds, each the mean over at least 50 ms of calls, in µs.
fn best_us(mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    (0..5)
        .map(|_| {
            let t = Instant::now();
            let mut calls = 0u32;
            while t.elapsed().as_secs_f64() < 0.05 {
                f();
                calls += 1;
            }
            t.elapsed().as_secs_f64() / f64::from(calls)
        })
        .fold(f64::MAX, f64::min)
        * 1e6
}

fn main() {
    let threads: usize = match std::env::args().nth(1).map(|s| s.parse()) {
        None => 2,
        Some(Ok(t)) if t > 0 => t,
        Some(_) => {
            eprintln!("usage: blas_bench [THREADS > 0]");
            std::process::exit(2);
        }
    };
    // SAFETY: a plain setter of OpenBLAS's thread count
    unsafe { openblas_set_num_threads(threads as i32) };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a rayon pool");
    let shapes = [
        ("decision, 7 nodes, 384 → 384", (7, 384, 384)),
        ("decision, 121 cells, 384 → 384", (121, 384, 384)),
        ("decision, 121 cells, FFN in", (121, 1536, 384)),
        ("decision, 121 cells, FFN out", (121, 384, 1536)),
        ("text layer, 112 tokens", (112, 384, 384)),
        ("8 decisions batched, 384 → 384", (968, 384, 384)),
        ("8 decisions batched, FFN in", (968, 1536, 384)),
        ("depth block 1, conv1 (im2col)", (3072, 32, 144)),
        ("depth block 1, conv2", (3072, 32, 288)),
        ("depth block 2, conv1", (768, 64, 288)),
        ("depth block 2, conv2", (768, 64, 576)),
        ("depth block 3, conv1", (192, 128, 576)),
        ("depth block 3, conv2", (192, 128, 1152)),
    ];
    println!("{threads} thread(s)\n");
    println!("| product | m × n × k | gemm µs | OpenBLAS µs | gemm ÷ OpenBLAS | max difference |");
    println!("| --- | --- | ---: | ---: | ---: | ---: |");
    for (name, (m, n, k)) in shapes {
        let x: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i * 104_729) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let (mut a, mut b) = (vec![0f32; m * n], vec![0f32; m * n]);
        let tg = pool.install(|| best_us(|| with_gemm(&x, &w, &mut a, (m, n, k), threads)));
        let tb = best_us(|| with_openblas(&x, &w, &mut b, (m, n, k)));
        let diff = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max);
        println!(
            "| {name} | {m} × {n} × {k} | {tg:.1} | {tb:.1} | {:.2} | {diff:.1e} |",
            tg / tb
        );
    }
}
