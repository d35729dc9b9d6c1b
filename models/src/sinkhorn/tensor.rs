//! The debiased Sinkhorn divergence on burn tensors, for devices: the same problems, updates,
//! annealing and stopping rule as the host solve ([`super`]), as tensor operations on whatever
//! device the points live on, so that a GPU's training step does not wait for the host.
//!
//! The iterations run on detached copies of the points (no autodiff graph grows with them); the
//! value that comes back is one last update of each problem on the tracked points, with the
//! other side's potential fixed and the partner cloud detached, as geomloss does: at the optimum
//! its gradient is the envelope theorem's, the host's closed form. Everything is in the
//! device's float type (f32): potentials, log-sum-exps and values, where the host keeps f64.
//! The stopping rule needs the marginal error on the host, one scalar every `check_every`
//! iterations; the annealing stages need the largest cost, one scalar per problem.

use burn::tensor::Tensor;

use super::SinkhornConfig;

/// The divergence on the device, and how its solves ended.
pub struct TensorDivergence {
    /// `OT(x, y) - OT(x', x') / 2 - OT(y', y') / 2`, differentiable with respect to the points.
    pub value: Tensor<1>,
    /// Iterations at the final epsilon: the cross problem, then the two self problems.
    pub iterations: [usize; 3],
    pub annealing_stages: usize,
    /// The last marginal errors checked, in the same order.
    pub marginal_errors: [f64; 3],
}

/// The mean of the cost matrix `|x_i - y_j|^2` without forming it (as
/// [`super::Cloud::mean_squared_distance`]), on the host: one scalar read back.
pub fn mean_squared_distance(x: &Tensor<2>, y: &Tensor<2>) -> f64 {
    let moments = |p: &Tensor<2>| {
        let p = p.clone().detach();
        (p.clone().mean_dim(0), p.powi_scalar(2).sum_dim(1).mean())
    };
    let ((mx, nx), (my, ny)) = (moments(x), moments(y));
    let cross = (mx * my).sum();
    let mean = (nx + ny - cross.mul_scalar(2.0)).into_scalar::<f32>();
    f64::from(mean).max(0.0)
}

/// `|x_i - y_j|^2`, `[n, m]`, from one product of the points less `origin` (`[1, d]`).
fn squared_distances(x: Tensor<2>, y: Tensor<2>, origin: &Tensor<2>) -> Tensor<2> {
    let (x, y) = (x - origin.clone(), y - origin.clone());
    let nx = x.clone().powi_scalar(2).sum_dim(1);
    let ny = y.clone().powi_scalar(2).sum_dim(1).transpose();
    (nx + ny - x.matmul(y.transpose()).mul_scalar(2.0)).clamp_min(0.0)
}

/// Which way a softmin reduces: over each row's entries (one value per row, `[n, 1]`) or over
/// each column's (`[1, m]`).
#[derive(Clone, Copy)]
enum Along {
    Rows,
    Columns,
}

/// `-eps LSE(h - C / eps)` along rows or columns, `h` broadcast the other way (`[1, m]` for
/// rows, `[n, 1]` for columns); the maximum taken out is detached (the value does not depend
/// on it).
fn softmin(cost: Tensor<2>, h: Tensor<2>, eps: f64, along: Along) -> Tensor<2> {
    let dim = match along {
        Along::Rows => 1,
        Along::Columns => 0,
    };
    let z = h - cost.div_scalar(eps);
    let max = z.clone().max_dim(dim).detach();
    ((z - max.clone()).exp().sum_dim(dim).log() + max).mul_scalar(-eps)
}

/// The Euclidean norm of `exp(log_a + (before - after) / eps) - a`: the marginal error of the
/// plan whose other side was just updated (`after` is the update of `before`).
fn marginal_error(before: &Tensor<2>, after: &Tensor<2>, count: usize, eps: f64) -> f64 {
    let a = 1.0 / count as f64;
    let sums = (before.clone() - after.clone())
        .div_scalar(eps)
        .exp()
        .mul_scalar(a);
    f64::from(
        sums.sub_scalar(a)
            .powi_scalar(2)
            .sum()
            .sqrt()
            .into_scalar::<f32>(),
    )
}

/// `h = log(weight) + potential / eps`, the log-weights a softmin takes.
fn log_weights(potential: &Tensor<2>, count: usize, eps: f64) -> Tensor<2> {
    potential
        .clone()
        .div_scalar(eps)
        .sub_scalar((count as f64).ln())
}

/// The largest entry of a cost matrix, on the host.
fn largest(cost: &Tensor<2>) -> f64 {
    f64::from(cost.clone().max().into_scalar::<f32>())
}

