//! `sync`: one uniform time line per session. IMU channels are linearly resampled, the SLAM pose
//! interpolated (heading on the circle; position linearly at the point the robot turns about,
//! the manifest's origin, then moved back to the SLAM anchor), and a sample whose bracketing
//! source samples are further apart than the gap threshold is masked instead of interpolated
//! across. Residuals (each source sample against the interpolation from its neighbours) measure
//! how well the grid represents the stream.

use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, BooleanArray, Int64Array};
use arrow_schema::{DataType, Field, Schema};
use serde::Serialize;
use xslider_pipeline::{Arity, InputSpec, OutputSpec, ParamSpec, Stage, StageContext, StageError};

use xslider_recording::Offset2;

use crate::label::anchor_to_com;
use crate::streams::{Stream, FUSION_CHANNELS, IMU_CHANNELS, SLAM_CHANNELS};
use crate::table::{nullable_f32, nullable_f64};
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
#[cfg(test)]
fn interpolate(
    times: &[i64],
    values: &[f64],
    grid: &[i64],
    max_gap_ns: i64,
) -> (Vec<f64>, Vec<bool>) {
    let out = Brackets::from(times, grid, max_gap_ns, &mut 0).apply(values);
    let valid = out.iter().map(|v| v.is_finite()).collect();
    (out, valid)
}

/// Where each grid point falls among a stream's samples, found once for all its channels.
struct Brackets {
    points: Vec<Bracket>,
}

#[derive(Clone, Copy)]
enum Bracket {
    /// Between samples `j` and `j + 1`, at fraction `w` of the way.
    Between {
        j: usize,
        w: f64,
    },
    /// Exactly on the stream's last sample, which is still inside its span.
    Last,
    Outside,
}

impl Brackets {
    /// The brackets of a piece of the grid, the search going on from `cursor` (where the
    /// previous piece left it).
    fn from(times: &[i64], grid: &[i64], max_gap_ns: i64, cursor: &mut usize) -> Brackets {
        let mut points = Vec::with_capacity(grid.len());
        let mut j = *cursor;
        for &t in grid {
            while j + 1 < times.len() && times[j + 1] < t {
                j += 1;
            }
            let ok = j + 1 < times.len()
                && times[j] <= t
                && t <= times[j + 1]
                && times[j + 1] - times[j] <= max_gap_ns;
            if !ok {
                points.push(if times.last() == Some(&t) {
                    Bracket::Last
                } else {
                    Bracket::Outside
                });
                continue;
            }
            let span = (times[j + 1] - times[j]) as f64;
            let w = if span > 0.0 {
                (t - times[j]) as f64 / span
            } else {
                0.0
            };
            points.push(Bracket::Between { j, w });
        }
        *cursor = j;
        Brackets { points }
    }

    /// One channel on the grid, NaN where it holds no value. Collected from an exact-size
    /// iterator, so that no step checks the vector's capacity.
    fn apply(&self, values: &[f64]) -> Vec<f64> {
        self.points
            .iter()
            .map(|point| match *point {
                Bracket::Between { j, w } => values[j] + (values[j + 1] - values[j]) * w,
                Bracket::Last => values[values.len() - 1],
                Bracket::Outside => f64::NAN,
            })
            .collect()
    }
}

