//! `latent-shift`: the paper's latent Wasserstein matrix (Fig. latent_wasserstein). Cell
//! (i, j) is the debiased Sinkhorn divergence between the latents of domain i's and of domain
//! j's test sequences, both under domain i's model: latents of different models share no
//! coordinates, so each row is one model's view. The raw counterpart is `domain-shift`.
//!
//! Points: the latents z = L(h) of every state of every test sequence, `points` of them per
//! domain taken evenly (every k-th state in sequence order). Epsilon is `epsilon_relative` times
//! the mean cross cost of each pair, so that cells of models whose latents have other scales
//! compare.
//!
//! Metrics: `latent_w.<i>_<j>` for every model domain i and data domain j != i, and
//! `latent_w.mean_adjacent`, `latent_w.mean_far` (|i - j| = 1 and >= 4).

use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{Float64Array, Int64Array};
use arrow_schema::{DataType, Field, Schema};
use xslider_models::sinkhorn::{sinkhorn_divergence, Cloud, Gradient, SinkhornConfig};
use xslider_pipeline::{Arity, InputSpec, OutputSpec, ParamSpec, Stage, StageContext, StageError};

use crate::domain::{all_whole, domain_column, domain_label, input_domain};
use crate::learn::{load_model, model_inputs, AnyModel};
use crate::table::write_table;
use crate::StagesError;

pub struct LatentShift;

/// Every `stride`-th of the latents [n * S, Z] (sequence major), at most `points`.
fn latents(
    model: &AnyModel,
    params: &xslider_models::Params,
    data: &xslider_models::data::SequenceSet,
    points: usize,
) -> Result<(Vec<f64>, usize), StageError> {
    let states = data.states;
    let total = data.len() * states;
    let stride = total.div_ceil(points.max(1)).max(1);
    let mut out = Vec::new();
    let mut width = 0;
    let all: Vec<usize> = (0..data.len()).collect();
    for (c, chunk) in all.chunks(64).enumerate() {
        let Some((latent, z)) = model.latents(params, data.input_batch(chunk, &params.device))
        else {
            return Err(StageError::bad_input(
                "latent-shift reads a model's latents; this model (RoNIN's) has none",
            ));
        };
        let b = chunk.len();
        width = z;
        // Time major: row s * b + q is state s of the chunk's sequence q.
        for q in 0..b {
            for s in 0..states {
                let global = (c * 64 + q) * states + s;
                if global.is_multiple_of(stride) {
                    let row = s * b + q;
                    out.extend(latent[row * z..(row + 1) * z].iter().map(|&v| f64::from(v)));
                }
            }
        }
    }
    Ok((out, width))
}

