//! The collectives a distributed step needs, behind one trait (issue 17).
//!
//! [`Communicator`] has two primitives, both on byte buffers: gather every rank's buffer on every
//! rank, and send one buffer to each rank. Everything else here is built on them:
//!
//! * [`sum`], [`min_u64`], [`max_u64`], [`any`]: reductions. They gather every rank's values and
//!   fold them **in rank order** on every rank, so the result is the same bits on every rank and
//!   for the same partial values in every run, whatever reduction tree MPI would have picked.
//!   The distributed step's dot products and diagnostics must be reproducible run to run.
//! * [`exchange_f64`]: an all-to-all of `f64` records, the transport of particle migration and
//!   ghost refresh ([`super::exchange`]).
//!
//! [`SingleProcess`] is the one-rank communicator: every build has it. `MpiWorld` (feature
//! `petsc`, `parallel::mpi`) carries the same calls over the MPI that PETSc runs on. mphflow does
//! not write a transport of its own.

use thiserror::Error;

impl From<CommError> for crate::solver::SolverError {
    fn from(e: CommError) -> Self {
        crate::solver::SolverError::Backend(e.to_string())
    }
}

/// A failed collective.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("MPI {call} failed: {message}")]
pub struct CommError {
    /// The MPI call, e.g. `MPI_Alltoallv`.
    pub call: &'static str,
    /// What went wrong (MPI's error code, or a buffer too large for MPI's `int` counts).
    pub message: String,
}

/// The ranks of one run and the two collectives every other one is built from.
pub trait Communicator {
    /// This process's rank, `0..size()`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn size(&self) -> usize;
    /// Every rank's `bytes`, in rank order, on every rank.
    fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, CommError>;
    /// Sends `to[r]` to rank `r` (`to.len() == size()`); returns what each rank sent to this one,
    /// in rank order.
    fn all_to_all(&self, to: &[Vec<u8>]) -> Result<Vec<Vec<u8>>, CommError>;
}

/// A shared communicator is one: the run loop and the step of an MPI run (issue 17) hold the
/// same world.
impl<C: Communicator + ?Sized> Communicator for std::rc::Rc<C> {
    fn rank(&self) -> usize {
        (**self).rank()
    }
    fn size(&self) -> usize {
        (**self).size()
    }
    fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, CommError> {
        (**self).all_gather(bytes)
    }
    fn all_to_all(&self, to: &[Vec<u8>]) -> Result<Vec<Vec<u8>>, CommError> {
        (**self).all_to_all(to)
    }
}

/// One rank: gathering returns the buffer, and the only destination is this rank.
#[derive(Debug, Clone, Copy, Default)]
pub struct SingleProcess;

impl Communicator for SingleProcess {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, CommError> {
        Ok(vec![bytes.to_vec()])
    }
    fn all_to_all(&self, to: &[Vec<u8>]) -> Result<Vec<Vec<u8>>, CommError> {
        assert_eq!(to.len(), 1, "one buffer per rank");
        Ok(to.to_vec())
    }
}

/// `f64`s as bytes in this machine's order (every rank of a run shares one architecture).
pub fn f64_bytes(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_ne_bytes()).collect()
}

/// The inverse of [`f64_bytes`].
pub fn bytes_f64(bytes: &[u8]) -> Vec<f64> {
    bytes
        .chunks_exact(8)
        .map(|c| f64::from_ne_bytes(c.try_into().expect("chunks of 8")))
        .collect()
}

fn u64_bytes(values: &[u64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_ne_bytes()).collect()
}

fn bytes_u64(bytes: &[u8]) -> Vec<u64> {
    bytes
        .chunks_exact(8)
        .map(|c| u64::from_ne_bytes(c.try_into().expect("chunks of 8")))
        .collect()
}

/// Checks that every rank contributed `len` values (a rank that did not is a bug in the caller,
/// which would otherwise fold garbage).
fn same_length<T>(parts: &[Vec<T>], len: usize, call: &'static str) -> Result<(), CommError> {
    match parts.iter().position(|p| p.len() != len) {
        None => Ok(()),
        Some(r) => Err(CommError {
            call,
            message: format!(
                "rank {r} contributed {} values where this rank has {len}",
                parts[r].len()
            ),
        }),
    }
}

/// How values of one type travel: to bytes and back.
type Codec<T> = (fn(&[T]) -> Vec<u8>, fn(&[u8]) -> Vec<T>);

/// Gathers every rank's `values` and folds them element-wise with `f`, rank 0 first.
fn fold<T: Copy>(
    comm: &dyn Communicator,
    values: &[T],
    (encode, decode): Codec<T>,
    f: fn(T, T) -> T,
    call: &'static str,
) -> Result<Vec<T>, CommError> {
    let parts: Vec<Vec<T>> = comm
        .all_gather(&encode(values))?
        .iter()
        .map(|b| decode(b))
        .collect();
    same_length(&parts, values.len(), call)?;
    let mut out = parts[0].clone();
    for p in &parts[1..] {
        for (o, v) in out.iter_mut().zip(p) {
            *o = f(*o, *v);
        }
    }
    Ok(out)
}

/// Element-wise sum over ranks of `values`, added in rank order: the same bits on every rank.
pub fn sum(comm: &dyn Communicator, values: &[f64]) -> Result<Vec<f64>, CommError> {
    let codec: Codec<f64> = (f64_bytes, bytes_f64);
    fold(comm, values, codec, |a, b| a + b, "MPI_Allgatherv (sum)")
}

fn fold_u64(
    comm: &dyn Communicator,
    values: &[u64],
    f: fn(u64, u64) -> u64,
) -> Result<Vec<u64>, CommError> {
    let codec: Codec<u64> = (u64_bytes, bytes_u64);
    fold(comm, values, codec, f, "MPI_Allgatherv (min/max)")
}

