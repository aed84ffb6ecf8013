//! Crash-safe, append-only capture files: write, read, replay.
