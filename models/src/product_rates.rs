//! Wall time of the host path's matrix products by shape, summed over calls since the last
//! [`take`], while recording is on: the rate each product reaches inside a step, where its
//! operands come from the step's other work, rather than timed alone (`xslider bench model
//! --product-rates` reports it per case). Off, a product pays one relaxed load. Recording never
//! changes a result; like [`crate::phases`] it is process-wide, every thread's calls together.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use serde::Serialize;

static RECORDING: AtomicBool = AtomicBool::new(false);
static PRODUCTS: Mutex<BTreeMap<Shape, Sum>> = Mutex::new(BTreeMap::new());

/// A product's shape as the kernels see it: C (m x n) = A (m x k) B (k x n).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub struct Shape {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// How A is laid out: "rows" (a row's steps side by side), "transposed" (a step's elements
    /// side by side) or "strided".
    pub a: &'static str,
    /// Whether B was packed once beforehand (`PackedB`) rather than read in place.
    pub b_packed: bool,
    /// Whether C was added to (beta 1) rather than written.
    pub accumulates: bool,
}

#[derive(Clone, Copy, Debug, Default)]
struct Sum {
    calls: u64,
    seconds: f64,
}

/// One shape's products since the last [`take`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProductRate {
    #[serde(flatten)]
    pub shape: Shape,
    pub calls: u64,
    pub seconds: f64,
    /// 2 m k n a call, over the calls' summed wall time.
    pub gflop_per_s: f64,
}

/// Turns recording on or off (off at start).
pub fn record(on: bool) {
    RECORDING.store(on, Ordering::Relaxed);
}

/// Runs `product`, adding its wall time to `shape`'s where recording is on.
pub(crate) fn timed<T>(shape: impl FnOnce() -> Shape, product: impl FnOnce() -> T) -> T {
    if !RECORDING.load(Ordering::Relaxed) {
        return product();
    }
    let start = Instant::now();
    let out = product();
    let seconds = start.elapsed().as_secs_f64();
    let mut products = PRODUCTS
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    let sum = products.entry(shape()).or_default();
    sum.calls += 1;
    sum.seconds += seconds;
    out
}

/// Every shape's products since the last call, the longest first, and resets them.
pub fn take() -> Vec<ProductRate> {
    let products = std::mem::take(
        &mut *PRODUCTS
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner()),
    );
    let mut rates: Vec<ProductRate> = products
        .into_iter()
        .map(|(shape, sum)| {
            let flop = 2.0 * (shape.m * shape.k * shape.n) as f64 * sum.calls as f64;
            ProductRate {
                shape,
                calls: sum.calls,
                seconds: sum.seconds,
                gflop_per_s: flop / sum.seconds.max(f64::MIN_POSITIVE) / 1e9,
            }
        })
        .collect();
    rates.sort_by(|x, y| y.seconds.total_cmp(&x.seconds));
    rates
}
