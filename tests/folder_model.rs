//! A model-based test of the run folder (issue 13): random sequences of what users do to one
//! folder — run, resume, `kill -9` at a random moment, SIGINT, SIGHUP, a second concurrent
//! process, a corrupted newest checkpoint, a file-size limit — with four invariants checked
//! after every operation:
//!
//! 1. each step appears in `diagnostics.csv` exactly once, 1, 2, ... (a last row cut by a
//!    file-size limit excepted: a resume drops it);
//! 2. each frame time appears once in `frames.pvd`, and every frame it lists exists and parses;
//! 3. a resume uses the newest checkpoint that passes its checksum, and reports a corrupted
//!    newer one as skipped;
//! 4. a final resume reaches the end state of an uninterrupted run bit for bit (particles,
//!    velocities, summed energy flows, and every diagnostics column but the timings).
//!
//! `sequences_of_folder_operations_keep_the_invariants` runs 200 sequences (CI);
//! `folder_operations_soak` (ignored) runs sequences for `MPHFLOW_SOAK_SECONDS` (default 600)
//! and prints how many it ran. A failing sequence prints its seed and operations; rerun one with
//! `MPHFLOW_MODEL_SEED=<seed>`.

mod common;
use common::{pvd_times, stderr, write_scene, TINY_TANK};
use mphflow::output::checkpoint::{self, Checkpoint};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Steps of the scene (end_time 0.04 at dt 1e-3), checkpoints every 5 steps.
const STEPS: usize = 40;

