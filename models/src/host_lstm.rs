//! The stacked LSTM's forward and backward passes written out on the host, for the CPU.
//!
//! Why: on burn's CPU backend the LSTM built from tensor operations spends its time in per-op
//! allocation and autodiff bookkeeping (about 15 small operations per step and layer), not in
//! arithmetic. Here a layer is one matrix product for the input projection of a few steps at a
//! time, one small product per step for the recurrence, the gate arithmetic in one loop, and in the
//! backward pass one product per step plus three products over all steps for the weight and
//! input gradients. The training loop uses it through [`crate::tracker::Tracker`]'s two-phase
//! step; the tensor version (`lstm.rs`) stays the reference (they are tested equal) and the
//! path for other devices.
//!
//! Layouts are row major and time major: sequences [S, B, F], weights as PyTorch stores them
//! ([4H, F], gates i, f, g, o).

use rayon::prelude::*;

use crate::host_gemm::{gemm, gemm_packed, gemm_packed_onto_row, multiversioned, PackedB};
use crate::host_parts::{self, Recycler};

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

multiversioned! {
    /// One step of the cell for a batch: `gates` [B, 4H] (i, f, g, o pre-activations) become
    /// their activations; writes c, tanh(c) and h, each [B, H]. `previous` is c of the step
    /// before (none at the first step).
    fn cell_step(
        gates: &mut [f32],
        previous: Option<&[f32]>,
        c: &mut [f32],
        tanh_c: &mut [f32],
        h: &mut [f32],
        h_dim: usize,
    ) {
        let g_dim = 4 * h_dim;
        for (r, g) in gates.chunks_exact_mut(g_dim).enumerate() {
            let (ifg, o) = g.split_at_mut(3 * h_dim);
            let (if_, gg) = ifg.split_at_mut(2 * h_dim);
            map_in_place(if_, fast_sigmoid);
            map_in_place(gg, fast_tanh);
            map_in_place(o, fast_sigmoid);
            let (i, f) = if_.split_at(h_dim);
            let rows = r * h_dim..(r + 1) * h_dim;
            let cell = &mut c[rows.clone()];
            match previous {
                Some(previous) => {
                    let previous = &previous[rows.clone()];
                    for j in 0..h_dim {
                        cell[j] = f[j] * previous[j] + i[j] * gg[j];
                    }
                }
                None => {
                    for j in 0..h_dim {
                        cell[j] = i[j] * gg[j];
                    }
                }
            }
            let tanh_row = &mut tanh_c[rows.clone()];
            for j in 0..h_dim {
                tanh_row[j] = fast_tanh(cell[j]);
            }
            let hidden = &mut h[rows];
            for j in 0..h_dim {
                hidden[j] = o[j] * tanh_row[j];
            }
        }
    }
}

multiversioned! {
    /// One step of the cell's backward pass for a batch: from the gate activations, tanh(c),
    /// the previous c (none at the first step), dL/dh from above and from the next step, and
    /// dL/dc from the next step (replaced by this step's), the gates' pre-activation gradients
    /// [B, 4H].
    fn cell_backward(
        gates: &[f32],
        tanh_c: &[f32],
        previous: Option<&[f32]>,
        dh: &[f32],
        dh_next: &[f32],
        dc_next: &mut [f32],
        d_gates: &mut [f32],
        h_dim: usize,
    ) {
        let g_dim = 4 * h_dim;
        let rows = gates.len() / g_dim;
        for r in 0..rows {
            let g = &gates[r * g_dim..(r + 1) * g_dim];
            let (i, rest) = g.split_at(h_dim);
            let (f, rest) = rest.split_at(h_dim);
            let (gg, o) = rest.split_at(h_dim);
            let dg = &mut d_gates[r * g_dim..(r + 1) * g_dim];
            let (d_i, rest) = dg.split_at_mut(h_dim);
            let (d_f, rest) = rest.split_at_mut(h_dim);
            let (d_g, d_o) = rest.split_at_mut(h_dim);
            let row = r * h_dim..(r + 1) * h_dim;
            let (tc, dh, dh_next) = (
                &tanh_c[row.clone()],
                &dh[row.clone()],
                &dh_next[row.clone()],
            );
            let dc_next = &mut dc_next[row.clone()];
            let previous = previous.map(|p| &p[row]);
            for j in 0..h_dim {
                let dh_j = dh[j] + dh_next[j];
                let dc = dh_j * o[j] * (1.0 - tc[j] * tc[j]) + dc_next[j];
                let c_before = previous.map_or(0.0, |p| p[j]);
                d_i[j] = dc * gg[j] * i[j] * (1.0 - i[j]);
                d_f[j] = dc * c_before * f[j] * (1.0 - f[j]);
                d_g[j] = dc * i[j] * (1.0 - gg[j] * gg[j]);
                d_o[j] = dh_j * tc[j] * o[j] * (1.0 - o[j]);
                dc_next[j] = dc * f[j];
            }
        }
    }
}

