//! `domain-shift`: the paper's Wasserstein analysis, and the quantities a lever arm changes.
//!
//! Per domain and quantity, the empirical distribution of one scalar per synced sample; between
//! every two domains, the 1D Wasserstein distance of those distributions, as
//! `scipy.stats.wasserstein_distance` defines it (the area between the two empirical CDFs).
//!
//! An accelerometer at `r` from the point the robot turns about (body frame) reads
//! `f = R^T (a_c - g) + alpha x r + omega x (omega x r)` plus its own errors. Moving IMU2 along
//! the slider changes `r` only, so only the last two terms carry the domain: the centripetal
//! `-omega^2 r` (along the offset) and the tangential `alpha r` (across it), both horizontal for
//! a level robot turning about z. One centimetre at a 1.7 rad/s turn is 0.03 m/s^2, and only
//! while turning. The `quantities` parameter picks what is compared:
//!
//! | quantity | per sample | why |
//! |---|---|---|
//! | `acc_norm` | `|f|` of the `imu` chip | the paper's (Fig. raw acceleration). Gravity dominates it: the lever-arm terms are horizontal and enter `sqrt(g^2 + h^2)` only at second order, `h^2 / 2g`, so a 3 cm/s^2 term moves it by 0.05 mm/s^2 |
//! | `horizontal_specific_force` | `hypot(f_x, f_y)` of the `imu` chip | where the centripetal and tangential terms live, at first order. Invariant to the chip's mounting yaw, so no manifest is needed |
//! | `imu_difference` | `|f2 - f1|`, both turned into body axes by their manifest yaw | the common centre acceleration and gravity cancel; what is left is `alpha x b + omega x (omega x b)` with the baseline `b = r2 - r1`, plus the two chips' bias, scale and noise differences |
//! | `radial_difference` | `(f2 - f1) . b / |b|` | the gyro-free centripetal proxy: along the baseline the tangential term vanishes and the rigid-body part is exactly `-|omega_perp|^2 |b|`, so no gyroscope is needed to isolate the centripetal term |
//!
//! Gravity leakage into `horizontal_specific_force`: a tilt `theta` of the chip's z axis from the
//! vertical puts `g sin(theta)`, 0.17 m/s^2 per degree, into the horizontal components, several
//! times the lever-arm term per centimetre. It lowers the contrast without creating a shift: the
//! static tilt and the pitch and roll that follow the centre's acceleration belong to
//! the chassis, the same in every domain of one platform, so they move every domain's
//! distribution alike and dilute the W1 between domains (a fixed offset inside the norm); a
//! session's own floor slopes and turn-on bias do differ between sessions and set
//! the floor under which a lever-arm shift cannot be seen. The differences cancel gravity (both
//! chips ride one rigid platform) up to a chip's own tilt against the platform, which the
//! manifest does not record, and a residual timing offset `dt` between the chips, which turns
//! the common jerk into `jerk * dt` of difference.
//!
//! How a shift grows: per quantity, the Spearman rank correlation of the off-diagonal cells
//! `W1(i, j)`, `i < j`, with `|i - j|`, and, where every manifest gives IMU2's offset, with
//! `|d_i - d_j|`, `d_i` the distance of domain i's IMU2 from the centre (the manifest's offsets are
//! relative to it). A shift that follows the lever arm grows with the latter; with the centre
//! inside the slider's range the two disagree, because domains mirror about it. The differences'
//! lever arm is the chips' baseline `|b|`, not IMU2's distance from the centre, so for them the
//! correlation with `| |b|_i - |b|_j |` is reported too.
//!
//! Metrics: `w1.<quantity>.<a>_<b>` for every pair of domains `a < b`,
//! `w1.<quantity>.spearman_index`, `w1.<quantity>.spearman_centre_distance`,
//! `w1.<quantity>.spearman_baseline` (differences only; each Spearman only where it is defined,
//! which takes three domains), `centre_distance_m.<domain>`, and for `acc_norm` the paper's
//! adjacent-domain keys `w_<a>_<a+1>`.

use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Float64Array, StringArray};
use arrow_schema::{DataType, Field, Schema};
use rayon::prelude::*;
use xslider_pipeline::{
    Arity, InputArtifacts, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Stage,
    StageContext, StageError,
};
use xslider_recording::{ImuMounting, Manifest};

use crate::describe::quantile_sorted;
use crate::domain::{all_whole, domain_column, domain_label, input_domain};
use crate::label::valid_column;
use crate::table::{numeric_column, read_table_columns, write_table};
use crate::StagesError;

pub struct DomainShift;

/// What `domain-shift` compares across domains (see the module doc for the physics of each).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShiftQuantity {
    AccNorm,
    HorizontalSpecificForce,
    ImuDifference,
    RadialDifference,
}

impl ShiftQuantity {
    pub const ALL: [ShiftQuantity; 4] = [
        ShiftQuantity::AccNorm,
        ShiftQuantity::HorizontalSpecificForce,
        ShiftQuantity::ImuDifference,
        ShiftQuantity::RadialDifference,
    ];
    pub fn name(self) -> &'static str {
        match self {
            ShiftQuantity::AccNorm => "acc_norm",
            ShiftQuantity::HorizontalSpecificForce => "horizontal_specific_force",
            ShiftQuantity::ImuDifference => "imu_difference",
            ShiftQuantity::RadialDifference => "radial_difference",
        }
    }
    pub fn from_name(name: &str) -> Option<ShiftQuantity> {
        ShiftQuantity::ALL.into_iter().find(|q| q.name() == name)
    }
    /// The differences need both chips and their mountings; the others read one chip.
    fn needs_both_imus(self) -> bool {
        matches!(
            self,
            ShiftQuantity::ImuDifference | ShiftQuantity::RadialDifference
        )
    }
}

/// One chip's acceleration at the valid samples, in its own sensor axes (m/s^2).
pub type Acceleration = [Vec<f64>; 3];

/// Both chips of one domain at the same instants, with their mountings from the manifest.
pub struct ImuPair<'a> {
    pub imu1: (&'a Acceleration, &'a ImuMounting),
    pub imu2: (&'a Acceleration, &'a ImuMounting),
}

/// Sensor axes into body axes: the sensor frame is the body frame turned by the mounting yaw.
fn sensor_to_body(v: [f64; 3], yaw_rad: f64) -> [f64; 3] {
    let (s, c) = yaw_rad.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
}

