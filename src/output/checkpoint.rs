//! Checkpoints: everything a time step reads (method.md §2 "State", the moving-wall centres of
//! §6, the summed energy flows of §7), the resolved scene and the solver settings, so that
//! `mphflow run --resume DIR` continues bit for bit.
//!
//! # File format (`checkpoint_NNNNNNNNN.mphck`, format version [`FORMAT_VERSION`])
//!
//! | bytes | what |
//! |---|---|
//! | 8 | magic `MPHFCKPT` |
//! | 4 | format version, u32 little-endian |
//! | 8 | header length `h`, u64 LE |
//! | `h` | header, UTF-8 JSON ([`Header`]: versions, dim, step, counts, scene hash, resolved scene TOML, PETSc options, payload layout) |
//! | ... | payload, little-endian: f64 `time`; f64 × 5 summed energy flows (viscous, bulk, damping, wall_work, residual_work); f64 moving-wall centres (`n_moving_walls × dim`); f64 `x`, `u` (`n_particles × dim` each); f64 `x_unwrapped` (`n_unwrapped × dim`); u16 `type_id` (`n_particles`) |
//! | 8 | FNV-1a 64 checksum of every byte before it, u64 LE |
//!
//! Every f64 is stored as its bit pattern, so a restart is exact. Files are written atomically
//! (temporary file, fsync, rename, fsync of the folder): a crash mid-write leaves the previous
//! checkpoint intact. A run keeps the newest [`KEEP`].

use crate::scene::{Output, Scene};
use crate::step::{SimState, Simulation};
use crate::system::EnergyFlows;
use crate::Vector;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Version of the file layout; a checkpoint of another version is refused.
pub const FORMAT_VERSION: u32 = 1;
/// How many checkpoints a run folder keeps (the newest).
pub const KEEP: usize = 2;
const MAGIC: &[u8; 8] = b"MPHFCKPT";
const EXTENSION: &str = "mphck";

/// Why a checkpoint cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Reading or writing failed.
    #[error("{path}: {error}")]
    Io {
        path: String,
        /// Printed in the message, so not a `source` (an error chain would print it twice).
        error: std::io::Error,
    },
    /// Not a checkpoint, truncated or damaged.
    #[error("{path}: not a readable mphflow checkpoint: {why}")]
    Corrupt { path: String, why: String },
    /// Written with another file layout.
    #[error("{path}: checkpoint format version {found} (written by mphflow {writer}) cannot be resumed by this mphflow {}, which reads format version {FORMAT_VERSION}; rerun the scene from the start", env!("CARGO_PKG_VERSION"))]
    Version {
        path: String,
        found: u32,
        writer: String,
    },
    /// The scene of the resume differs from the checkpoint's in something other than
    /// `end_time` and `[output]`.
    #[error("{path}: the checkpoint was written for a different scene (scene hash {checkpoint_hash}, this scene {scene_hash}): {difference}; only end_time and [output] keys may change on a resume")]
    SceneMismatch {
        path: String,
        checkpoint_hash: String,
        scene_hash: String,
        difference: String,
    },
    /// No checkpoint to resume from.
    #[error("{dir}: no checkpoint to resume from ({why})")]
    Missing { dir: String, why: String },
}

/// The JSON header of a checkpoint file.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Header {
    /// Always `"mphflow checkpoint"`.
    pub format: String,
    /// [`FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Crate version of the writer.
    pub mphflow_version: String,
    /// 2 or 3.
    pub dim: usize,
    /// Steps taken.
    pub step: usize,
    /// Particles (fluid first).
    pub n_particles: usize,
    /// Fluid particles.
    pub n_fluid: usize,
    /// Unwrapped positions stored.
    pub n_unwrapped: usize,
    /// Moving wall groups.
    pub n_moving_walls: usize,
    /// [`scene_hash`] of the scene.
    pub scene_hash: String,
    /// The resolved scene (`scene.resolved.toml`), solver settings included.
    pub scene: String,
    /// PETSc command-line options of the run (reused on resume unless new ones are given).
    pub petsc_options: Vec<String>,
    /// What the payload holds, in order.
    pub payload: String,
}

