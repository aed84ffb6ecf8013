//! The obstacle-detection pipeline: plain functions over flat point buffers,
//! one module per stage, named as in the literature.

pub mod obstacles;
