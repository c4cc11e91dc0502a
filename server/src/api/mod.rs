//! Network front ends: gRPC (tonic) and REST (axum), both thin layers over [`crate::app`], the
//! deadline on receiving gRPC request bodies ([`deadline`]), and the operator console's static
//! page ([`console`]) and the REST contract ([`openapi`]).

pub mod console;
pub mod deadline;
pub mod grpc;
pub mod openapi;
pub mod rest;
