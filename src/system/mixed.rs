//! The velocity–pressure saddle point of one time step (`[solver] formulation = "mixed"`).
//!
//! The velocity system `A u = b`, `A = M + K + C Λ Cᵀ` (method.md §3.2), is the Schur
//! complement of a saddle point with one pressure-like unknown `q_k = λ_k D_k(u)` per pressure
//! carrier `k` (the rows of `S` in [`PressureCoupling`]: fluid particles and the wall particles
//! within `R_P` of them, each with `λ_k > 0`). With `D_k(u) = (Cᵀ u)_k + d_k^w`, where `d^w` is
//! the known wall-velocity part, the step solves
//!
//! ```text
//! [ M + K    C  ] [u]   [ b_u ]      b_u = M u* − C (κ ε⁺) + K_fw W     (b without −C Λ d^w)
//! [ −Cᵀ    Λ⁻¹  ] [q] = [ d^w ]
//! ```
//!
//! Eliminating `q = Λ (Cᵀ u + d^w)` gives back `(M + K + C Λ Cᵀ) u = b_u − C Λ d^w = b` exactly.
//!
//! Decisions:
//! - **Sign.** The pressure rows are negated against the symmetric layout
//!   `[[M + K, C], [Cᵀ, −Λ⁻¹]]`, so the Schur complement PCFIELDSPLIT forms on the `p` split,
//!   `A₁₁ − A₁₀ A₀₀⁻¹ A₀₁ = Λ⁻¹ + Cᵀ (M + K)⁻¹ C`, and its `selfp` approximation
//!   `Λ⁻¹ + Cᵀ diag(M + K)⁻¹ C`, are SPD: AMG and CG see SPD matrices on both splits. The
//!   price is a non-symmetric (but positive stable) whole, for GMRES-type outer methods, not
//!   MINRES.
//! - **Scaling.** Rows and columns are scaled by one diagonal `Dₛ`: `1/√diag(M + K)` on the
//!   velocity unknowns and `1/√diag(S)` on the pressure unknowns, with mphflow's
//!   `S = Λ⁻¹ + Cᵀ M⁻¹ C`. At density ratio 1000 the gas rows of `M` are 1000 times weaker
//!   than the liquid rows and `Λ⁻¹` is tiny next to `M`: unscaled, a residual test of rtol would
//!   mean nothing for the gas velocities and nothing at all for `q`. The stopping test is on
//!   `‖Dₛ(b − 𝒜 x)‖ / ‖Dₛ b‖` of this scaled system; both splits keep their SPD character,
//!   and the Schur complement of the scaled system is `Dₛ S Dₛ` on the pressure unknowns.
//! - **The `user` Schur preconditioner** is mphflow's `S` (scaled the same way), so
//!   `-pc_fieldsplit_schur_precondition user` is mphflow's pressure-Schur preconditioner inside
//!   PETSc's block machinery.

use super::{BlockCsr, PressureCoupling, VelocitySystem};
use rayon::prelude::*;

/// The scaled saddle-point system of one step, as one scalar CSR matrix (block size 1):
/// unknowns `0..n_u` are the velocity components (`dim` per fluid particle, as in
/// [`VelocitySystem`]), `n_u..n_u + n_q` the pressure unknowns `q` (rows of `S`).
#[derive(Debug, Clone, Default)]
pub struct MixedSystem {
    /// Spatial dimension.
    pub dim: usize,
    /// Velocity unknowns, `dim × n_fluid`.
    pub n_u: usize,
    /// Pressure unknowns, one per carrier.
    pub n_q: usize,
    /// The scaled matrix `Dₛ 𝒜 Dₛ`.
    pub matrix: BlockCsr,
    /// The scaled right-hand side `Dₛ [b_u; d^w]`.
    pub rhs: Vec<f64>,
    /// `Dₛ`, one entry per unknown: the solution is `x = Dₛ y` for the scaled unknowns `y`.
    pub scale: Vec<f64>,
    /// mphflow's `S = Λ⁻¹ + Cᵀ M⁻¹ C`, scaled (`Dₛ S Dₛ` on the pressure unknowns): the `user`
    /// Schur preconditioner; empty when the coupling was assembled without `S`.
    pub schur: BlockCsr,
    /// Particle index of each pressure unknown.
    pub particle: Vec<u32>,
    /// The lattice's pressure modes of [`PressureCoupling::lattice_modes`], unscaled; empty
    /// without `schur` ([`MixedSystem::schur_near_null_space`] scales them).
    pressure_modes: Vec<f64>,
    /// The u block `Dₛ (M + K) Dₛ` of `matrix` again, in `dim × dim` blocks (the velocity
    /// system's layout), for [`MixedSystem::mul_vec`]: the product is bound by memory
    /// bandwidth, and blocks take a quarter (2D) to a third (3D) fewer bytes than scalar rows.
    u_block: BlockCsr,
    /// The `C` columns of the u rows again, `Dₛ C Dₛ` by fluid particle: particle `i`'s
    /// entries are `c_ptr[i]..c_ptr[i + 1]`, each a pressure unknown `c_col` and `dim` values
    /// in `c_val`. Stored apart from the blocks so that the product streams through both
    /// (read from the tails of the scalar rows they cost as much as the blocks themselves).
    c_ptr: Vec<usize>,
    c_col: Vec<u32>,
    c_val: Vec<f64>,
    /// The per-particle scales of [`MixedSystem::rebuild_with_ghosts`]'s exchange, kept from
    /// step to step.
    ghost_scales: Vec<f64>,
}

