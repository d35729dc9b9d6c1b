//! Entropic optimal transport between two point clouds with uniform weights, in the log domain,
//! and the debiased Sinkhorn divergence (Feydy et al., AISTATS 2019) with its gradient.
//!
//! Conventions (those of POT's `ot.dist`, `ot.sinkhorn(..., method="sinkhorn_log")` and
//! `ot.solve`): the cost is `C_ij = |x_i - y_j|^2` (no 1/2), the problem is
//! `OT_eps = min <P, C> + eps KL(P | a x b)` over plans with marginals `a = 1/n`, `b = 1/m`, and
//! the plan is `P_ij = exp(lu_i + lv_j - C_ij / eps)`. Three numbers come out of one solve:
//!
//! - [`Transport::value`], the full entropic value `<a, f> + <b, g>` (the dual value, equal to
//!   the primal with the KL term at the optimum; POT's `ot.solve(...).value`);
//! - [`Transport::linear_value`], `<P, C>` alone (POT's `ot.sinkhorn2`, DeepJDOT's loss);
//! - the plan itself.
//!
//! The divergence `S = OT(x, y) - OT(x, x) / 2 - OT(y, y) / 2` takes the full values (the same
//! combination of linear parts, POT's `empirical_sinkhorn_divergence`, is another number, kept as
//! [`Divergence::linear_combination`]). Its gradient with respect to every point
//! goes through the fixed plans (envelope theorem: at the optimum the plan's own change does not
//! move the value), so nothing is stored per iteration and memory does not grow with them.
//!
//! Precision: the cost matrix is kept in `C` (f32 for training, f64 where a test compares with
//! POT to 1e-9); potentials, log-sum-exp accumulations, values and gradients are f64.
//!
//! The cross problem iterates as POT does (columns, then rows; every `check_every` iterations,
//! from iteration 0, the Euclidean norm of the column marginals' error after the row update).
//! The self problems `OT(x, x)` have symmetric potentials and take the averaged symmetric update
//! `f <- (f + softmin(f)) / 2`, which converges in a few iterations.

use rayon::prelude::*;

/// The element type of a cost matrix, and the log-sum-exp over one of its rows in that precision.
pub trait CostScalar: Copy + Send + Sync + 'static {
    fn from_f64(value: f64) -> Self;
    fn to_f64(self) -> f64;
    /// `log sum_k exp(h_k - c_k / eps)` for `h` already less its maximum (so `h_k <= 0`),
    /// max-subtracted again inside; the sum accumulates in f64.
    fn log_sum_exp(shifted_h: &[Self], costs: &[Self], inverse_epsilon: f64) -> f64;
}

