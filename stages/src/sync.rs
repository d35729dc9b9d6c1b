//! `sync`: one uniform time line per session. IMU channels are linearly resampled, the SLAM pose
//! interpolated (heading on the circle; position linearly at the point the robot turns about,
//! the manifest's origin, then moved back to the SLAM anchor), and a sample whose bracketing
//! source samples are further apart than the gap threshold is masked instead of interpolated
//! across. Residuals (each source sample against the interpolation from its neighbours) measure
//! how well the grid represents the stream.

use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Int64Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use serde::Serialize;
use xslider_pipeline::{Arity, InputSpec, OutputSpec, ParamSpec, Stage, StageContext, StageError};

use xslider_recording::Offset2;

use crate::label::anchor_to_com;
use crate::streams::{Stream, FUSION_CHANNELS, IMU_CHANNELS, SLAM_CHANNELS};
use crate::table::{nullable_f64, write_table};
use crate::StagesError;

pub struct Sync;

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let wrapped = a - two_pi * ((a + std::f64::consts::PI) / two_pi).floor();
    if wrapped <= -std::f64::consts::PI {
        wrapped + two_pi
    } else {
        wrapped
    }
}

/// Continuous angles: each step is taken the short way round.
pub fn unwrap_angles(angles: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(angles.len());
    let mut offset = 0.0;
    for (i, &a) in angles.iter().enumerate() {
        if i > 0 {
            let step = wrap_angle(a - angles[i - 1]);
            offset += step - (a - angles[i - 1]);
        }
        out.push(a + offset);
    }
    out
}

/// Linear interpolation of `values` (at sorted `times`) onto `grid`. A grid point outside the
/// source's span, or between two samples further apart than `max_gap_ns`, or next to a NaN, is
/// NaN and `false` in the mask.
pub fn interpolate(
    times: &[i64],
    values: &[f64],
    grid: &[i64],
    max_gap_ns: i64,
) -> (Vec<f64>, Vec<bool>) {
    let mut out = Vec::with_capacity(grid.len());
    let mut valid = Vec::with_capacity(grid.len());
    let mut j = 0;
    for &t in grid {
        while j + 1 < times.len() && times[j + 1] < t {
            j += 1;
        }
        let ok = j + 1 < times.len()
            && times[j] <= t
            && t <= times[j + 1]
            && times[j + 1] - times[j] <= max_gap_ns;
        if !ok {
            // An exact hit on the last sample is still inside the span.
            if times.last() == Some(&t) {
                out.push(values[times.len() - 1]);
                valid.push(values[times.len() - 1].is_finite());
            } else {
                out.push(f64::NAN);
                valid.push(false);
            }
            continue;
        }
        let span = (times[j + 1] - times[j]) as f64;
        let w = if span > 0.0 {
            (t - times[j]) as f64 / span
        } else {
            0.0
        };
        let v = values[j] + (values[j + 1] - values[j]) * w;
        out.push(v);
        valid.push(v.is_finite());
    }
    (out, valid)
}

/// Clears `valid` where `ok` is false and returns how many samples this newly masked, so that
/// each stream is charged only for what it alone masks first.
fn mask_into(valid: &mut [bool], ok: &[bool]) -> u64 {
    let mut masked = 0;
    for (v, o) in valid.iter_mut().zip(ok) {
        if !o && *v {
            *v = false;
            masked += 1;
        }
    }
    masked
}

