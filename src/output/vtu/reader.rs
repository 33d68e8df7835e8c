//! The `.vtu` reader.

use base64::engine::general_purpose::STANDARD as B64;
use base64::Engine as _;
use quick_xml::events::{BytesStart, Event};
use std::io;
use std::path::Path;

/// Owned values of a field read back by [`read_vtu`].
#[derive(Clone, Debug, PartialEq)]
pub enum FieldData {
    /// From `Float64` or `Float32` arrays.
    F64(Vec<f64>),
    /// From integer arrays whose values fit `i32`.
    I32(Vec<i32>),
}

/// A point-data field read back by [`read_vtu`].
#[derive(Clone, Debug, PartialEq)]
pub struct VtuField {
    /// Array name.
    pub name: String,
    /// Values per point.
    pub components: usize,
    /// `components * points.len()` values.
    pub values: FieldData,
}

/// The content of one `.vtu` piece.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VtuData {
    /// Point coordinates.
    pub points: Vec<[f64; 3]>,
    /// Cell connectivity (point indices).
    pub connectivity: Vec<i64>,
    /// End offset of each cell in `connectivity`.
    pub offsets: Vec<i64>,
    /// VTK cell type of each cell.
    pub types: Vec<u8>,
    /// Point-data fields in file order.
    pub fields: Vec<VtuField>,
}

impl VtuData {
    /// The point field called `name`, if any.
    pub fn field(&self, name: &str) -> Option<&VtuField> {
        self.fields.iter().find(|f| f.name == name)
    }
}

fn bad_data(path: &Path, msg: impl std::fmt::Display) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidData,
        format!("{}: {msg}", path.display()),
    )
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Section {
    None,
    Points,
    Cells,
    PointData,
    Other,
}

struct ArrayHead {
    ty: String,
    name: String,
    components: usize,
    format: String,
}

/// Numbers decoded from an array, floats or integers.
enum Decoded {
    Float(Vec<f64>),
    Int(Vec<i64>),
}

