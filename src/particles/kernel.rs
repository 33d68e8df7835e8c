//! Weight functions, radii and lattice constants of MPH-I (method.md §1).

use std::f64::consts::PI;

/// `r_d / r_c`: the reach of the repulsive core's damping beyond its radius
/// (`crate::effects::repulsive_core`'s module doc).
pub const CORE_DAMPING_REACH: f64 = 1.2;

/// `R_max = max(R_A, 2 R_P, R_V, R_E)`, the neighbour-list radius (method.md §1.2 with the
/// elastic kernel's reach added; `r_e = 0` without an own elastic kernel). In metres, or in
/// spacings when given ratios: the scene's [`crate::scene::KernelRatios::max_reach`] and the kernels'
/// [`Kernels::r_max`] both come from here.
pub fn max_reach(r_a: f64, r_p: f64, r_v: f64, r_e: f64) -> f64 {
    r_a.max(2.0 * r_p).max(r_v).max(r_e)
}

/// Kernels and constants for one scene (method.md §1.1–§1.5, §5).
#[derive(Debug, Clone)]
pub struct Kernels {
    /// Spatial dimension.
    pub dim: usize,
    /// Particle spacing `l`.
    pub spacing: f64,
    /// Particle volume `V = l^d`.
    pub volume: f64,
    /// Attraction radius `R_A` (also `R_G`, method.md §1.2).
    pub r_a: f64,
    /// Pressure radius `R_P`.
    pub r_p: f64,
    /// Viscosity radius `R_V`.
    pub r_v: f64,
    /// Neighbour-list radius `max(R_A, 2 R_P, R_V, R_E)` (method.md §1.2, and the elastic kernel).
    pub r_max: f64,
    /// `1 / S_a` (method.md §1.1).
    inv_s_a: f64,
    /// `1 / S_g = 1 / S_p = 1 / S_v`.
    inv_s_q: f64,
    /// Lattice reference density of `w_a` (method.md §1.3).
    pub n0a: f64,
    /// Lattice reference density of `w_p`.
    pub n0p: f64,
    /// Second-moment constant `R_2g` (method.md §1.4).
    pub r2g: f64,
    /// Shear moment of the viscous pair coefficient on the perfect lattice, relative to its
    /// continuum value 1 (see [`Kernels::viscous_coefficient`]).
    pub viscous_lattice_moment: f64,
    /// The constant in `c_ij = viscous_coefficient · μ_ij (-w_v'(r))/r` (method.md §3.1).
    pub viscous_coefficient: f64,
    /// The kernel of the elastic potential `U_el = Σ ½ κ (ε⁺)² V` (see [`ElasticKernel`]).
    pub elastic: ElasticKernel,
    /// Radius `R_E` of the elastic kernel (`R_P` for [`ElasticKernel::Pressure`]).
    pub r_e: f64,
    /// Lattice reference density of the elastic kernel (`N_0p` for [`ElasticKernel::Pressure`]).
    pub n0e: f64,
    /// Width `h_e` of the Gaussian elastic kernel.
    pub h_e: f64,
    /// `V /` the integral of the elastic kernel's shape (so `Σ w_e ≈ 1`).
    e_norm: f64,
    /// Stiffness `α = κ_s / κ` of the particle-scale stabiliser of a separate elastic kernel
    /// (0: off, the default; see [`Kernels::with_elastic_stabiliser`]).
    pub stabiliser: f64,
    /// `c = Σ_m r w_p'(r) / Σ_m r w_e'(r)` over the lattice offsets: the weight that makes the
    /// stabiliser's strain `ε_P − c ε_e` blind to a uniform compression of the lattice.
    pub stabiliser_c: f64,
    /// Lattice virial `γ_e = −(1/d) Σ_m r w_e'(r)` of the elastic kernel (1 in the continuum):
    /// the mean stress of a uniform elastic pressure `π` is `γ_e π`.
    pub elastic_virial: f64,
    /// How the bulk-viscosity term measures the divergence `D_k` (see [`BulkDivergence`]).
    pub divergence: BulkDivergence,
    /// Stiffness `β = κ_c / κ` of the repulsive core (0: off, the default; see
    /// [`Kernels::with_repulsive_core`]).
    pub core: f64,
    /// Radius `r_c` of the repulsive core (m).
    pub r_core: f64,
}

