//! Behaviour of the learners: shapes, gradient flow, fitting, determinism, checkpoints; the
//! Sinkhorn module's in `sinkhorn`.

mod sinkhorn;

use burn::tensor::{Distribution, TensorData};
use xslider_models::adapt::{AdaptationBatch, AdaptationObjective};
// The same sequences seen by another sensor: its speed channel reads `gain * speed + offset`
// (a known transformation of the inputs); the targets are the same function of the motion.
use xslider_models::bench::toy_sequences as shifted_toy_data;
use xslider_models::checkpoint;
use xslider_models::config::{PolarTanh, Schedule};
use xslider_models::data::SequenceSet;
use xslider_models::discriminator::{DomainDiscriminator, DomainDiscriminatorConfig};
use xslider_models::params::tensor_to_vec;
use xslider_models::rng::SplitMix64;
use xslider_models::ronin::Ronin;
use xslider_models::tracker::Tracker;
use xslider_models::train::{self, EpochRecord, NoHooks, SequenceModel, TrainHooks};
use xslider_models::LstmPath;
use xslider_models::{
    Device, Head, ModelError, Params, RoninConfig, Tensor, TrackerConfig, TrainConfig,
};

fn cpu() -> Device {
    Device::flex()
}

fn tiny(head: Head) -> TrackerConfig {
    TrackerConfig {
        channels: 9,
        window: 4,
        conv_layers: 2,
        conv_channels: 8,
        kernel: 3,
        lstm_layers: 2,
        lstm_hidden: 16,
        latent: 8,
        regressor_hidden: 8,
        head,
        polar_tanh: PolarTanh::Scaled,
        feedback: true,
        domain_index: false,
    }
}

/// Sequences whose targets are a smooth function of the inputs (learnable).
fn toy_data(n: usize, states: usize, window: usize, seed: u64) -> SequenceSet {
    shifted_toy_data(n, states, window, seed, 1.0, 0.0)
}

fn quick_config(epochs: usize) -> TrainConfig {
    TrainConfig {
        epochs,
        batch_size: 4,
        learning_rate: 3e-3,
        schedule: Schedule::Constant,
        early_stopping_patience: 0,
        validation_fraction: 0.25,
        ..TrainConfig::default()
    }
}

#[test]
fn the_canonical_tracker_has_the_reference_models_parameters_and_shapes() {
    let (model, params) = Tracker::new(TrackerConfig::default(), 0, &cpu());
    // The PyTorch reference (tests/benches/python/tracker_reference.py): 258,242 parameters.
    assert_eq!(params.count(), 258_242);
    let names: Vec<&str> = params.entries.iter().map(|p| p.name.as_str()).collect();
    for expected in [
        "conv1.weight",
        "conv2.bias",
        "lstm.weight_ih_l0",
        "lstm.weight_hh_l1",
        "lstm.bias_ih_l1",
        "fc_latent.weight",
        "r1.weight",
        "r2.bias",
    ] {
        assert!(
            names.contains(&expected),
            "{expected} missing from {names:?}"
        );
    }
    let r1 = &params.entries[params.index("r1.weight").unwrap()];
    assert_eq!(r1.shape, vec![64, 66], "latent 64 + the 2-wide feedback");
    let x = Tensor::<3>::random([2, 1400, 9], Distribution::Normal(0.0, 1.0), &cpu());
    let latents = model.encode(&params, x.clone());
    assert_eq!(latents.len(), 100, "100 states of 14 samples");
    assert_eq!(latents[0].dims(), [2, 64]);
    assert_eq!(model.forward(&params, x).dims(), [2, 100, 2]);
}

#[test]
fn gradients_reach_every_parameter() {
    for head in [Head::Cartesian, Head::Polar] {
        let (mut model, params) = Tracker::new(tiny(head), 1, &cpu());
        model.set_target_scale([0.05, 0.1]);
        let data = toy_data(3, 5, 4, 2);
        let tracked = params.tracked();
        let x = data.input_batch(&[0, 1, 2], &tracked.device);
        let y = data.target_batch(&[0, 1, 2], &tracked.device);
        let grads = model.loss(model.forward(&tracked, x), y).backward();
        for p in &tracked.entries {
            let g = p
                .value
                .grad(&grads)
                .unwrap_or_else(|| panic!("{head:?}: no gradient for {}", p.name));
            let norm: f32 = tensor_to_vec(g).iter().map(|v| v * v).sum();
            assert!(
                norm > 0.0 && norm.is_finite(),
                "{head:?}: {} gradient {norm}",
                p.name
            );
        }
    }
}

#[test]
fn the_feedback_carries_gradient_from_later_estimates_to_earlier_latents() {
    for (feedback, expect) in [(true, true), (false, false)] {
        let config = TrackerConfig {
            feedback,
            ..tiny(Head::Cartesian)
        };
        let (model, params) = Tracker::new(config, 3, &cpu());
        let device = cpu().autodiff();
        let latents: Vec<Tensor<2>> = (0..6)
            .map(|_| {
                Tensor::<2>::random([2, 8], Distribution::Normal(0.0, 1.0), &device).require_grad()
            })
            .collect();
        let tracked = params.tracked();
        let y = model.regress(&tracked, latents.clone());
        let grads = y.narrow(1, 5, 1).sum().backward();
        let g3 = latents[3]
            .grad(&grads)
            .map(|g| tensor_to_vec(g).iter().map(|v| v.abs()).sum::<f32>())
            .unwrap_or(0.0);
        assert_eq!(
            g3 > 0.0,
            expect,
            "feedback {feedback}: |d y5 / d z3| = {g3}"
        );
    }
}