impl CostScalar for f32 {
    fn from_f64(value: f64) -> f32 {
        value as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn log_sum_exp(shifted_h: &[f32], costs: &[f32], inverse_epsilon: f64) -> f64 {
        let mut out = 0.0;
        log_sum_exp_f32(shifted_h, costs, inverse_epsilon as f32, &mut out);
        out
    }
}

impl CostScalar for f64 {
    fn from_f64(value: f64) -> f64 {
        value
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn log_sum_exp(shifted_h: &[f64], costs: &[f64], inverse_epsilon: f64) -> f64 {
        let mut max = f64::NEG_INFINITY;
        for (h, c) in shifted_h.iter().zip(costs) {
            max = max.max(h - c * inverse_epsilon);
        }
        if !max.is_finite() {
            return max;
        }
        let sum: f64 = shifted_h
            .iter()
            .zip(costs)
            .map(|(h, c)| (h - c * inverse_epsilon - max).exp())
            .sum();
        max + sum.ln()
    }
}

/// `e^x` for `x <= 0` in f32 without a branch or a library call, so that a loop of it
/// vectorises: Cephes' `expf` (range reduction by ln 2 in two parts, a degree-6 polynomial),
/// relative error below 2e-7; arguments below -87 give about 1e-38, not 0.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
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

/// Lanes of the loops below: one AVX-512 vector of f32.
const LANES: usize = 16;

crate::host_gemm::multiversioned! {
    /// The f32 log-sum-exp: the maximum and the exponentials in 16 lanes of f32, the sum of
    /// each lane in f64.
    fn log_sum_exp_f32(h: &[f32], c: &[f32], inverse_epsilon: f32, out: &mut f64) {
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
        for (hc, cc) in h[..split].chunks_exact(LANES).zip(c[..split].chunks_exact(LANES)) {
            let (hc, cc): (&[f32; LANES], &[f32; LANES]) =
                (hc.try_into().expect("a chunk"), cc.try_into().expect("a chunk"));
            for l in 0..LANES {
                sums[l] += f64::from(exp_nonpositive(hc[l] - cc[l] * inverse_epsilon - max));
            }
        }
        let mut sum: f64 = sums.iter().sum();
        for k in split..n {
            sum += f64::from(exp_nonpositive(h[k] - c[k] * inverse_epsilon - max));
        }
        *out = f64::from(max) + sum.ln();
    }
}

/// `h` less its maximum, in the cost's precision, and that maximum: what
/// [`CostScalar::log_sum_exp`] takes.
fn shifted<C: CostScalar>(h: &[f64]) -> (f64, Vec<C>) {
    let max = h.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let max = if max.is_finite() { max } else { 0.0 };
    (max, h.iter().map(|v| C::from_f64(v - max)).collect())
}

/// `n` points of dimension `dim`, row after row.
#[derive(Clone, Copy, Debug)]
pub struct Cloud<'a> {
    pub points: &'a [f64],
    pub dim: usize,
}

impl<'a> Cloud<'a> {
    pub fn new(points: &'a [f64], dim: usize) -> Cloud<'a> {
        assert!(
            dim > 0 && points.len() % dim == 0,
            "points come in rows of `dim`"
        );
        Cloud { points, dim }
    }
    pub fn len(&self) -> usize {
        self.points.len() / self.dim
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    fn point(&self, i: usize) -> &[f64] {
        &self.points[i * self.dim..(i + 1) * self.dim]
    }

    /// The mean squared distance between this cloud's points and another's (the mean of their
    /// cost matrix) without forming it: `mean |x|^2 + mean |y|^2 - 2 mean(x) . mean(y)`. The
    /// scale relative epsilons are taken against, once per step.
    pub fn mean_squared_distance(&self, other: &Cloud<'_>) -> f64 {
        assert_eq!(self.dim, other.dim, "both clouds have the same dimension");
        let moments = |c: &Cloud<'_>| {
            let mut mean = vec![0.0; c.dim];
            let mut norms = 0.0;
            for i in 0..c.len() {
                for (m, v) in mean.iter_mut().zip(c.point(i)) {
                    *m += v;
                    norms += v * v;
                }
            }
            let n = c.len().max(1) as f64;
            mean.iter_mut().for_each(|m| *m /= n);
            (mean, norms / n)
        };
        let ((mx, nx), (my, ny)) = (moments(self), moments(other));
        let cross: f64 = mx.iter().zip(&my).map(|(a, b)| a * b).sum();
        (nx + ny - 2.0 * cross).max(0.0)
    }
}

/// How a Sinkhorn solve runs and when it stops.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SinkhornConfig {
    /// The entropic regularisation, in the cost's units.
    pub epsilon: f64,
    pub max_iterations: usize,
    /// Stop once the marginal error (Euclidean norm) is below this.
    pub tolerance: f64,
    /// The marginal error is checked every so many iterations (and at iteration 0).
    pub check_every: usize,
    /// Epsilon scaling (annealing), geomloss's way: before iterating at `epsilon`, one update
    /// per stage at epsilons falling from the largest cost by this factor (0.5 to 0.95), the
    /// potentials carried from stage to stage: a warm start for small epsilons (25-45 % fewer
    /// iterations to the same optimum in the tests; the tail at the final epsilon remains).
    pub scaling: Option<f64>,
}

impl SinkhornConfig {
    /// POT's defaults (`numItermax=1000`, `stopThr=1e-9`, a check every 10 iterations).
    pub fn new(epsilon: f64) -> SinkhornConfig {
        SinkhornConfig {
            epsilon,
            max_iterations: 1000,
            tolerance: 1e-9,
            check_every: 10,
            scaling: None,
        }
    }

