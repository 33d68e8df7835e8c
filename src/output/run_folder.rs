//! A run folder belongs to one run: which folders `mphflow run` may write into, and the
//! exclusive lock a run holds on its folder while it writes.
//!
//! * A fresh run refuses an existing folder of other files (a typo in `--out` must not scatter
//!   frames over it) and the folder of an earlier run (its frames, diagnostics and checkpoints
//!   would be replaced), unless `--force`; the second refusal suggests `--resume`.
//! * While a run writes, it holds an exclusive `flock(2)` on the folder itself, so two
//!   processes (two resumes, a run and a resume) cannot interleave their rows and checkpoints.
//!   The lock is the kernel's: it ends with the process however the process ends (`kill -9`
//!   included), so a lock left by a dead run is never in the way. `run.lock` in the folder
//!   records the holder's PID for the refusal message; it is written only after every check
//!   passed and removed when the run ends, so a refused start leaves the folder as it was.
//! * The lock belongs to the run, not to the process: under MPI (a later issue) rank 0 takes
//!   it for all ranks.
//!
//! Every check here reads only; the first write into an existing folder happens after all of
//! them passed.

use crate::output::checkpoint::{self, Checkpoint, CheckpointError};
use crate::scene::Scene;
use anyhow::{Context, Result};
use std::fs::File;
use std::path::{Path, PathBuf};

/// Files whose presence marks a folder as an mphflow run folder.
pub const MARKERS: [&str; 3] = ["scene.resolved.toml", "diagnostics.csv", "frames.pvd"];
/// The file that names the process holding a folder's lock.
pub const LOCK_FILE: &str = "run.lock";

/// Files a run writes (besides checkpoints), removed by a `--force` run into an old run folder.
const RUN_FILES: [&str; 6] = [
    "scene.resolved.toml",
    "diagnostics.csv",
    "frames.pvd",
    "timings.txt",
    "energy.svg",
    "summary.png",
];

/// Why a run folder cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RunFolderError {
    /// Another process holds the folder's lock.
    #[error("{dir} is in use by {holder} (it holds the folder's lock); wait for that run to finish or stop it (SIGINT or SIGTERM checkpoints it), then try again")]
    Busy {
        /// The folder.
        dir: String,
        /// "mphflow process 1234" or "another process".
        holder: String,
    },
    /// A fresh run into the folder of an earlier run, without `--force`.
    #[error("--out {dir} holds an earlier run ({what}); continue it with `mphflow run --resume {dir}`, choose another --out, or pass --force to replace it (its frames, diagnostics and checkpoints are deleted)")]
    EarlierRun {
        /// The folder.
        dir: String,
        /// What the earlier run left, e.g. "diagnostics.csv through step 2000, 2 checkpoints".
        what: String,
    },
    /// A fresh run into a folder of other files, without `--force`.
    #[error("--out {dir} exists and is not an mphflow run folder (none of {}); choose another --out, or pass --force to write into it", MARKERS.join(", "))]
    Foreign {
        /// The folder.
        dir: String,
    },
    /// The newest checkpoint was not written by this folder's run.
    #[error("{path} was not written by the run of {dir}: {why}; nothing was changed. Remove that file (or move it back where it came from) and resume again")]
    ForeignCheckpoint {
        /// The checkpoint file.
        path: String,
        /// The folder.
        dir: String,
        /// The difference, e.g. "its header holds step 12, its file name step 7".
        why: String,
    },
}

/// The exclusive claim of a run folder; the lock is released when this is dropped.
#[derive(Debug)]
pub struct RunFolder {
    dir: PathBuf,
    /// The open folder, holding the `flock`.
    _lock: File,
    /// Whether `run.lock` holds this process's PID (then it is removed on drop).
    recorded: std::sync::atomic::AtomicBool,
}

/// The last step of `diagnostics.csv`, read from its end (a run folder's CSV can be large).
fn last_csv_step(path: &Path) -> Option<usize> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    let tail = len.min(1 << 16);
    f.seek(SeekFrom::Start(len - tail)).ok()?;
    let mut buf = vec![];
    f.take(tail).read_to_end(&mut buf).ok()?;
    let text = String::from_utf8_lossy(&buf);
    text.lines()
        .rev()
        .find_map(|l| l.split(',').next()?.parse().ok())
}

