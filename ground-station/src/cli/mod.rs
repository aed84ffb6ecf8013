//! Subcommands of the `ground-station` binary, one module each.

pub mod demo;
pub mod detect;
pub mod pair;
pub mod serve;
