//! A bounding-volume hierarchy over finite primitives, built with the binned
//! surface-area heuristic and traversed with a fixed-size stack (no
//! allocation per ray).
//!
//! The BVH knows primitives only by index and bounds; the caller's closure
//! intersects a leaf's primitives and shrinks `t_max` as it finds hits.

use std::ops::ControlFlow;

use glam::DVec3;

use super::shapes::Aabb;

#[derive(Debug, Clone, Copy)]
struct Node {
    bounds: Aabb,
    /// Leaf: first primitive in `order`; interior: index of the right child
    /// (the left child is the next node).
    offset: u32,
    /// Primitives in a leaf; 0 for an interior node.
    count: u16,
    /// Split axis of an interior node, to visit the nearer child first.
    axis: u8,
}

#[derive(Debug, Clone, Default)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Primitive indices in leaf order.
    order: Vec<u32>,
}

const BINS: usize = 12;
const MAX_LEAF: usize = 4;
/// Deep enough for any tree the builder makes (it stops splitting at 48
/// levels), so traversal never overflows its stack.
const STACK: usize = 64;
const MAX_BUILD_DEPTH: usize = 48;

impl Bvh {
    /// Builds over primitives with the given bounds. Non-finite bounds are
    /// the caller's to reject; they are kept out of the SAH here.
    pub fn build(bounds: &[Aabb]) -> Bvh {
        let mut bvh = Bvh {
            nodes: Vec::with_capacity(bounds.len().max(1) * 2),
            order: (0..bounds.len() as u32).collect(),
        };
        if bounds.is_empty() {
            return bvh;
        }
        let centroids: Vec<DVec3> = bounds.iter().map(Aabb::centroid).collect();
        let n = bvh.order.len();
        bvh.build_node(bounds, &centroids, 0, n, 0);
        bvh
    }

    fn build_node(
        &mut self,
        bounds: &[Aabb],
        cents: &[DVec3],
        lo: usize,
        hi: usize,
        depth: usize,
    ) -> usize {
        let idx = self.nodes.len();
        let mut bb = Aabb::EMPTY;
        let mut cb = Aabb::EMPTY;
        for &p in &self.order[lo..hi] {
            bb = bb.union(bounds[p as usize]);
            cb = cb.grow(cents[p as usize]);
        }
        self.nodes.push(Node {
            bounds: bb,
            offset: lo as u32,
            count: (hi - lo) as u16,
            axis: 0,
        });
        let count = hi - lo;
        // Past the depth limit only a leaf too large for `count` splits on
        // (by median, so at most 16 more levels: the stack stays deep enough).
        if (count <= MAX_LEAF || depth >= MAX_BUILD_DEPTH) && count <= u16::MAX as usize {
            return idx;
        }
        let extent = cb.max - cb.min;
        let axis = if extent.x >= extent.y && extent.x >= extent.z {
            0
        } else if extent.y >= extent.z {
            1
        } else {
            2
        };
        let (cmin, cext) = (cb.min[axis], extent[axis]);
        // Past the depth limit, halves (as the comment above promises): a
        // binned split there may peel off a few primitives per level, and
        // the traversal stack would not hold the depth.
        let mid = if depth >= MAX_BUILD_DEPTH {
            lo + count / 2
        } else if cext > 0.0 && cext.is_finite() {
            // Binned SAH.
            let bin_of = |c: f64| (((c - cmin) / cext * BINS as f64) as usize).min(BINS - 1);
            let mut bin_bounds = [Aabb::EMPTY; BINS];
            let mut bin_count = [0usize; BINS];
            for &p in &self.order[lo..hi] {
                let b = bin_of(cents[p as usize][axis]);
                bin_bounds[b] = bin_bounds[b].union(bounds[p as usize]);
                bin_count[b] += 1;
            }
            let mut best = (f64::INFINITY, 0usize);
            for split in 1..BINS {
                let (mut lb, mut lc, mut rb, mut rc) = (Aabb::EMPTY, 0, Aabb::EMPTY, 0);
                for i in 0..split {
                    lb = lb.union(bin_bounds[i]);
                    lc += bin_count[i];
                }
                for i in split..BINS {
                    rb = rb.union(bin_bounds[i]);
                    rc += bin_count[i];
                }
                if lc == 0 || rc == 0 {
                    continue;
                }
                let cost = lb.surface_area() * lc as f64 + rb.surface_area() * rc as f64;
                if cost < best.0 {
                    best = (cost, split);
                }
            }
            let leaf_cost = bb.surface_area() * count as f64;
            if best.0 >= leaf_cost && count <= MAX_LEAF * 4 {
                return idx;
            }
            if best.1 == 0 {
                lo + count / 2
            } else {
                let split = best.1;
                let slice = &mut self.order[lo..hi];
                let mut i = 0;
                for j in 0..slice.len() {
                    if bin_of(cents[slice[j] as usize][axis]) < split {
                        slice.swap(i, j);
                        i += 1;
                    }
                }
                lo + i
            }
        } else {
            lo + count / 2
        };
        let mid = if mid == lo || mid == hi {
            lo + count / 2
        } else {
            mid
        };
        self.build_node(bounds, cents, lo, mid, depth + 1);
        let right = self.build_node(bounds, cents, mid, hi, depth + 1);
        let node = &mut self.nodes[idx];
        node.offset = right as u32;
        node.count = 0;
        node.axis = axis as u8;
        idx
    }

