//! `ingest`: a raw xSlider session (JSON Lines, optionally zstd, and its manifest) becomes typed
//! stream tables in SI units and a quality report. Nothing is dropped without being counted:
//! rejected lines (with line numbers and reasons), duplicates, out-of-order samples (repaired by
//! sorting on device time), gaps and clock jumps are all in the report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;
use xslider_pipeline::{
    Arity, InputArtifacts, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Stage,
    StageContext, StageError,
};
use xslider_recording::{
    read_session, validate_manifest, Compression, Conventions, LineOutcome, Manifest, Message,
    SequenceCount, SequenceQuality, Topic,
};

use crate::streams::{Stream, FUSION_CHANNELS, IMU_CHANNELS, SLAM_CHANNELS};
use crate::sync::wrap_angle;
use crate::table::write_table;
use crate::StagesError;

pub struct Ingest;

/// How many example rejections the report lists per kind (all are counted).
const EXAMPLES_PER_KIND: usize = 20;

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct TopicQuality {
    pub messages: u64,
    pub kept: u64,
    pub duplicates_identical: u64,
    pub duplicates_conflicting: u64,
    pub out_of_order_repaired: u64,
    pub gaps: u64,
    pub gap_total_s: f64,
    pub longest_gap_s: f64,
    pub clock_jumps: u64,
    pub mean_rate_hz: f64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    /// Loss accounting by the devices' sequence numbers, where the messages carry them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<SequenceQuality>,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct IngestReport {
    pub session_id: String,
    pub source_file: String,
    pub lines: u64,
    pub rejected_lines: BTreeMap<String, u64>,
    pub rejected_examples: Vec<(u64, String, String)>,
    pub topics: BTreeMap<String, TopicQuality>,
    pub missing_optional_topics: Vec<String>,
    /// The source's conventions, which the streams were converted from (the manifest passed
    /// on states xslider's own).
    pub source_conventions: Conventions,
    /// Where the pose heading came from the course over ground (`import-table`).
    pub course_heading: Option<CourseHeading>,
}

/// Pose headings taken from the course over ground: how many there are and how many were held
/// through stretches too slow to have a course.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct CourseHeading {
    pub samples: u64,
    pub held: u64,
    pub window_s: f64,
    pub min_speed_m_s: f64,
}

/// The session file and manifest of a recording input: the outputs of `simulate`, or a data
/// source naming a directory (holding one manifest) or a session file (manifest beside it).
pub fn locate_session(input: &InputArtifacts) -> Result<(PathBuf, PathBuf), StagesError> {
    if let (Ok(session), Ok(manifest)) = (input.path("session"), input.path("manifest")) {
        return Ok((session.to_path_buf(), manifest.to_path_buf()));
    }
    let path = input
        .path(xslider_pipeline::DATA_ARTIFACT)
        .map_err(|e| StagesError::BadFile {
            path: PathBuf::from(&input.source),
            message: e.to_string(),
        })?;
    let bad = |message: String| StagesError::BadFile {
        path: path.to_path_buf(),
        message,
    };
    let (dir, wanted) = if path.is_dir() {
        (path.to_path_buf(), None)
    } else {
        (
            path.parent().unwrap_or(Path::new(".")).to_path_buf(),
            Some(path.to_path_buf()),
        )
    };
    let entries = std::fs::read_dir(&dir).map_err(|source| StagesError::Io {
        path: dir.clone(),
        source,
    })?;
    let mut manifests: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().ends_with(".manifest.json"))
        .collect();
    manifests.sort();
    let manifest = match (&wanted, manifests.as_slice()) {
        (Some(file), _) => {
            let name = file
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned();
            let id = name
                .trim_end_matches(".zst")
                .trim_end_matches(".jsonl")
                .to_owned();
            dir.join(xslider_recording::manifest_file_name(&id))
        }
        (None, [one]) => one.clone(),
        (None, []) => return Err(bad("no `*.manifest.json` in the directory".into())),
        (None, many) => {
            return Err(bad(format!(
                "{} manifests in the directory; name one session file as the data source",
                many.len()
            )))
        }
    };
    if !manifest.is_file() {
        return Err(bad(format!(
            "no manifest `{}` beside the session",
            manifest.display()
        )));
    }
    let session = match wanted {
        Some(file) => file,
        None => {
            let id = manifest
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .trim_end_matches(".manifest.json")
                .to_owned();
            [
                xslider_recording::session_file_name(&id, Compression::Zstd),
                xslider_recording::session_file_name(&id, Compression::Plain),
            ]
            .into_iter()
            .map(|n| dir.join(n))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                bad(format!(
                    "no session file `{id}.jsonl[.zst]` beside its manifest"
                ))
            })?
        }
    };
    Ok((session, manifest))
}

