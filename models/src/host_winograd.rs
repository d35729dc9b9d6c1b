//! A 3-tap correlation over the rows of a padded buffer by Winograd's minimal filtering
//! F(4, 3): four output rows from six input rows with six products of C channels instead of
//! twelve, and the taps' gradient summed in the same tiles. Used by g_loc's wide layers: the
//! forward, the transposed convolution of the backward and the weight gradient.
//!
//! Why: g_loc's second layer is 36-39% of a training step's products and they already run near
//! the core's FMA peak, so only fewer multiplications make it faster. Per tile of four rows the
//! inputs are transformed (B^T d, adds and small multiples), the six transformed rows meet the
//! six transformed taps (G g) in six products [tiles, C] by [C, O], and the outputs come back
//! as A^T m. The tiles go a chunk at a time, so that the transformed rows stay in L2 between
//! the passes. Lavin and Gray's matrices, with the points 0, 1, -1, 2, -2 and infinity; in f32
//! the result differs from the direct sum by a few units in the 6th significant digit (tested
//! against the direct product).
//!
//! On the AMD EPYC (Zen 3, AVX2), one thread, `xslider bench model --product-rates`: the
//! canonical training step's products fell from 265 to 214 MFLOP a sequence, g_loc's phases
//! from 50 to 37 ms and the step from 118 to 104 ms (docs/benchmarks.md).

use std::cell::RefCell;

use crate::host_gemm::{gemm, gemm_packed, multiversioned, PackedB};
use crate::host_parts::with_reused;

/// Rows of output per tile (the shortest window it takes), and of input.
pub const OUT_ROWS: usize = 4;
const IN_ROWS: usize = OUT_ROWS + 2;

/// Tiles per chunk: the chunk's transformed inputs and products (6 x 120 rows of 64 channels
/// each, 360 KiB together) stay in L2 from one pass to the next. Timed on one block of g_loc's
/// second layer, chunks of 60 tiles ran 5% slower, of 40 a fifth slower (more, shorter
/// products), and all of a block's tiles at once as fast as 120.
const CHUNK: usize = 120;

/// The filter transform G: row i of the transformed taps is sum_j G[i][j] tap_j.
const G: [[f64; 3]; IN_ROWS] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Layers narrower than this run the direct product: the six products' k is the input's
/// channels. g_loc's first layer (9 channels) gained nothing in tiles: with this at 8, one
/// thread inferred 867-897 sequences/s against 906-936 and g_loc's forward took as long (two
/// alternating pairs on the EPYC).
pub const MIN_CHANNELS: usize = 32;

/// A 3-tap correlation's taps in the transformed domain.
pub struct Winograd43 {
    channels: usize,
    outputs: usize,
    /// The six transformed taps [C, O], each a product's B, packed once for the products of
    /// every chunk (in place, each product would copy its B into an aligned panel again).
    taps: Vec<PackedB>,
}

thread_local! {
    /// Each thread's transformed inputs and products of a chunk, kept from call to call.
    static SCRATCH: RefCell<crate::host_gemm::AlignedFloats> = RefCell::default();
}

impl Winograd43 {
    /// From the correlation's [3 C, O] matrix (row j C + c holds tap j of channel c), as the
    /// direct product reads it. The transform is summed in f64 and rounded once.
    pub fn new(matrix: &[f32], channels: usize, outputs: usize) -> Winograd43 {
        let per_tap = channels * outputs;
        assert_eq!(matrix.len(), 3 * per_tap, "a 3-tap matrix is [3 C, O]");
        let taps = G
            .iter()
            .map(|row| {
                let tap: Vec<f32> = (0..per_tap)
                    .map(|x| {
                        let sum: f64 = (0..3)
                            .map(|j| row[j] * f64::from(matrix[j * per_tap + x]))
                            .sum();
                        sum as f32
                    })
                    .collect();
                PackedB::new(channels, outputs, &tap, (outputs, 1))
            })
            .collect();
        Winograd43 {
            channels,
            outputs,
            taps,
        }
    }

