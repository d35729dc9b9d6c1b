//! `import-table`: a third-party recording (CSV files of an IMU and of a pose) becomes the same
//! stream tables as `ingest` writes, with its column mapping, units and mounting declared in
//! the experiment. Streams it lacks (a second IMU, a magnetometer, fusion outputs) stay empty
//! or null, and the report says so.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use xslider_pipeline::{
    Arity, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Stage, StageContext, StageError,
};
use xslider_recording::{
    BodyAxes, Conventions, HeadingConvention, ImuMounting, Manifest, Offset2, Units, FORMAT_VERSION,
};

use crate::csv_import::import_csv;
use crate::ingest::{
    stream_outputs, write_ingested, CourseHeading, IngestReport, IngestedSession, TopicQuality,
};
use crate::streams::{Stream, FUSION_CHANNELS, IMU_CHANNELS, SLAM_CHANNELS};
use crate::sync::wrap_angle;
use crate::table::{file_name, numeric_column};
use crate::StagesError;

pub struct ImportTable;

fn strings(values: &[&str]) -> ParamValue {
    ParamValue::List(
        values
            .iter()
            .map(|v| ParamValue::Str(v.to_string()))
            .collect(),
    )
}

const TIME_UNITS: &[&str] = &["s", "ms", "us", "ns", "s+ns"];

/// Device time in ns from one column (in `unit`) or from whole seconds plus nanoseconds.
fn time_ns(batch: &RecordBatch, columns: &[String], unit: &str) -> Result<Vec<f64>, StagesError> {
    let bad = |message: String| StagesError::BadColumn {
        column: columns.join("+"),
        message,
    };
    match (unit, columns) {
        ("s+ns", [s, ns]) => {
            let (s, ns) = (numeric_column(batch, s)?, numeric_column(batch, ns)?);
            Ok(s.iter().zip(&ns).map(|(s, ns)| s * 1e9 + ns).collect())
        }
        ("s+ns", _) => Err(bad(
            "time unit `s+ns` needs two columns: seconds, nanoseconds".into(),
        )),
        (unit, [one]) => {
            let scale = match unit {
                "s" => 1e9,
                "ms" => 1e6,
                "us" => 1e3,
                _ => 1.0,
            };
            Ok(numeric_column(batch, one)?
                .iter()
                .map(|v| v * scale)
                .collect())
        }
        _ => Err(bad(format!("time unit `{unit}` needs one column"))),
    }
}

fn columns3(
    batch: &RecordBatch,
    names: &[String],
    what: &str,
    scale: f64,
) -> Result<Vec<Vec<f64>>, StagesError> {
    if names.len() != 3 {
        return Err(StagesError::BadColumn {
            column: what.into(),
            message: format!("expected 3 columns (x, y, z), found {}", names.len()),
        });
    }
    names
        .iter()
        .map(|n| numeric_column(batch, n).map(|v| v.into_iter().map(|x| x * scale).collect()))
        .collect()
}