    /// The epsilons of the annealing stages before `epsilon`: from `start` down, by `factor`.
    fn stages(&self, start: f64) -> Vec<f64> {
        let mut stages = Vec::new();
        if let Some(factor) = self.scaling.filter(|f| *f > 0.0 && *f < 1.0) {
            let mut eps = start;
            while eps > self.epsilon {
                stages.push(eps);
                eps *= factor;
            }
        }
        stages
    }
}

/// The squared Euclidean cost matrix between two clouds, `rows x columns`, row-major, and its
/// transpose (the column updates read it row by row).
pub struct CostMatrix<C: CostScalar> {
    pub rows: usize,
    pub columns: usize,
    values: Vec<C>,
    transposed: Vec<C>,
}

impl<C: CostScalar> CostMatrix<C> {
    /// `|x_i|^2 + |y_j|^2 - 2 x_i . y_j` by one matrix product in f64, clamped at 0 (round-off),
    /// as POT's `ot.dist` computes it; a cloud against itself has an exact zero diagonal.
    pub fn squared_euclidean(x: &Cloud<'_>, y: &Cloud<'_>) -> CostMatrix<C> {
        assert_eq!(x.dim, y.dim, "both clouds have the same dimension");
        let (rows, columns, d) = (x.len(), y.len(), x.dim);
        let mut products = vec![0.0f64; rows * columns];
        let times = |a: &[f64], b: &[f64], out: &mut [f64], alpha: f64| {
            // SAFETY: a is rows x d, b is columns x d (read transposed), out rows x columns,
            // all row-major and of those lengths.
            unsafe {
                matrixmultiply::dgemm(
                    rows,
                    d,
                    columns,
                    alpha,
                    a.as_ptr(),
                    d as isize,
                    1,
                    b.as_ptr(),
                    1,
                    d as isize,
                    0.0,
                    out.as_mut_ptr(),
                    columns as isize,
                    1,
                );
            }
        };
        times(x.points, y.points, &mut products, -2.0);
        let norms = |c: &Cloud<'_>| -> Vec<f64> {
            (0..c.len())
                .map(|i| c.point(i).iter().map(|v| v * v).sum())
                .collect()
        };
        let (nx, ny) = (norms(x), norms(y));
        let same = std::ptr::eq(x.points, y.points);
        let mut values = vec![C::from_f64(0.0); rows * columns];
        values
            .par_chunks_mut(columns.max(1))
            .zip(products.par_chunks(columns.max(1)))
            .enumerate()
            .for_each(|(i, (row, product))| {
                for (j, (c, p)) in row.iter_mut().zip(product).enumerate() {
                    let d = if same && i == j {
                        0.0
                    } else {
                        (nx[i] + ny[j] + p).max(0.0)
                    };
                    *c = C::from_f64(d);
                }
            });
        let mut transposed = vec![C::from_f64(0.0); rows * columns];
        for i in 0..rows {
            for j in 0..columns {
                transposed[j * rows + i] = values[i * columns + j];
            }
        }
        CostMatrix {
            rows,
            columns,
            values,
            transposed,
        }
    }
    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.values[i * self.columns + j].to_f64()
    }
    fn row(&self, i: usize) -> &[C] {
        &self.values[i * self.columns..(i + 1) * self.columns]
    }
    fn column(&self, j: usize) -> &[C] {
        &self.transposed[j * self.rows..(j + 1) * self.rows]
    }
    /// The largest entry: where epsilon scaling starts.
    pub fn max(&self) -> f64 {
        self.values.iter().map(|c| c.to_f64()).fold(0.0, f64::max)
    }
    /// The mean entry: a scale for epsilon that does not depend on the units of the points.
    pub fn mean(&self) -> f64 {
        self.values.iter().map(|c| c.to_f64()).sum::<f64>() / self.values.len().max(1) as f64
    }
}

/// Which way a half update runs: over the columns (one new value per column) or the rows.
#[derive(Clone, Copy)]
enum Along {
    Columns,
    Rows,
}

