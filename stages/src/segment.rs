//! `segmentation`: fixed-length sequences (20 s by default) cut from fully valid stretches of a
//! session, a deterministic train/test split by blocks of consecutive sequences (so that no
//! test sequence overlaps or neighbours its training data more than a block boundary allows),
//! and normalisation statistics from the training sequences only.
//!
//! Sequence tables are long: one row per sample, `sequence`, `k` (sample index in the
//! sequence), the input channels (float32), and the per-step labels and positions of the chosen
//! IMU. A model reads `window_samples` consecutive rows as one state.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Float32Array, Float64Array, Int32Array, Int64Array, StringArray};
use arrow_schema::{DataType, Field, Schema};
use serde::Serialize;
use xslider_pipeline::{
    Arity, InputArtifacts, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Stage,
    StageContext, StageError,
};
use xslider_store::hash_bytes;

use crate::label::{int_column, valid_column};
use crate::table::{numeric_column, read_table_columns, table_columns, write_table};
use crate::StagesError;

/// The label columns segmentation reads for one IMU: only the chosen IMU's, since the
/// other's would be decoded for nothing.
fn label_columns_of(imu: &str) -> Vec<String> {
    let mut names = vec![
        "t_ns".to_owned(),
        "valid".to_owned(),
        "heading_rad".to_owned(),
    ];
    names.extend(
        LABEL_COLUMNS
            .iter()
            .chain(&["x_m", "y_m"])
            .map(|name| format!("{imu}_{name}")),
    );
    names
}

pub struct Segmentation;

