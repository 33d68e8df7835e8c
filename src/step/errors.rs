//! Why a step failed, and which particles the message names.

use crate::solver::{SolveReport, SolverError};
use crate::system::VelocitySystem;

/// Why a step could not complete. Each variant names the step and the particles involved
/// (indices into the particle arrays, which are never reordered).
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// Particles left the box through a non-periodic side.
    #[error("step {step}: {kind} particle {index} left the domain at {position} (particles outside: {}); enlarge [domain], add walls, or reduce dt", list_ids(particles))]
    LeftDomain {
        step: usize,
        kind: &'static str,
        index: usize,
        position: String,
        /// Every particle outside the box.
        particles: Vec<usize>,
    },
    /// NaN or infinity appeared.
    #[error("step {step}: non-finite {what} (particles: {}); the run diverged (reduce dt, check kappa*dt <= 2*lambda with `mphflow check`)", list_ids(particles))]
    NonFinite {
        step: usize,
        what: String,
        /// Particles whose quantity is not finite.
        particles: Vec<usize>,
    },
    /// The linear solve did not converge.
    #[error("step {step}: the velocity solve did not converge ({}: {} iterations, relative residual {:.3e}, {}+{}; largest residuals at fluid particles {}); {hint}", report.reason, report.iterations, report.relative_residual, report.method, report.preconditioner, list_ids(particles))]
    NotConverged {
        step: usize,
        /// What to change: the iteration limit that stopped it, or the tolerance or method.
        hint: String,
        /// The solver's report (boxed: it is large and errors are rare).
        report: Box<SolveReport>,
        /// Fluid particles with the largest residual `|b - A U|` (at most [`MAX_LISTED`]).
        particles: Vec<usize>,
    },
    /// The exchange between ranks of a distributed step failed.
    #[error("step {step}: exchange between MPI ranks: {message}")]
    Distribution { step: usize, message: String },
    /// A fault of one rank of a distributed step, agreed by every rank
    /// ([`super::StepDistribution`]): each carries the message of the lowest rank that failed.
    #[error("{message} (on MPI rank {rank} of {ranks})")]
    OnRank {
        step: usize,
        /// The lowest rank that failed.
        rank: usize,
        ranks: usize,
        message: String,
        /// That rank's local indices of the particles involved (empty on the other ranks).
        particles: Vec<usize>,
    },
    /// The solver backend failed.
    #[error("step {step}: {error}")]
    Solver {
        step: usize,
        /// Printed in the message, so not a `source` (an error chain would print it twice).
        error: SolverError,
        /// Particles involved, when the backend's failure points at some.
        particles: Vec<usize>,
    },
}

/// How many particle ids an error message lists before "and N more".
pub const MAX_LISTED: usize = 10;

fn list_ids(ids: &[usize]) -> String {
    if ids.is_empty() {
        return "none identified".into();
    }
    let shown: Vec<String> = ids.iter().take(MAX_LISTED).map(|i| i.to_string()).collect();
    if ids.len() > MAX_LISTED {
        format!("{} and {} more", shown.join(", "), ids.len() - MAX_LISTED)
    } else {
        shown.join(", ")
    }
}

impl StepError {
    /// The step that failed.
    pub fn step(&self) -> usize {
        match self {
            StepError::LeftDomain { step, .. }
            | StepError::NonFinite { step, .. }
            | StepError::NotConverged { step, .. }
            | StepError::Distribution { step, .. }
            | StepError::OnRank { step, .. }
            | StepError::Solver { step, .. } => *step,
        }
    }

    /// The particles involved (indices into the particle arrays).
    pub fn particles(&self) -> &[usize] {
        match self {
            StepError::LeftDomain { particles, .. }
            | StepError::NonFinite { particles, .. }
            | StepError::NotConverged { particles, .. }
            | StepError::OnRank { particles, .. }
            | StepError::Solver { particles, .. } => particles,
            StepError::Distribution { .. } => &[],
        }
    }
}

/// Fluid particles whose rows of the velocity system hold a non-finite value.
pub(super) fn non_finite_rows(sys: &VelocitySystem) -> Vec<usize> {
    let (bs, a) = (sys.dim.max(1), &sys.matrix);
    let b2 = a.bs * a.bs;
    (0..sys.n_fluid)
        .filter(|&i| {
            sys.rhs[i * bs..((i + 1) * bs).min(sys.rhs.len())]
                .iter()
                .any(|v| !v.is_finite())
                || a.row_ptr.get(i + 1).is_some_and(|&end| {
                    a.values[a.row_ptr[i] * b2..end * b2]
                        .iter()
                        .any(|v| !v.is_finite())
                })
        })
        .collect()
}

/// The fluid particles with the largest residual `|b - A U|` of an unconverged solve, largest
/// first (at most [`MAX_LISTED`]).
pub(super) fn largest_residuals(
    sys: &VelocitySystem,
    u: &[f64],
    scratch: &mut Vec<f64>,
) -> Vec<usize> {
    let bs = sys.dim.max(1);
    scratch.resize(u.len(), 0.0);
    sys.apply(u, scratch);
    let mut r: Vec<(f64, usize)> = (0..sys.n_fluid)
        .map(|i| {
            let n2: f64 = (i * bs..(i + 1) * bs)
                .map(|k| (sys.rhs[k] - scratch[k]).powi(2))
                .sum();
            (if n2.is_nan() { f64::INFINITY } else { n2 }, i)
        })
        .collect();
    r.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    r.into_iter().take(MAX_LISTED).map(|(_, i)| i).collect()
}