/// One half of a log-domain Sinkhorn update: for every column (or row) k,
/// `log_marginal - LSE(h - C_k / eps)` with `h` the other side's log-scalings.
fn half_update<C: CostScalar>(
    cost: &CostMatrix<C>,
    h: &[f64],
    log_marginal: f64,
    inverse_epsilon: f64,
    along: Along,
) -> Vec<f64> {
    let (h_max, h_shifted) = shifted::<C>(h);
    let count = match along {
        Along::Columns => cost.columns,
        Along::Rows => cost.rows,
    };
    (0..count)
        .into_par_iter()
        .map(|k| {
            let line = match along {
                Along::Columns => cost.column(k),
                Along::Rows => cost.row(k),
            };
            log_marginal - h_max - C::log_sum_exp(&h_shifted, line, inverse_epsilon)
        })
        .collect()
}

/// The softmin of a self problem at `eps`: `-eps LSE_k(log a + (f_k - C_ik) / eps)` per row.
fn softmin<C: CostScalar>(cost: &CostMatrix<C>, f: &[f64], eps: f64) -> Vec<f64> {
    let log_a = -(cost.rows as f64).ln();
    let h: Vec<f64> = f.iter().map(|fk| log_a + fk / eps).collect();
    half_update(cost, &h, 0.0, 1.0 / eps, Along::Rows)
        .into_iter()
        .map(|minus_lse| eps * minus_lse)
        .collect()
}

/// A plan from its entries, `rows x columns` row-major.
fn plan_of(rows: usize, columns: usize, entry: impl Fn(usize, usize) -> f64 + Sync) -> Vec<f64> {
    let mut plan = vec![0.0; rows * columns];
    plan.par_chunks_mut(columns.max(1))
        .enumerate()
        .for_each(|(i, row)| {
            for (j, p) in row.iter_mut().enumerate() {
                *p = entry(i, j);
            }
        });
    plan
}

/// How a solve ended.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Convergence {
    /// Iterations at the final epsilon (after any annealing stages).
    pub iterations: usize,
    /// Annealing stages before them (one update each); 0 without epsilon scaling.
    pub annealing_stages: usize,
    /// The last marginal error checked (Euclidean norm).
    pub marginal_error: f64,
    pub converged: bool,
}

/// The solution of the cross problem between two clouds.
pub struct Transport<C: CostScalar> {
    pub cost: CostMatrix<C>,
    pub epsilon: f64,
    /// Log-scalings: `P_ij = exp(lu_i + lv_j - C_ij / eps)`.
    pub log_u: Vec<f64>,
    pub log_v: Vec<f64>,
    pub convergence: Convergence,
}

impl<C: CostScalar> Transport<C> {
    /// Log-domain Sinkhorn from `lu = lv = 0`, in POT's order.
    pub fn solve(x: &Cloud<'_>, y: &Cloud<'_>, config: &SinkhornConfig) -> Transport<C> {
        Self::solve_cost(CostMatrix::squared_euclidean(x, y), config)
    }

    pub fn solve_cost(cost: CostMatrix<C>, config: &SinkhornConfig) -> Transport<C> {
        let (n, m) = (cost.rows, cost.columns);
        let inverse_epsilon = 1.0 / config.epsilon;
        let (log_a, log_b) = (-(n as f64).ln(), -(m as f64).ln());
        let mut log_u = vec![0.0; n];
        let mut log_v = vec![0.0; m];
        let stages = config.stages(cost.max());
        if !stages.is_empty() {
            // Potentials f = eps (lu - log a), g = eps (lv - log b) carry across epsilons.
            let (mut f, mut g) = (vec![0.0; n], vec![0.0; m]);
            for &eps in &stages {
                let lu: Vec<f64> = f.iter().map(|fi| fi / eps + log_a).collect();
                let lv = half_update(&cost, &lu, log_b, 1.0 / eps, Along::Columns);
                let lu = half_update(&cost, &lv, log_a, 1.0 / eps, Along::Rows);
                f = lu.iter().map(|u| eps * (u - log_a)).collect();
                g = lv.iter().map(|v| eps * (v - log_b)).collect();
            }
            log_u = f.iter().map(|fi| fi * inverse_epsilon + log_a).collect();
            log_v = g.iter().map(|gj| gj * inverse_epsilon + log_b).collect();
        }
        let mut convergence = Convergence {
            iterations: 0,
            annealing_stages: 0,
            marginal_error: f64::INFINITY,
            converged: false,
        };
        convergence.annealing_stages = stages.len();
        for iteration in 0..config.max_iterations {
            log_v = half_update(&cost, &log_u, log_b, inverse_epsilon, Along::Columns);
            log_u = half_update(&cost, &log_v, log_a, inverse_epsilon, Along::Rows);
            convergence.iterations = iteration + 1;
            if iteration % config.check_every.max(1) == 0 {
                // After the row update the rows are exact: the error is in the columns, whose
                // sums are exp(lv_j + LSE_i(lu_i - C_ij / eps)).
                let minus_lse = half_update(&cost, &log_u, 0.0, inverse_epsilon, Along::Columns);
                let squared: f64 = log_v
                    .iter()
                    .zip(&minus_lse)
                    .map(|(v, l)| ((v - l).exp() - 1.0 / m as f64).powi(2))
                    .sum();
                convergence.marginal_error = squared.sqrt();
                if convergence.marginal_error < config.tolerance {
                    convergence.converged = true;
                    break;
                }
            }
        }
        Transport {
            cost,
            epsilon: config.epsilon,
            log_u,
            log_v,
            convergence,
        }
    }