    /// What the direct product writes on the valid rows of padded windows (`windows` of `w`
    /// rows, each followed by one zero row, one zero row before the first): `out` row r =
    /// sum over j of `input` row r - 1 + j times tap j, for every valid row r. Rows of padding
    /// in `out` are left as they are. `w` must be at least 4.
    ///
    /// Each window's rows are covered by its own tiles, the last moved back to end at its last
    /// row (for 14 rows: outputs 0-3, 4-7, 8-11 and 10-13), so that no tile reads another
    /// window's rows: a window's outputs are the same bits whatever lies beside it, as they are
    /// with the direct product, and a NaN in one window stays there.
    pub fn correlate(&self, input: &[f32], windows: usize, w: usize, out: &mut [f32]) {
        let (c, o) = (self.channels, self.outputs);
        in_chunks(
            input,
            Tiles::new(windows, w),
            (c, o),
            |tiles, first, n, v, m| {
                for ((v, m), taps) in six(v, n * c)
                    .into_iter()
                    .zip(six_mut(m, n * o))
                    .zip(&self.taps)
                {
                    gemm_packed(n, v, (c, 1), taps, 0.0, m);
                }
                transform_outputs(m, tiles, first, n, o, out);
            },
        );
    }
}

/// For each chunk of tiles, its inputs transformed (six [n, c] matrices) and room for six
/// [n, o] more: `work(tiles, first tile, n, transformed, room)`, in each thread's scratch.
fn in_chunks(
    input: &[f32],
    tiles: Tiles,
    (c, o): (usize, usize),
    mut work: impl FnMut(Tiles, usize, usize, &[f32], &mut [f32]),
) {
    with_reused(&SCRATCH, |scratch| {
        scratch.grow_to(IN_ROWS * CHUNK.min(tiles.count()) * (c + o));
        let scratch = scratch.as_mut_slice();
        for first in (0..tiles.count()).step_by(CHUNK) {
            let n = CHUNK.min(tiles.count() - first);
            let (v, rest) = scratch.split_at_mut(IN_ROWS * n * c);
            transform_inputs(input, tiles, first, n, c, v);
            work(tiles, first, n, v, &mut rest[..IN_ROWS * n * o]);
        }
    });
}

/// A 3-tap correlation's weight gradient summed in Winograd's domain: for each tile, the
/// transformed inputs (B^T d, as the forward has them) by the transformed output gradients
/// (A dy), six products [C, tiles] by [tiles, O] in all, brought back to the taps' [3 C, O] by
/// G^T once the sums are done. The rows that a window's moved-back last tile shares with the
/// tile before count once: that tile takes only its new rows' gradients.
pub struct WinogradGradient {
    channels: usize,
    outputs: usize,
    /// [6][C, O].
    sums: Vec<f32>,
}

impl WinogradGradient {
    pub fn new(channels: usize, outputs: usize) -> WinogradGradient {
        WinogradGradient {
            channels,
            outputs,
            sums: vec![0.0; IN_ROWS * channels * outputs],
        }
    }

    /// Adds sum over the valid rows r of `input` rows r - 1..r + 2 (the taps' rows) times
    /// `d_out` row r, for padded windows laid out as [`Winograd43::correlate`] takes them.
    pub fn add(&mut self, input: &[f32], d_out: &[f32], windows: usize, w: usize) {
        let (c, o) = (self.channels, self.outputs);
        let sums = &mut self.sums;
        in_chunks(
            input,
            Tiles::new(windows, w),
            (c, o),
            |tiles, first, n, v, z| {
                transform_gradients(d_out, tiles, first, n, o, z);
                for ((v, z), sum) in six(v, n * c)
                    .into_iter()
                    .zip(six(z, n * o))
                    .zip(six_mut(sums, c * o))
                {
                    gemm(c, n, o, v, (1, c), z, (o, 1), 1.0, sum);
                }
            },
        );
    }

