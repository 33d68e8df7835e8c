//! Owned PETSc objects (`Mat`, `Vec`, `KSP`, binary viewer), destroyed on drop.

use super::ffi;
use super::runtime::{c_string, check, ensure_running, running, PetscError};
use crate::system::BlockCsr;
use std::ffi::{c_char, CStr};
use std::path::Path;
use std::ptr;

fn type_name(name: *const c_char) -> String {
    if name.is_null() {
        return String::new();
    }
    // SAFETY: PETSc type names are static NUL-terminated strings.
    unsafe { CStr::from_ptr(name) }
        .to_string_lossy()
        .into_owned()
}

fn petsc_int(value: usize, what: &str) -> Result<ffi::PetscInt, PetscError> {
    ffi::PetscInt::try_from(value).map_err(|_| {
        PetscError::wrapper(format!(
            "{what} = {value} does not fit PETSc's 32-bit PetscInt"
        ))
    })
}

/// An assembled PETSc matrix.
pub struct Mat(pub(crate) ffi::Mat);

/// Every (block) row's columns ascend and lie within the square matrix.
fn check_columns(a: &BlockCsr, n_cols: usize) -> Result<(), PetscError> {
    for i in 0..a.block_rows() {
        let cols = a.row_cols(i);
        if cols.last().is_some_and(|&c| c as usize >= n_cols)
            || cols.windows(2).any(|w| w[0] >= w[1])
        {
            return Err(PetscError::wrapper(format!(
                "block row {i} has columns out of range or not ascending"
            )));
        }
    }
    Ok(())
}

/// A scalar CSR matrix in PETSc's index type, for [`Mat::over_csr_arrays`]; the values are a
/// copy, since PETSc may scale a matrix in place (`-ksp_diagonal_scale`). The mixed solver keeps
/// one and refills it every solve ([`CsrArrays::refill`]): in 3D it holds about 10⁷ entries,
/// which fresh allocations would page in anew each step.
#[derive(Default)]
pub struct CsrArrays {
    n_cols: usize,
    row_ptr: Vec<ffi::PetscInt>,
    cols: Vec<ffi::PetscInt>,
    values: Vec<f64>,
}

impl CsrArrays {
    /// Copies the square scalar (block size 1) matrix `a` into these buffers, in parallel; an
    /// error when `a` is not scalar or is malformed (columns out of range or not ascending).
    pub fn refill(&mut self, a: &BlockCsr) -> Result<(), PetscError> {
        Self::refill_split(a, a.block_rows(), [self]).map(|_| ())
    }

    /// Copies the square scalar matrix `a` as its 2 × 2 blocks at row and column `at` into
    /// `blocks` (row by row: `[..at, ..at]`, `[..at, at..]`, `[at.., ..at]`, `[at.., at..]`),
    /// each numbered from its own first row and column: a MATNEST's blocks ([`Mat::nest`]). One
    /// parallel pass over the rows; the errors of [`CsrArrays::refill`], and one when `at` is
    /// beyond `a`.
    pub fn refill_blocks(
        a: &BlockCsr,
        at: usize,
        blocks: [&mut CsrArrays; 4],
    ) -> Result<(), PetscError> {
        if at > a.block_rows() {
            return Err(PetscError::wrapper(format!(
                "a split at row {at} of a matrix of {} rows",
                a.block_rows()
            )));
        }
        Self::refill_split(a, at, blocks).map(|_| ())
    }

    /// [`CsrArrays::refill_blocks`] for any count of blocks `B`: 1 (the whole matrix, `at` its
    /// size) or 4.
    fn refill_split<const B: usize>(
        a: &BlockCsr,
        at: usize,
        mut blocks: [&mut CsrArrays; B],
    ) -> Result<[(); B], PetscError> {
        use rayon::prelude::*;
        let n = a.block_rows();
        if a.bs != 1
            || a.row_ptr.first() != Some(&0)
            || a.row_ptr.last() != Some(&a.stored_blocks())
            || a.row_ptr.windows(2).any(|w| w[1] < w[0])
            || a.values.len() != a.stored_blocks()
        {
            return Err(PetscError::wrapper(
                "malformed scalar matrix (block size, row_ptr or values length)",
            ));
        }
        petsc_int(a.stored_blocks(), "stored entries")?;
        petsc_int(n, "matrix rows")?;
        // block `b` of a row: its row block `b / 2` (B = 4), its column block `b % 2`
        let row_block = |i: usize| usize::from(B == 4 && i >= at);
        let sizes = [(at, at), (at, n - at), (n - at, at), (n - at, n - at)];
        // where each row's columns pass `at` (they ascend; checked below)
        let cut: Vec<usize> = (0..n)
            .into_par_iter()
            .with_min_len(1024)
            .map(|i| a.row_cols(i).partition_point(|&c| (c as usize) < at))
            .collect();
        for (b, block) in blocks.iter_mut().enumerate() {
            let (rows, cols) = if B == 4 { sizes[b] } else { (n, n) };
            let first_row = if b >= 2 { at } else { 0 };
            block.n_cols = cols;
            block.row_ptr.clear();
            block.row_ptr.push(0);
            let mut total = 0;
            let span = first_row..first_row + rows;
            for (w, &k) in a.row_ptr[span.start..=span.end].windows(2).zip(&cut[span]) {
                let len = w[1] - w[0];
                total += match (B, b % 2) {
                    (1, _) => len,
                    (_, 0) => k,
                    _ => len - k,
                };
                // fits: at most `a`'s stored entries, checked above
                block.row_ptr.push(total as ffi::PetscInt);
            }
            block.cols.resize(total, 0);
            block.values.resize(total, 0.0);
        }
        // each row's destination slices, in its left (or only) and right block
        type Part<'a> = (&'a mut [ffi::PetscInt], &'a mut [f64]);
        let mut rests: Vec<Part> = blocks
            .iter_mut()
            .map(|b| (&mut b.cols[..], &mut b.values[..]))
            .collect();
        let mut parts: Vec<(Part, Option<Part>)> = Vec::with_capacity(n);
        for (i, &k) in cut.iter().enumerate() {
            let len = a.row_ptr[i + 1] - a.row_ptr[i];
            let mut take = |b: usize, m: usize| -> Part {
                let (c, v) = std::mem::take(&mut rests[b]);
                let (c, c_rest) = c.split_at_mut(m);
                let (v, v_rest) = v.split_at_mut(m);
                rests[b] = (c_rest, v_rest);
                (c, v)
            };
            if B == 1 {
                parts.push((take(0, len), None));
            } else {
                let r = 2 * row_block(i);
                let left = take(r, k);
                parts.push((left, Some(take(r + 1, len - k))));
            }
        }
        let bad = parts
            .into_par_iter()
            .enumerate()
            .with_min_len(256)
            .map(|(i, (left, right))| {
                let (src_c, src_v) = (a.row_cols(i), a.row_values(i));
                let k = left.0.len();
                for (d, &c) in left.0.iter_mut().zip(src_c) {
                    *d = c as ffi::PetscInt;
                }
                left.1.copy_from_slice(&src_v[..k]);
                if let Some((dc, dv)) = right {
                    for (d, &c) in dc.iter_mut().zip(&src_c[k..]) {
                        *d = (c as usize).wrapping_sub(at) as ffi::PetscInt;
                    }
                    dv.copy_from_slice(&src_v[k..]);
                }
                let bad = src_c.last().is_some_and(|&c| c as usize >= n)
                    || src_c.windows(2).any(|w| w[0] >= w[1]);
                (i, bad)
            })
            .find_any(|&(_, bad)| bad)
            .map(|(i, _)| i);
        match bad {
            Some(i) => Err(PetscError::wrapper(format!(
                "row {i} has columns out of range or not ascending"
            ))),
            None => Ok([(); B]),
        }
    }
}

