//! The matrix product every host kernel uses: C (m x n) = A (m x k) * B (k x n) [+ C].
//!
//! Why our own: the shapes here are tall and thin (g_loc: 12,800 x 192 by 192 x 64 per part;
//! the LSTM's recurrence: 16 x 128 by 128 x 512 per step), where matrixmultiply's packing of
//! both operands on every call costs a share of small products. On a CPU with AVX-512 the product
//! runs on a register-blocked 6 x 64 kernel that reads A and B in place (A through any strides,
//! B by rows), blocked over k so the B rows it streams stay in cache. One thread, side by side
//! (`cargo run --release -p xslider-models --example gemm_speed`), it beats matrixmultiply by
//! 1.1-1.8x on four of the five shapes of a training step (most on the recurrence) and loses
//! 0.8-0.9x on the LSTM's input projection. Elsewhere, and for layouts the kernel does not take,
//! matrixmultiply does the product.
//!
//! Either way the result depends only on the inputs and the machine's instruction set, never on
//! timing or threads: callers split work into fixed parts.

use matrixmultiply::sgemm;

/// C (m x n, row major, contiguous) = A * B + beta * C for beta 0 or 1, where A[i, p] is
/// `a[i * rsa + p * csa]` and B[p, j] is `b[p * rsb + j * csb]`. With beta 0, C is not read.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(beta == 0.0 || beta == 1.0, "gemm takes beta 0 or 1");
    let max_a = (m - 1) * rsa + (k.max(1) - 1) * csa;
    let max_b = (k.max(1) - 1) * rsb + (n - 1) * csb;
    assert!(
        k == 0 || (max_a < a.len() && max_b < b.len()),
        "gemm operand too small"
    );
    assert!(c.len() >= m * n, "gemm output too small");
    if k == 0 {
        if beta == 0.0 {
            c[..m * n].fill(0.0);
        }
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if csb == 1 && n >= 8 && avx512::available() {
        // SAFETY: the feature was detected at run time; the asserts above keep every index
        // the strides reach inside the slices, and `c` cannot alias `a` or `b`.
        unsafe {
            avx512::gemm(
                m,
                k,
                n,
                a.as_ptr(),
                rsa,
                csa,
                b.as_ptr(),
                rsb,
                c.as_mut_ptr(),
                beta != 0.0,
            )
        };
        return;
    }
    // SAFETY: as above.
    unsafe {
        sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `fn $name(args) { body }` whose body is compiled twice: for AVX-512, run where the CPU has it
/// (16 lanes instead of SSE2's 4 for loops the compiler vectorises), and as plain code
/// elsewhere. The bits are the same either way: Rust fuses no separate multiply and add.
macro_rules! multiversioned {
    ($(#[$attr:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            if crate::host_gemm::avx512_available() {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide($($arg: $ty),*) {
                    body($($arg),*)
                }
                // SAFETY: the feature was detected at run time.
                unsafe { wide($($arg),*) };
                return;
            }
            body($($arg),*)
        }
    };
}
pub(crate) use multiversioned;

