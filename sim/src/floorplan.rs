//! The flat the robot cleans: five rectangular rooms (about 75 m^2) joined to a corridor by
//! doorways, the floor's height profile (slight unevenness, door thresholds) and the indoor
//! magnetic field (the Earth's field plus dipole-like disturbances in the walls).

use crate::kinematics::Vec3;

/// An axis-aligned rectangle, metres, world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl Rect {
    pub const fn new(x0: f64, y0: f64, x1: f64, y1: f64) -> Rect {
        Rect { x0, y0, x1, y1 }
    }
    pub fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.x0 && p[0] <= self.x1 && p[1] >= self.y0 && p[1] <= self.y1
    }
    pub fn shrink(&self, m: f64) -> Rect {
        Rect::new(self.x0 + m, self.y0 + m, self.x1 - m, self.y1 - m)
    }
    pub fn width(&self) -> f64 {
        self.x1 - self.x0
    }
    pub fn height(&self) -> f64 {
        self.y1 - self.y0
    }
    pub fn area(&self) -> f64 {
        self.width() * self.height()
    }
    pub fn centre(&self) -> [f64; 2] {
        [(self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0]
    }
}

/// A doorway from a room into the corridor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Door {
    /// The gap in the wall.
    pub rect: Rect,
    pub centre: [f64; 2],
    /// Unit vector from the doorway into the room.
    pub into_room: [f64; 2],
}

#[derive(Clone, Debug, PartialEq)]
pub struct Room {
    pub name: &'static str,
    pub rect: Rect,
    /// The doorway to the corridor; `None` for the corridor itself.
    pub door: Option<Door>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct FloorPlan {
    pub rooms: Vec<Room>,
    /// Index of the corridor in `rooms`.
    pub corridor: usize,
    /// The corridor's centre line (x), along which the robot travels between doors.
    pub corridor_x: f64,
    /// Where the robot rests between cleaning runs (its CoM), facing +x.
    pub dock: [f64; 2],
}

impl FloorPlan {
    /// The flat of the measurement campaign (a stand-in for the paper's Stuttgart flat).
    pub fn flat() -> FloorPlan {
        let door = |x0: f64, y0: f64, into_room: [f64; 2]| {
            let rect = Rect::new(x0, y0, x0 + 0.1, y0 + 0.9);
            Door {
                rect,
                centre: rect.centre(),
                into_room,
            }
        };
        FloorPlan {
            rooms: vec![
                Room {
                    name: "living",
                    rect: Rect::new(0.0, 0.0, 5.2, 4.4),
                    door: Some(door(5.2, 1.6, [-1.0, 0.0])),
                },
                Room {
                    name: "study",
                    rect: Rect::new(0.0, 4.5, 5.2, 7.6),
                    door: Some(door(5.2, 5.6, [-1.0, 0.0])),
                },
                Room {
                    name: "corridor",
                    rect: Rect::new(5.3, 0.0, 6.5, 7.6),
                    door: None,
                },
                Room {
                    name: "kitchen",
                    rect: Rect::new(6.6, 0.0, 9.8, 3.4),
                    door: Some(door(6.5, 1.2, [1.0, 0.0])),
                },
                Room {
                    name: "bedroom",
                    rect: Rect::new(6.6, 3.5, 10.4, 7.6),
                    door: Some(door(6.5, 5.0, [1.0, 0.0])),
                },
            ],
            corridor: 2,
            corridor_x: 5.9,
            dock: [0.4, 3.0],
        }
    }

    /// Floor area: rooms and doorways, m^2.
    pub fn area_m2(&self) -> f64 {
        self.rooms
            .iter()
            .map(|r| r.rect.area() + r.door.map_or(0.0, |d| d.rect.area()))
            .sum()
    }

    /// Whether a point is on the floor (in a room or a doorway).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        self.rooms
            .iter()
            .any(|r| r.rect.contains(p) || r.door.is_some_and(|d| d.rect.contains(p)))
    }

    /// Whether a disc of `radius` around `p` lies on the floor (checked on its centre and 64
    /// points of its rim).
    pub fn contains_disc(&self, p: [f64; 2], radius: f64) -> bool {
        self.contains(p)
            && (0..64).all(|i| {
                let a = i as f64 * std::f64::consts::TAU / 64.0;
                self.contains([p[0] + radius * a.cos(), p[1] + radius * a.sin()])
            })
    }

    /// The room a point is in (doorways belong to no room).
    pub fn room_of(&self, p: [f64; 2]) -> Option<usize> {
        self.rooms.iter().position(|r| r.rect.contains(p))
    }
}

/// One sinusoidal undulation of the floor: `amplitude * sin(k . p + phase)`.
struct Undulation {
    amplitude: f64,
    k: [f64; 2],
    phase: f64,
}

/// A smooth threshold ridge across a wall line `x = x_line`: `height * exp(-(x - x_line)^2 /
/// (2 width^2))`. `width` is the robot's wheelbase scale: the chassis averages the floor over it.
struct Ridge {
    x_line: f64,
    height: f64,
    width: f64,
}

