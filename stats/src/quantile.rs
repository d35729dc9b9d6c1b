//! Quantiles of samples, as NumPy's default computes them.

/// The `q` quantile (0 to 1) of sorted values, interpolated linearly between order statistics
/// (NumPy's default, `method="linear"`), so that a report's pooled percentiles
/// match `evaluate`'s per node.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let position = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (below, above) = (position.floor() as usize, position.ceil() as usize);
    sorted[below] + (sorted[above] - sorted[below]) * (position - below as f64)
}

/// [`quantile_sorted`] of values in any order (NaN-free), found by selection instead of a full
/// sort; the values are reordered. The same two order statistics, so the same bits.
pub fn quantile_unsorted(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let position = q.clamp(0.0, 1.0) * (values.len() - 1) as f64;
    let (below, above) = (position.floor() as usize, position.ceil() as usize);
    let (_, &mut low, rest) = values.select_nth_unstable_by(below, f64::total_cmp);
    let high = if above == below {
        low
    } else {
        rest.iter().copied().fold(f64::INFINITY, f64::min)
    };
    low + (high - low) * (position - below as f64)
}

/// A quantile function given at increasing probabilities, read at `p` by linear interpolation
/// (held flat beyond its ends).
pub fn interpolate_quantile(probabilities: &[f64], values: &[f64], p: f64) -> f64 {
    let Some(&first) = probabilities.first() else {
        return f64::NAN;
    };
    if p <= first {
        return values[0];
    }
    let k = probabilities.partition_point(|&x| x < p);
    if k >= probabilities.len() {
        return values[values.len() - 1];
    }
    let (p0, p1) = (probabilities[k - 1], probabilities[k]);
    if p1 <= p0 {
        return values[k];
    }
    values[k - 1] + (values[k] - values[k - 1]) * (p - p0) / (p1 - p0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_between_order_statistics_as_numpy_does() {
        // numpy.quantile([1, 2, 3, 4], [0, 0.5, 0.9, 1]) = [1, 2.5, 3.7, 4]
        let sorted = [1.0, 2.0, 3.0, 4.0];
        for (q, expected) in [(0.0, 1.0), (0.5, 2.5), (0.9, 3.7), (1.0, 4.0)] {
            assert!(
                (quantile_sorted(&sorted, q) - expected).abs() < 1e-12,
                "{q}"
            );
        }
        assert!(quantile_sorted(&[], 0.5).is_nan());
        assert_eq!(
            interpolate_quantile(&[0.0, 0.5, 1.0], &[10.0, 20.0, 40.0], 0.75),
            30.0
        );
        assert_eq!(interpolate_quantile(&[0.1, 0.9], &[1.0, 2.0], 0.0), 1.0);
    }

    #[test]
    fn selection_gives_the_sorted_quantiles_bits() {
        let mut state = 12345u64;
        for n in [1usize, 2, 3, 10, 101, 1000] {
            let values: Vec<f64> = (0..n)
                .map(|i| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    // Repeated values too, as latencies and residuals have.
                    ((state >> 40) % 97) as f64 * 0.37 + (i % 3) as f64
                })
                .collect();
            let mut sorted = values.clone();
            sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
            for q in [0.0, 0.01, 0.5, 0.95, 0.99, 1.0] {
                let mut scratch = values.clone();
                assert_eq!(
                    quantile_unsorted(&mut scratch, q).to_bits(),
                    quantile_sorted(&sorted, q).to_bits(),
                    "{n} {q}"
                );
            }
        }
        assert!(quantile_unsorted(&mut [], 0.5).is_nan());
    }
}
