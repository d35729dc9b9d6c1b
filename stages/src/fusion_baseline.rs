//! `fusion-baseline`: the paper's conventional fusion baseline. The BNO055's on-chip fusion gives
//! a heading and a linear acceleration (gravity removed, sensor frame); the linear acceleration
//! is levelled with the fusion's gravity vector, turned into the world frame with the heading,
//! and integrated twice over each test sequence.
//!
//! Two choices the paper leaves open, made explicit here: the fused heading is aligned with the
//! ground truth once at each sequence's start (which removes mounting yaw and magnetic
//! declination, as a user of the fusion would), and the integration starts from the true
//! velocity at the sequence's start (`initial_velocity: ground-truth`) or from rest (`zero`).

use std::collections::HashMap;

use xslider_pipeline::{Arity, InputSpec, OutputSpec, ParamSpec, Stage, StageContext, StageError};

use crate::evaluate::{predictions_table, Given, InitialConditions};
use crate::label::int_column;
use crate::streams::FUSION_CHANNELS;
use crate::sync::{unwrap_angles, wrap_angle};
use crate::table::{
    int32_column, numeric_column, read_table, read_table_columns, table_columns, write_table,
};

pub struct FusionBaseline;

/// The horizontal components of a sensor-frame vector, in the level frame whose x axis is the
/// sensor's x projected onto the horizontal plane; `up` is the fusion's gravity vector.
pub fn level(a: [f64; 3], up: [f64; 3]) -> [f64; 2] {
    let norm = (up[0] * up[0] + up[1] * up[1] + up[2] * up[2]).sqrt();
    let u = [up[0] / norm, up[1] / norm, up[2] / norm];
    let dot = |p: [f64; 3], q: [f64; 3]| p[0] * q[0] + p[1] * q[1] + p[2] * q[2];
    let ex = [1.0 - u[0] * u[0], -u[0] * u[1], -u[0] * u[2]];
    let n = dot(ex, ex).sqrt();
    let xh = [ex[0] / n, ex[1] / n, ex[2] / n];
    let yh = [
        u[1] * xh[2] - u[2] * xh[1],
        u[2] * xh[0] - u[0] * xh[2],
        u[0] * xh[1] - u[1] * xh[0],
    ];
    [dot(a, xh), dot(a, yh)]
}

impl Stage for FusionBaseline {
    fn kind(&self) -> &'static str {
        "fusion-baseline"
    }
    fn version(&self) -> u32 {
        // 2: the predictions record the initial conditions the baseline was given.
        2
    }
    fn doc(&self) -> &'static str {
        "Conventional fusion: the BNO055's linear acceleration, levelled with its gravity vector and rotated by its heading, double-integrated over each test sequence."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::choice(
                "imu",
                &["imu1", "imu2"],
                "whose fusion outputs; must match the segmentation's IMU",
            )
            .default_str("imu2"),
            ParamSpec::choice(
                "initial_velocity",
                &["ground-truth", "zero"],
                "the velocity each sequence's integration starts from",
            )
            .default_str("ground-truth"),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![
            InputSpec {
                name: "synced",
                arity: Arity::One,
                doc: "the `sync` node (fusion outputs on the time line)",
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
            doc: "sequence, k, t_ns, dx_m, dy_m, dphi_rad per test step",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let fusion = match ctx.string("imu")? {
            "imu1" => "fusion1",
            _ => "fusion2",
        };
        let outputs = FusionOutputs::read(ctx.single_input("synced")?.path("synced")?, fusion)?;
        let test = read_table(ctx.single_input("segments")?.path("test")?)?;
        let t = int_column(&test, "t_ns")?;
        let sequence = int32_column(&test, "sequence")?;
        let k_column = int32_column(&test, "k")?;
        let (true_dx, true_dy, true_heading) = (
            numeric_column(&test, "dx_m")?,
            numeric_column(&test, "dy_m")?,
            numeric_column(&test, "heading_rad")?,
        );
        let from_rest = ctx.string("initial_velocity")? == "zero";
        let n = t.len();
        let (mut dx, mut dy, mut dphi) = (
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        );
        let mut start = 0;
        while start < n {
            let mut end = start;
            while end < n && sequence[end] == sequence[start] {
                end += 1;
            }
            let dt = if end - start > 1 {
                (t[start + 1] - t[start]) as f64 / 1e9
            } else {
                1.0 / 70.0
            };
            let velocity = if from_rest {
                (0.0, 0.0)
            } else {
                (true_dx[start] / dt, true_dy[start] / dt)
            };
            let steps = outputs.integrate(&t[start..end], true_heading[start], velocity, dt)?;
            dx.extend(steps.dx);
            dy.extend(steps.dy);
            dphi.extend(steps.dphi);
            start = end;
        }
        // The true initial velocity is a gift the learners do not get; `evaluate` says so.
        let initial = InitialConditions {
            position: Given::GroundTruth,
            heading: Given::GroundTruth,
            velocity: if from_rest {
                Given::Zero
            } else {
                Given::GroundTruth
            },
        };
        let batch = predictions_table(sequence, k_column, t, dx, dy, Some(dphi), &initial)?;
        let path = ctx.create_output("predictions");
        write_table(&path, &batch)?;
        Ok(())
    }
}