pub const LABEL_COLUMNS: [&str; 4] = ["dx_m", "dy_m", "dd_m", "dphi_rad"];

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Normalisation {
    pub channels: Vec<String>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub n_samples: u64,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct SegmentReport {
    pub samples: u64,
    pub samples_in_sequences: u64,
    pub samples_masked: u64,
    pub samples_in_short_stretches: u64,
    pub sequences: u64,
    pub train_sequences: u64,
    pub test_sequences: u64,
    pub blocks: u64,
    pub test_blocks: u64,
    /// Samples each input channel masks that the streams and labels left valid.
    pub masked_by_channel: BTreeMap<String, u64>,
    /// Whether the tables carry the device's fused heading (sources without fusion have none).
    pub fusion_heading: bool,
}

/// Start indices of non-overlapping sequences of `length` samples inside valid stretches.
pub fn cut_sequences(valid: &[bool], length: usize) -> Vec<usize> {
    let mut starts = Vec::new();
    let mut run_start = None;
    for i in 0..=valid.len() {
        let ok = i < valid.len() && valid[i];
        match (ok, run_start) {
            (true, None) => run_start = Some(i),
            (false, Some(s)) => {
                let mut k = s;
                while k + length <= i {
                    starts.push(k);
                    k += length;
                }
                run_start = None;
            }
            _ => {}
        }
    }
    starts
}

/// Which blocks are test blocks: the `round(fraction * n)` blocks (at least one once there are
/// two) that hash lowest for this session and seed. Deterministic, independent of the machine.
pub fn test_blocks(n_blocks: usize, fraction: f64, session_id: &str, split_seed: i64) -> Vec<bool> {
    let mut n_test = (fraction * n_blocks as f64).round() as usize;
    if n_blocks >= 2 && fraction > 0.0 {
        n_test = n_test.max(1);
    }
    let mut ranked: Vec<(String, usize)> = (0..n_blocks)
        .map(|b| {
            (
                hash_bytes(format!("{session_id}\0{split_seed}\0{b}").as_bytes()).to_string(),
                b,
            )
        })
        .collect();
    ranked.sort();
    let mut is_test = vec![false; n_blocks];
    for (_, b) in ranked.into_iter().take(n_test) {
        is_test[b] = true;
    }
    is_test
}

fn sequence_table(
    ids: &[i32],
    starts: &[usize],
    length: usize,
    inputs: &[(String, Vec<f64>)],
    labels: &[(String, Vec<f64>)],
    t: &[i64],
) -> Result<RecordBatch, StagesError> {
    let rows = ids.len() * length;
    let index = |f: &dyn Fn(usize, usize) -> usize| -> Vec<usize> {
        let mut v = Vec::with_capacity(rows);
        for (s, _) in starts.iter().zip(ids) {
            for k in 0..length {
                v.push(f(*s, k));
            }
        }
        v
    };
    let sample = index(&|s, k| s + k);
    let mut fields = vec![
        Field::new("sequence", DataType::Int32, false),
        Field::new("k", DataType::Int32, false),
        Field::new("t_ns", DataType::Int64, false),
    ];
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(Int32Array::from(
            ids.iter()
                .flat_map(|id| std::iter::repeat_n(*id, length))
                .collect::<Vec<_>>(),
        )),
        Arc::new(Int32Array::from(
            (0..ids.len())
                .flat_map(|_| 0..length as i32)
                .collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(
            sample.iter().map(|&i| t[i]).collect::<Vec<_>>(),
        )),
    ];
    for (name, values) in inputs {
        fields.push(Field::new(name, DataType::Float32, false));
        columns.push(Arc::new(Float32Array::from(
            sample.iter().map(|&i| values[i] as f32).collect::<Vec<_>>(),
        )));
    }
    for (name, values) in labels {
        fields.push(Field::new(name, DataType::Float64, false));
        columns.push(Arc::new(Float64Array::from(
            sample.iter().map(|&i| values[i]).collect::<Vec<_>>(),
        )));
    }
    Ok(RecordBatch::try_new(
        Arc::new(Schema::new(fields)),
        columns,
    )?)
}

impl Stage for Segmentation {
    fn kind(&self) -> &'static str {
        "segmentation"
    }
    fn version(&self) -> u32 {
        // 2: the tables carry the BNO055 fused heading (`fusion_heading_rad`) for RoNIN.
        // 3: the report counts what each channel masks and says whether there is a fused heading.
        3
    }
    fn doc(&self) -> &'static str {
        "Cuts fixed-length sequences from valid stretches, splits them into train and test by blocks deterministically, and computes normalisation statistics on training data only."
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float("sequence_s", "sequence duration")
                .default_float(20.0)
                .range(Some(0.1), None),
            ParamSpec::int(
                "window_samples",
                "samples per model state; the sequence length must be a multiple",
            )
            .default_int(14)
            .range(Some(1.0), None),
            ParamSpec::choice("imu", &["imu1", "imu2"], "whose channels and labels to use")
                .default_str("imu2"),
            ParamSpec::list("channels", ParamType::Str, "input channels of that IMU")
                .default_value(ParamValue::List(
                    [
                        "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "mag_x", "mag_y",
                        "mag_z",
                    ]
                    .iter()
                    .map(|c| ParamValue::Str(c.to_string()))
                    .collect(),
                )),
            ParamSpec::float("test_fraction", "share of blocks that go to the test split")
                .default_float(0.2)
                .range(Some(0.0), Some(0.9)),
            ParamSpec::int("block_sequences", "consecutive sequences per split block")
                .default_int(5)
                .range(Some(1.0), None),
            ParamSpec::int(
                "split_seed",
                "varies the split; fixed by default so every model sees the same split",
            )
            .default_int(0),
        ]
    }
    fn inputs(&self) -> Vec<InputSpec> {
        vec![
            InputSpec {
                name: "synced",
                arity: Arity::One,
                doc: "a `sync` node (the inputs)",
            },
            InputSpec {
                name: "labels",
                arity: Arity::One,
                doc: "a `label-translation` node (the labels)",
            },
        ]
    }
    fn outputs(&self) -> Vec<OutputSpec> {
        vec![
            OutputSpec { name: "train", format: "parquet", doc: "training sequences, one row per sample: sequence, k, t_ns, channels (float32), dx_m, dy_m, dd_m, dphi_rad (per-sample Polar labels along the session's valid stretch; models make per-window Polar targets from dx_m, dy_m), x_m, y_m, heading_rad, fusion_heading_rad (the BNO055 heading)" },
            OutputSpec { name: "test", format: "parquet", doc: "test sequences, same columns" },
            OutputSpec { name: "sequences", format: "parquet", doc: "sequence, split, block, start_ns" },
            OutputSpec { name: "normalisation", format: "json", doc: "per-channel mean and std over training samples" },
            OutputSpec { name: "report", format: "json", doc: "samples used, masked, in short stretches; sequences per split" },
        ]
    }
    fn run(&self, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        let synced_input = ctx.single_input("synced")?;
        let imu = ctx.string("imu")?.to_owned();
        let channels = ctx.strings("channels")?;
        let synced = SyncedInput::read(synced_input, &imu, &channels)?;
        let labels = read_labels(ctx, &imu)?;
        let t = int_column(&synced.columns, "t_ns")?;
        if int_column(&labels, "t_ns")? != t {
            return Err(StageError::bad_input(
                "the labels and the synced streams are on different time lines",
            ));
        }
        let length = sequence_length(ctx, &t)?;
        let inputs = input_channels(&synced.columns, &imu, channels)?;
        let (valid, masked_by_channel) =
            valid_samples(&synced.columns, &labels, &inputs, &imu, t.len())?;
        let label_columns = per_sample_labels(&synced, &labels, &imu, t.len())?;
        let starts = cut_sequences(&valid, length);
        let split = Split::new(ctx, starts.len(), &synced.session_id)?;
        let mut report = SegmentReport {
            masked_by_channel,
            fusion_heading: synced.fusion_heading.is_some(),
            ..sample_and_block_counts(&valid, &starts, length, &split)
        };
        let (train, test) = split.assign(&starts);
        report.train_sequences = train.ids.len() as u64;
        report.test_sequences = test.ids.len() as u64;
        if train.ids.is_empty() {
            return Err(StageError::bad_input(format!(
                "no training sequence: {} sequences of {length} samples in {} valid samples",
                starts.len(),
                t.len() as u64 - report.samples_masked
            )));
        }
        let normalisation = training_normalisation(&inputs, &train.starts, length);
        ctx.metric("train_sequences", report.train_sequences as f64);
        ctx.metric("test_sequences", report.test_sequences as f64);
        ctx.metric("samples_masked", report.samples_masked as f64);
        for (name, sequences) in [("train", &train), ("test", &test)] {
            let batch = sequence_table(
                &sequences.ids,
                &sequences.starts,
                length,
                &inputs,
                &label_columns,
                &t,
            )?;
            let path = ctx.create_output(name);
            write_table(&path, &batch)?;
        }
        let index = split.sequence_index(&starts, &t)?;
        let path = ctx.create_output("sequences");
        write_table(&path, &index)?;
        write_json(ctx, "normalisation", &normalisation)?;
        write_json(ctx, "report", &report)
    }
}

