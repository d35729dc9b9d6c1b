//! `xslider sinkhorn X Y`: the entropic OT value, its linear part and the debiased Sinkhorn
//! divergence of two point clouds read from files, so that a user can check the module against
//! POT or geomloss on their own data.

use std::path::Path;

use anyhow::{bail, Context as _};
use serde_json::json;
use xslider_models::sinkhorn::{sinkhorn_divergence, Cloud, Gradient, SinkhornConfig, Transport};

/// Points of a file: one row a point, every column a coordinate. CSV may open with a header
/// line; Parquet takes its numeric columns (every column must be numeric).
pub fn read_points(path: &Path) -> anyhow::Result<(Vec<f64>, usize)> {
    let is_parquet = path.extension().is_some_and(|e| e == "parquet");
    if is_parquet {
        read_parquet_points(path)
    } else {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        read_csv_points(path, &text)
    }
}

fn read_csv_points(path: &Path, text: &str) -> anyhow::Result<(Vec<f64>, usize)> {
    let mut points = Vec::new();
    let mut dim = None;
    for (k, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let parsed: Vec<Result<f64, _>> = fields.iter().map(|f| f.parse::<f64>()).collect();
        if k == 0 && parsed.iter().any(|p| p.is_err()) {
            continue; // a header
        }
        if let Some(d) = dim {
            if fields.len() != d {
                bail!(
                    "{}:{}: {} values, but the first point has {d}",
                    path.display(),
                    k + 1,
                    fields.len()
                );
            }
        }
        dim = Some(fields.len());
        for (c, (field, value)) in fields.iter().zip(parsed).enumerate() {
            match value {
                Ok(v) if v.is_finite() => points.push(v),
                _ => bail!(
                    "{}:{}: column {}: `{field}` is not a finite number",
                    path.display(),
                    k + 1,
                    c + 1
                ),
            }
        }
    }
    match dim {
        Some(d) => Ok((points, d)),
        None => bail!(
            "{}: no points (one row a point, comma-separated)",
            path.display()
        ),
    }
}

fn read_parquet_points(path: &Path) -> anyhow::Result<(Vec<f64>, usize)> {
    let (schema, batches) = xslider_store::table::read_parquet(path)?;
    let dim = schema.fields().len();
    for field in schema.fields() {
        if !field.data_type().is_numeric() {
            bail!(
                "{}: column `{}` holds {}, not numbers (one row a point, every column a coordinate)",
                path.display(),
                field.name(),
                field.data_type()
            );
        }
    }
    let mut points = Vec::new();
    let mut row = 0;
    for batch in &batches {
        let mut columns = Vec::with_capacity(dim);
        for (c, column) in batch.columns().iter().enumerate() {
            match xslider_store::table::column_f64(column) {
                Some(values) => columns.push(values),
                None => bail!(
                    "{}: column `{}` holds {}, which is not read as numbers",
                    path.display(),
                    schema.field(c).name(),
                    column.data_type()
                ),
            }
        }
        for k in 0..batch.num_rows() {
            for (c, column) in columns.iter().enumerate() {
                let Some(value) = column[k].filter(|v| v.is_finite()) else {
                    bail!(
                        "{}: row {}, column `{}`: not a finite number",
                        path.display(),
                        row + k + 1,
                        schema.field(c).name()
                    );
                };
                points.push(value);
            }
        }
        row += batch.num_rows();
    }
    if points.is_empty() {
        bail!("{}: no points", path.display());
    }
    Ok((points, dim))
}

pub struct SinkhornArgs<'a> {
    pub x: &'a Path,
    pub y: &'a Path,
    pub epsilon: f64,
    pub relative: bool,
    pub debias: bool,
    pub max_iterations: usize,
    pub tolerance: f64,
    pub f32_costs: bool,
    pub scaling: Option<f64>,
    pub json: bool,
}

pub fn run(args: &SinkhornArgs<'_>) -> anyhow::Result<i32> {
    let (xs, dx) = read_points(args.x)?;
    let (ys, dy) = read_points(args.y)?;
    if dx != dy {
        bail!(
            "{} has {dx} coordinates per point, {} has {dy}",
            args.x.display(),
            args.y.display()
        );
    }
    let (x, y) = (Cloud::new(&xs, dx), Cloud::new(&ys, dy));
    let mean_cost = x.mean_squared_distance(&y);
    let epsilon = if args.relative {
        args.epsilon * mean_cost
    } else {
        args.epsilon
    };
    if !(epsilon > 0.0 && epsilon.is_finite()) {
        bail!("epsilon must be positive (it is {epsilon})");
    }
    let config = SinkhornConfig {
        epsilon,
        max_iterations: args.max_iterations,
        tolerance: args.tolerance,
        check_every: 10,
        scaling: args.scaling,
    };
    let started = std::time::Instant::now();
    let result = if args.debias {
        let d = if args.f32_costs {
            sinkhorn_divergence::<f32>(&x, &y, &config, Gradient::NotWanted)
        } else {
            sinkhorn_divergence::<f64>(&x, &y, &config, Gradient::NotWanted)
        };
        json!({
            "ot_value": d.cross_value,
            "linear_value": d.cross_linear,
            "divergence": d.value,
            "self_x_value": d.x_value,
            "self_y_value": d.y_value,
            "linear_combination": d.linear_combination,
            "convergence": { "cross": d.cross, "self_x": d.x_self, "self_y": d.y_self },
        })
    } else {
        let (value, linear, convergence) = if args.f32_costs {
            let t = Transport::<f32>::solve(&x, &y, &config);
            (t.value(), t.linear_value(), t.convergence)
        } else {
            let t = Transport::<f64>::solve(&x, &y, &config);
            (t.value(), t.linear_value(), t.convergence)
        };
        json!({ "ot_value": value, "linear_value": linear, "convergence": { "cross": convergence } })
    };
    let seconds = started.elapsed().as_secs_f64();
    let mut result = result;
    result["n"] = json!(x.len());
    result["m"] = json!(y.len());
    result["dim"] = json!(dx);
    result["epsilon"] = json!(epsilon);
    result["mean_cost"] = json!(mean_cost);
    result["cost_precision"] = json!(if args.f32_costs { "f32" } else { "f64" });
    result["seconds"] = json!(seconds);
    let converged = ["cross", "self_x", "self_y"]
        .iter()
        .filter_map(|k| result["convergence"][k]["converged"].as_bool())
        .all(|c| c);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        println!(
            "{} x {} points in {dx} dimensions, epsilon {epsilon} ({:.4} x the mean cost {mean_cost})",
            x.len(),
            y.len(),
            epsilon / mean_cost
        );
        println!("OT_eps (full entropic value)  {}", result["ot_value"]);
        println!("<P, C> (linear part)          {}", result["linear_value"]);
        if args.debias {
            println!("debiased Sinkhorn divergence  {}", result["divergence"]);
        }
        for (name, c) in result["convergence"].as_object().into_iter().flatten() {
            println!(
                "{name}: {} iterations, marginal error {}{}",
                c["iterations"],
                c["marginal_error"],
                if c["converged"].as_bool() == Some(true) {
                    ""
                } else {
                    " (not converged: raise --max-iterations or epsilon)"
                }
            );
        }
    }
    Ok(if converged { 0 } else { 3 })
}
