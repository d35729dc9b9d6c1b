//! The Sinkhorn module against POT (vectors from `tests/pot/make_vectors.py`), against finite
//! differences, at a small epsilon in f32 against f64, and on identical clouds.

use xslider_models::sinkhorn::{
    sinkhorn_divergence, Cloud, CostMatrix, Gradient, SinkhornConfig, Transport,
};

const VECTORS: &str = include_str!("pot/vectors.json");

fn tight(epsilon: f64) -> SinkhornConfig {
    SinkhornConfig {
        epsilon,
        max_iterations: 200_000,
        tolerance: 1e-14,
        check_every: 10,
        scaling: None,
    }
}

fn relative(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

fn floats(value: &serde_json::Value) -> Vec<f64> {
    value
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

#[test]
fn values_plans_and_divergences_equal_pot() {
    let vectors: serde_json::Value = serde_json::from_str(VECTORS).unwrap();
    for case in vectors["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let dim = case["dim"].as_u64().unwrap() as usize;
        let (xs, ys) = (floats(&case["x"]), floats(&case["y"]));
        let (x, y) = (Cloud::new(&xs, dim), Cloud::new(&ys, dim));
        let epsilon = case["epsilon"].as_f64().unwrap();
        let solved = Transport::<f64>::solve(&x, &y, &tight(epsilon));
        let expected = case["solve_value_xy"].as_f64().unwrap();
        assert!(
            relative(solved.value(), expected) < 1e-9,
            "{name}: OT {} vs POT {expected}",
            solved.value()
        );
        let linear = case["sinkhorn2_linear"].as_f64().unwrap();
        assert!(
            relative(solved.linear_value(), linear) < 1e-9,
            "{name}: <P, C> {} vs sinkhorn2 {linear}",
            solved.linear_value()
        );
        let plan = solved.plan();
        let pot_plan = floats(&case["plan"]);
        let largest = pot_plan.iter().copied().fold(0.0, f64::max);
        for (k, (p, q)) in plan.iter().zip(&pot_plan).enumerate() {
            // Entries far below the largest carry no weight; compare them on its scale.
            assert!(
                (p - q).abs() <= 1e-9 * q.abs().max(largest * 1e-6),
                "{name}: plan entry {k}: {p} vs {q}"
            );
        }
        // The update order: exactly three (column, row) updates from zero.
        let three = Transport::<f64>::solve(
            &x,
            &y,
            &SinkhornConfig {
                epsilon,
                max_iterations: 3,
                tolerance: 0.0,
                check_every: 10,
                scaling: None,
            },
        );
        assert_eq!(three.convergence.iterations, 3);
        for (p, q) in three
            .plan()
            .iter()
            .zip(floats(&case["plan_after_3_iterations"]))
        {
            assert!(
                (p - q).abs() <= 1e-12 * q.abs().max(1e-300) + 1e-300,
                "{name}: {p} vs {q}"
            );
        }
        let divergence = sinkhorn_divergence::<f64>(&x, &y, &tight(epsilon), Gradient::NotWanted);
        let expected = case["divergence_full"].as_f64().unwrap();
        let scale = case["solve_value_xy"].as_f64().unwrap();
        assert!(
            (divergence.value - expected).abs() <= 1e-9 * expected.abs().max(scale * 1e-6),
            "{name}: S {} vs {expected}",
            divergence.value
        );
        for (ours, key) in [
            (divergence.x_value, "solve_value_xx"),
            (divergence.y_value, "solve_value_yy"),
        ] {
            let pot = case[key].as_f64().unwrap();
            assert!(relative(ours, pot) < 1e-9, "{name}: {key} {ours} vs {pot}");
        }
        assert!(divergence.cross.converged && divergence.x_self.converged);
    }
}

/// Deterministic points for the tests that need no reference values.
fn cloud(n: usize, dim: usize, seed: u64, shift: f64) -> Vec<f64> {
    let mut state = seed;
    (0..n * dim)
        .map(|k| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (state >> 11) as f64 / (1u64 << 53) as f64;
            (u - 0.5) * 2.0 + shift * ((k % dim) as f64 / dim as f64)
        })
        .collect()
}

#[test]
fn the_gradient_equals_central_finite_differences() {
    let dim = 3;
    let (xs, ys) = (cloud(9, dim, 1, 0.0), cloud(7, dim, 2, 1.5));
    let config = tight(0.3);
    let divergence = |xs: &[f64], ys: &[f64]| {
        sinkhorn_divergence::<f64>(
            &Cloud::new(xs, dim),
            &Cloud::new(ys, dim),
            &config,
            Gradient::NotWanted,
        )
        .value
    };
    let at = sinkhorn_divergence::<f64>(
        &Cloud::new(&xs, dim),
        &Cloud::new(&ys, dim),
        &config,
        Gradient::Wanted,
    );
    let h = 1e-5;
    for (points, gradient, which) in [(&xs, &at.gradient_x, 0), (&ys, &at.gradient_y, 1)] {
        for k in 0..points.len() {
            let (mut plus, mut minus) = (points.clone(), points.clone());
            plus[k] += h;
            minus[k] -= h;
            let numeric = if which == 0 {
                (divergence(&plus, &ys) - divergence(&minus, &ys)) / (2.0 * h)
            } else {
                (divergence(&xs, &plus) - divergence(&xs, &minus)) / (2.0 * h)
            };
            assert!(
                (numeric - gradient[k]).abs() < 1e-6 * numeric.abs().max(1.0),
                "cloud {which}, coordinate {k}: analytic {} vs numeric {numeric}",
                gradient[k]
            );
        }
    }
    // A translation by t: S = |t|^2 exactly, and its gradient pulls x towards y.
    let shifted: Vec<f64> = xs
        .iter()
        .enumerate()
        .map(|(k, v)| v + [0.5, -0.25, 0.0][k % dim])
        .collect();
    let translated = sinkhorn_divergence::<f64>(
        &Cloud::new(&xs, dim),
        &Cloud::new(&shifted, dim),
        &config,
        Gradient::NotWanted,
    );
    assert!(
        (translated.value - 0.3125).abs() < 1e-9,
        "{}",
        translated.value
    );
}

#[test]
fn a_small_epsilon_in_f32_costs_stays_finite_and_close_to_f64() {
    let dim = 66;
    let (xs, ys) = (cloud(512, dim, 3, 0.0), cloud(512, dim, 4, 1.0));
    let (x, y) = (Cloud::new(&xs, dim), Cloud::new(&ys, dim));
    let mean = CostMatrix::<f64>::squared_euclidean(&x, &y).mean();
    let config = SinkhornConfig {
        epsilon: 1e-3 * mean,
        // So small an epsilon converges slowly (the marginal error is ~3e-5 after 1,000
        // iterations); what is tested here is that f32 costs follow f64 ones iteration by
        // iteration without overflow, so both run the same 200.
        max_iterations: 200,
        tolerance: 0.0,
        check_every: 10,
        scaling: None,
    };
    let single = sinkhorn_divergence::<f32>(&x, &y, &config, Gradient::Wanted);
    let double = sinkhorn_divergence::<f64>(&x, &y, &config, Gradient::Wanted);
    assert!(single.value.is_finite() && single.gradient_x.iter().all(|g| g.is_finite()));
    assert!(
        relative(single.value, double.value) < 1e-4,
        "f32 costs {} vs f64 {}",
        single.value,
        double.value
    );
    assert!(relative(single.cross_value, double.cross_value) < 1e-4);
    assert_eq!(single.cross.iterations, double.cross.iterations);
    assert!(
        relative(single.cross.marginal_error, double.cross.marginal_error) < 1e-2,
        "{:?} {:?}",
        single.cross,
        double.cross
    );
}

#[test]
fn identical_clouds_have_no_divergence_and_no_gradient() {
    let dim = 4;
    let xs = cloud(30, dim, 5, 0.0);
    let x = Cloud::new(&xs, dim);
    let divergence = sinkhorn_divergence::<f64>(&x, &x, &tight(0.2), Gradient::Wanted);
    assert!(divergence.value.abs() < 1e-10, "{}", divergence.value);
    assert!(divergence.gradient_x.iter().all(|g| g.abs() < 1e-8));
}

#[test]
fn epsilon_scaling_reaches_the_same_optimum_in_fewer_iterations() {
    let dim = 4;
    let (xs, ys) = (cloud(96, dim, 6, 0.0), cloud(80, dim, 7, 2.0));
    let (x, y) = (Cloud::new(&xs, dim), Cloud::new(&ys, dim));
    let epsilon = 2e-3 * CostMatrix::<f64>::squared_euclidean(&x, &y).mean();
    let plain = SinkhornConfig {
        epsilon,
        max_iterations: 200_000,
        tolerance: 1e-10,
        check_every: 10,
        scaling: None,
    };
    let scaled = SinkhornConfig {
        scaling: Some(0.9),
        ..plain
    };
    let a = sinkhorn_divergence::<f64>(&x, &y, &plain, Gradient::Wanted);
    let b = sinkhorn_divergence::<f64>(&x, &y, &scaled, Gradient::Wanted);
    assert!(
        a.cross.converged && b.cross.converged,
        "{:?} {:?}",
        a.cross,
        b.cross
    );
    assert!(
        relative(b.value, a.value) < 1e-8,
        "{} vs {}",
        b.value,
        a.value
    );
    assert!(relative(b.cross_value, a.cross_value) < 1e-9);
    for (p, q) in a.gradient_x.iter().zip(&b.gradient_x) {
        assert!((p - q).abs() < 1e-6 * a.gradient_x.iter().fold(1e-12f64, |m, g| m.max(g.abs())));
    }
    let total = |c: &xslider_models::sinkhorn::Convergence| c.iterations + c.annealing_stages;
    assert!(b.cross.annealing_stages > 0);
    // One update per stage is a warm start, not a solve: the tail at the final epsilon sets the
    // count (here 2,223 against 3,061 to 1e-10; 1,351 + 72 against 2,261 to 1e-8).
    assert!(
        total(&b.cross) < total(&a.cross),
        "scaled {:?}, plain {:?}",
        b.cross,
        a.cross
    );
}

#[test]
fn the_mean_squared_distance_is_the_cost_matrix_mean() {
    let dim = 5;
    let (xs, ys) = (cloud(37, dim, 8, 0.0), cloud(23, dim, 9, 3.0));
    let (x, y) = (Cloud::new(&xs, dim), Cloud::new(&ys, dim));
    let full = CostMatrix::<f64>::squared_euclidean(&x, &y).mean();
    assert!(relative(x.mean_squared_distance(&y), full) < 1e-12);
}

/// A cloud as a gradient-tracked tensor on the CPU backend.
fn tracked(points: &[f64], dim: usize) -> burn::tensor::Tensor<2> {
    let device = burn::tensor::Device::flex().autodiff();
    let values: Vec<f32> = points.iter().map(|&v| v as f32).collect();
    burn::tensor::Tensor::<2>::from_data(
        burn::tensor::TensorData::new(values, [points.len() / dim, dim]),
        &device,
    )
    .require_grad()
}

fn floats_of(tensor: burn::tensor::Tensor<2>) -> Vec<f64> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
        .into_iter()
        .map(f64::from)
        .collect()
}

