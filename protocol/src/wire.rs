//! Framing and bincode encoding with explicit size limits.
