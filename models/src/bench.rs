//! The model benchmark behind `xslider bench model`: training steps (forward, backward, Adam) at
//! one batch size and inference at another, on random data of the canonical shape, timed like
//! `tests/benches/python/bench_model.py` (warm-ups, then the median of timed calls) so that
//! the two can be compared as a ratio on one machine (docs/benchmarks.md). Each case also says
//! how long a call spent in each phase of the CPU's host path ([`crate::phases`]).

use std::collections::BTreeMap;
use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use serde::Serialize;

use crate::adam::Adam;
use crate::config::TrackerConfig;
use crate::phases;
use crate::product_rates::{self, ProductRate};
use crate::tracker::Tracker;
use crate::train::SequenceModel;

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub config: TrackerConfig,
    pub states: usize,
    pub train_batch: usize,
    pub infer_batch: usize,
    pub warmup: usize,
    pub iters: usize,
    /// Target sequences of the adapted steps as a share of `train_batch`.
    pub target_batch_share: f64,
    /// Whether each case also reports its products' rates by shape ([`crate::product_rates`]).
    pub product_rates: bool,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            config: TrackerConfig::default(),
            states: 100,
            train_batch: 32,
            infer_batch: 256,
            warmup: 3,
            iters: 20,
            target_batch_share: crate::adapt::DEFAULT_TARGET_BATCH_SHARE,
            product_rates: false,
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct CaseResult {
    pub case: &'static str,
    pub batch: usize,
    pub median_s: f64,
    pub min_s: f64,
    pub max_s: f64,
    pub seq_per_s: f64,
    pub first_value: f64,
    pub last_value: f64,
    /// Milliseconds a timed call spent in each phase of the host path that ran
    /// ([`crate::phases`]), by phase name; empty on other devices.
    pub phases_ms: BTreeMap<&'static str, f64>,
    /// The timed calls' matrix products by shape, the longest first, where
    /// [`BenchOptions::product_rates`] asks for them (host path only).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub products: Vec<ProductRate>,
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub parameters: usize,
    pub samples_per_sequence: usize,
    pub train: CaseResult,
    /// An adapted step (the paper's OT alignment with its defaults): a source batch as `train`'s
    /// and a target batch of `target_batch_share` times its sequences, on the host path.
    pub adapt: CaseResult,
    /// `adapt.median_s / train.median_s`: the target batch adds its share of the encoder's work
    /// before any transport.
    pub adapt_over_train: f64,
    /// An adapted step with CIDA's discriminator (its defaults), on the tracker that also takes
    /// the domain index (one more input channel).
    pub cida: CaseResult,
    pub cida_over_train: f64,
    pub infer: CaseResult,
}

fn case(
    name: &'static str,
    batch: usize,
    options: &BenchOptions,
    mut step: impl FnMut() -> f64,
) -> CaseResult {
    // Every warm-up call runs (an iterator's `next` would have run only the first).
    let mut first = f64::NAN;
    for i in 0..options.warmup {
        let value = step();
        if i == 0 {
            first = value;
        }
    }
    let mut times = Vec::with_capacity(options.iters);
    let mut last = first;
    // What the warm-up calls (and anything before them) spent is not this case's.
    phases::take();
    product_rates::take();
    for _ in 0..options.iters.max(1) {
        let start = Instant::now();
        last = step();
        times.push(start.elapsed().as_secs_f64());
    }
    let products = product_rates::take();
    let phases_ms = phases::take()
        .into_iter()
        .filter(|&(_, _, calls)| calls > 0)
        .map(|(phase, seconds, _)| (phase.name(), seconds * 1e3 / times.len() as f64))
        .collect();
    let mut sorted = times.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let median = sorted[sorted.len() / 2];
    CaseResult {
        case: name,
        batch,
        median_s: median,
        min_s: sorted[0],
        max_s: sorted[sorted.len() - 1],
        seq_per_s: batch as f64 / median,
        first_value: first,
        last_value: last,
        phases_ms,
        products,
    }
}

