//! `label-translation`: the paper's pseudo ground truth (appendix, eq. "IMU positions"). The SLAM
//! pose is of an anchor at the robot's front; it is moved to the centre of mass, and each IMU is
//! placed from its measured offset:
//!
//! r = sqrt(x^2 + y^2),  x_imu = x_com + Re{ r e^{j(phi + phi_imu)} },  y_imu = y_com + Im{ ... }
//!
//! with phi the robot's heading and phi_imu = atan2(y, x) the bearing of the IMU's offset. Labels
//! are per-step displacements of the IMU, for step k -> k+1, valid when both ends are: Cartesian
//! (dx, dy, world frame) and Polar (dd, dphi), `polar_from_displacements` over each valid stretch.
//!
//! Polar labels follow the IMU's own course, not the robot's heading: the offset IMU moves
//! sideways during an in-place turn and backwards when the robot reverses, so a distance applied
//! along the heading cannot reproduce its track. The course is a line (direction modulo pi):
//! dphi is its change since the previous step, within (-pi/2, pi/2], and dd is signed, negative
//! when the IMU moves against the course, so reversing keeps the course and flips dd instead of
//! turning by pi. The course before a sequence's first step is the robot's initial heading
//! (known to dead reckoning, as the Cartesian head's frame is). A step shorter than
//! `POLAR_MIN_STEP_M` keeps the course (its direction is noise) and carries what its signed
//! distance leaves out to the next step, so decoding with `displacements_from_polar` reproduces
//! the Cartesian track within that length at every step, whatever the sequence's length.

use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, BooleanArray, Int64Array};
use arrow_schema::{DataType, Field, Schema};
use xslider_pipeline::{Arity, InputSpec, OutputSpec, ParamSpec, Stage, StageContext, StageError};
use xslider_recording::{ImuMounting, Manifest, Offset2};

use crate::sync::wrap_angle;
use crate::table::{nullable_f64, numeric_column, read_table_columns, write_table};
use crate::StagesError;

pub struct LabelTranslation;

/// The centre of mass from the anchor's pose: p_com = p_anchor - R(phi) a.
pub fn anchor_to_com(x: f64, y: f64, phi: f64, anchor: Offset2) -> (f64, f64) {
    let (s, c) = phi.sin_cos();
    (
        x - (c * anchor.x_m - s * anchor.y_m),
        y - (s * anchor.x_m + c * anchor.y_m),
    )
}

/// The paper's equation: an IMU's world position from the centre of mass and its offset.
pub fn imu_position(x_com: f64, y_com: f64, phi: f64, mounting: &ImuMounting) -> (f64, f64) {
    LeverArm::of(mounting).place(x_com, y_com, phi)
}

/// An IMU's offset in polar form, r and phi_imu of the paper's equation, found once per IMU
/// rather than once per sample.
struct LeverArm {
    r: f64,
    bearing: f64,
}

impl LeverArm {
    fn of(mounting: &ImuMounting) -> LeverArm {
        LeverArm {
            r: mounting.x_m.hypot(mounting.y_m),
            bearing: mounting.y_m.atan2(mounting.x_m),
        }
    }

    fn place(&self, x_com: f64, y_com: f64, phi: f64) -> (f64, f64) {
        let (s, c) = (phi + self.bearing).sin_cos();
        (x_com + self.r * c, y_com + self.r * s)
    }
}

/// Steps shorter than this keep the course; the error they carry is at most this long.
pub const POLAR_MIN_STEP_M: f64 = 1e-4;

