//! Ground station: the detection pipeline, the steering planner and the link server.

pub mod config;
pub mod dashboard;
pub mod detect_and_plan;
pub mod foxglove_bridge;
pub mod l_shape;
pub mod eval;
pub mod link;
pub mod live;
pub mod metrics;
pub mod pipeline;
pub mod planner;
pub mod processor;
pub mod tracker;
pub mod view;