/// Times training and inference of the tracker on `device`.
pub fn run(options: &BenchOptions, device: &Device) -> BenchReport {
    product_rates::record(options.product_rates);
    let (mut model, mut params) = Tracker::new(options.config.clone(), 0, device);
    model.set_target_scale([0.05, 0.05]);
    let samples = options.states * options.config.window;
    let channels = options.config.channels;
    let training = device.clone().autodiff();
    let x = Tensor::<3>::random(
        [options.train_batch, samples, channels],
        Distribution::Normal(0.0, 1.0),
        &training,
    );
    let y = Tensor::<3>::random(
        [options.train_batch, options.states, 2],
        Distribution::Normal(0.0, 0.05),
        &training,
    );
    let mut adam = Adam::new(&params);
    let train = case("train", options.train_batch, options, || {
        let tracked = params.tracked();
        let step = model.train_step(&tracked, x.clone(), y.clone(), &mut |_| None);
        let (value, grads) = (step.loss, step.grads);
        adam.update(&mut params, grads, 1e-3, 0.0, 0.0);
        value
    });
    let target_batch =
        ((options.target_batch_share * options.train_batch as f64).ceil() as usize).max(1);
    let target = Tensor::<3>::random(
        [target_batch, samples, channels],
        Distribution::Normal(0.5, 1.2),
        &training,
    );
    let mut adam = Adam::new(&params);
    let mut objective = crate::adapt::JointOt::new(Default::default());
    let adapt = case("adapt", options.train_batch, options, || {
        let tracked = params.tracked();
        let (step, _) = model.adapted_step(
            &tracked,
            (x.clone(), y.clone()),
            target.clone(),
            &mut objective,
        );
        let (value, grads) = (step.loss, step.grads);
        adam.update(&mut params, grads, 1e-3, 0.0, 0.0);
        value
    });
    // CIDA: the same tracker with the index channel; sources at 0, targets at 1.
    let indexed = crate::TrackerConfig {
        channels: channels + 1,
        domain_index: true,
        ..options.config.clone()
    };
    let (mut cida_model, mut cida_params) = Tracker::new(indexed, 0, device);
    cida_model.set_target_scale([0.05, 0.05]);
    let with_index = |inputs: &Tensor<3>, u: f32| {
        let index = Tensor::<3>::full([inputs.dims()[0], samples, 1], u, &training);
        Tensor::cat(vec![inputs.clone(), index], 2)
    };
    let (xi, ti) = (with_index(&x, 0.0), with_index(&target, 1.0));
    let mut adam = Adam::new(&cida_params);
    let mut discriminator = crate::discriminator::DomainDiscriminator::new(Default::default());
    let cida = case("cida", options.train_batch, options, || {
        let tracked = cida_params.tracked();
        let (step, _) = cida_model.adapted_step(
            &tracked,
            (xi.clone(), y.clone()),
            ti.clone(),
            &mut discriminator,
        );
        let (value, grads) = (step.loss, step.grads);
        adam.update(&mut cida_params, grads, 1e-3, 0.0, 0.0);
        value
    });
    let x = Tensor::<3>::random(
        [options.infer_batch, samples, channels],
        Distribution::Normal(0.0, 1.0),
        device,
    );
    let infer = case("infer", options.infer_batch, options, || {
        let out = model.forward(&params, x.clone());
        out.narrow(0, 0, 1).sum().into_scalar::<f32>() as f64
    });
    product_rates::record(false);
    BenchReport {
        parameters: params.count(),
        samples_per_sequence: samples,
        adapt_over_train: adapt.median_s / train.median_s,
        cida_over_train: cida.median_s / train.median_s,
        train,
        adapt,
        cida,
        infer,
    }
}

/// One case of `xslider bench sinkhorn`: the debiased divergence and its gradient.
#[derive(Clone, Debug, Serialize)]
pub struct SinkhornCase {
    pub case: String,
    pub n: usize,
    pub dim: usize,
    pub epsilon_relative: f64,
    /// Iterations of the cross problem (each self problem runs its own).
    pub cross_iterations: usize,
    /// Epsilon-scaling stages before them (one update each).
    pub annealing_stages: usize,
    pub self_iterations: [usize; 2],
    pub median_s: f64,
    pub min_s: f64,
    pub max_s: f64,
    pub divergence: f64,
    /// `|S - S_ref| / |S_ref|` against [`SinkhornBench::reference_divergence`].
    pub relative_error: f64,
    /// `|grad - grad_ref| / |grad_ref|` (Euclidean norms over both clouds' gradients).
    pub gradient_relative_error: f64,
}

/// What `xslider bench sinkhorn` reports: the cases, and the reference they are measured
/// against (f64 costs, every problem to a marginal error of 1e-10).
#[derive(Clone, Debug, Serialize)]
pub struct SinkhornBench {
    pub reference_divergence: f64,
    pub reference_iterations: [usize; 3],
    pub cases: Vec<SinkhornCase>,
}

/// The clouds of `xslider bench sinkhorn`: uniform in a unit cube, the second shifted by 0.25
/// along every axis, drawn from `SplitMix64::new(7)` (first cloud, then second, row after row),
/// which `models/tests/pot/bench_sinkhorn_torch.py` draws again to solve the same problem.
pub fn sinkhorn_clouds(n: usize, dim: usize) -> (Vec<f64>, Vec<f64>) {
    let mut rng = crate::rng::SplitMix64::new(7);
    let xs: Vec<f64> = (0..n * dim).map(|_| rng.uniform()).collect();
    let ys: Vec<f64> = (0..n * dim).map(|_| rng.uniform() + 0.25).collect();
    (xs, ys)
}