/// Clears `valid` where a resampled value is NaN and returns how many samples this newly
/// masked, so that each stream is charged only for what it alone masks first.
fn mask_into(valid: &mut [bool], resampled: &[f64]) -> u64 {
    let mut masked = 0;
    for (v, r) in valid.iter_mut().zip(resampled) {
        if !r.is_finite() && *v {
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
    (rms, xslider_stats::quantile_unsorted(&mut r, 0.95))
}

pub struct Synced {
    pub batch: RecordBatch,
    pub report: SyncReport,
}

/// Rows per piece of the synced table, a multiple of 1,024. At paper scale the pages come out
/// a little differently from writing the table whole (the same values: every artifact
/// downstream is byte-identical), hence version 4.
const PIECE_ROWS: usize = 64 * 1024;

/// The synced table in memory (the data bench and tests; the stage writes it in pieces).
pub fn synchronise(
    imus: &[(&str, &Stream)],
    fusions: &[(&str, &Stream)],
    slam: &Stream,
    slam_anchor: Offset2,
    rate_hz: f64,
    imu_gap_s: f64,
    slam_gap_s: f64,
) -> Result<Synced, StagesError> {
    let gaps = Gaps::new(imu_gap_s, slam_gap_s);
    let plan = SyncPlan::new(imus, fusions, slam, slam_anchor, rate_hz, gaps, PIECE_ROWS)?;
    let pieces = (0..plan.pieces())
        .map(|p| plan.piece(p))
        .collect::<Result<Vec<_>, _>>()?;
    let batch = arrow_select::concat::concat_batches(&plan.schema, &pieces)?;
    Ok(Synced {
        batch,
        report: plan.report,
    })
}

/// The synced table written to `path` piece by piece: only the streams, one piece and the
/// Parquet writer's current row group are in memory at once.
#[allow(clippy::too_many_arguments)]
pub fn synchronise_to_file(
    path: &std::path::Path,
    imus: &[(&str, &Stream)],
    fusions: &[(&str, &Stream)],
    slam: &Stream,
    slam_anchor: Offset2,
    rate_hz: f64,
    imu_gap_s: f64,
    slam_gap_s: f64,
) -> Result<SyncReport, StagesError> {
    let gaps = Gaps::new(imu_gap_s, slam_gap_s);
    let plan = SyncPlan::new(imus, fusions, slam, slam_anchor, rate_hz, gaps, PIECE_ROWS)?;
    write_pieces(path, plan)
}

fn write_pieces(path: &std::path::Path, plan: SyncPlan<'_>) -> Result<SyncReport, StagesError> {
    let mut sink = xslider_store::table::ParquetSink::create(path, plan.schema.clone())?;
    for p in 0..plan.pieces() {
        sink.write(&plan.piece(p)?)?;
    }
    sink.finish()?;
    Ok(plan.report)
}

#[derive(Clone, Copy)]
struct Gaps {
    imu_ns: i64,
    slam_ns: i64,
}

impl Gaps {
    fn new(imu_gap_s: f64, slam_gap_s: f64) -> Gaps {
        Gaps {
            imu_ns: (imu_gap_s * 1e9) as i64,
            slam_ns: (slam_gap_s * 1e9) as i64,
        }
    }
}

/// What a source stream contributes to the table: its time stamps, the gap it is not
/// interpolated across, its channels (values on its own time line) and how each becomes a column.
struct Source<'a> {
    times: &'a [i64],
    max_gap_ns: i64,
    channels: Vec<SourceChannel<'a>>,
    /// The SLAM pose: its three channels (turning point and heading) become the anchor's pose.
    is_pose: bool,
}

struct SourceChannel<'a> {
    values: std::borrow::Cow<'a, [f64]>,
    /// Whether a grid point without a value here is masked for the whole row.
    masks: bool,
    /// Whether the column is the interpolated (unwrapped) angle wrapped back.
    wrapped: bool,
    /// Whether the column is stored as float32. The IMUs' vector channels (acceleration, rate,
    /// field, the fusion's linear acceleration and gravity) are: their sensors resolve
    /// 0.01 m/s^2, 1/16 deg/s and 1/16 uT, four orders of magnitude coarser than float32's 6e-8
    /// relative step, and the segmented tables the models read hold them as float32 already
    /// (the same values: widening them back is exact). The pose (metres of position, where a
    /// step is millimetres) and the headings stay float64. Half the bytes of the widest table of
    /// the data path to compress, write and read.
    single: bool,
}

impl SourceChannel<'_> {
    fn data_type(&self) -> DataType {
        if self.single {
            DataType::Float32
        } else {
            DataType::Float64
        }
    }
}

/// Everything the table's pieces need: the grid, the mask over all of it, and the sources with
/// where each piece starts among their samples.
struct SyncPlan<'a> {
    grid: Vec<i64>,
    valid: Vec<bool>,
    sources: Vec<Source<'a>>,
    /// Per source, the bracket search's position at the start of each piece.
    piece_starts: Vec<Vec<usize>>,
    piece_rows: usize,
    slam_anchor: Offset2,
    schema: Arc<Schema>,
    report: SyncReport,
}

/// The time line, from the latest first sample to the earliest last sample of the streams, and
/// that last sample.
fn time_line(
    imus: &[(&str, &Stream)],
    fusions: &[(&str, &Stream)],
    slam: &Stream,
    rate_hz: f64,
) -> Result<(Vec<i64>, i64), StagesError> {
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
    let grid = (0..n)
        .map(|k| start + (k as f64 * step_ns).round() as i64)
        .collect();
    Ok((grid, end))
}

