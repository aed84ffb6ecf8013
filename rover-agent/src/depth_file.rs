//! One depth image from a file, for measuring codecs and for tests: an
//! organized PCD, or raw row-major little-endian u16 depth in millimetres
//! (zstd-compressed when the name ends in `.zst`; the size from `--size` or a
//! name like `frame.640x480.u16`).

use std::path::Path;

use protocol::camera::DepthImage;
use protocol::depth_codec;

/// Why a depth file could not be read; names the file (or the size text).
#[derive(Debug, thiserror::Error)]
#[error("{what}: {detail}")]
pub struct DepthFileError {
    pub what: String,
    pub detail: String,
}

fn err(what: impl std::fmt::Display, detail: impl std::fmt::Display) -> DepthFileError {
    DepthFileError { what: what.to_string(), detail: detail.to_string() }
}

/// Parses `WxH` (at most `depth_codec::MAX_PIXELS`).
pub fn parse_size(s: &str) -> Result<(u32, u32), DepthFileError> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| err(format!("size {s:?}"), "not WxH"))?;
    let parse = |v: &str| v.trim().parse::<u32>().map_err(|e| err(format!("size {s:?}"), e));
    let (w, h) = (parse(w)?, parse(h)?);
    depth_codec::checked_pixels(w, h).map_err(|e| err(format!("size {s:?}"), e))?;
    Ok((w, h))
}

/// Loads `path`: an organized PCD, or raw u16 depth of `size` (`WxH`; else taken from the name).
pub fn load_depth(path: &Path, size: Option<&str>) -> Result<DepthImage, DepthFileError> {
    let name = path.to_string_lossy();
    if name.ends_with(".pcd") {
        return crate::source::pcd::PcdFrame::read(path).map(|f| f.depth).map_err(|e| err(path.display(), e));
    }
    let size = size
        .map(String::from)
        .or_else(|| size_from_name(&name))
        .ok_or_else(|| err(&name, "raw depth needs --size WxH (or a name like x.640x480.u16)"))?;
    let (w, h) = parse_size(&size)?;
    let data = read_depth16(path, w, h)?;
    Ok(DepthImage { width: w, height: h, depth_unit_m: 0.001, data })
}

/// `name.640x480.u16[.zst]` → `640x480`.
fn size_from_name(name: &str) -> Option<String> {
    let stem = name.trim_end_matches(".zst").strip_suffix(".u16")?;
    let last = stem.rsplit('.').next()?;
    parse_size(last).ok().map(|_| last.to_string())
}

/// Reads raw row-major little-endian u16 depth of `w`×`h`, zstd-compressed if the name ends in `.zst`.
pub fn read_depth16(path: &Path, w: u32, h: u32) -> Result<Vec<u16>, DepthFileError> {
    let n = depth_codec::checked_pixels(w, h).map_err(|e| err(path.display(), e))?;
    let bytes = std::fs::read(path).map_err(|e| err(path.display(), e))?;
    let bytes = if path.extension().is_some_and(|e| e == "zst") {
        zstd::bulk::decompress(&bytes, 2 * n + 1).map_err(|e| err(path.display(), format!("not a zstd stream: {e}")))?
    } else {
        bytes
    };
    if bytes.len() != 2 * n {
        return Err(err(path.display(), format!("{} bytes of depth, but {w}x{h} needs {}", bytes.len(), 2 * n)));
    }
    Ok(bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_come_from_the_option_or_the_name_and_bad_ones_are_named() {
        assert_eq!(parse_size("640x480").unwrap(), (640, 480));
        assert!(parse_size("640").unwrap_err().to_string().contains("\"640\""));
        assert!(parse_size("0x480").is_err());
        assert_eq!(size_from_name("a/b.424x240.u16.zst").as_deref(), Some("424x240"));
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.2x2.u16");
        std::fs::write(&p, [1u8, 0, 2, 0, 3, 0, 4, 0]).unwrap();
        assert_eq!(load_depth(&p, None).unwrap().data, [1, 2, 3, 4]);
        let e = load_depth(&p, Some("3x3")).unwrap_err().to_string();
        assert!(e.contains("f.2x2.u16") && e.contains("needs 18"), "{e}");
        let e = load_depth(&dir.path().join("nosize.u16"), None).unwrap_err().to_string();
        assert!(e.contains("--size"), "{e}");
    }
}
