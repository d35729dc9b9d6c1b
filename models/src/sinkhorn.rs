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
//! POT to 1e-9); potentials and values are f64, and so are the log-sum-exps' sums (with f32
//! costs, eight terms a lane add in f32 first). With f32 costs the fixed part is f32 as well
//! (the plans and the gradients' products; the gradients are combined in f64): the cost matrix is one f32 matrix product of the
//! points less their joint mean (the cost does not change under a translation, and centred
//! points lose less to the cancellation in `|x|^2 + |y|^2 - 2 x.y`), the plans are formed in the
//! vectorised exponential with their row and column sums, and each gradient is one f32 product
//! (`host_gemm`). One matrix serves both half-updates of the cross problem: the column update
//! runs over blocks of columns of the row-major matrix ([`kernels`]), so no transpose is kept.
//!
//! The cross problem iterates as POT does (columns, then rows, from `lu = lv = 0`); the marginal
//! error it checks (every `check_every` iterations, from iteration 0) is the Euclidean norm of
//! the row marginals' error after the column update, which the row update's log-sum-exps give
//! at no extra cost. The self problems `OT(x, x)` have symmetric potentials and take the
//! averaged symmetric update `f <- (f + softmin(f)) / 2` on their one (symmetric) matrix, which
//! converges in a few iterations. Epsilon scaling (annealing from the largest cost, geomloss's
//! schedule) is a warm start before either. The three problems of a divergence run side by side
//! on rayon's pool; every loop splits its work into fixed parts (rows, blocks of columns, blocks
//! of rows of a product), so a result depends on the inputs alone, never on the thread count.
//!
//! [`tensor`] holds the same solve on burn tensors, for devices.

mod kernels;
pub mod tensor;

use rayon::prelude::*;

/// Rows of a matrix product per part: the parts run on rayon's pool, the same split whatever
/// the number of threads.
const PRODUCT_ROWS: usize = 64;

/// The element type of a cost matrix and the loops over it in that precision.
pub trait CostScalar: Copy + Send + Sync + 'static {
    fn from_f64(value: f64) -> Self;
    fn to_f64(self) -> f64;
    /// `log sum_k exp(h_k - c_k / eps)` for `h` already less its maximum (so `h_k <= 0`),
    /// max-subtracted again inside; the sum accumulates in f64 (for f32, after eight terms a
    /// lane in f32).
    fn log_sum_exp(shifted_h: &[Self], costs: &[Self], inverse_epsilon: f64) -> f64;
    /// The same along the columns `start..start + out.len()` of the row-major `costs`
    /// (`columns` wide, one row per entry of `h`).
    fn log_sum_exp_columns(
        shifted_h: &[Self],
        costs: &[Self],
        columns: usize,
        start: usize,
        inverse_epsilon: f64,
        out: &mut [f64],
    );
    /// One row of a plan, `exp(log_u + log_v_j - c_j / eps)`, and its sum and `sum_j P_j c_j`.
    fn plan_row(
        log_u: f64,
        log_v: &[Self],
        costs: &[Self],
        inverse_epsilon: f64,
        plan: &mut [Self],
    ) -> [f64; 2];
    /// `out (m x n, row-major) = A B`, A[i, p] = `a[i * rsa + p * csa]`, B[p, j] likewise.
    #[allow(clippy::too_many_arguments)]
    fn product(
        m: usize,
        k: usize,
        n: usize,
        a: &[Self],
        a_strides: (usize, usize),
        b: &[Self],
        b_strides: (usize, usize),
        out: &mut [Self],
    );
}

