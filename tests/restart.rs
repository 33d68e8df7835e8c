//! Checkpoint and restart, interruption and faults of `mphflow run` (issue 5):
//!
//! * N steps in one run and N/2 + resume N/2 give bitwise-identical particle state (native CG)
//!   with a wall that translates and rotates; one diagnostics row per step, each frame time once;
//! * a checkpoint of another format version or another scene is refused, naming why;
//! * SIGINT/SIGTERM finish the step, checkpoint, write the last frame, exit 130/143, and resume;
//! * a non-converged solve, a non-finite value and a particle leaving the domain stop the run
//!   with exit 3, naming step, quantity and particles, after a checkpoint of the last good step
//!   and a frame marking the offending particles;
//! * after SIGKILL at random moments every file is readable and the run resumes to the end.

use mphflow::output::checkpoint::{self, Checkpoint};

mod common;
use common::{
    bin, csv_steps, kill, output, pvd_times, s, spawn, stderr, wait_for_rows, write_scene,
};
use mphflow::output::{read_pvd, read_vtu, FieldData};
use mphflow::step::MAX_LISTED;
use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Output, Stdio};
use std::time::Duration;

/// A tank with a paddle that translates and rotates (method.md §6), gravity, all of κ, λ, μ.
const PADDLE: &str = r#"dim = 2
spacing = 0.05
dt = 1e-3
end_time = 0.04
gravity = [0.0, -9.8]

[domain]
min = [-0.3, -0.3]
max = [1.3, 1.3]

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

[[wall]]
name = "paddle"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
geometry = { shape = "box", min = [0.4, 0.2], max = [0.6, 0.4] }
velocity = [0.5, 0.0]
angular_velocity = [3.0]
center = [0.5, 0.3]

[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [1.0, 0.8] }

[output]
interval = 0.01
fields = ["velocity", "pressure", "type"]

[solver]
backend = "native"
"#;

fn ok(args: &[&str]) {
    let out = output(args);
    assert!(out.status.success(), "{args:?}: {}", stderr(&out));
}

fn assert_continuous(dir: &Path, n_steps: usize) {
    let steps = csv_steps(dir);
    assert_eq!(
        steps,
        (1..=n_steps).collect::<Vec<_>>(),
        "one diagnostics row per step"
    );
    let times = pvd_times(dir);
    assert!(
        times.windows(2).all(|w| w[0] < w[1]),
        "each frame time once, increasing: {times:?}"
    );
}

fn f64s(v: &FieldData) -> &[f64] {
    match v {
        FieldData::F64(x) => x,
        _ => panic!("not f64"),
    }
}

fn newest(dir: &Path) -> Checkpoint {
    checkpoint::latest(dir).unwrap().0
}

fn assert_same_state(a: &Checkpoint, b: &Checkpoint) {
    assert_eq!(a.step(), b.step());
    assert_eq!(a.time.to_bits(), b.time.to_bits());
    let same = |what: &str, x: &[f64], y: &[f64]| {
        assert_eq!(x.len(), y.len(), "{what}: lengths");
        let differ: Vec<usize> = (0..x.len())
            .filter(|&i| x[i].to_bits() != y[i].to_bits())
            .collect();
        assert!(
            differ.is_empty(),
            "{what}: {} of {} values differ, first at {} ({:e} vs {:e})",
            differ.len(),
            x.len(),
            differ[0],
            x[differ[0]],
            y[differ[0]]
        );
    };
    same("positions", &a.x, &b.x);
    same("velocities", &a.u, &b.u);
    same("unwrapped positions", &a.x_unwrapped, &b.x_unwrapped);
    same("wall centres", &a.wall_centers, &b.wall_centers);
    assert_eq!(a.type_id, b.type_id);
}