fn scene_text() -> String {
    TINY_TANK
        .replace("end_time = 0.02", "end_time = 0.04")
        .replace(
            "interval = 0.005",
            "interval = 0.003\ncheckpoint_every = 0.005",
        )
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        // splitmix64
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

#[derive(Debug, Clone, Copy)]
enum Op {
    Run { force: bool },
    Resume,
    Kill9 { after_ms: u64 },
    Signal { signal: i32, after_rows: usize },
    Concurrent,
    CorruptNewest,
    FileSizeLimit { extra_bytes: u64 },
}

fn random_op(r: &mut Rng) -> Op {
    match r.below(8) {
        0 => Op::Run {
            force: r.below(2) == 0,
        },
        1 | 2 => Op::Resume,
        3 => Op::Kill9 {
            after_ms: r.below(60),
        },
        4 => Op::Signal {
            signal: if r.below(2) == 0 {
                libc::SIGINT
            } else {
                libc::SIGHUP
            },
            after_rows: 1 + r.below(12) as usize,
        },
        5 => Op::Concurrent,
        6 => Op::CorruptNewest,
        _ => Op::FileSizeLimit {
            extra_bytes: 200 + r.below(4000),
        },
    }
}

struct Folder {
    scene: String,
    run: PathBuf,
}

impl Folder {
    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_mphflow"));
        c.args(args).stdout(Stdio::null()).stderr(Stdio::piped());
        c
    }

    /// `run --resume` if the folder has a checkpoint that passes its checksum, else a fresh
    /// `run --force`.
    fn continue_args(&self) -> Vec<String> {
        let run = self.run.display().to_string();
        if self.newest_valid().is_none() {
            vec![
                "run".into(),
                self.scene.clone(),
                "--out".into(),
                run,
                "--force".into(),
            ]
        } else {
            vec!["run".into(), "--resume".into(), run]
        }
    }

    fn spawn_continue(&self) -> Child {
        let args = self.continue_args();
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        self.command(&args).spawn().unwrap()
    }

    fn run(&self, args: &[&str]) -> Output {
        let o = self.command(args).output().unwrap();
        assert_ne!(o.status.code(), Some(101), "panicked: {}", stderr(&o));
        o
    }

    /// Complete rows' steps (a last row without its newline is left out).
    fn steps(&self) -> Vec<usize> {
        let text = std::fs::read_to_string(self.run.join("diagnostics.csv")).unwrap_or_default();
        let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
        complete
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap().parse().unwrap())
            .collect()
    }

    /// The checkpoint a resume must take: the newest that passes its checksum.
    fn newest_valid(&self) -> Option<usize> {
        checkpoint::latest(&self.run).ok().map(|(c, _)| c.step())
    }

    fn invariants(&self) {
        if !self.run.exists() {
            return;
        }
        let steps = self.steps();
        assert_eq!(
            steps,
            (1..=steps.len()).collect::<Vec<_>>(),
            "invariant 1: each step once, in order"
        );
        if self.run.join("frames.pvd").exists() {
            let t = pvd_times(&self.run);
            assert!(
                t.windows(2).all(|w| w[0] < w[1]),
                "invariant 2: each frame time once: {t:?}"
            );
        }
    }

    /// Invariant 3 on a resume's stderr: it took `expected`, and said it skipped a damaged one.
    fn check_resume_choice(&self, err: &str, expected: Option<usize>, damaged: bool) {
        if let (Some(k), Some(line)) = (
            expected,
            err.lines().find(|l| l.contains("resuming at step")),
        ) {
            assert!(
                line.contains(&format!("resuming at step {k} ")),
                "invariant 3: expected checkpoint {k}: {line}"
            );
            if damaged {
                assert!(
                    err.contains("skipping a damaged checkpoint"),
                    "invariant 3: the damaged checkpoint is not reported: {err}"
                );
            }
        }
    }

    /// Waits until the child has written `rows` more rows than `from`, or has exited.
    fn wait_rows_or_exit(&self, child: &mut Child, from: usize, rows: usize) {
        let start = Instant::now();
        while self.steps().len() < from + rows && child.try_wait().unwrap().is_none() {
            assert!(start.elapsed() < Duration::from_secs(60), "no progress");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn apply(&self, op: Op) {
        let run = self.run.display().to_string();
        let expected = self.newest_valid();
        // a newer checkpoint than the one to take is a damaged one, which must be reported
        let damaged = checkpoint::list(&self.run).last().map(|c| c.0) > expected;
        match op {
            Op::Run { force } => {
                let is_run = self.run.join("scene.resolved.toml").exists()
                    || self.run.join("diagnostics.csv").exists()
                    || self.run.join("frames.pvd").exists();
                let mut args = vec!["run", &self.scene, "--out", &run];
                if force {
                    args.push("--force");
                }
                let before = common::folder_contents(&self.run);
                let o = self.run(&args);
                if is_run && !force {
                    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
                    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
                    assert!(
                        common::folder_contents(&self.run) == before,
                        "a refused run changed the folder"
                    );
                } else {
                    assert!(o.status.success(), "{}", stderr(&o));
                    assert_eq!(self.steps().len(), STEPS);
                }
            }
            Op::Resume => {
                let o = self.run(&["run", "--resume", &run]);
                match expected {
                    None => assert_eq!(o.status.code(), Some(1), "{}", stderr(&o)),
                    Some(_) => {
                        assert!(o.status.success(), "{}", stderr(&o));
                        self.check_resume_choice(&stderr(&o), expected, damaged);
                        assert_eq!(self.steps().len(), STEPS);
                    }
                }
            }
            Op::Kill9 { after_ms } => {
                let mut child = self.spawn_continue();
                std::thread::sleep(Duration::from_millis(after_ms));
                let _ = child.kill();
                let o = child.wait_with_output().unwrap();
                self.check_resume_choice(&stderr(&o), expected, damaged);
            }
            Op::Signal { signal, after_rows } => {
                let from = self.steps().len();
                let mut child = self.spawn_continue();
                self.wait_rows_or_exit(&mut child, from, after_rows);
                // SAFETY: kill(2) on our own child's pid.
                unsafe { libc::kill(child.id() as i32, signal) };
                let o = child.wait_with_output().unwrap();
                let code = o.status.code();
                assert!(
                    code == Some(128 + signal) || code == Some(0),
                    "signal {signal}: {code:?} {}",
                    stderr(&o)
                );
                if code == Some(128 + signal) {
                    let k = self.newest_valid().expect("a checkpoint of the stop");
                    assert_eq!(
                        k,
                        self.steps().len(),
                        "the stop's checkpoint is its last row"
                    );
                }
                self.check_resume_choice(&stderr(&o), expected, damaged);
            }
            Op::Concurrent => {
                let mut first = self.spawn_continue();
                let start = Instant::now();
                // a kill -9 leaves run.lock with a dead PID: wait for the first's own
                let holds = |pid: u32| {
                    std::fs::read_to_string(self.run.join("run.lock"))
                        .is_ok_and(|t| t.trim() == pid.to_string())
                };
                while !holds(first.id())
                    && first.try_wait().unwrap().is_none()
                    && start.elapsed() < Duration::from_secs(30)
                {
                    std::thread::sleep(Duration::from_millis(1));
                }
                let pid = first.id();
                let second = self.run(&["run", "--resume", &run]);
                let still_running = first.try_wait().unwrap().is_none();
                let o = first.wait_with_output().unwrap();
                assert!(o.status.success(), "{}", stderr(&o));
                if still_running {
                    assert_eq!(second.status.code(), Some(1), "{}", stderr(&second));
                    // A holder that is finishing removes run.lock before it releases the lock
                    // (the other order could delete a new holder's PID), so a second run in that
                    // window meets the lock without a PID to name; `first` still runs its exit.
                    let named = stderr(&second).contains(&format!("mphflow process {pid}"));
                    let finishing = stderr(&second)
                        .contains("is in use by another process (it holds the folder's lock)");
                    assert!(named || finishing, "{}", stderr(&second));
                }
                assert_eq!(self.steps().len(), STEPS);
            }
            Op::CorruptNewest => {
                if let Some((_, path)) = checkpoint::list(&self.run).last() {
                    let mut bytes = std::fs::read(path).unwrap();
                    let at = bytes.len() / 2;
                    bytes[at] ^= 0x40;
                    std::fs::write(path, bytes).unwrap();
                }
            }
            Op::FileSizeLimit { extra_bytes } => {
                let largest = std::fs::read_dir(&self.run)
                    .map(|r| {
                        r.flatten()
                            .filter_map(|e| e.metadata().ok().map(|m| m.len()))
                            .max()
                            .unwrap_or(0)
                    })
                    .unwrap_or(0);
                let limit = largest.max(30_000) + extra_bytes;
                let args = self.continue_args();
                let args: Vec<&str> = args.iter().map(String::as_str).collect();
                let mut cmd = self.command(&args);
                common::limit_child(&mut cmd, libc::RLIMIT_FSIZE, limit);
                let o = cmd.output().unwrap();
                let code = o.status.code();
                assert!(
                    code == Some(0) || code == Some(1),
                    "{code:?}: {}",
                    stderr(&o)
                );
                if code == Some(1) {
                    assert!(stderr(&o).contains("File too large"), "{}", stderr(&o));
                }
                self.check_resume_choice(&stderr(&o), expected, damaged);
            }
        }
    }
}

/// The end state of an uninterrupted run: its final checkpoint and its diagnostics without the
/// timing columns.
fn end_state(run: &Path) -> (Checkpoint, Vec<String>) {
    let ck = checkpoint::latest(run).unwrap().0;
    (ck, csv_without_timings(run))
}

fn csv_without_timings(run: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(run.join("diagnostics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !header[i].starts_with("seconds_"))
        .collect();
    text.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

fn assert_same_end(run: &Path, reference: &(Checkpoint, Vec<String>)) {
    let (ck, csv) = end_state(run);
    let (r, rcsv) = reference;
    assert_eq!(ck.step(), r.step(), "invariant 4: end step");
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert!(bits(&ck.x) == bits(&r.x), "invariant 4: positions differ");
    assert!(bits(&ck.u) == bits(&r.u), "invariant 4: velocities differ");
    assert_eq!(
        format!("{:?}", ck.energy_flows),
        format!("{:?}", r.energy_flows),
        "invariant 4: summed energy flows"
    );
    if let Some(i) = (0..csv.len().max(rcsv.len())).find(|&i| csv.get(i) != rcsv.get(i)) {
        panic!(
            "invariant 4: diagnostics row {i} differs:\n  {:?}\n  {:?}",
            csv.get(i),
            rcsv.get(i)
        );
    }
}

/// One random sequence on a fresh folder; panics with the seed and the operations on failure.
fn sequence(dir: &Path, scene: &str, seed: u64, reference: &(Checkpoint, Vec<String>)) {
    let mut r = Rng(seed);
    let n = 3 + r.below(6);
    let ops: Vec<Op> = (0..n).map(|_| random_op(&mut r)).collect();
    let run = dir.join(format!("seq_{seed}"));
    let folder = Folder {
        scene: scene.to_string(),
        run: run.clone(),
    };
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        for op in &ops {
            folder.apply(*op);
            folder.invariants();
        }
        // the final resume (or a fresh run if nothing can be resumed)
        if folder.newest_valid().is_some() {
            let o = folder.run(&["run", "--resume", &run.display().to_string()]);
            assert!(o.status.success(), "{}", stderr(&o));
        } else {
            let o = folder.run(&["run", scene, "--out", &run.display().to_string(), "--force"]);
            assert!(o.status.success(), "{}", stderr(&o));
        }
        folder.invariants();
        assert_same_end(&run, reference);
    }));
    if let Err(e) = result {
        eprintln!("sequence seed {seed} failed; operations: {ops:?}");
        std::panic::resume_unwind(e);
    }
    let _ = std::fs::remove_dir_all(&run);
}

fn setup() -> (tempfile::TempDir, String, (Checkpoint, Vec<String>)) {
    let dir = tempfile::tempdir().unwrap();
    let scene = write_scene(dir.path(), "tank.toml", &scene_text());
    let reference = dir.path().join("reference");
    let o = Command::new(env!("CARGO_BIN_EXE_mphflow"))
        .args(["run", &scene, "--out", reference.to_str().unwrap(), "-q"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let end = end_state(&reference);
    (dir, scene, end)
}

#[test]
fn sequences_of_folder_operations_keep_the_invariants() {
    let (dir, scene, reference) = setup();
    let seeds: Vec<u64> = match std::env::var("MPHFLOW_MODEL_SEED") {
        Ok(s) => vec![s.parse().expect("MPHFLOW_MODEL_SEED is a number")],
        Err(_) => (1..=200).collect(),
    };
    for seed in seeds {
        sequence(dir.path(), &scene, seed, &reference);
    }
}

#[test]
#[ignore = "soak: MPHFLOW_SOAK_SECONDS (default 600) of random sequences"]
fn folder_operations_soak() {
    let (dir, scene, reference) = setup();
    let seconds: u64 = std::env::var("MPHFLOW_SOAK_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600);
    let start = Instant::now();
    let base = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs()
        << 20;
    let mut n = 0u64;
    while start.elapsed() < Duration::from_secs(seconds) {
        sequence(dir.path(), &scene, base + n, &reference);
        n += 1;
    }
    eprintln!(
        "folder_operations_soak: {n} random sequences in {:.0} s, every invariant held",
        start.elapsed().as_secs_f64()
    );
}
