//! The tracker's latent layer L and feedback regressor R, with the MSE loss, forward and
//! backward on the host (the CPU step; see `host_lstm`). Tested equal to the tensor version.
//!
//! Per state s: z = L(h_s); a = W1 [z, y_{s-1}] + b1; u = W2 relu(a) + b2; the estimate in
//! target-scale units is y_s = u (Cartesian) or (u0, pi tanh(g u1) / scale1) (Polar, g the
//! `PolarTanh` gain); the
//! prediction is y_s * scale. Layouts are time major: [S, B, F].

use crate::host_gemm::{gemm_in_parts, gemm_packed_in_parts, PackedB};
use crate::host_parts;

pub struct HeadWeights {
    pub hidden: usize,
    pub latent: usize,
    pub width: usize,
    pub polar: bool,
    /// The Polar head's factor on the tanh's argument.
    pub polar_gain: f32,
    pub feedback: bool,
    pub scale: [f32; 2],
    /// [Z, H], [Z]
    pub latent_w: Vec<f32>,
    pub latent_b: Vec<f32>,
    /// [R, Z + 2], [R]
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    /// [2, R], [2]
    pub w2: Vec<f32>,
    pub b2: Vec<f32>,
}

pub struct HeadGrads {
    pub latent_w: Vec<f32>,
    pub latent_b: Vec<f32>,
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    pub w2: Vec<f32>,
    pub b2: Vec<f32>,
}

/// What the backward pass keeps.
pub struct HeadTape {
    steps: usize,
    batch: usize,
    /// [S*B, H], [S*B, Z], [S*B, R] before and after the ReLU, [S*B, 2] estimates in units,
    /// [S*B] tanh(u1) for Polar.
    h: Vec<f32>,
    z: Vec<f32>,
    a: Vec<f32>,
    r: Vec<f32>,
    y: Vec<f32>,
    tanh_u1: Vec<f32>,
}

impl HeadTape {
    /// The latents z = L(h) of every state, [S, B, Z] time major.
    pub fn latents(&self) -> &[f32] {
        &self.z
    }
}

fn add_rows(values: &mut [f32], bias: &[f32]) {
    for row in values.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
}

fn column_sums(values: &[f32], width: usize) -> Vec<f32> {
    let mut sums = vec![0.0f32; width];
    for row in values.chunks_exact(width) {
        sums.iter_mut().zip(row).for_each(|(s, v)| *s += v);
    }
    sums
}

impl HeadWeights {
    /// W1's two feedback columns (the weights of y_{s-1}), each contiguous.
    fn feedback_columns(&self) -> (Vec<f32>, Vec<f32>) {
        let zd = self.latent;
        (0..self.width)
            .map(|j| (self.w1[j * (zd + 2) + zd], self.w1[j * (zd + 2) + zd + 1]))
            .unzip()
    }

    /// Runs L and R over the LSTM's top states `h` [S, B, H]: predictions [S, B, 2] in
    /// physical units, and the tape.
    pub fn forward(&self, h: Vec<f32>, steps: usize, batch: usize) -> (Vec<f32>, HeadTape) {
        let (hd, zd, rd) = (self.hidden, self.latent, self.width);
        let rows = steps * batch;
        let mut z = vec![0.0f32; rows * zd];
        let latent_t = PackedB::new(hd, zd, &self.latent_w, (1, hd));
        gemm_packed_in_parts(rows, &h, (hd, 1), &latent_t, 0.0, &mut z);
        add_rows(&mut z, &self.latent_b);
        // The latent part of R's first layer for every state at once.
        let mut a = vec![0.0f32; rows * rd];
        let w1_latent_t = PackedB::new(zd, rd, &self.w1, (1, zd + 2));
        gemm_packed_in_parts(rows, &z, (zd, 1), &w1_latent_t, 0.0, &mut a);
        add_rows(&mut a, &self.b1);
        let (wy0, wy1) = self.feedback_columns();
        let mut r = vec![0.0f32; rows * rd];
        let mut y = vec![0.0f32; rows * 2];
        let mut tanh_u1 = vec![0.0f32; if self.polar { rows } else { 0 }];
        let mut out = vec![0.0f32; rows * 2];
        for s in 0..steps {
            for q in 0..batch {
                let row = s * batch + q;
                let pre = &mut a[row * rd..(row + 1) * rd];
                if self.feedback && s > 0 {
                    let prev = (row - batch) * 2;
                    let (y0, y1) = (y[prev], y[prev + 1]);
                    for ((v, w0), w1) in pre.iter_mut().zip(&wy0).zip(&wy1) {
                        *v += y0 * w0 + y1 * w1;
                    }
                }
                let act = &mut r[row * rd..(row + 1) * rd];
                for (o, v) in act.iter_mut().zip(pre.iter()) {
                    *o = if *v <= 0.0 { 0.0 } else { *v };
                }
                let mut u = [self.b2[0], self.b2[1]];
                for (k, uk) in u.iter_mut().enumerate() {
                    *uk += act
                        .iter()
                        .zip(&self.w2[k * rd..(k + 1) * rd])
                        .map(|(x, w)| x * w)
                        .sum::<f32>();
                }
                let units = if self.polar {
                    let t = (self.polar_gain * u[1]).tanh();
                    tanh_u1[row] = t;
                    [u[0], std::f32::consts::PI * t / self.scale[1]]
                } else {
                    u
                };
                y[row * 2] = units[0];
                y[row * 2 + 1] = units[1];
                out[row * 2] = units[0] * self.scale[0];
                out[row * 2 + 1] = units[1] * self.scale[1];
            }
        }
        (
            out,
            HeadTape {
                steps,
                batch,
                h,
                z,
                a,
                r,
                y,
                tanh_u1,
            },
        )
    }

