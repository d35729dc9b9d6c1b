//! The loops every solve spends its time in, over f32 cost matrices: log-sum-exps along rows and
//! along columns of a row-major matrix, and the rows of a plan with their sums. Each is compiled
//! for AVX-512 where the CPU has it (16 lanes of f32) and as plain code elsewhere, with the same
//! bits either way; sums of exponentials accumulate in f32 over a few terms, then in f64 lanes.

/// `e^x` in f32 without a branch or a library call, so that a loop of it vectorises: Cephes'
/// `expf` (range reduction by ln 2 in two parts, a degree-6 polynomial), relative error below
/// 2e-7 for `-87 <= x <= 88`; arguments below -87 give about 1e-38, not 0.
#[inline(always)]
pub(super) fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // Adding and taking away 1.5 * 2^23 rounds to the nearest integer (|t| < 2^22).
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let rounded = x * LOG2E + ROUND;
    let k = rounded - ROUND;
    // The integer sits in the low mantissa bits of `rounded`: 2^k without a conversion.
    // Wrapping: the values cannot overflow, and a checked operation would keep the loop scalar.
    let k_bits = rounded.to_bits().wrapping_sub(ROUND.to_bits());
    let r = x - k * 0.693_359_4 - k * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 5.000_000_1e-1;
    let p = p * r * r + r + 1.0;
    f32::from_bits(k_bits.wrapping_add(127) << 23) * p
}

/// Lanes of the row loops: one AVX-512 vector of f32.
const LANES: usize = 16;

/// Terms each f32 lane adds before its sum joins the f64 one: few enough that f32's rounding
/// stays below 1e-6 of the sum, many enough that the conversions leave the loop (converting
/// every term kept the loops at 8 lanes).
const F32_TERMS: usize = 8;

/// Columns of one block of the column log-sum-exp: four vectors, whose maxima and f64 sums stay
/// in registers while the block's rows stream past.
pub(super) const COLUMN_BLOCK: usize = 64;

crate::host_gemm::multiversioned! {
    /// `log sum_k exp(h_k - c_k / eps)` for one row: the maximum and the exponentials in 16
    /// lanes of f32, the sum of each lane in f64.
    fn log_sum_exp_row_f32(h: &[f32], c: &[f32], inverse_epsilon: f32, out: &mut f64) {
        let n = h.len().min(c.len());
        let (h, c) = (&h[..n], &c[..n]);
        let split = n - n % LANES;
        let mut lanes = [f32::NEG_INFINITY; LANES];
        for (hc, cc) in h[..split].chunks_exact(LANES).zip(c[..split].chunks_exact(LANES)) {
            let (hc, cc): (&[f32; LANES], &[f32; LANES]) =
                (hc.try_into().expect("a chunk"), cc.try_into().expect("a chunk"));
            for l in 0..LANES {
                let z = hc[l] - cc[l] * inverse_epsilon;
                lanes[l] = if z > lanes[l] { z } else { lanes[l] };
            }
        }
        let mut max = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for k in split..n {
            max = max.max(h[k] - c[k] * inverse_epsilon);
        }
        if !max.is_finite() {
            *out = f64::from(max);
            return;
        }
        let mut sums = [0.0f64; LANES];
        let block = LANES * F32_TERMS;
        for (hb, cb) in h[..split].chunks(block).zip(c[..split].chunks(block)) {
            let mut partial = [0.0f32; LANES];
            for (hc, cc) in hb.chunks_exact(LANES).zip(cb.chunks_exact(LANES)) {
                let (hc, cc): (&[f32; LANES], &[f32; LANES]) =
                    (hc.try_into().expect("a chunk"), cc.try_into().expect("a chunk"));
                for l in 0..LANES {
                    partial[l] += exp_f32(hc[l] - cc[l] * inverse_epsilon - max);
                }
            }
            for l in 0..LANES {
                sums[l] += f64::from(partial[l]);
            }
        }
        let mut sum: f64 = sums.iter().sum();
        for k in split..n {
            sum += f64::from(exp_f32(h[k] - c[k] * inverse_epsilon - max));
        }
        *out = f64::from(max) + sum.ln();
    }
}