    /// Adds the sums as the gradient of the [3 C, O] matrix (row j C + c: tap j of channel
    /// c), summed in f64 and rounded once.
    pub fn add_to(&self, d_matrix: &mut [f32]) {
        let per_tap = self.channels * self.outputs;
        assert_eq!(d_matrix.len(), 3 * per_tap, "a 3-tap matrix is [3 C, O]");
        for (j, d_tap) in d_matrix.chunks_exact_mut(per_tap).enumerate() {
            for (x, d) in d_tap.iter_mut().enumerate() {
                let sum: f64 = (0..IN_ROWS)
                    .map(|i| G[i][j] * f64::from(self.sums[i * per_tap + x]))
                    .sum();
                *d += sum as f32;
            }
        }
    }
}

/// Where the tiles of a run of padded windows lie.
#[derive(Clone, Copy, Debug)]
struct Tiles {
    windows: usize,
    w: usize,
    per_window: usize,
}

impl Tiles {
    fn new(windows: usize, w: usize) -> Tiles {
        assert!(w >= OUT_ROWS, "a window of {w} rows is shorter than a tile");
        Tiles {
            windows,
            w,
            per_window: w.div_ceil(OUT_ROWS),
        }
    }

    fn count(self) -> usize {
        self.windows * self.per_window
    }

    /// The first input row of tile t; its first output row is the next.
    fn first_row(self, t: usize) -> usize {
        let (q, k) = (t / self.per_window, t % self.per_window);
        q * (self.w + 1) + (k * OUT_ROWS).min(self.w - OUT_ROWS)
    }

    /// Of tile t's output rows, how many the tile before in its window also covers.
    fn shared_rows(self, t: usize) -> usize {
        if t % self.per_window + 1 == self.per_window {
            self.per_window * OUT_ROWS - self.w
        } else {
            0
        }
    }
}

/// `values` cut into six consecutive slices of `len`: a transform's six matrices.
#[inline(always)]
fn six(values: &[f32], len: usize) -> [&[f32]; 6] {
    let mut parts = values.chunks_exact(len);
    std::array::from_fn(|_| parts.next().expect("six matrices"))
}

/// [`six`] for writing.
#[inline(always)]
fn six_mut(values: &mut [f32], len: usize) -> [&mut [f32]; 6] {
    let mut parts = values.chunks_exact_mut(len);
    std::array::from_fn(|_| parts.next().expect("six matrices"))
}

multiversioned! {
    /// B^T d for tiles `first..first + n`, into `v` as six [n, c] matrices.
    fn transform_inputs(input: &[f32], tiles: Tiles, first: usize, n: usize, c: usize, v: &mut [f32]) {
        let [v0, v1, v2, v3, v4, v5] = six_mut(v, n * c);
        for t in 0..n {
            let at = tiles.first_row(first + t) * c;
            let d = &input[at..at + IN_ROWS * c];
            let (d0, d1, d2) = (&d[..c], &d[c..2 * c], &d[2 * c..3 * c]);
            let (d3, d4, d5) = (&d[3 * c..4 * c], &d[4 * c..5 * c], &d[5 * c..6 * c]);
            let row = t * c..(t + 1) * c;
            let (v0, v1, v2) = (&mut v0[row.clone()], &mut v1[row.clone()], &mut v2[row.clone()]);
            let (v3, v4, v5) = (&mut v3[row.clone()], &mut v4[row.clone()], &mut v5[row]);
            for x in 0..c {
                let a = d4[x] - 4.0 * d2[x];
                let b = d3[x] - 4.0 * d1[x];
                let e = d4[x] - d2[x];
                let f = 2.0 * (d3[x] - d1[x]);
                v0[x] = 4.0 * d0[x] - 5.0 * d2[x] + d4[x];
                v1[x] = a + b;
                v2[x] = a - b;
                v3[x] = e + f;
                v4[x] = e - f;
                v5[x] = 4.0 * d1[x] - 5.0 * d3[x] + d5[x];
            }
        }
    }
}

