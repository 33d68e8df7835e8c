//! Sparse matrix with dense `bs × bs` blocks in compressed-row form (BCSR).
//!
//! The blocks of a block row are stored one after another, each block row-major (`bs * bs`
//! values). Note that PETSc's `MatSetValuesBlocked` wants one block row as a single row-major
//! `bs × (blocks·bs)` array instead; the PETSc backend reorders each row before inserting.

/// Square block-sparse matrix, symmetric in the velocity system but stored in full.
#[derive(Debug, Clone, Default)]
pub struct BlockCsr {
    /// Block size (the spatial dimension in the velocity system).
    pub bs: usize,
    /// `row_ptr[i]..row_ptr[i+1]` are the blocks of block row `i`.
    pub row_ptr: Vec<usize>,
    /// Block column of each stored block, ascending within a row.
    pub col_idx: Vec<u32>,
    /// `bs * bs` values per stored block, row-major.
    pub values: Vec<f64>,
}

impl BlockCsr {
    /// Number of block rows.
    pub fn block_rows(&self) -> usize {
        self.row_ptr.len().saturating_sub(1)
    }

    /// Number of scalar rows.
    pub fn rows(&self) -> usize {
        self.block_rows() * self.bs
    }

    /// Number of stored blocks.
    pub fn stored_blocks(&self) -> usize {
        self.col_idx.len()
    }

    /// Block columns of block row `i`.
    pub fn row_cols(&self, i: usize) -> &[u32] {
        &self.col_idx[self.row_ptr[i]..self.row_ptr[i + 1]]
    }

    /// Values of block row `i` (all its blocks, `bs*bs` each).
    pub fn row_values(&self, i: usize) -> &[f64] {
        let b2 = self.bs * self.bs;
        &self.values[self.row_ptr[i] * b2..self.row_ptr[i + 1] * b2]
    }

    /// Position of block `(i, j)` in the block arrays, if stored.
    pub fn find(&self, i: usize, j: usize) -> Option<usize> {
        let cols = self.row_cols(i);
        cols.binary_search(&(j as u32))
            .ok()
            .map(|p| self.row_ptr[i] + p)
    }

    /// Scalar entry `(r, c)` (0 if not stored).
    pub fn get(&self, r: usize, c: usize) -> f64 {
        let bs = self.bs;
        match self.find(r / bs, c / bs) {
            Some(p) => self.values[p * bs * bs + (r % bs) * bs + c % bs],
            None => 0.0,
        }
    }

    /// `y = A x`, parallel over block rows.
    pub fn mul_vec(&self, x: &[f64], y: &mut [f64]) {
        match self.bs {
            2 => self.mul_vec_fixed::<2>(x, y),
            3 => self.mul_vec_fixed::<3>(x, y),
            1 => self.mul_vec_fixed::<1>(x, y),
            bs => panic!("block size {bs} is not supported (1, 2 or 3)"),
        }
    }

    fn mul_vec_fixed<const B: usize>(&self, x: &[f64], y: &mut [f64]) {
        use rayon::prelude::*;
        y.par_chunks_mut(B)
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, yi)| {
                let mut acc = [0.0; B];
                for p in self.row_ptr[i]..self.row_ptr[i + 1] {
                    let j = self.col_idx[p] as usize;
                    let blk = &self.values[p * B * B..(p + 1) * B * B];
                    let xj = &x[j * B..(j + 1) * B];
                    for r in 0..B {
                        for c in 0..B {
                            acc[r] += blk[r * B + c] * xj[c];
                        }
                    }
                }
                yi.copy_from_slice(&acc);
            });
    }

    /// The matrix as a dense row-major array (tests and tiny systems only).
    pub fn to_dense(&self) -> Vec<f64> {
        let n = self.rows();
        let bs = self.bs;
        let mut d = vec![0.0; n * n];
        for i in 0..self.block_rows() {
            for p in self.row_ptr[i]..self.row_ptr[i + 1] {
                let j = self.col_idx[p] as usize;
                for r in 0..bs {
                    for c in 0..bs {
                        d[(i * bs + r) * n + j * bs + c] = self.values[p * bs * bs + r * bs + c];
                    }
                }
            }
        }
        d
    }

    /// Largest `|A_rc - A_cr|` relative to the largest `|A_rc|`.
    pub fn asymmetry(&self) -> f64 {
        let bs = self.bs;
        let mut max_abs: f64 = 0.0;
        let mut max_diff: f64 = 0.0;
        for i in 0..self.block_rows() {
            for p in self.row_ptr[i]..self.row_ptr[i + 1] {
                let j = self.col_idx[p] as usize;
                let q = self.find(j, i);
                for r in 0..bs {
                    for c in 0..bs {
                        let a = self.values[p * bs * bs + r * bs + c];
                        let b = q.map_or(0.0, |q| self.values[q * bs * bs + c * bs + r]);
                        max_abs = max_abs.max(a.abs());
                        max_diff = max_diff.max((a - b).abs());
                    }
                }
            }
        }
        if max_abs > 0.0 {
            max_diff / max_abs
        } else {
            0.0
        }
    }
}

/// Where each column of one sparse row is stored, by scatter into a table over all columns:
/// [`RowSlots::slot`] is one load where a binary search over the row was (the assembly loops
/// look up a slot per neighbour pair, or per pair of pairs). One table per thread, reloaded per
/// row; a lookup checks that the column is in the row, as the search did.
#[derive(Debug, Clone, Default)]
pub struct RowSlots {
    slot: Vec<u32>,
}

impl RowSlots {
    /// A table for column indices below `columns`.
    pub fn new(columns: usize) -> Self {
        RowSlots {
            slot: vec![0; columns],
        }
    }

    /// Makes the table describe the row with these columns.
    #[inline]
    pub fn load(&mut self, cols: &[u32]) {
        for (s, &c) in cols.iter().enumerate() {
            self.slot[c as usize] = s as u32;
        }
    }

    /// Position of column `j` in the loaded row `cols`; panics with `why` if the row lacks it.
    #[inline]
    pub fn slot(&self, cols: &[u32], j: usize, why: &str) -> usize {
        let s = self.slot[j] as usize;
        assert!(cols.get(s) == Some(&(j as u32)), "column {j}: {why}");
        s
    }
}

#[cfg(test)]
mod tests {
    use super::RowSlots;

    #[test]
    fn row_slots_find_each_column_and_refuse_a_stale_one() {
        let mut slots = RowSlots::new(10);
        let first = [1u32, 4, 7, 9];
        slots.load(&first);
        for (s, &c) in first.iter().enumerate() {
            assert_eq!(slots.slot(&first, c as usize, "test"), s);
        }
        // a new row: its columns resolve, and a column of only the old row is refused
        let second = [0u32, 2, 7];
        slots.load(&second);
        assert_eq!(slots.slot(&second, 7, "test"), 2);
        assert_eq!(slots.slot(&second, 2, "test"), 1);
        let stale = std::panic::catch_unwind(|| slots.slot(&second, 9, "not in the row"));
        assert!(stale.is_err());
        let never = std::panic::catch_unwind(|| slots.slot(&second, 5, "not in the row"));
        assert!(never.is_err());
    }
}
