//! Network front ends: gRPC (tonic) and REST (axum), both thin layers over [`crate::app`], and
//! the deadline on receiving gRPC request bodies ([`deadline`]).

pub mod deadline;
pub mod grpc;
pub mod rest;
