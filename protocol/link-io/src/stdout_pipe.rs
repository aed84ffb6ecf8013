//! Subcommands that only print (`rover-agent codec`, `ground-station detect`
//! …) end quietly when their stdout closes, as Unix tools do: `… | head`.
//!
//! Rust starts programs with SIGPIPE ignored, so a write to a closed pipe
//! fails, and `println!` panics on the failure. These subcommands restore the
//! signal's default action, and the kernel ends the process at that write.
//! Not for the ones that keep a link, a camera or a file being written open
//! (`run`, `serve`, `record`, `export`, `replay`): they must not die at a write
//! to stdout.

/// Restores SIGPIPE's default action (end the process) for this process.
pub fn end_quietly_when_stdout_closes() {
    #[cfg(unix)]
    // SAFETY: sets the signal's disposition to the default; installs no
    // handler and touches no state of this program.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
