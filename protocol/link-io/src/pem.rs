//! The pairing PEM files: `protocol::session::quic` parses PEM bytes (sans-IO);
//! this is the one place that reads them from disk.

use std::path::Path;

use protocol::session::quic::{Identity, QuicConfigError, TlsFiles};

/// Reads and parses one end's PEM files; errors name the file at fault.
pub fn read_pem_files(files: &TlsFiles) -> Result<Identity, QuicConfigError> {
    let read = |path: &Path| {
        std::fs::read(path).map_err(|e| QuicConfigError::File { path: path.display().to_string(), detail: e.to_string() })
    };
    let (cert, key, ca) = (read(&files.cert)?, read(&files.key)?, read(&files.ca_cert)?);
    Identity::from_pem(&cert, &key, &ca).map_err(|e| match e {
        QuicConfigError::Pem { part, detail } => {
            QuicConfigError::File { path: files.path_of(part).display().to_string(), detail }
        }
        other => other,
    })
}

/// Reads the PEM files and checks the identity can work for `role` now
/// (`protocol::session::pki`): errors name the file at fault; returns the
/// identity and any warnings (a certificate close to expiry).
pub fn load_checked_identity(files: &TlsFiles, role: protocol::session::pki::Role<'_>) -> Result<(Identity, Vec<String>), QuicConfigError> {
    let id = read_pem_files(files)?;
    let warnings = id.check(role, rustls::pki_types::UnixTime::now()).map_err(|e| match e {
        QuicConfigError::Pem { part, detail } => QuicConfigError::File { path: files.path_of(part).display().to_string(), detail },
        other => other,
    })?;
    Ok((id, warnings))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_and_bad_files_are_named() {
        let f = TlsFiles { ca_cert: "/nonexistent/ca.pem".into(), cert: "/nonexistent/c.pem".into(), key: "/nonexistent/k.pem".into() };
        let e = read_pem_files(&f).err().unwrap().to_string();
        assert!(e.contains("/nonexistent/c.pem"), "{e}");

        // Readable files that are not PEM: the parse error names the file it came from.
        let dir = tempfile::tempdir().unwrap();
        let junk = |name: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, b"not pem").unwrap();
            p
        };
        let f = TlsFiles { ca_cert: junk("ca.pem"), cert: junk("cert.pem"), key: junk("cert.key") };
        let e = read_pem_files(&f).err().unwrap();
        let want = f.cert.display().to_string();
        assert!(matches!(&e, QuicConfigError::File { path, detail } if *path == want && detail.contains("no certificate")), "{e}");
    }
}
