//! Shared helpers for the integration tests.
#![allow(dead_code)]

use mphflow::scene::Scene;
use mphflow::solver::{LinearSolver, NativeCg, Preconditioner, SolverSettings};
use mphflow::step::{Simulation, SimulationOptions};
use mphflow::system::VelocitySystem;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard};

/// Parses a scene from TOML text (panics with the scene error).
pub fn scene(text: &str) -> Scene {
    Scene::from_toml_str(text, "<test scene>", &[]).unwrap_or_else(|e| panic!("{e}"))
}

/// A shipped case, `cases/NAME`, with `overrides` and the native backend (so that a test's solver
/// is the only one).
pub fn case(name: &str, overrides: &[&str]) -> Scene {
    let mut o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    o.push("solver.backend=\"native\"".into());
    Scene::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("cases")
            .join(name),
        &o,
    )
    .unwrap()
}

/// The velocity system of the third step of `scene`, solved with `solver`.
pub fn system_of<const D: usize>(scene: Scene, solver: Box<dyn LinearSolver>) -> VelocitySystem {
    let mut sim = Simulation::<D>::new(scene, solver, SimulationOptions::default());
    for _ in 0..3 {
        sim.step().unwrap();
    }
    sim.system.clone()
}

/// Relative 2-norm difference `|a - b| / |b|`.
pub fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt();
    d / b.iter().map(|y| y * y).sum::<f64>().sqrt()
}

static PETSC_LOCK: Mutex<()> = Mutex::new(());

/// Serialises PETSc use across test threads and, with the `petsc` feature, initialises it once
/// (never finalised). PETSc is not thread-safe and its options database is global: every test
/// that may reach PETSc holds this guard.
pub fn petsc() -> MutexGuard<'static, ()> {
    let guard = PETSC_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    #[cfg(feature = "petsc")]
    mphflow::solver::petsc::initialize_for_tests().expect("PETSc initialises");
    guard
}

/// A simulation with the native block-Jacobi CG at the given tolerance.
pub fn sim<const D: usize>(scene: Scene, rtol: f64, options: SimulationOptions) -> Simulation<D> {
    let solver = NativeCg::new(
        SolverSettings {
            rtol,
            max_iterations: 20_000,
        },
        Preconditioner::BlockJacobi,
    );
    Simulation::<D>::new(scene, Box::new(solver), options)
}

/// Deterministic pseudo-random numbers in [0, 1).
pub fn pseudo_random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15).wrapping_add(1);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        })
        .collect()
}

/// Two-phase material block (liquid and gas, seed Table 1 style but milder for small tests).
pub const TWO_PHASE: &str = r#"
[[phase]]
name = "heavy"
density = 1000.0
shear_viscosity = 1.0e-1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
surface_tension = 0.5

[[phase]]
name = "light"
density = 1.0
shear_viscosity = 1.0e-2
bulk_modulus = 1.0e3
bulk_viscosity = 1.0e1
surface_tension = 0.0
"#;

/// Runs the `mphflow` binary; returns (success, stdout, stderr). Fails the test on a panic.
pub fn run_mphflow(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_mphflow"))
        .args(args)
        .output()
        .expect("run mphflow");
    assert_ne!(out.status.code(), Some(101), "mphflow panicked: {args:?}");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `mphflow check bad.toml [extra]` (the scene `text` written to a fresh `bad.toml`) fails, and
/// its stderr names the file and every needle; returns the stderr.
pub fn expect_error(text: &str, extra: &[&str], needles: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "bad.toml", text);
    let mut args = vec!["check", file.as_str()];
    args.extend_from_slice(extra);
    let (ok, _, err) = run_mphflow(&args);
    assert!(!ok, "expected failure for:\n{text}");
    assert!(
        err.contains("bad.toml"),
        "error does not name the file: {err}"
    );
    for n in needles {
        assert!(err.contains(n), "error does not mention `{n}`: {err}");
    }
    err
}