/// How the bulk-viscosity term `λ_k D_k` measures the divergence of particle `k` (scene key
/// `kernel.divergence`; `plain` unless set).
///
/// `plain` is method.md §3.1's `D_k = Σ_j g_kj e_kj·(u_k − u_j)` (`g = −w_p'`, `R_P = 1.75 l`).
/// For a linear velocity field `u = A x` it gives `D_k = B_k : A` with the neighbourhood's
/// second moment `B_k = Σ_j (g_kj/r_kj) x_kj ⊗ x_kj`. On a lattice `B_k` is isotropic and a
/// divergence-free `A` gives 0; once the particles have moved, `B_k` is not, and a shear reads
/// as a divergence. With λ/μ = 10⁴ (Hysing's tank, the forced disk), an anisotropy of 1 % in
/// `B_k` already resists shear like a second viscosity: the incompressibility constraint locks.
///
/// `isotropic` measures `D̃_k = Σ_j (L_k g_kj e_kj)·(u_k − u_j)` with
/// `L_k = (tr B_k / d) B_k⁻¹`: exact (`(tr B_k/d) tr A`) for every linear field on any set of
/// neighbours, `L_k = I` on the perfect lattice. **Decisions:** `L_k` keeps the plain measure's
/// size (`tr B_k/d`), so a compression reads as before; `B_k`'s eigenvalues are clamped below
/// at a quarter of their mean, so a particle with neighbours on one side only (a free surface,
/// a splash) is amplified at most 4× along the missing direction. The λ term stays a
/// dissipation function `½ Σ λ D̃² V ≥ 0`, so the velocity system stays symmetric positive
/// definite and the energy cannot grow; `D̃_k` is a sum of pair differences, so momentum is
/// conserved, and `Σ_j (L_k g_kj/r_kj) x_kj ⊗ x_kj = (tr B_k/d) I` is symmetric, so a rigid
/// rotation reads as 0 and angular momentum is conserved too (`tests/conservation.rs`).
///
/// Measured (`docs/validation/lattice-rigidity.md` §6, with `kernel.elastic = "gaussian"`, 12
/// per diameter): the forced disk's v_c(0.5) goes from 0.1185 to 0.1268 (grid 0.1266), Hysing
/// case 1's bubble from 0.179 to 0.1968 (Hysing 0.1963) at every depth. **Opt-in, outside both
/// forms**: the published form keeps `plain` (issue 12). Not the default: with the Gaussian the
/// λ term is the only particle-scale resistance, and under the isotropic measure Hysing 1's gas
/// pairs up at 25 per diameter after t ≈ 0.6 (30 % of gas particles within 0.7 l of another at
/// t = 0.7, against 15 %; the run stops at t ≈ 1.8 with a particle outside the domain).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BulkDivergence {
    /// method.md §3.1's `D_k`, as published.
    #[default]
    Plain,
    /// `D_k` with the neighbourhood's second moment made isotropic.
    Isotropic,
}

