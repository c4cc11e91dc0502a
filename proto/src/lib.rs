//! The `colabsfm.v1` protobuf API: messages (prost, also `serde::Serialize` so the REST JSON
//! shapes mirror them field for field) and the tonic `MapService` client and server.
//!
//! The service stores only descriptor-free geometry: see the comments in
//! `proto/colabsfm/v1/colabsfm.proto`.

/// Generated code of package `colabsfm.v1`.
pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("colabsfm.v1");

    /// Encoded `FileDescriptorSet` of the API, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("colabsfm_v1_descriptor");
}

pub use v1::*;
