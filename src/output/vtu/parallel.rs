//! Parallel frames (`.pvtu`): one small index file per output time naming one `.vtu` piece per
//! MPI rank (issue 17), as ParaView's `PUnstructuredGrid` reader expects. The index declares
//! the point arrays once (`PPoints`, `PPointData`); each piece is an ordinary frame written by
//! [`super::VtuWriter`] with the rank's own particles. [`read_pvtu`] reads the pieces back as one
//! frame, in piece order; [`read_frame`] reads either kind by its extension.

use super::reader::{read_vtu, FieldData, VtuData};
use super::writer::{FieldValues, PointField};
use crate::output::{write_atomic, xml_escape};
use quick_xml::events::Event;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

fn bad_data(path: &Path, msg: impl std::fmt::Display) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidData,
        format!("{}: {msg}", path.display()),
    )
}

/// Writes the `.pvtu` index `path` over the pieces `sources` (paths relative to `path`'s
/// folder), declaring the arrays of `fields` (their names, types and components; the values are
/// the pieces'). Atomic, like every frame: a temporary file, then a rename.
pub fn write_pvtu(path: &Path, sources: &[String], fields: &[PointField]) -> io::Result<()> {
    if sources.is_empty() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "{}: a parallel frame needs at least one piece",
                path.display()
            ),
        ));
    }
    write_atomic(path, |w| {
        writeln!(w, r#"<?xml version="1.0"?>"#)?;
        writeln!(
            w,
            r#"<VTKFile type="PUnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">"#
        )?;
        writeln!(w, r#"  <PUnstructuredGrid GhostLevel="0">"#)?;
        writeln!(w, "    <PPointData>")?;
        for f in fields {
            let ty = match f.values {
                FieldValues::F64(_) => "Float64",
                FieldValues::I32(_) => "Int32",
            };
            write!(
                w,
                r#"      <PDataArray type="{ty}" Name="{}""#,
                xml_escape(f.name)
            )?;
            if f.components != 1 {
                write!(w, r#" NumberOfComponents="{}""#, f.components)?;
            }
            writeln!(w, "/>")?;
        }
        writeln!(w, "    </PPointData>")?;
        writeln!(w, "    <PPoints>")?;
        writeln!(
            w,
            r#"      <PDataArray type="Float64" NumberOfComponents="3"/>"#
        )?;
        writeln!(w, "    </PPoints>")?;
        for s in sources {
            writeln!(w, r#"    <Piece Source="{}"/>"#, xml_escape(s))?;
        }
        writeln!(w, "  </PUnstructuredGrid>")?;
        writeln!(w, "</VTKFile>")
    })
}

/// A `.pvtu` index: its pieces, resolved against its folder, and the point arrays it declares
/// (name, components).
struct Index {
    sources: Vec<PathBuf>,
    arrays: Vec<(String, usize)>,
}

fn read_index(path: &Path) -> io::Result<Index> {
    let xml = std::fs::read_to_string(path)?;
    let mut reader = quick_xml::Reader::from_str(&xml);
    reader.config_mut().trim_text(true);
    let folder = path.parent().unwrap_or(Path::new("."));
    let (mut sources, mut arrays) = (Vec::new(), Vec::new());
    let (mut root, mut in_point_data) = (false, false);
    loop {
        let event = reader
            .read_event()
            .map_err(|e| bad_data(path, format!("XML error: {e}")))?;
        match &event {
            Event::Eof => break,
            Event::Start(e) | Event::Empty(e) => {
                let attr = |name: &str| -> io::Result<Option<String>> {
                    match e
                        .try_get_attribute(name)
                        .map_err(|err| bad_data(path, format!("attribute {name}: {err}")))?
                    {
                        Some(a) => Ok(Some(
                            a.unescape_value()
                                .map_err(|err| bad_data(path, format!("attribute {name}: {err}")))?
                                .into_owned(),
                        )),
                        None => Ok(None),
                    }
                };
                match e.name().as_ref() {
                    b"VTKFile" => {
                        if attr("type")?.as_deref() != Some("PUnstructuredGrid") {
                            return Err(bad_data(path, "not a PUnstructuredGrid (.pvtu) file"));
                        }
                        root = true;
                    }
                    b"PPointData" => in_point_data = matches!(event, Event::Start(_)),
                    b"PDataArray" if in_point_data => {
                        let name = attr("Name")?
                            .ok_or_else(|| bad_data(path, "a PPointData array has no Name"))?;
                        let components = match attr("NumberOfComponents")? {
                            Some(c) => c.parse().map_err(|_| {
                                bad_data(path, format!("array {name}: NumberOfComponents {c}"))
                            })?,
                            None => 1,
                        };
                        arrays.push((name, components));
                    }
                    b"Piece" => {
                        let source = attr("Source")?
                            .ok_or_else(|| bad_data(path, "a Piece has no Source"))?;
                        sources.push(folder.join(source));
                    }
                    _ => {}
                }
            }
            Event::End(e) if e.name().as_ref() == b"PPointData" => in_point_data = false,
            _ => {}
        }
    }
    if !root {
        return Err(bad_data(path, "no VTKFile element"));
    }
    if sources.is_empty() {
        return Err(bad_data(path, "names no Piece"));
    }
    Ok(Index { sources, arrays })
}

/// Reads a `.pvtu` frame: its pieces' points, cells and point arrays joined in piece order
/// (cell connectivity renumbered to the joined points). Every piece must hold each array the
/// index declares, with the declared components; a missing or unreadable piece is an error
/// that names it.
pub fn read_pvtu(path: &Path) -> io::Result<VtuData> {
    let Index { sources, arrays } = read_index(path)?;
    let mut joined = VtuData::default();
    for (n, source) in sources.iter().enumerate() {
        let piece = read_vtu(source).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!("{}: piece {n} ({}): {e}", path.display(), source.display()),
            )
        })?;
        let base = joined.points.len() as i64;
        let cell_base = joined.connectivity.len() as i64;
        joined.points.extend_from_slice(&piece.points);
        joined
            .connectivity
            .extend(piece.connectivity.iter().map(|c| c + base));
        joined
            .offsets
            .extend(piece.offsets.iter().map(|o| o + cell_base));
        joined.types.extend_from_slice(&piece.types);
        for (name, components) in &arrays {
            let field = piece.field(name).ok_or_else(|| {
                bad_data(
                    path,
                    format!("piece {n} ({}) has no array {name}", source.display()),
                )
            })?;
            if field.components != *components {
                return Err(bad_data(
                    path,
                    format!(
                        "array {name}: piece {n} has {} components, the index declares {components}",
                        field.components
                    ),
                ));
            }
            match joined.fields.iter_mut().find(|f| &f.name == name) {
                None => joined.fields.push(field.clone()),
                Some(into) => match (&mut into.values, &field.values) {
                    (FieldData::F64(a), FieldData::F64(b)) => a.extend_from_slice(b),
                    (FieldData::I32(a), FieldData::I32(b)) => a.extend_from_slice(b),
                    _ => {
                        return Err(bad_data(
                            path,
                            format!("array {name}: piece {n} has another value type"),
                        ))
                    }
                },
            }
        }
    }
    Ok(joined)
}

/// Reads a frame, `.pvtu` (the pieces joined, [`read_pvtu`]) or `.vtu` ([`read_vtu`]).
pub fn read_frame(path: &Path) -> io::Result<VtuData> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("pvtu") => read_pvtu(path),
        _ => read_vtu(path),
    }
}