/// The floor's height around a point: value, gradient, Hessian and the Hessian's time
/// derivative along a velocity.
pub struct FloorSample {
    pub h: f64,
    pub grad: [f64; 2],
    pub hess: [[f64; 2]; 2],
    pub hess_dot: [[f64; 2]; 2],
}

/// The floor's height profile as the chassis feels it (millimetres of unevenness over metres,
/// and the door thresholds), fixed for the flat.
pub struct Floor {
    undulations: Vec<Undulation>,
    ridges: Vec<Ridge>,
}

impl Floor {
    pub fn flat() -> Floor {
        let und = |amplitude_mm: f64, wavelength: f64, direction_deg: f64, phase: f64| {
            let k = std::f64::consts::TAU / wavelength;
            let d = direction_deg.to_radians();
            Undulation {
                amplitude: amplitude_mm * 1e-3,
                k: [k * d.cos(), k * d.sin()],
                phase,
            }
        };
        Floor {
            undulations: vec![
                und(0.8, 2.3, 20.0, 0.3),
                und(0.5, 1.1, 110.0, 1.7),
                und(1.2, 4.5, 250.0, 4.1),
                und(0.3, 0.6, 65.0, 2.2),
            ],
            ridges: vec![
                Ridge {
                    x_line: 5.25,
                    height: 1.5e-3,
                    width: 0.12,
                },
                Ridge {
                    x_line: 6.55,
                    height: 1.5e-3,
                    width: 0.12,
                },
            ],
        }
    }

    pub fn sample(&self, p: [f64; 2], v: [f64; 2]) -> FloorSample {
        let mut out = FloorSample {
            h: 0.0,
            grad: [0.0; 2],
            hess: [[0.0; 2]; 2],
            hess_dot: [[0.0; 2]; 2],
        };
        for u in &self.undulations {
            let theta = u.k[0] * p[0] + u.k[1] * p[1] + u.phase;
            let (s, c) = theta.sin_cos();
            let w = u.k[0] * v[0] + u.k[1] * v[1];
            out.h += u.amplitude * s;
            for i in 0..2 {
                out.grad[i] += u.amplitude * c * u.k[i];
                for j in 0..2 {
                    out.hess[i][j] -= u.amplitude * s * u.k[i] * u.k[j];
                    out.hess_dot[i][j] -= u.amplitude * c * w * u.k[i] * u.k[j];
                }
            }
        }
        for r in &self.ridges {
            let d = p[0] - r.x_line;
            let w2 = r.width * r.width;
            let e = r.height * (-d * d / (2.0 * w2)).exp();
            if e < 1e-12 {
                continue;
            }
            // Derivatives of a Gaussian in x.
            let h1 = -d / w2 * e;
            let h2 = (d * d / (w2 * w2) - 1.0 / w2) * e;
            let h3 = (3.0 * d / (w2 * w2) - d * d * d / (w2 * w2 * w2)) * e;
            out.h += e;
            out.grad[0] += h1;
            out.hess[0][0] += h2;
            out.hess_dot[0][0] += h3 * v[0];
        }
        out
    }
}

/// A magnetic dipole: position (world, m, z above the floor) and moment (A m^2).
struct Dipole {
    at: Vec3,
    moment: Vec3,
}

/// The field of a dipole at `r` from it: `mu0 / (4 pi) (3 (m . r^) r^ - m) / |r|^3`, in uT.
pub fn dipole_field_ut(moment: Vec3, r: Vec3) -> Vec3 {
    let d2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    let d = d2.sqrt();
    let inv3 = 1.0 / (d2 * d);
    let mr = (moment[0] * r[0] + moment[1] * r[1] + moment[2] * r[2]) / d2;
    // mu0 / 4 pi = 1e-7 T m / A = 0.1 uT m^3 / (A m^2)
    [0, 1, 2].map(|i| 0.1 * (3.0 * mr * r[i] - moment[i]) * inv3)
}

/// The Earth's field in Stuttgart (about 48 uT, inclination 64 degrees) and the flat's
/// disturbances: radiators, a fridge, steel in the walls.
pub struct MagneticField {
    earth: Vec3,
    dipoles: Vec<Dipole>,
}

/// Total field intensity, uT.
pub const EARTH_FIELD_UT: f64 = 48.0;
/// Inclination (the field points down, north), degrees.
pub const EARTH_INCLINATION_DEG: f64 = 64.0;