/// A checkpoint in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// The header.
    pub header: Header,
    /// Simulated time (s).
    pub time: f64,
    /// Summed energy flows.
    pub energy_flows: EnergyFlows,
    /// Moving-wall centres, `dim` per wall.
    pub wall_centers: Vec<f64>,
    /// Positions, `dim` per particle.
    pub x: Vec<f64>,
    /// Velocities, `dim` per particle.
    pub u: Vec<f64>,
    /// Unwrapped fluid positions, `dim` per entry.
    pub x_unwrapped: Vec<f64>,
    /// Material type per particle.
    pub type_id: Vec<u16>,
    /// The file it was read from (empty if not read).
    pub path: PathBuf,
}

const PAYLOAD: &str = "f64 LE: time, energy_flows[viscous, bulk, damping, wall_work, residual_work], wall_centers[n_moving_walls*dim], x[n_particles*dim], u[n_particles*dim], x_unwrapped[n_unwrapped*dim]; u16 LE: type_id[n_particles]; then u64 LE FNV-1a checksum";

/// FNV-1a 64-bit hash.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ *b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The scene as it matters for a restart: `end_time` and `[output]` cleared.
fn physics_view(scene: &Scene) -> Scene {
    let mut s = scene.clone();
    s.end_time = 0.0;
    s.output = Output::default();
    s
}

/// Hash (16 hex digits) of the resolved scene without `end_time` and the `[output]` keys, so a
/// resume may extend the end time or change output settings, nothing else.
pub fn scene_hash(scene: &Scene) -> String {
    format!("{:016x}", fnv1a(physics_view(scene).to_toml().as_bytes()))
}

/// The first key where two scenes differ for a restart, as `key: A in the checkpoint, B now`.
pub fn scene_difference(checkpoint: &Scene, now: &Scene) -> Option<String> {
    let a: toml::Value = toml::from_str(&physics_view(checkpoint).to_toml()).ok()?;
    let b: toml::Value = toml::from_str(&physics_view(now).to_toml()).ok()?;
    fn diff(path: &str, a: Option<&toml::Value>, b: Option<&toml::Value>) -> Option<String> {
        let show = |v: Option<&toml::Value>| v.map_or("absent".to_string(), |v| v.to_string());
        let join = |k: &str| {
            if path.is_empty() {
                k.to_string()
            } else {
                format!("{path}.{k}")
            }
        };
        match (a, b) {
            (Some(toml::Value::Table(x)), Some(toml::Value::Table(y))) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                keys.into_iter()
                    .find_map(|k| diff(&join(k), x.get(k), y.get(k)))
            }
            (Some(toml::Value::Array(x)), Some(toml::Value::Array(y)))
                if x.len() == y.len() && x.iter().all(|v| v.is_table()) =>
            {
                (0..x.len()).find_map(|i| diff(&join(&i.to_string()), x.get(i), y.get(i)))
            }
            (x, y) if x == y => None,
            (x, y) => Some(format!(
                "`{path}` is {} in the checkpoint, {} now",
                show(x),
                show(y)
            )),
        }
    }
    diff("", Some(&a), Some(&b))
}

/// `dir/checkpoint_NNNNNNNNN.mphck` of a step.
pub fn checkpoint_path(dir: &Path, step: usize) -> PathBuf {
    dir.join(format!("checkpoint_{step:09}.{EXTENSION}"))
}

/// Checkpoint files of a run folder as `(step, path)`, oldest first.
pub fn list(dir: &Path) -> Vec<(usize, PathBuf)> {
    let mut v = crate::output::numbered_files(dir, "checkpoint_", &format!(".{EXTENSION}"));
    v.sort();
    v
}

/// Removes all but the newest `keep` checkpoints (`usize::MAX` keeps all), and every one after
/// step `after` if given. A file that is already gone is no error.
pub fn prune(dir: &Path, keep: usize, after: Option<usize>) -> std::io::Result<()> {
    let all = list(dir);
    // the oldest `n - keep` go; `saturating_sub`, since `i + keep` wraps for keep = usize::MAX
    let drop_oldest = all.len().saturating_sub(keep);
    for (i, (step, path)) in all.into_iter().enumerate() {
        if i < drop_oldest || after.is_some_and(|a| step > a) {
            match std::fs::remove_file(path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                _ => {}
            }
        }
    }
    Ok(())
}