/// Reads a single-piece `.vtu` file: points, cells and point data.
///
/// Reads uncompressed `binary` (UInt32 or UInt64 header) and `ascii` arrays in little-endian
/// files; fails with [`io::ErrorKind::InvalidData`] on anything else or inconsistent sizes.
pub fn read_vtu(path: &Path) -> io::Result<VtuData> {
    let xml = std::fs::read_to_string(path)?;
    let mut reader = quick_xml::Reader::from_str(&xml);
    reader.config_mut().trim_text(true);

    let mut header_bytes = 4usize;
    let mut compressed = false;
    let mut seen_root = false;
    let mut n_points: Option<usize> = None;
    let mut n_cells = 0usize;
    let mut section = Section::None;
    let mut current: Option<ArrayHead> = None;
    let mut text = String::new();
    // Elements open inside the current DataArray (VTK nests InformationKey there).
    let mut nested = 0usize;
    let mut data = VtuData::default();
    let mut have_points = false;

    loop {
        let event = reader
            .read_event()
            .map_err(|e| bad_data(path, format!("XML error: {e}")))?;
        if matches!(event, Event::Eof) {
            if current.is_some() {
                return Err(bad_data(path, "unterminated DataArray"));
            }
            break;
        }
        let (start, empty) = match &event {
            Event::Start(s) => (Some(s), false),
            Event::Empty(s) => (Some(s), true),
            _ => (None, false),
        };
        if let Some(s) = start {
            if current.is_some() {
                nested += usize::from(!empty);
                continue;
            }
            let attrs = attributes(path, s)?;
            let get = |k: &str| attrs.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str());
            match s.name().as_ref() {
                b"VTKFile" => {
                    seen_root = true;
                    if get("type") != Some("UnstructuredGrid") {
                        return Err(bad_data(path, "not a VTK UnstructuredGrid file"));
                    }
                    if get("byte_order").is_some_and(|b| b != "LittleEndian") {
                        return Err(bad_data(path, "only LittleEndian data is supported"));
                    }
                    // Compression applies to binary arrays only; ascii ones may still be read.
                    compressed = get("compressor").is_some_and(|c| !c.is_empty());
                    header_bytes = match get("header_type").unwrap_or("UInt32") {
                        "UInt32" => 4,
                        "UInt64" => 8,
                        other => return Err(bad_data(path, format!("header_type {other}"))),
                    };
                }
                b"Piece" => {
                    if n_points.is_some() {
                        return Err(bad_data(path, "more than one Piece is not supported"));
                    }
                    let count = |k: &str| -> io::Result<usize> {
                        get(k)
                            .and_then(|v| v.trim().parse().ok())
                            .ok_or_else(|| bad_data(path, format!("Piece lacks a valid {k}")))
                    };
                    n_points = Some(count("NumberOfPoints")?);
                    n_cells = count("NumberOfCells")?;
                }
                b"Points" => section = Section::Points,
                b"Cells" => section = Section::Cells,
                b"PointData" => section = Section::PointData,
                b"CellData" | b"FieldData" => section = Section::Other,
                b"AppendedData" => {
                    return Err(bad_data(path, "appended data is not supported"));
                }
                b"DataArray" => {
                    let components = match get("NumberOfComponents") {
                        None => 1,
                        Some(v) => v
                            .trim()
                            .parse()
                            .ok()
                            .filter(|&c: &usize| c > 0)
                            .ok_or_else(|| {
                                bad_data(path, format!("bad NumberOfComponents \"{v}\""))
                            })?,
                    };
                    current = Some(ArrayHead {
                        ty: get("type").unwrap_or("").to_string(),
                        name: get("Name").unwrap_or("").to_string(),
                        components,
                        format: get("format").unwrap_or("ascii").to_string(),
                    });
                    text.clear();
                    nested = 0;
                }
                _ => {}
            }
            if !empty {
                continue;
            }
        }
        let end_name = match &event {
            Event::End(e) => Some(e.name().as_ref().to_vec()),
            Event::Empty(e) => Some(e.name().as_ref().to_vec()),
            _ => None,
        };
        if nested > 0 {
            if matches!(event, Event::End(_)) {
                nested -= 1;
            }
            continue;
        }
        match &event {
            Event::Text(t) if current.is_some() => {
                text.push_str(std::str::from_utf8(t).map_err(|e| bad_data(path, e))?);
            }
            Event::CData(t) if current.is_some() => {
                text.push_str(std::str::from_utf8(t).map_err(|e| bad_data(path, e))?);
            }
            _ => {}
        }
        match end_name.as_deref() {
            Some(b"DataArray") => {
                let Some(head) = current.take() else { continue };
                let n = n_points.ok_or_else(|| bad_data(path, "DataArray outside a Piece"))?;
                if compressed && head.format == "binary" {
                    return Err(bad_data(path, "compressed data is not supported"));
                }
                let values = decode_array(path, &head, &text, header_bytes)?;
                match section {
                    Section::Points => {
                        let Decoded::Float(v) = values else {
                            return Err(bad_data(path, "points are not floating-point"));
                        };
                        if head.components != 3 || v.len() != 3 * n {
                            return Err(bad_data(path, "points array has the wrong size"));
                        }
                        data.points = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                        have_points = true;
                    }
                    Section::Cells => {
                        let Decoded::Int(v) = values else {
                            return Err(bad_data(path, "cell arrays must be integers"));
                        };
                        match head.name.as_str() {
                            "connectivity" => data.connectivity = v,
                            "offsets" => data.offsets = v,
                            "types" => {
                                data.types = v
                                    .into_iter()
                                    .map(u8::try_from)
                                    .collect::<Result<_, _>>()
                                    .map_err(|_| bad_data(path, "cell type out of range"))?
                            }
                            _ => {}
                        }
                    }
                    Section::PointData => {
                        if values_len(&values) != head.components * n {
                            return Err(bad_data(
                                path,
                                format!("point field '{}' has the wrong size", head.name),
                            ));
                        }
                        let values = match values {
                            Decoded::Float(v) => FieldData::F64(v),
                            Decoded::Int(v) => FieldData::I32(
                                v.into_iter()
                                    .map(i32::try_from)
                                    .collect::<Result<_, _>>()
                                    .map_err(|_| {
                                        bad_data(
                                            path,
                                            format!("field '{}' exceeds Int32", head.name),
                                        )
                                    })?,
                            ),
                        };
                        data.fields.push(VtuField {
                            name: head.name,
                            components: head.components,
                            values,
                        });
                    }
                    Section::None | Section::Other => {}
                }
            }
            Some(b"Points" | b"Cells" | b"PointData" | b"CellData" | b"FieldData") => {
                section = Section::None
            }
            _ => {}
        }
    }

    if !seen_root {
        return Err(bad_data(path, "no VTKFile element"));
    }
    let n = n_points.ok_or_else(|| bad_data(path, "no Piece element"))?;
    if !have_points && n > 0 {
        return Err(bad_data(path, "no Points array"));
    }
    if data.types.len() != n_cells || data.offsets.len() != n_cells {
        return Err(bad_data(path, "cell arrays do not match NumberOfCells"));
    }
    Ok(data)
}

fn values_len(v: &Decoded) -> usize {
    match v {
        Decoded::Float(v) => v.len(),
        Decoded::Int(v) => v.len(),
    }
}

fn attributes(path: &Path, s: &BytesStart) -> io::Result<Vec<(String, String)>> {
    s.attributes()
        .map(|a| {
            let a = a.map_err(|e| bad_data(path, format!("XML attribute: {e}")))?;
            let key = String::from_utf8_lossy(a.key.as_ref()).into_owned();
            let value = a
                .unescape_value()
                .map_err(|e| bad_data(path, format!("XML attribute: {e}")))?;
            Ok((key, value.into_owned()))
        })
        .collect()
}

