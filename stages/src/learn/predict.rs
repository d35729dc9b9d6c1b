//! `predict`: a trained model on a segmentation's test split, as the rows `evaluate` reads.

use super::*;
use crate::sync::unwrap_angles;

/// Per-state predictions [n, S, 2] of `split` to per-sample world-frame (dx, dy) rows. The
/// Polar head's dphi is the change of the IMU's course, not of the robot's heading, so no
/// tracker has a heading estimate for `evaluate` (RoNIN's is the fused heading:
/// [`fused_heading_changes`]).
pub fn predictions_to_rows(
    split: &SplitTable,
    target: Target,
    window: usize,
    predicted: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let rows = split.ids.len() * split.length;
    let (mut dx, mut dy) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
    let states = split.length / window;
    for q in 0..split.ids.len() {
        let heading0 = split.initial_heading(q);
        let state = |s: usize, j: usize| predicted[(q * states + s) * 2 + j] as f64;
        let (a, b): (Vec<f64>, Vec<f64>) = (
            (0..states).map(|s| state(s, 0)).collect(),
            (0..states).map(|s| state(s, 1)).collect(),
        );
        let (sin, cos) = heading0.sin_cos();
        let (wx, wy): (Vec<f64>, Vec<f64>) = match target {
            Target::World => (a, b),
            Target::Cartesian => a
                .iter()
                .zip(&b)
                .map(|(&a, &b)| (cos * a - sin * b, sin * a + cos * b))
                .unzip(),
            Target::Polar => displacements_from_polar(&a, &b, heading0),
        };
        for (wx, wy) in wx.iter().zip(&wy) {
            for _ in 0..window {
                dx.push(wx / window as f64);
                dy.push(wy / window as f64);
            }
        }
    }
    (dx, dy)
}

/// Per-sample changes of the fused heading, step k -> k+1 (0 at a sequence's last sample), for a
/// model that rotates its inputs by it (RoNIN): the heading that model navigates by is the
/// fused one, so its heading estimate, and its heading error, are the fusion baseline's.
pub fn fused_heading_changes(split: &SplitTable) -> Vec<f64> {
    let fused = split.column("fusion_heading_rad");
    let mut dphi = Vec::with_capacity(fused.len());
    for q in 0..split.ids.len() {
        let heading = unwrap_angles(&fused[split.rows(q)]);
        dphi.extend(heading.windows(2).map(|w| w[1] - w[0]));
        dphi.push(0.0);
    }
    dphi
}

pub struct Predict;

impl Stage for Predict {
    fn reads_axes(&self) -> &'static [&'static str] {
        // A CIDA or PCIDA model takes the test domain's index.
        &["domain"]
    }
    fn kind(&self) -> &'static str {
        "predict"
    }
    fn resources(&self, params: &xslider_pipeline::Params) -> Resources {
        model_resources(params, 30)
    }
    fn version(&self) -> u32 {
        // 2: on the CPU inference runs through the host kernels (other bits).
        // 3: host g_loc instead of burn's conv1d, AVX-512 products (other bits).
        // 4: the Polar head is integrated along the IMU's course; initial conditions recorded.
        // 5: RoNIN's heading estimate (the fused heading) as `dphi_rad`.
        // 6: the tracker's regressor on the own kernels instead of matrixmultiply (other bits).
        // 7: the tracker's g_loc runs its wide layers in Winograd's F(4, 3) tiles (other bits).
        7
    }
    fn doc(&self) -> &'static str {
        "Runs a trained model (train-tracker or train-ronin) on a segmentation's test split and writes per-sample world-frame displacements for `evaluate`."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::int("batch_size", "sequences per inference batch")
                .default_int(256)
                .range(Some(1.0), None),
            ParamSpec::choice(
                "device",
                &["cpu", "cuda", "libtorch", "libtorch-cuda"],
                "where inference runs",
            )
            .default_str("cpu"),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![
            InputSpec {
                name: "model",
                arity: Arity::One,
                doc: "a `train-tracker` or `train-ronin` node",
            },
            InputSpec {
                name: "segments",
                arity: Arity::One,
                doc: "the `segmentation` node whose test split is predicted",
            },
        ]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "predictions",
            format: "parquet",
            doc: "sequence, k, t_ns, dx_m, dy_m (world frame, per sample), and dphi_rad (the fused heading's change) for a model that navigates by it (RoNIN); the initial conditions given in the schema metadata",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let device =
            xslider_models::device::pick(ctx.string("device")?).map_err(StagesError::from)?;
        let (card, model, params) = load_model(ctx.single_input("model")?.path("model")?, &device)?;
        let (split, data) = model_inputs(&card, ctx.single_input("segments")?, "test")?;
        let predicted = train::predict(
            model.as_ref(),
            &params,
            &data,
            ctx.int("batch_size")? as usize,
        );
        let (dx, dy) = predictions_to_rows(&split, card.target, card.window, &predicted);
        let heading =
            (card.input_frame == InputFrame::World).then(|| fused_heading_changes(&split));
        let table = predictions_table(
            split.sequence.clone(),
            split.k.clone(),
            split.t_ns.clone(),
            dx,
            dy,
            heading,
            &InitialConditions::dead_reckoning(),
        )?;
        let path = ctx.create_output("predictions");
        write_table(&path, &table)?;
        ctx.metric("sequences", split.ids.len() as f64);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fused_heading_changes_sum_to_each_sequences_unwrapped_change() {
        let pi = std::f64::consts::PI;
        // Sequence 0 turns left across +pi; sequence 1 turns right from 0.
        let fused = vec![pi - 0.2, pi - 0.05, -pi + 0.1, 0.0, -0.1, -0.3];
        let split = SplitTable {
            ids: vec![0, 1],
            length: 3,
            t_ns: vec![0; 6],
            k: vec![0, 1, 2, 0, 1, 2],
            sequence: vec![0, 0, 0, 1, 1, 1],
            columns: HashMap::from([("fusion_heading_rad".to_owned(), fused)]),
        };
        let dphi = fused_heading_changes(&split);
        assert_eq!(dphi.len(), 6);
        assert_eq!((dphi[2], dphi[5]), (0.0, 0.0));
        assert!((dphi[0] - 0.15).abs() < 1e-12 && (dphi[1] - 0.15).abs() < 1e-12);
        let second: f64 = dphi[3..].iter().sum();
        assert!((second + 0.3).abs() < 1e-12, "{second}");
    }
}