crate::host_gemm::multiversioned! {
    /// `log sum_i exp(h_i - C_ij / eps)` for the columns `start..start + out.len()` (at most
    /// [`COLUMN_BLOCK`]) of the row-major `costs`, `columns` wide: the rows stream past in
    /// order and every column of the block is a lane, so no transposed copy is needed.
    fn log_sum_exp_columns_f32(
        h: &[f32],
        costs: &[f32],
        columns: usize,
        start: usize,
        inverse_epsilon: f32,
        out: &mut [f64],
    ) {
        debug_assert!(out.len() <= COLUMN_BLOCK, "a block holds at most COLUMN_BLOCK columns");
        let width = out.len().min(COLUMN_BLOCK);
        let mut maxima = [f32::NEG_INFINITY; COLUMN_BLOCK];
        for (i, &hi) in h.iter().enumerate() {
            let row = &costs[i * columns + start..i * columns + start + width];
            if let Ok(row) = <&[f32; COLUMN_BLOCK]>::try_from(row) {
                // A whole block's maxima stay in registers. Over a slice they are memory, and
                // the select that keeps `*m` compiles to a masked store, which AMD's cores run
                // microcoded.
                for (m, &c) in maxima.iter_mut().zip(row) {
                    let z = hi - c * inverse_epsilon;
                    *m = if z > *m { z } else { *m };
                }
                continue;
            }
            for (m, &c) in maxima[..width].iter_mut().zip(row) {
                let z = hi - c * inverse_epsilon;
                *m = if z > *m { z } else { *m };
            }
        }
        let mut sums = [0.0f64; COLUMN_BLOCK];
        for first in (0..h.len()).step_by(F32_TERMS) {
            let mut partial = [0.0f32; COLUMN_BLOCK];
            for (i, &hi) in h.iter().enumerate().skip(first).take(F32_TERMS) {
                let row = &costs[i * columns + start..i * columns + start + width];
                for ((s, &c), &m) in partial[..width].iter_mut().zip(row).zip(&maxima[..width]) {
                    *s += exp_f32(hi - c * inverse_epsilon - m);
                }
            }
            for (s, p) in sums[..width].iter_mut().zip(&partial[..width]) {
                *s += f64::from(*p);
            }
        }
        for ((o, s), m) in out.iter_mut().zip(&sums[..width]).zip(&maxima[..width]) {
            *o = if m.is_finite() { f64::from(*m) + s.ln() } else { f64::from(*m) };
        }
    }
}

crate::host_gemm::multiversioned! {
    /// One row of a plan, `P_j = exp(log_u + log_v_j - c_j / eps)`, with its sum and its
    /// `sum_j P_j c_j` in f64 (`sums`).
    fn plan_row_f32(
        log_u: f32,
        log_v: &[f32],
        c: &[f32],
        inverse_epsilon: f32,
        plan: &mut [f32],
        sums: &mut [f64; 2],
    ) {
        let mut mass = [0.0f64; LANES];
        let mut linear = [0.0f64; LANES];
        let n = plan.len().min(c.len()).min(log_v.len());
        let split = n - n % LANES;
        let block = LANES * F32_TERMS;
        for ((pb, vb), cb) in plan[..split]
            .chunks_mut(block)
            .zip(log_v[..split].chunks(block))
            .zip(c[..split].chunks(block))
        {
            let (mut partial_mass, mut partial_linear) = ([0.0f32; LANES], [0.0f32; LANES]);
            for ((pc, vc), cc) in pb
                .chunks_exact_mut(LANES)
                .zip(vb.chunks_exact(LANES))
                .zip(cb.chunks_exact(LANES))
            {
                for l in 0..LANES {
                    let p = exp_f32(log_u + vc[l] - cc[l] * inverse_epsilon);
                    pc[l] = p;
                    partial_mass[l] += p;
                    partial_linear[l] += p * cc[l];
                }
            }
            for l in 0..LANES {
                mass[l] += f64::from(partial_mass[l]);
                linear[l] += f64::from(partial_linear[l]);
            }
        }
        let (mut mass_sum, mut linear_sum): (f64, f64) = (mass.iter().sum(), linear.iter().sum());
        for k in split..n {
            let p = exp_f32(log_u + log_v[k] - c[k] * inverse_epsilon);
            plan[k] = p;
            mass_sum += f64::from(p);
            linear_sum += f64::from(p * c[k]);
        }
        *sums = [mass_sum, linear_sum];
    }
}

pub(super) fn log_sum_exp_row(h: &[f32], c: &[f32], inverse_epsilon: f32) -> f64 {
    let mut out = 0.0;
    log_sum_exp_row_f32(h, c, inverse_epsilon, &mut out);
    out
}

pub(super) fn log_sum_exp_columns(
    h: &[f32],
    costs: &[f32],
    columns: usize,
    start: usize,
    inverse_epsilon: f32,
    out: &mut [f64],
) {
    log_sum_exp_columns_f32(h, costs, columns, start, inverse_epsilon, out);
}

pub(super) fn plan_row(
    log_u: f32,
    log_v: &[f32],
    c: &[f32],
    inverse_epsilon: f32,
    plan: &mut [f32],
) -> [f64; 2] {
    let mut sums = [0.0; 2];
    plan_row_f32(log_u, log_v, c, inverse_epsilon, plan, &mut sums);
    sums
}
