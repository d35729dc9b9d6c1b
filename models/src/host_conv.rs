//! g_loc's convolutions (odd kernel k, 'same' zero padding, ReLU) and the mean over the window,
//! forward and backward on the host, each as one matrix product that reads the input in place.
//!
//! Why: for windows of 14 samples burn's CPU `conv1d` and its backward move far more memory than
//! the arithmetic needs, and even an im2col copy per layer costs as much as its product. Here
//! the windows are stored one after another with k/2 zero rows before the first and after each
//! ([k/2 + N (W + k/2), C], channels last: neighbours share the zero rows between them), so the
//! k shifted rows a convolution output needs are k * C consecutive floats: the product reads
//! them as overlapping rows of one matrix (row stride C, row length k * C). Rows centred on a
//! zero row compute garbage that lands only on padding rows, which are zeroed again: k/2 rows
//! of W + k/2 (1 of 15 for the tracker's windows; with k - 1 zero rows a window, 2 of 16). The
//! backward pass is the same product with the kernel flipped (a transposed convolution) and one
//! product for the weight gradient. Layers of 3 taps and at least
//! [`host_winograd::MIN_CHANNELS`] input channels (g_loc's second) run all three products in
//! Winograd F(4, 3)'s tiles instead, with about half the direct products' multiplications
//! (`host_winograd.rs`). Used by the tracker's CPU training step and inference; tested equal
//! to `conv1d`.
//!
//! Weights come as PyTorch stores them, [out, in, k].

use crate::host_gemm::{gemm, multiversioned};
use crate::host_parts::{self, Recycler};
use crate::host_winograd::{self, Winograd43, WinogradGradient};

/// A convolution's product: the [k * in, out] matrix the direct product reads, and for layers
/// of 3 taps and enough channels the same taps in Winograd's domain.
struct Taps {
    matrix: Vec<f32>,
    winograd: Option<Winograd43>,
}

impl Taps {
    fn new(matrix: Vec<f32>, kernel: usize, input: usize, output: usize) -> Taps {
        let winograd = (kernel == 3 && input >= host_winograd::MIN_CHANNELS)
            .then(|| Winograd43::new(&matrix, input, output));
        Taps { matrix, winograd }
    }

    /// The Winograd taps, where they apply to windows of `w` rows (a tile's rows or more).
    fn winograd_for(&self, w: usize) -> Option<&Winograd43> {
        self.winograd
            .as_ref()
            .filter(|_| w >= host_winograd::OUT_ROWS)
    }
}

