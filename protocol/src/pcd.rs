//! PCD v0.7 point-cloud files: parse from bytes and write to bytes (sans-IO).
