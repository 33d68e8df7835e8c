//! Runs of `mphflow run` as child processes, for `mphflow batch` and `mphflow sweep`.
//!
//! Each run is a separate process of this binary with `RAYON_NUM_THREADS` set to its share of the
//! cores ([`threads_per_run`]), so runs in parallel do not compete for threads and a run alone
//! (`sweep --timing`, `--jobs 1`) gets every core, as `mphflow run` would. A crash (or an abort
//! inside PETSc) ends only its run.
//! Its stdout and stderr go to a log file; its run folder is read back afterwards
//! ([`read_diagnostics`], [`final_phase_observables`]).

use crate::diagnostics::column;
use anyhow::{Context, Result};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// How one child process ended.
#[derive(Debug, Clone)]
pub struct ChildOutcome {
    /// Exit status 0.
    pub ok: bool,
    /// Wall time of the whole process (setup, stepping, output).
    pub wall: Duration,
    /// Peak resident memory of the child (KiB, `ru_maxrss` from `wait4`); `None` off Unix.
    pub peak_rss_kib: Option<u64>,
    /// First line of the child's error message (or how it died), when it failed.
    pub reason: Option<String>,
}

/// Rayon threads for each of `jobs` runs at a time on `cores` cores: `cores / jobs`, at least 1.
/// Before 2026-12-17 every child had one thread, so `sweep --timing` measured mphflow's own
/// (Rayon-parallel) stages and the native CG on one core, against a `mphflow run` on all.
pub fn threads_per_run(cores: usize, jobs: usize) -> usize {
    (cores / jobs.max(1)).max(1)
}

/// Runs `exe args...` with `threads` rayon threads, stdout and stderr into `log`, and waits for
/// it.
pub fn run_child(
    exe: &Path,
    args: &[OsString],
    log: &Path,
    threads: usize,
) -> Result<ChildOutcome> {
    let file = std::fs::File::create(log)
        .with_context(|| format!("cannot create the log file {}", log.display()))?;
    let err = file
        .try_clone()
        .context("duplicating the log file handle")?;
    let start = Instant::now();
    let child = Command::new(exe)
        .args(args)
        .env("RAYON_NUM_THREADS", threads.max(1).to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::from(file))
        .stderr(Stdio::from(err))
        .spawn()
        .with_context(|| format!("cannot start {}", exe.display()))?;
    let (status, peak_rss_kib) = wait_with_rusage(child)?;
    let wall = start.elapsed();
    let reason = if status.success() {
        None
    } else {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        Some(error_line(&text).unwrap_or_else(|| describe_status(status)))
    };
    Ok(ChildOutcome {
        ok: status.success(),
        wall,
        peak_rss_kib,
        reason,
    })
}

/// The first `mphflow: error: ...` message in a child's output, condensed ([`condense`]).
pub fn error_line(log: &str) -> Option<String> {
    let mut lines = log
        .lines()
        .skip_while(|l| !l.starts_with("mphflow: error: "));
    let first = lines.next()?.strip_prefix("mphflow: error: ")?;
    let rest: Vec<&str> = lines.take_while(|l| !l.starts_with("mphflow:")).collect();
    Some(condense(&format!("{first}\n{}", rest.join("\n"))))
}

/// A multi-line error message on one line: its first line, then its other message lines
/// joined by ": " (a TOML error's source snippet is left out), at most 300 characters.
pub fn condense(message: &str) -> String {
    let snippet = |t: &str| {
        t.starts_with('|')
            || t.split_once(" |")
                .is_some_and(|(n, _)| n.parse::<u32>().is_ok())
    };
    let mut lines = message.lines();
    let mut text = lines.next().unwrap_or("").trim().to_string();
    for l in lines {
        let t = l.trim();
        if !t.is_empty() && !snippet(t) {
            text.push_str(": ");
            text.push_str(t);
        }
    }
    if text.chars().count() > 300 {
        text = text.chars().take(297).collect::<String>() + "...";
    }
    text
}

fn describe_status(status: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            return format!("killed by signal {sig}");
        }
    }
    match status.code() {
        Some(c) => format!("exit status {c} without an error message"),
        None => "ended without an exit status".into(),
    }
}

/// Waits for `child` with `wait4`, which also reports its peak resident set size.
#[cfg(unix)]
fn wait_with_rusage(child: std::process::Child) -> Result<(ExitStatus, Option<u64>)> {
    use std::os::unix::process::ExitStatusExt;
    let pid = child.id() as libc::pid_t;
    let mut status: libc::c_int = 0;
    // SAFETY: rusage is plain old data; all-zero is a valid value.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    loop {
        // SAFETY: pid is our own unreaped child; status and usage are valid for writes.
        let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
        if r == pid {
            break;
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e).context("waiting for a run process");
        }
    }
    // The child is reaped; `Child` has no destructor that would wait again.
    drop(child);
    // ru_maxrss is in KiB on Linux.
    let rss = u64::try_from(usage.ru_maxrss).ok().filter(|v| *v > 0);
    Ok((ExitStatus::from_raw(status), rss))
}