/// The sources in column order, with the column names, and the residuals they are judged by.
fn sources<'a>(
    imus: &[(&'a str, &'a Stream)],
    fusions: &[(&'a str, &'a Stream)],
    slam: &'a Stream,
    slam_anchor: Offset2,
    gaps: Gaps,
    report: &mut SyncReport,
) -> (Vec<Source<'a>>, Vec<String>) {
    use std::borrow::Cow;
    let (mut sources, mut names) = (Vec::new(), Vec::new());
    for (name, stream) in imus {
        let mut channels = Vec::new();
        for (channel, values) in IMU_CHANNELS.iter().zip(&stream.channels) {
            // The magnetometer may be absent (all NaN): it never masks a sample.
            let masks = !channel.starts_with("mag") && !stream.is_empty();
            if masks && (*channel == "acc_x" || *channel == "gyr_z") {
                report.residuals.insert(
                    format!("{name}.{channel}"),
                    rms_p95(residuals(&stream.t_ns, values, gaps.imu_ns)),
                );
            }
            names.push(format!("{name}_{channel}"));
            channels.push(SourceChannel {
                values: Cow::Borrowed(values),
                masks,
                wrapped: false,
                single: true,
            });
        }
        sources.push(Source {
            times: &stream.t_ns,
            max_gap_ns: gaps.imu_ns,
            channels,
            is_pose: false,
        });
    }
    for (name, stream) in fusions {
        let mut channels = Vec::new();
        for (channel, values) in FUSION_CHANNELS.iter().zip(&stream.channels) {
            names.push(format!("{name}_{channel}"));
            // The heading is the one channel every fusion source has: it alone masks.
            channels.push(if *channel == "heading_rad" {
                SourceChannel {
                    values: Cow::Owned(unwrap_angles(values)),
                    masks: true,
                    wrapped: true,
                    single: false,
                }
            } else {
                SourceChannel {
                    values: Cow::Borrowed(values),
                    masks: false,
                    wrapped: false,
                    single: true,
                }
            });
        }
        sources.push(Source {
            times: &stream.t_ns,
            max_gap_ns: gaps.imu_ns * 5,
            channels,
            is_pose: false,
        });
    }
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
    let mut channels = Vec::new();
    for (channel, values) in SLAM_CHANNELS.iter().zip([centre_x, centre_y, heading]) {
        report.residuals.insert(
            format!("slam.{channel}"),
            rms_p95(residuals(&slam.t_ns, &values, gaps.slam_ns)),
        );
        names.push(format!("slam_{channel}"));
        channels.push(SourceChannel {
            values: Cow::Owned(values),
            masks: true,
            wrapped: false,
            single: false,
        });
    }
    sources.push(Source {
        times: &slam.t_ns,
        max_gap_ns: gaps.slam_ns,
        channels,
        is_pose: true,
    });
    (sources, names)
}