/// Polar labels (dd, dphi) of consecutive displacements, the course starting at
/// `initial_course` (module doc). Inverse: `displacements_from_polar`.
pub fn polar_from_displacements(
    dx: &[f64],
    dy: &[f64],
    initial_course: f64,
) -> (Vec<f64>, Vec<f64>) {
    let (mut dd, mut dphi) = (Vec::with_capacity(dx.len()), Vec::with_capacity(dx.len()));
    let mut course = initial_course;
    let mut carry = (0.0, 0.0);
    for (&x, &y) in dx.iter().zip(dy) {
        let (ex, ey) = (x + carry.0, y + carry.1);
        let mut turn = 0.0;
        if ex.hypot(ey) >= POLAR_MIN_STEP_M {
            turn = wrap_angle(ey.atan2(ex) - course);
            // The course is a line: turn by less than a quarter and travel backwards instead.
            if turn > std::f64::consts::FRAC_PI_2 {
                turn -= std::f64::consts::PI;
            } else if turn <= -std::f64::consts::FRAC_PI_2 {
                turn += std::f64::consts::PI;
            }
        }
        // The same operations as the decoder, so that both follow the same course bits.
        course = wrap_angle(course + turn);
        let (s, c) = course.sin_cos();
        let along = ex * c + ey * s;
        carry = (ex - along * c, ey - along * s);
        dd.push(along);
        dphi.push(turn);
    }
    (dd, dphi)
}

/// Displacements from Polar labels: the course turns by dphi, then the IMU moves dd along it.
/// This is how `predict` integrates the Polar head.
pub fn displacements_from_polar(
    dd: &[f64],
    dphi: &[f64],
    initial_course: f64,
) -> (Vec<f64>, Vec<f64>) {
    let mut course = initial_course;
    dd.iter()
        .zip(dphi)
        .map(|(&d, &turn)| {
            course = wrap_angle(course + turn);
            let (s, c) = course.sin_cos();
            (d * c, d * s)
        })
        .unzip()
}

pub fn valid_column(batch: &RecordBatch) -> Result<Vec<bool>, StagesError> {
    crate::table::bool_column(batch, "valid")
}

pub use crate::table::int64_column as int_column;

pub fn translate_labels(
    synced: &RecordBatch,
    manifest: &Manifest,
) -> Result<RecordBatch, StagesError> {
    let t = int_column(synced, "t_ns")?;
    let valid = valid_column(synced)?;
    let (ax, ay, heading) = (
        numeric_column(synced, "slam_x_m")?,
        numeric_column(synced, "slam_y_m")?,
        numeric_column(synced, "slam_heading_rad")?,
    );
    let n = t.len();
    let mut com_x = Vec::with_capacity(n);
    let mut com_y = Vec::with_capacity(n);
    for i in 0..n {
        let (x, y) = anchor_to_com(ax[i], ay[i], heading[i], manifest.slam_anchor);
        com_x.push(x);
        com_y.push(y);
    }
    let step_valid: Vec<bool> = (0..n)
        .map(|i| i + 1 < n && valid[i] && valid[i + 1])
        .collect();
    // Each IMU's columns first, then the table in its column order, every vector moved in.
    let mut imu_columns = Vec::new();
    for name in ["imu1", "imu2"] {
        let mounting = manifest
            .imus
            .get(name)
            .ok_or_else(|| StagesError::BadColumn {
                column: name.into(),
                message: "the manifest has no mounting for it".into(),
            })?;
        let arm = LeverArm::of(mounting);
        let (mut px, mut py) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..n {
            let (x, y) = arm.place(com_x[i], com_y[i], heading[i]);
            px.push(x);
            py.push(y);
        }
        let dx: Vec<f64> = (0..n)
            .map(|i| {
                if step_valid[i] {
                    px[i + 1] - px[i]
                } else {
                    f64::NAN
                }
            })
            .collect();
        let dy: Vec<f64> = (0..n)
            .map(|i| {
                if step_valid[i] {
                    py[i + 1] - py[i]
                } else {
                    f64::NAN
                }
            })
            .collect();
        let (dd, dphi) = polar_over_stretches(&dx, &dy, &heading, &step_valid);
        for (column, values) in [
            ("x_m", px),
            ("y_m", py),
            ("dx_m", dx),
            ("dy_m", dy),
            ("dd_m", dd),
            ("dphi_rad", dphi),
        ] {
            imu_columns.push((format!("{name}_{column}"), values));
        }
    }
    let mut fields = vec![
        Field::new("t_ns", DataType::Int64, false),
        Field::new("valid", DataType::Boolean, false),
    ];
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from(t)),
        Arc::new(BooleanArray::from(step_valid)),
    ];
    let pose = [
        ("com_x_m".to_owned(), com_x),
        ("com_y_m".to_owned(), com_y),
        ("heading_rad".to_owned(), heading),
    ];
    for (name, values) in pose.into_iter().chain(imu_columns) {
        fields.push(Field::new(name, DataType::Float64, true));
        columns.push(nullable_f64(values));
    }
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(fields)),
        columns,
    )?)
}