fn body_difference(pair: &ImuPair<'_>, k: usize) -> [f64; 3] {
    let at = |(acc, mounting): (&Acceleration, &ImuMounting)| {
        sensor_to_body([acc[0][k], acc[1][k], acc[2][k]], mounting.yaw_rad)
    };
    let (f1, f2) = (at(pair.imu1), at(pair.imu2));
    [f2[0] - f1[0], f2[1] - f1[1], f2[2] - f1[2]]
}

/// The mean body-x specific force of one chip while the robot turns (|yaw rate| above a
/// threshold) less its mean while it does not, with the same difference of the mean squared yaw
/// rate. The difference cancels what is constant over a session (the chip's tilt against the
/// vertical, its bias), which differs between domains as much as the lever arm does; what
/// remains is signed and linear in the chip's offset along body x: a rigid body's centripetal
/// term is `-omega^2 r_x`, so across domains the values fall on a line of slope
/// `-(E[omega^2 | turning] - E[omega^2 | not])` against the offset, and domains mirrored about
/// the turning centre give mirrored values, not equal ones.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TurningForce {
    pub mean_body_x_mps2: f64,
    pub mean_omega_squared: f64,
    pub samples: usize,
}

pub fn turning_force(
    acc: &Acceleration,
    yaw_rate: &[f64],
    mounting_yaw_rad: f64,
    threshold_rad_s: f64,
) -> Option<TurningForce> {
    // (sum of body-x force, sum of omega^2, count), turning and not.
    let mut sums = [(0.0, 0.0, 0usize); 2];
    for (k, w) in yaw_rate.iter().enumerate() {
        let f = [acc[0][k], acc[1][k], acc[2][k]];
        if !w.is_finite() || f.iter().any(|v| !v.is_finite()) {
            continue;
        }
        let group = &mut sums[usize::from(w.abs() > threshold_rad_s)];
        group.0 += sensor_to_body(f, mounting_yaw_rad)[0];
        group.1 += w * w;
        group.2 += 1;
    }
    let [(f0, w0, n0), (f1, w1, n1)] = sums;
    (n0 > 0 && n1 > 0).then(|| TurningForce {
        mean_body_x_mps2: f1 / n1 as f64 - f0 / n0 as f64,
        mean_omega_squared: w1 / n1 as f64 - w0 / n0 as f64,
        samples: n1,
    })
}

/// The least-squares slope of `y` against `x`; None for fewer than two distinct `x`.
fn slope(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|v| (v - mx) * (v - mx)).sum();
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    (x.len() >= 2 && sxx > 0.0).then(|| sxy / sxx)
}

/// The quantity's value at every sample. `selected` is the `imu` chip; `pair` is required for
/// the differences.
pub fn quantity_samples(
    quantity: ShiftQuantity,
    selected: &Acceleration,
    pair: Option<&ImuPair<'_>>,
) -> Vec<f64> {
    let n = selected[0].len();
    match quantity {
        ShiftQuantity::AccNorm => (0..n)
            .map(|k| {
                (selected[0][k].powi(2) + selected[1][k].powi(2) + selected[2][k].powi(2)).sqrt()
            })
            .collect(),
        ShiftQuantity::HorizontalSpecificForce => (0..n)
            .map(|k| selected[0][k].hypot(selected[1][k]))
            .collect(),
        ShiftQuantity::ImuDifference => {
            let pair = pair.expect("the differences are given both chips");
            (0..pair.imu1.0[0].len())
                .map(|k| {
                    let d = body_difference(pair, k);
                    (d[0].powi(2) + d[1].powi(2) + d[2].powi(2)).sqrt()
                })
                .collect()
        }
        ShiftQuantity::RadialDifference => {
            let pair = pair.expect("the differences are given both chips");
            let (m1, m2) = (pair.imu1.1, pair.imu2.1);
            // Both chips sit at one height on the platform, so the baseline is horizontal.
            let (bx, by) = (m2.x_m - m1.x_m, m2.y_m - m1.y_m);
            let length = bx.hypot(by);
            (0..pair.imu1.0[0].len())
                .map(|k| {
                    let d = body_difference(pair, k);
                    (d[0] * bx + d[1] * by) / length
                })
                .collect()
        }
    }
}

/// W1 between two empirical distributions: integral of |U(x) - V(x)| over x, with sorted, finite
/// inputs.
///
/// One sample is taken per step, the smaller head (`u`'s on a tie), so that no branch depends on
/// which: the two samples interleave at random, and a branch would be mispredicted every other
/// step (this walk takes half the time of one over distinct values on interpolated samples).
/// The CDFs' difference is kept as its exact numerator, `i * nv - j * nu` over `nu * nv` (an
/// integer below 2^53, so exact in an f64, for samples of up to 94 million values each), which
/// one division turns into the distance at the end: a step costs no division and each term
/// rounds once, where `i / nu - j / nv` rounded three times. A tie adds `|U - V| * 0`, so the
/// nonzero terms are those of the walk over distinct values, in its order: the same bits as the
/// definition.
pub fn wasserstein_1d(u: &[f64], v: &[f64]) -> f64 {
    if u.is_empty() || v.is_empty() {
        return f64::NAN;
    }
    let (nu, nv) = (u.len() as i64, v.len() as i64);
    let (mut i, mut j) = (0usize, 0usize);
    // (U - V) * nu * nv at the current point.
    let mut gap = 0i64;
    let mut x = u[0].min(v[0]);
    let mut total = 0.0;
    while i < u.len() && j < v.len() {
        let (a, b) = (u[i], v[j]);
        let take_u = a <= b;
        // Samples are finite, so `min` is the head taken.
        let next = a.min(b);
        total += gap.abs() as f64 * (next - x);
        x = next;
        i += take_u as usize;
        j += !take_u as usize;
        gap += if take_u { nv } else { -nu };
    }
    // One sample is used up, its CDF at 1; the other's tail goes alone.
    for &next in &u[i..] {
        total += gap.abs() as f64 * (next - x);
        x = next;
        gap += nv;
    }
    for &next in &v[j..] {
        total += gap.abs() as f64 * (next - x);
        x = next;
        gap -= nu;
    }
    total / (nu as f64 * nv as f64)
}

