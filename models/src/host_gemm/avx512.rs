//! The AVX-512 kernel: 6 x 64 blocks of C in 24 zmm accumulators.
use std::arch::x86_64::*;

use super::{a_layout, for_each_step, Operand, Start, A_COLUMNS, A_ROWS, A_STRIDED, KC};

/// Rows of C per kernel call; with 4 vectors of 16 columns that is 24 accumulators, which
/// leaves registers for the 4 rows of B (A is broadcast straight from memory).
pub(super) const MR: usize = 6;
/// Columns of C per kernel call (4 vectors).
pub(super) const NR: usize = 64;

/// # Safety
/// AVX-512F must be available; A, B and C must cover what the strides reach (see
/// [`super::gemm`]); C is m x n contiguous; `panel`, where given, holds `KC * NR` floats, and
/// each block of B is copied there first.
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
    panel: Option<*mut f32>,
    c: *mut f32,
    start: Start,
) {
    let mut k0 = 0;
    while k0 < k {
        let kc = KC.min(k - k0);
        // A later block of k adds to what the first wrote.
        let start = if k0 > 0 { Start::C } else { start };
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
            let (block, rsb) = b.block_in(panel, (k0, kc), (n0, cols), n, NR);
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
                    start: match start {
                        Start::Row(row) => Start::Row(row.wrapping_add(n0)),
                        start => start,
                    },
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
    /// What the tile's sums are added to (a row already at the tile's first column).
    start: Start,
    /// Which lanes of the last vector of columns are inside C.
    mask: __mmask16,
}

#[target_feature(enable = "avx512f")]
unsafe fn dispatch(t: &Tile, rows: usize, vectors: usize) {
    macro_rules! by_layout {
        ($r:literal, $v:literal) => {
            match a_layout(t.rsa, t.csa) {
                A_COLUMNS => kernel::<$r, $v, A_COLUMNS>(t),
                A_ROWS => kernel::<$r, $v, A_ROWS>(t),
                _ => kernel::<$r, $v, A_STRIDED>(t),
            }
        };
    }
    macro_rules! by_vectors {
        ($r:literal) => {
            match vectors {
                1 => by_layout!($r, 1),
                2 => by_layout!($r, 2),
                3 => by_layout!($r, 3),
                _ => by_layout!($r, 4),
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
unsafe fn kernel<const R: usize, const V: usize, const LAYOUT: u8>(t: &Tile) {
    let mut acc = [[_mm512_setzero_ps(); V]; R];
    for_each_step::<R, LAYOUT>(t.k, t.a, (t.rsa, t.csa), t.b, t.rsb, |b, a| {
        let mut row = [_mm512_setzero_ps(); V];
        for (v, slot) in row.iter_mut().enumerate() {
            *slot = if v + 1 == V {
                _mm512_maskz_loadu_ps(t.mask, b.wrapping_add(16 * v))
            } else {
                super::load_unaligned(b.wrapping_add(16 * v))
            };
        }
        for (acc_row, at) in acc.iter_mut().zip(a) {
            let x = _mm512_broadcastss_ps(_mm_load_ss(at));
            for (v, slot) in acc_row.iter_mut().enumerate() {
                *slot = _mm512_fmadd_ps(x, row[v], *slot);
            }
        }
    });
    for (i, acc_row) in acc.iter().enumerate() {
        let out = t.c.wrapping_add(i * t.ldc);
        for (v, value) in acc_row.iter().enumerate() {
            let mask = if v + 1 == V { t.mask } else { 0xFFFF };
            let at = out.wrapping_add(16 * v);
            let value = match t.start {
                Start::Zero => *value,
                Start::C => _mm512_add_ps(*value, _mm512_maskz_loadu_ps(mask, at)),
                Start::Row(row) => _mm512_add_ps(
                    *value,
                    _mm512_maskz_loadu_ps(mask, row.wrapping_add(16 * v)),
                ),
            };
            _mm512_mask_storeu_ps(at, mask, value);
        }
    }
}