/// Per-step Polar labels, each valid stretch's course starting at the heading where it starts.
fn polar_over_stretches(
    dx: &[f64],
    dy: &[f64],
    heading: &[f64],
    step_valid: &[bool],
) -> (Vec<f64>, Vec<f64>) {
    let n = dx.len();
    let (mut dd, mut dphi) = (vec![f64::NAN; n], vec![f64::NAN; n]);
    let mut start = 0;
    while start < n {
        if !step_valid[start] {
            start += 1;
            continue;
        }
        let mut end = start;
        while end < n && step_valid[end] {
            end += 1;
        }
        let (d, p) = polar_from_displacements(&dx[start..end], &dy[start..end], heading[start]);
        dd[start..end].copy_from_slice(&d);
        dphi[start..end].copy_from_slice(&p);
        start = end;
    }
    (dd, dphi)
}

impl Stage for LabelTranslation {
    fn kind(&self) -> &'static str {
        "label-translation"
    }
    fn version(&self) -> u32 {
        // 2: Polar labels follow the IMU's course with a signed distance (they were the step's
        // length applied along the robot's heading, which turns and reverses wrongly).
        2
    }
    fn doc(&self) -> &'static str {
        "Moves the SLAM anchor's pose to the centre of mass, places each IMU from its measured offset (the paper's eq.), and derives per-step Cartesian (dx, dy) and Polar (dd signed along the IMU's course, dphi the course's change) labels."
    }
    fn params(&self) -> Vec<ParamSpec> {
        Vec::new()
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "synced",
            arity: Arity::One,
            doc: "a `sync` node",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![OutputSpec {
            name: "labels",
            format: "parquet",
            doc: "t_ns, valid (step k->k+1), com_x_m, com_y_m, heading_rad, imuN_x_m, imuN_y_m, imuN_dx_m, imuN_dy_m, imuN_dd_m, imuN_dphi_rad",
        }]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let input = ctx.single_input("synced")?;
        let synced = read_table_columns(
            input.path("synced")?,
            &["t_ns", "valid", "slam_x_m", "slam_y_m", "slam_heading_rad"],
        )?;
        let manifest_path = input.path("manifest")?;
        let manifest: Manifest =
            serde_json::from_slice(&std::fs::read(manifest_path)?).map_err(|e| {
                StagesError::BadFile {
                    path: manifest_path.to_path_buf(),
                    message: e.to_string(),
                }
            })?;
        let labels = translate_labels(&synced, &manifest)?;
        let (dx, dy) = (
            numeric_column(&labels, "imu2_dx_m")?,
            numeric_column(&labels, "imu2_dy_m")?,
        );
        let com_path: f64 = numeric_column(&labels, "com_x_m")?
            .windows(2)
            .zip(numeric_column(&labels, "com_y_m")?.windows(2))
            .map(|(x, y)| (x[1] - x[0]).hypot(y[1] - y[0]))
            .filter(|d| d.is_finite())
            .sum();
        let imu2_path: f64 = dx
            .iter()
            .zip(&dy)
            .map(|(x, y)| x.hypot(*y))
            .filter(|d| d.is_finite())
            .sum();
        ctx.metric("imu2_path_m", imu2_path);
        ctx.metric("com_path_m", com_path);
        let path = ctx.create_output("labels");
        write_table(&path, &labels)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn the_anchor_in_front_moves_back_to_the_centre_of_mass() {
        let anchor = Offset2 {
            x_m: 0.12,
            y_m: 0.0,
        };
        // Facing +y, the anchor is 12 cm north of the centre of mass.
        let (x, y) = anchor_to_com(1.0, 2.12, FRAC_PI_2, anchor);
        assert!((x - 1.0).abs() < 1e-12 && (y - 2.0).abs() < 1e-12);
    }

    #[test]
    fn imu_positions_follow_the_papers_equation() {
        let m = ImuMounting {
            x_m: 0.03,
            y_m: -0.04,
            yaw_rad: 0.3,
        };
        // Heading 0: the offset is added as it is; heading pi/2: rotated a quarter turn.
        let (x, y) = imu_position(1.0, 1.0, 0.0, &m);
        assert!((x - 1.03).abs() < 1e-12 && (y - 0.96).abs() < 1e-12);
        let (x, y) = imu_position(0.0, 0.0, FRAC_PI_2, &m);
        assert!((x - 0.04).abs() < 1e-12 && (y - 0.03).abs() < 1e-12);
        // Spinning in place, the IMU moves on a circle of radius r around the centre of mass.
        for k in 0..16 {
            let (x, y) = imu_position(0.5, -0.5, k as f64 * 0.4, &m);
            assert!(((x - 0.5).hypot(y + 0.5) - 0.05).abs() < 1e-12);
        }
    }

    fn decoded(dx: &[f64], dy: &[f64], course: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let (dd, dphi) = polar_from_displacements(dx, dy, course);
        let (x, y) = displacements_from_polar(&dd, &dphi, course);
        (dd, dphi, x, y)
    }

    #[test]
    fn polar_labels_keep_the_course_when_reversing_and_follow_it_sideways() {
        // Forward along +x, then back: the course stays, the distance turns negative.
        let (dx, dy) = ([0.01, 0.01, -0.01, -0.01], [0.0; 4]);
        let (dd, dphi, x, y) = decoded(&dx, &dy, 0.0);
        assert_eq!(dd, vec![0.01, 0.01, -0.01, -0.01]);
        assert_eq!(dphi, vec![0.0; 4]);
        assert_eq!((x, y), (dx.to_vec(), dy.to_vec()));
        // An IMU ahead of the centre in a turn in place moves sideways: from a course along the
        // heading (+x) the first step turns it a quarter, then it turns with the robot.
        let m = ImuMounting {
            x_m: 0.066,
            y_m: -0.02,
            yaw_rad: 0.0,
        };
        let positions: Vec<(f64, f64)> = (0..=40)
            .map(|k| imu_position(0.0, 0.0, k as f64 * 0.02, &m))
            .collect();
        let dx: Vec<f64> = positions.windows(2).map(|p| p[1].0 - p[0].0).collect();
        let dy: Vec<f64> = positions.windows(2).map(|p| p[1].1 - p[0].1).collect();
        let (_, dphi, x, y) = decoded(&dx, &dy, 0.0);
        for (k, turn) in dphi.iter().enumerate().skip(1) {
            assert!((turn - 0.02).abs() < 1e-9, "{k}: {turn}");
        }
        for k in 0..dx.len() {
            assert!((x[k] - dx[k]).abs() < 1e-15 && (y[k] - dy[k]).abs() < 1e-15);
        }
    }

    #[test]
    fn short_steps_keep_the_course_and_carry_what_they_leave_out() {
        // Jitter below the threshold in every direction, then a step along y.
        let dx = [4e-5, -3e-5, 2e-5, 0.0, 0.0];
        let dy = [3e-5, 5e-5, -6e-5, 0.01, 0.01];
        let (dd, dphi, x, y) = decoded(&dx, &dy, 0.0);
        assert_eq!(&dphi[..3], &[0.0; 3]);
        assert!(dd[..3].iter().all(|d| d.abs() < POLAR_MIN_STEP_M));
        let (mut ex, mut ey) = (0.0, 0.0);
        for k in 0..dx.len() {
            ex += x[k] - dx[k];
            ey += y[k] - dy[k];
            assert!(ex.hypot(ey) < POLAR_MIN_STEP_M, "{k}: {ex} {ey}");
        }
    }
}
