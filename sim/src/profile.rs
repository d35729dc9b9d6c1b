//! Jerk-limited motion profiles on the simulation grid: a profile is a list of pieces of
//! constant jerk, each a whole number of steps, so that integrating exactly step by step lands on
//! the target with zero rate and zero acceleration.

/// `(steps, jerk)` pieces.
pub type Pieces = Vec<(u32, f64)>;

/// Limits of one axis (linear: m, m/s, m/s^2, m/s^3; angular: rad, rad/s, ...).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    pub rate: f64,
    pub accel: f64,
    pub jerk: f64,
}

/// Phase durations (s) of a symmetric S-curve accelerating from rest to `peak` rate.
fn accel_phases(peak: f64, lim: &Limits) -> (f64, f64) {
    if peak <= lim.accel * lim.accel / lim.jerk {
        ((peak / lim.jerk).sqrt(), 0.0)
    } else {
        let tj = lim.accel / lim.jerk;
        (tj, peak / lim.accel - tj)
    }
}

fn steps(t: f64, dt: f64) -> u32 {
    (t / dt - 1e-9).ceil().max(0.0) as u32
}

/// A rest-to-rest move of `distance` (either sign) within `lim`, as whole-step pieces.
/// Rounding the phases up to whole steps and rescaling the jerk keeps every limit.
pub fn move_profile(distance: f64, lim: &Limits, dt: f64) -> Pieces {
    let d = distance.abs();
    if d < 1e-12 {
        return Vec::new();
    }
    let sign = distance.signum();
    // Distance of accelerating to `peak` and braking back to rest.
    let accel_distance = |peak: f64| {
        let (tj, ta) = accel_phases(peak, lim);
        peak * (2.0 * tj + ta)
    };
    let mut peak = lim.rate;
    if accel_distance(peak) > d {
        let (mut lo, mut hi) = (0.0, lim.rate);
        for _ in 0..80 {
            let mid = 0.5 * (lo + hi);
            if accel_distance(mid) > d {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        peak = lo;
    }
    let (tj, ta) = accel_phases(peak, lim);
    let tv = ((d - accel_distance(peak)) / peak).max(0.0);
    let nj = steps(tj, dt).max(1);
    let na = steps(ta, dt);
    let nv = steps(tv, dt);
    let (tj, ta, tv) = (nj as f64 * dt, na as f64 * dt, nv as f64 * dt);
    let jerk = sign * d / (tj * (tj + ta) * (2.0 * tj + ta + tv));
    vec![
        (nj, jerk),
        (na, 0.0),
        (nj, -jerk),
        (nv, 0.0),
        (nj, -jerk),
        (na, 0.0),
        (nj, jerk),
    ]
    .into_iter()
    .filter(|p| p.0 > 0)
    .collect()
}

/// Driving `distance` forward into an obstacle: a jerk-limited start to the approach speed
/// (at most `lim.rate`), cruising, then the impact: the speed drops to zero in `2 impact_steps`
/// steps with a triangular deceleration pulse of peak `approach speed / (impact_steps dt)`.
pub fn bump_profile(distance: f64, lim: &Limits, impact_steps: u32, dt: f64) -> Pieces {
    let d = distance.abs();
    if d < 1e-6 {
        return Vec::new();
    }
    let tb = impact_steps as f64 * dt;
    // Distance per unit of approach speed, for continuous phases.
    let dist = |peak: f64| {
        let (tj, ta) = accel_phases(peak, lim);
        peak * (tj + 0.5 * ta + tb)
    };
    let mut peak = lim.rate;
    if dist(peak) > d {
        let (mut lo, mut hi) = (0.0, lim.rate);
        for _ in 0..80 {
            let mid = 0.5 * (lo + hi);
            if dist(mid) > d {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        peak = lo;
    }
    let (tj, ta) = accel_phases(peak, lim);
    let tc = ((d - dist(peak)) / peak).max(0.0);
    let nj = steps(tj, dt).max(1);
    let na = steps(ta, dt);
    let nc = steps(tc, dt);
    let (tj, ta, tc) = (nj as f64 * dt, na as f64 * dt, nc as f64 * dt);
    // Every piece scales with the approach speed; pick it to cover the distance exactly.
    let speed = d / (tj + 0.5 * ta + tc + tb);
    let j_start = speed / (tj * (tj + ta));
    let j_impact = speed / (tb * tb);
    let s = distance.signum();
    vec![
        (nj, s * j_start),
        (na, 0.0),
        (nj, -s * j_start),
        (nc, 0.0),
        (impact_steps, -s * j_impact),
        (impact_steps, s * j_impact),
    ]
    .into_iter()
    .filter(|p| p.0 > 0)
    .collect()
}

/// Total steps of a profile.
pub fn duration_steps(p: &Pieces) -> u32 {
    p.iter().map(|x| x.0).sum()
}

/// Integrates a profile exactly, step by step: (position, rate, accel) after each step.
pub fn integrate(p: &Pieces, dt: f64) -> Vec<(f64, f64, f64)> {
    let (mut s, mut v, mut a) = (0.0, 0.0, 0.0);
    let mut out = Vec::new();
    for &(n, j) in p {
        for _ in 0..n {
            s += v * dt + a * dt * dt / 2.0 + j * dt * dt * dt / 6.0;
            v += a * dt + j * dt * dt / 2.0;
            a += j * dt;
            out.push((s, v, a));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.005;
    const LIN: Limits = Limits {
        rate: 0.3,
        accel: 0.5,
        jerk: 2.0,
    };
    const ANG: Limits = Limits {
        rate: 1.8,
        accel: 3.0,
        jerk: 20.0,
    };

    #[test]
    fn moves_land_at_rest_on_target_within_limits() {
        for (d, lim) in [
            (5.0, LIN),
            (0.3, LIN),
            (0.01, LIN),
            (-0.05, LIN),
            (std::f64::consts::FRAC_PI_2, ANG),
            (-std::f64::consts::PI, ANG),
            (0.02, ANG),
        ] {
            let p = move_profile(d, &lim, DT);
            let states = integrate(&p, DT);
            let (s, v, a) = *states.last().unwrap();
            assert!((s - d).abs() < 1e-9, "{d}: {s}");
            assert!(v.abs() < 1e-9 && a.abs() < 1e-9, "{v} {a}");
            for &(_, v, a) in &states {
                assert!(v.abs() <= lim.rate + 1e-9 && a.abs() <= lim.accel + 1e-9);
                assert!(v * d >= -1e-12, "no overshoot backwards");
            }
            for &(_, j) in &p {
                assert!(j.abs() <= lim.jerk + 1e-9);
            }
        }
    }

    #[test]
    fn bumps_cover_the_distance_and_end_with_a_hard_stop() {
        let p = bump_profile(1.2, &LIN, 6, DT);
        let states = integrate(&p, DT);
        let (s, v, a) = *states.last().unwrap();
        assert!((s - 1.2).abs() < 1e-9 && v.abs() < 1e-9 && a.abs() < 1e-9);
        let peak_decel = states.iter().map(|x| -x.2).fold(0.0, f64::max);
        // 0.3 m/s lost in 60 ms: a 10 m/s^2 pulse.
        assert!(peak_decel > 5.0, "{peak_decel}");
        assert!(states.iter().all(|x| x.1 <= 0.3 + 1e-9));
    }
}