impl<'a> SyncPlan<'a> {
    fn new(
        imus: &[(&'a str, &'a Stream)],
        fusions: &[(&'a str, &'a Stream)],
        slam: &'a Stream,
        slam_anchor: Offset2,
        rate_hz: f64,
        gaps: Gaps,
        piece_rows: usize,
    ) -> Result<SyncPlan<'a>, StagesError> {
        let (grid, end_ns) = time_line(imus, fusions, slam, rate_hz)?;
        let n = grid.len();
        let mut report = SyncReport {
            rate_hz,
            samples: n as u64,
            start_ns: grid[0],
            end_ns,
            ..Default::default()
        };
        let (sources, names) = sources(imus, fusions, slam, slam_anchor, gaps, &mut report);
        let stream_names = imus.iter().chain(fusions).map(|(name, _)| name.to_string());
        let stream_names: Vec<String> = stream_names.chain(["slam".to_owned()]).collect();
        // Each stream is charged only for what it alone masks first, in column order; a grid
        // point's charge does not depend on the others', so going piece by piece is the same.
        let mut valid = vec![true; n];
        let mut masked = vec![0u64; sources.len()];
        let mut piece_starts = vec![Vec::new(); sources.len()];
        for (s, source) in sources.iter().enumerate() {
            let mut cursor = 0;
            for start in (0..n).step_by(piece_rows) {
                piece_starts[s].push(cursor);
                let end = (start + piece_rows).min(n);
                let brackets = Brackets::from(
                    source.times,
                    &grid[start..end],
                    source.max_gap_ns,
                    &mut cursor,
                );
                for channel in source.channels.iter().filter(|c| c.masks) {
                    let resampled = brackets.apply(&channel.values);
                    masked[s] += mask_into(&mut valid[start..end], &resampled);
                }
            }
        }
        for (name, count) in stream_names.iter().zip(&masked) {
            report.masked_by_stream.insert(name.clone(), *count);
        }
        report.valid_samples = valid.iter().filter(|v| **v).count() as u64;
        report.masked_samples = report.samples - report.valid_samples;
        let mut fields = vec![
            Field::new("t_ns", DataType::Int64, false),
            Field::new("valid", DataType::Boolean, false),
        ];
        let types = sources
            .iter()
            .flat_map(|s| &s.channels)
            .map(SourceChannel::data_type);
        fields.extend(
            names
                .into_iter()
                .zip(types)
                .map(|(name, data_type)| Field::new(name, data_type, true)),
        );
        Ok(SyncPlan {
            grid,
            valid,
            sources,
            piece_starts,
            piece_rows,
            slam_anchor,
            schema: Arc::new(Schema::new(fields)),
            report,
        })
    }

    fn pieces(&self) -> usize {
        self.grid.len().div_ceil(self.piece_rows)
    }

    /// Rows `p * piece_rows ..` of the table.
    fn piece(&self, p: usize) -> Result<RecordBatch, StagesError> {
        let start = p * self.piece_rows;
        let end = (start + self.piece_rows).min(self.grid.len());
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from(self.grid[start..end].to_vec())),
            Arc::new(BooleanArray::from(self.valid[start..end].to_vec())),
        ];
        for (s, source) in self.sources.iter().enumerate() {
            let mut cursor = self.piece_starts[s][p];
            let brackets = Brackets::from(
                source.times,
                &self.grid[start..end],
                source.max_gap_ns,
                &mut cursor,
            );
            let mut resampled: Vec<Vec<f64>> = source
                .channels
                .iter()
                .map(|c| brackets.apply(&c.values))
                .collect();
            for (values, channel) in resampled.iter_mut().zip(&source.channels) {
                if channel.wrapped {
                    values.iter_mut().for_each(|v| *v = wrap_angle(*v));
                }
            }
            if source.is_pose {
                resampled = self.anchor_pose(resampled);
            }
            columns.extend(
                resampled
                    .into_iter()
                    .zip(&source.channels)
                    .map(|(values, channel)| {
                        if channel.single {
                            nullable_f32(&values)
                        } else {
                            nullable_f64(values)
                        }
                    }),
            );
        }
        Ok(RecordBatch::try_new(self.schema.clone(), columns)?)
    }

    /// The anchor's pose from the interpolated turning point and (unwrapped) heading.
    fn anchor_pose(&self, pose: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
        let [x, y, h]: [Vec<f64>; 3] = pose.try_into().expect("x, y, heading");
        let anchor = self.slam_anchor;
        let (mut anchor_x, mut anchor_y) =
            (Vec::with_capacity(x.len()), Vec::with_capacity(x.len()));
        for ((x, y), h) in x.iter().zip(&y).zip(&h) {
            let (s, c) = h.sin_cos();
            anchor_x.push(x + c * anchor.x_m - s * anchor.y_m);
            anchor_y.push(y + s * anchor.x_m + c * anchor.y_m);
        }
        let wrapped = h.iter().map(|&h| wrap_angle(h)).collect();
        vec![anchor_x, anchor_y, wrapped]
    }
}