#[cfg(not(unix))]
fn wait_with_rusage(mut child: std::process::Child) -> Result<(ExitStatus, Option<u64>)> {
    Ok((child.wait().context("waiting for a run process")?, None))
}

/// Runs `work(i, item)` for every item on up to `jobs` threads; `done(i, &result)` is called on
/// the calling thread as each finishes. Results come back in item order.
pub fn run_parallel<T: Sync, R: Send>(
    items: &[T],
    jobs: usize,
    work: impl Fn(usize, &T) -> R + Sync,
    mut done: impl FnMut(usize, &R),
) -> Vec<R> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let next = AtomicUsize::new(0);
    let (tx, rx) = std::sync::mpsc::channel::<(usize, R)>();
    let mut results: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    std::thread::scope(|s| {
        for _ in 0..jobs.clamp(1, items.len().max(1)) {
            let tx = tx.clone();
            let (next, work) = (&next, &work);
            s.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(item) = items.get(i) else { break };
                if tx.send((i, work(i, item))).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        for (i, r) in rx {
            done(i, &r);
            results[i] = Some(r);
        }
    });
    results
        .into_iter()
        .map(|r| r.expect("every item was run"))
        .collect()
}

/// What a run folder's `diagnostics.csv` says.
#[derive(Debug, Clone, Default)]
pub struct RunDiagnostics {
    /// Steps written (the last row's `step`).
    pub steps: usize,
    /// Simulated time of the last row (s).
    pub time: f64,
    /// Mean and largest solver iterations per step.
    pub iterations_mean: f64,
    pub iterations_max: usize,
    /// Mean inner iterations per step (`solver_inner_iterations`: the pressure-Schur
    /// preconditioner's solves with `S`; 0 when the column is absent).
    pub inner_iterations_mean: f64,
    /// `total_h` of the last row.
    pub final_total_h: f64,
    /// Summed `seconds_<stage>` columns, in file order (stage name without `seconds_`).
    pub stage_seconds: Vec<(String, f64)>,
    /// `ksp_type+pc_type` of the last row (the solver actually used).
    pub method: String,
}

impl RunDiagnostics {
    /// Seconds spent in the step stages, summed.
    pub fn step_seconds(&self) -> f64 {
        self.stage_seconds.iter().map(|s| s.1).sum()
    }
}

/// Reads a run folder's `diagnostics.csv` (an empty file gives zero steps).
pub fn read_diagnostics(run_dir: &Path) -> Result<RunDiagnostics> {
    let path = run_dir.join("diagnostics.csv");
    let mut r =
        csv::Reader::from_path(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let header = r.headers()?.clone();
    let col = |name: &str| header.iter().position(|h| h == name);
    let mut d = RunDiagnostics::default();
    if header.is_empty() {
        return Ok(d);
    }
    let need = |name: &str| {
        col(name).with_context(|| format!("{} has no `{name}` column", path.display()))
    };
    let (c_step, c_time, c_its, c_h) = (
        need(column::STEP)?,
        need(column::TIME)?,
        need(column::SOLVER_ITERATIONS)?,
        need(column::TOTAL_H)?,
    );
    let stages: Vec<(usize, String)> = header
        .iter()
        .enumerate()
        .filter_map(|(i, h)| Some((i, h.strip_prefix(column::SECONDS_PREFIX)?.to_string())))
        .collect();
    d.stage_seconds = stages.iter().map(|(_, n)| (n.clone(), 0.0)).collect();
    let (c_ksp, c_pc) = (col(column::KSP_TYPE), col(column::PC_TYPE));
    let c_inner = col(column::SOLVER_INNER_ITERATIONS);
    let mut rows = 0usize;
    let mut its_sum = 0usize;
    let mut inner_sum = 0.0;
    for rec in r.records() {
        let rec = rec.with_context(|| format!("reading {}", path.display()))?;
        let num = |c: usize| -> Result<f64> {
            let f = rec.get(c).unwrap_or("");
            f.trim()
                .parse::<f64>()
                .with_context(|| format!("{}: `{f}` is not a number", path.display()))
        };
        d.steps = num(c_step)? as usize;
        d.time = num(c_time)?;
        d.final_total_h = num(c_h)?;
        let its = num(c_its)? as usize;
        its_sum += its;
        d.iterations_max = d.iterations_max.max(its);
        if let Some(c) = c_inner {
            inner_sum += num(c)?;
        }
        if let (Some(k), Some(p)) = (c_ksp, c_pc) {
            d.method = format!("{}+{}", rec.get(k).unwrap_or(""), rec.get(p).unwrap_or(""));
        }
        for (k, (c, _)) in stages.iter().enumerate() {
            d.stage_seconds[k].1 += num(*c).unwrap_or(0.0);
        }
        rows += 1;
    }
    if rows > 0 {
        d.iterations_mean = its_sum as f64 / rows as f64;
        d.inner_iterations_mean = inner_sum / rows as f64;
    }
    Ok(d)
}

/// Centroid and mean velocity of one phase's particles in a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseObservables {
    /// The frame read.
    pub frame: PathBuf,
    /// Particles of the phase in it.
    pub particles: usize,
    /// Mean position (`dim` components).
    pub centroid: Vec<f64>,
    /// Mean velocity (`dim` components).
    pub mean_velocity: Vec<f64>,
}