/// `buf` cut into consecutive rows of the given lengths, for a parallel fill.
fn split_rows(buf: &mut [f64], lengths: impl Iterator<Item = usize>) -> Vec<&mut [f64]> {
    let mut rows = Vec::with_capacity(lengths.size_hint().0);
    let mut rest = buf;
    for len in lengths {
        let (row, after) = rest.split_at_mut(len);
        rows.push(row);
        rest = after;
    }
    rows
}

impl MixedSystem {
    /// Builds the mixed system from the `u` block `base` (`M + K` and `b_u`, from
    /// [`super::VelocityAssembler::inertia_and_pressure`] with [`super::Coupling::InPressureRows`]
    /// and the viscosity stage), the
    /// coupling `C`, `Λ`, `S` of this step, and the wall-velocity divergence `d^w` per particle.
    pub fn build(
        base: &VelocitySystem,
        coupling: &PressureCoupling,
        wall_divergence: &[f64],
    ) -> MixedSystem {
        let mut mixed = MixedSystem::default();
        mixed.rebuild(base, coupling, wall_divergence);
        mixed
    }

    /// [`MixedSystem::build`] into this system's buffers, which the time loop reuses from step
    /// to step (about 10⁷ matrix entries in 3D, which fresh allocations would page in anew).
    pub fn rebuild(
        &mut self,
        base: &VelocitySystem,
        coupling: &PressureCoupling,
        wall_divergence: &[f64],
    ) {
        self.set_scale(base, coupling);
        self.fill(base, coupling, wall_divergence);
    }

    /// [`MixedSystem::rebuild`] on one rank's particles of a distributed step (issue 17), where
    /// fluid particle `i` is particle `i` of `n_particles`: the ghosts' scales are wrong (their
    /// rows of `M + K` and `S` are cut at the halo), so `exchange` (the ghost refresh of
    /// `width` values per particle) brings them from their owners before the scaled matrix is
    /// filled. Every owned row then comes out as one process's, scaled alike.
    pub fn rebuild_with_ghosts(
        &mut self,
        base: &VelocitySystem,
        coupling: &PressureCoupling,
        wall_divergence: &[f64],
        n_particles: usize,
        exchange: impl FnOnce(&mut [f64], usize) -> Result<(), String>,
    ) -> Result<(), String> {
        self.set_scale(base, coupling);
        let (d, n_u) = (self.dim, self.n_u);
        // per particle: d velocity scales (fluid), then the pressure scale (carriers)
        let w = d + 1;
        let mut per = std::mem::take(&mut self.ghost_scales);
        per.clear();
        per.resize(w * n_particles, 0.0);
        for (i, s) in self.scale[..n_u].chunks_exact(d).enumerate() {
            per[i * w..i * w + d].copy_from_slice(s);
        }
        for (q, &part) in coupling.particle.iter().enumerate() {
            per[part as usize * w + d] = self.scale[n_u + q];
        }
        exchange(&mut per, w)?;
        for (i, s) in self.scale[..n_u].chunks_exact_mut(d).enumerate() {
            s.copy_from_slice(&per[i * w..i * w + d]);
        }
        for (q, &part) in coupling.particle.iter().enumerate() {
            self.scale[n_u + q] = per[part as usize * w + d];
        }
        self.ghost_scales = per;
        self.fill(base, coupling, wall_divergence);
        Ok(())
    }

