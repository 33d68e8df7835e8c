//! The factors of `A = M + K + C Λ Cᵀ` (method.md §3.2) that the pressure-Schur preconditioner
//! needs, and the Schur complement `S = Λ⁻¹ + Cᵀ M⁻¹ C` on the pressure carriers.
//!
//! By the Sherman–Morrison–Woodbury identity
//! `(M + C Λ Cᵀ)⁻¹ = M⁻¹ − M⁻¹ C S⁻¹ Cᵀ M⁻¹`, so when the viscous block `K` is small next to
//! `M` (water: `c_ij ≈ 10 μ/l² ≈ 20` against `ρ/Δt = 10⁷` at `bubble_rise`'s settings), the
//! velocity system reduces to one scalar, Poisson-like system in `S` per preconditioner
//! application. `S` has one row per particle `k` with `λ_k > 0` that is a column of `C`: every
//! such fluid particle and every such wall particle within `R_P` of a fluid particle. Particles
//! with `λ_k = 0` contribute nothing to `C Λ Cᵀ` and are left out.

use super::{BlockCsr, RowSlots};
use crate::particles::kernel::Kernels;
use crate::particles::neighbours::NeighborLists;
use crate::particles::{MaterialTable, Particles};
use rayon::prelude::*;

/// `M`, `C`, `Λ` and `S` of one time step; empty unless a preconditioner asked for them.
#[derive(Debug, Clone, Default)]
pub struct PressureCoupling {
    /// Spatial dimension.
    pub dim: usize,
    /// `ρ_i/Δt` per fluid particle (the diagonal of `M`).
    pub inertia: Vec<f64>,
    /// `C` by fluid rows: entries `c_ptr[i]..c_ptr[i+1]` of `c_col` (rows of `S`) and of
    /// `c_val` (`dim` values each, the vector `C_ik`).
    pub c_ptr: Vec<usize>,
    /// Column (row of `S`) of each entry of `C`.
    pub c_col: Vec<u32>,
    /// `C_ik`, `dim` values per entry.
    pub c_val: Vec<f64>,
    /// `Cᵀ` by rows of `S`: entries `ct_ptr[s]..ct_ptr[s+1]` of `ct_row` (fluid particles) and
    /// `ct_val`.
    pub ct_ptr: Vec<usize>,
    /// Fluid particle of each entry of `Cᵀ`.
    pub ct_row: Vec<u32>,
    /// `C_ik`, `dim` values per entry of `Cᵀ`.
    pub ct_val: Vec<f64>,
    /// Particle index of each row of `S`.
    pub particle: Vec<u32>,
    /// `λ_k` of each row of `S`.
    pub lambda: Vec<f64>,
    /// `S = Λ⁻¹ + Cᵀ M⁻¹ C`, scalar (block size 1); empty when assembled without it.
    pub schur: BlockCsr,
    /// The diagonal of `S`, always assembled (the mixed form's scaling needs only it).
    pub schur_diagonal: Vec<f64>,
    /// The lattice's pressure modes over the rows of `S`, one vector after the other: the
    /// `2^dim` fields `Π_{d ∈ m} (−1)^{⌊x_d/l⌋}` (values ±1) that the particle gradient does
    /// not see on a lattice, GAMG's near-null space under `-mphflow_near_null lattice` (the
    /// consumer orthonormalises them, [`orthonormalise`], only then); assembled with `S`.
    pub lattice_modes: Vec<f64>,
    /// Row of `S` of each particle (`u32::MAX`: none); scratch.
    row_of: Vec<u32>,
}

impl PressureCoupling {
    /// Rows of `S`.
    pub fn schur_rows(&self) -> usize {
        self.lambda.len()
    }

    /// Vectors in [`PressureCoupling::lattice_modes`].
    pub fn lattice_mode_count(&self) -> usize {
        self.lattice_modes
            .len()
            .checked_div(self.schur_rows())
            .unwrap_or(0)
    }

    /// True when nothing was assembled.
    pub fn is_empty(&self) -> bool {
        self.inertia.is_empty()
    }

