//! The AVX-512 kernel: 6 x 64 blocks of C in 24 zmm accumulators.
use std::arch::x86_64::*;

use super::{Operand, KC};

/// Rows of C per kernel call; with 4 vectors of 16 columns that is 24 accumulators, which
/// leaves registers for the 4 rows of B (A is broadcast straight from memory).
const MR: usize = 6;
/// Columns of C per kernel call (4 vectors).
const NR: usize = 64;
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
    b: Operand,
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
            let (block, rsb) = b.block(k0, kc, n0, n, NR);
            let mut m0 = 0;
            while m0 < m {
                let rows = MR.min(m - m0);
                let tile = Tile {
                    k: kc,
                    a: a.wrapping_add(m0 * rsa + k0 * csa),
                    rsa,
                    csa,
                    b: block,
                    rsb,
                    c: c.wrapping_add(m0 * n + n0),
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

/// R rows by V vectors of C, accumulated over t.k in registers, then stored once. Pointers move
/// by `wrapping_add` and A is read through `_mm_load_ss`, not `add` and `*`: in the dev profile
/// (tests, the quickstart) those carry precondition and alignment checks into the inner loop.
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
                _mm512_maskz_loadu_ps(t.mask, b.wrapping_add(16 * v))
            } else {
                super::load_unaligned(b.wrapping_add(16 * v))
            };
        }
        for (i, acc_row) in acc.iter_mut().enumerate() {
            let x = _mm512_broadcastss_ps(_mm_load_ss(a.wrapping_add(i.wrapping_mul(t.rsa))));
            for (v, slot) in acc_row.iter_mut().enumerate() {
                *slot = _mm512_fmadd_ps(x, row[v], *slot);
            }
        }
        a = a.wrapping_add(t.csa);
        b = b.wrapping_add(t.rsb);
    }
    for (i, acc_row) in acc.iter().enumerate() {
        let out = t.c.wrapping_add(i * t.ldc);
        for (v, value) in acc_row.iter().enumerate() {
            let mask = if v + 1 == V { t.mask } else { 0xFFFF };
            let at = out.wrapping_add(16 * v);
            let value = if t.add {
                _mm512_add_ps(*value, _mm512_maskz_loadu_ps(mask, at))
            } else {
                *value
            };
            _mm512_mask_storeu_ps(at, mask, value);
        }
    }
}
