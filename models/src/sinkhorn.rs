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

/// The element type of a cost matrix.
pub trait CostScalar: Copy + Send + Sync + 'static {
    fn from_f64(value: f64) -> Self;
    fn to_f64(self) -> f64;
}

impl CostScalar for f32 {
    fn from_f64(value: f64) -> f32 {
        value as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}

impl CostScalar for f64 {
    fn from_f64(value: f64) -> f64 {
        value
    }
    fn to_f64(self) -> f64 {
        self
    }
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
}

impl SinkhornConfig {
    /// POT's defaults (`numItermax=1000`, `stopThr=1e-9`, a check every 10 iterations).
    pub fn new(epsilon: f64) -> SinkhornConfig {
        SinkhornConfig {
            epsilon,
            max_iterations: 1000,
            tolerance: 1e-9,
            check_every: 10,
        }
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
    pub fn squared_euclidean(x: &Cloud<'_>, y: &Cloud<'_>) -> CostMatrix<C> {
        assert_eq!(x.dim, y.dim, "both clouds have the same dimension");
        let (rows, columns) = (x.len(), y.len());
        let mut values = vec![C::from_f64(0.0); rows * columns];
        values
            .par_chunks_mut(columns.max(1))
            .enumerate()
            .for_each(|(i, row)| {
                let xi = x.point(i);
                for (j, c) in row.iter_mut().enumerate() {
                    let d: f64 = xi
                        .iter()
                        .zip(y.point(j))
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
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
    /// The mean entry: a scale for epsilon that does not depend on the units of the points.
    pub fn mean(&self) -> f64 {
        self.values.iter().map(|c| c.to_f64()).sum::<f64>() / self.values.len().max(1) as f64
    }
}

/// `log sum_k exp(h_k - c_k / eps)`, max-subtracted, in f64.
fn log_sum_exp<C: CostScalar>(h: &[f64], costs: &[C], inverse_epsilon: f64) -> f64 {
    let mut max = f64::NEG_INFINITY;
    for (hk, c) in h.iter().zip(costs) {
        max = max.max(hk - c.to_f64() * inverse_epsilon);
    }
    if !max.is_finite() {
        return max;
    }
    let sum: f64 = h
        .iter()
        .zip(costs)
        .map(|(hk, c)| (hk - c.to_f64() * inverse_epsilon - max).exp())
        .sum();
    max + sum.ln()
}

/// How a solve ended.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Convergence {
    pub iterations: usize,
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
        let mut convergence = Convergence {
            iterations: 0,
            marginal_error: f64::INFINITY,
            converged: false,
        };
        for iteration in 0..config.max_iterations {
            log_v.par_iter_mut().enumerate().for_each(|(j, v)| {
                *v = log_b - log_sum_exp(&log_u, cost.column(j), inverse_epsilon);
            });
            log_u.par_iter_mut().enumerate().for_each(|(i, u)| {
                *u = log_a - log_sum_exp(&log_v, cost.row(i), inverse_epsilon);
            });
            convergence.iterations = iteration + 1;
            if iteration % config.check_every.max(1) == 0 {
                // After the row update the rows are exact: the error is in the columns.
                let squared: f64 = (0..m)
                    .into_par_iter()
                    .map(|j| {
                        let column =
                            (log_v[j] + log_sum_exp(&log_u, cost.column(j), inverse_epsilon)).exp();
                        (column - 1.0 / m as f64).powi(2)
                    })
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
        let (n, m) = (self.cost.rows, self.cost.columns);
        let mut plan = vec![0.0; n * m];
        plan.par_chunks_mut(m.max(1))
            .enumerate()
            .for_each(|(i, row)| {
                for (j, p) in row.iter_mut().enumerate() {
                    *p = self.plan_entry(i, j);
                }
            });
        plan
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
        (0..self.cost.rows)
            .into_par_iter()
            .map(|i| {
                (0..self.cost.columns)
                    .map(|j| self.plan_entry(i, j) * self.cost.get(i, j))
                    .sum::<f64>()
            })
            .sum()
    }

    /// The gradient of the value through the fixed plan: `d/dx_i = 2 sum_j P_ij (x_i - y_j)`,
    /// `d/dy_j = 2 sum_i P_ij (y_j - x_i)`.
    pub fn gradients(&self, x: &Cloud<'_>, y: &Cloud<'_>) -> (Vec<f64>, Vec<f64>) {
        let d = x.dim;
        let (n, m) = (self.cost.rows, self.cost.columns);
        let plan = self.plan();
        let mut gx = vec![0.0; n * d];
        gx.par_chunks_mut(d).enumerate().for_each(|(i, g)| {
            let xi = x.point(i);
            for j in 0..m {
                let p = 2.0 * plan[i * m + j];
                for ((g, a), b) in g.iter_mut().zip(xi).zip(y.point(j)) {
                    *g += p * (a - b);
                }
            }
        });
        let mut gy = vec![0.0; m * d];
        gy.par_chunks_mut(d).enumerate().for_each(|(j, g)| {
            let yj = y.point(j);
            for i in 0..n {
                let p = 2.0 * plan[i * m + j];
                for ((g, b), a) in g.iter_mut().zip(yj).zip(x.point(i)) {
                    *g += p * (b - a);
                }
            }
        });
        (gx, gy)
    }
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
            marginal_error: f64::INFINITY,
            converged: false,
        };
        let softmin = |f: &[f64]| -> Vec<f64> {
            let h: Vec<f64> = f.iter().map(|fk| log_a + fk / eps).collect();
            (0..n)
                .into_par_iter()
                .map(|i| -eps * log_sum_exp(&h, cost.row(i), 1.0 / eps))
                .collect()
        };
        for iteration in 0..config.max_iterations {
            let s = softmin(&f);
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

    pub fn linear_value(&self) -> f64 {
        let n = self.cost.rows;
        (0..n)
            .into_par_iter()
            .map(|i| {
                (0..n)
                    .map(|k| self.plan_entry(i, k) * self.cost.get(i, k))
                    .sum::<f64>()
            })
            .sum()
    }

    /// The gradient of the value through the fixed plan; every point is in both arguments, so
    /// `d/dx_i = 4 sum_k P_ik (x_i - x_k)` for the symmetric plan.
    pub fn gradient(&self, x: &Cloud<'_>) -> Vec<f64> {
        let (n, d) = (self.cost.rows, x.dim);
        let mut g = vec![0.0; n * d];
        g.par_chunks_mut(d).enumerate().for_each(|(i, gi)| {
            let xi = x.point(i);
            for k in 0..n {
                let p = 4.0 * self.plan_entry(i, k);
                for ((g, a), b) in gi.iter_mut().zip(xi).zip(x.point(k)) {
                    *g += p * (a - b);
                }
            }
        });
        g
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

/// The debiased Sinkhorn divergence between two clouds, with its gradient where asked for.
pub fn sinkhorn_divergence<C: CostScalar>(
    x: &Cloud<'_>,
    y: &Cloud<'_>,
    config: &SinkhornConfig,
    with_gradient: bool,
) -> Divergence {
    let cross = Transport::<C>::solve(x, y, config);
    let xx = SelfTransport::<C>::solve(x, config);
    let yy = SelfTransport::<C>::solve(y, config);
    let (cross_value, x_value, y_value) = (cross.value(), xx.value(), yy.value());
    let cross_linear = cross.linear_value();
    let (mut gradient_x, mut gradient_y) = (Vec::new(), Vec::new());
    if with_gradient {
        let (gx, gy) = cross.gradients(x, y);
        let (sx, sy) = (xx.gradient(x), yy.gradient(y));
        gradient_x = gx.iter().zip(&sx).map(|(a, b)| a - 0.5 * b).collect();
        gradient_y = gy.iter().zip(&sy).map(|(a, b)| a - 0.5 * b).collect();
    }
    Divergence {
        value: cross_value - 0.5 * (x_value + y_value),
        cross_value,
        x_value,
        y_value,
        cross_linear,
        linear_combination: cross_linear - 0.5 * (xx.linear_value() + yy.linear_value()),
        epsilon: config.epsilon,
        cross: cross.convergence,
        x_self: xx.convergence,
        y_self: yy.convergence,
        gradient_x,
        gradient_y,
    }
}
