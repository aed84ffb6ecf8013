//! `ground-station pair`: creates the station CA (once) and issues the
//! station's server certificate and a rover's client certificate; writes a
//! ready `station.toml` beside the pairing folder and a `rover.toml` into the
//! rover's folder (both only if absent), and prints the commands to run.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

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
    /// The station's address as the rover reaches it (the laptop's Wi-Fi
    /// address), written into the rover's `rover.toml`.
    #[arg(long, default_value = "127.0.0.1:4433")]
    pub station_addr: SocketAddr,
}

/// Writes `text` to `path` unless a file is there; says which.
fn write_if_absent(path: &Path, text: &str) -> anyhow::Result<bool> {
    use std::io::Write;
    match std::fs::OpenOptions::new().write(true).create_new(true).open(path) {
        Ok(mut f) => {
            f.write_all(text.as_bytes()).with_context(|| path.display().to_string())?;
            Ok(true)
        }
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(e).with_context(|| path.display().to_string()),
    }
}

/// A path for a TOML string (forward slashes; the files' names are ours).
fn toml_path(p: &Path) -> String {
    toml::Value::String(p.display().to_string()).to_string()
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

    // TLS paths in a config are relative to the config file: the station's
    // sits beside the pairing folder, the rover's inside its own folder.
    let folder = args.out.file_name().map(PathBuf::from).unwrap_or_else(|| PathBuf::from("."));
    let station_toml = args.out.parent().unwrap_or(Path::new(".")).join("station.toml");
    let station_text = format!(
        "# Written by `ground-station pair`; every option is documented in deploy/station.toml.\n\
         [link]\nlisten = \"0.0.0.0:{port}\"\n\n[link.tls]\nca_cert = {}\ncert = {}\nkey = {}\n",
        toml_path(&folder.join("ca.pem")),
        toml_path(&folder.join("station.pem")),
        toml_path(&folder.join("station.key")),
        port = args.station_addr.port(),
    );
    let rover_dir = p.rover.cert.parent().map(Path::to_path_buf).unwrap_or_default();
    let rover_toml = rover_dir.join("rover.toml");
    let rover_text = format!(
        "# Written by `ground-station pair`; every option is documented in deploy/rover.toml.\n\
         [link]\nrover_id = {}\nstation = \"{}\"\nserver_name = {}\n\n[link.tls]\nca_cert = \"ca.pem\"\ncert = \"rover.pem\"\nkey = \"rover.key\"\n",
        toml_path(Path::new(&args.rover_id)),
        args.station_addr,
        toml_path(Path::new(&args.server_name)),
    );
    for (path, text) in [(&station_toml, &station_text), (&rover_toml, &rover_text)] {
        if write_if_absent(path, text)? {
            println!("wrote {}", path.display());
        } else {
            println!("kept {} (already there)", path.display());
        }
    }
    println!();
    println!("on the station:  ground-station serve --config {}", station_toml.display());
    println!("to the rover: scripts/deploy-rover.sh --target USER@BOARD --station-addr {} --pairing {} --rover-id {}", args.station_addr, args.out.display(), args.rover_id);
    println!("or copy {}/ to the rover's /etc/rover-agent/, then on the rover:", rover_dir.display());
    println!("  rover-agent run --check-config --config /etc/rover-agent/rover.toml");
    println!("  rover-agent run --config /etc/rover-agent/rover.toml --camera realsense --drive serial /dev/ttyACM0");
    if args.station_addr.ip().is_loopback() {
        println!("(the rover's config says station = {}: for a real rover pass --station-addr LAPTOP_IP:PORT, or edit it)", args.station_addr);
    }
    Ok(())
}
