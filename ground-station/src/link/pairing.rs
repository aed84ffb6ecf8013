//! Pairing: the station's own certificate authority, and the certificates it
//! issues to itself (server) and to each rover (client).
//!
//! Layout of a pairing directory (all PEM):
//! - `ca.pem`, `ca.key` — the station CA (created once; the key never leaves the station);
//! - `station.pem`, `station.key` — the station's server certificate, for `server_name`;
//! - `rovers/NAME/{rover.pem,rover.key,ca.pem}` — what to copy onto rover NAME.
//!
//! Only certificates this CA issued are accepted on either side, so a rover
//! paired with another station (or a station with another CA) is refused.

use std::path::{Path, PathBuf};

use protocol::session::quic::TlsFiles;
use rustls::pki_types::pem::PemObject;
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
    KeyUsagePurpose,
};

/// Errors from pairing.
#[derive(Debug, thiserror::Error)]
pub enum PairingError {
    #[error("{path}: {detail}")]
    Io { path: String, detail: String },
    #[error("certificate generation: {0}")]
    Cert(String),
    #[error("{path} is issued for another server name than {wanted:?}; rovers paired for {wanted:?} would fail TLS. Use the old name, or --reissue-station to replace the station certificate (then set server_name = {wanted:?} on every rover)")]
    StationNameMismatch { path: String, wanted: String },
    #[error("invalid name {name:?}: {detail}")]
    BadName { name: String, detail: protocol::messages::NameError },
}

const CA_CN: &str = "rover-link station CA";

fn io_err(path: &Path, e: impl ToString) -> PairingError {
    PairingError::Io { path: path.display().to_string(), detail: e.to_string() }
}

fn cert_err(e: rcgen::Error) -> PairingError {
    PairingError::Cert(e.to_string())
}

/// Checks a rover id or server name is canonical ([`protocol::messages::check_name`]).
pub fn validate_name(name: &str) -> Result<(), PairingError> {
    protocol::messages::check_name(name).map_err(|detail| PairingError::BadName { name: name.to_string(), detail })
}

fn write_file(path: &Path, contents: &str, secret: bool) -> Result<(), PairingError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    }
    std::fs::write(path, contents).map_err(|e| io_err(path, e))?;
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).map_err(|e| io_err(path, e))?;
    }
    let _ = secret;
    Ok(())
}

fn ca_params() -> CertificateParams {
    let mut p = CertificateParams::default();
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, CA_CN);
    p.distinguished_name = dn;
    p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    p.not_before = rcgen::date_time_ymd(2024, 1, 1);
    p.not_after = rcgen::date_time_ymd(2124, 1, 1);
    p
}

/// The station CA, loaded or created.
pub struct StationCa {
    dir: PathBuf,
    key: KeyPair,
    cert: rcgen::Certificate,
}

impl StationCa {
    /// Opens the CA in `dir`, creating it (once) if `ca.key` does not exist.
    pub fn open_or_create(dir: &Path) -> Result<Self, PairingError> {
        let key_path = dir.join("ca.key");
        let cert_path = dir.join("ca.pem");
        let key = if key_path.exists() {
            let pem = std::fs::read_to_string(&key_path).map_err(|e| io_err(&key_path, e))?;
            KeyPair::from_pem(&pem).map_err(|e| io_err(&key_path, format!("not a usable key: {e}")))?
        } else {
            let key = KeyPair::generate().map_err(cert_err)?;
            write_file(&key_path, &key.serialize_pem(), true)?;
            key
        };
        // Re-signing the same subject with the same key yields an issuer that
        // verifies every certificate issued before (rcgen keeps no CA state).
        let cert = ca_params().self_signed(&key).map_err(cert_err)?;
        if !cert_path.exists() {
            write_file(&cert_path, &cert.pem(), false)?;
        }
        Ok(StationCa { dir: dir.to_path_buf(), key, cert })
    }

    /// Path of the CA certificate everyone pins.
    pub fn ca_cert_path(&self) -> PathBuf {
        self.dir.join("ca.pem")
    }

    fn issue(&self, name: &str, eku: ExtendedKeyUsagePurpose, cert_path: &Path, key_path: &Path) -> Result<(), PairingError> {
        validate_name(name)?;
        let mut p = CertificateParams::new(vec![name.to_string()]).map_err(cert_err)?;
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, name);
        p.distinguished_name = dn;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![eku];
        p.not_before = rcgen::date_time_ymd(2024, 1, 1);
        p.not_after = rcgen::date_time_ymd(2124, 1, 1);
        let key = KeyPair::generate().map_err(cert_err)?;
        let cert = p.signed_by(&key, &self.cert, &self.key).map_err(cert_err)?;
        write_file(cert_path, &cert.pem(), false)?;
        write_file(key_path, &key.serialize_pem(), true)?;
        Ok(())
    }

    /// Issues (or re-issues) the station's server certificate for `server_name`.
    pub fn issue_station(&self, server_name: &str) -> Result<TlsFiles, PairingError> {
        let files = TlsFiles { ca_cert: self.ca_cert_path(), cert: self.dir.join("station.pem"), key: self.dir.join("station.key") };
        self.issue(server_name, ExtendedKeyUsagePurpose::ServerAuth, &files.cert, &files.key)?;
        Ok(files)
    }

    /// Issues a client certificate for rover `rover_id`, in `rovers/<rover_id>/`
    /// together with a copy of the CA certificate: the directory to install on the rover.
    pub fn issue_rover(&self, rover_id: &str) -> Result<TlsFiles, PairingError> {
        validate_name(rover_id)?;
        let dir = self.dir.join("rovers").join(rover_id);
        let files = TlsFiles { ca_cert: dir.join("ca.pem"), cert: dir.join("rover.pem"), key: dir.join("rover.key") };
        self.issue(rover_id, ExtendedKeyUsagePurpose::ClientAuth, &files.cert, &files.key)?;
        let ca_pem = std::fs::read_to_string(self.ca_cert_path()).map_err(|e| io_err(&self.ca_cert_path(), e))?;
        write_file(&files.ca_cert, &ca_pem, false)?;
        Ok(files)
    }
}

