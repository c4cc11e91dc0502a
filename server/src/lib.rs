//! The colabsfm map-merging service: gRPC + REST on one port, a SQLite store, a persistent job
//! queue with a worker pool, automatic merging and the merged-map graph.
//!
//! Layers: [`api`] (wire formats) → [`app`] (auth, scoping, limits, validation) → [`store`]
//! (SQLite) and [`jobs`] (workers running [`model::pipeline`]); [`graph`] builds components and
//! each map's Sim(3) into its component frame from the accepted registrations.

pub mod admin;
pub mod api;
pub mod app;
pub mod config;
pub mod convert;
pub mod descriptor;
pub mod error;
pub mod graph;
pub mod ingest;
pub mod jobs;
pub mod metrics;
pub mod network;
pub mod serve;
pub mod store;