thread_local! {
    /// Each thread's buffer for a layer's gate gradients (3.3 MB for a training part's 100
    /// steps of 16 rows), kept from step to step: allocated and zeroed anew, it went through
    /// memory once more before the backward pass wrote it, in reverse time order.
    static D_GATES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The gates whose input projection runs ahead of the recurrence, as one product, so that they
/// stay in cache until their steps read them: 8 steps of a training part (16 rows of 512
/// gates), 1 step of an inference part (128 rows).
const PROJECTION_BYTES: usize = 256 << 10;

/// How many steps of `batch` rows of `g_dim` gates [`PROJECTION_BYTES`] holds (at least one).
fn projection_steps(batch: usize, g_dim: usize) -> usize {
    (PROJECTION_BYTES / (batch * g_dim * 4).max(1)).max(1)
}

/// One layer's weights on the host.
#[derive(Clone, Debug)]
pub struct LayerWeights {
    pub input: usize,
    pub hidden: usize,
    /// b_ih + b_hh, [4H]
    bias: Vec<f32>,
    /// The weights as every product of a step reads them, packed once here rather than per batch
    /// part and call (the recurrence reads W_hh^T at every step): W_ih^T [input, 4H] and
    /// W_hh^T [H, 4H] forward, W_ih [4H, input] and W_hh [4H, H] backward.
    w_ih_t: PackedB,
    w_hh_t: PackedB,
    w_ih: PackedB,
    w_hh: PackedB,
}

/// What the backward pass needs of one layer's forward pass, besides its input (the layer
/// below's states, which that layer's tape holds: not copied).
pub struct LayerTape {
    /// Where the buffers go back.
    buffers: &'static Recycler,
    steps: usize,
    batch: usize,
    /// Gate activations i, f, g, o: [S, B, 4H]
    gates: Vec<f32>,
    /// Cell states and their tanh: [S, B, H]
    c: Vec<f32>,
    tanh_cell: Vec<f32>,
    /// Hidden states: [S, B, H]
    pub h: Vec<f32>,
}

impl Drop for LayerTape {
    /// The buffers go back for the next step's tapes.
    fn drop(&mut self) {
        for buffer in [
            &mut self.gates,
            &mut self.c,
            &mut self.tanh_cell,
            &mut self.h,
        ] {
            self.buffers.give(std::mem::take(buffer));
        }
    }
}

/// Gradients of one layer's parameters.
pub struct LayerGrads {
    pub w_ih: Vec<f32>,
    pub w_hh: Vec<f32>,
    /// The same for b_ih and b_hh.
    pub bias: Vec<f32>,
}

impl LayerWeights {
    /// From PyTorch's [4H, input] and [4H, H] weights and the summed biases [4H].
    pub fn new(hidden: usize, w_ih: Vec<f32>, w_hh: Vec<f32>, bias: Vec<f32>) -> LayerWeights {
        let g_dim = 4 * hidden;
        assert_eq!(w_hh.len(), g_dim * hidden, "W_hh is not [4H, H]");
        assert_eq!(bias.len(), g_dim, "the bias is not [4H]");
        let input = w_ih.len() / g_dim;
        assert_eq!(w_ih.len(), g_dim * input, "W_ih is not [4H, input]");
        // Packed side by side: a training step packs every layer's weights anew, on the
        // thread that the pool waits on.
        let ((w_ih_t, w_hh_t), (w_ih_packed, w_hh_packed)) = rayon::join(
            || {
                rayon::join(
                    || PackedB::new(input, g_dim, &w_ih, (1, input)),
                    || PackedB::new(hidden, g_dim, &w_hh, (1, hidden)),
                )
            },
            || {
                rayon::join(
                    || PackedB::new(g_dim, input, &w_ih, (input, 1)),
                    || PackedB::new(g_dim, hidden, &w_hh, (hidden, 1)),
                )
            },
        );
        LayerWeights {
            input,
            hidden,
            w_ih_t,
            w_hh_t,
            w_ih: w_ih_packed,
            w_hh: w_hh_packed,
            bias,
        }
    }

    /// Writes the gates' input part for the rows of `gates` (rows of 4H) from as many rows of
    /// `x`: each row the bias plus X * W_ih^T (over whatever the buffer held).
    fn project(&self, x: &[f32], gates: &mut [f32]) {
        let rows = gates.len() / self.bias.len();
        gemm_packed_onto_row(
            rows,
            &x[..rows * self.input],
            (self.input, 1),
            &self.w_ih_t,
            &self.bias,
            gates,
        );
    }

    /// Runs the layer over `x` [S, B, input] from zero states. The input projection runs a few
    /// steps ahead of the recurrence, so that the gates a step reads and writes are still in
    /// cache (all steps' projection at once left the start of its 3.2 MB behind in memory;
    /// the same values: every row of a product sums its terms alike however many rows share
    /// the call). The tape's buffers come from [`host_parts::TAPE_BUFFERS`].
    pub fn forward(&self, x: &[f32], steps: usize, batch: usize) -> LayerTape {
        self.forward_in(x, steps, batch, &host_parts::TAPE_BUFFERS)
    }

    /// [`LayerWeights::forward`] with the tape's buffers taken from (and, when it is dropped,
    /// given back to) `buffers`.
    fn forward_in(
        &self,
        x: &[f32],
        steps: usize,
        batch: usize,
        buffers: &'static Recycler,
    ) -> LayerTape {
        let (h_dim, g_dim) = (self.hidden, 4 * self.hidden);
        let rows = steps * batch;
        assert_eq!(x.len(), rows * self.input);
        // Buffers of earlier tapes: every element is written below before it is read.
        let mut tape = LayerTape {
            buffers,
            steps,
            batch,
            gates: buffers.take(rows * g_dim),
            c: buffers.take(rows * h_dim),
            tanh_cell: buffers.take(rows * h_dim),
            h: buffers.take(rows * h_dim),
        };
        let (span, gate_span) = (batch * h_dim, batch * g_dim);
        let ahead = projection_steps(batch, g_dim);
        for t0 in (0..steps).step_by(ahead) {
            let count = ahead.min(steps - t0);
            self.project(
                &x[t0 * batch * self.input..],
                &mut tape.gates[t0 * gate_span..(t0 + count) * gate_span],
            );
            for t in t0..t0 + count {
                let (g_at, s_at) = (t * gate_span, t * span);
                let step_gates = &mut tape.gates[g_at..g_at + gate_span];
                if t > 0 {
                    gemm_packed(
                        batch,
                        &tape.h[s_at - span..s_at],
                        (h_dim, 1),
                        &self.w_hh_t,
                        1.0,
                        step_gates,
                    );
                }
                let (before, now) = tape.c.split_at_mut(s_at);
                let previous = (t > 0).then(|| &before[s_at - span..]);
                cell_step(
                    step_gates,
                    previous,
                    &mut now[..span],
                    &mut tape.tanh_cell[s_at..s_at + span],
                    &mut tape.h[s_at..s_at + span],
                    h_dim,
                );
            }
        }
        tape
    }

    /// The hidden states [S, B, H] for `x` [S, B, input], keeping nothing for a backward pass
    /// (inference): the input projection runs a few steps at a time into buffers that stay in
    /// cache, the cell state rolls over two rows of buffers, and the states grow a step at a
    /// time.
    pub fn states(&self, x: &[f32], steps: usize, batch: usize) -> Vec<f32> {
        let (h_dim, g_dim) = (self.hidden, 4 * self.hidden);
        assert_eq!(x.len(), steps * batch * self.input);
        let span = batch * h_dim;
        let mut h = Vec::with_capacity(steps * span);
        let ahead = projection_steps(batch, g_dim);
        let mut gates = Vec::with_capacity(ahead.min(steps) * batch * g_dim);
        let (mut c, mut c_next) = (vec![0.0f32; span], vec![0.0f32; span]);
        let mut tanh_cell = vec![0.0f32; span];
        for t0 in (0..steps).step_by(ahead) {
            let count = ahead.min(steps - t0);
            gates.resize(count * batch * g_dim, 0.0);
            self.project(&x[t0 * batch * self.input..], &mut gates);
            for (q, step_gates) in gates.chunks_exact_mut(batch * g_dim).enumerate() {
                let t = t0 + q;
                h.resize((t + 1) * span, 0.0);
                let (done, now) = h.split_at_mut(t * span);
                if t > 0 {
                    gemm_packed(
                        batch,
                        &done[(t - 1) * span..],
                        (h_dim, 1),
                        &self.w_hh_t,
                        1.0,
                        step_gates,
                    );
                }
                cell_step(
                    step_gates,
                    (t > 0).then_some(&c[..]),
                    &mut c_next,
                    &mut tanh_cell,
                    &mut now[..span],
                    h_dim,
                );
                std::mem::swap(&mut c, &mut c_next);
            }
        }
        h
    }

    /// Given the forward pass's input `x` and dL/dh for every step ([S, B, H]), returns dL/dx
    /// ([S, B, input]) and the parameter gradients.
    pub fn backward(&self, tape: &LayerTape, x: &[f32], dh: &[f32]) -> (Vec<f32>, LayerGrads) {
        host_parts::with_reused(&D_GATES, |d_gates| self.backward_into(tape, x, dh, d_gates))
    }

    /// [`LayerWeights::backward`] with `d_gates` for the gates' gradients, resized to the tape
    /// and every element written before it is read.
    fn backward_into(
        &self,
        tape: &LayerTape,
        x: &[f32],
        dh: &[f32],
        d_gates: &mut Vec<f32>,
    ) -> (Vec<f32>, LayerGrads) {
        let (h_dim, g_dim) = (self.hidden, 4 * self.hidden);
        let (steps, batch) = (tape.steps, tape.batch);
        let rows = steps * batch;
        assert_eq!(dh.len(), rows * h_dim);
        assert_eq!(x.len(), rows * self.input);
        d_gates.resize(rows * g_dim, 0.0);
        let mut dh_next = vec![0.0f32; batch * h_dim];
        let mut dc_next = vec![0.0f32; batch * h_dim];
        for t in (0..steps).rev() {
            let (g_at, s_at) = (t * batch * g_dim, t * batch * h_dim);
            let span = batch * h_dim;
            cell_backward(
                &tape.gates[g_at..g_at + batch * g_dim],
                &tape.tanh_cell[s_at..s_at + span],
                (t > 0).then(|| &tape.c[s_at - span..s_at]),
                &dh[s_at..s_at + span],
                &dh_next,
                &mut dc_next,
                &mut d_gates[g_at..g_at + batch * g_dim],
                h_dim,
            );
            if t > 0 {
                // dh_{t-1} = dGates_t * W_hh.
                gemm_packed(
                    batch,
                    &d_gates[g_at..g_at + batch * g_dim],
                    (g_dim, 1),
                    &self.w_hh,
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
            d_gates,
            (1, g_dim),
            x,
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
        gemm_packed(rows, d_gates, (g_dim, 1), &self.w_ih, 0.0, &mut dx);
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
    /// Per batch part: its input [S, part, F] and each layer's tape.
    parts: Vec<(Vec<f32>, Vec<LayerTape>)>,
}

pub const BATCH_PARTS: usize = 2;

fn batch_parts(b: usize) -> Vec<std::ops::Range<usize>> {
    host_parts::split(b, BATCH_PARTS)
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
    let parts: Vec<(Vec<f32>, Vec<LayerTape>)> = host_parts::run(ranges.len(), |i| {
        let r = &ranges[i];
        let rows = &input[r.start * steps * f..r.end * steps * f];
        let x = swap_batch_and_time(rows, r.len(), steps, f);
        let mut tapes: Vec<LayerTape> = Vec::new();
        for layer in layers {
            let below = tapes.last().map_or(&x[..], |t| &t.h[..]);
            let tape = layer.forward(below, steps, r.len());
            tapes.push(tape);
        }
        (x, tapes)
    });
    let tops: Vec<&[f32]> = parts
        .iter()
        .map(|(_, tapes)| &tapes.last().expect("at least one layer").h[..])
        .collect();
    let top = gather_steps(&tops, &ranges, (steps, batch), h);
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

/// The top layer's states [S, B, H] for `input` [B, S, F], keeping nothing for a backward pass
/// (inference), over the same fixed batch parts as [`stack_forward`].
pub fn stack_states(
    layers: &[LayerWeights],
    input: &[f32],
    batch: usize,
    steps: usize,
) -> Vec<f32> {
    let f = layers[0].input;
    let h = layers.last().expect("at least one layer").hidden;
    let ranges = batch_parts(batch);
    let parts: Vec<Vec<f32>> = host_parts::run(ranges.len(), |i| {
        let r = &ranges[i];
        let rows = &input[r.start * steps * f..r.end * steps * f];
        let mut x = swap_batch_and_time(rows, r.len(), steps, f);
        for layer in layers {
            x = layer.states(&x, steps, r.len());
        }
        x
    });
    let tops: Vec<&[f32]> = parts.iter().map(|part| &part[..]).collect();
    gather_steps(&tops, &ranges, (steps, batch), h)
}

/// The batch parts' states ([S, part, H] each, the parts `ranges` of the batch) as one
/// [S, B, H] array, the steps copied side by side.
fn gather_steps(
    parts: &[&[f32]],
    ranges: &[std::ops::Range<usize>],
    (steps, batch): (usize, usize),
    h: usize,
) -> Vec<f32> {
    let mut top = vec![0.0f32; steps * batch * h];
    top.par_chunks_mut((batch * h).max(1))
        .enumerate()
        .for_each(|(k, step)| {
            for (r, part) in ranges.iter().zip(parts) {
                let from = k * r.len() * h;
                step[r.start * h..r.end * h].copy_from_slice(&part[from..from + r.len() * h]);
            }
        });
    top
}

/// Given dL/d(top states) [S, B, H], returns dL/d(input) [B, S, F] and every layer's parameter
/// gradients (summed over the batch parts in order).
pub fn stack_backward(
    layers: &[LayerWeights],
    tape: &StackTape,
    upstream: &[f32],
) -> (Vec<f32>, Vec<LayerGrads>) {
    let (b, s, h, f) = (tape.batch, tape.steps, tape.hidden, tape.input);
    let results: Vec<(Vec<f32>, Vec<LayerGrads>)> = host_parts::run(tape.ranges.len(), |i| {
        let (r, (x, part)) = (&tape.ranges[i], &tape.parts[i]);
        let mut d = vec![0.0f32; s * r.len() * h];
        for k in 0..s {
            let from = (k * b + r.start) * h;
            d[k * r.len() * h..(k + 1) * r.len() * h]
                .copy_from_slice(&upstream[from..from + r.len() * h]);
        }
        let mut grads = Vec::new();
        for (l, (layer, layer_tape)) in layers.iter().zip(part).enumerate().rev() {
            let below = if l == 0 { &x[..] } else { &part[l - 1].h[..] };
            let (dx, g) = layer.backward(layer_tape, below, &d);
            grads.push(g);
            d = dx;
        }
        grads.reverse();
        (d, grads)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn random(n: usize, rng: &mut SplitMix64) -> Vec<f32> {
        (0..n).map(|_| (rng.uniform() * 2.0 - 1.0) as f32).collect()
    }

    fn random_layer(input: usize, hidden: usize, rng: &mut SplitMix64) -> LayerWeights {
        let g_dim = 4 * hidden;
        LayerWeights::new(
            hidden,
            random(g_dim * input, rng),
            random(g_dim * hidden, rng),
            random(g_dim, rng),
        )
    }

    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits())
    }

    /// The input projection runs ahead of the recurrence by as many steps as fit its buffer,
    /// fewer for more rows, yet each row of a product sums its terms alike: a row's states must
    /// be the same bits whether its batch projects 1, 8 or all steps at once, and in the
    /// training pass (which keeps its tape) and the inference pass (which does not).
    #[test]
    fn a_rows_states_are_the_same_bits_however_many_steps_are_projected_at_once() {
        let mut rng = SplitMix64::new(3);
        let (steps, input, hidden) = (19, 20, 128);
        let g_dim = 4 * hidden;
        let layer = random_layer(input, hidden, &mut rng);
        let batch = 130;
        let x = random(steps * batch * input, &mut rng);
        // Rows `rows` of every step of x [S, B, F], and of states [S, B, H].
        let pick = |values: &[f32], width: usize, rows: std::ops::Range<usize>| -> Vec<f32> {
            (0..steps)
                .flat_map(|t| {
                    values[(t * batch + rows.start) * width..(t * batch + rows.end) * width]
                        .to_vec()
                })
                .collect()
        };
        let all = layer.forward(&x, steps, batch);
        assert_eq!(projection_steps(batch, g_dim), 1);
        let inference = layer.states(&x, steps, batch);
        assert_eq!(all.h.len(), steps * batch * hidden);
        assert_eq!(
            (all.gates.len(), all.c.len()),
            (all.h.len() * 4, all.h.len())
        );
        assert!(
            same_bits(&all.h, &inference),
            "training and inference states differ"
        );
        for rows in [0..16, 57..58, 129..130] {
            assert!(projection_steps(rows.len(), g_dim) >= 8);
            let part = layer.forward(&pick(&x, input, rows.clone()), steps, rows.len());
            assert!(
                same_bits(&part.h, &pick(&all.h, hidden, rows.clone())),
                "rows {rows:?}: states"
            );
            assert!(
                same_bits(&part.c, &pick(&all.c, hidden, rows.clone())),
                "rows {rows:?}: cells"
            );
            assert!(
                same_bits(&part.gates, &pick(&all.gates, g_dim, rows.clone())),
                "rows {rows:?}: gates"
            );
        }
    }

    /// A tape is written over buffers that earlier tapes left (here: NaN everywhere), and every
    /// element must be written before it is read: its forward and backward passes must be the
    /// same bits as in fresh, zeroed buffers.
    #[test]
    fn a_tape_in_used_buffers_is_the_same_bits_as_one_in_fresh_ones() {
        let mut rng = SplitMix64::new(5);
        let (steps, batch, input, hidden) = (11, 7, 24, 32);
        let g_dim = 4 * hidden;
        let layer = random_layer(input, hidden, &mut rng);
        let x = random(steps * batch * input, &mut rng);
        let dh = random(steps * batch * hidden, &mut rng);
        let rows = steps * batch;
        let fresh: &'static Recycler = Box::leak(Box::new(Recycler::new(0)));
        let used: &'static Recycler = Box::leak(Box::new(Recycler::new(usize::MAX)));
        for _ in 0..4 {
            used.give(vec![f32::NAN; rows * g_dim + 5]);
        }
        let (a, b) = (
            layer.forward_in(&x, steps, batch, fresh),
            layer.forward_in(&x, steps, batch, used),
        );
        assert_eq!(used.held_bytes(), 0, "the tape took the used buffers");
        for (name, p, q) in [
            ("gates", &a.gates, &b.gates),
            ("c", &a.c, &b.c),
            ("tanh(c)", &a.tanh_cell, &b.tanh_cell),
            ("h", &a.h, &b.h),
        ] {
            assert!(same_bits(p, q), "{name} differs");
        }
        let ((dx_a, grads_a), (dx_b, grads_b)) =
            (layer.backward(&a, &x, &dh), layer.backward(&b, &x, &dh));
        assert!(same_bits(&dx_a, &dx_b) && same_bits(&grads_a.w_ih, &grads_b.w_ih));
        assert!(same_bits(&grads_a.w_hh, &grads_b.w_hh) && same_bits(&grads_a.bias, &grads_b.bias));
        drop(b);
        assert_eq!(
            used.held_bytes(),
            4 * (rows * g_dim + 5) * 4,
            "dropped, given back"
        );
    }
}