/// Which weight function measures the volumetric strain `ε` of the elastic potential
/// `U_el = Σ ½ κ (ε⁺)² V` (scene key `kernel.elastic`; `pressure` unless set).
///
/// **Why (issue 14).** The elastic pressure `π = κ ε⁺` carries the hydrostatic head, and on a
/// particle lattice the volume measure `Σ_j w(r_ij)` is not invariant under a volume-preserving
/// shear. The energy `π · δε` of a shear is then a shear stiffness proportional to the
/// pressure, the stiffness of a granular packing rather than of a liquid. With `w_p`
/// (`R_P = 1.75 l`, 8 lattice neighbours in 2D) the sum changes by `−1.14 γ²` under a pure
/// shear `γ` along the lattice axes (`+0.04 γ²` at 45°). Under Hysing's 1.5 m of liquid that
/// stress is comparable with the buoyancy stress and far above the viscous one, so the rise
/// depends on the depth: twice the liquid above the bubble made it 2.7× slower at t = 0.5, and
/// 5.4× slower under a free surface.
///
/// The Gaussian of width `h_e = 2 l`, cut off at `R_E = 6 l`, smooths over about 110
/// neighbours (2D). Its lattice sum changes by at most `0.013 γ²` (the square lattice sheared at
/// 0°, 22.5° and 45°, and the hexagonal lattice, isotropic at this order). At 12 particles
/// per bubble diameter (4-layer walls) a closed tank of depth 2 or 4 and an open one of depth
/// 2 or 4 give v_c(0.5) = 0.179, 0.177, 0.178 and 0.175: depth-independent to 2 %
/// (`mphflow validate depth_independence --set kernel.elastic=...`). At 25 per diameter the
/// closed tanks give 0.1775 and 0.1769: 0.997 (published: 0.29).
/// Narrower or compact kernels help less (Wendland C² at 3.5 l: 0.143; a Gaussian of width
/// 1.2 l cut off at 4 l: 0.137, although its lattice sum is flatter still): a flowing particle
/// set is disordered, and the kernel has to be wide enough to average over that disorder.
/// Measurements: `docs/validation/lattice-rigidity.md`.
///
/// Only the elastic potential moves to the new kernel. The implicit `λ` term keeps `w_p`, so
/// the velocity system keeps its sparsity and stays symmetric positive definite, and the elastic
/// force is still the exact gradient of `U_el`, central and pairwise: momentum, angular
/// momentum and the energy bound hold as before.
///
/// Alone, the Gaussian hardly resists particle-scale disorder, so its pressure at rest is noise
/// (quick E3 tank: rms 7 % of ρgH, max 46 %). Three things help a resting liquid: the opt-in
/// stabiliser `U_s` of [`Kernels::with_elastic_stabiliser`] (`kernel.elastic_stabiliser`),
/// walls as deep as `R_E` (`check` warns when one is thinner), and the pressure read as the pair
/// forces' virial (`effects::elastic::virial_pressure`, always on with the Gaussian), which is
/// right in the rows under a free surface where the two strains change sign at different
/// depths. Quick E3 with all three (α = 1, 7 layers): rms 0.8 %, max 3.2 %; at a water-like
/// μ = 10 Pa s rms 0.8 %, max 3.3 % (published kernel: 3.2 %, 15 %).
///
/// **Decision: the stabiliser is off unless set, and walls keep the thickness the scene gives
/// them.** Both trade the bubble for the tank. At 25 particles per bubble diameter the rise
/// under 4 m of liquid against 2 m is 0.997 without the stabiliser (0.993 with a 7-layer tank)
/// and 0.930 / 0.922 with α = 0.1 / 1 (7 layers): in a disordered packing it brings back most
/// of the pressure-proportional stiffness it avoids on a lattice. Walls thickened to 7 layers fix E3's floor rows but cost
/// the 12-per-diameter open tank 3 % (depth ratio 0.954 against 0.983 with 4 layers).
/// Without either, Hysing's bubble at 25 per diameter rises at v_c(0.5) = 0.1775 under 2 m and
/// 0.1769 under 4 m (published: 0.161 and 0.047; Hysing 0.196).
///
/// **Decision: opt-in, not yet the default.** E3 fails without the stabiliser, and the dam
/// break's front at T = 1.22 runs 12.6 % ahead at the quick 12 particles per column width
/// (where the kernel is half the column). It also costs memory: the neighbour lists reach 6 l
/// (about 5× the entries in 3D). Measurements: `docs/validation/lattice-rigidity.md` §4.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ElasticKernel {
    /// `w_p(r; R_P)`, the pressure kernel (method.md §2 step 7): the published method.
    Pressure,
    /// A Gaussian `exp(-r²/h_e²)` cut off at `R_E` with the quadratic shift that makes it and its
    /// derivative vanish there: `e^{-s²} - e^{-S²}(1 + S² - s²)`, `s = r/h_e`, `S = R_E/h_e`.
    Gaussian,
}

/// `x^n` for the small exponents of the kernel normalisations (`n` = D or D + 1), inlined
/// where `powi` with a run-time exponent is a library call per kernel evaluation. The products
/// are those of binary powering, as `powi`'s, so the values are bit for bit the same.
#[inline(always)]
fn int_pow(x: f64, n: usize) -> f64 {
    match n {
        1 => x,
        2 => x * x,
        3 => x * (x * x),
        4 => (x * x) * (x * x),
        _ => x.powi(n as i32),
    }
}

/// `∫_{|x| < h} w(|x|) dV` in 2D or 3D (composite Simpson rule in r).
fn radial_integral(dim: usize, h: f64, w: impl Fn(f64) -> f64) -> f64 {
    let n = 4096;
    let dr = h / n as f64;
    let f = |r: f64| {
        let shell = if dim == 2 {
            2.0 * PI * r
        } else {
            4.0 * PI * r * r
        };
        w(r) * shell
    };
    let mut s = f(0.0) + f(h);
    for i in 1..n {
        s += f(i as f64 * dr) * if i % 2 == 1 { 4.0 } else { 2.0 };
    }
    s * dr / 3.0
}

/// `CofK` of method.md §5, per dimension.
pub fn cof_k(dim: usize) -> f64 {
    if dim == 2 {
        0.350778153
    } else {
        0.326976006
    }
}

fn integ_n_x(dim: usize) -> (f64, f64) {
    if dim == 2 {
        (0.024679383, 0.226126699)
    } else {
        (0.021425779, 0.233977488)
    }
}

