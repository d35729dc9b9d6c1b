//! The AVX2 + FMA kernel: 6 x 16 blocks of C in 12 ymm accumulators, for x86 CPUs without
//! AVX-512 (AMD EPYC up to Zen 3, most desktop CPUs). The same loops as the AVX-512 kernel with
//! vectors of 8 lanes, so each element of C sums its k terms in the same order and the two give
//! the same bits.
use std::arch::x86_64::*;

use super::{a_layout, for_each_step, Operand, Start, A_COLUMNS, A_ROWS, A_STRIDED, KC};

/// Rows of C per kernel call: 6 rows of 2 vectors are 12 accumulators, which leaves 2 of the 16
/// ymm registers for a row of B and one for the broadcast element of A.
pub(super) const MR: usize = 6;
/// Columns of C per kernel call (2 vectors of 8). A 256-step block of 16 columns of B is
/// 16 KiB, which fits in L1 while every row tile of A passes over it.
pub(super) const NR: usize = 16;

/// # Safety
/// AVX2 and FMA must be available; A, B and C must cover what the strides reach (see
/// [`super::gemm`]); C is m x n contiguous; `panel`, where given, holds `KC * NR` floats, and
/// each block of B is copied there first.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: *const f32,
    rsa: usize,
    csa: usize,
    b: Operand,
    panel: Option<*mut f32>,
    c: *mut f32,
    start: Start,
) {
    let lane_index = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let mut k0 = 0;
    while k0 < k {
        let kc = KC.min(k - k0);
        // A later block of k adds to what the first wrote.
        let start = if k0 > 0 { Start::C } else { start };
        let mut n0 = 0;
        while n0 < n {
            let cols = NR.min(n - n0);
            let vectors = cols.div_ceil(8);
            let rest = cols % 8;
            let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(rest as i32), lane_index);
            let (block, block_rsb) = b.block_in(panel, (k0, kc), (n0, cols), n, NR);
            let mut m0 = 0;
            while m0 < m {
                let rows = MR.min(m - m0);
                let tile = Tile {
                    k: kc,
                    a: a.wrapping_add(m0 * rsa + k0 * csa),
                    rsa,
                    csa,
                    b: block,
                    rsb: block_rsb,
                    c: c.wrapping_add(m0 * n + n0),
                    ldc: n,
                    start: match start {
                        Start::Row(row) => Start::Row(row.wrapping_add(n0)),
                        start => start,
                    },
                    mask,
                };
                dispatch(&tile, rows, vectors, rest != 0);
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
    /// What the tile's sums are added to (a row already at the tile's first column).
    start: Start,
    /// Which lanes of the last vector of columns are inside C, where it is cut short.
    mask: __m256i,
}

#[target_feature(enable = "avx2,fma")]
unsafe fn dispatch(t: &Tile, rows: usize, vectors: usize, cut_short: bool) {
    // AVX2 masked loads cost more than plain ones, so only the last column tile of a product
    // whose width is not a multiple of 8 takes them.
    macro_rules! by_layout {
        ($r:literal, $v:literal, $cut:literal) => {
            match a_layout(t.rsa, t.csa) {
                A_COLUMNS => kernel::<$r, $v, $cut, A_COLUMNS>(t),
                A_ROWS => kernel::<$r, $v, $cut, A_ROWS>(t),
                _ => kernel::<$r, $v, $cut, A_STRIDED>(t),
            }
        };
    }
    macro_rules! by_columns {
        ($r:literal) => {
            match (vectors, cut_short) {
                (1, false) => by_layout!($r, 1, false),
                (1, true) => by_layout!($r, 1, true),
                (_, false) => by_layout!($r, 2, false),
                (_, true) => by_layout!($r, 2, true),
            }
        };
    }
    match rows {
        1 => by_columns!(1),
        2 => by_columns!(2),
        3 => by_columns!(3),
        4 => by_columns!(4),
        5 => by_columns!(5),
        _ => by_columns!(6),
    }
}

/// The `v`th vector of 8 columns at `at`: masked when it is the last and cut short.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn load<const V: usize, const CUT: bool>(t: &Tile, at: *const f32, v: usize) -> __m256 {
    if CUT && v + 1 == V {
        _mm256_maskload_ps(at.wrapping_add(8 * v), t.mask)
    } else {
        super::load_unaligned(at.wrapping_add(8 * v))
    }
}

/// R rows by V vectors of C, accumulated over t.k in registers, then stored once. Pointers move
/// by `wrapping_add` and A is read through `_mm_load_ss`, not `add` and `*`: in the dev profile
/// (tests, the quickstart) those carry precondition and alignment checks into the inner loop.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn kernel<const R: usize, const V: usize, const CUT: bool, const LAYOUT: u8>(t: &Tile) {
    let mut acc = [[_mm256_setzero_ps(); V]; R];
    for_each_step::<R, LAYOUT>(t.k, t.a, (t.rsa, t.csa), t.b, t.rsb, |b, a| {
        let mut row = [_mm256_setzero_ps(); V];
        for (v, slot) in row.iter_mut().enumerate() {
            *slot = load::<V, CUT>(t, b, v);
        }
        for (acc_row, at) in acc.iter_mut().zip(a) {
            let x = _mm256_broadcastss_ps(_mm_load_ss(at));
            for (v, slot) in acc_row.iter_mut().enumerate() {
                *slot = _mm256_fmadd_ps(x, row[v], *slot);
            }
        }
    });
    for (i, acc_row) in acc.iter().enumerate() {
        let out = t.c.wrapping_add(i * t.ldc);
        for (v, value) in acc_row.iter().enumerate() {
            let value = match t.start {
                Start::Zero => *value,
                Start::C => _mm256_add_ps(*value, load::<V, CUT>(t, out, v)),
                Start::Row(row) => _mm256_add_ps(*value, load::<V, CUT>(t, row, v)),
            };
            if CUT && v + 1 == V {
                _mm256_maskstore_ps(out.wrapping_add(8 * v), t.mask, value);
            } else {
                _mm256_storeu_ps(out.wrapping_add(8 * v), value);
            }
        }
    }
}