/// Sorts a stream by device time, drops duplicate time stamps (keeping the first arrival), and
/// fills in the topic's quality figures.
pub(crate) fn clean_stream(
    stream: &mut Stream,
    quality: &mut TopicQuality,
    gap_s: f64,
    jump_s: f64,
) {
    let mut latest = i64::MIN;
    for &t in &stream.t_ns {
        if t < latest {
            quality.out_of_order_repaired += 1;
        }
        latest = latest.max(t);
    }
    stream.sort_by_time();
    let n = stream.len();
    let mut keep = vec![true; n];
    for i in 1..n {
        if stream.t_ns[i] == stream.t_ns[i - 1] {
            let same = stream
                .channels
                .iter()
                .all(|c| c[i] == c[i - 1] || (c[i].is_nan() && c[i - 1].is_nan()));
            if same {
                quality.duplicates_identical += 1;
            } else {
                quality.duplicates_conflicting += 1;
            }
            keep[i] = false;
        }
    }
    stream.retain(&keep);
    let mut latencies: Vec<f64> = stream
        .t_ns
        .iter()
        .zip(&stream.recv_ns)
        .map(|(t, r)| (r - t) as f64 / 1e6)
        .collect();
    quality.latency_p50_ms = xslider_stats::quantile_unsorted(&mut latencies, 0.5);
    quality.latency_p99_ms = xslider_stats::quantile_unsorted(&mut latencies, 0.99);
    for w in stream.t_ns.windows(2) {
        let dt = (w[1] - w[0]) as f64 / 1e9;
        if dt > jump_s {
            quality.clock_jumps += 1;
        } else if dt > gap_s {
            quality.gaps += 1;
            quality.gap_total_s += dt;
            quality.longest_gap_s = quality.longest_gap_s.max(dt);
        }
    }
    quality.kept = stream.len() as u64;
    if stream.len() > 1 {
        let span = (stream.t_ns[stream.len() - 1] - stream.t_ns[0]) as f64 / 1e9;
        quality.mean_rate_hz = if span > 0.0 {
            (stream.len() - 1) as f64 / span
        } else {
            0.0
        };
    }
}

pub struct IngestedSession {
    pub manifest: Manifest,
    pub imu: [Stream; 2],
    pub fusion: [Stream; 2],
    pub slam: Stream,
    pub report: IngestReport,
}

pub fn ingest_session(
    session: &Path,
    manifest_path: &Path,
    required: &[String],
    gap_s: f64,
    jump_s: f64,
) -> Result<IngestedSession, StagesError> {
    let mut manifest = validate_manifest(manifest_path).map_err(|e| StagesError::BadFile {
        path: manifest_path.to_path_buf(),
        message: e.to_string(),
    })?;
    let conversion = Conversion::of(&manifest);
    let mut collected = Collected::new(IngestReport {
        session_id: manifest.session_id.clone(),
        source_file: crate::table::file_name(session),
        ..Default::default()
    });
    let lines = read_session(session, |_, outcome| collected.record(outcome, &conversion))
        .map_err(|e| StagesError::BadFile {
            path: session.to_path_buf(),
            message: e.to_string(),
        })?;
    collected.report.lines = lines;
    collected
        .check_topics(required, manifest.domain_index)
        .map_err(|message| StagesError::BadFile {
            path: session.to_path_buf(),
            message,
        })?;
    collected.clean_streams(gap_s, jump_s);
    collected.report.source_conventions = conversion.conventions;
    manifest.conventions = Conventions::default();
    let Collected {
        imu,
        fusion,
        slam,
        report,
        ..
    } = collected;
    Ok(IngestedSession {
        manifest,
        imu,
        fusion,
        slam,
        report,
    })
}