/// The last frame of a run folder: the last `DataSet` of `frames.pvd` (rewritten by every run,
/// so frames left from an earlier, longer run in the same folder are not picked up).
pub fn last_frame(run_dir: &Path) -> Result<PathBuf> {
    let pvd = run_dir.join("frames.pvd");
    let text =
        std::fs::read_to_string(&pvd).with_context(|| format!("cannot read {}", pvd.display()))?;
    let file = text
        .lines()
        .filter(|l| l.contains("<DataSet"))
        .filter_map(|l| l.split_once(" file=\"")?.1.split_once('"').map(|f| f.0))
        .next_back()
        .with_context(|| format!("{} lists no frame", pvd.display()))?;
    Ok(run_dir.join(file))
}

/// Centroid and mean velocity of the particles with `type == type_id` in the last frame (which
/// must hold the `velocity` and `type` fields).
pub fn final_phase_observables(
    run_dir: &Path,
    type_id: usize,
    dim: usize,
) -> Result<PhaseObservables> {
    let frame = last_frame(run_dir)?;
    let data =
        crate::output::read_vtu(&frame).with_context(|| format!("reading {}", frame.display()))?;
    let field = |name: &str| {
        data.field(name)
            .with_context(|| format!("{} has no `{name}` field", frame.display()))
    };
    let types = match &field("type")?.values {
        crate::output::FieldData::I32(v) => v.clone(),
        crate::output::FieldData::F64(v) => v.iter().map(|t| *t as i32).collect(),
    };
    let velocity = match &field("velocity")?.values {
        crate::output::FieldData::F64(v) => v.clone(),
        crate::output::FieldData::I32(v) => v.iter().map(|u| *u as f64).collect(),
    };
    anyhow::ensure!(
        types.len() == data.points.len() && velocity.len() == 3 * data.points.len(),
        "{}: field sizes do not match the point count",
        frame.display()
    );
    let mut centroid = vec![0.0; dim];
    let mut mean_velocity = vec![0.0; dim];
    let mut n = 0usize;
    for (i, p) in data.points.iter().enumerate() {
        if types[i] != type_id as i32 {
            continue;
        }
        for k in 0..dim {
            centroid[k] += p[k];
            mean_velocity[k] += velocity[3 * i + k];
        }
        n += 1;
    }
    anyhow::ensure!(
        n > 0,
        "{} has no particle of type {type_id}",
        frame.display()
    );
    for v in centroid.iter_mut().chain(mean_velocity.iter_mut()) {
        *v /= n as f64;
    }
    Ok(PhaseObservables {
        frame,
        particles: n,
        centroid,
        mean_velocity,
    })
}

/// A file or folder name from free text: letters, digits, `.`, `-`, `_`, `+`; others become `_`.
pub fn safe_name(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-+".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_line_takes_the_first_message_line() {
        let log = "mphflow: 2D ...\nmphflow: error: bad.toml:3: unknown key `x`\nmphflow: done\n";
        assert_eq!(
            error_line(log).as_deref(),
            Some("bad.toml:3: unknown key `x`")
        );
        assert_eq!(error_line("nothing"), None);
        let toml = "mphflow: error: b.toml: TOML parse error at line 4, column 1\n  |\n4 | x = 2\n  | ^\nunknown field `x`\n";
        assert_eq!(
            error_line(toml).as_deref(),
            Some("b.toml: TOML parse error at line 4, column 1: unknown field `x`")
        );
    }

    #[test]
    fn a_run_gets_its_share_of_the_cores() {
        assert_eq!(threads_per_run(2, 1), 2);
        assert_eq!(threads_per_run(2, 2), 1);
        assert_eq!(threads_per_run(2, 5), 1);
        assert_eq!(threads_per_run(16, 3), 5);
        assert_eq!(threads_per_run(4, 0), 4);
        // and the child process sees it
        let dir = std::env::temp_dir().join(format!("mphflow-child-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("env.log");
        let args: Vec<OsString> = vec!["-c".into(), "echo threads=$RAYON_NUM_THREADS".into()];
        let outcome = run_child(Path::new("/bin/sh"), &args, &log, 3).unwrap();
        assert!(outcome.ok);
        assert_eq!(std::fs::read_to_string(&log).unwrap().trim(), "threads=3");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn parallel_results_keep_their_order() {
        let items: Vec<usize> = (0..17).collect();
        let mut seen = 0;
        let out = run_parallel(&items, 3, |i, x| i * 10 + x, |_, _| seen += 1);
        assert_eq!(seen, 17);
        assert_eq!(out, (0..17).map(|i| 11 * i).collect::<Vec<_>>());
        assert!(run_parallel(&[] as &[u8], 4, |_, _| 0, |_, _| {}).is_empty());
    }

    #[test]
    fn safe_names() {
        assert_eq!(safe_name("dt=1e-4 cg+gamg/x"), "dt_1e-4_cg+gamg_x");
    }
}
