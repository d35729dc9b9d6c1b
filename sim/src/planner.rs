//! The cleaning behaviour: a Roborock-like mission through the flat (edge cleaning along the
//! walls, boustrophedon lanes, doorway transits, docking and rests), with stops, wall bumps at
//! lane ends and corners and the occasional unseen obstacle. Tasks are expanded into motions
//! lazily from the robot's actual pose, so small deviations never accumulate.

use std::collections::VecDeque;
use std::f64::consts::{FRAC_PI_2, PI};

use crate::floorplan::{FloorPlan, Rect};
use crate::kinematics::wrap_pi;
use crate::profile::Limits;
use crate::rng::Rng;

/// Robot radius (m): a 35 cm disc around the centre of mass.
pub const ROBOT_RADIUS: f64 = 0.175;
/// Distance of the centre of mass from a wall when the bumper has hit it.
pub const CONTACT_DISTANCE: f64 = 0.178;
/// Offset from the walls for edge cleaning (wall following).
pub const EDGE_OFFSET: f64 = 0.22;
/// Offset of the zig-zag lanes' ends and outer lanes from the walls.
pub const LANE_MARGIN: f64 = 0.25;
/// Maximum linear speed, m/s.
pub const MAX_SPEED: f64 = 0.3;
/// Maximum linear acceleration outside bumps, m/s^2.
pub const MAX_ACCEL: f64 = 0.5;
/// Maximum yaw rate, rad/s.
pub const MAX_YAW_RATE: f64 = 1.9;
/// Maximum yaw acceleration, rad/s^2.
pub const MAX_YAW_ACCEL: f64 = 3.0;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// What the robot does next, for the executor to turn into jerk pieces.
#[derive(Clone, Debug, PartialEq)]
pub enum Motion {
    /// Rotate in place by `angle` (rad, signed).
    Turn { angle: f64, limits: Limits },
    /// Drive straight `distance` (m, negative backwards); `wobble` is the amplitude of a small
    /// steering correction (rad) superimposed on the way.
    Drive {
        distance: f64,
        limits: Limits,
        wobble: f64,
    },
    /// Drive `distance` forward into an obstacle and stop hard on impact.
    Bump {
        distance: f64,
        limits: Limits,
        impact_steps: u32,
    },
    /// Stand still.
    Dwell { seconds: f64 },
}

#[derive(Clone, Debug)]
enum Task {
    GoTo {
        target: [f64; 2],
        speed: f64,
    },
    Straight {
        target: [f64; 2],
        speed: f64,
    },
    Face {
        heading: f64,
    },
    /// Drive along the heading until the CoM is at contact distance from the wall line
    /// `coord` of axis `axis` (0: x, 1: y), then stop on impact.
    BumpWall {
        axis: usize,
        coord: f64,
        speed: f64,
    },
    BumpAhead {
        distance: f64,
        speed: f64,
    },
    Reverse {
        distance: f64,
    },
    Turn {
        angle: f64,
    },
    Forward {
        distance: f64,
        speed: f64,
    },
    Dwell {
        seconds: f64,
    },
}

#[derive(Clone, Copy, Debug)]
enum Job {
    Clean(usize),
    Dock,
    Rest(f64),
}

/// The robot's motion limits: a property of its firmware and motors, so one campaign (one
/// robot) has one set, whatever the slider position. The yaw-rate limit matters most: the
/// lever-arm signal scales with its square.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlannerLimits {
    pub linear: Limits,
    pub angular: Limits,
}

impl PlannerLimits {
    pub(crate) fn draw(rng: &mut Rng) -> PlannerLimits {
        let linear = Limits {
            rate: MAX_SPEED,
            accel: rng.range(0.4, MAX_ACCEL),
            jerk: rng.range(1.5, 2.5),
        };
        let angular = Limits {
            rate: rng.range(1.4, MAX_YAW_RATE),
            accel: rng.range(2.5, MAX_YAW_ACCEL),
            jerk: rng.range(15.0, 25.0),
        };
        PlannerLimits { linear, angular }
    }
}

pub struct Planner {
    plan: FloorPlan,
    /// The trajectory's randomness (which rooms, lanes, pauses, bumps): per session.
    rng: Rng,
    tasks: VecDeque<Task>,
    jobs: VecDeque<Job>,
    lin: Limits,
    ang: Limits,
}