/// One convolution layer's weights, laid out for the products.
pub struct ConvWeights {
    pub input: usize,
    pub output: usize,
    pub kernel: usize,
    /// [k*in, out], row index j*in + c: the forward product.
    matrix: Taps,
    /// [k*out, in], row index j*out + o holding tap k-1-j: the transposed convolution.
    flipped: Taps,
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
        assert!(kernel % 2 == 1, "the host convolution takes odd kernels");
        assert_eq!(weight.len(), output * input * kernel);
        let mut matrix = vec![0.0f32; kernel * input * output];
        let mut flipped = vec![0.0f32; kernel * input * output];
        for o in 0..output {
            for c in 0..input {
                for j in 0..kernel {
                    let value = weight[(o * input + c) * kernel + j];
                    matrix[(j * input + c) * output + o] = value;
                    flipped[((kernel - 1 - j) * output + o) * input + c] = value;
                }
            }
        }
        ConvWeights {
            input,
            output,
            kernel,
            matrix: Taps::new(matrix, kernel, input, output),
            flipped: Taps::new(flipped, kernel, output, input),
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

/// What the backward pass keeps of the forward, per part of the windows.
pub struct ConvTape {
    parts: Vec<PartTape>,
}

struct PartTape {
    /// Where the buffers go back.
    buffers: &'static Recycler,
    n: usize,
    w: usize,
    /// The padded input of every layer.
    activations: Vec<Vec<f32>>,
    /// Where the last layer's padded output was above zero (or NaN), a bit an element,
    /// [`mask_bytes`] a row: all its backward needs of that output, a 32nd of its bytes (the
    /// output itself was 12 MB a step for 32 sequences, read back from memory).
    top_mask: Vec<u8>,
}

/// Bytes of [`PartTape::top_mask`] per row of `channels`.
fn mask_bytes(channels: usize) -> usize {
    channels.div_ceil(8)
}

impl PartTape {
    /// Layer `l`'s gradient `d` (`o` channels, the block's padded rows `from..from + rows`)
    /// through its ReLU into `masked`: by the top layer's mask, or by a lower layer's output.
    fn through_relu(
        &self,
        l: usize,
        o: usize,
        (from, rows): (usize, usize),
        d: &[f32],
        masked: &mut [f32],
    ) {
        if l + 1 == self.activations.len() {
            let bytes = mask_bytes(o);
            let mask = &self.top_mask[from * bytes..(from + rows) * bytes];
            through_relu_mask(d, mask, o, masked);
        } else {
            let out = &self.activations[l + 1][from * o..(from + rows) * o];
            through_relu(d, out, masked);
        }
    }
}

impl Drop for PartTape {
    /// The buffers go back for the next step's tapes.
    fn drop(&mut self) {
        for buffer in self.activations.drain(..) {
            self.buffers.give(buffer);
        }
    }
}

/// Windows are independent, so the work splits into parts run on threads. The number of parts
/// is fixed, not the number of cores, and the weight gradients are summed over the parts in
/// order: the same inputs give the same bits on any machine.
pub const PARTS: usize = 4;

fn parts(n: usize) -> Vec<std::ops::Range<usize>> {
    host_parts::split(n, PARTS)
}

/// Whether a forward pass keeps its activations for a backward pass (training) or not
/// (inference, which then works through the windows a block at a time).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tape {
    Keep,
    Discard,
}

/// x [N, W, C] through every layer and the mean over W: ([N, out], tape). With
/// [`Tape::Discard`] the tape holds nothing (inference).
pub fn forward(
    layers: &[ConvWeights],
    x: &[f32],
    n: usize,
    w: usize,
    tape: Tape,
) -> (Vec<f32>, ConvTape) {
    forward_in(layers, x, (n, w), tape, &host_parts::TAPE_BUFFERS)
}

/// [`forward`] with the tape's buffers taken from (and, when it is dropped, given back to)
/// `buffers`.
fn forward_in(
    layers: &[ConvWeights],
    x: &[f32],
    (n, w): (usize, usize),
    tape: Tape,
    buffers: &'static Recycler,
) -> (Vec<f32>, ConvTape) {
    let keep = tape == Tape::Keep;
    let c = layers.first().map(|l| l.input).unwrap_or(0);
    assert_eq!(x.len(), n * w * c, "g_loc input is not [N, W, C]");
    let ranges = parts(n);
    let results: Vec<(Vec<f32>, PartTape)> = host_parts::run(ranges.len(), |i| {
        let r = &ranges[i];
        let part = &x[r.start * w * c..r.end * w * c];
        forward_part(layers, part, (r.len(), w), keep.then_some(buffers))
    });
    let mut mean = Vec::with_capacity(n * layers.last().map(|l| l.output).unwrap_or(0));
    let mut tapes = Vec::new();
    for (m, t) in results {
        mean.extend(m);
        tapes.push(t);
    }
    (mean, ConvTape { parts: tapes })
}

/// Rows of padding on each side of a window.
fn padding(layers: &[ConvWeights]) -> usize {
    let k = layers.first().map(|l| l.kernel).unwrap_or(1);
    assert!(
        layers.iter().all(|l| l.kernel == k),
        "the host convolution takes one kernel size for all layers"
    );
    k / 2
}

/// Where a run of windows lies in a padded buffer: `pad` zero rows, then each window's `w` rows
/// followed by `pad` zero rows.
#[derive(Clone, Copy, Debug)]
struct Layout {
    w: usize,
    pad: usize,
}

impl Layout {
    /// Rows from one window's first row to the next one's.
    fn stride(self) -> usize {
        self.w + self.pad
    }

    /// Rows of `count` windows with their padding.
    fn rows(self, count: usize) -> usize {
        self.pad + count * self.stride()
    }

    /// The first row of window `q`.
    fn first_row(self, q: usize) -> usize {
        self.pad + q * self.stride()
    }

