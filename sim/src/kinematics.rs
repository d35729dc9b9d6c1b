//! Rigid-body kinematics of the robot and its sensors.
//!
//! Frames: world (x = magnetic north, y to its left, z up; the SLAM map frame), body (x forward,
//! y left, z up, origin at the centre of mass), sensor (the body frame turned about z by the
//! mounting yaw). The attitude is `R = Rz(yaw) Ry(pitch) Rx(roll)`, mapping body vectors to world
//! vectors; positive pitch turns the nose down, positive roll lifts the left side.
//!
//! An accelerometer at `r` (body frame, from the centre of mass) measures the specific force
//! `f = R^T (a_cm - g) + alpha x r + omega x (omega x r)` with `g = (0, 0, -9.80665)` in the world
//! frame, so a level resting sensor reads `+9.80665` on z.

pub const GRAVITY: f64 = 9.80665;

pub type Vec3 = [f64; 3];
/// Row-major 3x3 matrix.
pub type Mat3 = [[f64; 3]; 3];

pub const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `m v`.
pub fn mat_vec(m: &Mat3, v: Vec3) -> Vec3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// `m^T v`.
pub fn mat_t_vec(m: &Mat3, v: Vec3) -> Vec3 {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    m
}

pub fn rot_z(yaw: f64) -> Mat3 {
    let (s, c) = yaw.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// Body-to-world rotation `Rz(yaw) Ry(pitch) Rx(roll)`.
pub fn rotation_zyx(yaw: f64, pitch: f64, roll: f64) -> Mat3 {
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sr, cr) = roll.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// A body-frame vector in the frame of a sensor whose axes are turned by `yaw` about body z.
pub fn body_to_sensor(v: Vec3, yaw: f64) -> Vec3 {
    let (s, c) = yaw.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]
}

/// The inverse of [`body_to_sensor`].
pub fn sensor_to_body(v: Vec3, yaw: f64) -> Vec3 {
    body_to_sensor(v, -yaw)
}

/// Acceleration (inertial, body frame) of the point `r` of a rigid body whose centre of mass
/// accelerates at `a_cm`, turning at `omega` with angular acceleration `alpha`, all in body
/// coordinates: `a_cm + alpha x r + omega x (omega x r)`.
pub fn rigid_body_acceleration(a_cm: Vec3, omega: Vec3, alpha: Vec3, r: Vec3) -> Vec3 {
    add(add(a_cm, cross(alpha, r)), cross(omega, cross(omega, r)))
}

/// Specific force (body frame) at the planar offset `r` of a level robot whose centre of mass
/// accelerates at `a_cm` (body x/y), turning at yaw rate `omega` with yaw acceleration `alpha`:
/// `a_cm + alpha x r + omega x (omega x r) + (0, 0, g)`.
pub fn specific_force_body(a_cm: [f64; 2], omega: f64, alpha: f64, r: [f64; 2]) -> [f64; 3] {
    let a = rigid_body_acceleration(
        [a_cm[0], a_cm[1], 0.0],
        [0.0, 0.0, omega],
        [0.0, 0.0, alpha],
        [r[0], r[1], 0.0],
    );
    [a[0], a[1], a[2] + GRAVITY]
}

/// Specific force (body frame) at `r` for a general attitude: `R^T (a_cm_world - g) + alpha x r +
/// omega x (omega x r)`, with `rot` the body-to-world rotation and `omega`, `alpha` in body
/// coordinates.
pub fn specific_force(rot: &Mat3, a_cm_world: Vec3, omega: Vec3, alpha: Vec3, r: Vec3) -> Vec3 {
    let a_cm = mat_t_vec(rot, [a_cm_world[0], a_cm_world[1], a_cm_world[2] + GRAVITY]);
    rigid_body_acceleration(a_cm, omega, alpha, r)
}

/// Body angular velocity and acceleration from ZYX Euler angles and their first two time
/// derivatives, each given as `[angle, rate, acceleration]`.
pub fn body_rates_from_euler(roll: [f64; 3], pitch: [f64; 3], yaw: [f64; 3]) -> (Vec3, Vec3) {
    let [phi, dphi, ddphi] = roll;
    let [theta, dtheta, ddtheta] = pitch;
    let [_, dpsi, ddpsi] = yaw;
    let (sf, cf) = phi.sin_cos();
    let (st, ct) = theta.sin_cos();
    let omega = [
        dphi - dpsi * st,
        dtheta * cf + dpsi * sf * ct,
        -dtheta * sf + dpsi * cf * ct,
    ];
    let alpha = [
        ddphi - ddpsi * st - dpsi * dtheta * ct,
        ddtheta * cf - dtheta * dphi * sf + ddpsi * sf * ct + dpsi * dphi * cf * ct
            - dpsi * dtheta * sf * st,
        -ddtheta * sf - dtheta * dphi * cf + ddpsi * cf * ct
            - dpsi * dphi * sf * ct
            - dpsi * dtheta * cf * st,
    ];
    (omega, alpha)
}

