//! The MPI ranks of one `mphflow run` (issue 17): who writes what, and how the ranks agree.
//!
//! Decisions:
//! - **Rank 0 owns the run folder**: it holds the lock for the whole run and writes every
//!   shared file (`diagnostics.csv`, `frames.pvd`, each frame's `.pvtu` index, checkpoints,
//!   `timings.txt`, `energy.svg`). Each rank writes its own frame pieces
//!   (`frame_NNNNNN_rR.vtu`, its own particles only).
//! - **Every fallible write is agreed** ([`Ranks::agree`]): either every rank goes on, or every
//!   rank stops with the message of the lowest rank that failed. Faults of a step are agreed
//!   inside the step (`StepError::OnRank`). Rank 0 alone prints an agreed error, so a user
//!   sees it once; every rank exits with the same status.
//! - **Checkpoints are the whole scene's**, gathered by global id
//!   (`Simulation::global_state`) and written by rank 0 in the one-process format, so a run
//!   resumes on any rank count, one process included.

use crate::parallel::comm::{self, Communicator};
use anyhow::Result;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once an agreement found a failure, so that ranks other than 0 stay quiet about it.
static AGREED_FAILURE: AtomicBool = AtomicBool::new(false);

/// Whether this process stopped at a failure every rank agreed on (rank 0 reports it).
pub fn failure_was_agreed() -> bool {
    AGREED_FAILURE.load(Ordering::SeqCst)
}

/// The ranks of a distributed run, as the run loop sees them.
#[derive(Clone)]
pub struct Ranks {
    comm: Rc<dyn Communicator>,
}

impl std::fmt::Debug for Ranks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Ranks(rank {} of {})", self.rank(), self.size())
    }
}

impl Ranks {
    /// The run loop's view of `comm`'s ranks.
    pub fn new(comm: Rc<dyn Communicator>) -> Self {
        Ranks { comm }
    }

    /// This rank.
    pub fn rank(&self) -> usize {
        self.comm.rank()
    }

    /// The number of ranks.
    pub fn size(&self) -> usize {
        self.comm.size()
    }

    /// Whether this is rank 0, the one that owns the run folder.
    pub fn is_first(&self) -> bool {
        self.rank() == 0
    }

    /// The same communicator, for the step's distribution.
    pub fn communicator(&self) -> Box<dyn Communicator> {
        Box::new(self.comm.clone())
    }

    /// Every rank's `bytes`, in rank order.
    pub fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>> {
        Ok(self.comm.all_gather(bytes)?)
    }

    /// `local` where every rank succeeded; otherwise, on every rank, an error with the message
    /// of the lowest rank that failed (that rank keeps its own error). Collective.
    pub fn agree<T>(&self, local: Result<T>) -> Result<T> {
        let message = match &local {
            Ok(_) => String::new(),
            Err(e) => format!("{e:#}"),
        };
        let every = self.comm.all_gather(message.as_bytes())?;
        let Some((rank, first)) = every.iter().enumerate().find(|(_, m)| !m.is_empty()) else {
            return local;
        };
        AGREED_FAILURE.store(true, Ordering::SeqCst);
        match local {
            Err(e) if rank == self.rank() => Err(e),
            _ => Err(anyhow::anyhow!(
                "{} (on MPI rank {rank} of {})",
                String::from_utf8_lossy(first),
                self.size()
            )),
        }
    }

    /// The first non-zero `value` of any rank (0 if none). Collective.
    pub fn first_nonzero(&self, value: u64) -> Result<u64> {
        Ok(comm::gather_u64(&*self.comm, value)?
            .into_iter()
            .find(|v| *v != 0)
            .unwrap_or(0))
    }

    /// Rank 0's `bytes`, on every rank. Collective.
    pub fn from_first(&self, bytes: &[u8]) -> Result<Vec<u8>> {
        let mut every = self.comm.all_gather(bytes)?;
        Ok(std::mem::take(&mut every[0]))
    }
}

/// [`Ranks::agree`] in a distributed run; `local` as it is on one process.
pub fn agreed<T>(ranks: Option<&Ranks>, local: Result<T>) -> Result<T> {
    match ranks {
        Some(r) => r.agree(local),
        None => local,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parallel::comm::SingleProcess;

    #[test]
    fn one_rank_agrees_with_itself() {
        let r = Ranks::new(Rc::new(SingleProcess));
        assert_eq!(r.agree(Ok(3)).unwrap(), 3);
        let e = r
            .agree::<()>(Err(anyhow::anyhow!("disk full")))
            .unwrap_err();
        assert_eq!(
            format!("{e:#}"),
            "disk full",
            "the failing rank keeps its error"
        );
        assert_eq!(r.first_nonzero(0).unwrap(), 0);
        assert_eq!(r.first_nonzero(15).unwrap(), 15);
        assert_eq!(r.from_first(b"abc").unwrap(), b"abc");
    }
}