/// Heading (yaw about z) of a unit quaternion (x, y, z, w).
pub fn quaternion_yaw(x: f64, y: f64, z: f64, w: f64) -> f64 {
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

impl Stage for ImportTable {
    fn kind(&self) -> &'static str {
        "import-table"
    }
    fn version(&self) -> u32 {
        // 3: heading and body-axis conventions; headings wrapped to (-pi, pi].
        3
    }
    fn doc(&self) -> &'static str {
        "Imports a third-party recording from CSV: an IMU file and a pose file, with the column mapping, units and mounting offsets given as parameters."
    }
    fn params(&self) -> Vec<ParamSpec> {
        let unit =
            |name: &'static str, choices: &[&'static str], default: &str, doc: &'static str| {
                ParamSpec::choice(name, choices, doc).default_str(default)
            };
        vec![
            ParamSpec::string(
                "session_id",
                "the recording's name in reports; empty takes the directory's name",
            )
            .default_str(""),
            ParamSpec::string("imu_file", "the IMU CSV file in the recording's directory")
                .default_str("imu.csv"),
            ParamSpec::string(
                "pose_file",
                "the pose CSV file in the recording's directory",
            )
            .default_str("pose.csv"),
            ParamSpec::list(
                "imu_time_columns",
                ParamType::Str,
                "device time: one column, or seconds and nanoseconds",
            )
            .default_value(strings(&["t"])),
            unit(
                "imu_time_unit",
                TIME_UNITS,
                "s",
                "unit of the IMU time columns",
            ),
            ParamSpec::list("acc_columns", ParamType::Str, "accelerometer x, y, z"),
            unit(
                "acc_unit",
                &["m/s^2", "g", "mg"],
                "m/s^2",
                "accelerometer unit",
            ),
            ParamSpec::list("gyr_columns", ParamType::Str, "gyroscope x, y, z"),
            unit("gyr_unit", &["rad/s", "deg/s"], "rad/s", "gyroscope unit"),
            ParamSpec::list(
                "mag_columns",
                ParamType::Str,
                "magnetometer x, y, z; empty when there is none",
            )
            .default_value(ParamValue::List(Vec::new())),
            unit("mag_unit", &["uT", "mG"], "uT", "magnetometer unit"),
            ParamSpec::string(
                "fusion_heading_column",
                "a fused heading (yaw) column of the IMU file; empty when there is none",
            )
            .default_str(""),
            unit(
                "fusion_heading_unit",
                &["rad", "deg"],
                "rad",
                "unit of the fused heading",
            ),
            ParamSpec::list(
                "pose_time_columns",
                ParamType::Str,
                "pose time: one column, or seconds and nanoseconds",
            )
            .default_value(strings(&["t"])),
            unit(
                "pose_time_unit",
                TIME_UNITS,
                "s",
                "unit of the pose time columns",
            ),
            ParamSpec::list("pose_columns", ParamType::Str, "pose x, y")
                .default_value(strings(&["x", "y"])),
            unit("pose_unit", &["m", "cm", "mm"], "m", "pose position unit"),
            ParamSpec::list(
                "pose_quaternion_columns",
                ParamType::Str,
                "orientation quaternion x, y, z, w; or empty and a heading column",
            )
            .default_value(ParamValue::List(Vec::new())),
            ParamSpec::string(
                "pose_heading_column",
                "pose heading column, when there is no quaternion",
            )
            .default_str(""),
            unit(
                "pose_heading_unit",
                &["rad", "deg"],
                "rad",
                "unit of the pose heading column",
            ),
            ParamSpec::choice(
                "pose_heading_from",
                &["columns", "course"],
                "`columns`: the quaternion or heading column; `course`: the course over ground of the positions, for position-only ground truth (RTK, GNSS)",
            )
            .default_str("columns"),
            ParamSpec::float(
                "course_window_s",
                "span of the central difference of positions that gives the course",
            )
            .default_float(0.5)
            .range(Some(0.0), Some(60.0)),
            ParamSpec::float(
                "course_min_speed_m_s",
                "below this speed over the span the course is unknown and the last heading is held",
            )
            .default_float(0.3)
            .range(Some(0.0), None),
            ParamSpec::choice(
                "pose_heading_convention",
                &HeadingConvention::NAMES,
                "sense and zero of the pose heading (its column or its quaternion's yaw)",
            )
            .default_str("ccw-from-x"),
            ParamSpec::choice(
                "fusion_heading_convention",
                &HeadingConvention::NAMES,
                "sense and zero of the fused heading; a real BNO055's Euler heading is a compass heading (`cw-from-y` in an east-north-up frame)",
            )
            .default_str("ccw-from-x"),
            ParamSpec::choice(
                "body_axes",
                &BodyAxes::NAMES,
                "axes of the IMU vectors: `flu` (x forward, y left, z up) or `frd` (x forward, y right, z down)",
            )
            .default_str("flu"),
            ParamSpec::float(
                "imu_x_m",
                "IMU offset from the reference point of the pose, forward",
            )
            .default_float(0.0),
            ParamSpec::float("imu_y_m", "IMU offset, left").default_float(0.0),
            ParamSpec::float(
                "imu_yaw_rad",
                "rotation of the IMU's axes relative to the body",
            )
            .default_float(0.0),
            ParamSpec::float("nominal_rate_hz", "the IMU's nominal sampling rate")
                .default_float(50.0)
                .range(Some(0.1), Some(10000.0)),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "recording",
            arity: Arity::One,
            doc: "a data source: the recording's directory",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        stream_outputs()
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let files = RecordingFiles::locate(ctx)?;
        let (imu_batch, _) = import_csv(&files.imu, b',', &[])?;
        let (pose_batch, _) = import_csv(&files.pose, b',', &[])?;
        let units = source_units(ctx)?;
        let conventions = source_conventions(ctx)?;
        let imu_columns = ImuColumns::read(ctx, &imu_batch, &units, &files.imu)?;
        let mut report = IngestReport {
            session_id: files.session_id.clone(),
            source_file: file_name(&files.imu),
            ..Default::default()
        };
        let (mut imu, mut fusion) = imu_columns.streams(&conventions, &files.imu, &mut report);
        let pose = PoseColumns::read(ctx, &pose_batch, &units, &files.pose, &mut report)?;
        let mut slam = pose.stream(&conventions, &files.pose, &mut report);
        if imu.is_empty() || slam.is_empty() {
            return Err(StageError::bad_input(format!(
                "{} has no usable IMU sample or {} no usable pose",
                files.imu.display(),
                files.pose.display()
            )));
        }
        report.lines = (imu_batch.num_rows() + pose_batch.num_rows()) as u64;
        clean_imported_streams(&mut report, &mut imu, &mut fusion, &mut slam);
        report.missing_optional_topics = vec!["imu2".into(), "imu2/fusion".into(), "slider".into()];
        if imu_columns.mag.is_none() {
            report.missing_optional_topics.push("magnetometer".into());
        }
        report.source_conventions = conventions;
        let manifest = imported_manifest(ctx, &files, &report.session_id, units, imu.t_ns[0])?;
        let session = IngestedSession {
            manifest,
            imu: [imu, Stream::new(&IMU_CHANNELS)],
            fusion: [fusion, Stream::new(&FUSION_CHANNELS)],
            slam,
            report,
        };
        write_ingested(ctx, session)
    }
}