multiversioned! {
    /// A dy for tiles `first..first + n` (each tile's output gradients, those of rows it shares
    /// with the tile before taken as zeros), into `z` as six [n, o] matrices.
    fn transform_gradients(d_out: &[f32], tiles: Tiles, first: usize, n: usize, o: usize, z: &mut [f32]) {
        let zeros = vec![0.0f32; o];
        let [z0, z1, z2, z3, z4, z5] = six_mut(z, n * o);
        for t in 0..n {
            let at = (tiles.first_row(first + t) + 1) * o;
            let shared = tiles.shared_rows(first + t);
            let dy = |r: usize| if r < shared { &zeros[..] } else { &d_out[at + r * o..at + (r + 1) * o] };
            let (y0, y1, y2, y3) = (dy(0), dy(1), dy(2), dy(3));
            let row = t * o..(t + 1) * o;
            let (z0, z1, z2) = (&mut z0[row.clone()], &mut z1[row.clone()], &mut z2[row.clone()]);
            let (z3, z4, z5) = (&mut z3[row.clone()], &mut z4[row.clone()], &mut z5[row]);
            for x in 0..o {
                let even = y0[x] + y2[x];
                let odd = y1[x] + y3[x];
                let even4 = y0[x] + 4.0 * y2[x];
                let odd8 = 2.0 * y1[x] + 8.0 * y3[x];
                z0[x] = y0[x];
                z1[x] = even + odd;
                z2[x] = even - odd;
                z3[x] = even4 + odd8;
                z4[x] = even4 - odd8;
                z5[x] = y3[x];
            }
        }
    }
}