/// The n x n matrix of W1 between sorted samples. The distance is symmetric bit for bit (the same
/// sums in the same order), so each pair is computed once; the pairs are independent, so they
/// run side by side with the same result at any thread count.
pub fn wasserstein_matrix<S: AsRef<[f64]> + Sync>(sorted: &[S]) -> Vec<Vec<f64>> {
    let n = sorted.len();
    let pairs: Vec<(usize, usize)> = (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .collect();
    let distances: Vec<f64> = pairs
        .par_iter()
        .map(|&(i, j)| wasserstein_1d(sorted[i].as_ref(), sorted[j].as_ref()))
        .collect();
    let mut matrix = vec![vec![0.0; n]; n];
    for (&(i, j), w) in pairs.iter().zip(distances) {
        matrix[i][j] = w;
        matrix[j][i] = w;
    }
    matrix
}

pub use xslider_stats::spearman;

/// Spearman of the off-diagonal cells `matrix[i][j]`, `i < j`, with `|coordinate_i - coordinate_j|`.
pub fn shift_growth(matrix: &[Vec<f64>], coordinates: &[f64]) -> Option<f64> {
    let (mut w, mut apart) = (Vec::new(), Vec::new());
    for i in 0..matrix.len() {
        for j in i + 1..matrix.len() {
            w.push(matrix[i][j]);
            apart.push((coordinates[i] - coordinates[j]).abs());
        }
    }
    spearman(&w, &apart)
}

fn bad_input(message: String) -> StageError {
    StageError::bad_input(message)
}

fn read_acceleration(
    synced: &RecordBatch,
    imu: &str,
    valid: &[bool],
) -> Result<Acceleration, StageError> {
    let mut out: Acceleration = Default::default();
    for (axis, column) in ["acc_x", "acc_y", "acc_z"].iter().zip(out.iter_mut()) {
        let values = numeric_column(synced, &format!("{imu}_{axis}"))?;
        *column = values
            .iter()
            .zip(valid)
            .filter(|(_, ok)| **ok)
            .map(|(v, _)| *v)
            .collect();
    }
    Ok(out)
}

fn read_manifest(path: &std::path::Path) -> Result<Manifest, StageError> {
    let bytes = std::fs::read(path)?;
    serde_json::from_slice(&bytes).map_err(|e| {
        StagesError::BadFile {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
        .into()
    })
}

/// Which input stands for each domain in the matrix: the one of its lowest repetition (the
/// only one without a `repetition` axis), in the inputs' order.
fn day_references(domains: &[f64], repetitions: &[Option<f64>]) -> Result<Vec<usize>, StageError> {
    let mut best: Vec<usize> = Vec::new();
    for i in 0..domains.len() {
        match best.iter_mut().find(|j| domains[**j] == domains[i]) {
            None => best.push(i),
            Some(j) => match (repetitions[*j], repetitions[i]) {
                (Some(a), Some(b)) if a != b => {
                    if b < a {
                        *j = i;
                    }
                }
                _ => {
                    return Err(bad_input(format!(
                        "domain {} comes twice at the same repetition: gather over `repetition` too, or give each input its own domain",
                        domain_label(domains[i])
                    )))
                }
            },
        }
    }
    best.sort_unstable();
    Ok(best)
}

/// The day-to-day baseline: per quantity, the Wasserstein distance between each domain's
/// reference day and every other repetition of the same domain, `w1.<quantity>.day.<d>_<r>`,
/// and the largest, `w1.<quantity>.day_max`. A cross-domain cell shows a shift of the position
/// only where it exceeds this spread.
fn record_day_controls(
    ctx: &mut StageContext<'_>,
    quantities: &[ShiftQuantity],
    domains: &[f64],
    repetitions: &[Option<f64>],
    references: &[usize],
    samples: &[Vec<&[f64]>],
) {
    for (quantity, per_input) in quantities.iter().zip(samples) {
        let name = quantity.name();
        let mut largest: Option<f64> = None;
        for (i, repetition) in repetitions.iter().enumerate() {
            let Some(repetition) = repetition else {
                continue;
            };
            if references.contains(&i) {
                continue;
            }
            let reference = references
                .iter()
                .copied()
                .find(|&j| domains[j] == domains[i])
                .expect("every domain has a reference");
            let w = wasserstein_1d(per_input[reference], per_input[i]);
            let (d, r) = (domain_label(domains[i]), domain_label(*repetition));
            ctx.metric(&format!("w1.{name}.day.{d}_{r}"), w);
            largest = Some(largest.map_or(w, |l: f64| l.max(w)));
        }
        if let Some(w) = largest {
            ctx.metric(&format!("w1.{name}.day_max"), w);
        }
    }
}

/// Per reference domain, the chip's body-x specific force while turning against while not
/// ([`turning_force`]) and the same difference of the squared yaw rate; where every manifest
/// gives the chip's offset, the slope of the force against it beside its rigid-body value.
fn record_turning(
    ctx: &mut StageContext<'_>,
    domains: &[f64],
    references: &[usize],
    turning: &[(Option<TurningForce>, Option<f64>)],
) {
    let (mut offsets, mut forces, mut omega2) = (Vec::new(), Vec::new(), Vec::new());
    for &i in references {
        let (Some(force), offset) = turning[i] else {
            continue;
        };
        let d = domain_label(domains[i]);
        ctx.metric(&format!("turning_body_x_mps2.{d}"), force.mean_body_x_mps2);
        ctx.metric(
            &format!("turning_omega_squared.{d}"),
            force.mean_omega_squared,
        );
        if let Some(x) = offset {
            offsets.push(x);
            forces.push(force.mean_body_x_mps2);
            omega2.push(force.mean_omega_squared);
        }
    }
    if offsets.len() == references.len() {
        if let Some(k) = slope(&offsets, &forces) {
            ctx.metric("turning_body_x.slope_per_m", k);
            let mean_omega2 = omega2.iter().sum::<f64>() / omega2.len() as f64;
            ctx.metric("turning_body_x.rigid_slope_per_m", -mean_omega2);
        }
    }
}

impl Stage for DomainShift {
    fn reads_axes(&self) -> &'static [&'static str] {
        // The domains' values label the matrices and enter the correlations; repetitions (days
        // of one domain) are its control.
        &["domain", "repetition"]
    }
    fn kind(&self) -> &'static str {
        "domain-shift"
    }
    fn version(&self) -> u32 {
        // 2: one row group per quantity (a `quantity` column) and the growth metrics.
        // 3: the day-to-day control over `repetition`, the turning body-x force.
        // 4: W1 from the CDFs' exact numerators (each term rounds once).
        4
    }
    fn doc(&self) -> &'static str {
        "Per domain and quantity (the paper's raw acceleration norm, the horizontal specific force, the IMU2-IMU1 difference and its component along the chips' baseline) the CDF, the matrix of 1D Wasserstein distances between domains (scipy.stats.wasserstein_distance), and how those grow with the domain index and with the distance from the centre (Spearman)."
    }
    fn params(&self) -> Vec<ParamSpec> {
        let names: Vec<&'static str> = ShiftQuantity::ALL.iter().map(|q| q.name()).collect();
        vec![
            ParamSpec::choice(
                "imu",
                &["imu1", "imu2"],
                "whose acceleration `acc_norm` and `horizontal_specific_force` read (the differences read both)",
            )
            .default_str("imu2"),
            ParamSpec::list(
                "quantities",
                ParamType::Choice(names),
                "what is compared across domains, each analysed on its own",
            )
            .default_value(ParamValue::List(vec![ParamValue::Str("acc_norm".into())])),
            ParamSpec::int(
                "cdf_points",
                "probability levels at which each CDF is tabulated",
            )
            .default_value(ParamValue::Int(201))
            .range(Some(2.0), Some(100000.0)),
            ParamSpec::float(
                "turning_rate_rad_s",
                "the yaw rate above which a sample counts as turning, for the signed body-x force",
            )
            .default_float(0.5)
            .range(Some(0.0), None),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "synced",
            arity: Arity::Many,
            doc: "`sync` nodes gathered over the domain axis",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![
            OutputSpec {
                name: "cdf",
                format: "parquet",
                doc: "quantity, domain, probability, value_ms2: each domain's quantile function per quantity",
            },
            OutputSpec {
                name: "wasserstein",
                format: "parquet",
                doc: "quantity, domain_a, domain_b, distance_ms2",
            },
        ]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let imu = ctx.string("imu")?.to_owned();
        let quantities = listed_quantities(ctx)?;
        let threshold = ctx.float("turning_rate_rad_s")?;
        let mut inputs = Vec::new();
        for (position, input) in ctx.input("synced")?.iter().enumerate() {
            inputs.push(read_input(input, position, &imu, &quantities, threshold)?);
            ctx.check_cancelled()?;
        }
        let domains: Vec<f64> = inputs.iter().map(|d| d.domain).collect();
        let repetitions: Vec<Option<f64>> = inputs.iter().map(|d| d.repetition).collect();
        // Per quantity, per input: sorted samples.
        let samples: Vec<Vec<&[f64]>> = (0..quantities.len())
            .map(|q| inputs.iter().map(|d| d.samples[q].as_slice()).collect())
            .collect();
        let turning: Vec<(Option<TurningForce>, Option<f64>)> =
            inputs.iter().map(|d| (d.turning, d.offset_x_m)).collect();
        let references = day_references(&domains, &repetitions)?;
        record_day_controls(
            ctx,
            &quantities,
            &domains,
            &repetitions,
            &references,
            &samples,
        );
        record_turning(ctx, &domains, &references, &turning);
        // The matrix compares each domain's reference day; a distance or baseline counts only
        // where every reference input's manifest gives it.
        let reference: Vec<&DomainInput> = references.iter().map(|&i| &inputs[i]).collect();
        let every = |of: fn(&DomainInput) -> Option<f64>| -> Option<Vec<f64>> {
            reference.iter().map(|d| of(d)).collect()
        };
        let shift = Shift {
            quantities: &quantities,
            domains: reference.iter().map(|d| d.domain).collect(),
            samples: (0..quantities.len())
                .map(|q| reference.iter().map(|d| d.samples[q].as_slice()).collect())
                .collect(),
            centre_distances_m: every(|d| d.centre_distance_m),
            baselines_m: every(|d| d.baseline_m),
        };
        if let Some(distances) = &shift.centre_distances_m {
            for (domain, d) in shift.domains.iter().zip(distances) {
                ctx.metric(&format!("centre_distance_m.{}", domain_label(*domain)), *d);
            }
        }
        write_shift(ctx, &shift)
    }
}