#[test]
fn half_run_plus_resume_is_bitwise_identical_with_a_moving_wall() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "paddle.toml", PADDLE);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    ok(&[
        "run",
        &scene,
        "--out",
        s(&a),
        "-q",
        "--checkpoint-every",
        "0.01",
    ]);
    ok(&["run", &scene, "--out", s(&b), "-q", "--end-time", "0.02"]);
    assert_eq!(newest(&b).step(), 20);
    // the scene comes from the checkpoint; only the end time changes
    ok(&["run", "--resume", s(&b), "--end-time", "0.04", "-q"]);
    let (ca, cb) = (newest(&a), newest(&b));
    assert_eq!(ca.step(), 40);
    assert_same_state(&ca, &cb);
    assert!(
        ca.wall_centers[0] > 0.5 && ca.x != mphflow_initial_x(&scene),
        "the paddle moved"
    );
    let (fa, fb) = (
        read_vtu(&a.join("frame_000040.vtu")).unwrap(),
        read_vtu(&b.join("frame_000040.vtu")).unwrap(),
    );
    assert_eq!(fa.points, fb.points);
    assert_eq!(
        f64s(&fa.field("velocity").unwrap().values),
        f64s(&fb.field("velocity").unwrap().values)
    );
    assert_continuous(&b, 40);
    assert_eq!(pvd_times(&a), pvd_times(&b));
    assert_eq!(pvd_times(&b), vec![0.0, 0.01, 0.02, 0.03, 0.04]);
    // checkpoints every 0.01 s and at the end: the newest two are kept
    let kept: Vec<usize> = checkpoint::list(&a).iter().map(|c| c.0).collect();
    assert_eq!(kept, vec![30, 40]);
    // resuming a finished run extends it
    ok(&["run", "--resume", s(&b), "--end-time", "0.05", "-q"]);
    assert_continuous(&b, 50);
    assert_eq!(*pvd_times(&b).last().unwrap(), 0.05);
    // a fresh run into the folder (--force) drops the old run's checkpoints
    ok(&[
        "run",
        &scene,
        "--out",
        s(&b),
        "-q",
        "--end-time",
        "0.01",
        "--force",
    ]);
    let kept: Vec<usize> = checkpoint::list(&b).iter().map(|c| c.0).collect();
    assert_eq!(kept, vec![10]);
}

/// Initial positions of a scene (to check that something moved).
fn mphflow_initial_x(scene: &str) -> Vec<f64> {
    let sc = mphflow::scene::Scene::load(Path::new(scene), &[]).unwrap();
    let p = mphflow::scene::fill::fill::<2>(&sc);
    p.x.iter().flat_map(|x| [x[0], x[1]]).collect()
}

#[cfg(feature = "petsc")]
#[test]
fn half_run_plus_resume_matches_within_tolerance_with_petsc() {
    let dir = tempfile::tempdir().unwrap();
    let text = PADDLE
        .replace("backend = \"native\"", "backend = \"petsc\"\nrtol = 1e-10")
        .replace("end_time = 0.04", "end_time = 0.02");
    let scene = write_scene(dir.path(), "paddle.toml", &text);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    ok(&["run", &scene, "--out", s(&a), "-q"]);
    ok(&["run", &scene, "--out", s(&b), "-q", "--end-time", "0.01"]);
    ok(&["run", "--resume", s(&b), "--end-time", "0.02", "-q"]);
    let (ca, cb) = (newest(&a), newest(&b));
    assert_eq!((ca.step(), cb.step()), (20, 20));
    assert_eq!(ca.wall_centers, cb.wall_centers, "wall motion is exact");
    let umax = ca.u.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let du =
        ca.u.iter()
            .zip(&cb.u)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    let dx =
        ca.x.iter()
            .zip(&cb.x)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    assert!(
        du <= 1e-7 * umax && dx <= 1e-9,
        "du {du:e} (max |u| {umax:e}), dx {dx:e}"
    );
    assert_continuous(&b, 20);
}