/// One sequence's predicted steps: displacements and turns.
struct Steps {
    dx: Vec<f64>,
    dy: Vec<f64>,
    dphi: Vec<f64>,
}

/// One IMU's fusion outputs on the synced time line.
struct FusionOutputs {
    name: &'static str,
    row_of: HashMap<i64, usize>,
    heading: Vec<f64>,
    acc: [Vec<f64>; 3],
    gravity: [Vec<f64>; 3],
}

impl FusionOutputs {
    /// Reads the fusion's columns of the synced table, an error if the recording has none or
    /// only a heading.
    fn read(
        synced_path: &std::path::Path,
        fusion: &'static str,
    ) -> Result<FusionOutputs, StageError> {
        let mut wanted = vec!["t_ns".to_owned()];
        wanted.extend(FUSION_CHANNELS.iter().map(|c| format!("{fusion}_{c}")));
        let wanted: Vec<&str> = wanted.iter().map(String::as_str).collect();
        if !table_columns(synced_path)?.iter().any(|c| *c == wanted[1]) {
            return Err(StageError::bad_input(format!(
                "the fusion baseline integrates the BNO055's own fusion outputs (`{fusion}`: heading, linear acceleration, gravity), and this recording has none: it cannot run on this source"
            )));
        }
        let synced = read_table_columns(synced_path, &wanted)?;
        let column = |name: &str| numeric_column(&synced, &format!("{fusion}_{name}"));
        if column("lin_acc_x")?.iter().all(|a| !a.is_finite()) {
            return Err(StageError::bad_input(format!(
                "the fusion baseline integrates the fusion's linear acceleration, and `{fusion}` has only a heading in this recording: it cannot run on this source"
            )));
        }
        Ok(FusionOutputs {
            name: fusion,
            row_of: int_column(&synced, "t_ns")?
                .into_iter()
                .enumerate()
                .map(|(i, t)| (t, i))
                .collect(),
            heading: column("heading_rad")?,
            acc: [
                column("lin_acc_x")?,
                column("lin_acc_y")?,
                column("lin_acc_z")?,
            ],
            gravity: [
                column("gravity_x")?,
                column("gravity_y")?,
                column("gravity_z")?,
            ],
        })
    }

    /// Dead-reckons one test sequence (its time stamps `t`): the levelled linear acceleration
    /// rotated by the fused heading, aligned to the true heading at the start,
    /// double-integrated from `velocity`.
    fn integrate(
        &self,
        t: &[i64],
        start_heading: f64,
        velocity: (f64, f64),
        dt: f64,
    ) -> Result<Steps, StageError> {
        let rows: Vec<usize> = t
            .iter()
            .map(|ts| {
                self.row_of.get(ts).copied().ok_or_else(|| {
                    StageError::bad_input(format!(
                        "test time stamp {ts} is not on the synced time line"
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        let fused: Vec<f64> =
            unwrap_angles(&rows.iter().map(|&r| self.heading[r]).collect::<Vec<_>>());
        let offset = wrap_angle(start_heading - fused[0]);
        let (mut vx, mut vy) = velocity;
        let mut steps = Steps {
            dx: Vec::with_capacity(rows.len()),
            dy: Vec::with_capacity(rows.len()),
            dphi: Vec::with_capacity(rows.len()),
        };
        for (j, &r) in rows.iter().enumerate() {
            let a = [self.acc[0][r], self.acc[1][r], self.acc[2][r]];
            let up = [self.gravity[0][r], self.gravity[1][r], self.gravity[2][r]];
            if a.iter().chain(&up).any(|v| !v.is_finite()) || fused[j].is_nan() {
                return Err(StageError::bad_input(format!(
                    "fusion output missing at t = {} ns (is `{}` in the recording?)",
                    t[j], self.name
                )));
            }
            let [ax, ay] = level(a, up);
            let (s, c) = (fused[j] + offset).sin_cos();
            let (wx, wy) = (c * ax - s * ay, s * ax + c * ay);
            steps.dx.push(vx * dt + 0.5 * wx * dt * dt);
            steps.dy.push(vy * dt + 0.5 * wy * dt * dt);
            vx += wx * dt;
            vy += wy * dt;
            steps.dphi.push(if j + 1 < rows.len() {
                fused[j + 1] - fused[j]
            } else {
                0.0
            });
        }
        Ok(steps)
    }
}

#[cfg(test)]
mod tests {
    use super::level;

    #[test]
    fn levelling_removes_tilt() {
        // Level: the horizontal part is the vector's x and y.
        assert_eq!(level([1.0, 2.0, 0.0], [0.0, 0.0, 9.81]), [1.0, 2.0]);
        // Pitched by 30 degrees: a horizontal forward push of 1 reads (cos30, 0, sin30) in the
        // sensor frame, with the gravity vector (-sin30, 0, cos30) * g.
        let (s, c) = (30f64.to_radians().sin(), 30f64.to_radians().cos());
        let h = level([c, 0.0, s], [-s * 9.81, 0.0, c * 9.81]);
        assert!((h[0] - 1.0).abs() < 1e-12 && h[1].abs() < 1e-12, "{h:?}");
    }
}