    /// R's backward pass along the states (last to first) of the batch rows `range`: writes
    /// dL/da for them into `d_a` (one slice of the part's rows per state) and returns their
    /// sums of the output layer's and the feedback columns' gradients.
    fn backprop_part(
        &self,
        tape: &HeadTape,
        d_out: &[f32],
        range: std::ops::Range<usize>,
        mut d_a: Vec<&mut [f32]>,
        (wy0, wy1): &(Vec<f32>, Vec<f32>),
    ) -> PartSums {
        let rd = self.width;
        let batch = tape.batch;
        let mut sums = PartSums::zeros(rd);
        // dL/d(units) reaching step s from step s + 1 through the feedback.
        let mut carried = vec![0.0f32; range.len() * 2];
        for s in (0..tape.steps).rev() {
            for (local, q) in range.clone().enumerate() {
                let row = s * batch + q;
                let mut du = [
                    d_out[row * 2] * self.scale[0] + carried[local * 2],
                    d_out[row * 2 + 1] * self.scale[1] + carried[local * 2 + 1],
                ];
                if self.polar {
                    let t = tape.tanh_u1[row];
                    du[1] *= std::f32::consts::PI * (1.0 - t * t) * self.polar_gain / self.scale[1];
                }
                sums.b2[0] += du[0];
                sums.b2[1] += du[1];
                let act = &tape.r[row * rd..(row + 1) * rd];
                let pre = &tape.a[row * rd..(row + 1) * rd];
                let da = &mut d_a[s][local * rd..(local + 1) * rd];
                for j in 0..rd {
                    sums.w2[j] += du[0] * act[j];
                    sums.w2[rd + j] += du[1] * act[j];
                    let dr = du[0] * self.w2[j] + du[1] * self.w2[rd + j];
                    da[j] = if pre[j] <= 0.0 { 0.0 } else { dr };
                }
                let mut next = [0.0f32; 2];
                if self.feedback && s > 0 {
                    let prev = (row - batch) * 2;
                    let (y0, y1) = (tape.y[prev], tape.y[prev + 1]);
                    for j in 0..rd {
                        sums.d_wy0[j] += da[j] * y0;
                        sums.d_wy1[j] += da[j] * y1;
                        next[0] += da[j] * wy0[j];
                        next[1] += da[j] * wy1[j];
                    }
                }
                carried[local * 2..local * 2 + 2].copy_from_slice(&next);
            }
        }
        sums
    }

    /// Given dL/d(prediction) [S, B, 2], returns dL/dh [S, B, H] and the parameter gradients.
    pub fn backward(&self, tape: &HeadTape, d_out: &[f32]) -> (Vec<f32>, HeadGrads) {
        self.backward_with_latent(tape, d_out, None)
    }