/// Leave-one-out residuals: each interior sample against the line through its neighbours.
fn residuals(times: &[i64], values: &[f64], max_gap_ns: i64) -> Vec<f64> {
    let mut r = Vec::new();
    for i in 1..times.len().saturating_sub(1) {
        let (t0, t1, t2) = (times[i - 1], times[i], times[i + 1]);
        if t2 - t0 > max_gap_ns || t2 == t0 {
            continue;
        }
        let w = (t1 - t0) as f64 / (t2 - t0) as f64;
        let predicted = values[i - 1] + (values[i + 1] - values[i - 1]) * w;
        let e = values[i] - predicted;
        if e.is_finite() {
            r.push(e.abs());
        }
    }
    r
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct SyncReport {
    pub rate_hz: f64,
    pub samples: u64,
    pub valid_samples: u64,
    pub masked_samples: u64,
    pub masked_by_stream: std::collections::BTreeMap<String, u64>,
    pub start_ns: i64,
    pub end_ns: i64,
    /// Root mean square and 95th percentile of leave-one-out residuals.
    pub residuals: std::collections::BTreeMap<String, (f64, f64)>,
}

fn rms_p95(mut r: Vec<f64>) -> (f64, f64) {
    if r.is_empty() {
        return (0.0, 0.0);
    }
    let rms = (r.iter().map(|e| e * e).sum::<f64>() / r.len() as f64).sqrt();
    r.sort_by(|a, b| a.partial_cmp(b).unwrap());
    (rms, crate::describe::quantile_sorted(&r, 0.95))
}

pub struct Synced {
    pub batch: RecordBatch,
    pub report: SyncReport,
}

pub fn synchronise(
    imus: &[(&str, &Stream)],
    fusions: &[(&str, &Stream)],
    slam: &Stream,
    slam_anchor: Offset2,
    rate_hz: f64,
    imu_gap_s: f64,
    slam_gap_s: f64,
) -> Result<Synced, StagesError> {
    let present: Vec<&(&str, &Stream)> = imus.iter().filter(|(_, s)| !s.is_empty()).collect();
    if present.is_empty() || slam.is_empty() {
        return Err(StagesError::BadColumn {
            column: "streams".into(),
            message: "sync needs at least one IMU stream and the SLAM stream".into(),
        });
    }
    // Fusion streams bound the time line too: every method is evaluated on the same samples, and
    // the fusion baseline needs its outputs wherever a sequence may start.
    let fusion_present: Vec<&(&str, &Stream)> =
        fusions.iter().filter(|(_, s)| !s.is_empty()).collect();
    let firsts = present
        .iter()
        .chain(&fusion_present)
        .map(|(_, s)| s.t_ns[0]);
    let lasts = present
        .iter()
        .chain(&fusion_present)
        .map(|(_, s)| *s.t_ns.last().unwrap());
    let start = firsts.chain([slam.t_ns[0]]).max().unwrap();
    let end = lasts.chain([*slam.t_ns.last().unwrap()]).min().unwrap();
    if end <= start {
        return Err(StagesError::BadColumn {
            column: "streams".into(),
            message: "the IMU and SLAM streams do not overlap in time".into(),
        });
    }
    let step_ns = 1e9 / rate_hz;
    let n = ((end - start) as f64 / step_ns).floor() as usize + 1;
    let grid: Vec<i64> = (0..n)
        .map(|k| start + (k as f64 * step_ns).round() as i64)
        .collect();
    let mut report = SyncReport {
        rate_hz,
        samples: n as u64,
        start_ns: start,
        end_ns: end,
        ..Default::default()
    };
    let mut valid = vec![true; n];
    let mut fields = vec![Field::new("t_ns", DataType::Int64, false)];
    let mut columns: Vec<ArrayRef> = vec![Arc::new(Int64Array::from(grid.clone()))];
    let imu_gap = (imu_gap_s * 1e9) as i64;
    let add =
        |name: String, values: Vec<f64>, fields: &mut Vec<Field>, columns: &mut Vec<ArrayRef>| {
            fields.push(Field::new(name, DataType::Float64, true));
            columns.push(nullable_f64(values));
        };
    for (name, stream) in imus {
        let mut masked = 0u64;
        for (channel, values) in IMU_CHANNELS.iter().zip(&stream.channels) {
            let (resampled, ok) = interpolate(&stream.t_ns, values, &grid, imu_gap);
            // The magnetometer may be absent (all NaN): it never masks a sample.
            if !channel.starts_with("mag") && !stream.is_empty() {
                masked += mask_into(&mut valid, &ok);
                if *channel == "acc_x" || *channel == "gyr_z" {
                    report.residuals.insert(
                        format!("{name}.{channel}"),
                        rms_p95(residuals(&stream.t_ns, values, imu_gap)),
                    );
                }
            }
            add(
                format!("{name}_{channel}"),
                resampled,
                &mut fields,
                &mut columns,
            );
        }
        report.masked_by_stream.insert(name.to_string(), masked);
    }
    for (name, stream) in fusions {
        let mut masked = 0u64;
        for (channel, values) in FUSION_CHANNELS.iter().zip(&stream.channels) {
            let resampled = if *channel == "heading_rad" {
                let (v, ok) = interpolate(&stream.t_ns, &unwrap_angles(values), &grid, imu_gap * 5);
                // The heading is the one channel every fusion source has: it alone masks.
                masked += mask_into(&mut valid, &ok);
                v.into_iter().map(wrap_angle).collect()
            } else {
                interpolate(&stream.t_ns, values, &grid, imu_gap * 5).0
            };
            add(
                format!("{name}_{channel}"),
                resampled,
                &mut fields,
                &mut columns,
            );
        }
        report.masked_by_stream.insert(name.to_string(), masked);
    }
    let slam_gap = (slam_gap_s * 1e9) as i64;
    let mut masked = 0u64;
    // The position is interpolated at the point the robot turns about: in a turn in place it
    // stands still while the anchor ahead of it moves on an arc whose chord linear interpolation
    // would cut (2.4 mm at 2 rad/s for a 12 cm anchor).
    let heading = unwrap_angles(&slam.channels[2]);
    let (centre_x, centre_y): (Vec<f64>, Vec<f64>) = (0..slam.len())
        .map(|i| {
            anchor_to_com(
                slam.channels[0][i],
                slam.channels[1][i],
                heading[i],
                slam_anchor,
            )
        })
        .unzip();
    let mut interpolated = Vec::new();
    for (channel, source) in SLAM_CHANNELS.iter().zip([&centre_x, &centre_y, &heading]) {
        let (resampled, ok) = interpolate(&slam.t_ns, source, &grid, slam_gap);
        report.residuals.insert(
            format!("slam.{channel}"),
            rms_p95(residuals(&slam.t_ns, source, slam_gap)),
        );
        masked += mask_into(&mut valid, &ok);
        interpolated.push(resampled);
    }
    let (mut anchor_x, mut anchor_y) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for ((x, y), h) in interpolated[0]
        .iter()
        .zip(&interpolated[1])
        .zip(&interpolated[2])
    {
        let (s, c) = h.sin_cos();
        anchor_x.push(x + c * slam_anchor.x_m - s * slam_anchor.y_m);
        anchor_y.push(y + s * slam_anchor.x_m + c * slam_anchor.y_m);
    }
    let wrapped = interpolated[2].iter().map(|&h| wrap_angle(h)).collect();
    for (channel, values) in SLAM_CHANNELS.iter().zip([anchor_x, anchor_y, wrapped]) {
        add(format!("slam_{channel}"), values, &mut fields, &mut columns);
    }
    report.masked_by_stream.insert("slam".into(), masked);
    report.valid_samples = valid.iter().filter(|v| **v).count() as u64;
    report.masked_samples = report.samples - report.valid_samples;
    fields.insert(1, Field::new("valid", DataType::Boolean, false));
    columns.insert(1, Arc::new(BooleanArray::from(valid)));
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)?;
    Ok(Synced { batch, report })
}

