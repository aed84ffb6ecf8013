//! The I/O edge of the rover link that both ends share, as `quinn` is to
//! `quinn-proto`: `protocol` decides, this crate moves the bytes and touches
//! the world (sockets, files, the clock) for it.
//!
//! - [`endpoint`]: QUIC endpoints on UDP sockets with raised kernel buffers;
//! - [`pem`]: the pairing PEM files, read and checked for this end's role;
//! - [`control`]: the control-stream tasks (length-prefixed writer, record
//!   reader) and the datagram-or-control send;
//! - [`config_file`]: reading a TOML config file into one checked type, with
//!   the `[link]` table's TLS paths resolved against the file;
//! - [`clock`]: the monotonic microsecond clock the sessions are driven by;
//! - [`log_limit`]: rate limits for warnings a peer can trigger at will;
//! - [`logging`]: where and how both programs log (`--log-format`);
//! - [`service`]: systemd's readiness, status and watchdog notifications;
//! - [`cli_docs`]: the `completions` and `man` subcommands of both programs;
//! - [`stdout_pipe`]: printing subcommands end quietly when stdout closes (`| head`).
//!
//! `rover-agent` and `ground-station` both depend on this crate and never on
//! each other.

pub mod cli_docs;
pub mod clock;
pub mod config_file;
pub mod control;
pub mod endpoint;
pub mod log_limit;
pub mod logging;
pub mod pem;
pub mod service;
pub mod stdout_pipe;

pub use clock::MonotonicClock;
pub use log_limit::LogLimiter;