/// The recording's two files and the name its reports go by.
struct RecordingFiles {
    imu: PathBuf,
    pose: PathBuf,
    session_id: String,
}

impl RecordingFiles {
    fn locate(ctx: &StageContext<'_>) -> Result<RecordingFiles, StageError> {
        let dir = ctx
            .single_input("recording")?
            .path(xslider_pipeline::DATA_ARTIFACT)?
            .to_path_buf();
        if !dir.is_dir() {
            return Err(StageError::bad_input(format!(
                "{}: expected a directory holding `{}` and `{}`",
                dir.display(),
                ctx.string("imu_file")?,
                ctx.string("pose_file")?
            )));
        }
        let imu = dir.join(ctx.string("imu_file")?);
        let pose = dir.join(ctx.string("pose_file")?);
        let session_id = match ctx.string("session_id")? {
            "" => dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "recording".into()),
            id => id.to_owned(),
        };
        Ok(RecordingFiles {
            imu,
            pose,
            session_id,
        })
    }
}

/// A bad column's error names the file it is in, since both files may share column names.
fn in_file(path: &Path) -> impl Fn(StagesError) -> StagesError {
    let path = path.to_path_buf();
    move |e: StagesError| match e {
        StagesError::BadColumn { column, message } => StagesError::BadFile {
            path: path.clone(),
            message: format!("column `{column}`: {message}"),
        },
        other => other,
    }
}

fn source_units(ctx: &StageContext<'_>) -> Result<Units, StageError> {
    Ok(Units {
        acceleration: ctx.string("acc_unit")?.to_owned(),
        angular_rate: ctx.string("gyr_unit")?.to_owned(),
        magnetic_field: ctx.string("mag_unit")?.to_owned(),
        heading: ctx.string("pose_heading_unit")?.to_owned(),
        position: ctx.string("pose_unit")?.to_owned(),
    })
}

fn source_conventions(ctx: &StageContext<'_>) -> Result<Conventions, StageError> {
    Ok(Conventions {
        pose_heading: HeadingConvention::parse(ctx.string("pose_heading_convention")?)
            .expect("choice"),
        fusion_heading: HeadingConvention::parse(ctx.string("fusion_heading_convention")?)
            .expect("choice"),
        body_axes: BodyAxes::parse(ctx.string("body_axes")?).expect("choice"),
    })
}

/// The IMU file's columns in SI units, still on the source's body axes; the fused heading
/// still in its own unit and convention.
struct ImuColumns {
    t_ns: Vec<f64>,
    acc: Vec<Vec<f64>>,
    gyr: Vec<Vec<f64>>,
    mag: Option<Vec<Vec<f64>>>,
    fusion_heading: Option<Vec<f64>>,
    fusion_scale: f64,
}

