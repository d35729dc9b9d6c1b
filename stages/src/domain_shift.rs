//! `domain-shift`: the paper's Wasserstein analysis. Per domain, the CDF of the raw
//! acceleration's L2 norm; between every two domains, the 1D Wasserstein distance of those
//! distributions, as `scipy.stats.wasserstein_distance` defines it (the area between the two
//! empirical CDFs).

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, Int64Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamValue, Stage, StageContext, StageError,
};

use crate::describe::quantile_sorted;
use crate::label::valid_column;
use crate::table::{numeric_column, read_table_columns, write_table};
use crate::StagesError;

pub struct DomainShift;

/// W1 between two empirical distributions: integral of |U(x) - V(x)| over x, with sorted inputs.
pub fn wasserstein_1d(u: &[f64], v: &[f64]) -> f64 {
    if u.is_empty() || v.is_empty() {
        return f64::NAN;
    }
    let (mut i, mut j) = (0usize, 0usize);
    let (nu, nv) = (u.len() as f64, v.len() as f64);
    let mut x = u[0].min(v[0]);
    let mut total = 0.0;
    while i < u.len() || j < v.len() {
        let next = match (u.get(i), v.get(j)) {
            (Some(a), Some(b)) => a.min(*b),
            (Some(a), None) => *a,
            (None, Some(b)) => *b,
            (None, None) => unreachable!(),
        };
        total += (i as f64 / nu - j as f64 / nv).abs() * (next - x);
        x = next;
        while i < u.len() && u[i] == x {
            i += 1;
        }
        while j < v.len() && v[j] == x {
            j += 1;
        }
    }
    total
}

impl Stage for DomainShift {
    fn kind(&self) -> &'static str {
        "domain-shift"
    }
    fn version(&self) -> u32 {
        1
    }
    fn doc(&self) -> &'static str {
        "Per domain the CDF of the raw acceleration's L2 norm, and the matrix of 1D Wasserstein distances between domains (scipy.stats.wasserstein_distance)."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::choice("imu", &["imu1", "imu2"], "whose acceleration").default_str("imu2"),
            ParamSpec::int(
                "cdf_points",
                "probability levels at which each CDF is tabulated",
            )
            .default_value(ParamValue::Int(201))
            .range(Some(2.0), Some(100000.0)),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "synced",
            arity: Arity::Many,
            doc: "`sync` nodes gathered over the domain axis",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![
            OutputSpec {
                name: "cdf",
                format: "parquet",
                doc: "domain, probability, acc_norm_ms2: each domain's quantile function",
            },
            OutputSpec {
                name: "wasserstein",
                format: "parquet",
                doc: "domain_a, domain_b, distance_ms2",
            },
        ]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let imu = ctx.string("imu")?.to_owned();
        let mut domains = Vec::new();
        for (i, input) in ctx.input("synced")?.iter().enumerate() {
            let domain = match input.axes.get("domain") {
                Some(ParamValue::Int(d)) => *d,
                _ => i as i64,
            };
            let wanted = [
                "valid".to_owned(),
                format!("{imu}_acc_x"),
                format!("{imu}_acc_y"),
                format!("{imu}_acc_z"),
            ];
            let wanted: Vec<&str> = wanted.iter().map(String::as_str).collect();
            let synced = read_table_columns(input.path("synced")?, &wanted)
                .map_err(StagesError::into_stage_error)?;
            let valid = valid_column(&synced).map_err(StagesError::into_stage_error)?;
            let c: Vec<Vec<f64>> = ["acc_x", "acc_y", "acc_z"]
                .iter()
                .map(|a| numeric_column(&synced, &format!("{imu}_{a}")))
                .collect::<Result<_, _>>()
                .map_err(StagesError::into_stage_error)?;
            let mut norms: Vec<f64> = (0..valid.len())
                .filter(|&k| valid[k])
                .map(|k| (c[0][k].powi(2) + c[1][k].powi(2) + c[2][k].powi(2)).sqrt())
                .collect();
            norms.sort_by(|a, b| a.partial_cmp(b).expect("valid samples are finite"));
            domains.push((domain, norms));
            ctx.check_cancelled()?;
        }
        let points = ctx.int("cdf_points")? as usize;
        let (mut d_col, mut p_col, mut v_col) = (Vec::new(), Vec::new(), Vec::new());
        for (d, norms) in &domains {
            for k in 0..points {
                let p = k as f64 / (points - 1) as f64;
                d_col.push(*d);
                p_col.push(p);
                v_col.push(quantile_sorted(norms, p));
            }
        }
        let cdf = RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("domain", DataType::Int64, false),
                Field::new("probability", DataType::Float64, false),
                Field::new("acc_norm_ms2", DataType::Float64, false),
            ])),
            vec![
                Arc::new(Int64Array::from(d_col)) as ArrayRef,
                Arc::new(Float64Array::from(p_col)),
                Arc::new(Float64Array::from(v_col)),
            ],
        )
        .map_err(StagesError::from)?;
        let (mut a_col, mut b_col, mut w_col) = (Vec::new(), Vec::new(), Vec::new());
        for (a, u) in &domains {
            for (b, v) in &domains {
                let w = wasserstein_1d(u, v);
                a_col.push(*a);
                b_col.push(*b);
                w_col.push(w);
                if b == &(a + 1) {
                    ctx.metric(&format!("w_{a}_{b}"), w);
                }
            }
        }
        let matrix = RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("domain_a", DataType::Int64, false),
                Field::new("domain_b", DataType::Int64, false),
                Field::new("distance_ms2", DataType::Float64, false),
            ])),
            vec![
                Arc::new(Int64Array::from(a_col)) as ArrayRef,
                Arc::new(Int64Array::from(b_col)),
                Arc::new(Float64Array::from(w_col)),
            ],
        )
        .map_err(StagesError::from)?;
        let path = ctx.create_output("cdf");
        write_table(&path, &cdf)?;
        let path = ctx.create_output("wasserstein");
        write_table(&path, &matrix)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::wasserstein_1d;

    #[test]
    fn matches_scipy_on_known_cases() {
        // scipy.stats.wasserstein_distance([0, 1, 3], [5, 6, 8]) == 5.0
        assert!((wasserstein_1d(&[0.0, 1.0, 3.0], &[5.0, 6.0, 8.0]) - 5.0).abs() < 1e-12);
        // ([0, 1], [0, 2]) == 0.5; ([0], [0, 1]) == 0.5; ([3.4, 3.9, 7.5, 7.8], [4.5, 1.4]) == 2.7
        assert!((wasserstein_1d(&[0.0, 1.0], &[0.0, 2.0]) - 0.5).abs() < 1e-12);
        assert!((wasserstein_1d(&[0.0], &[0.0, 1.0]) - 0.5).abs() < 1e-12);
        assert!((wasserstein_1d(&[3.4, 3.9, 7.5, 7.8], &[1.4, 4.5]) - 2.7).abs() < 1e-12);
        assert_eq!(wasserstein_1d(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
    }
}