    /// `out = C y` (fluid components; `y` indexed by rows of `S`).
    pub fn apply_c(&self, y: &[f64], out: &mut [f64]) {
        let d = self.dim;
        out.par_chunks_mut(d)
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, o)| {
                o.iter_mut().for_each(|v| *v = 0.0);
                for p in self.c_ptr[i]..self.c_ptr[i + 1] {
                    let yk = y[self.c_col[p] as usize];
                    for (r, v) in o.iter_mut().enumerate() {
                        *v += self.c_val[p * d + r] * yk;
                    }
                }
            });
    }

    /// `out = Cᵀ w` (rows of `S`; `w` indexed by fluid components).
    pub fn apply_ct(&self, w: &[f64], out: &mut [f64]) {
        let d = self.dim;
        out.par_iter_mut()
            .enumerate()
            .with_min_len(512)
            .for_each(|(s, o)| {
                let mut acc = 0.0;
                for p in self.ct_ptr[s]..self.ct_ptr[s + 1] {
                    let i = self.ct_row[p] as usize;
                    for r in 0..d {
                        acc += self.ct_val[p * d + r] * w[i * d + r];
                    }
                }
                *o = acc;
            });
    }

    /// Fills `M`, `C`, `Λ`, the diagonal of `S` and, when `with_schur`, `S` itself from the
    /// neighbour lists (method.md §3.2). `c_self[k]` is `C_kk = Σ_{m ∈ N_P(k)} g_km e_km`, and
    /// every column of `C` carries its centre's `L_k` ([`super::DivergenceMetric`]).
    #[allow(clippy::too_many_arguments)]
    pub fn assemble<const D: usize>(
        &mut self,
        k: &Kernels,
        nl: &NeighborLists<D>,
        p: &Particles<D>,
        mats: &MaterialTable,
        c_self: &[crate::Vector<D>],
        metric: &super::DivergenceMetric,
        dt: f64,
        with_schur: bool,
    ) {
        let nf = p.n_fluid;
        let n = p.len();
        let rp = k.r_p;
        let lam = |i: usize| mats.bulk_viscosity[p.type_id[i] as usize];
        self.dim = D;
        self.inertia.clear();
        self.inertia
            .extend((0..nf).map(|i| mats.density[p.type_id[i] as usize] / dt));
        // Rows of S: fluid particles with λ > 0, then wall particles with λ > 0 near fluid.
        self.row_of.clear();
        self.row_of.resize(n, u32::MAX);
        self.particle.clear();
        for i in 0..n {
            let carrier = lam(i) > 0.0
                && (i < nf
                    || nl
                        .within(i, rp)
                        .iter()
                        .any(|e| (e.j as usize) < nf && e.r > 0.0));
            if carrier {
                self.row_of[i] = self.particle.len() as u32;
                self.particle.push(i as u32);
            }
        }
        self.lambda.clear();
        self.lambda
            .extend(self.particle.iter().map(|&i| lam(i as usize)));
        // C by fluid rows: C_ii = c_self[i], C_ik = g_ik e_ik = (-w'/r) (x_k - x_i).
        let row_of = &self.row_of;
        self.c_ptr.clear();
        self.c_ptr.push(0);
        self.c_col.clear();
        self.c_val.clear();
        for i in 0..nf {
            if row_of[i] != u32::MAX {
                self.c_col.push(row_of[i]);
                self.c_val.extend(c_self[i].iter());
            }
            for e in nl.within(i, rp) {
                let kk = e.j as usize;
                if e.r == 0.0 || row_of[kk] == u32::MAX {
                    continue;
                }
                self.c_col.push(row_of[kk]);
                let c = metric.apply(kk, (-k.dw_q(e.r, rp) / e.r) * e.dx);
                self.c_val.extend(c.iter());
            }
            self.c_ptr.push(self.c_col.len());
        }
        // Cᵀ by a counting sort over the columns.
        let ns = self.particle.len();
        self.ct_ptr.clear();
        self.ct_ptr.resize(ns + 1, 0);
        for &s in &self.c_col {
            self.ct_ptr[s as usize + 1] += 1;
        }
        for s in 0..ns {
            self.ct_ptr[s + 1] += self.ct_ptr[s];
        }
        let mut next = self.ct_ptr[..ns].to_vec();
        self.ct_row.clear();
        self.ct_row.resize(self.c_col.len(), 0);
        self.ct_val.clear();
        self.ct_val.resize(self.c_val.len(), 0.0);
        for i in 0..nf {
            for q in self.c_ptr[i]..self.c_ptr[i + 1] {
                let s = self.c_col[q] as usize;
                let at = next[s];
                next[s] += 1;
                self.ct_row[at] = i as u32;
                self.ct_val[at * D..(at + 1) * D].copy_from_slice(&self.c_val[q * D..(q + 1) * D]);
            }
        }
        // diag S_ss = λ_s⁻¹ + Σ_{i ∈ Cᵀ[s]} |C_is|² / m_i
        let (ct_ptr, ct_row, ct_val) = (&self.ct_ptr, &self.ct_row, &self.ct_val);
        let (inertia, lambda) = (&self.inertia, &self.lambda);
        self.schur_diagonal.clear();
        self.schur_diagonal.extend((0..ns).map(|s| {
            1.0 / lambda[s]
                + (ct_ptr[s]..ct_ptr[s + 1])
                    .map(|q| {
                        let c = &ct_val[q * D..(q + 1) * D];
                        c.iter().map(|x| x * x).sum::<f64>() / inertia[ct_row[q] as usize]
                    })
                    .sum::<f64>()
        }));
        if with_schur {
            self.lattice_modes_of(p, k.spacing);
        } else {
            self.lattice_modes.clear();
        }
        let sch = &mut self.schur;
        sch.bs = 1;
        sch.row_ptr.clear();
        sch.row_ptr.push(0);
        if !with_schur {
            sch.col_idx.clear();
            sch.values.clear();
            return;
        }
        // S row s: λ_s⁻¹ on the diagonal plus Σ_{i ∈ Cᵀ[s]} Σ_{l ∈ C[i]} C_is · C_il / m_i.
        // Its columns are the carriers that share a fluid neighbour with s: the pattern of
        // Cᵀ C, not every carrier within 2 R_P (at 0.02 in 2D a third of those pairs share
        // none, and their stored zeros made each BoomerAMG sweep on S a third dearer).
        let (c_ptr, c_col, c_val) = (&self.c_ptr, &self.c_col, &self.c_val);
        let (ct_ptr, ct_row, ct_val) = (&self.ct_ptr, &self.ct_row, &self.ct_val);
        let row_columns = |s: usize, seen: &mut ColumnMarks, visit: &mut dyn FnMut(u32)| {
            seen.next_row();
            seen.mark(s as u32);
            visit(s as u32);
            for &i in &ct_row[ct_ptr[s]..ct_ptr[s + 1]] {
                let i = i as usize;
                for &l in &c_col[c_ptr[i]..c_ptr[i + 1]] {
                    if seen.mark(l) {
                        visit(l);
                    }
                }
            }
        };
        let lengths: Vec<usize> = (0..ns)
            .into_par_iter()
            .map_init(
                || ColumnMarks::new(ns),
                |seen, s| {
                    let mut count = 0;
                    row_columns(s, seen, &mut |_| count += 1);
                    count
                },
            )
            .collect();
        let mut acc = 0;
        for l in &lengths {
            acc += l;
            sch.row_ptr.push(acc);
        }
        sch.col_idx.clear();
        sch.col_idx.resize(acc, 0);
        sch.values.clear();
        sch.values.resize(acc, 0.0);
        let mut rows: Vec<(&mut [u32], &mut [f64])> = Vec::with_capacity(ns);
        let (mut cols_rest, mut vals_rest) = (&mut sch.col_idx[..], &mut sch.values[..]);
        for l in &lengths {
            let (c, c2) = cols_rest.split_at_mut(*l);
            let (v, v2) = vals_rest.split_at_mut(*l);
            rows.push((c, v));
            cols_rest = c2;
            vals_rest = v2;
        }
        let (inertia, lambda) = (&self.inertia, &self.lambda);
        rows.into_par_iter().enumerate().for_each_init(
            || (RowSlots::new(ns), ColumnMarks::new(ns)),
            |(slots, seen), (s, (cols, vals))| {
                let mut m = 0;
                row_columns(s, seen, &mut |l| {
                    cols[m] = l;
                    m += 1;
                });
                cols.sort_unstable();
                slots.load(cols);
                let cols = &*cols;
                vals[slots.slot(cols, s, "S stores its diagonal")] = 1.0 / lambda[s];
                for q in ct_ptr[s]..ct_ptr[s + 1] {
                    let i = ct_row[q] as usize;
                    let c_is = &ct_val[q * D..(q + 1) * D];
                    let inv_m = 1.0 / inertia[i];
                    for t in c_ptr[i]..c_ptr[i + 1] {
                        let c_il = &c_val[t * D..(t + 1) * D];
                        let dot: f64 = (0..D).map(|r| c_is[r] * c_il[r]).sum();
                        let at = slots.slot(
                            cols,
                            c_col[t] as usize,
                            "the row holds every carrier sharing a fluid neighbour",
                        );
                        vals[at] += dot * inv_m;
                    }
                }
            },
        );
    }

    /// Fills [`PressureCoupling::lattice_modes`]: the `2^D` fields `Π_{d ∈ m} (−1)^{⌊x_d/l⌋}`
    /// over the carriers, for every subset `m` of the axes (the constant for the empty one).
    /// `(C q)_i = Σ_k g_ik e_ik (q_i + q_k)` (method.md §3.2) is a sum of odd
    /// kernel gradients, so on a lattice it vanishes for every field that is even about each
    /// particle: these `2^D` fields. They are the near-null space of `S` (only `Λ⁻¹` and the
    /// lattice's disorder hold them up), and AMG, which expects near-null errors to be smooth,
    /// cannot reduce the rough ones (docs/studies/default_strategy/README.md). Given to GAMG as
    /// its near-null space (`-mphflow_near_null lattice`) they cut the growth of its V-cycles
    /// per halving of the spacing from 1.87× and 1.83× to 1.55× and 1.40× (0.02 to 0.005).
    /// Decision: the lattice is the one of the current positions and the scene's spacing `l`;
    /// where the particles have moved off it the fields are less exact there, which costs
    /// iterations, never accuracy.
    fn lattice_modes_of<const D: usize>(&mut self, p: &Particles<D>, spacing: f64) {
        let ns = self.particle.len();
        let count = 1usize << D;
        let modes = &mut self.lattice_modes;
        modes.clear();
        modes.resize(count * ns, 0.0);
        for (s, &i) in self.particle.iter().enumerate() {
            let odd: [bool; D] =
                std::array::from_fn(|d| ((p.x[i as usize][d] / spacing).floor() as i64) & 1 == 1);
            for m in 0..count {
                let flips = (0..D).filter(|&d| m >> d & 1 == 1 && odd[d]).count();
                modes[m * ns + s] = if flips % 2 == 0 { 1.0 } else { -1.0 };
            }
        }
    }
}