impl ImuColumns {
    fn read(
        ctx: &StageContext<'_>,
        batch: &RecordBatch,
        units: &Units,
        path: &Path,
    ) -> Result<ImuColumns, StageError> {
        let t_ns = time_ns(
            batch,
            &ctx.strings("imu_time_columns")?,
            ctx.string("imu_time_unit")?,
        )
        .map_err(in_file(path))?;
        let acc = columns3(
            batch,
            &ctx.strings("acc_columns")?,
            "acc_columns",
            units.acceleration_to_si().expect("choice"),
        )
        .map_err(in_file(path))?;
        let gyr = columns3(
            batch,
            &ctx.strings("gyr_columns")?,
            "gyr_columns",
            units.angular_rate_to_si().expect("choice"),
        )
        .map_err(in_file(path))?;
        let mag_names = ctx.strings("mag_columns")?;
        let mag = if mag_names.is_empty() {
            None
        } else {
            Some(
                columns3(
                    batch,
                    &mag_names,
                    "mag_columns",
                    units.magnetic_field_to_si().expect("choice"),
                )
                .map_err(in_file(path))?,
            )
        };
        let fusion_column = ctx.string("fusion_heading_column")?.to_owned();
        let fusion_scale = if ctx.string("fusion_heading_unit")? == "deg" {
            std::f64::consts::PI / 180.0
        } else {
            1.0
        };
        let fusion_heading = if fusion_column.is_empty() {
            None
        } else {
            Some(numeric_column(batch, &fusion_column).map_err(in_file(path))?)
        };
        Ok(ImuColumns {
            t_ns,
            acc,
            gyr,
            mag,
            fusion_heading,
            fusion_scale,
        })
    }

    /// The IMU and fused-heading streams in xslider's conventions; a row with a missing value
    /// is rejected as a whole, and its fused heading with it.
    fn streams(
        &self,
        conventions: &Conventions,
        path: &Path,
        report: &mut IngestReport,
    ) -> (Stream, Stream) {
        let t = &self.t_ns;
        let mut imu = Stream::new(&IMU_CHANNELS);
        let mut fusion = Stream::new(&FUSION_CHANNELS);
        for row in 0..t.len() {
            let axes = |v: &[Vec<f64>]| {
                conventions
                    .body_axes
                    .to_flu([v[0][row], v[1][row], v[2][row]])
            };
            let (a, g) = (axes(&self.acc), axes(&self.gyr));
            let m = self.mag.as_deref().map(axes).unwrap_or([f64::NAN; 3]);
            let values = [a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2]];
            let finite = t[row].is_finite()
                && values[..6].iter().all(|v| v.is_finite())
                && (self.mag.is_none() || values[6..].iter().all(|v| v.is_finite()));
            if !finite {
                reject_non_finite(report, "imu", row, path);
                continue;
            }
            imu.push(t[row] as i64, t[row] as i64, &values);
            if let Some(heading) = &self.fusion_heading {
                if heading[row].is_finite() {
                    let h = conventions
                        .fusion_heading
                        .to_ccw_from_x(heading[row] * self.fusion_scale);
                    let nan = f64::NAN;
                    let values = [wrap_angle(h), nan, nan, nan, nan, nan, nan];
                    fusion.push(t[row] as i64, t[row] as i64, &values);
                }
            }
        }
        (imu, fusion)
    }
}

/// Counts a row left out for a missing or non-finite value, with its line (the header is
/// line 1) as an example.
fn reject_non_finite(report: &mut IngestReport, stream: &str, row: usize, path: &Path) {
    *report
        .rejected_lines
        .entry(format!("{stream}: missing or non-finite value"))
        .or_insert(0u64) += 1;
    report.rejected_examples.push((
        row as u64 + 2,
        "non-finite".into(),
        format!("{}: a value is missing or not finite", file_name(path)),
    ));
}

/// The pose file's columns, positions in metres; the heading in the source's convention
/// unless it is a course over ground.
struct PoseColumns {
    t_ns: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
    heading: Vec<f64>,
    from_course: bool,
}

