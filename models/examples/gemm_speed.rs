//! GFLOP/s of the host product on g_loc's and the LSTM's shapes, one thread (by hand).
use std::time::Instant;

use xslider_models::host_gemm::gemm;

fn main() {
    for &(m, k, n, label) in &[
        (11200usize, 192usize, 64usize, "conv2 fwd (quarter batch)"),
        (192, 11200, 64, "conv2 dW (tn)"),
        (16, 128, 512, "lstm recurrence"),
        (1600, 128, 512, "lstm input proj"),
    ] {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        let strides_a = if label.contains("tn") { (1, m) } else { (k, 1) };
        let reps = (2e9 / (2.0 * (m * k * n) as f64)).max(1.0) as usize;
        let t = Instant::now();
        for _ in 0..reps {
            gemm(m, k, n, &a, strides_a, &b, (n, 1), 0.0, &mut c);
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "{label}: {:.1} GFLOP/s ({:.3} ms each)",
            2.0 * (m * k * n * reps) as f64 / s / 1e9,
            s / reps as f64 * 1e3
        );
    }
}
