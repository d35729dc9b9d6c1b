//! `vector-norm`: appends the Euclidean norm of a group of columns, optionally rescaled (e.g. an
//! accelerometer logged in g, converted to m/s^2).

use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamType, Stage, StageContext, StageError,
};

use crate::table::{numeric_column, read_table, with_column, write_table};

pub struct VectorNorm;

impl Stage for VectorNorm {
    fn kind(&self) -> &'static str {
        "vector-norm"
    }
    fn version(&self) -> u32 {
        1
    }
    fn doc(&self) -> &'static str {
        "Appends scale * sqrt(sum of squares) of the given columns as a new float64 column; a null in any component gives a null norm."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::list("columns", ParamType::Str, "the vector's component columns"),
            ParamSpec::float(
                "scale",
                "factor applied to the norm (9.80665 turns g into m/s^2)",
            )
            .default_float(1.0),
            ParamSpec::string("output", "name of the new column"),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "table",
            arity: Arity::One,
            doc: "a table with the component columns",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "table",
            format: "parquet",
            doc: "the input table with the norm column appended",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let batch = read_table(ctx.single_input("table")?.path("table")?)?;
        let names = ctx.strings("columns")?;
        if names.is_empty() {
            return Err(StageError::bad_input("parameter `columns` names no column"));
        }
        let output = ctx.string("output")?.to_owned();
        if batch.column_by_name(&output).is_some() {
            return Err(StageError::bad_input(format!(
                "the table already has a column `{output}`"
            )));
        }
        let components = names
            .iter()
            .map(|n| numeric_column(&batch, n))
            .collect::<Result<Vec<_>, _>>()?;
        let scale = ctx.float("scale")?;
        let norms: Vec<f64> = (0..batch.num_rows())
            .map(|row| {
                scale
                    * components
                        .iter()
                        .map(|c| c[row] * c[row])
                        .sum::<f64>()
                        .sqrt()
            })
            .collect();
        let n_nan = norms.iter().filter(|x| x.is_nan()).count();
        ctx.metric("null_norms", n_nan as f64);
        let out = with_column(
            &batch,
            &output,
            norms
                .into_iter()
                .map(|x| (!x.is_nan()).then_some(x))
                .collect(),
        )?;
        let path = ctx.create_output("table");
        write_table(&path, &out)?;
        Ok(())
    }
}
