//! A run folder belongs to one run, and nothing a user does to it loses a run (issue 13):
//!
//! * a fresh run into an earlier run's folder is refused (naming `--resume` and `--force`)
//!   without touching it; `--force` replaces that run's files, and no old frame is left;
//! * a resume keeps the checkpoint it resumes from;
//! * a second process on a folder is refused with the PID of the one that holds it;
//! * a checkpoint from elsewhere (another scene, or a renamed file) is refused, naming the
//!   difference, without touching the folder;
//! * a run of 10⁹ steps starts (nothing is kept per step) and an absurd step count is refused
//!   before anything is written;
//! * SIGHUP checkpoints like SIGTERM; a second SIGINT says what the folder keeps; a file-size
//!   limit is reported with the step and a checkpoint; a closed stdout ends `check` quietly;
//! * resuming a finished run says so and changes nothing.

mod common;
use common::{
    bin, csv_steps, folder_contents, kill, output, pvd_times, s, spawn, stderr, wait_for_rows,
    write_scene, TINY_TANK,
};
use mphflow::output::checkpoint;
use std::path::Path;
use std::process::Stdio;

fn steps_of_checkpoints(dir: &Path) -> Vec<usize> {
    checkpoint::list(dir).into_iter().map(|c| c.0).collect()
}