/// The manifest's units and conventions as conversions to SI units, FLU body axes and
/// headings counter-clockwise from x.
struct Conversion {
    conventions: Conventions,
    acc_si: f64,
    gyr_si: f64,
    mag_si: f64,
    heading_si: f64,
    position_si: f64,
}

impl Conversion {
    fn of(manifest: &Manifest) -> Conversion {
        let units = &manifest.units;
        Conversion {
            acc_si: units.acceleration_to_si().expect("validated"),
            gyr_si: units.angular_rate_to_si().expect("validated"),
            mag_si: units.magnetic_field_to_si().expect("validated"),
            heading_si: units.heading_to_si().expect("validated"),
            position_si: units.position_to_si().expect("validated"),
            conventions: manifest.conventions,
        }
    }

    fn axes(&self, v: [f64; 3], si: f64) -> [f64; 3] {
        self.conventions.body_axes.to_flu(v.map(|x| x * si))
    }

    fn fusion_heading(&self, h: f64) -> f64 {
        wrap_angle(
            self.conventions
                .fusion_heading
                .to_ccw_from_x(h * self.heading_si),
        )
    }

    fn pose_heading(&self, h: f64) -> f64 {
        wrap_angle(
            self.conventions
                .pose_heading
                .to_ccw_from_x(h * self.heading_si),
        )
    }
}

/// What the session's lines leave: the streams in arrival order, the rejections, and per
/// topic the messages and sequence numbers seen.
struct Collected {
    imu: [Stream; 2],
    fusion: [Stream; 2],
    slam: Stream,
    report: IngestReport,
    /// Per topic, indexed by its place in `Topic::ALL`: a map lookup per line showed in
    /// profiles.
    counts: [u64; Topic::ALL.len()],
    sequences: [SequenceCount; Topic::ALL.len()],
    slider_index: Option<u32>,
}

impl Collected {
    fn new(report: IngestReport) -> Collected {
        Collected {
            imu: [Stream::new(&IMU_CHANNELS), Stream::new(&IMU_CHANNELS)],
            fusion: [Stream::new(&FUSION_CHANNELS), Stream::new(&FUSION_CHANNELS)],
            slam: Stream::new(&SLAM_CHANNELS),
            report,
            counts: [0u64; Topic::ALL.len()],
            sequences: Default::default(),
            slider_index: None,
        }
    }

    fn record(&mut self, outcome: LineOutcome, conversion: &Conversion) {
        match outcome {
            LineOutcome::Rejected(e) => {
                let count = self
                    .report
                    .rejected_lines
                    .entry(e.kind.to_owned())
                    .or_default();
                *count += 1;
                if *count as usize <= EXAMPLES_PER_KIND {
                    self.report
                        .rejected_examples
                        .push((e.line, e.kind.to_owned(), e.message));
                }
            }
            LineOutcome::Message {
                topic,
                recv_ns,
                t_ns,
                seq,
                message,
            } => {
                self.counts[topic as usize] += 1;
                self.sequences[topic as usize].observe(seq);
                self.push_message(topic, (t_ns, recv_ns), message, conversion);
            }
        }
    }

