//! g_loc's convolutions (kernel k, 'same' zero padding, ReLU) and the mean over the window,
//! forward and backward on the host, as matrix products over shifted copies of each window.
//!
//! Why: for windows of 14 samples burn's CPU `conv1d` and its backward move far more memory than
//! the arithmetic needs; here each layer is one product forward and two backward. Used by the
//! tracker's CPU training step and inference; tested equal to `conv1d`.
//!
//! Layout: activations [N, W, C] row major (N windows of W samples, channels last); weights as
//! PyTorch stores them, [out, in, k].

use crate::host_lstm::gemm;

/// One convolution layer's weights, laid out for the products: [k*in, out], row index j*in + c.
pub struct ConvWeights {
    pub input: usize,
    pub output: usize,
    pub kernel: usize,
    matrix: Vec<f32>,
    bias: Vec<f32>,
}

impl ConvWeights {
    /// From PyTorch's [out, in, k] weight and [out] bias.
    pub fn new(
        weight: &[f32],
        bias: Vec<f32>,
        input: usize,
        output: usize,
        kernel: usize,
    ) -> ConvWeights {
        let mut matrix = vec![0.0f32; kernel * input * output];
        for o in 0..output {
            for c in 0..input {
                for j in 0..kernel {
                    matrix[(j * input + c) * output + o] = weight[(o * input + c) * kernel + j];
                }
            }
        }
        ConvWeights {
            input,
            output,
            kernel,
            matrix,
            bias,
        }
    }

    /// A [k*in, out] gradient back to PyTorch's [out, in, k].
    pub fn to_torch_layout(&self, matrix: &[f32]) -> Vec<f32> {
        let (input, output, kernel) = (self.input, self.output, self.kernel);
        let mut weight = vec![0.0f32; output * input * kernel];
        for o in 0..output {
            for c in 0..input {
                for j in 0..kernel {
                    weight[(o * input + c) * kernel + j] = matrix[(j * input + c) * output + o];
                }
            }
        }
        weight
    }
}

/// The shifted copies of every window side by side: [N*W, k*C].
fn columns(a: &[f32], n: usize, w: usize, c: usize, k: usize) -> Vec<f32> {
    let pad = k / 2;
    let mut cols = vec![0.0f32; n * w * k * c];
    for window in 0..n {
        for t in 0..w {
            let row = (window * w + t) * k * c;
            for j in 0..k {
                let source = t as isize + j as isize - pad as isize;
                if source >= 0 && (source as usize) < w {
                    let from = (window * w + source as usize) * c;
                    cols[row + j * c..row + (j + 1) * c].copy_from_slice(&a[from..from + c]);
                }
            }
        }
    }
    cols
}

/// What the backward pass keeps of the forward, per part of the windows.
pub struct ConvTape {
    parts: Vec<PartTape>,
}

struct PartTape {
    n: usize,
    w: usize,
    /// Per layer: its columns and its output after ReLU.
    layers: Vec<(Vec<f32>, Vec<f32>)>,
}

/// Windows are independent, so the work splits into parts run on threads. The number of parts
/// is fixed, not the number of cores, and the weight gradients are summed over the parts in
/// order: the same inputs give the same bits on any machine.
pub const PARTS: usize = 4;

fn parts(n: usize) -> Vec<std::ops::Range<usize>> {
    let size = n.div_ceil(PARTS).max(1);
    let count = PARTS;
    (0..count)
        .map(|i| (i * size).min(n)..((i + 1) * size).min(n))
        .filter(|r| !r.is_empty())
        .collect()
}

