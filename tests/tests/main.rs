//! The cross-crate tests, one module per area, in one test binary: seventeen binaries each
//! linked against every dependency cost a fresh clone's first build minutes, and one binary
//! schedules all of them over the cores at once.

mod acquisition;
mod adaptation;
mod architecture;
mod browser;
mod config;
mod crash;
mod data;
mod engine;
mod labels;
mod recorded;
mod registry;
mod reports;
mod self_contained;
mod six_dof;
mod slurm;
mod swept_data;
mod vehicle_imus;