    /// Windows in a buffer of `rows` rows.
    fn windows(self, rows: usize) -> usize {
        rows.saturating_sub(self.pad) / self.stride()
    }
}

/// Zeroes the padding rows of a padded buffer of `c` channels.
fn clear_padding(values: &mut [f32], layout: Layout, c: usize) {
    let Layout { w, pad } = layout;
    values[..pad * c].fill(0.0);
    for q in 0..layout.windows(values.len() / c) {
        let end = layout.first_row(q) + w;
        values[end * c..(end + pad) * c].fill(0.0);
    }
}

/// Windows per block: one block's activations (64 windows x 15 rows x 64 channels, 240 KiB per
/// layer) stay in L2 from one layer's product to the next, forward and backward.
const BLOCK: usize = 64;

/// A padded layer output for a padded input (`rows` rows): the forward product (or, with the
/// flipped taps, the transposed convolution) over overlapping rows, padding rows zeroed.
#[allow(clippy::too_many_arguments)]
fn convolve(
    input: &[f32],
    rows: usize,
    channels: usize,
    taps: &Taps,
    outputs: usize,
    kernel: usize,
    w: usize,
    out: &mut [f32],
) {
    let pad = kernel / 2;
    let layout = Layout { w, pad };
    if rows > 2 * pad {
        match taps.winograd_for(w) {
            Some(winograd) => winograd.correlate(input, layout.windows(rows), w, out),
            // View row r is padded rows r..r+k of the input: the output at padded row r + pad.
            None => gemm(
                rows - 2 * pad,
                kernel * channels,
                outputs,
                input,
                (channels, 1),
                &taps.matrix,
                (outputs, 1),
                0.0,
                &mut out[pad * outputs..],
            ),
        }
    }
    clear_padding(out, layout, outputs);
}

multiversioned! {
    /// Bias and a ReLU that lets NaN through (f32::max would turn it into 0 and hide a
    /// divergence), on the valid rows of padded windows.
    fn bias_relu(out: &mut [f32], bias: &[f32], w: usize, pad: usize) {
        let c = bias.len();
        let layout = Layout { w, pad };
        for q in 0..layout.windows(out.len() / c) {
            let first = layout.first_row(q);
            for row in out[first * c..(first + w) * c].chunks_exact_mut(c) {
                for (v, b) in row.iter_mut().zip(bias) {
                    let x = *v + b;
                    *v = if x <= 0.0 { 0.0 } else { x };
                }
            }
        }
    }
}

multiversioned! {
    /// Gradients through the ReLU, from `d` into `masked`: zero where its output was (padding
    /// rows are zero in `out`, so they are zero in `masked`).
    fn through_relu(d: &[f32], out: &[f32], masked: &mut [f32]) {
        // Into another buffer: in place, the select that keeps `d` compiles to a masked store,
        // which AMD's cores run microcoded (the pass was 2.5-3.6% of a training step on a
        // Zen 3).
        for ((m, d), v) in masked.iter_mut().zip(d).zip(out) {
            *m = if *v <= 0.0 { 0.0 } else { *d };
        }
    }
}

/// Each row of `out` (`channels` wide) as the bits of where it is above zero or NaN (what
/// [`through_relu`] keeps), [`mask_bytes`] a row, bit t of byte b for channel 8 b + t.
fn relu_mask(out: &[f32], channels: usize, mask: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if avx2_masks::apply(channels) {
        // SAFETY: `apply` checked that this CPU has AVX2.
        return unsafe { avx2_masks::relu_mask(out, mask) };
    }
    let bytes = mask_bytes(channels);
    for (row, bits) in out.chunks_exact(channels).zip(mask.chunks_exact_mut(bytes)) {
        for (values, byte) in row.chunks(8).zip(bits.iter_mut()) {
            *byte = values
                .iter()
                .enumerate()
                .fold(0u8, |m, (t, v)| m | u8::from(*v > 0.0 || v.is_nan()) << t);
        }
    }
}

/// [`through_relu`] with the output's [`relu_mask`] in place of the output.
fn through_relu_mask(d: &[f32], mask: &[u8], channels: usize, masked: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if avx2_masks::apply(channels) {
        // SAFETY: as in `relu_mask`.
        return unsafe { avx2_masks::through_relu_mask(d, mask, masked) };
    }
    let bytes = mask_bytes(channels);
    let rows = d
        .chunks_exact(channels)
        .zip(masked.chunks_exact_mut(channels));
    for ((d, masked), bits) in rows.zip(mask.chunks_exact(bytes)) {
        for ((d, masked), &byte) in d.chunks(8).zip(masked.chunks_mut(8)).zip(bits) {
            for (t, (m, d)) in masked.iter_mut().zip(d).enumerate() {
                *m = if byte >> t & 1 == 0 { 0.0 } else { *d };
            }
        }
    }
}

/// The masks' loops by hand where rows are whole bytes: LLVM compiles neither the bits' packing
/// nor their unpacking to vector code.
#[cfg(target_arch = "x86_64")]
mod avx2_masks {
    use std::arch::x86_64::*;

