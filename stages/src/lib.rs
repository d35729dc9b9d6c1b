//! The stage kinds of xslider. Each implements `xslider_pipeline::Stage`; [`register_all`] is
//! the one list of what exists.
//!
//! Architecture invariant: stages read their inputs and write their outputs only through the
//! `StageContext`; they never touch the registry, never print, and never pick a backend.

mod bootstrap;
mod csv_import;
mod dead_reckoning;
mod describe;
mod domain;
mod domain_shift;
mod error;
mod evaluate;
mod fusion_baseline;
mod import_table;
mod ingest;
mod label;
mod latent_shift;
pub mod learn;
mod rng;
mod segment;
mod simulate;
mod split_overlap;
mod streams;
mod sync;
mod table;
mod vector_norm;

pub use domain_shift::wasserstein_1d;
pub use evaluate::{course_error, sequence_errors, SequenceErrors};
pub use ingest::{ingest_session, IngestReport, IngestedSession, TopicQuality};
pub use label::{
    anchor_to_com, displacements_from_polar, imu_position, polar_from_displacements,
    translate_labels, POLAR_MIN_STEP_M,
};
pub use streams::Stream;
pub use sync::{synchronise, synchronise_to_file};

pub use error::StagesError;
pub use rng::SplitMix64;

use xslider_pipeline::StageRegistry;

/// Every built-in stage kind.
pub fn register_all(registry: &mut StageRegistry) {
    registry.register(csv_import::CsvImport);
    registry.register(vector_norm::VectorNorm);
    registry.register(describe::Describe);
    registry.register(bootstrap::BootstrapMean);
    registry.register(bootstrap::SeedSummary);
    registry.register(simulate::Simulate);
    registry.register(ingest::Ingest);
    registry.register(import_table::ImportTable);
    registry.register(dead_reckoning::GyroDeadReckoning);
    registry.register(sync::Sync);
    registry.register(label::LabelTranslation);
    registry.register(segment::Segmentation);
    registry.register(domain_shift::DomainShift);
    registry.register(fusion_baseline::FusionBaseline);
    registry.register(evaluate::Evaluate);
    registry.register(learn::TrainTracker);
    registry.register(learn::AdaptTracker);
    registry.register(learn::TrainRonin);
    registry.register(learn::Predict);
    registry.register(latent_shift::LatentShift);
    registry.register(split_overlap::SplitOverlap);
}

pub fn builtin_stages() -> StageRegistry {
    let mut registry = StageRegistry::new();
    register_all(&mut registry);
    registry
}