/// x [N, W, C] through every layer and the mean over W: ([N, out], tape).
pub fn forward(layers: &[ConvWeights], x: &[f32], n: usize, w: usize) -> (Vec<f32>, ConvTape) {
    let c = layers.first().map(|l| l.input).unwrap_or(0);
    let ranges = parts(n);
    let results: Vec<(Vec<f32>, PartTape)> = std::thread::scope(|scope| {
        let handles: Vec<_> = ranges
            .iter()
            .map(|r| {
                let part = &x[r.start * w * c..r.end * w * c];
                let count = r.len();
                scope.spawn(move || forward_part(layers, part, count, w))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a g_loc worker panicked"))
            .collect()
    });
    let mut mean = Vec::new();
    let mut tapes = Vec::new();
    for (m, t) in results {
        mean.extend(m);
        tapes.push(t);
    }
    (mean, ConvTape { parts: tapes })
}

fn forward_part(layers: &[ConvWeights], x: &[f32], n: usize, w: usize) -> (Vec<f32>, PartTape) {
    let mut a = x.to_vec();
    let mut tape = Vec::new();
    for layer in layers {
        let cols = columns(&a, n, w, layer.input, layer.kernel);
        let mut out = vec![0.0f32; n * w * layer.output];
        for row in out.chunks_exact_mut(layer.output) {
            row.copy_from_slice(&layer.bias);
        }
        let kc = layer.kernel * layer.input;
        gemm(
            n * w,
            kc,
            layer.output,
            &cols,
            (kc, 1),
            &layer.matrix,
            (layer.output, 1),
            1.0,
            &mut out,
        );
        // ReLU that lets NaN through (f32::max would turn it into 0 and hide a divergence).
        for v in out.iter_mut() {
            if *v <= 0.0 {
                *v = 0.0;
            }
        }
        a = out.clone();
        tape.push((cols, out));
    }
    let channels = layers.last().map(|l| l.output).unwrap_or(0);
    let mut mean = vec![0.0f32; n * channels];
    for window in 0..n {
        for t in 0..w {
            let at = (window * w + t) * channels;
            for c in 0..channels {
                mean[window * channels + c] += a[at + c];
            }
        }
    }
    let inv = 1.0 / w as f32;
    mean.iter_mut().for_each(|v| *v *= inv);
    (mean, PartTape { n, w, layers: tape })
}

/// Given dL/d(mean) [N, out], the gradients of every layer's weight (PyTorch layout) and bias.
pub fn backward(
    layers: &[ConvWeights],
    tape: &ConvTape,
    d_mean: &[f32],
) -> Vec<(Vec<f32>, Vec<f32>)> {
    let out = layers.last().map(|l| l.output).unwrap_or(0);
    let mut offsets = Vec::new();
    let mut at = 0;
    for part in &tape.parts {
        offsets.push(at);
        at += part.n * out;
    }
    let results: Vec<Vec<(Vec<f32>, Vec<f32>)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = tape
            .parts
            .iter()
            .zip(&offsets)
            .map(|(part, &start)| {
                let d = &d_mean[start..start + part.n * out];
                scope.spawn(move || backward_part(layers, part, d))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a g_loc worker panicked"))
            .collect()
    });
    let mut results = results.into_iter();
    let mut total = results.next().unwrap_or_default();
    for part in results {
        for ((w, b), (pw, pb)) in total.iter_mut().zip(part) {
            w.iter_mut().zip(pw).for_each(|(a, v)| *a += v);
            b.iter_mut().zip(pb).for_each(|(a, v)| *a += v);
        }
    }
    total
}

fn backward_part(
    layers: &[ConvWeights],
    tape: &PartTape,
    d_mean: &[f32],
) -> Vec<(Vec<f32>, Vec<f32>)> {
    let (n, w) = (tape.n, tape.w);
    let last = layers.last().map(|l| l.output).unwrap_or(0);
    let inv = 1.0 / w as f32;
    let mut d_a = vec![0.0f32; n * w * last];
    for window in 0..n {
        for t in 0..w {
            let at = (window * w + t) * last;
            for c in 0..last {
                d_a[at + c] = d_mean[window * last + c] * inv;
            }
        }
    }
    let mut grads = Vec::with_capacity(layers.len());
    for (l, layer) in layers.iter().enumerate().rev() {
        let (cols, out) = &tape.layers[l];
        // Through the ReLU.
        for (d, o) in d_a.iter_mut().zip(out) {
            if *o <= 0.0 {
                *d = 0.0;
            }
        }
        let kc = layer.kernel * layer.input;
        let mut d_matrix = vec![0.0f32; kc * layer.output];
        gemm(
            kc,
            n * w,
            layer.output,
            cols,
            (1, kc),
            &d_a,
            (layer.output, 1),
            0.0,
            &mut d_matrix,
        );
        let mut d_bias = vec![0.0f32; layer.output];
        for row in d_a.chunks_exact(layer.output) {
            for (b, d) in d_bias.iter_mut().zip(row) {
                *b += d;
            }
        }
        grads.push((layer.to_torch_layout(&d_matrix), d_bias));
        if l > 0 {
            let mut d_cols = vec![0.0f32; n * w * kc];
            gemm(
                n * w,
                layer.output,
                kc,
                &d_a,
                (layer.output, 1),
                &layer.matrix,
                (1, layer.output),
                0.0,
                &mut d_cols,
            );
            // Columns back to the activations they were copied from.
            let (c, k, pad) = (layer.input, layer.kernel, layer.kernel / 2);
            let mut previous = vec![0.0f32; n * w * c];
            for window in 0..n {
                for t in 0..w {
                    let row = (window * w + t) * kc;
                    for j in 0..k {
                        let source = t as isize + j as isize - pad as isize;
                        if source >= 0 && (source as usize) < w {
                            let to = (window * w + source as usize) * c;
                            for ch in 0..c {
                                previous[to + ch] += d_cols[row + j * c + ch];
                            }
                        }
                    }
                }
            }
            d_a = previous;
        }
    }
    grads.reverse();
    grads
}
