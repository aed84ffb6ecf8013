//! `ground-station pair`: creates the station CA (once) and issues the
//! station's server certificate and a rover's client certificate.

use std::path::PathBuf;

use anyhow::Context;

/// Arguments of `ground-station pair`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Pairing directory: holds the CA (created on first use), the station's
    /// certificate, and `rovers/NAME/` for each rover.
    #[arg(long)]
    pub out: PathBuf,
    /// Rover to issue a certificate for (lowercase letters, digits, '-'); it
    /// must match `rover_id` in that rover's config.
    #[arg(long)]
    pub rover_id: String,
    /// DNS name in the station's certificate; rovers' `server_name` must match.
    #[arg(long, default_value = "station")]
    pub server_name: String,
    /// Replace an existing station certificate (for a new --server-name);
    /// without it, a directory whose station certificate names another server is refused.
    #[arg(long)]
    pub reissue_station: bool,
}

/// Runs `ground-station pair`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let p = ground_station::link::pairing::pair_with(&args.out, &args.server_name, &args.rover_id, args.reissue_station)
        .with_context(|| format!("pairing rover {:?} in {}", args.rover_id, args.out.display()))?;
    println!("station CA:          {}", p.station.ca_cert.display());
    println!("station certificate: {} (key {})", p.station.cert.display(), p.station.key.display());
    println!("rover {:?}:", args.rover_id);
    println!("  certificate: {}", p.rover.cert.display());
    println!("  key:         {}", p.rover.key.display());
    println!("  station CA:  {}", p.rover.ca_cert.display());
    println!(
        "copy {} to the rover and point [link.tls] in its rover.toml at those three files.",
        p.rover.cert.parent().map(|d| d.display().to_string()).unwrap_or_default()
    );
    Ok(())
}
