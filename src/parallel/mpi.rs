//! [`Communicator`] over the MPI that PETSc runs on (`PETSC_COMM_WORLD`), feature `petsc`.
//!
//! Each collective is two MPI calls: the counts (`MPI_Allgather` / `MPI_Alltoall` of one
//! `PetscInt` per rank), then the bytes (`MPI_Allgatherv` / `MPI_Alltoallv` of `MPI_CHAR`). The datatypes
//! come from `PetscDataTypeToMPIDataType`, so no MPI implementation's macros are needed. Every
//! return code is checked.

use super::comm::{CommError, Communicator};
use crate::solver::petsc::{self, ffi};
use std::ffi::{c_int, c_void};

/// `PETSC_COMM_WORLD`: every rank `mpirun` started. A clone is another handle on the same
/// communicator.
#[derive(Clone)]
pub struct MpiWorld {
    rank: usize,
    size: usize,
    /// `MPI` datatype of `PetscInt`: the counts travel as `PetscInt`s.
    int: ffi::MPI_Datatype,
    byte: ffi::MPI_Datatype,
}

fn check(code: c_int, call: &'static str) -> Result<(), CommError> {
    petsc::check_mpi(code, call).map_err(|e| CommError {
        call,
        message: format!("MPI error code {}", e.code),
    })
}

fn datatype(t: ffi::PetscDataType) -> Result<ffi::MPI_Datatype, CommError> {
    // SAFETY: a handle (a pointer under OpenMPI, an int under MPICH) is valid zeroed; PETSc is
    // running, and the call only writes the handle.
    let mut d: ffi::MPI_Datatype = unsafe { std::mem::zeroed() };
    check(
        unsafe { ffi::PetscDataTypeToMPIDataType(t, &mut d) },
        "PetscDataTypeToMPIDataType",
    )?;
    Ok(d)
}

/// Counts as they travel (`PetscInt`, which `PETSC_INT` describes whatever its width) and back.
fn as_petsc(counts: &[c_int]) -> Vec<ffi::PetscInt> {
    counts.iter().map(|&c| c as ffi::PetscInt).collect()
}

fn from_petsc(counts: &[ffi::PetscInt]) -> Vec<c_int> {
    // every count was a c_int on the rank that sent it
    counts.iter().map(|&c| c as c_int).collect()
}

/// A byte count as MPI's `int`, or an error naming the limit.
fn count(n: usize, call: &'static str) -> Result<c_int, CommError> {
    c_int::try_from(n).map_err(|_| CommError {
        call,
        message: format!("{n} bytes exceed MPI's int count limit; use more ranks"),
    })
}

/// Offsets of consecutive blocks of `counts` bytes.
fn displacements(counts: &[c_int], call: &'static str) -> Result<Vec<c_int>, CommError> {
    let mut at = 0usize;
    let mut out = Vec::with_capacity(counts.len());
    for &c in counts {
        out.push(count(at, call)?);
        at += c as usize;
    }
    Ok(out)
}

/// A zeroed buffer of `n` bytes with its own allocation even when `n` is 0: OpenMPI rejects a
/// send buffer equal to the receive buffer (`MPI_ERR_ARG`), which two empty `Vec`s are (both
/// dangling at the same address).
fn buffer(n: usize) -> Vec<u8> {
    let mut b = Vec::with_capacity(n.max(1));
    b.resize(n, 0);
    b
}

/// Splits `flat` into blocks of `counts` bytes.
fn split(flat: &[u8], counts: &[c_int]) -> Vec<Vec<u8>> {
    let mut at = 0;
    counts
        .iter()
        .map(|&c| {
            let block = flat[at..at + c as usize].to_vec();
            at += c as usize;
            block
        })
        .collect()
}