/// The newest readable checkpoint of a run folder. A damaged or truncated newer one is skipped
/// (its reason is returned as a warning); a checkpoint of another format version is refused.
pub fn latest(dir: &Path) -> Result<(Checkpoint, Vec<String>), CheckpointError> {
    let missing = |why: String| CheckpointError::Missing {
        dir: dir.display().to_string(),
        why,
    };
    if !dir.is_dir() {
        return Err(missing(if dir.exists() {
            "it is not a folder; give the run folder".into()
        } else {
            "the folder does not exist".into()
        }));
    }
    let mut warnings = vec![];
    for (_, path) in list(dir).into_iter().rev() {
        match Checkpoint::read(&path) {
            Ok(c) => return Ok((c, warnings)),
            Err(e @ CheckpointError::Corrupt { .. }) => warnings.push(e.to_string()),
            Err(e) => return Err(e),
        }
    }
    Err(missing(if warnings.is_empty() {
        "no checkpoint_*.mphck file; was the run started by this mphflow?".into()
    } else {
        warnings.join("; ")
    }))
}

fn flat<const D: usize>(v: &[Vector<D>]) -> Vec<f64> {
    v.iter().flat_map(|x| x.iter().copied()).collect()
}

fn unflat<const D: usize>(v: &[f64]) -> Vec<Vector<D>> {
    v.chunks_exact(D)
        .map(Vector::<D>::from_column_slice)
        .collect()
}

impl Checkpoint {
    /// The checkpoint of `state` (a state of `sim`'s scene, e.g. the last good step).
    pub fn new<const D: usize>(
        sim: &Simulation<D>,
        state: &SimState<D>,
        petsc_options: &[String],
    ) -> Self {
        // a distributed run's state is the whole scene's (`Simulation::global_state`); no
        // rank keeps the whole scene, and the types are the fill's (they never change)
        let (n_fluid, type_id) = match sim.scene_counts() {
            Some((_, n_fluid)) => (n_fluid, crate::scene::fill::fill::<D>(&sim.scene).type_id),
            None => (sim.particles.n_fluid, sim.particles.type_id.clone()),
        };
        Checkpoint {
            header: Header {
                format: "mphflow checkpoint".into(),
                format_version: FORMAT_VERSION,
                mphflow_version: env!("CARGO_PKG_VERSION").into(),
                dim: D,
                step: state.step,
                n_particles: state.x.len(),
                n_fluid,
                n_unwrapped: state.x_unwrapped.len(),
                n_moving_walls: state.wall_centers.len(),
                scene_hash: scene_hash(&sim.scene),
                scene: sim.scene.to_toml(),
                petsc_options: petsc_options.to_vec(),
                payload: PAYLOAD.into(),
            },
            time: state.time,
            energy_flows: state.energy_flows,
            wall_centers: flat(&state.wall_centers),
            x: flat(&state.x),
            u: flat(&state.u),
            x_unwrapped: flat(&state.x_unwrapped),
            type_id,
            path: PathBuf::new(),
        }
    }

    /// Steps taken.
    pub fn step(&self) -> usize {
        self.header.step
    }

    /// The saved state for a `D`-dimensional simulation.
    pub fn state<const D: usize>(&self) -> SimState<D> {
        SimState {
            x: unflat(&self.x),
            u: unflat(&self.u),
            x_unwrapped: unflat(&self.x_unwrapped),
            wall_centers: unflat(&self.wall_centers),
            step: self.header.step,
            time: self.time,
            energy_flows: self.energy_flows,
        }
    }