/// What an earlier run left in `dir`, for the refusal message.
fn describe_earlier_run(dir: &Path) -> String {
    let mut parts = vec![];
    match last_csv_step(&dir.join("diagnostics.csv")) {
        Some(s) => parts.push(format!("diagnostics.csv through step {s}")),
        None if dir.join("diagnostics.csv").exists() => parts.push("diagnostics.csv".into()),
        None => {}
    }
    let checkpoints = checkpoint::list(dir);
    if let Some((step, _)) = checkpoints.last() {
        parts.push(format!(
            "{} checkpoint(s), the newest at step {step}",
            checkpoints.len()
        ));
    }
    let mut steps: Vec<usize> = frame_files(dir).into_iter().map(|(k, _)| k).collect();
    steps.sort_unstable();
    steps.dedup();
    let frames = steps.len();
    if frames > 0 {
        parts.push(format!("{frames} frames"));
    }
    if parts.is_empty() {
        parts.push(
            MARKERS
                .iter()
                .filter(|m| dir.join(m).exists())
                .copied()
                .collect::<Vec<_>>()
                .join(", "),
        );
    }
    parts.join(", ")
}

/// The frame files of a run folder, as `(step, path)`: `frame_NNNNNN.vtu` of a one-process
/// run, and a distributed run's `frame_NNNNNN.pvtu` with its pieces `frame_NNNNNN_rR.vtu`.
pub fn frame_files(dir: &Path) -> Vec<(usize, PathBuf)> {
    let mut files = crate::output::numbered_files(dir, "frame_", ".vtu");
    files.extend(crate::output::numbered_files(dir, "frame_", ".pvtu"));
    files.extend(
        std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let (step, rank) = name
                    .strip_prefix("frame_")?
                    .strip_suffix(".vtu")?
                    .split_once("_r")?;
                rank.parse::<usize>().ok()?;
                Some((step.parse().ok()?, e.path()))
            }),
    );
    files
}