#[test]
fn incompatible_checkpoints_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "paddle.toml", PADDLE);
    let run = dir.path().join("run");
    ok(&["run", &scene, "--out", s(&run), "-q", "--end-time", "0.01"]);
    let csv_before = std::fs::read(run.join("diagnostics.csv")).unwrap();
    let refused = |args: &[&str], needles: &[&str]| {
        let o = output(args);
        let e = stderr(&o);
        assert!(!o.status.success(), "{args:?} was accepted");
        for n in needles {
            assert!(e.contains(n), "{args:?}: no `{n}` in: {e}");
        }
    };
    // a physics key changed with --set, or in the scene file given with --resume
    refused(
        &["run", "--resume", s(&run), "--set", "dt=5e-4"],
        &[
            "different scene",
            "`dt` is 0.001 in the checkpoint, 0.0005 now",
            "end_time and [output]",
        ],
    );
    let other = write_scene(
        dir.path(),
        "other.toml",
        &PADDLE.replace("velocity = [0.5, 0.0]", "velocity = [0.4, 0.0]"),
    );
    refused(
        &["run", &other, "--resume", s(&run)],
        &["different scene", "`wall.1.velocity`"],
    );
    assert_eq!(
        std::fs::read(run.join("diagnostics.csv")).unwrap(),
        csv_before,
        "a refused resume changes nothing"
    );
    // end time and output keys may change
    ok(&[
        "run",
        &scene,
        "--resume",
        s(&run),
        "--end-time",
        "0.012",
        "--set",
        "output.interval=0.002",
        "-q",
    ]);
    assert_continuous(&run, 12);
    // another format version
    let newest = checkpoint::list(&run).last().unwrap().1.clone();
    let mut bytes = std::fs::read(&newest).unwrap();
    bytes[8..12].copy_from_slice(&99u32.to_le_bytes());
    std::fs::write(&newest, &bytes).unwrap();
    refused(
        &["run", "--resume", s(&run)],
        &[
            "checkpoint format version 99",
            "reads format version 1",
            &newest.display().to_string(),
        ],
    );
    // a damaged newest checkpoint falls back to the one before, with a warning
    bytes[8..12].copy_from_slice(&1u32.to_le_bytes());
    let at = bytes.len() / 2;
    bytes[at] ^= 0xff;
    std::fs::write(&newest, &bytes).unwrap();
    let o = output(&["run", "--resume", s(&run), "-q"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("skipping a damaged checkpoint") && stderr(&o).contains("checksum")
    );
    // no checkpoint at all
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    refused(
        &["run", "--resume", s(&empty)],
        &["no checkpoint to resume from"],
    );
}

/// Spawns a run, waits until diagnostics.csv has `rows` rows, sends `signal`, returns the exit.
fn interrupt(args: &[&str], dir: &Path, rows: usize, signal: i32) -> Output {
    let child = spawn(args);
    wait_for_rows(dir, rows);
    kill(&child, signal);
    child.wait_with_output().unwrap()
}

#[test]
fn sigint_and_sigterm_checkpoint_the_step_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    // long enough that the signal always lands mid-run; the resumes shorten it
    let scene = write_scene(
        dir.path(),
        "paddle.toml",
        &PADDLE.replace("end_time = 0.04", "end_time = 20.0"),
    );
    let run = dir.path().join("run");
    let o = interrupt(
        &["run", &scene, "--out", s(&run), "-q"],
        &run,
        5,
        libc::SIGINT,
    );
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
    let ck = newest(&run);
    let k = ck.step();
    assert!(k >= 5, "{k}");
    assert!(
        stderr(&o).contains("interrupted by signal 2") && stderr(&o).contains("--resume"),
        "{}",
        stderr(&o)
    );
    assert_eq!(csv_steps(&run), (1..=k).collect::<Vec<_>>());
    let times = pvd_times(&run);
    assert_eq!(
        *times.last().unwrap(),
        ck.time,
        "the last frame is the checkpoint's"
    );
    assert!(read_vtu(&run.join(format!("frame_{k:06}.vtu"))).is_ok());
    // resume, then SIGTERM
    let o = interrupt(
        &["run", "--resume", s(&run), "-q"],
        &run,
        k + 5,
        libc::SIGTERM,
    );
    assert_eq!(o.status.code(), Some(143), "{}", stderr(&o));
    let k2 = newest(&run).step();
    assert!(k2 > k);
    assert_eq!(csv_steps(&run), (1..=k2).collect::<Vec<_>>());
    // finish: end 10 steps later
    let end = format!("{}", (k2 + 10) as f64 * 1e-3);
    ok(&["run", "--resume", s(&run), "--end-time", &end, "-q"]);
    assert_continuous(&run, k2 + 10);
}

