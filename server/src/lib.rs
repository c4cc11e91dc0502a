//! The colabsfm map-merging service: gRPC + REST on one port, a SQLite store, a persistent job
//! queue with a worker pool, automatic merging and the merged-map graph.
//!
//! Layers: [`api`] (wire formats) → [`app`] (auth, scoping, limits, validation; one file per
//! use case) → [`store`] (SQLite) and [`jobs`] (workers running
//! [`model::registration::pipeline`], gated by [`model::merge::gate`], then [`closure`]'s
//! loop closures); the merged-map graph is built by [`model::merge::graph`] from the accepted
//! registrations, rebuilt per changed region by [`graphs`].

pub mod admin;
pub mod api;
pub mod app;
pub mod closure;
pub mod config;
pub mod convert;
pub mod descriptors;
pub mod domain;
pub mod error;
pub mod graphs;
pub mod ingest;
pub mod jobs;
pub mod listener;
pub mod memory;
pub mod metrics;
pub mod network;
pub mod prepared;
pub mod rate;
pub mod serve;
pub mod store;
