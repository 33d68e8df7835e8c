//! Cell-list neighbour search with periodic minimum image (method.md §2 step 6).
//!
//! One search per step at `R_max`; each particle's list is sorted by distance, so the sub-list
//! within any smaller radius (e.g. `R_P`) is a prefix. Lists are stored in CSR form and built in
//! parallel with rayon. Unlike the reference, axes with fewer than 3 cells visit each cell once
//! (no double counting, method.md §9.8), and non-periodic axes have no minimum image.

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

/// Neighbour lists of every particle in CSR form, each sorted by distance, self excluded.
#[derive(Debug, Clone, Default)]
pub struct NeighborLists<const D: usize> {
    offsets: Vec<usize>,
    entries: Vec<Neighbor<D>>,
    radius: f64,
    // cell-list scratch, reused between steps
    cell_start: Vec<usize>,
    cell_items: Vec<u32>,
    cell_of: Vec<usize>,
    counts: Vec<usize>,
}

impl<const D: usize> NeighborLists<D> {
    /// All neighbours of `i` within the search radius, nearest first.
    #[inline]
    pub fn of(&self, i: usize) -> &[Neighbor<D>] {
        &self.entries[self.offsets[i]..self.offsets[i + 1]]
    }

    /// Neighbours of `i` with `r < radius` (a prefix of [`NeighborLists::of`]).
    #[inline]
    pub fn within(&self, i: usize, radius: f64) -> &[Neighbor<D>] {
        let all = self.of(i);
        let n = all.partition_point(|e| e.r < radius);
        &all[..n]
    }

    /// Number of particles the lists were built for.
    pub fn len(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// True before the first build.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total number of stored pairs (both directions).
    pub fn total_entries(&self) -> usize {
        self.entries.len()
    }

    /// Search radius of the last build.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// Rebuilds all lists for positions `x` with search radius `radius` (`r <= radius`).
    pub fn build(&mut self, geom: &BoxGeometry<D>, x: &[Vector<D>], radius: f64) {
        let n = x.len();
        self.radius = radius;
        // Cell grid: N_k = floor(W_k / R) (at least 1), width W_k / N_k >= R.
        let w = geom.width();
        let mut ncell = [1usize; D];
        let mut cw = [0.0; D];
        for k in 0..D {
            ncell[k] = ((w[k] / radius).floor() as usize).max(1);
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
        {
            let mut fill = self.cell_start.clone();
            for (i, &c) in self.cell_of.iter().enumerate() {
                self.cell_items[fill[c]] = i as u32;
                fill[c] += 1;
            }
        }
        // Neighbour cell offsets per axis, de-duplicated when an axis has fewer than 3 cells.
        let axis_cells = |k: usize, c: usize| -> ([usize; 3], usize) {
            let nk = ncell[k] as i64;
            let mut v = [0usize; 3];
            let mut len = 0;
            for o in -1i64..=1 {
                let t = c as i64 + o;
                let t = if geom.periodic[k] {
                    t.rem_euclid(nk)
                } else if t < 0 || t >= nk {
                    continue;
                } else {
                    t
                };
                if !v[..len].contains(&(t as usize)) {
                    v[len] = t as usize;
                    len += 1;
                }
            }
            (v, len)
        };
        let r2max = radius * radius;
        let cell_start = &self.cell_start;
        let cell_items = &self.cell_items;
        let visit = |i: usize, f: &mut dyn FnMut(u32, Vector<D>, f64)| {
            let c = cell_coord(&x[i]);
            let lists: [([usize; 3], usize); D] = std::array::from_fn(|k| axis_cells(k, c[k]));
            let mut idx = [0usize; D];
            'outer: loop {
                let mut cc = [0usize; D];
                for k in 0..D {
                    cc[k] = lists[k].0[idx[k]];
                }
                let id = linear(&cc);
                for &j in &cell_items[cell_start[id]..cell_start[id + 1]] {
                    if j as usize == i {
                        continue;
                    }
                    let dx = geom.min_image(x[j as usize] - x[i]);
                    let r2 = dx.norm_squared();
                    if r2 <= r2max {
                        f(j, dx, r2);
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
        self.counts.clear();
        self.counts.par_extend((0..n).into_par_iter().map(|i| {
            let mut c = 0;
            visit(i, &mut |_, _, _| c += 1);
            c
        }));
        self.offsets.clear();
        self.offsets.push(0);
        let mut acc = 0;
        for &c in &self.counts {
            acc += c;
            self.offsets.push(acc);
        }
        self.entries.clear();
        self.entries.resize(
            acc,
            Neighbor {
                j: 0,
                r: 0.0,
                dx: Vector::<D>::zeros(),
            },
        );
        let mut slices: Vec<&mut [Neighbor<D>]> = Vec::with_capacity(n);
        let mut rest = &mut self.entries[..];
        for &c in &self.counts {
            let (a, b) = rest.split_at_mut(c);
            slices.push(a);
            rest = b;
        }
        slices.into_par_iter().enumerate().for_each(|(i, out)| {
            let mut m = 0;
            visit(i, &mut |j, dx, r2| {
                out[m] = Neighbor {
                    j,
                    r: r2.sqrt(),
                    dx,
                };
                m += 1;
            });
            out.sort_unstable_by(|a, b| a.r.total_cmp(&b.r).then(a.j.cmp(&b.j)));
        });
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