/// Every rank's `value`, in rank order.
pub fn gather_u64(comm: &dyn Communicator, value: u64) -> Result<Vec<u64>, CommError> {
    let parts = comm.all_gather(&value.to_ne_bytes())?;
    parts
        .iter()
        .enumerate()
        .map(|(r, b)| {
            b.as_slice()
                .try_into()
                .map(u64::from_ne_bytes)
                .map_err(|_| CommError {
                    call: "MPI_Allgatherv (gather)",
                    message: format!("rank {r} contributed {} bytes, not one u64", b.len()),
                })
        })
        .collect()
}

/// Element-wise minimum over ranks.
pub fn min_u64(comm: &dyn Communicator, values: &[u64]) -> Result<Vec<u64>, CommError> {
    fold_u64(comm, values, u64::min)
}

/// Element-wise maximum over ranks.
pub fn max_u64(comm: &dyn Communicator, values: &[u64]) -> Result<Vec<u64>, CommError> {
    fold_u64(comm, values, u64::max)
}

/// True on every rank if `flag` is true on any: how the ranks agree to stop (a signal, a fault).
pub fn any(comm: &dyn Communicator, flag: bool) -> Result<bool, CommError> {
    Ok(max_u64(comm, &[flag as u64])?[0] == 1)
}

/// Sends `to[r]` (whole records of `width` values each) to rank `r`; returns the records each
/// rank sent here, in rank order.
pub fn exchange_f64(
    comm: &dyn Communicator,
    to: &[Vec<f64>],
    width: usize,
) -> Result<Vec<Vec<f64>>, CommError> {
    debug_assert!(to.iter().all(|r| r.len() % width == 0));
    let bytes: Vec<Vec<u8>> = to.iter().map(|r| f64_bytes(r)).collect();
    let got: Vec<Vec<f64>> = comm
        .all_to_all(&bytes)?
        .iter()
        .map(|b| bytes_f64(b))
        .collect();
    match got.iter().position(|r| r.len() % width != 0) {
        None => Ok(got),
        Some(r) => Err(CommError {
            call: "MPI_Alltoallv",
            message: format!(
                "rank {r} sent {} values, not whole records of {width}",
                got[r].len()
            ),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fake world of `size` ranks seen from `rank`, whose other ranks hold fixed buffers: it
    /// checks the folds and the record checks without MPI.
    struct Fake {
        rank: usize,
        others: Vec<Vec<u8>>,
    }

    impl Communicator for Fake {
        fn rank(&self) -> usize {
            self.rank
        }
        fn size(&self) -> usize {
            self.others.len()
        }
        fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, CommError> {
            let mut all = self.others.clone();
            all[self.rank] = bytes.to_vec();
            Ok(all)
        }
        fn all_to_all(&self, to: &[Vec<u8>]) -> Result<Vec<Vec<u8>>, CommError> {
            let mut all = self.others.clone();
            all[self.rank] = to[self.rank].clone();
            Ok(all)
        }
    }

    #[test]
    fn one_process_returns_its_own_values() {
        let c = SingleProcess;
        assert_eq!(sum(&c, &[1.5, -2.0]).unwrap(), vec![1.5, -2.0]);
        assert_eq!(max_u64(&c, &[3, 7]).unwrap(), vec![3, 7]);
        assert!(!any(&c, false).unwrap());
        assert!(any(&c, true).unwrap());
        let back = exchange_f64(&c, &[vec![1.0, 2.0, 3.0, 4.0]], 2).unwrap();
        assert_eq!(back, vec![vec![1.0, 2.0, 3.0, 4.0]]);
    }

    #[test]
    fn reductions_fold_in_rank_order() {
        // 1e16 + 1 - 1e16 is 0 in that order and 1 in others: rank order is what is asserted.
        let c = Fake {
            rank: 1,
            others: vec![f64_bytes(&[1e16, 2.0]), vec![], f64_bytes(&[-1e16, 3.0])],
        };
        let s = sum(&c, &[1.0, 4.0]).unwrap();
        assert_eq!(s, vec![0.0, 9.0]);
        let m = Fake {
            rank: 0,
            others: vec![vec![], u64_bytes(&[5, 1]), u64_bytes(&[2, 9])],
        };
        assert_eq!(min_u64(&m, &[4, 4]).unwrap(), vec![2, 1]);
        assert_eq!(max_u64(&m, &[4, 4]).unwrap(), vec![5, 9]);
        let one = Fake {
            rank: 1,
            others: vec![u64_bytes(&[8]), vec![], u64_bytes(&[6])],
        };
        assert_eq!(gather_u64(&one, 7).unwrap(), vec![8, 7, 6]);
        let stop = |flags: [u64; 3]| Fake {
            rank: 2,
            others: flags.iter().map(|f| u64_bytes(&[*f])).collect(),
        };
        assert!(
            any(&stop([0, 1, 0]), false).unwrap(),
            "one rank's flag stops them all"
        );
        assert!(
            !any(&stop([0, 0, 1]), false).unwrap(),
            "only this rank's own flag counts"
        );
    }

    #[test]
    fn a_rank_with_the_wrong_count_is_an_error_not_garbage() {
        let c = Fake {
            rank: 0,
            others: vec![vec![], f64_bytes(&[1.0])],
        };
        let e = sum(&c, &[1.0, 2.0]).unwrap_err();
        assert!(e.to_string().contains("rank 1 contributed 1 values"), "{e}");
        let e = exchange_f64(&c, &[vec![1.0, 2.0], vec![]], 2).unwrap_err();
        assert!(e.to_string().contains("not whole records of 2"), "{e}");
    }
}
