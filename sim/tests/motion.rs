//! The motion model: limits, floor plan, and consistency of the kinematics with the trajectory.

use xslider_recording::ImuMounting;
use xslider_sim::kinematics::{
    add, body_to_sensor, cross, mat_mul, mat_t_vec, mat_vec, norm, rigid_body_acceleration,
    sensor_to_body, sub, Mat3, Vec3, GRAVITY,
};
use xslider_sim::planner::{MAX_ACCEL, MAX_SPEED, MAX_YAW_ACCEL, MAX_YAW_RATE, ROBOT_RADIUS};
use xslider_sim::{
    mounting_for_domain, noiseless_imu, Robot, SessionSpec, DEFAULT_CENTRE_SLIDER_CM, SIM_DT,
};

/// The robot of the campaign `seed`'s session in `domain`.
fn robot(seed: u64, domain: u32) -> Robot {
    Robot::for_session(&SessionSpec::with_duration(domain, 60.0, seed))
}

#[test]
fn the_robot_stays_on_the_floor_and_within_its_limits() {
    let mut robot = robot(11, 2);
    let plan = robot.floor_plan().clone();
    let (mut bumps, mut spin_steps, mut rest_steps, mut fast_steps) = (0, 0, 0, 0);
    let mut was_bumping = false;
    let mut max_tilt: f64 = 0.0;
    let steps = (3600.0 / SIM_DT) as usize;
    for _ in 0..steps {
        let s = robot.state();
        let p = [s.position[0], s.position[1]];
        assert!(
            plan.contains_disc(p, ROBOT_RADIUS - 0.005),
            "t = {:.2}: the robot at {p:?} leaves the floor",
            s.t
        );
        assert!(
            s.speed.abs() <= MAX_SPEED + 1e-9,
            "{}: speed {}",
            s.t,
            s.speed
        );
        assert!(s.yaw_rate.abs() <= MAX_YAW_RATE + 1e-9, "{}", s.yaw_rate);
        assert!(s.yaw_accel.abs() <= MAX_YAW_ACCEL + 1e-9, "{}", s.yaw_accel);
        if !s.bumping {
            assert!(
                s.forward_accel.abs() <= MAX_ACCEL + 1e-9,
                "{}: {}",
                s.t,
                s.forward_accel
            );
        }
        if s.bumping && !was_bumping {
            bumps += 1;
        }
        was_bumping = s.bumping;
        if s.speed == 0.0 && s.yaw_rate.abs() > 0.5 {
            spin_steps += 1;
        }
        if s.speed == 0.0 && s.yaw_rate == 0.0 {
            rest_steps += 1;
        }
        if s.speed > 0.25 {
            fast_steps += 1;
        }
        max_tilt = max_tilt.max(s.roll.abs()).max(s.pitch.abs());
        robot.step();
    }
    let distance = robot.distance();
    assert!(distance > 400.0 && distance < 1080.0, "{distance}");
    assert!(bumps >= 5, "{bumps} bumps");
    assert!(
        spin_steps as f64 * SIM_DT > 60.0,
        "in-place turns: {spin_steps}"
    );
    assert!(rest_steps as f64 * SIM_DT > 30.0, "stops: {rest_steps}");
    assert!(fast_steps as f64 * SIM_DT > 300.0, "{fast_steps}");
    assert!(max_tilt < 3f64.to_radians(), "{}", max_tilt.to_degrees());
}

fn transpose(m: &Mat3) -> Mat3 {
    [
        [m[0][0], m[1][0], m[2][0]],
        [m[0][1], m[1][1], m[2][1]],
        [m[0][2], m[1][2], m[2][2]],
    ]
}

/// Rodrigues: the rotation by the rotation vector `phi`.
fn exp_so3(phi: Vec3) -> Mat3 {
    let a = norm(phi);
    let k = if a < 1e-300 {
        [0.0; 3]
    } else {
        phi.map(|x| x / a)
    };
    let (s, c) = a.sin_cos();
    let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    let kx2 = mat_mul(&kx, &kx);
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = f64::from(u8::from(i == j)) + s * kx[i][j] + (1.0 - c) * kx2[i][j];
        }
    }
    r
}

