//! The demo: the station and a simulated rover over real QUIC on loopback, in
//! one process. The only crate besides the tests that depends on both ends
//! (`ground-station`, `rover-agent` with its `sim` feature) and the simulator.
//!
//! - [`closed_loop`]: one run, [`run_demo`], and its [`DemoReport`];
//! - the `rover-demo` binary adds the live terminal view and the command line.

pub mod closed_loop;

pub use closed_loop::{run_demo, station_config, DemoError, DemoOptions, DemoReport, LatencyMs, Snapshot};
