//! QUIC link server: pairing, mutual TLS, frame intake, command output.