impl Planner {
    pub fn new(plan: FloorPlan, limits: PlannerLimits, mut rng: Rng) -> Planner {
        let mut jobs = VecDeque::new();
        jobs.push_back(Job::Rest(rng.range(3.0, 6.0)));
        Planner {
            plan,
            rng,
            tasks: VecDeque::new(),
            jobs,
            lin: limits.linear,
            ang: limits.angular,
        }
    }

    pub fn floor_plan(&self) -> &FloorPlan {
        &self.plan
    }

    /// The next motion from the current pose.
    pub fn next(&mut self, pose: Pose) -> Motion {
        loop {
            let Some(task) = self.tasks.pop_front() else {
                self.expand_next_job(pose);
                continue;
            };
            if let Some(motion) = self.expand(task, pose) {
                // Now and then the robot pauses (re-planning, a person in the way).
                if matches!(motion, Motion::Drive { .. }) && self.rng.chance(0.01) {
                    let seconds = self.rng.range(1.0, 5.0);
                    self.tasks.push_front(Task::Dwell { seconds });
                }
                return motion;
            }
        }
    }

    fn linear(&self, speed: f64) -> Limits {
        Limits {
            rate: speed.min(MAX_SPEED),
            ..self.lin
        }
    }

    fn turn_limits(&mut self) -> Limits {
        Limits {
            rate: self.ang.rate * self.rng.range(0.8, 1.0),
            ..self.ang
        }
    }

    fn expand(&mut self, task: Task, pose: Pose) -> Option<Motion> {
        match task {
            Task::GoTo { target, speed } => {
                let (dx, dy) = (target[0] - pose.x, target[1] - pose.y);
                if dx.hypot(dy) < 1e-3 {
                    return None;
                }
                self.tasks.push_front(Task::Straight { target, speed });
                let angle = wrap_pi(dy.atan2(dx) - pose.yaw);
                (angle.abs() > 1e-4).then(|| Motion::Turn {
                    angle,
                    limits: self.turn_limits(),
                })
            }
            Task::Straight { target, speed } => {
                let distance = (target[0] - pose.x).hypot(target[1] - pose.y);
                if distance < 1e-3 {
                    return None;
                }
                let wobble = if distance > 1.0 {
                    self.rng.sym(0.5f64.to_radians())
                } else {
                    0.0
                };
                Some(Motion::Drive {
                    distance,
                    limits: self.linear(speed),
                    wobble,
                })
            }
            Task::Face { heading } => {
                let angle = wrap_pi(heading - pose.yaw);
                (angle.abs() > 1e-4).then(|| Motion::Turn {
                    angle,
                    limits: self.turn_limits(),
                })
            }
            Task::BumpWall { axis, coord, speed } => {
                let (p, dir) = if axis == 0 {
                    (pose.x, pose.yaw.cos())
                } else {
                    (pose.y, pose.yaw.sin())
                };
                if dir.abs() < 0.5 {
                    return None;
                }
                let target = coord - CONTACT_DISTANCE * dir.signum();
                let distance = (target - p) / dir;
                (distance > 0.01).then(|| Motion::Bump {
                    distance,
                    limits: self.linear(speed),
                    impact_steps: 4 + self.rng.index(5) as u32,
                })
            }
            Task::BumpAhead { distance, speed } => (distance > 0.01).then(|| Motion::Bump {
                distance,
                limits: self.linear(speed),
                impact_steps: 4 + self.rng.index(5) as u32,
            }),
            Task::Reverse { distance } => (distance > 1e-3).then(|| Motion::Drive {
                distance: -distance,
                limits: self.linear(0.15),
                wobble: 0.0,
            }),
            Task::Turn { angle } => (angle.abs() > 1e-4).then(|| Motion::Turn {
                angle,
                limits: self.turn_limits(),
            }),
            Task::Forward { distance, speed } => (distance > 1e-3).then(|| Motion::Drive {
                distance,
                limits: self.linear(speed),
                wobble: 0.0,
            }),
            Task::Dwell { seconds } => (seconds > 0.0).then_some(Motion::Dwell { seconds }),
        }
    }