    /// [`HeadWeights::backward`] with a loss term on the latents too: `d_latent` [S, B, Z] is
    /// added to what reaches them from the regressor (an adaptation objective's gradient).
    pub fn backward_with_latent(
        &self,
        tape: &HeadTape,
        d_out: &[f32],
        d_latent: Option<&[f32]>,
    ) -> (Vec<f32>, HeadGrads) {
        let (hd, zd, rd) = (self.hidden, self.latent, self.width);
        let (steps, batch) = (tape.steps, tape.batch);
        let rows = steps * batch;
        let mut d_a = vec![0.0f32; rows * rd];
        let mut w1 = vec![0.0f32; rd * (zd + 2)];
        // R's gradients along each sequence's states in batch parts side by side (the feedback
        // never crosses sequences); the parts' sums added in part order, so that the bits
        // depend on the fixed part count only.
        let ranges = host_parts::split(batch, PARTS);
        let feedback = self.feedback_columns();
        let tasks: Vec<_> = ranges
            .iter()
            .cloned()
            .zip(rows_by_part(&mut d_a, batch, rd, &ranges))
            .collect();
        let mut sums = host_parts::run_each(tasks, |(range, d_a)| {
            self.backprop_part(tape, d_out, range, d_a, &feedback)
        })
        .into_iter();
        // No part for an empty batch: every sum is zero.
        let mut total = sums.next().unwrap_or_else(|| PartSums::zeros(rd));
        for part in sums {
            total.add(&part);
        }
        let PartSums {
            w2,
            b2,
            d_wy0,
            d_wy1,
        } = total;
        // The latent columns of W1 and everything before R, over all states at once.
        let mut d_wz = vec![0.0f32; rd * zd];
        gemm_in_parts(
            rd,
            rows,
            zd,
            &d_a,
            (1, rd),
            &tape.z,
            (zd, 1),
            0.0,
            &mut d_wz,
        );
        for j in 0..rd {
            let row = &mut w1[j * (zd + 2)..(j + 1) * (zd + 2)];
            row[..zd].copy_from_slice(&d_wz[j * zd..(j + 1) * zd]);
            row[zd] = d_wy0[j];
            row[zd + 1] = d_wy1[j];
        }
        let b1 = column_sums(&d_a, rd);
        let mut d_z = vec![0.0f32; rows * zd];
        gemm_in_parts(
            rows,
            rd,
            zd,
            &d_a,
            (rd, 1),
            &self.w1,
            (zd + 2, 1),
            0.0,
            &mut d_z,
        );
        if let Some(extra) = d_latent {
            d_z.iter_mut().zip(extra).for_each(|(d, e)| *d += e);
        }
        let mut latent_w = vec![0.0f32; zd * hd];
        gemm_in_parts(
            zd,
            rows,
            hd,
            &d_z,
            (1, zd),
            &tape.h,
            (hd, 1),
            0.0,
            &mut latent_w,
        );
        let latent_b = column_sums(&d_z, zd);
        let mut d_h = vec![0.0f32; rows * hd];
        gemm_in_parts(
            rows,
            zd,
            hd,
            &d_z,
            (zd, 1),
            &self.latent_w,
            (hd, 1),
            0.0,
            &mut d_h,
        );
        (
            d_h,
            HeadGrads {
                latent_w,
                latent_b,
                w1,
                b1,
                w2,
                b2: b2.to_vec(),
            },
        )
    }
}

/// Batch parts of the regressor's backward pass: fixed, as their sums' order sets the bits.
const PARTS: usize = 2;

/// One batch part's sums of R's output-layer gradients (W2 [2, R], b2) and of W1's two
/// feedback columns' gradients.
struct PartSums {
    w2: Vec<f32>,
    b2: [f32; 2],
    d_wy0: Vec<f32>,
    d_wy1: Vec<f32>,
}

impl PartSums {
    fn zeros(width: usize) -> PartSums {
        PartSums {
            w2: vec![0.0; 2 * width],
            b2: [0.0; 2],
            d_wy0: vec![0.0; width],
            d_wy1: vec![0.0; width],
        }
    }

    fn add(&mut self, other: &PartSums) {
        let pairs = [
            (&mut self.w2, &other.w2),
            (&mut self.d_wy0, &other.d_wy0),
            (&mut self.d_wy1, &other.d_wy1),
        ];
        for (sum, part) in pairs {
            sum.iter_mut().zip(part).for_each(|(s, p)| *s += p);
        }
        self.b2[0] += other.b2[0];
        self.b2[1] += other.b2[1];
    }
}