/// The cross problem's potentials `f` (`[n, 1]`) and `g` (`[1, m]`) on detached points, POT's
/// order (columns, then rows), with its iterations and last marginal error.
fn solve_cross(
    cost: &Tensor<2>,
    config: &SinkhornConfig,
    stages: &[f64],
) -> (Tensor<2>, Tensor<2>, usize, f64) {
    let [n, m] = cost.dims();
    let device = cost.device();
    let mut f = Tensor::<2>::zeros([n, 1], &device);
    let mut g = Tensor::<2>::zeros([1, m], &device);
    for &eps in stages {
        g = softmin(cost.clone(), log_weights(&f, n, eps), eps, Along::Columns);
        f = softmin(cost.clone(), log_weights(&g, m, eps), eps, Along::Rows);
    }
    let eps = config.epsilon;
    let (mut iterations, mut error) = (0, f64::INFINITY);
    for iteration in 0..config.max_iterations {
        g = softmin(cost.clone(), log_weights(&f, n, eps), eps, Along::Columns);
        let updated = softmin(cost.clone(), log_weights(&g, m, eps), eps, Along::Rows);
        let checked = iteration % config.check_every.max(1) == 0;
        if checked {
            error = marginal_error(&f, &updated, n, eps);
        }
        f = updated;
        iterations = iteration + 1;
        if checked && error < config.tolerance {
            break;
        }
    }
    (f, g, iterations, error)
}

/// A self problem's symmetric potential (`[n, 1]`) by the averaged update, with its
/// iterations and last marginal error.
fn solve_self(
    cost: &Tensor<2>,
    config: &SinkhornConfig,
    stages: &[f64],
) -> (Tensor<2>, usize, f64) {
    let n = cost.dims()[0];
    let mut f = Tensor::<2>::zeros([n, 1], &cost.device());
    let update = |f: &Tensor<2>, eps: f64| {
        softmin(
            cost.clone(),
            log_weights(f, n, eps).transpose(),
            eps,
            Along::Rows,
        )
    };
    for &eps in stages {
        f = (f.clone() + update(&f, eps)).mul_scalar(0.5);
    }
    let eps = config.epsilon;
    let (mut iterations, mut error) = (0, f64::INFINITY);
    for iteration in 0..config.max_iterations {
        let s = update(&f, eps);
        iterations = iteration + 1;
        if iteration % config.check_every.max(1) == 0 {
            error = marginal_error(&f, &s, n, eps);
            if error < config.tolerance {
                break;
            }
        }
        f = (f + s).mul_scalar(0.5);
    }
    (f, iterations, error)
}

/// The debiased divergence of two clouds `[n, d]` and `[m, d]` on their device, the self
/// problems on the first `self_dim` coordinates (`d` for the divergence itself), with
/// `config`'s epsilon, annealing and stopping rule; its gradient flows to both clouds.
pub fn sinkhorn_divergence_debiased_on(
    x: Tensor<2>,
    y: Tensor<2>,
    self_dim: usize,
    config: &SinkhornConfig,
) -> TensorDivergence {
    let [n, d] = x.dims();
    let m = y.dims()[0];
    assert!(
        self_dim > 0 && self_dim <= d && y.dims()[1] == d,
        "both clouds have dim coordinates; the self problems take 1 to dim of them"
    );
    let (xs, ys) = (
        x.clone().narrow(1, 0, self_dim),
        y.clone().narrow(1, 0, self_dim),
    );
    let (xd, yd, xsd, ysd) = (
        x.clone().detach(),
        y.clone().detach(),
        xs.clone().detach(),
        ys.clone().detach(),
    );
    let joint = Tensor::cat(vec![xd.clone(), yd.clone()], 0).mean_dim(0);
    let (x_origin, y_origin) = (xsd.clone().mean_dim(0), ysd.clone().mean_dim(0));
    let cross_cost = squared_distances(xd.clone(), yd.clone(), &joint);
    let x_cost = squared_distances(xsd.clone(), xsd.clone(), &x_origin);
    let y_cost = squared_distances(ysd.clone(), ysd.clone(), &y_origin);
    let stages = |cost: &Tensor<2>| match config.scaling {
        Some(_) => config.stages(largest(cost)),
        None => Vec::new(),
    };
    let cross_stages = stages(&cross_cost);
    let (_, g, cross_iterations, cross_error) = solve_cross(&cross_cost, config, &cross_stages);
    let (fx, x_iterations, x_error) = solve_self(&x_cost, config, &stages(&x_cost));
    let (fy, y_iterations, y_error) = solve_self(&y_cost, config, &stages(&y_cost));
    // The last updates on the tracked points, each with its partner cloud detached.
    let eps = config.epsilon;
    let f = softmin(
        squared_distances(x, yd, &joint),
        log_weights(&g, m, eps),
        eps,
        Along::Rows,
    );
    let g = softmin(
        squared_distances(xd, y, &joint),
        log_weights(&f.clone().detach(), n, eps),
        eps,
        Along::Columns,
    );
    let own = |points: Tensor<2>, detached: Tensor<2>, origin: &Tensor<2>, f: Tensor<2>| {
        let count = f.dims()[0];
        let h = log_weights(&f, count, eps).transpose();
        softmin(
            squared_distances(points, detached, origin),
            h,
            eps,
            Along::Rows,
        )
        .mean()
    };
    let x_value = own(xs, xsd, &x_origin, fx).mul_scalar(2.0);
    let y_value = own(ys, ysd, &y_origin, fy).mul_scalar(2.0);
    let cross_value = f.mean() + g.mean();
    TensorDivergence {
        value: cross_value - (x_value + y_value).mul_scalar(0.5),
        iterations: [cross_iterations, x_iterations, y_iterations],
        annealing_stages: cross_stages.len(),
        marginal_errors: [cross_error, x_error, y_error],
    }
}