    fn expand_next_job(&mut self, pose: Pose) {
        if self.jobs.is_empty() {
            // One cleaning run: every room in a random order, then back to the dock.
            let mut rooms: Vec<usize> = (0..self.plan.rooms.len()).collect();
            for i in (1..rooms.len()).rev() {
                let j = self.rng.index(i + 1);
                rooms.swap(i, j);
            }
            self.jobs.extend(rooms.into_iter().map(Job::Clean));
            self.jobs.push_back(Job::Dock);
            let rest = self.rng.range(20.0, 60.0);
            self.jobs.push_back(Job::Rest(rest));
        }
        match self.jobs.pop_front().expect("refilled above") {
            Job::Rest(seconds) => self.tasks.push_back(Task::Dwell { seconds }),
            Job::Dock => {
                let living = 0;
                self.navigate([pose.x, pose.y], living);
                let dock = self.plan.dock;
                self.tasks.push_back(Task::GoTo {
                    target: [dock[0] + 0.6, dock[1]],
                    speed: MAX_SPEED,
                });
                self.tasks.push_back(Task::GoTo {
                    target: dock,
                    speed: 0.15,
                });
                self.tasks.push_back(Task::Face { heading: 0.0 });
            }
            Job::Clean(room) => {
                self.navigate([pose.x, pose.y], room);
                let from = self.last_target().unwrap_or([pose.x, pose.y]);
                let end = self.edge_clean(room, from);
                self.zigzag(room, end);
            }
        }
    }

    fn last_target(&self) -> Option<[f64; 2]> {
        self.tasks.iter().rev().find_map(|t| match t {
            Task::GoTo { target, .. } => Some(*target),
            _ => None,
        })
    }

    fn current_room(&self, p: [f64; 2]) -> usize {
        self.plan.room_of(p).unwrap_or_else(|| {
            // In a doorway: the nearest room centre.
            let mut best = (f64::INFINITY, 0);
            for (i, r) in self.plan.rooms.iter().enumerate() {
                let c = r.rect.centre();
                let d = (c[0] - p[0]).hypot(c[1] - p[1]);
                if d < best.0 {
                    best = (d, i);
                }
            }
            best.1
        })
    }

    /// Waypoints from `p` into `room` through the doorways and along the corridor.
    fn navigate(&mut self, p: [f64; 2], room: usize) {
        let from = self.current_room(p);
        if from == room {
            return;
        }
        let corridor = self.plan.corridor;
        let cx = self.plan.corridor_x;
        let speed = MAX_SPEED;
        let door_points = |r: usize| {
            let d = self.plan.rooms[r].door.expect("rooms have doors");
            let inner = [
                d.centre[0] + 0.45 * d.into_room[0],
                d.centre[1] + 0.45 * d.into_room[1],
            ];
            (inner, [cx, d.centre[1]])
        };
        if from != corridor {
            let (inner, outer) = door_points(from);
            self.tasks.push_back(Task::GoTo {
                target: inner,
                speed,
            });
            self.tasks.push_back(Task::GoTo {
                target: outer,
                speed,
            });
        }
        if room != corridor {
            let (inner, outer) = door_points(room);
            if from == corridor {
                // First onto the centre line, then along it.
                let y = p[1].clamp(0.6, self.plan.rooms[corridor].rect.y1 - 0.6);
                self.tasks.push_back(Task::GoTo {
                    target: [cx, y],
                    speed,
                });
            }
            self.tasks.push_back(Task::GoTo {
                target: outer,
                speed,
            });
            self.tasks.push_back(Task::GoTo {
                target: inner,
                speed,
            });
        }
    }

    /// Drive once around the room along its walls; returns where it ends.
    fn edge_clean(&mut self, room: usize, from: [f64; 2]) -> [f64; 2] {
        let rect = self.plan.rooms[room].rect;
        let e = rect.shrink(EDGE_OFFSET);
        let corners = [[e.x0, e.y0], [e.x1, e.y0], [e.x1, e.y1], [e.x0, e.y1]];
        let start = nearest(&corners, from);
        let speed = self.rng.range(0.18, 0.25);
        self.tasks.push_back(Task::GoTo {
            target: corners[start],
            speed,
        });
        let ccw = self.rng.chance(0.5);
        let mut at = start;
        for _ in 0..4 {
            let next = if ccw { (at + 1) % 4 } else { (at + 3) % 4 };
            let (a, b) = (corners[at], corners[next]);
            if self.rng.chance(0.3) {
                self.bump_into_wall(&rect, a, b, EDGE_OFFSET, speed);
            } else {
                self.tasks.push_back(Task::GoTo { target: b, speed });
            }
            at = next;
        }
        corners[start]
    }