fn offending(dir: &Path, step: usize) -> Vec<usize> {
    let f = read_vtu(&dir.join(format!("frame_{step:06}.vtu"))).unwrap();
    match &f.field("offending").expect("an offending field").values {
        FieldData::I32(v) => v
            .iter()
            .enumerate()
            .filter(|(_, m)| **m == 1)
            .map(|(i, _)| i)
            .collect(),
        _ => panic!("offending is not an integer field"),
    }
}

/// Runs a scene that must fault: exit 3, message needles, checkpoint and frame of the last
/// good step, and the frame's marked particles listed in the message.
fn fault(text: &str, extra: &[&str], needles: &[&str]) -> (String, usize) {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "f.toml", text);
    let run = dir.path().join("run");
    let mut args = vec!["run", &scene, "--out", s(&run), "-q"];
    args.extend_from_slice(extra);
    let o = output(&args);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(3), "{e}");
    for n in needles {
        assert!(e.contains(n), "no `{n}` in: {e}");
    }
    let ck = newest(&run);
    let good = ck.step();
    assert!(
        e.contains(&format!("step {}:", good + 1)) && e.contains("last good state"),
        "{e}"
    );
    assert_eq!(csv_steps(&run), (1..=good).collect::<Vec<_>>());
    assert_eq!(*pvd_times(&run).last().unwrap(), ck.time);
    let marked = offending(&run, good);
    assert!(!marked.is_empty());
    let (listed, more) = listed_particles(&e);
    // the message lists the first MAX_LISTED of the particles the frame marks, and counts the rest
    let n_listed = marked.len().min(MAX_LISTED);
    assert_eq!(
        listed.len(),
        n_listed,
        "{listed:?} against marked {marked:?}: {e}"
    );
    assert_eq!(more, marked.len() - n_listed, "`and N more` in: {e}");
    let listed_set: BTreeSet<usize> = listed.iter().copied().collect();
    assert_eq!(
        listed_set.len(),
        listed.len(),
        "a particle listed twice: {e}"
    );
    let marked_set: BTreeSet<usize> = marked.iter().copied().collect();
    if marked.len() <= MAX_LISTED {
        assert_eq!(
            listed_set, marked_set,
            "listed and marked particles differ: {e}"
        );
    } else {
        assert!(
            listed_set.is_subset(&marked_set),
            "listed {listed_set:?} are not all marked ({marked:?}): {e}"
        );
    }
    for i in marked.iter().take(3) {
        assert!(listed_set.contains(i), "particle {i} not named: {e}");
    }
    (e, good)
}