/// Modified Gram–Schmidt over the consecutive vectors of length `n` in `vectors`, dropping
/// those that depend on the earlier ones (a field the carriers cannot tell from the others, as
/// in a domain one cell wide); returns how many are kept, packed at the front.
pub fn orthonormalise(vectors: &mut [f64], n: usize) -> usize {
    if n == 0 {
        return 0;
    }
    let mut kept = 0;
    for m in 0..vectors.len() / n {
        let (done, rest) = vectors.split_at_mut(m * n);
        let v = &mut rest[..n];
        let scale = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        for u in done.chunks_exact(n).take(kept) {
            let dot: f64 = u.iter().zip(v.iter()).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(x, a)| *x -= dot * a);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm <= 1e-8 * scale {
            continue;
        }
        v.iter_mut().for_each(|x| *x /= norm);
        if kept != m {
            vectors.copy_within(m * n..(m + 1) * n, kept * n);
        }
        kept += 1;
    }
    kept
}

/// Which columns a row of `S` has met so far: a stamp per column, so that each row starts
/// afresh without clearing the table.
struct ColumnMarks {
    stamp: Vec<u32>,
    row: u32,
}

impl ColumnMarks {
    fn new(columns: usize) -> Self {
        ColumnMarks {
            stamp: vec![0; columns],
            row: 0,
        }
    }

    fn next_row(&mut self) {
        self.row += 1;
    }

    /// Marks column `c`; true the first time in this row.
    #[inline]
    fn mark(&mut self, c: u32) -> bool {
        let fresh = self.stamp[c as usize] != self.row;
        self.stamp[c as usize] = self.row;
        fresh
    }
}
