//! `mphflow batch`: several scenes run as `mphflow run` child processes, up to `jobs` at a time,
//! each into `OUT/<scene stem>/`, then `OUT/summary.md` and `OUT/summary.csv`. A failing scene
//! does not stop the others.

use crate::commands::child::{
    read_diagnostics, run_child, run_parallel, threads_per_run, ChildOutcome, RunDiagnostics,
};
use anyhow::{Context, Result};
use std::ffi::OsString;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// What `mphflow batch` runs.
#[derive(Debug, Clone)]
pub struct BatchOptions {
    /// Scene files, in order.
    pub scenes: Vec<PathBuf>,
    /// Output folder: one run folder per scene plus the summaries.
    pub out: PathBuf,
    /// Runs at a time.
    pub jobs: usize,
    /// `--set` overrides for every scene.
    pub set: Vec<String>,
    /// `--solver` for every scene.
    pub solver: Option<String>,
    /// Rerun into an existing `out` (passed to every run as `--force`).
    pub force: bool,
    /// PETSc options for every scene.
    pub petsc_options: Vec<String>,
    /// Show a progress bar (otherwise one line per finished scene).
    pub progress: bool,
}

/// One scene's line of the summary.
#[derive(Debug, Clone)]
pub struct BatchRow {
    /// Scene file stem (also the run folder's name).
    pub name: String,
    pub scene: PathBuf,
    pub run_dir: PathBuf,
    pub outcome: ChildOutcome,
    /// The run folder's diagnostics, if it has any.
    pub diagnostics: Option<RunDiagnostics>,
}

impl BatchRow {
    pub fn status(&self) -> &'static str {
        if self.outcome.ok {
            "ok"
        } else {
            "failed"
        }
    }
}

/// Expands folders to their `*.toml` files (sorted); files are kept as given. Fails on a
/// missing path, an empty folder or two scenes with the same stem (they would share a folder).
pub fn expand_scenes(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut scenes = vec![];
    for p in inputs {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot read the folder {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.is_file() && f.extension().is_some_and(|e| e == "toml"))
                .collect();
            anyhow::ensure!(!found.is_empty(), "{} holds no *.toml scene", p.display());
            found.sort();
            scenes.extend(found);
        } else {
            anyhow::ensure!(p.is_file(), "scene {} does not exist", p.display());
            scenes.push(p.clone());
        }
    }
    anyhow::ensure!(!scenes.is_empty(), "no scene given");
    let mut seen = std::collections::BTreeMap::new();
    for s in &scenes {
        let stem = stem(s);
        if let Some(other) = seen.insert(stem.clone(), s.clone()) {
            anyhow::bail!(
                "{} and {} would both run into the folder `{stem}`; rename one",
                other.display(),
                s.display()
            );
        }
    }
    Ok(scenes)
}

fn stem(p: &Path) -> String {
    crate::commands::child::safe_name(
        &p.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "scene".into()),
    )
}

/// Runs every scene and returns the rows in scene order (also writes nothing; see
/// [`write_summary`]). `done` sees each row as it finishes.
pub fn run_batch(opts: &BatchOptions, mut done: impl FnMut(&BatchRow)) -> Result<Vec<BatchRow>> {
    crate::output::run_folder::check_batch_folder(&opts.out, "batch", opts.force)?;
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let exe = std::env::current_exe().context("cannot locate the mphflow executable")?;
    let threads = threads_per_run(default_jobs(), opts.jobs.min(opts.scenes.len()));
    let work = |_: usize, scene: &PathBuf| -> BatchRow {
        let name = stem(scene);
        let run_dir = opts.out.join(&name);
        let mut args: Vec<OsString> = vec!["run".into(), scene.into(), "--out".into()];
        args.push(run_dir.clone().into());
        if opts.force {
            args.push("--force".into());
        }
        for s in &opts.set {
            args.push("--set".into());
            args.push(s.into());
        }
        if let Some(b) = &opts.solver {
            args.push("--solver".into());
            args.push(b.into());
        }
        if !opts.petsc_options.is_empty() {
            args.push("--".into());
            args.extend(opts.petsc_options.iter().map(OsString::from));
        }
        let log = opts.out.join(format!("{name}.log"));
        let outcome = run_child(&exe, &args, &log, threads).unwrap_or_else(|e| ChildOutcome {
            ok: false,
            wall: Default::default(),
            peak_rss_kib: None,
            reason: Some(format!("{e:#}")),
        });
        let diagnostics = read_diagnostics(&run_dir).ok();
        BatchRow {
            name,
            scene: scene.clone(),
            run_dir,
            outcome,
            diagnostics,
        }
    };
    Ok(run_parallel(&opts.scenes, opts.jobs, work, |_, r| done(r)))
}