#[test]
fn the_polar_tanh_reads_its_argument_raw_in_old_model_files_and_scaled_in_new_ones() {
    let new = serde_json::to_value(tiny(Head::Polar)).unwrap();
    assert_eq!(new["polar_tanh"], "scaled");
    let mut old = new.clone();
    old.as_object_mut().unwrap().remove("polar_tanh");
    let old: TrackerConfig = serde_json::from_value(old).unwrap();
    assert_eq!(old.polar_tanh, PolarTanh::Raw);
    assert_eq!(PolarTanh::Raw.gain(0.05), 1.0);
    assert!((PolarTanh::Scaled.gain(0.05) - 0.05 / std::f32::consts::PI).abs() < 1e-9);
}

/// The heading change per unit of the last layer's output at 0, in the loss's units (the
/// target scale): pi / sigma for the raw argument, 1 for the scaled one.
#[test]
fn the_scaled_polar_tanh_has_slope_one_in_the_losss_units() {
    for (polar_tanh, expected) in [
        (PolarTanh::Raw, std::f32::consts::PI / 0.05),
        (PolarTanh::Scaled, 1.0),
    ] {
        let config = TrackerConfig {
            polar_tanh,
            feedback: false,
            ..tiny(Head::Polar)
        };
        let (mut model, mut params) = Tracker::new(config, 4, &cpu());
        model.set_target_scale([0.1, 0.05]);
        // The heading output's bias alone moves u1: a small step from 0.
        let r2_bias = params
            .entries
            .iter()
            .position(|p| p.name == "r2.bias")
            .unwrap();
        let x = Tensor::<3>::random([1, 4, 9], Distribution::Normal(0.0, 1.0), &cpu());
        let heading = |u_shift: f32, params: &mut Params| {
            let mut host = params.to_host();
            host[r2_bias][1] = u_shift;
            params.set_host(host).unwrap();
            tensor_to_vec(model.forward(params, x.clone()))[1] / 0.05
        };
        let (base, moved) = (heading(0.0, &mut params), heading(1e-3, &mut params));
        // The slope at the state's own u1 (near 0 for fresh weights): within 1 % of the claim.
        let slope = (moved - base) / 1e-3;
        assert!(
            (slope - expected).abs() < 0.01 * expected,
            "{polar_tanh:?}: slope {slope}, expected {expected}"
        );
    }
}

#[test]
fn the_polar_heading_change_stays_within_pi() {
    let (mut model, mut params) = Tracker::new(tiny(Head::Polar), 4, &cpu());
    model.set_target_scale([0.05, 0.2]);
    // Blow the weights up so the pre-activation saturates.
    let big: Vec<Vec<f32>> = params
        .to_host()
        .into_iter()
        .map(|v| v.into_iter().map(|w| w * 50.0).collect())
        .collect();
    params.set_host(big).unwrap();
    let x = Tensor::<3>::random([4, 20, 9], Distribution::Normal(0.0, 3.0), &cpu());
    let out = tensor_to_vec(model.forward(&params, x));
    let dphi: Vec<f32> = out.iter().skip(1).step_by(2).copied().collect();
    assert!(dphi.iter().all(|v| v.abs() <= std::f32::consts::PI + 1e-5));
    assert!(
        dphi.iter().any(|v| v.abs() > 3.0),
        "saturates near pi: {dphi:?}"
    );
}

#[test]
fn a_tiny_tracker_overfits_four_sequences_tenfold() {
    let data = toy_data(4, 5, 4, 5);
    let (mut model, mut params) = Tracker::new(tiny(Head::Cartesian), 6, &cpu());
    let cfg = TrainConfig {
        validation_fraction: 0.0,
        learning_rate: 1e-2,
        epochs: 150,
        ..quick_config(150)
    };
    let outcome = train::fit(
        &mut model,
        &mut params,
        &data,
        &cfg,
        "overfit",
        None,
        &mut NoHooks,
    )
    .unwrap();
    let first = outcome.history[0].train_loss;
    let best = outcome.best_loss;
    assert!(best < first / 10.0, "loss fell from {first} to only {best}");
}

#[test]
fn training_is_deterministic_for_a_seed_and_differs_across_seeds() {
    let data = toy_data(8, 5, 4, 7);
    let run = |seed: u64| {
        let (mut model, mut params) = Tracker::new(tiny(Head::Polar), seed, &cpu());
        let cfg = TrainConfig {
            seed,
            ..quick_config(3)
        };
        let outcome = train::fit(
            &mut model,
            &mut params,
            &data,
            &cfg,
            "det",
            None,
            &mut NoHooks,
        )
        .unwrap();
        (params.to_host(), outcome.history)
    };
    let (a, history_a) = run(1);
    let (b, history_b) = run(1);
    assert_eq!(a, b, "same seed, same parameters bit for bit");
    assert_eq!(history_a, history_b);
    let (c, _) = run(2);
    assert_ne!(a, c);
}

/// Stops the run after `after` epochs, as a kill would (the checkpoint is already written).
struct KillAfter {
    after: usize,
}
impl<M> TrainHooks<M> for KillAfter {
    fn epoch(&mut self, record: &EpochRecord) -> Result<(), ModelError> {
        if record.epoch + 1 >= self.after {
            return Err(ModelError::Cancelled);
        }
        Ok(())
    }
}

#[test]
fn a_killed_training_resumes_from_its_checkpoint_to_the_same_result() {
    let data = toy_data(10, 5, 4, 8);
    let cfg = TrainConfig {
        schedule: Schedule::Cosine,
        early_stopping_patience: 3,
        ..quick_config(5)
    };
    let dir = tempfile::tempdir().unwrap();
    let fresh = || Tracker::new(tiny(Head::Cartesian), 9, &cpu());

    let (mut model, mut params) = fresh();
    let once = train::fit(
        &mut model,
        &mut params,
        &data,
        &cfg,
        "run",
        None,
        &mut NoHooks,
    )
    .unwrap();
    let uninterrupted = params.to_host();

    let path = dir.path().join("checkpoint.safetensors");
    // Each call is a new process: fresh parameters, whatever checkpoint is on disk.
    let run = |fingerprint: &str, hooks: &mut dyn TrainHooks<Tracker>| {
        let (mut model, mut params) = fresh();
        train::fit(
            &mut model,
            &mut params,
            &data,
            &cfg,
            fingerprint,
            Some(&path),
            hooks,
        )
        .map(|outcome| (outcome, params.to_host()))
    };
    let killed = run("run", &mut KillAfter { after: 2 });
    assert!(matches!(killed, Err(ModelError::Cancelled)));
    assert!(path.exists());
    let (resumed, resumed_params) = run("run", &mut NoHooks).unwrap();
    assert_eq!(resumed.resumed_from_epoch, Some(2));
    assert_eq!(
        resumed_params, uninterrupted,
        "resumed == uninterrupted, bit for bit"
    );
    assert_eq!(resumed.history, once.history);

    // A checkpoint of another run (other fingerprint) is not resumed from.
    let (other, _) = run("other", &mut NoHooks).unwrap();
    assert_eq!(other.resumed_from_epoch, None);
}