    /// `Dₛ`: `1/√diag(M + K)` on u, `1/√diag(S)` on q; also sets the sizes.
    fn set_scale(&mut self, base: &VelocitySystem, coupling: &PressureCoupling) {
        let (d, nf) = (base.dim, base.n_fluid);
        let (n_u, n_q) = (d * nf, coupling.schur_rows());
        let a = &base.matrix;
        let b2 = d * d;
        (self.dim, self.n_u, self.n_q) = (d, n_u, n_q);
        let scale = &mut self.scale;
        scale.clear();
        scale.resize(n_u + n_q, 0.0);
        scale[..n_u]
            .par_chunks_mut(d)
            .enumerate()
            .for_each(|(i, s)| {
                let (cols, vals) = (a.row_cols(i), a.row_values(i));
                let at = cols.binary_search(&(i as u32)).expect("diagonal block");
                for (r, s) in s.iter_mut().enumerate() {
                    *s = 1.0 / vals[at * b2 + r * d + r].sqrt();
                }
            });
        for (q, s) in coupling.schur_diagonal.iter().enumerate() {
            scale[n_u + q] = 1.0 / s.sqrt();
        }
    }

    /// The scaled matrix, right-hand side, `user` Schur matrix and product copies, with the
    /// scale [`MixedSystem::set_scale`] left.
    fn fill(
        &mut self,
        base: &VelocitySystem,
        coupling: &PressureCoupling,
        wall_divergence: &[f64],
    ) {
        let (d, nf, n_u, n_q) = (self.dim, base.n_fluid, self.n_u, self.n_q);
        let a = &base.matrix;
        let b2 = d * d;
        let scale = &self.scale;
        // Row lengths: u rows hold their blocks' d columns and the C entries; q rows hold the
        // Cᵀ entries (d per fluid particle) and the diagonal.
        let m = &mut self.matrix;
        m.bs = 1;
        let row_ptr = &mut m.row_ptr;
        row_ptr.clear();
        row_ptr.push(0usize);
        for i in 0..nf {
            let len = a.row_cols(i).len() * d + (coupling.c_ptr[i + 1] - coupling.c_ptr[i]);
            for _ in 0..d {
                row_ptr.push(row_ptr.last().unwrap() + len);
            }
        }
        for q in 0..n_q {
            let len = (coupling.ct_ptr[q + 1] - coupling.ct_ptr[q]) * d + 1;
            row_ptr.push(row_ptr.last().unwrap() + len);
        }
        let nnz = *row_ptr.last().unwrap();
        // every entry is written below
        m.col_idx.resize(nnz, 0);
        m.values.resize(nnz, 0.0);
        let mut rows: Vec<(usize, &mut [u32], &mut [f64])> = Vec::with_capacity(n_u + n_q);
        let (mut cr, mut vr) = (&mut m.col_idx[..], &mut m.values[..]);
        for (row, w) in row_ptr.windows(2).enumerate() {
            let (c, c2) = cr.split_at_mut(w[1] - w[0]);
            let (v, v2) = vr.split_at_mut(w[1] - w[0]);
            rows.push((row, c, v));
            cr = c2;
            vr = v2;
        }
        let sc = scale;
        rows.into_par_iter()
            .for_each_init(Vec::new, |tail, (row, cols, vals)| {
                let mut m = 0;
                let mut push = |c: usize, v: f64| {
                    cols[m] = c as u32;
                    vals[m] = sc[row] * v * sc[c];
                    m += 1;
                };
                if row < n_u {
                    let (i, r) = (row / d, row % d);
                    for (blk, &j) in a.row_cols(i).iter().enumerate() {
                        let block = &a.row_values(i)[blk * b2..(blk + 1) * b2];
                        for c in 0..d {
                            push(d * j as usize + c, block[r * d + c]);
                        }
                    }
                    for p in coupling.c_ptr[i]..coupling.c_ptr[i + 1] {
                        push(n_u + coupling.c_col[p] as usize, coupling.c_val[p * d + r]);
                    }
                } else {
                    let q = row - n_u;
                    // Cᵀ rows list their fluid particles in ascending order (a counting sort
                    // over the rows of C), so the columns d·i + c ascend as written; the q
                    // columns come after every u column, so the diagonal goes last
                    for p in coupling.ct_ptr[q]..coupling.ct_ptr[q + 1] {
                        let i = coupling.ct_row[p] as usize;
                        for c in 0..d {
                            push(d * i + c, -coupling.ct_val[p * d + c]);
                        }
                    }
                    push(row, 1.0 / coupling.lambda[q]);
                }
                // u rows: block columns ascend, C columns (all ≥ n_u) follow; sort the C part.
                if row < n_u {
                    let first_q = cols.iter().position(|&c| c as usize >= n_u).unwrap_or(m);
                    tail.clear();
                    tail.extend(
                        cols[first_q..m]
                            .iter()
                            .copied()
                            .zip(vals[first_q..m].iter().copied()),
                    );
                    tail.sort_unstable_by_key(|e: &(u32, f64)| e.0);
                    for (t, &(c, v)) in tail.iter().enumerate() {
                        cols[first_q + t] = c;
                        vals[first_q + t] = v;
                    }
                }
            });
        let rhs = &mut self.rhs;
        rhs.clear();
        rhs.resize(n_u + n_q, 0.0);
        for (k, b) in base.rhs.iter().enumerate() {
            rhs[k] = scale[k] * b;
        }
        for (q, &part) in coupling.particle.iter().enumerate() {
            let dw = wall_divergence.get(part as usize).copied().unwrap_or(0.0);
            rhs[n_u + q] = scale[n_u + q] * dw;
        }
        let schur = &mut self.schur;
        schur.clone_from(&coupling.schur);
        for q in 0..schur.block_rows() {
            let (lo, hi) = (schur.row_ptr[q], schur.row_ptr[q + 1]);
            for t in lo..hi {
                let c = schur.col_idx[t] as usize;
                schur.values[t] *= scale[n_u + q] * scale[n_u + c];
            }
        }
        self.particle.clone_from(&coupling.particle);
        self.pressure_modes.clone_from(&coupling.lattice_modes);
        let ub = &mut self.u_block;
        ub.bs = d;
        ub.row_ptr.clone_from(&a.row_ptr);
        ub.col_idx.clone_from(&a.col_idx);
        ub.values.resize(a.values.len(), 0.0);
        let rows = split_rows(&mut ub.values, (0..nf).map(|i| a.row_cols(i).len() * b2));
        self.c_ptr.clone_from(&coupling.c_ptr);
        self.c_col.clone_from(&coupling.c_col);
        self.c_val.resize(coupling.c_val.len(), 0.0);
        let c_rows = split_rows(
            &mut self.c_val,
            coupling.c_ptr.windows(2).map(|w| (w[1] - w[0]) * d),
        );
        c_rows.into_par_iter().enumerate().for_each(|(i, out)| {
            let lo = coupling.c_ptr[i];
            for (e, o) in out.chunks_mut(d).enumerate() {
                let q = n_u + coupling.c_col[lo + e] as usize;
                for (r, o) in o.iter_mut().enumerate() {
                    *o = sc[d * i + r] * coupling.c_val[(lo + e) * d + r] * sc[q];
                }
            }
        });
        rows.into_par_iter().enumerate().for_each(|(i, out)| {
            for ((o, blk), &j) in out
                .chunks_mut(b2)
                .zip(a.row_values(i).chunks(b2))
                .zip(a.row_cols(i))
            {
                let j = j as usize;
                for r in 0..d {
                    for c in 0..d {
                        o[r * d + c] = sc[d * i + r] * blk[r * d + c] * sc[d * j + c];
                    }
                }
            }
        });
    }