/// The quantities the stage compares, each named once.
fn listed_quantities(ctx: &StageContext<'_>) -> Result<Vec<ShiftQuantity>, StageError> {
    let mut quantities = Vec::new();
    for name in ctx.strings("quantities")? {
        let quantity = ShiftQuantity::from_name(&name)
            .ok_or_else(|| StageError::internal(format!("unchecked quantity `{name}`")))?;
        if quantities.contains(&quantity) {
            return Err(bad_input(format!("quantity `{name}` is listed twice")));
        }
        quantities.push(quantity);
    }
    if quantities.is_empty() {
        return Err(bad_input("`quantities` is empty: name at least one".into()));
    }
    Ok(quantities)
}

/// What one gathered `sync` input gives: its coordinates, each quantity's sorted samples, and
/// what its manifest says of the chips.
struct DomainInput {
    /// The domain's value, or without a `domain` axis its place in the gathered order.
    domain: f64,
    /// Its day of the domain, where the inputs have a `repetition` axis.
    repetition: Option<f64>,
    /// Per quantity: the finite samples, sorted.
    samples: Vec<Vec<f64>>,
    /// IMU2's distance from the centre.
    centre_distance_m: Option<f64>,
    /// The length of the IMU1-IMU2 baseline.
    baseline_m: Option<f64>,
    turning: Option<TurningForce>,
    /// The `imu` chip's offset along body x.
    offset_x_m: Option<f64>,
}

