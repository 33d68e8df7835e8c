//! Cell-list neighbour search with periodic minimum image (method.md §2 step 6).
//!
//! One search per step at `R_max`; each particle's list is sorted by distance, so the sub-list
//! within any smaller radius (e.g. `R_P`) is a prefix. Lists are stored in chunks of 256
//! particles and built in one parallel pass over cells of half the radius, visiting only the
//! cells that come within the radius of the particle. Unlike the reference, periodic axes with
//! fewer cells than the search spans visit each cell once (no double counting, method.md §9.8),
//! and non-periodic axes have no minimum image.

use crate::Vector;
use rayon::prelude::*;

/// The box and its periodic axes.
#[derive(Debug, Clone, Copy)]
pub struct BoxGeometry<const D: usize> {
    /// Lower corner.
    pub min: Vector<D>,
    /// Upper corner.
    pub max: Vector<D>,
    /// Periodic per axis.
    pub periodic: [bool; D],
}

impl<const D: usize> BoxGeometry<D> {
    /// Width per axis.
    pub fn width(&self) -> Vector<D> {
        self.max - self.min
    }

    /// Minimum-image difference on periodic axes (method.md §0).
    #[inline]
    pub fn min_image(&self, mut dx: Vector<D>) -> Vector<D> {
        for k in 0..D {
            if self.periodic[k] {
                let w = self.max[k] - self.min[k];
                let a = dx[k] + 0.5 * w;
                dx[k] = a - w * (a / w).floor() - 0.5 * w;
            }
        }
        dx
    }

    /// Wraps a position into the box on periodic axes (method.md §2 step 4).
    #[inline]
    pub fn wrap(&self, x: &mut Vector<D>) {
        for k in 0..D {
            if self.periodic[k] {
                let w = self.max[k] - self.min[k];
                let a = x[k] - self.min[k];
                x[k] = a - w * (a / w).floor() + self.min[k];
                if x[k] >= self.max[k] {
                    x[k] = self.min[k];
                }
            }
        }
    }

    /// True if `x` lies inside the box on every non-periodic axis.
    #[inline]
    pub fn contains(&self, x: &Vector<D>) -> bool {
        (0..D).all(|k| self.periodic[k] || (x[k] >= self.min[k] && x[k] <= self.max[k]))
    }
}

/// One neighbour entry: index, minimum-image difference `x_j - x_i` and distance.
#[derive(Debug, Clone, Copy)]
pub struct Neighbor<const D: usize> {
    /// Neighbour index.
    pub j: u32,
    /// Distance `r_ij`.
    pub r: f64,
    /// `x_ij = x_j - x_i` (minimum image).
    pub dx: Vector<D>,
}

/// Particles per storage chunk of [`NeighborLists`] (a power of two).
const CHUNK_SHIFT: u32 = 8;
const CHUNK: usize = 1 << CHUNK_SHIFT;

/// The lists of up to [`CHUNK`] consecutive particles, back to back.
#[derive(Debug, Clone, Default)]
struct Chunk<const D: usize> {
    entries: Vec<Neighbor<D>>,
    /// `offsets[o]..offsets[o + 1]`: the list of the chunk's particle `o`.
    offsets: Vec<u32>,
    /// `prefix[o * nr + k]`: entries of particle `o` with `r < cached_radii[k]`.
    prefix: Vec<u32>,
}

impl<const D: usize> Chunk<D> {
    fn fill_prefixes(&mut self, radii: &[f64]) {
        self.prefix.clear();
        for w in self.offsets.windows(2) {
            let list = &self.entries[w[0] as usize..w[1] as usize];
            self.prefix.extend(
                radii
                    .iter()
                    .map(|&r| list.partition_point(|e| e.r < r) as u32),
            );
        }
    }
}

/// Neighbour lists of every particle, each sorted by distance (ties by index), self excluded.
///
/// The lists of particles `256 c .. 256 (c + 1)` lie back to back in chunk `c`, so one pass
/// over the cell grid fills them in parallel without a counting pass, and the buffers are reused
/// between steps.
#[derive(Debug, Clone, Default)]
pub struct NeighborLists<const D: usize> {
    chunks: Vec<Chunk<D>>,
    n: usize,
    radius: f64,
    /// Radii whose prefix lengths each build stores ([`NeighborLists::cache_prefixes`]).
    cached_radii: Vec<f64>,
    // cell-list scratch, reused between steps
    cell_start: Vec<usize>,
    cell_items: Vec<u32>,
    /// Positions in cell order (`x[cell_items[m]]`), so a cell's candidates are contiguous.
    cell_x: Vec<Vector<D>>,
    cell_of: Vec<usize>,
}

