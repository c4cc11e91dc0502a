//! The colabsfm map-merging service (gRPC + REST, SQLite store, worker pool, merged-map graph).
//! (in progress)

pub mod serve;
