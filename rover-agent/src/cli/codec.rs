//! `rover-agent codec`: size and single-thread speed of a depth codec on one frame.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use protocol::camera::DepthImage;
use protocol::depth_codec::{self, sensor_precision_bound_m, CpuLevel};
use protocol::messages::CodecId;
use rover_agent::depth_file::{load_depth, parse_size};
use serde::Serialize;

/// Arguments of `rover-agent codec`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input frame: an organized PCD (z becomes 1 mm depth), or raw little-endian
    /// u16 depth (`.u16`, or `.u16.zst`) with `--size`.
    #[arg(required_unless_present = "synthetic", conflicts_with = "synthetic")]
    pub file: Option<PathBuf>,
    /// Use the deterministic synthetic D435-like frame of this size instead, e.g. 848x480.
    #[arg(long, value_name = "WxH")]
    pub synthetic: Option<String>,
    /// Size of a raw `.u16` input, e.g. 640x480.
    #[arg(long, value_name = "WxH")]
    pub size: Option<String>,
    /// Codec: raw16, lossless, sensor-precision, or zstd-N (zstd level N on raw16, a baseline);
    /// `all` measures each of raw16, zstd-3, lossless, sensor-precision.
    #[arg(long, default_value = "lossless")]
    pub codec: String,
    /// Timed runs (the medians are reported; at least 20).
    #[arg(long, default_value_t = 21)]
    pub runs: usize,
    /// Print one JSON object per codec instead of a table row.
    #[arg(long)]
    pub json: bool,
    /// Also write the frame measured as raw little-endian u16 depth (row-major,
    /// WIDTHxHEIGHT as printed), so that other codecs can be measured on the
    /// very same pixels (`scripts/bench-codecs.sh` does).
    #[arg(long, value_name = "FILE")]
    pub write_u16: Option<PathBuf>,
    /// Highest x86-64 level whose code the depth codecs may run: `v3` (AVX2, BMI2;
    /// the CPU's best where it has them), `v2` (SSE4.2, POPCNT: what the rover's
    /// Apollo Lake board runs) or `baseline` (plain x86-64). The bytes are the same.
    #[arg(long, value_name = "LEVEL", default_value = "v3", value_parser = parse_cpu_level)]
    pub cpu_level: CpuLevel,
}

fn parse_cpu_level(s: &str) -> Result<CpuLevel, String> {
    CpuLevel::from_name(s).ok_or_else(|| format!("unknown x86-64 level {s:?}: give v3, v2 or baseline"))
}

/// One measurement, as `--json` prints it.
#[derive(Debug, Serialize)]
pub struct Report {
    pub codec: String,
    pub frame: String,
    pub width: u32,
    pub height: u32,
    pub pixels: usize,
    pub valid: usize,
    pub bytes: usize,
    pub bits_per_valid_px: f64,
    /// Medians over the runs (what the targets are stated in).
    pub encode_ms: f64,
    pub decode_ms: f64,
    /// Fastest run: on a shared machine, the best estimate of the undisturbed time.
    pub encode_ms_min: f64,
    pub decode_ms_min: f64,
    pub lossless: bool,
    pub max_abs_error_mm: f64,
    /// Whether every decoded value met the sensor-precision bound (always true for lossless codecs).
    pub within_bound: bool,
    /// The x86-64 level whose code ran: `v3`, `v2` or `baseline` (see `--cpu-level`).
    pub cpu_level: &'static str,
}

