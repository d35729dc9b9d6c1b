//! The stacked LSTM's forward and backward passes written out on the host, for the CPU.
//!
//! Why: on burn's CPU backend the LSTM built from tensor operations spends its time in per-op
//! allocation and autodiff bookkeeping (about 15 small operations per step and layer), not in
//! arithmetic. Here a layer is one matrix product for the input projection of all steps, one
//! small product per step for the recurrence, the gate arithmetic in one loop, and in the
//! backward pass one product per step plus three products over all steps for the weight and
//! input gradients. The training loop uses it through [`crate::tracker::Tracker`]'s two-phase
//! step; the tensor version (`lstm.rs`) stays the reference (they are tested equal) and the
//! path for other devices.
//!
//! Layouts are row major and time major: sequences [S, B, F], weights as PyTorch stores them
//! ([4H, F], gates i, f, g, o).

use matrixmultiply::sgemm;

/// C (m x n) = alpha * A (m x k) * B (k x n) + beta * C, with explicit row and column strides.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    beta: f32,
    c: &mut [f32],
) {
    if m == 0 || n == 0 {
        return;
    }
    let max_a = (m - 1) * rsa + (k.max(1) - 1) * csa;
    let max_b = (k.max(1) - 1) * rsb + (n - 1) * csb;
    assert!(
        k == 0 || (max_a < a.len() && max_b < b.len()),
        "gemm operand too small"
    );
    assert!(c.len() >= m * n, "gemm output too small");
    // SAFETY: the asserts above keep every index the strides reach inside the slices, and `c`
    // does not alias `a` or `b` (a `&mut` cannot).
    unsafe {
        sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// tanh as a rational function (the minimax approximation Eigen uses for `float`), accurate to a
/// few ulp; branch-free so that loops over slices vectorise, unlike `f32::tanh`.
#[inline(always)]
fn fast_tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = -2.760_768_5e-16_f32;
    p = p * x2 + 2.000_188e-13;
    p = p * x2 - 8.604_672e-11;
    p = p * x2 + 5.122_297e-8;
    p = p * x2 + 1.485_722_4e-5;
    p = p * x2 + 6.372_619_3e-4;
    p = p * x2 + 4.893_524_6e-3;
    let mut q = 1.198_258_4e-6_f32;
    q = q * x2 + 1.185_347_1e-4;
    q = q * x2 + 2.268_434_6e-3;
    q = q * x2 + 4.893_525e-3;
    x * p / q
}

/// Applies `f` to every element (a plain loop the compiler vectorises).
#[inline(always)]
fn map_in_place(values: &mut [f32], f: impl Fn(f32) -> f32) {
    for v in values {
        *v = f(*v);
    }
}

/// sigmoid(x) = (1 + tanh(x / 2)) / 2.
#[inline(always)]
fn fast_sigmoid(x: f32) -> f32 {
    0.5 + 0.5 * fast_tanh(0.5 * x)
}

/// One layer's weights on the host.
#[derive(Clone, Debug)]
pub struct LayerWeights {
    pub input: usize,
    pub hidden: usize,
    /// [4H, input]
    pub w_ih: Vec<f32>,
    /// [4H, H]
    pub w_hh: Vec<f32>,
    /// b_ih + b_hh, [4H]
    pub bias: Vec<f32>,
}

/// What the backward pass needs of one layer's forward pass.
pub struct LayerTape {
    steps: usize,
    batch: usize,
    /// [S, B, input]
    x: Vec<f32>,
    /// Gate activations i, f, g, o: [S, B, 4H]
    gates: Vec<f32>,
    /// Cell states and their tanh: [S, B, H]
    c: Vec<f32>,
    tanh_cell: Vec<f32>,
    /// Hidden states: [S, B, H]
    pub h: Vec<f32>,
}

/// Gradients of one layer's parameters.
pub struct LayerGrads {
    pub w_ih: Vec<f32>,
    pub w_hh: Vec<f32>,
    /// The same for b_ih and b_hh.
    pub bias: Vec<f32>,
}

impl LayerWeights {
    /// Runs the layer over `x` [S, B, input] from zero states.
    pub fn forward(&self, x: Vec<f32>, steps: usize, batch: usize) -> LayerTape {
        let (h_dim, g_dim) = (self.hidden, 4 * self.hidden);
        let rows = steps * batch;
        assert_eq!(x.len(), rows * self.input);
        let mut gates = vec![0.0f32; rows * g_dim];
        for row in gates.chunks_exact_mut(g_dim) {
            row.copy_from_slice(&self.bias);
        }
        // All steps' input projections at once: X [S*B, in] * W_ih^T.
        gemm(
            rows,
            self.input,
            g_dim,
            &x,
            (self.input, 1),
            &self.w_ih,
            (1, self.input),
            1.0,
            &mut gates,
        );
        let mut c = vec![0.0f32; rows * h_dim];
        let mut tanh_cell = vec![0.0f32; rows * h_dim];
        let mut h = vec![0.0f32; rows * h_dim];
        for t in 0..steps {
            let (g_at, s_at) = (t * batch * g_dim, t * batch * h_dim);
            if t > 0 {
                let done = &h[..s_at];
                gemm(
                    batch,
                    h_dim,
                    g_dim,
                    &done[s_at - batch * h_dim..],
                    (h_dim, 1),
                    &self.w_hh,
                    (1, h_dim),
                    1.0,
                    &mut gates[g_at..g_at + batch * g_dim],
                );
            }
            for r in 0..batch {
                let g = &mut gates[g_at + r * g_dim..g_at + (r + 1) * g_dim];
                let (ifg, o) = g.split_at_mut(3 * h_dim);
                let (if_, gg) = ifg.split_at_mut(2 * h_dim);
                map_in_place(if_, fast_sigmoid);
                map_in_place(gg, fast_tanh);
                map_in_place(o, fast_sigmoid);
                let at = s_at + r * h_dim;
                let (i, f) = if_.split_at(h_dim);
                let (before, now) = c.split_at_mut(at);
                let cell = &mut now[..h_dim];
                if t > 0 {
                    let previous = &before[at - batch * h_dim..at - batch * h_dim + h_dim];
                    for j in 0..h_dim {
                        cell[j] = f[j] * previous[j] + i[j] * gg[j];
                    }
                } else {
                    for j in 0..h_dim {
                        cell[j] = i[j] * gg[j];
                    }
                }
                let tanh_c = &mut tanh_cell[at..at + h_dim];
                for j in 0..h_dim {
                    tanh_c[j] = fast_tanh(cell[j]);
                }
                let hidden = &mut h[at..at + h_dim];
                for j in 0..h_dim {
                    hidden[j] = o[j] * tanh_c[j];
                }
            }
        }
        LayerTape {
            steps,
            batch,
            x,
            gates,
            c,
            tanh_cell,
            h,
        }
    }

    /// Given dL/dh for every step ([S, B, H]), returns dL/dx ([S, B, input]) and the parameter
    /// gradients.
    pub fn backward(&self, tape: &LayerTape, dh: &[f32]) -> (Vec<f32>, LayerGrads) {
        let (h_dim, g_dim) = (self.hidden, 4 * self.hidden);
        let (steps, batch) = (tape.steps, tape.batch);
        let rows = steps * batch;
        assert_eq!(dh.len(), rows * h_dim);
        let mut d_gates = vec![0.0f32; rows * g_dim];
        let mut dh_next = vec![0.0f32; batch * h_dim];
        let mut dc_next = vec![0.0f32; batch * h_dim];
        for t in (0..steps).rev() {
            let (g_at, s_at) = (t * batch * g_dim, t * batch * h_dim);
            for r in 0..batch {
                let g = &tape.gates[g_at + r * g_dim..g_at + (r + 1) * g_dim];
                let dg = &mut d_gates[g_at + r * g_dim..g_at + (r + 1) * g_dim];
                let at = s_at + r * h_dim;
                for j in 0..h_dim {
                    let (i, f, gg, o) = (g[j], g[h_dim + j], g[2 * h_dim + j], g[3 * h_dim + j]);
                    let tc = tape.tanh_cell[at + j];
                    let dh_j = dh[at + j] + dh_next[r * h_dim + j];
                    let dc = dh_j * o * (1.0 - tc * tc) + dc_next[r * h_dim + j];
                    let previous = if t > 0 {
                        tape.c[at - batch * h_dim + j]
                    } else {
                        0.0
                    };
                    dg[j] = dc * gg * i * (1.0 - i);
                    dg[h_dim + j] = dc * previous * f * (1.0 - f);
                    dg[2 * h_dim + j] = dc * i * (1.0 - gg * gg);
                    dg[3 * h_dim + j] = dh_j * tc * o * (1.0 - o);
                    dc_next[r * h_dim + j] = dc * f;
                }
            }
            if t > 0 {
                // dh_{t-1} = dGates_t * W_hh.
                gemm(
                    batch,
                    g_dim,
                    h_dim,
                    &d_gates[g_at..g_at + batch * g_dim],
                    (g_dim, 1),
                    &self.w_hh,
                    (h_dim, 1),
                    0.0,
                    &mut dh_next,
                );
            }
        }
        // Over all steps at once: dW_ih = dG^T X, dW_hh = dG^T H_{t-1}, dX = dG W_ih.
        let mut w_ih = vec![0.0f32; g_dim * self.input];
        gemm(
            g_dim,
            rows,
            self.input,
            &d_gates,
            (1, g_dim),
            &tape.x,
            (self.input, 1),
            0.0,
            &mut w_ih,
        );
        let mut w_hh = vec![0.0f32; g_dim * h_dim];
        if steps > 1 {
            let later = &d_gates[batch * g_dim..];
            let earlier = &tape.h[..(steps - 1) * batch * h_dim];
            gemm(
                g_dim,
                (steps - 1) * batch,
                h_dim,
                later,
                (1, g_dim),
                earlier,
                (h_dim, 1),
                0.0,
                &mut w_hh,
            );
        }
        let mut bias = vec![0.0f32; g_dim];
        for row in d_gates.chunks_exact(g_dim) {
            for (b, d) in bias.iter_mut().zip(row) {
                *b += d;
            }
        }
        let mut dx = vec![0.0f32; rows * self.input];
        gemm(
            rows,
            g_dim,
            self.input,
            &d_gates,
            (g_dim, 1),
            &self.w_ih,
            (self.input, 1),
            0.0,
            &mut dx,
        );
        (dx, LayerGrads { w_ih, w_hh, bias })
    }
}

/// [B, S, F] <-> [S, B, F].
pub fn swap_batch_and_time(
    values: &[f32],
    first: usize,
    second: usize,
    features: usize,
) -> Vec<f32> {
    let mut out = vec![0.0f32; values.len()];
    for a in 0..first {
        for b in 0..second {
            let from = (a * second + b) * features;
            let to = (b * first + a) * features;
            out[to..to + features].copy_from_slice(&values[from..from + features]);
        }
    }
    out
}

/// A stacked LSTM's forward over a batch split into a fixed number of parts run on threads
/// (batch rows are independent; a fixed count keeps results the same on any machine).
pub struct StackTape {
    batch: usize,
    steps: usize,
    hidden: usize,
    input: usize,
    ranges: Vec<std::ops::Range<usize>>,
    /// Per batch part, per layer.
    parts: Vec<Vec<LayerTape>>,
}

pub const BATCH_PARTS: usize = 2;

fn batch_parts(b: usize) -> Vec<std::ops::Range<usize>> {
    let size = b.div_ceil(BATCH_PARTS).max(1);
    (0..BATCH_PARTS)
        .map(|i| (i * size).min(b)..((i + 1) * size).min(b))
        .filter(|r| !r.is_empty())
        .collect()
}

/// Runs `layers` over `input` [B, S, F]; returns the top layer's states [S, B, H] and the tape.
pub fn stack_forward(
    layers: &[LayerWeights],
    input: &[f32],
    batch: usize,
    steps: usize,
) -> (Vec<f32>, StackTape) {
    let f = layers[0].input;
    let h = layers.last().expect("at least one layer").hidden;
    let ranges = batch_parts(batch);
    let parts: Vec<Vec<LayerTape>> = std::thread::scope(|scope| {
        let handles: Vec<_> = ranges
            .iter()
            .map(|r| {
                let rows = &input[r.start * steps * f..r.end * steps * f];
                let count = r.len();
                scope.spawn(move || {
                    let mut x = swap_batch_and_time(rows, count, steps, f);
                    let mut tapes = Vec::new();
                    for layer in layers {
                        let tape = layer.forward(x, steps, count);
                        x = tape.h.clone();
                        tapes.push(tape);
                    }
                    tapes
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|handle| handle.join().expect("an LSTM worker panicked"))
            .collect()
    });
    let mut top = vec![0.0f32; steps * batch * h];
    for (r, tapes) in ranges.iter().zip(&parts) {
        let part = &tapes.last().expect("at least one layer").h;
        for k in 0..steps {
            let from = k * r.len() * h;
            let to = (k * batch + r.start) * h;
            top[to..to + r.len() * h].copy_from_slice(&part[from..from + r.len() * h]);
        }
    }
    let tape = StackTape {
        batch,
        steps,
        hidden: h,
        input: f,
        ranges,
        parts,
    };
    (top, tape)
}

/// Given dL/d(top states) [S, B, H], returns dL/d(input) [B, S, F] and every layer's parameter
/// gradients (summed over the batch parts in order).
pub fn stack_backward(
    layers: &[LayerWeights],
    tape: &StackTape,
    upstream: &[f32],
) -> (Vec<f32>, Vec<LayerGrads>) {
    let (b, s, h, f) = (tape.batch, tape.steps, tape.hidden, tape.input);
    let results: Vec<(Vec<f32>, Vec<LayerGrads>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = tape
            .ranges
            .iter()
            .zip(&tape.parts)
            .map(|(r, part)| {
                let mut d = vec![0.0f32; s * r.len() * h];
                for k in 0..s {
                    let from = (k * b + r.start) * h;
                    d[k * r.len() * h..(k + 1) * r.len() * h]
                        .copy_from_slice(&upstream[from..from + r.len() * h]);
                }
                scope.spawn(move || {
                    let mut grads = Vec::new();
                    for (layer, layer_tape) in layers.iter().zip(part).rev() {
                        let (dx, g) = layer.backward(layer_tape, &d);
                        grads.push(g);
                        d = dx;
                    }
                    grads.reverse();
                    (d, grads)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|handle| handle.join().expect("an LSTM worker panicked"))
            .collect()
    });
    let mut dx = vec![0.0f32; b * s * f];
    for (r, (part_dx, _)) in tape.ranges.iter().zip(&results) {
        // [S, part, F] into [B, S, F].
        for k in 0..s {
            for (q, row) in r.clone().enumerate() {
                let from = (k * r.len() + q) * f;
                let to = (row * s + k) * f;
                dx[to..to + f].copy_from_slice(&part_dx[from..from + f]);
            }
        }
    }
    let mut results = results.into_iter().map(|(_, g)| g);
    let mut total = results.next().expect("at least one batch part");
    for part in results {
        for (t, g) in total.iter_mut().zip(part) {
            t.w_ih.iter_mut().zip(g.w_ih).for_each(|(a, v)| *a += v);
            t.w_hh.iter_mut().zip(g.w_hh).for_each(|(a, v)| *a += v);
            t.bias.iter_mut().zip(g.bias).for_each(|(a, v)| *a += v);
        }
    }
    (dx, total)
}