/// `values` [S, B, width] cut into each part's rows of every state: `[part][state]` (none for
/// an empty batch, which has no part).
fn rows_by_part<'a>(
    values: &'a mut [f32],
    batch: usize,
    width: usize,
    ranges: &[std::ops::Range<usize>],
) -> Vec<Vec<&'a mut [f32]>> {
    let mut parts: Vec<Vec<&'a mut [f32]>> = ranges.iter().map(|_| Vec::new()).collect();
    if batch * width == 0 {
        return parts;
    }
    for mut state in values.chunks_exact_mut(batch * width) {
        for (part, range) in parts.iter_mut().zip(ranges) {
            let (rows, rest) = std::mem::take(&mut state).split_at_mut(range.len() * width);
            part.push(rows);
            state = rest;
        }
    }
    parts
}

/// The scaled MSE of predictions against targets (both [S, B, 2]) and its gradient.
pub fn scaled_mse(prediction: &[f32], target: &[f32], scale: [f32; 2]) -> (f64, Vec<f32>) {
    let n = prediction.len() as f64;
    let mut loss = 0.0f64;
    let mut grad = vec![0.0f32; prediction.len()];
    for i in 0..prediction.len() {
        let sigma = scale[i % 2];
        let e = (prediction[i] - target[i]) / sigma;
        loss += (e as f64) * (e as f64);
        grad[i] = (2.0 * e as f64 / (sigma as f64 * n)) as f32;
    }
    (loss / n, grad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn random(n: usize, rng: &mut SplitMix64) -> Vec<f32> {
        (0..n).map(|_| rng.uniform() as f32 - 0.5).collect()
    }

    fn head(polar: bool, rng: &mut SplitMix64) -> HeadWeights {
        let (hidden, latent, width) = (12, 6, 10);
        HeadWeights {
            hidden,
            latent,
            width,
            polar,
            polar_gain: 0.7,
            feedback: true,
            scale: [0.05, 0.02],
            latent_w: random(latent * hidden, rng),
            latent_b: random(latent, rng),
            w1: random(width * (latent + 2), rng),
            b1: random(width, rng),
            w2: random(2 * width, rng),
            b2: random(2, rng),
        }
    }

    /// The feedback never crosses sequences: a batch's predictions are, bit for bit, those of
    /// each sequence run alone.
    #[test]
    fn a_batch_predicts_the_bits_of_each_sequence_alone() {
        let mut rng = SplitMix64::new(7);
        for polar in [false, true] {
            let head = head(polar, &mut rng);
            let (steps, batch) = (9, 5);
            let h = random(steps * batch * head.hidden, &mut rng);
            let (together, tape) = head.forward(h.clone(), steps, batch);
            for q in 0..batch {
                let alone: Vec<f32> = (0..steps)
                    .flat_map(|s| {
                        let at = (s * batch + q) * head.hidden;
                        h[at..at + head.hidden].to_vec()
                    })
                    .collect();
                let (prediction, alone_tape) = head.forward(alone, steps, 1);
                for s in 0..steps {
                    let row = s * batch + q;
                    assert_eq!(
                        together[row * 2..row * 2 + 2]
                            .iter()
                            .map(|v| v.to_bits())
                            .collect::<Vec<_>>(),
                        prediction[s * 2..s * 2 + 2]
                            .iter()
                            .map(|v| v.to_bits())
                            .collect::<Vec<_>>(),
                        "polar {polar}, sequence {q}, state {s}"
                    );
                    let w = head.width;
                    assert_eq!(
                        tape.r[row * w..(row + 1) * w],
                        alone_tape.r[s * w..(s + 1) * w]
                    );
                    if polar {
                        assert_eq!(tape.tanh_u1[row].to_bits(), alone_tape.tanh_u1[s].to_bits());
                    }
                }
            }
        }
    }

    /// An empty batch (no sequence in any part) gives empty predictions and zero gradients.
    #[test]
    fn an_empty_batch_predicts_nothing_and_moves_no_weight() {
        let mut rng = SplitMix64::new(9);
        let head = head(true, &mut rng);
        let (prediction, tape) = head.forward(Vec::new(), 4, 0);
        assert!(prediction.is_empty());
        let (d_h, grads) = head.backward(&tape, &[]);
        assert!(d_h.is_empty());
        assert!(grads
            .w2
            .iter()
            .chain(&grads.b2)
            .chain(&grads.w1)
            .all(|v| *v == 0.0));
    }
}
