//! The learners as stages: `train-tracker` (the paper's deep inertial tracker), `train-ronin`
//! (the RoNIN LSTM baseline) and `predict` (a trained model on a segmentation's test split, as
//! the `predictions` table `evaluate` reads).
//!
//! Frames. The tracker sees only the IMU, so its Cartesian targets are displacements in the
//! frame of the sequence's initial heading (every sequence starts facing +x); predictions are
//! rotated back with the known initial pose, as dead reckoning starts from one. The Polar head
//! predicts each window's signed distance along the IMU's course and the course's change
//! (`label::polar_from_displacements` of the window's displacement), integrated from the initial
//! heading by `label::displacements_from_polar`, so that its labels decode to the Cartesian
//! track. RoNIN's
//! inputs are rotated into the world frame with the BNO055 heading, aligned to the initial pose
//! at the first sample (RoNIN's own alignment of device orientation to ground truth), and it
//! regresses world-frame displacement.
//!
//! Per-state predictions become per-sample rows by spreading each window's displacement evenly
//! over its samples, so `evaluate` integrates them at the data rate.
//!
//! One file per stage (`train_tracker.rs`, `adapt_tracker.rs`, `train_ronin.rs`, `predict.rs`),
//! beside what they share: the inputs (`inputs.rs`), the model file (`model_file.rs`), the
//! parameter schemas (`params.rs`) and the training loop (`training.rs`).

mod adapt_tracker;
mod inputs;
mod model_file;
mod params;
mod predict;
mod train_ronin;
mod train_tracker;
mod training;

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Float64Array, Int32Array};
use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};
use xslider_models::checkpoint::{self, HostTensor};
use xslider_models::data::SequenceSet;
use xslider_models::discriminator::{
    DomainBalance, DomainDiscriminator, DomainDiscriminatorConfig,
};
use xslider_models::ronin::Ronin;
use xslider_models::tracker::Tracker;
use xslider_models::train::{self, EpochRecord, SequenceModel, TrainHooks, TrainOutcome};
use xslider_models::{
    Head, ModelError, Params, PolarTanh, RoninConfig, TrackerConfig, TrainConfig,
};
use xslider_pipeline::{
    Arity, InputArtifacts, InputSpec, OutputSpec, ParamSpec, ParamType, ParamValue, Resources,
    Stage, StageContext, StageError,
};

use crate::domain::{distinct_domains, domain_label, input_domain};
use crate::evaluate::{predictions_table, InitialConditions};
use crate::label::{displacements_from_polar, polar_from_displacements};
use crate::table::{
    int32_column, int64_column as int_column, numeric_column, read_table, write_table,
};
use crate::StagesError;

pub use adapt_tracker::AdaptTracker;
pub use inputs::{targets, InputFrame, InputNormalisation, SplitTable, Target, WORLD_CHANNELS};
pub(crate) use model_file::model_inputs;
pub use model_file::{
    load_model, save_model, AnyModel, Architecture, DomainIndex, ModelCard, TrainingSummary,
};
pub use predict::{predictions_to_rows, Predict};
pub use train_ronin::TrainRonin;
pub use train_tracker::TrainTracker;

// What the files share, for each other through `use super::*`.
use inputs::*;
use model_file::*;
use params::*;
use train_tracker::*;
use training::*;
