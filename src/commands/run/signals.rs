//! The stop signals of `mphflow run` and what a run folder keeps when it stops at once.

use anyhow::{Context, Result};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// The stop signals of `mphflow run`. SIGINT, SIGTERM and SIGHUP (a closed terminal or ssh
/// connection) set the stop flag to the signal, which the run loop checks after each step; a
/// second one exits at once with 128 + signal, after printing what the folder keeps. SIGXFSZ
/// (a file-size limit, `ulimit -f`) is ignored, so the write that hit the limit fails with an
/// error the run reports, after writing a checkpoint if one still fits.
pub struct StopSignals {
    flag: Arc<AtomicUsize>,
}

impl StopSignals {
    pub fn register(out: PathBuf) -> Result<Self> {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
        // SAFETY: setting a signal's disposition to SIG_IGN installs no handler code.
        #[cfg(unix)]
        unsafe {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        }
        let flag = Arc::new(AtomicUsize::new(0));
        let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP])
            .context("installing the signal handlers")?;
        let seen = flag.clone();
        std::thread::Builder::new()
            .name("stop-signals".into())
            .spawn(move || {
                for sig in signals.forever() {
                    if seen.load(Ordering::SeqCst) == 0 {
                        seen.store(sig as usize, Ordering::SeqCst);
                        // under mpirun every rank may get it: rank 0 says so
                        if crate::commands::mpi_launch_rank() > 0 {
                            continue;
                        }
                        eprintln!(
                            "\nmphflow: {}: finishing the step, then writing a checkpoint (send it again to stop at once)",
                            signal_name(sig)
                        );
                        continue;
                    }
                    eprintln!(
                        "\nmphflow: second {}: stopping at once, without a new checkpoint. {}",
                        signal_name(sig),
                        kept(&out)
                    );
                    std::process::exit(128 + sig);
                }
            })
            .context("starting the signal thread")?;
        Ok(StopSignals { flag })
    }

    pub fn flag(&self) -> Arc<AtomicUsize> {
        self.flag.clone()
    }
}

fn signal_name(sig: i32) -> &'static str {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    match sig {
        SIGINT => "SIGINT",
        SIGTERM => "SIGTERM",
        SIGHUP => "SIGHUP",
        _ => "signal",
    }
}

/// What a run folder keeps, for a run that stops at once: its newest checkpoint and rows.
fn kept(out: &std::path::Path) -> String {
    let resume = format!("resume with `mphflow run --resume {}`", out.display());
    match crate::output::checkpoint::list(out).last() {
        Some((step, path)) => format!(
            "{} keeps checkpoint {} (step {step}); {resume}, which drops the rows and frames after it",
            out.display(),
            path.display()
        ),
        None => format!(
            "{} has no checkpoint yet; its frames and diagnostics.csv rows so far are readable",
            out.display()
        ),
    }
}