/// Writes `summary.md` and `summary.csv` into `dir`; returns their paths.
pub fn write_summary(dir: &Path, rows: &[BatchRow]) -> Result<Vec<PathBuf>> {
    let mut csv = csv::Writer::from_writer(Vec::new());
    csv.write_record([
        "scene",
        "file",
        "status",
        "steps",
        "simulated_time",
        "wall_seconds",
        "iterations_mean",
        "iterations_max",
        "final_total_h",
        "peak_rss_mib",
        "run_dir",
        "reason",
    ])?;
    let failed = rows.iter().filter(|r| !r.outcome.ok).count();
    let mut md = format!(
        "# mphflow batch\n\n{} scenes, {} ok, {failed} failed. Energies are `total_h` of the last \
         `diagnostics.csv` row; wall time is the whole `mphflow run` process.\n\n\
         | scene | status | steps | simulated time (s) | wall (s) | iterations mean / max | final H | peak memory (MiB) | exit reason |\n\
         |---|---|---|---|---|---|---|---|---|\n",
        rows.len(),
        rows.len() - failed
    );
    for r in rows {
        let d = r.diagnostics.clone().unwrap_or_default();
        let has = r.diagnostics.as_ref().is_some_and(|d| d.steps > 0);
        let opt = |v: String| if has { v } else { String::new() };
        let rss = r
            .outcome
            .peak_rss_kib
            .map(|k| format!("{:.1}", k as f64 / 1024.0))
            .unwrap_or_default();
        let reason = r.outcome.reason.clone().unwrap_or_default();
        csv.write_record([
            r.name.clone(),
            r.scene.display().to_string(),
            r.status().into(),
            opt(d.steps.to_string()),
            opt(format!("{}", d.time)),
            format!("{:.3}", r.outcome.wall.as_secs_f64()),
            opt(format!("{:.2}", d.iterations_mean)),
            opt(d.iterations_max.to_string()),
            opt(format!("{:e}", d.final_total_h)),
            rss.clone(),
            r.run_dir.display().to_string(),
            reason.clone(),
        ])?;
        writeln!(
            md,
            "| {} | {} | {} | {} | {:.2} | {} | {} | {rss} | {} |",
            r.name,
            if r.outcome.ok { "ok" } else { "**failed**" },
            opt(d.steps.to_string()),
            opt(format!("{:.6}", d.time)),
            r.outcome.wall.as_secs_f64(),
            opt(format!("{:.1} / {}", d.iterations_mean, d.iterations_max)),
            opt(format!("{:.6e}", d.final_total_h)),
            reason.replace('|', "/"),
        )?;
    }
    let csv_bytes = csv.into_inner().context("writing summary.csv")?;
    let files = [
        (dir.join("summary.md"), md.into_bytes()),
        (dir.join("summary.csv"), csv_bytes),
    ];
    for (path, bytes) in &files {
        crate::output::write_atomic(path, |f| std::io::Write::write_all(f, bytes))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(files.into_iter().map(|f| f.0).collect())
}

/// The one-line progress message of a finished scene.
pub fn progress_line(r: &BatchRow) -> String {
    match (&r.outcome.reason, &r.diagnostics) {
        (None, Some(d)) => format!(
            "{:<20} ok      {} steps to t = {:.6} s in {:.1} s, {:.1} its/step",
            r.name,
            d.steps,
            d.time,
            r.outcome.wall.as_secs_f64(),
            d.iterations_mean
        ),
        (None, None) => format!(
            "{:<20} ok      in {:.1} s",
            r.name,
            r.outcome.wall.as_secs_f64()
        ),
        (Some(e), _) => format!("{:<20} FAILED  {e}", r.name),
    }
}

/// Number of cores, the default `--jobs`.
pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Arguments of `mphflow batch`.
#[derive(clap::Args, Debug)]
pub struct BatchArgs {
    /// Scene files or folders of scenes.
    #[arg(required = true)]
    scenes: Vec<PathBuf>,
    /// Runs at a time (default: the number of cores); each run uses one thread.
    #[arg(long, short, value_name = "N")]
    jobs: Option<usize>,
    /// Output folder.
    #[arg(long, value_name = "DIR", default_value = "runs/batch")]
    out: PathBuf,
    /// Override a key in every scene, e.g. `--set end_time=0.01`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Linear solver backend for every scene.
    #[arg(long, value_name = "native|petsc")]
    solver: Option<String>,
    /// Rerun into an existing --out folder; each run gets --force and replaces its folder.
    #[arg(long)]
    force: bool,
}

/// Runs, summarises, fails if any scene failed.
pub fn execute(a: BatchArgs, petsc_options: Vec<String>) -> Result<()> {
    use std::io::IsTerminal;
    let scenes = expand_scenes(&a.scenes)?;
    let opts = BatchOptions {
        jobs: a.jobs.unwrap_or_else(default_jobs).max(1),
        scenes,
        out: a.out,
        set: a.set,
        solver: a.solver,
        force: a.force,
        petsc_options,
        progress: std::io::stderr().is_terminal(),
    };
    eprintln!(
        "mphflow batch: {} scenes, {} at a time, into {}",
        opts.scenes.len(),
        opts.jobs.min(opts.scenes.len()),
        opts.out.display()
    );
    let bar = super::runs_bar(opts.scenes.len(), opts.progress);
    let rows = run_batch(&opts, |r| super::bar_line(&bar, progress_line(r)))?;
    bar.finish_and_clear();
    let files = write_summary(&opts.out, &rows)?;
    for f in &files {
        eprintln!("mphflow batch: wrote {}", f.display());
    }
    let failed: Vec<&str> = rows
        .iter()
        .filter(|r| !r.outcome.ok)
        .map(|r| r.name.as_str())
        .collect();
    anyhow::ensure!(
        failed.is_empty(),
        "{} of {} scenes failed ({}); see {} and the .log files beside it",
        failed.len(),
        rows.len(),
        failed.join(", "),
        files[0].display()
    );
    Ok(())
}
