//! The matrix product every host kernel uses: C (m x n) = A (m x k) * B (k x n) [+ C], and the
//! choice of CPU kernels for all of them.
//!
//! Why our own: the shapes here are tall and thin (g_loc: 12,800 x 192 by 192 x 64 per part;
//! the LSTM's recurrence: 16 x 128 by 128 x 512 per step), where matrixmultiply's packing of
//! both operands on every call costs a share of small products. The product runs on a
//! register-blocked kernel that reads A in place (through any strides, each layout addressed
//! its own way: [`for_each_step`]) and B by rows, blocked over k so that the B rows it streams
//! can stay in cache: 6 x 64 blocks of C on a CPU with AVX-512 (`avx512.rs`), 6 x 16 on one with
//! AVX2 and FMA but no AVX-512 (`avx2.rs`: AMD EPYC up to Zen 3). Wherever four row tiles or
//! more read a block of B in place, the block is first copied to a panel on a 64-byte
//! boundary ([`AlignedFloats`]): its rows then neither cross cache lines at every vector load
//! nor, where they lie 512 B or more apart, fall in a few of L1's sets and evict each other (a
//! block whose rows already start on lines within 32 KiB is read where it lies).
//! A B that many products read (the LSTM's weights: the recurrence reads W_hh^T at every step)
//! is copied once into the kernel's panels ([`PackedB`], from any strides, aligned alike), so
//! that none of its products copies or streams B's far-apart rows. Where B has several column
//! tiles and A is larger than half of L2 (the regressor's products over all states), A goes in
//! blocks of rows, so that each block comes from memory once rather than once a tile. For
//! layouts the kernels do not take in place (B by columns, fewer than 8 columns), and at
//! [`KernelLevel::Portable`], matrixmultiply does the product. Figures, side by side with
//! matrixmultiply at each level: `cargo build --release --locked --workspace --example
//! gemm_speed` (then `target/release/examples/gemm_speed`) and docs/benchmarks.md.
//!
//! The level is chosen once per process ([`kernel_level`]): the best this CPU runs, or the one
//! `XSLIDER_CPU_KERNELS` (`avx512`, `avx2`, `portable`) or [`set_kernel_level`] asks for, so
//! that one machine can test and time every level. The result depends only on the inputs and the
//! level, never on timing or threads (callers split work into fixed parts, or share out C's rows,
//! which sum alike whoever computes them); the AVX-512 and AVX2
//! kernels sum every element's terms in the same order, so those two levels give the same bits.

use std::sync::atomic::{AtomicU8, Ordering};

use matrixmultiply::sgemm;

use crate::ModelError;

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

/// Steps of k per block at every level: the same blocks keep the same sum order. 256 rows of a
/// B block (64 columns at AVX-512, 16 at AVX2) stay in cache while every row tile of A passes.
const KC: usize = 256;

/// A vector read from `at`, aligned or not: a plain load. `_mm256_loadu_ps` and its kin copy
/// through memory with a checked `copy_nonoverlapping`, which the dev profile (tests, the
/// quickstart) keeps as a check and a round trip through the stack on every load.
///
/// # Safety
/// `at` must be valid for reading a `T`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn load_unaligned<T: Copy>(at: *const f32) -> T {
    #[repr(C, packed)]
    struct Unaligned<T>(T);
    (*at.cast::<Unaligned<T>>()).0
}

/// 16 floats on a 64-byte boundary: the unit of [`AlignedFloats`].
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// Floats whose first lies on a 64-byte boundary (a cache line). A vector load that crosses
/// two lines costs two: B's vectors read from a `Vec<f32>` (which the allocator aligns to 16
/// bytes) crossed a line at every AVX-512 load and every other AVX2 one, which cost the kernels
/// a fifth to two fifths of their rate on panels that stay in cache.
#[derive(Clone, Debug, Default)]
pub(crate) struct AlignedFloats {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedFloats {
    fn zeros(len: usize) -> AlignedFloats {
        AlignedFloats {
            lines: vec![Line([0.0; 16]); len.div_ceil(16)],
            len,
        }
    }

    /// At least `len` floats, their values whatever was there before (zero where new).
    pub(crate) fn grow_to(&mut self, len: usize) {
        if self.lines.len() * 16 < len {
            self.lines.resize(len.div_ceil(16), Line([0.0; 16]));
        }
        self.len = self.len.max(len);
    }

    fn as_slice(&self) -> &[f32] {
        // SAFETY: a `Line` is 16 f32s with no padding (`repr(C)`, size 64), so the lines are
        // `lines.len() * 16` contiguous, initialised f32s, of which `len` are asked for.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast::<f32>(), self.len) }
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [f32] {
        // SAFETY: as in `as_slice`, borrowed mutably once.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast::<f32>(), self.len) }
    }
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    /// Each thread's panel for the block of B that a product copies ([`Operand::block_in`]).
    static B_PANEL: std::cell::RefCell<AlignedFloats> = std::cell::RefCell::default();
}

/// Which CPU kernels the host path runs, lowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum KernelLevel {
    /// matrixmultiply for the products, plain code (SSE2 on x86-64) for the loops.
    Portable = 1,
    /// The 6 x 16 AVX2 + FMA product; the loops compiled for AVX2.
    Avx2 = 2,
    /// The 6 x 64 AVX-512 product; the loops compiled for AVX-512.
    Avx512 = 3,
}

/// The environment variable that forces a level.
pub const KERNELS_ENV: &str = "XSLIDER_CPU_KERNELS";

impl KernelLevel {
    pub const ALL: [KernelLevel; 3] = [
        KernelLevel::Avx512,
        KernelLevel::Avx2,
        KernelLevel::Portable,
    ];