/// Writes `text` to `dir/name`; returns the path as a string.
pub fn write_scene(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// A small 2D tank (a few hundred particles, native solver) for tests of the run folder;
/// `end_time` is meant to be overridden.
pub const TINY_TANK: &str = r#"dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.02
gravity = [0.0, -9.8]

[domain]
min = [-0.4, -0.4]
max = [1.4, 1.4]

[[phase]]
name = "water"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3

[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0], open = ["+y"] }

[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [0.5, 0.6] }

[output]
interval = 0.005
fields = ["velocity", "pressure", "type"]

[solver]
backend = "native"
"#;

/// Step numbers of `dir/diagnostics.csv`, checking that every row has the header's field count
/// and that the file ends with a newline.
pub fn csv_steps(dir: &Path) -> Vec<usize> {
    let text = std::fs::read_to_string(dir.join("diagnostics.csv")).unwrap();
    assert!(text.is_empty() || text.ends_with('\n'), "cut last row");
    let mut lines = text.lines();
    let Some(header) = lines.next() else {
        return vec![];
    };
    let n = header.split(',').count();
    lines
        .map(|l| {
            assert_eq!(l.split(',').count(), n, "incomplete row `{l}`");
            l.split(',').next().unwrap().parse().unwrap()
        })
        .collect()
}

/// Frame times of `dir/frames.pvd`, checking that each listed frame exists and parses.
pub fn pvd_times(dir: &Path) -> Vec<f64> {
    let entries = mphflow::output::read_pvd(&dir.join("frames.pvd")).unwrap();
    for (_, f) in &entries {
        mphflow::output::read_vtu(&dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    entries.iter().map(|e| e.0).collect()
}

/// Every file of `dir` (not recursive) with its bytes, sorted by name: equal before and after
/// an operation that must change nothing.
pub fn folder_contents(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .map(|r| {
            r.flatten()
                .filter(|e| e.path().is_file())
                .map(|e| {
                    (
                        e.file_name().to_string_lossy().into_owned(),
                        std::fs::read(e.path()).unwrap(),
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Waits until `dir/diagnostics.csv` has more than `rows` rows (header included) or panics
/// after a minute.
pub fn wait_for_rows(dir: &Path, rows: usize) {
    let start = std::time::Instant::now();
    let csv = dir.join("diagnostics.csv");
    while std::fs::read_to_string(&csv)
        .map(|t| t.lines().count())
        .unwrap_or(0)
        <= rows
    {
        assert!(
            start.elapsed() < std::time::Duration::from_secs(60),
            "the run never got to {rows} rows"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

/// Sets a resource limit (`libc::RLIMIT_FSIZE`, `RLIMIT_AS`, ...) of `bytes` in the child that
/// `cmd` starts, before it runs.
pub fn limit_child(cmd: &mut Command, resource: libc::__rlimit_resource_t, bytes: u64) {
    use std::os::unix::process::CommandExt;
    // SAFETY: setrlimit in the child before exec; no allocation, no locks.
    unsafe {
        cmd.pre_exec(move || {
            let r = libc::rlimit {
                rlim_cur: bytes,
                rlim_max: bytes,
            };
            if libc::setrlimit(resource, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// The `mphflow` binary under test, as a command to add arguments to.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mphflow"))
}

/// Runs `mphflow` to its end and returns its output; fails the test on a panic.
pub fn output(args: &[&str]) -> std::process::Output {
    let out = bin().args(args).output().expect("run mphflow");
    assert_ne!(
        out.status.code(),
        Some(101),
        "mphflow panicked: {args:?}\n{}",
        stderr(&out)
    );
    out
}

/// Starts `mphflow args` with stdout discarded and stderr piped (read it with
/// `wait_with_output`).
pub fn spawn(args: &[&str]) -> Child {
    bin()
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mphflow")
}

/// Sends `signal` to `child`; fails the test if kill(2) fails.
pub fn kill(child: &Child, signal: i32) {
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, signal) }, 0);
}

/// A process's stderr as text.
pub fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A path as `&str` for an argument list.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
