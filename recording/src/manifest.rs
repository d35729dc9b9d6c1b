use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::RecordingError;

pub const FORMAT_VERSION: u32 = 1;

/// Where a sensor sits relative to the robot's centre of mass, in the body frame (x forward,
/// y left), and how its axes are turned about z. The paper's offset radius and angle of
/// eq. (IMU positions) are `hypot(x_m, y_m)` and `atan2(y_m, x_m)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuMounting {
    pub x_m: f64,
    pub y_m: f64,
    /// Rotation of the sensor's axes relative to the body axes.
    pub yaw_rad: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Offset2 {
    pub x_m: f64,
    pub y_m: f64,
}

/// The units the messages are in; ingest converts them to SI (m/s^2, rad/s, uT, rad, m).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Units {
    pub acceleration: String,
    pub angular_rate: String,
    pub magnetic_field: String,
    pub heading: String,
    pub position: String,
}

impl Units {
    /// The BNO055's defaults (m/s^2, deg/s, uT, degrees) and SLAM in metres.
    pub fn bno055() -> Units {
        Units {
            acceleration: "m/s^2".into(),
            angular_rate: "deg/s".into(),
            magnetic_field: "uT".into(),
            heading: "deg".into(),
            position: "m".into(),
        }
    }
    pub fn acceleration_to_si(&self) -> Option<f64> {
        match self.acceleration.as_str() {
            "m/s^2" => Some(1.0),
            "g" => Some(9.80665),
            "mg" => Some(9.80665e-3),
            _ => None,
        }
    }
    pub fn angular_rate_to_si(&self) -> Option<f64> {
        match self.angular_rate.as_str() {
            "rad/s" => Some(1.0),
            "deg/s" => Some(std::f64::consts::PI / 180.0),
            _ => None,
        }
    }
    pub fn magnetic_field_to_si(&self) -> Option<f64> {
        match self.magnetic_field.as_str() {
            "uT" => Some(1.0),
            "mG" => Some(0.1),
            _ => None,
        }
    }
    pub fn heading_to_si(&self) -> Option<f64> {
        match self.heading.as_str() {
            "rad" => Some(1.0),
            "deg" => Some(std::f64::consts::PI / 180.0),
            _ => None,
        }
    }
    pub fn position_to_si(&self) -> Option<f64> {
        match self.position.as_str() {
            "m" => Some(1.0),
            "cm" => Some(0.01),
            "mm" => Some(0.001),
            _ => None,
        }
    }
}

/// How a heading is measured: its sense of rotation seen from above, and the axis of the
/// position frame it starts from. Inside xslider every heading is `ccw-from-x` in radians (the
/// robotics convention, REP-103). In an east-north-up frame a compass heading, such as a real
/// BNO055's Euler heading, is `cw-from-y`; in a frame whose x points north it is `cw-from-x`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeadingConvention {
    #[default]
    CcwFromX,
    CwFromX,
    CcwFromY,
    CwFromY,
}

impl HeadingConvention {
    pub const NAMES: [&'static str; 4] = ["ccw-from-x", "cw-from-x", "ccw-from-y", "cw-from-y"];

    pub fn parse(name: &str) -> Option<HeadingConvention> {
        let all = [Self::CcwFromX, Self::CwFromX, Self::CcwFromY, Self::CwFromY];
        Self::NAMES.iter().position(|n| *n == name).map(|i| all[i])
    }

    /// A heading in this convention (radians) as xslider's counter-clockwise one from x.
    pub fn to_ccw_from_x(self, heading_rad: f64) -> f64 {
        let quarter = std::f64::consts::FRAC_PI_2;
        match self {
            Self::CcwFromX => heading_rad,
            Self::CwFromX => -heading_rad,
            Self::CcwFromY => heading_rad + quarter,
            Self::CwFromY => quarter - heading_rad,
        }
    }
}

/// The axes a sensor's vectors are given in, relative to the sensor's mounting frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BodyAxes {
    /// x forward, y left, z up: xslider's own.
    #[default]
    Flu,
    /// x forward, y right, z down (aerospace, NED-style bodies).
    Frd,
}