/// Integrating the noiseless accelerometer (rotated to the world with the true attitude, plus
/// gravity) twice reproduces the sensor's trajectory, and integrating the noiseless gyro
/// reproduces the attitude.
#[test]
fn integrating_the_noiseless_imu_reproduces_the_trajectory() {
    let (_, imu2, _) = mounting_for_domain(7, DEFAULT_CENTRE_SLIDER_CM);
    let mut robot = robot(5, 7);
    let start = noiseless_imu(&robot.state(), &imu2);
    let mut p = start.position;
    let mut v = [0.0; 3];
    let mut rot = robot.state().rotation;
    // Gauss-Legendre nodes on a step.
    let nodes = [0.5 - 0.15f64.sqrt(), 0.5, 0.5 + 0.15f64.sqrt()];
    let weights = [5.0 / 18.0, 8.0 / 18.0, 5.0 / 18.0];
    let world_accel = |tau: f64, robot: &Robot| {
        let s = robot.state_at(tau);
        let m = noiseless_imu(&s, &imu2);
        let f_body = sensor_to_body(m.specific_force, imu2.yaw_rad);
        add(mat_vec(&s.rotation, f_body), [0.0, 0.0, -GRAVITY])
    };
    let seconds = 120.0;
    let mut max_err: f64 = 0.0;
    let mut max_local: f64 = 0.0;
    for _ in 0..(seconds / SIM_DT) as usize {
        let dt = SIM_DT;
        let mut dv = [0.0; 3];
        let mut dp = v.map(|x| x * dt);
        for (n, w) in nodes.iter().zip(weights) {
            let a = world_accel(n * dt, &robot);
            for i in 0..3 {
                dv[i] += w * dt * a[i];
                dp[i] += w * dt * (dt - n * dt) * a[i];
            }
        }
        // Attitude: 20 midpoint rotation-vector substeps with the gyro, from the integrated
        // attitude and (for the local error) from the true one.
        let mut local = robot.state().rotation;
        for q in 0..20 {
            let h = dt / 20.0;
            let s = robot.state_at((q as f64 + 0.5) * h);
            let w = sensor_to_body(noiseless_imu(&s, &imu2).angular_rate, imu2.yaw_rad);
            let step = exp_so3(w.map(|x| x * h));
            rot = mat_mul(&rot, &step);
            local = mat_mul(&local, &step);
        }
        v = add(v, dv);
        p = add(p, dp);
        robot.step();
        let s = robot.state();
        let truth = noiseless_imu(&s, &imu2);
        max_err = max_err.max(norm(sub(p, truth.position)));
        max_local = max_local.max(angle_between(&s.rotation, &local));
    }
    let s = robot.state();
    assert!(
        robot.distance() > 10.0,
        "the robot moved: {}",
        robot.distance()
    );
    assert!(max_err < 1e-5, "position error {max_err} m");
    // Velocity of the sensor point: v_cm + R (omega x r).
    let r = [imu2.x_m, imu2.y_m, xslider_sim::imu::IMU_HEIGHT_ABOVE_COM];
    let v_true = add(s.velocity, mat_vec(&s.rotation, cross(s.omega, r)));
    assert!(norm(sub(v, v_true)) < 1e-6, "{v:?} vs {v_true:?}");
    // Attitude: one step from the true attitude is off by the integrator's error only
    // (second order in the substep), and the whole run accumulates little.
    assert!(max_local < 5e-8, "one-step attitude error {max_local} rad");
    let angle = angle_between(&s.rotation, &rot);
    assert!(angle < 2e-5, "attitude error {angle} rad");
}

/// The angle of `a^T b`.
fn angle_between(a: &Mat3, b: &Mat3) -> f64 {
    let e = mat_mul(&transpose(a), b);
    norm([e[2][1] - e[1][2], e[0][2] - e[2][0], e[1][0] - e[0][1]]) / 2.0
}

/// For noiseless sensors the paired IMUs' specific forces differ by exactly the rigid-body terms
/// of their offset: `alpha x (r2 - r1) + omega x (omega x (r2 - r1))`, in every domain.
#[test]
fn paired_imus_differ_by_the_rigid_body_terms_of_their_offset() {
    for domain in 0..8 {
        let (imu1, imu2, _) = mounting_for_domain(domain, DEFAULT_CENTRE_SLIDER_CM);
        let mut robot = robot(3, domain);
        let r = |m: &ImuMounting| [m.x_m, m.y_m, 0.0];
        let dr = sub(r(&imu2), r(&imu1));
        let mut max_diff: f64 = 0.0;
        for k in 0..(40.0 / SIM_DT) as usize {
            let s = robot.state_at(if k % 2 == 0 { 0.0 } else { 0.0031 });
            let f1 = sensor_to_body(noiseless_imu(&s, &imu1).specific_force, imu1.yaw_rad);
            let f2 = sensor_to_body(noiseless_imu(&s, &imu2).specific_force, imu2.yaw_rad);
            let expected = rigid_body_acceleration([0.0; 3], s.omega, s.alpha, dr);
            let diff = sub(f2, f1);
            for i in 0..3 {
                assert!(
                    (diff[i] - expected[i]).abs() < 1e-12,
                    "{diff:?} vs {expected:?}"
                );
            }
            max_diff = max_diff.max(norm(diff));
            // Both gyros see the same body rate.
            let w1 = sensor_to_body(noiseless_imu(&s, &imu1).angular_rate, imu1.yaw_rad);
            let w2 = sensor_to_body(noiseless_imu(&s, &imu2).angular_rate, imu2.yaw_rad);
            assert!(norm(sub(w1, w2)) < 1e-12);
            robot.step();
        }
        assert!(
            max_diff > 0.01,
            "domain {domain}: the robot turned ({max_diff})"
        );
    }
}

/// The sensor frame is the body frame turned by the mounting yaw, and a resting level sensor
/// reads +g on z.
#[test]
fn resting_sensors_read_gravity_in_their_own_frame() {
    let robot = robot(1, 0);
    let s = robot.state();
    assert_eq!(s.speed, 0.0);
    let m = ImuMounting {
        x_m: 0.03,
        y_m: -0.02,
        yaw_rad: std::f64::consts::FRAC_PI_2,
    };
    let out = noiseless_imu(&s, &m);
    // Only the chassis' static tilt remains.
    assert!((norm(out.specific_force) - GRAVITY).abs() < 1e-9);
    assert!(out.specific_force[2] > 0.999 * GRAVITY);
    let body = mat_t_vec(&s.rotation, [0.0, 0.0, GRAVITY]);
    let expected = body_to_sensor(body, m.yaw_rad);
    assert!(norm(sub(out.specific_force, expected)) < 1e-12);
    assert!(norm(out.angular_rate) < 1e-12);
    assert!((norm(out.earth_rate) - 7.292115e-5).abs() < 1e-12);
}
