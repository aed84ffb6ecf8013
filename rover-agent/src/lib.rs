//! Rover agent: frame sources, cloud building, recording, drive backends, the
//! link client, the checked `rover.toml` and the `run` program. The other
//! subcommands live in the binary (`src/cli/`).

pub mod cloud;
pub mod config;
pub mod depth_file;
pub mod drive;
pub mod link;
pub mod mount_fit;
pub mod recording;
pub mod runner;
pub mod source;