#[test]
fn a_second_run_into_a_run_folder_is_refused_unless_forced() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", TINY_TANK);
    let run = dir.path().join("run");
    let o = output(&["run", &scene, "--out", s(&run), "-q"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = folder_contents(&run);
    let o = output(&["run", &scene, "--out", s(&run), "-q", "--end-time", "0.01"]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("holds an earlier run")
            && e.contains("through step 20")
            && e.contains(&format!("--resume {}", run.display()))
            && e.contains("--force"),
        "{e}"
    );
    assert!(
        folder_contents(&run) == before,
        "a refusal changed the folder"
    );
    // --force replaces the run: 10 rows, and every frame left is one of the PVD's
    let o = output(&[
        "run",
        &scene,
        "--out",
        s(&run),
        "-q",
        "--end-time",
        "0.01",
        "--force",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(csv_steps(&run), (1..=10).collect::<Vec<_>>());
    let listed = mphflow::output::read_pvd(&run.join("frames.pvd")).unwrap();
    let frames: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".vtu"))
        .collect();
    assert_eq!(frames.len(), listed.len(), "{frames:?} vs {listed:?}");
    assert_eq!(steps_of_checkpoints(&run), [10]);
}

#[test]
fn a_resume_keeps_the_checkpoint_it_resumes_from() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", TINY_TANK);
    let run = dir.path().join("run");
    let o = output(&[
        "run",
        &scene,
        "--out",
        s(&run),
        "-q",
        "--checkpoint-every",
        "0.005",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(steps_of_checkpoints(&run), [15, 20]);
    // resume towards a far end time and kill it once it has taken a step, long before the
    // next checkpoint (0.005 s = 5 steps later would be the first)
    let mut child = spawn(&[
        "run",
        "--resume",
        s(&run),
        "-q",
        "--end-time",
        "1000",
        "--checkpoint-every",
        "100",
    ]);
    wait_for_rows(&run, 21);
    child.kill().unwrap();
    child.wait().unwrap();
    // be4232f removed every checkpoint but the oldest right after "resuming at step 20"
    let left = steps_of_checkpoints(&run);
    assert!(left.contains(&20), "checkpoints left: {left:?}");
    let o = output(&["run", "--resume", s(&run), "-q", "--end-time", "0.03"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(csv_steps(&run), (1..=30).collect::<Vec<_>>());
}

#[test]
fn a_second_process_on_a_run_folder_is_refused_with_the_pid_that_holds_it() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", TINY_TANK);
    let run = dir.path().join("run");
    let mut first = spawn(&["run", &scene, "--out", s(&run), "-q", "--end-time", "1000"]);
    wait_for_rows(&run, 3);
    let holder = format!("mphflow process {}", first.id());
    for args in [
        vec!["run", "--resume", s(&run), "-q"],
        vec!["run", &scene, "--out", s(&run), "-q", "--force"],
    ] {
        let o = output(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        let e = stderr(&o);
        assert!(e.contains("is in use by") && e.contains(&holder), "{e}");
    }
    kill(&first, libc::SIGINT);
    let status = first.wait().unwrap();
    assert_eq!(status.code(), Some(130));
    let k = checkpoint::latest(&run).unwrap().0.step();
    assert_eq!(csv_steps(&run), (1..=k).collect::<Vec<_>>());
    assert!(
        !run.join("run.lock").exists(),
        "the PID file outlived the run"
    );
    // the lock ended with the process, so the folder resumes
    let end = format!("{}", (k + 3) as f64 * 1e-3);
    let o = output(&["run", "--resume", s(&run), "-q", "--end-time", &end]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(csv_steps(&run), (1..=k + 3).collect::<Vec<_>>());
}

#[test]
fn a_checkpoint_from_elsewhere_is_refused_and_the_folder_is_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let a = write_scene(dir.path(), "a.toml", TINY_TANK);
    let b = write_scene(
        dir.path(),
        "b.toml",
        &TINY_TANK.replace("shear_viscosity = 0.1", "shear_viscosity = 0.2"),
    );
    let run_a = dir.path().join("a");
    let run_b = dir.path().join("b");
    for (scene, run, end) in [(&a, &run_a, "0.01"), (&b, &run_b, "0.007")] {
        let o = output(&["run", scene, "--out", s(run), "-q", "--end-time", end]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let theirs = checkpoint::checkpoint_path(&run_b, 7);
    // another scene's checkpoint, named as the newest of this folder
    std::fs::copy(&theirs, checkpoint::checkpoint_path(&run_a, 12)).unwrap();
    let before = folder_contents(&run_a);
    let o = output(&["run", "--resume", s(&run_a), "-q", "--end-time", "0.02"]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("was not written by the run of") && e.contains("header holds step 7"),
        "{e}"
    );
    assert!(
        folder_contents(&run_a) == before,
        "the refusal changed the folder"
    );
    // the same, under its own step number: the scene differs
    std::fs::remove_file(checkpoint::checkpoint_path(&run_a, 12)).unwrap();
    std::fs::copy(&theirs, checkpoint::checkpoint_path(&run_a, 7)).unwrap();
    std::fs::remove_file(checkpoint::checkpoint_path(&run_a, 10)).unwrap();
    let before = folder_contents(&run_a);
    let o = output(&["run", "--resume", s(&run_a), "-q", "--end-time", "0.02"]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("scene hash") && e.contains("shear_viscosity"),
        "{e}"
    );
    assert!(
        folder_contents(&run_a) == before,
        "the refusal changed the folder"
    );
}

#[test]
fn a_billion_steps_start_and_an_absurd_step_count_is_refused_before_any_write() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", TINY_TANK);
    // 10⁹ steps: be4232f died allocating 32 GB for a per-step history before step 1
    let run = dir.path().join("long");
    let child = spawn(&[
        "run",
        &scene,
        "--out",
        s(&run),
        "-q",
        "--end-time",
        "10000",
        "--set",
        "dt=1e-5",
    ]);
    wait_for_rows(&run, 3);
    kill(&child, libc::SIGTERM);
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(143), "{}", stderr(&o));
    // dt = 1e-300: be4232f panicked with "capacity overflow"
    let run = dir.path().join("absurd");
    let o = output(&["run", &scene, "--out", s(&run), "-q", "--set", "dt=1e-300"]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("dt") && e.contains("steps"), "{e}");
    assert!(!run.exists(), "a refused run wrote its folder");
}

#[test]
fn sighup_checkpoints_like_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", TINY_TANK);
    let run = dir.path().join("run");
    let child = spawn(&["run", &scene, "--out", s(&run), "-q", "--end-time", "1000"]);
    wait_for_rows(&run, 3);
    kill(&child, libc::SIGHUP);
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(129), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("interrupted by signal 1"),
        "{}",
        stderr(&o)
    );
    let k = checkpoint::latest(&run).unwrap().0.step();
    assert_eq!(csv_steps(&run), (1..=k).collect::<Vec<_>>());
    assert_eq!(*pvd_times(&run).last().unwrap(), k as f64 * 1e-3);
}

#[test]
fn a_second_sigint_stops_at_once_and_says_what_the_folder_keeps() {
    let dir = tempfile::tempdir().unwrap();
    // 40,000 fluid particles: a step lasts long enough (about 0.15 s) for both signals to land
    // in one
    let scene = write_scene(
        dir.path(),
        "tank.toml",
        &TINY_TANK.replace("spacing = 0.1", "spacing = 0.005"),
    );
    let run = dir.path().join("run");
    let child = spawn(&[
        "run",
        &scene,
        "--out",
        s(&run),
        "-q",
        "--end-time",
        "1000",
        "--checkpoint-every",
        "0.002",
        "--set",
        "domain.min=[-0.05,-0.05]",
        "--set",
        "domain.max=[1.05,1.05]",
    ]);
    wait_for_rows(&run, 3);
    kill(&child, libc::SIGINT);
    // long enough that the two signals are not merged into one pending SIGINT (with 2 ms the
    // second was sometimes lost on a loaded machine), short against the step
    std::thread::sleep(std::time::Duration::from_millis(40));
    kill(&child, libc::SIGINT);
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
    let e = stderr(&o);
    // be4232f exited here printing nothing
    assert!(
        e.contains("second SIGINT") && e.contains("keeps checkpoint") && e.contains("--resume"),
        "{e}"
    );
    let k = checkpoint::latest(&run).unwrap().0.step();
    assert!(k >= 2, "{k}");
    assert!(e.contains(&format!("(step {k})")), "{e}");
    let end = format!("{}", (k + 2) as f64 * 1e-3);
    let o = output(&["run", "--resume", s(&run), "-q", "--end-time", &end]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(csv_steps(&run), (1..=k + 2).collect::<Vec<_>>());
}

#[test]
fn a_file_size_limit_is_reported_with_a_checkpoint_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    // frames only at the start, so diagnostics.csv is the file that grows
    let scene = write_scene(
        dir.path(),
        "tank.toml",
        &TINY_TANK.replace("interval = 0.005", "interval = 100.0"),
    );
    let run = dir.path().join("run");
    let limit: u64 = 60_000;
    let mut cmd = bin();
    cmd.args(["run", &scene, "--out", s(&run), "-q", "--end-time", "1000"]);
    common::limit_child(&mut cmd, libc::RLIMIT_FSIZE, limit);
    let o = cmd.output().unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("writing the output of step") && e.contains("File too large"),
        "{e}"
    );
    let ck = checkpoint::latest(&run).unwrap().0;
    assert!(
        e.contains(&format!("of step {} is written", ck.step())),
        "{e}"
    );
    assert!(ck.step() > 10, "{}", ck.step());
    // the cut row is dropped on resume, and the run goes on
    let end = format!("{}", (ck.step() + 5) as f64 * 1e-3);
    let o = output(&["run", "--resume", s(&run), "-q", "--end-time", &end]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(csv_steps(&run), (1..=ck.step() + 5).collect::<Vec<_>>());
}

#[test]
fn a_closed_stdout_ends_check_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", TINY_TANK);
    let mut child = bin()
        .args(["check", &scene])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // the reader goes away before check prints
    let o = child.wait_with_output().unwrap();
    let e = stderr(&o);
    assert!(!e.contains("panicked") && !e.contains("Broken pipe"), "{e}");
    assert_ne!(o.status.code(), Some(101));
}

#[test]
fn resuming_a_finished_run_says_so_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", TINY_TANK);
    let run = dir.path().join("run");
    let o = output(&["run", &scene, "--out", s(&run), "-q"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = folder_contents(&run);
    let o = output(&["run", "--resume", s(&run)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("had already finished") && stderr(&o).contains("step 20"),
        "{}",
        stderr(&o)
    );
    assert!(folder_contents(&run) == before, "the folder changed");
    // a row cut by a crash after the end is still dropped
    use std::io::Write;
    std::fs::OpenOptions::new()
        .append(true)
        .open(run.join("diagnostics.csv"))
        .unwrap()
        .write_all(b"21,2.1e-2,")
        .unwrap();
    let o = output(&["run", "--resume", s(&run), "-q"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(csv_steps(&run), (1..=20).collect::<Vec<_>>());
    assert!(folder_contents(&run) == before, "only the cut row may go");
}

#[test]
fn run_prints_checks_warnings_at_the_start() {
    let dir = tempfile::tempdir().unwrap();
    // the region lies inside the wall: the phase has no particles, which `check` warns about
    let scene = write_scene(
        dir.path(),
        "tank.toml",
        &TINY_TANK.replace(
            "[[region]]",
            "[[phase]]\nname = \"gas\"\ndensity = 1.0\nshear_viscosity = 1e-3\nbulk_modulus = 1e3\nbulk_viscosity = 1.0\n\n[[region]]\nphase = \"gas\"\ngeometry = { shape = \"box\", min = [-0.3, 0.0], max = [-0.1, 0.5] }\n\n[[region]]",
        ),
    );
    let check = output(&["check", &scene]);
    assert!(
        String::from_utf8_lossy(&check.stdout).contains("has no particles"),
        "{}",
        String::from_utf8_lossy(&check.stdout)
    );
    let run = dir.path().join("run");
    let o = output(&["run", &scene, "--out", s(&run), "-q", "--end-time", "0.002"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("warning: phase `gas` has no particles"),
        "{}",
        stderr(&o)
    );
    let o = output(&["run", &scene, "--out", s(&run), "-q", "--strict", "--force"]);
    assert_eq!(o.status.code(), Some(1));
}