    /// A message's values, converted, onto its topic's stream.
    fn push_message(
        &mut self,
        topic: Topic,
        (t_ns, recv_ns): (i64, i64),
        message: Message,
        c: &Conversion,
    ) {
        match (topic, message) {
            (Topic::Imu1 | Topic::Imu2, Message::Imu { acc, gyr, mag }) => {
                let m = mag.map(|m| c.axes(m, c.mag_si)).unwrap_or([f64::NAN; 3]);
                let (a, g) = (c.axes(acc, c.acc_si), c.axes(gyr, c.gyr_si));
                let values = [a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2]];
                self.imu[(topic == Topic::Imu2) as usize].push(t_ns, recv_ns, &values);
            }
            (
                Topic::Fusion1 | Topic::Fusion2,
                Message::Fusion {
                    heading,
                    lin_acc,
                    gravity,
                },
            ) => {
                let (l, g) = (c.axes(lin_acc, c.acc_si), c.axes(gravity, c.acc_si));
                let values = [
                    c.fusion_heading(heading),
                    l[0],
                    l[1],
                    l[2],
                    g[0],
                    g[1],
                    g[2],
                ];
                self.fusion[(topic == Topic::Fusion2) as usize].push(t_ns, recv_ns, &values);
            }
            (Topic::Slam, Message::Slam { x, y, heading }) => self.slam.push(
                t_ns,
                recv_ns,
                &[
                    x * c.position_si,
                    y * c.position_si,
                    c.pose_heading(heading),
                ],
            ),
            (Topic::Slider, Message::Slider { index, .. }) => self.slider_index = Some(index),
            _ => unreachable!("messages are checked against their topic"),
        }
    }

    /// Refuses a session without a valid message, without one on a required topic, or whose
    /// slider contradicts the manifest's domain; lists the missing optional topics.
    fn check_topics(&mut self, required: &[String], domain_index: u32) -> Result<(), String> {
        if self.counts.iter().all(|c| *c == 0) {
            return Err(format!(
                "the session has no valid message ({} lines, rejected: {:?})",
                self.report.lines, self.report.rejected_lines
            ));
        }
        for topic in Topic::ALL {
            if self.counts[topic as usize] == 0 {
                if required.iter().any(|r| r == topic.name()) {
                    return Err(format!("no message on required topic `{}`", topic.name()));
                }
                self.report
                    .missing_optional_topics
                    .push(topic.name().to_owned());
            }
        }
        if let Some(index) = self.slider_index {
            if index != domain_index {
                return Err(format!(
                    "the slider reports index {index} but the manifest says domain {domain_index}"
                ));
            }
        }
        Ok(())
    }

    /// Sorts and deduplicates every stream and fills in each topic's quality, with the
    /// sequence-number accounting of the topics that carry one.
    fn clean_streams(&mut self, gap_s: f64, jump_s: f64) {
        let [imu1, imu2] = &mut self.imu;
        let [fusion1, fusion2] = &mut self.fusion;
        let streams: [(&str, &mut Stream, f64); 5] = [
            ("imu1", imu1, gap_s),
            ("imu2", imu2, gap_s),
            ("imu1/fusion", fusion1, gap_s * 5.0),
            ("imu2/fusion", fusion2, gap_s * 5.0),
            ("slam", &mut self.slam, gap_s * 5.0),
        ];
        for (name, stream, gap) in streams {
            let mut quality = TopicQuality {
                messages: stream.len() as u64,
                ..Default::default()
            };
            clean_stream(stream, &mut quality, gap, jump_s);
            self.report.topics.insert(name.to_owned(), quality);
        }
        self.report.topics.insert(
            "slider".into(),
            TopicQuality {
                messages: self.counts[Topic::Slider as usize],
                ..Default::default()
            },
        );
        for topic in Topic::ALL {
            if let Some(quality) = self.report.topics.get_mut(topic.name()) {
                quality.sequence = self.sequences[topic as usize].quality();
            }
        }
    }
}