impl Stage for Sync {
    fn kind(&self) -> &'static str {
        "sync"
    }
    fn version(&self) -> u32 {
        // 3: the SLAM position is interpolated at the turning point, not at the anchor.
        // 4: the table is written in pieces of 64 Ki rows: the same values, other page bytes.
        // 5: the IMUs' vector channels are stored as float32 (`SourceChannel::single`).
        5
    }
    fn doc(&self) -> &'static str {
        "Resamples a session's IMU and fusion streams onto one uniform time line and interpolates the SLAM pose to it (heading on the circle, position linearly at the point the robot turns about), masking gaps. The IMUs' vector channels are stored as float32 (their sensors resolve far less), the pose and headings as float64."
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
        let path = ctx.create_output("synced");
        let report = synchronise_to_file(
            &path,
            &imus,
            &fusions,
            &slam,
            slam_anchor,
            ctx.float("rate_hz")?,
            ctx.float("imu_max_gap_s")?,
            ctx.float("slam_max_gap_s")?,
        )?;
        ctx.metric("samples", report.samples as f64);
        ctx.metric(
            "masked_fraction",
            report.masked_samples as f64 / report.samples.max(1) as f64,
        );
        if let Some((rms, _)) = report.residuals.get("slam.x_m") {
            ctx.metric("slam_x_residual_rms_m", *rms);
        }
        let path = ctx.create_output("manifest");
        std::fs::write(&path, manifest)?;
        let path = ctx.create_output("report");
        std::fs::write(
            &path,
            serde_json::to_vec_pretty(&report).expect("reports serialise"),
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

    /// Streams with gaps, a NaN, an absent magnetometer and a heading that wraps.
    fn streams() -> (Stream, Stream, Stream) {
        let mut imu = Stream::new(&IMU_CHANNELS);
        let mut fusion = Stream::new(&FUSION_CHANNELS);
        let mut slam = Stream::new(&SLAM_CHANNELS);
        for i in 0..20_000i64 {
            // 100 Hz with jitter and a gap of 0.3 s.
            let t = i * 10_000_000
                + (i * 7919 % 13) * 100_000
                + if i > 9_000 { 300_000_000 } else { 0 };
            let x = (i as f64 * 0.01).sin();
            let mut values = [
                x,
                -x,
                9.8,
                0.1 * x,
                0.0,
                x * x,
                f64::NAN,
                f64::NAN,
                f64::NAN,
            ];
            if i == 4_321 {
                values[1] = f64::NAN;
            }
            imu.push(t, t + 5, &values);
            fusion.push(
                t,
                t + 5,
                &[(i as f64 * 0.003) % 6.0 - 3.0, x, x, x, 0.0, 0.0, 9.8],
            );
            if i % 20 == 0 {
                slam.push(
                    t,
                    t,
                    &[x * 3.0, i as f64 * 1e-3, (i as f64 * 0.002) % 6.2 - 3.1],
                );
            }
        }
        (imu, fusion, slam)
    }

    #[test]
    fn the_table_written_in_pieces_is_the_table_written_whole() {
        let (imu, fusion, slam) = streams();
        let anchor = Offset2 {
            x_m: 0.12,
            y_m: 0.01,
        };
        let dir = tempfile::tempdir().unwrap();
        let (imus, fusions) = ([("imu1", &imu)], [("fusion1", &fusion)]);
        let gaps = Gaps::new(0.1, 0.5);
        let mut files = Vec::new();
        for piece_rows in [1024, 3 * 1024, 1 << 20] {
            let plan =
                SyncPlan::new(&imus, &fusions, &slam, anchor, 70.0, gaps, piece_rows).unwrap();
            assert!(plan.grid.len() > 10_000);
            let path = dir.path().join(format!("{piece_rows}.parquet"));
            let report = write_pieces(&path, plan).unwrap();
            assert!(report.masked_samples > 0 && report.valid_samples > 0);
            files.push(std::fs::read(&path).unwrap());
        }
        // At this size every piece size gives the same bytes (one page per column).
        assert!(files.iter().all(|f| *f == files[0]), "the same bytes");
        // And the columns are the interpolation of each channel on the grid, the IMUs' vector
        // channels rounded to float32, the pose and headings in float64.
        let synced = synchronise(&imus, &fusions, &slam, anchor, 70.0, 0.1, 0.5).unwrap();
        let schema = synced.batch.schema();
        let type_of = |name: &str| schema.field_with_name(name).unwrap().data_type().clone();
        for name in [
            "imu1_acc_y",
            "imu1_mag_z",
            "fusion1_lin_acc_x",
            "fusion1_gravity_z",
        ] {
            assert_eq!(type_of(name), DataType::Float32, "{name}");
        }
        for name in [
            "fusion1_heading_rad",
            "slam_x_m",
            "slam_y_m",
            "slam_heading_rad",
        ] {
            assert_eq!(type_of(name), DataType::Float64, "{name}");
        }
        let grid = crate::table::int64_column(&synced.batch, "t_ns").unwrap();
        let column = crate::table::numeric_column(&synced.batch, "imu1_acc_y").unwrap();
        let (expected, _) = interpolate(&imu.t_ns, &imu.channels[1], &grid, 100_000_000);
        assert!(column
            .iter()
            .zip(&expected)
            .all(|(a, b)| a.to_bits() == f64::from(*b as f32).to_bits()
                || (a.is_nan() && b.is_nan())));
        assert!(column.iter().any(|v| v.is_nan()) && column.iter().any(|v| v.is_finite()));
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
