//! Subcommands of the `rover-agent` binary, one module each.

pub mod calibrate_mount;
pub mod codec;
pub mod export;
pub mod info;
pub mod record;
pub mod run;