    /// The name `XSLIDER_CPU_KERNELS` takes.
    pub fn name(self) -> &'static str {
        match self {
            KernelLevel::Portable => "portable",
            KernelLevel::Avx2 => "avx2",
            KernelLevel::Avx512 => "avx512",
        }
    }

    pub fn from_name(name: &str) -> Option<KernelLevel> {
        KernelLevel::ALL.into_iter().find(|l| l.name() == name)
    }

    /// Whether this CPU has the instructions the level needs.
    pub fn is_supported(self) -> bool {
        match self {
            KernelLevel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            KernelLevel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            KernelLevel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    fn from_code(code: u8) -> Option<KernelLevel> {
        KernelLevel::ALL.into_iter().find(|l| *l as u8 == code)
    }
}

/// The levels this CPU runs, best first.
pub fn supported_kernel_levels() -> Vec<KernelLevel> {
    KernelLevel::ALL
        .into_iter()
        .filter(|l| l.is_supported())
        .collect()
}

/// The level `XSLIDER_CPU_KERNELS` asks for: `None` when it is unset or empty, an error when it
/// names no level or one this CPU lacks (the binary checks this at start, before any kernel
/// runs).
pub fn kernel_level_from_env() -> Result<Option<KernelLevel>, ModelError> {
    let Some(value) = std::env::var_os(KERNELS_ENV) else {
        return Ok(None);
    };
    let value = value.to_string_lossy();
    if value.is_empty() {
        return Ok(None);
    }
    let supported: Vec<&str> = supported_kernel_levels()
        .into_iter()
        .map(KernelLevel::name)
        .collect();
    let level = KernelLevel::from_name(&value).ok_or_else(|| {
        ModelError::Config(format!(
            "{KERNELS_ENV}={value}: not a kernel level (avx512, avx2, portable)"
        ))
    })?;
    if !level.is_supported() {
        return Err(ModelError::Config(format!(
            "{KERNELS_ENV}={value}: this CPU lacks its instructions (it runs: {})",
            supported.join(", ")
        )));
    }
    Ok(Some(level))
}

/// 0 until the level is first read or set.
static LEVEL: AtomicU8 = AtomicU8::new(0);

/// The level in force: the one [`set_kernel_level`] set, else `XSLIDER_CPU_KERNELS`'s (read on
/// the first call; a value the binary would refuse is passed over), else the best this CPU runs.
pub fn kernel_level() -> KernelLevel {
    if let Some(level) = KernelLevel::from_code(LEVEL.load(Ordering::Relaxed)) {
        return level;
    }
    let level = kernel_level_from_env()
        .ok()
        .flatten()
        .unwrap_or_else(|| supported_kernel_levels()[0]);
    // Two first calls at once store the same value; a level set meanwhile wins.
    match LEVEL.compare_exchange(0, level as u8, Ordering::Relaxed, Ordering::Relaxed) {
        Ok(_) => level,
        Err(code) => KernelLevel::from_code(code).unwrap_or(level),
    }
}

/// Forces `level` for the rest of the process (benchmarks and tests; set it before work starts,
/// since a step that sees two levels mixes their rounding).
pub fn set_kernel_level(level: KernelLevel) -> Result<(), ModelError> {
    if !level.is_supported() {
        return Err(ModelError::Config(format!(
            "kernel level {} needs instructions this CPU lacks",
            level.name()
        )));
    }
    LEVEL.store(level as u8, Ordering::Relaxed);
    Ok(())
}

/// C (m x n, row major, contiguous) = A * B + beta * C for beta 0 or 1, where A[i, p] is
/// `a[i * rsa + p * csa]` and B[p, j] is `b[p * rsb + j * csb]`. With beta 0, C is not read.
/// At the level in force ([`kernel_level`]).
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    b_strides: (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    gemm_at_level(kernel_level(), m, k, n, a, a_strides, b, b_strides, beta, c);
}

/// [`gemm`] at a given level (which the CPU must support), for tests and benchmarks.
#[allow(clippy::too_many_arguments)]
pub fn gemm_at_level(
    level: KernelLevel,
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
    if csb == 1 && n >= 8 && level != KernelLevel::Portable {
        let b = Operand::Rows { b: b.as_ptr(), rsb };
        // SAFETY: the asserts above keep every index the strides reach inside the slices, and
        // `c` cannot alias `a` or `b`.
        let start = if beta == 0.0 { Start::Zero } else { Start::C };
        unsafe { own_kernel(level, m, k, n, a, (rsa, csa), b, start, c) };
        return;
    }
    let shape = || product_shape((m, k, n), (rsa, csa), false, beta != 0.0);
    // SAFETY: as above.
    crate::product_rates::timed(shape, || unsafe {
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
    })
}

/// How a tile's A is laid out, which decides how the kernels address its elements: a step's
/// elements side by side (A transposed, `rsa` 1: the weight gradients), a row's steps side by
/// side (`csa` 1), or neither. Walking R rows through a run-time stride took an add per row and
/// step, which with a step's loads and FMAs came to more micro-ops than the core issues in the
/// FMAs' time.
#[cfg(target_arch = "x86_64")]
const A_STRIDED: u8 = 0;
#[cfg(target_arch = "x86_64")]
const A_COLUMNS: u8 = 1;
#[cfg(target_arch = "x86_64")]
const A_ROWS: u8 = 2;

/// The layout constant for A's strides.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn a_layout(rsa: usize, csa: usize) -> u8 {
    match (rsa, csa) {
        (1, _) => A_COLUMNS,
        (_, 1) => A_ROWS,
        _ => A_STRIDED,
    }
}

/// Steps per pass over A where its rows or its steps are contiguous: the pointers move once a
/// pass, each element at an offset from them.
#[cfg(target_arch = "x86_64")]
const A_UNROLL: usize = 4;

/// Calls `step(B's row, the R elements of A)` for each of a tile's `k` steps in order: A's R
/// rows from `a` (strides `rsa`, `csa`, laid out as `LAYOUT` says), B's rows from `b`, `rsb`
/// apart. Every layout visits the same steps in the same order, so the sums are the same bits.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn for_each_step<const R: usize, const LAYOUT: u8>(
    k: usize,
    a: *const f32,
    (rsa, csa): (usize, usize),
    mut b: *const f32,
    rsb: usize,
    mut step: impl FnMut(*const f32, [*const f32; R]),
) {
    match LAYOUT {
        A_ROWS => {
            let mut rows: [*const f32; R] =
                std::array::from_fn(|i| a.wrapping_add(i.wrapping_mul(rsa)));
            for _ in 0..k / A_UNROLL {
                for u in 0..A_UNROLL {
                    step(b, rows.map(|row| row.wrapping_add(u)));
                    b = b.wrapping_add(rsb);
                }
                rows = rows.map(|row| row.wrapping_add(A_UNROLL));
            }
            for u in 0..k % A_UNROLL {
                step(b, rows.map(|row| row.wrapping_add(u)));
                b = b.wrapping_add(rsb);
            }
        }
        A_COLUMNS => {
            // Rows 1 apart where A is transposed: each element's address is an offset from one
            // pointer, which moves once every few steps (one a step cost 3% of these products).
            let mut a = a;
            for _ in 0..k / A_UNROLL {
                for u in 0..A_UNROLL {
                    let step_at = a.wrapping_add(u * csa);
                    step(b, std::array::from_fn(|i| step_at.wrapping_add(i)));
                    b = b.wrapping_add(rsb);
                }
                a = a.wrapping_add(A_UNROLL * csa);
            }
            for _ in 0..k % A_UNROLL {
                step(b, std::array::from_fn(|i| a.wrapping_add(i)));
                a = a.wrapping_add(csa);
                b = b.wrapping_add(rsb);
            }
        }
        _ => {
            let mut a = a;
            for _ in 0..k {
                step(
                    b,
                    std::array::from_fn(|i| a.wrapping_add(i.wrapping_mul(rsa))),
                );
                a = a.wrapping_add(csa);
                b = b.wrapping_add(rsb);
            }
        }
    }
}