/// The synced streams' time line, validity and the chosen IMU's channels, once they are known
/// to be there.
struct SyncedInput {
    columns: RecordBatch,
    session_id: String,
    /// The fused heading's column, where the source has fusion outputs.
    fusion_heading: Option<String>,
}

impl SyncedInput {
    fn read(
        input: &InputArtifacts,
        imu: &str,
        channels: &[String],
    ) -> Result<SyncedInput, StageError> {
        let fusion_heading = format!(
            "{}_heading_rad",
            if imu == "imu1" { "fusion1" } else { "fusion2" }
        );
        let synced_path = input.path("synced")?;
        let available = table_columns(synced_path)?;
        let has = |name: &str| available.iter().any(|a| a == name);
        if !has(&format!("{imu}_acc_x")) {
            return Err(StageError::bad_input(format!(
                "`{imu}` is not in this recording (a single-IMU source has only `imu1`): set `imu`"
            )));
        }
        if let Some(missing) = channels.iter().find(|c| !has(&format!("{imu}_{c}"))) {
            return Err(StageError::bad_input(format!(
                "parameter `channels`: `{imu}` has no channel `{missing}` (expected some of: {})",
                crate::streams::IMU_CHANNELS.join(", ")
            )));
        }
        // Fusion outputs are optional: without them the tables carry a null fused heading.
        let fusion_heading = Some(fusion_heading).filter(|name| has(name));
        let mut wanted = vec!["t_ns".to_owned(), "valid".to_owned()];
        wanted.extend(fusion_heading.clone());
        wanted.extend(channels.iter().map(|c| format!("{imu}_{c}")));
        let wanted: Vec<&str> = wanted.iter().map(String::as_str).collect();
        let columns = read_table_columns(synced_path, &wanted)?;
        let manifest: serde_json::Value =
            serde_json::from_slice(&std::fs::read(input.path("manifest")?)?)?;
        let session_id = manifest["session_id"]
            .as_str()
            .unwrap_or("session")
            .to_owned();
        Ok(SyncedInput {
            columns,
            session_id,
            fusion_heading,
        })
    }
}

fn read_labels(ctx: &StageContext<'_>, imu: &str) -> Result<RecordBatch, StageError> {
    let label_names = label_columns_of(imu);
    let label_names: Vec<&str> = label_names.iter().map(String::as_str).collect();
    Ok(read_table_columns(
        ctx.single_input("labels")?.path("labels")?,
        &label_names,
    )?)
}

