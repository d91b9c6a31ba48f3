"""Translate a portalfarm `.obj`-extended scene into a Mitsuba 3 scene dict.

Only the keywords a portal-free scene uses are supported (camera,
resolution, samples, background, material diffuse/mirror/emissive, sphere,
plane, quad, disc, pointlight); anything else is an error, never silently
dropped. The mapping, item by item:

- camera: `perspective`, `fov_axis: y`, `fov` = the vertical fov, `look_at`
  with the same eye, target and up; `hdrfilm` with a `box` rfilter (the
  portalfarm camera jitters uniformly over each pixel, which is a box filter).
- background R G B: a `constant` emitter (portalfarm also treats the
  background as an environment light).
- diffuse: `diffuse` with the albedo as reflectance.
- mirror: `conductor` with `material: none` (reflectance exactly 1, no
  Fresnel) and `specular_reflectance` = the tint.
- emissive: an `area` emitter (one-sided, along the shape normal, like
  portalfarm's "front side only") on a shape whose BSDF is black
  (portalfarm's emitters reflect nothing; Mitsuba would otherwise give them a
  default 0.5 diffuse BSDF).
- plane: a `rectangle` scaled to PLANE_HALF_SIZE (portalfarm's plane is
  infinite; at 1e5 units its edge sits 2e-5 rad below the horizon, and the sliver of sky under it makes the horizon pixel row about 0.1% brighter than the infinite plane (the only disagreement left, see results.md); a 1e7 rectangle is worse: Mitsuba's float32 intersection then breaks up the floor).
- quad O E1 E2: a `rectangle` whose local frame maps (x, y, z) to
  (E1/2, E2/2, unit(E1 x E2)) around the centre O + E1/2 + E2/2, so Mitsuba's
  +z normal is portalfarm's front `E1 x E2`.
- sphere: `sphere`; disc: `disk` with the normal as local +z.
- pointlight: `point` with the intensity.
"""

import math

PLANE_HALF_SIZE = 1.0e5


class SceneError(Exception):
    pass


def _floats(tok, n, line_no, kw):
    if len(tok) < n:
        raise SceneError(f"line {line_no}: {kw}: expected {n} numbers")
    try:
        return [float(t) for t in tok[:n]]
    except ValueError as e:
        raise SceneError(f"line {line_no}: {kw}: {e}") from None


def _sub(a, b):
    return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _norm(a):
    length = math.sqrt(sum(c * c for c in a))
    if length == 0.0:
        raise SceneError("zero-length vector")
    return [c / length for c in a]


def _frame(n):
    """Two unit tangents completing unit normal n to a right-handed frame."""
    n = _norm(n)
    helper = [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0]
    s = _norm(_cross(helper, n))
    t = _cross(n, s)
    return s, t, n