    /// `y = 𝒜 x` for the scaled system: the u rows from the blocks of `Dₛ (M + K) Dₛ` plus
    /// their `C` columns, the q rows from `matrix`. Equal to `matrix.mul_vec` up to round-off.
    pub fn mul_vec(&self, x: &[f64], y: &mut [f64]) {
        assert_eq!(
            x.len(),
            self.unknowns(),
            "mixed product: x has the wrong length"
        );
        assert_eq!(
            y.len(),
            self.unknowns(),
            "mixed product: y has the wrong length"
        );
        let (yu, yq) = y.split_at_mut(self.n_u);
        match self.dim {
            2 => self.mul_u_rows::<2>(x, yu),
            3 => self.mul_u_rows::<3>(x, yu),
            d => panic!("dimension {d} is not supported (2 or 3)"),
        }
        let m = &self.matrix;
        yq.par_iter_mut()
            .enumerate()
            .with_min_len(512)
            .for_each(|(q, yi)| {
                let row = self.n_u + q;
                let (lo, hi) = (m.row_ptr[row], m.row_ptr[row + 1]);
                *yi = m.col_idx[lo..hi]
                    .iter()
                    .zip(&m.values[lo..hi])
                    .map(|(&c, &v)| v * x[c as usize])
                    .sum();
            });
    }