    /// Visits every leaf primitive whose node bounds the ray meets within
    /// `t_max`, nearest child first. `visit(prim, t_max)` returns the new
    /// `t_max` (smaller on a hit) or `None` to stop at once (shadow rays).
    #[inline]
    pub fn traverse(
        &self,
        o: DVec3,
        d: DVec3,
        mut t_max: f64,
        mut visit: impl FnMut(u32, f64) -> Option<f64>,
    ) -> f64 {
        if self.nodes.is_empty() {
            return t_max;
        }
        let inv = DVec3::ONE / d;
        let neg = [d.x < 0.0, d.y < 0.0, d.z < 0.0];
        let mut stack = [0u32; STACK];
        let mut sp = 0usize;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            if n.bounds.hit(o, inv, t_max) {
                if n.count > 0 {
                    let first = n.offset as usize;
                    for &p in &self.order[first..first + n.count as usize] {
                        match visit(p, t_max) {
                            Some(t) => t_max = t,
                            None => return t_max,
                        }
                    }
                } else {
                    let (near, far) = if neg[n.axis as usize] {
                        (n.offset as usize, node + 1)
                    } else {
                        (node + 1, n.offset as usize)
                    };
                    if sp < STACK {
                        stack[sp] = far as u32;
                        sp += 1;
                    }
                    node = near;
                    continue;
                }
            }
            if sp == 0 {
                return t_max;
            }
            sp -= 1;
            node = stack[sp] as usize;
        }
    }

    /// Visits every primitive whose bounds meet `query` (boxes that touch
    /// count), and perhaps others of the same leaves: the caller tests
    /// each. For queries by region (which surfaces lie near a light), at
    /// the cost of the leaves that region meets rather than of every
    /// primitive. Stops where `visit` breaks.
    pub fn overlapping(&self, query: Aabb, mut visit: impl FnMut(u32) -> ControlFlow<()>) {
        if self.nodes.is_empty() {
            return;
        }
        let mut stack = [0u32; STACK];
        let mut sp = 0usize;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            if n.bounds.overlaps(&query) {
                if n.count > 0 {
                    let first = n.offset as usize;
                    for &p in &self.order[first..first + n.count as usize] {
                        if visit(p).is_break() {
                            return;
                        }
                    }
                } else {
                    if sp < STACK {
                        stack[sp] = n.offset;
                        sp += 1;
                    }
                    node += 1;
                    continue;
                }
            }
            if sp == 0 {
                return;
            }
            sp -= 1;
            node = stack[sp] as usize;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Ray;
    use crate::geometry::shapes::Sphere;
    use crate::render::sampler::{mix64, unit};

    /// `spheres` in an order fixed by `key` but unrelated to where they are,
    /// so a split that does not sort cannot pass for one that does.
    fn shuffled(mut spheres: Vec<Sphere>, key: u64) -> Vec<Sphere> {
        let mut keyed: Vec<(u64, Sphere)> = spheres
            .drain(..)
            .enumerate()
            .map(|(i, s)| (mix64(key ^ i as u64), s))
            .collect();
        keyed.sort_by_key(|k| k.0);
        keyed.into_iter().map(|k| k.1).collect()
    }

    fn build(spheres: &[Sphere]) -> Bvh {
        let bounds: Vec<Aabb> = spheres.iter().map(Sphere::bounds).collect();
        Bvh::build(&bounds)
    }

    /// The nearest hit along `ray` by traversal, and how many primitives the
    /// traversal tested.
    fn traced(bvh: &Bvh, spheres: &[Sphere], ray: &Ray) -> (f64, usize) {
        let mut tested = 0;
        let t = bvh.traverse(ray.o, ray.d, f64::INFINITY, |p, t| {
            tested += 1;
            Some(spheres[p as usize].intersect(ray, t).unwrap_or(t))
        });
        (t, tested)
    }

    fn brute(spheres: &[Sphere], ray: &Ray) -> f64 {
        spheres
            .iter()
            .filter_map(|s| s.intersect(ray, f64::INFINITY))
            .fold(f64::INFINITY, f64::min)
    }

    /// Checks the tree's shape and returns its depth (1 for a lone leaf):
    /// every primitive in exactly one leaf, every node's box the union of
    /// what is under it, the left child next and the right one after it,
    /// and above the depth limit (where any leaf may be large) no leaf past
    /// `max_leaf` or `MAX_LEAF * 4` (a leaf the SAH prefers).
    fn check(bvh: &Bvh, bounds: &[Aabb], max_leaf: usize) -> usize {
        struct Walk<'a> {
            bvh: &'a Bvh,
            bounds: &'a [Aabb],
            seen: Vec<u32>,
            max_leaf: usize,
        }
        impl Walk<'_> {
            /// The box of `node` at `level` (the root's is 0) and the depth
            /// under it.
            fn node(&mut self, node: usize, level: usize) -> (Aabb, usize) {
                let n = self.bvh.nodes[node];
                let (b, depth) = if n.count > 0 {
                    let (first, count) = (n.offset as usize, n.count as usize);
                    if level < MAX_BUILD_DEPTH {
                        assert!(
                            count <= self.max_leaf.min(MAX_LEAF * 4),
                            "a leaf of {count} at level {level}"
                        );
                    }
                    let mut b = Aabb::EMPTY;
                    for &p in &self.bvh.order[first..first + count] {
                        self.seen[p as usize] += 1;
                        b = b.union(self.bounds[p as usize]);
                    }
                    (b, 1)
                } else {
                    let right = n.offset as usize;
                    assert!(right > node + 1, "node {node}: right child {right}");
                    let (l, dl) = self.node(node + 1, level + 1);
                    let (r, dr) = self.node(right, level + 1);
                    (l.union(r), 1 + dl.max(dr))
                };
                assert_eq!(n.bounds, b, "node {node}");
                (b, depth)
            }
        }
        let mut walk = Walk {
            bvh,
            bounds,
            seen: vec![0; bounds.len()],
            max_leaf,
        };
        let (_, depth) = walk.node(0, 0);
        assert!(
            walk.seen.iter().all(|&k| k == 1),
            "leaves hold each primitive once"
        );
        assert!(depth <= STACK, "depth {depth}");
        depth
    }

    /// A ray along a row of 64 spheres (shuffled), from either end, along
    /// each axis: the nearest-first traversal finds the first sphere and
    /// then tests nothing beyond its leaf, at most `MAX_LEAF` primitives.
    /// A tree that splits on the wrong axis, fails to sort, or visits the far
    /// child first tests dozens.
    #[test]
    fn a_ray_along_a_row_tests_one_leaf() {
        for axis in 0..3 {
            let e = DVec3::AXES[axis];
            let row: Vec<Sphere> = (0..64)
                .map(|i| Sphere {
                    center: e * f64::from(i),
                    radius: 0.4,
                })
                .collect();
            let row = shuffled(row, axis as u64);
            let bvh = build(&row);
            let bounds: Vec<Aabb> = row.iter().map(Sphere::bounds).collect();
            check(&bvh, &bounds, MAX_LEAF);
            for (o, d) in [(e * -5.0, e), (e * 68.0, -e)] {
                let ray = Ray::new(o, d);
                let (t, tested) = traced(&bvh, &row, &ray);
                assert_eq!(t, brute(&row, &ray), "axis {axis}, {d}");
                assert!(
                    tested <= MAX_LEAF,
                    "axis {axis}, along {d}: {tested} primitives tested"
                );
            }
        }
    }

    /// A query by region visits every primitive whose box meets it (a
    /// touching box included), and the leaves it meets are a small part
    /// of a large tree.
    #[test]
    fn a_region_query_finds_every_box_it_meets() {
        let mut z = 17u64;
        let mut rnd = || {
            z = mix64(z);
            unit(z)
        };
        let spheres: Vec<Sphere> = (0..2000)
            .map(|_| Sphere {
                center: DVec3::new(rnd(), rnd(), rnd()) * 100.0,
                radius: 0.2 + rnd(),
            })
            .collect();
        let bvh = build(&spheres);
        let bounds: Vec<Aabb> = spheres.iter().map(Sphere::bounds).collect();
        let mut visited_all = 0;
        for k in 0..200 {
            let c = DVec3::new(rnd(), rnd(), rnd()) * 100.0;
            let h = DVec3::new(rnd(), rnd(), rnd()) * 4.0;
            // Every fourth query touches a box exactly, face to face.
            let query = if k % 4 == 0 {
                let b = bounds[k];
                Aabb {
                    min: b.max,
                    max: b.max + h,
                }
            } else {
                Aabb {
                    min: c - h,
                    max: c + h,
                }
            };
            let mut visited = vec![false; spheres.len()];
            bvh.overlapping(query, |p| {
                visited[p as usize] = true;
                ControlFlow::Continue(())
            });
            for (i, b) in bounds.iter().enumerate() {
                assert!(
                    visited[i] || !b.overlaps(&query),
                    "query {k}: box {i} meets it and was not visited"
                );
            }
            visited_all += visited.iter().filter(|&&v| v).count();
        }
        assert!(
            visited_all < 200 * 40,
            "{visited_all} visits for 200 queries"
        );
    }

    /// 40 spheres about (-50, 0, 0) and 10 about (50, 0, 0), shuffled: the
    /// surface-area heuristic splits the root between the clusters, where
    /// a split at the median (or a cost that did not weigh count by area)
    /// would cut the larger one.
    #[test]
    fn the_root_splits_between_two_clusters() {
        let mut z = 5u64;
        let mut rnd = || {
            z = mix64(z);
            unit(z) * 2.0 - 1.0
        };
        let mut spheres = Vec::new();
        for (x, n) in [(-50.0, 40), (50.0, 10)] {
            for _ in 0..n {
                spheres.push(Sphere {
                    center: DVec3::new(x + rnd(), rnd(), rnd()),
                    radius: 0.05,
                });
            }
        }
        let spheres = shuffled(spheres, 9);
        let bvh = build(&spheres);
        let bounds: Vec<Aabb> = spheres.iter().map(Sphere::bounds).collect();
        check(&bvh, &bounds, MAX_LEAF * 4);
        let root = &bvh.nodes[0];
        assert_eq!(root.count, 0, "the root splits");
        for child in [1, root.offset as usize] {
            let b = bvh.nodes[child].bounds;
            assert!(
                b.max.x < 0.0 || b.min.x > 0.0,
                "child {child} spans both clusters: {b:?}"
            );
        }
    }

    /// Ten boxes that are points on a line have no area, so no split can
    /// save any: the surface-area heuristic keeps them one leaf (it splits
    /// only what costs less split). Seventeen, past the largest leaf it
    /// keeps, are split.
    #[test]
    fn boxes_without_area_stay_one_leaf() {
        let points = |n: u32| -> Vec<Aabb> {
            (0..n)
                .map(|i| {
                    let p = DVec3::new(f64::from(i), 0.0, 0.0);
                    Aabb { min: p, max: p }
                })
                .collect()
        };
        let bvh = Bvh::build(&points(10));
        assert_eq!((bvh.nodes.len(), bvh.nodes[0].count), (1, 10));
        let bvh = Bvh::build(&points(17));
        assert_eq!(bvh.nodes[0].count, 0, "17 points split");
        check(&bvh, &points(17), MAX_LEAF * 4);
    }

    /// Trees of awkward sets keep their shape and their answers: 100
    /// spheres at one point (no axis to split on: halved until leaves are
    /// small), and 600 at x = 2^i, which a binned split peels a few at a
    /// time until the depth limit makes leaves of the rest. Rays cross each
    /// seventh sphere along y and z; from about 2^48 a sphere's radius of 0.01
    /// is lost in its box's x, so those rays run in the planes of its box's
    /// faces (the slab test missed them).
    #[test]
    fn degenerate_sets_build_sound_trees() {
        let same: Vec<Sphere> = (0..100)
            .map(|_| Sphere {
                center: DVec3::new(1.0, 2.0, 3.0),
                radius: 0.5,
            })
            .collect();
        let spread = |sign: f64| -> Vec<Sphere> {
            (0..600)
                .map(|i| Sphere {
                    center: DVec3::new(sign * 2f64.powi(i), 0.0, 0.0),
                    radius: 0.01,
                })
                .collect()
        };
        // The split peels the far end off, so the deep spine is the left
        // children one way and the right children the other.
        for (what, spheres, max_leaf) in [
            ("same", same, MAX_LEAF),
            ("spread", spread(1.0), MAX_LEAF * 4),
            ("spread the other way", spread(-1.0), MAX_LEAF * 4),
        ] {
            let spheres = shuffled(spheres, 3);
            let bvh = build(&spheres);
            let bounds: Vec<Aabb> = spheres.iter().map(Sphere::bounds).collect();
            let depth = check(&bvh, &bounds, max_leaf);
            if what != "same" {
                assert!(depth > MAX_BUILD_DEPTH, "{what}: depth {depth}");
            }
            for s in spheres.iter().step_by(7) {
                for d in [DVec3::Y, DVec3::NEG_Y, DVec3::Z] {
                    let ray = Ray::new(s.center - d * 2.0, d);
                    assert_eq!(
                        traced(&bvh, &spheres, &ray).0,
                        brute(&spheres, &ray),
                        "{what}: from {:?}, along {d}",
                        ray.o
                    );
                }
            }
        }
    }

    #[test]
    fn bvh_finds_the_same_nearest_hit_as_brute_force() {
        let mut spheres = Vec::new();
        let mut h = 12345u64;
        let mut rnd = || {
            h ^= h << 13;
            h ^= h >> 7;
            h ^= h << 17;
            crate::render::sampler::unit(h)
        };
        for _ in 0..500 {
            spheres.push(Sphere {
                center: DVec3::new(
                    rnd() * 20.0 - 10.0,
                    rnd() * 20.0 - 10.0,
                    rnd() * 20.0 - 10.0,
                ),
                radius: 0.1 + rnd() * 0.5,
            });
        }
        let bounds: Vec<Aabb> = spheres.iter().map(Sphere::bounds).collect();
        let bvh = Bvh::build(&bounds);
        for _ in 0..2000 {
            let o = DVec3::new(
                rnd() * 30.0 - 15.0,
                rnd() * 30.0 - 15.0,
                rnd() * 30.0 - 15.0,
            );
            let d = DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5).normalize();
            let ray = Ray::new(o, d);
            let brute = spheres
                .iter()
                .filter_map(|s| s.intersect(&ray, f64::INFINITY))
                .fold(f64::INFINITY, f64::min);
            let got = bvh.traverse(o, d, f64::INFINITY, |p, t| {
                Some(spheres[p as usize].intersect(&ray, t).unwrap_or(t))
            });
            assert_eq!(got, brute);
        }
    }
}
