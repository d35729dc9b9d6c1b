//! Where a training step of the canonical tracker spends its time, part by part (by hand):
//! `profile_step [STEPS]` (3 by default; more for a profiler to sample).
use std::time::Instant;

use xslider_models::host_conv::{self, ConvWeights};
use xslider_models::host_lstm::LayerWeights;
use xslider_models::rng::SplitMix64;

fn random(n: usize, rng: &mut SplitMix64, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|_| (rng.uniform() as f32 - 0.5) * scale)
        .collect()
}

fn main() {
    let mut rng = SplitMix64::new(0);
    let (b, s, w) = (32, 100, 14);
    let n = b * s;
    let convs = vec![
        ConvWeights::new(
            &random(64 * 9 * 3, &mut rng, 0.3),
            random(64, &mut rng, 0.1),
            9,
            64,
            3,
        ),
        ConvWeights::new(
            &random(64 * 64 * 3, &mut rng, 0.1),
            random(64, &mut rng, 0.1),
            64,
            64,
            3,
        ),
    ];
    let x = random(n * w * 9, &mut rng, 2.0);
    let layer = |input: usize| {
        LayerWeights::new(
            128,
            random(512 * input, &mut rng.clone(), 0.1),
            random(512 * 128, &mut rng.clone(), 0.1),
            vec![0.0; 512],
        )
    };
    let (l1, l2) = (layer(64), layer(128));
    let steps: usize = match std::env::args().nth(1) {
        Some(arg) => arg.parse().expect("STEPS is a count of steps"),
        None => 3,
    };
    for _ in 0..steps {
        let t0 = Instant::now();
        let (summaries, tape) = host_conv::forward(&convs, &x, n, w, host_conv::Tape::Keep);
        let t1 = Instant::now();
        let seq = xslider_models::host_lstm::swap_batch_and_time(&summaries, b, s, 64);
        let tape1 = l1.forward(&seq, s, b);
        let tape2 = l2.forward(&tape1.h, s, b);
        let t2 = Instant::now();
        let dh = vec![0.01f32; s * b * 128];
        let (dx2, _) = l2.backward(&tape2, &tape1.h, &dh);
        let (dx1, _) = l1.backward(&tape1, &seq, &dx2);
        let t3 = Instant::now();
        let _ = host_conv::backward(&convs, &tape, &dx1);
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        println!(
            "conv fwd {:.1} ms, lstm fwd {:.1} ms, lstm bwd {:.1} ms, conv bwd {:.1} ms",
            ms(t0, t1),
            ms(t1, t2),
            ms(t2, t3),
            ms(t3, t4)
        );
    }
}