/// One rank's part of a distributed scalar matrix, or of one block of it, in the two parts of
/// PETSc's MPIAIJ format, for [`Mat::over_split_arrays`]: the columns this rank owns
/// (numbered from its first column) and the rest (global numbers). PETSc works on these
/// arrays without copying or inserting (inserting each row through `MatSetValues` took 0.1 s
/// of a 0.5 s mixed solve at `bubble_rise` spacing 0.01 on 2 ranks). The distributed mixed
/// solver keeps them and refills them every solve.
#[derive(Default)]
pub struct SplitCsrArrays {
    /// Local rows and columns, global rows and columns.
    sizes: [usize; 4],
    diagonal: (Vec<ffi::PetscInt>, Vec<ffi::PetscInt>, Vec<f64>),
    off: (Vec<ffi::PetscInt>, Vec<ffi::PetscInt>, Vec<f64>),
}

/// Which part of a rank-local scalar matrix [`SplitCsrArrays::refill_block`] takes, and how
/// its rows and columns are numbered over the ranks.
#[derive(Debug, Clone)]
pub struct BlockLayout<'a> {
    /// The local rows, in order, that are this rank's rows `row_first..` of the block.
    pub rows: &'a [usize],
    /// This rank's first row of the block, and the block's rows over all ranks.
    pub row_first: usize,
    pub row_total: usize,
    /// The local columns of the block: `cols.start..cols.end`.
    pub cols: std::ops::Range<usize>,
    /// Global column of each local column of the block (`usize::MAX`: none).
    pub col_global: &'a [usize],
    /// This rank's columns of the block (`col_first..col_first + col_owned`), and all ranks'.
    pub col_first: usize,
    pub col_owned: usize,
    pub col_total: usize,
}

impl SplitCsrArrays {
    /// Copies this rank's rows `rows` of the square scalar matrix `a` (block size 1), every
    /// column renumbered through `rows.global`.
    pub fn refill(&mut self, a: &BlockCsr, rows: &BlockRows) -> Result<(), PetscError> {
        let all: Vec<usize>;
        let local = match rows.local {
            Some(l) => l,
            None => {
                all = (0..rows.owned).collect();
                &all
            }
        };
        let identity: Vec<usize>;
        let global = match rows.global {
            Some(g) => g,
            None => {
                identity = (0..a.block_rows()).collect();
                &identity
            }
        };
        for (k, &i) in local.iter().enumerate() {
            if global.get(i) != Some(&(rows.first + k)) {
                return Err(PetscError::wrapper(format!(
                    "local row {i} is not this rank's row {}",
                    rows.first + k
                )));
            }
        }
        self.refill_block(
            a,
            &BlockLayout {
                rows: local,
                row_first: rows.first,
                row_total: rows.total,
                cols: 0..global.len(),
                col_global: global,
                col_first: rows.first,
                col_owned: rows.owned,
                col_total: rows.total,
            },
        )
    }

    /// Copies this rank's rows of the block `layout` of the scalar matrix `a` (block size 1):
    /// the entries of the rows `layout.rows` in the columns `layout.cols`, renumbered; each
    /// part's columns ascend within a row. An error when `a` is not scalar, a row is not one
    /// of `a`'s, or a row reaches a column of the block with no global number.
    pub fn refill_block(&mut self, a: &BlockCsr, layout: &BlockLayout) -> Result<(), PetscError> {
        if a.bs != 1 || a.row_ptr.first() != Some(&0) || a.values.len() != a.stored_blocks() {
            return Err(PetscError::wrapper(
                "malformed scalar matrix (block size, row_ptr or values length)",
            ));
        }
        let l = layout;
        if l.cols.len() != l.col_global.len() || l.row_first + l.rows.len() > l.row_total {
            return Err(PetscError::wrapper(format!(
                "inconsistent block layout: {} columns with {} global numbers, rows {}..{} of {}",
                l.cols.len(),
                l.col_global.len(),
                l.row_first,
                l.row_first + l.rows.len(),
                l.row_total
            )));
        }
        petsc_int(l.row_total.max(l.col_total), "matrix rows")?;
        self.sizes = [l.rows.len(), l.col_owned, l.row_total, l.col_total];
        let mine = l.col_first..l.col_first + l.col_owned;
        let (di, dj, da) = &mut self.diagonal;
        let (oi, oj, oa) = &mut self.off;
        for v in [&mut *di, &mut *dj, &mut *oi, &mut *oj] {
            v.clear();
        }
        da.clear();
        oa.clear();
        di.push(0);
        oi.push(0);
        let mut row: Vec<(usize, f64)> = Vec::new();
        for &i in l.rows {
            if i >= a.block_rows() {
                return Err(PetscError::wrapper(format!(
                    "local row {i} is beyond the matrix's {} rows",
                    a.block_rows()
                )));
            }
            row.clear();
            for (&c, &v) in a.row_cols(i).iter().zip(a.row_values(i)) {
                let c = c as usize;
                if !l.cols.contains(&c) {
                    continue;
                }
                let gc = l.col_global[c - l.cols.start];
                if gc >= l.col_total {
                    return Err(PetscError::wrapper(format!(
                        "local row {i} reaches local column {c}, which has no global number below {}",
                        l.col_total
                    )));
                }
                row.push((gc, v));
            }
            row.sort_unstable_by_key(|e| e.0);
            for &(gc, v) in &row {
                if mine.contains(&gc) {
                    dj.push((gc - l.col_first) as ffi::PetscInt);
                    da.push(v);
                } else {
                    oj.push(gc as ffi::PetscInt);
                    oa.push(v);
                }
            }
            di.push(petsc_int(dj.len(), "stored entries")?);
            oi.push(petsc_int(oj.len(), "stored entries")?);
        }
        Ok(())
    }
}

/// What a [`Mat::shell_over`] operator multiplies with: a square matrix of `rows()` rows.
pub trait ShellProduct {
    /// Rows (and columns).
    fn rows(&self) -> usize;
    /// `y = A x`.
    fn mul(&self, x: &[f64], y: &mut [f64]);
    /// `y = Aᵀ x`.
    fn mul_transpose(&self, x: &[f64], y: &mut [f64]);
}

/// A scalar matrix (block size 1; [`Mat::shell_over`] refuses others): the parallel
/// [`BlockCsr::mul_vec`], and a serial scatter for the transpose.
impl ShellProduct for BlockCsr {
    fn rows(&self) -> usize {
        self.block_rows()
    }

    fn mul(&self, x: &[f64], y: &mut [f64]) {
        self.mul_vec(x, y);
    }