#[test]
fn the_tensor_divergence_and_its_gradient_equal_the_host_solve() {
    use xslider_models::sinkhorn::tensor;
    let dim = 6;
    let (xs, ys) = (cloud(64, dim, 10, 0.0), cloud(48, dim, 11, 1.0));
    let (x, y) = (Cloud::new(&xs, dim), Cloud::new(&ys, dim));
    let epsilon = 0.1 * x.mean_squared_distance(&y);
    for (self_dim, scaling) in [(dim, None), (dim, Some(0.5)), (4, None)] {
        let config = SinkhornConfig {
            epsilon,
            max_iterations: 1000,
            tolerance: 1e-6,
            check_every: 1,
            scaling,
        };
        let host = xslider_models::sinkhorn::sinkhorn_divergence_debiased_on::<f64>(
            &x,
            &y,
            self_dim,
            &tight(epsilon),
            Gradient::Wanted,
        );
        let (xt, yt) = (tracked(&xs, dim), tracked(&ys, dim));
        let divergence =
            tensor::sinkhorn_divergence_debiased_on(xt.clone(), yt.clone(), self_dim, &config);
        assert!(
            divergence.marginal_errors.iter().all(|e| *e < 1e-6),
            "{:?}",
            divergence.marginal_errors
        );
        let value = f64::from(divergence.value.clone().into_scalar::<f32>());
        // f32 throughout on the device: a few units of f32's rounding of the problems' values.
        assert!(
            (value - host.value).abs() < 1e-5 * host.cross_value.abs(),
            "self_dim {self_dim}, scaling {scaling:?}: tensor {value} vs host {}",
            host.value
        );
        let grads = divergence.value.backward();
        for (points, expected, which) in [(xt, &host.gradient_x, "x"), (yt, &host.gradient_y, "y")]
        {
            let got = floats_of(points.grad(&grads).expect("a gradient"));
            let largest = expected.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            for (k, (g, e)) in got.iter().zip(expected).enumerate() {
                assert!(
                    (g - e).abs() < 1e-3 * largest,
                    "self_dim {self_dim}, scaling {scaling:?}, d/d{which}[{k}]: tensor {g} vs host {e} (largest {largest})"
                );
            }
        }
        // The mean cross cost on the device is the host's.
        let mean = tensor::mean_squared_distance(&tracked(&xs, dim), &tracked(&ys, dim));
        assert!(relative(mean, x.mean_squared_distance(&y)) < 1e-5, "{mean}");
    }
}
