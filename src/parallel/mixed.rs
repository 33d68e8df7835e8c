//! The mixed system over ranks (issue 17): the global numbering of one rank's velocity and
//! pressure rows, for one distributed matrix with the fields `u` and `p`.
//!
//! Each rank assembles the mixed system ([`MixedSystem`]) of its particles, owned and ghost,
//! with the ghosts' scales from their owners (`MixedSystem::rebuild_with_ghosts`). Its owned
//! rows are one process's rows: an owned fluid particle's `u` rows reach the carriers within
//! `R_P` and the fluid within `R_V`, an owned carrier's `p` row the fluid within `R_P`, all of
//! them on the rank (`R_max ≥ 2 R_P`), and `S`'s rows the carriers within `2 R_P`.
//!
//! Decisions:
//! - **Carriers go with their particles.** A carrier's pressure row belongs to the owner of
//!   its particle, fluid or wall; a wall carrier has only that row. A rank decides which of
//!   its own walls carry pressure (those within `R_P` of fluid, which is on the rank); a
//!   ghost wall that an owned row reaches is within `R_P` of owned fluid, so its owner counts
//!   it too.
//! - **Order.** Rank `r`'s rows come after every lower rank's: its owned fluid's velocity
//!   components (`D` per particle, in the layout's order), then its owned carriers' pressure
//!   rows (in the system's carrier order). So each rank's `u` and `p` index sets are two
//!   contiguous ranges, and the `p` field's numbering (the `user` Schur matrix's) is the
//!   ranks' carriers in rank order.
//! - **Ghosts** learn their numbers from their owners (one ghost refresh of three values per
//!   particle); a local unknown that no owned row reaches may be unnumbered (`usize::MAX`),
//!   which the PETSc fill rejects should a row reach it after all.

use super::comm::{gather_u64, Communicator};
use super::exchange::{ExchangeError, LocalParticles};
use crate::system::MixedSystem;

/// No global number: the local unknown is not a row of any rank that this rank's rows reach.
pub const UNNUMBERED: usize = usize::MAX;

/// The global rows of one rank's part of the mixed system (see the module documentation).
#[derive(Debug, Clone, Default)]
pub struct MixedNumbering {
    /// Global number of this rank's first row.
    pub first: usize,
    /// Rows of all ranks.
    pub total: usize,
    /// This rank's velocity rows (`D` per owned fluid particle); its rows are these, then its
    /// pressure rows.
    pub owned_u: usize,
    /// The local row of each of this rank's rows, in global order.
    pub rows: Vec<usize>,
    /// Global number of each local unknown (`u` then `q`, the system's layout).
    pub global: Vec<usize>,
    /// Number of this rank's first velocity unknown within the `u` field, and the `u` field's
    /// size over all ranks.
    pub u_first: usize,
    pub u_total: usize,
    /// Number of each local velocity unknown within the `u` field.
    pub u_global: Vec<usize>,
    /// Number of this rank's first carrier within the `p` field.
    pub q_first: usize,
    /// Carriers of all ranks.
    pub q_total: usize,
    /// The local carrier of each of this rank's pressure rows, in order.
    pub q_rows: Vec<usize>,
    /// Number of each local carrier within the `p` field.
    pub q_global: Vec<usize>,
}

impl MixedNumbering {
    /// The numbering of `sys`, assembled on `local`'s particles (fluid particle `i` is local
    /// particle `i`; carrier `q` is particle `sys.particle[q]`). Collective.
    pub fn new<const D: usize>(
        comm: &dyn Communicator,
        local: &LocalParticles<D>,
        sys: &MixedSystem,
    ) -> Result<Self, ExchangeError> {
        let n_fluid = local.particles.n_fluid;
        assert!(
            sys.dim == D && sys.n_u == D * n_fluid && sys.particle.len() == sys.n_q,
            "the mixed system is not of this rank's particles"
        );
        let owned_fluid = local.n_owned_fluid();
        let owned_u = D * owned_fluid;
        let q_rows: Vec<usize> = (0..sys.n_q)
            .filter(|&q| !local.ghost[sys.particle[q] as usize])
            .collect();
        let owned = owned_u + q_rows.len();
        let counts = gather_u64(comm, owned as u64)?;
        let q_counts = gather_u64(comm, q_rows.len() as u64)?;
        let u_counts = gather_u64(comm, owned_u as u64)?;
        let before = |c: &[u64]| c[..comm.rank()].iter().sum::<u64>() as usize;
        let (first, q_first, u_first) = (before(&counts), before(&q_counts), before(&u_counts));
        // per particle: its first velocity row, its pressure row, its first place in the u
        // field, its place in the p field
        const W: usize = 4;
        let none = -1.0;
        let mut per = vec![none; W * local.id.len()];
        for i in 0..owned_fluid {
            per[W * i] = (first + D * i) as f64;
            per[W * i + 2] = (u_first + D * i) as f64;
        }
        for (k, &q) in q_rows.iter().enumerate() {
            let at = W * sys.particle[q] as usize;
            per[at + 1] = (first + owned_u + k) as f64;
            per[at + 3] = (q_first + k) as f64;
        }
        local.ghost_values(comm, &mut per, W)?;
        let number = |v: f64| if v < 0.0 { UNNUMBERED } else { v as usize };
        let mut global = Vec::with_capacity(sys.unknowns());
        let mut u_global = Vec::with_capacity(sys.n_u);
        for i in 0..n_fluid {
            let (base, u_base) = (number(per[W * i]), number(per[W * i + 2]));
            global.extend((0..D).map(|c| base.saturating_add(c)));
            u_global.extend((0..D).map(|c| u_base.saturating_add(c)));
        }
        let mut q_global = Vec::with_capacity(sys.n_q);
        for &part in &sys.particle {
            global.push(number(per[W * part as usize + 1]));
            q_global.push(number(per[W * part as usize + 3]));
        }
        let mut rows: Vec<usize> = (0..owned_u).collect();
        rows.extend(q_rows.iter().map(|&q| sys.n_u + q));
        Ok(MixedNumbering {
            first,
            total: counts.iter().sum::<u64>() as usize,
            owned_u,
            rows,
            global,
            u_first,
            u_total: u_counts.iter().sum::<u64>() as usize,
            u_global,
            q_first,
            q_total: q_counts.iter().sum::<u64>() as usize,
            q_rows,
            q_global,
        })
    }
}