#[test]
fn checkpoints_round_trip_names_shapes_and_values() {
    let (_, params) = Tracker::new(tiny(Head::Cartesian), 10, &cpu());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let tensors: Vec<checkpoint::HostTensor> = params
        .entries
        .iter()
        .zip(params.to_host())
        .map(|(p, values)| checkpoint::HostTensor {
            name: p.name.clone(),
            shape: p.shape.clone(),
            values,
        })
        .collect();
    let mut meta = std::collections::HashMap::new();
    meta.insert("note".to_owned(), "hello".to_owned());
    checkpoint::write(&path, &tensors, meta).unwrap();
    let (back, meta) = checkpoint::read(&path).unwrap();
    assert_eq!(meta["note"], "hello");
    let mut expected = tensors.clone();
    expected.sort_by(|a, b| a.name.cmp(&b.name));
    assert_eq!(back, expected);
    // No temporary is left beside it.
    let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(names.len(), 1);
    // A truncated file is reported, not misread.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let error = checkpoint::read(&path).unwrap_err().to_string();
    assert!(error.contains("m.safetensors"), "{error}");
}

#[test]
fn a_nan_loss_fails_training_with_a_clear_error() {
    let data = toy_data(4, 5, 4, 11);
    let (mut model, mut params) = Tracker::new(tiny(Head::Cartesian), 12, &cpu());
    let mut values = params.to_host();
    values[0][0] = f32::NAN;
    params.set_host(values).unwrap();
    let error = train::fit(
        &mut model,
        &mut params,
        &data,
        &quick_config(2),
        "nan",
        None,
        &mut NoHooks,
    )
    .unwrap_err();
    assert!(
        matches!(
            error,
            ModelError::Diverged {
                epoch: 0,
                batch: 0,
                ..
            }
        ),
        "{error}"
    );
    assert!(error.to_string().contains("not finite"), "{error}");
}

#[test]
fn non_finite_training_data_is_rejected_with_its_position() {
    let mut inputs = vec![0.0f32; 2 * 8 * 9];
    inputs[8 * 9 + 3] = f32::INFINITY;
    let error = SequenceSet::new(9, 8, 2, inputs, vec![0.0; 8]).unwrap_err();
    assert!(error.to_string().contains("sequence 1"), "{error}");
}

#[test]
fn ronin_predicts_per_state_and_random_yaw_keeps_norms() {
    let config = RoninConfig {
        channels: 6,
        lstm_layers: 2,
        lstm_hidden: 12,
        bottleneck: 4,
        window: 4,
    };
    let (mut model, params): (Ronin, Params) = Ronin::new(config, 13, &cpu());
    model.set_target_scale([0.05, 0.05]);
    let x = Tensor::<3>::random([3, 20, 6], Distribution::Normal(0.0, 1.0), &cpu());
    assert_eq!(model.forward(&params, x).dims(), [3, 5, 2]);
    let mut inputs: Vec<f32> = (0..2 * 20 * 6).map(|i| (i % 7) as f32 - 3.0).collect();
    let mut targets: Vec<f32> = (0..2 * 5 * 2).map(|i| (i % 5) as f32 * 0.01).collect();
    let (before_in, before_t) = (inputs.clone(), targets.clone());
    model.augment(&mut inputs, &mut targets, 2, &mut SplitMix64::new(1));
    assert_ne!(inputs, before_in);
    let norm = |v: &[f32], i: usize, j: usize| (v[i] * v[i] + v[j] * v[j]).sqrt();
    for k in 0..40 {
        let (a, b) = (&before_in[k * 6..], &inputs[k * 6..]);
        assert!((norm(a, 0, 1) - norm(b, 0, 1)).abs() < 1e-4);
        assert!((norm(a, 3, 4) - norm(b, 3, 4)).abs() < 1e-4);
        assert_eq!(a[2], b[2], "the vertical axis is untouched");
    }
    for k in 0..10 {
        assert!(
            (norm(&before_t, 2 * k, 2 * k + 1) - norm(&targets, 2 * k, 2 * k + 1)).abs() < 1e-6
        );
    }
    // The loss compares integrated positions: a constant per-step bias costs more than noise.
    let zeros = Tensor::<3>::zeros([1, 5, 2], &cpu());
    let bias = Tensor::<3>::from_data(TensorData::new(vec![0.01f32; 10], [1, 5, 2]), &cpu());
    let alternating = Tensor::<3>::from_data(
        TensorData::new(
            (0..10)
                .map(|i| if (i / 2) % 2 == 0 { 0.01f32 } else { -0.01 })
                .collect(),
            [1, 5, 2],
        ),
        &cpu(),
    );
    let l_bias = model.loss(bias, zeros.clone()).into_scalar::<f32>();
    let l_alt = model.loss(alternating, zeros).into_scalar::<f32>();
    assert!(l_bias > 3.0 * l_alt, "{l_bias} vs {l_alt}");
}