    pub fn plan_entry(&self, i: usize, j: usize) -> f64 {
        (self.log_u[i] + self.log_v[j] - self.cost.get(i, j) / self.epsilon).exp()
    }

    /// The plan, `n x m` row-major.
    pub fn plan(&self) -> Vec<f64> {
        plan_of(self.cost.rows, self.cost.columns, |i, j| {
            self.plan_entry(i, j)
        })
    }

    /// The dual potentials, geomloss's convention: `P_ij = a_i b_j exp((f_i + g_j - C_ij) / eps)`.
    pub fn potentials(&self) -> (Vec<f64>, Vec<f64>) {
        let (n, m) = (self.cost.rows as f64, self.cost.columns as f64);
        (
            self.log_u
                .iter()
                .map(|u| self.epsilon * (u + n.ln()))
                .collect(),
            self.log_v
                .iter()
                .map(|v| self.epsilon * (v + m.ln()))
                .collect(),
        )
    }

    /// The full entropic value `<a, f> + <b, g>`.
    pub fn value(&self) -> f64 {
        let (f, g) = self.potentials();
        f.iter().sum::<f64>() / f.len() as f64 + g.iter().sum::<f64>() / g.len() as f64
    }

    /// `<P, C>`, the transport cost without the entropy.
    pub fn linear_value(&self) -> f64 {
        linear(&self.plan(), &self.cost)
    }

    /// The gradient of the value through the fixed plan: `d/dx_i = 2 (r_i x_i - (P y)_i)` and
    /// `d/dy_j = 2 (c_j y_j - (P^T x)_j)`, with `r` and `c` the plan's row and column sums.
    pub fn gradients(&self, x: &Cloud<'_>, y: &Cloud<'_>) -> (Vec<f64>, Vec<f64>) {
        let plan = self.plan();
        (
            plan_gradient(&plan, x, y, false, 2.0),
            plan_gradient(&plan, y, x, true, 2.0),
        )
    }
}

/// `<P, C>` of a plan.
fn linear<C: CostScalar>(plan: &[f64], cost: &CostMatrix<C>) -> f64 {
    plan.par_chunks(cost.columns.max(1))
        .zip(cost.values.par_chunks(cost.columns.max(1)))
        .map(|(p, c)| p.iter().zip(c).map(|(p, c)| p * c.to_f64()).sum::<f64>())
        .sum()
}

/// `scale (r_i a_i - (P b)_i)` for every point `a_i` of the plan's rows (or, `transposed`,
/// of its columns), by one matrix product: the envelope gradient of a squared Euclidean cost.
fn plan_gradient(
    plan: &[f64],
    a: &Cloud<'_>,
    b: &Cloud<'_>,
    transposed: bool,
    scale: f64,
) -> Vec<f64> {
    let (na, nb, d) = (a.len(), b.len(), a.dim);
    // The plan as na x nb, read through its strides.
    let (row_stride, column_stride) = if transposed {
        (1, na as isize)
    } else {
        (nb as isize, 1)
    };
    let mut out = vec![0.0f64; na * d];
    // SAFETY: the plan holds na x nb entries at those strides, b is nb x d, out na x d.
    unsafe {
        matrixmultiply::dgemm(
            na,
            nb,
            d,
            -scale,
            plan.as_ptr(),
            row_stride,
            column_stride,
            b.points.as_ptr(),
            d as isize,
            1,
            0.0,
            out.as_mut_ptr(),
            d as isize,
            1,
        );
    }
    out.par_chunks_mut(d).enumerate().for_each(|(i, g)| {
        let mass: f64 = if transposed {
            (0..nb).map(|j| plan[j * na + i]).sum()
        } else {
            plan[i * nb..(i + 1) * nb].iter().sum()
        };
        for (g, v) in g.iter_mut().zip(a.point(i)) {
            *g += scale * mass * v;
        }
    });
    out
}