    fn mul_u_rows<const B: usize>(&self, x: &[f64], yu: &mut [f64]) {
        let ub = &self.u_block;
        yu.par_chunks_mut(B)
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, yi)| {
                let mut acc = [0.0; B];
                let (lo, hi) = (ub.row_ptr[i], ub.row_ptr[i + 1]);
                for p in lo..hi {
                    let j = ub.col_idx[p] as usize;
                    let blk = &ub.values[p * B * B..(p + 1) * B * B];
                    let xj = &x[j * B..(j + 1) * B];
                    for r in 0..B {
                        for c in 0..B {
                            acc[r] += blk[r * B + c] * xj[c];
                        }
                    }
                }
                for p in self.c_ptr[i]..self.c_ptr[i + 1] {
                    let xq = x[self.n_u + self.c_col[p] as usize];
                    for (r, acc) in acc.iter_mut().enumerate() {
                        *acc += self.c_val[p * B + r] * xq;
                    }
                }
                yi.copy_from_slice(&acc);
            });
    }

    /// The near-null space of the scaled `schur` (`-mphflow_near_null lattice`): the lattice's
    /// pressure modes divided by the pressure scales (`Dₛ S Dₛ` takes `Dₛ⁻¹ z` where `S` takes
    /// `z`), orthonormalised, and how many; none without `schur`.
    pub fn schur_near_null_space(&self) -> (Vec<f64>, usize) {
        let n_q = self.n_q;
        let (mut modes, count) = self.schur_lattice_modes();
        if count == 0 {
            return (Vec::new(), 0);
        }
        let count = super::pressure_coupling::orthonormalise(&mut modes, n_q);
        modes.truncate(count * n_q);
        (modes, count)
    }

    /// The lattice's pressure modes for the scaled `schur`, divided by the pressure scales as in
    /// [`MixedSystem::schur_near_null_space`] but not orthonormalised, `2^dim` of them over all
    /// `n_q` carriers of this system; none without `schur`. A distributed solve picks its own
    /// rows from them and orthonormalises over the ranks.
    pub fn schur_lattice_modes(&self) -> (Vec<f64>, usize) {
        let n_q = self.n_q;
        if n_q == 0 || !self.pressure_modes.len().is_multiple_of(n_q) {
            return (Vec::new(), 0);
        }
        let modes = self
            .pressure_modes
            .iter()
            .enumerate()
            .map(|(t, z)| z / self.scale[self.n_u + t % n_q])
            .collect();
        (modes, self.pressure_modes.len() / n_q)
    }

    /// The particles whose rows of the scaled matrix or right-hand side hold a value that is
    /// not finite (a velocity row's fluid particle, a pressure row's carrier), ascending,
    /// among the particles `checked` keeps (a distributed step: the rank's own).
    pub fn non_finite_particles(&self, checked: impl Fn(usize) -> bool + Sync) -> Vec<usize> {
        let m = &self.matrix;
        let particle = |row: usize| {
            if row < self.n_u {
                row / self.dim
            } else {
                self.particle[row - self.n_u] as usize
            }
        };
        let mut bad: Vec<usize> = (0..self.unknowns())
            .into_par_iter()
            .filter(|&row| {
                checked(particle(row))
                    && (!self.rhs[row].is_finite()
                        || m.values[m.row_ptr[row]..m.row_ptr[row + 1]]
                            .iter()
                            .any(|v| !v.is_finite()))
            })
            .map(particle)
            .collect();
        bad.sort_unstable();
        bad.dedup();
        bad
    }

    /// Unknowns in all, `n_u + n_q`.
    pub fn unknowns(&self) -> usize {
        self.n_u + self.n_q
    }

    /// The scaled initial guess `y = Dₛ⁻¹ [u; q]` from velocities `u`, with the `q` that the
    /// pressure rows give for them, `q = Λ (Cᵀ u + d^w)`.
    pub fn scaled_guess(&self, u: &[f64], y: &mut Vec<f64>) {
        y.clear();
        y.extend(u.iter().zip(&self.scale).map(|(u, s)| u / s));
        y.resize(self.unknowns(), 0.0);
        let a = &self.matrix;
        let (head, tail) = y.split_at_mut(self.n_u);
        tail.par_iter_mut().enumerate().for_each(|(q, yq)| {
            let row = self.n_u + q;
            let (cols, vals) = (a.row_cols(row), a.row_values(row));
            let (last, rest) = vals.split_last().expect("diagonal");
            let off: f64 = cols
                .iter()
                .zip(rest)
                .map(|(&c, v)| v * head[c as usize])
                .sum();
            *yq = (self.rhs[row] - off) / last;
        });
    }

    /// Writes the velocities `u = (Dₛ y)[..n_u]` of a scaled solution `y`.
    pub fn velocities(&self, y: &[f64], u: &mut [f64]) {
        for ((u, y), s) in u.iter_mut().zip(y).zip(&self.scale) {
            *u = y * s;
        }
    }

    /// The pressure unknowns `q = (Dₛ y)[n_u..]` of a scaled solution `y`.
    pub fn pressures(&self, y: &[f64]) -> Vec<f64> {
        y[self.n_u..]
            .iter()
            .zip(&self.scale[self.n_u..])
            .map(|(y, s)| y * s)
            .collect()
    }

    /// `‖Dₛ(b − 𝒜 x)‖ / ‖Dₛ b‖` for the scaled unknowns `y` (0 when both vanish).
    pub fn relative_residual(&self, y: &[f64]) -> f64 {
        let mut ay = vec![0.0; self.unknowns()];
        self.mul_vec(y, &mut ay);
        let r2: f64 = ay.iter().zip(&self.rhs).map(|(a, b)| (b - a).powi(2)).sum();
        let b2: f64 = self.rhs.iter().map(|b| b * b).sum();
        if b2 > 0.0 {
            (r2 / b2).sqrt()
        } else {
            r2.sqrt()
        }
    }
}

