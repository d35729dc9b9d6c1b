//! The canonical tracker's CPU path at every kernel level this CPU runs (`host_gemm`): a
//! training step, an adapted step (the Sinkhorn loops are multiversioned too) and inference.
//! The AVX2 and AVX-512 levels must give the same bits (their products sum in the same order,
//! their loops fuse nothing); the portable level (matrixmultiply's products) sums in another
//! order, so it must agree within f32 rounding. One test: the level is process-wide.

use xslider_models::adapt::JointOt;
use xslider_models::bench::toy_sequences;
use xslider_models::host_gemm::{
    kernel_level, set_kernel_level, supported_kernel_levels, KernelLevel,
};
use xslider_models::params::tensor_to_vec;
use xslider_models::tracker::Tracker;
use xslider_models::train::SequenceModel;
use xslider_models::{Device, TrackerConfig};

/// What one level computes: predictions, then the loss and every gradient of a training step
/// and of an adapted step.
struct Outputs {
    prediction: Vec<f32>,
    losses: [f64; 2],
    gradients: Vec<Vec<f32>>,
}

fn run_at_current_level(model: &Tracker, params: &xslider_models::Params) -> Outputs {
    let window = TrackerConfig::default().window;
    // 6 sequences of 20 states: the LSTM's batch parts of 3 rows and inference's 8-step chunks
    // leave edge tiles at every level; g_loc's 120 windows make two blocks per part.
    let source = toy_sequences(6, 20, window, 21, 1.0, 0.0);
    let target = toy_sequences(6, 20, window, 22, 1.3, 0.2);
    let all: Vec<usize> = (0..6).collect();
    let cpu = Device::flex();
    let prediction = tensor_to_vec(model.forward(params, source.input_batch(&all, &cpu)));
    let tracked = params.tracked();
    let device = tracked.device.clone();
    let (x, y) = (
        source.input_batch(&all, &device),
        source.target_batch(&all, &device),
    );
    let step = model.train_step(&tracked, x.clone(), y.clone(), &mut |_| None);
    let tracked = params.tracked();
    let mut objective = JointOt::new(Default::default());
    let (adapted, _) = model.adapted_step(
        &tracked,
        (x, y),
        target.input_batch(&all, &device),
        &mut objective,
    );
    let gradients = step
        .grads
        .into_iter()
        .chain(adapted.grads)
        .map(|g| tensor_to_vec(g.expect("every parameter has a gradient")))
        .collect();
    Outputs {
        prediction,
        losses: [step.loss, adapted.loss],
        gradients,
    }
}

/// The largest difference relative to the reference's largest magnitude (at least 1e-6).
fn relative_difference(reference: &[f32], other: &[f32]) -> f32 {
    let scale = reference.iter().map(|v| v.abs()).fold(1e-6f32, f32::max);
    let worst = reference
        .iter()
        .zip(other)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0f32, f32::max);
    worst / scale
}

fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn a_training_step_an_adapted_step_and_inference_agree_at_every_kernel_level() {
    let (mut model, params) = Tracker::new(TrackerConfig::default(), 9, &Device::flex());
    model.set_target_scale([0.05, 0.1]);
    let mut results = Vec::new();
    for level in supported_kernel_levels() {
        set_kernel_level(level).expect("a supported level");
        assert_eq!(kernel_level(), level);
        results.push((level, run_at_current_level(&model, &params)));
    }
    let (reference_level, reference) = results.last().expect("the portable level");
    for (level, outputs) in &results[..results.len() - 1] {
        // Two runs at one level give the same bits (no dependence on timing or threads).
        set_kernel_level(*level).expect("a supported level");
        let again = run_at_current_level(&model, &params);
        assert!(
            same_bits(&again.prediction, &outputs.prediction),
            "{level:?}: rerun"
        );
        assert_eq!(again.losses, outputs.losses, "{level:?}: rerun");
        // Against the portable level: every product element is a sum of at most ~500 terms
        // (g_loc's weight gradient over a block's rows) in another order, which moves it by a
        // few units of f32 rounding (about 1e-7 relative) times the square root of the term
        // count; through two LSTM layers of 20 steps and the feedback regressor that stays well
        // below the tolerances the host path keeps against the tensor path (predictions 1e-5,
        // gradients 1e-4 of each tensor's largest value), while a wrong tile, stride or edge
        // moves values by their own size.
        // (matrixmultiply's FMA kernel also blocks k by 256, so on a CPU with FMA the levels
        // happen to agree to the bit; nothing here relies on that.)
        let what = format!("{level:?} against {reference_level:?}");
        let predicted = relative_difference(&reference.prediction, &outputs.prediction);
        assert!(
            predicted < 1e-5,
            "{what}: predictions differ by {predicted}"
        );
        for (k, (r, o)) in reference.losses.iter().zip(&outputs.losses).enumerate() {
            assert!(
                (r - o).abs() < 1e-5 * r.abs().max(1.0),
                "{what}: loss {k}: {r} vs {o}"
            );
        }
        for (i, (r, o)) in reference
            .gradients
            .iter()
            .zip(&outputs.gradients)
            .enumerate()
        {
            let d = relative_difference(r, o);
            assert!(
                d < 1e-4,
                "{what}: gradient {i} differs by {d} of its largest"
            );
        }
    }
    // The vector levels share their sum order: the same bits, not just close.
    let vector: Vec<&(KernelLevel, Outputs)> = results
        .iter()
        .filter(|(level, _)| *level != KernelLevel::Portable)
        .collect();
    for pair in vector.windows(2) {
        let ((a, x), (b, y)) = (pair[0], pair[1]);
        assert!(
            same_bits(&x.prediction, &y.prediction),
            "{a:?} vs {b:?}: predictions"
        );
        assert_eq!(x.losses, y.losses, "{a:?} vs {b:?}: losses");
        for (i, (g, h)) in x.gradients.iter().zip(&y.gradients).enumerate() {
            assert!(same_bits(g, h), "{a:?} vs {b:?}: gradient {i}");
        }
    }
}