/// Euler angle rates `[roll, pitch, yaw]` from the body angular velocity (ZYX convention).
pub fn euler_rates_from_body(roll: f64, pitch: f64, omega: Vec3) -> Vec3 {
    let (sf, cf) = roll.sin_cos();
    let (st, ct) = pitch.sin_cos();
    let dyaw = (omega[1] * sf + omega[2] * cf) / ct;
    [omega[0] + dyaw * st, omega[1] * cf - omega[2] * sf, dyaw]
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w -= two_pi;
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Vec3, b: Vec3, tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
    }

    #[test]
    fn spinning_in_place_gives_centripetal_acceleration_towards_the_centre() {
        for (omega, r) in [
            (1.5, [0.066, -0.02]),
            (-2.0, [-0.05, 0.045]),
            (0.7, [0.0, 0.1]),
        ] {
            let f = specific_force_body([0.0, 0.0], omega, 0.0, r);
            let expected = [-omega * omega * r[0], -omega * omega * r[1], GRAVITY];
            assert!(close(f, expected, 1e-12), "{f:?} vs {expected:?}");
            // Magnitude omega^2 |r|, direction towards the centre of mass.
            let horizontal = (f[0] * f[0] + f[1] * f[1]).sqrt();
            let rr = (r[0] * r[0] + r[1] * r[1]).sqrt();
            assert!((horizontal - omega * omega * rr).abs() < 1e-12);
            assert!(f[0] * r[0] + f[1] * r[1] < 0.0);
        }
    }

    #[test]
    fn pure_angular_acceleration_gives_tangential_acceleration() {
        let alpha = 3.0;
        let r = [0.06, 0.02];
        let f = specific_force_body([0.0, 0.0], 0.0, alpha, r);
        // alpha z x r = alpha (-r_y, r_x): perpendicular to r, magnitude alpha |r|.
        assert!(close(f, [-alpha * r[1], alpha * r[0], GRAVITY], 1e-12));
        assert!((f[0] * r[0] + f[1] * r[1]).abs() < 1e-15);
    }

    #[test]
    fn a_level_resting_sensor_reads_plus_g_and_tilts_project_it() {
        let rot = rotation_zyx(1.0, 0.0, 0.0);
        let f = specific_force(&rot, [0.0; 3], [0.0; 3], [0.0; 3], [0.1, 0.0, 0.08]);
        assert!(close(f, [0.0, 0.0, GRAVITY], 1e-12));
        // Nose down (positive pitch): the body x axis points partly down, so the upward
        // specific force has a negative x part.
        let pitch = 0.01;
        let rot = rotation_zyx(0.3, pitch, 0.0);
        let f = specific_force(&rot, [0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3]);
        assert!((f[0] + GRAVITY * pitch.sin()).abs() < 1e-12, "{f:?}");
        // Left side up (positive roll): the body y axis points partly up.
        let roll = 0.02;
        let rot = rotation_zyx(-2.0, 0.0, roll);
        let f = specific_force(&rot, [0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3]);
        assert!((f[1] - GRAVITY * roll.sin()).abs() < 1e-12, "{f:?}");
    }

    #[test]
    fn rotation_is_orthonormal_and_body_to_sensor_inverts() {
        let r = rotation_zyx(2.1, 0.03, -0.02);
        let rtr = mat_mul(
            &[
                [r[0][0], r[1][0], r[2][0]],
                [r[0][1], r[1][1], r[2][1]],
                [r[0][2], r[1][2], r[2][2]],
            ],
            &r,
        );
        for (i, row) in rtr.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert!((v - IDENTITY[i][j]).abs() < 1e-14);
            }
        }
        let v = [0.3, -1.2, 9.0];
        assert!(close(sensor_to_body(body_to_sensor(v, 0.7), 0.7), v, 1e-14));
        // A sensor turned by +90 degrees sees the body x axis on its -y axis.
        assert!(close(
            body_to_sensor([1.0, 0.0, 0.0], std::f64::consts::FRAC_PI_2),
            [0.0, -1.0, 0.0],
            1e-15
        ));
    }

    #[test]
    fn body_rates_match_the_derivative_of_the_rotation() {
        // Angles as smooth functions of time; omega from the formula vs. R^T dR/dt numerically.
        let angles = |t: f64| {
            (
                [
                    0.02 * (3.0 * t).sin(),
                    0.06 * (3.0 * t).cos(),
                    -0.18 * (3.0 * t).sin(),
                ],
                [
                    0.015 * (5.0 * t).cos(),
                    -0.075 * (5.0 * t).sin(),
                    -0.375 * (5.0 * t).cos(),
                ],
                [0.4 * t + 0.3 * t * t, 0.4 + 0.6 * t, 0.6],
            )
        };
        let t = 0.37;
        let h = 1e-5;
        let (roll, pitch, yaw) = angles(t);
        let (omega, alpha) = body_rates_from_euler(roll, pitch, yaw);
        let rot = |t: f64| {
            let (r, p, y) = angles(t);
            rotation_zyx(y[0], p[0], r[0])
        };
        let (r0, rp, rm) = (rot(t), rot(t + h), rot(t - h));
        let mut dr = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                dr[i][j] = (rp[i][j] - rm[i][j]) / (2.0 * h);
            }
        }
        let rt = [
            [r0[0][0], r0[1][0], r0[2][0]],
            [r0[0][1], r0[1][1], r0[2][1]],
            [r0[0][2], r0[1][2], r0[2][2]],
        ];
        let w = mat_mul(&rt, &dr); // skew(omega)
        let omega_num = [w[2][1], w[0][2], w[1][0]];
        assert!(close(omega, omega_num, 1e-8), "{omega:?} vs {omega_num:?}");
        // alpha by differentiating omega numerically.
        let om = |t: f64| {
            let (r, p, y) = angles(t);
            body_rates_from_euler(r, p, y).0
        };
        let (op, on) = (om(t + h), om(t - h));
        let alpha_num = [0, 1, 2].map(|i| (op[i] - on[i]) / (2.0 * h));
        assert!(close(alpha, alpha_num, 1e-7), "{alpha:?} vs {alpha_num:?}");
        let rates = euler_rates_from_body(roll[0], pitch[0], omega);
        assert!(close(rates, [roll[1], pitch[1], yaw[1]], 1e-12));
    }
}
