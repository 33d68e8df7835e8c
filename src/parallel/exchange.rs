//! The particles one rank holds, and the two exchanges of a distributed step (issue 17):
//! migration of the particles that left the rank's region, and the refresh of its ghosts.
//!
//! **Layout.** [`LocalParticles::particles`] keeps the rule the whole step relies on, fluid in
//! `[0, n_fluid)` and walls after. Within each kind the owned particles come first, then the
//! ghosts, each group sorted by global id:
//! `[owned fluid | ghost fluid | owned walls | ghost walls]`. Sorting by id makes a rank's order
//! independent of the order messages arrived in, so a run is repeatable.
//!
//! **Global id** is a particle's index in the scene's initial particle list, which every rank
//! builds the same way. It travels with the particle.
//!
//! **Record.** A particle travels as `4 D + 4` `f64`s: id, type, `x`, `u`, `x_unwrapped`
//! (NaN for walls), the wall frame's normal, depth and least gap (NaN for fluid). Ids and
//! types are exact in an `f64` below 2⁵³.

use super::comm::{exchange_f64, Communicator};
use super::halo::{ghost_sends, migrations, SendLists, Unowned};
use super::partition::Decomposition;
use crate::particles::{Particles, WallFrame};
use crate::Vector;
use thiserror::Error;

/// A failed exchange.
#[derive(Debug, Error)]
pub enum ExchangeError {
    /// A particle left the box: no rank owns it.
    #[error(transparent)]
    Unowned(#[from] Unowned),
    /// The transport failed.
    #[error(transparent)]
    Comm(#[from] super::comm::CommError),
    /// Derived values were exchanged before any ghost refresh (or after a migration).
    #[error("no ghost routes: refresh the ghosts after migrating, before exchanging their values")]
    NoGhostRoutes,
}

/// The particles this rank holds: its own and its ghosts.
#[derive(Debug, Clone)]
pub struct LocalParticles<const D: usize> {
    /// Positions, velocities, types and wall frames, in the layout of the module doc.
    pub particles: Particles<D>,
    /// Global id of each particle.
    pub id: Vec<u64>,
    /// Whether each particle is a ghost (another rank owns it).
    pub ghost: Vec<bool>,
    /// Types `0..n_phases` are fluid.
    pub n_phases: usize,
    /// Who gets which of this rank's particles as ghosts, and where the ghosts that came in
    /// sit: set by [`Self::refresh_ghosts`], used by [`Self::ghost_values`].
    plan: Option<GhostPlan>,
}

/// The routes of the last ghost refresh, reused for derived values until the particles move.
#[derive(Debug, Clone)]
struct GhostPlan {
    /// Local indices (current layout) sent to each rank.
    sends: SendLists,
    /// Local index of each ghost, in the order ghosts arrive (by sending rank, then in the
    /// sender's order).
    arrivals: Vec<usize>,
}

/// Global velocity rows of one step ([`LocalParticles::fluid_numbering`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FluidNumbering {
    /// This rank's first row: its rows are `first..first + owned`.
    pub first: usize,
    /// Owned fluid particles (rows) of this rank.
    pub owned: usize,
    /// Fluid particles (rows) of all ranks.
    pub total: usize,
    /// Global row of each local fluid particle, owned and ghost (`[0, n_fluid)`).
    pub row: Vec<usize>,
}

#[cfg(feature = "petsc")]
impl FluidNumbering {
    /// The rows this rank puts into a distributed PETSc matrix.
    pub fn block_rows(&self) -> crate::solver::petsc::BlockRows<'_> {
        crate::solver::petsc::BlockRows {
            owned: self.owned,
            first: self.first,
            total: self.total,
            global: Some(&self.row),
            local: None,
        }
    }
}

/// Values per particle record.
pub const fn record_width(d: usize) -> usize {
    4 * d + 4
}