/// Samples per sequence at the time line's rate, a whole number of model windows.
fn sequence_length(ctx: &StageContext<'_>, t: &[i64]) -> Result<usize, StageError> {
    let rate = manifest_rate(t);
    let length = (ctx.float("sequence_s")? * rate).round() as usize;
    let window = ctx.int("window_samples")? as usize;
    if length == 0 || !length.is_multiple_of(window) {
        return Err(StageError::bad_input(format!(
            "a sequence of {length} samples is not a whole number of {window}-sample windows"
        )));
    }
    Ok(length)
}

/// The chosen IMU's input channels, named without the IMU's prefix.
fn input_channels(
    synced: &RecordBatch,
    imu: &str,
    channels: Vec<String>,
) -> Result<Vec<(String, Vec<f64>)>, StageError> {
    let mut inputs = Vec::new();
    for channel in channels {
        let values = numeric_column(synced, &format!("{imu}_{channel}"))?;
        inputs.push((channel, values));
    }
    Ok(inputs)
}

/// Which samples the streams, the labels and every input channel leave valid, and how many
/// each channel masks on its own; a channel that masks every valid sample is refused, since
/// it would leave no sequence to cut.
fn valid_samples(
    synced: &RecordBatch,
    labels: &RecordBatch,
    inputs: &[(String, Vec<f64>)],
    imu: &str,
    samples: usize,
) -> Result<(Vec<bool>, BTreeMap<String, u64>), StageError> {
    let synced_valid = valid_column(synced)?;
    let label_valid = valid_column(labels)?;
    let mut masked_by_channel = BTreeMap::new();
    for (channel, values) in inputs {
        let (mut masked, mut otherwise_valid) = (0u64, 0u64);
        for i in 0..samples {
            if synced_valid[i] && label_valid[i] {
                otherwise_valid += 1;
                masked += !values[i].is_finite() as u64;
            }
        }
        if otherwise_valid > 0 && masked == otherwise_valid {
            let hint = if channel.starts_with("mag") {
                " (the source has no magnetometer?)"
            } else {
                ""
            };
            return Err(StageError::bad_input(format!(
                "channel `{channel}` of `{imu}` holds no value in any valid sample{hint}: leave it out of `channels`"
            )));
        }
        masked_by_channel.insert(channel.clone(), masked);
    }
    let valid = (0..samples)
        .map(|i| synced_valid[i] && label_valid[i] && inputs.iter().all(|(_, v)| v[i].is_finite()))
        .collect();
    Ok((valid, masked_by_channel))
}

/// The per-sample label columns of the sequence tables, in their order.
fn per_sample_labels(
    synced: &SyncedInput,
    labels: &RecordBatch,
    imu: &str,
    samples: usize,
) -> Result<Vec<(String, Vec<f64>)>, StageError> {
    let mut label_columns = Vec::new();
    for name in LABEL_COLUMNS.iter().chain(&["x_m", "y_m"]) {
        label_columns.push((
            name.to_string(),
            numeric_column(labels, &format!("{imu}_{name}"))?,
        ));
    }
    label_columns.push((
        "heading_rad".to_owned(),
        numeric_column(labels, "heading_rad")?,
    ));
    // The device's own heading estimate, which RoNIN rotates its inputs with.
    label_columns.push((
        "fusion_heading_rad".to_owned(),
        match &synced.fusion_heading {
            Some(column) => numeric_column(&synced.columns, column)?,
            None => vec![f64::NAN; samples],
        },
    ));
    Ok(label_columns)
}

/// The train/test split by blocks of consecutive sequences.
struct Split {
    block_size: usize,
    is_test_block: Vec<bool>,
}

/// The sequences of one split: their ids and start samples.
#[derive(Default)]
struct SplitSequences {
    ids: Vec<i32>,
    starts: Vec<usize>,
}

impl Split {
    fn new(
        ctx: &StageContext<'_>,
        sequences: usize,
        session_id: &str,
    ) -> Result<Split, StageError> {
        let block_size = ctx.int("block_sequences")? as usize;
        let n_blocks = sequences.div_ceil(block_size);
        let is_test_block = test_blocks(
            n_blocks,
            ctx.float("test_fraction")?,
            session_id,
            ctx.int("split_seed")?,
        );
        Ok(Split {
            block_size,
            is_test_block,
        })
    }

    fn is_test(&self, sequence: usize) -> bool {
        self.is_test_block[sequence / self.block_size]
    }

    /// The training and the test sequences, each in sequence order.
    fn assign(&self, starts: &[usize]) -> (SplitSequences, SplitSequences) {
        let (mut train, mut test) = (SplitSequences::default(), SplitSequences::default());
        for (i, &s) in starts.iter().enumerate() {
            let target = if self.is_test(i) {
                &mut test
            } else {
                &mut train
            };
            target.ids.push(i as i32);
            target.starts.push(s);
        }
        (train, test)
    }