/// Runs `rover-agent codec`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.runs < 20 {
        bail!("--runs must be at least 20 (got {})", args.runs);
    }
    let (frame, img) = match (&args.synthetic, &args.file) {
        (Some(s), _) => {
            let (w, h) = parse_size(s).with_context(|| format!("--synthetic {s}"))?;
            (
                format!("synthetic {w}x{h}"),
                depth_codec::synthetic_frame(w, h, 1),
            )
        }
        (None, Some(path)) => (
            path.display().to_string(),
            load_depth(path, args.size.as_deref())?,
        ),
        (None, None) => bail!("give a FILE or --synthetic WxH"),
    };
    depth_codec::set_cpu_level_cap(args.cpu_level);
    if let Some(path) = &args.write_u16 {
        let bytes: Vec<u8> = img.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(path, bytes).with_context(|| format!("--write-u16 {}", path.display()))?;
    }
    let codecs: Vec<String> = if args.codec == "all" {
        ["raw16", "zstd-3", "lossless", "sensor-precision"]
            .iter()
            .map(|s| s.to_string())
            .collect()
    } else {
        vec![args.codec.clone()]
    };
    for name in codecs {
        let r = measure(&name, &frame, &img, args.runs)?;
        if args.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            let name = format!("{} ({})", r.codec, r.cpu_level);
            println!(
                "{:<28} {:>8} B {:>6.3} bit/valid px  enc {:>7.3} ms (min {:.3})  dec {:>7.3} ms (min {:.3})  max err {:>5.1} mm  {}",
                name,
                r.bytes,
                r.bits_per_valid_px,
                r.encode_ms,
                r.encode_ms_min,
                r.decode_ms,
                r.decode_ms_min,
                r.max_abs_error_mm,
                r.frame
            );
        }
    }
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Encodes and decodes `img` `runs` times with the named codec and checks the result.
pub fn measure(name: &str, frame: &str, img: &DepthImage, runs: usize) -> anyhow::Result<Report> {
    let valid = img.data.iter().filter(|&&v| v != 0).count();
    let (w, h) = (img.width, img.height);
    let mut enc_t = Vec::with_capacity(runs);
    let mut dec_t = Vec::with_capacity(runs);
    let mut payload = Vec::new();
    let mut decoded = Vec::new();
    let lossless;
    if let Some(level) = name.strip_prefix("zstd-") {
        let level: i32 = level
            .parse()
            .with_context(|| format!("codec {name:?}: zstd level"))?;
        let mut raw = Vec::new();
        depth_codec::encode(CodecId::Raw16, img, &mut raw)?;
        let mut cx = zstd::bulk::Compressor::new(level)?;
        let mut dx = zstd::bulk::Decompressor::new()?;
        for _ in 0..runs {
            let t = Instant::now();
            payload = cx.compress(&raw)?;
            enc_t.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let back = dx.decompress(&payload, raw.len())?;
            decoded = depth_codec::decode(CodecId::Raw16, &back, w, h)?;
            dec_t.push(t.elapsed().as_secs_f64() * 1e3);
        }
        lossless = true;
    } else {
        let codec = CodecId::from_name(name).with_context(|| {
            format!("unknown codec {name:?} (raw16, lossless, sensor-precision, zstd-N, all)")
        })?;
        for _ in 0..runs {
            let t = Instant::now();
            depth_codec::encode(codec, img, &mut payload)?;
            enc_t.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            decoded = depth_codec::decode(codec, &payload, w, h)?;
            dec_t.push(t.elapsed().as_secs_f64() * 1e3);
        }
        lossless = codec.is_lossless();
    }
    let unit = img.depth_unit_m as f64;
    let mut max_err = 0u32;
    let mut within = true;
    for (&o, &d) in img.data.iter().zip(&decoded) {
        let e = (o as i32 - d as i32).unsigned_abs();
        max_err = max_err.max(e);
        if (o == 0) != (d == 0)
            || e as f64 * unit > sensor_precision_bound_m(o as f64 * unit) + 1e-9
        {
            within = false;
        }
    }
    if lossless && decoded != img.data {
        bail!("codec {name} claims to be lossless but did not round-trip");
    }
    Ok(Report {
        codec: name.to_string(),
        frame: frame.to_string(),
        width: w,
        height: h,
        pixels: img.data.len(),
        valid,
        bytes: payload.len(),
        bits_per_valid_px: 8.0 * payload.len() as f64 / valid.max(1) as f64,
        encode_ms_min: enc_t.iter().copied().fold(f64::INFINITY, f64::min),
        decode_ms_min: dec_t.iter().copied().fold(f64::INFINITY, f64::min),
        encode_ms: median(enc_t),
        decode_ms: median(dec_t),
        lossless,
        // Rounded to µm: the unit is an f32 (0.001 is not exact in binary).
        max_abs_error_mm: (max_err as f64 * unit * 1e6).round() / 1e3,
        within_bound: within,
        cpu_level: depth_codec::cpu_level().name(),
    })
}