/// Whether this CPU runs the AVX-512 kernels (checked once, then a cached flag).
#[cfg(target_arch = "x86_64")]
pub(crate) fn avx512_available() -> bool {
    avx512::available()
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// Rows of C per kernel call; with 4 vectors of 16 columns that is 24 accumulators, which
    /// leaves registers for the 4 rows of B (A is broadcast straight from memory).
    const MR: usize = 6;
    /// Columns of C per kernel call (4 vectors).
    const NR: usize = 64;
    /// Steps of k per block: 256 rows of a 64-column B block are 64 KiB, which stay in L2
    /// while every row tile of A passes over them.
    const KC: usize = 256;

    pub fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx512f")
    }

    /// # Safety
    /// AVX-512F must be available; A, B and C must cover what the strides reach (see
    /// [`super::gemm`]); C is m x n contiguous.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        rsb: usize,
        c: *mut f32,
        accumulate: bool,
    ) {
        let mut k0 = 0;
        while k0 < k {
            let kc = KC.min(k - k0);
            let add = accumulate || k0 > 0;
            let mut n0 = 0;
            while n0 < n {
                let cols = NR.min(n - n0);
                let vectors = cols.div_ceil(16);
                let rest = cols % 16;
                let mask: __mmask16 = if rest == 0 {
                    0xFFFF
                } else {
                    (1u16 << rest) - 1
                };
                let mut m0 = 0;
                while m0 < m {
                    let rows = MR.min(m - m0);
                    let tile = Tile {
                        k: kc,
                        a: a.add(m0 * rsa + k0 * csa),
                        rsa,
                        csa,
                        b: b.add(k0 * rsb + n0),
                        rsb,
                        c: c.add(m0 * n + n0),
                        ldc: n,
                        add,
                        mask,
                    };
                    dispatch(&tile, rows, vectors);
                    m0 += MR;
                }
                n0 += NR;
            }
            k0 += KC;
        }
    }

    struct Tile {
        k: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        rsb: usize,
        c: *mut f32,
        ldc: usize,
        add: bool,
        /// Which lanes of the last vector of columns are inside C.
        mask: __mmask16,
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn dispatch(t: &Tile, rows: usize, vectors: usize) {
        macro_rules! by_vectors {
            ($r:literal) => {
                match vectors {
                    1 => kernel::<$r, 1>(t),
                    2 => kernel::<$r, 2>(t),
                    3 => kernel::<$r, 3>(t),
                    _ => kernel::<$r, 4>(t),
                }
            };
        }
        match rows {
            1 => by_vectors!(1),
            2 => by_vectors!(2),
            3 => by_vectors!(3),
            4 => by_vectors!(4),
            5 => by_vectors!(5),
            _ => by_vectors!(6),
        }
    }

    /// R rows by V vectors of C, accumulated over t.k in registers, then stored once.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn kernel<const R: usize, const V: usize>(t: &Tile) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        let mut a = t.a;
        let mut b = t.b;
        for _ in 0..t.k {
            let mut row = [_mm512_setzero_ps(); V];
            for (v, slot) in row.iter_mut().enumerate() {
                *slot = if v + 1 == V {
                    _mm512_maskz_loadu_ps(t.mask, b.add(16 * v))
                } else {
                    _mm512_loadu_ps(b.add(16 * v))
                };
            }
            for (i, acc_row) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*a.add(i * t.rsa));
                for (v, slot) in acc_row.iter_mut().enumerate() {
                    *slot = _mm512_fmadd_ps(x, row[v], *slot);
                }
            }
            a = a.add(t.csa);
            b = b.add(t.rsb);
        }
        for (i, acc_row) in acc.iter().enumerate() {
            let out = t.c.add(i * t.ldc);
            for (v, value) in acc_row.iter().enumerate() {
                let mask = if v + 1 == V { t.mask } else { 0xFFFF };
                let at = out.add(16 * v);
                let value = if t.add {
                    _mm512_add_ps(*value, _mm512_maskz_loadu_ps(mask, at))
                } else {
                    *value
                };
                _mm512_mask_storeu_ps(at, mask, value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::gemm;
    use crate::rng::SplitMix64;

    fn naive(
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        (rsa, csa): (usize, usize),
        b: &[f32],
        (rsb, csb): (usize, usize),
    ) -> Vec<f64> {
        let mut c = vec![0.0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    c[i * n + j] += a[i * rsa + p * csa] as f64 * b[p * rsb + j * csb] as f64;
                }
            }
        }
        c
    }

    #[test]
    fn products_match_a_naive_loop_for_every_layout_and_edge() {
        let mut rng = SplitMix64::new(7);
        let mut random =
            |len: usize| -> Vec<f32> { (0..len).map(|_| rng.uniform() as f32 - 0.5).collect() };
        // Sizes around the kernel's tile edges (6 rows, 16/64 columns, 256 steps of k).
        for &(m, k, n) in &[
            (1, 1, 8),
            (7, 3, 17),
            (13, 300, 64),
            (6, 257, 130),
            (20, 5, 3),
            (33, 64, 512),
        ] {
            let a = random(m * k);
            let b = random(k * n);
            for (sa, sb) in [
                ((k, 1), (n, 1)),
                ((1, m), (n, 1)),
                ((k, 1), (1, k)),
                ((1, m), (1, k)),
            ] {
                let expected = naive(m, k, n, &a, sa, &b, sb);
                let start = random(m * n);
                for beta in [0.0f32, 1.0] {
                    let mut c = start.clone();
                    gemm(m, k, n, &a, sa, &b, sb, beta, &mut c);
                    for (idx, (&got, &want)) in c.iter().zip(&expected).enumerate() {
                        let want = want + beta as f64 * start[idx] as f64;
                        assert!(
                            (got as f64 - want).abs() <= 1e-5 * (1.0 + k as f64).sqrt(),
                            "m {m} k {k} n {n} strides {sa:?} {sb:?} beta {beta} at {idx}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn overlapping_rows_of_a_read_as_a_sliding_window() {
        // Row i of A starts at a[i]: the layout the convolutions use instead of copies.
        let a: Vec<f32> = (0..10).map(|v| v as f32).collect();
        let b = vec![1.0f32; 3 * 16];
        let mut c = vec![0.0f32; 8 * 16];
        gemm(8, 3, 16, &a, (1, 1), &b, (16, 1), 0.0, &mut c);
        for i in 0..8 {
            assert_eq!(c[i * 16], (3 * i + 3) as f32);
        }
    }
}