/// The host path (`ours`) gives the tensor path's (`reference`) predictions and gradients.
fn assert_same_steps<M: SequenceModel>(
    reference: &M,
    ours: &M,
    params: &Params,
    data: &SequenceSet,
    batch: usize,
    what: &str,
) {
    let idx: Vec<usize> = (0..batch).collect();
    let x = data.input_batch(&idx, &cpu());
    let a = tensor_to_vec(reference.forward(params, x.clone()));
    let b = tensor_to_vec(ours.forward(params, x));
    let worst = a
        .iter()
        .zip(&b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "{what}: predictions differ by {worst}");
    let tracked = params.tracked();
    let x = data.input_batch(&idx, &tracked.device);
    let y = data.target_batch(&idx, &tracked.device);
    // With an extra loss term on the last parameter (as adaptation losses will add).
    let last = params.len() - 1;
    let mut extra = |p: &Params| Some(p.vector(last).powi_scalar(2).sum().mul_scalar(3.0));
    let expected = reference.train_step(&tracked, x.clone(), y.clone(), &mut extra);
    let tracked = params.tracked();
    let got = ours.train_step(&tracked, x, y, &mut extra);
    assert!(
        (expected.loss - got.loss).abs() < 1e-6 * expected.loss.abs().max(1.0),
        "{what}: loss"
    );
    assert_same_gradients(expected.grads, got.grads, params, 1e-4, what);
}

/// Every parameter's gradient within `tolerance` of the reference's, relative to the tensor's
/// largest.
fn assert_same_gradients(
    expected: Vec<Option<burn::tensor::Tensor<1>>>,
    got: Vec<Option<burn::tensor::Tensor<1>>>,
    params: &Params,
    tolerance: f32,
    what: &str,
) {
    for (i, (r, o)) in expected.into_iter().zip(got).enumerate() {
        let (r, o) = (tensor_to_vec(r.unwrap()), tensor_to_vec(o.unwrap()));
        let scale = r.iter().map(|v| v.abs()).fold(0.0f32, f32::max).max(1e-6);
        let worst = r
            .iter()
            .zip(&o)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst / scale < tolerance,
            "{what}: gradient of {} differs by {worst} (scale {scale})",
            params.entries[i].name
        );
    }
}

/// A tracker's host kernels (CPU) against its tensor path, on the first `batch` sequences.
fn assert_host_tracker_equals_tensor_tracker(
    config: TrackerConfig,
    data: &SequenceSet,
    batch: usize,
    what: &str,
) {
    let (model, params) = Tracker::new(config, 15, &cpu());
    let mut model = model.with_lstm(LstmPath::Tensor);
    model.set_target_scale([0.05, 0.1]);
    let host = model.clone().with_lstm(LstmPath::Host);
    assert_same_steps(&model, &host, &params, data, batch, what);
}

#[test]
fn the_host_encoder_step_equals_the_tensor_step() {
    for (head, polar_tanh) in [
        (Head::Cartesian, PolarTanh::Scaled),
        (Head::Polar, PolarTanh::Scaled),
        (Head::Polar, PolarTanh::Raw),
    ] {
        let data = toy_data(3, 6, 4, 16);
        let config = TrackerConfig {
            polar_tanh,
            ..tiny(head)
        };
        let what = format!("{head:?} {polar_tanh:?}");
        assert_host_tracker_equals_tensor_tracker(config, &data, 3, &what);
    }
    // Large enough that the host kernels split the windows into parts of several blocks, the
    // LSTM's inference runs several chunks of steps, g_loc's second layer runs in Winograd's
    // tiles (32 input channels or more), and channel counts are not multiples of the 16-lane
    // vectors.
    let config = TrackerConfig {
        window: 14,
        conv_channels: 36,
        lstm_hidden: 24,
        latent: 12,
        regressor_hidden: 10,
        ..tiny(Head::Polar)
    };
    assert_host_tracker_equals_tensor_tracker(config, &toy_data(14, 20, 14, 19), 14, "blocks");
    let config = RoninConfig {
        channels: 9,
        lstm_layers: 3,
        lstm_hidden: 10,
        bottleneck: 4,
        window: 4,
    };
    let (model, params) = Ronin::new(config, 17, &cpu());
    let mut model = model.with_lstm(LstmPath::Tensor);
    model.set_target_scale([0.05, 0.05]);
    let host = model.clone().with_lstm(LstmPath::Host);
    assert_same_steps(&model, &host, &params, &toy_data(3, 6, 4, 18), 3, "RoNIN");
}

/// The adapted step's loss at the given parameter values: source MSE plus a fresh objective.
fn adapted_loss(
    model: &Tracker,
    params: &Params,
    data: &SequenceSet,
    objective: &dyn Fn() -> Box<dyn AdaptationObjective>,
) -> (train::Step, f64) {
    let (source, target): (Vec<usize>, Vec<usize>) = ((0..4).collect(), (4..8).collect());
    let mut objective = objective();
    model.adapted_step(
        params,
        (
            data.input_batch(&source, &cpu()),
            data.target_batch(&source, &cpu()),
        ),
        data.input_batch(&target, &cpu()),
        &mut *objective,
    )
}

fn joint_ot(
    config: xslider_models::adapt::JointOtConfig,
) -> impl Fn() -> Box<dyn AdaptationObjective> {
    move || Box::new(xslider_models::adapt::JointOt::new(config.clone()))
}

/// The sequences with one more input channel: each one's domain index.
fn with_index(data: &SequenceSet, index: impl Fn(usize) -> f32) -> SequenceSet {
    let mut inputs = Vec::with_capacity(data.inputs.len() / data.channels * (data.channels + 1));
    for (q, sequence) in data
        .inputs
        .chunks_exact(data.channels * data.samples)
        .enumerate()
    {
        for sample in sequence.chunks_exact(data.channels) {
            inputs.extend_from_slice(sample);
            inputs.push(index(q));
        }
    }
    SequenceSet::new(
        data.channels + 1,
        data.samples,
        data.states,
        inputs,
        data.targets.clone(),
    )
    .unwrap()
}

