//! Statistics over the seeds of a group: what every cell of a report holds.

use serde::Serialize;

/// A metric over the seeds of one group.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SeedStatistics {
    /// Seeds whose value is in the statistics.
    pub n: usize,
    /// Seeds the group declares; `n < n_seeds` is an incomplete group.
    pub n_seeds: usize,
    pub complete: bool,
    pub mean: f64,
    /// Sample standard deviation; None below two seeds.
    pub std: Option<f64>,
    /// Half-width of the 95% confidence interval of the mean, Student's t over seeds
    /// (`t(0.975, n-1) * std / sqrt(n)`); None below two seeds.
    pub ci95: Option<f64>,
    pub min: f64,
    pub max: f64,
}

impl SeedStatistics {
    pub fn of(values: &[f64], n_seeds: usize) -> SeedStatistics {
        let n = values.len();
        let mean = values.iter().sum::<f64>() / n as f64;
        let std = (n > 1).then(|| {
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        });
        SeedStatistics {
            n,
            n_seeds,
            complete: n >= n_seeds,
            mean,
            std,
            ci95: std.map(|s| student_t_975(n - 1) * s / (n as f64).sqrt()),
            min: values.iter().copied().fold(f64::INFINITY, f64::min),
            max: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// The 97.5% quantile of Student's t with `df` degrees of freedom (two-sided 95%): exact to
/// three decimals from the table up to 30, then the Cornish-Fisher expansion around the normal.
pub fn student_t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    if (1..=30).contains(&df) {
        return TABLE[df - 1];
    }
    let z: f64 = 1.959_964;
    let d = df.max(1) as f64;
    z + (z.powi(3) + z) / (4.0 * d)
        + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * d * d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_is_student_t_over_seeds() {
        // scipy.stats.t.ppf(0.975, 7) * std / sqrt(8) for 1..=8: std 2.449490, t 2.364624.
        let values: Vec<f64> = (1..=8).map(f64::from).collect();
        let s = SeedStatistics::of(&values, 8);
        assert_eq!(s.mean, 4.5);
        assert!((s.std.unwrap() - 2.449_490).abs() < 1e-6);
        assert!((s.ci95.unwrap() - 2.365 * 2.449_490 / 8f64.sqrt()).abs() < 1e-6);
        assert!(s.complete);
        let partial = SeedStatistics::of(&values[..5], 8);
        assert!(!partial.complete);
        assert_eq!(SeedStatistics::of(&[3.0], 1).ci95, None);
    }

    #[test]
    fn large_samples_approach_the_normal_quantile() {
        // scipy.stats.t.ppf(0.975, 40) = 2.021075, (120) = 1.979930
        assert!((student_t_975(40) - 2.021_075).abs() < 2e-4);
        assert!((student_t_975(120) - 1.979_930).abs() < 2e-4);
        assert!(student_t_975(30) > student_t_975(31));
    }
}
