//! GFLOP/s of the host product at every kernel level this CPU runs (`portable` is
//! matrixmultiply) on g_loc's and the LSTM's shapes (the sizes of one batch part), one thread,
//! in alternating rounds, beside the FMA peak of one core at each vector width: the evidence for
//! `host_gemm`'s own kernels. The LSTM's products, whose B is a weight matrix, are timed with B
//! packed as the LSTM packs it (`PackedB`) as well as read in place.
use std::time::Instant;

use xslider_models::host_gemm::{
    gemm_at_level, gemm_packed, supported_kernel_levels, KernelLevel, PackedB,
};

/// Rounds per shape; each round times every level once, in turn.
const ROUNDS: usize = 5;

fn main() {
    let levels = supported_kernel_levels();
    let names: Vec<&str> = levels.iter().map(|l| l.name()).collect();
    println!(
        "levels: {} (GFLOP/s, median of {ROUNDS} alternating rounds)",
        names.join(", ")
    );
    for level in &levels {
        if let Some(peak) = fma_peak(*level) {
            println!("FMA peak, one core, {}: {peak:.0} GFLOP/s", level.name());
        }
    }
    // (m, k, n, A's strides, B packed as the tracker's, what); B is row major.
    for &(m, k, n, strides, weights, label) in &[
        (
            12800usize,
            192usize,
            64usize,
            (64, 1),
            false,
            "conv2 forward, overlapping rows",
        ),
        (
            192,
            12800,
            64,
            (1, 192),
            false,
            "conv2 weight gradient, A transposed",
        ),
        (
            192,
            959,
            64,
            (1, 64),
            false,
            "conv2 weight gradient, one block of 64 windows (overlapping columns)",
        ),
        (16, 128, 512, (128, 1), true, "LSTM recurrence, one step"),
        (
            128,
            128,
            512,
            (128, 1),
            true,
            "LSTM recurrence, inference step",
        ),
        (1600, 128, 512, (128, 1), true, "LSTM input projection"),
        (
            512,
            1600,
            128,
            (1, 512),
            false,
            "LSTM weight gradient, A transposed",
        ),
        (
            16,
            512,
            128,
            (512, 1),
            true,
            "LSTM backward, dh of one step",
        ),
        (1600, 512, 128, (512, 1), true, "LSTM input gradient"),
    ] {
        let a_len = (m - 1) * strides.0 + (k - 1) * strides.1 + 1;
        let a: Vec<f32> = (0..a_len).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        let reps = (1e9 / (2.0 * (m * k * n) as f64)).max(1.0) as usize;
        let flop = 2.0 * (m * k * n * reps) as f64;
        // Each level in place, then (for weights) each own kernel's level with B packed.
        let mut cases: Vec<(KernelLevel, Option<PackedB>)> =
            levels.iter().map(|&level| (level, None)).collect();
        if weights {
            for &level in levels.iter().filter(|&&l| l != KernelLevel::Portable) {
                cases.push((level, Some(PackedB::at_level(level, k, n, &b, (n, 1)))));
            }
        }
        let mut rates = vec![Vec::new(); cases.len()];
        for _ in 0..ROUNDS {
            for (rate, (level, packed)) in rates.iter_mut().zip(&cases) {
                let t = Instant::now();
                for _ in 0..reps {
                    match packed {
                        Some(packed) => gemm_packed(m, &a, strides, packed, 0.0, &mut c),
                        None => {
                            gemm_at_level(*level, m, k, n, &a, strides, &b, (n, 1), 0.0, &mut c)
                        }
                    }
                }
                rate.push(flop / t.elapsed().as_secs_f64() / 1e9);
            }
        }
        let medians: Vec<f64> = rates.iter_mut().map(|r| median(r)).collect();
        let portable = medians[levels.len() - 1];
        let cells: Vec<String> = cases
            .iter()
            .zip(&medians)
            .map(|((level, packed), rate)| match (level, packed) {
                (KernelLevel::Portable, _) => format!("portable {rate:.0}"),
                (_, None) => format!("{} {rate:.0} ({:.2}x)", level.name(), rate / portable),
                (_, Some(_)) => format!(
                    "{} packed {rate:.0} ({:.2}x)",
                    level.name(),
                    rate / portable
                ),
            })
            .collect();
        println!("{label} ({m} x {k} by {k} x {n}): {}", cells.join(", "));
    }
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(|a, b| a.total_cmp(b));
    values[values.len() / 2]
}

/// GFLOP/s of independent FMAs held in registers (no memory traffic) at the level's vector
/// width; `None` at the portable level.
fn fma_peak(level: KernelLevel) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        let iterations = 50_000_000usize;
        let t = Instant::now();
        // SAFETY: the level is supported, so the CPU has the features these functions enable.
        let lanes = match level {
            KernelLevel::Avx512 => unsafe { fma_chains_512(iterations) },
            KernelLevel::Avx2 => unsafe { fma_chains_256(iterations) },
            KernelLevel::Portable => return None,
        };
        let seconds = t.elapsed().as_secs_f64();
        Some(2.0 * (12 * lanes * iterations) as f64 / seconds / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = level;
        None
    }
}

/// 12 independent chains of FMAs (enough to cover the latency of 2 units); the lanes per chain.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains_512(iterations: usize) -> usize {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_ps(0.0); 12];
    let (x, y) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    for _ in 0..iterations {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, x, y);
        }
    }
    let sum: f32 = acc.iter().map(|a| _mm512_reduce_add_ps(*a)).sum();
    std::hint::black_box(sum);
    16
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains_256(iterations: usize) -> usize {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_set1_ps(0.0); 12];
    let (x, y) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    for _ in 0..iterations {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, x, y);
        }
    }
    let mut lanes = [0.0f32; 8];
    for a in &acc {
        _mm256_storeu_ps(lanes.as_mut_ptr(), *a);
        std::hint::black_box(lanes);
    }
    8
}
