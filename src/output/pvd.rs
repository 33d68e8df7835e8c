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
