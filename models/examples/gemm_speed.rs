//! GFLOP/s of the host product against matrixmultiply on g_loc's and the LSTM's shapes (the
//! sizes of one batch part), one thread, by hand: the evidence for `host_gemm`'s own kernel.
use std::time::Instant;

use xslider_models::host_gemm::gemm;

fn main() {
    // (m, k, n, A's strides, what); B is row major.
    for &(m, k, n, strides, label) in &[
        (
            12800usize,
            192usize,
            64usize,
            (64, 1),
            "conv2 forward, overlapping rows",
        ),
        (
            192,
            12800,
            64,
            (1, 192),
            "conv2 weight gradient, A transposed",
        ),
        (16, 128, 512, (128, 1), "LSTM recurrence, one step"),
        (1600, 128, 512, (128, 1), "LSTM input projection"),
        (
            512,
            1600,
            128,
            (1, 512),
            "LSTM weight gradient, A transposed",
        ),
    ] {
        let a_len = (m - 1) * strides.0 + (k - 1) * strides.1 + 1;
        let a: Vec<f32> = (0..a_len).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        let reps = (3e9 / (2.0 * (m * k * n) as f64)).max(1.0) as usize;
        let flop = 2.0 * (m * k * n * reps) as f64;
        let t = Instant::now();
        for _ in 0..reps {
            gemm(m, k, n, &a, strides, &b, (n, 1), 0.0, &mut c);
        }
        let ours = flop / t.elapsed().as_secs_f64() / 1e9;
        let t = Instant::now();
        for _ in 0..reps {
            // SAFETY: the strides stay inside `a`, `b` and `c`, which do not alias.
            unsafe {
                matrixmultiply::sgemm(
                    m,
                    k,
                    n,
                    1.0,
                    a.as_ptr(),
                    strides.0 as isize,
                    strides.1 as isize,
                    b.as_ptr(),
                    n as isize,
                    1,
                    0.0,
                    c.as_mut_ptr(),
                    n as isize,
                    1,
                )
            };
        }
        let theirs = flop / t.elapsed().as_secs_f64() / 1e9;
        println!("{label}: ours {ours:.0} GFLOP/s, matrixmultiply {theirs:.0} GFLOP/s");
    }
}
