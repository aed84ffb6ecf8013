//! `rover-agent export FILE --to png|pcd|ply --out DIR`: a capture file's
//! frames as files other tools read: 16-bit grayscale depth PNGs (the raw
//! depth units, as librealsense saves them; the unit is in the PNG's
//! `depth_unit_m` text chunk), or clouds as binary PCD (PCL) or PLY
//! (MeshLab, CloudCompare, Open3D) in the camera's optical frame or, with
//! `--frame rover`, moved by the recorded mount into the rover frame.
//!
//! Files are `frame-<sequence>.<ext>` and are never overwritten: an existing
//! one stops the export with its name. A damaged capture exports the frames
//! before the damage and says where it stopped.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use protocol::camera::{deproject, DepthImage, RangeLimits};
use rover_agent::recording::RecordingReader;

/// What each frame becomes.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// 16-bit grayscale depth image.
    Png,
    /// Binary PCD cloud (x y z).
    Pcd,
    /// Binary little-endian PLY cloud (x y z).
    Ply,
}

/// Frame of exported clouds.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudFrame {
    /// The camera's optical frame (x right, y down, z forward), as PCL expects.
    Camera,
    /// The rover frame (x forward, y left, z up), by the recorded mount.
    Rover,
}

/// Arguments of `rover-agent export`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Capture file written by `rover-agent record`.
    pub file: PathBuf,
    #[arg(long, value_enum)]
    pub to: Format,
    /// Folder to write into (created if missing).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Clouds: which frame the points are in.
    #[arg(long, value_enum, default_value_t = CloudFrame::Camera)]
    pub frame: CloudFrame,
    /// Clouds: points farther than this are left out (m).
    #[arg(long, default_value_t = RangeLimits::default().max_m)]
    pub max_range: f32,
    /// Export only the first N frames.
    #[arg(long)]
    pub frames: Option<u64>,
}

/// A 16-bit grayscale PNG of the depth values (PNG stores 16-bit samples big-endian).
pub fn depth_png(depth: &DepthImage) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, depth.width, depth.height);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        enc.add_text_chunk("depth_unit_m".into(), depth.depth_unit_m.to_string()).context("png text chunk")?;
        let mut w = enc.write_header().context("png header")?;
        let bytes: Vec<u8> = depth.data.iter().flat_map(|d| d.to_be_bytes()).collect();
        w.write_image_data(&bytes).context("png data")?;
    }
    Ok(out)
}

fn write_new(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).open(path).with_context(|| format!("{}: not overwriting", path.display()))?;
    f.write_all(bytes).with_context(|| path.display().to_string())
}

/// Runs `rover-agent export`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if !(args.max_range.is_finite() && args.max_range > RangeLimits::default().min_m) {
        bail!("--max-range {}: must be more than {} m", args.max_range, RangeLimits::default().min_m);
    }
    let mut reader = RecordingReader::open(&args.file)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    let file_len = std::fs::metadata(&args.file).map(|m| m.len()).unwrap_or(0);
    let bar = ProgressBar::with_draw_target(Some(file_len), ProgressDrawTarget::stderr());
    bar.set_style(ProgressStyle::with_template("export [{bar:30}] {bytes}/{total_bytes}, {msg}, {elapsed} ({eta} left)").expect("valid template").progress_chars("=> "));
    let limits = RangeLimits { max_m: args.max_range, ..RangeLimits::default() };
    let (mut n, mut points) = (0u64, Vec::new());
    while let Some(rec) = reader.next_record()? {
        if args.frames.is_some_and(|max| n >= max) {
            break;
        }
        let frame = rec.decode().with_context(|| format!("{}: frame {}", args.file.display(), rec.sequence))?;
        let name = |ext: &str| args.out.join(format!("frame-{:06}.{ext}", frame.sequence));
        let mut bytes = Vec::new();
        let path = match args.to {
            Format::Png => {
                bytes = depth_png(&frame.depth)?;
                name("png")
            }
            Format::Pcd | Format::Ply => {
                deproject(&frame.depth, &frame.intrinsics, limits, 1, &mut points).with_context(|| format!("frame {}", frame.sequence))?;
                if args.frame == CloudFrame::Rover {
                    frame.extrinsics.to_rover_frame(&mut points);
                }
                if args.to == Format::Pcd {
                    protocol::pcd::write_pcd_binary(&protocol::pcd::PointCloud::unorganized(std::mem::take(&mut points)), &mut bytes);
                    name("pcd")
                } else {
                    protocol::pcd::write_ply(&points, &mut bytes);
                    name("ply")
                }
            }
        };
        write_new(&path, &bytes)?;
        n += 1;
        bar.set_position(reader.offset());
        bar.set_message(format!("{n} frames"));
    }
    bar.finish_and_clear();
    if let Some(d) = reader.damage() {
        eprintln!("{}: {d}; the {n} frames before it were exported", args.file.display());
    }
    eprintln!("{n} frames exported to {}", args.out.display());
    Ok(())
}