    fn mul_transpose(&self, x: &[f64], y: &mut [f64]) {
        y.fill(0.0);
        for (i, &xi) in x.iter().enumerate() {
            for (&c, &v) in self.row_cols(i).iter().zip(self.row_values(i)) {
                y[c as usize] += v * xi;
            }
        }
    }
}

/// `y = A x` or `y = Aᵀ x` for a [`Mat::shell_over`] matrix; a panic becomes a PETSc error.
///
/// # Safety
/// `m` is a shell Mat made by [`Mat::shell_over`] with a live `T` as its context; `x` and `y`
/// are distinct Vecs of its size (PETSc checks both before calling).
unsafe fn shell_product<T: ShellProduct>(
    m: ffi::Mat,
    x: ffi::Vec,
    y: ffi::Vec,
    transpose: bool,
) -> ffi::PetscErrorCode {
    let run = || -> ffi::PetscErrorCode {
        let mut ctx: *mut std::ffi::c_void = ptr::null_mut();
        let (mut xp, mut yp): (*const f64, *mut f64) = (ptr::null(), ptr::null_mut());
        // SAFETY: as the function's contract; the arrays are lent until restored below.
        unsafe {
            let code = ffi::MatShellGetContext(m, &mut ctx as *mut _ as *mut std::ffi::c_void);
            if code != 0 {
                return code;
            }
            let a = &*(ctx as *const T);
            let n = a.rows();
            let code = ffi::VecGetArrayRead(x, &mut xp);
            if code != 0 {
                return code;
            }
            let code = ffi::VecGetArray(y, &mut yp);
            if code != 0 {
                ffi::VecRestoreArrayRead(x, &mut xp);
                return code;
            }
            let (xs, ys) = if n == 0 {
                (&[][..], &mut [][..])
            } else {
                (
                    std::slice::from_raw_parts(xp, n),
                    std::slice::from_raw_parts_mut(yp, n),
                )
            };
            if transpose {
                a.mul_transpose(xs, ys);
            } else {
                a.mul(xs, ys);
            }
            let code = ffi::VecRestoreArray(y, &mut yp);
            let code2 = ffi::VecRestoreArrayRead(x, &mut xp);
            if code != 0 {
                code
            } else {
                code2
            }
        }
    };
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(run))
        .unwrap_or(ffi::PETSC_ERR_LIB as ffi::PetscErrorCode)
}

unsafe extern "C" fn shell_mult<T: ShellProduct>(
    m: ffi::Mat,
    x: ffi::Vec,
    y: ffi::Vec,
) -> ffi::PetscErrorCode {
    // SAFETY: PETSc calls this only as the MatMult of a `shell_over::<T>` Mat.
    unsafe { shell_product::<T>(m, x, y, false) }
}

unsafe extern "C" fn shell_mult_transpose<T: ShellProduct>(
    m: ffi::Mat,
    x: ffi::Vec,
    y: ffi::Vec,
) -> ffi::PetscErrorCode {
    // SAFETY: PETSc calls this only as the MatMultTranspose of a `shell_over::<T>` Mat.
    unsafe { shell_product::<T>(m, x, y, true) }
}

/// Which block rows of a [`BlockCsr`] one rank puts into a distributed Mat, and the global
/// number of each of its local blocks ([`Mat::from_block_rows`]).
#[derive(Debug, Clone, Copy)]
pub struct BlockRows<'a> {
    /// Local block rows `0..owned` are this rank's.
    pub owned: usize,
    /// Global number of this rank's first row: its rows are `first..first + owned`.
    pub first: usize,
    /// Block rows over all ranks.
    pub total: usize,
    /// Global number of each local block row and column; `None` is the identity (one rank).
    pub global: Option<&'a [usize]>,
    /// The local block row of each of this rank's rows, in global order; `None` is
    /// `0..owned` (the velocity system, whose owned rows come first). The mixed system's owned
    /// pressure rows sit among the ghosts' ([`crate::parallel::mixed`]).
    pub local: Option<&'a [usize]>,
}

impl BlockRows<'_> {
    /// All of `a` on one rank.
    pub fn whole(a: &BlockCsr) -> Self {
        BlockRows {
            owned: a.block_rows(),
            first: 0,
            total: a.block_rows(),
            global: None,
            local: None,
        }
    }
}

impl Drop for Mat {
    fn drop(&mut self) {
        if running() {
            // SAFETY: we own one reference; MatDestroy releases it and nulls the handle.
            unsafe { ffi::MatDestroy(&mut self.0) };
        }
    }
}

impl Mat {
    fn create() -> Result<Mat, PetscError> {
        ensure_running()?;
        let mut m = Mat(ptr::null_mut());
        // SAFETY: valid communicator (PETSc is running) and out-pointer.
        check(unsafe { ffi::MatCreate(ffi::PETSC_COMM_WORLD, &mut m.0) })?;
        Ok(m)
    }

    /// An AIJ matrix with block size `bs` (`-mat_type` may change the format), preallocated exactly
    /// from `row_ptr`, filled with one `MatSetValuesBlocked` per block row, assembled and marked
    /// SPD (the velocity system and `S` are, method.md §3.3).
    pub fn from_block_csr(a: &BlockCsr) -> Result<Mat, PetscError> {
        Mat::from_block_csr_marked(a, true)
    }

    /// A scalar CSR matrix as a `seqaij` Mat over arrays that `arrays` owns (no insertion: PETSc's
    /// row-by-row path took 0.023 s of a 0.13 s mixed solve at `bubble_rise` spacing 0.02).
    /// It ignores `-mat_type`: when that option is set, take [`Mat::from_block_csr_unsymmetric`].
    pub fn over_csr_arrays(arrays: &mut CsrArrays) -> Result<Mat, PetscError> {
        let n = petsc_int(arrays.row_ptr.len().saturating_sub(1), "matrix rows")?;
        let cols = petsc_int(arrays.n_cols, "matrix columns")?;
        let mut m = Mat(ptr::null_mut());
        // SAFETY: CSR arrays of n rows with ascending in-range columns (checked in
        // `CsrArrays::refill`); PETSc keeps pointers to them and does not free them. The caller
        // keeps `arrays` alive, and unmoved, until every KSP that holds this Mat is destroyed.
        check(unsafe {
            ffi::MatCreateSeqAIJWithArrays(
                ffi::PETSC_COMM_WORLD,
                n,
                cols,
                arrays.row_ptr.as_mut_ptr(),
                arrays.cols.as_mut_ptr(),
                arrays.values.as_mut_ptr(),
                &mut m.0,
            )
        })?;
        Ok(m)
    }

