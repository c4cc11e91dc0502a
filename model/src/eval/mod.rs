//! Evaluation layer: registration metrics against ground truth (IR, FMR, RR, errors, overlap),
//! benchmark tables, the scores of a merged fleet, and the network's stage-by-stage diagnosis.

pub mod bench;
pub mod diagnose;
pub mod fleet;
pub mod metrics;
