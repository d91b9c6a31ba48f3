//! Counts checked while a JSON scene is read, not after: serde builds the
//! whole [`SceneDesc`](super::SceneDesc) before validation sees it, and a
//! per-triangle material name (`"a",`, 4 bytes of text) is a `String` of
//! about 56 bytes, so a 240 MB file held 3.5 GB before its counts were
//! refused. Within [`limited`] the sequences of the description stop at
//! their [`Limits`]: memory is then bounded by the limits whatever the
//! text's size.
//!
//! The budget is per thread (serde's derive gives a field no state to carry
//! it), set only around [`limited`]'s call; elsewhere (serializing, tests
//! that build descriptions) nothing is counted.

use std::cell::Cell;
use std::fmt;
use std::marker::PhantomData;

use serde::de::{Deserialize, Deserializer, Error, SeqAccess, Visitor};

use super::validate::Limits;

/// What a sequence counts against: each its own running total over the
/// whole scene.
#[derive(Debug, Clone, Copy)]
pub enum Count {
    /// Mesh positions, all meshes together.
    Vertices,
    /// Mesh triangles, all meshes together.
    Triangles,
    /// Mesh material names, all meshes together (as many as triangles at
    /// most: the earlier JSON form has one per triangle).
    TriangleMaterials,
    /// Mesh triangles' material indices, all meshes together.
    MaterialOf,
    Meshes,
    Shapes,
    PointLights,
    Portals,
    Materials,
}

impl Count {
    /// Every count, in declaration order: `index` is a place in it.
    const EVERY: [Count; 9] = [
        Count::Vertices,
        Count::Triangles,
        Count::TriangleMaterials,
        Count::MaterialOf,
        Count::Meshes,
        Count::Shapes,
        Count::PointLights,
        Count::Portals,
        Count::Materials,
    ];
    const ALL: usize = Count::EVERY.len();

    fn index(self) -> usize {
        self as usize
    }

    fn limit(self, l: &Limits) -> usize {
        match self {
            Count::Vertices => l.max_vertices,
            Count::Triangles | Count::TriangleMaterials | Count::MaterialOf => l.max_triangles,
            Count::Meshes => l.max_meshes,
            Count::Shapes => l.max_primitives,
            Count::PointLights => l.max_point_lights,
            Count::Portals => l.max_portals,
            Count::Materials => l.max_materials,
        }
    }

    fn what(self) -> &'static str {
        match self {
            Count::Vertices => "mesh vertices",
            Count::Triangles => "mesh triangles",
            Count::TriangleMaterials => "mesh material names",
            Count::MaterialOf => "mesh material indices (one per triangle)",
            Count::Meshes => "meshes",
            Count::Shapes => "shapes",
            Count::PointLights => "point lights",
            Count::Portals => "portals",
            Count::Materials => "materials",
        }
    }
}

/// The limits of the [`limited`] call in progress, and what is left of each.
#[derive(Clone, Copy)]
struct Budget {
    limit: [usize; Count::ALL],
    left: [usize; Count::ALL],
}

thread_local! {
    /// `None` outside [`limited`].
    static BUDGET: Cell<Option<Budget>> = const { Cell::new(None) };
}

/// Runs `read` (a deserialization) with the counts bounded by `limits`.
pub fn limited<T>(limits: &Limits, read: impl FnOnce() -> T) -> T {
    struct Reset(Option<Budget>);
    impl Drop for Reset {
        fn drop(&mut self) {
            BUDGET.with(|b| b.set(self.0));
        }
    }
    let limit = Count::EVERY.map(|c| c.limit(limits));
    let budget = Budget { limit, left: limit };
    // Restored however `read` ends (a panic too).
    let _reset = Reset(BUDGET.with(|b| b.replace(Some(budget))));
    read()
}

/// Counts one item of `count`; an error once past its limit.
fn take<E: Error>(count: Count) -> Result<(), E> {
    BUDGET.with(|b| {
        let Some(mut budget) = b.get() else {
            return Ok(());
        };
        let i = count.index();
        let Some(left) = budget.left[i].checked_sub(1) else {
            return Err(E::custom(format!(
                "more {} than the limit of {}",
                count.what(),
                budget.limit[i]
            )));
        };
        budget.left[i] = left;
        b.set(Some(budget));
        Ok(())
    })
}

struct Bounded<T>(Count, PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for Bounded<T> {
    type Value = Vec<T>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "a list of {}", self.0.what())
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
        // No capacity from the input's hint: the count is what is bounded.
        // One element past the limit is built before it is refused.
        let mut out = Vec::new();
        while let Some(v) = seq.next_element()? {
            take::<A::Error>(self.0)?;
            out.push(v);
        }
        Ok(out)
    }
}

/// A `Vec<T>` read with `count` bounded (see the module's text).
pub fn seq<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
    count: Count,
) -> Result<Vec<T>, D::Error> {
    d.deserialize_seq(Bounded(count, PhantomData))
}

macro_rules! bounded_fields {
    ($($name:ident => $count:ident),* $(,)?) => {$(
        #[doc = concat!("`deserialize_with` for a list counted as [`Count::", stringify!($count), "`].")]
        pub fn $name<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
            d: D,
        ) -> Result<Vec<T>, D::Error> {
            seq(d, Count::$count)
        }
    )*};
}

bounded_fields! {
    vertices => Vertices,
    triangles => Triangles,
    triangle_materials => TriangleMaterials,
    meshes => Meshes,
    shapes => Shapes,
    point_lights => PointLights,
    portals => Portals,
    materials => Materials,
}

/// `deserialize_with` for a mesh's optional `material_of`, counted as
/// [`Count::MaterialOf`].
pub fn material_of<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<u32>>, D::Error> {
    seq(d, Count::MaterialOf).map(Some)
}