impl<const D: usize> LocalParticles<D> {
    /// The particles of the whole scene that `rank` owns under `d`, with no ghosts yet.
    /// Every rank builds the scene's particles the same way and keeps its own.
    pub fn own_share(
        all: &Particles<D>,
        n_phases: usize,
        d: &Decomposition<D>,
        rank: usize,
    ) -> Self {
        let mine: Vec<usize> = (0..all.len())
            .filter(|&i| d.owns(rank, &all.x[i]))
            .collect();
        Self::from_indices(all, n_phases, &mine)
    }

    /// The particles `indices` of the whole scene, owned by this rank, whatever region they
    /// lie in (a [`Self::migrate`] then sends them where they belong).
    pub fn from_indices(all: &Particles<D>, n_phases: usize, indices: &[usize]) -> Self {
        let mut records = vec![];
        for &i in indices {
            push_record(&mut records, all, i as u64, i);
        }
        Self::from_records(n_phases, &records, &[]).0
    }

    /// Number of particles this rank owns (fluid and wall).
    pub fn n_owned(&self) -> usize {
        self.ghost.iter().filter(|g| !**g).count()
    }

    /// Number of owned fluid particles: the velocity unknowns this rank assembles.
    pub fn n_owned_fluid(&self) -> usize {
        (0..self.particles.n_fluid)
            .filter(|&i| !self.ghost[i])
            .count()
    }

    /// The local indices of the owned particles (fluid then walls).
    pub fn owned(&self) -> Vec<usize> {
        (0..self.id.len()).filter(|&i| !self.ghost[i]).collect()
    }

    /// Sends the owned particles that left this rank's region to their new owners and takes
    /// in those that entered it; drops the ghosts (refresh them with [`Self::refresh_ghosts`]).
    pub fn migrate(
        &mut self,
        comm: &dyn Communicator,
        d: &Decomposition<D>,
    ) -> Result<(), ExchangeError> {
        let owned = self.owned();
        let x: Vec<Vector<D>> = owned.iter().map(|&i| self.particles.x[i]).collect();
        let lists = migrations(d, comm.rank(), &x)?;
        let mut leaving = vec![false; owned.len()];
        for (_, list) in &lists {
            for &k in list {
                leaving[k] = true;
            }
        }
        let got = self.send(comm, &owned, &lists)?;
        let mut stay = vec![];
        for (k, &i) in owned.iter().enumerate() {
            if !leaving[k] {
                push_record(&mut stay, &self.particles, self.id[i], i);
            }
        }
        *self = Self::from_records(self.n_phases, &[stay, got.concat()].concat(), &[]).0;
        Ok(())
    }

    /// Replaces the ghosts by the particles other ranks own within `reach` of this rank's
    /// region, with their current state. Call after [`Self::migrate`].
    pub fn refresh_ghosts(
        &mut self,
        comm: &dyn Communicator,
        d: &Decomposition<D>,
        reach: f64,
    ) -> Result<(), ExchangeError> {
        let owned = self.owned();
        let x: Vec<Vector<D>> = owned.iter().map(|&i| self.particles.x[i]).collect();
        let lists = ghost_sends(d, comm.rank(), &x, reach);
        let ghosts = self.send(comm, &owned, &lists)?.concat();
        let mut mine = vec![];
        for &i in &owned {
            push_record(&mut mine, &self.particles, self.id[i], i);
        }
        let (mut next, at) = Self::from_records(self.n_phases, &mine, &ghosts);
        // the k-th owned record sits at at[k] now; the ghosts' arrivals follow them
        let sends = lists
            .into_iter()
            .map(|(r, list)| (r, list.into_iter().map(|k| at[k]).collect()))
            .collect();
        next.plan = Some(GhostPlan {
            sends,
            arrivals: at[owned.len()..].to_vec(),
        });
        *self = next;
        Ok(())
    }

