//! `ddabs-recordings`: MCAP recordings of every sample, and replay as a sample source.
//!
//! This crate is laid out by the workspace design and filled by the recordings issue; until then
//! it holds no code, so that nothing pretends to record.