/// The pressure `Ψ_k = λ_k D_k(u) + κ_k ε_k⁺` (method.md §3.1) of each pressure carrier after
/// the last mixed solve, by global particle id, and the start of the next solve's `q` from it.
///
/// Decision (issue 15): method.md §3.4 starts the velocities from `uⁿ`; the mixed form also
/// needs a start for `q`, and two predictors offer one:
/// - **`D` persists**: [`MixedSystem::scaled_guess`]'s `q = Λ (Cᵀ uⁿ + d^w)`, consistent with
///   `uⁿ`. Its velocity rows then hold `A (uⁿ⁺¹ − uⁿ)`, whose `C Λ Cᵀ` part grows 4× per
///   halving of the spacing at a fixed Δt: at `bubble_rise` spacing 0.01 this start was 5.7
///   times further from the answer than zero (‖r₀‖ / ‖b‖).
/// - **`Ψ` persists**: `q_k = Ψ_kⁿ − p'_kⁿ⁺¹`, with `p'_k` the explicit part of the pressure
///   (`κ ε⁺` and the effects' explicit pressures, without the walls' `λ d^w`:
///   [`super::VelocityAssembler::row_pressure`]). Where sound waves carry the pressure (the
///   bubble scenes, `κ Δt / λ = 0.1`) the pressure changes little from step to step while
///   its split between `q` and `κ ε⁺` moves; there this start was 18 times closer. In a creeping
///   tank (`hydrostatic`, `κ Δt / λ = 1`) the strain grows by `Δt D` every step, `D` persists
///   and `Ψ` does not, and the first start was the better one, 30 times.
///
/// So the solve starts from the point on the line through both starts with the least scaled
/// residual `‖Dₛ(b − 𝒜 y)‖`, the norm the solve's stopping test uses (two products with `𝒜`;
/// over ranks, the two dot products are summed so that every rank takes the same point; a
/// rank's ghost carriers are not brought up to date with their owners' moved `q`, which alone
/// goes into the solve, so near a rank's border the residual that picks the point is
/// approximate). A
/// carrier without a `Ψ_kⁿ` (it just became one, or moved to another rank) keeps the first
/// start in both. It is a start only: the answer is the same to the solve's tolerance. A run
/// resumed from a checkpoint, which does not hold `Ψ`, starts its first step from the first.
#[derive(Debug, Clone, Default)]
pub struct CarriedPressure {
    /// `Ψ` by global particle id; NaN where the last solve had no (owned) carrier.
    psi: Vec<f64>,
    /// The difference of the two starts, and residual scratch.
    step: Vec<f64>,
    residual: Vec<f64>,
    product: Vec<f64>,
}

