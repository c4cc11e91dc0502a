//! End-to-end tests of `colabsfm serve`, one test binary (`cargo test -p colabsfm --test e2e`).
//!
//! Each test starts the real `colabsfm` binary (`CARGO_BIN_EXE_colabsfm`) on 127.0.0.1 (port 0;
//! the address is read from its "colabsfm listening on" line) with its own temporary data
//! directory, so its own SQLite file, creates API keys with `colabsfm admin create-key`, and
//! talks to it with the generated tonic gRPC client and with a reqwest HTTP client. Restarts
//! (kill -9 and SIGTERM) reuse the same directory. Set `COLABSFM_E2E_LOG` to see the servers'
//! logs.
//!
//! Maps are generated (model::dataset::synth, small preset): random 75 % subsets of one scene,
//! each moved by a known Sim(3), so every registration has a ground truth.
//!
//! [`harness`] holds everything shared; the other modules hold the tests, by area.

mod harness;

mod chaos;
mod client;
mod connections;
mod console;
mod device_frames;
mod fleet;
mod graph;
mod jobs;
mod maps;
mod ops;
mod refusals;
mod register;
mod replicas;
mod tenancy;