    /// A distributed AIJ matrix (MPIAIJ) over the two parts that `arrays` owns (no copy, no
    /// insertion; `MatCreateMPIAIJWithSplitArrays`). PETSc renumbers the off-diagonal part's
    /// columns in place when it assembles, so refill `arrays` before each new Mat.
    pub fn over_split_arrays(arrays: &mut SplitCsrArrays) -> Result<Mat, PetscError> {
        ensure_running()?;
        let [m, n, rows, cols] = arrays.sizes;
        let sizes = [
            petsc_int(m, "matrix rows")?,
            petsc_int(n, "matrix columns")?,
            petsc_int(rows, "matrix rows")?,
            petsc_int(cols, "matrix columns")?,
        ];
        let mut m = Mat(ptr::null_mut());
        let (di, dj, da) = &mut arrays.diagonal;
        let (oi, oj, oa) = &mut arrays.off;
        // SAFETY: CSR arrays of `n` local rows, the diagonal part's columns local and ascending,
        // the other part's global and ascending (`SplitCsrArrays::refill`); PETSc keeps
        // pointers to them and does not free them. The caller keeps `arrays` alive, unmoved and
        // unchanged until every object holding this Mat is destroyed.
        check(unsafe {
            ffi::MatCreateMPIAIJWithSplitArrays(
                ffi::PETSC_COMM_WORLD,
                sizes[0],
                sizes[1],
                sizes[2],
                sizes[3],
                di.as_mut_ptr(),
                dj.as_mut_ptr(),
                da.as_mut_ptr(),
                oi.as_mut_ptr(),
                oj.as_mut_ptr(),
                oa.as_mut_ptr(),
                &mut m.0,
            )
        })?;
        Ok(m)
    }

    /// A MATNEST of 2 × 2 blocks (`blocks` row by row) whose block rows and columns are the
    /// index sets `fields` (`MatCreateNest`); the nest takes its own references to both.
    pub fn nest(blocks: [&Mat; 4], fields: &(IndexSet, IndexSet)) -> Result<Mat, PetscError> {
        ensure_running()?;
        let mut m = Mat(ptr::null_mut());
        let is = [fields.0 .0, fields.1 .0];
        let mats = blocks.map(|b| b.0);
        // SAFETY: valid Mats and index sets, 2 × 2 of them, which MatCreateNest references.
        check(unsafe {
            ffi::MatCreateNest(
                ffi::PETSC_COMM_WORLD,
                2,
                is.as_ptr(),
                2,
                is.as_ptr(),
                mats.as_ptr(),
                &mut m.0,
            )
        })?;
        Ok(m)
    }

    /// A `shell` Mat whose products are mphflow's own ([`ShellProduct`]), over the scalar
    /// (block size 1) matrix `a`: `MatMult` is the parallel [`BlockCsr::mul_vec`],
    /// `MatMultTranspose` a serial scatter (for the Krylov methods that need it). PETSc's
    /// `seqaij` product runs on one thread; in 3D (`bubble_rise_3d`) the outer products of the
    /// mixed solve took about 0.8 s per step there. Preconditioners are built from a separate
    /// assembled Pmat.
    ///
    /// # Safety
    /// PETSc keeps a pointer to `a`: `a` must stay alive and unchanged until every object that
    /// holds the returned Mat (a KSP, a PC) is destroyed.
    pub unsafe fn shell_over(a: &BlockCsr) -> Result<Mat, PetscError> {
        if a.bs != 1 {
            return Err(PetscError::wrapper(format!(
                "a shell operator needs a scalar matrix, not block size {}",
                a.bs
            )));
        }
        // SAFETY: the caller's contract.
        unsafe { Self::shell_over_product(a) }
    }

    /// A `shell` Mat over any [`ShellProduct`].
    ///
    /// # Safety
    /// As [`Mat::shell_over`]: `a` must outlive every object that holds the returned Mat.
    pub unsafe fn shell_over_product<T: ShellProduct>(a: &T) -> Result<Mat, PetscError> {
        ensure_running()?;
        let n = petsc_int(a.rows(), "matrix rows")?;
        let mut m = Mat(ptr::null_mut());
        // SAFETY: valid communicator and out-pointer; the context is `a`, which the caller keeps
        // alive (see above); the callbacks have MatMult's and MatMultTranspose's signature.
        unsafe {
            check(ffi::MatCreateShell(
                ffi::PETSC_COMM_WORLD,
                n,
                n,
                n,
                n,
                a as *const T as *mut std::ffi::c_void,
                &mut m.0,
            ))?;
            type MultFn = unsafe extern "C" fn(ffi::Mat, ffi::Vec, ffi::Vec) -> ffi::PetscErrorCode;
            let ops: [(ffi::MatOperation, MultFn); 2] = [
                (ffi::MatOperation::MATOP_MULT, shell_mult::<T>),
                (
                    ffi::MatOperation::MATOP_MULT_TRANSPOSE,
                    shell_mult_transpose::<T>,
                ),
            ];
            for (op, f) in ops {
                check(ffi::MatShellSetOperation(
                    m.0,
                    op,
                    Some(std::mem::transmute::<MultFn, unsafe extern "C" fn()>(f)),
                ))?;
            }
        }
        Ok(m)
    }

    /// `y = A x` (`MatMult`).
    pub fn mult(&self, x: &Vector, y: &mut Vector) -> Result<(), PetscError> {
        // SAFETY: valid Mat and Vecs; PETSc checks their sizes.
        check(unsafe { ffi::MatMult(self.0, x.0, y.0) })
    }

    /// `y = Aᵀ x` (`MatMultTranspose`).
    pub fn mult_transpose(&self, x: &Vector, y: &mut Vector) -> Result<(), PetscError> {
        // SAFETY: valid Mat and Vecs; PETSc checks their sizes.
        check(unsafe { ffi::MatMultTranspose(self.0, x.0, y.0) })
    }

    /// As [`Mat::from_block_csr`] for a matrix that is not symmetric (the mixed system).
    pub fn from_block_csr_unsymmetric(a: &BlockCsr) -> Result<Mat, PetscError> {
        Mat::from_block_csr_marked(a, false)
    }

    fn from_block_csr_marked(a: &BlockCsr, spd: bool) -> Result<Mat, PetscError> {
        Mat::from_block_rows(a, &BlockRows::whole(a), spd)
    }