    /// Copies each owned particle's `width` values in `values` to the ranks that hold it as a
    /// ghost: the exchange of ε, nᵃ and G after the density stage. `values` holds `width`
    /// values per local particle, or per local fluid particle (`[0, n_fluid)`: the velocity
    /// unknowns), in local order. Uses the routes of the last [`Self::refresh_ghosts`].
    pub fn ghost_values(
        &self,
        comm: &dyn Communicator,
        values: &mut [f64],
        width: usize,
    ) -> Result<(), ExchangeError> {
        let n = values.len() / width.max(1);
        assert!(
            values.len() == width * n && (n == self.id.len() || n == self.particles.n_fluid),
            "width values per particle, or per fluid particle"
        );
        let plan = self.plan.as_ref().ok_or(ExchangeError::NoGhostRoutes)?;
        // a fluid-only vector skips the walls on both sides: wall or fluid is the particle's own
        let mut to: Vec<Vec<f64>> = vec![vec![]; comm.size()];
        for (rank, list) in &plan.sends {
            for &i in list.iter().filter(|&&i| i < n) {
                to[*rank].extend_from_slice(&values[i * width..(i + 1) * width]);
            }
        }
        let got = exchange_f64(comm, &to, width)?.concat();
        let arrivals: Vec<usize> = plan.arrivals.iter().copied().filter(|&i| i < n).collect();
        if got.len() != width * arrivals.len() {
            return Err(ExchangeError::Comm(super::comm::CommError {
                call: "MPI_Alltoallv",
                message: format!(
                    "{} ghost values arrived for {} ghosts of width {width}",
                    got.len(),
                    arrivals.len()
                ),
            }));
        }
        for (k, &i) in arrivals.iter().enumerate() {
            values[i * width..(i + 1) * width].copy_from_slice(&got[k * width..(k + 1) * width]);
        }
        Ok(())
    }

    /// The global velocity-row numbering of this step: every rank numbers its owned fluid
    /// particles contiguously after the lower ranks' (in id order), and learns its ghosts'
    /// numbers from their owners. Renew it whenever the particles migrate.
    pub fn fluid_numbering(
        &self,
        comm: &dyn Communicator,
    ) -> Result<FluidNumbering, ExchangeError> {
        let owned = self.n_owned_fluid();
        let counts = super::comm::gather_u64(comm, owned as u64)?;
        let first = counts[..comm.rank()].iter().sum::<u64>() as usize;
        let total = counts.iter().sum::<u64>() as usize;
        // owned fluid come first in the layout; the ghost fluid get theirs from the owner
        let mut row: Vec<f64> = (0..self.particles.n_fluid)
            .map(|i| (first + i) as f64)
            .collect();
        self.ghost_values(comm, &mut row, 1)?;
        Ok(FluidNumbering {
            first,
            owned,
            total,
            row: row.iter().map(|&r| r as usize).collect(),
        })
    }

    /// Sends the records of `owned[k]` for every `k` in each list to its rank; returns what
    /// arrived, by sending rank.
    fn send(
        &self,
        comm: &dyn Communicator,
        owned: &[usize],
        lists: &SendLists,
    ) -> Result<Vec<Vec<f64>>, ExchangeError> {
        let mut to: Vec<Vec<f64>> = vec![vec![]; comm.size()];
        for (rank, list) in lists {
            for &k in list {
                let i = owned[k];
                push_record(&mut to[*rank], &self.particles, self.id[i], i);
            }
        }
        Ok(exchange_f64(comm, &to, record_width(D))?)
    }

