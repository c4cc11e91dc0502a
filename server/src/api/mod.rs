//! Network front ends: gRPC (tonic) and REST (axum), both thin layers over [`crate::app`], the
//! deadline on receiving gRPC request bodies ([`deadline`]), the reading of the body a REST error
//! left unread ([`drain`]), and the operator console's static page ([`console`]), the REST
//! contract ([`openapi`]) and Swagger UI on it ([`docs`]).

pub mod console;
pub mod deadline;
pub mod docs;
pub mod drain;
pub mod grpc;
pub mod openapi;
pub mod rest;