impl PoseColumns {
    fn read(
        ctx: &StageContext<'_>,
        batch: &RecordBatch,
        units: &Units,
        path: &Path,
        report: &mut IngestReport,
    ) -> Result<PoseColumns, StageError> {
        let t_ns = time_ns(
            batch,
            &ctx.strings("pose_time_columns")?,
            ctx.string("pose_time_unit")?,
        )
        .map_err(in_file(path))?;
        let names = ctx.strings("pose_columns")?;
        if names.len() != 2 {
            return Err(StageError::bad_input(format!(
                "parameter `pose_columns` needs x and y, found {} names",
                names.len()
            )));
        }
        let scale = units.position_to_si().expect("choice");
        let metres = |name: &str| -> Result<Vec<f64>, StagesError> {
            let values = numeric_column(batch, name).map_err(in_file(path))?;
            Ok(values.iter().map(|v| v * scale).collect())
        };
        let (x, y) = (metres(&names[0])?, metres(&names[1])?);
        let quaternion = ctx.strings("pose_quaternion_columns")?;
        let from_course = ctx.string("pose_heading_from")? == "course";
        if from_course && !quaternion.is_empty() {
            return Err(StageError::bad_input(
                "`pose_heading_from: course` takes the heading from the positions: leave `pose_quaternion_columns` empty",
            ));
        }
        let heading = match quaternion.as_slice() {
            [] if from_course => course_over_ground(ctx, &t_ns, &x, &y, path, report)?,
            [qx, qy, qz, qw] => quaternion_headings(batch, [qx, qy, qz, qw], path)?,
            [] => heading_column(ctx, batch, units, path)?,
            other => {
                return Err(StageError::bad_input(format!(
                    "parameter `pose_quaternion_columns` needs 4 names (x, y, z, w), found {}",
                    other.len()
                )))
            }
        };
        Ok(PoseColumns {
            t_ns,
            x,
            y,
            heading,
            from_course,
        })
    }

    /// The pose stream in xslider's conventions; a row with a missing value is rejected.
    fn stream(&self, conventions: &Conventions, path: &Path, report: &mut IngestReport) -> Stream {
        let mut slam = Stream::new(&SLAM_CHANNELS);
        for i in 0..self.t_ns.len() {
            // A course over ground is already counter-clockwise from x.
            let h = if self.from_course {
                self.heading[i]
            } else {
                wrap_angle(conventions.pose_heading.to_ccw_from_x(self.heading[i]))
            };
            let values = [self.x[i], self.y[i], h];
            if !self.t_ns[i].is_finite() || values.iter().any(|v| !v.is_finite()) {
                reject_non_finite(report, "pose", i, path);
                continue;
            }
            slam.push(self.t_ns[i] as i64, self.t_ns[i] as i64, &values);
        }
        slam
    }
}

/// The pose heading from the course over ground; the report says how much of it was held.
fn course_over_ground(
    ctx: &StageContext<'_>,
    t_ns: &[f64],
    x: &[f64],
    y: &[f64],
    path: &Path,
    report: &mut IngestReport,
) -> Result<Vec<f64>, StageError> {
    let window_s = ctx.float("course_window_s")?;
    let min_speed = ctx.float("course_min_speed_m_s")?;
    let (heading, course) = course_heading(t_ns, x, y, window_s, min_speed).map_err(|message| {
        StagesError::BadFile {
            path: path.to_path_buf(),
            message,
        }
    })?;
    report.course_heading = Some(course);
    Ok(heading)
}

fn quaternion_headings(
    batch: &RecordBatch,
    columns: [&String; 4],
    path: &Path,
) -> Result<Vec<f64>, StagesError> {
    let q: Vec<Vec<f64>> = columns
        .iter()
        .map(|n| numeric_column(batch, n))
        .collect::<Result<_, _>>()
        .map_err(in_file(path))?;
    Ok((0..batch.num_rows())
        .map(|i| quaternion_yaw(q[0][i], q[1][i], q[2][i], q[3][i]))
        .collect())
}

fn heading_column(
    ctx: &StageContext<'_>,
    batch: &RecordBatch,
    units: &Units,
    path: &Path,
) -> Result<Vec<f64>, StageError> {
    let column = ctx.string("pose_heading_column")?;
    if column.is_empty() {
        return Err(StageError::bad_input("the pose needs a heading: set `pose_quaternion_columns` or `pose_heading_column`, or take it from the course over ground with `pose_heading_from: course` (position-only ground truth such as RTK or GNSS)"));
    }
    let scale = units.heading_to_si().expect("choice");
    Ok(numeric_column(batch, column)
        .map_err(in_file(path))?
        .into_iter()
        .map(|h| h * scale)
        .collect())
}

