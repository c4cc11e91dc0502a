//! Network front ends: gRPC (tonic) and REST (axum), both thin layers over [`crate::app`].

pub mod grpc;
pub mod rest;
