//! The statistics that stages record and reports show: quantiles of samples, rank correlations
//! of metric values, and a metric over the seeds of a group with its Student's t interval. A
//! crate below both so that each has one home.
//!
//! **Invariant:** pure functions of numbers; no I/O, no knowledge of stages, stores or reports.

mod quantile;
mod rank;
mod seeds;

pub use quantile::{interpolate_quantile, quantile_sorted, quantile_unsorted};
pub use rank::{average_ranks, spearman};
pub use seeds::{student_t_975, SeedStatistics};