impl CarriedPressure {
    /// `Ψ` of the particle with global id `id` after the last solve, if it was a carrier there.
    pub fn get(&self, id: usize) -> Option<f64> {
        self.psi.get(id).copied().filter(|v| v.is_finite())
    }

    /// Moves the scaled start `y` (from [`MixedSystem::scaled_guess`]) along the line towards
    /// the carried start, `q_k = Ψ_k − p'_k` wherever carrier `k` (a local particle, global id
    /// `id(k)`) has a `Ψ`, to the point of least residual; `explicit(k)` is `p'_k` of this step.
    /// The residual counts the rows of the particles that `counted(k)`; `sum` adds the two dot
    /// products over ranks (on one process, returns them). Returns the step taken along the
    /// line (0: the first start, 1: the carried one), or `None` where nothing was carried.
    pub fn start<E>(
        &mut self,
        sys: &MixedSystem,
        explicit: impl Fn(usize) -> f64 + Sync,
        id: impl Fn(usize) -> usize + Sync,
        counted: impl Fn(usize) -> bool + Sync,
        sum: impl FnOnce([f64; 2]) -> Result<[f64; 2], E>,
        y: &mut [f64],
    ) -> Result<Option<f64>, E> {
        if self.psi.is_empty() {
            return Ok(None);
        }
        let n = sys.unknowns();
        let (n_u, dim) = (sys.n_u, sys.dim);
        // δ = carried − first, in the q rows only
        self.step.clear();
        self.step.resize(n, 0.0);
        let psi = &self.psi;
        self.step[n_u..]
            .par_iter_mut()
            .zip(&y[n_u..])
            .zip(&sys.particle)
            .zip(&sys.scale[n_u..])
            .for_each(|(((d, yq), &k), s)| {
                let k = k as usize;
                if let Some(v) = psi.get(id(k)).filter(|v| v.is_finite()) {
                    *d = (v - explicit(k)) / s - yq;
                }
            });
        // r = b − 𝒜 y and 𝒜 δ; ‖r − α 𝒜 δ‖ is least at α = ⟨r, 𝒜δ⟩ / ⟨𝒜δ, 𝒜δ⟩
        self.residual.resize(n, 0.0);
        self.product.resize(n, 0.0);
        sys.mul_vec(y, &mut self.residual);
        sys.mul_vec(&self.step, &mut self.product);
        let row_counted = |row: usize| {
            let k = if row < n_u {
                row / dim
            } else {
                sys.particle[row - n_u] as usize
            };
            counted(k)
        };
        // the same bits for every thread count (crate::reduce)
        let dots = crate::reduce::sums(n, |row| {
            if !row_counted(row) {
                return [0.0; 2];
            }
            let (r, ad) = (sys.rhs[row] - self.residual[row], self.product[row]);
            [r * ad, ad * ad]
        });
        let [r_ad, ad_ad] = sum(dots)?;
        if !(ad_ad.is_finite() && ad_ad > 0.0 && r_ad.is_finite()) {
            return Ok(None);
        }
        let alpha = r_ad / ad_ad;
        y[n_u..]
            .par_iter_mut()
            .zip(&self.step[n_u..])
            .for_each(|(yq, d)| *yq += alpha * d);
        Ok(Some(alpha))
    }

    /// Keeps `Ψ_k = q_k + p'_k` of the scaled answer `y` for every carrier `k` that `solved(k)`
    /// (one rank's own carriers; on one process all), by global id `id(k)`, and forgets the rest.
    pub fn keep(
        &mut self,
        sys: &MixedSystem,
        y: &[f64],
        explicit: impl Fn(usize) -> f64,
        id: impl Fn(usize) -> usize,
        solved: impl Fn(usize) -> bool,
    ) {
        self.psi.fill(f64::NAN);
        let scale = &sys.scale[sys.n_u..];
        for ((yq, &k), s) in y[sys.n_u..].iter().zip(&sys.particle).zip(scale) {
            let k = k as usize;
            if !solved(k) {
                continue;
            }
            let g = id(k);
            if g >= self.psi.len() {
                self.psi.resize(g + 1, f64::NAN);
            }
            self.psi[g] = yq * s + explicit(k);
        }
    }
}