impl Kernels {
    /// Kernels for spacing `l` and radius ratios `R_A/l`, `R_P/l`, `R_V/l`.
    pub fn new(dim: usize, spacing: f64, ratio_a: f64, ratio_p: f64, ratio_v: f64) -> Self {
        assert!(dim == 2 || dim == 3, "dimension must be 2 or 3");
        let l = spacing;
        let (inv_s_a, inv_s_q) = if dim == 2 {
            (15.0 * l * l / PI, 6.0 * l * l / PI)
        } else {
            (15.0 * l.powi(3) / PI, 15.0 * l.powi(3) / (2.0 * PI))
        };
        let (r_a, r_p, r_v) = (ratio_a * l, ratio_p * l, ratio_v * l);
        let r2g = if dim == 2 {
            r_a * r_a / 10.0
        } else {
            2.0 * r_a * r_a / 21.0
        };
        let mut k = Kernels {
            dim,
            spacing: l,
            volume: l.powi(dim as i32),
            r_a,
            r_p,
            r_v,
            r_max: max_reach(r_a, r_p, r_v, 0.0),
            inv_s_a,
            inv_s_q,
            n0a: 0.0,
            n0p: 0.0,
            r2g,
            viscous_lattice_moment: 1.0,
            viscous_coefficient: 0.0,
            elastic: ElasticKernel::Pressure,
            r_e: r_p,
            n0e: 0.0,
            h_e: 0.0,
            e_norm: 0.0,
            stabiliser: 0.0,
            stabiliser_c: 1.0,
            elastic_virial: 1.0,
            divergence: BulkDivergence::Plain,
            core: 0.0,
            r_core: 0.0,
        };
        k.n0a = k.lattice_sum(r_a, |r| k.w_a(r));
        k.n0p = k.lattice_sum(r_p, |r| k.w_q(r, r_p));
        k.n0e = k.n0p;
        k.viscous_lattice_moment = k.shear_lattice_moment();
        k.viscous_coefficient = k.continuum_viscous_coefficient() / k.viscous_lattice_moment;
        k
    }

    /// `2(d+2)`, the constant of method.md §3.1 that makes `Σ_j c_ij (e·u_ij) e` equal
    /// `μ(∇²u + 2∇∇·u)` when the sum over neighbours is replaced by a continuum integral.
    pub fn continuum_viscous_coefficient(&self) -> f64 {
        2.0 * (self.dim as f64 + 2.0)
    }

    /// The shear moment `½ Σ_m 2(d+2) (-w_v'(|m|l))/(|m|l) · m_x² m_y² l⁴/|m|²l²` over the lattice
    /// offsets within `R_V`: the effective shear viscosity over `μ` of a simple shear `u_x(y)` on
    /// the perfect lattice with the continuum constant (0.9404 in 2D and 0.9788 in 3D at
    /// `R_V = 3.5 l`). Its continuum value is exactly 1.
    fn shear_lattice_moment(&self) -> f64 {
        let l = self.spacing;
        let m = (self.r_v / l).ceil() as i64;
        let zr = if self.dim == 3 { m } else { 0 };
        let mut s = 0.0;
        for a in -m..=m {
            for b in -m..=m {
                for c in -zr..=zr {
                    let r2 = ((a * a + b * b + c * c) as f64) * l * l;
                    let r = r2.sqrt();
                    if r == 0.0 || r > self.r_v * (1.0 + 1e-12) {
                        continue;
                    }
                    let (x, y) = (a as f64 * l, b as f64 * l);
                    s += 0.5 * (-self.dw_q(r, self.r_v)) / r * x * x * y * y / r2;
                }
            }
        }
        s * self.continuum_viscous_coefficient()
    }

    /// Uses the continuum constant `2(d+2)` for `c_ij` (the reference's choice) instead of the
    /// lattice-normalised default; see [`crate::scene::ViscosityNormalisation`].
    pub fn with_continuum_viscosity(mut self) -> Self {
        self.viscous_coefficient = self.continuum_viscous_coefficient();
        self
    }

    /// Measures the elastic strain with the Gaussian of width `width · l` cut off at
    /// `ratio · l` ([`ElasticKernel::Gaussian`]). The neighbour-list radius grows to `R_E`.
    pub fn with_gaussian_elastic_kernel(mut self, ratio: f64, width: f64) -> Self {
        self.elastic = ElasticKernel::Gaussian;
        self.r_e = ratio * self.spacing;
        self.h_e = width * self.spacing;
        self.r_max = max_reach(self.r_a, self.r_p, self.r_v, self.r_e);
        self.e_norm = 1.0;
        let shape_integral = radial_integral(self.dim, self.r_e, |r| self.w_e(r));
        self.e_norm = self.volume / shape_integral;
        self.n0e = self.lattice_sum(self.r_e, |r| self.w_e(r));
        self.elastic_virial = -self.lattice_sum(self.r_e, |r| r * self.dw_e(r)) / self.dim as f64;
        self
    }

    /// The repulsive core `U_c = Σ_{r < r_c} ½ β min(κ_i, κ_j) V (1 − r/r_c)²` with
    /// `r_c = radius · l` ([`crate::effects::RepulsiveCore`]; `beta = 0`: off).
    pub fn with_repulsive_core(mut self, beta: f64, radius: f64) -> Self {
        self.core = beta;
        self.r_core = radius * self.spacing;
        self
    }