impl CostScalar for f32 {
    fn from_f64(value: f64) -> f32 {
        value as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn log_sum_exp(shifted_h: &[f32], costs: &[f32], inverse_epsilon: f64) -> f64 {
        kernels::log_sum_exp_row(shifted_h, costs, inverse_epsilon as f32)
    }
    fn log_sum_exp_columns(
        shifted_h: &[f32],
        costs: &[f32],
        columns: usize,
        start: usize,
        inverse_epsilon: f64,
        out: &mut [f64],
    ) {
        kernels::log_sum_exp_columns(
            shifted_h,
            costs,
            columns,
            start,
            inverse_epsilon as f32,
            out,
        );
    }
    fn plan_row(
        log_u: f64,
        log_v: &[f32],
        costs: &[f32],
        inverse_epsilon: f64,
        plan: &mut [f32],
    ) -> [f64; 2] {
        kernels::plan_row(log_u as f32, log_v, costs, inverse_epsilon as f32, plan)
    }
    fn product(
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        a_strides: (usize, usize),
        b: &[f32],
        b_strides: (usize, usize),
        out: &mut [f32],
    ) {
        crate::host_gemm::gemm(m, k, n, a, a_strides, b, b_strides, 0.0, out);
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
    fn log_sum_exp_columns(
        shifted_h: &[f64],
        costs: &[f64],
        columns: usize,
        start: usize,
        inverse_epsilon: f64,
        out: &mut [f64],
    ) {
        for (k, o) in out.iter_mut().enumerate() {
            let column: Vec<f64> = (0..shifted_h.len())
                .map(|i| costs[i * columns + start + k])
                .collect();
            *o = f64::log_sum_exp(shifted_h, &column, inverse_epsilon);
        }
    }
    fn plan_row(
        log_u: f64,
        log_v: &[f64],
        costs: &[f64],
        inverse_epsilon: f64,
        plan: &mut [f64],
    ) -> [f64; 2] {
        let mut sums = [0.0; 2];
        for ((p, v), c) in plan.iter_mut().zip(log_v).zip(costs) {
            *p = (log_u + v - c * inverse_epsilon).exp();
            sums[0] += *p;
            sums[1] += *p * c;
        }
        sums
    }
    fn product(
        m: usize,
        k: usize,
        n: usize,
        a: &[f64],
        (rsa, csa): (usize, usize),
        b: &[f64],
        (rsb, csb): (usize, usize),
        out: &mut [f64],
    ) {
        assert!(out.len() >= m * n, "product output too small");
        if m == 0 || n == 0 {
            return;
        }
        assert!(
            (m - 1) * rsa + (k.max(1) - 1) * csa < a.len().max(1)
                && (k.max(1) - 1) * rsb + (n - 1) * csb < b.len().max(1),
            "product operand too small"
        );
        // SAFETY: the asserts keep every index the strides reach inside the slices.
        unsafe {
            matrixmultiply::dgemm(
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
                0.0,
                out.as_mut_ptr(),
                n as isize,
                1,
            );
        }
    }
}

/// `out = A B` with A `m x k` and out `m x n`, in fixed parts of [`PRODUCT_ROWS`] rows of A.
fn parallel_product<C: CostScalar>(
    m: usize,
    k: usize,
    n: usize,
    a: &[C],
    (rsa, csa): (usize, usize),
    b: &[C],
    b_strides: (usize, usize),
) -> Vec<C> {
    let mut out = vec![C::from_f64(0.0); m * n];
    crate::host_parts::product_by_row_blocks(
        (m, n),
        PRODUCT_ROWS,
        (a, rsa),
        &mut out,
        |rows, a, block| C::product(rows, k, n, a, (rsa, csa), b, b_strides, block),
    );
    out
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
            dim > 0 && points.len().is_multiple_of(dim),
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

/// The mean of the points of both clouds together: the origin their costs are computed from.
fn joint_mean(x: &Cloud<'_>, y: &Cloud<'_>) -> Vec<f64> {
    let mut mean = vec![0.0; x.dim];
    for cloud in [x, y] {
        for point in cloud.points.chunks_exact(cloud.dim) {
            mean.iter_mut().zip(point).for_each(|(m, v)| *m += v);
        }
    }
    let count = (x.len() + y.len()).max(1) as f64;
    mean.iter_mut().for_each(|m| *m /= count);
    mean
}

/// A cloud's points less `origin`, in the cost's precision.
fn centred<C: CostScalar>(cloud: &Cloud<'_>, origin: &[f64]) -> Vec<C> {
    cloud
        .points
        .chunks_exact(cloud.dim)
        .flat_map(|p| p.iter().zip(origin).map(|(v, o)| C::from_f64(v - o)))
        .collect()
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

    fn checks(&self, iteration: usize) -> bool {
        iteration.is_multiple_of(self.check_every.max(1))
    }
}

/// The squared Euclidean cost matrix between two clouds, `rows x columns`, row-major.
pub struct CostMatrix<C: CostScalar> {
    pub rows: usize,
    pub columns: usize,
    values: Vec<C>,
}

impl<C: CostScalar> CostMatrix<C> {
    /// `|x_i|^2 + |y_j|^2 - 2 x_i . y_j` by one matrix product in `C` of the points less their
    /// joint mean, clamped at 0 (round-off); a cloud against itself has an exact zero diagonal.
    pub fn squared_euclidean(x: &Cloud<'_>, y: &Cloud<'_>) -> CostMatrix<C> {
        assert_eq!(x.dim, y.dim, "both clouds have the same dimension");
        let origin = joint_mean(x, y);
        let (xc, yc) = (centred::<C>(x, &origin), centred::<C>(y, &origin));
        let same = std::ptr::eq(x.points, y.points) && x.points.len() == y.points.len();
        Self::of_centred(&xc, &yc, x.dim, same)
    }

    /// The cost matrix of points already centred, in `C`, `dim` a row.
    fn of_centred(xc: &[C], yc: &[C], dim: usize, same: bool) -> CostMatrix<C> {
        let (rows, columns) = (xc.len() / dim, yc.len() / dim);
        let norms = |points: &[C]| -> Vec<f64> {
            points
                .chunks_exact(dim)
                .map(|p| p.iter().map(|v| v.to_f64() * v.to_f64()).sum())
                .collect()
        };
        let (nx, ny) = (norms(xc), norms(yc));
        // x y^T, with y^T formed (d x m, small) so that the product reads B by rows, as
        // `host_gemm`'s AVX-512 kernel takes it.
        let mut transposed = vec![C::from_f64(0.0); yc.len()];
        for (j, point) in yc.chunks_exact(dim).enumerate() {
            for (p, v) in point.iter().enumerate() {
                transposed[p * columns + j] = *v;
            }
        }
        let mut values =
            parallel_product(rows, dim, columns, xc, (dim, 1), &transposed, (columns, 1));
        values
            .par_chunks_mut(columns.max(1))
            .enumerate()
            .for_each(|(i, row)| {
                for (j, c) in row.iter_mut().enumerate() {
                    let d = if same && i == j {
                        0.0
                    } else {
                        (nx[i] + ny[j] - 2.0 * c.to_f64()).max(0.0)
                    };
                    *c = C::from_f64(d);
                }
            });
        CostMatrix {
            rows,
            columns,
            values,
        }
    }

    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.values[i * self.columns + j].to_f64()
    }
    fn row(&self, i: usize) -> &[C] {
        &self.values[i * self.columns..(i + 1) * self.columns]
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
    let mut out = match along {
        Along::Columns => {
            let mut lse = vec![0.0; cost.columns];
            lse.par_chunks_mut(kernels::COLUMN_BLOCK)
                .enumerate()
                .for_each(|(block, out)| {
                    C::log_sum_exp_columns(
                        &h_shifted,
                        &cost.values,
                        cost.columns,
                        block * kernels::COLUMN_BLOCK,
                        inverse_epsilon,
                        out,
                    )
                });
            lse
        }
        Along::Rows => (0..cost.rows)
            .into_par_iter()
            .map(|k| C::log_sum_exp(&h_shifted, cost.row(k), inverse_epsilon))
            .collect(),
    };
    out.iter_mut()
        .for_each(|lse| *lse = log_marginal - h_max - *lse);
    out
}

/// The softmin of a self problem at `eps`: `-eps LSE_k(log a + (f_k - C_ik) / eps)` per row.
fn softmin<C: CostScalar>(cost: &CostMatrix<C>, f: &[f64], eps: f64) -> Vec<f64> {
    let log_a = -(cost.rows as f64).ln();
    let h: Vec<f64> = f.iter().map(|fk| log_a + fk / eps).collect();
    let mut s = half_update(cost, &h, 0.0, 1.0 / eps, Along::Rows);
    s.iter_mut().for_each(|minus_lse| *minus_lse *= eps);
    s
}

/// A plan `P_ij = exp(lu_i + lv_j - C_ij / eps)` in the cost's precision, with what the value
/// and the gradient need of it.
pub struct Plan<C: CostScalar> {
    pub rows: usize,
    pub columns: usize,
    values: Vec<C>,
    pub row_sums: Vec<f64>,
    pub column_sums: Vec<f64>,
    /// `<P, C>`.
    pub linear: f64,
}

impl<C: CostScalar> Plan<C> {
    /// Formed in fixed parts of rows; the column sums add the parts' sums in order.
    fn of(cost: &CostMatrix<C>, log_u: &[f64], log_v: &[f64], inverse_epsilon: f64) -> Plan<C> {
        let (rows, columns) = (cost.rows, cost.columns);
        let log_v: Vec<C> = log_v.iter().map(|v| C::from_f64(*v)).collect();
        let mut values = vec![C::from_f64(0.0); rows * columns];
        let mut row_sums = vec![0.0; rows];
        let part = PRODUCT_ROWS * columns.max(1);
        let parts: Vec<(Vec<f64>, f64)> = values
            .par_chunks_mut(part)
            .zip(row_sums.par_chunks_mut(PRODUCT_ROWS))
            .enumerate()
            .map(|(p, (block, sums))| {
                let mut column_sums = vec![0.0; columns];
                let mut linear = 0.0;
                for (k, (row, sum)) in block.chunks_mut(columns.max(1)).zip(sums).enumerate() {
                    let i = p * PRODUCT_ROWS + k;
                    let [mass, part_linear] =
                        C::plan_row(log_u[i], &log_v, cost.row(i), inverse_epsilon, row);
                    *sum = mass;
                    linear += part_linear;
                    column_sums
                        .iter_mut()
                        .zip(row.iter())
                        .for_each(|(s, v)| *s += v.to_f64());
                }
                (column_sums, linear)
            })
            .collect();
        let mut column_sums = vec![0.0; columns];
        let mut linear = 0.0;
        for (sums, part_linear) in parts {
            column_sums.iter_mut().zip(sums).for_each(|(s, v)| *s += v);
            linear += part_linear;
        }
        Plan {
            rows,
            columns,
            values,
            row_sums,
            column_sums,
            linear,
        }
    }

    pub fn to_f64(&self) -> Vec<f64> {
        self.values.iter().map(|v| v.to_f64()).collect()
    }

    /// `scale (r_i a_i - (P b)_i)` for every point `a_i` of the plan's rows (or, for
    /// [`Side::Columns`], of its columns, with P^T and the column sums), by one matrix product
    /// of the centred points: the envelope gradient of a squared Euclidean cost (a common
    /// translation of both clouds cancels, as the plan's sums are its marginals).
    fn gradient(&self, a: &[C], b: &[C], dim: usize, side: Side, scale: f64) -> Vec<f64> {
        let (count, other, strides, mass) = match side {
            Side::Rows => (self.rows, self.columns, (self.columns, 1), &self.row_sums),
            Side::Columns => (
                self.columns,
                self.rows,
                (1, self.columns),
                &self.column_sums,
            ),
        };
        let transported = parallel_product(count, other, dim, &self.values, strides, b, (dim, 1));
        let mut out = vec![0.0; count * dim];
        out.par_chunks_mut(dim)
            .zip(transported.par_chunks(dim))
            .zip(a.par_chunks(dim))
            .zip(mass.par_iter())
            .for_each(|(((g, t), point), m)| {
                for ((g, t), v) in g.iter_mut().zip(t).zip(point) {
                    *g = scale * (m * v.to_f64() - t.to_f64());
                }
            });
        out
    }
}

/// Whose points a plan's gradient is for: its rows' or its columns'.
#[derive(Clone, Copy)]
enum Side {
    Rows,
    Columns,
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

impl Convergence {
    fn start(annealing_stages: usize) -> Convergence {
        Convergence {
            iterations: 0,
            annealing_stages,
            marginal_error: f64::INFINITY,
            converged: false,
        }
    }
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
        let mut convergence = Convergence::start(stages.len());
        for iteration in 0..config.max_iterations {
            log_v = half_update(&cost, &log_u, log_b, inverse_epsilon, Along::Columns);
            // After the column update the columns are exact; the rows of that plan sum to
            // exp(lu_i + LSE_j(lv_j - C_ij / eps)), the very LSEs the row update takes.
            let minus_lse = half_update(&cost, &log_v, 0.0, inverse_epsilon, Along::Rows);
            if config.checks(iteration) {
                let squared: f64 = log_u
                    .iter()
                    .zip(&minus_lse)
                    .map(|(u, l)| ((u - l).exp() - 1.0 / n as f64).powi(2))
                    .sum();
                convergence.marginal_error = squared.sqrt();
                convergence.converged = convergence.marginal_error < config.tolerance;
            }
            log_u = minus_lse.into_iter().map(|l| l + log_a).collect();
            convergence.iterations = iteration + 1;
            if convergence.converged {
                break;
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
        self.formed_plan().to_f64()
    }

    /// The plan in the cost's precision, with its sums.
    pub fn formed_plan(&self) -> Plan<C> {
        Plan::of(&self.cost, &self.log_u, &self.log_v, 1.0 / self.epsilon)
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
        self.formed_plan().linear
    }

    /// The gradient of the value through the fixed plan: `d/dx_i = 2 (r_i x_i - (P y)_i)` and
    /// `d/dy_j = 2 (c_j y_j - (P^T x)_j)`, with `r` and `c` the plan's row and column sums.
    pub fn gradients(&self, x: &Cloud<'_>, y: &Cloud<'_>) -> (Vec<f64>, Vec<f64>) {
        cross_gradients(&self.formed_plan(), x, y)
    }
}

/// The cross problem's gradients through its plan, on points centred at their joint mean.
fn cross_gradients<C: CostScalar>(
    plan: &Plan<C>,
    x: &Cloud<'_>,
    y: &Cloud<'_>,
) -> (Vec<f64>, Vec<f64>) {
    let origin = joint_mean(x, y);
    let (xc, yc) = (centred::<C>(x, &origin), centred::<C>(y, &origin));
    rayon::join(
        || plan.gradient(&xc, &yc, x.dim, Side::Rows, 2.0),
        || plan.gradient(&yc, &xc, x.dim, Side::Columns, 2.0),
    )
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
        // Annealing: one averaged update per stage, at epsilons falling to `eps`.
        let stages = config.stages(cost.max());
        for &stage in &stages {
            let s = softmin(&cost, &f, stage);
            f.iter_mut()
                .zip(&s)
                .for_each(|(fi, si)| *fi = 0.5 * (*fi + si));
        }
        let mut convergence = Convergence::start(stages.len());
        for iteration in 0..config.max_iterations {
            let s = softmin(&cost, &f, eps);
            convergence.iterations = iteration + 1;
            if config.checks(iteration) {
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
            f.iter_mut()
                .zip(&s)
                .for_each(|(fi, si)| *fi = 0.5 * (*fi + si));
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

    /// The plan in the cost's precision, with its sums: `lu = lv = f / eps + log a`.
    pub fn formed_plan(&self) -> Plan<C> {
        let log_a = -(self.cost.rows as f64).ln();
        let log_u: Vec<f64> = self
            .potential
            .iter()
            .map(|f| f / self.epsilon + log_a)
            .collect();
        Plan::of(&self.cost, &log_u, &log_u, 1.0 / self.epsilon)
    }

    /// The plan, `n x n` row-major.
    pub fn plan(&self) -> Vec<f64> {
        self.formed_plan().to_f64()
    }

    pub fn linear_value(&self) -> f64 {
        self.formed_plan().linear
    }

    /// The gradient of the value through the fixed plan; every point is in both arguments, so
    /// `d/dx_i = 4 (r_i x_i - (P x)_i)` for the symmetric plan.
    pub fn gradient(&self, x: &Cloud<'_>) -> Vec<f64> {
        self_gradient(&self.formed_plan(), x)
    }
}

fn self_gradient<C: CostScalar>(plan: &Plan<C>, x: &Cloud<'_>) -> Vec<f64> {
    let origin = joint_mean(x, x);
    let xc = centred::<C>(x, &origin);
    plan.gradient(&xc, &xc, x.dim, Side::Rows, 4.0)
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

/// One solved problem's value, linear part, convergence and gradients (empty unless wanted).
struct Solved {
    value: f64,
    linear: f64,
    convergence: Convergence,
    gradients: (Vec<f64>, Vec<f64>),
}

fn solve_cross<C: CostScalar>(
    x: &Cloud<'_>,
    y: &Cloud<'_>,
    config: &SinkhornConfig,
    gradient: Gradient,
) -> Solved {
    let transport = Transport::<C>::solve(x, y, config);
    let plan = transport.formed_plan();
    Solved {
        value: transport.value(),
        linear: plan.linear,
        convergence: transport.convergence,
        gradients: match gradient {
            Gradient::Wanted => cross_gradients(&plan, x, y),
            Gradient::NotWanted => (Vec::new(), Vec::new()),
        },
    }
}

fn solve_self<C: CostScalar>(x: &Cloud<'_>, config: &SinkhornConfig, gradient: Gradient) -> Solved {
    let transport = SelfTransport::<C>::solve(x, config);
    let plan = transport.formed_plan();
    Solved {
        value: transport.value(),
        linear: plan.linear,
        convergence: transport.convergence,
        gradients: match gradient {
            Gradient::Wanted => (self_gradient(&plan, x), Vec::new()),
            Gradient::NotWanted => (Vec::new(), Vec::new()),
        },
    }
}

/// The first `self_dim` coordinates of every point of a cloud.
fn leading(cloud: &Cloud<'_>, self_dim: usize) -> Vec<f64> {
    cloud
        .points
        .chunks_exact(cloud.dim)
        .flat_map(|p| p[..self_dim].iter().copied())
        .collect()
}

/// The same with the self problems on the first `self_dim` coordinates of every point alone
/// (the latents of DeepJDOT's joint points, say): `OT(x, y) - OT(x', x') / 2 - OT(y', y') / 2`;
/// the self terms' gradients fall on those coordinates. `self_dim = dim` is the divergence.
/// The three problems are solved side by side.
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
    let (x_leading, y_leading);
    let (xs, ys) = if self_dim == x.dim {
        (*x, *y)
    } else {
        x_leading = leading(x, self_dim);
        y_leading = leading(y, self_dim);
        (
            Cloud::new(&x_leading, self_dim),
            Cloud::new(&y_leading, self_dim),
        )
    };
    let (cross, (xx, yy)) = rayon::join(
        || solve_cross::<C>(x, y, config, gradient),
        || {
            rayon::join(
                || solve_self::<C>(&xs, config, gradient),
                || solve_self::<C>(&ys, config, gradient),
            )
        },
    );
    let (mut gradient_x, mut gradient_y) = cross.gradients;
    if gradient == Gradient::Wanted {
        for (gradient, own, dim) in [
            (&mut gradient_x, &xx.gradients.0, x.dim),
            (&mut gradient_y, &yy.gradients.0, y.dim),
        ] {
            for (point, own) in gradient
                .chunks_exact_mut(dim)
                .zip(own.chunks_exact(self_dim))
            {
                point.iter_mut().zip(own).for_each(|(g, o)| *g -= 0.5 * o);
            }
        }
    }
    Divergence {
        value: cross.value - 0.5 * (xx.value + yy.value),
        cross_value: cross.value,
        x_value: xx.value,
        y_value: yy.value,
        cross_linear: cross.linear,
        linear_combination: cross.linear - 0.5 * (xx.linear + yy.linear),
        epsilon: config.epsilon,
        cross: cross.convergence,
        x_self: xx.convergence,
        y_self: yy.convergence,
        gradient_x,
        gradient_y,
    }
}