#[cfg(unix)]
fn try_flock(f: &File) -> std::io::Result<bool> {
    use std::os::unix::io::AsRawFd;
    // SAFETY: flock on a file descriptor this process owns; no memory is passed.
    let rc = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

#[cfg(not(unix))]
fn try_flock(_f: &File) -> std::io::Result<bool> {
    Ok(true)
}

impl RunFolder {
    /// Takes the exclusive lock of the existing folder `dir`, or says who holds it.
    pub fn lock(dir: &Path) -> Result<Self> {
        let f = File::open(dir)
            .with_context(|| format!("cannot open the run folder {}", dir.display()))?;
        if !try_flock(&f)
            .with_context(|| format!("cannot lock the run folder {}", dir.display()))?
        {
            let holder = std::fs::read_to_string(dir.join(LOCK_FILE))
                .ok()
                .and_then(|s| s.trim().parse::<u32>().ok())
                .map_or("another process".into(), |pid| {
                    format!("mphflow process {pid}")
                });
            return Err(RunFolderError::Busy {
                dir: dir.display().to_string(),
                holder,
            }
            .into());
        }
        Ok(RunFolder {
            dir: dir.to_path_buf(),
            _lock: f,
            recorded: false.into(),
        })
    }

    /// Claims `dir` for a fresh run: refuses a folder of other files and an earlier run's folder
    /// (unless `force`), creates the folder if missing and locks it. Nothing in an existing
    /// folder is changed here; [`RunFolder::clear_earlier_run`] does that for `--force`.
    pub fn claim_fresh(dir: &Path, force: bool) -> Result<Self> {
        let name = dir.display().to_string();
        if dir.exists() {
            anyhow::ensure!(
                dir.is_dir(),
                "--out {name} exists and is not a folder; choose another --out"
            );
            // what a run killed before its first file leaves counts as empty
            let empty = std::fs::read_dir(dir)
                .with_context(|| format!("cannot read the run folder {name}"))?
                .flatten()
                .all(|e| {
                    let n = e.file_name().to_string_lossy().into_owned();
                    n == LOCK_FILE || (n.starts_with('.') && n.ends_with(".tmp"))
                });
            if !empty && !force && !is_run_folder(dir) {
                return Err(RunFolderError::Foreign { dir: name }.into());
            }
        }
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the run folder {name}"))?;
        let folder = Self::lock(dir)?;
        // checked under the lock: a run that started meanwhile is seen here
        if !force && is_run_folder(dir) {
            return Err(RunFolderError::EarlierRun {
                what: describe_earlier_run(dir),
                dir: name,
            }
            .into());
        }
        Ok(folder)
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Removes what an earlier run wrote (`--force` into its folder): checkpoints, frames and
    /// the run's files, so none of them can be taken for the new run's.
    pub fn clear_earlier_run(&self) -> Result<()> {
        let dir = &self.dir;
        let remove = |p: &Path| match std::fs::remove_file(p) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(e).with_context(|| format!("removing {}", p.display()))
            }
            _ => Ok(()),
        };
        // In this order, so that a kill midway leaves a consistent folder: no checkpoint first
        // (nothing to resume from), then no PVD (which would list frames that are gone).
        for (_, p) in checkpoint::list(dir) {
            remove(&p)?;
        }
        remove(&dir.join("frames.pvd"))?;
        for (_, p) in frame_files(dir) {
            remove(&p)?;
        }
        for f in RUN_FILES {
            remove(&dir.join(f))?;
        }
        Ok(())
    }

    /// Records this process's PID in `run.lock` (after every check of the start passed).
    pub fn record_owner(&self) -> Result<()> {
        let path = self.dir.join(LOCK_FILE);
        std::fs::write(&path, format!("{}\n", std::process::id()))
            .with_context(|| format!("writing {}", path.display()))?;
        self.recorded
            .store(true, std::sync::atomic::Ordering::SeqCst);
        Ok(())
    }

    /// The newest readable checkpoint, checked against this folder: its header's step must be
    /// the one in its file name, and its scene hash that of the folder's `scene.resolved.toml`.
    /// Damaged newer checkpoints are skipped (their reasons are returned as warnings).
    pub fn latest_checkpoint(&self) -> Result<(Checkpoint, Vec<String>)> {
        let (ck, warnings) = checkpoint::latest(&self.dir)?;
        self.check_checkpoint(&ck)?;
        Ok((ck, warnings))
    }

    /// Refuses a checkpoint that this folder's run did not write.
    pub fn check_checkpoint(&self, ck: &Checkpoint) -> Result<()> {
        let foreign = |why: String| RunFolderError::ForeignCheckpoint {
            path: ck.path.display().to_string(),
            dir: self.dir.display().to_string(),
            why,
        };
        let named = checkpoint::list(&self.dir)
            .into_iter()
            .find(|(_, p)| *p == ck.path)
            .map(|(s, _)| s);
        if let Some(s) = named.filter(|s| *s != ck.step()) {
            return Err(foreign(format!(
                "its header holds step {}, its file name step {s}",
                ck.step()
            ))
            .into());
        }
        let resolved = self.dir.join("scene.resolved.toml");
        let text = std::fs::read_to_string(&resolved).map_err(|e| {
            foreign(format!(
                "the folder's {} cannot be read to check it ({e})",
                resolved.display()
            ))
        })?;
        let name = resolved.display().to_string();
        let scene = Scene::from_toml_str(&text, &name, &[])
            .map_err(|e| foreign(format!("the folder's scene does not load ({e})")))?;
        match ck.check_scene(&scene) {
            Ok(()) => Ok(()),
            Err(CheckpointError::SceneMismatch {
                checkpoint_hash,
                scene_hash,
                difference,
                ..
            }) => Err(foreign(format!(
                "its scene hash is {checkpoint_hash}, the folder's scene.resolved.toml has {scene_hash} ({difference})"
            ))
            .into()),
            Err(e) => Err(e.into()),
        }
    }
}

impl Drop for RunFolder {
    fn drop(&mut self) {
        if self.recorded.load(std::sync::atomic::Ordering::SeqCst) {
            let _ = std::fs::remove_file(self.dir.join(LOCK_FILE));
        }
    }
}