    use crate::host_gemm::KernelLevel;

    /// Whether these loops serve rows of `channels`: whole bytes, a level above the portable
    /// one (which tests and times the plain loops) and a CPU with AVX2 (the AVX-512 level
    /// checks only for AVX-512F).
    pub fn apply(channels: usize) -> bool {
        channels.is_multiple_of(8)
            && crate::host_gemm::kernel_level() != KernelLevel::Portable
            && is_x86_feature_detected!("avx2")
    }

    /// A byte per eight values: one compare and one movemask.
    #[target_feature(enable = "avx2")]
    pub unsafe fn relu_mask(out: &[f32], mask: &mut [u8]) {
        for (values, byte) in out.chunks_exact(8).zip(mask) {
            let at_or_below = _mm256_cmp_ps::<_CMP_LE_OQ>(
                crate::host_gemm::load_unaligned::<__m256>(values.as_ptr()),
                _mm256_setzero_ps(),
            );
            *byte = !(_mm256_movemask_ps(at_or_below) as u8);
        }
    }

    /// Eight values a byte: its bits spread over the lanes, each lane kept where its bit is set.
    #[target_feature(enable = "avx2")]
    pub unsafe fn through_relu_mask(d: &[f32], mask: &[u8], masked: &mut [f32]) {
        let lanes = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
        for ((d, masked), &byte) in d.chunks_exact(8).zip(masked.chunks_exact_mut(8)).zip(mask) {
            let bits = _mm256_and_si256(_mm256_set1_epi32(i32::from(byte)), lanes);
            let keep = _mm256_castsi256_ps(_mm256_cmpeq_epi32(bits, lanes));
            let kept = _mm256_and_ps(crate::host_gemm::load_unaligned::<__m256>(d.as_ptr()), keep);
            _mm256_storeu_ps(masked.as_mut_ptr(), kept);
        }
    }
}

/// One part's windows; with `tape`, the activations are kept in buffers from it.
fn forward_part(
    layers: &[ConvWeights],
    x: &[f32],
    (n, w): (usize, usize),
    tape: Option<&'static Recycler>,
) -> (Vec<f32>, PartTape) {
    let keep = tape.is_some();
    let layout = Layout {
        w,
        pad: padding(layers),
    };
    let c = layers.first().map(|l| l.input).unwrap_or(0);
    let widths: Vec<usize> = std::iter::once(c)
        .chain(layers.iter().map(|l| l.output))
        .collect();
    // With `keep`, every layer's activations for all windows (the tape), in buffers of earlier
    // tapes that every block writes over (zeroing them first sent the tape, 6.6 MB a layer for
    // 16 sequences, through memory once more); without `keep`, one block's, reused.
    // The last layer's output is one block's in either case: the tape keeps its mask.
    let top_layer = layers.len();
    let mut activations: Vec<Vec<f32>> = widths
        .iter()
        .enumerate()
        .map(|(l, &ch)| match tape {
            Some(buffers) if l < top_layer => buffers.take(layout.rows(n) * ch),
            _ => vec![0.0f32; layout.rows(BLOCK.min(n)) * ch],
        })
        .collect();
    let last = *widths.last().expect("at least the input");
    let mask_len = if keep {
        layout.rows(n) * mask_bytes(last)
    } else {
        0
    };
    let mut top_mask = vec![0u8; mask_len];
    let mut mean = vec![0.0f32; n * last];
    let inv = 1.0 / w as f32;
    for start in (0..n).step_by(BLOCK) {
        let count = BLOCK.min(n - start);
        let at = if keep { start } else { 0 };
        // A block's rows start with the zero rows it shares with the block before.
        let from = at * layout.stride();
        let block = |ch: usize| from * ch..(from + layout.rows(count)) * ch;
        let top_block = 0..layout.rows(count) * last;
        // The input's valid rows and its padding rows' zeros.
        let input = &mut activations[0][block(c)];
        clear_padding(input, layout, c);
        for q in 0..count {
            let to = layout.first_row(q) * c;
            let from = (start + q) * w * c;
            input[to..to + w * c].copy_from_slice(&x[from..from + w * c]);
        }
        for (l, layer) in layers.iter().enumerate() {
            let (done, rest) = activations.split_at_mut(l + 1);
            let out = if l + 1 == top_layer {
                &mut rest[0][top_block.clone()]
            } else {
                &mut rest[0][block(layer.output)]
            };
            convolve(
                &done[l][block(layer.input)],
                layout.rows(count),
                layer.input,
                &layer.matrix,
                layer.output,
                layer.kernel,
                w,
                out,
            );
            bias_relu(out, &layer.bias, w, layout.pad);
        }
        let top = &activations[top_layer][top_block];
        if keep {
            let bytes = mask_bytes(last);
            let mask = &mut top_mask[from * bytes..(from + layout.rows(count)) * bytes];
            relu_mask(top, last, mask);
        }
        let means = &mut mean[start * last..(start + count) * last];
        window_means(top, last, layout, inv, means);
    }
    if keep {
        activations.truncate(top_layer);
    } else {
        activations.clear();
    }
    let buffers = tape.unwrap_or(&host_parts::TAPE_BUFFERS);
    let tape = PartTape {
        buffers,
        n,
        w,
        activations,
        top_mask,
    };
    (mean, tape)
}

/// Each window's mean over its rows of the padded `top`, `width` channels (as many windows as
/// `means` has rows), `inv` the reciprocal of the rows a window has.
fn window_means(top: &[f32], width: usize, layout: Layout, inv: f32, means: &mut [f32]) {
    for (q, m) in means.chunks_exact_mut(width).enumerate() {
        let first = layout.first_row(q);
        for row in top[first * width..(first + layout.w) * width].chunks_exact(width) {
            m.iter_mut().zip(row).for_each(|(m, v)| *m += v);
        }
        m.iter_mut().for_each(|v| *v *= inv);
    }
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
        assert_eq!(
            part.activations.len(),
            layers.len(),
            "the g_loc tape was recorded without keeping it"
        );
        offsets.push(at);
        at += part.n * out;
    }
    assert_eq!(d_mean.len(), at, "dL/d(mean) does not match the tape");
    let results: Vec<Vec<(Vec<f32>, Vec<f32>)>> = host_parts::run(tape.parts.len(), |i| {
        let (part, start) = (&tape.parts[i], offsets[i]);
        backward_part(layers, part, &d_mean[start..start + part.n * out])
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
    let pad = padding(layers);
    let layout = Layout { w, pad };
    let last = layers.last().map(|l| l.output).unwrap_or(0);
    let inv = 1.0 / w as f32;
    let mut grads: Vec<(Vec<f32>, Vec<f32>)> = layers
        .iter()
        .map(|l| {
            (
                vec![0.0f32; l.kernel * l.input * l.output],
                vec![0.0f32; l.output],
            )
        })
        .collect();
    // dL/d(a layer's padded output) and dL/d(its padded input) for one block, reused from block
    // to block: every valid row is written before it is read, and the padding rows zeroed.
    let widest = layers
        .iter()
        .map(|l| l.input.max(l.output))
        .max()
        .unwrap_or(0);
    // The weight gradients of the layers whose forward runs Winograd's tiles, summed in its
    // domain.
    let mut winograd_sums: Vec<Option<WinogradGradient>> = layers
        .iter()
        .map(|l| {
            l.matrix
                .winograd_for(w)
                .map(|_| WinogradGradient::new(l.input, l.output))
        })
        .collect();
    let mut d_a = Vec::with_capacity(layout.rows(BLOCK.min(n)) * widest);
    let mut d_input = Vec::with_capacity(layout.rows(BLOCK.min(n)) * widest);
    for start in (0..n).step_by(BLOCK) {
        let count = BLOCK.min(n - start);
        let (rows, from) = (layout.rows(count), start * layout.stride());
        d_a.resize(rows * last, 0.0);
        clear_padding(&mut d_a, layout, last);
        for q in 0..count {
            let d = &d_mean[(start + q) * last..(start + q + 1) * last];
            let at = layout.first_row(q) * last;
            for row in d_a[at..at + w * last].chunks_exact_mut(last) {
                row.iter_mut().zip(d).for_each(|(r, d)| *r = d * inv);
            }
        }
        for (l, layer) in layers.iter().enumerate().rev() {
            let (c, k, o) = (layer.input, layer.kernel, layer.output);
            let input = &tape.activations[l][from * c..(from + rows) * c];
            d_input.resize(d_a.len(), 0.0);
            tape.through_relu(l, o, (from, rows), &d_a, &mut d_input);
            std::mem::swap(&mut d_a, &mut d_input);
            let (d_matrix, d_bias) = &mut grads[l];
            if let Some(sums) = &mut winograd_sums[l] {
                sums.add(input, &d_a, count, w);
            } else if rows > 2 * pad {
                // dW[j*C + c, o] += sum over view rows r of input[(r + j) * C + c] * d_a[r + pad, o].
                gemm(
                    k * c,
                    rows - 2 * pad,
                    o,
                    input,
                    (1, c),
                    &d_a[pad * o..],
                    (o, 1),
                    1.0,
                    d_matrix,
                );
            }
            for row in d_a.chunks_exact(o) {
                d_bias.iter_mut().zip(row).for_each(|(b, d)| *b += d);
            }
            if l > 0 {
                d_input.resize(rows * c, 0.0);
                convolve(&d_a, rows, o, &layer.flipped, c, k, w, &mut d_input);
                std::mem::swap(&mut d_a, &mut d_input);
            }
        }
    }
    for ((d_matrix, _), sums) in grads.iter_mut().zip(&winograd_sums) {
        if let Some(sums) = sums {
            sums.add_to(d_matrix);
        }
    }
    layers
        .iter()
        .zip(grads)
        .map(|(layer, (d_matrix, d_bias))| (layer.to_torch_layout(&d_matrix), d_bias))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn random(n: usize, rng: &mut SplitMix64) -> Vec<f32> {
        (0..n).map(|_| (rng.uniform() * 2.0 - 1.0) as f32).collect()
    }

    /// The top layer's mask keeps what the ReLU's output keeps (above zero, or NaN; not -0.0),
    /// bit t of byte b for channel 8 b + t, and the gradient through it is the gradient through
    /// the output itself, bit for bit, whether a row is whole bytes (the AVX2 loops where the
    /// CPU has them) or not.
    #[test]
    fn the_relu_mask_passes_what_the_relu_output_passes() {
        let mut rng = SplitMix64::new(29);
        for channels in [64, 36, 8, 5] {
            let rows = 23;
            let mut out = random(rows * channels, &mut rng);
            for (i, special) in [f32::NAN, -0.0, 0.0, -f32::NAN, f32::INFINITY]
                .iter()
                .enumerate()
            {
                out[7 * i + 3] = *special;
            }
            let mut mask = vec![0u8; rows * mask_bytes(channels)];
            relu_mask(&out, channels, &mut mask);
            for (i, v) in out.iter().enumerate() {
                let (r, j) = (i / channels, i % channels);
                let bit = mask[r * mask_bytes(channels) + j / 8] >> (j % 8) & 1;
                let kept = *v > 0.0 || v.is_nan();
                assert_eq!(bit == 1, kept, "channels {channels}, element {i} ({v})");
            }
            let d = random(rows * channels, &mut rng);
            let (mut through_out, mut through_mask) = (vec![1.0; d.len()], vec![2.0; d.len()]);
            through_relu(&d, &out, &mut through_out);
            through_relu_mask(&d, &mask, channels, &mut through_mask);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
            assert_eq!(
                bits(&through_out),
                bits(&through_mask),
                "channels {channels}"
            );
        }
    }

    /// g_loc's two layers (c to `out` channels, then `out` to `out`) with random weights.
    fn two_layers((c, out, k): (usize, usize, usize), rng: &mut SplitMix64) -> Vec<ConvWeights> {
        [(c, out), (out, out)]
            .into_iter()
            .map(|(i, o)| ConvWeights::new(&random(o * i * k, rng), random(o, rng), i, o, k))
            .collect()
    }

    /// The tape is written over buffers that earlier tapes left (here: NaN everywhere), padding
    /// rows included: the forward and backward passes must be the same bits as in fresh,
    /// zeroed buffers, over parts of two blocks of windows each.
    #[test]
    fn a_tape_in_used_buffers_is_the_same_bits_as_one_in_fresh_ones() {
        let mut rng = SplitMix64::new(8);
        let (n, w, c, out, k) = (4 * (BLOCK + 6), 14, 9, 48, 3);
        let layers = two_layers((c, out, k), &mut rng);
        let x = random(n * w * c, &mut rng);
        let d_mean = random(n * out, &mut rng);
        let fresh: &'static Recycler = Box::leak(Box::new(Recycler::new(0)));
        let used: &'static Recycler = Box::leak(Box::new(Recycler::new(usize::MAX)));
        let per_part = (k / 2 + (n / PARTS) * (w + k / 2)) * (c + 2 * out);
        // Each part's tape takes a buffer for every layer's input (the top layer's output
        // leaves only its mask).
        for _ in 0..PARTS * layers.len() {
            used.give(vec![f32::NAN; per_part]);
        }
        let held = used.held_bytes();
        let (mean_a, tape_a) = forward_in(&layers, &x, (n, w), Tape::Keep, fresh);
        let (mean_b, tape_b) = forward_in(&layers, &x, (n, w), Tape::Keep, used);
        assert_eq!(used.held_bytes(), 0, "the tape took the used buffers");
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&mean_a), bits(&mean_b), "the means differ");
        let (grads_a, grads_b) = (
            backward(&layers, &tape_a, &d_mean),
            backward(&layers, &tape_b, &d_mean),
        );
        for ((wa, ba), (wb, bb)) in grads_a.iter().zip(&grads_b) {
            assert_eq!(
                (bits(wa), bits(ba)),
                (bits(wb), bits(bb)),
                "the gradients differ"
            );
        }
        drop(tape_b);
        assert_eq!(used.held_bytes(), held, "dropped, given back");
    }