/// The solution of a self problem `OT(x, x)`: one symmetric potential.
pub struct SelfTransport<C: CostScalar> {
    pub cost: CostMatrix<C>,
    pub epsilon: f64,
    /// `P_ik = a_i a_k exp((f_i + f_k - C_ik) / eps)`.
    pub potential: Vec<f64>,
    pub convergence: Convergence,
}

impl<C: CostScalar> SelfTransport<C> {
    pub fn solve(x: &Cloud<'_>, config: &SinkhornConfig) -> SelfTransport<C> {
        let cost = CostMatrix::<C>::squared_euclidean(x, x);
        let n = cost.rows;
        let eps = config.epsilon;
        let log_a = -(n as f64).ln();
        let mut f = vec![0.0; n];
        let mut convergence = Convergence {
            iterations: 0,
            annealing_stages: 0,
            marginal_error: f64::INFINITY,
            converged: false,
        };
        // Annealing: one averaged update per stage, at epsilons falling to `eps`.
        let stages = config.stages(cost.max());
        for &stage in &stages {
            let s = softmin(&cost, &f, stage);
            for (fi, si) in f.iter_mut().zip(&s) {
                *fi = 0.5 * (*fi + si);
            }
        }
        convergence.annealing_stages = stages.len();
        for iteration in 0..config.max_iterations {
            let s = softmin(&cost, &f, eps);
            convergence.iterations = iteration + 1;
            if iteration % config.check_every.max(1) == 0 {
                // Row i of the plan sums to a_i exp((f_i - softmin_i) / eps).
                let squared: f64 = f
                    .iter()
                    .zip(&s)
                    .map(|(fi, si)| ((log_a + (fi - si) / eps).exp() - 1.0 / n as f64).powi(2))
                    .sum();
                convergence.marginal_error = squared.sqrt();
                if convergence.marginal_error < config.tolerance {
                    convergence.converged = true;
                    break;
                }
            }
            for (fi, si) in f.iter_mut().zip(&s) {
                *fi = 0.5 * (*fi + si);
            }
        }
        SelfTransport {
            cost,
            epsilon: eps,
            potential: f,
            convergence,
        }
    }

    pub fn plan_entry(&self, i: usize, k: usize) -> f64 {
        let n = self.cost.rows as f64;
        ((self.potential[i] + self.potential[k] - self.cost.get(i, k)) / self.epsilon).exp()
            / (n * n)
    }

    /// The full entropic value `2 <a, f>`.
    pub fn value(&self) -> f64 {
        2.0 * self.potential.iter().sum::<f64>() / self.potential.len() as f64
    }

    /// The plan, `n x n` row-major.
    pub fn plan(&self) -> Vec<f64> {
        plan_of(self.cost.rows, self.cost.rows, |i, k| self.plan_entry(i, k))
    }

    pub fn linear_value(&self) -> f64 {
        linear(&self.plan(), &self.cost)
    }

    /// The gradient of the value through the fixed plan; every point is in both arguments, so
    /// `d/dx_i = 4 (r_i x_i - (P x)_i)` for the symmetric plan.
    pub fn gradient(&self, x: &Cloud<'_>) -> Vec<f64> {
        plan_gradient(&self.plan(), x, x, false, 4.0)
    }
}