/// Repairs and measures each imported stream as `ingest` does its topics.
fn clean_imported_streams(
    report: &mut IngestReport,
    imu: &mut Stream,
    fusion: &mut Stream,
    slam: &mut Stream,
) {
    for (name, stream, gap) in [
        ("imu1", imu, 0.5),
        ("imu1/fusion", fusion, 0.5),
        ("slam", slam, 0.5),
    ] {
        let mut quality = TopicQuality {
            messages: stream.len() as u64,
            ..Default::default()
        };
        crate::ingest::clean_stream(stream, &mut quality, gap, 10.0);
        report.topics.insert(name.to_owned(), quality);
    }
}

fn imported_manifest(
    ctx: &StageContext<'_>,
    files: &RecordingFiles,
    session_id: &str,
    units: Units,
    start_ns: i64,
) -> Result<Manifest, StageError> {
    let mounting = ImuMounting {
        x_m: ctx.float("imu_x_m")?,
        y_m: ctx.float("imu_y_m")?,
        yaw_rad: ctx.float("imu_yaw_rad")?,
    };
    Ok(Manifest {
        format_version: FORMAT_VERSION,
        session_id: session_id.to_owned(),
        source: "recorded".into(),
        domain_index: 0,
        slider_offset_cm: 0.0,
        imus: BTreeMap::from([("imu1".to_owned(), mounting), ("imu2".to_owned(), mounting)]),
        slam_anchor: Offset2 { x_m: 0.0, y_m: 0.0 },
        units,
        // The streams are in xslider's own conventions now; the report keeps the source's.
        conventions: Conventions::default(),
        nominal_rate_hz: ctx.float("nominal_rate_hz")?,
        start_ns,
        notes: format!(
            "imported from {} and {}",
            file_name(&files.imu),
            file_name(&files.pose)
        ),
        generator: None,
    })
}

/// Headings from the course over ground: the direction of the central difference of positions
/// over `window_s`. Where the pose moves slower than `min_speed` over that span the course is
/// unknown and the last known heading is held (the first known one before any); samples held are
/// counted. Assumes forward motion: while a vehicle reverses the course is half a turn from its
/// heading.
pub fn course_heading(
    t_ns: &[f64],
    x: &[f64],
    y: &[f64],
    window_s: f64,
    min_speed: f64,
) -> Result<(Vec<f64>, CourseHeading), String> {
    let n = t_ns.len();
    if let Some(i) = (1..n).find(|&i| t_ns[i] < t_ns[i - 1]) {
        // Line numbers count the header as line 1.
        return Err(format!(
            "line {}: time goes backwards; a course over ground needs positions in time order",
            i + 2
        ));
    }
    let half = window_s * 0.5e9;
    let mut heading = vec![f64::NAN; n];
    let (mut lo, mut hi) = (0, 0);
    for i in 0..n {
        if !(t_ns[i].is_finite() && x[i].is_finite() && y[i].is_finite()) {
            continue;
        }
        while lo < i && t_ns[lo] < t_ns[i] - half {
            lo += 1;
        }
        hi = hi.max(i);
        while hi + 1 < n && t_ns[hi + 1] <= t_ns[i] + half {
            hi += 1;
        }
        let (a, b) = (lo, hi);
        let dt = (t_ns[b] - t_ns[a]) / 1e9;
        let (dx, dy) = (x[b] - x[a], y[b] - y[a]);
        if dt > 0.0 && dx.hypot(dy) / dt >= min_speed && dx.is_finite() && dy.is_finite() {
            heading[i] = dy.atan2(dx);
        }
    }
    let known = heading.iter().filter(|h| h.is_finite()).count();
    let Some(first) = heading.iter().copied().find(|h| h.is_finite()) else {
        return Err(format!(
            "the positions never move faster than {min_speed} m/s over {window_s} s: no course over ground to take a heading from"
        ));
    };
    let mut last = first;
    for h in &mut heading {
        if h.is_finite() {
            last = *h;
        } else {
            *h = last;
        }
    }
    Ok((
        heading,
        CourseHeading {
            samples: n as u64,
            held: (n - known) as u64,
            window_s,
            min_speed_m_s: min_speed,
        },
    ))
}
