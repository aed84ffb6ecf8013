//! `rover-agent info`: what a capture file holds, and any damage.

use std::path::PathBuf;

/// Arguments of `rover-agent info`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Capture file written by `rover-agent record`.
    pub file: PathBuf,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Runs `rover-agent info`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let s = rover_agent::recording::summarize(&args.file)?;
    if args.json {
        println!("{}", serde_json::to_string(&s)?);
        return Ok(());
    }
    println!("file:        {}", s.path);
    println!(
        "camera:      {} ({}x{}, depth unit {} m)",
        s.camera_model, s.width, s.height, s.depth_unit_m
    );
    println!(
        "codec:       {}",
        if s.codecs.is_empty() {
            "-".to_string()
        } else {
            s.codecs.join(", ")
        }
    );
    println!("frames:      {}", s.frames);
    println!("duration:    {:.3} s", s.duration_s);
    match s.fps {
        Some(f) => println!("fps:         {f:.2}"),
        None => println!("fps:         -"),
    }
    println!(
        "bytes:       {} (payload {})",
        s.file_bytes, s.payload_bytes
    );
    if s.frames > 0 {
        let mbps = if s.duration_s > 0.0 {
            8.0 * s.payload_bytes as f64 / s.duration_s / 1e6
        } else {
            0.0
        };
        println!(
            "rate:        {:.0} B/frame, {mbps:.2} Mbit/s",
            s.payload_bytes as f64 / s.frames as f64
        );
    }
    if s.sequence_gaps > 0 {
        println!(
            "gaps:        {} sequence gaps (frames lost before recording)",
            s.sequence_gaps
        );
    }
    if s.undecodable_frames > 0 {
        println!("undecodable: {} frames", s.undecodable_frames);
    }
    match &s.damage {
        Some(d) => println!(
            "damage:      {d}; {} bytes after the last complete frame",
            s.unreadable_bytes
        ),
        None if s.closed_cleanly => println!("damage:      none (closed cleanly)"),
        None => println!(
            "damage:      none in the frames, but no end record: the writer did not close the file (killed, power cut, or cut at a frame boundary)"
        ),
    }
    Ok(())
}