def _matrix(cols, origin):
    """4x4 row-major matrix with the given columns (x, y, z axes) and origin."""
    a, b, c = cols
    return [
        [a[0], b[0], c[0], origin[0]],
        [a[1], b[1], c[1], origin[1]],
        [a[2], b[2], c[2], origin[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]


def parse(path):
    """Reads the scene file into a plain description (lists of items)."""
    desc = {"materials": {}, "shapes": [], "points": [], "background": [0.0, 0.0, 0.0]}
    with open(path, encoding="utf-8") as f:
        for line_no, raw in enumerate(f, 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            kw, *tok = line.split()
            if kw == "camera":
                v = _floats(tok, 10, line_no, kw)
                if len(tok) > 10:
                    raise SceneError(f"line {line_no}: thin-lens cameras are not translated")
                desc["camera"] = {"eye": v[0:3], "target": v[3:6], "up": v[6:9], "vfov": v[9]}
            elif kw == "resolution":
                desc["resolution"] = [int(t) for t in tok[:2]]
            elif kw == "samples":
                desc["samples"] = int(tok[0])
            elif kw == "background":
                desc["background"] = _floats(tok, 3, line_no, kw)
            elif kw == "material":
                if len(tok) < 2:
                    raise SceneError(f"line {line_no}: material: expected NAME TYPE ...")
                name, kind = tok[0], tok[1]
                if kind not in ("diffuse", "mirror", "emissive"):
                    raise SceneError(f"line {line_no}: material type {kind} is not translated")
                desc["materials"][name] = (kind, _floats(tok[2:], 3, line_no, kw))
            elif kw == "sphere":
                v = _floats(tok, 4, line_no, kw)
                desc["shapes"].append(("sphere", v, tok[4]))
            elif kw == "plane":
                v = _floats(tok, 6, line_no, kw)
                desc["shapes"].append(("plane", v, tok[6]))
            elif kw == "quad":
                v = _floats(tok, 9, line_no, kw)
                desc["shapes"].append(("quad", v, tok[9]))
            elif kw == "disc":
                v = _floats(tok, 7, line_no, kw)
                desc["shapes"].append(("disc", v, tok[7]))
            elif kw == "pointlight":
                desc["points"].append(_floats(tok, 6, line_no, kw))
            else:
                raise SceneError(f"line {line_no}: keyword {kw} is not translated (portal-free scenes only)")
    if "camera" not in desc:
        raise SceneError("missing camera")
    return desc


def to_mitsuba(desc, width, height, spp, max_depth, mi, sampler="independent"):
    """The Mitsuba scene dict. `max_depth` is already in Mitsuba's count;
    `sampler` is a Mitsuba sampler plugin (independent, stratified,
    multijitter, orthogonal, ldsampler)."""
    cam = desc["camera"]
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth, "hide_emitters": False},
        "sensor": {
            "type": "perspective",
            "fov_axis": "y",
            "fov": cam["vfov"],
            "to_world": mi.ScalarTransform4f().look_at(
                origin=cam["eye"], target=cam["target"], up=cam["up"]
            ),
            "film": {
                "type": "hdrfilm",
                "width": width,
                "height": height,
                "pixel_format": "rgb",
                "component_format": "float32",
                "rfilter": {"type": "box"},
            },
            "sampler": {"type": sampler, "sample_count": spp},
        },
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": desc["background"]}},
    }
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}

    def material(name):
        if name not in desc["materials"]:
            raise SceneError(f"unknown material {name}")
        kind, rgb = desc["materials"][name]
        if kind == "diffuse":
            return {"bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rgb}}}
        if kind == "mirror":
            return {
                "bsdf": {
                    "type": "conductor",
                    "material": "none",
                    "specular_reflectance": {"type": "rgb", "value": rgb},
                }
            }
        return {"bsdf": black, "emitter": {"type": "area", "radiance": {"type": "rgb", "value": rgb}}}

    for i, (kind, v, mat) in enumerate(desc["shapes"]):
        if kind == "sphere":
            shape = {"type": "sphere", "center": v[0:3], "radius": v[3]}
        elif kind == "plane":
            s, t, n = _frame(v[3:6])
            h = PLANE_HALF_SIZE
            cols = ([c * h for c in s], [c * h for c in t], n)
            shape = {"type": "rectangle", "to_world": mi.ScalarTransform4f(_matrix(cols, v[0:3]))}
        elif kind == "quad":
            o, e1, e2 = v[0:3], v[3:6], v[6:9]
            n = _norm(_cross(e1, e2))
            centre = [o[k] + 0.5 * e1[k] + 0.5 * e2[k] for k in range(3)]
            cols = ([0.5 * c for c in e1], [0.5 * c for c in e2], n)
            shape = {"type": "rectangle", "to_world": mi.ScalarTransform4f(_matrix(cols, centre))}
        else:  # disc
            s, t, n = _frame(v[3:6])
            r = v[6]
            cols = ([c * r for c in s], [c * r for c in t], n)
            shape = {"type": "disk", "to_world": mi.ScalarTransform4f(_matrix(cols, v[0:3]))}
        shape.update(material(mat))
        scene[f"shape_{i}_{kind}"] = shape
    for i, p in enumerate(desc["points"]):
        scene[f"point_{i}"] = {
            "type": "point",
            "position": p[0:3],
            "intensity": {"type": "rgb", "value": p[3:6]},
        }
    return scene


def mitsuba_depth(portalfarm_max_depth):
    """portalfarm's --max-depth D counts surface vertices that scatter: the
    camera ray's hit is bounce 1, and emitters met by the ray leaving bounce D
    (and next-event estimation at bounce D) still count, so its longest path
    has D + 1 segments. Mitsuba's max_depth counts segments (1 = emitters
    seen directly, 2 = direct lighting), so it is D + 1."""
    return portalfarm_max_depth + 1