/// How the own kernels find B's blocks.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
enum Operand {
    /// B read in place, by rows `rsb` apart.
    Rows { b: *const f32, rsb: usize },
    /// B already in the kernel's panels ([`PackedB`]).
    Panels(*const f32),
}

#[cfg(target_arch = "x86_64")]
impl Operand {
    /// The block of B at rows k0.., columns n0.. (of `kc` rows, blocks `nr` wide, B `n` wide),
    /// and the distance between its rows.
    #[inline(always)]
    fn block(self, k0: usize, kc: usize, n0: usize, n: usize, nr: usize) -> (*const f32, usize) {
        match self {
            Operand::Rows { b, rsb } => (b.wrapping_add(k0 * rsb + n0), rsb),
            Operand::Panels(panels) => (
                panels.wrapping_add(k0 * n.div_ceil(nr) * nr + n0 / nr * kc * nr),
                nr,
            ),
        }
    }

    /// Whether every block of B in place (of `KC` rows of k, `nr` columns) starts its rows on
    /// cache lines and spans at most L1's 32 KiB, so that its lines cannot evict each other:
    /// then it is read as fast as the panel it would be copied to (g_loc's Winograd weight
    /// gradient, 120 x 64 in a 64-byte aligned buffer: 95-97 GFLOP/s in place against 84-88
    /// with the copy, one thread on the EPYC).
    fn lies_like_a_panel(self, k: usize, nr: usize) -> bool {
        match self {
            Operand::Rows { b, rsb } => {
                let span = ((KC.min(k).max(1) - 1) * rsb + nr) * 4;
                (b as usize).is_multiple_of(64) && rsb.is_multiple_of(16) && span <= 32 << 10
            }
            Operand::Panels(_) => true,
        }
    }

    /// [`Operand::block`], first copied to `panel` (rows `nr` apart) where there is one.
    ///
    /// # Safety
    /// The block must be inside B, and `panel` hold `kc * nr` floats.
    #[inline(always)]
    unsafe fn block_in(
        self,
        panel: Option<*mut f32>,
        (k0, kc): (usize, usize),
        (n0, cols): (usize, usize),
        n: usize,
        nr: usize,
    ) -> (*const f32, usize) {
        let (block, rsb) = self.block(k0, kc, n0, n, nr);
        let Some(panel) = panel else {
            return (block, rsb);
        };
        for p in 0..kc {
            std::ptr::copy_nonoverlapping(
                block.wrapping_add(p * rsb),
                panel.wrapping_add(p * nr),
                cols,
            );
        }
        (panel, nr)
    }
}