    /// The bulk term's divergence measure ([`BulkDivergence`]).
    pub fn with_bulk_divergence(mut self, d: BulkDivergence) -> Self {
        self.divergence = d;
        self
    }

    /// Adds the particle-scale stabiliser of a separate elastic kernel with stiffness
    /// `α κ` (issue 14):
    ///
    /// `U_s = Σ_k ½ α κ_k (ε_P,k⁺ − c ε_e,k⁺)² V`,
    ///
    /// where `ε_P = Σ w_p − N_0p` is the published strain (`R_P`) and `ε_e` the elastic kernel's.
    /// **Why.** The wide elastic kernel carries the pressure without the pressure-proportional
    /// shear stiffness of `w_p`, but it hardly resists particle-scale disorder: its transform at
    /// the particle wavenumber is about `e^{−π²}` of its mean, so rows can open and close at no
    /// cost and the pressure becomes noise. `U_s` penalises exactly the part of the narrow strain
    /// that the wide one does not see. Under a uniform compression of the lattice both strains
    /// move together to first order (`c` is the ratio of their lattice dilatation sums), so
    /// `ε_P − c ε_e` stays zero there and `U_s` adds no stress and no shear stiffness of its own
    /// to a hydrostatically loaded lattice. A flowing, disordered packing is not a lattice: there
    /// the difference does not vanish under compression, and the stabiliser brings most of the
    /// depth dependence back ([`ElasticKernel`]), which is why it is off unless set. It is a
    /// potential of positions only, so its force is its exact negative gradient, pairwise and
    /// central, and the energy bound holds.
    ///
    /// **Decision: both strains one-sided.** Near a free surface or a shallow wall the wide
    /// kernel sees missing neighbours that the narrow one does not (`ε_e < 0` while `ε_P ≥ 0`);
    /// a two-sided difference would there read as a large strain and push the surface rows
    /// apart. With `ε⁺` the stabiliser there is the published potential `½ α κ (ε_P⁺)²`.
    pub fn with_elastic_stabiliser(mut self, alpha: f64) -> Self {
        self.stabiliser = alpha;
        let sp = self.lattice_sum(self.r_p, |r| r * self.dw_q(r, self.r_p));
        let se = self.lattice_sum(self.r_e, |r| r * self.dw_e(r));
        self.stabiliser_c = sp / se;
        self
    }

    /// Elastic kernel `w_e(r; R_E)`; integrates to `V` like the others.
    #[inline]
    pub fn w_e(&self, r: f64) -> f64 {
        match self.elastic {
            ElasticKernel::Pressure => self.w_q(r, self.r_p),
            ElasticKernel::Gaussian => {
                if r >= self.r_e {
                    return 0.0;
                }
                let (s2, cut2) = ((r / self.h_e).powi(2), (self.r_e / self.h_e).powi(2));
                self.e_norm * ((-s2).exp() - (-cut2).exp() * (1.0 + cut2 - s2))
            }
        }
    }

    /// Derivative `w_e'(r; R_E)`.
    #[inline]
    pub fn dw_e(&self, r: f64) -> f64 {
        match self.elastic {
            ElasticKernel::Pressure => self.dw_q(r, self.r_p),
            ElasticKernel::Gaussian => {
                if r >= self.r_e {
                    return 0.0;
                }
                let (s, cut2) = (r / self.h_e, (self.r_e / self.h_e).powi(2));
                -self.e_norm * 2.0 * s / self.h_e * ((-s * s).exp() - (-cut2).exp())
            }
        }
    }

    /// Reach of the velocity system's couplings, `max(2 R_P, R_V)` (method.md §3.2): the
    /// `C Λ Cᵀ` blocks reach `2 R_P`, the viscous ones `R_V`.
    pub fn matrix_reach(&self) -> f64 {
        (2.0 * self.r_p).max(self.r_v)
    }

    /// The radii the pair loops cut neighbour lists at (`R_P`, `R_V`, `R_E`, the surface
    /// terms' `max(R_A, R_G)`, the repulsive core's `r_c` and `r_d`, `R_P` when off), whose prefix
    /// lengths the lists store ([`crate::particles::neighbours::NeighborLists::cache_prefixes`]).
    pub fn pair_radii(&self) -> [f64; 6] {
        let core = if self.core > 0.0 {
            self.r_core
        } else {
            self.r_p
        };
        let damping = core * CORE_DAMPING_REACH;
        [
            self.r_p,
            self.r_v,
            self.r_e,
            self.r_a.max(self.r_g()),
            core,
            damping,
        ]
    }