/// Writes the stream tables and the report as the outputs every importer shares.
/// The streams are handed over, so that each becomes its table without a copy and is freed
/// once written.
pub fn write_ingested(
    ctx: &mut StageContext<'_>,
    session: IngestedSession,
) -> Result<(), StageError> {
    let IngestedSession {
        manifest,
        imu: [imu1, imu2],
        fusion: [fusion1, fusion2],
        slam,
        report,
    } = session;
    for (name, stream) in [
        ("imu1", imu1),
        ("imu2", imu2),
        ("fusion1", fusion1),
        ("fusion2", fusion2),
        ("slam", slam),
    ] {
        let path = ctx.create_output(name);
        write_table(&path, &stream.into_batch()?)?;
    }
    let path = ctx.create_output("manifest");
    std::fs::write(
        &path,
        serde_json::to_vec_pretty(&manifest).expect("manifests serialise"),
    )?;
    let path = ctx.create_output("report");
    std::fs::write(
        &path,
        serde_json::to_vec_pretty(&report).expect("reports serialise"),
    )?;
    let rejected: u64 = report.rejected_lines.values().sum();
    ctx.metric("lines", report.lines as f64);
    ctx.metric("rejected_lines", rejected as f64);
    for (topic, q) in &report.topics {
        ctx.metric(&format!("{topic}.kept"), q.kept as f64);
        ctx.metric(&format!("{topic}.gaps"), q.gaps as f64);
        ctx.metric(
            &format!("{topic}.duplicates"),
            (q.duplicates_identical + q.duplicates_conflicting) as f64,
        );
        ctx.metric(
            &format!("{topic}.out_of_order"),
            q.out_of_order_repaired as f64,
        );
        if let Some(sequence) = &q.sequence {
            ctx.metric(&format!("{topic}.lost"), sequence.lost as f64);
        }
    }
    Ok(())
}

pub fn stream_outputs() -> Vec<OutputSpec> {
    vec![
        OutputSpec { name: "imu1", format: "parquet", doc: "IMU1 (stationary reference) in SI units, sorted by device time" },
        OutputSpec { name: "imu2", format: "parquet", doc: "IMU2 (on the slider); empty for single-IMU recordings" },
        OutputSpec { name: "fusion1", format: "parquet", doc: "IMU1's on-chip fusion: heading, linear acceleration, gravity" },
        OutputSpec { name: "fusion2", format: "parquet", doc: "IMU2's on-chip fusion" },
        OutputSpec { name: "slam", format: "parquet", doc: "the SLAM anchor's pose" },
        OutputSpec { name: "manifest", format: "json", doc: "the session's manifest (domain, mounting offsets)" },
        OutputSpec { name: "report", format: "json", doc: "quality: messages per topic, rejected lines with numbers, duplicates, out-of-order, gaps, clock jumps" },
    ]
}

impl Stage for Ingest {
    fn kind(&self) -> &'static str {
        "ingest"
    }
    fn version(&self) -> u32 {
        // 3: headings and sensor axes converted by the manifest's conventions.
        3
    }
    fn doc(&self) -> &'static str {
        "Reads a raw xSlider session (JSON Lines, optionally zstd) and its manifest into typed stream tables in SI units, with a quality report."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::list(
                "required_topics",
                ParamType::Str,
                "topics whose absence fails the node; others are reported as missing",
            )
            .default_value(ParamValue::List(vec![
                ParamValue::Str("imu1".into()),
                ParamValue::Str("imu2".into()),
                ParamValue::Str("slam".into()),
            ])),
            ParamSpec::float(
                "gap_s",
                "an IMU interval longer than this is a gap (five times it for fusion and SLAM)",
            )
            .default_float(0.1)
            .range(Some(0.001), None),
            ParamSpec::float(
                "clock_jump_s",
                "an interval longer than this is a clock jump, not a gap",
            )
            .default_float(10.0)
            .range(Some(0.01), None),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![InputSpec {
            name: "recording",
            arity: Arity::One,
            doc: "a `simulate` node, or a data source: a session directory or file",
        }]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        stream_outputs()
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let (session, manifest) = locate_session(ctx.single_input("recording")?)?;
        let required = ctx.strings("required_topics")?;
        let ingested = ingest_session(
            &session,
            &manifest,
            &required,
            ctx.float("gap_s")?,
            ctx.float("clock_jump_s")?,
        )?;
        tracing::info!(
            lines = ingested.report.lines,
            "ingested {}",
            session.display()
        );
        write_ingested(ctx, ingested)
    }
}