/// What the own kernels add A * B to: nothing (beta 0), C as it is (beta 1), or one row of n
/// values on every row of C (the LSTM's bias under its input projection: the same sums as
/// the row copied into C first, without the pass that copies it).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
enum Start {
    Zero,
    C,
    Row(*const f32),
}

/// A's rows per block of a product whose B has several column tiles: A's k-block of them in
/// half of L2 (512 KiB a core on the EPYC, 1 MiB on the Xeons).
const A_BLOCK_BYTES: usize = 256 << 10;

/// The own kernel of `level` (AVX2 or AVX-512, which this CPU must have).
///
/// # Safety
/// A, B and C must cover what the strides reach; `c` must not alias `a` or B.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn own_kernel(
    level: KernelLevel,
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: Operand,
    start: Start,
    c: &mut [f32],
) {
    assert!(level.is_supported(), "this CPU cannot run {level:?}");
    let (a, c, add) = (a.as_ptr(), c.as_mut_ptr(), !matches!(start, Start::Zero));
    let (mr, nr) = match level {
        KernelLevel::Avx512 => (avx512::MR, avx512::NR),
        _ => (avx2::MR, avx2::NR),
    };
    // Where B has several column tiles, every tile passes over all of A's rows: an A larger
    // than L2 would come from memory once a tile. In blocks of rows whose A stays in L2, it
    // comes once. Rows are independent, so the blocks give the bits of one call.
    let block_rows = if n > nr {
        (A_BLOCK_BYTES / (KC.min(k).max(1) * 4)).max(mr) / mr * mr
    } else {
        m
    };
    let run = |panel| {
        let mut m0 = 0;
        while m0 < m {
            let rows = block_rows.min(m - m0);
            let (a, c) = (a.wrapping_add(m0 * rsa), c.wrapping_add(m0 * n));
            match level {
                KernelLevel::Avx512 => avx512::gemm(rows, k, n, a, rsa, csa, b, panel, c, start),
                _ => avx2::gemm(rows, k, n, a, rsa, csa, b, panel, c, start),
            }
            m0 += rows;
        }
    };
    let b_packed = matches!(b, Operand::Panels(_));
    let shape = || product_shape((m, k, n), (rsa, csa), b_packed, add);
    // B in place is copied a block at a time to an aligned panel wherever four row tiles or
    // more read the block (its rows start wherever the caller's buffer and strides put them),
    // unless it already lies as well as a panel; for fewer tiles, the copy costs more than the
    // aligned loads save.
    crate::product_rates::timed(shape, || {
        if !b_packed && !b.lies_like_a_panel(k, nr) && m >= 4 * mr {
            crate::host_parts::with_reused(&B_PANEL, |panel| {
                panel.grow_to(KC * nr);
                run(Some(panel.as_mut_slice().as_mut_ptr()))
            })
        } else {
            run(None)
        }
    })
}

/// A product's shape as [`crate::product_rates`] records it.
fn product_shape(
    (m, k, n): (usize, usize, usize),
    (rsa, csa): (usize, usize),
    b_packed: bool,
    accumulates: bool,
) -> crate::product_rates::Shape {
    let a = match (rsa, csa) {
        (1, _) => "transposed",
        (_, 1) => "rows",
        _ => "strided",
    };
    crate::product_rates::Shape {
        m,
        k,
        n,
        a,
        b_packed,
        accumulates,
    }
}

/// B (k x n) copied once into the blocks the own kernel of a level streams: panels of 256 rows
/// (a block of k) by the kernel's width (64 columns at AVX-512, 16 at AVX2), each contiguous.
/// For a B that many products read, the LSTM's weights above all (every step's recurrence
/// reads W_hh): read in place, B's rows 512 B or more apart fall in a few of L1's sets and
/// evict each other, so every product streamed them from L2; a panel's rows do not. The
/// product is the same sum in the same order as with B in place: the same bits.
#[derive(Clone, Debug)]
pub struct PackedB {
    level: KernelLevel,
    k: usize,
    n: usize,
    /// The panels' width; 0 where B is kept row major instead (for matrixmultiply at the
    /// portable level, and for fewer than 8 columns, which no own kernel takes).
    nr: usize,
    values: AlignedFloats,
}

impl PackedB {
    /// B[p, j] = `b[p * rsb + j * csb]`, laid out for the level in force.
    pub fn new(k: usize, n: usize, b: &[f32], strides: (usize, usize)) -> PackedB {
        PackedB::at_level(kernel_level(), k, n, b, strides)
    }