    /// Drive from `a` towards `b` (axis-aligned) on into the wall beyond `b`, then back off to
    /// `offset` from it.
    fn bump_into_wall(&mut self, rect: &Rect, a: [f64; 2], b: [f64; 2], offset: f64, speed: f64) {
        let (axis, coord, heading) = if (b[0] - a[0]).abs() > (b[1] - a[1]).abs() {
            if b[0] > a[0] {
                (0, rect.x1, 0.0)
            } else {
                (0, rect.x0, PI)
            }
        } else if b[1] > a[1] {
            (1, rect.y1, FRAC_PI_2)
        } else {
            (1, rect.y0, -FRAC_PI_2)
        };
        self.tasks.push_back(Task::Face { heading });
        self.tasks.push_back(Task::BumpWall {
            axis,
            coord,
            speed: speed.min(self.rng.range(0.12, 0.25)),
        });
        self.tasks.push_back(Task::Reverse {
            distance: offset - CONTACT_DISTANCE,
        });
    }

    /// Boustrophedon lanes over the room, starting near `from`.
    fn zigzag(&mut self, room: usize, from: [f64; 2]) {
        let rect = self.plan.rooms[room].rect;
        let z = rect.shrink(LANE_MARGIN);
        let along_x = if self.rng.chance(0.7) {
            z.width() >= z.height()
        } else {
            z.width() < z.height()
        };
        let spacing = 0.3 + self.rng.sym(0.02);
        // Lane coordinate (across) and the lane ends (along).
        let (lo, hi, a0, a1) = if along_x {
            (z.y0, z.y1, z.x0, z.x1)
        } else {
            (z.x0, z.x1, z.y0, z.y1)
        };
        let mut lanes = Vec::new();
        let mut c = lo;
        while c <= hi + 1e-9 {
            lanes.push(c);
            c += spacing;
        }
        if hi - lanes[lanes.len() - 1] > 0.08 {
            lanes.push(hi);
        }
        let (f_across, f_along) = if along_x {
            (from[1], from[0])
        } else {
            (from[0], from[1])
        };
        if (f_across - hi).abs() < (f_across - lo).abs() {
            lanes.reverse();
        }
        let mut forward = (f_along - a0).abs() > (f_along - a1).abs();
        let point = |across: f64, along: f64| {
            if along_x {
                [along, across]
            } else {
                [across, along]
            }
        };
        let speed = self.rng.range(0.22, MAX_SPEED);
        for &lane in &lanes {
            let (s, e) = if forward { (a0, a1) } else { (a1, a0) };
            let start = point(lane, s);
            let end = point(lane, e);
            self.tasks.push_back(Task::GoTo {
                target: start,
                speed,
            });
            let length = (e - s).abs();
            if length > 1.0 && self.rng.chance(0.06) {
                // An obstacle the lidar does not see (a chair leg, a cable): bump, back off,
                // step around it.
                let f = self.rng.range(0.3, 0.7);
                let heading = (end[1] - start[1]).atan2(end[0] - start[0]);
                self.tasks.push_back(Task::Face { heading });
                self.tasks.push_back(Task::BumpAhead {
                    distance: f * length,
                    speed: speed.min(0.2),
                });
                self.tasks.push_back(Task::Reverse { distance: 0.06 });
                let angle = self.rng.range(25f64, 45.0).to_radians() * pm(self.rng.chance(0.5));
                // Step aside only if the detour stays within the lanes' area.
                let back = f * length - 0.06;
                let at = [
                    start[0] + back * heading.cos(),
                    start[1] + back * heading.sin(),
                ];
                let aside = [
                    at[0] + 0.25 * (heading + angle).cos(),
                    at[1] + 0.25 * (heading + angle).sin(),
                ];
                if z.contains(aside) {
                    self.tasks.push_back(Task::Turn { angle });
                    self.tasks.push_back(Task::Forward {
                        distance: 0.25,
                        speed: 0.15,
                    });
                } else {
                    self.tasks.push_back(Task::Dwell { seconds: 1.0 });
                }
            }
            if self.rng.chance(0.2) {
                self.bump_into_wall(&rect, start, end, LANE_MARGIN, speed);
            } else {
                self.tasks.push_back(Task::GoTo { target: end, speed });
            }
            if self.rng.chance(0.03) {
                let seconds = self.rng.range(1.0, 5.0);
                self.tasks.push_back(Task::Dwell { seconds });
            }
            forward = !forward;
        }
    }
}

fn pm(positive: bool) -> f64 {
    if positive {
        1.0
    } else {
        -1.0
    }
}

fn nearest(points: &[[f64; 2]], p: [f64; 2]) -> usize {
    let mut best = (f64::INFINITY, 0);
    for (i, q) in points.iter().enumerate() {
        let d = (q[0] - p[0]).hypot(q[1] - p[1]);
        if d < best.0 {
            best = (d, i);
        }
    }
    best.1
}