multiversioned! {
    /// A^T m for tiles `first..first + n` of six [n, o] products in `m`, into their rows of
    /// `out`.
    fn transform_outputs(m: &[f32], tiles: Tiles, first: usize, n: usize, o: usize, out: &mut [f32]) {
        let [m0, m1, m2, m3, m4, m5] = six(m, n * o);
        for t in 0..n {
            let row = t * o..(t + 1) * o;
            let (m0, m1, m2) = (&m0[row.clone()], &m1[row.clone()], &m2[row.clone()]);
            let (m3, m4, m5) = (&m3[row.clone()], &m4[row.clone()], &m5[row]);
            let at = (tiles.first_row(first + t) + 1) * o;
            let y = &mut out[at..at + OUT_ROWS * o];
            let (y0, rest) = y.split_at_mut(o);
            let (y1, rest) = rest.split_at_mut(o);
            let (y2, y3) = rest.split_at_mut(o);
            for x in 0..o {
                let p = m1[x] + m2[x];
                let q = m1[x] - m2[x];
                let r = m3[x] + m4[x];
                let s = m3[x] - m4[x];
                y0[x] = m0[x] + p + r;
                y1[x] = q + 2.0 * s;
                y2[x] = p + 4.0 * r;
                y3[x] = q + 8.0 * s + m5[x];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn random(n: usize, rng: &mut SplitMix64) -> Vec<f32> {
        (0..n).map(|_| (rng.uniform() * 2.0 - 1.0) as f32).collect()
    }

    /// Padded windows: a zero row before the first and after each.
    fn padded(windows: usize, w: usize, c: usize, rng: &mut SplitMix64) -> Vec<f32> {
        let mut values = vec![0.0f32; (1 + windows * (w + 1)) * c];
        for q in 0..windows {
            let at = (1 + q * (w + 1)) * c;
            values[at..at + w * c].copy_from_slice(&random(w * c, rng));
        }
        values
    }

    fn largest(values: &[f32]) -> f32 {
        values.iter().fold(0.0f32, |a, v| a.max(v.abs()))
    }

    /// Each of `got` within a few units in the 6th digit of `scale` of `want`'s.
    fn assert_near(got: &[f32], want: &[f32], scale: f32, what: &str) {
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 4e-6 * scale,
                "{what}, element {i}: {g} against {w}"
            );
        }
    }

    /// For windows of whole tiles and of each remainder, over several chunks, every valid row
    /// is the direct product's within a few units in the 6th digit of the largest; the padding
    /// rows are left alone.
    #[test]
    fn the_correlation_is_the_direct_products() {
        let mut rng = SplitMix64::new(11);
        let (c, o) = (40, 24);
        let matrix = random(3 * c * o, &mut rng);
        let winograd = Winograd43::new(&matrix, c, o);
        for (windows, w) in [
            (1, 4),
            (3, 5),
            (2, 6),
            (5, 7),
            (CHUNK / 2 + 9, 14),
            (CHUNK, 8),
        ] {
            let rows = 1 + windows * (w + 1);
            let input = padded(windows, w, c, &mut rng);
            let mut direct = vec![7.0f32; rows * o];
            gemm(
                rows - 2,
                3 * c,
                o,
                &input,
                (c, 1),
                &matrix,
                (o, 1),
                0.0,
                &mut direct[o..],
            );
            let mut fast = vec![7.0f32; rows * o];
            winograd.correlate(&input, windows, w, &mut fast);
            let scale = largest(&direct);
            for r in 0..rows {
                let (f, d) = (&fast[r * o..(r + 1) * o], &direct[r * o..(r + 1) * o]);
                if r % (w + 1) == 0 {
                    assert!(
                        f.iter().all(|&v| v == 7.0),
                        "{w}-row windows: padding row {r} written"
                    );
                    continue;
                }
                assert_near(f, d, scale, &format!("{w}-row windows, row {r}"));
            }
        }
    }

    /// The weight gradient summed in tiles (rows shared by a window's last two tiles among
    /// them) is the direct product's over the valid rows, added to what was there.
    #[test]
    fn the_weight_gradient_is_the_direct_products() {
        let mut rng = SplitMix64::new(13);
        let (c, o) = (36, 20);
        for (windows, w) in [(1, 4), (3, 5), (2, 6), (CHUNK / 2 + 9, 14), (CHUNK, 8)] {
            let rows = 1 + windows * (w + 1);
            let input = padded(windows, w, c, &mut rng);
            let d_out = padded(windows, w, o, &mut rng);
            let start = random(3 * c * o, &mut rng);
            let mut direct = start.clone();
            gemm(
                3 * c,
                rows - 2,
                o,
                &input,
                (1, c),
                &d_out[o..],
                (o, 1),
                1.0,
                &mut direct,
            );
            let mut sums = WinogradGradient::new(c, o);
            // In two calls, as the blocks of windows come.
            let half = windows / 2;
            let cut = (half * (w + 1)) * c;
            sums.add(&input[..cut + c], &d_out[..cut / c * o + o], half, w);
            sums.add(&input[cut..], &d_out[cut / c * o..], windows - half, w);
            let mut fast = start.clone();
            sums.add_to(&mut fast);
            let scale = largest(&direct);
            assert_near(&fast, &direct, scale, &format!("{w}-row windows"));
        }
    }

    /// A window's outputs are the same bits beside other windows as alone, and a NaN in one
    /// window reaches none of the others.
    #[test]
    fn a_window_is_the_same_bits_whatever_lies_beside_it() {
        let mut rng = SplitMix64::new(12);
        let (c, o, w, windows) = (33, 16, 14, 9);
        let winograd = Winograd43::new(&random(3 * c * o, &mut rng), c, o);
        let mut input = padded(windows, w, c, &mut rng);
        let stride = (w + 1) * c;
        input[(1 + 4 * (w + 1) + 13) * c + 2] = f32::NAN;
        let mut together = vec![0.0f32; (1 + windows * (w + 1)) * o];
        winograd.correlate(&input, windows, w, &mut together);
        for q in 0..windows {
            let mut alone_input = vec![0.0f32; (w + 2) * c];
            alone_input[c..(w + 1) * c]
                .copy_from_slice(&input[c + q * stride..c + q * stride + w * c]);
            let mut alone = vec![0.0f32; (w + 2) * o];
            winograd.correlate(&alone_input, 1, w, &mut alone);
            let at = (1 + q * (w + 1)) * o;
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&together[at..at + w * o]),
                bits(&alone[o..(w + 1) * o]),
                "window {q}"
            );
            let nans = together[at..at + w * o].iter().any(|v| v.is_nan());
            assert_eq!(nans, q == 4, "window {q}: NaN {nans}");
        }
    }
}