    /// The distributed form of [`Mat::from_block_csr`] (MPIAIJ on several ranks): this rank
    /// contributes block rows `0..rows.owned` of `a`, as global rows `rows.first..`, with every
    /// local block column renumbered through `rows.global`. Preallocation is exact, split into
    /// the blocks whose columns this rank owns and the rest.
    pub fn from_block_rows(a: &BlockCsr, rows: &BlockRows, spd: bool) -> Result<Mat, PetscError> {
        let bs = a.bs;
        if bs == 0 || a.row_ptr.first() != Some(&0) || a.values.len() != a.stored_blocks() * bs * bs
        {
            return Err(PetscError::wrapper(
                "malformed block matrix (block size, row_ptr or values length)",
            ));
        }
        let local_cols = rows.global.map_or(a.block_rows(), <[usize]>::len);
        let local_row = |k: usize| rows.local.map_or(k, |l| l[k]);
        if rows.owned > a.block_rows()
            || rows.first + rows.owned > rows.total
            || rows
                .local
                .is_some_and(|l| l.len() != rows.owned || l.iter().any(|&i| i >= a.block_rows()))
        {
            return Err(PetscError::wrapper(format!(
                "{} owned block rows from {} of {} global rows do not fit a matrix of {} block rows",
                rows.owned,
                rows.first,
                rows.total,
                a.block_rows()
            )));
        }
        check_columns(a, local_cols)?;
        let global = |c: usize| rows.global.map_or(c, |g| g[c]);
        let mine = rows.first..rows.first + rows.owned;
        let (mut diagonal, mut off) = (vec![], vec![]);
        let (mut diagonal_upper, mut off_upper) = (vec![], vec![]);
        for k in 0..rows.owned {
            let (i, gi) = (local_row(k), rows.first + k);
            if global(i) != gi {
                return Err(PetscError::wrapper(format!(
                    "local row {i} is global row {}, not this rank's row {gi}",
                    global(i)
                )));
            }
            let (mut d, mut o, mut du, mut ou) = (0usize, 0usize, 0usize, 0usize);
            for &c in a.row_cols(i) {
                let gc = global(c as usize);
                if mine.contains(&gc) {
                    d += 1;
                    du += (gc >= gi) as usize;
                } else {
                    o += 1;
                    ou += (gc > gi) as usize;
                }
            }
            diagonal.push(petsc_int(d, "blocks per row")?);
            off.push(petsc_int(o, "blocks per row")?);
            diagonal_upper.push(petsc_int(du, "blocks per row")?);
            off_upper.push(petsc_int(ou, "blocks per row")?);
        }
        let n_local = petsc_int(rows.owned * bs, "matrix rows")?;
        let n = petsc_int(rows.total * bs, "matrix rows")?;
        let m = Mat::create()?;
        // SAFETY: m is a fresh Mat; the count arrays have one entry per owned block row.
        unsafe {
            check(ffi::MatSetSizes(m.0, n_local, n_local, n, n))?;
            check(ffi::MatSetBlockSize(m.0, petsc_int(bs, "block size")?))?;
            check(ffi::MatSetType(m.0, ffi::MATAIJ.as_ptr() as _))?;
            check(ffi::MatSetFromOptions(m.0))?;
            check(ffi::MatXAIJSetPreallocation(
                m.0,
                bs as ffi::PetscInt,
                diagonal.as_ptr(),
                off.as_ptr(),
                diagonal_upper.as_ptr(),
                off_upper.as_ptr(),
            ))?;
            check(ffi::MatSetOption(
                m.0,
                ffi::MatOption::MAT_NEW_NONZERO_ALLOCATION_ERR,
                ffi::PetscBool::PETSC_TRUE,
            ))?;
            if m.type_name()?.contains("sbaij") {
                // SBAIJ stores the upper triangle; the lower blocks we pass are redundant.
                check(ffi::MatSetOption(
                    m.0,
                    ffi::MatOption::MAT_IGNORE_LOWER_TRIANGULAR,
                    ffi::PetscBool::PETSC_TRUE,
                ))?;
            }
        }
        let mut cols: Vec<ffi::PetscInt> = Vec::new();
        let mut values: Vec<f64> = Vec::new();
        for k in 0..rows.owned {
            let i = local_row(k);
            cols.clear();
            for &c in a.row_cols(i) {
                cols.push(petsc_int(global(c as usize), "block column")?);
            }
            // MatSetValuesBlocked takes the block row as one row-major bs × (blocks·bs) array:
            // scalar row r holds row r of every block in turn, not block after block.
            let blocks = a.row_values(i);
            values.clear();
            for r in 0..bs {
                for block in blocks.chunks_exact(bs * bs) {
                    values.extend_from_slice(&block[r * bs..(r + 1) * bs]);
                }
            }
            let row = petsc_int(rows.first + k, "block row")?;
            // SAFETY: `cols` has `cols.len()` block columns and `values` bs·bs values per block.
            check(unsafe {
                ffi::MatSetValuesBlocked(
                    m.0,
                    1,
                    &row,
                    cols.len() as ffi::PetscInt,
                    cols.as_ptr(),
                    values.as_ptr(),
                    ffi::InsertMode::INSERT_VALUES,
                )
            })?;
        }
        // SAFETY: all values are set; assembly and a symmetry hint on a valid Mat.
        unsafe {
            check(ffi::MatAssemblyBegin(
                m.0,
                ffi::MatAssemblyType::MAT_FINAL_ASSEMBLY,
            ))?;
            check(ffi::MatAssemblyEnd(
                m.0,
                ffi::MatAssemblyType::MAT_FINAL_ASSEMBLY,
            ))?;
        }
        if spd {
            m.mark_spd()?;
        }
        Ok(m)
    }

    /// Marks the matrix symmetric positive definite (`MAT_SPD`), as the velocity system and `S`
    /// are (method.md §3.3).
    pub fn mark_spd(&self) -> Result<(), PetscError> {
        // SAFETY: a valid, assembled Mat.
        check(unsafe {
            ffi::MatSetOption(self.0, ffi::MatOption::MAT_SPD, ffi::PetscBool::PETSC_TRUE)
        })
    }

    /// Reads the next matrix from a binary viewer (AIJ; the block size comes from the `.info` file).
    pub fn load(viewer: &BinaryViewer) -> Result<Mat, PetscError> {
        let m = Mat::create()?;
        // SAFETY: valid Mat and viewer.
        unsafe {
            check(ffi::MatSetType(m.0, ffi::MATAIJ.as_ptr() as _))?;
            check(ffi::MatLoad(m.0, viewer.0))?;
        }
        Ok(m)
    }

    /// The matrix format, e.g. `seqaij`.
    pub fn type_name(&self) -> Result<String, PetscError> {
        let mut t: ffi::MatType = ptr::null();
        // SAFETY: valid Mat and out-pointer.
        check(unsafe { ffi::MatGetType(self.0, &mut t) })?;
        Ok(type_name(t))
    }

    /// Block size.
    pub fn block_size(&self) -> Result<usize, PetscError> {
        let mut bs: ffi::PetscInt = 0;
        // SAFETY: valid Mat and out-pointer.
        check(unsafe { ffi::MatGetBlockSize(self.0, &mut bs) })?;
        Ok(bs as usize)
    }

    /// Global number of rows.
    pub fn rows(&self) -> Result<usize, PetscError> {
        let (mut r, mut c): (ffi::PetscInt, ffi::PetscInt) = (0, 0);
        // SAFETY: valid Mat and out-pointers.
        check(unsafe { ffi::MatGetSize(self.0, &mut r, &mut c) })?;
        Ok(r as usize)
    }

    /// The stored entries as a block matrix of block size [`Mat::block_size`]; every block touched
    /// by a stored entry is stored in full.
    pub fn to_block_csr(&self) -> Result<BlockCsr, PetscError> {
        let bs = self.block_size()?.max(1);
        let n = self.rows()?;
        if !n.is_multiple_of(bs) {
            return Err(PetscError::wrapper(format!(
                "{n} rows is not a multiple of the block size {bs}"
            )));
        }
        let mut out = BlockCsr {
            bs,
            row_ptr: vec![0],
            col_idx: vec![],
            values: vec![],
        };
        for block_row in 0..n / bs {
            let mut blocks: std::collections::BTreeMap<u32, Vec<f64>> = Default::default();
            for r in 0..bs {
                let row = (block_row * bs + r) as ffi::PetscInt;
                let mut count: ffi::PetscInt = 0;
                let mut cols: *const ffi::PetscInt = ptr::null();
                let mut vals: *const ffi::PetscScalar = ptr::null();
                // SAFETY: MatGetRow lends `count` columns and values until MatRestoreRow.
                unsafe {
                    check(ffi::MatGetRow(
                        self.0, row, &mut count, &mut cols, &mut vals,
                    ))?;
                    for k in 0..count as usize {
                        let c = *cols.add(k) as usize;
                        let block = blocks
                            .entry((c / bs) as u32)
                            .or_insert_with(|| vec![0.0; bs * bs]);
                        block[r * bs + c % bs] = *vals.add(k);
                    }
                    check(ffi::MatRestoreRow(
                        self.0, row, &mut count, &mut cols, &mut vals,
                    ))?;
                }
            }
            for (c, v) in blocks {
                out.col_idx.push(c);
                out.values.extend(v);
            }
            out.row_ptr.push(out.col_idx.len());
        }
        Ok(out)
    }

