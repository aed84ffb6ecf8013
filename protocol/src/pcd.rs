//! PCD v0.7 point-cloud files: parse from bytes and write to bytes (sans-IO).
//!
//! The reader handles what PCL writes: `DATA ascii`, `binary` and
//! `binary_compressed` (LZF, fields stored one after another), organized
//! (`HEIGHT` > 1) and unorganized clouds, NaN points, and any extra fields
//! (colour, normals, …), which are skipped according to their `SIZE`, `TYPE` and
//! `COUNT`. Only `x y z` are kept, as `f32` (an `F 8` coordinate is narrowed).
//!
//! The writers produce binary PCD that PCL 1.13 loads, and binary
//! little-endian PLY. Callers do the file I/O and add the path to errors.

use std::fmt::Write as _;

/// A point cloud as read from a PCD file: only the coordinates, in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloud {
    /// Points per row (the total count for unorganized clouds).
    pub width: u32,
    /// Rows; 1 for an unorganized cloud, > 1 for an image-shaped (organized) one.
    pub height: u32,
    /// `VIEWPOINT` of the file: tx ty tz qw qx qy qz.
    pub viewpoint: [f64; 7],
    /// x y z per point, row-major for organized clouds; NaN where the sensor had no data.
    pub points: Vec<[f32; 3]>,
}

impl PointCloud {
    /// An unorganized cloud (height 1) with the identity viewpoint.
    pub fn unorganized(points: Vec<[f32; 3]>) -> Self {
        PointCloud { width: points.len() as u32, height: 1, viewpoint: IDENTITY_VIEWPOINT, points }
    }

    /// True when the cloud is image-shaped (`HEIGHT` > 1).
    pub fn is_organized(&self) -> bool {
        self.height > 1
    }
}

const IDENTITY_VIEWPOINT: [f64; 7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];