    /// Refuses a scene that differs from the checkpoint's in anything but `end_time` and
    /// `[output]`.
    pub fn check_scene(&self, scene: &Scene) -> Result<(), CheckpointError> {
        let hash = scene_hash(scene);
        if hash == self.header.scene_hash {
            return Ok(());
        }
        let path = self.path.display().to_string();
        let difference = match Scene::from_toml_str(&self.header.scene, &path, &[]) {
            Ok(old) => scene_difference(&old, scene)
                .unwrap_or_else(|| "the scenes serialise differently".into()),
            Err(e) => format!("its scene does not load in this mphflow ({e})"),
        };
        Err(CheckpointError::SceneMismatch {
            path,
            checkpoint_hash: self.header.scene_hash.clone(),
            scene_hash: hash,
            difference,
        })
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = serde_json::to_vec(&self.header).expect("the header always serialises");
        let mut b = Vec::with_capacity(
            64 + header.len()
                + 8 * (self.x.len() * 2 + self.x_unwrapped.len())
                + 2 * self.type_id.len(),
        );
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        b.extend_from_slice(&(header.len() as u64).to_le_bytes());
        b.extend_from_slice(&header);
        let f = &self.energy_flows;
        let scalars = [
            self.time,
            f.viscous,
            f.bulk,
            f.damping,
            f.wall_work,
            f.residual_work,
        ];
        for v in scalars
            .iter()
            .chain(&self.wall_centers)
            .chain(&self.x)
            .chain(&self.u)
            .chain(&self.x_unwrapped)
        {
            b.extend_from_slice(&v.to_bits().to_le_bytes());
        }
        for t in &self.type_id {
            b.extend_from_slice(&t.to_le_bytes());
        }
        let sum = fnv1a(&b);
        b.extend_from_slice(&sum.to_le_bytes());
        b
    }

    /// Writes the checkpoint atomically (temporary file, fsync, rename, folder fsync).
    pub fn write(&self, path: &Path) -> Result<(), CheckpointError> {
        let bytes = self.to_bytes();
        crate::output::write_atomic(path, |w| w.write_all(&bytes)).map_err(|error| {
            CheckpointError::Io {
                path: path.display().to_string(),
                error,
            }
        })
    }

