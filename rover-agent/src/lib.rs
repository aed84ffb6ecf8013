//! Rover agent: frame sources, cloud building, recording, drive backends, link client.

pub mod cli;
pub mod cloud;
pub mod drive;
pub mod link;
pub mod recording;
pub mod sim;
pub mod source;