/// The particle ids of a step error's list (`particles: 3, 14`, `particles outside: ...`,
/// `largest residuals at fluid particles ...`, up to `)`), and the N of a trailing
/// `and N more`. Fails the test unless the message has exactly one such list of whole numbers.
fn listed_particles(e: &str) -> (Vec<usize>, usize) {
    let markers = [
        "particles outside: ",
        "(particles: ",
        "largest residuals at fluid particles ",
    ];
    let found: Vec<(usize, &str)> = markers
        .iter()
        .flat_map(|m| e.match_indices(m).map(|(at, m)| (at + m.len(), m)))
        .collect();
    assert_eq!(found.len(), 1, "not one particle list in: {e}");
    let rest = &e[found[0].0..];
    let list = &rest[..rest
        .find(')')
        .unwrap_or_else(|| panic!("unclosed list: {e}"))];
    let (ids, more) = match list.split_once(" and ") {
        Some((ids, more)) => {
            let n = more
                .strip_suffix(" more")
                .and_then(|n| n.parse().ok())
                .unwrap_or_else(|| panic!("`{more}` is not `N more`: {e}"));
            (ids, n)
        }
        None => (list, 0),
    };
    let ids = ids
        .split(", ")
        .map(|i| {
            i.parse()
                .unwrap_or_else(|_| panic!("`{i}` is not a particle id in `{list}`: {e}"))
        })
        .collect();
    (ids, more)
}

#[test]
fn a_solve_that_does_not_converge_stops_with_its_particles() {
    let (e, good) = fault(
        PADDLE,
        &["--set", "solver.max_iterations=1"],
        &[
            "did not converge",
            "DIVERGED_ITS",
            "largest residuals at fluid particles",
        ],
    );
    assert_eq!(good, 0, "{e}");
}

#[test]
fn a_non_finite_value_stops_with_its_particles() {
    // a periodic box (nothing can leave) with a blob at 1e308 m/s: its momentum overflows
    let text = r#"dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.01
[domain]
min = [0.0, 0.0]
max = [1.0, 1.0]
periodic = [true, true]
[[phase]]
name = "water"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [1.0, 1.0] }
[[region]]
phase = "water"
geometry = { shape = "box", min = [0.3, 0.3], max = [0.5, 0.5] }
velocity = [1.0e308, 0.0]
[solver]
backend = "native"
"#;
    let (e, _) = fault(
        text,
        &[],
        &["non-finite", "right-hand side", "particles: 33, 34, 43, 44"],
    );
    assert!(e.contains("diverged"), "{e}");
    assert_eq!(listed_particles(&e), (vec![33, 34, 43, 44], 0), "{e}");
}

#[test]
fn a_particle_leaving_the_domain_stops_with_its_particles() {
    let text = PADDLE
        .replace(
            "max = [1.0, 0.8] }",
            "max = [1.0, 0.8] }\nvelocity = [0.0, 40.0]",
        )
        .replace("end_time = 0.04", "end_time = 0.2");
    let (e, good) = fault(&text, &[], &["left the domain", "particles outside: "]);
    assert!(good >= 1, "{e}");
}