/// What is wrong with a PCD file (the caller adds which file).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PcdError {
    #[error("PCD header line {line}: {detail}")]
    Header { line: usize, detail: String },
    #[error("PCD header has no {0} line")]
    MissingKey(&'static str),
    #[error("PCD has no `{0}` field (x, y and z are required)")]
    MissingField(&'static str),
    #[error("PCD field `{name}`: {detail}")]
    Field { name: String, detail: String },
    #[error("PCD DATA {0:?} is not supported (ascii, binary, binary_compressed are)")]
    UnsupportedData(String),
    #[error("PCD data is truncated: {what} needs {needed} bytes, the file has {available}")]
    Truncated { what: &'static str, needed: usize, available: usize },
    #[error("PCD compressed data is corrupt: {0}")]
    Lzf(String),
    #[error("PCD ascii data, point {point}: {detail}")]
    Ascii { point: usize, detail: String },
    #[error("PCD declares {points} points of {point_step} bytes, which does not fit in memory")]
    TooLarge { points: u64, point_step: usize },
    #[error("PCD binary_compressed data would expand to {bytes} bytes, over the {limit}-byte limit of this reader")]
    DecompressedTooLarge { bytes: usize, limit: usize },
}

/// One `FIELDS` entry with its `SIZE`, `TYPE` and `COUNT`.
#[derive(Debug, Clone, PartialEq)]
struct Field {
    name: String,
    size: usize,
    kind: u8,
    count: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum DataKind {
    Ascii,
    Binary,
    BinaryCompressed,
}

struct Header {
    fields: Vec<Field>,
    width: u32,
    height: u32,
    viewpoint: [f64; 7],
    points: usize,
    data: DataKind,
    /// Byte offset of the data section.
    data_start: usize,
}

/// Where x, y, z live in a point: byte offset within the point (binary layout),
/// value index within the point (ascii layout), field index, and width in bytes (4 or 8).
#[derive(Debug, Clone, Copy)]
struct Coord {
    byte_offset: usize,
    value_index: usize,
    field: usize,
    size: usize,
}

/// Most bytes `DATA binary_compressed` may expand to (256 MiB: 16 M points
/// of x y z rgb, 40× an 848×480 frame). A file claiming more is refused before
/// anything is allocated, so parsing any PCD uses at most about twice this
/// (the expanded data, then the points) plus the file itself.
pub const MAX_DECOMPRESSED_BYTES: usize = 256 << 20;

/// Parses a PCD v0.7 (or v0.6/v.5-style) file from its bytes.
pub fn parse(bytes: &[u8]) -> Result<PointCloud, PcdError> {
    let header = parse_header(bytes)?;
    let coords = locate_xyz(&header.fields)?;
    let point_step: usize = header.fields.iter().map(|f| f.size * f.count).sum();
    let data = &bytes[header.data_start..];
    let points = match header.data {
        DataKind::Ascii => read_ascii(data, &header, &coords)?,
        DataKind::Binary => {
            let needed = checked_len(header.points, point_step)?;
            if data.len() < needed {
                return Err(PcdError::Truncated { what: "binary data", needed, available: data.len() });
            }
            read_interleaved(&data[..needed], header.points, point_step, &coords)
        }
        DataKind::BinaryCompressed => {
            let expected = checked_len(header.points, point_step)?;
            // LZF can legally expand ~88×, so the file size bounds nothing useful: the limit does.
            if expected > MAX_DECOMPRESSED_BYTES {
                return Err(PcdError::DecompressedTooLarge { bytes: expected, limit: MAX_DECOMPRESSED_BYTES });
            }
            let raw = read_compressed(data, expected)?;
            read_planar(&raw, header.points, &header.fields, &coords)
        }
    };
    Ok(PointCloud { width: header.width, height: header.height, viewpoint: header.viewpoint, points })
}

fn checked_len(points: usize, point_step: usize) -> Result<usize, PcdError> {
    points
        .checked_mul(point_step)
        .filter(|&n| n <= isize::MAX as usize)
        .ok_or(PcdError::TooLarge { points: points as u64, point_step })
}

fn parse_header(bytes: &[u8]) -> Result<Header, PcdError> {
    let mut fields: Vec<String> = Vec::new();
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<u8>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let (mut width, mut height, mut points) = (None, None, None);
    let mut viewpoint = IDENTITY_VIEWPOINT;
    let mut pos = 0usize;
    let mut line_no = 0usize;
    loop {
        if pos >= bytes.len() {
            return Err(PcdError::MissingKey("DATA"));
        }
        let end = bytes[pos..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |i| pos + i);
        let raw = &bytes[pos..end];
        pos = (end + 1).min(bytes.len());
        line_no += 1;
        let bad = |detail: String| PcdError::Header { line: line_no, detail };
        let line = std::str::from_utf8(raw).map_err(|_| bad("header is not text".into()))?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_ascii_whitespace();
        let key = words.next().unwrap_or_default();
        let rest: Vec<&str> = words.collect();
        let one_uint = |what: &str| -> Result<usize, PcdError> {
            match rest.as_slice() {
                [v] => v.parse::<usize>().map_err(|_| bad(format!("{what} {v:?} is not a non-negative integer"))),
                _ => Err(bad(format!("{what} needs exactly one value"))),
            }
        };
        match key.to_ascii_uppercase().as_str() {
            "VERSION" => {}
            "FIELDS" | "COLUMNS" => {
                if rest.is_empty() {
                    return Err(bad("FIELDS lists no fields".into()));
                }
                fields = rest.iter().map(|s| s.to_string()).collect();
            }
            "SIZE" => {
                let v = rest
                    .iter()
                    .map(|s| s.parse::<usize>().map_err(|_| bad(format!("SIZE {s:?} is not an integer"))))
                    .collect::<Result<Vec<_>, _>>()?;
                sizes = Some(v);
            }
            "TYPE" => {
                let v = rest
                    .iter()
                    .map(|s| match s.as_bytes() {
                        [c @ (b'F' | b'I' | b'U')] => Ok(*c),
                        _ => Err(bad(format!("TYPE {s:?} is not F, I or U"))),
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                types = Some(v);
            }
            "COUNT" => {
                let v = rest
                    .iter()
                    .map(|s| s.parse::<usize>().map_err(|_| bad(format!("COUNT {s:?} is not an integer"))))
                    .collect::<Result<Vec<_>, _>>()?;
                counts = Some(v);
            }
            "WIDTH" => width = Some(one_uint("WIDTH")?),
            "HEIGHT" => height = Some(one_uint("HEIGHT")?),
            "POINTS" => points = Some(one_uint("POINTS")?),
            "VIEWPOINT" => {
                if rest.len() != 7 {
                    return Err(bad(format!("VIEWPOINT needs 7 values, has {}", rest.len())));
                }
                for (slot, s) in viewpoint.iter_mut().zip(&rest) {
                    *slot = s.parse().map_err(|_| bad(format!("VIEWPOINT value {s:?} is not a number")))?;
                }
            }
            "DATA" => {
                let data = match rest.as_slice() {
                    [k] if k.eq_ignore_ascii_case("ascii") => DataKind::Ascii,
                    [k] if k.eq_ignore_ascii_case("binary") => DataKind::Binary,
                    [k] if k.eq_ignore_ascii_case("binary_compressed") => DataKind::BinaryCompressed,
                    _ => return Err(PcdError::UnsupportedData(rest.join(" "))),
                };
                if fields.is_empty() {
                    return Err(PcdError::MissingKey("FIELDS"));
                }
                let n = fields.len();
                let sizes = sizes.ok_or(PcdError::MissingKey("SIZE"))?;
                let types = types.ok_or(PcdError::MissingKey("TYPE"))?;
                let counts = counts.unwrap_or_else(|| vec![1; n]);
                for (what, len) in [("SIZE", sizes.len()), ("TYPE", types.len()), ("COUNT", counts.len())] {
                    if len != n {
                        return Err(PcdError::Header {
                            line: line_no,
                            detail: format!("{what} has {len} entries but FIELDS has {n}"),
                        });
                    }
                }
                let mut out = Vec::with_capacity(n);
                for i in 0..n {
                    let f = Field { name: fields[i].clone(), size: sizes[i], kind: types[i], count: counts[i] };
                    let ok_size = match f.kind {
                        b'F' => matches!(f.size, 4 | 8),
                        _ => matches!(f.size, 1 | 2 | 4 | 8),
                    };
                    if !ok_size {
                        return Err(PcdError::Field {
                            name: f.name,
                            detail: format!("SIZE {} is not valid for TYPE {}", f.size, f.kind as char),
                        });
                    }
                    if f.count == 0 || f.count > 1 << 20 {
                        return Err(PcdError::Field { name: f.name, detail: format!("COUNT {} is out of range", f.count) });
                    }
                    out.push(f);
                }
                let width = width.ok_or(PcdError::MissingKey("WIDTH"))?;
                let height = height.unwrap_or(1);
                let declared = width.checked_mul(height).ok_or(PcdError::Header {
                    line: line_no,
                    detail: format!("WIDTH {width} × HEIGHT {height} overflows"),
                })?;
                let points = points.unwrap_or(declared);
                if points != declared {
                    return Err(PcdError::Header {
                        line: line_no,
                        detail: format!("POINTS {points} differs from WIDTH {width} × HEIGHT {height}"),
                    });
                }
                let to_u32 = |v: usize, what: &str| {
                    u32::try_from(v).map_err(|_| PcdError::Header { line: line_no, detail: format!("{what} {v} is too large") })
                };
                return Ok(Header {
                    fields: out,
                    width: to_u32(width, "WIDTH")?,
                    height: to_u32(height, "HEIGHT")?,
                    viewpoint,
                    points,
                    data,
                    data_start: pos,
                });
            }
            other => return Err(bad(format!("unknown header key {other:?}"))),
        }
    }
}

fn locate_xyz(fields: &[Field]) -> Result<[Coord; 3], PcdError> {
    let mut out = [None; 3];
    let (mut byte_offset, mut value_index) = (0usize, 0usize);
    for (i, f) in fields.iter().enumerate() {
        if let Some(axis) = ["x", "y", "z"].iter().position(|n| *n == f.name) {
            if f.kind != b'F' || f.count != 1 {
                return Err(PcdError::Field {
                    name: f.name.clone(),
                    detail: format!("coordinates must be TYPE F COUNT 1, found TYPE {} COUNT {}", f.kind as char, f.count),
                });
            }
            if out[axis].is_none() {
                out[axis] = Some(Coord { byte_offset, value_index, field: i, size: f.size });
            }
        }
        byte_offset += f.size * f.count;
        value_index += f.count;
    }
    let get = |axis: usize, name: &'static str| out[axis].ok_or(PcdError::MissingField(name));
    Ok([get(0, "x")?, get(1, "y")?, get(2, "z")?])
}

#[inline]
fn read_float(bytes: &[u8], size: usize) -> f32 {
    if size == 4 {
        f32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]])
    } else {
        let mut b = [0u8; 8];
        b.copy_from_slice(&bytes[..8]);
        f64::from_le_bytes(b) as f32
    }
}

/// `DATA binary`: point after point, fields interleaved. `data` is exactly `points * point_step` long.
fn read_interleaved(data: &[u8], points: usize, point_step: usize, c: &[Coord; 3]) -> Vec<[f32; 3]> {
    let mut out = Vec::with_capacity(points);
    if point_step == 0 {
        return out;
    }
    for p in data.chunks_exact(point_step) {
        out.push([
            read_float(&p[c[0].byte_offset..], c[0].size),
            read_float(&p[c[1].byte_offset..], c[1].size),
            read_float(&p[c[2].byte_offset..], c[2].size),
        ]);
    }
    out
}

/// `DATA binary_compressed` after decompression: each field's values for all points, field after field.
fn read_planar(raw: &[u8], points: usize, fields: &[Field], c: &[Coord; 3]) -> Vec<[f32; 3]> {
    let mut starts = Vec::with_capacity(fields.len());
    let mut at = 0usize;
    for f in fields {
        starts.push(at);
        at += f.size * f.count * points;
    }
    let plane = |k: usize| &raw[starts[c[k].field]..starts[c[k].field] + c[k].size * points];
    let (xs, ys, zs) = (plane(0), plane(1), plane(2));
    let s = [c[0].size, c[1].size, c[2].size];
    (0..points)
        .map(|i| [read_float(&xs[i * s[0]..], s[0]), read_float(&ys[i * s[1]..], s[1]), read_float(&zs[i * s[2]..], s[2])])
        .collect()
}

fn read_compressed(data: &[u8], expected: usize) -> Result<Vec<u8>, PcdError> {
    if data.len() < 8 {
        return Err(PcdError::Truncated { what: "compressed data sizes", needed: 8, available: data.len() });
    }
    let compressed = u32::from_le_bytes([data[0], data[1], data[2], data[3]]) as usize;
    let uncompressed = u32::from_le_bytes([data[4], data[5], data[6], data[7]]) as usize;
    if uncompressed != expected {
        return Err(PcdError::Lzf(format!(
            "uncompressed size {uncompressed} differs from POINTS × point size = {expected}"
        )));
    }
    let body = &data[8..];
    if body.len() < compressed {
        return Err(PcdError::Truncated { what: "compressed data", needed: compressed, available: body.len() });
    }
    if expected == 0 {
        return Ok(Vec::new());
    }
    lzf_decompress(&body[..compressed], expected)
}

/// LZF decompression (the format of liblzf, which PCL uses), bounds-checked.
pub fn lzf_decompress(input: &[u8], out_len: usize) -> Result<Vec<u8>, PcdError> {
    // One LZF back-reference (3 input bytes) yields at most 264 output bytes, so a
    // larger claim is corrupt; checking first keeps garbage from allocating gigabytes.
    if out_len > input.len().saturating_mul(88).saturating_add(32) {
        return Err(PcdError::Lzf(format!("{} compressed bytes cannot expand to {out_len}", input.len())));
    }
    let mut out: Vec<u8> = Vec::with_capacity(out_len);
    let mut ip = 0usize;
    while ip < input.len() {
        let ctrl = input[ip] as usize;
        ip += 1;
        if ctrl < 32 {
            let run = ctrl + 1;
            if ip + run > input.len() {
                return Err(PcdError::Lzf(format!("literal run of {run} bytes at offset {} passes the end", ip - 1)));
            }
            if out.len() + run > out_len {
                return Err(PcdError::Lzf(format!("output exceeds the declared {out_len} bytes")));
            }
            out.extend_from_slice(&input[ip..ip + run]);
            ip += run;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                let extra = *input.get(ip).ok_or_else(|| PcdError::Lzf("back-reference length passes the end".into()))?;
                len += extra as usize;
                ip += 1;
            }
            len += 2;
            let low = *input.get(ip).ok_or_else(|| PcdError::Lzf("back-reference offset passes the end".into()))?;
            ip += 1;
            let back = ((ctrl & 0x1f) << 8) + low as usize + 1;
            if back > out.len() {
                return Err(PcdError::Lzf(format!("back-reference {back} bytes before the start")));
            }
            if out.len() + len > out_len {
                return Err(PcdError::Lzf(format!("output exceeds the declared {out_len} bytes")));
            }
            let from = out.len() - back;
            if back >= len {
                out.extend_from_within(from..from + len);
            } else {
                // Overlapping copy: repeats the last `back` bytes, byte by byte.
                for k in 0..len {
                    let b = out[from + k];
                    out.push(b);
                }
            }
        }
    }
    if out.len() != out_len {
        return Err(PcdError::Lzf(format!("decompressed to {} bytes, header says {out_len}", out.len())));
    }
    Ok(out)
}

fn read_ascii(data: &[u8], h: &Header, c: &[Coord; 3]) -> Result<Vec<[f32; 3]>, PcdError> {
    let text = std::str::from_utf8(data).map_err(|_| PcdError::Ascii { point: 0, detail: "data is not text".into() })?;
    let values_per_point: usize = h.fields.iter().map(|f| f.count).sum();
    let mut out = Vec::with_capacity(h.points.min(text.len() / 2 + 1));
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    for point in 0..h.points {
        let line = lines.next().ok_or(PcdError::Ascii {
            point,
            detail: format!("missing: the header declares {} points, the data has {point}", h.points),
        })?;
        let mut xyz = [0f32; 3];
        let mut n = 0usize;
        for (i, tok) in line.split_ascii_whitespace().enumerate() {
            n += 1;
            for axis in 0..3 {
                if c[axis].value_index == i {
                    xyz[axis] = tok.parse::<f32>().map_err(|_| PcdError::Ascii {
                        point,
                        detail: format!("{} value {tok:?} is not a number", ["x", "y", "z"][axis]),
                    })?;
                }
            }
        }
        if n != values_per_point {
            return Err(PcdError::Ascii { point, detail: format!("has {n} values, the fields need {values_per_point}") });
        }
        out.push(xyz);
    }
    Ok(out)
}

/// Appends a binary PCD (x y z, `F 4`) of `cloud` to `out`; PCL's `loadPCDFile` reads it.
/// Width and height are kept, so an organized cloud stays organized.
pub fn write_pcd_binary(cloud: &PointCloud, out: &mut Vec<u8>) {
    let mut head = String::new();
    let v = &cloud.viewpoint;
    let _ = write!(
        head,
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n\
         WIDTH {}\nHEIGHT {}\nVIEWPOINT {} {} {} {} {} {} {}\nPOINTS {}\nDATA binary\n",
        cloud.width, cloud.height, v[0], v[1], v[2], v[3], v[4], v[5], v[6], cloud.points.len()
    );
    out.reserve(head.len() + cloud.points.len() * 12);
    out.extend_from_slice(head.as_bytes());
    push_xyz(&cloud.points, out);
}

/// Appends a binary little-endian PLY (vertices x y z as float) of `points` to `out`.
pub fn write_ply(points: &[[f32; 3]], out: &mut Vec<u8>) {
    let head = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    );
    out.reserve(head.len() + points.len() * 12);
    out.extend_from_slice(head.as_bytes());
    push_xyz(points, out);
}

