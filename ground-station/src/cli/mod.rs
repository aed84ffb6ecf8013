//! Subcommands of the `ground-station` binary, one module each.

pub mod detect;
pub mod eval;
pub mod pair;
pub mod serve;
pub mod replay;
