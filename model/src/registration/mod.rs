//! Registration layer: from two point clouds to `target_from_source`.
//!
//! [`prepare`] normalises and subsamples each cloud; a matcher proposes correspondences
//! ([`fpfh`] or the learned [`network`]); [`estimate`] turns them into hypotheses (RANSAC,
//! Umeyama, ICP) and verifies them; [`pipeline`] runs the whole chain for one [`Method`].
//! [`cache`] keeps per-cloud work (descriptors, encoder outputs) between registrations.

pub mod cache;
pub mod estimate;
pub mod fpfh;
pub mod gravity;
pub mod hybrid;
pub mod matching;
pub mod method;
pub mod network;
pub mod pipeline;
pub mod prepare;

pub use method::Method;