    /// Gives the matrix a near-null space (`MatSetNearNullSpace`), which GAMG builds its coarse
    /// spaces from and other preconditioners ignore: `count` vectors of this rank's rows, one
    /// after the other in `vectors`, and `count` the same on every rank (each call is
    /// collective). They are orthonormalised over all ranks first (modified
    /// Gram–Schmidt; PETSc's rule for a null space): a distributed matrix's rows are picked
    /// from vectors orthonormal over each rank's own and ghost rows, which makes them neither.
    /// A vector that is dependent on the ones before it (its norm falls below 1e-10 of what it
    /// was) is left out.
    pub fn set_near_null_space(&self, vectors: &[f64], count: usize) -> Result<(), PetscError> {
        // every rank takes part in every product, also one that owns no row (n = 0)
        let n = vectors.len() / count.max(1);
        let mut vecs: Vec<Vector> = Vec::with_capacity(count);
        for k in 0..count {
            let v = &vectors[k * n..(k + 1) * n];
            let (mut x, _) = self.create_vecs()?;
            x.copy_from(v)?;
            let before = x.norm()?;
            for q in &vecs {
                let d = x.dot(q)?;
                x.add_scaled(-d, q)?;
            }
            let after = x.norm()?;
            if after > 1e-10 * before && after > 0.0 {
                x.scale(1.0 / after)?;
                vecs.push(x);
            }
        }
        let handles: Vec<ffi::Vec> = vecs.iter().map(|v| v.0).collect();
        let mut space: ffi::MatNullSpace = ptr::null_mut();
        // SAFETY: valid Vecs of this Mat's layout; the null space takes its own references to
        // them and the Mat its own to the null space, so both of ours are released here.
        unsafe {
            check(ffi::MatNullSpaceCreate(
                ffi::PETSC_COMM_WORLD,
                ffi::PetscBool::PETSC_FALSE,
                petsc_int(handles.len(), "near-null vectors")?,
                handles.as_ptr(),
                &mut space,
            ))?;
            let set = check(ffi::MatSetNearNullSpace(self.0, space));
            check(ffi::MatNullSpaceDestroy(&mut space))?;
            set?;
        }
        Ok(())
    }

    /// Vectors `(x, b)` with this matrix's layout and block size.
    pub fn create_vecs(&self) -> Result<(Vector, Vector), PetscError> {
        let (mut x, mut b) = (Vector(ptr::null_mut()), Vector(ptr::null_mut()));
        // SAFETY: valid Mat and out-pointers.
        check(unsafe { ffi::MatCreateVecs(self.0, &mut x.0, &mut b.0) })?;
        Ok((x, b))
    }

    /// Writes the matrix to a binary viewer.
    pub fn view(&self, viewer: &BinaryViewer) -> Result<(), PetscError> {
        // SAFETY: valid Mat and viewer.
        check(unsafe { ffi::MatView(self.0, viewer.0) })
    }
}

/// A PETSc vector.
pub struct Vector(pub(crate) ffi::Vec);

impl Drop for Vector {
    fn drop(&mut self) {
        if running() {
            // SAFETY: we own one reference; VecDestroy releases it.
            unsafe { ffi::VecDestroy(&mut self.0) };
        }
    }
}

impl Vector {
    /// A distributed vector with `n_local` entries on this rank, `n` over all (`VecCreateMPI`).
    pub fn mpi(n_local: usize, n: usize) -> Result<Vector, PetscError> {
        ensure_running()?;
        let mut v = Vector(ptr::null_mut());
        // SAFETY: valid communicator and out-pointer.
        check(unsafe {
            ffi::VecCreateMPI(
                ffi::PETSC_COMM_WORLD,
                petsc_int(n_local, "vector length")?,
                petsc_int(n, "vector length")?,
                &mut v.0,
            )
        })?;
        Ok(v)
    }

    /// Reads the next vector from a binary viewer.
    pub fn load(viewer: &BinaryViewer) -> Result<Vector, PetscError> {
        ensure_running()?;
        let mut v = Vector(ptr::null_mut());
        // SAFETY: valid communicator, out-pointer and viewer.
        unsafe {
            check(ffi::VecCreate(ffi::PETSC_COMM_WORLD, &mut v.0))?;
            check(ffi::VecLoad(v.0, viewer.0))?;
        }
        Ok(v)
    }

    /// Global length.
    pub fn size(&self) -> Result<usize, PetscError> {
        let mut n: ffi::PetscInt = 0;
        // SAFETY: valid Vec and out-pointer.
        check(unsafe { ffi::VecGetSize(self.0, &mut n) })?;
        Ok(n as usize)
    }

    /// Copies `values` into this rank's part of the vector (lengths must match).
    pub fn copy_from(&mut self, values: &[f64]) -> Result<(), PetscError> {
        self.expect_len(values.len())?;
        let mut data: *mut ffi::PetscScalar = ptr::null_mut();
        // SAFETY: VecGetArray lends `len` writable values until VecRestoreArray.
        unsafe {
            check(ffi::VecGetArray(self.0, &mut data))?;
            if !values.is_empty() {
                std::slice::from_raw_parts_mut(data, values.len()).copy_from_slice(values);
            }
            check(ffi::VecRestoreArray(self.0, &mut data))
        }
    }

    /// Copies this rank's part of the vector into `out` (lengths must match).
    pub fn copy_to(&self, out: &mut [f64]) -> Result<(), PetscError> {
        self.expect_len(out.len())?;
        let mut data: *const ffi::PetscScalar = ptr::null();
        // SAFETY: VecGetArrayRead lends `len` values until VecRestoreArrayRead.
        unsafe {
            check(ffi::VecGetArrayRead(self.0, &mut data))?;
            if !out.is_empty() {
                out.copy_from_slice(std::slice::from_raw_parts(data, out.len()));
            }
            check(ffi::VecRestoreArrayRead(self.0, &mut data))
        }
    }

    /// Length of this rank's part (the whole length on one rank).
    pub fn local_size(&self) -> Result<usize, PetscError> {
        let mut n: ffi::PetscInt = 0;
        // SAFETY: valid Vec and out-pointer.
        check(unsafe { ffi::VecGetLocalSize(self.0, &mut n) })?;
        Ok(n as usize)
    }

    /// `‖v‖₂` over all ranks.
    pub fn norm(&self) -> Result<f64, PetscError> {
        let mut r: ffi::PetscReal = 0.0;
        // SAFETY: valid Vec and out-pointer.
        check(unsafe { ffi::VecNorm(self.0, ffi::NormType::NORM_2, &mut r) })?;
        Ok(r)
    }