    /// Builds the layout of the module doc from owned and ghost records; also returns where
    /// each record landed (owned records first, then ghosts, in the order given).
    fn from_records(n_phases: usize, owned: &[f64], ghosts: &[f64]) -> (Self, Vec<usize>) {
        let w = record_width(D);
        // (is wall, is ghost, id, record, input position)
        let mut rows: Vec<(bool, bool, u64, &[f64], usize)> = owned
            .chunks_exact(w)
            .map(|r| (false, r))
            .chain(ghosts.chunks_exact(w).map(|r| (true, r)))
            .enumerate()
            .map(|(k, (g, r))| ((r[1] as usize) >= n_phases, g, r[0] as u64, r, k))
            .collect();
        rows.sort_unstable_by_key(|&(wall, g, id, _, _)| (wall, g, id));
        let mut at = vec![0; rows.len()];
        for (i, row) in rows.iter().enumerate() {
            at[row.4] = i;
        }
        let n_fluid = rows.iter().take_while(|r| !r.0).count();
        let v = |r: &[f64], at: usize| Vector::<D>::from_fn(|k, _| r[at + k]);
        let mut p = Particles {
            x: Vec::with_capacity(rows.len()),
            u: Vec::with_capacity(rows.len()),
            type_id: Vec::with_capacity(rows.len()),
            n_fluid,
            x_unwrapped: Vec::with_capacity(n_fluid),
            wall_frame: Vec::with_capacity(rows.len() - n_fluid),
        };
        for (k, &(wall, _, _, r, _)) in rows.iter().enumerate() {
            p.type_id.push(r[1] as u16);
            p.x.push(v(r, 2));
            p.u.push(v(r, 2 + D));
            if k < n_fluid {
                p.x_unwrapped.push(v(r, 2 + 2 * D));
            }
            if wall {
                p.wall_frame.push(WallFrame {
                    normal: v(r, 2 + 3 * D),
                    depth: r[2 + 4 * D],
                    min_gap: r[3 + 4 * D],
                });
            }
        }
        let local = LocalParticles {
            particles: p,
            id: rows.iter().map(|r| r.2).collect(),
            ghost: rows.iter().map(|r| r.1).collect(),
            n_phases,
            plan: None,
        };
        (local, at)
    }
}