fn push_xyz(points: &[[f32; 3]], out: &mut Vec<u8>) {
    for p in points {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            width: 2,
            height: 2,
            viewpoint: IDENTITY_VIEWPOINT,
            points: vec![[1.0, 2.0, 3.0], [f32::NAN, f32::NAN, f32::NAN], [-0.5, 0.25, 4.0], [7.0, 8.0, 9.0]],
        }
    }

    fn same(a: &[[f32; 3]], b: &[[f32; 3]]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(p, q)| p.iter().zip(q).all(|(x, y)| x.to_bits() == y.to_bits()))
    }

    #[test]
    fn binary_round_trip_keeps_shape_and_nan() {
        let c = sample();
        let mut buf = Vec::new();
        write_pcd_binary(&c, &mut buf);
        let back = parse(&buf).unwrap();
        assert_eq!((back.width, back.height), (2, 2));
        assert!(back.is_organized());
        assert!(same(&back.points, &c.points));
    }

    #[test]
    fn ascii_with_extra_fields_and_counts() {
        let text = "VERSION 0.7\nFIELDS rgb x normal y z\nSIZE 4 4 4 8 4\nTYPE U F F F F\nCOUNT 1 1 3 1 1\n\
                    WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n5 1.5 0 0 1 2.5 3.5\n6 nan 1 1 1 nan nan\n";
        let c = parse(text.as_bytes()).unwrap();
        assert_eq!(c.points[0], [1.5, 2.5, 3.5]);
        assert!(c.points[1].iter().all(|v| v.is_nan()));
    }

    #[test]
    fn binary_skips_other_fields_by_size_and_count() {
        // rgba (U4), x (F4), pad (U1 ×3), y (F8), z (F4)
        let mut buf = b"VERSION 0.7\nFIELDS rgba x pad y z\nSIZE 4 4 1 8 4\nTYPE U F U F F\nCOUNT 1 1 3 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n".to_vec();
        buf.extend_from_slice(&0xdeadbeefu32.to_le_bytes());
        buf.extend_from_slice(&1.25f32.to_le_bytes());
        buf.extend_from_slice(&[9, 9, 9]);
        buf.extend_from_slice(&(-2.5f64).to_le_bytes());
        buf.extend_from_slice(&3.75f32.to_le_bytes());
        assert_eq!(parse(&buf).unwrap().points, vec![[1.25, -2.5, 3.75]]);
    }

    /// Compresses with literal runs only (valid LZF), to exercise binary_compressed.
    fn lzf_literals(data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        for chunk in data.chunks(32) {
            out.push((chunk.len() - 1) as u8);
            out.extend_from_slice(chunk);
        }
        out
    }

    #[test]
    fn binary_compressed_planar_layout() {
        let pts = [[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let mut raw = Vec::new();
        for axis in 0..3 {
            for p in &pts {
                raw.extend_from_slice(&p[axis].to_le_bytes());
            }
        }
        for _ in &pts {
            raw.extend_from_slice(&[1, 2, 3, 4]); // rgba plane
        }
        let comp = lzf_literals(&raw);
        let mut buf = b"VERSION 0.7\nFIELDS x y z rgba\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary_compressed\n".to_vec();
        buf.extend_from_slice(&(comp.len() as u32).to_le_bytes());
        buf.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        buf.extend_from_slice(&comp);
        assert_eq!(parse(&buf).unwrap().points, pts.to_vec());
    }

    #[test]
    fn compressed_data_past_the_limit_is_refused_before_allocating() {
        // 32 M points × 12 bytes = 384 MiB claimed by a file of a few hundred bytes.
        let points = 32 << 20;
        let mut buf = format!(
            "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\nHEIGHT 1\nPOINTS {points}\nDATA binary_compressed\n"
        )
        .into_bytes();
        buf.extend_from_slice(&100u32.to_le_bytes());
        buf.extend_from_slice(&((points * 12) as u32).to_le_bytes());
        buf.extend_from_slice(&[0u8; 100]);
        let e = parse(&buf).unwrap_err();
        assert_eq!(e, PcdError::DecompressedTooLarge { bytes: points * 12, limit: MAX_DECOMPRESSED_BYTES });
        assert!(e.to_string().contains("limit"), "{e}");
    }

    #[test]
    fn lzf_back_references_overlap() {
        // "ab" literal, then a back-reference of length 6 at distance 2 → "abababab".
        let input = [1u8, b'a', b'b', (4 << 5) as u8, 1];
        assert_eq!(lzf_decompress(&input, 8).unwrap(), b"abababab");
        assert!(lzf_decompress(&[(1 << 5) as u8, 0], 3).is_err(), "reference before start");
    }

    #[test]
    fn errors_name_the_problem() {
        let e = parse(b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nPOINTS 1\nDATA binary\n").unwrap_err();
        assert_eq!(e, PcdError::MissingField("z"));
        let e = parse(b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nDATA binary\n\0\0").unwrap_err();
        assert!(matches!(e, PcdError::Truncated { needed: 24, available: 2, .. }), "{e}");
        let e = parse(b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nDATA lz4\n").unwrap_err();
        assert!(matches!(e, PcdError::UnsupportedData(_)));
        let e = parse(b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nWIDTH 1\nDATA binary\n").unwrap_err();
        assert!(e.to_string().contains("SIZE 3"), "{e}");
        let e = parse(b"").unwrap_err();
        assert_eq!(e, PcdError::MissingKey("DATA"));
    }

    #[test]
    fn ply_header_and_size() {
        let mut buf = Vec::new();
        write_ply(&[[1.0, 2.0, 3.0]], &mut buf);
        let text = String::from_utf8_lossy(&buf);
        assert!(text.starts_with("ply\nformat binary_little_endian 1.0\nelement vertex 1\n"));
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert_eq!(buf.len() - end, 12);
        assert_eq!(&buf[end..end + 4], &1.0f32.to_le_bytes());
    }
}
