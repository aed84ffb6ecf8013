//! The one error shape of every configuration check: which key, what is wrong.
//!
//! Each config struct's `validate()` is pure (no files, no clock) and returns a
//! [`ConfigError`] naming the key as written in the TOML file, relative to the
//! struct's own table; a caller that embeds the struct prefixes its table with
//! [`ConfigError::within`], and whoever read the file adds it with
//! [`ConfigError::in_file`]. So a bad value always reads
//! `rover.toml: link.session.command_timeout_ms: must be in 50..=2000 (got 0)`.

use std::fmt;

/// A bad configuration value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    /// The file it came from, when it came from one.
    pub file: Option<String>,
    /// The dotted key (`link.session.watchdog_ms`); empty for the file as a whole.
    pub key: String,
    /// What is wrong with it, in words.
    pub problem: String,
}

impl ConfigError {
    pub fn new(key: impl Into<String>, problem: impl Into<String>) -> Self {
        ConfigError { file: None, key: key.into(), problem: problem.into() }
    }

    /// The key as seen from the enclosing table `table`.
    pub fn within(mut self, table: &str) -> Self {
        self.key = if self.key.is_empty() { table.to_string() } else { format!("{table}.{}", self.key) };
        self
    }

    /// Names the file the value came from.
    pub fn in_file(mut self, file: impl fmt::Display) -> Self {
        self.file = Some(file.to_string());
        self
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(file) = &self.file {
            write!(f, "{file}: ")?;
        }
        if !self.key.is_empty() {
            write!(f, "{}: ", self.key)?;
        }
        f.write_str(&self.problem)
    }
}

impl std::error::Error for ConfigError {}

/// Checks `lo <= v <= hi` for key `key`.
pub fn in_range<T: PartialOrd + fmt::Display + Copy>(key: &str, v: T, lo: T, hi: T) -> Result<(), ConfigError> {
    if v < lo || v > hi {
        return Err(ConfigError::new(key, format!("must be in {lo}..={hi} (got {v})")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_nest_and_the_file_comes_first() {
        let e = in_range("watchdog_ms", 0u64, 50, 2000).unwrap_err().within("session").within("link").in_file("rover.toml");
        assert_eq!(e.key, "link.session.watchdog_ms");
        assert_eq!(e.to_string(), "rover.toml: link.session.watchdog_ms: must be in 50..=2000 (got 0)");
        assert_eq!(ConfigError::new("", "not TOML").in_file("x.toml").to_string(), "x.toml: not TOML");
        assert!(in_range("x", 5.0f32, 0.0, 5.0).is_ok());
    }
}