fn read_input(
    input: &InputArtifacts,
    position: usize,
    imu: &str,
    quantities: &[ShiftQuantity],
    turning_rate_rad_s: f64,
) -> Result<DomainInput, StageError> {
    let needs_both = quantities.iter().any(|q| q.needs_both_imus());
    let domain = match input.axes.get("domain") {
        Some(_) => input_domain(input)?,
        None => position as f64,
    };
    let repetition = match input.axes.get("repetition") {
        Some(xslider_pipeline::ParamValue::Int(r)) => Some(*r as f64),
        Some(xslider_pipeline::ParamValue::Float(r)) => Some(*r),
        Some(other) => {
            return Err(bad_input(format!(
                "input `{}`: its `repetition` is `{other}`, not a number",
                input.source
            )))
        }
        None => None,
    };
    let mut chips = vec![imu.to_owned()];
    if needs_both {
        for chip in ["imu1", "imu2"] {
            if !chips.iter().any(|c| c == chip) {
                chips.push(chip.to_owned());
            }
        }
    }
    let mut wanted = vec!["valid".to_owned(), format!("{imu}_gyr_z")];
    for chip in &chips {
        wanted.extend(["acc_x", "acc_y", "acc_z"].map(|a| format!("{chip}_{a}")));
    }
    let wanted: Vec<&str> = wanted.iter().map(String::as_str).collect();
    let synced = read_table_columns(input.path("synced")?, &wanted)?;
    let valid = valid_column(&synced)?;
    let manifest = match input.path("manifest") {
        Ok(path) => Some(read_manifest(path)?),
        Err(_) => None,
    };
    let mounting = |chip: &str| manifest.as_ref().and_then(|m| m.imus.get(chip)).copied();
    let (imu1_mounting, imu2_mounting) = (mounting("imu1"), mounting("imu2"));
    let selected = read_acceleration(&synced, imu, &valid)?;
    let yaw_rate: Vec<f64> = numeric_column(&synced, &format!("{imu}_gyr_z"))?
        .into_iter()
        .zip(&valid)
        .filter(|(_, ok)| **ok)
        .map(|(v, _)| v)
        .collect();
    let chip = mounting(imu);
    let turning = turning_force(
        &selected,
        &yaw_rate,
        chip.map_or(0.0, |m| m.yaw_rad),
        turning_rate_rad_s,
    );
    let both = if needs_both {
        let (Some(m1), Some(m2)) = (imu1_mounting, imu2_mounting) else {
            return Err(bad_input(format!(
                "input `{}`: the differences need both IMUs' mountings from the manifest (a `sync` node passes it on)",
                input.source
            )));
        };
        if (m2.x_m - m1.x_m).hypot(m2.y_m - m1.y_m) == 0.0 {
            return Err(bad_input(format!(
                "input `{}`: IMU1 and IMU2 share one position, so the differences have no baseline",
                input.source
            )));
        }
        Some((
            read_acceleration(&synced, "imu1", &valid)?,
            m1,
            read_acceleration(&synced, "imu2", &valid)?,
            m2,
        ))
    } else {
        None
    };
    let pair = both.as_ref().map(|(a1, m1, a2, m2)| ImuPair {
        imu1: (a1, m1),
        imu2: (a2, m2),
    });
    // Values equal under `total_cmp` are the same bits, so an unstable sort gives the stable
    // one's result; the quantities are independent, so they are sorted side by side.
    let samples = quantities
        .par_iter()
        .map(|quantity| {
            let mut values: Vec<f64> = quantity_samples(*quantity, &selected, pair.as_ref())
                .into_iter()
                .filter(|v| v.is_finite())
                .collect();
            values.sort_unstable_by(f64::total_cmp);
            values
        })
        .collect();
    Ok(DomainInput {
        domain,
        repetition,
        samples,
        centre_distance_m: imu2_mounting.map(|m| m.x_m.hypot(m.y_m)),
        baseline_m: imu1_mounting
            .zip(imu2_mounting)
            .map(|(m1, m2)| (m2.x_m - m1.x_m).hypot(m2.y_m - m1.y_m)),
        turning,
        offset_x_m: chip.map(|m| m.x_m),
    })
}

/// The cross-domain comparison: one reference input per domain.
struct Shift<'a> {
    quantities: &'a [ShiftQuantity],
    domains: Vec<f64>,
    /// Per quantity, per domain: sorted samples.
    samples: Vec<Vec<&'a [f64]>>,
    centre_distances_m: Option<Vec<f64>>,
    baselines_m: Option<Vec<f64>>,
}