#[cfg(feature = "petsc")]
impl MixedNumbering {
    /// The rows this rank puts into the distributed mixed matrix.
    pub fn block_rows(&self) -> crate::solver::petsc::BlockRows<'_> {
        crate::solver::petsc::BlockRows {
            owned: self.rows.len(),
            first: self.first,
            total: self.total,
            global: Some(&self.global),
            local: Some(&self.rows),
        }
    }

    /// Block `(r, c)` of the mixed matrix (`0`: the `u` field, `1`: the `p` field): this
    /// rank's rows of field `r` in the columns of field `c`, each numbered within its field,
    /// for a MATNEST of the four blocks. `n_u` is the system's local velocity unknowns.
    pub fn field_block(
        &self,
        n_u: usize,
        r: usize,
        c: usize,
    ) -> crate::solver::petsc::BlockLayout<'_> {
        let (rows, row_first, row_total) = match r {
            0 => (&self.rows[..self.owned_u], self.u_first, self.u_total),
            _ => (&self.rows[self.owned_u..], self.q_first, self.q_total),
        };
        let n = self.global.len();
        let (cols, col_global, col_first, col_owned, col_total) = match c {
            0 => (
                0..n_u,
                &self.u_global[..],
                self.u_first,
                self.owned_u,
                self.u_total,
            ),
            _ => (
                n_u..n,
                &self.q_global[..],
                self.q_first,
                self.q_rows.len(),
                self.q_total,
            ),
        };
        crate::solver::petsc::BlockLayout {
            rows,
            row_first,
            row_total,
            cols,
            col_global,
            col_first,
            col_owned,
            col_total,
        }
    }

    /// The rows this rank puts into the distributed `user` Schur matrix (the `p` field).
    pub fn schur_rows(&self) -> crate::solver::petsc::BlockRows<'_> {
        crate::solver::petsc::BlockRows {
            owned: self.q_rows.len(),
            first: self.q_first,
            total: self.q_total,
            global: Some(&self.q_global),
            local: Some(&self.q_rows),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parallel::comm::SingleProcess;
    use crate::parallel::partition::{CellBisection, Partitioner};

    /// One rank: 40 fluid particles, 10 walls, of which walls 2 and 7 carry pressure. Its rows
    /// are all the rows, velocity rows first, in the system's order.
    #[test]
    fn one_rank_numbers_its_velocity_rows_then_its_pressure_rows() {
        let (all, g) = crate::parallel::exchange::tests::line();
        let d = CellBisection { cell: 0.1 }.partition(&g, &all.x, 1);
        let mut local = LocalParticles::own_share(&all, 2, &d, 0);
        local.refresh_ghosts(&SingleProcess, &d, 0.2).unwrap();
        let mut sys = MixedSystem::default();
        (sys.dim, sys.n_u, sys.n_q) = (2, 80, 42);
        sys.particle = (0..40).chain([42, 47]).collect();
        let n = MixedNumbering::new(&SingleProcess, &local, &sys).unwrap();
        assert_eq!((n.first, n.total, n.owned_u), (0, 122, 80));
        assert_eq!(n.rows, (0..122).collect::<Vec<_>>());
        assert_eq!(n.global, (0..122).collect::<Vec<_>>());
        assert_eq!((n.q_first, n.q_total), (0, 42));
        assert_eq!((n.u_first, n.u_total), (0, 80));
        assert_eq!(n.u_global, (0..80).collect::<Vec<_>>());
        assert_eq!(n.q_rows, (0..42).collect::<Vec<_>>());
        assert_eq!(n.q_global, (0..42).collect::<Vec<_>>());
    }
}