impl Stage for Sync {
    fn kind(&self) -> &'static str {
        "sync"
    }
    fn version(&self) -> u32 {
        // 3: the SLAM position is interpolated at the turning point, not at the anchor.
        3
    }
    fn doc(&self) -> &'static str {
        "Resamples a session's IMU and fusion streams onto one uniform time line and interpolates the SLAM pose to it (heading on the circle, position linearly at the point the robot turns about), masking gaps."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float("rate_hz", "the time line's rate")
                .default_float(70.0)
                .range(Some(1.0), Some(10000.0)),
            ParamSpec::float(
                "imu_max_gap_s",
                "IMU samples further apart than this are not interpolated across",
            )
            .default_float(0.1)
            .range(Some(0.001), None),
            ParamSpec::float(
                "slam_max_gap_s",
                "SLAM poses further apart than this are not interpolated across",
            )
            .default_float(0.5)
            .range(Some(0.01), None),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "streams",
            arity: Arity::One,
            doc: "an `ingest` or `import-table` node",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![
            OutputSpec { name: "synced", format: "parquet", doc: "t_ns, valid, imuN_<channel>, fusionN_<channel>, slam_x_m, slam_y_m, slam_heading_rad" },
            OutputSpec { name: "manifest", format: "json", doc: "the session's manifest, passed on" },
            OutputSpec { name: "report", format: "json", doc: "samples, masked samples per stream, residuals" },
        ]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let input = ctx.single_input("streams")?;
        let read = |name: &str, channels: &[&'static str]| {
            Stream::read(input.path(name)?, channels).map_err(StageError::from)
        };
        let (imu1, imu2) = (read("imu1", &IMU_CHANNELS)?, read("imu2", &IMU_CHANNELS)?);
        let (fusion1, fusion2) = (
            read("fusion1", &FUSION_CHANNELS)?,
            read("fusion2", &FUSION_CHANNELS)?,
        );
        let slam = read("slam", &SLAM_CHANNELS)?;
        let manifest_path = input.path("manifest")?;
        let manifest = std::fs::read(manifest_path)?;
        let slam_anchor = serde_json::from_slice::<xslider_recording::Manifest>(&manifest)
            .map_err(|e| StagesError::BadFile {
                path: manifest_path.to_path_buf(),
                message: e.to_string(),
            })?
            .slam_anchor;
        let mut imus: Vec<(&str, &Stream)> = vec![("imu1", &imu1)];
        if !imu2.is_empty() {
            imus.push(("imu2", &imu2));
        }
        let mut fusions: Vec<(&str, &Stream)> = Vec::new();
        for (name, f) in [("fusion1", &fusion1), ("fusion2", &fusion2)] {
            if !f.is_empty() {
                fusions.push((name, f));
            }
        }
        let synced = synchronise(
            &imus,
            &fusions,
            &slam,
            slam_anchor,
            ctx.float("rate_hz")?,
            ctx.float("imu_max_gap_s")?,
            ctx.float("slam_max_gap_s")?,
        )?;
        ctx.metric("samples", synced.report.samples as f64);
        ctx.metric(
            "masked_fraction",
            synced.report.masked_samples as f64 / synced.report.samples.max(1) as f64,
        );
        if let Some((rms, _)) = synced.report.residuals.get("slam.x_m") {
            ctx.metric("slam_x_residual_rms_m", *rms);
        }
        let path = ctx.create_output("synced");
        write_table(&path, &synced.batch)?;
        let path = ctx.create_output("manifest");
        std::fs::write(&path, manifest)?;
        let path = ctx.create_output("report");
        std::fs::write(
            &path,
            serde_json::to_vec_pretty(&synced.report).expect("reports serialise"),
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_is_linear_and_masks_gaps_and_the_outside() {
        let times = [0, 10, 20, 100, 110];
        let values = [0.0, 1.0, 2.0, 10.0, 11.0];
        let grid = [-5, 0, 5, 15, 50, 105, 110, 111];
        let (v, ok) = interpolate(&times, &values, &grid, 30);
        assert_eq!(ok, vec![false, true, true, true, false, true, true, false]);
        assert_eq!(&v[1..4], &[0.0, 0.5, 1.5]);
        assert_eq!(v[5], 10.5);
        assert_eq!(v[6], 11.0);
    }

    #[test]
    fn headings_are_interpolated_the_short_way_round() {
        let pi = std::f64::consts::PI;
        let times = [0, 10];
        let unwrapped = unwrap_angles(&[pi - 0.1, -pi + 0.1]);
        let (v, _) = interpolate(&times, &unwrapped, &[5], 100);
        assert!(
            (wrap_angle(v[0]).abs() - pi).abs() < 1e-12,
            "midway between 179.x and -179.x degrees is 180, not 0"
        );
        assert!((wrap_angle(3.0 * pi) - pi).abs() < 1e-12);
        assert!((wrap_angle(-pi) - pi).abs() < 1e-12);
    }
}