    /// `x · y` over all ranks (`VecDot`).
    pub fn dot(&self, y: &Vector) -> Result<f64, PetscError> {
        let mut r: ffi::PetscScalar = 0.0;
        // SAFETY: valid Vecs of the same layout (PETSc checks) and out-pointer.
        check(unsafe { ffi::VecDot(self.0, y.0, &mut r) })?;
        Ok(r)
    }

    /// `self += alpha x` (`VecAXPY`).
    pub fn add_scaled(&mut self, alpha: f64, x: &Vector) -> Result<(), PetscError> {
        // SAFETY: valid Vecs of the same layout (PETSc checks).
        check(unsafe { ffi::VecAXPY(self.0, alpha, x.0) })
    }

    /// `self *= alpha` (`VecScale`).
    pub fn scale(&mut self, alpha: f64) -> Result<(), PetscError> {
        // SAFETY: valid Vec.
        check(unsafe { ffi::VecScale(self.0, alpha) })
    }

    /// `self = b − self` (`VecAYPX` with α = −1).
    pub fn subtract_from(&mut self, b: &Vector) -> Result<(), PetscError> {
        // SAFETY: valid Vecs of the same layout (PETSc checks).
        check(unsafe { ffi::VecAYPX(self.0, -1.0, b.0) })
    }

    fn expect_len(&self, n: usize) -> Result<(), PetscError> {
        let len = self.local_size()?;
        if len != n {
            return Err(PetscError::wrapper(format!(
                "vector length {len} does not match slice length {n}"
            )));
        }
        Ok(())
    }

    /// Writes the vector to a binary viewer.
    pub fn view(&self, viewer: &BinaryViewer) -> Result<(), PetscError> {
        // SAFETY: valid Vec and viewer.
        check(unsafe { ffi::VecView(self.0, viewer.0) })
    }
}

/// A PETSc binary file viewer (also writes or reads the `.info` options file next to it).
pub struct BinaryViewer(ffi::PetscViewer);

impl Drop for BinaryViewer {
    fn drop(&mut self) {
        if running() {
            // SAFETY: we own the viewer; destroying it flushes and closes the file.
            unsafe { ffi::PetscViewerDestroy(&mut self.0) };
        }
    }
}

impl BinaryViewer {
    /// Opens `path` for writing (`write`) or reading.
    pub fn open(path: &Path, write: bool) -> Result<BinaryViewer, PetscError> {
        ensure_running()?;
        let name = c_string(&path.to_string_lossy())?;
        let mode = if write {
            ffi::PetscFileMode::FILE_MODE_WRITE
        } else {
            ffi::PetscFileMode::FILE_MODE_READ
        };
        let mut v = BinaryViewer(ptr::null_mut());
        // SAFETY: valid communicator, C string and out-pointer.
        check(unsafe {
            ffi::PetscViewerBinaryOpen(ffi::PETSC_COMM_WORLD, name.as_ptr(), mode, &mut v.0)
        })?;
        Ok(v)
    }

    /// Closes the file now, reporting errors that a drop would swallow.
    pub fn close(mut self) -> Result<(), PetscError> {
        // SAFETY: we own the viewer; the handle is nulled so Drop does nothing more.
        check(unsafe { ffi::PetscViewerDestroy(&mut self.0) })
    }
}

/// A PETSc index set (`IS`), here the contiguous ranges of the fields of the mixed system.
pub struct IndexSet(pub(crate) ffi::IS);

impl Drop for IndexSet {
    fn drop(&mut self) {
        if running() {
            // SAFETY: we own one reference; ISDestroy releases it and nulls the handle.
            unsafe { ffi::ISDestroy(&mut self.0) };
        }
    }
}

impl IndexSet {
    /// The indices `first..first + n`.
    pub fn range(first: usize, n: usize) -> Result<IndexSet, PetscError> {
        ensure_running()?;
        let mut is = IndexSet(ptr::null_mut());
        // SAFETY: valid communicator and out-pointer.
        check(unsafe {
            ffi::ISCreateStride(
                ffi::PETSC_COMM_WORLD,
                petsc_int(n, "index set length")?,
                petsc_int(first, "index set start")?,
                1,
                &mut is.0,
            )
        })?;
        Ok(is)
    }

    /// Writes the index set to a binary viewer (`ISLoad` reads it back).
    pub fn view(&self, viewer: &BinaryViewer) -> Result<(), PetscError> {
        // SAFETY: valid IS and viewer.
        check(unsafe { ffi::ISView(self.0, viewer.0) })
    }
}

/// A PETSc Krylov solver context (with its preconditioner).
pub struct Ksp(pub(crate) ffi::KSP);

impl Drop for Ksp {
    fn drop(&mut self) {
        if running() {
            // SAFETY: we own the KSP; KSPDestroy also releases its PC and operator references.
            unsafe { ffi::KSPDestroy(&mut self.0) };
        }
    }
}

impl Ksp {
    /// A new KSP on `PETSC_COMM_WORLD`.
    pub fn create() -> Result<Ksp, PetscError> {
        ensure_running()?;
        let mut k = Ksp(ptr::null_mut());
        // SAFETY: valid communicator and out-pointer.
        check(unsafe { ffi::KSPCreate(ffi::PETSC_COMM_WORLD, &mut k.0) })?;
        Ok(k)
    }

    pub(crate) fn pc(&self) -> Result<ffi::PC, PetscError> {
        let mut pc: ffi::PC = ptr::null_mut();
        // SAFETY: valid KSP; the PC is borrowed (owned by the KSP).
        check(unsafe { ffi::KSPGetPC(self.0, &mut pc) })?;
        Ok(pc)
    }

    /// The Krylov method, e.g. `gmres`.
    pub fn method(&self) -> Result<String, PetscError> {
        let mut t: ffi::KSPType = ptr::null();
        // SAFETY: valid KSP and out-pointer.
        check(unsafe { ffi::KSPGetType(self.0, &mut t) })?;
        Ok(type_name(t))
    }

    /// The preconditioner type, e.g. `hypre`.
    pub fn preconditioner(&self) -> Result<String, PetscError> {
        let mut t: ffi::PCType = ptr::null();
        // SAFETY: valid PC and out-pointer.
        check(unsafe { ffi::PCGetType(self.pc()?, &mut t) })?;
        Ok(type_name(t))
    }

    /// What the last solve did: iterations, whether it converged, and the converged reason by
    /// name (e.g. `CONVERGED_RTOL`).
    pub fn outcome(&self) -> Result<(usize, bool, String), PetscError> {
        let mut iterations: ffi::PetscInt = 0;
        let mut reason = ffi::KSPConvergedReason(0);
        let mut reason_name: *const c_char = ptr::null();
        // SAFETY: valid KSP and out-pointers; the reason name is a static string.
        unsafe {
            check(ffi::KSPGetIterationNumber(self.0, &mut iterations))?;
            check(ffi::KSPGetConvergedReason(self.0, &mut reason))?;
            check(ffi::KSPGetConvergedReasonString(self.0, &mut reason_name))?;
        }
        let name = if reason_name.is_null() {
            format!("reason {}", reason.0)
        } else {
            type_name(reason_name)
        };
        Ok((iterations.max(0) as usize, reason.0 > 0, name))
    }

