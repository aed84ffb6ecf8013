//! Config files: read once, parsed into one type, every error naming the file
//! and the key. Validation stays with the types (pure `validate()`s in
//! `protocol` and each end); this module only does the file I/O.

use std::path::Path;

use protocol::config::ConfigError;
use protocol::session::quic::TlsFiles;
use serde::de::DeserializeOwned;

/// Reads a config file's text; the error names the file.
pub fn read_text(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError::new("", e.to_string()).in_file(path.display()))
}

/// Parses TOML text as `T`. A TOML or type error names the key it is at
/// (`link.session.watchdog_ms`), through `serde_path_to_error`.
pub fn parse_toml<T: DeserializeOwned>(text: &str) -> Result<T, ConfigError> {
    let de = toml::Deserializer::new(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let key = e.path().to_string();
        let inner = e.into_inner();
        // toml's message; its line/column snippet is for humans at a terminal.
        let mut problem = inner.message().to_string();
        if let Some(span) = inner.span() {
            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
            problem = format!("{problem} (line {line})");
        }
        ConfigError::new(if key == "." { String::new() } else { key }, problem)
    })
}

/// Makes relative TLS paths relative to the directory of the config file
/// they were read from (a config and its pairing files travel together).
pub fn resolve_tls_paths(tls: &mut TlsFiles, config_path: &Path) {
    let base = config_path.parent().unwrap_or(Path::new("."));
    for p in [&mut tls.ca_cert, &mut tls.cert, &mut tls.key] {
        if p.is_relative() {
            *p = base.join(&*p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct File {
        link: Link,
    }
    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Link {
        port: u16,
        #[serde(default)]
        inner: Option<Inner>,
    }
    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Inner {
        ms: u64,
    }

    #[test]
    fn errors_name_the_key_and_line() {
        let e = parse_toml::<File>("[link]\nport = 1\n[link.inner]\nms = \"x\"\n").unwrap_err();
        assert_eq!(e.key, "link.inner.ms", "{e}");
        assert!(e.problem.contains("line 4"), "{e}");
        let e = parse_toml::<File>("[link]\nport = 1\nbogus = 2\n").unwrap_err();
        assert!(e.problem.contains("bogus"), "{e}");
        let e = parse_toml::<File>("[link\n").unwrap_err();
        assert!(e.key.is_empty(), "{e}");
        let e = parse_toml::<File>("").unwrap_err();
        assert!(e.problem.contains("link"), "{e}");
    }

    #[test]
    fn a_missing_file_is_named() {
        let e = read_text(Path::new("/nonexistent/rover.toml")).unwrap_err();
        assert!(e.to_string().starts_with("/nonexistent/rover.toml: "), "{e}");
    }

    #[test]
    fn tls_paths_are_relative_to_the_config() {
        let mut t = TlsFiles { ca_cert: "ca.pem".into(), cert: "/abs/c.pem".into(), key: "k/k.pem".into() };
        resolve_tls_paths(&mut t, Path::new("/etc/rover/rover.toml"));
        assert_eq!(t.ca_cert, Path::new("/etc/rover/ca.pem"));
        assert_eq!(t.cert, Path::new("/abs/c.pem"));
        assert_eq!(t.key, Path::new("/etc/rover/k/k.pem"));
    }
}
