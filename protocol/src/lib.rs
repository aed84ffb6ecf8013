//! Sans-IO core of the rover link.
//!
//! Everything in this crate is a plain function or state machine over bytes and
//! values: no sockets, no async, no clocks (time is always passed in). The
//! rover agent and the ground station wrap it with I/O at their edges, the way
//! `quinn` wraps `quinn-proto`.

pub mod camera;
pub mod config;
pub mod depth_codec;
pub mod frame_fec;
pub mod messages;
pub mod pcd;
pub mod session;
pub mod wire;
