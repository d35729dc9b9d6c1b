use std::time::Instant;
use xslider_models::tracker::Tracker;
use xslider_models::train::SequenceModel;
use xslider_models::{Device, Tensor, TrackerConfig};
use burn::tensor::Distribution;

fn main() {
    let device = Device::flex();
    let (mut model, params) = Tracker::new(TrackerConfig::default(), 0, &device);
    model.set_target_scale([0.05, 0.05]);
    println!("params {}", params.count());
    let ad = device.clone().autodiff();
    let x = Tensor::<3>::random([32, 1400, 9], Distribution::Normal(0.0, 1.0), &ad);
    let y = Tensor::<3>::random([32, 100, 2], Distribution::Normal(0.0, 0.05), &ad);
    for i in 0..6 {
        let t0 = Instant::now();
        let tracked = params.tracked();
        let pred = model.forward(&tracked, x.clone());
        let t1 = Instant::now();
        let loss = model.loss(pred, y.clone());
        let v = loss.clone().into_scalar::<f32>();
        let t2 = Instant::now();
        let grads = loss.backward();
        let g: Vec<_> = tracked.entries.iter().map(|p| p.value.grad(&grads).map(|g| tensor_sum(g))).collect();
        let t3 = Instant::now();
        println!("{i} loss {v:.4} fwd-build {:.1} ms, fwd-sync {:.1} ms, bwd {:.1} ms, total {:.1} ms => {:.1} seq/s, grads {}", (t1-t0).as_secs_f64()*1e3, (t2-t1).as_secs_f64()*1e3, (t3-t2).as_secs_f64()*1e3, (t3-t0).as_secs_f64()*1e3, 32.0/(t3-t0).as_secs_f64(), g.iter().filter(|g| g.is_some()).count());
    }
    let xi = Tensor::<3>::random([256, 1400, 9], Distribution::Normal(0.0, 1.0), &device);
    for _ in 0..3 {
        let t0 = Instant::now();
        let out = model.forward(&params, xi.clone());
        let _v = out.sum().into_scalar::<f32>();
        println!("infer 256: {:.1} ms => {:.1} seq/s", t0.elapsed().as_secs_f64()*1e3, 256.0/t0.elapsed().as_secs_f64());
    }
}
fn tensor_sum(t: Tensor<1>) -> f32 { t.sum().into_scalar::<f32>() }
