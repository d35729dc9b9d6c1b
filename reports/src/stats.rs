//! How reports print numbers; the statistics themselves are `xslider-stats`'.

pub use xslider_stats::{interpolate_quantile, quantile_sorted, student_t_975, SeedStatistics};

/// A number with four significant digits, as tables print it.
pub fn significant(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    if x.abs() < 1e-3 || x.abs() >= 1e7 {
        return format!("{x:.3e}");
    }
    let digits = (4 - x.abs().log10().floor() as i32 - 1).clamp(0, 10) as usize;
    format!("{x:.digits$}")
}

/// An axis tick: [`significant`] without trailing zeros (`1`, `0.25`, not `1.000`).
pub fn tick(x: f64) -> String {
    let text = significant(x);
    if text.contains('.') && !text.contains('e') {
        text.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        text
    }
}