    /// Radius the neighbour lists must reach: [`Kernels::r_max`] when the step assembles `C Λ Cᵀ`
    /// or `S` (their couplings reach `2 R_P`), else the widest single-pair radius,
    /// `max(R_A, R_P, R_V, R_E)`: the mixed form couples velocities within `R_V` and pressures
    /// to velocities within `R_P` only. The lists are sorted by distance, so a shorter list is a
    /// prefix of the longer one and every sum runs over the same terms in the same order.
    pub fn list_radius(&self, pairs_of_pairs: bool) -> f64 {
        if pairs_of_pairs {
            self.r_max
        } else {
            self.r_a.max(self.r_p).max(self.r_v).max(self.r_e)
        }
    }

    /// `R_G`, equal to `R_A` (method.md §1.2).
    pub fn r_g(&self) -> f64 {
        self.r_a
    }

    /// Sum of `w(|m| l)` over lattice offsets `0 < |m| l <= radius` (method.md §1.3), and the
    /// number of such offsets via [`Kernels::lattice_neighbours`].
    fn lattice_sum(&self, radius: f64, w: impl Fn(f64) -> f64) -> f64 {
        let mut s = 0.0;
        self.for_lattice_offsets(radius, |r| s += w(r));
        s
    }

    /// Number of lattice offsets `0 < |m| l <= radius`.
    pub fn lattice_neighbours(&self, radius: f64) -> usize {
        let mut n = 0;
        self.for_lattice_offsets(radius, |_| n += 1);
        n
    }

    fn for_lattice_offsets(&self, radius: f64, mut f: impl FnMut(f64)) {
        let l = self.spacing;
        let m = (radius / l).ceil() as i64;
        let zr = if self.dim == 3 { m } else { 0 };
        for a in -m..=m {
            for b in -m..=m {
                for c in -zr..=zr {
                    if a == 0 && b == 0 && c == 0 {
                        continue;
                    }
                    let r = l * ((a * a + b * b + c * c) as f64).sqrt();
                    if r <= radius * (1.0 + 1e-12) {
                        f(r);
                    }
                }
            }
        }
    }

    /// Attractive kernel `w_a(r; R_A)` (method.md §1.1).
    #[inline]
    pub fn w_a(&self, r: f64) -> f64 {
        let h = self.r_a;
        if r >= h {
            return 0.0;
        }
        let s = r / h;
        self.inv_s_a / int_pow(h, self.dim) * s * (1.0 - s) * (1.0 - s)
    }

    /// Derivative `w_a'(r; R_A)`.
    #[inline]
    pub fn dw_a(&self, r: f64) -> f64 {
        let h = self.r_a;
        if r >= h {
            return 0.0;
        }
        let s = r / h;
        self.inv_s_a / int_pow(h, self.dim + 1) * (1.0 - s) * (1.0 - 3.0 * s)
    }

    /// Quadratic kernel `w_q(r; h)` shared by `w_g`, `w_p`, `w_v` (method.md §1.1).
    #[inline]
    pub fn w_q(&self, r: f64, h: f64) -> f64 {
        if r >= h {
            return 0.0;
        }
        let s = 1.0 - r / h;
        self.inv_s_q / int_pow(h, self.dim) * s * s
    }

    /// Derivative `w_q'(r; h)`.
    #[inline]
    pub fn dw_q(&self, r: f64, h: f64) -> f64 {
        if r >= h {
            return 0.0;
        }
        -2.0 * self.inv_s_q / int_pow(h, self.dim + 1) * (1.0 - r / h)
    }

