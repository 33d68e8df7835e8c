//! Output: ParaView frames, run timings and plots.
//!
//! * [`vtu`]: one VTK XML UnstructuredGrid (`.vtu`) file per frame, particles as vertex cells,
//!   binary base64 data; [`read_vtu`] reads such files back.
//! * [`pvd`]: the `.pvd` collection that indexes frames by time for ParaView.
//! * [`timing`]: a hierarchical timing tree (`"step/assembly/viscosity"` paths) and its report.
//! * [`plot`]: line charts and heat maps, PNG or SVG.
//! * [`run_plot`]: the summary figure of a run folder (`mphflow plot`).
//! * [`checkpoint`]: checkpoint files (`checkpoint_*.mphck`) of a run folder.
//! * [`run_folder`]: a run folder belongs to one run (refusals, the folder lock).
//!
//! Every file is written to a temporary file in the target's folder and renamed over the
//! target, so a killed run never leaves a half-written file behind.

pub mod checkpoint;
pub mod plot;
pub mod pvd;
pub mod run_folder;
pub mod run_plot;
pub mod timing;
pub mod vtu;

pub use plot::{plot_series, write_charts, write_heatmap, Chart, HeatMap, Series, SeriesStyle};
pub use pvd::{read_pvd, PvdWriter};
pub use run_plot::{plot_energy, plot_run, RunPlotError};
pub use timing::{Stopwatch, Timings};
pub use vtu::{
    read_frame, read_pvtu, read_vtu, write_pvtu, write_vtu, FieldData, FieldValues, PointField,
    VtuData, VtuField, VtuWriter,
};

use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Files `dir/<prefix><N><suffix>` (run-folder files numbered by step) as `(N, path)`, in no
/// particular order; other names are left out.
pub fn numbered_files(dir: &Path, prefix: &str, suffix: &str) -> Vec<(usize, PathBuf)> {
    fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let n = name
                .strip_prefix(prefix)?
                .strip_suffix(suffix)?
                .parse()
                .ok()?;
            Some((n, e.path()))
        })
        .collect()
}

/// Writes `path` atomically: `fill` writes into a temporary file in the same folder, which is
/// flushed, synced and renamed over `path`; then the folder is synced so the rename is durable
/// too. On any error the temporary file is removed.
pub(crate) fn write_atomic<F>(path: &Path, fill: F) -> io::Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> io::Result<()>,
{
    let tmp = temp_path(path)?;
    let result = (|| {
        let file = File::create(&tmp)?;
        let mut w = BufWriter::with_capacity(1 << 16, file);
        fill(&mut w)?;
        w.flush()?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp, path)?;
        // best effort: some file systems cannot sync a folder
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            let _ = File::open(dir).and_then(|d| d.sync_all());
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Removes the temporary files `write_atomic` leaves in `dir` when a process is killed
/// mid-write (`.name.<pid>.<n>.tmp`).
pub fn remove_stale_temporaries(dir: &Path) -> io::Result<()> {
    for e in fs::read_dir(dir)?.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') && name.ends_with(".tmp") && e.path().is_file() {
            fs::remove_file(e.path())?;
        }
    }
    Ok(())
}

/// `dir/.name.<pid>.<n>.tmp` next to `path`, unique within this process.
fn temp_path(path: &Path) -> io::Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = path.file_name().ok_or_else(|| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("output path {} has no file name", path.display()),
        )
    })?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.{}.tmp", std::process::id(), n));
    Ok(path.with_file_name(tmp_name))
}

/// Escapes the five XML special characters for use in an attribute value.
pub(crate) fn xml_escape(s: &str) -> std::borrow::Cow<'_, str> {
    quick_xml::escape::escape(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escape_special_characters() {
        assert_eq!(xml_escape("a<b>&\"c'"), "a&lt;b&gt;&amp;&quot;c&apos;");
        assert_eq!(xml_escape("plain"), "plain");
    }

    #[test]
    fn failed_write_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("x.txt");
        let err = write_atomic(&target, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("boom"))
        })
        .unwrap_err();
        assert_eq!(err.to_string(), "boom");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