impl<const D: usize> NeighborLists<D> {
    /// All neighbours of `i` within the search radius, nearest first.
    #[inline]
    pub fn of(&self, i: usize) -> &[Neighbor<D>] {
        let (c, o) = (&self.chunks[i >> CHUNK_SHIFT], i & (CHUNK - 1));
        &c.entries[c.offsets[o] as usize..c.offsets[o + 1] as usize]
    }

    /// Neighbours of `i` with `r < radius` (a prefix of [`NeighborLists::of`]). For a radius
    /// given to [`NeighborLists::cache_prefixes`] the length is stored; any other is searched.
    #[inline]
    pub fn within(&self, i: usize, radius: f64) -> &[Neighbor<D>] {
        let all = self.of(i);
        let nr = self.cached_radii.len();
        let n = match self.cached_radii.iter().position(|&r| r == radius) {
            Some(k) => self.chunks[i >> CHUNK_SHIFT].prefix[(i & (CHUNK - 1)) * nr + k] as usize,
            None => all.partition_point(|e| e.r < radius),
        };
        &all[..n]
    }

    /// Stores each list's prefix length for these radii (the kernel radii), now and on every
    /// later build, so that [`NeighborLists::within`] needs no search in the nested pair loops.
    pub fn cache_prefixes(&mut self, radii: &[f64]) {
        self.cached_radii.clear();
        for &r in radii {
            if !self.cached_radii.contains(&r) {
                self.cached_radii.push(r);
            }
        }
        let radii = &self.cached_radii;
        self.chunks
            .par_iter_mut()
            .for_each(|c| c.fill_prefixes(radii));
    }

    /// Number of particles the lists were built for.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True before the first build.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total number of stored pairs (both directions).
    pub fn total_entries(&self) -> usize {
        self.chunks.iter().map(|c| c.entries.len()).sum()
    }