/// Eight toy sequences, sources at index 0 and 0.25, targets at 0.75 and 1, and a tiny
/// tracker that reads the index.
fn indexed_setup() -> (SequenceSet, Tracker, Params) {
    let data = with_index(&toy_data(8, 6, 4, 31), |q| [0.0, 0.25, 0.75, 1.0][q / 2]);
    let (mut model, params) = Tracker::new(indexed_tiny(), 15, &cpu());
    model.set_target_scale([0.05, 0.1]);
    (data, model, params)
}

fn indexed_tiny() -> TrackerConfig {
    TrackerConfig {
        channels: 10,
        domain_index: true,
        ..tiny(Head::Cartesian)
    }
}

#[test]
fn the_adapted_step_gradient_equals_finite_differences_through_the_whole_model() {
    let data = toy_data(8, 6, 4, 31);
    let (model, params) = Tracker::new(tiny(Head::Cartesian), 15, &cpu());
    let mut model = model.with_lstm(LstmPath::Host);
    model.set_target_scale([0.05, 0.1]);
    // The latent alignment alone (target latents and source latents), then the joint cost
    // whose label part pulls the target predictions (each term would dwarf the other's
    // gradient in one combined check), then the joint cost debiased on the latents alone.
    for (alpha, lambda_t, latents_only) in
        [(200.0, 0.0, false), (0.5, 0.5, false), (0.5, 0.5, true)]
    {
        let config = xslider_models::adapt::JointOtConfig {
            debias_latents_only: latents_only,
            // A fixed epsilon: a relative one follows the points, and its change is (by design)
            // not differentiated.
            epsilon: Some(0.05),
            max_iterations: 20_000,
            max_points: 1000,
            alpha,
            lambda_t,
            ..Default::default()
        };
        let name = format!("{config:?}");
        check_adapted_gradient(&model, &params, &data, &joint_ot(config), &name);
    }
}

#[test]
fn the_cida_and_pcida_gradients_equal_finite_differences_through_the_whole_model() {
    // Sources at index 0 and 0.25, targets at 0.75 and 1: the discriminator (fixed: no update
    // inside the step, so that the loss is a function of the tracker's parameters) regresses
    // the index from latents of an encoder that also reads it.
    let (data, model, params) = indexed_setup();
    let model = model.with_lstm(LstmPath::Host);
    for probabilistic in [false, true] {
        let config = DomainDiscriminatorConfig {
            probabilistic,
            steps: 0,
            max_points: 1000,
            hidden: 12,
            // A weight that makes the adversarial term's gradient comparable with the source
            // loss's, so that the check sees it.
            weight: 50.0,
            seed: 3,
            ..Default::default()
        };
        let name = format!("{config:?}");
        let make = move || -> Box<dyn AdaptationObjective> {
            Box::new(DomainDiscriminator::new(config.clone()))
        };
        check_adapted_gradient(&model, &params, &data, &make, &name);
    }
}

fn check_adapted_gradient(
    model: &Tracker,
    params: &Params,
    data: &SequenceSet,
    objective: &dyn Fn() -> Box<dyn AdaptationObjective>,
    config: &str,
) {
    let (step, ot_loss) = adapted_loss(model, params, data, objective);
    assert!(ot_loss != 0.0 && ot_loss.is_finite(), "{ot_loss}");
    // The plain step's loss is the source MSE alone; the adapted one adds the objective.
    let plain = model.train_step(
        params,
        data.input_batch(&[0, 1, 2, 3], &cpu()),
        data.target_batch(&[0, 1, 2, 3], &cpu()),
        &mut |_| None,
    );
    assert!((step.loss - plain.loss - ot_loss).abs() < 1e-9 * step.loss.max(1.0));
    // The objective moves the gradient: a do-nothing objective (or one whose gradients do not
    // reach the encoder) fails here before the finite differences.
    // Per tensor, the largest change against the tensor's largest plain gradient; the
    // encoder's tensors must move.
    let mut moved = 0.0f32;
    for (a, b) in step.grads.iter().zip(&plain.grads) {
        let (a, b) = (
            tensor_to_vec(a.clone().unwrap()),
            tensor_to_vec(b.clone().unwrap()),
        );
        let change = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        let scale = b.iter().map(|y| y.abs()).fold(1e-12, f32::max);
        moved = moved.max(change / scale);
    }
    assert!(
        moved > 0.2,
        "{config:?}: the objective moves the gradient by {moved} at most"
    );
    let host = params.to_host();
    let mut checked = 0;
    for (i, values) in host.iter().enumerate() {
        let analytic = tensor_to_vec(step.grads[i].clone().unwrap());
        let plain_grad = tensor_to_vec(plain.grads[i].clone().unwrap());
        // The coordinates where the objective moves the gradient most.
        let mut order: Vec<usize> = (0..values.len()).collect();
        order.sort_by(|&a, &b| {
            let d = |k: usize| (analytic[k] - plain_grad[k]).abs();
            d(b).total_cmp(&d(a))
        });
        for &k in order.iter().take(2) {
            let h = 1e-2 * values[k].abs().max(0.1);
            let at = |delta: f32| {
                let mut moved = host.clone();
                moved[i][k] += delta;
                let mut p = params.clone();
                p.set_host(moved).unwrap();
                adapted_loss(model, &p, data, objective).0.loss
            };
            let numeric = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let g = f64::from(analytic[k]);
            assert!(
                (numeric - g).abs() < 0.03 * numeric.abs().max(g.abs()) + 2e-4,
                "{config:?}: {} [{k}]: analytic {g}, numeric {numeric} (plain {})",
                params.entries[i].name,
                plain_grad[k]
            );
            checked += 1;
        }
    }
    assert!(checked >= 2 * host.len());
}