/// Times the debiased Sinkhorn divergence with its gradient on [`sinkhorn_clouds`] with f32
/// costs: `fixed` iterations per problem, to a marginal error of 1e-6 (f32 costs' floor is
/// about 1e-7), and with geomloss's epsilon scaling; each case's error against the f64
/// reference.
pub fn sinkhorn(
    n: usize,
    dim: usize,
    epsilon_relative: f64,
    fixed: usize,
    warmup: usize,
    iters: usize,
) -> SinkhornBench {
    use crate::sinkhorn::{sinkhorn_divergence, Cloud, Gradient, SinkhornConfig};
    let (xs, ys) = sinkhorn_clouds(n, dim);
    let (x, y) = (Cloud::new(&xs, dim), Cloud::new(&ys, dim));
    let epsilon = epsilon_relative * x.mean_squared_distance(&y);
    let reference = sinkhorn_divergence::<f64>(
        &x,
        &y,
        &SinkhornConfig {
            epsilon,
            max_iterations: 100_000,
            tolerance: 1e-10,
            check_every: 1,
            scaling: None,
        },
        Gradient::Wanted,
    );
    let reference_gradient: Vec<f64> = reference
        .gradient_x
        .iter()
        .chain(&reference.gradient_y)
        .copied()
        .collect();
    let reference_norm = l2_norm(reference_gradient.iter().copied());
    let cases = sinkhorn_cases(fixed, epsilon)
        .into_iter()
        .map(|(name, config)| {
            let (times, d) = timed_solves(&x, &y, &config, warmup, iters);
            let difference = l2_norm(
                d.gradient_x
                    .iter()
                    .chain(&d.gradient_y)
                    .zip(&reference_gradient)
                    .map(|(g, r)| g - r),
            );
            SinkhornCase {
                case: format!("divergence+gradient, {name}"),
                n,
                dim,
                epsilon_relative,
                cross_iterations: d.cross.iterations,
                annealing_stages: d.cross.annealing_stages,
                self_iterations: [d.x_self.iterations, d.y_self.iterations],
                median_s: times[times.len() / 2],
                min_s: times[0],
                max_s: times[times.len() - 1],
                divergence: d.value,
                relative_error: (d.value - reference.value).abs() / reference.value.abs(),
                gradient_relative_error: difference / reference_norm,
            }
        })
        .collect();
    SinkhornBench {
        reference_divergence: reference.value,
        reference_iterations: [
            reference.cross.iterations,
            reference.x_self.iterations,
            reference.y_self.iterations,
        ],
        cases,
    }
}

fn l2_norm(values: impl Iterator<Item = f64>) -> f64 {
    values.map(|g| g * g).sum::<f64>().sqrt()
}

/// The bench's cases, each a name and its solver settings at `epsilon`. The annealed cases
/// take geomloss's schedule (one update per epsilon, halving from the largest cost), then one
/// update at epsilon or on to a tolerance.
fn sinkhorn_cases(fixed: usize, epsilon: f64) -> Vec<(String, crate::sinkhorn::SinkhornConfig)> {
    let cases = [
        (format!("{fixed} iterations"), fixed, 0.0, 10, None),
        ("converged to 1e-6".to_owned(), 100_000, 1e-6, 1, None),
        (
            "epsilon-scaling 0.5 then 1 iteration".to_owned(),
            1,
            0.0,
            1,
            Some(0.5),
        ),
        (
            "epsilon-scaling 0.5 then converged to 1e-4".to_owned(),
            100_000,
            1e-4,
            1,
            Some(0.5),
        ),
        (
            "epsilon-scaling 0.5 then converged to 1e-6".to_owned(),
            100_000,
            1e-6,
            1,
            Some(0.5),
        ),
    ];
    cases
        .into_iter()
        .map(|(name, max_iterations, tolerance, check_every, scaling)| {
            let config = crate::sinkhorn::SinkhornConfig {
                epsilon,
                max_iterations,
                tolerance,
                check_every,
                scaling,
            };
            (name, config)
        })
        .collect()
}