    /// [`PackedB::new`] for a given level (which the CPU must support).
    pub fn at_level(
        level: KernelLevel,
        k: usize,
        n: usize,
        b: &[f32],
        (rsb, csb): (usize, usize),
    ) -> PackedB {
        assert!(
            k == 0 || n == 0 || (k - 1) * rsb + (n - 1) * csb < b.len(),
            "packed operand too small"
        );
        let nr = match level {
            _ if n < 8 || !cfg!(target_arch = "x86_64") => 0,
            KernelLevel::Avx512 => 64,
            KernelLevel::Avx2 => 16,
            KernelLevel::Portable => 0,
        };
        let at = |p: usize, j: usize| b[p * rsb + j * csb];
        let values = if nr == 0 {
            let mut values = AlignedFloats::zeros(k * n);
            for (i, slot) in values.as_mut_slice().iter_mut().enumerate() {
                *slot = at(i / n, i % n);
            }
            values
        } else {
            let width = n.div_ceil(nr) * nr;
            let mut values = AlignedFloats::zeros(k * width);
            let slots = values.as_mut_slice();
            let mut k0 = 0;
            while k0 < k {
                let kc = KC.min(k - k0);
                for (q, j0) in (0..n).step_by(nr).enumerate() {
                    let cols = nr.min(n - j0);
                    let panel = &mut slots[k0 * width + q * kc * nr..][..kc * nr];
                    for (p, row) in panel.chunks_exact_mut(nr).enumerate() {
                        for (j, slot) in row[..cols].iter_mut().enumerate() {
                            *slot = at(k0 + p, j0 + j);
                        }
                    }
                }
                k0 += kc;
            }
            values
        };
        PackedB {
            level,
            k,
            n,
            nr,
            values,
        }
    }

    pub fn rows(&self) -> usize {
        self.k
    }

    pub fn columns(&self) -> usize {
        self.n
    }
}

/// C (m x n) = A * B + beta * C as [`gemm`], for a B packed by [`PackedB`], at the level it was
/// packed for.
pub fn gemm_packed(
    m: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &PackedB,
    beta: f32,
    c: &mut [f32],
) {
    assert!(beta == 0.0 || beta == 1.0, "gemm takes beta 0 or 1");
    let start = if beta == 0.0 { Onto::Zero } else { Onto::C };
    gemm_packed_from(m, a, (rsa, csa), b, start, c);
}

/// C (m x n) = `row` on every row + A * B, for a B packed by [`PackedB`]: the bits of `row`
/// copied into each row of C and then [`gemm_packed`] with beta 1, without that copy where the
/// own kernels run.
pub fn gemm_packed_onto_row(
    m: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &PackedB,
    row: &[f32],
    c: &mut [f32],
) {
    assert_eq!(row.len(), b.n, "the row added to C is n wide");
    gemm_packed_from(m, a, (rsa, csa), b, Onto::Row(row), c);
}

/// Where C starts for [`gemm_packed_from`], before the kernels' [`Start`].
enum Onto<'a> {
    Zero,
    C,
    Row(&'a [f32]),
}

/// [`gemm_packed`] and [`gemm_packed_onto_row`]: the own kernels where the panels are theirs,
/// matrixmultiply (the row copied into C first) otherwise.
fn gemm_packed_from(
    m: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &PackedB,
    start: Onto,
    c: &mut [f32],
) {
    let (k, n) = (b.k, b.n);
    if b.nr == 0 || m == 0 || k == 0 {
        let beta = match start {
            Onto::Zero => 0.0,
            Onto::C => 1.0,
            Onto::Row(row) => {
                for c_row in c[..m * n].chunks_exact_mut(n) {
                    c_row.copy_from_slice(row);
                }
                1.0
            }
        };
        let values = b.values.as_slice();
        return gemm_at_level(b.level, m, k, n, a, (rsa, csa), values, (n, 1), beta, c);
    }
    assert!(
        (m - 1) * rsa + (k - 1) * csa < a.len(),
        "gemm operand too small"
    );
    assert!(c.len() >= m * n, "gemm output too small");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the asserts above keep A's and C's indices inside their slices, the panels hold
    // every block the kernel reads (nr is the kernel's width: `at_level`), and `c` cannot
    // alias `a` or the panels.
    unsafe {
        own_kernel(
            b.level,
            m,
            k,
            n,
            a,
            (rsa, csa),
            Operand::Panels(b.values.as_slice().as_ptr()),
            match start {
                Onto::Zero => Start::Zero,
                Onto::C => Start::C,
                Onto::Row(row) => Start::Row(row.as_ptr()),
            },
            c,
        )
    };
}

/// C's rows `m` cut into as many ranges as rayon's pool has threads, each range's product run
/// by `product(rows, A from the range's first row, C's rows)` side by side.
fn in_row_parts(
    m: usize,
    n: usize,
    a: &[f32],
    rsa: usize,
    c: &mut [f32],
    product: impl Fn(usize, &[f32], &mut [f32]) + Sync,
) {
    let rows = m.div_ceil(rayon::current_num_threads().max(1));
    crate::host_parts::product_by_row_blocks((m, n), rows, (a, rsa), c, product);
}