/// Each domain's quantile function and the Wasserstein matrix per quantity, as tables and
/// metrics, with how the shift grows.
fn write_shift(ctx: &mut StageContext<'_>, shift: &Shift<'_>) -> Result<(), StageError> {
    let (quantities, domains, samples) = (shift.quantities, &shift.domains, &shift.samples);
    let (centre_distances_m, baselines_m) = (&shift.centre_distances_m, &shift.baselines_m);
    let points = ctx.int("cdf_points")? as usize;
    let (mut cq_col, mut d_col, mut p_col, mut v_col) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut wq_col, mut a_col, mut b_col, mut w_col) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let domain_coordinates: Vec<f64> = domains.clone();
    for (quantity, sorted) in quantities.iter().zip(samples) {
        let name = quantity.name();
        for (d, values) in domains.iter().zip(sorted) {
            for k in 0..points {
                let p = k as f64 / (points - 1) as f64;
                cq_col.push(name);
                d_col.push(*d);
                p_col.push(p);
                v_col.push(quantile_sorted(values, p));
            }
        }
        let matrix = wasserstein_matrix(sorted);
        for (i, a) in domains.iter().enumerate() {
            for (j, b) in domains.iter().enumerate() {
                let w = matrix[i][j];
                wq_col.push(name);
                a_col.push(*a);
                b_col.push(*b);
                w_col.push(w);
                let (la, lb) = (domain_label(*a), domain_label(*b));
                if a < b {
                    ctx.metric(&format!("w1.{name}.{la}_{lb}"), w);
                }
                // The paper's quantity keeps the keys it has always had.
                if *quantity == ShiftQuantity::AccNorm && *b == a + 1.0 {
                    ctx.metric(&format!("w_{la}_{lb}"), w);
                }
            }
        }
        if let Some(rho) = shift_growth(&matrix, &domain_coordinates) {
            ctx.metric(&format!("w1.{name}.spearman_index"), rho);
        }
        if let Some(rho) = centre_distances_m
            .as_ref()
            .and_then(|d| shift_growth(&matrix, d))
        {
            ctx.metric(&format!("w1.{name}.spearman_centre_distance"), rho);
        }
        if let Some(rho) = baselines_m
            .as_ref()
            .filter(|_| quantity.needs_both_imus())
            .and_then(|b| shift_growth(&matrix, b))
        {
            ctx.metric(&format!("w1.{name}.spearman_baseline"), rho);
        }
        ctx.check_cancelled()?;
    }
    let whole = all_whole(domains);
    let (d_type, d_array) = domain_column(d_col, whole);
    let (a_type, a_array) = domain_column(a_col, whole);
    let (b_type, b_array) = domain_column(b_col, whole);
    let cdf = RecordBatch::try_new(
        Arc::new(Schema::new(vec![
            Field::new("quantity", DataType::Utf8, false),
            Field::new("domain", d_type, false),
            Field::new("probability", DataType::Float64, false),
            Field::new("value_ms2", DataType::Float64, false),
        ])),
        vec![
            Arc::new(StringArray::from(cq_col)) as ArrayRef,
            d_array,
            Arc::new(Float64Array::from(p_col)),
            Arc::new(Float64Array::from(v_col)),
        ],
    )
    .map_err(StagesError::from)?;
    let matrix = RecordBatch::try_new(
        Arc::new(Schema::new(vec![
            Field::new("quantity", DataType::Utf8, false),
            Field::new("domain_a", a_type, false),
            Field::new("domain_b", b_type, false),
            Field::new("distance_ms2", DataType::Float64, false),
        ])),
        vec![
            Arc::new(StringArray::from(wq_col)) as ArrayRef,
            a_array,
            b_array,
            Arc::new(Float64Array::from(w_col)),
        ],
    )
    .map_err(StagesError::from)?;
    let path = ctx.create_output("cdf");
    write_table(&path, &cdf)?;
    let path = ctx.create_output("wasserstein");
    write_table(&path, &matrix)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const GRAVITY: f64 = 9.80665;
    const IMU1: ImuMounting = ImuMounting {
        x_m: -0.05,
        y_m: 0.045,
        yaw_rad: 0.012,
    };

    fn body_to_sensor(v: [f64; 3], yaw_rad: f64) -> [f64; 3] {
        sensor_to_body(v, -yaw_rad)
    }

    /// A level robot spinning in place about its centre at rates 0.5 to 2 rad/s: a chip at `r`
    /// reads only gravity and the centripetal `-omega^2 r`, in its own axes.
    fn spinning(mounting: &ImuMounting) -> Acceleration {
        let mut acc: Acceleration = Default::default();
        for k in 0..500 {
            let omega = 0.5 + 1.5 * k as f64 / 499.0;
            let w2 = omega * omega;
            let f = body_to_sensor(
                [-w2 * mounting.x_m, -w2 * mounting.y_m, GRAVITY],
                mounting.yaw_rad,
            );
            for axis in 0..3 {
                acc[axis].push(f[axis]);
            }
        }
        acc
    }

    /// Per domain (IMU2 at `x_m[i]`), the sorted samples of `quantity`, its W1 matrix, and the
    /// Spearman against the domain index and against the distance from the centre.
    fn analyse(quantity: ShiftQuantity, x_m: &[f64], y_m: f64) -> (Vec<Vec<f64>>, f64, f64) {
        analyse_with(quantity, &IMU1, x_m, y_m)
    }

    fn analyse_with(
        quantity: ShiftQuantity,
        imu1_mounting: &ImuMounting,
        x_m: &[f64],
        y_m: f64,
    ) -> (Vec<Vec<f64>>, f64, f64) {
        let imu1 = spinning(imu1_mounting);
        let mut sorted = Vec::new();
        let mut centre = Vec::new();
        for &x in x_m {
            let m2 = ImuMounting {
                x_m: x,
                y_m,
                yaw_rad: -0.008,
            };
            let imu2 = spinning(&m2);
            let pair = ImuPair {
                imu1: (&imu1, imu1_mounting),
                imu2: (&imu2, &m2),
            };
            let mut values = quantity_samples(quantity, &imu2, Some(&pair));
            values.sort_by(f64::total_cmp);
            sorted.push(values);
            centre.push(x.hypot(y_m));
        }
        let matrix = wasserstein_matrix(&sorted);
        let index: Vec<f64> = (0..x_m.len()).map(|i| i as f64).collect();
        (
            matrix.clone(),
            shift_growth(&matrix, &index).unwrap(),
            shift_growth(&matrix, &centre).unwrap(),
        )
    }

    /// W1 as the integral's definition reads, a term per distinct value.
    fn wasserstein_1d_by_definition(u: &[f64], v: &[f64]) -> f64 {
        // Over each distinct value, |U - V| = |i nv - j nu| / (nu nv), the numerator exact.
        let (mut i, mut j) = (0usize, 0usize);
        let (nu, nv) = (u.len() as i64, v.len() as i64);
        let mut x = u[0].min(v[0]);
        let mut total = 0.0;
        while i < u.len() || j < v.len() {
            let next = match (u.get(i), v.get(j)) {
                (Some(a), Some(b)) => a.min(*b),
                (Some(a), None) => *a,
                (None, Some(b)) => *b,
                (None, None) => unreachable!(),
            };
            total += (i as i64 * nv - j as i64 * nu).abs() as f64 * (next - x);
            x = next;
            while i < u.len() && u[i] == x {
                i += 1;
            }
            while j < v.len() && v[j] == x {
                j += 1;
            }
        }
        total / (nu as f64 * nv as f64)
    }

    #[test]
    fn the_distance_has_the_definitions_bits() {
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let sizes = [
            (1, 1),
            (7, 3),
            (1000, 999),
            (4096, 1500),
            (1, 5000),
            (3000, 2),
        ];
        // Values on a coarse grid (both samples hold ties and shared values), then continuous
        // values, the second sample shifted so that its tail lies beyond the first's.
        for (grid, (nu, nv)) in [true, false]
            .into_iter()
            .flat_map(|g| sizes.map(|n| (g, n)))
        {
            let mut sample = |n: usize, shift: f64| {
                let mut s: Vec<f64> = (0..n)
                    .map(|_| {
                        if grid {
                            (next() % 200) as f64 * 0.05
                        } else {
                            (next() >> 11) as f64 / (1u64 << 53) as f64 * 10.0 + shift
                        }
                    })
                    .collect();
                s.sort_by(f64::total_cmp);
                s
            };
            let (u, v) = (sample(nu, 0.0), sample(nv, 3.0));
            for (a, b) in [(&u, &v), (&v, &u)] {
                let (fast, exact) = (wasserstein_1d(a, b), wasserstein_1d_by_definition(a, b));
                assert_eq!(fast.to_bits(), exact.to_bits(), "{nu} x {nv}, grid {grid}");
            }
        }
        // Disjoint samples are their means apart: 5.5 - 1.
        assert!((wasserstein_1d(&[0.0, 1.0, 2.0], &[5.0, 6.0]) - 4.5).abs() < 1e-12);
    }

    /// On integer samples every term and partial sum is an exact integer, so the distance is
    /// the exact rational `sum |i nv - j nu| dx / (nu nv)` rounded once: 1/3 of a metre is the
    /// f64 nearest to 1/3, not the sum of differences of rounded CDFs.
    #[test]
    fn the_distance_on_integer_samples_is_the_rational_rounded_once() {
        let mut rng = crate::rng::SplitMix64::new(23);
        for (nu, nv) in [(3, 1), (7, 3), (999, 1000), (4096, 1537)] {
            let mut sample = |n: usize| {
                let mut s: Vec<f64> = (0..n).map(|_| rng.below(50) as f64).collect();
                s.sort_by(f64::total_cmp);
                s
            };
            let (u, v) = (sample(nu), sample(nv));
            // The exact numerator over the merged distinct values, in integers.
            let mut values: Vec<f64> = u.iter().chain(&v).copied().collect();
            values.sort_by(f64::total_cmp);
            values.dedup();
            let numerator: i128 = values
                .windows(2)
                .map(|w| {
                    let below = |s: &[f64]| s.iter().filter(|&&x| x <= w[0]).count() as i128;
                    (below(&u) * nv as i128 - below(&v) * nu as i128).abs() * (w[1] - w[0]) as i128
                })
                .sum();
            let exact = numerator as f64 / (nu * nv) as f64;
            assert_eq!(
                wasserstein_1d(&u, &v).to_bits(),
                exact.to_bits(),
                "{nu} x {nv}"
            );
        }
        assert_eq!(wasserstein_1d(&[0.0, 0.0, 1.0], &[0.0]), 1.0 / 3.0);
    }

    #[test]
    fn matches_scipy_on_known_cases() {
        // scipy.stats.wasserstein_distance([0, 1, 3], [5, 6, 8]) == 5.0
        assert!((wasserstein_1d(&[0.0, 1.0, 3.0], &[5.0, 6.0, 8.0]) - 5.0).abs() < 1e-12);
        // ([0, 1], [0, 2]) == 0.5; ([0], [0, 1]) == 0.5; ([3.4, 3.9, 7.5, 7.8], [4.5, 1.4]) == 2.7
        assert!((wasserstein_1d(&[0.0, 1.0], &[0.0, 2.0]) - 0.5).abs() < 1e-12);
        assert!((wasserstein_1d(&[0.0], &[0.0, 1.0]) - 0.5).abs() < 1e-12);
        assert!((wasserstein_1d(&[3.4, 3.9, 7.5, 7.8], &[1.4, 4.5]) - 2.7).abs() < 1e-12);
        assert_eq!(wasserstein_1d(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
    }

    #[test]
    fn identical_samples_are_zero_apart_and_the_matrix_is_symmetric() {
        let a: Vec<f64> = (0..300).map(|k| (k as f64 * 0.37).sin() + 9.8).collect();
        let mut a_sorted = a.clone();
        a_sorted.sort_by(f64::total_cmp);
        let mut b_sorted: Vec<f64> = a.iter().map(|v| v + 0.01 * v.cos()).collect();
        b_sorted.sort_by(f64::total_cmp);
        let matrix = wasserstein_matrix(&[a_sorted.clone(), b_sorted.clone(), a_sorted.clone()]);
        assert_eq!(wasserstein_1d(&a_sorted, &a_sorted), 0.0);
        assert_eq!((matrix[0][0], matrix[1][1], matrix[0][2]), (0.0, 0.0, 0.0));
        assert!(matrix[0][1] > 0.0);
        assert_eq!(matrix[0][1], matrix[1][0]);
        assert_eq!(matrix[0][1], wasserstein_1d(&b_sorted, &a_sorted));
        assert_eq!(matrix[1][2], matrix[0][1]);
    }

    #[test]
    fn spearman_on_a_known_matrix_equals_the_hand_computed_value() {
        // Cells (0,1) (0,2) (0,3) (1,2) (1,3) (2,3): W 0.1 0.3 0.2 0.15 0.5 0.05, |i - j| 1 2 3 1 2 1.
        // Ranks of W: 2 5 4 3 6 1; of |i - j| (ties averaged): 2 4.5 6 2 4.5 2. Both average 3.5;
        // the centred ranks give sum xy = 12, sum xx = 15, sum yy = 17.5: rho = 12 / sqrt(262.5).
        let matrix = vec![
            vec![0.0, 0.1, 0.3, 0.2],
            vec![0.1, 0.0, 0.15, 0.5],
            vec![0.3, 0.15, 0.0, 0.05],
            vec![0.2, 0.5, 0.05, 0.0],
        ];
        let rho = shift_growth(&matrix, &[0.0, 1.0, 2.0, 3.0]).unwrap();
        assert!((rho - 12.0 / 262.5f64.sqrt()).abs() < 1e-12, "{rho}");
        assert!((rho - 0.740_656_6).abs() < 1e-6, "{rho}");
        // A shift that shrinks with distance is -1; a constant variable has no correlation.
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]), Some(-1.0));
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[2.0, 2.0, 2.0]), None);
        assert_eq!(spearman(&[1.0], &[2.0]), None);
        // scipy.stats.spearmanr([3, 1, 2, 2], [0.3, 0.1, 0.25, 0.2]).statistic: ties averaged.
        let rho = spearman(&[3.0, 1.0, 2.0, 2.0], &[0.3, 0.1, 0.25, 0.2]).unwrap();
        assert!((rho - 0.948_683_298_050_513_8).abs() < 1e-12, "{rho}");
    }

    #[test]
    fn a_pure_centripetal_lever_arm_grows_with_the_offset_in_every_lever_arm_quantity() {
        // IMU2 further out in every domain: 1 to 8 cm ahead of the centre; IMU1 behind it on the
        // same axis, so the chips' baseline, too, grows by 1 cm a domain.
        let x_m: Vec<f64> = (1..=8).map(|i| i as f64 / 100.0).collect();
        let imu1_on_axis = ImuMounting { y_m: 0.0, ..IMU1 };
        for quantity in [
            ShiftQuantity::HorizontalSpecificForce,
            ShiftQuantity::ImuDifference,
            ShiftQuantity::RadialDifference,
        ] {
            let (matrix, by_index, by_centre) = analyse_with(quantity, &imu1_on_axis, &x_m, 0.0);
            assert!((by_index - 1.0).abs() < 1e-12, "{quantity:?}: {by_index}");
            assert!((by_centre - 1.0).abs() < 1e-12, "{quantity:?}: {by_centre}");
            assert!(matrix[0][1] > 0.0 && matrix[0][7] > matrix[0][1]);
        }
        // With IMU1 off the axis the differences scale with the baseline's length, not linearly
        // in the index: they grow with it, but less than perfectly in rank.
        let (_, by_index, _) = analyse(ShiftQuantity::ImuDifference, &x_m, 0.0);
        assert!(by_index > 0.9 && by_index < 1.0, "{by_index}");
        let baselines: Vec<f64> = x_m.iter().map(|x| (x - IMU1.x_m).hypot(IMU1.y_m)).collect();
        let (matrix, _, _) = analyse(ShiftQuantity::ImuDifference, &x_m, 0.0);
        let by_baseline = shift_growth(&matrix, &baselines).unwrap();
        assert!((by_baseline - 1.0).abs() < 1e-12, "{by_baseline}");
        // W1 of omega^2 r against omega^2 r' is |r - r'| E[omega^2]; over the grid of rates
        // omega = 0.5 + 1.5 k / 499, E[omega^2] = 1.75 + 0.375 / 499.
        let (matrix, _, _) = analyse(ShiftQuantity::HorizontalSpecificForce, &x_m, 0.0);
        let mean_w2 = 1.75 + 0.375 / 499.0;
        assert!(
            (matrix[0][7] - 0.07 * mean_w2).abs() < 1e-9,
            "{}",
            matrix[0][7]
        );
    }

    #[test]
    fn the_gyro_free_proxy_is_the_centripetal_term_along_the_baseline() {
        let m2 = ImuMounting {
            x_m: 0.03,
            y_m: -0.02,
            yaw_rad: -0.008,
        };
        let (imu1, imu2) = (spinning(&IMU1), spinning(&m2));
        let pair = ImuPair {
            imu1: (&imu1, &IMU1),
            imu2: (&imu2, &m2),
        };
        let baseline = (m2.x_m - IMU1.x_m).hypot(m2.y_m - IMU1.y_m);
        let radial = quantity_samples(ShiftQuantity::RadialDifference, &imu2, Some(&pair));
        let norm = quantity_samples(ShiftQuantity::ImuDifference, &imu2, Some(&pair));
        for (k, (r, n)) in radial.iter().zip(&norm).enumerate() {
            let omega = 0.5 + 1.5 * k as f64 / 499.0;
            assert!((r + omega * omega * baseline).abs() < 1e-12, "{k}: {r}");
            assert!((n - omega * omega * baseline).abs() < 1e-12, "{k}: {n}");
        }
    }

    #[test]
    fn with_the_centre_inside_the_slider_the_shift_follows_the_distance_not_the_index() {
        // The centre between domains 3 and 4: domain i at (10 i - 35) mm mirrors domain 7 - i.
        let x_m: Vec<f64> = (0..8).map(|i| (10 * i - 35) as f64 / 1000.0).collect();
        let (matrix, by_index, by_centre) =
            analyse(ShiftQuantity::HorizontalSpecificForce, &x_m, 0.0);
        assert!((by_centre - 1.0).abs() < 1e-12, "{by_centre}");
        assert!(by_index < 0.5, "{by_index}");
        assert!(matrix[0][7] < 1e-12 && matrix[3][4] < 1e-12, "{matrix:?}");
    }

    #[test]
    fn the_paper_quantity_is_the_norm_of_the_raw_acceleration() {
        let acc: Acceleration = [vec![3.0, 0.0], vec![4.0, 0.0], vec![0.0, 9.0]];
        assert_eq!(
            quantity_samples(ShiftQuantity::AccNorm, &acc, None),
            vec![5.0, 9.0]
        );
        assert_eq!(
            quantity_samples(ShiftQuantity::HorizontalSpecificForce, &acc, None),
            vec![5.0, 0.0]
        );
        for quantity in ShiftQuantity::ALL {
            assert_eq!(ShiftQuantity::from_name(quantity.name()), Some(quantity));
        }
    }

    #[test]
    fn the_turning_body_x_force_is_signed_and_linear_in_the_offset_with_slope_minus_omega_squared()
    {
        // A chip at x = r along body x, mounted turned by 30 degrees, on a robot turning at
        // +-1 rad/s half the time and driving straight otherwise: while turning it reads the
        // centripetal -omega^2 r along body x.
        let yaw = 30f64.to_radians();
        let rates: Vec<f64> = (0..400)
            .map(|k| match k % 4 {
                0 => 1.0,
                1 => -1.0,
                _ => 0.0,
            })
            .collect();
        let reading = |r: f64| -> Acceleration {
            let mut acc: Acceleration = Default::default();
            for w in &rates {
                // A tilt's constant share of gravity, which the difference cancels.
                let body = [-w * w * r + 0.3, 0.0, 9.81];
                let (s, c) = yaw.sin_cos();
                // Body to sensor is the inverse of the mounting's turn.
                acc[0].push(c * body[0] + s * body[1]);
                acc[1].push(-s * body[0] + c * body[1]);
                acc[2].push(body[2]);
            }
            acc
        };
        let offsets = [-0.06, -0.02, 0.02, 0.06];
        let forces: Vec<f64> = offsets
            .iter()
            .map(|&r| {
                let f = turning_force(&reading(r), &rates, yaw, 0.5).unwrap();
                assert_eq!(f.samples, 200);
                assert!((f.mean_omega_squared - 1.0).abs() < 1e-12);
                f.mean_body_x_mps2
            })
            .collect();
        // Mirrored offsets give mirrored forces, not equal ones.
        assert!((forces[0] + forces[3]).abs() < 1e-12 && (forces[0] - 0.06).abs() < 1e-12);
        assert!((slope(&offsets, &forces).unwrap() + 1.0).abs() < 1e-12);
        assert!(turning_force(&reading(0.02), &vec![0.1; 400], yaw, 0.5).is_none());
    }

    #[test]
    fn each_domain_is_represented_by_its_lowest_repetition_and_duplicates_are_refused() {
        let domains = [0.0, 0.0, 1.0, 1.0];
        let days = [Some(1.0), Some(0.0), Some(0.0), Some(2.0)];
        assert_eq!(day_references(&domains, &days).unwrap(), vec![1, 2]);
        assert_eq!(
            day_references(&[0.0, 1.0], &[None, None]).unwrap(),
            vec![0, 1]
        );
        let error = day_references(&[3.0, 3.0], &[None, None]).unwrap_err();
        assert!(
            error.to_string().contains("domain 3 comes twice"),
            "{error}"
        );
    }
}