    /// `CofA_t` from a surface tension σ (N/m), method.md §5.
    pub fn cof_a(&self, sigma: f64) -> f64 {
        let (i_n, i_x) = integ_n_x(self.dim);
        let k = cof_k(self.dim);
        sigma / ((self.r_g() / self.spacing) * (i_n + k * k * i_x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int_pow_is_powi_bit_for_bit() {
        let mut x = 0.0123_f64;
        for _ in 0..2000 {
            for n in 1..=5 {
                assert_eq!(
                    int_pow(x, n).to_bits(),
                    x.powi(n as i32).to_bits(),
                    "{x}^{n}"
                );
            }
            x = x * 1.0137 + 1e-5;
        }
    }

    /// Radial integral of `w` over the ball of radius h, in 2D or 3D.
    fn integral(dim: usize, h: f64, w: impl Fn(f64) -> f64) -> f64 {
        let n = 20_000;
        let dr = h / n as f64;
        (0..n)
            .map(|i| {
                let r = (i as f64 + 0.5) * dr;
                let shell = if dim == 2 {
                    2.0 * PI * r
                } else {
                    4.0 * PI * r * r
                };
                w(r) * shell * dr
            })
            .sum()
    }

    #[test]
    fn kernels_integrate_to_one_particle_volume() {
        for dim in [2, 3] {
            let k = Kernels::new(dim, 0.02, 3.5, 1.75, 3.5);
            let v = k.volume;
            for (name, h, val) in [
                ("w_a", k.r_a, integral(dim, k.r_a, |r| k.w_a(r))),
                ("w_p", k.r_p, integral(dim, k.r_p, |r| k.w_q(r, k.r_p))),
                ("w_v", k.r_v, integral(dim, k.r_v, |r| k.w_q(r, k.r_v))),
            ] {
                assert!(
                    (val / v - 1.0).abs() < 1e-6,
                    "{dim}D {name} (h={h}) integrates to {} V",
                    val / v
                );
            }
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let k = Kernels::new(3, 0.1, 3.5, 1.75, 3.5);
        for r in [0.01, 0.05, 0.1, 0.2, 0.3] {
            let e = 1e-7;
            let fa = (k.w_a(r + e) - k.w_a(r - e)) / (2.0 * e);
            assert!((fa - k.dw_a(r)).abs() < 1e-5 * k.dw_a(r).abs().max(1.0));
            let fq = (k.w_q(r + e, 0.35) - k.w_q(r - e, 0.35)) / (2.0 * e);
            assert!((fq - k.dw_q(r, 0.35)).abs() < 1e-5 * k.dw_q(r, 0.35).abs().max(1.0));
        }
    }

    #[test]
    fn viscous_coefficient_is_lattice_normalised() {
        for (dim, moment) in [(2, 0.940355651), (3, 0.978814676)] {
            for l in [0.02, 1.0] {
                let k = Kernels::new(dim, l, 3.5, 1.75, 3.5);
                // The continuum shear moment is 1: angular mean of x²y²/r⁴ is 1/8 (2D), 1/15 (3D).
                let angular = if dim == 2 { 1.0 / 8.0 } else { 1.0 / 15.0 };
                let continuum = integral(dim, k.r_v, |r| {
                    0.5 * k.continuum_viscous_coefficient() * (-k.dw_q(r, k.r_v)) * r * angular
                }) / k.volume;
                assert!(
                    (continuum - 1.0).abs() < 1e-6,
                    "{dim}D continuum moment {continuum}"
                );
                assert!(
                    (k.viscous_lattice_moment - moment).abs() < 1e-8,
                    "{dim}D lattice moment {}",
                    k.viscous_lattice_moment
                );
                let c = k.viscous_coefficient * k.viscous_lattice_moment;
                assert!((c - 2.0 * (dim as f64 + 2.0)).abs() < 1e-12);
                let cont = k.clone().with_continuum_viscosity();
                assert_eq!(cont.viscous_coefficient, 2.0 * (dim as f64 + 2.0));
            }
        }
    }

    #[test]
    fn lattice_constants_match_method_table() {
        // method.md §1.5
        let cases = [
            (2, 0.974309607, 36, 0.550016091, 8, 1.225, 5.441844),
            (3, 0.990702271, 178, 0.688078658, 26, 1.1666667, 6.152188),
        ];
        for (dim, n0a, na, n0p, np, r2g, cofa) in cases {
            for l in [0.02, 1.0] {
                let k = Kernels::new(dim, l, 3.5, 1.75, 3.5);
                assert!((k.n0a - n0a).abs() < 1e-8, "{dim}D N0a = {}", k.n0a);
                assert!((k.n0p - n0p).abs() < 1e-8, "{dim}D N0p = {}", k.n0p);
                assert_eq!(k.lattice_neighbours(k.r_a), na);
                assert_eq!(k.lattice_neighbours(k.r_p), np);
                assert!(
                    (k.r2g / (l * l) - r2g).abs() < 1e-6,
                    "{dim}D R2g/l² = {}",
                    k.r2g / (l * l)
                );
                assert!(
                    (k.cof_a(1.0) - cofa).abs() < 1e-5,
                    "{dim}D CofA/σ = {}",
                    k.cof_a(1.0)
                );
            }
        }
    }

    /// Second derivative of the lattice sum `Σ_m w(|F m l|)` (2D square lattice, origin
    /// excluded) under the pure shear `F = diag(e^γ, e^-γ)` rotated by `theta`, at γ = 0.
    fn shear_curvature(k: &Kernels, theta: f64, w: impl Fn(f64) -> f64) -> f64 {
        let l = k.spacing;
        let sum = |g: f64| {
            let (a, b) = (g.exp(), (-g).exp());
            let (c, s) = (theta.cos(), theta.sin());
            let f = [
                [a * c * c + b * s * s, (a - b) * c * s],
                [(a - b) * c * s, a * s * s + b * c * c],
            ];
            let mut t = 0.0;
            for i in -12i64..=12 {
                for j in -12i64..=12 {
                    if i == 0 && j == 0 {
                        continue;
                    }
                    let (x, y) = (i as f64 * l, j as f64 * l);
                    let (u, v) = (f[0][0] * x + f[0][1] * y, f[1][0] * x + f[1][1] * y);
                    t += w((u * u + v * v).sqrt());
                }
            }
            t
        };
        let g = 1e-3;
        (sum(g) - 2.0 * sum(0.0) + sum(-g)) / (g * g)
    }

    #[test]
    fn gaussian_elastic_kernel_is_normalised_smooth_and_shear_flat() {
        for dim in [2, 3] {
            let k = Kernels::new(dim, 0.02, 3.5, 1.75, 3.5).with_gaussian_elastic_kernel(6.0, 2.0);
            assert_eq!(k.r_max, 6.0 * 0.02);
            let i = integral(dim, k.r_e, |r| k.w_e(r));
            assert!((i - k.volume).abs() < 1e-8 * k.volume, "{dim}D ∫ w_e = {i}");
            // it and its derivative vanish at the cut-off
            assert!(k.w_e(k.r_e * (1.0 - 1e-9)).abs() < 1e-9 * k.w_e(0.0));
            assert!(k.dw_e(k.r_e * (1.0 - 1e-9)).abs() < 1e-9 * k.w_e(0.0) / k.r_e);
            for r in [0.3, 1.0, 2.5, 4.0, 5.9] {
                let r = r * k.spacing;
                let h = 1e-7 * k.spacing;
                let fd = (k.w_e(r + h) - k.w_e(r - h)) / (2.0 * h);
                assert!(
                    (fd - k.dw_e(r)).abs() < 1e-6 * k.w_e(0.0) / k.spacing,
                    "{dim}D w_e'({r})"
                );
            }
            // the lattice sum plus the self term is the continuum's 1
            assert!(
                (k.n0e + k.w_e(0.0) - 1.0).abs() < 1e-4,
                "{dim}D N0e = {}",
                k.n0e
            );
        }
        // the reason it exists: a pure shear barely changes its lattice sum, unlike w_p's
        let k = Kernels::new(2, 0.02, 3.5, 1.75, 3.5).with_gaussian_elastic_kernel(6.0, 2.0);
        let p = Kernels::new(2, 0.02, 3.5, 1.75, 3.5);
        for deg in [0.0, 22.5, 45.0] {
            let th = deg * PI / 180.0;
            let ge = shear_curvature(&k, th, |r| k.w_e(r));
            assert!(ge.abs() < 0.015, "Gaussian at {deg}°: {ge}");
        }
        let gp = shear_curvature(&p, 0.0, |r| p.w_q(r, p.r_p));
        assert!((gp + 1.14).abs() < 0.01, "w_p along the axes: {gp}");
    }

    /// The stabiliser's strain `ε_P − c ε_e` is blind to a uniform compression of the lattice
    /// at first order, so under a hydrostatic load its stress and the shear stiffness it adds
    /// (`α κ d d''`) stay far below the published potential's (`κ ε_P ε_P''`).
    #[test]
    fn stabiliser_strain_ignores_uniform_compression_and_adds_no_shear_stiffness() {
        let k = Kernels::new(2, 0.02, 3.5, 1.75, 3.5)
            .with_gaussian_elastic_kernel(6.0, 2.0)
            .with_elastic_stabiliser(1.0);
        assert!(
            k.stabiliser_c > 0.5 && k.stabiliser_c < 2.0,
            "c = {}",
            k.stabiliser_c
        );
        assert!(
            (k.elastic_virial - 1.0).abs() < 1e-3,
            "γ_e = {}",
            k.elastic_virial
        );
        for e in [1e-4, 1e-3, 1e-2] {
            let sc = 1.0 - e; // lattice spacing scaled by 1 − e
            let w_p = |r: f64| k.w_q(r * sc, k.r_p);
            let w_e = |r: f64| k.w_e(r * sc);
            let (eps_p, eps_e) = (
                k.lattice_sum(2.0 * k.r_p, w_p) - k.n0p,
                k.lattice_sum(k.r_e * 1.2, w_e) - k.n0e,
            );
            let d = eps_p - k.stabiliser_c * eps_e;
            assert!(eps_p > 0.0 && eps_e > 0.0);
            // measured: |d| / ε_P = 2.8e-5, 2.8e-4, 2.9e-3 (c = 0.9978)
            assert!(
                d.abs() < 0.005 * eps_p,
                "e = {e}: d = {d:e} against ε_P = {eps_p:e}"
            );
            for deg in [0.0, 22.5, 45.0] {
                let th = deg * PI / 180.0;
                let dpp =
                    shear_curvature(&k, th, w_p) - k.stabiliser_c * shear_curvature(&k, th, w_e);
                let published = eps_p * shear_curvature(&k, th, w_p);
                let stabiliser = k.stabiliser * d * dpp;
                // measured: 2.4e-5 to 3.0e-3 of the published stiffness
                assert!(
                    stabiliser.abs() < 0.005 * published.abs(),
                    "e = {e}, {deg}°: stabiliser {stabiliser:e} against published {published:e}"
                );
            }
        }
    }
}