    /// The layers written out as sums over the window (zero outside it), in f64: each layer's
    /// ReLU outputs [W, out] for one window's input [W, C].
    fn direct_forward(
        layers: &[ConvWeights],
        weights: &[Vec<f32>],
        biases: &[Vec<f32>],
        x: &[f32],
        w: usize,
    ) -> Vec<Vec<f64>> {
        let mut activations = vec![x.iter().map(|&v| v as f64).collect::<Vec<f64>>()];
        for (l, layer) in layers.iter().enumerate() {
            let (c, o, k) = (layer.input, layer.output, layer.kernel);
            let input = &activations[l];
            let mut out = vec![0.0f64; w * o];
            for t in 0..w {
                for oo in 0..o {
                    let mut sum = biases[l][oo] as f64;
                    for j in 0..k {
                        let Some(row) = (t + j).checked_sub(k / 2).filter(|&r| r < w) else {
                            continue;
                        };
                        for cc in 0..c {
                            sum += weights[l][(oo * c + cc) * k + j] as f64 * input[row * c + cc];
                        }
                    }
                    out[t * o + oo] = sum.max(0.0);
                }
            }
            activations.push(out);
        }
        activations
    }

    /// Over several blocks of windows in every part, the means and the weight and bias
    /// gradients are those of the convolutions written out directly: for a second layer of
    /// 16 channels (the direct products) and of 48 (Winograd's, forward and transposed).
    #[test]
    fn the_means_and_gradients_are_the_direct_convolutions() {
        for out in [16, 48] {
            means_and_gradients_against_the_direct_convolutions(out);
        }
    }