/// [`gemm`] with C's rows shared out over rayon's pool, for the products outside the batch
/// parts (the regressor's, over every state at once). The same bits as one call, whatever the
/// number of threads: each element of C sums its terms alike whichever rows share its call.
#[allow(clippy::too_many_arguments)]
pub fn gemm_in_parts(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    b_strides: (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    in_row_parts(m, n, a, rsa, c, |rows, a, c| {
        gemm(rows, k, n, a, (rsa, csa), b, b_strides, beta, c)
    });
}

/// [`gemm_packed`] with C's rows shared out over rayon's pool, as [`gemm_in_parts`].
pub fn gemm_packed_in_parts(
    m: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &PackedB,
    beta: f32,
    c: &mut [f32],
) {
    in_row_parts(m, b.n, a, rsa, c, |rows, a, c| {
        gemm_packed(rows, a, (rsa, csa), b, beta, c)
    });
}

/// `fn $name(args) { body }` whose body is compiled three times: for AVX-512 (16 lanes for the
/// loops the compiler vectorises), for AVX2 (8 lanes) and as plain code (SSE2's 4 on x86-64),
/// run by the level in force. The bits are the same at every level: Rust fuses no separate
/// multiply and add, and reorders no sum.
macro_rules! multiversioned {
    ($(#[$attr:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512($($arg: $ty),*) {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2($($arg: $ty),*) {
                    body($($arg),*)
                }
                match $crate::host_gemm::kernel_level() {
                    // SAFETY: a level is in force only where the CPU has its features.
                    $crate::host_gemm::KernelLevel::Avx512 => return unsafe { avx512($($arg),*) },
                    $crate::host_gemm::KernelLevel::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::host_gemm::KernelLevel::Portable => {}
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use multiversioned;

#[cfg(test)]
mod tests {
    #[cfg(target_arch = "x86_64")]
    use super::{avx2, Operand};
    use super::{
        gemm, gemm_at_level, gemm_in_parts, gemm_packed, gemm_packed_in_parts,
        gemm_packed_onto_row, supported_kernel_levels, KernelLevel, PackedB,
    };
    use crate::rng::SplitMix64;

    fn naive(
        (m, k, n): (usize, usize, usize),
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

    /// The operand layouts the host kernels pass (A's strides, B's strides) for an m x k by
    /// k x n product: A by rows, transposed (weight gradients), as overlapping rows (the
    /// convolutions), by rows of a wider matrix and with neither stride 1; B by rows, by rows of a wider matrix (the
    /// regressor's latent columns of W1) and by columns (matrixmultiply's at every level).
    fn layouts(m: usize, k: usize, n: usize) -> Vec<((usize, usize), (usize, usize))> {
        let overlapping = (k / 3).max(1);
        vec![
            ((k, 1), (n, 1)),
            ((1, m), (n, 1)),
            ((overlapping, 1), (n, 1)),
            ((k + 3, 1), (n + 2, 1)),
            ((1, m + 1), (n + 5, 1)),
            ((2 * k + 1, 2), (n, 1)),
            ((k, 1), (1, k)),
            ((1, m), (1, k)),
        ]
    }

    /// Elements of the operands, in [-0.5, 0.5).
    fn random(rng: &mut SplitMix64, len: usize) -> Vec<f32> {
        (0..len).map(|_| rng.uniform() as f32 - 0.5).collect()
    }

    /// Shapes around the kernels' edges (6 rows; 8, 16 and 64 columns; 256 steps of k) and the
    /// tracker's own (a batch part of the recurrence, g_loc's second convolution over a block,
    /// the LSTM's weight gradient over a few steps), and last one whose A is larger than
    /// `A_BLOCK_BYTES` over several column tiles, which runs in blocks of rows.
    const SHAPES: [(usize, usize, usize); 15] = [
        (1, 1, 8),
        (5, 2, 9),
        (7, 3, 17),
        (6, 8, 16),
        (11, 7, 24),
        (13, 300, 64),
        (6, 257, 130),
        (20, 5, 3),
        (12, 513, 72),
        (33, 64, 512),
        (19, 31, 100),
        (16, 128, 512),
        (64, 192, 64),
        (512, 96, 128),
        (1100, 300, 40),
    ];

    /// Every level this CPU runs, on every shape and layout, with beta 0 and 1, within the
    /// rounding of a k-term f32 sum of products of elements below 0.5 in size.
    #[test]
    fn products_match_a_naive_loop_at_every_level_layout_and_edge() {
        let levels = supported_kernel_levels();
        assert!(levels.contains(&KernelLevel::Portable));
        let mut rng = SplitMix64::new(7);
        for (m, k, n) in SHAPES {
            for (sa, sb) in layouts(m, k, n) {
                let a = random(&mut rng, (m - 1) * sa.0 + (k - 1) * sa.1 + 1);
                let b = random(&mut rng, (k - 1) * sb.0 + (n - 1) * sb.1 + 1);
                let expected = naive((m, k, n), &a, sa, &b, sb);
                let start = random(&mut rng, m * n);
                for beta in [0.0f32, 1.0] {
                    for &level in &levels {
                        let mut c = start.clone();
                        gemm_at_level(level, m, k, n, &a, sa, &b, sb, beta, &mut c);
                        for (idx, (&got, &want)) in c.iter().zip(&expected).enumerate() {
                            let want = want + beta as f64 * start[idx] as f64;
                            assert!(
                                (got as f64 - want).abs() <= 1e-5 * (1.0 + k as f64).sqrt(),
                                "{level:?} m {m} k {k} n {n} strides {sa:?} {sb:?} beta {beta} \
                                 at {idx}: {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// Where the operands lie (which the allocator decides: a B block is copied to an aligned
    /// panel for some products and read in place for others) never changes a product's bits.
    #[test]
    fn a_products_bits_do_not_depend_on_where_its_operands_lie() {
        let mut rng = SplitMix64::new(13);
        for (m, k, n) in [(3, 300, 72), (16, 300, 72), (40, 100, 130)] {
            let a = random(&mut rng, m * k);
            let b = random(&mut rng, k * n);
            for level in supported_kernel_levels() {
                let mut first: Option<Vec<u32>> = None;
                for shift in 0..5 {
                    let mut at_a = vec![0.0f32; shift + a.len()];
                    at_a[shift..].copy_from_slice(&a);
                    let mut at_b = vec![0.0f32; shift + b.len()];
                    at_b[shift..].copy_from_slice(&b);
                    let mut c = vec![0.0f32; m * n];
                    let (a, b) = (&at_a[shift..], &at_b[shift..]);
                    gemm_at_level(level, m, k, n, a, (k, 1), b, (n, 1), 0.0, &mut c);
                    let bits: Vec<u32> = c.iter().map(|v| v.to_bits()).collect();
                    match &first {
                        None => first = Some(bits),
                        Some(first) => assert!(
                            *first == bits,
                            "{level:?} m {m}: operands shifted by {shift} floats changed the bits"
                        ),
                    }
                }
            }
        }
    }

    /// A B that lies like a panel (its rows on cache lines, its block within L1), read in place,
    /// gives the bits of the same B a float off its line, which is copied to a panel first.
    #[test]
    fn a_b_read_in_place_gives_the_bits_of_its_copy_to_a_panel() {
        let mut rng = SplitMix64::new(23);
        for (m, k, n) in [(40, 120, 64), (64, 200, 32), (30, 300, 16)] {
            let a = random(&mut rng, m * k);
            let b = random(&mut rng, k * n);
            let mut buffer = vec![0.0f32; b.len() + 32];
            let aligned = buffer.as_ptr().align_offset(64);
            // The two placements take the two paths: in place, and copied to a panel.
            #[cfg(target_arch = "x86_64")]
            for (at, in_place) in [(aligned, true), (aligned + 1, false)] {
                let b = Operand::Rows {
                    b: buffer[at..].as_ptr(),
                    rsb: n,
                };
                assert_eq!(
                    b.lies_like_a_panel(k, avx2::NR),
                    in_place,
                    "k {k} n {n} at {at}"
                );
            }
            for level in supported_kernel_levels() {
                let mut bits = Vec::new();
                for at in [aligned, aligned + 1] {
                    buffer[at..at + b.len()].copy_from_slice(&b);
                    let mut c = vec![0.0f32; m * n];
                    let b = &buffer[at..at + b.len()];
                    gemm_at_level(level, m, k, n, &a, (1, m), b, (n, 1), 0.0, &mut c);
                    bits.push(c.iter().map(|v| v.to_bits()).collect::<Vec<u32>>());
                }
                assert!(bits[0] == bits[1], "{level:?} m {m} k {k} n {n}");
            }
        }
    }

    /// The AVX2 and AVX-512 kernels sum each element's terms in the same order: the same bits.
    #[test]
    fn the_avx2_and_avx512_products_give_the_same_bits() {
        if !(KernelLevel::Avx512.is_supported() && KernelLevel::Avx2.is_supported()) {
            eprintln!(
                "skipped: this CPU lacks AVX-512 (or AVX2 + FMA), \
                 so its two own kernels cannot be compared"
            );
            return;
        }
        let mut rng = SplitMix64::new(11);
        for (m, k, n) in SHAPES {
            for (sa, sb) in layouts(m, k, n) {
                let a = random(&mut rng, (m - 1) * sa.0 + (k - 1) * sa.1 + 1);
                let b = random(&mut rng, (k - 1) * sb.0 + (n - 1) * sb.1 + 1);
                let start = random(&mut rng, m * n);
                for beta in [0.0f32, 1.0] {
                    let mut wide = start.clone();
                    gemm_at_level(
                        KernelLevel::Avx512,
                        m,
                        k,
                        n,
                        &a,
                        sa,
                        &b,
                        sb,
                        beta,
                        &mut wide,
                    );
                    let mut narrow = start.clone();
                    gemm_at_level(
                        KernelLevel::Avx2,
                        m,
                        k,
                        n,
                        &a,
                        sa,
                        &b,
                        sb,
                        beta,
                        &mut narrow,
                    );
                    let same = wide
                        .iter()
                        .zip(&narrow)
                        .all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "m {m} k {k} n {n} strides {sa:?} {sb:?} beta {beta}");
                }
            }
        }
    }

    /// A packed B gives the bits of the same B laid out by rows and read in place, at every
    /// level, shape, layout of A and of the B packed (by rows, by rows of a wider matrix, by
    /// columns) and beta; k spans several of the panels' 256-row blocks and n ends inside a
    /// panel.
    #[test]
    fn a_packed_operand_gives_the_bits_of_the_operand_in_place() {
        let mut rng = SplitMix64::new(13);
        let shapes = SHAPES
            .iter()
            .copied()
            .chain([(40, 600, 200), (3, 1100, 70)]);
        for (m, k, n) in shapes {
            for (sa, sb) in layouts(m, k, n) {
                let a = random(&mut rng, (m - 1) * sa.0 + (k - 1) * sa.1 + 1);
                let b = random(&mut rng, (k - 1) * sb.0 + (n - 1) * sb.1 + 1);
                let rows: Vec<f32> = (0..k * n).map(|i| b[i / n * sb.0 + i % n * sb.1]).collect();
                let start = random(&mut rng, m * n);
                for &level in &supported_kernel_levels() {
                    let packed = PackedB::at_level(level, k, n, &b, sb);
                    assert_eq!((packed.rows(), packed.columns()), (k, n));
                    for beta in [0.0f32, 1.0] {
                        let mut in_place = start.clone();
                        gemm_at_level(level, m, k, n, &a, sa, &rows, (n, 1), beta, &mut in_place);
                        let mut from_panels = start.clone();
                        gemm_packed(m, &a, sa, &packed, beta, &mut from_panels);
                        let same = in_place
                            .iter()
                            .zip(&from_panels)
                            .all(|(x, y)| x.to_bits() == y.to_bits());
                        assert!(
                            same,
                            "{level:?} m {m} k {k} n {n} strides {sa:?} {sb:?} beta {beta}"
                        );
                    }
                }
            }
        }
    }

    /// A row added to every row of C in the kernels' stores gives the bits of the row copied
    /// into C first and a product with beta 1, at every level, for n across and inside the
    /// kernels' widths and k across several of their blocks.
    #[test]
    fn a_product_onto_a_row_gives_the_bits_of_the_row_copied_first() {
        let mut rng = SplitMix64::new(19);
        for (m, k, n) in [
            (1, 1, 8),
            (7, 3, 17),
            (16, 64, 512),
            (13, 300, 64),
            (40, 600, 200),
        ] {
            for (sa, sb) in layouts(m, k, n) {
                let a = random(&mut rng, (m - 1) * sa.0 + (k - 1) * sa.1 + 1);
                let b = random(&mut rng, (k - 1) * sb.0 + (n - 1) * sb.1 + 1);
                let row = random(&mut rng, n);
                for &level in &supported_kernel_levels() {
                    let packed = PackedB::at_level(level, k, n, &b, sb);
                    let mut copied: Vec<f32> = row.repeat(m);
                    gemm_packed(m, &a, sa, &packed, 1.0, &mut copied);
                    let mut onto = random(&mut rng, m * n);
                    gemm_packed_onto_row(m, &a, sa, &packed, &row, &mut onto);
                    let same = copied
                        .iter()
                        .zip(&onto)
                        .all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "{level:?} m {m} k {k} n {n} strides {sa:?} {sb:?}");
                }
            }
        }
    }

    /// Rows shared out over 1 to 5 threads give the bits of one call, B in place and packed, at
    /// the level in force.
    #[test]
    fn products_in_row_parts_give_the_bits_of_one_call_at_any_thread_count() {
        let mut rng = SplitMix64::new(17);
        for (m, k, n) in [(1, 5, 9), (13, 300, 64), (97, 64, 70), (3200, 64, 64)] {
            for (sa, sb) in layouts(m, k, n) {
                let a = random(&mut rng, (m - 1) * sa.0 + (k - 1) * sa.1 + 1);
                let b = random(&mut rng, (k - 1) * sb.0 + (n - 1) * sb.1 + 1);
                let packed = PackedB::new(k, n, &b, sb);
                let start = random(&mut rng, m * n);
                for beta in [0.0f32, 1.0] {
                    let mut one = start.clone();
                    gemm(m, k, n, &a, sa, &b, sb, beta, &mut one);
                    let mut one_packed = start.clone();
                    gemm_packed(m, &a, sa, &packed, beta, &mut one_packed);
                    for threads in 1..=5 {
                        let pool = rayon::ThreadPoolBuilder::new()
                            .num_threads(threads)
                            .build()
                            .unwrap();
                        let (mut parts, mut packed_parts) = (start.clone(), start.clone());
                        pool.install(|| {
                            gemm_in_parts(m, k, n, &a, sa, &b, sb, beta, &mut parts);
                            gemm_packed_in_parts(m, &a, sa, &packed, beta, &mut packed_parts);
                        });
                        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                        let what = format!("m {m} k {k} n {n} {sa:?} {sb:?} beta {beta} {threads}");
                        assert_eq!(bits(&parts), bits(&one), "{what}");
                        assert_eq!(bits(&packed_parts), bits(&one_packed), "{what} packed");
                    }
                }
            }
        }
        // No terms to sum (k = 0, A empty): C is cleared with beta 0, kept with beta 1.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            let mut c = vec![1.0f32; 7 * 9];
            gemm_in_parts(7, 0, 9, &[], (1, 7), &[], (9, 1), 1.0, &mut c);
            assert!(c.iter().all(|&v| v == 1.0));
            gemm_in_parts(7, 0, 9, &[], (1, 7), &[], (9, 1), 0.0, &mut c);
            assert!(c.iter().all(|&v| v == 0.0));
        });
    }

    #[test]
    fn overlapping_rows_of_a_read_as_a_sliding_window() {
        // Row i of A starts at a[i]: the layout the convolutions use instead of copies.
        let a: Vec<f32> = (0..10).map(|v| v as f32).collect();
        let b = vec![1.0f32; 3 * 16];
        for level in supported_kernel_levels() {
            let mut c = vec![0.0f32; 8 * 16];
            gemm_at_level(level, 8, 3, 16, &a, (1, 1), &b, (16, 1), 0.0, &mut c);
            for i in 0..8 {
                assert_eq!(c[i * 16], (3 * i + 3) as f32, "{level:?}");
            }
        }
    }

    #[test]
    fn levels_parse_by_name_and_the_cpu_runs_the_portable_one() {
        for level in KernelLevel::ALL {
            assert_eq!(KernelLevel::from_name(level.name()), Some(level));
        }
        assert_eq!(KernelLevel::from_name("sse"), None);
        assert!(KernelLevel::Portable.is_supported());
        // Every level below a supported one is supported: AVX-512 CPUs have AVX2 and FMA.
        let levels = supported_kernel_levels();
        assert_eq!(levels.last(), Some(&KernelLevel::Portable));
        assert!(levels.windows(2).all(|w| w[0] as u8 == w[1] as u8 + 1));
    }
}