/// What [`pair`] produced.
#[derive(Debug, Clone)]
pub struct Paired {
    pub station: TlsFiles,
    pub rover: TlsFiles,
}

/// One-call pairing, for the CLI, the demo and tests: opens or creates the CA
/// in `dir`, issues the station certificate for `server_name` if there is none
/// yet, and issues a certificate for `rover_id`.
///
/// An existing station certificate for another `server_name` is an error
/// (rovers expecting the new name would all fail TLS): pass
/// `reissue_station` to replace it on purpose.
pub fn pair(dir: &Path, server_name: &str, rover_id: &str) -> Result<Paired, PairingError> {
    pair_with(dir, server_name, rover_id, false)
}

/// [`pair`], optionally re-issuing the station certificate for `server_name`.
pub fn pair_with(dir: &Path, server_name: &str, rover_id: &str, reissue_station: bool) -> Result<Paired, PairingError> {
    validate_name(server_name)?;
    validate_name(rover_id)?;
    let ca = StationCa::open_or_create(dir)?;
    let existing = TlsFiles { ca_cert: ca.ca_cert_path(), cert: dir.join("station.pem"), key: dir.join("station.key") };
    let station = if !reissue_station && existing.cert.exists() && existing.key.exists() {
        let pem = std::fs::read(&existing.cert).map_err(|e| io_err(&existing.cert, e))?;
        let der = rustls::pki_types::CertificateDer::from_pem_slice(&pem)
            .map_err(|e| io_err(&existing.cert, format!("not a PEM certificate: {e}")))?;
        let ee = webpki::EndEntityCert::try_from(&der).map_err(|e| io_err(&existing.cert, format!("unusable certificate: {e}")))?;
        let name = rustls::pki_types::ServerName::try_from(server_name)
            .map_err(|_| PairingError::BadName { name: server_name.into(), detail: protocol::messages::NameError::Characters })?;
        if ee.verify_is_valid_for_subject_name(&name).is_err() {
            return Err(PairingError::StationNameMismatch { path: existing.cert.display().to_string(), wanted: server_name.into() });
        }
        existing
    } else {
        ca.issue_station(server_name)?
    };
    let rover = ca.issue_rover(rover_id)?;
    Ok(Paired { station, rover })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_once_and_keeps_the_ca() {
        let dir = tempfile::tempdir().unwrap();
        let a = pair(dir.path(), "station", "rover-1").unwrap();
        let ca1 = std::fs::read_to_string(&a.station.ca_cert).unwrap();
        let b = pair(dir.path(), "station", "rover-2").unwrap();
        assert_eq!(ca1, std::fs::read_to_string(&b.station.ca_cert).unwrap(), "CA re-created");
        for f in [&a.rover, &b.rover, &a.station] {
            link_io::pem::read_pem_files(f).unwrap();
        }
        assert!(b.rover.cert.ends_with("rovers/rover-2/rover.pem"));
    }

    #[test]
    fn another_server_name_is_refused_unless_reissued() {
        let dir = tempfile::tempdir().unwrap();
        let a = pair(dir.path(), "station", "rover-1").unwrap();
        let before = std::fs::read(&a.station.cert).unwrap();
        let e = pair(dir.path(), "base-1", "rover-2").unwrap_err();
        assert!(matches!(e, PairingError::StationNameMismatch { .. }), "{e}");
        assert!(e.to_string().contains("--reissue-station"), "{e}");
        assert_eq!(std::fs::read(&a.station.cert).unwrap(), before, "station certificate changed");
        assert!(!dir.path().join("rovers/rover-2").exists(), "rover issued despite the refusal");
        let b = pair_with(dir.path(), "base-1", "rover-2", true).unwrap();
        assert_ne!(std::fs::read(&b.station.cert).unwrap(), before);
        let id = link_io::pem::read_pem_files(&b.station).unwrap();
        id.check(protocol::session::pki::Role::Station { server_name: Some("base-1") }, rustls::pki_types::UnixTime::now()).unwrap();
        // The same name again is fine and keeps the certificate.
        let after = std::fs::read(&b.station.cert).unwrap();
        pair(dir.path(), "base-1", "rover-3").unwrap();
        assert_eq!(std::fs::read(&b.station.cert).unwrap(), after);
    }

    #[test]
    fn bad_names_rejected() {
        for n in ["", "Rover", "a b", "-x", "../etc", "123"] {
            assert!(validate_name(n).is_err(), "{n:?} accepted");
        }
        validate_name("rover-7").unwrap();
    }
}
