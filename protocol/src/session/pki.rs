//! Checks that a pairing identity can ever work (feature `quic`), for
//! `--check-config` and for start-up: the CA is a CA, this end's certificate
//! chains to it and is for this end's role (station = server, rover =
//! client), names the right station or rover, has not expired, and the key
//! belongs to the certificate.
//!
//! TLS would refuse every one of these at the first connection, but as a
//! "handshake failed" on the far end; here each is named with the file at
//! fault. Sans-IO: the caller passes the time.

use rustls::pki_types::{CertificateDer, ServerName, UnixTime};

use super::quic::{PemPart, QuicConfigError};

/// Which end an identity is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role<'a> {
    /// The station: a server certificate (for `server_name`, when the caller knows it).
    Station { server_name: Option<&'a str> },
    /// A rover: a client certificate for `rover_id`.
    Rover { rover_id: &'a str },
}

/// Certificates expiring within this many days are warned about.
pub const EXPIRY_WARNING_DAYS: u64 = 30;

fn pem_err(part: PemPart, detail: String) -> QuicConfigError {
    QuicConfigError::Pem { part, detail }
}

/// Checks `chain` (leaf first) and its `key` against the `ca` certificates for
/// `role` at time `now`. Returns warnings (a certificate close to expiry).
pub fn check_identity(
    chain: &[CertificateDer<'_>],
    key_der: &rustls::pki_types::PrivateKeyDer<'_>,
    ca: &[CertificateDer<'_>],
    role: Role<'_>,
    now: UnixTime,
) -> Result<Vec<String>, QuicConfigError> {
    let mut warnings = Vec::new();
    let leaf = chain.first().ok_or_else(|| pem_err(PemPart::CertChain, "contains no certificate".into()))?;
    let now_s = now.as_secs();

    // The CA file must hold certificate authorities, valid now.
    for c in ca {
        let (_, x) = x509_parser::parse_x509_certificate(c)
            .map_err(|e| pem_err(PemPart::Ca, format!("not an X.509 certificate: {e}")))?;
        let is_ca = x.basic_constraints().ok().flatten().is_some_and(|b| b.value.ca);
        if !is_ca {
            return Err(pem_err(
                PemPart::Ca,
                format!("{} is a leaf certificate (no basicConstraints CA:TRUE), not a certificate authority", x.subject()),
            ));
        }
        validity(&x, now_s, PemPart::Ca, &mut warnings)?;
    }
    let (_, leaf_x) = x509_parser::parse_x509_certificate(leaf)
        .map_err(|e| pem_err(PemPart::CertChain, format!("not an X.509 certificate: {e}")))?;
    validity(&leaf_x, now_s, PemPart::CertChain, &mut warnings)?;

    // Chain, role and time, as TLS will check them.
    let anchors: Vec<_> = ca
        .iter()
        .map(|c| webpki::anchor_from_trusted_cert(c).map(|a| a.to_owned()))
        .collect::<Result<_, _>>()
        .map_err(|e| pem_err(PemPart::Ca, format!("unusable as a trust anchor: {e}")))?;
    let ee = webpki::EndEntityCert::try_from(leaf).map_err(|e| pem_err(PemPart::CertChain, format!("unusable certificate: {e}")))?;
    let (usage, role_name) = match role {
        Role::Station { .. } => (webpki::KeyUsage::server_auth(), "station (server)"),
        Role::Rover { .. } => (webpki::KeyUsage::client_auth(), "rover (client)"),
    };
    ee.verify_for_usage(webpki::ALL_VERIFICATION_ALGS, &anchors, &chain[1..], now, usage, None, None).map_err(|e| {
        let why = match e {
            // Every station CA has the same name, so another pairing's shows as a bad signature.
            webpki::Error::UnknownIssuer | webpki::Error::InvalidSignatureForPublicKey => {
                "is not issued by this CA (a certificate or CA from another pairing?)".to_string()
            }
            webpki::Error::RequiredEkuNotFoundContext(_) => {
                format!("is not a {role_name} certificate (wrong extended key usage: the other end's certificate?)")
            }
            webpki::Error::CertExpired { .. } => "has expired".to_string(),
            webpki::Error::CertNotValidYet { .. } => "is not valid yet".to_string(),
            other => format!("does not verify against the CA: {other}"),
        };
        pem_err(PemPart::CertChain, format!("{} {why}", leaf_x.subject()))
    })?;

    // The name the other end will check.
    let name = match role {
        Role::Station { server_name: Some(n) } => Some((n, "server_name")),
        Role::Station { server_name: None } => None,
        Role::Rover { rover_id } => Some((rover_id, "rover_id")),
    };
    if let Some((name, what)) = name {
        let sn = ServerName::try_from(name).map_err(|_| QuicConfigError::Invalid(format!("{what} {name:?} is not a DNS name")))?;
        ee.verify_is_valid_for_subject_name(&sn)
            .map_err(|_| pem_err(PemPart::CertChain, format!("{} is not issued to {what} {name:?}", leaf_x.subject())))?;
    }

    // The key must be the certificate's.
    let provider = super::quic::provider();
    let signing = provider
        .key_provider
        .load_private_key(key_der.clone_key())
        .map_err(|e| pem_err(PemPart::Key, format!("not a usable private key: {e}")))?;
    let certified = rustls::sign::CertifiedKey::new(chain.iter().map(|c| c.clone().into_owned()).collect(), signing);
    certified
        .keys_match()
        .map_err(|_| pem_err(PemPart::Key, format!("does not belong to the certificate of {}", leaf_x.subject())))?;
    Ok(warnings)
}

fn validity(x: &x509_parser::certificate::X509Certificate<'_>, now_s: u64, part: PemPart, warnings: &mut Vec<String>) -> Result<(), QuicConfigError> {
    let (from, to) = (x.validity().not_before.timestamp(), x.validity().not_after.timestamp());
    let now = now_s as i64;
    if now < from {
        return Err(pem_err(part, format!("{} is not valid before {}", x.subject(), x.validity().not_before)));
    }
    if now > to {
        return Err(pem_err(part, format!("{} expired on {}", x.subject(), x.validity().not_after)));
    }
    if to - now < (EXPIRY_WARNING_DAYS * 86_400) as i64 {
        warnings.push(format!("{part}: {} expires on {}", x.subject(), x.validity().not_after));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rcgen::{BasicConstraints, CertificateParams, ExtendedKeyUsagePurpose, IsCa, KeyPair};
    use rustls::pki_types::PrivateKeyDer;

    struct Ca {
        cert: rcgen::Certificate,
        key: KeyPair,
    }

    fn ca() -> Ca {
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        let key = KeyPair::generate().unwrap();
        Ca { cert: p.self_signed(&key).unwrap(), key }
    }

    fn leaf(ca: &Ca, name: &str, eku: ExtendedKeyUsagePurpose) -> (CertificateDer<'static>, KeyPair) {
        let mut p = CertificateParams::new(vec![name.to_string()]).unwrap();
        p.extended_key_usages = vec![eku];
        let key = KeyPair::generate().unwrap();
        (p.signed_by(&key, &ca.cert, &ca.key).unwrap().der().clone(), key)
    }

    fn der_key(k: &KeyPair) -> PrivateKeyDer<'static> {
        PrivateKeyDer::try_from(k.serialize_der()).unwrap()
    }

    fn check(cert: &CertificateDer<'static>, key: &KeyPair, ca: &CertificateDer<'static>, role: Role<'_>) -> Result<Vec<String>, String> {
        check_identity(std::slice::from_ref(cert), &der_key(key), std::slice::from_ref(ca), role, UnixTime::now()).map_err(|e| e.to_string())
    }

    #[test]
    fn a_good_pairing_passes_and_every_mistake_is_named() {
        let a = ca();
        let b = ca();
        let ca_a = a.cert.der().clone();
        let ca_b = b.cert.der().clone();
        let (station, station_key) = leaf(&a, "station", ExtendedKeyUsagePurpose::ServerAuth);
        let (rover, rover_key) = leaf(&a, "rover-1", ExtendedKeyUsagePurpose::ClientAuth);
        let (other_rover, _) = leaf(&b, "rover-1", ExtendedKeyUsagePurpose::ClientAuth);
        let station_role = Role::Station { server_name: Some("station") };
        let rover_role = Role::Rover { rover_id: "rover-1" };

        assert_eq!(check(&station, &station_key, &ca_a, station_role), Ok(vec![]));
        assert_eq!(check(&rover, &rover_key, &ca_a, rover_role), Ok(vec![]));

        let cases = [
            ("cert from another pairing", check(&other_rover, &rover_key, &ca_a, rover_role), "not issued by this CA"),
            ("CA from another pairing", check(&rover, &rover_key, &ca_b, rover_role), "not issued by this CA"),
            ("key of another cert", check(&rover, &station_key, &ca_a, rover_role), "private key: does not belong"),
            ("rover cert as the station's", check(&rover, &rover_key, &ca_a, Role::Station { server_name: Some("rover-1") }), "not a station (server) certificate"),
            ("station cert as a rover's", check(&station, &station_key, &ca_a, Role::Rover { rover_id: "station" }), "not a rover (client) certificate"),
            ("leaf as CA", check(&rover, &rover_key, &station, rover_role), "not a certificate authority"),
            ("rover_id not in cert", check(&rover, &rover_key, &ca_a, Role::Rover { rover_id: "rover-2" }), "not issued to rover_id \"rover-2\""),
            ("server_name not in cert", check(&station, &station_key, &ca_a, Role::Station { server_name: Some("other") }), "not issued to server_name"),
        ];
        for (what, got, needle) in cases {
            let e = got.expect_err(what);
            assert!(e.contains(needle), "{what}: {e}");
        }
    }

    #[test]
    fn expiry_is_an_error_and_near_expiry_a_warning() {
        let a = ca();
        let (rover, key) = leaf(&a, "rover-1", ExtendedKeyUsagePurpose::ClientAuth);
        let role = Role::Rover { rover_id: "rover-1" };
        // rcgen's default validity ends in 4096; be there.
        let late = UnixTime::since_unix_epoch(std::time::Duration::from_secs(4_200_000_000 * 20));
        let e = check_identity(&[rover.clone()], &der_key(&key), &[a.cert.der().clone()], role, late).unwrap_err().to_string();
        assert!(e.contains("expired"), "{e}");
        let (_, x) = x509_parser::parse_x509_certificate(&rover).unwrap();
        let near = x.validity().not_after.timestamp() as u64 - 86_400;
        let w = check_identity(&[rover], &der_key(&key), &[a.cert.der().clone()], role, UnixTime::since_unix_epoch(std::time::Duration::from_secs(near))).unwrap();
        assert!(w.iter().any(|w| w.contains("expires")), "{w:?}");
    }
}