fn decode_array(
    path: &Path,
    head: &ArrayHead,
    text: &str,
    header_bytes: usize,
) -> io::Result<Decoded> {
    let (size, is_float) = match head.ty.as_str() {
        "Float64" => (8, true),
        "Float32" => (4, true),
        "Int8" | "UInt8" => (1, false),
        "Int16" | "UInt16" => (2, false),
        "Int32" | "UInt32" => (4, false),
        "Int64" | "UInt64" => (8, false),
        other => {
            return Err(bad_data(
                path,
                format!("array '{}' has unsupported type \"{other}\"", head.name),
            ))
        }
    };
    match head.format.as_str() {
        "ascii" => {
            let tokens = text.split_ascii_whitespace();
            let parse_err = |t: &str| bad_data(path, format!("bad number \"{t}\""));
            if is_float {
                tokens
                    .map(|t| t.parse().map_err(|_| parse_err(t)))
                    .collect::<io::Result<_>>()
                    .map(Decoded::Float)
            } else {
                tokens
                    .map(|t| t.parse().map_err(|_| parse_err(t)))
                    .collect::<io::Result<_>>()
                    .map(Decoded::Int)
            }
        }
        "binary" => {
            let bytes = decode_binary(text, header_bytes)
                .ok_or_else(|| bad_data(path, format!("array '{}': bad base64", head.name)))?;
            if bytes.len() % size != 0 {
                return Err(bad_data(
                    path,
                    format!("array '{}': byte count not a multiple of {size}", head.name),
                ));
            }
            let chunks = bytes.chunks_exact(size);
            let arr = |c: &[u8]| -> [u8; 8] {
                let mut a = [0u8; 8];
                a[..c.len()].copy_from_slice(c);
                a
            };
            Ok(match head.ty.as_str() {
                "Float64" => Decoded::Float(chunks.map(|c| f64::from_le_bytes(arr(c))).collect()),
                "Float32" => Decoded::Float(
                    chunks
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                        .collect(),
                ),
                "Int8" => Decoded::Int(chunks.map(|c| c[0] as i8 as i64).collect()),
                "UInt8" => Decoded::Int(chunks.map(|c| c[0] as i64).collect()),
                "Int16" => Decoded::Int(
                    chunks
                        .map(|c| i16::from_le_bytes([c[0], c[1]]) as i64)
                        .collect(),
                ),
                "UInt16" => Decoded::Int(
                    chunks
                        .map(|c| u16::from_le_bytes([c[0], c[1]]) as i64)
                        .collect(),
                ),
                "Int32" => Decoded::Int(
                    chunks
                        .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
                        .collect(),
                ),
                "UInt32" => Decoded::Int(
                    chunks
                        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
                        .collect(),
                ),
                "Int64" => Decoded::Int(chunks.map(|c| i64::from_le_bytes(arr(c))).collect()),
                _ => Decoded::Int(
                    chunks
                        .map(|c| i64::try_from(u64::from_le_bytes(arr(c))))
                        .collect::<Result<_, _>>()
                        .map_err(|_| {
                            bad_data(path, format!("array '{}' exceeds Int64", head.name))
                        })?,
                ),
            })
        }
        other => Err(bad_data(
            path,
            format!("array '{}': format \"{other}\" not supported", head.name),
        )),
    }
}

/// Decodes an uncompressed binary array: header and data either as one base64 stream or as
/// two (header encoded on its own). Returns the data bytes the header counts.
fn decode_binary(text: &str, header_bytes: usize) -> Option<Vec<u8>> {
    let clean: Vec<u8> = text.bytes().filter(|b| !b.is_ascii_whitespace()).collect();
    let read_count = |h: &[u8]| -> Option<usize> {
        let mut a = [0u8; 8];
        a[..header_bytes].copy_from_slice(h.get(..header_bytes)?);
        usize::try_from(u64::from_le_bytes(a)).ok()
    };
    if let Ok(all) = B64.decode(&clean) {
        let count = read_count(&all)?;
        let data = all.get(header_bytes..)?;
        if data.len() >= count {
            return Some(data[..count].to_vec());
        }
    }
    let header_chars = header_bytes.div_ceil(3) * 4;
    let header = B64.decode(clean.get(..header_chars)?).ok()?;
    let count = read_count(&header)?;
    let data = B64.decode(clean.get(header_chars..)?).ok()?;
    (data.len() >= count).then(|| data[..count].to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_separately_encoded_header() {
        let data: Vec<u8> = (1u8..=10).collect();
        let text = format!("{}{}", B64.encode(10u32.to_le_bytes()), B64.encode(&data));
        assert_eq!(decode_binary(&text, 4).unwrap(), data);
        let joined = [&10u64.to_le_bytes()[..], &data].concat();
        assert_eq!(decode_binary(&B64.encode(joined), 8).unwrap(), data);
        assert!(decode_binary("!!!!", 8).is_none());
    }
}