/// The debiased Sinkhorn divergence between the latents of two sets under one model.
fn latent_divergence(model: &Tracker, params: &Params, a: &SequenceSet, b: &SequenceSet) -> f64 {
    use xslider_models::sinkhorn::{sinkhorn_divergence, Cloud, Gradient, SinkhornConfig};
    let latents = |data: &SequenceSet| -> Vec<f64> {
        let all: Vec<usize> = (0..data.len()).collect();
        let pass = model.host_pass(params, data.input_batch(&all, &cpu()));
        pass.latents().iter().map(|&v| f64::from(v)).collect()
    };
    let (xs, ys) = (latents(a), latents(b));
    let dim = model.config.latent;
    let (x, y) = (Cloud::new(&xs, dim), Cloud::new(&ys, dim));
    let epsilon = 0.05 * x.mean_squared_distance(&y);
    sinkhorn_divergence::<f64>(&x, &y, &SinkhornConfig::new(epsilon), Gradient::NotWanted).value
}

#[test]
fn ot_adaptation_aligns_latents_and_lowers_the_target_error_under_a_known_input_shift() {
    let (states, window) = (6, 4);
    let source = toy_data(48, states, window, 41);
    // The target domain's sensor reads the speed channel with another gain and an offset.
    let target = shifted_toy_data(48, states, window, 42, 1.6, 0.4);
    let cfg = TrainConfig {
        epochs: 40,
        batch_size: 8,
        learning_rate: 3e-3,
        seed: 5,
        early_stopping_patience: 0,
        ..TrainConfig::default()
    };
    let train = |adapt: bool| {
        let (model, mut params) = Tracker::new(tiny(Head::Cartesian), 9, &cpu());
        let mut model = model.with_lstm(LstmPath::Host);
        // The defaults (DeepJDOT's): nothing here is chosen for this data.
        let mut objective = xslider_models::adapt::JointOt::new(Default::default());
        let adaptation = adapt.then_some(train::Adaptation {
            target: &target,
            objective: &mut objective,
            target_batch_share: 1.0,
        });
        train::fit_with(
            &mut model,
            &mut params,
            &source,
            adaptation,
            &cfg,
            "shift",
            None,
            &mut NoHooks,
        )
        .unwrap();
        let all: Vec<usize> = (0..target.len()).collect();
        let target_loss = train::evaluate_loss(&model, &params, &target, &all, 256);
        let divergence = latent_divergence(&model, &params, &source, &target);
        (target_loss, divergence)
    };
    let (augment_loss, augment_divergence) = train(false);
    let (ot_loss, ot_divergence) = train(true);
    eprintln!(
        "target loss: source only {augment_loss}, OT {ot_loss}; latent divergence: {augment_divergence}, {ot_divergence}"
    );
    assert!(ot_divergence < augment_divergence, "OT aligns the latents");
    assert!(ot_loss < augment_loss, "OT lowers the target error");
}

/// An objective with state: the OT alignment whose weight decays with the steps it has taken,
/// so that a resumed training that lost the count would not reproduce the bits.
struct DecayingOt {
    inner: xslider_models::adapt::JointOt,
    steps: u64,
}

impl xslider_models::adapt::AdaptationObjective for DecayingOt {
    fn evaluate(
        &mut self,
        batch: &xslider_models::adapt::AdaptationBatch<'_>,
    ) -> xslider_models::adapt::AdaptationTerms {
        self.inner.config.weight = 1.0 / (1.0 + self.steps as f64 / 4.0);
        self.steps += 1;
        self.inner.evaluate(batch)
    }
    fn state(&self) -> serde_json::Value {
        serde_json::json!({ "steps": self.steps })
    }
    fn restore(&mut self, state: &serde_json::Value) -> Result<(), ModelError> {
        self.steps = state["steps"]
            .as_u64()
            .ok_or(ModelError::Config("no steps".into()))?;
        Ok(())
    }
}

/// An objective that adds nothing and records each step's source and target batch sizes.
struct BatchSizes(Vec<(usize, usize)>);

impl AdaptationObjective for BatchSizes {
    fn evaluate(&mut self, batch: &AdaptationBatch<'_>) -> xslider_models::adapt::AdaptationTerms {
        self.0.push((batch.source_batch, batch.target_batch));
        Default::default()
    }
}

#[test]
fn an_adapted_step_takes_its_share_of_target_sequences() {
    let (source, target) = (toy_data(12, 6, 4, 3), toy_data(10, 6, 4, 4));
    let cfg = quick_config(1);
    // 9 training sequences in batches of 4, 4 and 1.
    for (share, expected) in [
        (1.0, [(4, 4), (4, 4), (1, 1)]),
        (0.5, [(4, 2), (4, 2), (1, 1)]),
        (0.01, [(4, 1), (4, 1), (1, 1)]),
        (2.0, [(4, 8), (4, 8), (1, 2)]),
    ] {
        let (model, mut params) = Tracker::new(tiny(Head::Cartesian), 9, &cpu());
        let mut model = model.with_lstm(LstmPath::Host);
        let mut sizes = BatchSizes(Vec::new());
        train::fit_with(
            &mut model,
            &mut params,
            &source,
            Some(train::Adaptation {
                target: &target,
                objective: &mut sizes,
                target_batch_share: share,
            }),
            &cfg,
            "sizes",
            None,
            &mut NoHooks,
        )
        .unwrap();
        assert_eq!(sizes.0, expected, "share {share}");
    }
}