    /// Search radius of the last build.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// Rebuilds all lists for positions `x` with search radius `radius` (`r <= radius`).
    pub fn build(&mut self, geom: &BoxGeometry<D>, x: &[Vector<D>], radius: f64) {
        let n = x.len();
        self.radius = radius;
        // Cell grid: N_k = floor(2 W_k / R) (at least 1), width W_k / N_k >= R / 2, so that the
        // cells within R of a particle are at most 2 away along each axis.
        let w = geom.width();
        let mut ncell = [1usize; D];
        let mut cw = [0.0; D];
        for k in 0..D {
            ncell[k] = ((2.0 * w[k] / radius).floor() as usize).max(1);
            cw[k] = w[k] / ncell[k] as f64;
        }
        let n_cells: usize = ncell.iter().product();
        let cell_coord = |p: &Vector<D>| -> [usize; D] {
            let mut c = [0usize; D];
            for k in 0..D {
                let f = ((p[k] - geom.min[k]) / cw[k]).floor();
                c[k] = (f.max(0.0) as usize).min(ncell[k] - 1);
            }
            c
        };
        // axis 0 varies fastest, so the cells along it are adjacent in `cell_items`
        let linear = |c: &[usize; D]| -> usize {
            let mut id = 0;
            for k in (0..D).rev() {
                id = id * ncell[k] + c[k];
            }
            id
        };
        // Counting sort of particles into cells.
        self.cell_of.clear();
        self.cell_of
            .par_extend(x.par_iter().map(|p| linear(&cell_coord(p))));
        self.cell_start.clear();
        self.cell_start.resize(n_cells + 1, 0);
        for &c in &self.cell_of {
            self.cell_start[c + 1] += 1;
        }
        for c in 0..n_cells {
            self.cell_start[c + 1] += self.cell_start[c];
        }
        self.cell_items.clear();
        self.cell_items.resize(n, 0);
        self.cell_x.clear();
        self.cell_x.resize(n, Vector::<D>::zeros());
        {
            let mut fill = self.cell_start.clone();
            for (i, &c) in self.cell_of.iter().enumerate() {
                self.cell_items[fill[c]] = i as u32;
                self.cell_x[fill[c]] = x[i];
                fill[c] += 1;
            }
        }
        // Cells are pruned by their distance from the particle with a margin far above
        // rounding, so no pair within the radius is lost.
        let reach2 = (radius * (1.0 + 1e-9)).powi(2);
        // The cells along axis k within two of the particle's cell `c`, ascending, each with
        // its gap to the particle along k. On a periodic axis of fewer than 5 cells several
        // offsets name one cell: it is listed once, with gap 0.
        let axis_cells = |k: usize, c: usize, xk: f64| -> ([(usize, f64); 5], usize) {
            let nk = ncell[k] as i64;
            let mut v = [(0usize, 0.0); 5];
            let mut len = 0;
            let few = geom.periodic[k] && nk < 5;
            for o in -2i64..=2 {
                let t = c as i64 + o;
                let (lo, hi) = (
                    geom.min[k] + t as f64 * cw[k],
                    geom.min[k] + (t + 1) as f64 * cw[k],
                );
                let gap = if o == 0 || few {
                    0.0
                } else {
                    (lo - xk).max(xk - hi).max(0.0)
                };
                let t = if geom.periodic[k] {
                    t.rem_euclid(nk)
                } else if t < 0 || t >= nk {
                    continue;
                } else {
                    t
                } as usize;
                if !v[..len].iter().any(|e: &(usize, f64)| e.0 == t) {
                    v[len] = (t, gap);
                    len += 1;
                }
            }
            (v, len)
        };
        let cell_start = &self.cell_start;
        // The candidate ranges of `cell_items` for a particle at `xi`: the cells within two of
        // its own along every axis that come within the radius, with ranges that follow each
        // other (the cells along axis 0) merged into one.
        let candidate_ranges = |xi: &Vector<D>, ranges: &mut Vec<(usize, usize)>| {
            ranges.clear();
            let c = cell_coord(xi);
            let lists: [([(usize, f64); 5], usize); D] =
                std::array::from_fn(|k| axis_cells(k, c[k], xi[k]));
            let mut idx = [0usize; D];
            'outer: loop {
                let mut cc = [0usize; D];
                let mut gap2 = 0.0;
                for k in 0..D {
                    let (t, gap) = lists[k].0[idx[k]];
                    cc[k] = t;
                    gap2 += gap * gap;
                }
                if gap2 <= reach2 {
                    let id = linear(&cc);
                    let (a, b) = (cell_start[id], cell_start[id + 1]);
                    match ranges.last_mut() {
                        Some(last) if last.1 == a => last.1 = b,
                        _ => ranges.push((a, b)),
                    }
                }
                for k in 0..D {
                    idx[k] += 1;
                    if idx[k] < lists[k].1 {
                        continue 'outer;
                    }
                    idx[k] = 0;
                }
                break;
            }
        };
        let r2max = radius * radius;
        let (cell_items, cell_x) = (&self.cell_items, &self.cell_x);
        let n_chunks = n.div_ceil(CHUNK);
        self.chunks.resize_with(n_chunks, Chunk::default);
        self.chunks.truncate(n_chunks);
        self.n = n;
        let radii = &self.cached_radii;
        self.chunks.par_iter_mut().enumerate().for_each_init(
            || (Vec::new(), Vec::new(), Vec::new()),
            |(ranges, found, keys), (c, chunk)| {
                chunk.entries.clear();
                chunk.offsets.clear();
                chunk.offsets.push(0);
                let first = c * CHUNK;
                for (i, &xi) in x.iter().enumerate().skip(first).take(CHUNK) {
                    candidate_ranges(&xi, ranges);
                    // Every candidate is written and kept only if within the radius, without
                    // a branch: about one in three is, so a branch would often mispredict.
                    let total: usize = ranges.iter().map(|&(a, b)| b - a).sum();
                    if found.len() < total {
                        found.resize(total, (0u32, Vector::<D>::zeros(), 0.0));
                    }
                    let mut kept = 0;
                    for &(a, b) in ranges.iter() {
                        for (&j, xj) in cell_items[a..b].iter().zip(&cell_x[a..b]) {
                            let dx = geom.min_image(xj - xi);
                            let r2 = dx.norm_squared();
                            found[kept] = (j, dx, r2);
                            kept += usize::from((r2 <= r2max) & (j as usize != i));
                        }
                    }
                    let found = &found[..kept];
                    keys.clear();
                    // r >= 0, so its bits order as the value: the key sorts by (r, j), then
                    // names the slot
                    keys.extend(found.iter().enumerate().map(|(slot, &(j, _, r2))| {
                        ((r2.sqrt().to_bits() as u128) << 64) | ((j as u128) << 32) | slot as u128
                    }));
                    keys.sort_unstable();
                    chunk.entries.extend(keys.iter().map(|&key| {
                        let (j, dx, _) = found[(key as u32) as usize];
                        let r = f64::from_bits((key >> 64) as u64);
                        Neighbor { j, r, dx }
                    }));
                    chunk.offsets.push(chunk.entries.len() as u32);
                }
                chunk.fill_prefixes(radii);
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute<const D: usize>(g: &BoxGeometry<D>, x: &[Vector<D>], h: f64) -> Vec<Vec<u32>> {
        (0..x.len())
            .map(|i| {
                let mut v: Vec<u32> = (0..x.len())
                    .filter(|&j| j != i && g.min_image(x[j] - x[i]).norm() <= h)
                    .map(|j| j as u32)
                    .collect();
                v.sort();
                v
            })
            .collect()
    }

    fn pseudo_random(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect()
    }

    #[test]
    fn cell_search_equals_brute_force_with_and_without_periodicity() {
        for periodic in [[true, false], [false, false], [true, true]] {
            // widths 1.0 and 0.5 with h = 0.2 give 5 and 2 cells: the second exercises de-duplication
            let g = BoxGeometry::<2> {
                min: Vector::<2>::new(0.0, 0.0),
                max: Vector::<2>::new(1.0, 0.5),
                periodic,
            };
            let r = pseudo_random(600, 7);
            let x: Vec<Vector<2>> = (0..300)
                .map(|i| Vector::<2>::new(r[2 * i], 0.5 * r[2 * i + 1]))
                .collect();
            let mut nl = NeighborLists::default();
            nl.build(&g, &x, 0.2);
            let b = brute(&g, &x, 0.2);
            for (i, expected) in b.iter().enumerate() {
                let mut got: Vec<u32> = nl.of(i).iter().map(|e| e.j).collect();
                got.sort();
                assert_eq!(&got, expected, "particle {i}, periodic {periodic:?}");
                assert!(nl.of(i).windows(2).all(|w| w[0].r <= w[1].r));
            }
        }
    }

    /// Cell pruning must lose no pair: periodic axes of 1 to 7 cells (the widths around the
    /// 5 below which offsets repeat), and points on the box faces and cell boundaries.
    #[test]
    fn pruned_cells_lose_no_pair_on_small_periodic_boxes_and_faces() {
        let h = 0.2;
        for cells in 1..=7 {
            let wx = 0.5 * h * cells as f64 + 0.01;
            for periodic in [[true, true], [true, false], [false, false]] {
                let g = BoxGeometry::<2> {
                    min: Vector::<2>::new(-0.3, 0.0),
                    max: Vector::<2>::new(-0.3 + wx, 0.9),
                    periodic,
                };
                let r = pseudo_random(800, cells as u64);
                let mut x: Vec<Vector<2>> = (0..400)
                    .map(|i| Vector::<2>::new(-0.3 + wx * r[2 * i], 0.9 * r[2 * i + 1]))
                    .collect();
                // the faces and the cell boundaries exactly
                for m in 0..=cells {
                    let bx = -0.3 + (m as f64 * 0.5 * h).min(wx);
                    x.push(Vector::<2>::new(bx, 0.0));
                    x.push(Vector::<2>::new(bx, 0.9));
                    x.push(Vector::<2>::new(bx, 0.5 * h));
                }
                x.push(Vector::<2>::new(-0.3 + wx, 0.45));
                // partners on a cell corner just inside the radius of a particle below and to
                // the left: the corner is the cell's nearest point, so the cell's gap is the
                // pair's distance (the build's cells are W / floor(2 W / h) wide)
                let cwx = wx / (2.0 * wx / h).floor().max(1.0);
                for a in 0..=cells {
                    for b in 2..7 {
                        let corner = Vector::<2>::new(-0.3 + a as f64 * cwx, b as f64 * 0.1);
                        for phi in [0.2_f64, 0.8, 1.3] {
                            let mut centre =
                                corner - h * (1.0 - 1e-7) * Vector::<2>::new(phi.cos(), phi.sin());
                            g.wrap(&mut centre);
                            if g.contains(&centre) && corner.x < -0.3 + wx {
                                x.push(corner);
                                x.push(centre);
                            }
                        }
                    }
                }
                let mut nl = NeighborLists::default();
                nl.build(&g, &x, h);
                let b = brute(&g, &x, h);
                for (i, expected) in b.iter().enumerate() {
                    let mut got: Vec<u32> = nl.of(i).iter().map(|e| e.j).collect();
                    got.sort();
                    assert_eq!(&got, expected, "{cells} cells, {periodic:?}, particle {i}");
                }
            }
        }
    }

    /// On a lattice many distances tie exactly; each list must then run by (distance, index),
    /// whatever the cell order, so that sums over a list are the same on every build.
    #[test]
    fn lattice_ties_are_ordered_by_index_across_chunks() {
        let g = BoxGeometry::<2> {
            min: Vector::<2>::new(0.0, 0.0),
            max: Vector::<2>::new(1.0, 1.0),
            periodic: [true, false],
        };
        let l = 1.0 / 30.0;
        // 900 particles: four storage chunks, the last one partial
        let x: Vec<Vector<2>> = (0..900)
            .map(|m| Vector::<2>::new((m % 30) as f64 * l, (m / 30) as f64 * l + 0.5 * l))
            .collect();
        let mut nl = NeighborLists::default();
        nl.build(&g, &x, 3.1 * l);
        assert_eq!(nl.len(), 900);
        let mut total = 0;
        for i in 0..x.len() {
            let mut expected: Vec<(f64, u32)> = (0..x.len())
                .filter(|&j| j != i)
                .map(|j| (g.min_image(x[j] - x[i]).norm(), j as u32))
                .filter(|&(r, _)| r <= 3.1 * l)
                .collect();
            expected.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let got: Vec<u32> = nl.of(i).iter().map(|e| e.j).collect();
            let want: Vec<u32> = expected.iter().map(|e| e.1).collect();
            assert_eq!(got, want, "particle {i}");
            total += got.len();
        }
        assert_eq!(nl.total_entries(), total);
        // stored prefixes, set after a build and kept by the next, equal searched ones
        let radii = [1.5 * l, 2.0 * l, 2.0 * l + 1e-15];
        let searched: Vec<Vec<usize>> = (0..x.len())
            .map(|i| radii.iter().map(|&r| nl.within(i, r).len()).collect())
            .collect();
        nl.cache_prefixes(&radii);
        for pass in 0..2 {
            for (i, want) in searched.iter().enumerate() {
                let got: Vec<usize> = radii.iter().map(|&r| nl.within(i, r).len()).collect();
                assert_eq!(&got, want, "particle {i}, pass {pass}");
            }
            nl.build(&g, &x, 3.1 * l);
        }
        // a rebuild into the same buffers with fewer particles gives the same lists
        nl.build(&g, &x[..300], 3.1 * l);
        assert_eq!(nl.len(), 300);
        assert!(nl.of(299).iter().all(|e| (e.j as usize) < 300));
    }

    #[test]
    fn three_d_periodic_min_image() {
        let g = BoxGeometry::<3> {
            min: Vector::<3>::zeros(),
            max: Vector::<3>::new(1.0, 1.0, 0.6),
            periodic: [true; 3],
        };
        let r = pseudo_random(900, 3);
        let x: Vec<Vector<3>> = (0..300)
            .map(|i| Vector::<3>::new(r[3 * i], r[3 * i + 1], 0.6 * r[3 * i + 2]))
            .collect();
        let mut nl = NeighborLists::default();
        nl.build(&g, &x, 0.25);
        let b = brute(&g, &x, 0.25);
        for (i, expected) in b.iter().enumerate() {
            let mut got: Vec<u32> = nl.of(i).iter().map(|e| e.j).collect();
            got.sort();
            assert_eq!(&got, expected);
            for e in nl.of(i) {
                assert!((e.dx.norm() - e.r).abs() < 1e-14 && e.r <= 0.25);
            }
        }
    }
}