    fn means_and_gradients_against_the_direct_convolutions(out: usize) {
        let mut rng = SplitMix64::new(3);
        let (n, w, c, k) = (PARTS * (2 * BLOCK + 5), 14, 9, 3);
        let shapes = [(c, out), (out, out)];
        let weights: Vec<Vec<f32>> = shapes
            .iter()
            .map(|&(i, o)| random(o * i * k, &mut rng))
            .collect();
        let biases: Vec<Vec<f32>> = shapes.iter().map(|&(_, o)| random(o, &mut rng)).collect();
        let layers: Vec<ConvWeights> = shapes
            .iter()
            .zip(weights.iter().zip(&biases))
            .map(|(&(i, o), (wt, b))| ConvWeights::new(wt, b.clone(), i, o, k))
            .collect();
        let x = random(n * w * c, &mut rng);
        let d_mean = random(n * out, &mut rng);
        let (mean, tape) = forward(&layers, &x, n, w, Tape::Keep);
        let grads = backward(&layers, &tape, &d_mean);
        let mut d_weights: Vec<Vec<f64>> = weights.iter().map(|v| vec![0.0; v.len()]).collect();
        let mut d_biases: Vec<Vec<f64>> = biases.iter().map(|v| vec![0.0; v.len()]).collect();
        for q in 0..n {
            let acts = direct_forward(
                &layers,
                &weights,
                &biases,
                &x[q * w * c..(q + 1) * w * c],
                w,
            );
            for o in 0..out {
                let direct = (0..w).map(|t| acts[2][t * out + o]).sum::<f64>() / w as f64;
                let host = mean[q * out + o] as f64;
                assert!(
                    (host - direct).abs() <= 1e-5 * (1.0 + direct.abs()),
                    "window {q}, mean {o}: {host} against {direct}"
                );
            }
            // dL/d(pre-activation) of the top layer, then down through each layer.
            let mut d_pre: Vec<f64> = (0..w * out)
                .map(|i| {
                    if acts[2][i] > 0.0 {
                        d_mean[q * out + i % out] as f64 / w as f64
                    } else {
                        0.0
                    }
                })
                .collect();
            for l in (0..layers.len()).rev() {
                let (ci, o) = shapes[l];
                let mut d_input = vec![0.0f64; w * ci];
                for t in 0..w {
                    for oo in 0..o {
                        let d = d_pre[t * o + oo];
                        d_biases[l][oo] += d;
                        for j in 0..k {
                            let Some(row) = (t + j).checked_sub(k / 2).filter(|&r| r < w) else {
                                continue;
                            };
                            for cc in 0..ci {
                                let at = (oo * ci + cc) * k + j;
                                d_weights[l][at] += d * acts[l][row * ci + cc];
                                d_input[row * ci + cc] += d * weights[l][at] as f64;
                            }
                        }
                    }
                }
                d_pre = d_input
                    .iter()
                    .zip(&acts[l])
                    .map(|(d, a)| if *a > 0.0 { *d } else { 0.0 })
                    .collect();
            }
        }
        for (l, (host_w, host_b)) in grads.iter().enumerate() {
            for (name, host, direct) in [
                ("weight", host_w, &d_weights[l]),
                ("bias", host_b, &d_biases[l]),
            ] {
                let scale = direct.iter().map(|v| v.abs()).fold(0.0, f64::max);
                for (i, (h, d)) in host.iter().zip(direct.iter()).enumerate() {
                    assert!(
                        (*h as f64 - d).abs() <= 1e-4 * scale,
                        "layer {l}, {name} {i}: {h} against {d}"
                    );
                }
            }
        }
    }

    /// Neighbours share their zero rows, yet a window's mean is the same bits among others as
    /// alone (where its only neighbours are zeros): no garbage row reaches a valid one, and
    /// Winograd's tiles (a second layer of 48 channels) keep to their windows.
    #[test]
    fn a_windows_mean_is_the_same_bits_among_others_as_alone() {
        for out in [16, 48] {
            a_windows_mean_alone_and_among_others(out);
        }
    }

    fn a_windows_mean_alone_and_among_others(out: usize) {
        let mut rng = SplitMix64::new(5);
        let (n, w, c, k) = (PARTS * BLOCK + 3, 14, 9, 3);
        let layers = two_layers((c, out, k), &mut rng);
        let x = random(n * w * c, &mut rng);
        let (together, _) = forward(&layers, &x, n, w, Tape::Discard);
        for q in [0, 1, BLOCK - 1, BLOCK, n / 2, n - 1] {
            let (alone, _) = forward(&layers, &x[q * w * c..(q + 1) * w * c], 1, w, Tape::Discard);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&together[q * out..(q + 1) * out]),
                bits(&alone),
                "window {q}"
            );
        }
    }
}