/// Checks what a SIGKILL may leave: every VTU parses, the PVD is closed and its frames exist,
/// every CSV row is complete, the newest checkpoint reads.
fn all_files_readable(run: &Path) {
    if !run.exists() {
        return; // killed before it made the folder
    }
    for e in std::fs::read_dir(run).unwrap().flatten() {
        let p = e.path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.ends_with(".vtu") {
            read_vtu(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
    if run.join("frames.pvd").exists() {
        pvd_times(run);
    }
    if run.join("diagnostics.csv").exists() {
        csv_steps(run);
    }
    if !checkpoint::list(run).is_empty() {
        newest(run);
    }
}

/// Pseudo-random numbers from the clock (no assertion depends on them).
fn random_ms(lo: u64, hi: u64, salt: u64) -> u64 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos() as u64;
    let mut x = t ^ salt.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    lo + x % (hi - lo)
}

#[test]
fn files_survive_sigkill_at_random_moments_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(
        dir.path(),
        "paddle.toml",
        &PADDLE
            .replace("end_time = 0.04", "end_time = 0.3")
            .replace("interval = 0.01", "interval = 0.003"),
    );
    let run = dir.path().join("run");
    let n_steps = 300;
    for round in 0..5 {
        let started = !checkpoint::list(&run).is_empty();
        let mut cmd = bin();
        if started {
            cmd.args(["run", "--resume", s(&run), "-q"]);
        } else {
            cmd.args([
                "run",
                &scene,
                "--out",
                s(&run),
                "-q",
                "--force",
                "--checkpoint-every",
                "0.005",
            ]);
        }
        let mut child = cmd
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let ms = random_ms(20, 800, round);
        std::thread::sleep(Duration::from_millis(ms));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        all_files_readable(&run);
        eprintln!(
            "round {round}: SIGKILL after {ms} ms: {} diagnostics rows, checkpoints {:?}",
            // a kill before the first row may leave the folder without diagnostics.csv
            if run.join("diagnostics.csv").exists() {
                csv_steps(&run).len()
            } else {
                0
            },
            checkpoint::list(&run)
                .iter()
                .map(|c| c.0)
                .collect::<Vec<_>>()
        );
    }
    if run.join("diagnostics.csv").exists() {
        // a row cut by a crash mid-write (the kernel does not cut one write, a power cut may)
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(run.join("diagnostics.csv"))
            .unwrap();
        f.write_all(b"999,1.0e-3,").unwrap();
    }
    if checkpoint::list(&run).is_empty() {
        // killed before its first checkpoint: start again (--force: the folder is a run's)
        ok(&[
            "run",
            &scene,
            "--out",
            s(&run),
            "-q",
            "--force",
            "--checkpoint-every",
            "0.005",
        ]);
    } else {
        ok(&["run", "--resume", s(&run), "-q"]);
    }
    assert_continuous(&run, n_steps);
    assert_eq!(newest(&run).step(), n_steps);
    let names: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !names.iter().any(|n| n.ends_with(".tmp")),
        "no temporary files left: {names:?}"
    );
    let listed: Vec<String> = read_pvd(&run.join("frames.pvd"))
        .unwrap()
        .into_iter()
        .map(|e| e.1)
        .collect();
    for n in names.iter().filter(|n| n.ends_with(".vtu")) {
        assert!(listed.contains(n), "{n} is not in frames.pvd");
    }
}

/// A run folder written before the restructuring of issue 16 (tests/data/run_before_restructure:
/// 10 of 20 steps of `bubble_rise` at spacing 0.05) resumes to step 20 with the same bytes the
/// old binary wrote in one uninterrupted run: the final checkpoint whole, and every
/// `diagnostics.csv` column but the `seconds_*` wall times.
#[test]
fn a_checkpoint_from_before_the_restructuring_resumes_to_the_old_bytes() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/run_before_restructure");
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    std::fs::create_dir(&run).unwrap();
    for f in [
        "scene.resolved.toml",
        "checkpoint_000000010.mphck",
        "diagnostics.csv",
    ] {
        std::fs::copy(data.join(f), run.join(f)).unwrap();
    }
    ok(&[
        "run",
        "--resume",
        run.to_str().unwrap(),
        "-q",
        "--end-time",
        "0.002",
    ]);
    let got = std::fs::read(run.join("checkpoint_000000020.mphck")).unwrap();
    let want = std::fs::read(data.join("expected_checkpoint_000000020.mphck")).unwrap();
    assert!(
        got == want,
        "the step-20 checkpoint differs from the old binary's"
    );
    let rows = |p: &Path| -> Vec<Vec<(String, String)>> {
        let mut r = csv::Reader::from_path(p).unwrap();
        let head = r.headers().unwrap().clone();
        r.records()
            .map(|rec| {
                let rec = rec.unwrap();
                head.iter()
                    .zip(rec.iter())
                    .filter(|(h, _)| !h.starts_with("seconds_"))
                    .map(|(h, v)| (h.to_string(), v.to_string()))
                    .collect()
            })
            .collect()
    };
    let (got, want) = (
        rows(&run.join("diagnostics.csv")),
        rows(&data.join("expected_diagnostics.csv")),
    );
    assert_eq!(got.len(), 20);
    assert_eq!(got, want);
}