/// The debiased Sinkhorn divergence of two clouds and what it is made of.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Divergence {
    /// `OT(x, y) - OT(x, x) / 2 - OT(y, y) / 2`, full entropic values.
    pub value: f64,
    pub cross_value: f64,
    pub x_value: f64,
    pub y_value: f64,
    /// `<P, C>` of the cross problem, and the same combination of linear parts (what POT's
    /// `empirical_sinkhorn_divergence` returns before its clamp at 0).
    pub cross_linear: f64,
    pub linear_combination: f64,
    pub epsilon: f64,
    pub cross: Convergence,
    pub x_self: Convergence,
    pub y_self: Convergence,
    /// d S / d x and d S / d y, row after row like the points; empty unless asked for.
    #[serde(skip)]
    pub gradient_x: Vec<f64>,
    #[serde(skip)]
    pub gradient_y: Vec<f64>,
}

/// Whether a divergence comes with its gradient with respect to both clouds' points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gradient {
    Wanted,
    NotWanted,
}

/// The debiased Sinkhorn divergence between two clouds, with its gradient where asked for.
pub fn sinkhorn_divergence<C: CostScalar>(
    x: &Cloud<'_>,
    y: &Cloud<'_>,
    config: &SinkhornConfig,
    gradient: Gradient,
) -> Divergence {
    sinkhorn_divergence_debiased_on::<C>(x, y, x.dim, config, gradient)
}

/// The same with the self problems on the first `self_dim` coordinates of every point alone
/// (the latents of DeepJDOT's joint points, say): `OT(x, y) - OT(x', x') / 2 - OT(y', y') / 2`;
/// the self terms' gradients fall on those coordinates. `self_dim = dim` is the divergence.
pub fn sinkhorn_divergence_debiased_on<C: CostScalar>(
    x: &Cloud<'_>,
    y: &Cloud<'_>,
    self_dim: usize,
    config: &SinkhornConfig,
    gradient: Gradient,
) -> Divergence {
    assert!(
        self_dim > 0 && self_dim <= x.dim,
        "the self problems take 1 to dim coordinates"
    );
    let leading = |cloud: &Cloud<'_>| -> Vec<f64> {
        cloud
            .points
            .chunks_exact(cloud.dim)
            .flat_map(|p| p[..self_dim].iter().copied())
            .collect()
    };
    let (x_leading, y_leading);
    let (xs, ys) = if self_dim == x.dim {
        (*x, *y)
    } else {
        x_leading = leading(x);
        y_leading = leading(y);
        (
            Cloud::new(&x_leading, self_dim),
            Cloud::new(&y_leading, self_dim),
        )
    };
    let cross = Transport::<C>::solve(x, y, config);
    let xx = SelfTransport::<C>::solve(&xs, config);
    let yy = SelfTransport::<C>::solve(&ys, config);
    let (cross_value, x_value, y_value) = (cross.value(), xx.value(), yy.value());
    // Each plan is formed once, for its linear part and its share of the gradient.
    let (cross_plan, x_plan, y_plan) = (cross.plan(), xx.plan(), yy.plan());
    let cross_linear = linear(&cross_plan, &cross.cost);
    let self_linear = linear(&x_plan, &xx.cost) + linear(&y_plan, &yy.cost);
    let (mut gradient_x, mut gradient_y) = (Vec::new(), Vec::new());
    if gradient == Gradient::Wanted {
        gradient_x = plan_gradient(&cross_plan, x, y, false, 2.0);
        gradient_y = plan_gradient(&cross_plan, y, x, true, 2.0);
        let sx = plan_gradient(&x_plan, &xs, &xs, false, 4.0);
        let sy = plan_gradient(&y_plan, &ys, &ys, false, 4.0);
        for (gradient, own, dim) in [(&mut gradient_x, &sx, x.dim), (&mut gradient_y, &sy, y.dim)] {
            for (point, own) in gradient
                .chunks_exact_mut(dim)
                .zip(own.chunks_exact(self_dim))
            {
                for (g, o) in point.iter_mut().zip(own) {
                    *g -= 0.5 * o;
                }
            }
        }
    }
    Divergence {
        value: cross_value - 0.5 * (x_value + y_value),
        cross_value,
        x_value,
        y_value,
        cross_linear,
        linear_combination: cross_linear - 0.5 * self_linear,
        epsilon: config.epsilon,
        cross: cross.convergence,
        x_self: xx.convergence,
        y_self: yy.convergence,
        gradient_x,
        gradient_y,
    }
}