    /// The `sequences` table: each sequence's split, block and start time.
    fn sequence_index(&self, starts: &[usize], t: &[i64]) -> Result<RecordBatch, StagesError> {
        let split: Vec<&str> = (0..starts.len())
            .map(|i| if self.is_test(i) { "test" } else { "train" })
            .collect();
        Ok(RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("sequence", DataType::Int32, false),
                Field::new("split", DataType::Utf8, false),
                Field::new("block", DataType::Int32, false),
                Field::new("start_ns", DataType::Int64, false),
            ])),
            vec![
                Arc::new(Int32Array::from(
                    (0..starts.len() as i32).collect::<Vec<_>>(),
                )),
                Arc::new(StringArray::from(split)),
                Arc::new(Int32Array::from(
                    (0..starts.len())
                        .map(|i| (i / self.block_size) as i32)
                        .collect::<Vec<_>>(),
                )),
                Arc::new(Int64Array::from(
                    starts.iter().map(|&s| t[s]).collect::<Vec<_>>(),
                )),
            ],
        )?)
    }
}

/// The report's counts of samples, sequences and blocks; the split's sequences are counted once
/// they are assigned.
fn sample_and_block_counts(
    valid: &[bool],
    starts: &[usize],
    length: usize,
    split: &Split,
) -> SegmentReport {
    let mut report = SegmentReport {
        samples: valid.len() as u64,
        samples_masked: valid.iter().filter(|v| !**v).count() as u64,
        sequences: starts.len() as u64,
        blocks: split.is_test_block.len() as u64,
        test_blocks: split.is_test_block.iter().filter(|b| **b).count() as u64,
        ..Default::default()
    };
    report.samples_in_sequences = (starts.len() * length) as u64;
    report.samples_in_short_stretches =
        report.samples - report.samples_masked - report.samples_in_sequences;
    report
}

/// Per-channel mean and std over the training samples only, so that no test sample informs
/// the model's inputs.
fn training_normalisation(
    inputs: &[(String, Vec<f64>)],
    train_starts: &[usize],
    length: usize,
) -> Normalisation {
    let mut normalisation = Normalisation {
        channels: inputs.iter().map(|(c, _)| c.clone()).collect(),
        mean: Vec::new(),
        std: Vec::new(),
        n_samples: (train_starts.len() * length) as u64,
    };
    for (_, values) in inputs {
        let (mut sum, mut sum2) = (0.0, 0.0);
        for &s in train_starts {
            for v in &values[s..s + length] {
                sum += v;
                sum2 += v * v;
            }
        }
        let n = normalisation.n_samples as f64;
        let mean = sum / n;
        normalisation.mean.push(mean);
        normalisation
            .std
            .push(((sum2 / n - mean * mean).max(0.0)).sqrt().max(1e-9));
    }
    normalisation
}

fn write_json(
    ctx: &mut StageContext<'_>,
    name: &str,
    value: &impl Serialize,
) -> Result<(), StageError> {
    let path = ctx.create_output(name);
    std::fs::write(&path, serde_json::to_vec_pretty(value).expect("serialises"))?;
    Ok(())
}

/// The time line's rate, from its median step.
fn manifest_rate(t: &[i64]) -> f64 {
    let mut steps: Vec<i64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    steps.sort();
    steps
        .get(steps.len() / 2)
        .map(|&s| 1e9 / s as f64)
        .unwrap_or(70.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequences_fill_valid_stretches_without_overlap() {
        let mut valid = vec![true; 25];
        valid[7] = false;
        valid.extend([false, false]);
        valid.extend(vec![true; 9]);
        assert_eq!(cut_sequences(&valid, 4), vec![0, 8, 12, 16, 20, 27, 31]);
    }

    #[test]
    fn splits_are_deterministic_and_near_the_fraction() {
        let a = test_blocks(50, 0.2, "s", 0);
        assert_eq!(a, test_blocks(50, 0.2, "s", 0));
        assert_eq!(a.iter().filter(|t| **t).count(), 10);
        assert_ne!(a, test_blocks(50, 0.2, "s", 1));
        assert_eq!(
            test_blocks(2, 0.2, "s", 0).iter().filter(|t| **t).count(),
            1
        );
        assert_eq!(test_blocks(1, 0.2, "s", 0), vec![false]);
    }
}