/// Trains with an objective three ways: uninterrupted, killed after two epochs, resumed from
/// the checkpoint; asserts that the resumed run ends with the uninterrupted one's parameters,
/// history and objective state, bit for bit, and returns that history and state.
fn assert_adapted_training_resumes<O: AdaptationObjective>(
    config: TrackerConfig,
    source: &SequenceSet,
    target: &SequenceSet,
    make: impl Fn() -> O,
) -> (Vec<EpochRecord>, serde_json::Value) {
    let cfg = quick_config(4);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("checkpoint.safetensors");
    let run = |checkpoint: Option<&std::path::Path>, hooks: &mut dyn TrainHooks<Tracker>| {
        let (model, mut params) = Tracker::new(config.clone(), 9, &cpu());
        let mut model = model.with_lstm(LstmPath::Host);
        let mut objective = make();
        let outcome = train::fit_with(
            &mut model,
            &mut params,
            source,
            Some(train::Adaptation {
                target,
                objective: &mut objective,
                target_batch_share: xslider_models::adapt::DEFAULT_TARGET_BATCH_SHARE,
            }),
            &cfg,
            "adapted",
            checkpoint,
            hooks,
        );
        outcome.map(|o| (o, params.to_host(), objective.state()))
    };
    let (once, uninterrupted, state) = run(None, &mut NoHooks).unwrap();
    let killed = run(Some(&path), &mut KillAfter { after: 2 });
    assert!(matches!(killed, Err(ModelError::Cancelled)));
    let (resumed, resumed_params, resumed_state) = run(Some(&path), &mut NoHooks).unwrap();
    assert_eq!(resumed.resumed_from_epoch, Some(2));
    assert_eq!(
        resumed_state, state,
        "the objective's state came back from the checkpoint"
    );
    assert_eq!(
        resumed_params, uninterrupted,
        "resumed == uninterrupted, bit for bit"
    );
    assert_eq!(resumed.history, once.history);
    (once.history, state)
}

#[test]
fn a_killed_adapted_training_resumes_with_its_objective_state_to_the_same_bits() {
    let (_, state) = assert_adapted_training_resumes(
        tiny(Head::Cartesian),
        &toy_data(10, 5, 4, 8),
        &shifted_toy_data(10, 5, 4, 9, 1.6, 0.4),
        || DecayingOt {
            inner: xslider_models::adapt::JointOt::new(Default::default()),
            steps: 0,
        },
    );
    // Four epochs of two batches (10 sequences less the validation share, in batches of 4).
    assert_eq!(state["steps"], 4 * 2);
}

/// A batch of free latents (no encoder): `n` source states at index 0 and `n` target states at
/// index 1, one state per sequence.
fn free_batch<'a>(
    latents: &'a (Vec<f32>, Vec<f32>),
    labels: &'a [f32],
    index: &'a (Vec<f32>, Vec<f32>),
    dim: usize,
) -> AdaptationBatch<'a> {
    let n = index.0.len();
    AdaptationBatch {
        latent: dim,
        target_scale: [1.0, 1.0],
        source_steps: 1,
        source_batch: n,
        target_steps: 1,
        target_batch: n,
        source_latents: &latents.0,
        source_predictions: labels,
        source_labels: labels,
        target_latents: &latents.1,
        target_predictions: labels,
        source_index: &index.0,
        target_index: &index.1,
    }
}

/// A fresh discriminator fitted for `steps` on fixed latents: its `L_D` before and after.
fn probe_fit(batch: &AdaptationBatch<'_>, probabilistic: bool, steps: usize) -> (f64, f64) {
    let mut probe = DomainDiscriminator::new(DomainDiscriminatorConfig {
        probabilistic,
        weight: 0.0,
        learning_rate: 3e-3,
        seed: 99,
        ..Default::default()
    });
    let mut first = f64::NAN;
    for k in 0..steps {
        probe.evaluate(batch);
        if k == 0 {
            first = probe.last.as_ref().unwrap().loss_before;
        }
    }
    (first, probe.last.unwrap().loss_after)
}

#[test]
fn the_discriminators_learn_the_index_from_latents_that_carry_it_and_a_fixed_one_stays_fixed() {
    // Latents that carry the index along their first axis, beside noise.
    let (n, dim) = (64, 8);
    let mut rng = SplitMix64::new(4);
    let mut draw = |u: f32| -> Vec<f32> {
        (0..n * dim)
            .map(|i| {
                let noise = rng.uniform() as f32 - 0.5;
                if i % dim == 0 {
                    u + 0.3 * noise
                } else {
                    noise
                }
            })
            .collect()
    };
    let latents = (draw(0.0), draw(1.0));
    let index = (vec![0.0f32; n], vec![1.0f32; n]);
    let labels = vec![0.0f32; 2 * n];
    let batch = free_batch(&latents, &labels, &index, dim);
    for probabilistic in [false, true] {
        let (before, fitted) = probe_fit(&batch, probabilistic, 400);
        assert!(
            fitted < before - 0.1,
            "probabilistic {probabilistic}: a discriminator learns the index: {before} -> {fitted}"
        );
        let mut fixed = DomainDiscriminator::new(DomainDiscriminatorConfig {
            probabilistic,
            steps: 0,
            ..Default::default()
        });
        let first = fixed.evaluate(&batch).loss;
        for _ in 0..3 {
            assert_eq!(fixed.evaluate(&batch).loss, first);
        }
    }
}

#[test]
fn a_killed_cida_training_resumes_with_its_discriminator_to_the_same_bits() {
    let (history, state) = assert_adapted_training_resumes(
        indexed_tiny(),
        &with_index(&toy_data(10, 5, 4, 8), |_| 0.0),
        &with_index(&shifted_toy_data(10, 5, 4, 9, 1.6, 0.4), |_| 1.0),
        || {
            DomainDiscriminator::new(DomainDiscriminatorConfig {
                probabilistic: true,
                ..Default::default()
            })
        },
    );
    assert!(!state.is_null(), "the discriminator has a state to carry");
    assert!(
        history.iter().all(|r| r.adaptation_loss != 0.0),
        "{history:?}"
    );
}

#[test]
fn the_training_check_agrees_on_the_cpu_and_says_what_it_compared() {
    let check = xslider_models::bench::training_check(&cpu(), "cpu", 2, 1e-3).unwrap();
    assert!(check.agrees, "{check:?}");
    assert_eq!((check.cpu_losses.len(), check.device_losses.len()), (2, 2));
    assert!(
        check.cpu_losses[1] < check.cpu_losses[0],
        "it trains: {check:?}"
    );
    // Two implementations, not one run twice: the losses differ in their last bits.
    assert!(check.max_relative_difference > 0.0, "{check:?}");
}