impl MagneticField {
    pub fn flat() -> MagneticField {
        let inc = EARTH_INCLINATION_DEG.to_radians();
        let dip = |x: f64, y: f64, z: f64, m: [f64; 3]| Dipole {
            at: [x, y, z],
            moment: m,
        };
        MagneticField {
            earth: [EARTH_FIELD_UT * inc.cos(), 0.0, -EARTH_FIELD_UT * inc.sin()],
            dipoles: vec![
                // Living room radiator under the window (south wall).
                dip(2.5, -0.12, 0.4, [0.6, 1.2, -1.4]),
                // Steel beam in the wall between living room and corridor.
                dip(5.25, 3.6, 0.15, [-0.9, 0.4, 1.1]),
                // Wiring in the wall between living room and study.
                dip(3.1, 4.45, 0.3, [0.7, -0.5, 0.4]),
                // Study: a desktop computer against the west wall.
                dip(-0.12, 6.1, 0.6, [1.0, 0.3, -0.8]),
                // Kitchen: the fridge behind the east wall.
                dip(9.95, 2.7, 0.8, [-2.5, 1.5, -3.5]),
                // Corridor: a metal shoe cabinet.
                dip(6.6, 3.0, 0.3, [0.3, -0.8, -0.6]),
                // Bedroom radiator on the north wall.
                dip(8.6, 7.72, 0.4, [-0.7, -1.3, 1.2]),
            ],
        }
    }

    /// The Earth's field alone, world frame, uT.
    pub fn earth(&self) -> Vec3 {
        self.earth
    }

    /// The field at a world point `p` (x, y, height above the floor), uT.
    pub fn at(&self, p: Vec3) -> Vec3 {
        let mut b = self.earth;
        for d in &self.dipoles {
            let r = [p[0] - d.at[0], p[1] - d.at[1], p[2] - d.at[2]];
            let f = dipole_field_ut(d.moment, r);
            for i in 0..3 {
                b[i] += f[i];
            }
        }
        // A gentle field gradient from reinforcement steel in the floor slab.
        let g = 0.8 * (0.9 * p[0] + 0.2).sin() * (0.7 * p[1] - 0.4).cos();
        b[0] += g;
        b[1] += 0.6 * (0.5 * p[0] - 0.8 * p[1] + 1.3).sin();
        b[2] += 0.5 * g;
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flat_has_about_75_square_metres_and_connected_rooms() {
        let plan = FloorPlan::flat();
        let area = plan.area_m2();
        assert!((60.0..=80.0).contains(&area), "{area}");
        for room in &plan.rooms {
            if let Some(door) = room.door {
                // Both sides of each doorway are on the floor, and the doorway itself.
                let inside = [
                    door.centre[0] + 0.3 * door.into_room[0],
                    door.centre[1] + 0.3 * door.into_room[1],
                ];
                let outside = [
                    door.centre[0] - 0.3 * door.into_room[0],
                    door.centre[1] - 0.3 * door.into_room[1],
                ];
                assert!(plan.contains(door.centre));
                assert_eq!(
                    plan.room_of(inside),
                    plan.rooms.iter().position(|r| r == room)
                );
                assert_eq!(plan.room_of(outside), Some(plan.corridor));
                assert!(plan.contains_disc(door.centre, 0.2));
            }
        }
        assert!(!plan.contains([5.25, 0.5])); // inside the wall
        assert!(plan.contains_disc(plan.dock, 0.175));
    }

    #[test]
    fn floor_derivatives_match_finite_differences() {
        let floor = Floor::flat();
        let p = [5.31, 2.2];
        let v = [0.25, -0.1];
        let s = floor.sample(p, v);
        let h = 1e-6;
        for i in 0..2 {
            let mut pp = p;
            let mut pm = p;
            pp[i] += h;
            pm[i] -= h;
            let (sp, sm) = (floor.sample(pp, v), floor.sample(pm, v));
            assert!(((sp.h - sm.h) / (2.0 * h) - s.grad[i]).abs() < 1e-8);
            for j in 0..2 {
                assert!(((sp.grad[j] - sm.grad[j]) / (2.0 * h) - s.hess[i][j]).abs() < 1e-6);
            }
        }
        // Hessian time derivative along the velocity.
        let dt = 1e-6;
        let (sp, sm) = (
            floor.sample([p[0] + v[0] * dt, p[1] + v[1] * dt], v),
            floor.sample([p[0] - v[0] * dt, p[1] - v[1] * dt], v),
        );
        for i in 0..2 {
            for j in 0..2 {
                let num = (sp.hess[i][j] - sm.hess[i][j]) / (2.0 * dt);
                assert!(
                    (num - s.hess_dot[i][j]).abs() < 1e-5,
                    "{num} {}",
                    s.hess_dot[i][j]
                );
            }
        }
    }

    #[test]
    fn the_field_is_the_earths_away_from_walls_and_disturbed_near_them() {
        let field = MagneticField::flat();
        let earth = field.earth();
        let horizontal = (earth[0] * earth[0] + earth[1] * earth[1]).sqrt();
        assert!((horizontal - 21.0).abs() < 0.2, "{horizontal}");
        let centre = field.at([2.6, 2.2, 0.135]);
        let near_radiator = field.at([2.5, 0.2, 0.135]);
        let dev = |b: Vec3| ((b[0] - earth[0]).powi(2) + (b[1] - earth[1]).powi(2)).sqrt();
        assert!(dev(centre) < 2.0, "{centre:?}");
        assert!(dev(near_radiator) > 3.0, "{near_radiator:?}");
    }
}