    /// Iterations of the last split of this KSP's PCFIELDSPLIT (for a Schur split, the Schur
    /// complement's KSP: one per application of the pressure preconditioner when it is
    /// `preonly`), summed over the solves since set-up. Where that split's PC is PCKSP (the
    /// mixed default: a CG on `S` inside a `preonly` split), the inner KSP's iterations are
    /// counted instead, one per application of its multigrid cycle. `None` when the PC is not a
    /// fieldsplit or has not been set up.
    pub fn last_split_total_iterations(&self) -> Result<Option<usize>, PetscError> {
        if self.preconditioner()? != "fieldsplit" {
            return Ok(None);
        }
        let pc = self.pc()?;
        let mut n: ffi::PetscInt = 0;
        let mut subs: *mut ffi::KSP = ptr::null_mut();
        // SAFETY: valid, set-up fieldsplit PC; PETSc allocates the array of `n` borrowed KSPs,
        // which is freed here with PETSc's allocator (PetscFree, a macro around PetscTrFree).
        unsafe {
            check(ffi::PCFieldSplitGetSubKSP(pc, &mut n, &mut subs))?;
            if subs.is_null() {
                return Ok(None);
            }
            let mut total: ffi::PetscInt = 0;
            let counted = if n > 0 {
                Self::total_iterations_within(*subs.add(n as usize - 1), &mut total)
            } else {
                Ok(())
            };
            let freed = match ffi::PetscTrFree {
                Some(free) => check(free(
                    subs.cast(),
                    line!() as _,
                    c"last_split_total_iterations".as_ptr(),
                    c"objects.rs".as_ptr(),
                )),
                None => Err(PetscError::wrapper("PetscTrFree is not set")),
            };
            counted?;
            freed?;
            Ok((n > 0).then_some(total.max(0) as usize))
        }
    }

    /// `ksp`'s total iterations, or those of the KSP inside its PC where that is PCKSP.
    ///
    /// # Safety
    /// `ksp` must be a valid KSP.
    unsafe fn total_iterations_within(
        ksp: ffi::KSP,
        total: &mut ffi::PetscInt,
    ) -> Result<(), PetscError> {
        let mut pc: ffi::PC = ptr::null_mut();
        let mut t: ffi::PCType = ptr::null();
        // SAFETY: valid KSP (the caller's contract); the PC and the inner KSP are borrowed.
        unsafe {
            check(ffi::KSPGetPC(ksp, &mut pc))?;
            check(ffi::PCGetType(pc, &mut t))?;
            let counted = if !t.is_null() && type_name(t) == "ksp" {
                let mut inner: ffi::KSP = ptr::null_mut();
                check(ffi::PCKSPGetKSP(pc, &mut inner))?;
                inner
            } else {
                ksp
            };
            check(ffi::KSPGetTotalIterations(counted, total))
        }
    }

    /// `(rtol, max_it)` as the KSP will use them.
    pub fn tolerances(&self) -> Result<(f64, usize), PetscError> {
        let (mut rtol, mut abstol, mut dtol, mut max_it) = (0.0, 0.0, 0.0, 0);
        // SAFETY: valid KSP and out-pointers.
        check(unsafe {
            ffi::KSPGetTolerances(self.0, &mut rtol, &mut abstol, &mut dtol, &mut max_it)
        })?;
        Ok((rtol, max_it.max(0) as usize))
    }
}

#[cfg(test)]
mod tests {
    use super::CsrArrays;
    use crate::system::BlockCsr;
    use proptest::prelude::*;

    /// A scalar matrix of `n` rows from a dense pattern (`Some(value)` is stored).
    fn scalar(n: usize, dense: &[Option<f64>]) -> BlockCsr {
        let mut a = BlockCsr {
            bs: 1,
            row_ptr: vec![0],
            col_idx: vec![],
            values: vec![],
        };
        for row in dense.chunks(n) {
            for (j, v) in row.iter().enumerate() {
                if let Some(v) = v {
                    a.col_idx.push(j as u32);
                    a.values.push(*v);
                }
            }
            a.row_ptr.push(a.col_idx.len());
        }
        a
    }

    /// The entries of `b` as (row, column, value), shifted by `(r0, c0)`.
    fn entries(b: &CsrArrays, (r0, c0): (usize, usize)) -> Vec<(usize, usize, f64)> {
        let mut out = vec![];
        for (i, w) in b.row_ptr.windows(2).enumerate() {
            for t in w[0] as usize..w[1] as usize {
                assert!((b.cols[t] as usize) < b.n_cols, "column within the block");
                out.push((r0 + i, c0 + b.cols[t] as usize, b.values[t]));
            }
        }
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// The four blocks at any split hold every entry of the matrix once, in their own
        /// numbering, and the whole-matrix copy holds them all.
        #[test]
        fn the_field_blocks_hold_every_entry_once(
            n in 1usize..9,
            at_fraction in 0.0..=1.0f64,
            cells in prop::collection::vec(prop::option::weighted(0.4, -5.0..5.0f64), 64),
        ) {
            let a = scalar(n, &cells[..n * n]);
            let at = ((n as f64) * at_fraction).round() as usize;
            let mut blocks: [CsrArrays; 4] = Default::default();
            let [uu, up, pu, pp] = &mut blocks;
            CsrArrays::refill_blocks(&a, at, [uu, up, pu, pp]).unwrap();
            let offsets = [(0, 0), (0, at), (at, 0), (at, at)];
            let sizes = [(at, at), (at, n - at), (n - at, at), (n - at, n - at)];
            let mut found = vec![];
            for ((b, &o), &(rows, cols)) in blocks.iter().zip(&offsets).zip(&sizes) {
                prop_assert_eq!(b.row_ptr.len(), rows + 1);
                prop_assert_eq!(b.n_cols, cols);
                found.extend(entries(b, o));
            }
            found.sort_by_key(|e| (e.0, e.1));
            // the dense pattern's stored entries, row by row
            let expected: Vec<(usize, usize, f64)> = cells[..n * n]
                .iter()
                .enumerate()
                .filter_map(|(k, v)| v.map(|v| (k / n, k % n, v)))
                .collect();
            prop_assert_eq!(&found, &expected);
            let mut whole = CsrArrays::default();
            whole.refill(&a).unwrap();
            prop_assert_eq!(whole.n_cols, n);
            prop_assert_eq!(&entries(&whole, (0, 0)), &expected);
        }
    }

    #[test]
    fn a_malformed_matrix_or_split_is_an_error() {
        let mut a = scalar(
            3,
            &[
                Some(1.0),
                None,
                Some(2.0),
                None,
                Some(3.0),
                None,
                None,
                None,
                Some(4.0),
            ],
        );
        let mut b: [CsrArrays; 4] = Default::default();
        let [uu, up, pu, pp] = &mut b;
        let err = CsrArrays::refill_blocks(&a, 4, [uu, up, pu, pp]).unwrap_err();
        assert!(err.to_string().contains("split at row 4"), "{err}");
        a.col_idx.swap(0, 1);
        let [uu, up, pu, pp] = &mut b;
        let err = CsrArrays::refill_blocks(&a, 1, [uu, up, pu, pp]).unwrap_err();
        assert!(err.to_string().contains("row 0 has columns"), "{err}");
        assert!(CsrArrays::default().refill(&a).is_err());
    }
}
