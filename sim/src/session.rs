//! The session loop: steps the robot on the 200 Hz grid, evaluates every device's samples at
//! their own instants inside each step, sends them over the links, and writes the broker's
//! messages in receive order as they become final (a small heap holds those in flight), so a
//! 6.75 h session streams through in constant memory.

use std::cmp::Ordering;
use std::collections::{BTreeMap, BinaryHeap};
use std::path::Path;

use xslider_recording::{
    manifest_file_name, session_file_name, BodyAxes, Compression, Conventions, HeadingConvention,
    ImuMounting, Manifest, Message, Offset2, SessionWriter, Topic, Units, FORMAT_VERSION,
};

use crate::floorplan::MagneticField;
use crate::imu::{spec, Bno055, MountEffects};
use crate::kinematics::wrap_pi;
use crate::network::{DeviceClock, Link, LinkKind, Sampler, LOSS_PROBABILITY};
use crate::platform::{
    imu2_kinematic_mounting, imu2_mount_effects, plan_rng, session_key, Platform,
};
use crate::rng::{Rng, Stream};
use crate::robot::{Robot, SIM_DT};
use crate::{
    mounting_for_domain, offset_from_centre_cm, slider_coordinate_cm, HoldingCurrent, SessionSpec,
    SessionSummary, SimError, Trajectory, FUSION_OUTPUT_HZ, IMU_RATE_HZ, MODEL_VERSION,
    SLAM_RATE_HZ,
};

/// 2021-06-01T08:00:00Z, ns since the Unix epoch: the campaign's first morning.
pub const CAMPAIGN_START_NS: i64 = 1_622_534_400_000_000_000;

/// The session id of a spec: `xslider-d<domain>-s<seed>`, with `-r<repetition>` after a
/// domain's first session.
pub fn session_id(spec: &SessionSpec) -> String {
    match spec.repetition {
        0 => format!("xslider-d{}-s{}", spec.domain_index, spec.seed),
        r => format!("xslider-d{}-s{}-r{r}", spec.domain_index, spec.seed),
    }
}

/// The first session's start: one campaign day per slider position, at 08:00 UTC.
pub fn start_ns_for_domain(domain_index: u32) -> i64 {
    CAMPAIGN_START_NS + i64::from(domain_index) * 86_400_000_000_000
}

/// A session's start: repetitions follow the first campaign's eight days, eight days each.
pub fn start_ns_for_session(domain_index: u32, repetition: u32) -> i64 {
    CAMPAIGN_START_NS + session_key(domain_index, repetition) as i64 * 86_400_000_000_000
}

/// SLAM noise: a Gauss-Markov part (the filter's slowly varying error) plus white noise.
const SLAM_POS_GM_M: f64 = 0.003;
const SLAM_POS_TAU_S: f64 = 2.0;
const SLAM_POS_WHITE_M: f64 = 0.001;
const SLAM_HEADING_GM_DEG: f64 = 0.4;
const SLAM_HEADING_TAU_S: f64 = 3.0;
const SLAM_HEADING_WHITE_DEG: f64 = 0.25;

/// A message on its way to the broker's log; ordered by receive time, then by creation.
struct Pending {
    recv_ns: i64,
    seq: u64,
    topic: Topic,
    t_ns: i64,
    message: Message,
}