impl BodyAxes {
    pub const NAMES: [&'static str; 2] = ["flu", "frd"];

    pub fn parse(name: &str) -> Option<BodyAxes> {
        match name {
            "flu" => Some(BodyAxes::Flu),
            "frd" => Some(BodyAxes::Frd),
            _ => None,
        }
    }

    /// A vector in these axes as xslider's forward-left-up one.
    pub fn to_flu(self, v: [f64; 3]) -> [f64; 3] {
        match self {
            BodyAxes::Flu => v,
            // A half turn about x.
            BodyAxes::Frd => [v[0], -v[1], -v[2]],
        }
    }
}

/// The conventions of a session's headings and sensor vectors. A manifest without them means
/// xslider's own (`ccw-from-x`, `flu`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Conventions {
    /// The SLAM (or other ground-truth) pose heading.
    #[serde(default)]
    pub pose_heading: HeadingConvention,
    /// The on-chip fusion's heading.
    #[serde(default)]
    pub fusion_heading: HeadingConvention,
    /// The axes of the IMU vectors (acc, gyr, mag, and fusion's lin_acc and gravity).
    #[serde(default)]
    pub body_axes: BodyAxes,
}

/// One measurement session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    pub session_id: String,
    /// `simulated` or `recorded`.
    pub source: String,
    /// The slider's domain index, 0..=7.
    pub domain_index: u32,
    /// IMU2's slider offset from the centre of mass along body x.
    pub slider_offset_cm: f64,
    /// `imu1` (stationary reference) and `imu2` (on the slider).
    pub imus: BTreeMap<String, ImuMounting>,
    /// The SLAM anchor (front of the robot) relative to the centre of mass.
    pub slam_anchor: Offset2,
    pub units: Units,
    #[serde(default)]
    pub conventions: Conventions,
    pub nominal_rate_hz: f64,
    /// Device time of the session's start, ns since the Unix epoch.
    pub start_ns: i64,
    #[serde(default)]
    pub notes: String,
    /// Whatever produced the session (simulator version, seed and settings).
    #[serde(default)]
    pub generator: Option<serde_json::Value>,
}

/// Reads and checks a manifest; every problem names the manifest's path and key.
pub fn validate_manifest(path: &Path) -> Result<Manifest, RecordingError> {
    let bad = |message: String| RecordingError::BadManifest {
        path: path.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let manifest: Manifest = serde_json::from_str(&text)
        .map_err(|e| bad(format!("line {} column {}: {e}", e.line(), e.column())))?;
    if manifest.format_version != FORMAT_VERSION {
        return Err(bad(format!(
            "format_version {} is not supported (expected {FORMAT_VERSION})",
            manifest.format_version
        )));
    }
    let units = &manifest.units;
    let checks = [
        (
            "units.acceleration",
            units.acceleration_to_si().is_some(),
            &units.acceleration,
            "m/s^2, g or mg",
        ),
        (
            "units.angular_rate",
            units.angular_rate_to_si().is_some(),
            &units.angular_rate,
            "rad/s or deg/s",
        ),
        (
            "units.magnetic_field",
            units.magnetic_field_to_si().is_some(),
            &units.magnetic_field,
            "uT or mG",
        ),
        (
            "units.heading",
            units.heading_to_si().is_some(),
            &units.heading,
            "rad or deg",
        ),
        (
            "units.position",
            units.position_to_si().is_some(),
            &units.position,
            "m, cm or mm",
        ),
    ];
    for (key, ok, found, expected) in checks {
        if !ok {
            return Err(bad(format!(
                "{key}: unknown unit `{found}`, expected {expected}"
            )));
        }
    }
    if manifest.domain_index > 7 {
        return Err(bad(format!(
            "domain_index: {} is not a slider position (0 to 7)",
            manifest.domain_index
        )));
    }
    for name in ["imu1", "imu2"] {
        let Some(m) = manifest.imus.get(name) else {
            return Err(bad(format!("imus: missing `{name}`")));
        };
        // Offsets beyond a metre are not on a 35 cm robot: almost certainly centimetres given as metres.
        if !(m.x_m.abs() < 1.0 && m.y_m.abs() < 1.0) {
            return Err(bad(format!("imus.{name}: offset ({}, {}) m is not on the robot (expected metres, |x|, |y| < 1)", m.x_m, m.y_m)));
        }
        if !m.yaw_rad.is_finite() {
            return Err(bad(format!(
                "imus.{name}.yaw_rad: {} is not an angle",
                m.yaw_rad
            )));
        }
    }
    if let Some(other) = manifest.imus.keys().find(|k| *k != "imu1" && *k != "imu2") {
        return Err(bad(format!(
            "imus: unknown sensor `{other}` (expected imu1 and imu2)"
        )));
    }
    if !(manifest.nominal_rate_hz > 0.0 && manifest.nominal_rate_hz < 10_000.0) {
        return Err(bad(format!(
            "nominal_rate_hz: {} is not a sampling rate",
            manifest.nominal_rate_hz
        )));
    }
    Ok(manifest)
}