impl MpiWorld {
    /// Starts PETSc (and MPI) for any number of ranks and returns the world communicator.
    /// `petsc_options` as for [`petsc::initialize`].
    pub fn start(petsc_options: &[String]) -> Result<Self, crate::solver::SolverError> {
        let size = petsc::initialize_ranks(petsc_options)?;
        let mut rank: c_int = 0;
        // SAFETY: PETSc is initialised, so PETSC_COMM_WORLD is valid.
        check(
            unsafe { ffi::MPI_Comm_rank(ffi::PETSC_COMM_WORLD, &mut rank) },
            "MPI_Comm_rank",
        )?;
        let types = || -> Result<_, CommError> {
            Ok((
                datatype(ffi::PetscDataType::PETSC_INT)?,
                datatype(ffi::PetscDataType::PETSC_CHAR)?,
            ))
        };
        let (int, byte) = types()?;
        Ok(MpiWorld {
            rank: rank as usize,
            size,
            int,
            byte,
        })
    }
}

impl Communicator for MpiWorld {
    fn rank(&self) -> usize {
        self.rank
    }

    fn size(&self) -> usize {
        self.size
    }

    fn all_gather(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, CommError> {
        const CALL: &str = "MPI_Allgatherv";
        let mine = count(bytes.len(), CALL)?;
        let out = as_petsc(&[mine]);
        let mut counts_in: Vec<ffi::PetscInt> = vec![0; self.size];
        // SAFETY: PETSC_COMM_WORLD is valid; one PetscInt goes out and `size` come back into
        // `counts_in`, which holds `size`.
        check(
            unsafe {
                ffi::MPI_Allgather(
                    out.as_ptr().cast::<c_void>(),
                    1,
                    self.int,
                    counts_in.as_mut_ptr().cast::<c_void>(),
                    1,
                    self.int,
                    ffi::PETSC_COMM_WORLD,
                )
            },
            "MPI_Allgather",
        )?;
        let counts = from_petsc(&counts_in);
        let displs = displacements(&counts, CALL)?;
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let mut flat = buffer(total);
        // SAFETY: `flat` holds the sum of `counts` bytes at `displs`; `bytes` holds `mine`.
        check(
            unsafe {
                ffi::MPI_Allgatherv(
                    bytes.as_ptr().cast::<c_void>(),
                    mine,
                    self.byte,
                    flat.as_mut_ptr().cast::<c_void>(),
                    counts.as_ptr(),
                    displs.as_ptr(),
                    self.byte,
                    ffi::PETSC_COMM_WORLD,
                )
            },
            CALL,
        )?;
        Ok(split(&flat, &counts))
    }

    fn all_to_all(&self, to: &[Vec<u8>]) -> Result<Vec<Vec<u8>>, CommError> {
        const CALL: &str = "MPI_Alltoallv";
        assert_eq!(to.len(), self.size, "one buffer per rank");
        let send_counts = to
            .iter()
            .map(|b| count(b.len(), CALL))
            .collect::<Result<Vec<_>, _>>()?;
        let out = as_petsc(&send_counts);
        let mut counts_in: Vec<ffi::PetscInt> = vec![0; self.size];
        // SAFETY: `size` PetscInts go out and `size` come back, one per rank.
        check(
            unsafe {
                ffi::MPI_Alltoall(
                    out.as_ptr().cast::<c_void>(),
                    1,
                    self.int,
                    counts_in.as_mut_ptr().cast::<c_void>(),
                    1,
                    self.int,
                    ffi::PETSC_COMM_WORLD,
                )
            },
            "MPI_Alltoall",
        )?;
        let recv_counts = from_petsc(&counts_in);
        let mut send = buffer(0);
        to.iter().for_each(|b| send.extend_from_slice(b));
        let send_displs = displacements(&send_counts, CALL)?;
        let recv_displs = displacements(&recv_counts, CALL)?;
        let mut recv = buffer(recv_counts.iter().map(|&c| c as usize).sum());
        // SAFETY: both buffers hold the sums of their counts at their displacements.
        check(
            unsafe {
                ffi::MPI_Alltoallv(
                    send.as_ptr().cast::<c_void>(),
                    send_counts.as_ptr(),
                    send_displs.as_ptr(),
                    self.byte,
                    recv.as_mut_ptr().cast::<c_void>(),
                    recv_counts.as_ptr(),
                    recv_displs.as_ptr(),
                    self.byte,
                    ffi::PETSC_COMM_WORLD,
                )
            },
            CALL,
        )?;
        Ok(split(&recv, &recv_counts))
    }
}
