//! The seeded generator lives with the models (weight initialisation and batch order use it too).
pub use xslider_models::rng::SplitMix64;