impl Stage for LatentShift {
    fn reads_axes(&self) -> &'static [&'static str] {
        // Which model is whose domain, and CIDA's index.
        &["domain"]
    }
    fn kind(&self) -> &'static str {
        "latent-shift"
    }
    fn version(&self) -> u32 {
        // 2: the tracker's g_loc runs its wide layers in Winograd's F(4, 3) tiles (other bits).
        2
    }
    fn doc(&self) -> &'static str {
        "The latent Wasserstein matrix: under each domain's tracker, the debiased Sinkhorn divergence between the latents of its own domain's test sequences and every other domain's."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::int("points", "latents per domain (evenly over its test states)")
                .default_int(512)
                .range(Some(2.0), Some(100_000.0)),
            ParamSpec::float(
                "epsilon_relative",
                "Sinkhorn's epsilon as a share of each pair's mean cross cost",
            )
            .default_float(0.05)
            .range(Some(1e-6), None),
            ParamSpec::int("max_iterations", "Sinkhorn iterations per problem at most")
                .default_int(1000)
                .range(Some(1.0), None),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![
            InputSpec {
                name: "models",
                arity: Arity::Many,
                doc: "`train-tracker` nodes gathered over `domain`, one per domain",
            },
            InputSpec {
                name: "segments",
                arity: Arity::Many,
                doc: "`segmentation` nodes gathered over `domain`, whose test splits are compared",
            },
        ]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "matrix",
            format: "parquet",
            doc: "model_domain, data_domain, divergence, epsilon, points",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let points = ctx.int("points")? as usize;
        let epsilon_relative = ctx.float("epsilon_relative")?;
        let max_iterations = ctx.int("max_iterations")? as usize;
        let device = xslider_models::Device::flex();
        let segments = by_domain(ctx.input("segments")?, |i| Ok(i.clone()))?;
        let models = by_domain(ctx.input("models")?, |i| Ok(i.path("model")?.to_owned()))?;
        // Adjacent and far by rank in the gathered order, which for the slider's consecutive
        // indices is |i - j| = 1 and >= 4.
        let rank = |d: f64| segments.iter().position(|(s, _)| *s == d).unwrap_or(0) as i64;
        let mut rows = MatrixRows::default();
        let (mut adjacent, mut far) = (Vec::new(), Vec::new());
        for (i, model_path) in &models {
            let (card, model, params) = load_model(model_path, &device)?;
            let clouds: Vec<(f64, Vec<f64>, usize)> = segments
                .iter()
                .map(|(j, segmentation)| {
                    let (_, data) = model_inputs(&card, segmentation, "test")?;
                    let (z, dim) = latents(&model, &params, &data, points)?;
                    Ok((*j, z, dim))
                })
                .collect::<Result<_, StageError>>()?;
            let Some((_, own, dim)) = clouds.iter().find(|(j, _, _)| j == i) else {
                return Err(StageError::bad_input(format!(
                    "no segmentation of domain {}, the domain of one of the models",
                    domain_label(*i)
                )));
            };
            for (j, other, _) in clouds.iter().filter(|(j, _, _)| j != i) {
                ctx.check_cancelled()?;
                let (x, y) = (Cloud::new(own, *dim), Cloud::new(other, *dim));
                let epsilon = epsilon_relative * x.mean_squared_distance(&y).max(1e-12);
                let config = SinkhornConfig {
                    epsilon,
                    max_iterations,
                    tolerance: 1e-6,
                    check_every: 10,
                    scaling: None,
                };
                let d = sinkhorn_divergence::<f32>(&x, &y, &config, Gradient::NotWanted);
                ctx.metric(
                    &format!("latent_w.{}_{}", domain_label(*i), domain_label(*j)),
                    d.value,
                );
                let apart = (rank(*i) - rank(*j)).abs();
                if apart == 1 {
                    adjacent.push(d.value);
                }
                if apart >= 4 {
                    far.push(d.value);
                }
                rows.push(*i, *j, d.value, epsilon, x.len().min(y.len()));
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        if !adjacent.is_empty() {
            ctx.metric("latent_w.mean_adjacent", mean(&adjacent));
        }
        if !far.is_empty() {
            ctx.metric("latent_w.mean_far", mean(&far));
        }
        // Both columns of one type: every model's domain is among the segmentations'.
        let whole = all_whole(&segments.iter().map(|(d, _)| *d).collect::<Vec<_>>());
        let path = ctx.create_output("matrix");
        write_table(&path, &rows.into_table(whole)?)?;
        Ok(())
    }
}

/// Each input with its domain, in the domains' order.
fn by_domain<T>(
    inputs: &[xslider_pipeline::InputArtifacts],
    value: impl Fn(&xslider_pipeline::InputArtifacts) -> Result<T, StageError>,
) -> Result<Vec<(f64, T)>, StageError> {
    let mut sorted = inputs
        .iter()
        .map(|i| Ok((input_domain(i)?, value(i)?)))
        .collect::<Result<Vec<_>, StageError>>()?;
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(sorted)
}

/// The matrix's rows as the divergences are computed: a column each.
#[derive(Default)]
struct MatrixRows {
    model_domain: Vec<f64>,
    data_domain: Vec<f64>,
    divergence: Vec<f64>,
    epsilon: Vec<f64>,
    points: Vec<i64>,
}

impl MatrixRows {
    fn push(&mut self, model: f64, data: f64, divergence: f64, epsilon: f64, points: usize) {
        self.model_domain.push(model);
        self.data_domain.push(data);
        self.divergence.push(divergence);
        self.epsilon.push(epsilon);
        self.points.push(points as i64);
    }

    /// The table, its domain columns integers where every domain is `whole`.
    fn into_table(self, whole: bool) -> Result<RecordBatch, StageError> {
        let (a_type, a_array) = domain_column(self.model_domain, whole);
        let (b_type, b_array) = domain_column(self.data_domain, whole);
        let table = RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("model_domain", a_type, false),
                Field::new("data_domain", b_type, false),
                Field::new("divergence", DataType::Float64, false),
                Field::new("epsilon", DataType::Float64, false),
                Field::new("points", DataType::Int64, false),
            ])),
            vec![
                a_array,
                b_array,
                Arc::new(Float64Array::from(self.divergence)),
                Arc::new(Float64Array::from(self.epsilon)),
                Arc::new(Int64Array::from(self.points)),
            ],
        )
        .map_err(StagesError::from)?;
        Ok(table)
    }
}