/// The f32 divergence with its gradient solved `warmup + iters` times: the timed runs' seconds,
/// sorted, and the last run's result.
fn timed_solves(
    x: &crate::sinkhorn::Cloud<'_>,
    y: &crate::sinkhorn::Cloud<'_>,
    config: &crate::sinkhorn::SinkhornConfig,
    warmup: usize,
    iters: usize,
) -> (Vec<f64>, crate::sinkhorn::Divergence) {
    use crate::sinkhorn::{sinkhorn_divergence, Gradient};
    let mut times = Vec::new();
    let mut last = None;
    for k in 0..warmup + iters {
        let started = Instant::now();
        let d = sinkhorn_divergence::<f32>(x, y, config, Gradient::Wanted);
        let elapsed = started.elapsed().as_secs_f64();
        if k >= warmup {
            times.push(elapsed);
        }
        last = Some(d);
    }
    times.sort_by(f64::total_cmp);
    (times, last.expect("at least one run"))
}

/// `xslider bench training`: the canonical tracker trained for a few epochs on one device and
/// on the CPU's host kernels from the same seed and data, epoch by epoch: the check that a
/// device (a GPU, through burn's tensor path) trains as the CPU does. On the CPU itself the
/// device side is the tensor path, so the check runs (and is tested) where no GPU is.
#[derive(Clone, Debug, Serialize)]
pub struct TrainingCheck {
    pub device: String,
    pub sequences: usize,
    pub epochs: usize,
    /// Mean training loss per epoch, on the CPU's host kernels and on the device.
    pub cpu_losses: Vec<f64>,
    pub device_losses: Vec<f64>,
    /// The largest `|device - cpu| / cpu` over the epochs.
    pub max_relative_difference: f64,
    pub tolerance: f64,
    pub agrees: bool,
    pub cpu_s: f64,
    pub device_s: f64,
}

/// Learnable sequences: the targets are a fixed smooth function of the motion, a speed and a
/// turn rate, which the first and sixth of 9 channels read (the speed channel as
/// `gain * speed + offset`: another sensor's view of the same motion).
pub fn toy_sequences(
    n: usize,
    states: usize,
    window: usize,
    seed: u64,
    gain: f32,
    offset: f32,
) -> crate::data::SequenceSet {
    let mut rng = crate::rng::SplitMix64::new(seed);
    let samples = states * window;
    let (mut inputs, mut targets) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let speed = rng.uniform() as f32;
        let turn = rng.uniform() as f32 - 0.5;
        for _ in 0..samples {
            for c in 0..9 {
                let signal = match c {
                    0 => gain * speed + offset,
                    5 => turn,
                    _ => 0.0,
                };
                inputs.push(signal + 0.05 * (rng.uniform() as f32 - 0.5));
            }
        }
        for s in 0..states {
            targets.push(0.05 * speed * (1.0 + 0.1 * s as f32));
            targets.push(0.3 * turn);
        }
    }
    crate::data::SequenceSet::new(9, samples, states, inputs, targets)
        .expect("well-formed toy sequences")
}

pub fn training_check(
    device: &Device,
    device_name: &str,
    epochs: usize,
    tolerance: f64,
) -> Result<TrainingCheck, crate::ModelError> {
    let config = TrackerConfig::default();
    let data = toy_sequences(64, 20, config.window, 11, 1.0, 0.0);
    let cfg = crate::TrainConfig {
        epochs,
        batch_size: 16,
        learning_rate: 1e-3,
        early_stopping_patience: 0,
        seed: 3,
        ..crate::TrainConfig::default()
    };
    let run =
        |device: &Device, lstm: crate::LstmPath| -> Result<(Vec<f64>, f64), crate::ModelError> {
            let (model, mut params) = Tracker::new(config.clone(), 7, device);
            let mut model = model.with_lstm(lstm);
            let started = Instant::now();
            let outcome = crate::train::fit(
                &mut model,
                &mut params,
                &data,
                &cfg,
                "training-check",
                None,
                &mut crate::train::NoHooks,
            )?;
            let losses = outcome.history.iter().map(|r| r.train_loss).collect();
            Ok((losses, started.elapsed().as_secs_f64()))
        };
    let (cpu_losses, cpu_s) = run(&Device::flex(), crate::LstmPath::Host)?;
    let (device_losses, device_s) = run(device, crate::LstmPath::Tensor)?;
    let max_relative_difference = cpu_losses
        .iter()
        .zip(&device_losses)
        .map(|(c, d)| (d - c).abs() / c.abs().max(1e-12))
        .fold(0.0, f64::max);
    Ok(TrainingCheck {
        device: device_name.to_owned(),
        sequences: data.len(),
        epochs,
        agrees: max_relative_difference <= tolerance
            && device_losses.len() == cpu_losses.len()
            && device_losses.iter().all(|l| l.is_finite()),
        cpu_losses,
        device_losses,
        max_relative_difference,
        tolerance,
        cpu_s,
        device_s,
    })
}