impl PartialEq for Pending {
    fn eq(&self, other: &Self) -> bool {
        (self.recv_ns, self.seq) == (other.recv_ns, other.seq)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Pending {
    // Reversed: `BinaryHeap` is a max-heap and the earliest must come out first.
    fn cmp(&self, other: &Self) -> Ordering {
        (other.recv_ns, other.seq).cmp(&(self.recv_ns, self.seq))
    }
}

struct Outbox {
    heap: BinaryHeap<Pending>,
    seq: u64,
    writer: SessionWriter,
}

impl Outbox {
    fn push(&mut self, topic: Topic, recv_ns: i64, t_ns: i64, message: Message) {
        self.heap.push(Pending {
            recv_ns,
            seq: self.seq,
            topic,
            t_ns,
            message,
        });
        self.seq += 1;
    }

    /// Writes every message received before `until_ns` (nothing later can precede them).
    fn flush(&mut self, until_ns: i64) -> Result<(), SimError> {
        while self.heap.peek().is_some_and(|p| p.recv_ns < until_ns) {
            let p = self.heap.pop().expect("peeked");
            self.writer.write(p.topic, p.recv_ns, p.t_ns, &p.message)?;
        }
        Ok(())
    }

    /// Writes the messages still in flight and closes the file.
    fn finish(mut self) -> Result<(), SimError> {
        self.flush(i64::MAX)?;
        self.writer.finish()?;
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    Mag(usize),
    Raw(usize),
    Fusion(usize),
    Slam,
}

struct SlamNoise {
    rng: Rng,
    pos: [f64; 2],
    heading: f64,
    rho_pos: f64,
    rho_heading: f64,
}

impl SlamNoise {
    fn new(mut rng: Rng) -> SlamNoise {
        let pos = [SLAM_POS_GM_M * rng.normal(), SLAM_POS_GM_M * rng.normal()];
        let heading = SLAM_HEADING_GM_DEG.to_radians() * rng.normal();
        let dt = 1.0 / SLAM_RATE_HZ;
        SlamNoise {
            rng,
            pos,
            heading,
            rho_pos: (-dt / SLAM_POS_TAU_S).exp(),
            rho_heading: (-dt / SLAM_HEADING_TAU_S).exp(),
        }
    }

    /// The next pose error: (dx, dy, dheading).
    fn next(&mut self) -> (f64, f64, f64) {
        let r = &mut self.rng;
        let k = (1.0 - self.rho_pos * self.rho_pos).sqrt();
        for p in &mut self.pos {
            *p = self.rho_pos * *p + SLAM_POS_GM_M * k * r.normal();
        }
        let kh = (1.0 - self.rho_heading * self.rho_heading).sqrt();
        self.heading =
            self.rho_heading * self.heading + SLAM_HEADING_GM_DEG.to_radians() * kh * r.normal();
        (
            self.pos[0] + SLAM_POS_WHITE_M * r.normal(),
            self.pos[1] + SLAM_POS_WHITE_M * r.normal(),
            self.heading + SLAM_HEADING_WHITE_DEG.to_radians() * r.normal(),
        )
    }
}

fn round_to(x: f64, decimals: i32) -> f64 {
    let s = 10f64.powi(decimals);
    (x * s).round() / s + 0.0
}

fn to_ns(start_ns: i64, t: f64) -> i64 {
    start_ns + (t * 1e9).round() as i64
}

fn validate(spec: &SessionSpec) -> Result<(), SimError> {
    if spec.domain_index > 7 {
        return Err(SimError::InvalidSpec(format!(
            "domain_index {} is not a slider position (0 to 7)",
            spec.domain_index
        )));
    }
    if !(spec.centre_slider_cm.is_finite() && spec.centre_slider_cm.abs() <= 50.0) {
        return Err(SimError::InvalidSpec(format!(
            "centre_slider_cm {} must lie within 50 cm of the slider's origin",
            spec.centre_slider_cm
        )));
    }
    if !(spec.duration_s.is_finite() && spec.duration_s > 0.0 && spec.duration_s <= 7.0 * 86400.0) {
        return Err(SimError::InvalidSpec(format!(
            "duration_s {} must be positive and at most a week",
            spec.duration_s
        )));
    }
    Ok(())
}

/// The IMUs and the SLAM filter with their clocks, sample instants and links to the broker, and
/// the slider's clock: built once, in the order that fixes each stream's draws.
struct Devices {
    imus: [Bno055; 2],
    clocks: [DeviceClock; 2],
    raw_samplers: [Sampler; 2],
    fusion_samplers: [Sampler; 2],
    mag_samplers: [Sampler; 2],
    links: [Link; 2],
    slam_clock: DeviceClock,
    slam_sampler: Sampler,
    slam_link: Link,
    slam_noise: SlamNoise,
    slider_clock: DeviceClock,
}

impl Devices {
    fn new(spec: &SessionSpec, platform: &Platform, m1: ImuMounting, m2: ImuMounting) -> Devices {
        let key = session_key(spec.domain_index, spec.repetition);
        let stream = |tag| Rng::stream(spec.seed, key, tag);
        let imus = [
            // IMU1 is fixed to the robot, away from the slider's rail and motor.
            Bno055::new(
                m1,
                &platform.imu1_chip,
                MountEffects::none(),
                stream(Stream::TurnOn1),
                stream(Stream::ImuNoise1),
                stream(Stream::ImuSlow1),
                stream(Stream::Fusion1),
            ),
            Bno055::new(
                m2,
                &platform.imu2_chip,
                imu2_mount_effects(spec, platform),
                stream(Stream::TurnOn2),
                stream(Stream::ImuNoise2),
                stream(Stream::ImuSlow2),
                stream(Stream::Fusion2),
            ),
        ];
        let mut timing = [stream(Stream::Timing1), stream(Stream::Timing2)];
        let mut slam_timing = stream(Stream::TimingSlam);
        let clocks = [
            DeviceClock::new(&mut timing[0]),
            DeviceClock::new(&mut timing[1]),
        ];
        let slam_clock = DeviceClock::new(&mut slam_timing);
        let slider_clock = DeviceClock::new(&mut slam_timing);
        let (raw_samplers, fusion_samplers, mag_samplers) = imu_samplers(&mut timing);
        Devices {
            imus,
            clocks,
            raw_samplers,
            fusion_samplers,
            mag_samplers,
            slam_clock,
            slam_sampler: slam_sampler(&mut slam_timing),
            links: [
                Link::new(LinkKind::Wifi, stream(Stream::Link1)),
                Link::new(LinkKind::Wifi, stream(Stream::Link2)),
            ],
            slam_link: Link::new(LinkKind::Slam, stream(Stream::LinkSlam)),
            slam_noise: SlamNoise::new(stream(Stream::SlamNoise)),
            slider_clock,
        }
    }

    /// The samples due before `limit`, in time order (ties in `Event` order).
    fn due_events(&mut self, limit: f64, events: &mut Vec<(f64, Event)>) {
        events.clear();
        for i in 0..2 {
            while self.mag_samplers[i].peek() < limit {
                events.push((self.mag_samplers[i].advance(), Event::Mag(i)));
            }
            while self.raw_samplers[i].peek() < limit {
                events.push((self.raw_samplers[i].advance(), Event::Raw(i)));
            }
            while self.fusion_samplers[i].peek() < limit {
                events.push((self.fusion_samplers[i].advance(), Event::Fusion(i)));
            }
        }
        while self.slam_sampler.peek() < limit {
            events.push((self.slam_sampler.advance(), Event::Slam));
        }
        events.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    }
}

/// Each IMU's raw, fusion and magnetometer samplers, drawn from its timing stream in that
/// order for both IMUs before the next kind (the order fixes the streams' draws).
fn imu_samplers(timing: &mut [Rng; 2]) -> ([Sampler; 2], [Sampler; 2], [Sampler; 2]) {
    let raw = [0, 1].map(|i| {
        let t = &mut timing[i];
        let first = t.range(0.06, 0.2);
        let interval = t.range(0.995, 1.005) / IMU_RATE_HZ;
        Sampler::new(first, interval, 1.5e-3, 4.5e-3, Rng::new(t.next_u64()))
    });
    let fusion = [0, 1].map(|i| {
        let t = &mut timing[i];
        let first = t.range(0.1, 0.2);
        Sampler::new(
            first,
            1.0 / FUSION_OUTPUT_HZ,
            0.5e-3,
            1.5e-3,
            Rng::new(t.next_u64()),
        )
    });
    let mag = [0, 1].map(|i| {
        let t = &mut timing[i];
        let first = t.range(0.0, 1.0 / spec::MAG_RATE_HZ);
        Sampler::new(
            first,
            1.0 / spec::MAG_RATE_HZ,
            0.0,
            0.0,
            Rng::new(t.next_u64()),
        )
    });
    (raw, fusion, mag)
}

fn slam_sampler(slam_timing: &mut Rng) -> Sampler {
    let first = slam_timing.range(0.1, 0.3);
    Sampler::new(
        first,
        1.0 / SLAM_RATE_HZ,
        1e-3,
        3e-3,
        Rng::new(slam_timing.next_u64()),
    )
}

#[derive(Default)]
struct Counts {
    imu: [u64; 2],
    slam: u64,
    lost: u64,
}

/// The robot and its devices, stepped together, with the messages on their way to the log.
struct SessionLoop {
    robot: Robot,
    field: MagneticField,
    devices: Devices,
    anchor: Offset2,
    start_ns: i64,
    out: Outbox,
    counts: Counts,
}

impl SessionLoop {
    /// The slider's one message: it reports its own coordinate, not the offset from the centre.
    fn announce_slider(&mut self, domain: u32) {
        self.out.push(
            Topic::Slider,
            to_ns(self.start_ns, 0.004),
            self.devices.slider_clock.stamp(self.start_ns, 0.0),
            Message::Slider {
                index: domain,
                offset_cm: slider_coordinate_cm(domain),
            },
        );
    }

    /// Each step's samples are taken at their own instants inside it; what is received before
    /// the step's end is final then, so the log is written as the session goes.
    fn run(&mut self, duration_s: f64) -> Result<(), SimError> {
        let initial = self.robot.state();
        for imu in &mut self.devices.imus {
            imu.update_mag(&initial, &self.field);
        }
        let fusion_dt = 1.0 / spec::FUSION_RATE_HZ;
        let fusion_every = (fusion_dt / SIM_DT).round() as u64;
        let n_steps = (duration_s / SIM_DT).ceil() as u64;
        let mut events: Vec<(f64, Event)> = Vec::with_capacity(16);
        for k in 0..n_steps {
            let t0 = k as f64 * SIM_DT;
            let t1 = (k + 1) as f64 * SIM_DT;
            let limit = t1.min(duration_s);
            if k % fusion_every == 0 {
                let state = self.robot.state();
                for imu in &mut self.devices.imus {
                    imu.update_fusion(&state, &self.field, fusion_dt);
                }
            }
            self.devices.due_events(limit, &mut events);
            for &(t, event) in &events {
                let tau = (t - t0).clamp(0.0, SIM_DT);
                match event {
                    Event::Mag(i) => {
                        self.devices.imus[i].update_mag(&self.robot.state_at(tau), &self.field);
                    }
                    Event::Raw(i) => self.send_raw(i, t, tau),
                    Event::Fusion(i) => self.send_fusion(i, t),
                    Event::Slam => self.send_slam(t, tau),
                }
            }
            self.robot.step();
            self.out.flush(to_ns(self.start_ns, t1))?;
        }
        Ok(())
    }

    fn send_raw(&mut self, i: usize, t: f64, tau: f64) {
        let (acc, gyr, mag) = self.devices.imus[i].raw(&self.robot.state_at(tau));
        match self.devices.links[i].deliver(t) {
            Some(recv) => {
                self.counts.imu[i] += 1;
                self.out.push(
                    [Topic::Imu1, Topic::Imu2][i],
                    to_ns(self.start_ns, recv),
                    self.devices.clocks[i].stamp(self.start_ns, t),
                    Message::Imu {
                        acc,
                        gyr,
                        mag: Some(mag),
                    },
                );
            }
            None => self.counts.lost += 1,
        }
    }

    fn send_fusion(&mut self, i: usize, t: f64) {
        let f = self.devices.imus[i].fusion_output(t);
        match self.devices.links[i].deliver(t) {
            Some(recv) => self.out.push(
                [Topic::Fusion1, Topic::Fusion2][i],
                to_ns(self.start_ns, recv),
                self.devices.clocks[i].stamp(self.start_ns, t),
                Message::Fusion {
                    heading: f.heading_deg,
                    lin_acc: f.lin_acc,
                    gravity: f.gravity,
                },
            ),
            None => self.counts.lost += 1,
        }
    }

    /// The front anchor's pose with the filter's error, heading wrapped to (-180, 180].
    fn send_slam(&mut self, t: f64, tau: f64) {
        let s = self.robot.state_at(tau);
        let anchor = &self.anchor;
        let (sy, cy) = s.yaw.sin_cos();
        let (dx, dy, dh) = self.devices.slam_noise.next();
        let x = s.position[0] + cy * anchor.x_m - sy * anchor.y_m + dx;
        let y = s.position[1] + sy * anchor.x_m + cy * anchor.y_m + dy;
        let mut heading = round_to(wrap_pi(s.yaw + dh).to_degrees(), 2);
        if heading <= -180.0 {
            heading += 360.0;
        }
        match self.devices.slam_link.deliver(t) {
            Some(recv) => {
                self.counts.slam += 1;
                self.out.push(
                    Topic::Slam,
                    to_ns(self.start_ns, recv),
                    self.devices.slam_clock.stamp(self.start_ns, t),
                    Message::Slam {
                        x: round_to(x, 4),
                        y: round_to(y, 4),
                        heading,
                    },
                );
            }
            None => self.counts.lost += 1,
        }
    }
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> SimError + '_ {
    move |source| SimError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Simulates one session and writes `<dir>/<session_id>.jsonl[.zst]` and
/// `<dir>/<session_id>.manifest.json`.
pub fn simulate_session(spec: &SessionSpec, dir: &Path) -> Result<SessionSummary, SimError> {
    validate(spec)?;
    std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    let id = session_id(spec);
    let compression = if spec.compressed {
        Compression::Zstd
    } else {
        Compression::Plain
    };
    let session_path = dir.join(session_file_name(&id, compression));
    let manifest_path = dir.join(manifest_file_name(&id));
    let domain = spec.domain_index;
    let start_ns = start_ns_for_session(domain, spec.repetition);
    let (m1, _, anchor) = mounting_for_domain(domain, spec.centre_slider_cm);
    let m2 = imu2_kinematic_mounting(spec);
    let platform = Platform::of_session(spec);
    let robot = Robot::new(&platform, plan_rng(spec));
    let field = MagneticField::flat();
    let devices = Devices::new(spec, &platform, m1, m2);
    let mut session = SessionLoop {
        robot,
        field,
        devices,
        anchor,
        start_ns,
        out: Outbox {
            heap: BinaryHeap::new(),
            seq: 0,
            writer: SessionWriter::create(&session_path, compression)?,
        },
        counts: Counts::default(),
    };
    session.announce_slider(domain);
    session.run(spec.duration_s)?;
    session.out.finish()?;

    let manifest = manifest(spec, &id, start_ns);
    let text = serde_json::to_vec_pretty(&manifest).expect("manifests serialise");
    std::fs::write(&manifest_path, text).map_err(io_error(&manifest_path))?;
    Ok(SessionSummary {
        session_id: id,
        session_path,
        manifest_path,
        n_imu_samples: session.counts.imu,
        n_slam: session.counts.slam,
        distance_m: session.robot.distance(),
        n_lost_packets: session.counts.lost,
    })
}

fn manifest(spec: &SessionSpec, id: &str, start_ns: i64) -> Manifest {
    // The mountings the physics used, relative to the turning centre: with the lever arm off,
    // IMU2's is over the centre, so labels translated to it match its signals.
    let (m1, _, anchor) = mounting_for_domain(spec.domain_index, spec.centre_slider_cm);
    let m2 = imu2_kinematic_mounting(spec);
    let mut imus = BTreeMap::new();
    imus.insert("imu1".to_owned(), m1);
    imus.insert("imu2".to_owned(), m2);
    // Keys in alphabetical order: the bytes are the same whether or not serde_json keeps
    // insertion order (its `preserve_order` feature).
    let generator = serde_json::json!({
        "carriage_play": spec.carriage_play,
        "centre_slider_cm": spec.centre_slider_cm,
        "compressed": spec.compressed,
        "domain_index": spec.domain_index,
        "duration_s": spec.duration_s,
        "floor_plan": "flat: living, study, corridor, kitchen, bedroom (74.9 m^2)",
        "frame_vibration": spec.frame_vibration,
        "frames": "world x = magnetic north, z up; SLAM headings counter-clockwise from world x, fusion headings clockwise (compass)",
        "fusion_rate_hz": FUSION_OUTPUT_HZ,
        "holding_current": match spec.holding_current {
            HoldingCurrent::Energised => "energised",
            HoldingCurrent::Off => "off",
        },
        "imu_height_above_com_m": crate::imu::IMU_HEIGHT_ABOVE_COM,
        "imu_rate_hz": IMU_RATE_HZ,
        "internal_rate_hz": 1.0 / SIM_DT,
        "lever_arm": spec.lever_arm,
        "loss_probability": LOSS_PROBABILITY,
        "magnetometer": "raw: uncompensated, with the chip's hard iron and the stepper field",
        "magnetometer_rate_hz": spec::MAG_RATE_HZ,
        "model_version": MODEL_VERSION,
        "motor_heat": spec.motor_heat,
        "rail_tilt": spec.rail_tilt,
        "repetition": spec.repetition,
        "seed": spec.seed,
        "simulator": "xslider-sim",
        "slam_rate_hz": SLAM_RATE_HZ,
        "slider_coordinate_cm": slider_coordinate_cm(spec.domain_index),
        "stepper_field": spec.stepper_field,
        "stepper_magnet": spec.stepper_magnet.name(),
        "trajectory": match spec.trajectory {
            Trajectory::OwnSession => "own session",
            Trajectory::ReplayDomain0 => "replay of domain 0's session",
        },
        "version": env!("CARGO_PKG_VERSION"),
    });
    Manifest {
        format_version: FORMAT_VERSION,
        session_id: id.to_owned(),
        source: "simulated".to_owned(),
        domain_index: spec.domain_index,
        slider_offset_cm: offset_from_centre_cm(spec.domain_index, spec.centre_slider_cm),
        imus,
        slam_anchor: anchor,
        units: Units::bno055(),
        conventions: Conventions {
            pose_heading: HeadingConvention::CcwFromX,
            fusion_heading: HeadingConvention::CwFromX,
            body_axes: BodyAxes::Flu,
        },
        nominal_rate_hz: IMU_RATE_HZ,
        start_ns,
        notes: "Simulated by xslider-sim. SLAM pose is the front anchor's, heading in the \
                manifest's heading unit, wrapped to (-180, 180], counter-clockwise from world x \
                (magnetic north); fusion heading in [0, 360), a compass heading (clockwise from \
                magnetic north)."
            .to_owned(),
        generator: Some(generator),
    }
}
