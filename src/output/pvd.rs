//! The `.pvd` collection that lets ParaView open all frames of a run as one time series.

use super::{write_atomic, xml_escape};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// Keeps a `.pvd` collection up to date: the whole file is rewritten atomically after each
/// frame, so it is valid at every moment of the run.
#[derive(Debug)]
pub struct PvdWriter {
    path: PathBuf,
    entries: Vec<(f64, String)>,
}

impl PvdWriter {
    /// Starts a collection at `path` and writes it, still empty, at once.
    pub fn new(path: impl Into<PathBuf>) -> io::Result<Self> {
        let writer = PvdWriter {
            path: path.into(),
            entries: Vec::new(),
        };
        writer.rewrite()?;
        Ok(writer)
    }

    /// Reopens the collection at `path` for a resumed run, reading only: keeps the frames at
    /// times `<= until` (each time once) and returns the frames it dropped. A missing file
    /// starts an empty collection. [`PvdWriter::save`] writes the kept list.
    pub fn resume(path: impl Into<PathBuf>, until: f64) -> io::Result<(Self, Vec<(f64, String)>)> {
        let path = path.into();
        let entries = if path.exists() {
            read_pvd(&path)?
        } else {
            vec![]
        };
        let (mut kept, dropped): (Vec<_>, Vec<_>) =
            entries.into_iter().partition(|(t, _)| *t <= until);
        kept.dedup_by(|b, a| a.0 == b.0);
        let writer = PvdWriter {
            path,
            entries: kept,
        };
        Ok((writer, dropped))
    }

    /// Rewrites the file with the current entries.
    pub fn save(&self) -> io::Result<()> {
        self.rewrite()
    }

    /// Adds the frame `relative_file` (relative to the `.pvd`'s folder, `/`-separated) at
    /// `time`, then rewrites the collection. A non-finite time is an `InvalidInput` error.
    pub fn add(&mut self, time: f64, relative_file: &str) -> io::Result<()> {
        if !time.is_finite() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("frame {relative_file}: time {time} is not finite"),
            ));
        }
        if relative_file.is_empty() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "frame with an empty file name",
            ));
        }
        self.entries.push((time, relative_file.to_string()));
        if let Err(e) = self.rewrite() {
            self.entries.pop();
            return Err(e);
        }
        Ok(())
    }

    /// The collection's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Frames added so far, as `(time, file)`.
    pub fn entries(&self) -> &[(f64, String)] {
        &self.entries
    }

    fn rewrite(&self) -> io::Result<()> {
        write_atomic(&self.path, |w| {
            writeln!(w, r#"<?xml version="1.0"?>"#)?;
            writeln!(
                w,
                r#"<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">"#
            )?;
            writeln!(w, "  <Collection>")?;
            for (time, file) in &self.entries {
                // `{:?}` is the shortest text that parses back to the same f64.
                writeln!(
                    w,
                    r#"    <DataSet timestep="{time:?}" group="" part="0" file="{}"/>"#,
                    xml_escape(file)
                )?;
            }
            writeln!(w, "  </Collection>")?;
            writeln!(w, "</VTKFile>")
        })
    }
}

/// The `(timestep, file)` of every `DataSet` of a `.pvd` collection, in file order.
pub fn read_pvd(path: &Path) -> io::Result<Vec<(f64, String)>> {
    use quick_xml::events::Event;
    let bad = |why: String| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!("{}: {why}", path.display()),
        )
    };
    let text = std::fs::read_to_string(path)?;
    let mut reader = quick_xml::Reader::from_str(&text);
    let mut entries = vec![];
    let mut closed = false;
    loop {
        match reader.read_event() {
            Ok(Event::Empty(e)) | Ok(Event::Start(e)) if e.name().as_ref() == b"DataSet" => {
                let (mut time, mut file) = (None, None);
                for a in e.attributes() {
                    let a = a.map_err(|e| bad(e.to_string()))?;
                    let v = a
                        .unescape_value()
                        .map_err(|e| bad(e.to_string()))?
                        .into_owned();
                    match a.key.as_ref() {
                        b"timestep" => {
                            time = Some(
                                v.parse::<f64>()
                                    .map_err(|_| bad(format!("bad timestep `{v}`")))?,
                            )
                        }
                        b"file" => file = Some(v),
                        _ => {}
                    }
                }
                match (time, file) {
                    (Some(t), Some(f)) => entries.push((t, f)),
                    _ => return Err(bad("a DataSet without timestep or file".into())),
                }
            }
            Ok(Event::End(e)) if e.name().as_ref() == b"VTKFile" => closed = true,
            Ok(Event::Eof) => break,
            Ok(_) => {}
            Err(e) => return Err(bad(e.to_string())),
        }
    }
    if !closed {
        return Err(bad("the collection is not closed (no </VTKFile>)".into()));
    }
    Ok(entries)
}