/// Refuses an existing, non-empty output folder of `batch` or `sweep` (`what`) unless `force`:
/// its runs would be refused one by one, or with `--force` replaced.
pub fn check_batch_folder(out: &Path, what: &str, force: bool) -> Result<()> {
    let used = std::fs::read_dir(out).is_ok_and(|mut r| r.next().is_some());
    anyhow::ensure!(
        force || !used,
        "--out {} already holds files (an earlier {what}?); choose another --out, or pass --force to rerun into it (every run's folder is then replaced: --force is passed to each `mphflow run`)",
        out.display()
    );
    Ok(())
}

/// Whether `dir` holds any of [`MARKERS`].
pub fn is_run_folder(dir: &Path) -> bool {
    MARKERS.iter().any(|m| dir.join(m).exists())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One-process frames, a distributed run's `.pvtu` indexes and their per-rank pieces are
    /// frames of their step (so `--force` and a resume remove them); other names are not.
    #[test]
    fn frame_files_are_serial_frames_pvtu_indexes_and_their_pieces() {
        let d = tempfile::tempdir().unwrap();
        for name in [
            "frame_000010.vtu",
            "frame_000020.pvtu",
            "frame_000020_r0.vtu",
            "frame_000020_r13.vtu",
            "frame_000020_rx.vtu",
            "frame_x.vtu",
            "frame_000030.vtu.tmp",
            "notes_000040.vtu",
        ] {
            std::fs::write(d.path().join(name), "").unwrap();
        }
        let mut found: Vec<(usize, String)> = frame_files(d.path())
            .into_iter()
            .map(|(k, p)| (k, p.file_name().unwrap().to_string_lossy().into_owned()))
            .collect();
        found.sort();
        assert_eq!(
            found,
            [
                (10, "frame_000010.vtu".to_string()),
                (20, "frame_000020.pvtu".to_string()),
                (20, "frame_000020_r0.vtu".to_string()),
                (20, "frame_000020_r13.vtu".to_string()),
            ]
        );
    }

    #[test]
    fn a_second_lock_of_a_folder_is_refused_naming_the_holder() {
        let d = tempfile::tempdir().unwrap();
        let first = RunFolder::lock(d.path()).unwrap();
        first.record_owner().unwrap();
        // flock locks are per open file description, so a second open in this process conflicts
        let e = RunFolder::lock(d.path()).unwrap_err().to_string();
        assert!(
            e.contains(&format!("mphflow process {}", std::process::id())),
            "{e}"
        );
        drop(first);
        assert!(!d.path().join(LOCK_FILE).exists());
        RunFolder::lock(d.path()).unwrap();
    }

    #[test]
    fn a_lock_file_left_by_a_dead_run_is_not_in_the_way() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join(LOCK_FILE), "4194303\n").unwrap();
        RunFolder::lock(d.path()).unwrap();
    }

    #[test]
    fn an_earlier_run_is_refused_and_described_unless_forced() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(
            d.path().join("diagnostics.csv"),
            "step,time\n1,0.1\n2,0.2\n",
        )
        .unwrap();
        std::fs::write(d.path().join("frame_000002.vtu"), "").unwrap();
        let e = RunFolder::claim_fresh(d.path(), false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("through step 2") && e.contains("1 frames"),
            "{e}"
        );
        assert!(e.contains("--resume") && e.contains("--force"), "{e}");
        let f = RunFolder::claim_fresh(d.path(), true).unwrap();
        f.clear_earlier_run().unwrap();
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0);
    }

    #[test]
    fn a_folder_of_other_files_is_refused() {
        let d = tempfile::tempdir().unwrap();
        // a run killed before its first file left only these
        std::fs::write(d.path().join(LOCK_FILE), "4194303\n").unwrap();
        std::fs::write(d.path().join(".scene.resolved.toml.7.0.tmp"), "").unwrap();
        RunFolder::claim_fresh(d.path(), false).unwrap();
        std::fs::write(d.path().join("notes.txt"), "mine").unwrap();
        let e = RunFolder::claim_fresh(d.path(), false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an mphflow run folder"), "{e}");
    }
}