#[test]
fn the_host_adapted_step_equals_the_tensor_adapted_step_for_every_objective() {
    let (data, reference, params) = indexed_setup();
    let reference = reference.with_lstm(LstmPath::Tensor);
    let host = reference.clone().with_lstm(LstmPath::Host);
    type MakeObjective = Box<dyn Fn() -> Box<dyn AdaptationObjective>>;
    let objectives: Vec<(&str, MakeObjective)> = vec![
        ("ot", Box::new(joint_ot(Default::default()))),
        (
            "ot, latents debiased",
            Box::new(joint_ot(xslider_models::adapt::JointOtConfig {
                debias_latents_only: true,
                ..Default::default()
            })),
        ),
        (
            "cida",
            Box::new(|| Box::new(DomainDiscriminator::new(Default::default()))),
        ),
        (
            "pcida",
            Box::new(|| {
                Box::new(DomainDiscriminator::new(DomainDiscriminatorConfig {
                    probabilistic: true,
                    ..Default::default()
                }))
            }),
        ),
    ];
    let source: Vec<usize> = (0..4).collect();
    // As many target sequences as source ones, fewer, and shorter ones (the host step's two
    // passes where the shapes differ, its one joint pass where they do not).
    let window = reference.config.window;
    let targets: [(&str, Vec<usize>, Option<usize>); 3] = [
        ("equal batches", (4..8).collect(), None),
        ("a smaller target batch", (4..7).collect(), None),
        (
            "shorter target sequences",
            (4..8).collect(),
            Some(2 * window),
        ),
    ];
    for ((what, objective), (shape, target, length)) in objectives
        .iter()
        .flat_map(|o| targets.iter().map(move |t| (o, t)))
    {
        let what = format!("{what}, {shape}");
        let what = what.as_str();
        let step = |model: &Tracker| {
            let tracked = params.tracked();
            let mut objective = objective();
            let mut target_inputs = data.input_batch(target, &tracked.device);
            if let Some(length) = *length {
                target_inputs = target_inputs.narrow(1, 0, length);
            }
            SequenceModel::adapted_step(
                model,
                &tracked,
                (
                    data.input_batch(&source, &tracked.device),
                    data.target_batch(&source, &tracked.device),
                ),
                target_inputs,
                &mut *objective,
            )
            .unwrap()
        };
        let ((expected, expected_share), (got, got_share)) = (step(&reference), step(&host));
        assert!(expected_share != 0.0, "{what}: the objective adds a term");
        assert!(
            (expected_share - got_share).abs() < 1e-5 * expected_share.abs().max(1.0),
            "{what}: objective {expected_share} vs {got_share}"
        );
        assert!(
            (expected.loss - got.loss).abs() < 1e-5 * expected.loss.abs().max(1.0),
            "{what}: loss {} vs {}",
            expected.loss,
            got.loss
        );
        assert_same_gradients(expected.grads, got.grads, &params, 1e-4, what);
    }
}

/// The model bench says, per case, how long a call spent in each phase of the host path: every
/// phase for a training step, the forward ones for inference. Asked for, each case also reports
/// its products by shape: the training step's include the LSTM's recurrence (16 x 128 by 128 x
/// 512 at the canonical size; here the tiny model's, one batch part's sequences by its hidden
/// units, added to the step's input gates), each shape with its calls, time and a rate that is
/// their FLOPs over that time. One test for both, as recording is process-wide.
#[test]
fn the_model_bench_reports_each_cases_phases_and_its_products_where_asked() {
    use xslider_models::bench::{run, BenchOptions};
    let config = tiny(Head::Cartesian);
    let options = BenchOptions {
        config: config.clone(),
        states: 6,
        train_batch: 4,
        infer_batch: 3,
        warmup: 1,
        iters: 2,
        ..Default::default()
    };
    let report = run(&options, &cpu());
    let forward = ["conv_forward", "lstm_forward", "head_forward"];
    let backward = ["head_backward", "lstm_backward", "conv_backward"];
    for case in [&report.train, &report.adapt, &report.cida] {
        for phase in forward.iter().chain(&backward) {
            let ms = case.phases_ms.get(phase).copied();
            assert!(
                ms.is_some_and(|ms| ms > 0.0),
                "{} {phase}: {ms:?}",
                case.case
            );
        }
    }
    for phase in forward {
        let ms = report.infer.phases_ms.get(phase).copied();
        assert!(ms.is_some_and(|ms| ms > 0.0), "infer {phase}: {ms:?}");
    }
    for case in [&report.train, &report.adapt, &report.cida, &report.infer] {
        assert!(
            case.products.is_empty(),
            "{}: products not asked for",
            case.case
        );
    }

    let options = BenchOptions {
        product_rates: true,
        ..options
    };
    let report = run(&options, &cpu());
    for case in [&report.train, &report.adapt, &report.cida, &report.infer] {
        assert!(!case.products.is_empty(), "{}: no products", case.case);
        for p in &case.products {
            assert!(p.calls > 0 && p.seconds > 0.0, "{}: {p:?}", case.case);
            let (m, k, n) = (p.shape.m, p.shape.k, p.shape.n);
            let rate = 2.0 * (m * k * n) as f64 * p.calls as f64 / p.seconds / 1e9;
            assert!(
                (p.gflop_per_s - rate).abs() <= 1e-9 * rate,
                "{}: {p:?}",
                case.case
            );
        }
        let longest_first = case
            .products
            .windows(2)
            .all(|w| w[0].seconds >= w[1].seconds);
        assert!(longest_first, "{}: not the longest first", case.case);
    }
    let gates = 4 * config.lstm_hidden;
    let recurrence = report.train.products.iter().find(|p| {
        let s = p.shape;
        (s.k, s.n, s.a, s.accumulates) == (config.lstm_hidden, gates, "rows", true)
    });
    assert!(
        recurrence.is_some_and(|p| p.calls as usize >= options.iters * (options.states - 1)),
        "no recurrence among {:?}",
        report.train.products
    );
}
