//! The `.vtu` writer.

use crate::output::{write_atomic, xml_escape};
use base64::engine::general_purpose::STANDARD as B64;
use base64::Engine as _;
use std::collections::HashSet;
use std::io::{self, Write};
use std::path::Path;

/// VTK cell type of a single point.
pub const VTK_VERTEX: u8 = 1;

/// Values of one point-data field, `components` values per point, point after point.
#[derive(Clone, Copy, Debug)]
pub enum FieldValues<'a> {
    /// Written as VTK `Float64`.
    F64(&'a [f64]),
    /// Written as VTK `Int32`.
    I32(&'a [i32]),
}

impl FieldValues<'_> {
    fn len(&self) -> usize {
        match self {
            FieldValues::F64(v) => v.len(),
            FieldValues::I32(v) => v.len(),
        }
    }
}

/// A named point-data array (a scalar for `components == 1`, a vector for 3).
#[derive(Clone, Copy, Debug)]
pub struct PointField<'a> {
    /// Array name shown in ParaView.
    pub name: &'a str,
    /// Values per point.
    pub components: usize,
    /// `components * points.len()` values.
    pub values: FieldValues<'a>,
}

impl<'a> PointField<'a> {
    /// A `Float64` field.
    pub fn f64(name: &'a str, components: usize, values: &'a [f64]) -> Self {
        PointField {
            name,
            components,
            values: FieldValues::F64(values),
        }
    }

    /// An `Int32` field.
    pub fn i32(name: &'a str, components: usize, values: &'a [i32]) -> Self {
        PointField {
            name,
            components,
            values: FieldValues::I32(values),
        }
    }
}

/// Writes `.vtu` frames, reusing its encoding buffers from one frame to the next.
#[derive(Default, Debug)]
pub struct VtuWriter {
    raw: Vec<u8>,
    text: String,
}

/// Writes one frame with a fresh [`VtuWriter`]; keep a writer to reuse buffers instead.
pub fn write_vtu(path: &Path, points: &[[f64; 3]], fields: &[PointField]) -> io::Result<()> {
    VtuWriter::new().write(path, points, fields)
}

fn invalid_input(msg: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, msg)
}

fn validate(n_points: usize, fields: &[PointField]) -> io::Result<()> {
    let mut names = HashSet::with_capacity(fields.len());
    for f in fields {
        if f.name.is_empty() {
            return Err(invalid_input("point field with an empty name".into()));
        }
        if !names.insert(f.name) {
            return Err(invalid_input(format!(
                "point field '{}' given more than once",
                f.name
            )));
        }
        if f.components == 0 {
            return Err(invalid_input(format!(
                "point field '{}' has 0 components",
                f.name
            )));
        }
        let expected = f.components.checked_mul(n_points);
        if expected != Some(f.values.len()) {
            return Err(invalid_input(format!(
                "point field '{}' has {} values, expected {} components x {} points",
                f.name,
                f.values.len(),
                f.components,
                n_points
            )));
        }
    }
    Ok(())
}

impl VtuWriter {
    /// A writer with empty buffers.
    pub fn new() -> Self {
        Self::default()
    }

    /// Writes `points` and `fields` to `path` atomically (temporary file, then rename).
    ///
    /// Fails with [`io::ErrorKind::InvalidInput`], before touching the disk, if a field has an
    /// empty or repeated name, 0 components, or not `components * points.len()` values.
    pub fn write(
        &mut self,
        path: &Path,
        points: &[[f64; 3]],
        fields: &[PointField],
    ) -> io::Result<()> {
        validate(points.len(), fields)?;
        let n = points.len();
        let (raw, text) = (&mut self.raw, &mut self.text);
        write_atomic(path, |w| {
            writeln!(w, r#"<?xml version="1.0"?>"#)?;
            writeln!(
                w,
                r#"<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">"#
            )?;
            writeln!(w, "  <UnstructuredGrid>")?;
            writeln!(w, r#"    <Piece NumberOfPoints="{n}" NumberOfCells="{n}">"#)?;

            writeln!(w, "      <Points>")?;
            begin_raw(raw, n * 3 * 8);
            for p in points {
                for c in p {
                    raw.extend_from_slice(&c.to_le_bytes());
                }
            }
            write_array(w, raw, text, "Float64", None, 3)?;
            writeln!(w, "      </Points>")?;

            writeln!(w, "      <Cells>")?;
            begin_raw(raw, n * 8);
            for i in 0..n as i64 {
                raw.extend_from_slice(&i.to_le_bytes());
            }
            write_array(w, raw, text, "Int64", Some("connectivity"), 1)?;
            begin_raw(raw, n * 8);
            for i in 1..=n as i64 {
                raw.extend_from_slice(&i.to_le_bytes());
            }
            write_array(w, raw, text, "Int64", Some("offsets"), 1)?;
            begin_raw(raw, n);
            raw.resize(raw.len() + n, VTK_VERTEX);
            write_array(w, raw, text, "UInt8", Some("types"), 1)?;
            writeln!(w, "      </Cells>")?;

            writeln!(w, "      <PointData>")?;
            for f in fields {
                let ty = match f.values {
                    FieldValues::F64(v) => {
                        begin_raw(raw, v.len() * 8);
                        for x in v {
                            raw.extend_from_slice(&x.to_le_bytes());
                        }
                        "Float64"
                    }
                    FieldValues::I32(v) => {
                        begin_raw(raw, v.len() * 4);
                        for x in v {
                            raw.extend_from_slice(&x.to_le_bytes());
                        }
                        "Int32"
                    }
                };
                write_array(w, raw, text, ty, Some(f.name), f.components)?;
            }
            writeln!(w, "      </PointData>")?;
            writeln!(w, "    </Piece>")?;
            writeln!(w, "  </UnstructuredGrid>")?;
            writeln!(w, "</VTKFile>")
        })
    }
}

/// Clears `raw` and writes the `UInt64` byte-count header for `data_bytes` of data.
fn begin_raw(raw: &mut Vec<u8>, data_bytes: usize) {
    raw.clear();
    raw.reserve(8 + data_bytes);
    raw.extend_from_slice(&(data_bytes as u64).to_le_bytes());
}

/// Writes one `DataArray` element whose header and data are in `raw`.
fn write_array(
    w: &mut impl Write,
    raw: &[u8],
    text: &mut String,
    ty: &str,
    name: Option<&str>,
    components: usize,
) -> io::Result<()> {
    text.clear();
    B64.encode_string(raw, text);
    write!(w, r#"        <DataArray type="{ty}""#)?;
    if let Some(name) = name {
        write!(w, r#" Name="{}""#, xml_escape(name))?;
    }
    if components != 1 {
        write!(w, r#" NumberOfComponents="{components}""#)?;
    }
    writeln!(w, r#" format="binary">"#)?;
    w.write_all(text.as_bytes())?;
    writeln!(w, "\n        </DataArray>")
}