/// Appends particle `i` of `p`, with global id `id`, as one record.
fn push_record<const D: usize>(out: &mut Vec<f64>, p: &Particles<D>, id: u64, i: usize) {
    out.push(id as f64);
    out.push(p.type_id[i] as f64);
    out.extend(p.x[i].iter());
    out.extend(p.u[i].iter());
    if i < p.n_fluid {
        out.extend(p.x_unwrapped[i].iter());
        out.extend(std::iter::repeat_n(f64::NAN, D + 2));
    } else {
        let f = &p.wall_frame[i - p.n_fluid];
        out.extend(std::iter::repeat_n(f64::NAN, D));
        out.extend(f.normal.iter());
        out.push(f.depth);
        out.push(f.min_gap);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::parallel::comm::SingleProcess;
    use crate::parallel::partition::{CellBisection, Partitioner};
    use crate::particles::neighbours::BoxGeometry;

    /// 40 fluid particles on a line through a unit box, then 10 wall particles below them.
    pub(crate) fn line() -> (Particles<2>, BoxGeometry<2>) {
        let n = 40;
        let x: Vec<Vector<2>> = (0..n)
            .map(|k| Vector::<2>::new((k as f64 + 0.5) / n as f64, 0.5))
            .chain((0..10).map(|k| Vector::<2>::new((k as f64 + 0.5) / 10.0, 0.05)))
            .collect();
        let u = (0..x.len())
            .map(|k| Vector::<2>::new(k as f64, -(k as f64)))
            .collect();
        let frame = |k: usize| WallFrame {
            normal: Vector::<2>::new(0.0, 1.0),
            depth: 0.01 * k as f64,
            min_gap: 0.5,
        };
        let p = Particles {
            type_id: (0..x.len())
                .map(|k| if k < n { (k % 2) as u16 } else { 2 })
                .collect(),
            x_unwrapped: x[..n]
                .iter()
                .map(|v| v + Vector::<2>::new(3.0, 0.0))
                .collect(),
            wall_frame: (0..10).map(frame).collect(),
            u,
            x,
            n_fluid: n,
        };
        let g = BoxGeometry {
            min: Vector::<2>::zeros(),
            max: Vector::<2>::from_element(1.0),
            periodic: [false; 2],
        };
        (p, g)
    }

    #[test]
    fn records_carry_every_field_and_land_in_the_layout_whatever_their_order() {
        let (all, _) = line();
        let mut recs = vec![];
        for i in (0..all.len()).rev() {
            push_record(&mut recs, &all, i as u64, i);
        }
        let local = LocalParticles::<2>::from_records(2, &recs, &[]).0;
        assert_eq!(local.particles.n_fluid, 40);
        assert_eq!(local.id, (0..50).collect::<Vec<u64>>());
        assert_eq!(local.particles.x, all.x);
        assert_eq!(local.particles.u, all.u);
        assert_eq!(local.particles.type_id, all.type_id);
        assert_eq!(local.particles.x_unwrapped, all.x_unwrapped);
        assert_eq!(local.particles.wall_frame, all.wall_frame);
        assert!(local.ghost.iter().all(|g| !g));
        // odd ids as ghosts: [owned fluid | ghost fluid | owned walls | ghost walls]
        let (mut mine, mut theirs) = (vec![], vec![]);
        for i in 0..all.len() {
            let out = if i % 2 == 0 { &mut mine } else { &mut theirs };
            push_record(out, &all, i as u64, i);
        }
        let split = LocalParticles::<2>::from_records(2, &theirs, &mine).0;
        let odd = |r: std::ops::Range<u64>| r.filter(|i| i % 2 == 1);
        let even = |r: std::ops::Range<u64>| r.filter(|i| i % 2 == 0);
        let expect: Vec<u64> = odd(0..40)
            .chain(even(0..40))
            .chain(odd(40..50))
            .chain(even(40..50))
            .collect();
        assert_eq!(split.id, expect);
        assert_eq!(split.n_owned(), 25);
        assert_eq!(split.n_owned_fluid(), 20);
        assert_eq!(split.particles.n_fluid, 40);
        for (k, &id) in split.id.iter().enumerate() {
            assert_eq!(split.ghost[k], id % 2 == 0);
            assert_eq!(split.particles.x[k], all.x[id as usize]);
        }
        assert_eq!(split.particles.wall_frame[0], all.wall_frame[1]);
    }

    /// The line's particles, all owned by the one rank of its decomposition.
    fn one_rank() -> (Decomposition<2>, LocalParticles<2>) {
        let (all, g) = line();
        let d = CellBisection { cell: 0.1 }.partition(&g, &all.x, 1);
        let local = LocalParticles::own_share(&all, 2, &d, 0);
        (d, local)
    }

    #[test]
    fn one_rank_migrates_nothing_and_has_no_ghosts() {
        let (d, mut local) = one_rank();
        local.particles.x[3].x = 0.99;
        local.migrate(&SingleProcess, &d).unwrap();
        local.refresh_ghosts(&SingleProcess, &d, 0.2).unwrap();
        assert_eq!(local.n_owned(), 50);
        assert_eq!(local.particles.x[3].x, 0.99);
        assert!(local.ghost.iter().all(|g| !g));
    }

    #[test]
    fn ghost_values_need_routes_and_one_rank_numbers_its_fluid_in_order() {
        let (d, mut local) = one_rank();
        let mut v = vec![1.0; 50];
        let e = local.ghost_values(&SingleProcess, &mut v, 1).unwrap_err();
        assert!(matches!(e, ExchangeError::NoGhostRoutes), "{e}");
        local.refresh_ghosts(&SingleProcess, &d, 0.2).unwrap();
        local.ghost_values(&SingleProcess, &mut v, 1).unwrap();
        assert_eq!(v, vec![1.0; 50]);
        let n = local.fluid_numbering(&SingleProcess).unwrap();
        assert_eq!((n.first, n.owned, n.total), (0, 40, 40));
        assert_eq!(n.row, (0..40).collect::<Vec<_>>());
        local.migrate(&SingleProcess, &d).unwrap();
        assert!(
            local.fluid_numbering(&SingleProcess).is_err(),
            "a migration drops the routes"
        );
    }

    #[test]
    fn a_particle_that_left_the_box_is_an_error() {
        let (d, mut local) = one_rank();
        local.particles.x[7].y = 1.5;
        let e = local.migrate(&SingleProcess, &d).unwrap_err();
        assert!(e.to_string().contains("particle 7"), "{e}");
    }
}