    /// Reads and checks a checkpoint file: magic, format version, checksum, then the layout.
    pub fn read(path: &Path) -> Result<Self, CheckpointError> {
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|error| CheckpointError::Io {
            path: name.clone(),
            error,
        })?;
        let mut c = Self::from_bytes(&bytes, &name)?;
        c.path = path.to_path_buf();
        Ok(c)
    }

    /// Parses a checkpoint's bytes; `name` names it in errors.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self, CheckpointError> {
        let corrupt = |why: &str| CheckpointError::Corrupt {
            path: name.into(),
            why: why.into(),
        };
        if bytes.len() < 20 || &bytes[..8] != MAGIC {
            return Err(corrupt(
                "it does not start with the checkpoint magic MPHFCKPT",
            ));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        let header_len = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes")) as usize;
        if version != FORMAT_VERSION {
            // the header is read only to name the writer
            let writer = bytes
                .get(20..20usize.saturating_add(header_len))
                .and_then(|h| serde_json::from_slice::<serde_json::Value>(h).ok())
                .and_then(|h| h["mphflow_version"].as_str().map(String::from))
                .unwrap_or_else(|| "unknown".into());
            return Err(CheckpointError::Version {
                path: name.into(),
                found: version,
                writer,
            });
        }
        if bytes.len() < 28 {
            return Err(corrupt("it is truncated"));
        }
        let (body, sum) = bytes.split_at(bytes.len() - 8);
        if fnv1a(body) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
            return Err(corrupt(
                "the checksum does not match (truncated or damaged)",
            ));
        }
        let header_end = 20usize
            .checked_add(header_len)
            .filter(|e| *e <= body.len())
            .ok_or_else(|| corrupt("the header length runs past the end"))?;
        let header: Header = serde_json::from_slice(&body[20..header_end])
            .map_err(|e| corrupt(&format!("bad header: {e}")))?;
        let d = header.dim;
        if d != 2 && d != 3 {
            return Err(corrupt(&format!("dim = {d}")));
        }
        // checked: a damaged header must not wrap around to a plausible size
        let sizes = || -> Option<(usize, usize)> {
            let per_dim = header
                .n_particles
                .checked_mul(2)?
                .checked_add(header.n_moving_walls)?
                .checked_add(header.n_unwrapped)?;
            let n_f64 = d.checked_mul(per_dim)?.checked_add(6)?;
            let bytes = n_f64
                .checked_mul(8)?
                .checked_add(header.n_particles.checked_mul(2)?)?;
            Some((n_f64, bytes))
        };
        let (n_f64, expected) =
            sizes().ok_or_else(|| corrupt("the header's counts overflow the address space"))?;
        let payload = &body[header_end..];
        if payload.len() != expected {
            return Err(corrupt(&format!(
                "the payload has {} bytes, the header announces {expected}",
                payload.len(),
            )));
        }
        let (floats, types) = payload.split_at(8 * n_f64);
        let mut f = floats
            .chunks_exact(8)
            .map(|c| f64::from_bits(u64::from_le_bytes(c.try_into().expect("8 bytes"))));
        let mut take = |n: usize| -> Vec<f64> { f.by_ref().take(n).collect() };
        let s = take(6);
        let wall_centers = take(d * header.n_moving_walls);
        let x = take(d * header.n_particles);
        let u = take(d * header.n_particles);
        let x_unwrapped = take(d * header.n_unwrapped);
        let type_id = types
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        Ok(Checkpoint {
            header,
            time: s[0],
            energy_flows: EnergyFlows {
                viscous: s[1],
                bulk: s[2],
                damping: s[3],
                wall_work: s[4],
                residual_work: s[5],
            },
            wall_centers,
            x,
            u,
            x_unwrapped,
            type_id,
            path: PathBuf::new(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Checkpoint {
        Checkpoint {
            header: Header {
                format: "mphflow checkpoint".into(),
                format_version: FORMAT_VERSION,
                mphflow_version: "0.0.0".into(),
                dim: 2,
                step: 7,
                n_particles: 2,
                n_fluid: 1,
                n_unwrapped: 1,
                n_moving_walls: 1,
                scene_hash: "0".into(),
                scene: String::new(),
                petsc_options: vec![],
                payload: PAYLOAD.into(),
            },
            time: 0.1 + 0.2,
            energy_flows: EnergyFlows {
                viscous: 1e-300,
                bulk: -0.0,
                damping: f64::MIN_POSITIVE,
                wall_work: 3.0,
                residual_work: -1.5e-17,
            },
            wall_centers: vec![0.5, 0.25],
            x: vec![1.0 / 3.0, 2.0, 3.0, 4.0],
            u: vec![f64::EPSILON, 0.0, -7.0, 8.0],
            x_unwrapped: vec![1.0 / 3.0, 2.0],
            type_id: vec![0, 3],
            path: PathBuf::new(),
        }
    }

    #[test]
    fn prune_keeps_what_it_is_asked_to_keep() {
        let d = tempfile::tempdir().unwrap();
        let steps = [10, 20, 30, 40];
        let c = sample();
        for s in steps {
            c.write(&checkpoint_path(d.path(), s)).unwrap();
        }
        let left = |d: &Path| list(d).into_iter().map(|(s, _)| s).collect::<Vec<_>>();
        // a resume at step 30 drops only the newer one (this wrapped around in release builds
        // and removed every checkpoint but the oldest)
        prune(d.path(), usize::MAX, Some(30)).unwrap();
        assert_eq!(left(d.path()), [10, 20, 30]);
        prune(d.path(), KEEP, None).unwrap();
        assert_eq!(left(d.path()), [20, 30]);
        prune(d.path(), 5, None).unwrap();
        assert_eq!(left(d.path()), [20, 30]);
        prune(d.path(), 0, None).unwrap();
        assert!(left(d.path()).is_empty());
    }

    #[test]
    fn bytes_round_trip_bit_exactly() {
        let c = sample();
        let back = Checkpoint::from_bytes(&c.to_bytes(), "t").unwrap();
        assert_eq!(back, c);
        assert_eq!(back.energy_flows.bulk.to_bits(), (-0.0f64).to_bits());
    }

    #[test]
    fn truncation_and_damage_are_detected() {
        let b = sample().to_bytes();
        for cut in [0, 10, 30, b.len() - 1] {
            let e = Checkpoint::from_bytes(&b[..cut], "t").unwrap_err();
            assert!(matches!(e, CheckpointError::Corrupt { .. }), "{cut}: {e}");
        }
        let mut flipped = b.clone();
        let at = flipped.len() - 20;
        flipped[at] ^= 1;
        let e = Checkpoint::from_bytes(&flipped, "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("checksum"), "{e}");
        // counts that would wrap around the address space
        let mut huge = sample();
        huge.header.n_particles = usize::MAX / 2 + 1;
        let e = Checkpoint::from_bytes(&huge.to_bytes(), "t").unwrap_err();
        assert!(e.to_string().contains("overflow"), "{e}");
        let mut v2 = b;
        v2[8] = 2;
        let e = Checkpoint::from_bytes(&v2, "t").unwrap_err().to_string();
        assert!(e.contains("format version 2") && e.contains("0.0.0"), "{e}");
    }
}
